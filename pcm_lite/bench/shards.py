"""The cache rows of ``pcm-lite bench data``: preprocessing with 1 and 2 workers, streaming, peak memory.

All at the paper's feature sizes (384 polylines x 20 points, 32 agents, ~420 KB a sample) on generated
synthetic cities, in a temporary folder that is removed at the end:

(d) ``pcm-lite preprocess`` samples/s with 1 and 2 worker processes on the same scenarios (the speed-up);
(e) samples/s read from the shards through the training ``DataLoader`` (0 and 2 loader workers) next to the
samples/s a training step consumes (lite and paper models on paper-size samples);
(f) peak resident memory (RSS) of a fresh process reading one whole epoch of a cache of >= 20,000 samples
through the training ``DataLoader``, and of a short lite training run on the same shards; the cache's size on
disk. ``quick``: 1,500 samples and 20 steps instead of 20,000 and 300 (a smoke run: the RSS goal needs the
full size).
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from pcm_lite.bench.train import throughput
from pcm_lite.config import get_config
from pcm_lite.data.dataset import collate
from pcm_lite.data.preprocess import preprocess
from pcm_lite.data.shards import ShardDataset
from pcm_lite.data.synthetic import make_dataset
from pcm_lite.model.pcm import build_model
from pcm_lite.training.loop import epoch_batches, train

GOAL_SPEEDUP = 1.8  #: preprocessing with 2 workers vs 1, on 2 cores
GOAL_EPOCH_GB, GOAL_TRAIN_GB = 1.5, 2.0  #: peak RSS goals
CITY = "gridtown"


def _paper_lite_config():
    """The lite model and training settings on the paper's feature sizes."""
    lite, paper = get_config("lite"), get_config("paper")
    return replace(lite, features=paper.features)


def _du(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.rglob("*") if p.is_file())


def _generate(out: Path, n: int, seed: int) -> Path:
    make_dataset(out, CITY, n, seed, jobs=2)
    return out


def _timed_preprocess(db: Path, out: Path, cfg, workers: int, shard_size: int) -> tuple[float, int, float]:
    """``(samples per wall s, samples, samples per CPU s of this process and its workers)``."""
    ru = resource.RUSAGE_CHILDREN
    t0, c0, k0 = time.perf_counter(), time.process_time(), resource.getrusage(ru)
    res = preprocess([db], out, cfg.features, workers=workers, shard_size=shard_size, progress=False)
    dt, k1 = time.perf_counter() - t0, resource.getrusage(ru)
    cpu = time.process_time() - c0 + (k1.ru_utime - k0.ru_utime) + (k1.ru_stime - k0.ru_stime)
    return res["samples"] / dt, res["samples"], res["samples"] / max(cpu, 1e-9)


def _child(args: list[str]) -> dict:
    """Run this module in a fresh process (its peak RSS is its own) and return the JSON it prints."""
    p = subprocess.run([sys.executable, "-m", "pcm_lite.bench.shards", *args], capture_output=True, text=True,
                       env={**os.environ, "OMP_NUM_THREADS": "1"})
    if p.returncode != 0:
        raise RuntimeError(f"bench child {args[0]} failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _peak_gb() -> tuple[float, float]:
    """Peak RSS (GB) of this process and of its largest finished child (ru_maxrss is in KB on Linux)."""
    k = 1e6 if sys.platform != "darwin" else 1e9
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / k
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / k
    return own, kids


def epoch_child(cache: str, workers: int) -> dict:
    """One epoch of the training loader over ``cache`` (batches of the lite preset, shuffled)."""
    torch.set_num_threads(1)
    cfg = _paper_lite_config()
    ds = ShardDataset(cache, cfg.features, verbose=False)
    batches = epoch_batches(list(range(len(ds))), cfg.train.batch_size, cfg.train.seed, 0)
    loader = torch.utils.data.DataLoader(ds, batch_sampler=batches, collate_fn=collate, num_workers=workers)
    t0, n = time.perf_counter(), 0
    for b in loader:
        n += len(b)
    dt = time.perf_counter() - t0
    own, kids = _peak_gb()
    return {"samples": n, "samples_per_s": n / dt, "peak_gb": own, "worker_peak_gb": kids}


def train_child(cache: str, steps: int, out: str) -> dict:
    """A short lite training run on ``cache`` (paper-size samples); its peak RSS and samples/s."""
    cfg = _paper_lite_config()
    res = train(cfg, [cache], out_dir=out, max_steps=steps, progress=False, threads=1)
    own, kids = _peak_gb()
    h = res["history"]
    sps = sum(x["train_samples_per_s"] for x in h) / max(len(h), 1)
    return {"steps": res["steps"], "samples_per_s": sps, "peak_gb": own, "worker_peak_gb": kids}


def run(quick: bool = False) -> dict:
    """Measure and print the cache rows; return the numbers."""
    cfg = _paper_lite_config()
    want = 1_500 if quick else 20_000
    steps = 20 if quick else 300
    out: dict = {}
    root = Path(tempfile.mkdtemp(prefix="pcm-lite-bench-"))
    try:
        # (d) 1 vs 2 workers on the same scenarios, at the paper's sizes
        small = _generate(root / "small", 24 if quick else 96, seed=7)
        r1, n1, c1 = _timed_preprocess(small, root / "c1", cfg, 1, 4)
        r2, _, c2 = _timed_preprocess(small, root / "c2", cfg, 2, 4)
        out.update({"preprocess_1w": r1, "preprocess_2w": r2, "speedup": r2 / r1,
                    "preprocess_1w_cpu": c1, "preprocess_2w_cpu": c2, "speedup_idle": 2 * c2 / c1})
        print(f"  preprocess, paper sizes, {n1} samples: 1 worker {r1:.1f} samples/s, 2 workers {r2:.1f} "
              f"samples/s: {r2 / r1:.2f}x (goal >= {GOAL_SPEEDUP}x on 2 idle cores); per CPU s {c1:.1f} and "
              f"{c2:.1f}: {2 * c2 / c1:.2f}x on idle cores (estimate)  load {os.getloadavg()[0]:.2f}",
              flush=True)
        per_scn = n1 / 96 if not quick else n1 / 24
        shutil.rmtree(root / "c1")
        shutil.rmtree(root / "c2")
        # (f) a big cache: >= want samples
        n_scn = int(want / max(per_scn, 1e-9) * 1.05) + 1
        t0 = time.perf_counter()
        big = _generate(root / "big", n_scn, seed=11)
        t_gen = time.perf_counter() - t0
        cache = root / "cache"
        rate, n, _ = _timed_preprocess(big, cache, cfg, 2, 100)
        size = _du(cache)
        out.update({"cache_samples": n, "cache_bytes": size, "preprocess_big_2w": rate})
        print(f"  cache: {n} samples from {n_scn} generated scenarios ({t_gen:.0f} s to generate), "
              f"{size / 1e9:.2f} GB on disk ({size / max(n, 1) / 1e3:.0f} KB a sample), preprocessed at "
              f"{rate:.1f} samples/s with 2 workers  load {os.getloadavg()[0]:.2f}", flush=True)
        # (e) + (f): one epoch through the training loader, in a fresh process
        for w in (0, 2):
            e = _child(["epoch", str(cache), str(w)])
            out[f"epoch_{w}w"] = e
            total = e["peak_gb"] + (e["worker_peak_gb"] * w)
            ok = "yes" if total < GOAL_EPOCH_GB else "NO"
            parts = f" + {w} x {e['worker_peak_gb']:.2f} GB workers = {total:.2f} GB (shared pages counted " \
                "in each)" if w else ""
            print(f"  epoch read, {e['samples']} samples, {w} loader workers: {e['samples_per_s']:.0f} "
                  f"samples/s; peak RSS {e['peak_gb']:.2f} GB{parts} (goal < {GOAL_EPOCH_GB} GB: {ok})  "
                  f"load {os.getloadavg()[0]:.2f}", flush=True)
        t = _child(["train", str(cache), str(steps), str(root / "run")])
        out["train"] = t
        ok = "yes" if t["peak_gb"] < GOAL_TRAIN_GB else "NO"
        print(f"  lite model training on the cache (paper-size samples), {t['steps']} steps: "
              f"{t['samples_per_s']:.0f} samples/s "
              f"consumed; peak RSS {t['peak_gb']:.2f} GB (goal < {GOAL_TRAIN_GB} GB: {ok})  load "
              f"{os.getloadavg()[0]:.2f}", flush=True)
        torch.manual_seed(0)
        paper = get_config("paper")
        p = throughput(build_model("pcm", paper), paper, 4, repeats=1 if quick else 2)
        out["paper_step_samples_per_s"] = p["samples_per_s"]
        read = out["epoch_0w"]["samples_per_s"]
        print(f"  training consumes: lite model {t['samples_per_s']:.0f} samples/s, paper PCM "
              f"{p['samples_per_s']:.1f} samples/s (batch 4, 1 process); the loader reads {read:.0f} "
              f"samples/s with no worker: "
              f"{'never stalls' if read >= t['samples_per_s'] else 'STALLS'} the trainer (goal: read >= "
              f"consumed)", flush=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    print(f"  removed {root}")
    return out


if __name__ == "__main__":
    kind, *rest = sys.argv[1:]
    if kind == "epoch":
        print(json.dumps(epoch_child(rest[0], int(rest[1]))))
    else:
        print(json.dumps(train_child(rest[0], int(rest[1]), rest[2])))
