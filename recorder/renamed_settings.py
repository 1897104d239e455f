"""Settings that were renamed: procedure files and ``--set`` overrides with the old spelling still load.

Each old key or value is rewritten to today's name with one warning that names where it came from (the
file, or the ``--set`` flag); a file that holds both the old and the new key is refused.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from recorder.errors import ConfigError

log = logging.getLogger("recorder.config")

# Keys and values that were renamed: files that use the old spelling still load, with a warning.
RENAMED_KEYS = {"settings.stages.fusion": "settings.stages.combine"}
RENAMED_VALUES = {("settings.smoothing.method", "thesis"): "trailing-mean"}


def _table(data: dict[str, Any], dotted: str) -> tuple[dict[str, Any] | None, str]:
    """The table that holds ``dotted``'s last part (None where the path is absent), and that part."""
    *parents, leaf = dotted.split(".")
    node: Any = data
    for part in parents:
        node = node.get(part) if isinstance(node, dict) else None
    return (node if isinstance(node, dict) else None), leaf


def upgrade_renamed(data: dict[str, Any], path: Path) -> None:
    """Rewrite renamed keys and values of parsed TOML in place to today's names, warning once for each."""
    for old, new in RENAMED_KEYS.items():
        table, leaf = _table(data, old)
        if table is None or leaf not in table:
            continue
        new_leaf = new.rsplit(".", 1)[1]
        if new_leaf in table:
            raise ConfigError(path, f"{old} and {new} are both set: {old} is the old name of {new}; keep only {new}")
        table[new_leaf] = table.pop(leaf)
        log.warning("%s: %s is now called %s (the old name still loads)", path, old, new)
    for (key, old_value), new_value in RENAMED_VALUES.items():
        table, leaf = _table(data, key)
        if table is not None and table.get(leaf) == old_value:
            table[leaf] = new_value
            log.warning("%s: %s = %r is now called %r (the old value still loads)", path, key, old_value, new_value)


def upgrade_renamed_override(key: str, value: Any) -> tuple[str, Any]:
    """A ``--set KEY=VALUE`` in today's names (an old key or value still works, with a warning)."""
    if key in RENAMED_KEYS:
        log.warning("--set %s: now called %s (the old name still works)", key, RENAMED_KEYS[key])
        key = RENAMED_KEYS[key]
    if (key, value) in RENAMED_VALUES:
        log.warning("--set %s=%s: the value is now called %r (the old value still works)", key, value, RENAMED_VALUES[key, value])
        value = RENAMED_VALUES[key, value]
    return key, value
