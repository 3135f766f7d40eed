"""The trained lite models that ship with the course, in ``checkpoints/``: how they are made, loaded, checked.

The notebooks that show a *trained* PCM (attention maps, predictions on the unseen datasets, the ablation)
load these instead of training for minutes. Each ``checkpoints/<variant>.pt`` holds only the weights and
the config (no optimiser state), loaded with ``weights_only=True``; beside it ``<variant>.json`` records how
it was made (the command, the generated training data, the seed, the epochs), its SHA-256, and its metrics
on the course's test sets (:func:`course_test_sets`: 12 generated scenarios of every dataset).
``pcm-lite checkpoints verify`` re-evaluates a shipped model and compares with those metrics;
``pcm-lite checkpoints make`` remakes every file from nothing but the generator (:data:`RECIPE`), on 2 CPU
cores in a few minutes per model.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
import platform
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from pcm_lite import paths
from pcm_lite.data.synthetic.domains import DATASET_VERSION, SOURCE
from pcm_lite.experiments.plans import LEARNED, Plan, prepare_datasets
from pcm_lite.experiments.runs import evaluate_cities, run_key, variant_config
from pcm_lite.model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint, save_checkpoint
from pcm_lite.training.loop import train, training_threads
from pcm_lite.training.resume import run_finished
from pcm_lite.utils import atomic_write_text

#: variant -> the name tables and notebooks use (the four rows of the ablation)
SHIPPED: dict[str, str] = {
    "pcm": "PCM-lite",
    "wayformer": "Wayformer-lite",
    "pcm_no_dis": "PCM w/o disentangle",
    "pcm_no_ode": "PCM w/o ODE",
}
assert {LEARNED["PCM-lite"], LEARNED["Wayformer-lite"]} <= set(SHIPPED)
#: how the shipped models are made: the full reproduction's source data (400 generated scenarios of the
#: source dataset, generator seed 1000), training seed 0, the lite preset for at most 30 epochs with early
#: stopping (patience 4); their records hold the metrics on the full reproduction's final test sets (40
#: scenarios of every dataset, generator seed 1002), the README's
RECIPE: dict[str, int] = {"n_train": 400, "data_seed": 1000, "seed": 0, "epochs": 30, "patience": 4,
                          "n_test": 40, "test_offset": 2}
#: the notebooks' test sets: 12 scenarios of every dataset from the development seed (1001)
COURSE_TESTS: dict[str, int] = {"n_test": 12, "test_offset": 1}
REMAKE = "pcm-lite checkpoints make"  #: the one command that remakes every shipped file
TOLERANCE = 1e-4  #: |recorded - re-evaluated| allowed for every metric but the finite-difference ones
#: Jerk and curvature rate are third and second differences of float32 positions over dt = 0.1 s: they
#: multiply the positions' rounding (~4e-6 m at 50 m) by up to 8 / dt^3 = 8,000. Re-evaluated on another
#: machine, PCM-lite's jerk p95 moved by 4e-4 relative while its position metrics agreed to ~1e-7.
DIFFERENCE_METRICS = frozenset({"jerk_p95", "gt_jerk_p95", "curvrate_p95", "gt_curvrate_p95"})
DIFFERENCE_RTOL = 1e-2  #: |recorded - re-evaluated| / |recorded| allowed for :data:`DIFFERENCE_METRICS`


def recipe_plan(n_test: int | None = None, test_offset: int | None = None) -> Plan:
    """The plan whose data and config :data:`RECIPE` describes (lite preset, every target dataset)."""
    return Plan(name="shipped", epochs=RECIPE["epochs"], n_dataset_train=RECIPE["n_train"],
                n_dataset_test=n_test or RECIPE["n_test"], data_seed=RECIPE["data_seed"],
                train_overrides={"patience": RECIPE["patience"]},
                test_offset=test_offset or RECIPE["test_offset"])


def record_test_sets(targets: Sequence[str] | None = None) -> dict[str, Path]:
    """``{dataset: test folder}``: the final test sets (:data:`RECIPE`) on which the shipped metrics were
    recorded (generated once and cached); ``targets`` picks some."""
    plan = recipe_plan()
    if targets is not None:
        plan.targets = [t for t in targets if t != SOURCE.name]
    data = prepare_datasets(plan, train=False)
    return {name: d["test"] for name, d in data.items()}


def course_test_sets(targets: Sequence[str] | None = None) -> dict[str, Path]:
    """``{dataset: test folder}``: the notebooks' development test sets (:data:`COURSE_TESTS`, 12 scenarios of
    every dataset, generated in a few seconds and cached); ``targets`` picks some."""
    plan = recipe_plan(**COURSE_TESTS)
    if targets is not None:
        plan.targets = [t for t in targets if t != SOURCE.name]
    data = prepare_datasets(plan, train=False)
    return {name: d["test"] for name, d in data.items()}


def shipped_path(variant: str = "pcm", folder: str | Path | None = None) -> Path:
    """``checkpoints/<variant>.pt`` (or under ``folder``); a ``ValueError`` names the shipped variants."""
    if variant not in SHIPPED:
        raise ValueError(f"no shipped checkpoint for {variant!r}; shipped: {', '.join(SHIPPED)}")
    return Path(folder or paths.checkpoints_dir()) / f"{variant}.pt"


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_record(variant: str = "pcm", folder: str | Path | None = None) -> dict:
    """The JSON record beside a shipped checkpoint; a missing or unreadable one says how to remake it."""
    pt = shipped_path(variant, folder)
    js = pt.with_suffix(".json")
    try:
        return json.loads(js.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{js}: the record of the shipped {SHIPPED[variant]} checkpoint is missing; "
                                f"remake both with `{REMAKE}`") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{js}: not a readable JSON record ({exc}); "
                              f"remake it with `{REMAKE}`") from None


def load_shipped(variant: str = "pcm", folder: str | Path | None = None):
    """Load a shipped model: ``(model in eval mode, config, record)``.

    The file's SHA-256 must match its record's; a missing, changed, truncated or corrupt file raises an error
    that names the file and the command that remakes it (:data:`REMAKE`).
    """
    pt = shipped_path(variant, folder)
    if not pt.is_file():
        raise FileNotFoundError(f"{pt}: the shipped {SHIPPED[variant]} checkpoint is missing; remake it with "
                                f"`{REMAKE}` (a few minutes per model on 2 cores)")
    record = read_record(variant, folder)
    digest = sha256_of(pt)
    if digest != record.get("sha256"):
        raise CheckpointError(f"{pt}: its SHA-256 does not match {pt.with_suffix('.json').name} (the file is "
                              f"corrupt or was changed); remake it with `{REMAKE}`")
    try:
        model, cfg, _ = load_checkpoint(pt)
    except CheckpointError as exc:
        raise CheckpointError(f"{exc}; remake it with `{REMAKE}`") from None
    return model, cfg, record


def verify_shipped(variant: str = "pcm", folder: str | Path | None = None,
                   tests: dict[str, Path] | None = None) -> dict:
    """Re-evaluate a shipped model on the course's test sets and compare with its record.

    Returns ``{"max_abs_diff": float, "max_rel_diff": float, "worst": "dataset/metric", "ok": bool,
    "metrics": {dataset: {metric: value}}}``; ``ok`` when every recorded metric is reproduced within
    :data:`TOLERANCE` (absolute), the finite-difference ones (:data:`DIFFERENCE_METRICS`, reported in
    ``max_rel_diff``) within :data:`DIFFERENCE_RTOL` (relative).
    """
    model, cfg, record = load_shipped(variant, folder)
    metrics = record.get("metrics")
    if not isinstance(metrics, dict) or not metrics or not all(isinstance(m, dict) for m in metrics.values()):
        return {"max_abs_diff": math.nan, "max_rel_diff": math.nan, "ok": False, "metrics": {},
                "worst": "its record holds no metrics to compare"}
    if record.get("config") != json.loads(json.dumps(cfg.to_dict(), default=float)):  # as JSON stores it
        return {"max_abs_diff": math.nan, "max_rel_diff": math.nan, "ok": False, "metrics": {},
                "worst": "its record's config differs from the checkpoint's"}
    tests = tests or record_test_sets([t for t in metrics])
    now = evaluate_cities(model, cfg, {t: tests[t] for t in metrics if t in tests})
    worst, worst_rel, where, ok = 0.0, 0.0, "", set(now) == set(metrics)
    compared = 0
    for t, rec in metrics.items():
        for k, v in rec.items():
            if k == "n" or t not in now:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float)) or (
                    not math.isfinite(v) and math.isfinite(float(now[t].get(k, math.nan)))):
                ok, where = False, f"{t}/{k} is {v!r} in the record"
                continue
            if not math.isfinite(v):  # NaN in both: a metric this set cannot measure (no lane, ...)
                continue
            compared += 1
            diff = abs(float(now[t][k]) - float(v))
            if k in DIFFERENCE_METRICS:
                rel = diff / max(abs(float(v)), 1e-12)
                ok &= rel <= DIFFERENCE_RTOL
                worst_rel = max(worst_rel, rel)
            else:
                ok &= diff <= TOLERANCE
                if diff >= worst:
                    worst, where = diff, f"{t}/{k}"
    if not compared:
        ok, where = False, "no metric of the record could be compared"
    return {"max_abs_diff": worst, "max_rel_diff": worst_rel, "worst": where, "ok": bool(ok), "metrics": now}


def _finished(run_dir: Path) -> bool:
    """Whether ``run_dir`` holds a run that ran all its steps (best.pt, history and a complete last.pt)."""
    if not ((run_dir / "best.pt").is_file() and (run_dir / "history.json").is_file()):
        return False
    try:
        last = read_checkpoint(run_dir / "last.pt", resumable=True)
    except (OSError, CheckpointError):
        return False
    return run_finished(last)


def make_shipped(folder: str | Path | None = None, variants: Sequence[str] = tuple(SHIPPED),
                 progress: bool = True, threads: int | None = None,
                 from_runs: str | Path | None = None) -> dict[str, dict]:
    """Train every variant by :data:`RECIPE` and write ``<variant>.pt`` + ``<variant>.json`` to ``folder``.

    The training run itself goes to the cache (its ``last.pt`` resumes an interrupted make); only the
    weights and the config are shipped. ``from_runs``: the ``runs/`` folder of a full ``pcm-lite reproduce``,
    whose seed-0 runs of these variants have exactly this recipe (same generated data, config and seed, so
    the same weights): a finished one is taken instead of training again. The metrics are computed from the
    *written* file, so that loading it reproduces them. Returns the records.
    """
    folder = Path(folder or paths.checkpoints_dir())
    folder.mkdir(parents=True, exist_ok=True)
    training_threads(threads)
    plan = recipe_plan()
    data = prepare_datasets(plan)
    tests = {name: d["test"] for name, d in data.items()}
    records = {}
    for variant in variants:
        shipped_path(variant, folder)  # validates the name
        cfg = variant_config(plan.base_config(), variant, RECIPE["seed"])
        train_folder = data[SOURCE.name]["train"]
        run_dir = paths.cache_dir() / "shipped_runs" / variant
        reused = None
        if from_runs is not None:
            done = Path(from_runs) / f"{variant}_{run_key(cfg, train_folder, None)}_s{RECIPE['seed']}"
            if (done / "result.json").is_file() and (done / "best.pt").is_file():
                reused, run_dir = done, done
        t0 = time.perf_counter()
        if reused is None and _finished(run_dir):  # an earlier make trained it to the end: take it
            history = json.loads((run_dir / "history.json").read_text())
            res = {"best_metrics": min(history, key=lambda h: h.get("val_brier_minFDE") or math.inf)}
        elif reused is None:
            res = train(cfg, [train_folder], out_dir=run_dir, model_name=variant,
                        resume=run_dir / "last.pt" if (run_dir / "last.pt").is_file() else None,
                        threads=threads, progress=progress)
        else:
            history = json.loads((run_dir / "history.json").read_text())
            best = min(history, key=lambda h: h.get("val_brier_minFDE") or math.inf)
            res = {"best_metrics": best}
        wall = time.perf_counter() - t0
        _, _, ck = load_checkpoint(run_dir / "best.pt")
        samples = ((ck.get("data") or {}).get("train") or {}).get("samples")  # train + validation samples
        pt = save_checkpoint(folder / f"{variant}.pt", state_dict=ck["state_dict"], config=ck["config"],
                             model_name=ck.get("model_name", "pcm"), metrics=ck.get("metrics", {}))
        model, cfg2, _ = load_checkpoint(pt)
        metrics = evaluate_cities(model, cfg2, tests)
        record = {
            "variant": variant,
            "name": SHIPPED[variant],
            "command": REMAKE,
            "trained_by": ("this command" if reused is None else
                           f"the seed-0 {variant} run of `pcm-lite reproduce` ({reused.name}), same recipe"),
            "data": {"dataset": SOURCE.name, "train_scenarios": RECIPE["n_train"],
                     "generator_seed": RECIPE["data_seed"], "test_scenarios_per_dataset": RECIPE["n_test"],
                     "test_generator_seed": RECIPE["data_seed"] + RECIPE["test_offset"],
                     "dataset_version": DATASET_VERSION,
                     "samples": samples, "val_fraction": cfg2.train.val_fraction},
            "seed": RECIPE["seed"],
            "epochs": RECIPE["epochs"],
            "epochs_run": len(json.loads((run_dir / "history.json").read_text())),
            "best_epoch": (res.get("best_metrics") or {}).get("epoch"),
            "config": cfg2.to_dict(),
            "sha256": sha256_of(pt),
            "bytes": pt.stat().st_size,
            "metrics": metrics,
            "train_wall_s": round(wall, 1),
            "made": {"date": datetime.date.today().isoformat(), "torch": torch.__version__,
                     "python": platform.python_version(), "machine": platform.machine()},
        }
        atomic_write_text(pt.with_suffix(".json"), json.dumps(record, indent=1, default=float) + "\n")
        records[variant] = record
        if progress:
            print(f"{SHIPPED[variant]}: {pt} ({record['bytes'] / 1e6:.2f} MB), "
                  f"source minFDE6 {metrics[SOURCE.name]['minFDE6']:.3f} m", flush=True)
    return records

