"""Turn a simulated scene into a raw ScenarioNet scenario dict (the format real converters write).

Local frame -> a random global frame (rotation, translation of a few km, ground height), map features clipped
to the written square, tracks with observation noise and partial validity, and the metadata of modern
ScenarioNet files (``tracks_to_predict``, ``object_summary``, ``number_summary``, ...). Only builtins and
numpy arrays go into the dict (what MetaDrive's ``ScenarioDescription.sanity_check`` allows).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from pcm_lite.data.synthetic.geometry import clip_square, resample
from pcm_lite.data.synthetic.roads import Network

DATASET = "pcm-synthetic"  #: ``metadata["dataset"]``
VERSION = "v0.1"  #: scenario ``version`` (file names are ``sd_pcm-synthetic_v0.1_<id>.pkl``)
LANE_STEP = 2.0  #: written point spacing of polylines (m)


class _Frame:
    """Rigid transform local -> global."""

    def __init__(self, rng: np.random.Generator):
        self.rot = float(rng.uniform(-np.pi, np.pi))
        self.t = rng.uniform(-4000.0, 4000.0, 2)
        self.z = float(rng.uniform(0.0, 150.0))
        c, s = np.cos(self.rot), np.sin(self.rot)
        self.R = np.array([[c, -s], [s, c]])

    def xy(self, pts: np.ndarray) -> np.ndarray:
        return pts @ self.R.T + self.t

    def xyz(self, pts: np.ndarray, dz: float | np.ndarray = 0.0) -> np.ndarray:
        g = self.xy(pts)
        z = np.broadcast_to(np.asarray(self.z + dz, dtype=float), g.shape[:-1])
        return np.concatenate([g, z[..., None]], axis=-1).astype(np.float32)

    def heading(self, th: np.ndarray) -> np.ndarray:
        return np.arctan2(np.sin(th + self.rot), np.cos(th + self.rot))


def _smooth_noise(rng, shape, sigma, window=10):
    """Temporally correlated noise (moving average of white noise), std ``sigma``, along the last axis."""
    w = rng.normal(0.0, sigma * np.sqrt(window), shape[:-1] + (shape[-1] + window - 1,))
    c = np.zeros(shape[:-1] + (shape[-1] + window,))  # w with one leading 0 on the last axis, summed up
    c[..., 1:] = w
    np.cumsum(c, axis=-1, out=c)
    return (c[..., window:] - c[..., :-window]) / window


def _velocity(pos: np.ndarray, valid: np.ndarray, fallback: np.ndarray, dt: float) -> np.ndarray:
    """Finite-difference velocity of ``pos`` (n, T, 2): central where both neighbours are valid, else
    one-sided."""
    fwd = np.zeros_like(pos)
    fwd[:, :-1] = (pos[:, 1:] - pos[:, :-1]) / dt
    fv = np.zeros(valid.shape, bool)
    fv[:, :-1] = valid[:, 1:] & valid[:, :-1]
    bwd = np.zeros_like(pos)
    bwd[:, 1:] = fwd[:, :-1]
    bv = np.zeros(valid.shape, bool)
    bv[:, 1:] = fv[:, :-1]
    vel = np.where((fv & bv)[..., None], 0.5 * (fwd + bwd), np.where(fv[..., None], fwd, bwd))
    return np.where((fv | bv)[..., None], vel, fallback)


def write_scenario(
    net: Network,
    sim: dict,
    peds,
    city: str,
    seed: int,
    index: int,
    rng: np.random.Generator,
    warmup: int,
    length: int,
    current: int,
    map_half: float,
    markings: list[np.ndarray] = (),
    stop_signs: bool = True,
) -> dict:
    """Assemble the raw scenario dict; raises ``ValueError`` if no vehicle is valid over the whole window.

    ``markings``: polygons ``(4, 2)`` in the local frame written as ``SPEED_BUMP`` features (the dataset
    styles' marking, :mod:`pcm_lite.data.synthetic.domains`); ``stop_signs``: write a ``STOP_SIGN`` at every
    stop-controlled approach (the dataset styles do not: there the marking is the map's only stop cue).
    """
    fr = _Frame(rng)
    dt = 0.1
    sl = slice(warmup, warmup + length)
    # ------------------------------------------------------------------ tracks (vehicles, cyclists, pedestria
    params = sim["params"]
    th = sim["theta"][:, sl]
    Lw = np.array([p["wheelbase"] for p in params]).reshape(-1, 1)
    cx = sim["x"][:, sl] + 0.5 * Lw * np.cos(th)  # box centre = rear axle + L/2 along the heading
    cy = sim["y"][:, sl] + 0.5 * Lw * np.sin(th)
    pos = np.stack([cx, cy], axis=-1)  # (N, T, 2)
    speed = sim["v"][:, sl]
    act = sim["active"][:, sl]
    kinds = ["VEHICLE" if p["kind"] == "vehicle" else "CYCLIST" for p in params]
    sizes = [(p["length"], p["width"], p["height"]) for p in params]
    if peds is not None and peds.n:
        pos = np.concatenate([pos, sim["ped_xy"][:, sl]], axis=0)
        th = np.concatenate([th, sim["ped_theta"][:, sl]], axis=0)
        pv = np.diff(sim["ped_xy"][:, warmup : warmup + length + 1], axis=1) / dt
        speed = np.concatenate([speed, np.hypot(pv[..., 0], pv[..., 1])], axis=0)
        act = np.concatenate([act, np.ones((peds.n, length), bool)], axis=0)
        kinds += ["PEDESTRIAN"] * peds.n
        sizes += list(zip(peds.length, peds.width, peds.height))
    n = len(kinds)
    valid = act & np.all(np.abs(pos) <= map_half, axis=-1)
    keep = np.flatnonzero(valid.any(axis=1))
    is_ped = np.array([k == "PEDESTRIAN" for k in kinds])
    sig_p = np.where(is_ped, 0.08, 0.03)[:, None, None]
    sig_h = np.where(is_ped, 0.05, 0.012)[:, None]
    pos_n = pos + _smooth_noise(rng, (n, 2, length), 1.0, window=20).transpose(0, 2, 1) * sig_p
    th_n = th + _smooth_noise(rng, (n, length), 1.0, window=5) * sig_h
    fallback = speed[..., None] * np.stack([np.cos(th), np.sin(th)], axis=-1)
    vel_l = _velocity(pos_n, valid, fallback, dt)
    gpos = fr.xy(pos_n)
    gvel = vel_l @ fr.R.T
    ghead = fr.heading(th_n)
    # full-window vehicles, SDC = the one nearest to the map centre at the current step
    full = [i for i in keep if kinds[i] == "VEHICLE" and valid[i].all()]
    if not full:
        raise ValueError("no vehicle is valid over the whole window")
    sdc = min(full, key=lambda i: float(np.hypot(*pos[i, current])))
    base = int(rng.integers(100, 5000))
    tracks: dict[str, dict] = {}
    ids: dict[int, str] = {}
    # the written states of all kept tracks at once (zeros where invalid); track r gets row r of each
    vk = valid[keep]  # (K, T)
    lwh = np.array([sizes[i] for i in keep], dtype=float).reshape(len(keep), 3)  # (K, 3)
    z = np.where(vk, (fr.z + lwh[:, 2] / 2)[:, None], 0.0)
    all_p3 = np.concatenate([np.where(vk[..., None], gpos[keep], 0.0), z[..., None]], axis=2)  # (K, T, 3)
    all_p3 = all_p3.astype(np.float32)
    all_head = np.where(vk, ghead[keep], 0.0).astype(np.float32)
    all_vel = np.where(vk[..., None], gvel[keep], 0.0).astype(np.float32)
    all_lwh = [np.where(vk, lwh[:, c : c + 1], 0.0).astype(np.float32) for c in range(3)]  # 3 x (K, T)
    for r, i in enumerate(keep):
        tid = str(base + r)
        ids[i] = tid
        state = {
            "position": all_p3[r],
            "heading": all_head[r],
            "velocity": all_vel[r],
            "valid": vk[r],
            "length": all_lwh[0][r],
            "width": all_lwh[1][r],
            "height": all_lwh[2][r],
        }
        tracks[tid] = {
            "type": kinds[i],
            "state": state,
            "metadata": {"track_length": int(length), "type": kinds[i], "object_id": tid, "dataset": DATASET},
        }
    order = list(tracks)
    sdc_id = ids[sdc]
    # ------------------------------------------------------------------------------------------------ map
    map_features = _map_features(net, fr, map_half, markings, stop_signs)
    # --------------------------------------------------------------------------------------------- metadata
    object_summary = {tid: _object_summary(tracks[tid], tid) for tid in order}
    ttp = {
        ids[i]: {
            "track_index": order.index(ids[i]),
            "track_id": ids[i],
            "difficulty": 0,
            "object_type": "VEHICLE",
        }
        for i in full
    }
    moving_each: defaultdict = defaultdict(int)
    for o in object_summary.values():
        if o["moving_distance"] > 1.0:
            moving_each[o["type"]] += 1
    each: dict[str, int] = {}
    for tid in order:
        each[tracks[tid]["type"]] = each.get(tracks[tid]["type"], 0) + 1
    scenario_id = f"{city}-{seed}-{index:06d}"
    metadata = {
        "dataset": DATASET,
        "scenario_id": scenario_id,
        "id": scenario_id,
        "version": VERSION,
        "ts": (np.arange(length) * dt).astype(np.float32),
        "dt": dt,
        "coordinate": "right-handed",
        "metadrive_processed": False,
        "sdc_id": sdc_id,
        "sdc_track_index": order.index(sdc_id),
        "current_time_index": int(current),
        "track_length": int(length),
        "tracks_to_predict": ttp,
        "objects_of_interest": [],
        "object_summary": object_summary,
        "number_summary": {
            "num_objects": len(order),
            "object_types": set(each),
            "num_objects_each_type": each,
            "num_moving_objects": int(sum(moving_each.values())),
            "num_moving_objects_each_type": moving_each,
            "num_traffic_lights": 0,
            "num_traffic_light_types": set(),
            "num_traffic_light_each_step": {},
            "num_map_features": len(map_features),
            "map_height_diff": 0.0,
        },
        "city": city,
        "seed": int(seed),
        "index": int(index),
        "source_file": f"pcm_lite.synthetic:{city}",
        "frame": {"rotation": fr.rot, "translation": [float(fr.t[0]), float(fr.t[1])], "ground_z": fr.z},
    }
    return {
        "id": scenario_id,
        "version": VERSION,
        "length": int(length),
        "tracks": tracks,
        "dynamic_map_states": {},
        "map_features": map_features,
        "metadata": metadata,
    }


def _object_summary(track: dict, tid: str) -> dict:
    st = track["state"]
    vm = st["valid"]
    p = st["position"][vm, :2].astype(float)
    dp = p[1:] - p[:-1]  # np.diff
    dist = float(np.hypot(dp[:, 0], dp[:, 1]).sum()) if len(p) > 1 else 0.0
    first = int(np.argmax(vm))
    run = np.flatnonzero(~vm[first:])
    return {
        "type": track["type"],
        "object_id": tid,
        "track_length": int(len(vm)),
        "moving_distance": dist,
        "valid_length": int(vm.sum()),
        "continuous_valid_length": int(run[0] if len(run) else len(vm) - first),
    }


_EVERY_SECOND: dict[int, np.ndarray] = {}


def _every_second(p: np.ndarray) -> np.ndarray:
    """``np.vstack([p[:-1:2], p[-1:]])``: every second point and the last one (a new array)."""
    idx = _EVERY_SECOND.get(len(p))
    if idx is None:
        idx = _EVERY_SECOND[len(p)] = np.r_[np.arange(0, len(p) - 1, 2), len(p) - 1]
    return p.take(idx, axis=0)


def _map_features(net: Network, fr: _Frame, map_half: float, markings=(), stop_signs: bool = True) -> dict:
    """Lanes (with entry/exit ids), lines, edges, bike lanes, crosswalks, driveways, stop signs, markings."""
    feats: dict[str, dict] = {}
    pending: list[tuple[dict, str, np.ndarray]] = []  # geometry to move to the global frame in one go
    nid = 100
    lane_ids: dict[int, int] = {}
    lane_pts: dict[int, np.ndarray] = {}
    arcs = net.lane_arcs()
    for li, ln in enumerate(net.lanes):
        p = clip_square(ln.pts, map_half)
        if p is None:
            continue
        if ln.kind == "road":  # a lane wholly inside keeps its points, whose arc lengths the net has
            p = resample(p, LANE_STEP, arc=arcs[li] if p is ln.pts else None)
        else:
            p = _every_second(p)
        lane_ids[li], lane_pts[li] = nid, p
        nid += 1
    for li, fid in lane_ids.items():
        ln, p = net.lanes[li], lane_pts[li]
        half_w = np.full((len(p), 2), ln.width / 2, dtype=np.float32)
        feats[str(fid)] = {
            "type": "LANE_SURFACE_STREET",
            "polyline": None,
            "width": half_w,
            "speed_limit_kmh": float(ln.speed_kmh),
            "speed_limit_mph": float(ln.speed_kmh / 1.609344),
            "interpolating": ln.kind == "conn",
            "entry_lanes": [lane_ids[e] for e in ln.entry if e in lane_ids],
            "exit_lanes": [lane_ids[e] for e in ln.exit if e in lane_ids],
            "left_neighbor": [],
            "right_neighbor": [],
            "left_boundaries": [],
            "right_boundaries": [],
        }
        pending.append((feats[str(fid)], "polyline", p))
    for ftype, key, pts, extra in net.features:
        if key == "polygon":
            if not np.abs(pts).max() <= map_half:
                continue
            p = pts
        else:
            p = clip_square(pts, map_half)
            if p is None:
                continue
            if len(p) > 3:  # 1 m input -> every second point (keep the last)
                p = _every_second(p)
        f = {"type": ftype, key: None}
        pending.append((f, key, p))
        if "width" in extra:
            f["width"] = np.full((len(p), 2), extra["width"] / 2, dtype=np.float32)
        if "speed_limit_kmh" in extra:
            f["speed_limit_kmh"] = float(extra["speed_limit_kmh"])
            f["entry_lanes"], f["exit_lanes"] = [], []
        feats[str(nid)] = f
        nid += 1
    for poly in markings:
        if np.all(np.abs(poly) <= map_half):
            feats[str(nid)] = {"type": "SPEED_BUMP", "polygon": None}
            pending.append((feats[str(nid)], "polygon", poly))
            nid += 1
    for cw in net.crosswalks:
        if np.all(np.abs(cw["polygon"]) <= map_half):
            feats[str(nid)] = {"type": "CROSSWALK", "polygon": None}
            pending.append((feats[str(nid)], "polygon", cw["polygon"]))
            nid += 1
    seen = set()
    for ln in net.lanes:
        if (stop_signs and ln.kind == "conn" and ln.must_stop and ln.in_lane in lane_ids
                and ln.in_lane not in seen):
            seen.add(ln.in_lane)
            a = net.lanes[ln.in_lane]
            t = a.pts[-1] - a.pts[-2]
            t = t / max(np.hypot(*t), 1e-9)
            p = a.pts[-1] + np.array([t[1], -t[0]]) * (a.width / 2 + 0.8)
            if np.all(np.abs(p) <= map_half):
                feats[str(nid)] = {
                    "type": "STOP_SIGN",
                    "position": fr.xyz(p[None])[0],
                    "lane": [lane_ids[ln.in_lane]],
                }
                nid += 1
    if pending:
        allp = fr.xyz(np.concatenate([p for _, _, p in pending]))
        ends = np.cumsum([len(p) for _, _, p in pending])
        for (f, key, _), a, b in zip(pending, np.concatenate([[0], ends[:-1]]), ends):
            f[key] = allp[a:b]
    return feats
