"""``pcm-lite reproduce``: every experiment of the paper at laptop scale, in one call.

:func:`reproduce` asks :class:`pcm_lite.experiments.plans.RunRegistry` for every training run the tables need
(identical configurations share one run), runs them, then writes the zero-shot tables (Tables I-II), the
ablation (Table III), the k and lambda sensitivities (Table IV, Fig. 4), the latency table (Table V), the
figures (Fig. 3 in the target frame, bar charts, curves) and ``SUMMARY.md``, which opens with what the
numbers mean: a quick or tiny plan is a smoke run whose numbers compare nothing (:func:`closing_note`). The
machine and its load average are recorded with every wall time. The protocol itself (plans, data, runs,
statistics) lives in :mod:`pcm_lite.experiments.plans`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from pcm_lite import paths
from pcm_lite.bench.latency import time_call
from pcm_lite.config import get_config
from pcm_lite.data.synthetic.domains import SOURCE
from pcm_lite.data.testing import random_batch
from pcm_lite.evaluation.evaluate import fmt, make_baseline
from pcm_lite.experiments import causal
from pcm_lite.experiments import figures as viz_results
from pcm_lite.experiments.figures import qualitative_figure
from pcm_lite.experiments.plans import ABLATION_ROWS, LEARNED, PHYSICS, Plan, prepare_data, prepare_datasets
from pcm_lite.experiments.real import real_tables
from pcm_lite.experiments.runs import RunRegistry, baseline_results, per_seed_results, sweep_rows, warm_cache
from pcm_lite.experiments.shift import (
    HEADING_BINS,
    OVERLAP_COLUMNS,
    SPEED_BINS,
    overlap_rows,
    shift_bite,
    shift_rows,
)
from pcm_lite.experiments.tables import (
    METRIC_COLUMNS,
    TARGET_VS_CV,
    TARGET_VS_WAYFORMER,
    count_text,
    headline_numbers,
    manoeuvre_rows,
    summarize_method,
    write_table,
    zero_shot_tables,
)
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.model.pcm import build_model, count_parameters
from pcm_lite.training.loop import training_threads


def reproduce(
    plan: Plan,
    out_dir: str | Path | None = None,
    jobs: int = 1,
    progress: bool = True,
    figures_dir: str | Path | None = None,
    skip: Sequence[str] = (),
    real: Sequence[str | Path] = (),
) -> dict:
    """Run every experiment of the plan and write tables, figures and ``SUMMARY.md`` to ``out_dir``.

    ``real``: real ScenarioNet folders added as unseen domains (:func:`pcm_lite.experiments.real.real_tables`:
    sim-to-real, real-to-real and motion tables, each with counts and a smoke-check warning).

    ``skip`` may name ``ablation``, ``k``, ``lambda``, ``manoeuvre``, ``latency``, ``figures``. Returns a
    dict of the headline numbers, the wall times and the written files.
    """

    t_start = time.perf_counter()
    load_start = _load()
    out_dir = Path(out_dir) if out_dir is not None else paths.results_dir()
    fig_dir = Path(figures_dir) if figures_dir is not None else out_dir / "figures"
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_dir.mkdir(parents=True, exist_ok=True)

    # one thread unless told otherwise (see training_threads: two are slower for these small models)
    training_threads(plan.threads)
    walls: dict[str, float] = {}

    t = time.perf_counter()
    workdir = out_dir / "_data" if plan.name == "tiny" else None
    if plan.data == "folders":  # the user's own databases replace the generated datasets
        data = prepare_data(plan, workdir)
        source = plan.source or next(iter(data))
    else:
        data = prepare_datasets(plan, workdir, jobs=jobs)
        source = SOURCE.name
    if source not in data:
        raise ValueError(f"source {source!r} has no data; datasets: {sorted(data)}")
    walls["data"] = time.perf_counter() - t
    counts = warm_cache(plan, data)  # featurise once in this process (workers then read the cache)
    walls["features"] = time.perf_counter() - t - walls["data"]

    reg = RunRegistry(plan, data, source, out_dir, jobs=jobs, progress=progress)
    zs_keys = {name: {s: reg.request(v, s) for s in plan.seeds} for name, v in LEARNED.items()}
    abl_keys = (
        {}
        if "ablation" in skip
        else {v: {s: reg.request(v, s) for s in plan.ablation_seeds} for _, _, v in ABLATION_ROWS}
    )
    k_keys = (
        {}
        if "k" in skip
        else {k: {s: reg.request("pcm", s, k=k) for s in plan.sweep_seeds} for k in plan.k_values}
    )
    lam_keys = (
        {}
        if "lambda" in skip
        else {
            lam: {s: reg.request("pcm", s, lambda_do=lam) for s in plan.sweep_seeds}
            for lam in plan.lambda_values
        }
    )
    n_requests = sum(len(v) for d in (zs_keys, abl_keys, k_keys, lam_keys) for v in d.values())
    if progress:
        for city, c in counts.items():
            print(f"  {city}: {count_text(c)}", flush=True)
        print(
            f"reproduce [{plan.label()}]: source {source}, {len(data)} test sets, {len(reg.specs)} distinct "
            f"training runs for {n_requests} table cells (shared where the config is identical)",
            flush=True,
        )
    t = time.perf_counter()
    reg.run_all()
    walls["training+evaluation"] = time.perf_counter() - t

    t = time.perf_counter()
    results = {name: per_seed_results(reg, keys) for name, keys in zs_keys.items()}
    results.update(baseline_results(plan, data, plan.seeds))
    walls["baselines"] = time.perf_counter() - t
    written: dict[str, dict] = {}
    unseen = [c for c in data if c != source]
    quick_note = (
        ""
        if plan.name == "full"
        else (
            f"**{plan.name.upper()} RUN** ({plan.label()}): a smoke run, far too little training for these "
            "numbers to compare the methods; `pcm-lite reproduce` makes the comparison."
        )
    )
    tabs = zero_shot_tables(results, source)
    targets = [c for c in data if c != source]
    headline_target = "all" if "all" in targets else None
    written["zero_shot"] = write_table(
        tabs["main"],
        [("method", "Method"), *METRIC_COLUMNS, ("seeds", "seeds")],
        out_dir,
        "zero_shot",
        f"Zero-shot: trained on {source}, mean over the unseen datasets ({', '.join(targets)}) -- mean ± std "
        f"over seeds {plan.seeds}",
        quick_note,
    )
    if headline_target:
        rows = [{"method": name, **s["cities"][headline_target], "seeds": len(s["seeds"])}
                for name, s in tabs["summary"].items()]
        written["zero_shot_all"] = write_table(
            rows, [("method", "Method"), *METRIC_COLUMNS, ("seeds", "seeds")], out_dir, "zero_shot_all",
            f"Zero-shot on the target that shifts every factor ({headline_target}): trained on {source}, "
            f"mean ± std over seeds {plan.seeds}",
            quick_note,
        )
    city_cols = [("method", "Method")] + [(c, f"{c}{' (in-domain)' if c == source else ''}") for c in data]
    written["zero_shot_cities"] = write_table(
        tabs["cities"],
        city_cols,
        out_dir,
        "zero_shot_cities",
        f"minFDE6 per test set (trained on {source}): one target per factor",
        quick_note,
    )
    shift = shift_rows(results, source, targets)
    bite = shift_bite(shift, headline_target) if headline_target else float("nan")
    written["shift"] = write_table(
        shift, [("method", "Method"), *[(c, c) for c in targets]], out_dir, "shift",
        f"Does the shift bite? minFDE6 on each target / in-domain minFDE6 ({source}), mean ± std over seeds",
        (f"Wayformer-lite's ratio on '{headline_target}' is {fmt(bite, 2)} x constant velocity's: a purely "
         "data-driven model loses this much more from source to target than a model that learns nothing."
         if headline_target else ""),
    )
    tests = {c: d["test"] for c, d in data.items()}
    overlap, hists = overlap_rows(tests, source, plan.base_config().features)
    written["overlap"] = write_table(
        overlap, OVERLAP_COLUMNS, out_dir, "overlap",
        f"Are the targets' manoeuvres covered by the source's? Test futures against {source}'s "
        "(overlap = sum over bins of min(share, source share); 1 = the same distribution)",
    )
    viz_results.plot_overlap(hists, source, {"heading": HEADING_BINS, "speed": SPEED_BINS},
                             fig_dir / "overlap.png")
    headline = headline_numbers(tabs["summary"], target=headline_target)
    headline["shift_bite"] = bite
    headline["heading_overlap_min"] = min((r["heading_overlap"] for r in overlap), default=float("nan"))
    viz_results.plot_city_bars(tabs["summary"], source, fig_dir / "zero_shot_cities.png", cities=list(data))
    viz_results.plot_loss_curves(
        {name: reg.get(keys[min(keys)])["history"] for name, keys in zs_keys.items()},
        fig_dir / "loss_curves.png",
    )

    if abl_keys:
        rows = []
        for dis, ode, v in ABLATION_ROWS:
            s = summarize_method(per_seed_results(reg, abl_keys[v]), source)
            rows.append({"a": "✓" if dis else "×", "b": "✓" if ode else "×", "variant": v, **s["unseen"]})
        written["ablation"] = write_table(
            rows,
            [
                ("a", "(a) disentangled encoder"),
                ("b", "(b) CausalODE decoder"),
                ("variant", "variant"),
                *METRIC_COLUMNS,
            ],
            out_dir,
            "ablation",
            f"Ablation (Table III): trained on {source}, unseen-set mean over seeds {plan.ablation_seeds}",
            quick_note,
        )
        viz_results.plot_ablation(rows, fig_dir / "ablation.png")
    if "probes" not in skip and plan.data != "folders":
        t_probe = time.perf_counter()
        written.update(_causal_tables(plan, reg, zs_keys, abl_keys, lam_keys, data, out_dir, quick_note))
        walls["spurious test and probes"] = time.perf_counter() - t_probe
    sweeps = (
        ("k", "k", plan.k_values, k_keys, "k_sensitivity", "Domain-invariant fraction k (Table IV)"),
        ("lambda", "λ", plan.lambda_values, lam_keys, "lambda_sensitivity", "Weight λ of L_do (Fig. 4)"),
    )
    for param, label, values, sweep_keys, stem, title in sweeps:
        if not sweep_keys:
            continue
        rows = sweep_rows(reg, param, values, sweep_keys, source)
        written[stem] = write_table(
            rows,
            [(param, label), *METRIC_COLUMNS],
            out_dir,
            stem,
            f"{title}: unseen-set mean, seeds {plan.sweep_seeds}",
            quick_note,
        )
        viz_results.plot_sweep(rows, param, fig_dir / f"{stem}.png", noise=seed_noise(tabs["summary"]))
    walls["tables"] = time.perf_counter() - t - walls["baselines"]

    n_extra = 0  # training runs of the extrapolation test
    if plan.extrapolation_seeds and plan.data != "folders" and "extrapolation" not in skip:
        t = time.perf_counter()
        extra = extrapolation_tables(plan, out_dir, jobs, progress, quick_note)
        n_extra = extra.pop("_runs")
        written.update(extra)
        walls["extrapolation"] = time.perf_counter() - t

    if real:  # real folders as unseen domains of every zero-shot model and baseline
        t = time.perf_counter()
        written.update(real_tables(plan, reg, zs_keys, real, out_dir, quick_note, progress=progress,
                                   abl_keys=abl_keys))
        walls["real data"] = time.perf_counter() - t

    if "manoeuvre" not in skip:  # where the zero-shot error lies: minFDE6 by city and manoeuvre
        t = time.perf_counter()
        written["manoeuvre"] = manoeuvre_table(plan, data, reg, zs_keys, source, out_dir, quick_note)
        walls["manoeuvre table"] = time.perf_counter() - t

    if "latency" not in skip:
        t = time.perf_counter()
        written["latency"] = latency_table(plan, out_dir, fig_dir)
        walls["latency"] = time.perf_counter() - t

    if "figures" not in skip:
        t = time.perf_counter()
        ckpts = {
            "PCM-lite": Path(reg.get(zs_keys["PCM-lite"][min(plan.seeds)])["run_dir"]) / "best.pt",
            "Wayformer-lite": Path(reg.get(zs_keys["Wayformer-lite"][min(plan.seeds)])["run_dir"])
            / "best.pt",
        }
        qualitative_figure(
            ckpts,
            {c: data[c]["test"] for c in unseen},
            fig_dir / "qualitative.png",
            n_scenes=plan.figure_scenes,
        )
        walls["qualitative figure"] = time.perf_counter() - t

    walls["total"] = time.perf_counter() - t_start
    machine = machine_info(load_start)
    closing = closing_note(plan, headline, walls, len(reg.specs) + n_extra, out_dir / "SUMMARY.md")
    summary = write_summary(plan, source, data, reg, written, headline, walls, out_dir, fig_dir, counts,
                            closing=closing, machine=machine)
    return {
        "closing": closing,
        "machine": machine,
        "headline": headline,
        "walls": walls,
        "files": {k: v["markdown"] for k, v in written.items()},
        "summary": summary,
        "source": source,
        "runs": len(reg.specs) + n_extra,
        "tables": tabs,
    }


def extrapolation_tables(plan: Plan, out_dir: Path, jobs: int = 1, progress: bool = True,
                         note: str = "") -> dict[str, dict]:
    """The secondary stress test: PCM-lite and Wayformer-lite trained on one city (``plan.source``, default
    ``gridtown``) and tested on the other cities, over ``plan.extrapolation_seeds``. It asks for curves and
    turns the source never shows (extrapolation), not for a dataset shift. Returns :func:`write_table`'s
    dicts and, under ``"_runs"``, the number of training runs it needed.
    """
    data = prepare_data(plan, out_dir / "_data" if plan.name == "tiny" else None)
    source = plan.source or next(iter(data))
    warm_cache(plan, data)
    reg = RunRegistry(plan, data, source, out_dir, jobs=jobs, progress=progress)
    keys = {name: {s: reg.request(v, s) for s in plan.extrapolation_seeds} for name, v in LEARNED.items()}
    reg.run_all()
    results = {name: per_seed_results(reg, k) for name, k in keys.items()}
    results.update(baseline_results(plan, data, plan.extrapolation_seeds))
    tabs = zero_shot_tables(results, source)
    unseen = [c for c in data if c != source]
    cols = [("method", "Method")] + [(c, f"{c}{' (in-domain)' if c == source else ''}") for c in data]
    return {
        "_runs": len(reg.specs),
        "extrapolation": write_table(
            tabs["main"], [("method", "Method"), *METRIC_COLUMNS, ("seeds", "seeds")], out_dir,
            "extrapolation",
            f"Extrapolation stress test: trained on the city {source} alone, mean over the cities "
            f"{', '.join(unseen)} (seeds {plan.extrapolation_seeds})", note,
        ),
        "extrapolation_cities": write_table(
            tabs["cities"], cols, out_dir, "extrapolation_cities",
            f"Extrapolation stress test: minFDE6 per city (trained on {source})", note,
        ),
    }


def manoeuvre_table(
    plan: Plan, data: dict, reg, zs_keys: dict, source: str, out_dir: Path, note: str = ""
) -> dict:
    """minFDE6 per test city and manoeuvre (straight / gentle / turn) of the zero-shot models (every seed)
    and the physics baselines; :func:`pcm_lite.experiments.plans.manoeuvre_rows`. Returns
    :func:`write_table`'s
    dict."""

    cfg = plan.base_config()
    preds = {
        name: [load_checkpoint(Path(reg.get(k)["run_dir"]) / "best.pt")[0] for k in keys.values()]
        for name, keys in zs_keys.items()
    }
    preds.update({name: [make_baseline(b, cfg.model.num_modes)] for name, b in PHYSICS.items()})
    rows = manoeuvre_rows(preds, cfg, {c: d["test"] for c, d in data.items()})
    for r in rows:
        r["city"] = f"{r['city']} (in-domain)" if r["city"] == source else r["city"]
        r["share"] = f"{100 * r['share']:.0f} %"
    cols = [("city", "test city"), ("manoeuvre", "future heading change"), ("n", "samples"),
            ("share", "share"), *[(name, name) for name in preds]]
    return write_table(
        rows, cols, out_dir, "manoeuvre",
        f"minFDE6 by manoeuvre (trained on {source}; learned models: mean ± std over seeds {plan.seeds})",
        note,
    )


def latency_table(plan: Plan, out_dir: Path, fig_dir: Path) -> dict:
    """Table V (markdown + CSV) and its figure; needs no trained model. Returns :func:`write_table`'s dict."""

    load = _load()
    rows = latency_rows(plan)
    load = max(load, _load())
    cols = [("method", "Method"), ("ms", "median (ms, batch 1)"), ("p90", "p90 (ms)"),
            ("params", "parameters")]
    where = (f"{os.cpu_count()} CPU cores ({platform.processor() or platform.machine()}), "
             f"{_threads()} torch thread(s), load average {load:.1f}")
    out = write_table(
        rows, cols, Path(out_dir), "latency",
        f"Inference latency (Table V), batch 1, {where}",
        "Median of repeated forward passes of the original branch in eval mode (pcm_lite.bench.latency). "
        "Timed at the load average above (1-minute, the larger of before and after): other work on the "
        "same cores makes every row slower, so compare rows of one table, not tables of two machines.",
    )
    viz_results.plot_latency(rows, Path(fig_dir) / "latency.png", note=where)
    return out


def _threads() -> int:
    return torch.get_num_threads()


def _load() -> float:
    """The 1-minute load average (0 where the platform has none)."""
    try:
        return float(os.getloadavg()[0])
    except (AttributeError, OSError):  # pragma: no cover - Windows
        return 0.0


def machine_info(load_start: float | None = None) -> dict:
    """Where the wall times were measured: platform, cores, torch, and the load average at start and end."""
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu_cores": os.cpu_count(),
        "load_start": round(load_start if load_start is not None else _load(), 2),
        "load_end": round(_load(), 2),
    }


def seed_noise(summary: dict, method: str = "PCM-lite") -> dict | None:
    """``{metric: (mean, std, n_seeds)}`` of ``method``'s unseen-city mean over its seeds (the yardstick of a
    sweep's differences), or ``None`` with fewer than two seeds."""
    s = summary.get(method)
    if not s or len(s.get("seeds", [])) < 2:
        return None
    return {m: (v[0], v[1], len(s["seeds"])) for m, v in s["unseen"].items()}


def _below(margin: float) -> str:
    """``'17.0 % below'`` / ``'18.3 % above'`` from a :func:`relative_margin` (positive: PCM-lite lower)."""
    return f"{100 * abs(margin):.1f} % {'below' if margin >= 0 else 'above'}"


def closing_note(plan: Plan, headline: dict, walls: dict, n_runs: int, summary_path: Path) -> str:
    """What a run's numbers mean, in plain words: the last thing ``pcm-lite reproduce`` prints and the opening
    section of ``SUMMARY.md``.

    A quick or tiny plan is a smoke run: it shows that every experiment, table and figure runs end to end, and
    its numbers compare nothing. Only the full plan's numbers are checked against the targets.
    """
    h = headline
    where = h.get("target", "unseen mean")
    where = "unseen-set mean" if where == "unseen mean" else f"'{where}' target"
    nums = (f"On the {where}, PCM-lite's minFDE6 is {fmt(h['pcm_minFDE6'])} m, "
            f"{_below(h['margin_vs_wayformer'])} Wayformer-lite ({fmt(h['wayformer_minFDE6'])} m) and "
            f"{_below(h['margin_vs_cv'])} constant velocity ({fmt(h['cv_minFDE6'])} m)")
    wall = f"{walls.get('total', float('nan')):.0f} s"
    if plan.name == "full":
        wf = "reached" if h["reaches_wayformer_target"] else "not reached"
        cv = "reached" if h["reaches_cv_target"] else "not reached"
        text = (f"Full reproduction ({len(plan.seeds)} seeds, {n_runs} training runs, {wall}): {nums}. "
                f"Goals: at least {100 * TARGET_VS_WAYFORMER:.0f} % below Wayformer-lite ({wf}) and "
                f"{100 * TARGET_VS_CV:.0f} % below constant velocity ({cv}).")
    else:
        seeds = f"{len(plan.seeds)} seed{'s' if len(plan.seeds) != 1 else ''}"
        text = (f"{plan.name.upper()} RUN: a smoke run, not a result. It trained {n_runs} small models "
                f"({plan.epochs} epochs, {seeds}) in {wall} to show that every experiment, table and figure "
                "runs end to end. With this little training the learned models are far from converged, and "
                "constant velocity, which needs no training, can beat them; the numbers say nothing about "
                f"which method is better. Here: {nums}. The comparison needs the full run, "
                "`pcm-lite reproduce` (about 1 h 45 min on 2 cores; its results are in the README).")
    return f"{text}\nTables, figures and wall times: {summary_path}"


def latency_rows(plan: Plan) -> list[dict]:
    """Table V rows: median batch-1 latency (ms, p90 next to it) and parameters of every model, at the plan's
    sizes, plus PCM / Wayformer-lite at the paper's sizes, and the physics baselines.

    Uses :func:`pcm_lite.bench.latency.time_call` on a batch of one from
    :func:`pcm_lite.data.testing.random_batch`
    (latency does not depend on the weights for fixed-step solvers; dopri5's NFE does). The w/o-disentangle
    variant costs the same as PCM at inference: the intervened branch only runs while training.
    """


    cfg = plan.base_config()
    paper = get_config("paper")
    cases = [
        ("PCM-lite", "pcm", cfg),
        ("Wayformer-lite", "wayformer", cfg),
        ("PCM w/o ODE", "pcm_no_ode", cfg),
        ("PCM w/o disentangle", "pcm_no_dis", cfg),
    ]
    if plan.latency_paper:
        cases += [("PCM (paper sizes, dopri5)", "pcm", paper),
                  ("Wayformer (paper sizes)", "wayformer", paper)]
    rows = []
    for name, variant, c in cases:
        torch.manual_seed(0)
        model = build_model(variant, c).eval()
        batch = random_batch(c.features, 1, torch.Generator().manual_seed(0))
        reps = plan.latency_repeats if c is cfg else max(2, plan.latency_repeats // 4)
        with torch.inference_mode():
            st = time_call(lambda m=model, b=batch: m(b), reps, 2)
        rows.append(
            {"method": name, "ms": st["median_ms"], "p90": st["p90_ms"], "params": count_parameters(model)}
        )
    batch = random_batch(cfg.features, 1, torch.Generator().manual_seed(0))
    for name, b in PHYSICS.items():
        base = make_baseline(b)
        with torch.inference_mode():
            st = time_call(lambda m=base, x=batch: m(x), plan.latency_repeats, 2)
        rows.append({"method": name, "ms": st["median_ms"], "p90": st["p90_ms"], "params": 0})
    return rows


def _causal_tables(plan, reg, zs_keys, abl_keys, lam_keys, data, out_dir, note) -> dict[str, dict]:
    """The spurious-feature test and the latent probes (:mod:`pcm_lite.experiments.causal`)."""
    cfg = plan.base_config()
    tests = {c: d["test"] for c, d in data.items()}
    names = {"pcm_no_dis": "PCM w/o disentangle", "pcm_no_ode": "PCM w/o ODE"}
    methods = {**zs_keys, **{names[v]: k for v, k in abl_keys.items() if v in names}}
    baselines = {n: make_baseline(b, cfg.model.num_modes) for n, b in PHYSICS.items()}
    written = {}
    rows, verdict = causal.spurious_rows(reg, methods, baselines, tests, cfg)
    if rows:
        written["spurious"] = write_table(
            rows, causal.SPURIOUS_COLUMNS, out_dir, "spurious",
            "The spurious-feature test: the marking is the source's only stop cue and random in the target",
            " ".join(x for x in (verdict, note) if x))
    probe_test = tests.get("all", tests[next(iter(tests))])
    variants = {"PCM-lite": zs_keys.get("PCM-lite", {}),
                **{names[v]: k for v, k in abl_keys.items() if v in names},
                **{f"PCM-lite, λ = {lam:g}": k for lam, k in lam_keys.items()}}
    variants = {n: k for n, k in variants.items() if k}
    if variants:
        written["latent_probes"] = write_table(
            causal.latent_rows(reg, variants, probe_test, cfg), causal.LATENT_COLUMNS, out_dir,
            "latent_probes", "Which half of Z_M do the predictions use? Mean squared shift of the predicted "
            f"means when one half is redrawn from N(0, I), on the {probe_test.name} test set", note)
    return written


def write_summary(
    plan, source, data, reg, written, headline, walls, out_dir, fig_dir, counts=None, closing: str = "",
    machine: dict | None = None,
) -> Path:
    """``SUMMARY.md``: the command, the plan, the machine and its load, wall times, what the numbers mean
    (``closing``, :func:`closing_note`), every table and the figures; ``summary.json`` beside it."""
    machine = machine or machine_info()
    lines = [f"# pcm-lite reproduction ({plan.name})", ""]
    cmd = (
        "pcm-lite " + " ".join(sys.argv[1:])
        if Path(sys.argv[0]).name in ("pcm-lite", "cli.py")
        else f"pcm_lite.experiments.plans.reproduce({plan.name}_plan())"
    )
    lines += [
        f"- command: `{cmd}`",
        f"- plan: {plan.label()}",
        f"- source: **{source}**; unseen test sets: {', '.join(c for c in data if c != source)}",
        f"- distinct training runs: {len(reg.specs)} "
        f"(reused from an earlier run: {sum(1 for r in reg.records.values() if r.get('reused'))})",
        f"- machine: {machine['platform']}, {machine['cpu_cores']} CPU cores, python {machine['python']}, "
        f"torch {machine['torch']}; load average {machine['load_start']:.1f} at the start, "
        f"{machine['load_end']:.1f} at the end (other work on the same cores makes every wall time longer)",
        "- wall time: " + ", ".join(f"{k} {v:.0f} s" for k, v in walls.items()),
    ]
    for city, c in (counts or {}).items():
        lines.append(f"- data {city}{' (source)' if city == source else ''}: {count_text(c)}")
    lines.append("")
    what = closing.split("\n")[0] if closing else ""
    quote = f"> {what}" if plan.name != "full" else what
    lines += ["## What these numbers mean", "", *([quote] if what else []), ""]
    for v in written.values():
        note = v.get("note", "")
        lines += [v["text"], *([note] if note and not note.startswith("**") else []), ""]
    figs = sorted(p.name for p in fig_dir.glob("*.png"))
    rel = _rel(fig_dir, out_dir)
    lines += ["## Figures", ""] + [f"![{f}]({rel}/{f})" for f in figs] + [""]
    path = out_dir / "SUMMARY.md"
    path.write_text("\n".join(lines))
    (out_dir / "summary.json").write_text(
        json.dumps(
            {
                "plan": dataclasses.asdict(plan),
                "source": source,
                "headline": headline,
                "walls": walls,
                "machine": machine,
                "runs": {
                    k: {kk: vv for kk, vv in r.items() if kk != "history"} for k, r in reg.records.items()
                },
            },
            indent=1,
            default=str,
        )
    )
    return path


def _rel(path: Path, start: Path) -> str:
    try:
        return str(Path(path).resolve().relative_to(Path(start).resolve()))
    except ValueError:
        return str(path)
