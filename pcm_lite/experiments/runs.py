"""Training runs shared by every table of ``pcm-lite reproduce``: one run per (variant, config, seed, data).

A trained model is identified by its resolved config (training seed included) and its training data; runs
are cached in ``<out>/runs/<variant>_<hash>_s<seed>/`` and an interrupted reproduction resumes them.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import multiprocessing as mp
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import torch

from pcm_lite.config import Config, ModelConfig
from pcm_lite.data.shards import open_dataset
from pcm_lite.evaluation.evaluate import evaluate, make_baseline
from pcm_lite.evaluation.metrics import METRICS
from pcm_lite.experiments.plans import PHYSICS, Plan
from pcm_lite.experiments.tables import summarize_method
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.model.pcm import resolve_config
from pcm_lite.training.loop import train, training_threads


def variant_config(base: Config, variant: str, seed: int, **model_overrides) -> Config:
    """The resolved config of ``variant`` at ``seed`` with ``model_overrides`` (e.g. ``k=0.2``)."""

    cfg = base.replace(**model_overrides) if model_overrides else base
    cfg = resolve_config(cfg, variant)
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=seed))


def run_key(cfg: Config, train_folder: Path, max_steps: int | None) -> str:
    """12 hex digits identifying a training run: normalised config, data folder, step cap."""
    d = cfg.to_dict()
    if not cfg.model.use_disentangle:  # k and lambda do not enter the model
        d["model"]["k"], d["model"]["lambda_do"] = ModelConfig.k, ModelConfig.lambda_do
    d["name"] = ""
    blob = json.dumps(
        {"cfg": d, "data": str(Path(train_folder).resolve()), "max_steps": max_steps},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def evaluate_cities(predictor, cfg: Config, test_sets: dict[str, Path], batch_size: int = 64) -> dict:
    """``{city: {metric: float, 'n': int}}`` of ``predictor`` on each city's test folder."""

    out = {}
    for city, folder in test_sets.items():
        res = evaluate(predictor, [folder], cfg, batch_size=batch_size)
        out[city] = res["groups"].get("all", {k: float("nan") for k in METRICS}) | {"n": res["n"]}
    return out


def run_spec(spec: dict) -> dict:
    """Train (or reuse, or resume) one run and evaluate it on every test set; returns the run's record.

    ``spec``: ``variant``, ``config`` (dict), ``train`` (folder), ``tests`` ({city: folder}), ``run_dir``,
    ``max_steps``, ``threads``, ``progress``. Writes ``<run_dir>/result.json``. Module-level so that a process
    pool can run it.
    """
    training_threads(spec.get("threads"))
    run_dir = Path(spec["run_dir"])
    done = run_dir / "result.json"
    if done.is_file():
        rec = json.loads(done.read_text())
        rec["reused"] = True
        return rec
    cfg = Config.from_dict(spec["config"])
    last = run_dir / "last.pt"
    resume = None
    if last.is_file():
        ck = torch.load(last, map_location="cpu", weights_only=True)
        resume = last if int(ck["global_step"]) < int(ck["total_steps"]) else None
    t0 = time.perf_counter()
    if resume is not None or not (run_dir / "best.pt").is_file():
        res = train(
            cfg,
            [spec["train"]],
            out_dir=run_dir,
            resume=resume,
            model_name="pcm",
            max_steps=spec.get("max_steps"),
            threads=spec.get("threads"),
            progress=spec.get("progress", False),
        )
        train_wall = res["wall_s"]
        history = res["history"]
    else:
        train_wall = float("nan")
        history = json.loads((run_dir / "history.json").read_text())
    model, cfg, _ = load_checkpoint(run_dir / "best.pt")
    t1 = time.perf_counter()
    per_city = evaluate_cities(model, cfg, {c: Path(p) for c, p in spec["tests"].items()})
    rec = {
        "variant": spec["variant"],
        "seed": cfg.train.seed,
        "key": spec["key"],
        "run_dir": str(run_dir),
        "train_wall_s": train_wall,
        "eval_wall_s": time.perf_counter() - t1,
        "wall_s": time.perf_counter() - t0,
        "history": history,
        "cities": per_city,
        "k": cfg.model.k,
        "lambda_do": cfg.model.lambda_do,
        "reused": False,
    }
    done.write_text(json.dumps(rec, indent=1, default=float))
    return rec


class RunRegistry:
    """Collects the distinct training runs an experiment needs, then runs them (sequentially or ``jobs`` at
    once, each single-threaded) and hands back records by request."""

    def __init__(
        self,
        plan: Plan,
        data: dict[str, dict[str, Path]],
        source: str,
        out_dir: Path,
        jobs: int = 1,
        progress: bool = True,
    ):
        self.plan, self.data, self.source, self.out_dir = plan, data, source, Path(out_dir)
        self.jobs, self.progress = max(1, int(jobs)), progress
        self.base = plan.base_config()
        self.specs: dict[str, dict] = {}
        self.records: dict[str, dict] = {}

    def request(self, variant: str, seed: int, **model_overrides) -> str:
        """Register a run and return its key (identical configurations share one key)."""
        cfg = variant_config(self.base, variant, seed, **model_overrides)
        train_folder = self.data[self.source]["train"]
        key = run_key(cfg, train_folder, self.plan.max_steps)
        if key not in self.specs:
            self.specs[key] = {
                "variant": variant,
                "key": key,
                "config": cfg.to_dict(),
                "train": str(train_folder),
                "tests": {c: str(d["test"]) for c, d in self.data.items()},
                "run_dir": str(self.out_dir / "runs" / f"{variant}_{key}_s{seed}"),
                "max_steps": self.plan.max_steps,
                "threads": 1 if self.jobs > 1 else self.plan.threads,
                "progress": self.progress and self.jobs == 1,
            }
        return key

    def run_all(self) -> None:
        """Run every requested run that has no record yet."""
        todo = [s for k, s in self.specs.items() if k not in self.records]
        if not todo:
            return
        if self.jobs == 1 or len(todo) == 1:
            for i, spec in enumerate(todo):
                self._log(f"[{i + 1}/{len(todo)}] {spec['variant']} {Path(spec['run_dir']).name}")
                self.records[spec["key"]] = run_spec(spec)
            return

        ctx = mp.get_context("spawn")  # no fork after torch has started its thread pools
        with ProcessPoolExecutor(max_workers=self.jobs, mp_context=ctx) as pool:
            futs = {pool.submit(run_spec, s): s for s in todo}
            for i, fut in enumerate(as_completed(futs)):
                spec = futs[fut]
                self.records[spec["key"]] = fut.result()
                self._log(f"[{i + 1}/{len(todo)}] done {spec['variant']} {Path(spec['run_dir']).name}")

    def get(self, key: str) -> dict:
        """The record of a finished run."""
        return self.records[key]

    def _log(self, msg: str) -> None:
        if self.progress:
            print(msg, flush=True)


def per_seed_results(reg: RunRegistry, keys: dict[int, str]) -> dict[int, dict[str, dict]]:
    """``{seed: {city: metrics}}`` of finished runs, from ``{seed: run key}``."""
    return {seed: reg.get(k)["cities"] for seed, k in keys.items()}


def baseline_results(plan: Plan, data: dict[str, dict[str, Path]], seeds: Sequence[int]) -> dict:
    """``{row name: {seed: {city: metrics}}}`` of the physics baselines (deterministic: evaluated once)."""

    cfg = plan.base_config()
    tests = {c: d["test"] for c, d in data.items()}
    out = {}
    for name, b in PHYSICS.items():
        per_city = evaluate_cities(make_baseline(b, cfg.model.num_modes), cfg, tests)
        out[name] = {s: per_city for s in seeds}
    return out


def sweep_rows(reg: RunRegistry, param: str, values: Sequence[float], keys: dict, source: str) -> list[dict]:
    """Rows ``{param: value, metric: (mean, std)}`` (unseen-city mean over seeds) of a k or lambda sweep."""
    rows = []
    for v in values:
        s = summarize_method(per_seed_results(reg, keys[v]), source)
        rows.append({param: v, **s["unseen"], "in_domain_minFDE6": s["in_domain"]["minFDE6"]})
    return rows


def warm_cache(plan: Plan, data: dict[str, dict[str, Path]]) -> dict[str, dict[str, dict]]:
    """Featurise every folder once (workers then read the cache); return sample / scenario counts."""

    cfg = plan.base_config()
    counts: dict[str, dict[str, dict]] = {}
    for city, d in data.items():
        counts[city] = {}
        for split in [x for x in ("train", "test") if x in d]:
            ds = open_dataset([d[split]], cfg.features, verbose=False)
            counts[city][split] = {
                "samples": len(ds),
                "scenarios": ds.num_scenarios,
                "skipped": sum(ds.skipped.values()),
            }
    return counts
