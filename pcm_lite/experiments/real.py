"""Real ScenarioNet folders as unseen domains of ``pcm-lite reproduce --real DIR...``.

Two tables, each with its sample and scene counts, and a third with the motion split:

* **sim-to-real** (``real_sim_to_real``): every zero-shot model of the reproduction (trained on the generated
  source city, every seed) and the physics baselines, evaluated on each real domain. A domain is the
  ``dataset`` the files name (``waymo``, ``nuscenes``, ``nuplan``, ...): the databases under the given folders
  are grouped by it (:func:`real_domains`).
* **real-to-real** (``real_to_real``): PCM-lite and Wayformer-lite trained on one real domain (``waymo`` when
  present, else the one with most samples) with the plan's sizes, epochs and seeds, then evaluated on every
  other real domain, next to the baselines. The validation split inside the training domain is by recording
  (:func:`pcm_lite.data.dataset.scene_key`), and a test recording that also appears in training stops the run
  (:func:`pcm_lite.data.dataset.shared_scenes`).
* **motion split** (``real_motion``): per real domain, the samples that are stationary / slow / moving and
  straight / turning (:mod:`pcm_lite.evaluation.motion`), with each method's minFDE6 on them.

Samples are cut with the plan's :class:`pcm_lite.config.FeatureConfig`: in files without
``tracks_to_predict`` the benchmark target rule (vehicles valid over the window that move >= 2 m) and a window
every ``anchor_stride`` steps. Every table says plainly that a few scenes are a smoke check, not a benchmark.
"""

from __future__ import annotations

import math
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pcm_lite.data.dataset import ScenarioDataset, scene_key, shared_scenes
from pcm_lite.data.scenarionet import read_dataset_summary, read_scenario, resolve_databases
from pcm_lite.evaluation.evaluate import evaluate, make_baseline
from pcm_lite.evaluation.metrics import METRIC_LABELS, METRICS
from pcm_lite.evaluation.motion import PAPER_METRICS, PATH_CLASSES, SPEED_CLASSES
from pcm_lite.evaluation.probes import RolloutOnly
from pcm_lite.experiments.plans import LEARNED, PHYSICS, Plan
from pcm_lite.experiments.runs import variant_config
from pcm_lite.experiments.tables import mean_std, scene_bootstrap, write_table
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.training.loop import train

#: ablation variant -> row name in the real-data headline
ABLATION_NAMES: dict[str, str] = {"pcm_no_dis": "PCM w/o disentangle", "pcm_no_ode": "PCM w/o ODE"}
ROLLOUT_ROW = "PCM-lite, rollouts only"  #: PCM-lite's neural-ODE rollouts with the decoder's correction off
#: speed bins (m/s at t_H) of the real-data split: [lo, hi)
SPEED_BINS: tuple[tuple[str, float, float], ...] = (
    ("< 2 m/s", 0.0, 2.0), ("2-8 m/s", 2.0, 8.0), (">= 8 m/s", 8.0, math.inf))
HEADLINE_METRICS: tuple[str, ...] = ("minADE6", "minFDE6", "brier_minFDE", "miss_rate", "offroad_rate",
                                     "offroad_all_modes", "offroad_modes_25", "gt_offroad_rate")
#: the plain warning every real-data table carries
SMOKE_WARNING = (
    "**SMOKE CHECK, NOT A BENCHMARK.** {scenes} real scenes ({samples} samples): far too few to rank "
    "methods, and nothing here was tuned on them. The numbers show that the pipeline runs on real data "
    "end to end; a benchmark needs the full converted dataset (thousands of scenes).")


def domain_of(db: Path) -> str:
    """The ``dataset`` named by a database's first readable scenario file (``"unknown"`` if none reads)."""
    _, files, mapping = read_dataset_summary(db, check_file_existence=False)
    for name in files[:3]:
        try:
            raw = read_scenario(db, mapping, name)
        except (OSError, ValueError):
            continue
        md = raw.get("metadata") if isinstance(raw.get("metadata"), dict) else raw
        dataset = md.get("dataset") if isinstance(md, dict) else None
        if isinstance(dataset, str) and dataset:
            return dataset.lower()
    return "unknown"


def real_domains(folders: Sequence[str | Path]) -> dict[str, list[Path]]:
    """``{dataset: [databases]}`` of the databases at or below ``folders`` (in name order per domain)."""
    out: dict[str, list[Path]] = {}
    for db in resolve_databases(list(folders)):
        out.setdefault(domain_of(db), []).append(db)
    return dict(sorted(out.items()))


def _row(res: dict) -> dict:
    """The ``all`` metrics of one evaluation plus its sample and scene counts."""
    row = {k: res["groups"].get("all", {}).get(k, math.nan) for k in METRICS}
    return row | {"n": res["n"], "scenes": len({scene_key(m) for m in res["meta"]})}


def _evaluate_all(predictors: dict[str, list], cfg, datasets: dict[str, ScenarioDataset]) -> dict:
    """``{method: {domain: [evaluation per predictor]}}`` (a dataset is re-cut only for other sizes)."""
    out: dict[str, dict[str, list]] = {}
    for name, (preds, cfgs) in predictors.items():
        out[name] = {}
        for dom, ds in datasets.items():
            out[name][dom] = [evaluate(p, None, c, dataset=ds) if c.features == cfg.features
                              else evaluate(p, ds.folders, c) for p, c in zip(preds, cfgs)]
    return out


def _rows(results: dict) -> list[dict]:
    """Table rows ``method, domain, samples, scenes, metrics (mean ± std over seeds)``."""
    rows = []
    for name, per_dom in results.items():
        for dom, evals in per_dom.items():
            rs = [_row(r) for r in evals]
            row = {"method": name, "domain": dom, "n": rs[0]["n"], "scenes": rs[0]["scenes"],
                   "seeds": len(rs)}
            for k in METRICS:
                row[k] = mean_std([r[k] for r in rs]) if len(rs) > 1 else rs[0][k]
            rows.append(row)
    return rows


def _motion_rows(results: dict) -> list[dict]:
    """Per domain and motion class: samples, share and each method's minFDE6 (first predictor's split)."""
    rows = []
    methods = list(results)
    for dom in results[methods[0]]:
        for cls in (*SPEED_CLASSES, *PATH_CLASSES):
            first = results[methods[0]][dom][0]["motion"][cls]
            share = first["share"]
            row = {"domain": dom, "motion": cls if cls in SPEED_CLASSES else f"{cls} (moved >= 2 m)",
                   "n": first["n"], "share": f"{100 * share:.0f} %" if math.isfinite(share) else "–"}
            for name in methods:
                vals = [r["motion"][cls]["minFDE6"] for r in results[name][dom]]
                row[name] = mean_std(vals) if len(vals) > 1 else vals[0]
            rows.append(row)
    return rows


def _per_sample_mean(evals: list[dict], metric: str) -> np.ndarray:
    """One metric per sample, averaged over the seeds' evaluations of the same samples: ``(N,)``."""
    return np.nanmean(np.stack([np.asarray(e["per_sample"][metric], dtype=float) for e in evals]), axis=0)


def headline_rows(results: dict, reference: str = "Wayformer-lite") -> tuple[list[dict], list[dict]]:
    """The real-data headline: ``(rows, speed rows)``.

    ``rows``: per domain and method, the metrics (mean over seeds), the scenes and samples, and the
    difference of minFDE6 to ``reference`` with a 95 % interval from resampling scenes
    (:func:`pcm_lite.experiments.tables.scene_bootstrap`; per sample, each method's seed mean).
    ``speed rows``: per domain and speed bin at t_H (:data:`SPEED_BINS`), samples and each method's minFDE6.
    """
    rows, speed_rows = [], []
    methods = list(results)
    for dom in results[methods[0]]:
        metas = results[methods[0]][dom][0]["meta"]
        scenes = [scene_key(m) for m in metas]
        ref = _per_sample_mean(results[reference][dom], "minFDE6") if reference in results else None
        for name in methods:
            evals = results[name][dom]
            row = {"domain": dom, "method": name, "n": len(metas), "scenes": len(set(scenes)),
                   "seeds": len(evals)}
            for k in HEADLINE_METRICS:
                vals = [e["groups"].get("all", {}).get(k, math.nan) for e in evals]
                row[k] = mean_std(vals) if len(vals) > 1 else vals[0]
            if ref is not None and name != reference:
                d, lo, hi = scene_bootstrap(_per_sample_mean(evals, "minFDE6") - ref, scenes)
                row["vs_ref"] = f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}]"
            else:
                row["vs_ref"] = "–"
            rows.append(row)
        speed = np.asarray([m.get("speed", math.nan) for m in metas], dtype=float)
        fde = {name: _per_sample_mean(results[name][dom], "minFDE6") for name in methods}  # (N,) each
        for label, lo, hi in SPEED_BINS:
            sel = (speed >= lo) & (speed < hi)
            row = {"domain": dom, "speed": label, "n": int(sel.sum())}
            for name in methods:
                v = fde[name][sel]
                row[name] = float(np.nanmean(v)) if np.isfinite(v).any() else math.nan
            speed_rows.append(row)
    return rows, speed_rows


def _baselines(cfg) -> dict[str, tuple[list, list]]:
    return {name: ([make_baseline(b, cfg.model.num_modes)], [cfg]) for name, b in PHYSICS.items()}


def real_tables(plan: Plan, reg, zs_keys: dict, folders: Sequence[str | Path], out_dir: Path,
                note: str = "", progress: bool = True, abl_keys: dict | None = None) -> dict[str, dict]:
    """Write the sim-to-real, real-to-real and motion tables for the real ``folders`` (module docstring).

    ``reg`` / ``zs_keys``: the reproduction's :class:`pcm_lite.experiments.runs.RunRegistry` and its zero-shot
    run keys ``{method: {seed: key}}``; ``abl_keys`` ``{variant: {seed: key}}`` adds the ablation variants to
    the headline (``real_headline``: every model, PCM-lite's rollouts alone, the baselines, intervals of the
    difference to Wayformer-lite, and ``real_speed``, minFDE6 by speed bin). ``note``: the plan's smoke-run
    note. Returns ``{stem: write_table result}``.
    """
    out_dir = Path(out_dir)
    cfg = plan.base_config()
    domains = real_domains(folders)
    datasets = {d: ScenarioDataset(dbs, cfg.features, verbose=False) for d, dbs in domains.items()}
    for d, ds in datasets.items():
        if progress:
            print(f"  real {d}: {len(ds)} samples from {ds.num_scenarios} scenarios in {len(ds.folders)} "
                  f"database(s)", flush=True)
    datasets = {d: ds for d, ds in datasets.items() if len(ds)}
    if not datasets:
        raise ValueError(f"{', '.join(map(str, folders))}: no real sample could be cut (see "
                         "pcm-lite inspect for what the files hold)")
    scenes = sum(ds.num_scenarios for ds in datasets.values())
    samples = sum(len(ds) for ds in datasets.values())
    warning = SMOKE_WARNING.format(scenes=scenes, samples=samples) + (f" {note}" if note else "")
    cols = [("method", "Method"), ("domain", "test domain"), ("n", "samples"), ("scenes", "scenes"),
            *[(k, METRIC_LABELS[k]) for k in PAPER_METRICS if k in METRICS], ("seeds", "seeds")]

    learned = {}
    for name, keys in zs_keys.items():
        loaded = [load_checkpoint(Path(reg.get(k)["run_dir"]) / "best.pt") for k in keys.values()]
        learned[name] = ([m for m, _, _ in loaded], [c for _, c, _ in loaded])
    sim = _evaluate_all({**learned, **_baselines(cfg)}, cfg, datasets)
    extra = {}
    if "PCM-lite" in learned and learned["PCM-lite"][1][0].model.use_ode:
        extra[ROLLOUT_ROW] = ([RolloutOnly(m) for m in learned["PCM-lite"][0]], learned["PCM-lite"][1])
    for variant, keys in (abl_keys or {}).items():
        if variant in ABLATION_NAMES:
            loaded = [load_checkpoint(Path(reg.get(k)["run_dir"]) / "best.pt") for k in keys.values()]
            extra[ABLATION_NAMES[variant]] = ([m for m, _, _ in loaded], [c for _, c, _ in loaded])
    every = {**{k: v for k, v in sim.items() if k in learned}, **_evaluate_all(extra, cfg, datasets),
             **{k: v for k, v in sim.items() if k not in learned}}
    head, speed = headline_rows(every)
    hcols = [("domain", "test domain"), ("method", "Method"), ("n", "samples"), ("scenes", "scenes"),
             *[(k, METRIC_LABELS[k]) for k in HEADLINE_METRICS],
             ("vs_ref", "minFDE6 − Wayformer-lite [95 % CI, scenes resampled]"), ("seeds", "seeds")]
    written_head = {
        "real_headline": write_table(
            head, hcols, out_dir, "real_headline",
            f"Real recordings, zero-shot: trained on the generated {reg.source} dataset (every model of the "
            "ablation, PCM-lite's rollouts alone, the physics baselines)", warning),
        "real_speed": write_table(
            speed, [("domain", "test domain"), ("speed", "speed at t_H"), ("n", "samples"),
                    *[(name, f"{name} minFDE6") for name in every]], out_dir, "real_speed",
            "Real recordings by the target's speed at t_H: samples and minFDE6", warning)}
    written = {**written_head, "real_sim_to_real": write_table(
        _rows(sim), cols, out_dir, "real_sim_to_real",
        f"Sim-to-real: trained on the generated {reg.source} dataset, evaluated on real data", warning)}

    source = "waymo" if "waymo" in datasets else max(datasets, key=lambda d: len(datasets[d]))
    targets = {d: ds for d, ds in datasets.items() if d != source}
    motion_results = sim
    if targets:
        trained = {}
        for name, variant in LEARNED.items():
            models, cfgs = [], []
            for seed in plan.seeds:
                vcfg = variant_config(cfg, variant, seed)
                run_dir = out_dir / "runs_real" / f"{variant}_{source}_s{seed}"
                if progress:
                    print(f"  real-to-real: training {name} seed {seed} on {source}", flush=True)
                if run_dir.exists():  # a fresh run each time: the real folders may have changed
                    shutil.rmtree(run_dir)
                res = train(vcfg, datasets[source], out_dir=run_dir, model_name="pcm",
                            max_steps=plan.max_steps, progress=False, threads=plan.threads)
                model, mcfg, _ = load_checkpoint(res["best"] or res["last"])
                models.append(model)
                cfgs.append(mcfg)
            trained[name] = (models, cfgs)
        for d, ds in targets.items():
            leak = shared_scenes(datasets[source].meta, ds.meta)
            if leak:
                raise RuntimeError(f"real-to-real: {len(leak)} recording(s) are in both the {source} "
                                   f"training data and the {d} test data, e.g. {sorted(leak)[0]}")
        r2r = _evaluate_all({**trained, **_baselines(cfg)}, cfg, targets)
        n_train = len(datasets[source])
        written["real_to_real"] = write_table(
            _rows(r2r), cols, out_dir, "real_to_real",
            f"Real-to-real: trained on {source} ({n_train} samples from {datasets[source].num_scenarios} "
            f"scenes), evaluated on {', '.join(targets)}", warning)
        motion_results = {name: {**sim[name], **{f"{d} (trained on {source})": v
                                                  for d, v in r2r[name].items()}} for name in sim}
    mcols = [("domain", "test domain"), ("motion", "motion"), ("n", "samples"), ("share", "share"),
             *[(name, f"{name} minFDE6") for name in motion_results]]
    written["real_motion"] = write_table(
        _motion_rows(motion_results), mcols, out_dir, "real_motion",
        "Real data by motion (stationary < 2 m, slow < 5 m/s, moving; turning >= 30°): samples and minFDE6",
        warning)
    return written
