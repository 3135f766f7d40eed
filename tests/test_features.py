"""Tests of pcm_lite.data.features on hand-built canonical scenarios (and on real files when present)."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import numpy as np
import pytest

from pcm_lite.config import FeatureConfig, paper
from pcm_lite.data.batch import AGENT_FEATURES, F_A, F_M, MAP_FEATURES, MAP_TYPES
from pcm_lite.data.features import (
    SampleError,
    candidate_targets,
    choose_anchor,
    featurize,
    featurize_scenario,
    finite_diff,
    map_type_index,
    resample_polylines,
    target_selection,
    to_world,
)
from pcm_lite.data.scenario import MapFeature, Scenario, Track

CH = {n: i for i, n in enumerate(AGENT_FEATURES)}
MCH = {n: i for i, n in enumerate(MAP_FEATURES)}
DT = 0.1


def make_track(tid, xy, heading, valid=None, type_="VEHICLE", vel=None):
    """A Track from (T, 2) positions; velocity = finite differences of the positions unless given."""
    xy = np.asarray(xy, dtype=float)
    T = len(xy)
    if vel is None:
        vel = np.gradient(xy, DT, axis=0)
    return Track(
        id=tid, type=type_, position=xy, heading=np.broadcast_to(np.asarray(heading, float), (T,)).copy(),
        velocity=np.asarray(vel, float), valid=np.ones(T, bool) if valid is None else np.asarray(valid, bool),
        length=np.full(T, 4.5), width=np.full(T, 1.9),
    )


def make_scenario(T=91, cti=20, ttp=("ego",), extra_tracks=(), sdc="ego"):
    """A scenario with an ego turning gently left at ~10 m/s, a few neighbours, and a small map."""
    t = np.arange(T) * DT
    yaw = 0.3 + 0.05 * t  # (T,) heading, slowly turning
    speed = 10.0 + 0.5 * t
    # integrate a smooth path
    vxy = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], axis=1)
    xy = np.array([100.0, -50.0]) + np.cumsum(vxy, axis=0) * DT
    tracks = {"ego": make_track("ego", xy, yaw, vel=vxy)}
    a = cti if cti is not None and cti >= 20 else 20
    rng = np.random.default_rng(0)
    for k, d in enumerate([5.0, 12.0, 25.0, 40.0, 90.0]):  # distances from ego at the anchor
        ang = rng.uniform(-math.pi, math.pi)
        p0 = xy[a] + d * np.array([math.cos(ang), math.sin(ang)])
        v = rng.uniform(0, 8) * np.array([math.cos(ang + 1), math.sin(ang + 1)])
        pxy = p0 + (t - t[a])[:, None] * v
        tracks[f"n{k}"] = make_track(f"n{k}", pxy, ang + 1, vel=np.tile(v, (T, 1)))
    tracks["ped"] = make_track("ped", xy + np.array([3.0, 3.0]), 0.0, type_="PEDESTRIAN")
    for tr in extra_tracks:
        tracks[tr.id] = tr
    feats = {
        "lane": MapFeature("lane", "LANE_SURFACE_STREET",
                           np.stack([np.linspace(50, 250, 30), np.full(30, -40.0)], 1)),
        "line": MapFeature("line", "ROAD_LINE_SOLID_SINGLE_WHITE", xy[::5] + np.array([0.0, 2.0])),
        "edge": MapFeature("edge", "ROAD_EDGE_BOUNDARY", xy[::3] + np.array([0.0, -6.0])),
        "cw": MapFeature("cw", "CROSSWALK",
                         np.array([[120.0, -40], [124, -40], [124, -30], [120, -30], [120, -40]]),
                         is_polygon=True),
        "stop": MapFeature("stop", "STOP_SIGN", np.array([[118.0, -45.0]])),
        "far": MapFeature("far", "LANE_FREEWAY", np.array([[5000.0, 5000.0], [5010.0, 5000.0]])),
    }
    return Scenario(id="s0", dataset="test", length=T, tracks=tracks, map_features=feats,
                    current_time_index=cti, sdc_id=sdc, tracks_to_predict=list(ttp), city="testville",
                    source="mem")


def transform_scenario(sc: Scenario, phi: float, shift) -> Scenario:
    """Rotate the whole world by phi about the origin, then translate by shift."""
    c, s = math.cos(phi), math.sin(phi)
    R = np.array([[c, -s], [s, c]])
    shift = np.asarray(shift, float)
    tracks = {k: dataclasses.replace(tr, position=tr.position @ R.T + shift, heading=tr.heading + phi,
                                     velocity=tr.velocity @ R.T) for k, tr in sc.tracks.items()}
    feats = {k: dataclasses.replace(f, points=f.points @ R.T + shift) for k, f in sc.map_features.items()}
    return dataclasses.replace(sc, tracks=tracks, map_features=feats)


LITE = FeatureConfig()


def test_target_at_origin_facing_x_and_future_continuous():
    sc = make_scenario()
    s = featurize(sc, "ego", 20, LITE)
    assert s["agents"].shape == (LITE.max_agents, 21, F_A) and s["agents"].dtype == np.float32
    assert s["map"].shape == (LITE.max_polylines, LITE.polyline_points, F_M)
    last = s["agents"][0, -1]
    assert np.allclose(last[[CH["x"], CH["y"], CH["sin_theta"]]], 0.0, atol=1e-5)
    assert last[CH["cos_theta"]] == pytest.approx(1.0, abs=1e-6)
    assert last[CH["is_target"]] == 1.0 and last[CH["is_ego"]] == 1.0
    assert s["agents"][0, :, CH["time"]][0] == pytest.approx(-2.0) and last[CH["time"]] == pytest.approx(0.0)
    speed = 10.0 + 0.5 * 2.0
    assert s["state0"] == pytest.approx([0, 0, 0, speed], abs=1e-3)
    assert last[CH["vx"]] == pytest.approx(speed, rel=1e-3) and abs(last[CH["vy"]]) < 1e-3
    # the past ends where the future begins: first future step ~ v * dt ahead along +x
    assert s["target"][0, 0] == pytest.approx(speed * DT, rel=0.05) and abs(s["target"][0, 1]) < 0.05
    assert np.all(np.diff(s["agents"][0, :, 0]) > 0) and np.all(np.diff(s["target"][:, 0]) > 0)
    assert s["target_mask"].all() and s["agents_mask"][0].all()
    # back to the world
    assert np.allclose(to_world(s["target"], s["meta"]), sc.tracks["ego"].position[21:81], atol=1e-3)
    m = s["meta"]
    assert (m["scenario_id"], m["track_id"], m["anchor"], m["city"]) == ("s0", "ego", 20, "testville")


def test_frame_invariance_under_world_rotation_and_translation():
    sc = make_scenario()
    cfg = dataclasses.replace(LITE, max_polylines=8)
    a = featurize(sc, "ego", 20, cfg)
    for phi, shift in [(1.0, (1000.0, -3000.0)), (-2.5, (-7.0, 4.0)), (math.pi, (0.0, 0.0))]:
        b = featurize(transform_scenario(sc, phi, shift), "ego", 20, cfg)
        for k in ("agents", "map", "state0", "target"):
            assert np.allclose(a[k], b[k], atol=2e-3), k
        for k in ("agents_mask", "map_mask", "target_mask"):
            assert np.array_equal(a[k], b[k]), k
    # and a sample is NOT invariant to moving only the map (so the test can fail)
    moved = dataclasses.replace(sc, map_features=transform_scenario(sc, 0.5, (3.0, 0.0)).map_features)
    assert not np.allclose(featurize(moved, "ego", 20, cfg)["map"], a["map"], atol=1e-2)


def test_neighbours_sorted_within_radius_and_capped():
    sc = make_scenario()
    s = featurize(sc, "ego", 20, LITE)
    valid = s["agents_mask"][:, -1]
    n = int(valid.sum())
    assert valid[:n].all() and not valid[n:].any()
    d = np.linalg.norm(s["agents"][:n, -1, :2], axis=1)
    assert np.all(np.diff(d) >= -1e-5) and np.all(d <= LITE.agent_radius)
    # 4 vehicles within 60 m + the pedestrian (at ~4.2 m), the one at 90 m is out
    assert n == 1 + 5
    assert s["agents"][1, -1, CH["is_pedestrian"]] == 1.0  # nearest neighbour (4.24 m) is the pedestrian
    assert not s["agents"][1:, :, CH["is_target"]].any()
    capped = featurize(sc, "ego", 20, dataclasses.replace(LITE, max_agents=3))
    assert capped["agents"].shape[0] == 3
    assert np.allclose(capped["agents"][:3], s["agents"][:3])  # the nearest two neighbours are kept


def test_resampling_equal_spacing_and_endpoints():
    line = np.array([[0.0, 0.0], [1.0, 0.0], [1.5, 0.0], [9.0, 0.0], [10.0, 0.0]])
    pts, owner, valid = resample_polylines([line], 50.0, 11)
    assert pts.shape == (1, 11, 2) and valid.all() and list(owner) == [0]
    assert np.allclose(np.diff(pts[0, :, 0]), 1.0) and np.allclose(pts[0, :, 1], 0.0)
    corner = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])  # 7 m with a corner
    pts, _, _ = resample_polylines([corner], 50.0, 8)
    assert np.allclose(pts[0, 0], corner[0]) and np.allclose(pts[0, -1], corner[-1])
    # equally spaced along the arc: every point lies on the polyline at arc length k * 1 m
    arc = np.where(pts[0, :, 1] < 1e-9, pts[0, :, 0], 3.0 + pts[0, :, 1])
    assert np.allclose(arc, np.arange(8) * 1.0, atol=1e-9)
    on_line = (np.abs(pts[0, :, 1]) < 1e-9) | (np.abs(pts[0, :, 0] - 3.0) < 1e-9)
    assert on_line.all()


def test_splitting_long_polylines():
    long = np.stack([np.linspace(0, 100, 7), np.zeros(7)], 1)
    mid = np.stack([np.linspace(0, 45, 4), np.ones(4)], 1)
    point = np.array([[5.0, 5.0]])
    pts, owner, valid = resample_polylines([long, mid, point], 20.0, 5)
    assert list(owner) == [0] * 5 + [1] * 3 + [2]
    lengths = np.linalg.norm(pts[:, -1] - pts[:, 0], axis=1)
    assert np.allclose(lengths[:5], 20.0) and np.allclose(lengths[5:8], 15.0) and lengths[8] == 0
    assert np.allclose(pts[:4, -1], pts[1:5, 0])  # pieces chain end to start
    assert np.allclose(pts[0, 0], [0, 0]) and np.allclose(pts[4, -1], [100, 0])
    assert np.allclose(pts[7, -1], [45, 1])
    assert valid[:8].all() and valid[8].tolist() == [True, False, False, False, False]


def test_nearest_polylines_selected_sorted_and_masked():
    sc = make_scenario()
    cfg = dataclasses.replace(LITE, max_polylines=5, polyline_max_length=10.0)
    s = featurize(sc, "ego", 20, cfg)
    # brute force over all pieces in the target frame
    origin, th = sc.tracks["ego"].position[20], sc.tracks["ego"].heading[20]
    lines = [f.points for f in sc.map_features.values()]
    pts, _, valid = resample_polylines(lines, 10.0, cfg.polyline_points)
    dmin = np.where(valid, np.linalg.norm(pts - origin, axis=-1), np.inf).min(axis=1)
    want = np.sort(dmin[dmin <= cfg.map_radius])[:5]
    got = np.where(s["map_mask"], np.linalg.norm(s["map"][..., :2], axis=-1), np.inf).min(axis=1)
    assert np.allclose(got, want, atol=1e-3) and np.all(np.diff(got) >= 0)
    # directions are unit vectors at valid points, in the target frame
    nrm = np.linalg.norm(s["map"][..., 2:4], axis=-1)
    lines = s["map_mask"].sum(axis=1) > 1  # pieces with length (the stop sign is a single valid point)
    assert np.allclose(nrm[lines][s["map_mask"][lines]], 1.0, atol=1e-4)
    # the lane runs along world +x, i.e. at -theta0 in the target frame
    lane = [i for i in range(5) if s["map_mask"][i].all() and s["map"][i, 0, 4 + MAP_TYPES.index("lane")]]
    for i in lane:
        assert np.allclose(s["map"][i, :, 2:4], [math.cos(-th), math.sin(-th)], atol=1e-4)
    # with room for all: every piece within the radius, the rest masked, the 'far' lane never
    big = featurize(sc, "ego", 20, dataclasses.replace(cfg, max_polylines=400))
    k = int(big["map_mask"].any(axis=1).sum())
    assert k == int((dmin <= cfg.map_radius).sum()) < len(dmin)
    assert not big["map_mask"][k:].any() and not big["map"][k:].any()
    onehot = big["map"][:k, 0, 4:]
    assert np.allclose(onehot.sum(-1), 1.0)
    types = {MAP_TYPES[i] for i in onehot.argmax(-1)}
    assert {"lane", "line_white", "road_edge", "crosswalk", "other"} <= types


def test_map_type_mapping():
    want = {
        "LANE_SURFACE_STREET": "lane", "LANE_FREEWAY": "lane", "LANE_SURFACE_UNSTRUCTURE": "lane",
        "LANE_BIKE_LANE": "bike_lane", "ROAD_LINE_BROKEN_SINGLE_WHITE": "line_white",
        "ROAD_LINE_SOLID_DOUBLE_YELLOW": "line_yellow", "ROAD_LINE_PASSING_DOUBLE_YELLOW": "line_yellow",
        "ROAD_LINE_SOMETHING_NEW_WHITE": "line_white", "ROAD_EDGE_BOUNDARY": "road_edge",
        "ROAD_EDGE_SIDEWALK": "road_edge", "CROSSWALK": "crosswalk", "CROSS_WALK": "crosswalk",
        "DRIVEWAY": "driveway", "SPEED_BUMP": "speed_bump", "STOP_SIGN": "other", "UNKNOWN": "other",
    }
    for k, v in want.items():
        assert MAP_TYPES[map_type_index(k)] == v, k


def test_masks_for_short_and_partial_tracks():
    T = 91
    base = make_scenario(T=T)
    ego = base.tracks["ego"]
    valid = np.zeros(T, bool)
    valid[16:21] = True  # a neighbour seen for the last 5 steps only
    valid[30:40] = True
    part = make_track("part", ego.position + np.array([2.0, 0.0]), ego.heading, valid=valid)
    fut = np.ones(T, bool)
    fut[50:] = False  # a target with 29 valid future steps
    short = make_track("short", ego.position + np.array([0.0, 3.0]), ego.heading, valid=fut)
    sc = make_scenario(T=T, ttp=("ego", "short"), extra_tracks=[part, short])
    s = featurize(sc, "ego", 20, LITE)
    idx = [i for i in range(LITE.max_agents) if s["agents_mask"][i].sum() == 5]
    assert len(idx) == 1
    i = idx[0]
    assert s["agents_mask"][i].tolist() == [False] * 16 + [True] * 5
    assert not s["agents"][i, :16].any() and s["agents"][i, 16:, CH["length"]].min() > 0
    s2 = featurize(sc, "short", 20, LITE)
    assert s2["target_mask"].tolist() == [True] * 29 + [False] * 31
    assert not s2["target"][29:].any()
    with pytest.raises(SampleError) as e:
        featurize(sc, "short", 20, dataclasses.replace(LITE, min_future_steps=30))
    assert e.value.reason == "short_future"
    with pytest.raises(SampleError) as e:
        featurize(sc, "part", 25, LITE)
    assert e.value.reason == "missing_anchor"


def test_no_acceleration_spike_after_gap():
    T = 91
    t = np.arange(T) * DT
    ego20 = make_scenario().tracks["ego"].position[20]
    xy = ego20 + np.stack([5.0 * (t - 2.0), np.zeros(T)], 1)  # passes the ego at t_H
    valid = np.ones(T, bool)
    valid[8:12] = False
    garbage = xy.copy()
    garbage[8:12] = 0.0  # real files hold garbage (x = y = 0) at invalid steps
    # a track with recorded velocity, and one without (zeros -> finite-difference fallback)
    rec = make_track("rec", garbage + [0, 3], 0.0, valid=valid, vel=np.tile([5.0, 0.0], (T, 1)))
    nov = make_track("nov", garbage + [0, -3], 0.0, valid=valid, vel=np.zeros((T, 2)))
    sc = make_scenario(T=T, extra_tracks=[rec, nov])
    s = featurize(sc, "ego", 20, LITE)
    ids = [i for i in range(1, LITE.max_agents) if s["agents_mask"][i].sum() == 17]
    assert len(ids) == 2
    for i in ids:
        m = s["agents_mask"][i]
        acc = np.linalg.norm(s["agents"][i, m][:, 6:8], axis=1)
        assert acc.max() < 1e-3, acc.max()
        vel = s["agents"][i, m][:, 4:6]
        assert np.allclose(np.linalg.norm(vel, axis=1), 5.0, atol=1e-3)
    # the naive difference would have spiked (so the test can fail)
    naive = np.abs(np.diff(np.diff(garbage[:, 0]) / DT) / DT)
    assert naive.max() > 100
    # finite_diff on its own: isolated valid step -> 0, one-sided at edges
    x = np.array([[[0.0], [1.0], [2.0], [50.0], [4.0]]])
    v = finite_diff(x, np.array([[True, True, True, False, True]]), 1.0)
    assert v[0, :, 0].tolist() == [1.0, 1.0, 1.0, 0.0, 0.0]


def test_features_do_not_look_into_the_future():
    sc = make_scenario()
    a = featurize(sc, "ego", 20, LITE)
    ego = sc.tracks["ego"]
    pos = ego.position.copy()
    pos[21:] += np.array([0.0, 30.0]) * (np.arange(len(pos) - 21)[:, None] * DT) ** 2  # wild future
    sc2 = dataclasses.replace(sc, tracks={**sc.tracks, "ego": dataclasses.replace(ego, position=pos)})
    b = featurize(sc2, "ego", 20, LITE)
    assert np.allclose(a["agents"], b["agents"]) and np.allclose(a["map"], b["map"])
    assert not np.allclose(a["target"], b["target"])


def test_anchor_choice():
    cfg = LITE
    assert choose_anchor(make_scenario(cti=10), cfg) == 20  # Waymo motion files: 11 past -> anchor 20
    assert choose_anchor(make_scenario(T=199, cti=0), cfg) == 20  # Waymo 20 s files
    assert choose_anchor(make_scenario(cti=30), cfg) == 30
    assert choose_anchor(make_scenario(cti=None), cfg) == 20


def test_skip_and_count_reasons():
    T = 91
    ego = make_scenario().tracks["ego"]
    late = np.zeros(T, bool)
    late[25:] = True
    ttp = ("ego", "ped", "ghost", "late", "gone")
    gone = np.ones(T, bool)
    gone[25:] = False  # only 4 future steps
    sc = make_scenario(ttp=ttp, extra_tracks=[
        make_track("late", ego.position + 10, ego.heading, valid=late),
        make_track("gone", ego.position - 10, ego.heading, valid=gone),
    ])
    samples, skipped = featurize_scenario(sc, LITE)
    assert [s["meta"]["track_id"] for s in samples] == ["ego"]
    assert skipped == Counter(not_predict_type=1, unknown_track=1, missing_anchor=1, short_future=1)
    assert candidate_targets(sc, LITE) == [("ego", 20)]
    # without tracks_to_predict, target_rule "all" (one window) makes every vehicle a candidate
    auto = dataclasses.replace(sc, tracks_to_predict=[])
    every = dataclasses.replace(LITE, target_rule="all", anchor_stride=0)
    targets, sk = target_selection(auto, every)
    assert {t for t, _ in targets} == {"ego", "n0", "n1", "n2", "n3", "n4"}
    assert sk == Counter(missing_anchor=1, short_future=1)
    # a truncated window without current_time_index is ambiguous
    trunc = dataclasses.replace(make_scenario(T=66, cti=None), tracks_to_predict=[])
    samples, sk = featurize_scenario(trunc, every)
    assert not samples and sk["ambiguous_anchor"] == 6
    # a NaN at a valid step is caught, not passed on
    bad = make_track("bad", ego.position + 1, ego.heading)
    bad.length[15] = np.nan
    samples, sk = featurize_scenario(make_scenario(ttp=("ego",), extra_tracks=[bad]), LITE)
    assert not samples and sk == Counter(non_finite=1)


def test_featurize_matches_featurize_scenario():
    sc = make_scenario(ttp=("ego", "n0", "n1"))
    samples, skipped = featurize_scenario(sc, LITE)
    assert [s["meta"]["track_id"] for s in samples] == ["ego", "n0", "n1"] and not skipped
    for s in samples:
        one = featurize(sc, s["meta"]["track_id"], 20, LITE)
        for k in ("agents", "agents_mask", "map", "map_mask", "state0", "target", "target_mask"):
            assert np.array_equal(one[k], s[k]), k
    assert not np.allclose(samples[0]["map"], samples[1]["map"])  # each target has its own frame


def test_paper_sizes():
    cfg = paper().features
    s = featurize(make_scenario(), "ego", 20, cfg)
    assert s["agents"].shape == (cfg.max_agents, 21, F_A) and s["map"].shape == (384, 20, F_M)
    assert s["map_mask"].shape == (384, 20) and s["target"].shape == (60, 2) and s["state0"].shape == (4,)


def test_real_waymo_frames():
    from pcm_lite.paths import shared_real_dir

    root = shared_real_dir()
    if root is None:
        pytest.skip("../shared/scenarionet-real not present")
    scenarionet = pytest.importorskip("pcm_lite.data.scenarionet")
    if not hasattr(scenarionet, "iter_scenarios"):
        pytest.skip("pcm_lite.data.scenarionet reader not available yet")
    cfg = FeatureConfig(target_rule="all", anchor_stride=0)  # one window per file: every vehicle at t_H
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        n = moved = 0
        for sc in scenarionet.iter_scenarios(folder):
            samples, _ = featurize_scenario(sc, cfg)
            for s in samples:
                n += 1
                for k in ("agents", "map", "state0", "target"):
                    assert np.isfinite(s[k]).all(), (folder.name, k)
                a0 = s["agents"][0, -1]
                assert np.abs(a0[:2]).max() < 1e-3 and abs(a0[CH["sin_theta"]]) < 1e-4
                assert s["agents_mask"][0, -1] and s["target_mask"].sum() >= cfg.min_future_steps
                assert not s["agents"][~s["agents_mask"]].any() and not s["map"][~s["map_mask"]].any()
                assert not s["target"][~s["target_mask"]].any()
                # the future starts near where the past ends (one step at the current speed)
                first = int(np.argmax(s["target_mask"]))
                jump = np.linalg.norm(s["target"][first])
                v = float(s["state0"][3])
                assert jump <= abs(v) * DT * (first + 1) + 1.0
                # a moving target drives along +x: 1 s ahead lies in front, 1 s back behind (real tracks
                # jitter step to step, so look a second away)
                if v > 2.0 and s["target_mask"][9] and s["agents_mask"][0, -11]:
                    ahead, behind = s["target"][9], s["agents"][0, -11, :2]
                    assert ahead[0] > 0.3 * v and abs(ahead[1]) < 0.5 * ahead[0] + 0.5
                    assert behind[0] < -0.1 * v and abs(behind[1]) < 0.5 * abs(behind[0]) + 0.5
                    moved += 1
        assert moved > 0, folder.name
        assert n > 0, folder.name
