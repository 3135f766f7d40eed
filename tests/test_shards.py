"""Tests of the preprocessed cache: pcm_lite.data.preprocess (parallel, resumable, atomic) and
pcm_lite.data.shards (the streaming dataset), and of the commands that take a cache folder as --data."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import make_tiny_raw_scenario

from pcm_lite.cli.main import main
from pcm_lite.config import Config, FeatureConfig, ModelConfig, TrainConfig
from pcm_lite.data.dataset import FIELDS, ScenarioDataset, make_loader
from pcm_lite.data.preprocess import preprocess
from pcm_lite.data.scenarionet import write_dataset
from pcm_lite.data.shards import (
    MOTION_CATEGORIES,
    CacheError,
    ShardDataset,
    check_shard,
    is_cache,
    motion_category,
    open_dataset,
)
from pcm_lite.training.loop import train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def db(tmp_path: Path) -> Path:
    """A database of 7 tiny scenarios, one of them a corrupt file (a counted skip)."""
    folder = tmp_path / "db"
    write_dataset(folder, [make_tiny_raw_scenario(i) for i in range(7)])
    victim = sorted(folder.glob("sd_*.pkl"))[3]
    victim.write_bytes(b"not a pickle")
    return folder


def tree(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` (relative path -> hash), lock file excluded."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file() and not p.name.endswith(".lock")}


def test_cache_has_the_in_memory_samples_in_the_same_order(db, tmp_path):
    res = preprocess([db], tmp_path / "cache", workers=1, shard_size=2, progress=False)
    assert res["shards"] == 4 and res["built"] == 4
    ds, ref = ShardDataset(tmp_path / "cache", verbose=False), ScenarioDataset(db, cache=False, verbose=False)
    assert len(ds) == len(ref) > 0
    for i in range(len(ref)):
        a, b = ds[i], ref[i]
        for k in FIELDS:
            np.testing.assert_array_equal(a[k], b[k], err_msg=f"sample {i} field {k}")
        assert a["meta"] == b["meta"]
    assert ds.skipped == ref.skipped and ds.skipped["unreadable_scenario"] == 1
    assert [d["file"] for d in ds.skipped_files] == [d["file"] for d in ref.skipped_files]
    assert ds.num_scenarios == ref.num_scenarios and ds.groups("city") == ref.groups("city")
    assert ds.report().split(" (")[0] == ref.report().split(" (")[0]
    assert list(ds.meta) == ref.meta
    # through DataLoader workers (each opens its own files), shuffled with the same seed
    got = [b.meta for b in make_loader(ds, batch_size=3, shuffle=True, num_workers=2, seed=5)]
    want = [b.meta for b in make_loader(ref, batch_size=3, shuffle=True, num_workers=0, seed=5)]
    assert got == want
    assert open_dataset([tmp_path / "cache"], verbose=False).__class__ is ShardDataset
    assert is_cache(tmp_path / "cache") and not is_cache(db)


def test_worker_count_and_kills_leave_the_same_bytes(db, tmp_path):
    """2 workers == 1 worker; a kill -9 inside a shard's write or before the index, then a rerun, gives the
    same files as an uninterrupted run, and a killed run never leaves a shard or an index that reads."""
    preprocess([db], tmp_path / "one", workers=1, shard_size=2, progress=False)
    preprocess([db], tmp_path / "two", workers=2, shard_size=2, progress=False)
    want = tree(tmp_path / "one")
    assert tree(tmp_path / "two") == want
    script = textwrap.dedent("""
        import os, signal, sys
        import pcm_lite.data.preprocess as pre
        import pcm_lite.data.shards as sh
        db, out, where, n = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
        calls = [0]
        def die_after(fn):
            def wrapped(*a, **k):
                calls[0] += 1
                if calls[0] > n:
                    os.kill(os.getpid(), signal.SIGKILL)
                return fn(*a, **k)
            return wrapped
        if where == "shard":
            sh._write_file = die_after(sh._write_file)
        else:
            pre.atomic_write_text = die_after(pre.atomic_write_text)
        pre.preprocess([db], out, workers=1, shard_size=2, progress=False)
    """)
    for where, n in (("shard", 16), ("index", 0)):  # 16 files: inside the second shard's write
        out = tmp_path / f"killed-{where}"
        p = subprocess.run([sys.executable, "-c", script, str(db), str(out), where, str(n)], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == -9, p.stderr
        assert not (out / "index.json").exists()
        with pytest.raises(CacheError, match="index.json"):
            ShardDataset(out, verbose=False)
        for shard in (out / "shards").iterdir():
            if not shard.name.startswith("."):
                check_shard(shard, FeatureConfig())  # every shard in place is whole
        if where == "shard":
            assert any(p.name.startswith(".") for p in (out / "shards").iterdir())  # the half one, hidden
        res = preprocess([db], out, workers=1, shard_size=2, progress=False)
        assert res["reused"] == (1 if where == "shard" else 4)
        assert tree(out) == want


def test_a_change_rebuilds_only_what_it_touches(db, tmp_path):
    cache = tmp_path / "cache"
    preprocess([db], cache, shard_size=2, progress=False)
    f = sorted(db.glob("sd_*.pkl"))[5]  # in the third shard
    st = f.stat()
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    res = preprocess([db], cache, shard_size=2, progress=False)
    assert (res["built"], res["reused"]) == (1, 3)
    other = dataclasses.replace(FeatureConfig(), max_polylines=8)
    with pytest.raises(CacheError, match=r"index\.json: config: .*max_polylines=64"):
        ShardDataset(cache, other, verbose=False)
    res = preprocess([db], cache, other, shard_size=2, progress=False)
    assert res["built"] == 4
    assert ShardDataset(cache, other, verbose=False)[0]["map"].shape[0] == 8


def test_a_truncated_shard_is_refused_naming_file_and_field_then_rebuilt(db, tmp_path):
    cache = tmp_path / "cache"
    preprocess([db], cache, shard_size=2, progress=False)
    victim = sorted((cache / "shards").iterdir())[1] / "map.npy"
    with open(victim, "r+b") as fh:
        fh.truncate(victim.stat().st_size - 100)
    ds = ShardDataset(cache, verbose=False)
    with pytest.raises(CacheError, match=r"map\.npy: map: .*truncated"):
        [ds[i] for i in range(len(ds))]
    with pytest.raises(CacheError, match=r"map\.npy: map: .*truncated"):
        check_shard(victim.parent, FeatureConfig())
    assert preprocess([db], cache, shard_size=2, progress=False)["built"] == 1
    ds = ShardDataset(cache, verbose=False)
    assert len([ds[i] for i in range(len(ds))]) == len(ds)


def tiny_config() -> Config:
    feats = FeatureConfig(max_agents=4, max_polylines=8, polyline_points=4)
    model = ModelConfig(d=16, num_latents=4, dec_layers=1, ode_hidden=16, ode_layers=2, num_heads=2)
    return Config(name="lite", features=feats, model=model,
                  train=TrainConfig(epochs=2, batch_size=4, lr=3e-3, val_fraction=0.2, seed=0))


def test_training_on_the_cache_is_training_on_the_folders(db, tmp_path):
    cfg = tiny_config()
    torch.set_num_threads(1)
    preprocess([db], tmp_path / "cache", cfg.features, shard_size=3, progress=False)
    a = train(cfg, [db], out_dir=tmp_path / "a", max_steps=4, progress=False)
    b = train(cfg, [tmp_path / "cache"], out_dir=tmp_path / "b", max_steps=4, progress=False)
    for key in ("train_loss", "val_minADE6", "val_brier_minFDE"):
        assert [h[key] for h in a["history"]] == [h[key] for h in b["history"]], key
    assert (a["n_train"], a["n_val"]) == (b["n_train"], b["n_val"])
    # the same data fingerprint: a run trained on folders resumes on their cache
    sa = torch.load(tmp_path / "a" / "last.pt", weights_only=True)["data"]
    sb = torch.load(tmp_path / "b" / "last.pt", weights_only=True)["data"]
    assert sa == sb


def test_commands_take_a_cache_folder(db, tmp_path, capsys):
    cache = tmp_path / "cache"
    assert main(["preprocess", str(db), "--out", str(cache), "--workers", "2", "--shard-size", "3",
                 "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "3 shards (3 built, 0 already done)" in out and "1 unreadable_scenario" in out
    assert main(["train", "--data", str(cache), "--max-steps", "1", "--epochs", "1", "--batch-size", "4",
                 "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    assert (tmp_path / "run" / "last.pt").is_file()
    assert main(["evaluate", "--baseline", "cv", "--data", str(cache), "--out", str(tmp_path / "ev")]) == 0
    capsys.readouterr()
    assert main(["preprocess", str(tmp_path / "nowhere"), "--out", str(cache)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nowhere does not exist" in err[0]
    assert main(["train", "--data", str(cache), "--config", "paper", "--out", str(tmp_path / "r2"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("pcm-lite train: error: ") and "index.json: config: built with" in err[-1]
    assert "preprocess --config" in err[-1]


def test_motion_categories():
    T = 60
    t = np.arange(1, T + 1)[:, None] * 0.1
    straight = np.concatenate([8 * t, 0 * t], 1)  # (T, 2)
    ang = np.linspace(0, np.pi / 2, T)[:, None]
    left = np.concatenate([40 * np.sin(ang), 40 * (1 - np.cos(ang))], 1)
    still = np.concatenate([0.01 * t, 0 * t], 1)
    crawl = np.concatenate([1 * t, 0 * t], 1)
    target = np.stack([straight, left, still, crawl, straight])  # (5, T, 2)
    mask = np.ones((5, T), dtype=bool)
    mask[4] = False
    got = [MOTION_CATEGORIES[c] for c in motion_category(target, mask)]
    assert got == ["moving_straight", "moving_turning", "stationary", "slow_straight", "unknown"]


def test_motion_categories_are_the_evaluations_motion_classes():
    motion = pytest.importorskip("pcm_lite.evaluation.motion")
    g = np.random.default_rng(0)
    target = np.cumsum(g.normal(0.3, 0.6, (400, 60, 2)), axis=1)  # (N, T, 2)
    mask = g.random((400, 60)) > 0.3
    mask[:20] = False
    speed, path = motion.motion_labels(target, mask)
    want = [s if s in ("unknown", "stationary") else f"{s}_{p}" for s, p in zip(speed, path)]
    assert [MOTION_CATEGORIES[c] for c in motion_category(target, mask)] == want
