"""Evaluation protocols for the similarity model (``asmcheck eval similarity``, thesis experiment 2).

(a) the thesis's: same- and different-action pairs drawn from all sequences, split 80/20 *after*
    pairing, so the same sequences and people appear on both sides (optimistic by construction);
(b) the honest one: subject-disjoint, training pairs only from the training subjects, test pairs
    only from the test subjects.
Every table row reports accuracy and F1 at a threshold fixed before the test pairs are seen, and
ROC-AUC: the model's own (:data:`analysis.similarity.model.DECISION_THRESHOLD`); the DTW baseline
runs on the same test pairs with its threshold chosen on validation pairs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from analysis.similarity.features import Normalisation, batch_features, best_threshold, draw_pairs, dtw_distance, pair_metrics
from analysis.similarity.model import THESIS_CONFIG, ModelConfig, TrainResult, score_pairs, train
from analysis.similarity.motion_data import Motion
from recorder.errors import AsmcheckError

DTW_NORMALISATION = Normalisation(frame="wrist", scale=True, rotate=False, length="resample", frames=32)  # wrist-centred, scale-normalised


def dtw_scores(motions: Sequence[Motion], pairs: np.ndarray, norm: Normalisation = DTW_NORMALISATION) -> np.ndarray:
    """Similarity (minus the DTW distance) of each pair of ``motions``."""
    x, _ = batch_features(motions, norm)
    return -dtw_distance(x[pairs[:, 0]], x[pairs[:, 1]])


def split_sequences(motions: Sequence[Motion], val_share: float, seed: int) -> tuple[list[Motion], list[Motion]]:
    """Split motions (not pairs) into training and validation, per action, seeded."""
    rng = np.random.default_rng(seed)
    train_m, val_m = [], []
    for action in sorted({m.action for m in motions}):
        items = [m for m in motions if m.action == action]
        order = rng.permutation(len(items))
        n_val = round(val_share * len(items)) if len(items) >= 3 else 0
        val_m += [items[i] for i in order[:n_val]]
        train_m += [items[i] for i in order[n_val:]]
    return train_m, val_m


def _row(name: str, scores: np.ndarray, same: np.ndarray, threshold: float) -> dict:
    return {"method": name, **pair_metrics(scores, same, threshold)}


def protocol_b(
    motions: Sequence[Motion],
    test_subjects: Sequence[str],
    n_pairs: int,
    seed: int,
    config: ModelConfig,
    thesis_config: ModelConfig | None = THESIS_CONFIG,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict:
    """Subject-disjoint: train (and validate) on the other subjects, test on ``test_subjects``."""
    test = [m for m in motions if m.subject in test_subjects]
    rest = [m for m in motions if m.subject not in test_subjects]
    train_m, val_m = split_sequences(rest, 0.15, seed)
    test_pairs = draw_pairs([m.action for m in test], n_pairs, np.random.default_rng(seed))
    val_pairs = draw_pairs([m.action for m in val_m], min(2000, 20 * len(val_m)), np.random.default_rng(seed + 1))
    rows = []
    results = {}
    for name, cfg in [("Siamese Transformer (asmcheck default)", config), ("Siamese Transformer (thesis config)", thesis_config)]:
        if cfg is None:
            continue
        r = train(train_m, val_m, cfg, seed, val_pairs=val_pairs, progress=None if progress is None else lambda e, n, h, nm=name: progress(nm, e, n))
        rows.append(_row(name, score_pairs(r.network, test, test_pairs, cfg.normalisation), test_pairs[:, 2], r.threshold))
        results[name] = r
    dtw_th = best_threshold(dtw_scores(val_m, val_pairs), val_pairs[:, 2])
    rows.append(_row("DTW (wrist-centred, scale-normalised)", dtw_scores(test, test_pairs), test_pairs[:, 2], dtw_th))
    return {
        "protocol": "b",
        "train_subjects": sorted({m.subject for m in rest}),
        "test_subjects": sorted(test_subjects),
        "train_sequences": len(train_m),
        "val_sequences": len(val_m),
        "test_sequences": len(test),
        "test_pairs": len(test_pairs),
        "rows": rows,
        "models": results,
        "dtw_threshold": dtw_th,
    }


def protocol_loso(motions: Sequence[Motion], n_pairs: int, seed: int, config: ModelConfig, progress: Callable[[str, int, int], None] | None = None) -> dict:
    """Leave one subject out: :func:`protocol_b` with each subject of ``motions`` held out in turn (the asmcheck
    configuration only), the model's and DTW's accuracy per held-out subject, their mean and the worst."""
    subjects = sorted({m.subject for m in motions})
    if len(subjects) < 2:
        raise AsmcheckError(None, f"leave-one-subject-out needs two subjects or more, the data has {len(subjects)}")
    folds = []
    for s in subjects:
        r = protocol_b(motions, [s], n_pairs, seed, config, None, progress=None if progress is None else lambda nm, e, n, s=s: progress(s, e, n))
        model, dtw = r["rows"][0], r["rows"][-1]
        folds.append({"subject": s, "model": model, "dtw": dtw, "test_pairs": r["test_pairs"]})
    acc = np.array([f["model"]["accuracy"] for f in folds])
    dtw = np.array([f["dtw"]["accuracy"] for f in folds])
    rows = [
        {"method": f"Siamese Transformer, {name}", **{k: float(v) for k, v in stats.items()}}
        for name, stats in (
            (
                "mean over held-out subjects",
                {
                    "accuracy": acc.mean(),
                    "auc": np.mean([f["model"]["auc"] for f in folds]),
                    "f1": np.mean([f["model"]["f1"] for f in folds]),
                    "threshold": np.nan,
                },
            ),
            (
                "worst held-out subject",
                {
                    "accuracy": acc.min(),
                    "auc": np.min([f["model"]["auc"] for f in folds]),
                    "f1": np.min([f["model"]["f1"] for f in folds]),
                    "threshold": np.nan,
                },
            ),
        )
    ]
    rows += [{**f["model"], "method": f"  held out {f['subject']}"} for f in folds]
    rows.append({"method": "DTW, mean over held-out subjects", "accuracy": float(dtw.mean()), "auc": float(np.mean([f["dtw"]["auc"] for f in folds])),
                 "f1": float(np.mean([f["dtw"]["f1"] for f in folds])), "threshold": np.nan})  # fmt: skip
    return {"protocol": "leave one subject out", "subjects": subjects, "rows": rows}


def protocol_a(
    motions: Sequence[Motion],
    seed: int,
    config: ModelConfig,
    frames: tuple[int, int] | None = None,
    n_each: int = 1000,
    progress: Callable[[str, int, int], None] | None = None,
    label: str = "asmcheck default",
) -> dict:
    """The thesis's protocol: ``n_each`` same and ``n_each`` different pairs from all sequences (optionally only
    those of ``frames`` = (min, max) length), split 80/20 after pairing; 10% of the training pairs validate."""
    pool = [m for m in motions if frames is None or frames[0] <= m.frames <= frames[1]]
    rng = np.random.default_rng(seed)
    pairs = draw_pairs([m.action for m in pool], 2 * n_each, rng)
    n_test = len(pairs) // 5
    test_pairs, rest = pairs[:n_test], pairs[n_test:]
    n_val = len(rest) // 10
    val_pairs, train_pairs = rest[:n_val], rest[n_val:]
    r = train(
        pool, pool, config, seed, train_pairs=train_pairs, val_pairs=val_pairs, progress=None if progress is None else lambda e, n, h: progress("model", e, n)
    )
    rows = [
        _row(
            f"Siamese Transformer ({'thesis config' if config == THESIS_CONFIG else 'asmcheck default'})",
            score_pairs(r.network, pool, test_pairs, config.normalisation),
            test_pairs[:, 2],
            r.threshold,
        )
    ]
    dtw_th = best_threshold(dtw_scores(pool, val_pairs), val_pairs[:, 2])
    rows.append(_row("DTW (wrist-centred, scale-normalised)", dtw_scores(pool, test_pairs), test_pairs[:, 2], dtw_th))
    return {"protocol": "a", "frames": frames, "sequences": len(pool), "test_pairs": len(test_pairs), "rows": rows}


def evaluate_saved(model, motions: Sequence[Motion], n_pairs: int, seed: int, dtw_threshold: float | None) -> dict:
    """A trained model on balanced pairs of other data, at its stored threshold; DTW at its stored threshold."""
    pairs = draw_pairs([m.action for m in motions], n_pairs, np.random.default_rng(seed))
    rows = [_row("Siamese Transformer (this model)", model.score(motions, pairs), pairs[:, 2], model.threshold)]
    if dtw_threshold is not None:
        rows.append(_row("DTW (wrist-centred, scale-normalised)", dtw_scores(motions, pairs), pairs[:, 2], dtw_threshold))
    return {"protocol": "saved model", "sequences": len(motions), "subjects": sorted({m.subject for m in motions}), "test_pairs": len(pairs), "rows": rows}


def table_lines(result: dict) -> list[str]:
    """A result as a table; the first line is ``accuracy: 0.xxx`` of the first row."""
    rows = result["rows"]
    lines = [f"accuracy: {rows[0]['accuracy']:.3f}"]
    what = {k: v for k, v in result.items() if k not in ("rows", "models")}
    lines.append("  " + ", ".join(f"{k} {v}" for k, v in what.items()))
    lines.append(f"  {'method':<42} {'accuracy':>8} {'ROC-AUC':>8} {'F1':>6} {'threshold':>10}")
    for r in rows:
        th = "-" if np.isnan(r["threshold"]) else f"{r['threshold']:.4f}"  # a mean over folds has no one threshold
        lines.append(f"  {r['method']:<42} {r['accuracy']:8.3f} {r['auc']:8.3f} {r['f1']:6.3f} {th:>10}")
    return lines


def with_epochs(config: ModelConfig, epochs: int | None) -> ModelConfig:
    """The configuration with another number of epochs (``None``: unchanged)."""
    return config if epochs is None else dataclasses.replace(config, epochs=epochs)


def train_and_save(
    motions: Sequence[Motion],
    out: Path,
    config: ModelConfig,
    data: Sequence[str],
    seed: int = 0,
    device: str = "cpu",
    init: dict | None = None,
    init_source: str | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
) -> TrainResult:
    """Train on ``motions`` (15% of the sequences per action validate and choose the threshold) and save the model to ``out``.

    ``data`` names where the motions came from (recorded in ``model.json``), ``init`` is a state
    dict to fine-tune from (``init_source`` names it). Returns the training result.
    """
    from analysis.similarity.model import save_model

    train_m, val_m = split_sequences(motions, 0.15, seed)
    val_pairs = draw_pairs([m.action for m in val_m], min(2000, 20 * len(val_m)), np.random.default_rng(seed + 1), config.wrong_pairs)
    result = train(train_m, val_m, config, seed, device, progress=progress, val_pairs=val_pairs, init=init)
    extra = {
        "data": list(data),
        "subjects": sorted({m.subject for m in motions}),
        "train_sequences": len(train_m),
        "val_sequences": len(val_m),
        "dtw_threshold": best_threshold(dtw_scores(val_m, val_pairs), val_pairs[:, 2]),
        "init": init_source,
    }
    save_model(out, result, extra)
    return result
