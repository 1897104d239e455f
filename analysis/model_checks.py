"""Model files read without running code from them, and checked before anything is loaded.

A user's weights file is data, never code: a ``.safetensors`` file is read with safetensors (a header
and raw tensors, nothing to unpickle); a ``.pt`` file only with torch's weights-only loader, which
refuses every Python object but tensors and plain containers. A file that needs more (an ultralytics
checkpoint pickles its model's classes) is refused with how to convert it. Every tensor's name and
shape is then compared with the network's (:func:`check_fits`), and a model's JSON description
with its pydantic schema (:func:`schema_problem`). Each problem is one
:class:`recorder.errors.ModelError` naming the file.
"""

from __future__ import annotations

import pickle
import warnings
from collections.abc import Collection, Mapping
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from recorder.errors import ModelError

if TYPE_CHECKING:
    import torch

SUFFIXES = (".safetensors", ".pt")
STATE_KEYS = ("state_dict", "model_state_dict", "model")  # where a training script's checkpoint dict keeps its state dict
CONVERT = (
    "convert it in an environment you trust: load it there and save its network's state dict with safetensors, "
    "e.g. safetensors.torch.save_file(YOLO(file).model.state_dict(), 'weights.safetensors')"
)
SHOWN = 3  # names listed per kind of mismatch


def read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """The tensors of a weights file, by name: a ``.safetensors`` file, or a ``.pt`` file that torch's
    weights-only loader reads as a state dict (or as a dict holding one under a key of :data:`STATE_KEYS`)."""
    path = Path(path)
    if path.suffix not in SUFFIXES:
        raise ModelError(path, f"expected a weights file ending in {' or '.join(SUFFIXES)}")
    if not path.is_file():
        raise ModelError(path, "missing: no weights file there")
    return _read_safetensors(path) if path.suffix == ".safetensors" else _read_torch(path)


def _read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except SafetensorError as exc:
        raise ModelError(path, f"not a safetensors file ({exc}): a pickle or a truncated file in its place is refused") from None


def _read_torch(path: Path) -> dict[str, torch.Tensor]:
    import torch

    try:
        with warnings.catch_warnings():  # torch warns about pickle protocols it reads anyway
            warnings.simplefilter("ignore")
            data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        refused = f"holds Python objects beyond tensors ({_refused(exc)}); unpickling them could run code from the file, so it is refused"
        raise ModelError(path, f"{refused}: {CONVERT}") from None
    except (RuntimeError, KeyError, EOFError, ValueError) as exc:
        raise ModelError(path, f"not a readable torch weights file ({type(exc).__name__}: {_first_line(exc)})") from None
    state = next((data[k] for k in STATE_KEYS if isinstance(data, Mapping) and isinstance(data.get(k), Mapping)), data)
    if not isinstance(state, Mapping) or not all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in state.items()):
        keys = ", ".join(STATE_KEYS)
        raise ModelError(path, f"not a state dict (names to tensors), nor a dict holding one under {keys}: {CONVERT}")
    return dict(state)


def _refused(exc: pickle.UnpicklingError) -> str:
    """What torch's weights-only loader refused, in a few words (its message is a page of advice)."""
    text = str(exc)
    marker = "WeightsUnpickler error:"
    if marker not in text:
        return _first_line(exc)
    reason = text.split(marker, 1)[1].strip().splitlines()[0]
    return reason.split(" was not an allowed global")[0].strip()


def _first_line(exc: BaseException) -> str:
    """The first sentence of an exception's message (torch's go on for a paragraph)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[0].split(". ")[0] if lines else type(exc).__name__


def check_fits(path: Path, state: Mapping[str, torch.Tensor], expected: Mapping[str, tuple[int, ...]], network: str, classes: Collection[str] = ()) -> None:
    """Raise a :class:`ModelError` naming ``path`` unless ``state`` has exactly the tensors of ``expected``
    (name -> shape of the network described by ``network``, e.g. ``"yolov8n-cls.yaml with 6 classes"``).
    The tensors named in ``classes`` may have another first dimension (another number of classes)."""
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    wrong = []
    for k, shape in expected.items():
        if k not in state:
            continue
        got = tuple(state[k].shape)
        if got != tuple(shape) and not (k in classes and got[1:] == tuple(shape)[1:]):
            wrong.append(f"{k} {got} (expected {tuple(shape)})")
    problems = [
        f"{len(names)} {kind} ({', '.join(names[:SHOWN])}{', ...' if len(names) > SHOWN else ''})"
        for kind, names in (("tensors missing", missing), ("unexpected tensors", unexpected), ("tensors of another shape", wrong))
        if names
    ]
    if problems:
        raise ModelError(path, f"does not fit {network}: " + "; ".join(problems))


def shapes(network: torch.nn.Module) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor of a network's state dict."""
    return {k: tuple(v.shape) for k, v in network.state_dict().items()}


def schema_problem(exc: ValidationError) -> str:
    """pydantic's first complaint about a JSON file in one line: ``where: what`` (and how many more there are)."""
    errors = exc.errors()
    first = errors[0]
    where = ".".join(str(p) for p in first["loc"]) or "the file"
    what = first["msg"].removeprefix("Value error, ")
    more = f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})" if len(errors) > 1 else ""
    return f"{where}: {what}{more}"
