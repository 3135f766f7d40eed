"""Statistics and tables of the zero-shot protocol: means and stds over seeds, unseen-city averages, the
manoeuvre split, the headline margins.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pcm_lite.config import Config
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.evaluate import csv_table, evaluate, markdown_table
from pcm_lite.evaluation.metrics import METRIC_LABELS, METRICS

METRIC_COLUMNS = [(k, METRIC_LABELS[k]) for k in METRICS]


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1; 0 for a single value) of finite ``values``."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(float(x))], dtype=float)
    if v.size == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def scene_bootstrap(values: Sequence[float], scenes: Sequence[str], draws: int = 2000,
                    seed: int = 0) -> tuple[float, float, float]:
    """``(mean, lo, hi)``: the mean of per-sample ``values`` and its 95 % interval from resampling whole
    scenes with replacement (samples of one recording are not independent). NaN values are left out; with
    one scene the interval is that scene's mean twice (no spread can be measured)."""
    v = np.asarray(values, dtype=float)
    sc = np.asarray(scenes, dtype=object)
    ok = np.isfinite(v)
    v, sc = v[ok], sc[ok]
    if v.size == 0:
        return float("nan"), float("nan"), float("nan")
    names = sorted(set(sc))
    sums = np.array([v[sc == n].sum() for n in names])
    counts = np.array([(sc == n).sum() for n in names], dtype=float)
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(names), size=(draws, len(names)))  # (draws, scenes)
    boot = sums[pick].sum(-1) / counts[pick].sum(-1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return float(v.mean()), float(lo), float(hi)


def unseen_mean(per_city: dict[str, dict], source: str, metric: str) -> float:
    """Equal-weight mean over the unseen cities (every city except ``source``) of one metric (NaN where a
    city lacks it)."""
    vals = [row.get(metric, math.nan) for c, row in per_city.items() if c != source]
    return float(np.mean(vals)) if vals else float("nan")


def summarize_method(per_seed: dict[int, dict[str, dict]], source: str) -> dict:
    """Seeds -> cities -> metrics into ``{'unseen': {m: (mean, std)}, 'in_domain': {...}, 'cities': {c:
    {...}}, 'gap': {m: (mean, std)}}`` (gap = unseen / in-domain - 1, per seed)."""
    seeds = sorted(per_seed)
    cities = list(dict.fromkeys(c for s in seeds for c in per_seed[s]))  # the tables' order, as given
    out = {"unseen": {}, "in_domain": {}, "cities": {c: {} for c in cities}, "gap": {}, "seeds": seeds}
    for m in METRICS:
        un = [unseen_mean(per_seed[s], source, m) for s in seeds]
        ind = [per_seed[s][source].get(m, math.nan) if source in per_seed[s] else math.nan for s in seeds]
        out["unseen"][m] = mean_std(un)
        out["in_domain"][m] = mean_std(ind)
        out["gap"][m] = mean_std(
            [u / i - 1 if i and math.isfinite(i) and i > 0 else float("nan") for u, i in zip(un, ind)]
        )
        for c in cities:
            vals = [per_seed[s][c].get(m, math.nan) for s in seeds if c in per_seed[s]]
            out["cities"][c][m] = mean_std(vals)
    return out


def zero_shot_tables(results: dict[str, dict[int, dict[str, dict]]], source: str) -> dict[str, list[dict]]:
    """Rows of the zero-shot tables from ``results[method][seed][city] = {metric: value}``.

    ``main``: rows = methods, columns = the four metrics averaged over the unseen cities (mean ± std over
    seeds), like the paper's Tables I-II. ``cities``: minFDE6 per city (source marked ``(in-domain)``).
    ``gap``: in-domain vs unseen minFDE6 per method.
    """
    summ = {name: summarize_method(per_seed, source) for name, per_seed in results.items()}
    main, cities, gap = [], [], []
    for name, s in summ.items():
        main.append({"method": name, **s["unseen"], "seeds": len(s["seeds"])})
        row = {"method": name}
        for c, vals in s["cities"].items():
            row[c] = vals["minFDE6"]
        cities.append(row)
        gap.append(
            {
                "method": name,
                "in_domain": s["in_domain"]["minFDE6"],
                "unseen": s["unseen"]["minFDE6"],
                "gap": s["gap"]["minFDE6"],
            }
        )
    return {"main": main, "cities": cities, "gap": gap, "summary": summ}


def relative_margin(better: float, worse: float) -> float:
    """``1 - better / worse`` (0.10 = 10 % below)."""
    return 1.0 - better / worse if worse and math.isfinite(worse) and worse > 0 else float("nan")


def write_table(
    rows: list[dict], columns: list[tuple[str, str]], out_dir: Path, name: str, title: str, note: str = ""
) -> dict[str, Path]:
    """Write ``<name>.md`` (title, table, note) and ``<name>.csv``; return their paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    md = out_dir / f"{name}.md"
    csv = out_dir / f"{name}.csv"
    table = f"### {title}\n\n" + markdown_table(rows, columns)
    md.write_text(table + (f"\n{note}\n" if note else ""))
    csv.write_text(csv_table(rows, columns))
    return {"markdown": md, "csv": csv, "text": table, "note": note}


def count_text(c: dict) -> str:
    """``'train 1031 samples from 100 scenarios, test ...'`` from :func:`warm_cache`'s counts of one city."""
    return ", ".join(f"{split} {v['samples']} samples from {v['scenarios']} scenarios"
                     for split, v in c.items())


#: the project's goals for the full reproduction: PCM-lite's minFDE6 on the all-factors target at most
#: 0.85 x Wayformer-lite's (the paper's nuPlan -> nuScenes margin is 16 %) and 0.8 x constant velocity's
TARGET_VS_WAYFORMER = 0.15
TARGET_VS_CV = 0.20


def headline_numbers(summary: dict, target: str | None = None) -> dict:
    """The headline comparison: PCM-lite's minFDE6 against Wayformer-lite's and constant velocity's, on the
    test set ``target`` (e.g. the all-factors target) or, when ``None``, averaged over the unseen sets.

    ``margin_*`` is :func:`relative_margin` (positive: PCM-lite lower); ``reaches_*`` compares it with
    :data:`TARGET_VS_WAYFORMER` / :data:`TARGET_VS_CV`, which only a full-scale run can meaningfully reach.
    """
    def get(name: str) -> float:
        s = summary.get(name, {})
        where = s.get("cities", {}).get(target, {}) if target is not None else s.get("unseen", {})
        return where.get("minFDE6", (float("nan"),))[0]

    pcm, wf, cv = get("PCM-lite"), get("Wayformer-lite"), get("Constant velocity")
    return {
        "target": target or "unseen mean",
        "pcm_minFDE6": pcm,
        "wayformer_minFDE6": wf,
        "cv_minFDE6": cv,
        "margin_vs_wayformer": relative_margin(pcm, wf),
        "margin_vs_cv": relative_margin(pcm, cv),
        "reaches_wayformer_target": relative_margin(pcm, wf) >= TARGET_VS_WAYFORMER,
        "reaches_cv_target": relative_margin(pcm, cv) >= TARGET_VS_CV,
    }


def heading_change_deg(target: np.ndarray, target_mask: np.ndarray, min_step: float = 0.05) -> np.ndarray:
    """|heading change| (degrees, ``(B,)``) of each future ``target (B, T, 2)`` with ``target_mask (B, T)``.

    The target's frame has heading 0 at t_H, so the change is the direction of the last future displacement
    between two valid steps; a car whose last such step is shorter than ``min_step`` m (stopped), or that has
    none, counts as 0.
    """
    t, m = np.asarray(target, dtype=np.float64), np.asarray(target_mask, dtype=bool)
    d = np.diff(t, axis=1)  # (B, T - 1, 2)
    ok = m[:, 1:] & m[:, :-1]  # (B, T - 1) both ends valid
    T1 = ok.shape[1]
    last = np.where(ok.any(1), T1 - 1 - np.argmax(ok[:, ::-1], axis=1), -1)  # (B,) last valid pair or -1
    seg = d[np.arange(len(d)), last.clip(min=0)]  # (B, 2)
    moving = (last >= 0) & (np.linalg.norm(seg, axis=-1) >= min_step)
    return np.where(moving, np.degrees(np.abs(np.arctan2(seg[:, 1], seg[:, 0]))), 0.0)


def manoeuvre_rows(predictors: dict[str, list], cfg: Config, test_sets: dict[str, Path]) -> list[dict]:
    """minFDE6 per test city and manoeuvre bin (:data:`MANOEUVRE_BINS`): where the zero-shot error lies.

    ``predictors``: ``{method: [predictor, ...]}`` (one per seed; a baseline is a one-element list). Rows
    ``{"city", "manoeuvre", "n", "share", <method>: (mean, std over the list)}``; a bin without samples gets
    ``None`` cells.
    """

    rows = []
    for city, folder in test_sets.items():
        ds = open_dataset([folder], cfg.features, verbose=False)
        if len(ds) == 0:
            continue
        target = np.stack([ds[i]["target"] for i in range(len(ds))])  # (N, T, 2)
        mask = np.stack([ds[i]["target_mask"] for i in range(len(ds))])  # (N, T)
        dh = heading_change_deg(target, mask)  # (N,)
        fde = {
            name: [np.asarray(evaluate(p, [folder], cfg, dataset=ds)["per_sample"]["minFDE6"]) for p in preds]
            for name, preds in predictors.items()
        }  # {method: [(N,) per seed]}
        for label, lo, hi in MANOEUVRE_BINS:
            sel = (dh >= lo) & (dh < hi)
            row = {"city": city, "manoeuvre": label, "n": int(sel.sum()), "share": float(sel.mean())}
            for name, per_seed in fde.items():
                row[name] = mean_std([float(f[sel].mean()) for f in per_seed]) if sel.any() else None
            rows.append(row)
    return rows


#: (label, lower, upper) of the manoeuvre bins: |heading change| in degrees between t_H and the future's end
MANOEUVRE_BINS: tuple[tuple[str, float, float], ...] = (
    ("straight < 10°", 0.0, 10.0),
    ("gentle 10-45°", 10.0, 45.0),
    ("turn > 45°", 45.0, 360.0),
)
