"""Figures of the experiments: loss curves, zero-shot bar charts per city, ablation, k / lambda sensitivity,
latency, and the qualitative prediction-on-map figure in the spirit of the paper's Fig. 3.

Every function draws into a new figure, saves it to ``path`` (PNG) when given, closes it and returns the path
(or the figure). The axes are meant to be read, not to impress: value axes start at 0 m (or 0 ms), numbers are
plain (no offset notation), error bars and noise bands appear only where there are several seeds to measure a
spread, legends sit outside the data, cities keep the order of the tables, grids have no empty panels and
epochs are ticked at whole numbers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from pcm_lite.data.batch import AGENT_FEATURES, MAP_FEATURES
from pcm_lite.data.dataset import collate
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.evaluate import make_baseline
from pcm_lite.model.checkpoint import load_checkpoint

METHOD_COLORS = {
    "PCM-lite": "tab:red",
    "Wayformer-lite": "tab:blue",
    "CTRV": "tab:orange",
    "Constant velocity": "tab:gray",
}

#: the four rows of Table III by variant: a readable label and a colour
ABLATION_LABELS = {
    "wayformer": ("neither\n(Wayformer-lite)", "tab:blue"),
    "pcm_no_dis": ("CausalODE only\n(pcm_no_dis)", "tab:purple"),
    "pcm_no_ode": ("disentangled only\n(pcm_no_ode)", "tab:green"),
    "pcm": ("both\n(PCM-lite)", "tab:red"),
}


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        try:
            matplotlib.use("Agg")
        except Exception:  # pragma: no cover - an interactive backend already in use
            pass
    import matplotlib.pyplot as plt

    return plt


def _finish(fig, path):
    if path is None:
        return fig
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path


def _m(v):
    return float(v[0] if isinstance(v, (tuple, list)) else v)


def _s(v):
    s = float(v[1]) if isinstance(v, (tuple, list)) and len(v) > 1 else 0.0
    return s if math.isfinite(s) else 0.0


def _plain(ax, axis: str = "y") -> None:
    """Plain tick labels: no ``+1.0174e1`` offset and no scientific notation on a linear axis."""
    if ax.get_yscale() == "linear" or axis == "x":
        ax.ticklabel_format(axis=axis, style="plain", useOffset=False)


def _from_zero(ax, values: Sequence[float], headroom: float = 1.15) -> None:
    """Put the value axis on [0, max * headroom]: a difference is drawn against the whole value."""
    finite = [v for v in values if math.isfinite(v)]
    top = max(finite) * headroom if finite and max(finite) > 0 else 1.0
    ax.set_ylim(0.0, top)
    _plain(ax)


def _seed_note(n_seeds: int) -> str:
    return (f"error bars: ± std over {n_seeds} seeds" if n_seeds > 1
            else "1 seed: no spread measured, so no error bars")


def _outside_legend(ax, **kw) -> None:
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False, fontsize=8, **kw)


def plot_loss_curves(histories: dict[str, list[dict]], path=None):
    """Training loss and validation minFDE6 per epoch, one line per model (``history`` of :func:`train`).

    Epochs are ticked at whole numbers; minFDE6 is drawn from 0 m; the legend sits right of the panels.
    """
    from matplotlib.ticker import MaxNLocator

    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.2))
    fde = []
    for name, hist in histories.items():
        ep = [h["epoch"] for h in hist]
        c = METHOD_COLORS.get(name)
        axes[0].plot(ep, [h.get("train_loss", np.nan) for h in hist], marker="o", label=name, color=c)
        vals = [h.get("val_minFDE6", np.nan) for h in hist]
        axes[1].plot(ep, vals, marker="o", label=name, color=c)
        fde += [float(v) for v in vals if v is not None]
    axes[0].set(xlabel="epoch", ylabel="training loss (Eq. 7, symlog)", title="training loss")
    axes[0].set_yscale("symlog", linthresh=10.0)  # the GMM NLL goes negative once sigma shrinks
    axes[1].set(xlabel="epoch", ylabel="minFDE6 (m)", title="validation minFDE6 (source city)")
    _from_zero(axes[1], fde or [1.0])
    for ax in axes:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    _outside_legend(axes[1])
    fig.tight_layout()
    return _finish(fig, path)


def plot_city_bars(
    summary: dict, source: str, path=None, metric: str = "minFDE6", cities: Sequence[str] | None = None
):
    """Grouped bars: ``metric`` per test city for every method (± std over seeds where there are several).

    ``cities``: the order of the groups (default: the order of ``summary``, which is the tables' order); the
    source city is labelled in-domain where it stands. The legend sits right of the axes.
    """
    plt = _plt()
    methods = list(summary)
    first = next(iter(summary.values()))
    cities = list(cities) if cities is not None else list(first["cities"])
    n_seeds = max(len(s.get("seeds", [])) for s in summary.values())
    fig, ax = plt.subplots(figsize=(2.0 + 1.6 * len(cities), 3.4))
    w = 0.8 / max(1, len(methods))
    x = np.arange(len(cities))
    tops = []
    for j, name in enumerate(methods):
        vals = [summary[name]["cities"][c][metric] for c in cities]
        xs = x + (j - (len(methods) - 1) / 2) * w
        means, stds = [_m(v) for v in vals], [_s(v) for v in vals]
        ax.bar(xs, means, w, label=name, color=METHOD_COLORS.get(name))
        spread = [i for i, s in enumerate(stds) if s > 0]
        if spread:  # only where seeds give a spread (learned models with several seeds)
            ax.errorbar(xs[spread], [means[i] for i in spread], yerr=[stds[i] for i in spread], fmt="none",
                        ecolor="k", elinewidth=1.0, capsize=3)
        tops += [m + s for m, s in zip(means, stds)]
    ax.set_xticks(x, [f"{c}\n(in-domain)" if c == source else c for c in cities])
    ax.set(ylabel=f"{metric} (m)", title=f"Zero-shot: trained on {source} ({_seed_note(n_seeds)})")
    ax.title.set_fontsize(10)
    _from_zero(ax, tops)
    _outside_legend(ax)
    fig.tight_layout()
    return _finish(fig, path)


def plot_ablation(rows: list[dict], path=None, metric: str = "minFDE6"):
    """Bars of ``metric`` for the four rows of Table III (± std over seeds where there are several)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    labels, colors = [], []
    for r in rows:
        lab, col = ABLATION_LABELS.get(str(r.get("variant", "")), (f"(a){r['a']} (b){r['b']}", "tab:gray"))
        labels.append(lab)
        colors.append(col)
    means, stds = [_m(r[metric]) for r in rows], [_s(r[metric]) for r in rows]
    ax.bar(labels, means, color=colors)
    spread = [i for i, s in enumerate(stds) if s > 0]
    if spread:
        ax.errorbar(spread, [means[i] for i in spread], yerr=[stds[i] for i in spread], fmt="none",
                    ecolor="k", capsize=3)
    ax.set(ylabel=f"unseen {metric} (m)",
           title="Ablation: (a) disentangled encoder, (b) CausalODE decoder\n"
           + ("error bars: ± std over seeds" if spread else _seed_note(1)))
    ax.title.set_fontsize(10)
    ax.tick_params(axis="x", labelsize=8)
    _from_zero(ax, [m + s for m, s in zip(means, stds)])
    fig.tight_layout()
    return _finish(fig, path)


def plot_sweep(rows: list[dict], param: str, path=None, noise: dict | None = None):
    """minADE6 and minFDE6 (unseen-set mean) against the swept ``param`` (k: Table IV, lambda: Fig. 4).

    The value axes start at 0 m, so a change is drawn against the whole error; a grid spanning two decades or
    more (lambda 0, 0.01 ... 100) is drawn on a symmetric log axis, so that its small values stay apart.
    Where the sweep has several seeds, a band shows ± std per point. ``noise``: ``{metric: (mean, std,
    n_seeds)}`` of the default model (the zero-shot PCM-lite over its seeds) draws that seed-to-seed spread as
    a grey band around its mean, the yardstick a sweep's differences have to beat; without it the figure says
    that no spread was measured.
    """
    plt = _plt()
    label = "λ" if param == "lambda" else param
    xs = [float(r[param]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9.5, 3.2))
    noted = None
    for ax, metric in zip(axes, ("minADE6", "minFDE6")):
        means = np.array([_m(r[metric]) for r in rows])
        stds = np.array([_s(r[metric]) for r in rows])
        tops = list(means + stds)
        band = (noise or {}).get(metric)
        if band is not None and band[1] > 0:
            m0, s0, n0 = band
            ax.axhspan(m0 - s0, m0 + s0, color="0.85", zorder=0,
                       label=f"PCM-lite seed spread (± std, {n0} seeds)")
            tops.append(m0 + s0)
            noted = f"grey: ± 1 std of PCM-lite over {n0} seeds"
        if (stds > 0).any():
            ax.fill_between(xs, means - stds, means + stds, color="tab:red", alpha=0.2, lw=0,
                            label="± std over the sweep's seeds")
            noted = noted or "band: ± std over the sweep's seeds"
        ax.plot(xs, means, marker="o", color="tab:red", label="unseen-set mean")
        ax.set(xlabel=label, ylabel=f"unseen {metric} (m)")
        positive = [x for x in xs if x > 0]
        if positive and max(positive) / min(positive) >= 100:  # a log-scale grid: symlog keeps 0 on the axis
            ax.set_xscale("symlog", linthresh=min(positive))
            ax.set(xlabel=f"{label} (symmetric log scale)")
        ax.set_xticks(xs)
        ax.set_xticklabels([f"{x:g}" for x in xs])
        _from_zero(ax, tops)
    _outside_legend(axes[1])
    fig.suptitle(f"Sensitivity to {label} ({noted or '1 seed per point: seed noise not measured'})",
                 fontsize=10)
    fig.tight_layout()
    return _finish(fig, path)


def plot_latency(rows: list[dict], path=None, note: str = ""):
    """Horizontal bars of the batch-1 latency (ms) of every model (Table V), each labelled with its value.

    ``note`` (e.g. the machine's load while timing) is added to the title.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.0, 0.6 + 0.45 * len(rows)))
    bars = ax.barh(
        [r["method"] for r in rows],
        [float(r["ms"]) for r in rows],
        color=[METHOD_COLORS.get(r["method"], "tab:green") for r in rows],
    )
    ax.bar_label(bars, fmt="%.1f", padding=2, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, max(float(r["ms"]) for r in rows) * 1.15 if rows else 1.0)
    _plain(ax, "x")
    ax.set(xlabel="median latency (ms, batch 1, CPU)",
           title="Inference latency" + (f"\n{note}" if note else ""))
    ax.title.set_fontsize(10)
    fig.tight_layout()
    return _finish(fig, path)


_MX, _MY = MAP_FEATURES.index("x"), MAP_FEATURES.index("y")
_AX, _AY = AGENT_FEATURES.index("x"), AGENT_FEATURES.index("y")


def _map_style(feats: np.ndarray) -> dict:
    types = feats[MAP_FEATURES.index("is_lane") :]
    t = (
        MAP_FEATURES[MAP_FEATURES.index("is_lane") + int(np.argmax(types))][3:]
        if types.max() > 0
        else "other"
    )
    return {
        "lane": dict(color="0.7", lw=0.8, ls="--"),
        "road_edge": dict(color="0.25", lw=1.2),
        "line_yellow": dict(color="gold", lw=0.8),
        "line_white": dict(color="0.55", lw=0.6),
        "crosswalk": dict(color="0.6", lw=2.0, alpha=0.5),
    }.get(t, dict(color="0.85", lw=0.6))


def grid_shape(n: int, max_cols: int = 4) -> tuple[int, int]:
    """``(rows, cols)`` for ``n`` panels: a full grid when one exists (4 -> 2 x 2, 6 -> 2 x 3), else the
    squarest grid with the fewest empty cells (5 -> 2 x 3: the spare cell holds the legend)."""
    if n <= max_cols:
        full = [c for c in range(1, n + 1) if n % c == 0 and n // c <= c]
        c = min(full, key=lambda c: (c - n // c, -c))
        return n // c, c
    rows = lambda c: math.ceil(n / c)
    best = min(range(2, max_cols + 1), key=lambda c: (rows(c) * c - n, abs(c - rows(c)), -c))
    return math.ceil(n / best), best


def plot_predictions(batch, preds: dict[str, dict], path=None, ncols: int | None = None,
                     all_modes: bool = False):
    """Fig. 3 in the agent frame: per sample, the map polylines, neighbours, the target's history, the ground
    truth and each method's best mode (the one with the smallest final displacement error).

    ``preds``: ``{method name: model output dict with 'traj' (B, m, 60, >=2) and 'logits' (B, m)}``. The grid
    has one panel per sample (:func:`grid_shape`, or ``ncols`` columns); the legend takes a spare cell or sits
    below the grid. ``all_modes``: also every other mode, thin, its opacity its probability, the probability
    written at its end where it is at least 10 %.
    """
    plt = _plt()
    B = len(batch)
    nrows, ncols = (math.ceil(B / ncols), ncols) if ncols else grid_shape(B)
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.2 * ncols, 4.2 * nrows), squeeze=False)
    mp, mm = batch.map.numpy(), batch.map_mask.numpy().astype(bool)  # (B, P, L, F), (B, P, L)
    ag, am = batch.agents.numpy(), batch.agents_mask.numpy().astype(bool)  # (B, A, T_h, F), (B, A, T_h)
    tgt, tm = batch.target.numpy(), batch.target_mask.numpy().astype(bool)  # (B, T, 2), (B, T)
    handles: dict[str, object] = {}
    for i in range(B):
        ax = axes[i // ncols][i % ncols]
        for p in range(mp.shape[1]):
            if mm[i, p].sum() >= 2:
                ax.plot(mp[i, p, mm[i, p], _MX], mp[i, p, mm[i, p], _MY], zorder=1,
                        **_map_style(mp[i, p, mm[i, p]][0]))
        for a in range(1, ag.shape[1]):
            if am[i, a].any():
                last = np.nonzero(am[i, a])[0][-1]
                ax.plot(ag[i, a, am[i, a], _AX], ag[i, a, am[i, a], _AY], color="0.5", lw=0.8, zorder=2)
                handles.setdefault("other agents (history, now)", ax.scatter(
                    ag[i, a, last, _AX], ag[i, a, last, _AY], s=14, marker="s", color="0.4", zorder=2))
        (h,) = ax.plot(ag[i, 0, am[i, 0], _AX], ag[i, 0, am[i, 0], _AY], color="k", lw=2, zorder=3)
        handles.setdefault("history", h)
        g = tgt[i, tm[i]]  # (T_valid, 2)
        (h,) = ax.plot(g[:, 0], g[:, 1], color="tab:green", lw=2.5, zorder=4)
        handles.setdefault("ground truth", h)
        pts = [g, ag[i, 0, am[i, 0], :2]]
        last_t = int(np.nonzero(tm[i])[0][-1]) if tm[i].any() else -1
        for name, out in preds.items():
            traj = out["traj"][i, ..., :2].detach().numpy()  # (m, T, 2)
            j = int(np.argmin(np.linalg.norm(traj[:, last_t] - tgt[i, last_t], axis=-1)))
            color = METHOD_COLORS.get(name)
            (h,) = ax.plot(traj[j, :, 0], traj[j, :, 1], lw=1.8, zorder=5, color=color)
            color = h.get_color()
            handles.setdefault(f"{name} (best of {traj.shape[0]} modes)", h)
            pts.append(traj[j])
            if all_modes and "logits" in out:
                prob = torch.softmax(out["logits"][i].detach().float(), -1).numpy()  # (m,)
                for k in range(traj.shape[0]):
                    alpha = 0.2 + 0.8 * float(prob[k] / max(prob.max(), 1e-9))
                    ax.plot(traj[k, :, 0], traj[k, :, 1], lw=0.9, zorder=4.5, color=color, alpha=alpha)
                    if prob[k] >= 0.1:
                        ax.annotate(f"{100 * prob[k]:.0f}%", traj[k, -1], fontsize=6, color=color,
                                    xytext=(2, 2), textcoords="offset points", zorder=6)
                pts.append(traj.reshape(-1, 2))
        allp = np.concatenate(pts)
        lo, hi = allp.min(0), allp.max(0)
        c, r = (lo + hi) / 2, max(float((hi - lo).max()) / 2 + 8.0, 15.0)
        ax.set_xlim(c[0] - r, c[0] + r)
        ax.set_ylim(c[1] - r, c[1] + r)
        ax.set_aspect("equal")
        meta = batch.meta[i] if batch.meta else {}
        where = f"{meta.get('city', '')}: {meta.get('scenario_id', '')}"
        ax.set_title(f"{where}, agent {meta.get('track_id', '')}", fontsize=8)
        ax.tick_params(labelsize=7)
    spare = [axes[k // ncols][k % ncols] for k in range(B, nrows * ncols)]
    for ax in spare:
        ax.axis("off")
    fig.suptitle("Unseen test sets: " + ("every mode (opacity and label: its probability; bold: the best)"
                                         if all_modes else "best of the modes") +
                 " vs ground truth (target frame, metres)")
    fig.tight_layout()
    if spare:
        spare[0].legend(list(handles.values()), list(handles), loc="center", fontsize=8, frameon=False)
    else:
        fig.legend(list(handles.values()), list(handles), loc="upper center", bbox_to_anchor=(0.5, 0.0),
                   ncol=min(3, len(handles)), fontsize=8, frameon=False)
    return _finish(fig, path)


def _pick_scenes(test_sets: dict[str, Path], cfg, n_scenes: int) -> list[dict]:
    """Per city, the samples with a full future that turn the most (one per scenario); then round-robin over
    the cities in their order until ``n_scenes``, returned grouped by city."""
    ranked: dict[str, list] = {}
    for city, folder in test_sets.items():
        ds = open_dataset([folder], cfg.features, verbose=False)
        cands = []
        for i in range(len(ds)):
            s = ds[i]
            tgt, msk = np.asarray(s["target"]), np.asarray(s["target_mask"]).astype(bool)  # (T, 2), (T,)
            if msk.sum() < len(msk) * 0.9:
                continue
            cands.append((-abs(float(tgt[msk][-1, 1])), str(s["meta"].get("scenario_id")), i))
        seen, chosen = set(), []
        for _, sid, i in sorted(cands):
            if sid not in seen:
                seen.add(sid)
                chosen.append(ds[i])
        ranked[city] = chosen
    taken = {c: 0 for c in ranked}
    left = n_scenes
    while left > 0 and any(taken[c] < len(ranked[c]) for c in ranked):
        for c in ranked:
            if left > 0 and taken[c] < len(ranked[c]):
                taken[c] += 1
                left -= 1
    return [s for c in ranked for s in ranked[c][: taken[c]]]


def qualitative_figure(
    checkpoints: dict[str, Path], test_sets: dict[str, Path], path: Path, n_scenes: int = 4,
    all_modes: bool = True,
) -> Path:
    """Fig. 3 at laptop scale: the same unseen scenes, the modes of PCM-lite, Wayformer-lite and CTRV (the
    best one, min-FDE, bold; ``all_modes``: every mode, see :func:`plot_predictions`) against the ground
    truth, drawn in the target's frame over the batch's map polylines.

    Scenes are chosen deterministically: per unseen city, the samples whose ground truth turns the most
    (largest lateral end displacement), one per scenario, taken from the cities in turn so that each city
    appears (4 scenes over 3 cities: 2 + 1 + 1).
    """
    loaded = {name: load_checkpoint(p) for name, p in checkpoints.items()}
    cfg = next(iter(loaded.values()))[1]
    picks = _pick_scenes(test_sets, cfg, n_scenes)
    if not picks:
        raise ValueError(f"no test samples with a full future in {sorted(test_sets)}")
    batch = collate(picks)
    preds = {}
    with torch.no_grad():
        for name, (model, _, _) in loaded.items():
            preds[name] = model.eval()(batch)
        preds["CTRV"] = make_baseline("ctrv", cfg.model.num_modes)(batch)
    return plot_predictions(batch, preds, path, all_modes=all_modes)


def plot_overlap(hists: dict[str, dict[str, np.ndarray]], source: str, bins: dict[str, np.ndarray],
                 path=None):
    """Two panels: the share of test futures per |heading change| bin and per speed-at-t_H bin, one step line
    per dataset (the source drawn thick and black), from :func:`pcm_lite.experiments.shift.overlap_rows`."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 3.4))
    panels = (("heading", "|heading change| over the future (°)"), ("speed", "speed at t_H (m/s)"))
    for ax, (key, xlabel) in zip(axes, panels):
        edges = bins[key]
        for name, h in hists.items():
            main = name == source
            ax.step(edges[:-1], h[key], where="post", lw=2.4 if main else 1.1,
                    color="k" if main else None, label=name)
        ax.set(xlabel=xlabel, ylabel="share of test samples")
        _from_zero(ax, [float(h[key].max()) for h in hists.values()])
    axes[0].set_title("Manoeuvres: source vs target test futures", fontsize=10)
    axes[1].set_title("Speeds: source vs target", fontsize=10)
    _outside_legend(axes[1])
    fig.tight_layout()
    return _finish(fig, path)
