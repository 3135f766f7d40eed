"""Real data as the unseen domain: one reader for every command, benchmark-style targets and windows, the
motion split, splits by recording (no leakage) and ``reproduce --real``'s grouping.

Tests marked by the ``real_dir`` fixture use ``../shared/scenarionet-real`` and skip without it; the others
build small synthetic-style databases.
"""

from __future__ import annotations

import dataclasses
import random
import re
from collections import Counter

import numpy as np
import pytest

from pcm_lite.cli import main as cli
from pcm_lite.cli.inspect import collect_stats
from pcm_lite.config import FeatureConfig
from pcm_lite.data import scenarionet as sn
from pcm_lite.data.canonical import canonicalize
from pcm_lite.data.dataset import ScenarioDataset, scene_key, shared_scenes
from pcm_lite.data.features import SKIP_REASONS, anchor_steps, featurize_scenario, target_selection
from pcm_lite.evaluation.motion import motion_labels, motion_table
from pcm_lite.experiments.real import real_domains
from pcm_lite.training.loop import split_by_scenario


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    """Feature caches of these tests go to a temporary folder, not the repo's .cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


def long_scene(make, index: int = 0, length: int = 200, dataset: str = "pcm-synthetic") -> dict:
    """A 20 s raw scenario without tracks_to_predict or a current time (like a full nuScenes scene)."""
    raw = make(index, length=length)
    raw["metadata"]["tracks_to_predict"] = {}
    raw["metadata"].pop("current_time_index", None)
    raw["metadata"]["dataset"] = dataset
    return raw


# ----------------------------------------------------------------------------------------------------------
# windows and targets


def test_a_20s_scene_gives_a_window_every_second(tiny_raw_scenario):
    sc = canonicalize(long_scene(tiny_raw_scenario))
    cfg = FeatureConfig()  # anchor_stride 10 steps = 1 s
    anchors = anchor_steps(sc, cfg)
    assert anchors[0] == 20 and np.all(np.diff(anchors) == 10) and anchors[-1] + cfg.future_steps < 200
    assert len(anchors) >= 10
    samples, skipped = featurize_scenario(sc, cfg)
    per_track = Counter(s["meta"]["track_id"] for s in samples)
    assert per_track["0"] == per_track["1"] == len(anchors)  # the two cars valid all along
    assert sorted({s["meta"]["anchor"] for s in samples}) == anchors
    assert all(s["target_mask"].all() for s in samples)  # benchmark rule: valid over the whole future
    assert "partial_future" in skipped  # car 2 leaves at step 70
    # stride 0 is the old behaviour: one window
    assert anchor_steps(sc, dataclasses.replace(cfg, anchor_stride=0)) == [20]
    with pytest.raises(ValueError, match="anchor_stride"):
        anchor_steps(sc, dataclasses.replace(cfg, anchor_stride=-1))


def test_files_with_tracks_to_predict_keep_their_one_window(tiny_raw_scenario):
    sc = canonicalize(tiny_raw_scenario(0, length=200))  # tracks_to_predict "1", "2"; current_time_index 20
    for rule in ("benchmark", "all"):
        targets, _ = target_selection(sc, dataclasses.replace(FeatureConfig(), target_rule=rule))
        assert targets == [("1", 20), ("2", 20)]


def test_benchmark_rule_drops_parked_cars_and_all_keeps_them(tiny_raw_scenario):
    raw = long_scene(tiny_raw_scenario)
    st = raw["tracks"]["1"]["state"]
    st["position"][:] = st["position"][0]  # car 1 parked
    st["velocity"][:] = 0.0
    sc = canonicalize(raw)
    bench, sk = target_selection(sc, FeatureConfig())
    assert "1" not in {t for t, _ in bench}
    assert sk["stationary_target"] == len(anchor_steps(sc, FeatureConfig()))  # once per window
    every, _ = target_selection(sc, FeatureConfig(target_rule="all", anchor_stride=0))
    assert ("1", 20) in every
    assert {"partial_future", "stationary_target"} <= set(SKIP_REASONS)
    with pytest.raises(ValueError, match="target_rule"):
        target_selection(sc, FeatureConfig(target_rule="nearest"))


def test_motion_labels_and_table():
    T = 60
    t = np.arange(1, T + 1)[:, None] * 0.1  # (T, 1) seconds
    still = np.zeros((T, 2)) + [0.5, 0.0]  # 0.5 m: stationary
    slow = np.concatenate([3.0 * t, 0 * t], 1)  # 3 m/s straight
    fast = np.concatenate([12.0 * t, 0 * t], 1)  # 12 m/s straight
    ang = np.radians(60.0) * t / t[-1]  # heading turns by 60 degrees
    turn = np.cumsum(np.concatenate([np.cos(ang), np.sin(ang)], 1) * 1.0, axis=0)  # 10 m/s
    target = np.stack([still, slow, fast, turn])  # (4, T, 2)
    mask = np.ones((4, T), dtype=bool)
    mask[1, 30:] = False  # a shorter future: speed over the observed part
    speed, path = motion_labels(target, mask)
    assert list(speed) == ["stationary", "slow", "moving", "moving"]
    assert list(path) == ["-", "straight", "straight", "turning"]
    table = motion_table({"minFDE6": np.array([0.1, 1.0, 2.0, np.nan])}, speed, path)
    assert table["moving"]["n"] == 2 and table["moving"]["minFDE6"] == pytest.approx(2.0)  # NaN left out
    assert table["all"]["n"] == 4 and table["stationary"]["share"] == pytest.approx(0.25)
    assert table["turning"]["n"] == 1 and np.isnan(table["turning"]["minFDE6"])


# ----------------------------------------------------------------------------------------------------------
# no leakage: windows of one recording stay on one side


def test_split_keeps_every_window_of_a_recording_together(tmp_path, tiny_raw_scenario):
    sn.write_dataset(tmp_path / "db", [long_scene(tiny_raw_scenario, i) for i in range(6)])
    ds = ScenarioDataset(tmp_path / "db", FeatureConfig(), verbose=False)
    metas = list(ds.meta)
    # nuScenes prediction windows: several files of one scene
    metas += [{"dataset": "nuscenes", "city": "boston", "scenario_id": f"scene-0103_{i}_{j}"}
              for i in range(3) for j in range(4)]
    assert len({scene_key(m) for m in metas}) == 7
    for fraction in (0.2, 0.34, 0.5):
        train, val = split_by_scenario(metas, fraction)
        assert train and val and sorted(train + val) == list(range(len(metas)))
        leak = shared_scenes([metas[i] for i in train], [metas[i] for i in val])
        assert not leak, f"recordings on both sides at val_fraction {fraction}: {leak}"
    # the check does catch a split by sample, which puts windows of one scene on both sides
    idx = list(range(len(metas)))
    random.Random(0).shuffle(idx)
    assert shared_scenes([metas[i] for i in idx[::2]], [metas[i] for i in idx[1::2]])


# ----------------------------------------------------------------------------------------------------------
# one reader: the same folders for every command


def test_every_command_accepts_a_parent_and_a_summaryless_folder(tmp_path, tiny_raw_scenario, capsys):
    parent = tmp_path / "converted"
    sn.write_dataset(parent / "part_0", [tiny_raw_scenario(i) for i in range(2)])
    sn.write_dataset(parent / "part_1", [tiny_raw_scenario(i) for i in range(2, 5)])
    (parent / "part_1" / sn.SUMMARY_FILE).unlink()  # sd_*.pkl only
    (parent / "part_1" / sn.MAPPING_FILE).unlink()
    code = cli.main(["inspect", str(parent), "--no-progress"])
    out = capsys.readouterr().out
    assert code == 0 and "2 ScenarioNet databases, 5 scenarios read of 5 listed" in out
    for folder, n in ((parent, 5), (parent / "part_1", 3)):
        code = cli.main(["evaluate", "--baseline", "cv", "--data", str(folder), "--out", str(tmp_path / "e")])
        out = capsys.readouterr().out
        assert code == 0 and re.search(rf"samples from {n} scenarios", out), out
        assert "motion split" in out and "| moving |" in out
    assert len(real_domains([parent])["pcm-synthetic"]) == 2


def test_missing_files_name_the_flag_in_the_cli_and_the_parameter_in_the_library(tmp_path, tiny_raw_scenario,
                                                                                 capsys):
    db = tmp_path / "db"
    names = sn.write_dataset(db, [tiny_raw_scenario(i) for i in range(3)])
    (db / names[1]).unlink()
    with pytest.raises(sn.MissingScenarioFilesError, match="skip_missing=True"):
        sn.read_dataset_summary(db)
    code = cli.main(["inspect", str(db), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--skip-missing" in err and "skip_missing" not in err.replace("--skip-missing", "")
    code = cli.main(["inspect", str(tmp_path), "--skip-missing", "--no-progress"])  # the parent too
    assert code == 0 and "2 read of 3 listed" in capsys.readouterr().out
    code = cli.main(["inspect", str(tmp_path / "cache" / "nothing"), "--no-progress"])
    assert code == 2


def test_real_folders_give_the_same_scenario_count_everywhere(real_dir, capsys, tmp_path):
    folders = [real_dir, *sorted(p for p in real_dir.iterdir() if p.is_dir())]
    cfg = FeatureConfig()
    domains_total = 0
    for folder in folders:
        dbs = sn.resolve_databases(folder)
        read = sum(collect_stats(db, progress=False)["read"] for db in dbs)  # what inspect counts
        code = cli.main(["inspect", str(folder), "--no-progress"])
        out = capsys.readouterr().out
        assert code == 0 and (f"{read} read of {read} listed" in out or f"{read} scenarios read" in out), out
        ds = ScenarioDataset(folder, cfg, verbose=False)  # what evaluate and train read
        assert ds.num_scenarios == read, folder.name
        dom = real_domains([folder])  # what reproduce --real reads
        assert sum(len(sn.resolve_databases(d)) for dbs_ in dom.values() for d in dbs_) == len(dbs)
        if folder == real_dir:
            domains_total = read
            assert set(dom) == {"waymo", "nuscenes"}
    assert domains_total == 11
    code = cli.main(["evaluate", "--baseline", "cv", "--data", str(real_dir), "--out", str(tmp_path / "ev")])
    out = capsys.readouterr().out
    assert code == 0 and "samples from 11 scenarios in 4 folders" in out
    rows = dict(re.findall(r"^\| (stationary|slow|moving) \| (\d+) \|", out, flags=re.M))
    assert set(rows) == {"stationary", "slow", "moving"} and sum(map(int, rows.values())) > 0


def test_real_20s_scenes_give_at_least_10_windows(real_dir):
    cfg = FeatureConfig()
    for folder in ("waymo-trafficgen-20s", "nuscenes-mini"):
        for sc in sn.iter_scenarios(real_dir / folder):
            assert sc.length >= 196 and len(anchor_steps(sc, cfg)) >= 10, (folder, sc.id, sc.length)
