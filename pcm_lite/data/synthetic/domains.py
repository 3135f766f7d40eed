"""Synthetic *datasets*: families of generated cities that differ the way real datasets do.

The paper's zero-shot settings (nuPlan -> nuScenes, WOMD -> nuPlan) move between datasets that record the same
kinds of driving but differ in their cities, map conventions, recording and driving culture. A
:class:`DatasetStyle` reproduces that at laptop scale: every dataset mixes the same four city layouts
(:data:`pcm_lite.data.synthetic.cities.CITIES`: grid, organic, radial and winding streets, so straight roads,
gentle curves, junction turns and stops all occur in each) and changes one group of factors:

* **map conventions** -- polyline point spacing, which feature types the map has, line types (a generic
  ``ROAD_LINE_UNKNOWN`` instead of white / yellow), and registration noise (the whole map shifted and turned
  against the tracks, one draw per scenario);
* **recording** -- tracks recorded at 2 Hz key frames and linearly interpolated to 10 Hz (what ScenarioNet's
  nuScenes converter does), more tracking noise, and a sensor range around the recording car;
* **driving culture** -- desired speeds, time gaps, accelerations and turning speeds;
* **a spurious map feature** -- a transverse marking (written as ``SPEED_BUMP``, a map type of its own in
  the features) that in the source lies on every approach to a stop-controlled junction and nowhere else.
  No dataset writes ``STOP_SIGN`` features, so in the source the marking is the map's only stop cue and
  predicts stopping perfectly; in the ``spurious`` target it lies on approaches drawn at random, with no
  link to stopping. This is the case the paper's intervention do(Z_M^-) is designed for: a model that reads
  "marking -> stop" is wrong in the target. :func:`pcm_lite.evaluation.probes.without_marking` removes the
  marking from a batch, the counterfactual twin of every scene.

:data:`DATASETS` holds the source and one target per factor, plus ``all``, which shifts every factor at once.
The generator itself (:func:`pcm_lite.data.synthetic.generate_scenario` with ``style=``) applies a style in
three places: the city preset (culture), the written map (markings) and two post-processing passes over the
written scenario dict (:func:`restyle_map`, :func:`restyle_recording`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from pcm_lite.data.synthetic.cities import CITIES, CityPreset
from pcm_lite.data.synthetic.geometry import resample

#: bumped whenever the datasets' content changes (cached generated folders carry it in their names):
#: 2 = no STOP_SIGN features in any dataset, the marking's own map type
DATASET_VERSION: int = 2


@dataclass(frozen=True)
class DatasetStyle:
    """How one synthetic dataset records and maps its cities (defaults: the source dataset's conventions)."""

    name: str
    """Key in :data:`DATASETS`; also the folder and table name."""
    description: str
    """One line for tables and the README."""
    factor: str
    """Which factor this dataset shifts against the source: ``none``, ``map``, ``recording``, ``culture``,
    ``spurious`` or ``all``."""
    cities: tuple[str, ...] = tuple(CITIES)
    """City presets mixed in turn (scenario ``i`` uses ``cities[i % len(cities)]``)."""

    # --- map conventions -------------------------------------------------------------------------------
    lane_step: float = 0.0
    """Lane centre-line point spacing in metres (0: the writer's 2 m)."""
    drop_types: tuple[str, ...] = ()
    """Map feature types this dataset does not record."""
    generic_lines: bool = False
    """Write every ``ROAD_LINE_*`` as ``ROAD_LINE_UNKNOWN`` (no white / yellow distinction)."""
    map_shift: float = 0.0
    """Std (m) of the map's registration offset against the tracks, per axis, one draw per scenario."""
    map_turn_deg: float = 0.0
    """Std (degrees) of the map's registration rotation about the recording car's position at t_H."""

    # --- recording -------------------------------------------------------------------------------------
    keyframe_hz: float = 10.0
    """Rate at which tracks are recorded; below 10 Hz they are linearly interpolated to 10 Hz."""
    track_noise: float = 0.0
    """Std (m) of extra white position noise on every recorded frame (heading: ``track_noise / 5`` rad)."""
    sensor_range: float = 0.0
    """Tracks farther than this (m) from the recording car are not recorded at that step (0: everywhere)."""

    # --- driving culture -------------------------------------------------------------------------------
    speed_factor: float = 1.0
    """Multiplies every city's mean desired speed (as a multiple of the limit)."""
    headway_factor: float = 1.0
    """Multiplies the IDM time headway and jam distance."""
    accel_factor: float = 1.0
    """Multiplies the IDM maximum acceleration and comfortable deceleration."""
    turn_factor: float = 1.0
    """Multiplies the comfortable lateral acceleration (faster turns and curves)."""

    # --- the spurious feature --------------------------------------------------------------------------
    marking: str = "stop"
    """``stop``: a marking on every approach to a stop-controlled junction; ``random``: on approaches drawn
    with probability :attr:`marking_prob`, whatever the rule; ``none``: no marking."""
    marking_prob: float = 0.3
    """Under ``random``: the chance that a junction approach gets a marking."""
    stop_signs: bool = False
    """Write a ``STOP_SIGN`` at stop-controlled approaches (the plain cities, no style, do). Off in every
    dataset, so that the marking is the only map cue of a stop and the spurious test can bite."""


SOURCE = DatasetStyle(
    name="source",
    description="the four cities, 10 Hz tracks, full maps, a marking before every stop junction (the map's "
                "only stop cue: no dataset has stop signs)",
    factor="none",
)
_MAP = dict(lane_step=5.0, drop_types=("DRIVEWAY", "LANE_BIKE_LANE", "CROSSWALK"), generic_lines=True,
            map_shift=0.5, map_turn_deg=0.5)
_RECORDING = dict(keyframe_hz=2.0, track_noise=0.1, sensor_range=70.0)
_CULTURE = dict(speed_factor=1.2, headway_factor=0.7, accel_factor=1.4, turn_factor=1.3)
_SPURIOUS = dict(marking="random")

#: The source and the targets, by name (the tables' column order).
DATASETS: dict[str, DatasetStyle] = {
    s.name: s
    for s in (
        SOURCE,
        DatasetStyle("map", "map conventions: 5 m lane points, no driveways / bike lanes / crosswalks, "
                     "generic line types, ~0.5 m registration noise", "map", **_MAP),
        DatasetStyle("recording", "recording: 2 Hz key frames interpolated to 10 Hz, 0.1 m tracking noise, "
                     "70 m sensor range", "recording", **_RECORDING),
        DatasetStyle("culture", "driving culture: desired speeds x1.2, time gaps x0.7, accelerations x1.4, "
                     "lateral acceleration x1.3", "culture", **_CULTURE),
        DatasetStyle("spurious", "the marking on random junction approaches, unrelated to stopping",
                     "spurious", **_SPURIOUS),
        DatasetStyle("all", "every factor above at once", "all",
                     **_MAP, **_RECORDING, **_CULTURE, **_SPURIOUS),
    )
}
TARGETS: tuple[str, ...] = tuple(n for n in DATASETS if n != SOURCE.name)  #: the unseen datasets


def get_style(name: str) -> DatasetStyle:
    """Return the dataset style ``name`` or raise a ``ValueError`` listing the known ones."""
    try:
        return DATASETS[name]
    except KeyError:
        raise ValueError(f"unknown dataset style {name!r}; choose one of {sorted(DATASETS)}") from None


def styled_preset(city: CityPreset, style: DatasetStyle) -> CityPreset:
    """The city preset under the style's driving culture (the same preset under the source's culture)."""
    factors = (style.speed_factor, style.headway_factor, style.accel_factor, style.turn_factor)
    if factors == (1.0, 1.0, 1.0, 1.0):
        return city
    mu, sd = city.desired_speed_factor
    th_mu, th_sd = city.time_headway
    return dataclasses.replace(
        city,
        desired_speed_factor=(mu * style.speed_factor, sd),
        time_headway=(th_mu * style.headway_factor, th_sd * style.headway_factor),
        min_gap=city.min_gap * style.headway_factor,
        max_accel=city.max_accel * style.accel_factor,
        comfort_decel=city.comfort_decel * style.accel_factor,
        lateral_accel=city.lateral_accel * style.turn_factor,
        gap_acceptance=city.gap_acceptance * style.headway_factor,
    )


def _geometry_key(feature: dict) -> str | None:
    for key in ("polyline", "polygon", "position"):
        if feature.get(key) is not None:
            return key
    return None


def restyle_map(sc: dict, style: DatasetStyle, rng: np.random.Generator) -> dict:
    """Apply the style's map conventions to a written scenario dict, in place; returns ``sc``."""
    feats = sc["map_features"]
    for fid in [f for f, v in feats.items() if v.get("type") in style.drop_types]:
        del feats[fid]
    if style.generic_lines:
        for f in feats.values():
            if str(f.get("type", "")).startswith("ROAD_LINE_"):
                f["type"] = "ROAD_LINE_UNKNOWN"
    if style.lane_step > 0:
        for f in feats.values():
            if str(f.get("type", "")).startswith("LANE_") and f.get("polyline") is not None:
                p = np.asarray(f["polyline"], dtype=np.float64)  # (N, 3)
                xy = resample(p[:, :2], style.lane_step)  # (N', 2)
                z = np.full((len(xy), 1), float(p[0, 2]))
                f["polyline"] = np.concatenate([xy, z], axis=1).astype(np.float32)
                if "width" in f:
                    f["width"] = np.full((len(xy), 2), float(np.asarray(f["width"])[0, 0]), dtype=np.float32)
    if style.map_shift > 0 or style.map_turn_deg > 0:
        meta = sc["metadata"]
        sdc = sc["tracks"][meta["sdc_id"]]["state"]["position"][meta["current_time_index"], :2]
        centre = np.asarray(sdc, dtype=np.float64)  # (2,)
        shift = rng.normal(0.0, style.map_shift, 2) if style.map_shift > 0 else np.zeros(2)
        turn = np.radians(rng.normal(0.0, style.map_turn_deg)) if style.map_turn_deg > 0 else 0.0
        c, s = np.cos(turn), np.sin(turn)
        R = np.array([[c, -s], [s, c]])
        for f in feats.values():
            key = _geometry_key(f)
            if key is None:
                continue
            p = np.array(f[key], dtype=np.float64)  # (N, 3) or (3,)
            xy = p[..., :2]
            p[..., :2] = (xy - centre) @ R.T + centre + shift
            f[key] = p.astype(np.float32)
    sc["metadata"]["number_summary"]["num_map_features"] = len(feats)
    return sc


def _interpolate(values: np.ndarray, valid: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``values (T, C)`` between the valid key frames ``key``; a step between two key
    frames is valid only when both are. Returns ``(values (T, C), valid (T,))``."""
    T = len(values)
    kv = key[valid[key]]
    out = np.zeros_like(values)
    ok = np.zeros(T, dtype=bool)
    if len(kv) < 2:
        return out, ok
    t = np.arange(T)
    for ch in range(values.shape[1]):
        out[:, ch] = np.interp(t, kv, values[kv, ch])
    # valid between consecutive key frames that are both valid (and one key step apart)
    step = key[1] - key[0] if len(key) > 1 else 1
    for a, b in zip(kv[:-1], kv[1:]):
        if b - a == step:
            ok[a : b + 1] = True
    return out, ok


def restyle_recording(sc: dict, style: DatasetStyle, rng: np.random.Generator) -> dict:
    """Apply the style's recording to a written scenario dict, in place; returns ``sc``.

    Raises ``ValueError`` when no vehicle of ``tracks_to_predict`` stays recorded over the whole window (the
    generator then draws the scenario again).
    """
    if style.keyframe_hz >= 10.0 and style.track_noise <= 0 and style.sensor_range <= 0:
        return sc
    meta, tracks = sc["metadata"], sc["tracks"]
    dt = float(meta.get("dt", 0.1))
    T, cur = int(sc["length"]), int(meta["current_time_index"])
    every = max(1, int(round(1.0 / (style.keyframe_hz * dt))))  # 5 at 2 Hz
    key = np.arange(cur % every, T, every)  # key frames, one of them at t_H
    sdc = np.asarray(tracks[meta["sdc_id"]]["state"]["position"][:, :2], dtype=np.float64)  # (T, 2)
    for tid, tr in tracks.items():
        st = tr["state"]
        valid = np.asarray(st["valid"], dtype=bool).copy()  # (T,)
        pos = np.asarray(st["position"], dtype=np.float64).copy()  # (T, 3)
        head = np.unwrap(np.asarray(st["heading"], dtype=np.float64))  # (T,)
        if style.sensor_range > 0 and tid != meta["sdc_id"]:
            valid &= np.hypot(*(pos[:, :2] - sdc).T) <= style.sensor_range
        if style.track_noise > 0 and tid != meta["sdc_id"]:
            pos[:, :2] += rng.normal(0.0, style.track_noise, (T, 2))
            head = head + rng.normal(0.0, style.track_noise / 5.0, T)
        if every > 1:
            vals, valid = _interpolate(np.column_stack([pos, head]), valid, key)
            pos, head = vals[:, :3], vals[:, 3]
        vel = np.zeros((T, 2))
        vel[1:-1] = (pos[2:, :2] - pos[:-2, :2]) / (2 * dt)
        vel[0], vel[-1] = (pos[1, :2] - pos[0, :2]) / dt, (pos[-1, :2] - pos[-2, :2]) / dt
        both = np.zeros(T, dtype=bool)
        both[1:-1] = valid[2:] & valid[:-2]
        fwd = np.r_[valid[1:] & valid[:-1], False]
        bwd = np.r_[False, valid[1:] & valid[:-1]]
        step = np.diff(pos[:, :2], axis=0) / dt  # (T - 1, 2)
        ahead, behind = np.r_[step, np.zeros((1, 2))], np.r_[np.zeros((1, 2)), step]  # (T, 2) each
        vel = np.where(both[:, None], vel,
                       np.where(fwd[:, None], ahead, np.where(bwd[:, None], behind, 0.0)))
        wrapped = np.arctan2(np.sin(head), np.cos(head))
        st["position"] = np.where(valid[:, None], pos, 0.0).astype(np.float32)
        st["heading"] = np.where(valid, wrapped, 0.0).astype(np.float32)
        st["velocity"] = np.where(valid[:, None], vel, 0.0).astype(np.float32)
        for k in ("length", "width", "height"):
            if k in st:
                st[k] = np.where(valid, np.asarray(st[k]).max(), 0.0).astype(np.float32)
        st["valid"] = valid
    ttp = {tid: v for tid, v in meta["tracks_to_predict"].items() if tracks[tid]["state"]["valid"].all()}
    if not ttp:
        raise ValueError("no vehicle of tracks_to_predict stays recorded over the whole window")
    meta["tracks_to_predict"] = ttp
    return sc


def marking_lanes(lanes, style: DatasetStyle, rng: np.random.Generator) -> list[int]:
    """Indices of the road lanes whose end (a junction approach) gets the style's marking.

    ``lanes``: the network's lanes (:class:`pcm_lite.data.synthetic.roads.Lane`). ``stop``: every in-lane of a
    connector that must stop; ``random``: every approach (a road lane ending at a junction) with probability
    :attr:`DatasetStyle.marking_prob`, whatever its rule.
    """
    if style.marking == "none":
        return []
    if style.marking == "stop":
        return sorted({ln.in_lane for ln in lanes if ln.kind == "conn" and ln.must_stop and ln.in_lane >= 0})
    if style.marking != "random":
        raise ValueError(f"DatasetStyle.marking must be 'stop', 'random' or 'none', got {style.marking!r}")
    approaches = sorted({ln.in_lane for ln in lanes if ln.kind == "conn" and ln.in_lane >= 0})
    draws = rng.random(len(approaches))
    return [a for a, u in zip(approaches, draws) if u < style.marking_prob]


def marking_polygon(pts: np.ndarray, width: float, before: float = 6.0,
                    depth: float = 0.6) -> np.ndarray | None:
    """The marking's polygon ``(4, 2)`` across a lane ``pts (N, 2)``, ``before`` metres before its end
    (None when the lane is shorter)."""
    d = np.hypot(*np.diff(pts, axis=0).T)  # (N - 1,)
    s = np.r_[0.0, np.cumsum(d)]  # (N,)
    if s[-1] < before + depth:
        return None
    s0, s1 = s[-1] - before - depth, s[-1] - before
    a = np.array([np.interp(s0, s, pts[:, 0]), np.interp(s0, s, pts[:, 1])])
    b = np.array([np.interp(s1, s, pts[:, 0]), np.interp(s1, s, pts[:, 1])])
    t = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
    n = np.array([-t[1], t[0]]) * (width / 2)
    return np.stack([a + n, b + n, b - n, a - n])
