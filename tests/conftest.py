"""Shared pytest fixtures: the real-data folder and a tiny synthetic-style raw ScenarioNet scenario.

``make_tiny_raw_scenario`` builds a small *valid* raw scenario dict in the style of
``pcm_lite.data.synthetic``
(dt 0.1 s, 81 steps, ``current_time_index`` 20, a few VEHICLE / PEDESTRIAN tracks, two lanes, lines, edges and
a crosswalk). Tests build the converter variants by mutating it. Use it through the ``tiny_raw_scenario``
fixture (the factory) or the ``tiny_db`` fixture (a written database of three of them).
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from pcm_lite import paths


def _lane(y: float, x0: float = -60.0, x1: float = 60.0, n: int = 25) -> np.ndarray:
    """A straight polyline along +x at height y: (n, 3) float32 with z = 0."""
    x = np.linspace(x0, x1, n)
    return np.stack([x, np.full(n, y), np.zeros(n)], axis=1).astype(np.float32)


def _track(obj_id: str, kind: str, x0: float, y0: float, vx: float, vy: float, T: int,
           valid_from: int = 0, valid_to: int | None = None, size=(4.5, 1.9, 1.6), dt: float = 0.1) -> dict:
    """A constant-velocity track; steps outside [valid_from, valid_to) are invalid and hold zeros."""
    t = np.arange(T) * dt
    pos = np.stack([x0 + vx * t, y0 + vy * t, np.zeros(T)], axis=1)  # (T, 3)
    valid = np.zeros(T, dtype=bool)
    valid[valid_from:valid_to] = True
    pos[~valid] = 0.0
    heading = np.full(T, np.arctan2(vy, vx))
    vel = np.tile([vx, vy], (T, 1))
    vel[~valid] = 0.0
    length, width, height = (np.full(T, s, dtype=np.float32) for s in size)
    return {
        "type": kind,
        "state": {
            "position": pos.astype(np.float32), "heading": heading.astype(np.float32),
            "velocity": vel.astype(np.float32), "valid": valid,
            "length": length, "width": width, "height": height,
        },
        "metadata": {"track_length": T, "type": kind, "object_id": obj_id, "dataset": "pcm-synthetic"},
    }


def make_tiny_raw_scenario(index: int = 0, length: int = 81, city: str = "testville") -> dict:
    """A small valid raw scenario dict (synthetic style); ``index`` shifts the scene so scenarios differ."""
    T, shift = length, 2.0 * index
    tracks = {
        "0": _track("0", "VEHICLE", -30.0 + shift, 0.0, 8.0, 0.0, T),  # the SDC, lane 100
        "1": _track("1", "VEHICLE", -45.0 + shift, 0.0, 9.0, 0.0, T),
        "2": _track("2", "VEHICLE", 40.0 - shift, 3.5, -7.0, 0.0, T, valid_from=5, valid_to=70),
        "3": _track("3", "PEDESTRIAN", 10.0, -4.0, 0.0, 1.2, T, size=(0.6, 0.6, 1.8)),
    }
    map_features = {
        "100": {"type": "LANE_SURFACE_STREET", "polyline": _lane(0.0), "entry_lanes": [],
                "exit_lanes": ["102"], "speed_limit_kmh": 50.0},
        "101": {"type": "LANE_SURFACE_STREET", "polyline": _lane(3.5)[::-1].copy(), "entry_lanes": [],
                "exit_lanes": [], "speed_limit_kmh": 50.0},
        "102": {"type": "LANE_SURFACE_STREET", "polyline": _lane(0.0, 60.0, 90.0, 7), "entry_lanes": ["100"],
                "exit_lanes": [], "speed_limit_kmh": 50.0},
        "200": {"type": "ROAD_LINE_BROKEN_SINGLE_WHITE", "polyline": _lane(1.75)},
        "201": {"type": "ROAD_EDGE_BOUNDARY", "polyline": _lane(-1.75)},
        "202": {"type": "ROAD_EDGE_BOUNDARY", "polyline": _lane(5.25)},
        "300": {"type": "CROSSWALK", "polygon": np.array(
            [[8, -2, 0], [12, -2, 0], [12, 7, 0], [8, 7, 0]], dtype=np.float32)},
    }
    types = {k: v["type"] for k, v in tracks.items()}
    each_type: defaultdict = defaultdict(int)
    for kind in types.values():
        each_type[kind] += 1
    sid = f"tiny-{index}"
    metadata = {
        "dataset": "pcm-synthetic", "id": sid, "scenario_id": sid, "city": city,
        "ts": (np.arange(T) * 0.1).astype(np.float32), "coordinate": "right-handed",
        "metadrive_processed": False,
        "sdc_id": "0", "current_time_index": 20, "track_length": T,
        "tracks_to_predict": {
            tid: {"track_index": list(tracks).index(tid), "track_id": tid, "difficulty": 0,
                  "object_type": types[tid]}
            for tid in ("1", "2")
        },
        "object_summary": {
            tid: {"type": types[tid], "object_id": tid, "track_length": T,
                  "valid_length": int(tr["state"]["valid"].sum()),
                  "continuous_valid_length": int(tr["state"]["valid"].sum()), "moving_distance": 1.0}
            for tid, tr in tracks.items()
        },
        "number_summary": {"num_objects": len(tracks), "object_types": set(types.values()),
                           "num_objects_each_type": each_type},
    }
    return {"id": sid, "version": "v0", "length": T, "tracks": tracks, "dynamic_map_states": {},
            "map_features": map_features, "metadata": metadata}


@pytest.fixture
def tiny_raw_scenario():
    """The factory :func:`make_tiny_raw_scenario` (call it: ``tiny_raw_scenario(index=1)``)."""
    return make_tiny_raw_scenario


@pytest.fixture
def tiny_db(tmp_path: Path) -> Path:
    """A ScenarioNet database of three tiny scenarios, written by ``scenarionet.write_dataset``."""
    from pcm_lite.data.scenarionet import write_dataset

    folder = tmp_path / "tiny_db"
    write_dataset(folder, [make_tiny_raw_scenario(i) for i in range(3)])
    return folder


def pytest_collection_modifyitems(config, items):
    """Mark every test that uses ``real_dir`` as ``real`` (``-m "not real"`` deselects them)."""
    for item in items:
        if "real_dir" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.real)


@pytest.fixture
def real_dir() -> Path:
    """``../shared/scenarionet-real`` (real Waymo databases), or skip the test when it is absent."""
    path = paths.shared_real_dir()
    if path is None:
        pytest.skip("real ScenarioNet data (../shared/scenarionet-real) not present")
    return path


def add_files(db: Path, files: dict, sub: str = "") -> None:
    """Add scenario files (``None``: list only) to a written database, into ``db/sub``, and to its summary and
    mapping: how the hostile-file tests plant a bad file beside good ones."""
    import pickle

    from pcm_lite.data import scenarionet as sn

    summary, _, mapping = sn.read_dataset_summary(db, check_file_existence=False)
    for name, data in files.items():
        if data is not None:
            (db / sub / name).parent.mkdir(parents=True, exist_ok=True)
            (db / sub / name).write_bytes(data)
        summary[name], mapping[name] = {}, sub
    (db / sn.SUMMARY_FILE).write_bytes(pickle.dumps(summary, protocol=4))
    (db / sn.MAPPING_FILE).write_bytes(pickle.dumps(mapping, protocol=4))
