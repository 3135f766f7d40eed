"""``pcm-lite bench data``: how fast the data layer is (each number next to its goal).

(a) synthetic scenarios generated per second (:func:`pcm_lite.data.synthetic.generate_scenario`, every city),
goal >= 50/s on 2 cores: per city in one process, all cities in one process, and all cities in 2 worker
processes (:func:`pcm_lite.data.synthetic.generate_many` with ``jobs=2``, the mechanism of ``make-data
--jobs``;
the scenarios come back to the parent as they would for writing, nothing is written); (b) samples featurised
per second from canonical scenarios already in memory (:func:`pcm_lite.data.features.featurize_scenario`),
lite
and paper sizes, goal >= 500/s; (c) end to end: read + canonicalise + featurise over ``data/sample`` (and the
real Waymo files when :func:`pcm_lite.paths.shared_real_dir` finds them). Every row gives the wall-clock rate,
the rate per CPU second (all processes summed) and the *idle estimate* = per-CPU-s rate x processes, what
otherwise idle cores would give (the wall rate falls below it on a busy machine). Then (d)-(f), the cache
(:mod:`pcm_lite.bench.shards`, skipped with ``--no-cache``): ``pcm-lite preprocess`` with 1 and 2 workers,
streaming reads against the training step's consumption, and peak memory over a cache of >= 20,000
paper-size samples (~8.5 GB, written to a temporary folder and removed).
"""

from __future__ import annotations

import gc
import os
import resource
import time
from collections.abc import Callable

from pcm_lite import paths
from pcm_lite.bench import shards
from pcm_lite.config import FeatureConfig, paper
from pcm_lite.data import features, synthetic
from pcm_lite.data.canonical import canonicalize
from pcm_lite.data.scenarionet import iter_scenarios, read_dataset_summary, read_scenario, scenario_path

GOAL_GENERATE = 50.0  #: scenarios per second on 2 cores (the goal)
GOAL_FEATURIZE = 500.0  #: samples per second
GEN_WORKERS = 2  #: worker processes of the multi-process generation row (the laptop's 2 cores)


def _best_rate(fn: Callable[[], int], repeats: int) -> tuple[float, float, int]:
    """Run ``fn`` (returns an item count) ``repeats`` times: best items per wall s, per CPU s, and the count.

    The CPU-time rate (``time.process_time``) is what an idle core would give; on a busy machine the wall rate
    is lower by the share of the core other processes took.
    """
    best, best_cpu, n = 0.0, 0.0, 0
    for _ in range(max(1, repeats)):
        t0, c0 = time.perf_counter(), time.process_time()
        n = fn()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        best = max(best, n / dt if dt > 0 else float("inf"))
        best_cpu = max(best_cpu, n / dc if dc > 0 else float("inf"))
    return best, best_cpu, n


def _children_cpu() -> float:
    """CPU seconds (user + system) of this process's children that have ended (``RUSAGE_CHILDREN``)."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def _generate_rate(tasks: list[tuple[str, int, int]], jobs: int) -> tuple[float, float, list[dict]]:
    """Generate ``tasks`` with :func:`pcm_lite.data.synthetic.generate_many`: (per wall s, per CPU s,
    scenarios).

    CPU time is this process's plus that of the worker processes (counted once the pool has joined them).
    """

    # objects alive before (torch, the harness) move to the permanent GC generation: a full collection
    # walking them is a cost of this process, not of the generator (``make-data`` does not import torch)
    gc.collect()
    gc.freeze()
    try:
        t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu()
        out = list(synthetic.generate_many(tasks, jobs=jobs))
        dt = time.perf_counter() - t0
    finally:
        gc.unfreeze()
    dc = time.process_time() - c0 + _children_cpu() - k0
    n = len(out)
    return n / dt if dt > 0 else float("inf"), n / dc if dc > 0 else float("inf"), out


def _sample_folders() -> list:
    """``data/sample/<city>/<split>`` folders that exist."""
    root = paths.sample_dir()
    return sorted(p for p in root.glob("*/*") if p.is_dir()) if root.is_dir() else []


def _featurize_all(scenarios, cfg: FeatureConfig) -> int:
    return sum(len(features.featurize_scenario(sc, cfg)[0]) for sc in scenarios)


def _read_featurize(folders, cfg: FeatureConfig, limit: int) -> Callable[[], int]:
    """A closure that reads + canonicalises + featurises up to ``limit`` scenarios per folder."""

    listing = []
    for folder in folders:
        _, files, mapping = read_dataset_summary(folder, check_file_existence=False)
        listing.append((folder, mapping, files[:limit]))

    def run() -> int:
        n = 0
        for folder, mapping, files in listing:
            for name in files:
                raw = read_scenario(folder, mapping, name)
                sc = canonicalize(raw, source=str(scenario_path(folder, mapping, name)))
                n += len(features.featurize_scenario(sc, cfg)[0])
        return n

    return run


def run(args) -> dict:
    """Measure and print the table; return ``{row key: items per second}`` (``None``: not measurable)."""
    quick = bool(getattr(args, "quick", False))
    repeats = getattr(args, "repeats", None) or (1 if quick else 3)
    n_gen = 4 if quick else 12  # scenarios per city (timed once: generation is the slow part)
    lite, big = FeatureConfig(), paper().features
    rows: list[tuple] = []  # (name, cfg, wall rate, cpu rate, idle estimate, unit, goal, note)
    results: dict[str, float | None] = {}

    def add(key: str, name: str, cfg_name: str, rate, unit: str, goal, note: str = "", procs: int = 1):
        wall, cpu = rate if isinstance(rate, (tuple, list)) else (rate, None)
        idle = cpu * procs if cpu is not None else None
        rows.append((name, cfg_name, wall, cpu, idle, unit, goal, note))
        results[key] = wall
        if cpu is not None:
            results[f"{key}/cpu"] = cpu
            results[f"{key}/idle"] = idle

    scenarios = []
    try:
        synthetic.CITIES, synthetic.generate_scenario  # noqa: B018 (not there until the generator lands)
    except (ImportError, AttributeError) as e:
        add("generate", "generate scenarios", "-", None, "scn/s", GOAL_GENERATE, f"n/a ({e})")
    else:
        synthetic.generate_scenario(next(iter(synthetic.CITIES)), 1, 0)  # warm-up (imports, caches)
        per_city = {city: [(city, 0, i) for i in range(n_gen)] for city in synthetic.CITIES}
        raws: list = []
        wall_s = cpu_s = 0.0
        for city, tasks in per_city.items():
            wall, cpu, got = _generate_rate(tasks, jobs=1)
            add(f"generate/{city}", f"generate scenarios ({city}, 1 process)", "-", (wall, cpu), "scn/s",
                GOAL_GENERATE, f"{len(got)} scenarios")
            wall_s, cpu_s = wall_s + len(got) / wall, cpu_s + len(got) / cpu
            raws.extend(got)
        n_all = len(raws)
        add("generate/all", "generate scenarios (all cities, 1 process)", "-",
            (n_all / wall_s, n_all / cpu_s), "scn/s", GOAL_GENERATE, f"{n_all} scenarios (the rows above)")
        tasks = [t for ts in per_city.values() for t in ts]
        wall, cpu, _ = _generate_rate(tasks, jobs=GEN_WORKERS)
        add(f"generate/all/{GEN_WORKERS}proc", f"generate scenarios (all cities, {GEN_WORKERS} processes)",
            "-", (wall, cpu), "scn/s", GOAL_GENERATE, f"{len(tasks)} scenarios, pool start included",
            procs=GEN_WORKERS)
        scenarios.extend(canonicalize(r, source=f"synthetic:{r['metadata']['city']}") for r in raws)

    for cfg_name, cfg in (("lite", lite), ("paper", big)):
        if scenarios:
            *rate, n = _best_rate(lambda cfg=cfg: _featurize_all(scenarios, cfg), repeats)
            add(f"featurize/{cfg_name}", "featurise (synthetic, in memory)", cfg_name, rate, "samples/s",
                GOAL_FEATURIZE, f"{n} samples from {len(scenarios)} scenarios")
        else:
            add(f"featurize/{cfg_name}", "featurise (synthetic, in memory)", cfg_name, None, "samples/s",
                GOAL_FEATURIZE, "n/a (no generator)")

    real = paths.shared_real_dir()
    if real is not None:
        waymo = [sc for f in sorted(p for p in real.iterdir() if p.is_dir()) for sc in iter_scenarios(f)]
        for cfg_name, cfg in (("lite", lite), ("paper", big)):
            *rate, n = _best_rate(lambda cfg=cfg: _featurize_all(waymo, cfg), repeats)
            add(f"featurize_real/{cfg_name}", "featurise (real Waymo, in memory)", cfg_name, rate,
                "samples/s", GOAL_FEATURIZE, f"{n} samples from {len(waymo)} scenarios")

    folders = _sample_folders()
    if folders:
        fn = _read_featurize(folders, lite, limit=5 if quick else 50)
        *rate, n = _best_rate(fn, 1 if quick else 2)
        add("end_to_end/sample", "read + canonicalise + featurise (data/sample)", "lite", rate, "samples/s",
            GOAL_FEATURIZE, f"{n} samples from {len(folders)} folders")
    else:
        add("end_to_end/sample", "read + canonicalise + featurise (data/sample)", "lite", None, "samples/s",
            GOAL_FEATURIZE, "n/a (data/sample is empty: run pcm-lite make-data)")
    if real is not None:
        fn = _read_featurize(sorted(p for p in real.iterdir() if p.is_dir()), lite, limit=50)
        *rate, n = _best_rate(fn, 1 if quick else 2)
        add("end_to_end/real", "read + canonicalise + featurise (real Waymo)", "lite", rate, "samples/s",
            GOAL_FEATURIZE, f"{n} samples")

    print(f"pcm-lite bench data (featurise rows: best of {repeats}; generation: timed once)")
    try:
        load = os.getloadavg()[0]
        print(f"  load average (1 min) {load:.2f} on {os.cpu_count() or 1} cores")
        results["load_avg_1min"] = load
    except (AttributeError, OSError):  # not available on this platform
        pass
    print("  per CPU s = items per CPU second of all processes; idle est. = per CPU s x processes,")
    print("  the rate on otherwise idle cores; ok = wall rate >= goal, ok@idle = idle estimate >= goal")
    w = max(len(r[0]) for r in rows)
    print(f"{'measurement':<{w}}  {'config':<6} {'per wall s':>10} {'per CPU s':>10} {'idle est.':>10}  "
          f"{'unit':<9} {'goal':>7}  ok  ok@idle  note")
    for name, cfg_name, wall, cpu, idle, unit, goal, note in rows:
        val = f"{wall:10.1f}" if wall is not None else f"{'n/a':>10}"
        cval = f"{cpu:10.1f}" if cpu is not None else f"{'':>10}"
        ival = f"{idle:10.1f}" if idle is not None else f"{'':>10}"
        ok = "-" if wall is None or goal is None else ("yes" if wall >= goal else "NO")
        ok_i = "-" if idle is None or goal is None else ("yes" if idle >= goal else "NO")
        goal_s = f">= {goal:g}" if goal is not None else "-"
        print(f"{name:<{w}}  {cfg_name:<6} {val} {cval} {ival}  {unit:<9} {goal_s:>7}  {ok:<3} {ok_i:<7}  "
              f"{note}")
    busy = [c / v for _, _, v, c, *_ in rows if v and c]
    if busy and max(busy) > 1.3:
        print(f"note: the machine is busy (wall rates up to {max(busy):.1f}x below per-CPU-s rates)")
    if not getattr(args, "no_cache", False):
        print(f"cache (pcm-lite preprocess, paper feature sizes{', quick: small sizes' if quick else ''}; "
              f"load average {os.getloadavg()[0]:.2f} at the start):", flush=True)
        results["cache"] = shards.run(quick)
    return results
