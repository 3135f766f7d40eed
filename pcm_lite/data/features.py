"""Agent-centric samples: one per predicted agent, in the target's own frame at the anchor step t_H.

 A sample is a dict of float32 / bool numpy arrays whose keys
are the tensor fields of :class:`pcm_lite.data.batch.Batch` plus ``"meta"``:

============ ================= ===================================================================
key           shape             meaning
============ ================= ===================================================================
agents        (A, T_H, F_A)     target (index 0) + neighbours sorted by distance at t_H, channels
                                :data:`pcm_lite.data.batch.AGENT_FEATURES`; zero where ``agents_mask`` is
                                False
agents_mask   (A, T_H) bool     valid observed steps
map           (P, L, F_M)       nearest polyline pieces, channels :data:`pcm_lite.data.batch.MAP_FEATURES`
map_mask      (P, L) bool       valid points (False for missing polylines)
map_half_width (P,)             half lane width (m) of each polyline, 0: not given; metrics only, no input
state0        (4,)              s(t_H) = (x, y, theta, v) = (0, 0, 0, v) in the target's frame
target        (T, 2)            future positions t_H+1 .. t_H+T in the target's frame (0 where invalid)
target_mask   (T,) bool         valid future steps
meta          dict              scenario_id, track_id, dataset, city, source, anchor, object_type,
                                origin (x, y world), theta (world heading of the frame's +x axis)
============ ================= ===================================================================

**The frame.** Origin at the target's position at t_H, rotated so that its heading points along +x:
``p_local = R(-theta0) (p_world - origin)``; a prediction goes back to the world with
``p_world = R(theta0) p_local + origin`` (:func:`to_world`).

**Decisions where the paper is silent** (also taught in notebook 01):

* *Anchor* (:func:`choose_anchor`): the file's ``current_time_index`` when it leaves >= T_H - 1 = 20
  earlier steps, else the smallest step that gives T_H past steps (20). Waymo motion files (cti = 10,
  91 steps) thus get anchor 20 with 70 future steps. A file without ``current_time_index`` that is shorter
  than T_H + T steps (a truncated nuScenes prediction window) has an ambiguous anchor and is skipped (reason
  ``ambiguous_anchor``).
* *Windows* (:func:`anchor_steps`): a long file that does not list ``tracks_to_predict`` (Waymo 20 s files,
  full nuScenes scenes) gives a window at every ``cfg.anchor_stride`` steps from that first anchor while a
  full future of T steps fits: a 20 s scene at the default stride of 10 steps (1 s) gives 12 windows, like the
  benchmarks' 8 s windows cut from long recordings. Windows of one recording overlap, so a split must keep
  them on one side (:func:`pcm_lite.data.dataset.scene_key`). A file that lists ``tracks_to_predict`` (Waymo
  motion files, the synthetic cities) has one window, at its anchor: the one its targets were chosen for.
* *Targets* (:func:`target_selection`): the file's ``tracks_to_predict`` of the types ``cfg.predict_types``,
  valid at t_H and with >= ``cfg.min_future_steps`` valid future steps. When the file lists none, the rule is
  ``cfg.target_rule``: ``"benchmark"`` (the default) takes the vehicles valid at t_H **and at every future
  step** that move at least ``cfg.min_target_motion`` (2 m) between t_H and the end of the future -- as
  UniTraj, whose protocol the paper follows, drops target agents that move less than 2 m; parked cars, which
  constant velocity predicts perfectly, are then no targets (``stationary_target``). ``"all"`` takes every
  track of those types valid at t_H with >= ``cfg.min_future_steps`` valid future steps. The synthetic cities
  list ``tracks_to_predict`` in 81-step files, so both rules and any stride give them the same samples. Every
  candidate not taken is counted by reason, once per window.
* *Velocity*: the file's recorded velocity rotated into the frame. A track whose recorded velocity is zero
  at every valid step although it moves (> 1 m/s by finite differences), or non-finite, falls back to finite
  differences of position. *Acceleration*: finite differences of that velocity. Both differences are taken
  ONLY between consecutive valid steps at or before t_H (central where both neighbours are valid, one-sided
  where only one is, 0 for an isolated step), so a gap never produces a spike and no feature looks into the
  future.
* *Speed* v in ``state0``: the norm of the velocity at t_H, negative when it points backwards (reversing).
* *Neighbours*: tracks valid at t_H within ``cfg.agent_radius`` of the target, nearest first.
* *Map*: every map feature's points are split into ceil(length / ``cfg.polyline_max_length``) pieces of equal
  arc length and each piece is resampled to ``cfg.polyline_points`` equally spaced points (endpoints kept).
  The pieces whose nearest point is within ``cfg.map_radius`` of the target are kept, nearest first, at most
  ``cfg.max_polylines``. A feature with a single point (or zero length) gives one piece with one valid point.
  The direction channel is the unit vector to the next point (the last point repeats the previous one).

Speed: :func:`prepare_scenario` stacks all tracks and resamples all polylines of a scenario once (world
frame); each target then only selects and transforms (:func:`featurize_scenario` shares that work).
"""

from __future__ import annotations

import functools
import math
import re
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from pcm_lite.config import FeatureConfig
from pcm_lite.data.batch import AGENT_FEATURES, F_A, F_M, MAP_FEATURES, MAP_TYPES
from pcm_lite.data.scenario import AGENT_TYPES, Scenario
from pcm_lite.data.targets import (  # noqa: F401  (re-exported: the selection is part of this module's API)
    TARGET_RULES,
    TooManyTargetsError,
    anchor_steps,
    candidate_targets,
    choose_anchor,
    target_selection,
)

#: Explicit mapping from ScenarioNet / MetaDrive map type strings to :data:`pcm_lite.data.batch.MAP_TYPES`.
#: Types not listed are classified by :func:`map_type_index`'s patterns (``ROAD_LINE_*WHITE*`` -> line_white,
#: ``ROAD_LINE_*YELLOW*`` -> line_yellow, ``ROAD_EDGE_*`` -> road_edge), and anything else is ``other``
#: (STOP_SIGN, UNKNOWN, ROAD_LINE_UNKNOWN, ...).
MAP_TYPE_OF: dict[str, str] = {
    "LANE_SURFACE_STREET": "lane",
    "LANE_FREEWAY": "lane",
    "LANE_SURFACE_UNSTRUCTURE": "lane",
    "LANE_BIKE_LANE": "bike_lane",
    "ROAD_LINE_BROKEN_SINGLE_WHITE": "line_white",
    "ROAD_LINE_SOLID_SINGLE_WHITE": "line_white",
    "ROAD_LINE_SOLID_DOUBLE_WHITE": "line_white",
    "ROAD_LINE_BROKEN_SINGLE_YELLOW": "line_yellow",
    "ROAD_LINE_BROKEN_DOUBLE_YELLOW": "line_yellow",
    "ROAD_LINE_SOLID_SINGLE_YELLOW": "line_yellow",
    "ROAD_LINE_SOLID_DOUBLE_YELLOW": "line_yellow",
    "ROAD_LINE_PASSING_DOUBLE_YELLOW": "line_yellow",
    "ROAD_EDGE_BOUNDARY": "road_edge",
    "ROAD_EDGE_MEDIAN": "road_edge",
    "ROAD_EDGE_SIDEWALK": "road_edge",
    "CROSSWALK": "crosswalk",
    "CROSS_WALK": "crosswalk",
    "DRIVEWAY": "driveway",
    "SPEED_BUMP": "speed_bump",
}

#: Why a candidate target gave no sample (the keys of the skip ``Counter``).
SKIP_REASONS: dict[str, str] = {
    "unknown_track": "tracks_to_predict names a track that is not in the file",
    "not_predict_type": "a tracks_to_predict entry whose type is not in cfg.predict_types",
    "missing_anchor": "a candidate (tracks_to_predict entry, or any predict-type track when the file lists "
                      "none) is not valid at the anchor step t_H (counted once per window)",
    "short_future": "fewer than cfg.min_future_steps valid future steps",
    "partial_future": "cfg.target_rule 'benchmark', no tracks_to_predict: not valid at every future step",
    "stationary_target": "cfg.target_rule 'benchmark', no tracks_to_predict: moves less than "
                         "cfg.min_target_motion metres between t_H and the end of its future",
    "ambiguous_anchor": "no current_time_index and too short for T_H + T steps (truncated window)",
    "non_finite": "a NaN/inf reached the sample (bad values at valid steps)",
}

_AGENT_CH = {name: i for i, name in enumerate(AGENT_FEATURES)}
_MAP_CH = {name: i for i, name in enumerate(MAP_FEATURES)}
_LOOSE_EPS = 1e-6  # metres: a polyline shorter than this is a point
# the slices below rely on this channel layout
assert AGENT_FEATURES[0:10] == ("x", "y", "sin_theta", "cos_theta", "vx", "vy", "ax", "ay", "length", "width")
assert AGENT_FEATURES[10:14] == tuple(f"is_{t.lower()}" for t in AGENT_TYPES)
assert MAP_FEATURES[0:4] == ("x", "y", "dir_x", "dir_y") and len(MAP_FEATURES) == 4 + len(MAP_TYPES)


class SampleError(ValueError):
    """A target that cannot give a sample; ``reason`` is a key of :data:`SKIP_REASONS`."""

    def __init__(self, reason: str, message: str = "") -> None:
        """Store the machine-readable ``reason`` next to a human message."""
        super().__init__(f"{reason}: {message}" if message else reason)
        self.reason = reason


@functools.lru_cache(maxsize=1024)
def map_type_index(type_str: str) -> int:
    """Index into :data:`~pcm_lite.data.batch.MAP_TYPES` of a ScenarioNet map type (:data:`MAP_TYPE_OF`)."""
    t = str(type_str).upper()
    name = MAP_TYPE_OF.get(t)
    if name is None:
        if t.startswith("ROAD_LINE") and "WHITE" in t:
            name = "line_white"
        elif t.startswith("ROAD_LINE") and "YELLOW" in t:
            name = "line_yellow"
        elif t.startswith("ROAD_EDGE"):
            name = "road_edge"
        elif re.fullmatch(r"CROSS_?WALK", t):
            name = "crosswalk"
        else:
            name = "other"
    return MAP_TYPES.index(name)


# ----------------------------------------------------------------------------------------------------
# finite differences and polyline resampling (scenario level, world frame)


def finite_diff(x: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """Time derivative of ``x`` (N, T, C) using only pairs of consecutive valid steps (``valid`` (N, T)).

    Central difference where both neighbours are valid, one-sided where one is, 0 for an isolated or invalid
    step.
    """
    ok = valid[:, 1:] & valid[:, :-1]  # (N, T-1): steps t and t+1 both valid
    d = np.where(ok[..., None], (x[:, 1:] - x[:, :-1]) / dt, 0.0)  # (N, T-1, C)
    total = np.zeros_like(x, dtype=np.float64)
    total[:, 1:] += d  # backward difference at t
    total[:, :-1] += d  # forward difference at t
    count = np.zeros(valid.shape, dtype=np.float64)
    count[:, 1:] += ok
    count[:, :-1] += ok
    out = total / np.maximum(count, 1.0)[..., None]  # mean of the one-sided ones = central difference
    return np.where(valid[..., None], out, 0.0)


def resample_polylines(
    points: list[np.ndarray], max_length: float, num_points: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split each polyline into equal-arc-length pieces of <= ``max_length`` and resample each piece.

    ``points``: list of (N_k, 2) arrays. Returns ``(pts (K, L, 2), owner (K,), valid (K, L))``: the
    resampled pieces (L = ``num_points`` equally spaced by arc length, endpoints kept), the index of the
    polyline each piece came from, and the valid points (a zero-length polyline gives one piece with only its
    first point valid).
    All polylines are processed at once (one ``searchsorted`` over the concatenated arc lengths).
    """
    keep = [k for k, p in enumerate(points) if len(p) > 0]
    if not keep:
        empty = np.zeros((0, num_points, 2))
        return empty, np.zeros(0, dtype=np.int64), np.zeros((0, num_points), dtype=bool)
    pts_list = [np.asarray(points[k], dtype=np.float64).reshape(-1, 2) for k in keep]
    pts_list = [p if len(p) > 1 else np.repeat(p, 2, axis=0) for p in pts_list]  # a point -> zero-length line
    n = np.array([len(p) for p in pts_list])  # (F,)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])  # (F,) first point of each polyline
    end = start + n - 1  # (F,) last point
    P = np.concatenate(pts_list)  # (N_tot, 2)
    seg = np.linalg.norm(P[1:] - P[:-1], axis=1)  # (N_tot - 1,)
    seg[start[1:] - 1] = 0.0  # no length between the end of one polyline and the start of the next
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # (N_tot,) arc length, non-decreasing across polylines
    length = cum[end] - cum[start]  # (F,)
    pieces = np.maximum(1, np.ceil(length / max_length - 1e-9)).astype(np.int64)  # (F,)
    owner = np.repeat(np.arange(len(pts_list)), pieces)  # (K,)
    j = np.arange(len(owner)) - np.repeat(np.cumsum(pieces) - pieces, pieces)  # (K,) piece index in its line
    u = np.linspace(0.0, 1.0, num_points)  # (L,)
    frac = (j[:, None] + u[None, :]) / pieces[owner][:, None]  # (K, L) in [0, 1] along the polyline
    s = cum[start][owner][:, None] + frac * length[owner][:, None]  # (K, L) global arc position
    i = np.searchsorted(cum, s, side="right") - 1  # (K, L) segment index
    i = np.clip(i, start[owner][:, None], np.maximum(end[owner] - 1, start[owner])[:, None])
    t = np.clip((s - cum[i]) / np.maximum(seg[i], 1e-12), 0.0, 1.0)[..., None]  # (K, L, 1)
    out = P[i] + t * (P[i + 1] - P[i])  # (K, L, 2)
    out[:, -1] = np.where((j == pieces[owner] - 1)[:, None], P[end][owner], out[:, -1])  # exact endpoint
    valid = np.ones(out.shape[:2], dtype=bool)
    valid[length[owner] < _LOOSE_EPS, 1:] = False
    return out, np.asarray(keep)[owner], valid


def _map_reference(pts: np.ndarray) -> np.ndarray:
    """The median (per axis) of the finite points of ``pts`` (K, L, 2); (0, 0) without any.

    Robust: one feature 10^12 m away (a corrupt point) leaves it in the scene, where a mean of all points
    would move there and leave float32 only a few distinct values for every nearby map point."""
    flat = pts.reshape(-1, 2)
    flat = flat[np.isfinite(flat).all(axis=1)]
    return np.median(flat, axis=0) if len(flat) else np.zeros(2)


def _directions(pts: np.ndarray) -> np.ndarray:
    """Unit vectors to the next point (K, L, 2); the last point repeats the previous one; 0 for no length."""
    d = np.diff(pts, axis=1)  # (K, L-1, 2)
    if d.shape[1] == 0:
        return np.zeros_like(pts)
    d = np.concatenate([d, d[:, -1:]], axis=1)  # (K, L, 2)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    return np.where(norm > 1e-9, d / np.maximum(norm, 1e-9), 0.0)


# ----------------------------------------------------------------------------------------------------
# scenario-level pass


@dataclass
class PreparedScenario:
    """What does not depend on the target, in the world frame (made by :func:`prepare_scenario`).

    Track arrays are padded in time by ``pad_left`` invalid steps before and T + 1 after, so that every
    history/future window is an in-range slice.
    """

    scenario: Scenario
    track_ids: list[str]  #: N track ids, file order
    index: dict[str, int]  #: track id -> row
    pos: np.ndarray  #: (N, T', 2) world positions (padded)
    heading: np.ndarray  #: (N, T')
    vel_rec: np.ndarray  #: (N, T', 2) recorded velocity (or finite-difference fallback)
    use_fd: np.ndarray  #: (N,) bool: velocity falls back to finite differences
    valid: np.ndarray  #: (N, T') bool
    length: np.ndarray  #: (N, T')
    width: np.ndarray  #: (N, T')
    type_onehot: np.ndarray  #: (N, 4) over :data:`pcm_lite.data.scenario.AGENT_TYPES`
    is_ego: np.ndarray  #: (N,) float
    pad_left: int
    #: (2,) world point the map arrays are relative to, so that float32 stays precise: the median of the map's
    #: points (a mean would follow one far feature away from the scene and round every nearby point)
    map_ref: np.ndarray
    map_pts: np.ndarray  #: (K, L, 2) float32 resampled polyline pieces, relative to ``map_ref``
    map_dir: np.ndarray  #: (K, L, 2) float32 unit directions
    map_valid: np.ndarray  #: (K, L) bool
    map_all_valid: bool  #: no invalid point at all (the common case: skip masking work)
    map_static: np.ndarray  #: (K, L, len(MAP_TYPES)) float32 type one-hot, 0 at invalid points
    map_center: np.ndarray  #: (K, 2) mean of each piece's points (relative to ``map_ref``)
    map_halfspan: np.ndarray  #: (K,) max distance of a point from the centre (for a cheap radius pre-filter)
    map_half_width: np.ndarray  #: (K,) float32 half lane width of each piece's feature (0: not given)
    map_finite: bool = True  #: every resampled map point is finite (else each sample's map is checked)
    _kin: dict = field(default_factory=dict)  #: (anchor, H) -> window (vel, acc), causal


def prepare_scenario(scenario: Scenario, cfg: FeatureConfig) -> PreparedScenario:
    """Stack every track and resample every polyline of ``scenario`` once (world frame)."""
    H, Tf, T = cfg.history_steps, cfg.future_steps, scenario.length
    pl, pr = H - 1, Tf + 1
    ids = list(scenario.tracks)
    trs = [scenario.tracks[t] for t in ids]
    N = len(trs)

    def stack(attr: str, shape: tuple, dtype=np.float64, fill=0.0) -> np.ndarray:
        out = np.full((N, pl + T + pr) + shape, fill, dtype=dtype)  # (N, T', *shape), invalid padding
        if N:
            try:
                out[:, pl : pl + T] = np.stack([getattr(tr, attr) for tr in trs]).reshape((N, T) + shape)
            except ValueError:
                for tid, tr in zip(ids, trs):
                    if np.shape(getattr(tr, attr)) not in ((T,) + shape, (T, 1)):
                        raise ValueError(f"{scenario.source or scenario.id}: tracks/{tid}/{attr} has shape "
                                         f"{np.shape(getattr(tr, attr))}, expected {(T,) + shape}") from None
                raise
        return out

    pos, heading, vel = stack("position", (2,)), stack("heading", ()), stack("velocity", (2,))
    valid = stack("valid", (), dtype=bool, fill=False)
    length, width = stack("length", ()), stack("width", ())
    # recorded velocity unless it is all zero while the track moves, or non-finite at a valid step
    vmask = valid[..., None]
    rec_zero = ~np.any(vmask & (vel != 0), axis=(1, 2))  # (N,)
    bad = ~np.all(~vmask | np.isfinite(vel), axis=(1, 2))
    use_fd = bad.copy()
    if rec_zero.any():
        z = np.flatnonzero(rec_zero)
        fd = finite_diff(pos[z], valid[z], scenario.dt)  # (z, T', 2)
        use_fd[z] |= np.any(valid[z] & (np.hypot(fd[..., 0], fd[..., 1]) > 1.0), axis=1)
    type_idx = np.array([AGENT_TYPES.index(tr.type) if tr.type in AGENT_TYPES else len(AGENT_TYPES) - 1
                         for tr in trs], dtype=np.int64)
    onehot = np.eye(len(AGENT_TYPES))[type_idx] if N else np.zeros((0, len(AGENT_TYPES)))
    is_ego = np.array([tid == scenario.sdc_id for tid in ids], dtype=np.float64)

    feats = list(scenario.map_features.values())
    pts, owner, mvalid = resample_polylines([f.points for f in feats], cfg.polyline_max_length,
                                            cfg.polyline_points)
    ftype = np.array([map_type_index(f.type) for f in feats], dtype=np.int64)  # (F,)
    mtype = ftype[owner] if len(owner) else np.zeros(0, dtype=np.int64)  # (K,)
    monehot = np.eye(len(MAP_TYPES), dtype=np.float32)[mtype]  # (K, len(MAP_TYPES))
    fhw = np.array([f.half_width for f in feats], dtype=np.float32)  # (F,)
    ref = _map_reference(pts)  # (2,) keeps float32 precise near the scene
    local = (pts - ref).astype(np.float32)  # (K, L, 2)
    center = local.mean(axis=1, dtype=np.float64) if len(pts) else np.zeros((0, 2))  # (K, 2)
    halfspan = (np.linalg.norm(local - center[:, None], axis=-1).max(axis=1) + 1e-3 if len(pts)
                else np.zeros(0))  # (K,) (+1 mm for float32 rounding)
    return PreparedScenario(
        scenario=scenario, track_ids=ids, index={t: i for i, t in enumerate(ids)}, pos=pos, heading=heading,
        vel_rec=vel, use_fd=use_fd, valid=valid, length=length, width=width, type_onehot=onehot,
        is_ego=is_ego, pad_left=pl, map_ref=ref, map_pts=local, map_dir=_directions(pts).astype(np.float32),
        map_valid=mvalid, map_all_valid=bool(mvalid.all()),
        map_static=monehot[:, None, :] * mvalid[..., None], map_center=center, map_halfspan=halfspan,
        map_half_width=fhw[owner] if len(owner) else np.zeros(0, dtype=np.float32),
        map_finite=bool(np.isfinite(pts).all()),
    )


def _kinematics(prep: PreparedScenario, anchor: int, H: int) -> tuple[np.ndarray, np.ndarray]:
    """Velocity and acceleration (N, H, 2) over the history window of ``anchor``, all tracks at once.

    Uses steps at or before ``anchor`` only (so nothing leaks from the future); cached per anchor.
    """
    if (anchor, H) not in prep._kin:
        a = anchor + prep.pad_left
        lo = max(a - H - 1, 0)  # two extra observed steps on the left for central differences
        sl = slice(lo, a + 1)
        observed = prep.valid[:, sl]  # (N, w): the window ends at t_H, so the future is never used
        vel = prep.vel_rec[:, sl]
        if prep.use_fd.any():
            f = np.flatnonzero(prep.use_fd)
            vel = vel.copy()
            vel[f] = finite_diff(prep.pos[f, sl], observed[f], prep.scenario.dt)
        acc = finite_diff(vel, observed, prep.scenario.dt)
        prep._kin[(anchor, H)] = (vel[:, -H:], acc[:, -H:])
    return prep._kin[(anchor, H)]


# ----------------------------------------------------------------------------------------------------
# per-target sample


def _rotate(v: np.ndarray, c: float, s: float) -> np.ndarray:
    """Rotate world vectors (..., 2) by -theta0 (cos c, sin s): into the target's frame."""
    out = np.empty_like(v)
    out[..., 0] = c * v[..., 0] + s * v[..., 1]
    out[..., 1] = -s * v[..., 0] + c * v[..., 1]
    return out


def to_world(xy_local: np.ndarray, meta: dict) -> np.ndarray:
    """Map points (..., 2) from a sample's frame back to the world frame with its ``meta`` (origin, theta)."""
    c, s = math.cos(meta["theta"]), math.sin(meta["theta"])
    xy = np.asarray(xy_local, dtype=np.float64)
    out = np.empty_like(xy)
    out[..., 0] = c * xy[..., 0] - s * xy[..., 1] + meta["origin"][0]
    out[..., 1] = s * xy[..., 0] + c * xy[..., 1] + meta["origin"][1]
    return out


def featurize_prepared(prep: PreparedScenario, track_id: str, anchor: int, cfg: FeatureConfig) -> dict:
    """One sample from a :func:`prepare_scenario` result (see :func:`featurize`)."""
    sc = prep.scenario
    H, Tf, A, P, L = (cfg.history_steps, cfg.future_steps, cfg.max_agents, cfg.max_polylines,
                      cfg.polyline_points)
    tid = str(track_id)
    if tid not in prep.index:
        raise SampleError("unknown_track", f"{sc.source or sc.id}: track {tid!r} not in tracks")
    r = prep.index[tid]
    a = anchor + prep.pad_left  # anchor column in the padded arrays
    if not (0 <= anchor < sc.length) or not prep.valid[r, a]:
        raise SampleError("missing_anchor", f"{sc.source or sc.id}: track {tid} not valid at step {anchor}")
    fut_valid = prep.valid[r, a + 1 : a + 1 + Tf]  # (T,)
    if int(fut_valid.sum()) < cfg.min_future_steps:
        raise SampleError("short_future", f"{sc.source or sc.id}: track {tid} has {int(fut_valid.sum())} "
                                          f"valid future steps < {cfg.min_future_steps}")
    vel_w, acc_w = _kinematics(prep, anchor, H)  # (N, H, 2) each
    origin = prep.pos[r, a].copy()  # (2,)
    theta0 = float(prep.heading[r, a])
    c, s = math.cos(theta0), math.sin(theta0)

    # --- agents: target first, then neighbours valid at t_H within the radius, nearest first
    rel = prep.pos[:, a] - origin  # (N, 2)
    d2 = rel[:, 0] ** 2 + rel[:, 1] ** 2  # (N,)
    ok = prep.valid[:, a] & (d2 <= cfg.agent_radius**2)
    ok[r] = False
    nb = np.flatnonzero(ok)
    if len(nb) > A - 1:
        nb = nb[np.argpartition(d2[nb], A - 2)[: A - 1]] if A > 1 else nb[:0]
    nb = nb[np.argsort(d2[nb], kind="stable")]
    sel = np.concatenate([[r], nb]).astype(np.int64)  # (n,)
    n = len(sel)
    win = slice(a - H + 1, a + 1)
    m = prep.valid[sel, win]  # (n, H)
    agents = np.zeros((A, H, F_A), dtype=np.float32)
    ag = agents[:n]  # (n, H, F_A) view
    ag[..., 0:2] = _rotate(prep.pos[sel, win] - origin, c, s)
    dh = prep.heading[sel, win] - theta0  # (n, H)
    ag[..., _AGENT_CH["sin_theta"]] = np.sin(dh)
    ag[..., _AGENT_CH["cos_theta"]] = np.cos(dh)
    ag[..., 4:6] = _rotate(vel_w[sel], c, s)
    ag[..., 6:8] = _rotate(acc_w[sel], c, s)
    ag[..., _AGENT_CH["length"]] = prep.length[sel, win]
    ag[..., _AGENT_CH["width"]] = prep.width[sel, win]
    ag[..., 10:14] = prep.type_onehot[sel][:, None, :]
    ag[0, :, _AGENT_CH["is_target"]] = 1.0
    ag[..., _AGENT_CH["is_ego"]] = prep.is_ego[sel][:, None]
    ag[..., _AGENT_CH["time"]] = (np.arange(H) - (H - 1)) * sc.dt
    ag *= m[..., None]  # zero every channel at invalid steps
    agents_mask = np.zeros((A, H), dtype=bool)
    agents_mask[:n] = m

    # --- map: pieces whose nearest point lies within map_radius, nearest first
    map_arr = np.zeros((P, L, F_M), dtype=np.float32)
    map_mask = np.zeros((P, L), dtype=bool)
    map_half_width = np.zeros(P, dtype=np.float32)
    if len(prep.map_pts):
        o = origin - prep.map_ref  # (2,) the target in the map's local coordinates
        rc = prep.map_center - o  # (K, 2)
        dc = np.hypot(rc[:, 0], rc[:, 1])  # (K,)
        # bounds on a piece's nearest-point distance: |centre| -/+ its half span
        lower = dc - prep.map_halfspan
        cand = lower <= cfg.map_radius
        if cand.sum() > P:  # the P-th smallest upper bound caps the P-th smallest exact distance
            cap = np.partition((dc + prep.map_halfspan)[cand], P - 1)[P - 1]
            cand = lower <= min(cap, cfg.map_radius)
        near = np.flatnonzero(cand)
        diff = prep.map_pts[near] - o.astype(np.float32)  # (k, L, 2) float32
        dx, dy = diff[..., 0], diff[..., 1]
        dp2 = dx * dx + dy * dy  # (k, L)
        if not prep.map_all_valid:
            dp2 = np.where(prep.map_valid[near], dp2, np.inf)
        dmin = dp2.min(axis=1)  # (k,)
        keep = np.flatnonzero(dmin <= cfg.map_radius**2)
        if len(keep) > P:
            keep = keep[np.argpartition(dmin[keep], P - 1)[:P]]
        keep = keep[np.argsort(dmin[keep], kind="stable")]
        near = near[keep]
        k = len(near)
        mp = map_arr[:k]  # (k, L, F_M) view
        dx, dy = dx[keep], dy[keep]  # (k, L)
        mp[..., 0] = c * dx + s * dy  # rotate by -theta0 into the target's frame
        mp[..., 1] = c * dy - s * dx
        dirs = prep.map_dir[near]  # (k, L, 2)
        mp[..., 2] = c * dirs[..., 0] + s * dirs[..., 1]
        mp[..., 3] = c * dirs[..., 1] - s * dirs[..., 0]
        mp[..., 4:] = prep.map_static[near]
        mm = prep.map_valid[near]  # (k, L)
        if not prep.map_all_valid:
            mp[~mm] = 0.0
        map_mask[:k] = mm
        map_half_width[:k] = prep.map_half_width[near]

    # --- future and initial state
    target = _rotate(prep.pos[r, a + 1 : a + 1 + Tf] - origin, c, s).astype(np.float32)  # (T, 2)
    target *= fut_valid[:, None]
    v_local = _rotate(vel_w[r, -1], c, s)  # (2,)
    speed = float(np.hypot(v_local[0], v_local[1])) * (-1.0 if v_local[0] < 0 else 1.0)
    state0 = np.array([0.0, 0.0, 0.0, speed], dtype=np.float32)
    if not (np.isfinite(agents).all() and np.isfinite(target).all() and np.isfinite(state0).all()
            and (prep.map_finite or np.isfinite(map_arr).all())):
        raise SampleError("non_finite", f"{sc.source or sc.id}: track {tid} at step {anchor}")
    meta = {
        "scenario_id": sc.id, "track_id": tid, "dataset": sc.dataset, "city": sc.city, "source": sc.source,
        "anchor": int(anchor), "object_type": sc.tracks[tid].type,
        "origin": [float(origin[0]), float(origin[1])], "theta": theta0,
    }
    return {
        "agents": agents, "agents_mask": agents_mask, "map": map_arr, "map_mask": map_mask,
        "state0": state0, "target": target, "target_mask": fut_valid.copy(), "meta": meta,
        "map_half_width": map_half_width,
    }


def featurize(scenario: Scenario, track_id: str, anchor: int, cfg: FeatureConfig) -> dict:
    """One agent-centric sample for ``track_id`` at step ``anchor`` (keys and shapes: module docstring).

    Raises :class:`SampleError` (with ``.reason``) when the track cannot give a sample. To featurise several
    targets of one scenario use :func:`featurize_scenario`, which shares the scenario-level work.
    """
    return featurize_prepared(prepare_scenario(scenario, cfg), track_id, anchor, cfg)


def featurize_scenario(scenario: Scenario, cfg: FeatureConfig, *,
                       max_samples: int | None = None) -> tuple[list[dict], Counter]:
    """Samples for every target of :func:`target_selection`, and a ``Counter`` of skip reasons.

    ``max_samples``: raise :class:`TooManyTargetsError` when the scenario would give more samples, before
    building any (a dataset passes ``ReadLimits.max_samples_per_file``).
    """
    targets, skipped = target_selection(scenario, cfg, max_targets=max_samples)
    samples: list[dict] = []
    if not targets:
        return samples, skipped
    prep = prepare_scenario(scenario, cfg)
    for tid, anchor in targets:
        try:
            samples.append(featurize_prepared(prep, tid, anchor, cfg))
        except SampleError as e:
            skipped[e.reason] += 1
    return samples, skipped
