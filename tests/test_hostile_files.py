"""Hostile and broken ScenarioNet files: the reader is memory-safe and one bad file is one counted skip.

Every hostile pickle is built here (none is committed): crafted dtypes (an object field with its flags
cleared, a field offset past the item size), BUILD on an allowed global, memo bombs (one list referenced
10^12 times, nested tuples shared as a dict key), 10^6-deep nesting; each must end in a
``ScenarioFormatError`` within a second of CPU and 200 MB, with the process alive. Honest pickles of every
protocol 0-5 must still load exactly as ``pickle.loads`` reads them. Then the file-system cases (a FIFO, a
``/dev/zero`` link, a link out of the folder, a summary key ``../x/sd_y.pkl``), the malformed fields a
reliability check found, duplicate scenario ids, the agent cap and the feature cache's failure modes.
"""

from __future__ import annotations

import errno
import os
import pickle
import resource
import subprocess
import sys
import time
import tracemalloc
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import add_files

from pcm_lite.cli.inspect import collect_stats
from pcm_lite.config import FeatureConfig
from pcm_lite.data import dataset as dataset_module
from pcm_lite.data import scenarionet as sn
from pcm_lite.data.dataset import CacheWriteWarning, ScenarioDataset
from pcm_lite.data.limits import ReadLimits
from pcm_lite.data.safe_globals import SAFE_GLOBALS

try:  # numpy >= 2
    from numpy._core import multiarray as _multiarray
    from numpy._core import numeric as _numeric
except ImportError:  # numpy 1.x
    from numpy.core import multiarray as _multiarray
    from numpy.core import numeric as _numeric

MB = 2**20


@pytest.fixture(autouse=True)
def _tmp_cache(tmp_path, monkeypatch):
    """Every test gets its own empty feature cache."""
    monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "cache"))


class Crafted:
    """Pickles as ``func(*args)`` followed by BUILD ``state``: what a hand-made hostile file holds."""

    def __init__(self, func, args, state=None) -> None:
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args, self.state)


def crafted_array(dtype_spec: str, dtype_state: tuple, data: bytes, shape=(1,)) -> Crafted:
    """An array whose dtype is rebuilt from ``dtype_spec`` and a hand-written BUILD state."""
    dt = Crafted(np.dtype, (dtype_spec, False, True), dtype_state)
    return Crafted(_multiarray._reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dt, False, data))


def splice(obj: object, marker: str, payload: bytes) -> bytes:
    """``pickle.dumps(obj, protocol=2)`` with the string ``marker`` replaced by raw opcodes ``payload``.

    Protocol 2 has no frames, and the BINPUT after the marker then memoizes the payload's result instead.
    """
    data = pickle.dumps(obj, protocol=2)
    encoded = marker.encode()
    pickled = b"X" + len(encoded).to_bytes(4, "little") + encoded
    assert data.count(pickled) == 1
    return data.replace(pickled, payload)


def deep_lists(depth: int) -> bytes:
    """Opcodes of ``[[[...]]]`` nested ``depth`` deep: MARK x depth, then LIST x depth (2 bytes a level)."""
    return b"(" * depth + b"l" * depth


def deep_tuples(depth: int) -> bytes:
    """Opcodes of ``((None,),)`` nested ``depth`` deep: one TUPLE1 per level."""
    return b"N" + b"\x85" * depth


def shared_tuple_key(levels: int) -> bytes:
    """Opcodes of ``{t: 1}`` where t_k = (t_{k-1}, t_{k-1}) through the memo: hashing t costs 2^levels."""
    out = b"}" + b")\x94" + b"0"  # EMPTY_DICT; t_0 = () memoized, popped
    for i in range(1, levels + 1):
        out += b"h" + bytes([i - 1]) + b"h" + bytes([i - 1]) + b"\x86\x94" + (b"0" if i < levels else b"")
    return out + b"K\x01s"


def memo_bomb() -> list:
    """A list that unfolds to 10^12 floats: four levels of one list referenced 1000 times."""
    level = [0.5] * 1000
    for _ in range(3):
        level = [level] * 1000
    return level


# the hostile payloads: name -> function of a valid raw scenario dict returning the file's bytes
def _object_field(raw):
    state = (3, "|", None, ("f",), {"f": (np.dtype("O"), 0)}, 8, 8, 0)  # object field, flags cleared
    raw["tracks"]["1"]["state"]["length"] = crafted_array("V8", state, b"\x41" * 8)
    return pickle.dumps(raw, protocol=4)


def _fields_in_f8(raw):  # an allowed spec, a field past the item size smuggled in through the BUILD state
    state = (3, "<", None, ("f",), {"f": (np.dtype("<i8"), 4096)}, 8, 8, 0)
    raw["tracks"]["1"]["state"]["length"] = crafted_array("f8", state, b"\x41" * 8)
    return pickle.dumps(raw, protocol=4)


def _object_dtype(raw):
    raw["tracks"]["1"]["state"]["length"] = crafted_array("O8", (3, "|", None, None, None, -1, -1, 63),
                                                          b"\x41" * 8)
    return pickle.dumps(raw, protocol=4)


def _offset_out_of_bounds(raw):
    state = (3, "|", None, ("length",), {"length": (np.dtype("<i8"), 4096)}, 8, 1, 16)
    raw["tracks"]["1"]["state"]["length"] = crafted_array("V8", state, b"\x00" * 8)
    return pickle.dumps(raw, protocol=4)


def _shape_lies_about_bytes(raw):  # 10^6 float64 declared, 8 bytes given
    plain = (3, "<", None, None, None, -1, -1, 0)
    raw["tracks"]["1"]["state"]["length"] = crafted_array("f8", plain, b"\x00" * 8, shape=(1000, 1000))
    return pickle.dumps(raw, protocol=4)


def _build_on_allowed_global(raw):  # BUILD with a slot state would set _frombuffer.__qualname__
    raw["metadata"]["note"] = "__EVIL__"
    payload = b"cnumpy._core.numeric\n_frombuffer\nN}\x8c\x0c__qualname__\x8c\x04evils\x86b"
    return splice(raw, "__EVIL__", payload)


def _memo_bomb(raw):
    raw["tracks"]["1"]["state"]["position"] = memo_bomb()
    return pickle.dumps(raw, protocol=4)


def _hash_bomb(raw):
    raw["metadata"]["note"] = "__EVIL__"
    return splice(raw, "__EVIL__", shared_tuple_key(40))


def _deep_lists(raw):
    raw["length"] = "__EVIL__"
    return splice(raw, "__EVIL__", deep_lists(10**6))


def _deep_tuples(raw):
    raw["length"] = "__EVIL__"
    return splice(raw, "__EVIL__", deep_tuples(10**6))


HOSTILE = {
    "object field": (_object_field, "only plain numeric"),
    "fields smuggled into f8": (_fields_in_f8, "sub-arrays, fields"),
    "object dtype": (_object_dtype, "only plain numeric"),
    "offset out of bounds": (_offset_out_of_bounds, "only plain numeric"),
    "shape lies about bytes": (_shape_lies_about_bytes, "8 bytes given"),
    "BUILD on an allowed global": (_build_on_allowed_global, "BUILD on numpy._core.numeric._frombuffer"),
    "memo bomb": (_memo_bomb, "memo bomb"),
    "hash bomb": (_hash_bomb, "must be an atom"),
    "10^6-deep lists": (_deep_lists, "nested deeper than"),
    "10^6-deep tuples": (_deep_tuples, "nested deeper than"),
}


def refused_quickly(call, match: str) -> sn.ScenarioFormatError:
    """``call()`` raises ScenarioFormatError matching ``match`` within 1 s of CPU and 200 MB."""
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    tracemalloc.start()
    t0 = time.process_time()
    try:
        with pytest.raises(sn.ScenarioFormatError, match=match) as info:
            call()
    finally:
        cpu = time.process_time() - t0
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    grown = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0
    assert cpu < 1.0, f"took {cpu:.2f} s of CPU"
    assert peak < 200 * MB, f"peak {peak / MB:.0f} MB traced"
    assert grown * 1024 < 200 * MB, f"RSS +{grown / 1024:.0f} MB"
    return info.value


@pytest.mark.parametrize("case", list(HOSTILE))
def test_hostile_pickles_are_refused_quickly_and_cheaply(tmp_path, tiny_raw_scenario, case):
    make, match = HOSTILE[case]
    path = tmp_path / "sd_evil_v0_x.pkl"
    path.write_bytes(make(tiny_raw_scenario()))
    err = refused_quickly(lambda: sn.load_scenario(path), match)
    assert str(path) in str(err)
    assert _numeric._frombuffer.__qualname__ == "_frombuffer"  # nothing of numpy was changed
    stand_in = SAFE_GLOBALS[("numpy._core.numeric", "_frombuffer")]
    assert stand_in.name == "numpy._core.numeric._frombuffer" and stand_in.kind == "frombuffer"


def test_the_bombs_are_live_under_the_plain_unpickler():
    """The payloads are real: plain pickle builds the memo bomb (whose unfolding explodes) in milliseconds,
    and hashes the shared tuple key in time that doubles with each level."""
    bomb = pickle.loads(pickle.dumps(memo_bomb(), protocol=4))
    assert len(bomb) == 1000 and bomb[0] is bomb[1]  # shared: np.asarray(bomb) would need 8 TB
    times = []
    for levels in (14, 21):
        t0 = time.process_time()
        pickle.loads(b"\x80\x04" + shared_tuple_key(levels) + b".")
        times.append(time.process_time() - t0)
    assert times[1] > 8 * times[0]  # 128x the work for 7 more levels: exponential


def test_allowed_globals_cannot_be_changed():
    stand_in = SAFE_GLOBALS[("numpy", "dtype")]
    with pytest.raises(AttributeError):
        stand_in.kind = "reconstruct"
    with pytest.raises(TypeError):
        SAFE_GLOBALS[("os", "system")] = stand_in
    assert sn.ALLOWED_GLOBALS is SAFE_GLOBALS and all(v is not np.dtype for v in SAFE_GLOBALS.values())


def test_hostile_files_leave_the_process_alive(tmp_path, tiny_raw_scenario):
    """A fresh interpreter reads every hostile file: no signal, every one a ScenarioFormatError."""
    paths = []
    for i, (make, _) in enumerate(HOSTILE.values()):
        paths.append(tmp_path / f"sd_evil_v0_{i}.pkl")
        paths[-1].write_bytes(make(tiny_raw_scenario()))
    code = ("import sys\nfrom pcm_lite.data import scenarionet as sn\nn = 0\nfor p in sys.argv[1:]:\n"
            "    try:\n        sn.load_scenario(p)\n    except sn.ScenarioFormatError:\n        n += 1\n"
            "print('refused', n)\n")
    out = subprocess.run([sys.executable, "-c", code, *map(str, paths)], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == f"refused {len(paths)}"


@pytest.fixture
def db(tmp_path, tiny_raw_scenario) -> Path:
    """Three good tiny scenarios (2 targets each)."""
    folder = tmp_path / "db"
    sn.write_dataset(folder, [tiny_raw_scenario(i) for i in range(3)])
    return folder


@pytest.mark.parametrize("case", ["object field", "offset out of bounds", "BUILD on an allowed global",
                                  "memo bomb", "10^6-deep lists"])
def test_a_database_with_a_hostile_file_trains_on_the_others(db, tiny_raw_scenario, case):
    make, match = HOSTILE[case]
    add_files(db, {"sd_evil_v0_x.pkl": make(tiny_raw_scenario(7))})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.num_scenarios == 3
    assert ds.skipped["unreadable_scenario"] == 1 and len(ds.skipped_files) == 1
    (skip,) = ds.skipped_files
    assert skip["file"].endswith("sd_evil_v0_x.pkl") and match in skip["message"]
    assert "sd_evil_v0_x.pkl" in ds.report() and "1 unreadable_scenario" in ds.report()


# ------------------------------------------------------------------------------------------ honest pickles


def honest_object() -> dict:
    """Everything numpy and ScenarioNet converters put in a file, in every layout numpy pickles."""
    counts = defaultdict(int)
    counts["VEHICLE"] += 3
    shared = np.arange(70, dtype=np.float32)  # one array referenced twice: the memo hands it back
    return {
        "shared": [shared, {"again": shared}], "f4_many": [np.full((2, 3), i, np.float32) for i in range(5)],
        "f4": np.arange(12, dtype=np.float32).reshape(4, 3), "fortran": np.asfortranarray(np.ones((3, 2))),
        "strided": np.arange(10.0)[::3], "b1": np.array([True, False, True]), "i8": np.arange(-3, 3),
        "u1": np.arange(5, dtype=np.uint8), "c16": np.array([1 + 2j]), ">i4": np.arange(4, dtype=">i4"),
        "f2": np.array([0.5], dtype=np.float16), "U": np.array(["lane", "é"]), "S": np.array([b"ab", b"c"]),
        "zero_d": np.array(3.5), "empty": np.zeros((0, 3), dtype=np.float32), "big": np.zeros(5000),
        "scalars": [np.float32(1.5), np.int64(-7), np.bool_(True)], "dtype": np.dtype("<i8"),
        "set": {"VEHICLE", "CYCLIST"}, "frozen": frozenset({1, 2}), "counts": counts,
        "tuple": (1, "two", 3.0, None), "nested": [[1, [2, [3]]], {"k": (4,)}], "bytes": b"\x00\xffraw",
        "no_bytes": b"", "long_bytes": bytes(range(256)) * 2, "big_int": 2**100, "neg": -(2**70),
        "floats": [float("inf"), -0.0, 1e-300], "flags": [True, False, None],
        "text": "ünïcode\nwith a newline", "long_text": "x" * 1000, "int_keys": {1: "a", 2: "b"},
    }


def assert_same(a, b, where="."):
    """Deep equality, array dtype, shape, memory order and writability included."""
    assert type(a) is type(b), f"{where}: {type(a)} vs {type(b)}"
    if isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, where
        assert a.flags.f_contiguous == b.flags.f_contiguous and b.flags.writeable, where
        assert np.array_equal(a, b), where
    elif isinstance(a, dict):
        assert list(a) == list(b), where
        assert getattr(a, "default_factory", None) == getattr(b, "default_factory", None), where
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{where}/{i}")
    else:
        assert a == b or (a != a and b != b), where


@pytest.mark.parametrize("protocol", range(6))
def test_honest_pickles_of_every_protocol_load_as_pickle_reads_them(tmp_path, protocol):
    obj = honest_object()
    data = pickle.dumps(obj, protocol=protocol)
    path = tmp_path / f"p{protocol}.pkl"
    path.write_bytes(data)
    back = sn.safe_load(path)
    assert_same(pickle.loads(data), back)
    assert back["shared"][0] is back["shared"][1]["again"]  # a shared object stays one object


def test_honest_arrays_under_python2_names_load(tmp_path):
    """numpy 1.x and Python-2-era names (``numpy.core``, ``__builtin__``) resolve to the same stand-ins."""
    data = pickle.dumps({"a": np.arange(3.0), "s": {1}}, protocol=2).replace(b"numpy._core", b"numpy.core")
    path = tmp_path / "old.pkl"
    path.write_bytes(data)
    back = sn.safe_load(path)
    assert np.array_equal(back["a"], np.arange(3.0)) and back["s"] == {1}


def test_every_real_file_reads_exactly_as_pickle_reads_it(real_dir):
    for path in sorted(real_dir.glob("*/*.pkl")):
        assert_same(pickle.loads(path.read_bytes()), sn.safe_load(path), path.name)


def test_bundled_sample_files_read_exactly_as_pickle_reads_them():
    from pcm_lite.paths import sample_dir

    files = sorted(sample_dir().glob("*/*/*.pkl"))
    if not files:
        pytest.skip("data/sample not generated")
    for path in files[:: max(1, len(files) // 25)]:
        assert_same(pickle.loads(path.read_bytes()), sn.safe_load(path), path.name)


def test_truncations_at_every_few_bytes_are_errors_never_crashes(tiny_db):
    data = next(p for p in sorted(tiny_db.iterdir()) if p.name.startswith("sd_")).read_bytes()
    for n in range(0, len(data), max(1, len(data) // 300)):
        with pytest.raises(sn.ScenarioFormatError):
            sn.RestrictedUnpickler(data[:n] or b"\x80", source="cut.pkl").load()


def test_random_byte_flips_give_a_scenario_or_a_scenario_format_error(tiny_raw_scenario):
    """Fuzzing (fixed seed): whatever the damage, reading and canonicalising raise nothing else."""
    import random

    rng = random.Random(0)
    originals = [pickle.dumps(tiny_raw_scenario(), protocol=p) for p in (2, 4, 5)]
    outcomes = {"read": 0, "refused": 0}
    for _ in range(400):
        data = bytearray(rng.choice(originals))
        for _ in range(rng.randint(1, 4)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # casts of damaged numbers
                sn.canonicalize(sn.RestrictedUnpickler(bytes(data), source="f.pkl").load(), "f.pkl")
            outcomes["read"] += 1
        except sn.ScenarioFormatError:
            outcomes["refused"] += 1
    assert outcomes["read"] > 20 and outcomes["refused"] > 20, outcomes  # both kinds were exercised


# -------------------------------------------------------------------------------------- the file system


@pytest.fixture
def bad_entries(db, tmp_path) -> dict[str, str]:
    """A FIFO, a link to /dev/zero and a link out of the folder, listed in the summary: name -> expected."""
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    good = next(p for p in sorted(db.iterdir()) if p.name.startswith("sd_"))
    (outside / "sd_out_v0_c.pkl").write_bytes(good.read_bytes())  # a valid scenario, but not in the folder
    os.symlink(outside / "sd_out_v0_c.pkl", db / "sd_out_v0_c.pkl")
    os.mkfifo(db / "sd_fifo_v0_a.pkl")
    os.symlink("/dev/zero", db / "sd_zero_v0_b.pkl")
    expected = {"sd_fifo_v0_a.pkl": "a named pipe", "sd_zero_v0_b.pkl": "/dev/zero, outside the database",
                "sd_out_v0_c.pkl": "outside the database folder"}
    add_files(db, dict.fromkeys(expected))
    return expected


def test_fifo_device_and_escaping_link_are_refused_without_reading(db, bad_entries):
    _, _, mapping = sn.read_dataset_summary(db)
    for name, problem in bad_entries.items():
        err = refused_quickly(lambda name=name: sn.read_scenario(db, mapping, name), problem)
        assert err.reason == "refused_file"
    # without a database folder to stay in, the device is refused for what it is, unopened
    err = refused_quickly(lambda: sn.safe_load(db / "sd_zero_v0_b.pkl"), "a character device, not a regular")
    assert err.reason == "refused_file"


@pytest.mark.parametrize("with_summary", [True, False])
def test_fifo_device_and_escaping_link_are_skipped_and_counted(db, bad_entries, with_summary):
    if not with_summary:  # the summary is rebuilt from the names in the folder: the same three are listed
        (db / sn.SUMMARY_FILE).unlink()
        (db / sn.MAPPING_FILE).unlink()
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["refused_file"] == 3
    assert sorted(Path(d["file"]).name for d in ds.skipped_files) == sorted(bad_entries)
    stats = collect_stats(db, progress=False)  # pcm-lite inspect
    assert stats["read"] == 3 and len(stats["errors"]) == 3
    for name, problem in bad_entries.items():
        assert any(name in e and problem in e for e in stats["errors"]), (name, stats["errors"])


def test_summary_keys_outside_the_folder_are_refused(db, tmp_path, tiny_raw_scenario):
    (tmp_path / "x").mkdir()
    sn.write_dataset(tmp_path / "x", [tiny_raw_scenario(9)])
    add_files(db, {"../x/sd_pcm-synthetic_v0_tiny-9.pkl": None})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["refused_file"] == 1
    assert "points outside the database folder" in ds.skipped_files[0]["message"]
    with pytest.raises(sn.ScenarioFormatError, match="not a plain file name"):
        list(sn.iter_scenarios(db))


def test_duplicate_scenario_ids_are_read_once_and_counted(db, tmp_path):
    first = sorted(p for p in db.iterdir() if p.name.startswith("sd_"))[0]
    add_files(db, {"sd_copy_v0_0.pkl": first.read_bytes()})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.num_scenarios == 3 and ds.skipped["duplicate_scenario_id"] == 1
    assert "already read from" in ds.skipped_files[0]["message"]
    # one folder given twice (or reached twice from a parent) is one database, read once
    twice = ScenarioDataset([db, db], FeatureConfig(), verbose=False)
    assert len(twice) == 6 and twice.num_scenarios == 3 and twice.skipped["duplicate_scenario_id"] == 1


# ------------------------------------------------------------------------------------ malformed fields


def _entry_lanes(raw):
    raw["map_features"]["100"]["entry_lanes"] = 5


def _int_ts(raw):
    raw["metadata"]["ts"] = 5


def _int_targets(raw):
    raw["metadata"]["tracks_to_predict"] = 7


def _string_cti(raw):
    raw["metadata"]["current_time_index"] = "ten"


def _list_track_metadata(raw):
    raw["tracks"]["2"]["metadata"] = [1, 2]


def _zero_length(raw):
    raw["length"] = 0


def _deep_length(raw):
    nested = 0
    for _ in range(50):
        nested = [nested]
    raw["length"] = nested


MALFORMED = {
    "non-list entry_lanes": (_entry_lanes, "map_features/100/entry_lanes: expected a list of ids, got int"),
    "int ts": (_int_ts, "metadata/ts: expected a sequence of times"),
    "int tracks_to_predict": (_int_targets, "metadata/tracks_to_predict: expected a dict or a list"),
    "string current_time_index": (_string_cti, "metadata/current_time_index: expected an int, got str"),
    "list track metadata": (_list_track_metadata, "tracks/2/metadata: expected a dict, got list"),
    "zero-length scenario": (_zero_length, "length: 0 steps"),
    "nested length": (_deep_length, "length: expected an int, got list"),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_fields_are_one_counted_skip_naming_file_and_field(db, tiny_raw_scenario, case):
    mutate, expected = MALFORMED[case]
    raw = tiny_raw_scenario(5)
    mutate(raw)
    add_files(db, {"sd_bad_v0_5.pkl": pickle.dumps(raw, protocol=4)})
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped["unreadable_scenario"] == 1
    (skip,) = ds.skipped_files
    assert skip["message"] == f"{db / 'sd_bad_v0_5.pkl'}: {expected}" or \
        skip["message"].startswith(f"{db / 'sd_bad_v0_5.pkl'}: {expected}")
    assert skip["key"] == expected.split(":")[0]
    stats = collect_stats(db, progress=False)
    assert stats["read"] == 3 and len(stats["errors"]) == 1 and expected in stats["errors"][0]


def test_an_int_mapping_value_is_one_counted_skip(db):
    _, files, mapping = sn.read_dataset_summary(db)
    mapping[files[1]] = 5
    (db / sn.MAPPING_FILE).write_bytes(pickle.dumps(mapping, protocol=4))
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 4 and ds.skipped["unreadable_scenario"] == 1
    expected = f"{sn.MAPPING_FILE}: {files[1]}: expected a folder name (str), got int"
    assert expected in ds.skipped_files[0]["message"]
    stats = collect_stats(db, progress=False)
    assert stats["read"] == 2 and len(stats["errors"]) == 1


def test_agent_and_map_caps_are_counted(db, tiny_raw_scenario):
    raw = tiny_raw_scenario(6)
    for i in range(10, 30):
        raw["tracks"][str(i)] = raw["tracks"]["3"]
    add_files(db, {"sd_crowd_v0_6.pkl": pickle.dumps(raw, protocol=4)})
    limits = ReadLimits(max_agents=20, max_map_features=100)
    ds = ScenarioDataset(db, FeatureConfig(), verbose=False, limits=limits)
    assert len(ds) == 6 and ds.skipped["too_many_agents"] == 1
    assert "24 agents, more than the cap of 20" in ds.skipped_files[0]["message"]
    few_map = ScenarioDataset(db, FeatureConfig(), verbose=False, limits=ReadLimits(max_map_features=5))
    assert len(few_map) == 0 and few_map.skipped["too_many_map_features"] == 4
    assert len(ScenarioDataset(db, FeatureConfig(), verbose=False)) == 8  # the default caps let it in


# ------------------------------------------------------------------------------------------ the cache


def test_a_warm_cache_reports_the_same_skips(db, bad_entries, caplog):
    cold = ScenarioDataset(db, FeatureConfig(), verbose=False)
    warm = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert warm.shards_loaded == 1 and cold.shards_built == 1
    assert warm.skipped == cold.skipped and warm.skipped_files == cold.skipped_files
    assert warm.report().splitlines()[1:] == cold.report().splitlines()[1:]
    assert len(cold.report().splitlines()) == 4
    assert sum("sd_fifo_v0_a.pkl" in r.getMessage() for r in caplog.records if r.levelname == "WARNING") == 2


def test_a_full_disk_warns_and_builds_without_the_cache(db, tmp_path, monkeypatch):
    def no_space(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(dataset_module.os, "fsync", no_space)
    with pytest.warns(CacheWriteWarning, match="No space left on device"):
        ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6
    assert not [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]  # no partial file left


def test_a_read_only_cache_folder_warns_and_builds_without_it(db, tmp_path, monkeypatch):
    if os.geteuid() == 0:  # root writes anywhere: make the folder a file instead
        (tmp_path / "blocked").write_text("not a folder")
        monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "blocked" / "cache"))
    else:
        (tmp_path / "ro").mkdir(mode=0o500)
        monkeypatch.setenv("PCM_LITE_CACHE", str(tmp_path / "ro" / "cache"))
    with pytest.warns(CacheWriteWarning):
        ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6


def test_no_warning_when_all_is_well(db):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds = ScenarioDataset(db, FeatureConfig(), verbose=False)
    assert len(ds) == 6 and ds.skipped_files == [] and len(ds.report().splitlines()) == 1
