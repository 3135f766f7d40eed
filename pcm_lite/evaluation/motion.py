"""The motion split of an evaluation: how the targets move in their ground-truth future, and each class's
metrics, so that parked cars can neither hide nor dominate a number.

The labels themselves (:func:`motion_labels`: a speed class ``stationary`` / ``slow`` / ``moving`` and a path
class ``straight`` / ``turning`` per sample, from its future ``target`` (T, 2) and ``target_mask`` (T,)) and
their thresholds are defined, once, in :mod:`pcm_lite.data.motion`, which the preprocessing cache uses too.

:func:`motion_table` gives the sample-weighted metrics per class (``n`` and ``share`` of the samples scored);
:func:`motion_markdown` the table that ``pcm-lite evaluate`` prints.
"""

from __future__ import annotations

import math

import numpy as np

from pcm_lite.data.motion import (  # noqa: F401  (re-exported: the classes belong to the split)
    PATH_CLASSES,
    SLOW_MPS,
    SPEED_CLASSES,
    STATIONARY_M,
    TURN_DEG,
    motion_labels,
)
from pcm_lite.evaluation.metrics import METRIC_LABELS, METRICS

#: the columns of :func:`motion_markdown`: the paper's four metrics
PAPER_METRICS: tuple[str, ...] = ("minADE6", "minFDE6", "brier_minFDE", "miss_rate")


def motion_table(per_sample: dict, speed: np.ndarray, path: np.ndarray) -> dict[str, dict]:
    """``{class: {metric: mean, 'n': int, 'share': float}}`` for every speed and path class, then ``all``.

    ``per_sample`` maps metrics to ``(N,)`` arrays; ``speed`` / ``path`` are :func:`motion_labels`. ``n`` and
    ``share`` count every sample of the class; each metric's mean is over the samples where it is finite
    (NaN when there is none, e.g. a class without samples).
    """
    cols = {k: np.asarray(per_sample[k], dtype=np.float64).reshape(-1) for k in METRICS if k in per_sample}
    speed, path = np.asarray(speed, dtype=object), np.asarray(path, dtype=object)
    N = len(speed)
    out: dict[str, dict] = {}
    for name, sel in [*((c, speed == c) for c in SPEED_CLASSES), *((c, path == c) for c in PATH_CLASSES),
                      ("all", np.ones(N, dtype=bool))]:
        row = {}
        for k, v in cols.items():
            use = sel & np.isfinite(v)
            row[k] = float(v[use].mean()) if use.any() else math.nan
        n = int(sel.sum())
        row["n"], row["share"] = n, (n / N if N else math.nan)
        out[name] = row
    return out


def motion_markdown(table: dict[str, dict], name: str = "") -> str:
    """The motion split as a markdown table: class, samples, share, then the four metrics of the paper."""
    metrics = [k for k in PAPER_METRICS if k in METRICS]
    head = "| motion | samples | share | " + " | ".join(METRIC_LABELS[k] for k in metrics) + " |"
    rule = "| --- | ---: | ---: | " + " | ".join("---:" for _ in metrics) + " |"
    lines = [f"**{name}: motion split**\n" if name else "", head, rule]
    for cls, row in table.items():
        label = f"{cls} (moved >= {STATIONARY_M:g} m)" if cls in PATH_CLASSES else cls
        share = f"{100 * row['share']:.0f} %" if math.isfinite(row.get("share", math.nan)) else "–"
        cells = [f"{row[k]:.3f}" if math.isfinite(row.get(k, math.nan)) else "–" for k in metrics]
        lines.append(f"| {label} | {row['n']} | {share} | " + " | ".join(cells) + " |")
    return "\n".join(x for x in lines if x) + "\n"
