"""The thesis's Transformer Siamese similarity model (3.3): training, saving, loading, scoring.

Encoder (shared by both inputs): a linear embedding of the 63 features to ``d_model``, scaled by
``sqrt(d_model)``, sinusoidal positions, Transformer encoder layers, mean pooling over the valid
frames. Pair head: ``[fA; fB; |fA - fB|; fA * fB]``, a LayerNorm, an MLP to one logit, trained with
``BCEWithLogitsLoss`` and Adam. A model folder holds ``model.safetensors`` (weights) and
``model.json`` (configuration, normalisation, threshold and metrics). :func:`load_model` checks
``model.json`` against its schema (:class:`SavedModel`) and the weights' names and shapes against the
network it describes before loading them; the weights are read with safetensors (nothing unpickled).
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator

from analysis.model_checks import check_fits, read_state_dict, schema_problem, shapes
from analysis.similarity.features import THESIS_NORMALISATION, Normalisation, batch_features, draw_pairs, fill_gaps, pair_metrics, resample
from analysis.similarity.motion_data import Motion, add_fusion_noise
from recorder.errors import AsmcheckError, ModelError
from recorder.file_reading import read_json_object

logger = logging.getLogger(__name__)

WEIGHTS = "model.safetensors"
CONFIG = "model.json"

#: a trained model's threshold: the pair head's decision boundary, since it learns from balanced same
#: and different pairs (a threshold fitted to validation pairs of the training people carried over
#: worse to people it never saw)
DECISION_THRESHOLD = 0.5


@dataclass(frozen=True)
class ModelConfig:
    """Network and training settings (defaults: asmcheck's, chosen by measurement; THESIS_CONFIG is the thesis's)."""

    d_model: int = 64
    heads: int = 4
    layers: int = 2
    ff: int = 128
    dropout: float = 0.1
    epochs: int = 30
    pairs_per_epoch: int = 2048
    batch: int = 64
    lr: float = 5e-4
    augment: bool = True  # rotation about the vertical, scale and speed jitter of the training motions
    class_weight: float = 0.5  # weight of an auxiliary action-classification loss on the encoder (0: pairs only)
    wrong_pairs: float = 0.7  # share of the different pairs that are an action against its own wrong motion (draw_pairs)
    normalisation: Normalisation = field(default_factory=Normalisation)


THESIS_CONFIG = ModelConfig(
    d_model=128, heads=8, layers=2, ff=512, dropout=0.1, epochs=10, pairs_per_epoch=2048, batch=64, lr=1e-3, augment=False, class_weight=0.0,
    normalisation=THESIS_NORMALISATION,
)  # fmt: skip


def _torch():
    import torch

    torch.set_num_threads(max(1, torch.get_num_threads()))
    return torch


def build_network(config: ModelConfig, n_classes: int = 0):
    """The Siamese network (a ``torch.nn.Module``): ``forward(xa, ma, xb, mb) -> logits``; ``encode(x, m)``."""
    torch = _torch()
    nn = torch.nn

    class Siamese(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            d = config.d_model
            self.embed = nn.Linear(63, d)
            n = config.normalisation.frames
            pos = torch.arange(n).unsqueeze(1)
            div = torch.exp(torch.arange(0, d, 2) * (-math.log(10000.0) / d))
            pe = torch.zeros(n, d)
            pe[:, 0::2] = torch.sin(pos * div)
            pe[:, 1::2] = torch.cos(pos * div)
            self.register_buffer("pe", pe, persistent=False)
            layer = nn.TransformerEncoderLayer(d, config.heads, config.ff, config.dropout, batch_first=True)
            self.encoder = nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)
            self.norm = nn.LayerNorm(4 * d)
            self.head = nn.Sequential(nn.Linear(4 * d, d), nn.ReLU(), nn.Dropout(config.dropout), nn.Linear(d, 1))
            self.classes = nn.Linear(d, n_classes) if n_classes else None

        def encode(self, x, mask):
            h = self.embed(x) * math.sqrt(config.d_model) + self.pe[: x.shape[1]]
            h = self.encoder(h, src_key_padding_mask=~mask)
            w = mask.unsqueeze(-1).float()
            return (h * w).sum(1) / w.sum(1).clamp(min=1.0)

        def pair(self, fa, fb):
            return self.head(self.norm(torch.cat([fa, fb, (fa - fb).abs(), fa * fb], dim=1))).squeeze(1)

        def forward(self, xa, ma, xb, mb):
            return self.pair(self.encode(xa, ma), self.encode(xb, mb))

    return Siamese()


def _augment(motion: Motion, rng: np.random.Generator) -> np.ndarray:
    """A jittered copy of a motion: rotation about the vertical (+-20 deg), scale (+-10%), speed and a trimmed start/end;
    a simulated motion (:attr:`Motion.clean`) gets fresh fusion-like noise (:func:`add_fusion_noise`) after the jitter."""
    j = motion.joints if motion.clean is None else motion.clean
    T = len(j)
    keep = rng.uniform(0.85, 1.0)
    start = int(rng.uniform(0, 1 - keep) * T)
    piece = j[start : start + max(2, int(keep * T))]
    if np.all(np.isfinite(piece), axis=(1, 2)).sum() >= 2:  # a trim must keep some fused frames (gaps are NaN)
        j = piece
    j = resample(fill_gaps(j), max(2, int(len(j) * rng.uniform(0.8, 1.25))))  # gaps filled first: resampling would spread them
    a = np.radians(rng.uniform(-20, 20))
    R = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    j = (j @ R.T) * rng.uniform(0.9, 1.1)
    return j if motion.noise is None else add_fusion_noise(j, motion.noise, rng)


@dataclass
class TrainResult:
    """What training produced."""

    network: object
    config: ModelConfig
    threshold: float
    val: dict[str, float]
    history: list[dict[str, float]]
    seconds: float
    step_ms: float
    actions: list[str]


def _embed(network, x: np.ndarray, mask: np.ndarray, batch: int = 256) -> np.ndarray:
    """``(N, d)`` encodings of ``(N, frames, 63)`` features (each sequence encoded once)."""
    torch = _torch()
    network.eval()
    dev = next(network.parameters()).device  # where the network is (load_model's device)
    out = []
    with torch.no_grad():
        for s in range(0, len(x), batch):
            xs, ms = (torch.from_numpy(np.ascontiguousarray(a[s : s + batch])).to(dev) for a in (x, mask))
            out.append(network.encode(xs, ms).cpu())
    return torch.cat(out).numpy() if out else np.zeros((0, 0), np.float32)


def _pair_scores(network, fa: np.ndarray, fb: np.ndarray) -> np.ndarray:
    """Similarities in [0, 1] of encoded pairs ``(P, d)``."""
    torch = _torch()
    network.eval()
    dev = next(network.parameters()).device
    with torch.no_grad():
        return torch.sigmoid(network.pair(torch.from_numpy(fa).to(dev), torch.from_numpy(fb).to(dev))).cpu().numpy()


def train(
    train_motions: Sequence[Motion],
    val_motions: Sequence[Motion],
    config: ModelConfig,
    seed: int = 0,
    device: str = "cpu",
    progress: Callable[[int, int, dict], None] | None = None,
    train_pairs: np.ndarray | None = None,
    val_pairs: np.ndarray | None = None,
    init: dict | None = None,
) -> TrainResult:
    """Train on pairs drawn afresh every epoch from ``train_motions`` (or the fixed ``train_pairs``,
    rows ``i, j, same``) for ``config.epochs`` epochs of a cosine learning rate, and keep the last
    epoch's weights; the threshold is :data:`DECISION_THRESHOLD`. A fixed balanced pair set of
    ``val_motions`` (or ``val_pairs``) is scored at it after every epoch (``history``) and the last
    epoch's figures are ``val``: validation chooses nothing, since pairs of the training people say
    little about a new person (docs/experiments.md, "Similarity: the last epoch at the threshold 0.5").

    ``init``: a state dict to start from (fine-tuning a trained model on other data); tensors whose
    shape differs (the action-class head of another label set) keep their fresh initialisation."""
    if config.epochs < 1:
        raise ValueError(f"config.epochs: expected at least 1 (the model is the last epoch's), got {config.epochs}")
    torch = _torch()
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    norm = config.normalisation
    actions = sorted({m.action for m in train_motions})
    class_of = {a: i for i, a in enumerate(actions)}
    net = build_network(config, len(actions) if config.class_weight > 0 else 0)
    if init is not None:
        own = net.state_dict()
        usable = {k: v for k, v in init.items() if k in own and own[k].shape == v.shape}
        net.load_state_dict({**own, **usable})
        logger.info("fine-tuning: %d of %d tensors from the initial model", len(usable), len(own))
    net = net.to(device)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.epochs)
    bce = torch.nn.BCEWithLogitsLoss()
    ce = torch.nn.CrossEntropyLoss()
    vx, vm = batch_features(val_motions, norm)
    if val_pairs is None:
        val_pairs = draw_pairs([m.action for m in val_motions], min(2000, 20 * len(val_motions)), np.random.default_rng(seed + 1), config.wrong_pairs)
    vpairs = val_pairs
    labels = np.array([class_of[m.action] for m in train_motions])
    clean = batch_features(train_motions, norm)
    history = []
    t0 = time.perf_counter()
    steps, step_time = 0, 0.0
    for epoch in range(config.epochs):
        if config.augment:
            feats = [batch_features([Motion(_augment(m, rng), m.action, m.subject, m.source)], norm) for m in train_motions]
            x, mk = np.concatenate([f[0] for f in feats]), np.concatenate([f[1] for f in feats])
        else:
            x, mk = clean
        if train_pairs is not None:
            pairs = train_pairs[rng.permutation(len(train_pairs))]
        else:
            pairs = draw_pairs([m.action for m in train_motions], config.pairs_per_epoch, rng, config.wrong_pairs)
        net.train()
        losses = []
        for s in range(0, len(pairs), config.batch):
            ts = time.perf_counter()
            p = pairs[s : s + config.batch]
            xa, ma, xb, mb = (torch.from_numpy(v).to(device) for v in (x[p[:, 0]], mk[p[:, 0]], x[p[:, 1]], mk[p[:, 1]]))
            fa, fb = net.encode(xa, ma), net.encode(xb, mb)
            loss = bce(net.pair(fa, fb), torch.from_numpy(p[:, 2].astype(np.float32)).to(device))
            if net.classes is not None:
                ya = torch.from_numpy(labels[p[:, 0]]).to(device)
                yb = torch.from_numpy(labels[p[:, 1]]).to(device)
                loss = loss + config.class_weight * (ce(net.classes(fa), ya) + ce(net.classes(fb), yb)) / 2
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            step_time += time.perf_counter() - ts
            steps += 1
        sched.step()
        net.cpu()
        f = _embed(net, vx, vm)
        scores = _pair_scores(net, f[vpairs[:, 0]], f[vpairs[:, 1]])
        net.to(device)
        m = pair_metrics(scores, vpairs[:, 2], DECISION_THRESHOLD)
        history.append({"epoch": epoch + 1, "loss": float(np.mean(losses)), **{f"val_{k}": v for k, v in m.items()}})
        if progress is not None:
            progress(epoch + 1, config.epochs, history[-1])
    net.cpu().eval()
    return TrainResult(net, config, DECISION_THRESHOLD, m, history, time.perf_counter() - t0, 1000 * step_time / max(1, steps), actions)


def score_pairs(network, motions: Sequence[Motion], pairs: np.ndarray, norm: Normalisation) -> np.ndarray:
    """Similarity in [0, 1] of each pair of ``motions`` (rows ``i, j, ...``); every motion is encoded once."""
    x, m = batch_features(motions, norm)
    f = _embed(network, x, m)
    return _pair_scores(network, f[pairs[:, 0]], f[pairs[:, 1]])


def _config_to_json(c: ModelConfig) -> dict:
    return asdict(c)


def save_model(folder: Path, result: TrainResult, extra: dict | None = None) -> None:
    """Write ``model.safetensors`` and ``model.json`` into a new folder."""
    from safetensors.torch import save_file

    folder = Path(folder)
    if folder.exists() and any(folder.iterdir()):
        raise AsmcheckError(folder, "already exists and is not empty (nothing was overwritten)")
    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in result.network.state_dict().items()}, str(folder / WEIGHTS))
    meta = {
        "config": _config_to_json(result.config),
        "threshold": result.threshold,
        "val": result.val,
        "actions": result.actions,
        "classes_head": result.network.classes is not None,
        "train_seconds": result.seconds,
        "step_ms": result.step_ms,
        "history": result.history,
        **(extra or {}),
    }
    (folder / CONFIG).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")


@dataclass
class SimilarityModel:
    """A loaded model: network, configuration and decision threshold."""

    network: object
    config: ModelConfig
    threshold: float
    meta: dict

    def score(self, motions: Sequence[Motion], pairs: np.ndarray) -> np.ndarray:
        """Similarity in [0, 1] of each pair of ``motions`` (rows ``i, j, ...``)."""
        return score_pairs(self.network, motions, pairs, self.config.normalisation)


class SavedModel(BaseModel):
    """``model.json`` of a model folder: what :func:`load_model` needs. Other keys (metrics, history,
    the data it learnt from) are kept as written."""

    model_config = ConfigDict(extra="allow", frozen=True)

    config: ModelConfig
    threshold: float
    actions: list[str]
    classes_head: bool = False

    @field_validator("config", mode="before")
    @classmethod
    def _known_keys(cls, value: object) -> object:
        """Every key of the configuration and its normalisation is one :class:`ModelConfig` knows."""
        if isinstance(value, dict):
            unknown = sorted(set(value) - {f.name for f in fields(ModelConfig)})
            norm = value.get("normalisation")
            if isinstance(norm, dict):
                unknown += sorted(f"normalisation.{k}" for k in set(norm) - {f.name for f in fields(Normalisation)})
            if unknown:
                raise ValueError(f"unknown keys {', '.join(unknown)}")
        return value

    @model_validator(mode="after")
    def _buildable(self) -> SavedModel:
        """Sizes a network can have: positive, ``d_model`` even (sinusoidal positions) and a multiple of ``heads``."""
        c = self.config
        sizes = {"d_model": c.d_model, "heads": c.heads, "layers": c.layers, "ff": c.ff, "normalisation.frames": c.normalisation.frames}
        if min(sizes.values()) < 1:
            raise ValueError("config: " + ", ".join(f"{k} {v}" for k, v in sizes.items() if v < 1) + ": expected positive sizes")
        if c.d_model % 2 or c.d_model % c.heads:
            raise ValueError(f"config: d_model {c.d_model} with heads {c.heads}: expected an even d_model, a multiple of heads")
        if self.classes_head and not self.actions:
            raise ValueError("classes_head: an action-class head needs the actions")
        return self


def load_model(folder: Path, device: str = "cpu") -> SimilarityModel:
    """Load a model folder onto the torch ``device`` (``cpu``, ``cuda``: :func:`analysis.device.resolve_device`):
    ``model.json`` checked, then the weights read with safetensors (no pickle) and checked by name and
    shape against the network it describes."""
    folder = Path(folder)
    path = folder / CONFIG
    if not folder.is_dir():
        raise ModelError(folder, "not a folder: expected a folder written by `asmcheck train similarity`")
    meta = read_json_object(path, ModelError, "missing: not a folder written by `asmcheck train similarity`")
    try:
        saved = SavedModel.model_validate(meta)
    except ValidationError as exc:
        raise ModelError(path, schema_problem(exc)) from None
    c = saved.config
    net = build_network(c, len(saved.actions) if saved.classes_head else 0)
    weights = folder / WEIGHTS
    state = read_state_dict(weights)
    check_fits(weights, state, shapes(net), f"the network of {CONFIG} (d_model {c.d_model}, ff {c.ff}, {c.layers} layers)")
    net.load_state_dict(state)
    net.to(device).eval()
    return SimilarityModel(net, c, saved.threshold, meta)


CALIBRATION = "calibration.json"


def calibrated_threshold(folder: Path) -> tuple[float, Path]:
    """A model folder's calibrated threshold and the file it came from: ``calibration.json`` (written from
    ``asmcheck eval score`` on labelled analysed sessions) where present, else the model's own threshold
    (``model.json``)."""
    folder = Path(folder)
    source = folder / CALIBRATION if (folder / CALIBRATION).is_file() else folder / CONFIG
    try:
        value = float(read_json_object(source, ModelError)["threshold"])
    except (TypeError, ValueError, KeyError) as exc:
        raise ModelError(source, f"no readable threshold ({exc})") from None
    if not 0.0 <= value <= 1.0:
        raise ModelError(source, f"threshold {value:g}: expected a similarity in 0..1")
    return value, source


def model_fingerprint(folder: Path) -> str:
    """The first 16 hex digits of the SHA-256 of a model folder's weights: which model a stored threshold belongs to."""
    import hashlib

    path = Path(folder) / WEIGHTS
    try:
        return hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    except OSError as exc:
        raise ModelError(path, f"cannot be read ({exc.strerror or exc})") from None
