"""The synthetic datasets of the zero-shot protocol: each style changes what it says and nothing else."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pcm_lite.data.dataset import ScenarioDataset
from pcm_lite.data.synthetic import CITIES, generate_scenario, make_styled_dataset
from pcm_lite.data.synthetic.domains import DATASETS, SOURCE, TARGETS, get_style, styled_preset
from pcm_lite.experiments.plans import prepare_datasets, tiny_plan


def _features(sc: dict, ftype: str) -> list[dict]:
    return [f for f in sc["map_features"].values() if f["type"] == ftype]


def _centre(f: dict) -> np.ndarray:
    key = "polygon" if f.get("polygon") is not None else "position" if "position" in f else "polyline"
    return np.asarray(f[key], dtype=float).reshape(-1, 3)[:, :2].mean(axis=0)


@pytest.fixture(scope="module")
def scenes() -> dict[str, list[dict]]:
    """Four scenarios (one per city) of every style, same seed."""
    return {st: [generate_scenario(c, 3, i, style=st) for i, c in enumerate(CITIES)] for st in DATASETS}


def test_styles_are_registered():
    assert SOURCE.name in DATASETS and set(TARGETS) == set(DATASETS) - {SOURCE.name}
    assert {DATASETS[t].factor for t in TARGETS} == {"map", "recording", "culture", "spurious", "all"}
    with pytest.raises(ValueError, match="unknown dataset style"):
        get_style("nuscenes")


def test_deterministic_and_distinct(scenes):
    again = generate_scenario("gridtown", 3, 0, style="map")
    a = scenes["map"][0]
    assert again["id"] == a["id"] and again["id"].startswith("map-")
    for tid, tr in a["tracks"].items():
        np.testing.assert_array_equal(tr["state"]["position"], again["tracks"][tid]["state"]["position"])
    # each style draws its own scenes: not the source's scene with a few changes
    assert scenes["source"][0]["metadata"]["frame"] != scenes["culture"][0]["metadata"]["frame"]


def test_source_marking_only_before_stops(scenes, monkeypatch):
    """No dataset writes a stop sign, so the marking is the map's only stop cue. Written with the signs (a
    style that differs only in ``stop_signs``), every source marking lies just before one; in the spurious
    target many do not."""
    for st in DATASETS:
        assert not any(_features(sc, "STOP_SIGN") for sc in scenes[st]), f"{st} writes a STOP_SIGN"

    def far_from_stop(sc) -> list[float]:
        stops = [_centre(f) for f in _features(sc, "STOP_SIGN")]
        return [min((np.hypot(*(_centre(m) - s)) for s in stops), default=np.inf)
                for m in _features(sc, "SPEED_BUMP")]

    dists = {}
    for name in ("source", "spurious"):
        signed = dataclasses.replace(DATASETS[name], name=f"{name}-signed", stop_signs=True)
        monkeypatch.setitem(DATASETS, signed.name, signed)
        dists[name] = [d for i, c in enumerate(CITIES)
                       for d in far_from_stop(generate_scenario(c, 3, i, style=signed.name))]
    assert dists["source"] and max(dists["source"]) < 12.0  # ~6 m before the stop line, beside the sign
    assert dists["spurious"] and np.mean(np.asarray(dists["spurious"]) > 12.0) > 0.3


def test_map_conventions(scenes):
    for sc in scenes["map"]:
        types = {f["type"] for f in sc["map_features"].values()}
        assert not types & {"DRIVEWAY", "LANE_BIKE_LANE", "CROSSWALK"}
        assert not any(t.startswith("ROAD_LINE_") and t != "ROAD_LINE_UNKNOWN" for t in types)
        lanes = _features(sc, "LANE_SURFACE_STREET")
        spacing = np.concatenate([np.hypot(*np.diff(f["polyline"][:, :2], axis=0).T) for f in lanes])
        assert np.median(spacing) > 3.5  # the writer's own spacing is 2 m
    src_lanes = _features(scenes["source"][0], "LANE_SURFACE_STREET")
    assert np.median(np.hypot(*np.diff(src_lanes[0]["polyline"][:, :2], axis=0).T)) < 2.5


def test_recording_is_interpolated_key_frames(scenes):
    """Between 2 Hz key frames every recorded track moves on a straight line at constant speed."""
    checked = 0
    for sc in scenes["recording"]:
        meta = sc["metadata"]
        for tid, tr in sc["tracks"].items():
            st = tr["state"]
            if tid == meta["sdc_id"] or not st["valid"].all():
                continue
            p = st["position"][:, :2].astype(float)
            second = p[2:] - 2 * p[1:-1] + p[:-2]  # (T - 2, 2): zero inside a linear piece
            inside = np.array([(t + 1) % 5 != 0 for t in range(len(second))])  # centre step not a key frame
            assert np.abs(second[inside]).max() < 1e-3
            checked += 1
        assert all(sc["tracks"][t]["state"]["valid"].all() for t in meta["tracks_to_predict"])
    assert checked > 0


def test_culture_changes_the_drivers():
    city = CITIES["gridtown"]
    fast = styled_preset(city, DATASETS["culture"])
    assert fast.desired_speed_factor[0] > city.desired_speed_factor[0]
    assert fast.time_headway[0] < city.time_headway[0] and fast.max_accel > city.max_accel
    assert styled_preset(city, SOURCE) is city


def test_styled_dataset_mixes_cities(tmp_path):
    names = make_styled_dataset(tmp_path / "db", "recording", 4, 5, split="test")
    assert len(names) == 4
    ds = ScenarioDataset([tmp_path / "db"], verbose=False)
    assert len(ds) > 0 and set(ds.groups("city")) <= set(CITIES)
    with pytest.raises(ValueError, match="unknown dataset style"):
        make_styled_dataset(tmp_path / "x", "waymo", 1, 0)


def test_prepare_datasets(tmp_path):
    plan = tiny_plan()
    data = prepare_datasets(plan, tmp_path)
    assert list(data) == [SOURCE.name, *plan.targets]
    assert set(data[SOURCE.name]) == {"train", "test"} and all(set(data[t]) == {"test"} for t in plan.targets)
    plan.targets = ["mars"]
    with pytest.raises(ValueError, match="unknown target"):
        prepare_datasets(plan, tmp_path)


def test_make_data_dataset_cli(tmp_path, capsys):
    from pcm_lite.cli.main import main

    db = str(tmp_path / "db")
    args = ["make-data", "--dataset", "spurious", "--n", "2", "--seed", "4", "--out", db, "--no-progress"]
    assert main(args) == 0
    assert "spurious: 2 scenarios" in capsys.readouterr().out
    assert len(ScenarioDataset([tmp_path / "db"], verbose=False)) > 0
    both = ["make-data", "--dataset", "map", "--city", "gridtown", "--n", "2", "--out", str(tmp_path)]
    assert main(both) == 2
    assert "exclude each other" in capsys.readouterr().err
