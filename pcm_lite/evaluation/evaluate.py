"""Evaluation: the metrics of :data:`pcm_lite.evaluation.metrics.METRICS` (the four UniTraj ones, off-road
rate, jerk and curvature rate) of any checkpoint or baseline on any ScenarioNet folder.

A *predictor* is anything with ``forward(batch) -> {'traj': (B, m, 60, >=2), 'logits': (B, m)}``: a trained
PCM / Wayformer-lite (evaluated in eval mode, so only the original branch runs -- the intervened branch is
training-only, as in the paper) or a physics baseline (:class:`pcm_lite.physics.baselines.ConstantVelocity`,
:class:`~pcm_lite.physics.baselines.CTRV`). Results are split by city (synthetic data) or dataset (real data)
:func:`pcm_lite.evaluation.metrics.aggregate` (sample-weighted means; group ``"all"`` is always present).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from pcm_lite.config import Config, get_config
from pcm_lite.data.dataset import make_loader
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.metrics import METRIC_LABELS, METRICS, aggregate, compute_metrics
from pcm_lite.evaluation.motion import motion_labels, motion_markdown, motion_table
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.physics import baselines
from pcm_lite.utils import atomic_write_text, set_threads

#: baseline names of ``pcm-lite evaluate --baseline``
BASELINES: tuple[str, ...] = ("cv", "ctrv")


def group_of(meta: dict) -> str:
    """The table group of a sample: its city (synthetic data) or else its dataset (real data)."""
    return str(meta.get("city") or meta.get("dataset") or "unknown")


def make_baseline(name: str, num_modes: int = 6):
    """``'cv'`` -> :class:`~pcm_lite.physics.baselines.ConstantVelocity`, ``'ctrv'`` ->
    :class:`~pcm_lite.physics.baselines.CTRV`."""

    if name == "cv":
        return baselines.ConstantVelocity(num_modes=num_modes)
    if name == "ctrv":
        return baselines.CTRV(num_modes=num_modes)
    raise ValueError(f"unknown baseline {name!r}; choose one of {BASELINES}")


def load_predictor(checkpoint: str | Path | None = None, baseline: str | None = None, preset: str = "lite"):
    """Return ``(predictor, cfg, name)`` for a checkpoint (config from the checkpoint) or a baseline
    (``preset``). A checkpoint that is missing, truncated or holds non-finite weights is refused
    (``FileNotFoundError`` / :class:`pcm_lite.model.checkpoint.CheckpointError`)."""
    if (checkpoint is None) == (baseline is None):
        raise ValueError("give exactly one of checkpoint= or baseline=")
    if checkpoint is not None:  # refuses truncated files and non-finite weights, naming the tensor
        model, cfg, ckpt = load_checkpoint(checkpoint)
        return model, cfg, str(ckpt.get("model_name", Path(checkpoint).stem))
    cfg = get_config(preset)
    return make_baseline(baseline, cfg.model.num_modes), cfg, baseline


@torch.no_grad()
def score_loader(predictor, loader, loss_of: Callable | None = None, keep: Callable | None = None,
                 map_radius: float | None = None):
    """Run ``predictor`` (in eval mode) over ``loader``; return ``(per_sample, metas)``.

    ``per_sample`` maps each metric of :data:`METRICS` to a float array (N,) -- plus ``'nll'`` (the GMM loss
    of the batch, repeated per sample) when ``loss_of(out, batch)`` is given. ``keep(out, batch)`` is called
    on every batch (to collect predictions for figures). ``map_radius`` (``FeatureConfig.map_radius``) lets
    the off-road rate judge points out to the radius the samples were cut with. The predictor's train/eval
    mode is restored afterwards.
    """

    was_training = bool(getattr(predictor, "training", False))
    params = list(predictor.parameters()) if hasattr(predictor, "parameters") else []
    device = params[0].device if params else torch.device("cpu")
    if hasattr(predictor, "eval"):
        predictor.eval()
    cols: dict[str, list[np.ndarray]] = {k: [] for k in METRICS}
    if loss_of is not None:
        cols["nll"] = []
    metas: list[dict] = []
    try:
        for batch in loader:
            if device.type != "cpu":
                batch = batch.to(device)
            out = predictor(batch)
            m = compute_metrics(out["traj"], out["logits"], batch.target, batch.target_mask,
                                map_feats=batch.map, map_mask=batch.map_mask,
                                map_half_width=batch.map_half_width, map_radius=map_radius)
            for k in METRICS:
                cols[k].append(torch.as_tensor(m[k]).detach().double().cpu().numpy().reshape(-1))
            if loss_of is not None:
                cols["nll"].append(np.full(len(batch), float(loss_of(out, batch))))
            speed, path = motion_labels(batch.target.detach().cpu().numpy(),
                                        batch.target_mask.detach().cpu().numpy())  # (B,) each
            v0 = batch.state0[:, 3].detach().double().cpu().numpy()  # (B,) speed at t_H, m/s
            metas.extend(dict(x, motion=str(a), path=str(b), speed=float(v))
                         for x, a, b, v in zip(batch.meta, speed, path, v0))
            if keep is not None:
                keep(out, batch)
    finally:
        if was_training and hasattr(predictor, "train"):
            predictor.train()
    per = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    return per, metas


def evaluate(
    predictor,
    folders,
    cfg: Config | None = None,
    batch_size: int = 64,
    threads: int | None = None,
    dataset=None,
    verbose: bool = False,
) -> dict:
    """The four metrics of ``predictor`` on ``folders`` (ScenarioNet databases), per sample and per
    city/dataset.

    ``cfg.features`` decides how samples are cut (use the checkpoint's config for a trained model). Returns
    ``{'per_sample': {metric: array}, 'meta': [...], 'groups': {group: {metric: float, 'n': int}}, 'n': N,
    'skipped': {reason: count}, 'motion': {class: {metric: float, 'n': int, 'share': float}}}`` -- the
    motion split of :mod:`pcm_lite.evaluation.motion` (each meta also holds its ``motion`` and ``path``
    class and its ``speed`` at t_H in m/s). A ready ``dataset`` may be passed instead of re-reading
    ``folders``; ``verbose`` prints the dataset's one-line report (samples, skips).
    """
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"evaluate: batch_size must be an integer >= 1, got {batch_size!r}")
    if threads is not None:
        set_threads(threads)
    cfg = cfg or get_config("lite")
    if dataset is None:
        folders = [folders] if isinstance(folders, (str, Path)) else list(folders)
        dataset = open_dataset([Path(f) for f in folders], cfg.features, verbose=verbose)
    loader = make_loader(dataset, batch_size=batch_size, shuffle=False)
    per, metas = score_loader(predictor, loader, map_radius=cfg.features.map_radius)
    groups = [group_of(m) for m in metas]
    table = aggregate({k: per[k] for k in METRICS}, groups) if metas else {}
    counts: dict[str, int] = {"all": len(metas)}
    for g in groups:
        counts[g] = counts.get(g, 0) + 1
    for g, row in table.items():
        row = {k: float(v) for k, v in row.items()}
        row["n"] = counts.get(g, 0)
        table[g] = row
    skipped = dict(getattr(dataset, "skipped", {}) or {})
    motion = motion_table(per, [m["motion"] for m in metas], [m["path"] for m in metas])
    return {"per_sample": per, "meta": metas, "groups": table, "n": len(metas), "skipped": skipped,
            "motion": motion}


# ------------------------------------------------------------------------------------------------------------
# tables
# ------------------------------------------------------------------------------------------------------------
def fmt(value, digits: int = 3) -> str:
    """``1.23456`` -> ``'1.235'``; ``(mean, std)`` -> ``'1.235 ± 0.012'``; NaN / None -> ``'–'``."""
    if value is None:
        return "–"
    if isinstance(value, (tuple, list)) and len(value) == 2:
        m, s = value
        if m is None or not math.isfinite(float(m)):
            return "–"
        return f"{float(m):.{digits}f} ± {float(s):.{digits}f}"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.{digits}f}" if math.isfinite(float(value)) else "–"
    return str(value)


def markdown_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]], digits: int = 3) -> str:
    """A GitHub markdown table; ``columns`` = ``[(key, header), ...]``; cells go through :func:`fmt`."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    rule = "| " + " | ".join("---" if i == 0 else "---:" for i in range(len(columns))) + " |"
    body = ["| " + " | ".join(fmt(r.get(k), digits) for k, _ in columns) + " |" for r in rows]
    return "\n".join([head, rule, *body]) + "\n"


def csv_table(rows: Sequence[dict], columns: Sequence[tuple[str, str]]) -> str:
    """The same table as CSV; a ``(mean, std)`` cell becomes two columns ``<key>`` and ``<key>_std``."""

    keys: list[str] = []
    for k, _ in columns:
        keys.append(k)
        if any(isinstance(r.get(k), (tuple, list)) for r in rows):
            keys.append(f"{k}_std")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(keys)
    for r in rows:
        line = []
        for k, _ in columns:
            v = r.get(k)
            if isinstance(v, (tuple, list)):
                line += [_num(v[0]), _num(v[1])]
            else:
                line.append(_num(v))
                if f"{k}_std" in keys:
                    line.append("")
        w.writerow(line)
    return buf.getvalue()


def _num(v):
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.6g}"
    return "" if v is None else v


def metrics_table(groups: dict[str, dict], name: str = "") -> str:
    """Markdown table of one evaluation: rows = groups (cities / datasets, then ``all``), columns =
    metrics."""
    order = sorted(g for g in groups if g != "all") + (["all"] if "all" in groups else [])
    rows = [{"group": g, **groups[g]} for g in order]
    cols = [("group", "city / dataset"), *[(k, METRIC_LABELS[k]) for k in METRICS], ("n", "samples")]
    title = f"**{name}**\n\n" if name else ""
    return title + markdown_table(rows, cols)


def write_evaluation(result: dict, out_dir: str | Path, name: str) -> dict[str, Path]:
    """Write ``<name>.json`` (groups, n, skipped, motion split) and ``<name>.md`` (the tables) to
    ``out_dir``, each atomically; return the paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    js = out_dir / f"{name}.json"
    md = out_dir / f"{name}.md"
    payload = {"name": name, "n": result["n"], "groups": result["groups"],
               "skipped": result.get("skipped", {}), "motion": result.get("motion", {})}
    atomic_write_text(js, json.dumps(payload, indent=2, default=float))
    text = metrics_table(result["groups"], name)
    if result.get("motion"):
        text += "\n" + motion_markdown(result["motion"], name)
    atomic_write_text(md, text)
    return {"json": js, "markdown": md}
