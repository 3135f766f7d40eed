"""Hostile or implausible inputs a reviewer's probe found: each ends in a one-line error or a counted skip.

Every hostile file is built here in ``tmp_path`` (none is committed):

1. physically implausible values (a finite 1e30 in a future position, a velocity, a length or width; a whole
   scene 1e30 m from the origin): the file is one counted ``implausible_value`` skip naming file and field;
2. one map feature 10^12 m away: dropped and counted, and the map reference no longer follows it (the
   samples and the ground truth's off-road rate are those of the scene without it);
3. containment: a ``dataset_mapping.pkl`` value ``../../outside``, a mapped sub-folder that is a symbolic
   link leading out, and a preprocess cache whose index names shards or a sample table outside it, or whose
   shard is a link leading out: refused, naming the file;
4. checkpoints: an expanded view (``torch.zeros(1).expand(31623, 31623)``), many views of one storage,
   wrong shapes and a config asking for d = 16384 are refused from metadata alone, before any full-tensor
   operation and before the model is built;
5. the preprocess lock is an OS lock (a killed holder never blocks the next run), and a transient
   ``MemoryError`` is counted for the run but never cached;
6. bounded work per file: 30 tracks sharing one 25,000-step state (1 MB, 74,760 windows) are one
   ``too_many_samples`` skip before any sample is built (peak memory measured), a 10 MB scenario id (or a
   long track id, dataset or city) one ``too_long_string`` skip; a full disk or a short write in
   ``preprocess`` is one line naming the file, ``make-data --jobs 40`` starts no more workers than
   scenarios, and a same-size rewrite with its mtime set back is not served from the feature cache.
"""

from __future__ import annotations

import builtins
import json
import multiprocessing as mp
import os
import pickle
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import add_files

from pcm_lite.cli.inspect import collect_stats
from pcm_lite.cli.main import main
from pcm_lite.config import FeatureConfig, lite
from pcm_lite.data import canonical, safe_globals, safe_pickle
from pcm_lite.data import dataset as dataset_module
from pcm_lite.data import scenarionet as sn
from pcm_lite.data import shards as shards_module
from pcm_lite.data import targets as targets_module
from pcm_lite.data.dataset import ScenarioDataset, collate
from pcm_lite.data.features import featurize_scenario
from pcm_lite.data.limits import ReadLimits
from pcm_lite.data.preprocess import LOCK_FILE, CacheLockedError, preprocess
from pcm_lite.data.shards import CacheError, ShardDataset
from pcm_lite.evaluation.metrics import offroad_share
from pcm_lite.model.checkpoint import (
    CONFIG_BOUNDS,
    CheckpointError,
    load_checkpoint,
    read_checkpoint,
    save_checkpoint,
)
from pcm_lite.model.pcm import build

MB = 2**20


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path, monkeypatch):
    """Every test gets its own empty feature cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


@pytest.fixture
def db(tmp_path, tiny_raw_scenario) -> Path:
    """Three good tiny scenarios (2 targets each: 6 samples)."""
    folder = tmp_path / "db"
    sn.write_dataset(folder, [tiny_raw_scenario(i) for i in range(3)])
    return folder


def one_line_cli(capsys, argv: list[str]) -> str:
    """Run ``pcm-lite argv``; it must fail with exit code 2 and one line on stderr, no traceback."""
    code = main(argv)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


# ----------------------------------------------------------------------------------- 1. implausible values


def _future_position(raw):
    raw["tracks"]["1"]["state"]["position"][50, 0] = 1e30  # a valid future step of a target


def _velocity(raw):
    raw["tracks"]["1"]["state"]["velocity"][30, 1] = 1e30


def _length(raw):
    raw["tracks"]["1"]["state"]["length"][25] = 1e30


def _width(raw):
    raw["tracks"]["2"]["state"]["width"][40] = 1e30


def _negative_length(raw):
    raw["tracks"]["3"]["state"]["length"][10] = -0.6


def _size_array(raw):  # the (T, 3) size variant: the key named is the one the file has
    st = raw["tracks"]["1"]["state"]
    st["size"] = np.stack([st.pop("length"), st.pop("width"), st.pop("height")], axis=1)
    st["size"][33, 1] = 1e30


def _far_scene(raw):  # every position and map point shifted by 1e30: consistent, but no scene is there
    for tr in raw["tracks"].values():
        tr["state"]["position"][:, :2] += 1e30
    for f in raw["map_features"].values():
        pts = f.get("polyline", f.get("polygon"))
        pts[:, :2] += 1e30


IMPLAUSIBLE = {
    "1e30 future position": (_future_position, "tracks/1/state/position",
                             "at valid step 50 is implausible (ReadLimits.max_position_offset = 100000 m)"),
    "1e30 velocity": (_velocity, "tracks/1/state/velocity", "speed (m/s) 1e+30 at valid step 30"),
    "1e30 length": (_length, "tracks/1/state/length", "length (m) 1e+30 at valid step 25"),
    "1e30 width": (_width, "tracks/2/state/width", "width (m) 1e+30 at valid step 40"),
    "negative length": (_negative_length, "tracks/3/state/length", "expected in (0, 30] m"),
    "1e30 in a size array": (_size_array, "tracks/1/state/size", "width (m) 1e+30 at valid step 33"),
    "scene at 1e30": (_far_scene, "tracks", "m from the origin: implausible (ReadLimits.max_coordinate"),
}


@pytest.mark.parametrize("case", list(IMPLAUSIBLE))
def test_an_implausible_value_is_one_counted_skip_naming_file_and_field(db, tiny_raw_scenario, case):
    mutate, key, expected = IMPLAUSIBLE[case]
    raw = tiny_raw_scenario(5)
    mutate(raw)
    add_files(db, {"sd_bad_v0_5.pkl": pickle.dumps(raw, protocol=4)})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.num_scenarios == 3 and ds.skipped["implausible_value"] == 1
    (skip,) = ds.skipped_files
    assert skip["reason"] == "implausible_value" and skip["key"] == key
    assert skip["message"].startswith(f"{db / 'sd_bad_v0_5.pkl'}: {key}: ") and expected in skip["message"]
    assert "\n" not in skip["message"] and "1 implausible_value" in ds.report().splitlines()[0]
    assert "implausible_value" in dataset_module.FILE_SKIP_REASONS
    stats = collect_stats(db, progress=False)  # pcm-lite inspect: one failed file, named with the field
    assert stats["read"] == 3 and len(stats["errors"]) == 1 and key in stats["errors"][0]


def test_implausible_garbage_at_invalid_steps_is_left_alone(db, tiny_raw_scenario):
    """Track 2 is valid at steps 5-69 only: a 1e30 before or after is masked garbage, not an error."""
    raw = tiny_raw_scenario(5)
    st = raw["tracks"]["2"]["state"]
    st["position"][2, 0] = st["velocity"][75, 0] = st["length"][1] = st["width"][80] = 1e30
    add_files(db, {"sd_ok_v0_5.pkl": pickle.dumps(raw, protocol=4)})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 8 and ds.skipped_files == []
    assert all(np.isfinite(ds[i][k]).all() and np.abs(ds[i][k]).max() < 1e4 for i in range(8)
               for k in ("agents", "target", "map"))


def test_the_bounds_are_limits_that_can_be_widened(tiny_raw_scenario):
    raw = tiny_raw_scenario()
    raw["tracks"]["1"]["state"]["velocity"][30, 0] = 150.0  # 540 km/h: implausible by default
    with pytest.raises(sn.ScenarioFormatError, match="ReadLimits.max_speed = 100 m/s") as err:
        sn.canonicalize(raw, "x.pkl")
    assert err.value.reason == "implausible_value"
    sn.canonicalize(raw, "x.pkl", limits=ReadLimits(max_speed=200.0))


def test_bundled_and_real_files_are_plausible(real_dir):
    files = sorted(real_dir.rglob("sd_*.pkl"))
    assert files
    for path in files:
        sc = sn.load_scenario(path)
        assert not any("farther than" in k for k in sc.metadata["pcm_lite_counts"]), path


# ------------------------------------------------------------------------------- 2. one far map feature


def _with_far_feature(raw: dict) -> dict:
    far = np.stack([np.linspace(1e12, 1e12 + 50, 10), np.full(10, 1e12), np.zeros(10)], axis=1)
    raw["map_features"]["999"] = {"type": "LANE_SURFACE_STREET", "polyline": far.astype(np.float64)}
    return raw


def _samples(scenario):
    cfg = FeatureConfig()
    got, _ = featurize_scenario(scenario, cfg)
    return collate(got), cfg


def _pieces(batch) -> list[np.ndarray]:
    """Each sample's map pieces (P, L * F_M) in a canonical order (sorted by their values to 0.1 m)."""
    out = []
    for m in batch.map.numpy():
        rows = m.reshape(len(m), -1)
        out.append(rows[np.lexsort(np.round(rows, 1).T[::-1])])
    return out


def _gt_offroad(batch, cfg) -> float:
    share = offroad_share(batch.target, batch.target_mask, batch.map, batch.map_mask, batch.map_half_width,
                          map_radius=cfg.map_radius)
    return float(share.nanmean())


def test_a_far_map_feature_is_dropped_counted_and_changes_nothing(tiny_raw_scenario):
    clean = sn.canonicalize(tiny_raw_scenario(), "clean.pkl")
    far = sn.canonicalize(_with_far_feature(tiny_raw_scenario()), "far.pkl")
    assert "999" not in far.map_features and len(far.map_features) == len(clean.map_features)
    counts = far.metadata["pcm_lite_counts"]
    assert counts == {"skipped map feature: farther than ReadLimits.max_position_offset from the scene": 1}
    a, cfg = _samples(clean)
    b, _ = _samples(far)
    assert torch.equal(a.map, b.map) and torch.equal(a.map_mask, b.map_mask)
    assert _gt_offroad(a, cfg) == _gt_offroad(b, cfg) == 0.0


def test_the_map_reference_is_robust_to_a_far_feature(tiny_raw_scenario):
    """Kept on purpose (limits widened), the far feature no longer moves the reference of every map point:
    the nearby map is the same to float32 rounding and the ground truth stays on the road."""
    clean = sn.canonicalize(tiny_raw_scenario(), "clean.pkl")
    far = sn.canonicalize(_with_far_feature(tiny_raw_scenario()), "far.pkl",
                          limits=ReadLimits(max_position_offset=1e13))
    assert "999" in far.map_features
    a, cfg = _samples(clean)
    b, _ = _samples(far)
    assert torch.equal(a.map_mask, b.map_mask)
    for x, y in zip(_pieces(a), _pieces(b)):  # pieces at equal distances may swap places: compare as sets
        np.testing.assert_allclose(x, y, atol=1e-3)  # a mean reference: errors of ~10^4 m
    assert _gt_offroad(b, cfg) == _gt_offroad(a, cfg) == 0.0


# ------------------------------------------------------------------------------------------ 3. containment


@pytest.fixture
def outside(tmp_path, tiny_raw_scenario) -> Path:
    """A folder next to the database holding a valid scenario file that the database must never read."""
    folder = tmp_path / "outside"
    folder.mkdir()
    (folder / "sd_out_v0_9.pkl").write_bytes(pickle.dumps(tiny_raw_scenario(9), protocol=4))
    return folder


def test_a_mapping_value_leading_out_is_refused(db, outside, capsys):
    add_files(db, {"sd_out_v0_9.pkl": None}, sub="../outside")  # relative to db: tmp_path/outside
    assert (db / "../outside" / "sd_out_v0_9.pkl").is_file()  # the file it points at is there
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["refused_file"] == 1
    msg = ds.skipped_files[0]["message"]
    assert msg.startswith(f"{db / sn.MAPPING_FILE}: sd_out_v0_9.pkl: '../outside' points outside the ")
    with pytest.raises(sn.ScenarioFormatError, match="points outside the database folder") as err:
        list(sn.iter_scenarios(db))
    assert err.value.reason == "refused_file"
    stats = collect_stats(db, progress=False)
    assert stats["read"] == 3 and "points outside the database folder" in stats["errors"][0]
    assert main(["inspect", str(db), "--no-progress"]) == 1  # counted and named, no traceback
    out = capsys.readouterr()
    assert "failed files   1" in out.out and "Traceback" not in out.err


def test_a_deeper_escape_through_dot_dot_is_refused(db, outside):
    add_files(db, {"sd_out_v0_9.pkl": None}, sub="x/../../outside")
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["refused_file"] == 1
    assert "points outside the database folder" in ds.skipped_files[0]["message"]


def test_a_mapped_sub_folder_that_links_out_is_refused(db, outside, capsys):
    os.symlink(outside, db / "sub")
    add_files(db, {"sd_out_v0_9.pkl": None}, sub="sub")
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["refused_file"] == 1
    msg = ds.skipped_files[0]["message"]
    assert msg.startswith(f"{db / sn.MAPPING_FILE}: sd_out_v0_9.pkl: mapped to 'sub': ")
    assert f"resolves (through a symbolic link) to {outside.resolve() / 'sd_out_v0_9.pkl'}" in msg
    assert "outside the database folder" in msg and "\n" not in msg
    out = tmp = db.parent / "eval"
    code = main(["evaluate", "--baseline", "cv", "--data", str(db), "--out", str(out)])
    assert code == 0 and "1 refused_file" in capsys.readouterr().out and tmp.is_dir()


def test_a_real_sub_folder_inside_the_database_still_loads(db, tiny_raw_scenario):
    """A merged database whose sub-database lies inside it (the layout that stays allowed)."""
    add_files(db, {"sd_in_v0_9.pkl": pickle.dumps(tiny_raw_scenario(9), protocol=4)}, sub="part/one")
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 8 and ds.skipped_files == []


@pytest.fixture
def cache(db, tmp_path) -> Path:
    """A preprocess cache of ``db`` (two shards)."""
    out = tmp_path / "pre"
    preprocess([db], out, workers=1, shard_size=2, progress=False)
    assert len(ShardDataset(out, verbose=False)) == 6
    return out


def _edit_index(cache: Path, edit) -> None:
    index = json.loads((cache / "index.json").read_text())
    edit(index)
    (cache / "index.json").write_text(json.dumps({"format": index.pop("format"), **index}))


def test_a_cache_index_naming_paths_outside_is_refused(cache, tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(cache / "shards", elsewhere)
    first = json.loads((cache / "index.json").read_text())["shards"][0]["name"]

    def out_of_shards(index):
        index["shards"][0]["name"] = f"../../elsewhere/{first}"

    _edit_index(cache, out_of_shards)
    with pytest.raises(CacheError, match=r"index\.json: shards/0/name: .* is not a shard folder name"):
        ShardDataset(cache, verbose=False)
    _edit_index(cache, lambda index: index["shards"][0].update(name=".."))
    with pytest.raises(CacheError, match="shards/0/name"):
        ShardDataset(cache, verbose=False)
    _edit_index(cache, lambda index: index["shards"][0].update(name=first))
    table = json.loads((cache / "index.json").read_text())["samples_file"]
    shutil.copy(cache / table, tmp_path / table)
    _edit_index(cache, lambda index: index.update(samples_file=f"../{table}"))
    with pytest.raises(CacheError, match=r"index\.json: samples_file: .* outside"):
        ShardDataset(cache, verbose=False)
    err = one_line_cli(capsys, ["evaluate", "--baseline", "cv", "--data", str(cache), "--out",
                                str(tmp_path / "ev")])
    assert "samples_file" in err and "outside" in err and str(cache / "index.json") in err


def test_a_cache_shard_or_field_file_linking_out_is_refused(cache, tmp_path):
    name = json.loads((cache / "index.json").read_text())["shards"][0]["name"]
    shard = cache / "shards" / name
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(shard, elsewhere)
    shutil.rmtree(shard)
    os.symlink(elsewhere, shard)  # the identity still matches: only the resolution tells
    with pytest.raises(CacheError, match=rf"shards/0/name: .* resolves to {elsewhere}, outside"):
        ShardDataset(cache, verbose=False)
    os.unlink(shard)
    shutil.copytree(elsewhere, shard)
    (shard / "map.npy").unlink()
    os.symlink(elsewhere / "map.npy", shard / "map.npy")  # one field file leading out of its shard
    ds = ShardDataset(cache, verbose=False)
    with pytest.raises(CacheError, match=r"map\.npy: map: resolves to .* outside"):
        ds[0]


# ------------------------------------------------------------------------------------------ 4. checkpoints


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def test_an_expanded_view_is_refused_from_its_metadata(tmp_path, tiny_db, capsys):
    path = save_checkpoint(tmp_path / "bomb.pt", state_dict={"w": torch.zeros(1).expand(31623, 31623)},
                           config=lite().to_dict())
    assert path.stat().st_size < 4096  # 4 GB of float32 once isfinite runs over it
    rss, t0 = _rss_mb(), time.process_time()
    for load in (read_checkpoint, load_checkpoint):
        with pytest.raises(CheckpointError, match=r"bomb\.pt: state_dict/w: shape \(31623, 31623\) "
                                                  r"\(1000014129 elements\) over a storage of 1 element"):
            load(path)
    assert time.process_time() - t0 < 5 and _rss_mb() - rss < 200
    err = one_line_cli(capsys, ["evaluate", "--checkpoint", str(path), "--data", str(tiny_db), "--out",
                                str(tmp_path / "o")])
    assert "expanded view" in err and str(path) in err and not (tmp_path / "o").exists()


def test_an_expanded_view_of_the_right_shape_is_refused_too(tmp_path):
    cfg = lite()
    sd = build(cfg).state_dict()
    name, w = next((k, v) for k, v in sd.items() if v.dim() == 2 and v.numel() > 100)
    sd[name] = torch.zeros(1).expand(*w.shape)
    path = save_checkpoint(tmp_path / "a.pt", state_dict=sd, config=cfg.to_dict())
    with pytest.raises(CheckpointError, match=rf"state_dict/{name.replace('.', '[.]')}: .* expanded view"):
        load_checkpoint(path)


def test_many_views_of_one_storage_are_refused(tmp_path):
    base = torch.zeros(256 * 1024)  # 1 MB, in the file once
    path = save_checkpoint(tmp_path / "views.pt", state_dict={f"w{i}": base[i:] for i in range(100)},
                           config={})
    with pytest.raises(CheckpointError, match="far beyond what the file holds"):
        read_checkpoint(path)


def test_a_tensor_of_the_wrong_shape_is_refused_before_isfinite(tmp_path, monkeypatch):
    cfg = lite()
    sd = build(cfg).state_dict()
    name = next(k for k, v in sd.items() if v.dim() == 2)
    sd[name] = torch.zeros(3, 3)
    path = save_checkpoint(tmp_path / "shape.pt", state_dict=sd, config=cfg.to_dict())
    import pcm_lite.model.checkpoint as ck

    monkeypatch.setattr(ck, "nonfinite_tensors", lambda sd: pytest.fail("isfinite ran before the shapes"))
    pattern = name.replace(".", "[.]")
    with pytest.raises(CheckpointError, match=rf"do not fit \(state_dict/{pattern}: \(3, 3\) "
                                              r"torch\.float32, its config gives \("):
        load_checkpoint(path)
    del sd[name]
    save_checkpoint(path, state_dict=sd, config=cfg.to_dict())
    with pytest.raises(CheckpointError, match=rf"do not fit \(state_dict: missing {pattern}"):
        load_checkpoint(path)


@pytest.mark.parametrize("field, value, expected", [
    ("d", 16384, "config/model/d: 16384 is outside the sane range [1, 4096]"),
    ("num_latents", 10**9, "config/model/num_latents: 1000000000 is outside"),
    ("dec_layers", 1000, "config/model/dec_layers: 1000 is outside"),
    ("num_modes", 0, "config/model/num_modes: 0 is outside"),
    ("d", "wide", "config/model/d: expected an int, got 'wide'"),
    ("ode_step", 1e-9, "config/model/ode_step: 1e-09 is outside"),
])
def test_a_config_outside_the_sane_ranges_is_refused_before_building(tmp_path, monkeypatch, field, value,
                                                                     expected):
    cfg = lite().to_dict()
    cfg["model"][field] = value
    path = save_checkpoint(tmp_path / "big.pt", state_dict={"w": torch.ones(2)}, config=cfg)
    assert path.stat().st_size < 8192
    import pcm_lite.model.checkpoint as ck

    monkeypatch.setattr(ck, "build", lambda cfg: pytest.fail("the model was built"))
    for load in (read_checkpoint, load_checkpoint):
        with pytest.raises(CheckpointError) as err:
            load(path)
        assert str(err.value) == f"checkpoint {path}: {expected}" + str(err.value).split(expected, 1)[1]
        assert "refused before building the model" in str(err.value)


def test_the_polylines_bound_and_the_parameter_cap(tmp_path):
    cfg = lite().to_dict()
    cfg["features"]["max_polylines"] = 10**6
    save_checkpoint(tmp_path / "p.pt", state_dict={}, config=cfg)
    with pytest.raises(CheckpointError, match="config/features/max_polylines: 1000000 is outside"):
        read_checkpoint(tmp_path / "p.pt")
    cfg = lite().to_dict()
    cfg["model"].update(d=4096, ff_mult=16, dec_layers=64, enc_self_layers=64)  # each within its range
    save_checkpoint(tmp_path / "q.pt", state_dict={"w": torch.ones(2)}, config=cfg)
    rss = _rss_mb()
    with pytest.raises(CheckpointError, match="describes a model of .* parameters, over MAX_PARAMETERS"):
        load_checkpoint(tmp_path / "q.pt")  # counted on the meta device: nothing allocated
    assert _rss_mb() - rss < 200


def test_the_paper_preset_and_honest_checkpoints_pass(tmp_path):
    from pcm_lite.config import paper

    bounds = {name: v for name, v in CONFIG_BOUNDS.items()}
    for preset in (lite(), paper()):
        d = preset.to_dict()
        for name, (low, high) in bounds.items():
            section, field = name.split(".")
            assert low <= d[section][field] <= high, name
    cfg = lite()
    model = build(cfg)
    path = save_checkpoint(tmp_path / "ok.pt", state_dict=model.state_dict(), config=cfg.to_dict())
    back, got, _ = load_checkpoint(path)
    assert got == cfg and all(torch.equal(v, back.state_dict()[k]) for k, v in model.state_dict().items())


# ------------------------------------------------------------------------- 5. the lock and transient errors


#: a process that takes the lock (as pcm_lite's preprocess does) and keeps it until it is killed
HOLD = "import sys, time\nfrom filelock import FileLock\nlock = FileLock(sys.argv[1])\nlock.acquire()\n" \
       "print('held', flush=True)\ntime.sleep(600)\n"


def test_the_preprocess_lock_is_an_os_lock_that_dies_with_its_holder(db, tmp_path):
    out = tmp_path / "pre"
    preprocess([db], out, workers=1, progress=False)
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(out / LOCK_FILE)], stdout=subprocess.PIPE,
                              text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(CacheLockedError, match="another pcm-lite preprocess is writing this cache"):
            preprocess([db], out, workers=1, progress=False)
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # kill -9: no clean-up runs, the kernel drops the lock
        holder.wait(timeout=60)
    (out / LOCK_FILE).write_text("1 some-host\n")  # whatever a file holds, it is no lock
    assert preprocess([db], out, workers=1, progress=False)["samples"] == 6


#: says "ready", waits for the file argv[2], then tries the preprocess lock of argv[1]: prints "in" (and
#: holds the lock 3 s) or "out"
RACE = """
import sys, time
from pathlib import Path
from pcm_lite.data.preprocess import CacheLockedError, _locked
go = Path(sys.argv[2])
print("ready", flush=True)
while not go.exists():
    time.sleep(0.01)
try:
    with _locked(Path(sys.argv[1])):
        print("in", flush=True)
        time.sleep(3)
except CacheLockedError:
    print("out", flush=True)
"""


def test_racing_for_a_stale_lock_lets_exactly_one_in(tmp_path):
    """Three processes start at once at a lock file left by a dead run: one gets in, the others are told."""
    out = tmp_path / "pre"
    out.mkdir()
    (out / LOCK_FILE).write_text("999999999\n")  # what the old pid lock left behind after a kill -9
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", RACE, str(out), str(go)], stdout=subprocess.PIPE,
                              text=True) for _ in range(3)]
    assert [p.stdout.readline().strip() for p in procs] == ["ready"] * 3  # all imported, all waiting
    go.touch()
    got = sorted(p.communicate(timeout=300)[0].strip() for p in procs)
    assert got == ["in", "out", "out"], got


def _flaky(real, victim: str, calls: list):
    """``real`` but raising MemoryError once for the file ``victim``."""
    def read(folder, mapping, name, **kw):
        if name == victim and not calls:
            calls.append(name)
            raise MemoryError
        return real(folder, mapping, name, **kw)
    return read


def test_a_transient_memory_error_is_counted_but_never_cached(db, monkeypatch):
    victim = sorted(p.name for p in db.glob("sd_*.pkl"))[1]
    calls: list = []
    monkeypatch.setattr(dataset_module, "read_scenario", _flaky(sn.read_scenario, victim, calls))
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert calls and len(ds) == 4 and ds.skipped["out_of_memory"] == 1
    assert ds.skipped_files[0]["file"].endswith(victim) and "not cached" in ds.skipped_files[0]["message"]
    again = ScenarioDataset(db, FeatureConfig(), verbose=False)  # read again, not loaded as a skip
    assert again.shards_loaded == 0 and len(again) == 6 and not again.skipped_files
    assert ScenarioDataset(db, FeatureConfig(), verbose=False).shards_loaded == 1  # now it is cached


def test_memory_errors_inside_the_readers_are_transient(tiny_raw_scenario, monkeypatch, tmp_path):
    def boom(*a, **kw):
        raise MemoryError

    monkeypatch.setattr(canonical, "_track", boom)
    with pytest.raises(sn.ScenarioFormatError, match="out of memory") as err:
        sn.canonicalize(tiny_raw_scenario(), "x.pkl")
    assert err.value.reason == "out_of_memory"
    monkeypatch.undo()
    path = tmp_path / "sd_x_v0_1.pkl"
    path.write_bytes(pickle.dumps(tiny_raw_scenario(), protocol=4))
    for module in (safe_pickle, safe_globals):  # the copy of an array's bytes fails as a full memory does
        monkeypatch.setattr(module, "bytearray", boom, raising=False)
    with pytest.raises(sn.ScenarioFormatError, match="out of memory while unpickling") as err:
        sn.safe_load(path)
    assert err.value.reason == "out_of_memory" and str(path) in str(err.value)


def test_preprocess_never_writes_a_shard_with_a_transient_skip(db, tmp_path, monkeypatch, capsys):
    victim = sorted(p.name for p in db.glob("sd_*.pkl"))[0]
    calls: list = []
    monkeypatch.setattr(dataset_module, "read_scenario", _flaky(sn.read_scenario, victim, calls))
    out = tmp_path / "pre"
    with pytest.raises(CacheError, match=rf"{victim}: out of memory .* was not written"):
        preprocess([db], out, workers=1, shard_size=2, progress=False)
    assert not (out / "index.json").exists()
    assert preprocess([db], out, workers=1, shard_size=2, progress=False)["samples"] == 6


# ------------------------------------------------------------------------ 6. bounded work per input file


def _shared_long_file(tiny_raw_scenario, steps: int, tracks: int = 30) -> bytes:
    """``tracks`` tracks that are one track dict (the pickle memo stores it once) of ``steps`` steps, no
    tracks_to_predict: a window every 10 steps for each of them."""
    raw = tiny_raw_scenario(9, length=steps)  # an id of its own
    shared = raw["tracks"]["1"]
    raw["tracks"] = {str(i): shared for i in range(tracks)}
    raw["metadata"]["tracks_to_predict"], raw["metadata"]["object_summary"] = {}, {}
    return pickle.dumps(raw, protocol=4)


def test_a_small_file_of_many_windows_is_refused_before_its_samples_are_built(db, tiny_raw_scenario,
                                                                               tmp_path, monkeypatch):
    data = _shared_long_file(tiny_raw_scenario, 25_000)  # 2,492 windows x 30 tracks = 74,760 samples
    assert len(data) < 1.1 * MB
    add_files(db, {"sd_long_v0_shared.pkl": data})
    calls = []
    real = targets_module._target_problem
    monkeypatch.setattr(targets_module, "_target_problem", lambda *a: calls.append(1) or real(*a))
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.num_scenarios == 3 and ds.skipped["too_many_samples"] == 1
    msg = ds.skipped_files[0]["message"]
    assert "sd_long_v0_shared.pkl" in msg and "ReadLimits.max_samples_per_file" in msg and "74760" in msg
    assert len(calls) <= 20_000 + 2 * 30 + 3 * 2  # the selection stopped at the cap (+ the good files)
    # its peak memory, in a process of its own: the import (~300 MB) and one scenario, no samples
    code = ("import resource, sys; from pcm_lite.data.dataset import ScenarioDataset; "
            "ds = ScenarioDataset(sys.argv[1], cache=False, verbose=False); "
            "print(len(ds), resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)")
    out = subprocess.run([sys.executable, "-c", code, str(db)], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PCM_LITE_CACHE": str(tmp_path / "c2")})
    n, rss_kb = out.stdout.split()
    assert n == "6" and int(rss_kb) < 1024 * 1024, out  # under 1 GB (it was 8.5 GB)


def test_the_sample_cap_is_a_limit_that_can_be_widened(db, tiny_raw_scenario):
    add_files(db, {"sd_long_v0_shared.pkl": _shared_long_file(tiny_raw_scenario, 500, tracks=5)})  # 5 x 42
    tight = ScenarioDataset(db, FeatureConfig(), verbose=False, limits=ReadLimits(max_samples_per_file=200))
    assert len(tight) == 6 and tight.skipped["too_many_samples"] == 1
    assert "42 windows x 5 candidate tracks = 210" in tight.skipped_files[0]["message"]
    wide = ScenarioDataset(db, FeatureConfig(), verbose=False, limits=ReadLimits(max_samples_per_file=210))
    assert len(wide) == 6 + 210 and not wide.skipped_files


def test_a_file_listing_its_targets_stays_under_any_sane_cap(tiny_raw_scenario):
    """tracks_to_predict gives one window: the cap bounds the windows of files without it."""
    scenario = sn.canonicalize(tiny_raw_scenario(0, length=5000), "x.pkl")
    assert len(featurize_scenario(scenario, FeatureConfig(), max_samples=2)[0]) == 2


def _long_id(raw, text):
    raw["id"] = raw["metadata"]["id"] = raw["metadata"]["scenario_id"] = text


def _long_track(raw, text):
    raw["tracks"][text] = raw["tracks"].pop("3")


def _long_dataset(raw, text):
    raw["metadata"]["dataset"] = text


def _long_city(raw, text):
    raw["metadata"]["city"] = text


@pytest.mark.parametrize("edit, key, size", [(_long_id, "id", 10 * MB), (_long_track, "tracks", 5000),
                                             (_long_dataset, "metadata/dataset", 5000),
                                             (_long_city, "metadata/city", 5000)],
                         ids=["10 MB scenario id", "track id", "dataset", "city"])
def test_a_long_string_copied_into_every_sample_is_a_counted_skip(db, tiny_raw_scenario, edit, key, size):
    raw = tiny_raw_scenario(7)
    edit(raw, "x" * size)
    add_files(db, {"sd_long_v0_string.pkl": pickle.dumps(raw, protocol=4)})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["too_long_string"] == 1
    d = ds.skipped_files[0]
    assert d["key"] == key and f"has {size} characters" in d["message"] and len(d["message"]) < 400
    assert "ReadLimits.max_string_chars = 1024" in d["message"] and len(ds.report()) < 1000
    assert max(len(json.dumps(m)) for m in ds.meta) < 1000
    wide = ScenarioDataset(db, FeatureConfig(), verbose=False, limits=ReadLimits(max_string_chars=size))
    assert not wide.skipped_files and wide.num_scenarios == 4


def test_the_real_ids_and_names_are_far_under_the_string_cap(real_dir):
    ds = ScenarioDataset(real_dir, FeatureConfig(), verbose=False)
    longest = max(len(str(m[k])) for m in ds.meta for k in ("scenario_id", "track_id", "dataset", "city"))
    assert 0 < longest <= 64 < ReadLimits().max_string_chars


def _dev_full(real_open, victim: str):
    """``open`` that gives /dev/full (every write: no space left) for the file named ``victim``."""
    def fake(path, mode="r", *args, **kw):
        return real_open("/dev/full" if Path(path).name == victim else path, mode, *args, **kw)
    return fake


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_full_disk_in_preprocess_is_one_line_naming_the_file(db, tmp_path, monkeypatch, capsys, workers):
    monkeypatch.setattr(shards_module, "open", _dev_full(builtins.open, "map.npy"), raising=False)
    line = one_line_cli(capsys, ["preprocess", str(db), "--out", str(tmp_path / "pre"), "--workers", workers,
                                 "--shard-size", "2", "--no-progress"])
    assert "error: no space left on device while writing " in line and "map.npy" in line, line
    assert "requested" not in line and "free space on that disk" in line


def test_a_short_write_names_the_file_instead_of_byte_counts(db, tmp_path):
    """A file size limit makes the kernel write part of a shard file, as a full disk does: numpy's tofile
    said "N requested and M written"; the shard writer names the file and the problem."""
    code = ("import resource, signal, sys; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
            "resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, resource.RLIM_INFINITY)); "
            "from pcm_lite.cli.main import main; sys.exit(main(sys.argv[1:]))")
    out = subprocess.run([sys.executable, "-c", code, "preprocess", str(db), "--out", str(tmp_path / "pre"),
                          "--workers", "1", "--no-progress"], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PCM_LITE_CACHE": str(tmp_path / "c2")})
    err = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert out.returncode == 2 and len(err) == 1, out.stderr
    assert "requested" not in err[0] and ".npy" in err[0] and "File too large" in err[0], err[0]


def test_make_data_starts_no_more_workers_than_scenarios(tmp_path, monkeypatch, capsys):
    pools = []
    real = mp.get_context

    class Spy:
        def __init__(self, method):
            self.ctx = real(method)

        def Pool(self, n):
            pools.append(n)
            return self.ctx.Pool(n)

    monkeypatch.setattr(mp, "get_context", Spy)
    assert main(["make-data", "--city", "gridtown", "--n", "1", "--jobs", "40", "--out", str(tmp_path / "a"),
                 "--no-progress"]) == 0
    assert pools == []  # one scenario: generated in this process
    assert main(["make-data", "--city", "gridtown", "--n", "3", "--jobs", "40", "--out", str(tmp_path / "b"),
                 "--no-progress"]) == 0
    assert pools == [3]
    names = sorted(p.name for p in (tmp_path / "b").glob("sd_*.pkl"))
    assert len(names) == 3
    assert (tmp_path / "a" / names[0]).read_bytes() == (tmp_path / "b" / names[0]).read_bytes()


def _rewrite_same_size(path: Path, raw: dict) -> None:
    """Write ``raw`` over ``path`` in place (the same inode), keeping its size and setting its mtime back."""
    st = path.stat()
    data = pickle.dumps(raw, protocol=4)
    assert len(data) == st.st_size
    with open(path, "r+b") as f:  # in place: the same inode
        f.write(data)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))
    now = path.stat()
    assert (now.st_size, now.st_mtime_ns, now.st_ino) == (st.st_size, st.st_mtime_ns, st.st_ino)


@pytest.mark.parametrize("steps", [81, 3000], ids=["small file, hashed whole", "a change inside"])
def test_a_same_size_rewrite_with_its_mtime_set_back_is_not_served_stale(tmp_path, tiny_raw_scenario, steps):
    db = tmp_path / "db"
    sn.write_dataset(db, [tiny_raw_scenario(i, length=steps) for i in range(2)])
    victim = sorted(db.glob("sd_*.pkl"))[0]
    raw = pickle.loads(victim.read_bytes())
    victim.write_bytes(pickle.dumps(raw, protocol=4))
    first = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert first.shards_built == 1 and ScenarioDataset(db, FeatureConfig(), verbose=False).shards_loaded == 1
    assert (victim.stat().st_size > 2 * dataset_module.STAMP_BYTES) == (steps > 81)
    raw["tracks"]["1"]["state"]["position"][40, 1] += 0.5  # a valid future step of target 1, inside the file
    _rewrite_same_size(victim, raw)
    again = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert again.shards_built == 1 and again.shards_loaded == 0
    i = next(k for k, m in enumerate(again.meta) if m["track_id"] == "1" and m["source"] == str(victim))
    assert not np.array_equal(again[i]["target"], first[i]["target"])
    assert ScenarioDataset(db, FeatureConfig(), verbose=False).shards_loaded == 1  # unchanged: cached


def test_the_cache_stamp_opens_no_pipe_and_no_file_outside(tmp_path, tiny_raw_scenario):
    db = tmp_path / "db"
    sn.write_dataset(db, [tiny_raw_scenario(0)])
    fifo = db / "sd_fifo_v0_a.pkl"
    os.mkfifo(fifo)
    out = tmp_path / "outside.pkl"
    out.write_bytes(pickle.dumps(tiny_raw_scenario(1), protocol=4))
    (db / "sd_link_v0_b.pkl").symlink_to(out)
    limits = ReadLimits()
    assert dataset_module.file_stamp(fifo, fifo.stat(), db, limits) == ""  # never opened: no blocking
    assert dataset_module.file_stamp(db / "sd_link_v0_b.pkl", out.stat(), db, limits) == ""
    good = next(db.glob("sd_pcm*.pkl"))
    assert dataset_module.file_stamp(good, good.stat(), db, limits).count(":") == 2
