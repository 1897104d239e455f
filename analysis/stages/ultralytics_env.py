"""ultralytics, offline and from a given start: its settings folder and environment, and the weight
surgery that starts a group's cell from a trained single model.

ultralytics probes the network and fetches a font unless told otherwise; :func:`set_ultralytics_env`
keeps it offline with its settings under the user's cache (:func:`ultralytics_config_dir`).
:func:`start_from` is a training callback that copies a trained model's weights into the model
being trained, of the class layer (:data:`HEAD`) only the rows of the stages it classifies.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path

logger = logging.getLogger(__name__)

HEAD = "model.9.linear."  # yolov8n-cls's class layer: weight (classes, 1280), bias (classes,)


def start_from(state: dict, classes: list[int] | None = None) -> Callable:
    """An ultralytics callback that copies ``state`` (a state dict, e.g. the single model's, whose class
    layer's rows are ``classes``) into the model being trained: every tensor whose name and shape
    match, and of the class layer the rows of the stages the new model classifies. A cell of a group
    then starts as the single model restricted to its stages, and training specialises it from there.
    Without ``classes`` (starting weights whose classes are not stages) a class layer of another
    shape keeps its initialisation."""

    def callback(trainer) -> None:
        own = trainer.model.state_dict()
        keep = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
        names = trainer.model.names
        rows = [] if classes is None else [classes.index(int(names[i].removeprefix("stage"))) for i in range(len(names))]
        for k in (HEAD + "weight", HEAD + "bias") if rows else ():
            if k in state and k in own and k not in keep and state[k].shape[1:] == own[k].shape[1:]:
                keep[k] = state[k][rows]
        trainer.model.load_state_dict(keep, strict=False)
        trainer.ema.ema.load_state_dict(keep, strict=False)
        logger.info("started from the given weights: %d of %d tensors (class rows %s)", len(keep), len(own), rows)

    return callback


def ultralytics_config_dir() -> Path:
    """``$XDG_CACHE_HOME/asmcheck/ultralytics`` (``~/.cache`` by default): ultralytics' settings and
    font. Not a temporary folder: ultralytics writes its settings again after training, and would
    recreate a removed one."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "asmcheck" / "ultralytics"


def set_ultralytics_env(config_dir: Path) -> None:
    """Offline settings: no network probes, and a font where ultralytics looks for Arial.ttf."""
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)
    font = config_dir / "Ultralytics" / "Arial.ttf"
    if not font.exists():
        import matplotlib

        font.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(Path(matplotlib.get_data_path()) / "fonts" / "ttf" / "DejaVuSans.ttf", font)
