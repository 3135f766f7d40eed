"""Is the dataset shift real, and a shift rather than new manoeuvres? The zero-shot protocol's own checks.

Two questions a reader of a zero-shot table must be able to answer from the run itself:

* **Does the shift bite?** :func:`shift_rows`: every method's target / source minFDE6 ratio per target
  dataset. A shift that a purely data-driven model (Wayformer-lite) feels clearly more than constant
  velocity (which learns nothing, so it only feels how hard the target's futures are) is a shift in what a
  model learns, not only in difficulty: :func:`shift_bite` divides the two ratios.
* **Are the targets' manoeuvres covered by the source's?** :func:`overlap_rows`: histograms of the test
  futures' heading change and of the target's speed at t_H, source vs each target, and their overlap
  ``sum_b min(p_b, q_b)`` (1 = identical distributions, 0 = disjoint). High overlap means the target asks for
  manoeuvres the source has; the extrapolation stress test is the opposite case.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from pcm_lite.config import FeatureConfig
from pcm_lite.data.shards import open_dataset
from pcm_lite.experiments.tables import heading_change_deg, mean_std

#: histogram bins: |heading change| between t_H and the future's end (degrees), and speed at t_H (m/s)
HEADING_BINS = np.arange(0.0, 181.0, 7.5)
SPEED_BINS = np.arange(0.0, 31.0, 1.5)


def shift_rows(results: dict[str, dict[int, dict[str, dict]]], source: str, targets: list[str],
               metric: str = "minFDE6") -> list[dict]:
    """Rows ``{"method", <target>: (mean, std) of target/source ratio over seeds}`` (ratio > 1: worse on the
    target than in-domain)."""
    rows = []
    for name, per_seed in results.items():
        row = {"method": name}
        for t in targets:
            ratios = [r[t][metric] / r[source][metric] for r in per_seed.values()
                      if t in r and source in r and r[source][metric] > 0]
            row[t] = mean_std(ratios)
        rows.append(row)
    return rows


def shift_bite(rows: list[dict], target: str, learned: str = "Wayformer-lite",
               reference: str = "Constant velocity") -> float:
    """``learned``'s target/source ratio divided by ``reference``'s on ``target`` (NaN if one is missing)."""
    by = {r["method"]: r for r in rows}
    if learned not in by or reference not in by:
        return float("nan")
    a, b = by[learned].get(target, (math.nan,))[0], by[reference].get(target, (math.nan,))[0]
    return a / b if b and math.isfinite(b) else float("nan")


def future_statistics(folder: Path, cfg: FeatureConfig) -> dict[str, np.ndarray]:
    """``{"heading": (N,) |heading change| in degrees, "speed": (N,) m/s at t_H}`` of a folder's samples."""
    ds = open_dataset([folder], cfg, verbose=False)
    if len(ds) == 0:
        return {"heading": np.zeros(0), "speed": np.zeros(0)}
    target = np.stack([ds[i]["target"] for i in range(len(ds))])  # (N, T, 2)
    mask = np.stack([ds[i]["target_mask"] for i in range(len(ds))])  # (N, T)
    speed = np.abs(np.stack([ds[i]["state0"][3] for i in range(len(ds))]))  # (N,)
    return {"heading": heading_change_deg(target, mask), "speed": speed}


def histogram(values: np.ndarray, bins: np.ndarray) -> np.ndarray:
    """Share of ``values`` per bin (the last bin also takes everything above it); sums to 1 (0s if empty)."""
    h, _ = np.histogram(np.clip(values, bins[0], bins[-1] - 1e-9), bins=bins)
    return h / h.sum() if h.sum() else h.astype(float)


def overlap(p: np.ndarray, q: np.ndarray) -> float:
    """Overlap coefficient of two histograms (shares): ``sum_b min(p_b, q_b)``."""
    return float(np.minimum(p, q).sum())


def overlap_rows(test_sets: dict[str, Path], source: str, cfg: FeatureConfig) -> tuple[list[dict], dict]:
    """Rows ``{"dataset", "n", "heading_overlap", "speed_overlap", "turn_share", "mean_speed"}`` of every test
    set against the source's test set, and the histograms ``{dataset: {"heading": p, "speed": p}}`` for
    :func:`pcm_lite.experiments.figures.plot_overlap`."""
    stats = {name: future_statistics(folder, cfg) for name, folder in test_sets.items()}
    hists = {name: {"heading": histogram(s["heading"], HEADING_BINS),
                    "speed": histogram(s["speed"], SPEED_BINS)} for name, s in stats.items()}
    rows = []
    for name, s in stats.items():
        rows.append({
            "dataset": f"{name} (in-domain)" if name == source else name,
            "n": int(len(s["heading"])),
            "heading_overlap": overlap(hists[name]["heading"], hists[source]["heading"]),
            "speed_overlap": overlap(hists[name]["speed"], hists[source]["speed"]),
            "turn_share": f"{100 * float(np.mean(s['heading'] >= 45.0)) if len(s['heading']) else 0:.0f} %",
            "curve_share": f"{100 * float(np.mean(s['heading'] >= 10.0)) if len(s['heading']) else 0:.0f} %",
            "mean_speed": float(np.mean(s["speed"])) if len(s["speed"]) else float("nan"),
        })
    return rows, hists


OVERLAP_COLUMNS = [
    ("dataset", "test set"), ("n", "samples"), ("heading_overlap", "heading-change overlap"),
    ("speed_overlap", "speed overlap"), ("curve_share", "futures turning > 10°"),
    ("turn_share", "futures turning > 45°"), ("mean_speed", "mean speed at t_H (m/s)"),
]
