"""Tests of pcm_lite.data.dataset: building, the cache (hit, invalidation, corruption), skips, collate."""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pcm_lite.config import FeatureConfig, paper
from pcm_lite.data import features
from pcm_lite.data.batch import F_A, F_M, Batch
from pcm_lite.data.dataset import FIELDS, ScenarioDataset, collate, make_loader
from pcm_lite.data.scenarionet import write_dataset


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path, monkeypatch):
    """Every test gets its own empty cache folder."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def db(tmp_path, tiny_raw_scenario) -> Path:
    """Four tiny scenarios (2 targets each: tracks_to_predict '1' and '2')."""
    folder = tmp_path / "db"
    write_dataset(folder, [tiny_raw_scenario(i) for i in range(4)])
    return folder


def _cache_files(tmp_path) -> list[Path]:
    return sorted((tmp_path / "cache" / "features").glob("*.npz"))


def _counting(monkeypatch) -> list:
    """Monkeypatch featurize_scenario with a wrapper that records each call."""
    calls = []
    real = features.featurize_scenario

    def wrapper(sc, cfg, **kw):
        calls.append(sc.id)
        return real(sc, cfg, **kw)

    monkeypatch.setattr(features, "featurize_scenario", wrapper)
    return calls


def test_build_report_and_groups(db, capsys):
    ds = ScenarioDataset(db, FeatureConfig())
    assert len(ds) == 8 and ds.num_scenarios == 4
    out = capsys.readouterr().out
    assert out.count("8 samples from 4 scenarios in 1 folders; skipped: ") == 1
    assert re.match(r"8 samples from 4 scenarios in 1 folders; skipped: none", ds.report())
    assert ds.groups("city") == ["testville"] * 8 and set(ds.groups("scenario_id")) == {f"tiny-{i}" for i in
                                                                                       range(4)}
    s = ds[3]
    assert set(s) == set(FIELDS) | {"meta"}
    assert s["agents"].dtype == np.float32 and s["agents_mask"].dtype == np.bool_
    assert s["meta"]["track_id"] in {"1", "2"} and ds[-1]["meta"] == ds.meta[-1]
    with pytest.raises(IndexError):
        ds[8]


def test_cache_hit_does_not_featurise_again(db, monkeypatch, tmp_path):
    cfg = FeatureConfig()
    a = ScenarioDataset(db, cfg, verbose=False)
    assert a.shards_built == 1 and len(_cache_files(tmp_path)) == 1

    def boom(*args, **kw):
        raise AssertionError("featurised although the cache is fresh")

    monkeypatch.setattr(features, "featurize_scenario", boom)
    b = ScenarioDataset(db, cfg, verbose=False)
    assert b.shards_loaded == 1 and b.shards_built == 0 and len(b) == len(a)
    for i in range(len(a)):
        for k in FIELDS:
            assert np.array_equal(a[i][k], b[i][k]), k
        assert a[i]["meta"] == b[i]["meta"]
    assert b.skipped == a.skipped and b.num_scenarios == a.num_scenarios
    # the cache is plain arrays: it loads with allow_pickle=False and holds no object arrays
    with np.load(_cache_files(tmp_path)[0], allow_pickle=False) as z:
        assert all(z[k].dtype != object for k in z.files)
    # cache=False neither reads nor writes
    with pytest.raises(AssertionError, match="featurised"):
        ScenarioDataset(db, cfg, cache=False, verbose=False)


def test_cache_invalidated_by_config_and_folder_changes(db, monkeypatch, tmp_path, tiny_raw_scenario):
    calls = _counting(monkeypatch)
    ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(calls) == 4
    small = dataclasses.replace(FeatureConfig(), max_polylines=8)
    ds = ScenarioDataset(db, small, verbose=False)
    assert len(calls) == 8 and ds[0]["map"].shape[0] == 8 and len(_cache_files(tmp_path)) == 2
    ScenarioDataset(db, small, verbose=False)
    assert len(calls) == 8  # now cached
    # a rewritten scenario file (new mtime/size) makes the shard stale
    time.sleep(0.01)
    write_dataset(db, [tiny_raw_scenario(i) for i in range(5)])
    ds = ScenarioDataset(db, small, verbose=False)
    assert len(calls) == 13 and len(ds) == 10
    # a corrupt cache file is rebuilt, not trusted
    for p in _cache_files(tmp_path):
        p.write_bytes(b"not a zip file")
    ds = ScenarioDataset(db, small, verbose=False)
    assert len(calls) == 18 and len(ds) == 10 and ds.shards_built == 1


def test_unreadable_and_missing_files_are_counted(db, tmp_path):
    files = sorted(db.glob("sd_*.pkl"))
    files[0].write_bytes(b"\x80\x04garbage")  # truncated pickle
    os.remove(files[1])
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert ds.skipped["unreadable_scenario"] == 1 and ds.skipped["missing_file"] == 1
    assert len(ds) == 4 and ds.num_scenarios == 2
    assert "1 unreadable_scenario" in ds.report() and "1 missing_file" in ds.report()


def test_target_skips_reach_the_report(tmp_path, tiny_raw_scenario):
    raw = tiny_raw_scenario(0)
    raw["metadata"]["tracks_to_predict"]["3"] = {"track_index": 3, "track_id": "3", "difficulty": 0,
                                                 "object_type": "PEDESTRIAN"}
    write_dataset(tmp_path / "db2", [raw])
    ds = ScenarioDataset(tmp_path / "db2", FeatureConfig(), verbose=False)
    assert len(ds) == 2 and ds.skipped["not_predict_type"] == 1
    assert "skipped: 1 not_predict_type" in ds.report()


@pytest.mark.parametrize("cfg", [FeatureConfig(), paper().features], ids=["lite", "paper"])
def test_collate_shapes_match_batch_contract(db, cfg):
    ds = ScenarioDataset(db, cfg, verbose=False)
    b = collate([ds[i] for i in range(3)])
    assert isinstance(b, Batch) and len(b) == 3
    A, P, L = cfg.max_agents, cfg.max_polylines, cfg.polyline_points
    assert b.agents.shape == (3, A, 21, F_A) and b.agents.dtype == torch.float32
    assert b.agents_mask.shape == (3, A, 21) and b.agents_mask.dtype == torch.bool
    assert b.map.shape == (3, P, L, F_M) and b.map_mask.shape == (3, P, L) and b.map_mask.dtype == torch.bool
    assert b.state0.shape == (3, 4) and b.target.shape == (3, 60, 2) and b.target_mask.shape == (3, 60)
    assert b.target_mask.dtype == torch.bool and len(b.meta) == 3
    assert torch.all(b.state0[:, :3] == 0) and torch.all(b.state0[:, 3] > 5)  # tiny tracks drive 8-9 m/s


def test_two_folders_and_workers_give_the_same_batches(db, tmp_path, tiny_raw_scenario):
    other = tmp_path / "db_b"
    write_dataset(other, [tiny_raw_scenario(i, city="otherville") for i in range(10, 13)])
    ds = ScenarioDataset([db, other], FeatureConfig(), verbose=False)
    assert len(ds) == 14 and ds.report().startswith("14 samples from 7 scenarios in 2 folders")
    assert set(ds.groups("city")) == {"testville", "otherville"}
    pickle.loads(pickle.dumps(ds))  # picklable for spawn-started workers
    runs = []
    for workers in (0, 2):
        loader = make_loader(ds, batch_size=4, shuffle=True, num_workers=workers, seed=3)
        runs.append(list(loader))
    assert [len(b) for b in runs[0]] == [4, 4, 4, 2]
    for b0, b2 in zip(*runs):
        assert [m["track_id"] + m["scenario_id"] for m in b0.meta] == [m["track_id"] + m["scenario_id"]
                                                                         for m in b2.meta]
        for f in FIELDS:
            assert torch.equal(getattr(b0, f), getattr(b2, f)), f
    unshuffled = [m["scenario_id"] for b in make_loader(ds, 4) for m in b.meta]
    shuffled = [m["scenario_id"] for b in runs[0] for m in b.meta]
    assert unshuffled == [m["scenario_id"] for m in ds.meta] and shuffled != unshuffled


def test_real_waymo_folders(real_dir):
    """The three real Waymo databases (their variants of the format) each give finite, canonical samples."""
    folders = sorted(p for p in real_dir.iterdir() if p.is_dir() and p.name.startswith("waymo"))
    assert len(folders) == 3
    ds = ScenarioDataset(folders, FeatureConfig(), verbose=False)
    per_folder = {Path(m["source"]).parent.name for m in ds.meta}
    assert per_folder == {f.name for f in folders}  # every folder gives samples
    b = collate([ds[i] for i in range(len(ds))])
    for f in ("agents", "map", "state0", "target"):
        assert torch.isfinite(getattr(b, f)).all(), f
    assert torch.all(b.agents_mask[:, 0, -1]) and torch.all(b.agents[:, 0, -1, :2].abs() < 1e-3)
    assert torch.all(b.agents[~b.agents_mask] == 0) and torch.all(b.map[~b.map_mask] == 0)
    assert torch.all(b.target[~b.target_mask] == 0)
    assert torch.all(b.target_mask.sum(1) >= 10) and b.map_mask.any(dim=(1, 2)).all()
    assert {m["dataset"] for m in ds.meta} == {"waymo"}
    anchors = {f.name: {m["anchor"] for m in ds.meta if Path(m["source"]).parent.name == f.name}
               for f in folders}
    assert anchors["waymo-metadrive-assets"] == {20}  # tracks_to_predict: the file's one window
    for name in ("waymo-scenarionet-overpass", "waymo-trafficgen-20s"):  # 20 s files: a window every 1 s
        assert len(anchors[name]) >= 10 and anchors[name] <= set(range(20, 140, 10)), (name, anchors[name])


def test_real_nuscenes_folder(real_dir):
    """The newest converter's nuScenes scenes (interpolated to 10 Hz, full 20 s) read like the Waymo ones."""
    folder = real_dir / "nuscenes-mini"
    if not folder.is_dir():
        pytest.skip("no nuscenes-mini folder in ../shared/scenarionet-real")
    ds = ScenarioDataset([folder], FeatureConfig(), verbose=False)
    assert len(ds) > 0 and {m["dataset"] for m in ds.meta} == {"nuscenes"}
    assert len({m["scenario_id"] for m in ds.meta}) == 2  # both scenes give samples
    b = collate([ds[i] for i in range(len(ds))])
    for f in ("agents", "map", "state0", "target"):
        assert torch.isfinite(getattr(b, f)).all(), f
    assert torch.all(b.agents[:, 0, -1, :2].abs() < 1e-3) and b.map_mask.any(dim=(1, 2)).all()


def test_bundled_sample_data():
    from pcm_lite.paths import sample_dir

    folders = sorted(p for p in sample_dir().glob("*/test") if p.is_dir())
    if not folders:
        pytest.skip("data/sample not generated")
    ds = ScenarioDataset(folders, FeatureConfig(), verbose=False)
    assert set(ds.groups("city")) == {f.parent.name for f in folders}  # every city gives samples
    b = collate([ds[i] for i in range(0, len(ds), max(1, len(ds) // 64))])
    assert torch.isfinite(b.agents).all() and torch.isfinite(b.map).all() and torch.isfinite(b.target).all()
    assert torch.all(b.agents[:, 0, -1, :2].abs() < 1e-3) and torch.all(b.agents[:, 0, -1, 3] > 0.999)
    assert torch.all(b.agents[~b.agents_mask] == 0) and torch.all(b.map[~b.map_mask] == 0)
    assert b.map_mask.any(dim=(1, 2)).all() and (b.state0[:, 3] >= -1).all()
