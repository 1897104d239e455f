"""Similarity benchmark: pairs scored per second by a trained model and by DTW, and training step times."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def similarity_benchmark(model_dir: Path, motions: list, n_pairs: int = 2000, seed: int = 0) -> dict:
    """Pairs scored per second by a trained model (every motion encoded once, then the pair head) and by
    DTW on the same pairs; training step time of the default and the thesis configuration."""
    import torch

    from analysis.similarity.evaluation import dtw_scores
    from analysis.similarity.features import draw_pairs
    from analysis.similarity.model import THESIS_CONFIG, ModelConfig, build_network, load_model

    model = load_model(model_dir)
    pairs = draw_pairs([m.action for m in motions], n_pairs, np.random.default_rng(seed))
    used = np.unique(pairs[:, :2])
    t0 = time.perf_counter()
    model.score(motions, pairs)
    t_model = time.perf_counter() - t0
    t0 = time.perf_counter()
    dtw_scores(motions, pairs)
    t_dtw = time.perf_counter() - t0
    steps = {}
    for name, cfg in (("asmcheck default", ModelConfig()), ("thesis config", THESIS_CONFIG)):
        from analysis.similarity.features import batch_features

        net = build_network(cfg, 45)
        opt = torch.optim.Adam(net.parameters())
        x, m = batch_features([motions[i % len(motions)] for i in range(2 * cfg.batch)], cfg.normalisation)
        xa, ma, xb, mb = (torch.from_numpy(v) for v in (x[: cfg.batch], m[: cfg.batch], x[cfg.batch :], m[cfg.batch :]))
        times = []
        for _ in range(4):
            t0 = time.perf_counter()
            loss = net(xa, ma, xb, mb).sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        steps[name] = {"batch": cfg.batch, "ms": 1000 * float(np.median(times[1:]))}
    return {"pairs": n_pairs, "motions": len(used), "model_pairs_per_s": n_pairs / t_model, "dtw_pairs_per_s": n_pairs / t_dtw, "steps": steps}


def similarity_lines(r: dict) -> list[str]:
    """The similarity benchmark as lines and a one-line summary."""
    lines = [f"{r['pairs']} pairs over {r['motions']} motions:"]
    lines.append(f"  Siamese Transformer: {r['model_pairs_per_s']:,.0f} pairs/s (each motion encoded once)")
    lines.append(f"  DTW baseline:        {r['dtw_pairs_per_s']:,.0f} pairs/s")
    for name, s in r["steps"].items():
        lines.append(f"  training step, {name}: {s['ms']:.0f} ms per batch of {s['batch']} pairs")
    lines.append(f"similarity: {r['model_pairs_per_s']:,.0f} pairs/s scored, training step {r['steps']['asmcheck default']['ms']:.0f} ms")
    return lines
