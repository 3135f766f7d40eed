"""The evaluation metrics: the paper's four (Section IV-C, UniTraj's definitions), off-road rate, smoothness.

Per sample, over all m predicted modes (m = 6 in both presets, hence the "6" in the names):

* ``minADE6``: the L2 error averaged over the **valid** future steps, minimum over modes;
* ``minFDE6``: the L2 error at the **last valid** future step, minimum over modes;
* ``miss_rate``: 1.0 if minFDE6 > ``miss_threshold`` (2 m) else 0.0 -- its mean is the miss rate;
* ``brier_minFDE``: minFDE6 + (1 - p)^2, p = softmax(logits) of the min-FDE mode.

The other metrics judge one path, the **best mode** (the min-FDE mode, as brier-minFDE picks it), each next
to the same number for the ground truth (``gt_`` keys, a sanity check of the data and the definition). They
use the future steps where the ground truth is valid, so that a prediction and its truth are judged on the
same steps.

* ``offroad_rate`` (:func:`offroad_share`), in the spirit of Argoverse's drivable-area compliance: the share
  of the path's points that lie outside every lane of the sample's map. A point is on the road when it lies
  within the lane's half width of a lane centre line (the ``lane`` polylines of ``Batch.map``; the half
  width from ``Batch.map_half_width``, which the file's lane ``width`` gives, else
  :data:`DEFAULT_HALF_WIDTH`). Bike lanes, road edges and markings are not drivable lanes here. Only points
  where the sample's map is complete count: within the radius inside which every polyline was kept
  (``map_radius``, or the distance of the farthest kept polyline when the sample's ``max_polylines`` were
  all used), less the largest half width. A sample with no lane or no point inside that radius has no
  value (NaN).
* ``offroad_all_modes``: that share averaged over **all m modes** (the best mode alone can hide modes that
  leave the road), and ``offroad_modes_25``: the share of the m modes with more than a quarter of
  their counted points off-road (:data:`OFFROAD_MODE_SHARE`). Compare both with ``gt_offroad_rate``.
* ``jerk_p95`` (m/s^3): the 95th percentile over the path of |jerk|, the third difference of the 10 Hz
  positions / dt^3, the anchor position (0, 0) at t_H prepended (so a jump away from the present counts).
* ``curvrate_p95`` (1/(m s)): the 95th percentile of |d kappa / dt|, kappa = (v x a) / |v|^3 from central
  differences, at steps where the speed is at least :data:`MIN_CURVATURE_SPEED` (curvature is meaningless
  for a car at rest).

A sample without any valid future step has no error to measure: its values are NaN, and :func:`aggregate`
leaves it out and counts it (``n_excluded``). A value of a :data:`PARTIAL_METRICS` metric may also be NaN
where the sample has nothing to judge (no lane, too few steps); the mean of that metric is then taken over
the samples that have one, and the sample still counts for the others. Nothing is dropped silently.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pcm_lite.data.batch import MAP_FEATURES

#: metric keys, in the column order of the paper's tables (every table, JSON and CSV of the package uses it)
METRICS: tuple[str, ...] = (
    "minADE6", "minFDE6", "brier_minFDE", "miss_rate",
    "offroad_rate", "gt_offroad_rate", "offroad_all_modes", "offroad_modes_25",
    "jerk_p95", "gt_jerk_p95", "curvrate_p95", "gt_curvrate_p95",
)
#: column headers used in markdown tables
METRIC_LABELS: dict[str, str] = {
    "minADE6": "minADE6", "minFDE6": "minFDE6", "brier_minFDE": "brier-minFDE", "miss_rate": "Miss Rate",
    "offroad_rate": "Off-road", "gt_offroad_rate": "GT off-road",
    "offroad_all_modes": "Off-road, all modes", "offroad_modes_25": "Modes > 25 % off-road",
    "jerk_p95": "Jerk p95 (m/s³)", "gt_jerk_p95": "GT jerk p95",
    "curvrate_p95": "Curv. rate p95 (1/(m·s))", "gt_curvrate_p95": "GT curv. rate p95",
}
#: metrics that a sample may lack while it still counts for the others (no lane in its map, too few steps)
PARTIAL_METRICS: frozenset[str] = frozenset(METRICS[4:])
#: a mode with more than this share of its counted points off-road counts in ``offroad_modes_25``
OFFROAD_MODE_SHARE: float = 0.25
#: metres: the half width of a lane whose file gives none (a 3.5 m lane, the common urban width)
DEFAULT_HALF_WIDTH: float = 1.75
#: m/s: below this speed a step's curvature is not measured
MIN_CURVATURE_SPEED: float = 2.0
_LANE_CH = MAP_FEATURES.index("is_lane")


def offroad_share(
    points: torch.Tensor,
    valid: torch.Tensor,
    map_feats: torch.Tensor,
    map_mask: torch.Tensor,
    half_width: torch.Tensor | None = None,
    map_radius: float | None = None,
    default_half_width: float = DEFAULT_HALF_WIDTH,
) -> torch.Tensor:
    """Share of the counted points of a path that are off every lane: ``(B,)``, NaN where none counts.

    Args:
        points: ``(B, T, 2)`` path in the target's frame; valid: ``(B, T)`` bool, the steps to judge.
        map_feats: ``(B, P, L, F_M)`` ``Batch.map``; map_mask: ``(B, P, L)`` bool.
        half_width: ``(B, P)`` per polyline (``Batch.map_half_width``); values <= 0 or None take
            ``default_half_width``.
        map_radius: the radius within which the sample kept every polyline (``FeatureConfig.map_radius``);
            None: the farthest kept polyline's distance, always safe.

    The rule (module docstring): on the road = within the half width of a segment (or a lone point) of a
    lane centre line; counted = valid and ``|p| + max half width <= R``, R the radius within which no lane
    piece can be missing from the sample.
    """
    count, on = offroad_points(points, valid, map_feats, map_mask, half_width, map_radius, default_half_width)
    n = count.sum(-1)  # (B,)
    off = (count & ~on).sum(-1).float() / n.clamp(min=1).float()
    return torch.where(n > 0, off, torch.full_like(off, math.nan))


def offroad_points(
    points: torch.Tensor,
    valid: torch.Tensor,
    map_feats: torch.Tensor,
    map_mask: torch.Tensor,
    half_width: torch.Tensor | None = None,
    map_radius: float | None = None,
    default_half_width: float = DEFAULT_HALF_WIDTH,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per point of ``points (B, N, 2)``: ``(counted, on the road)``, two bool ``(B, N)`` tensors, by the rule
    of :func:`offroad_share` (same arguments). ``N`` may hold several paths of one sample end to end (all
    modes), judged against that sample's map once."""
    pts = map_feats[..., :2].float()  # (B, P, L, 2)
    mk = map_mask.bool()  # (B, P, L)
    B, P, L = mk.shape
    hw = torch.full((B, P), float(default_half_width), device=pts.device)
    if half_width is not None:
        hw = torch.where(half_width.float() > 0, half_width.float(), hw)  # (B, P)
    lane = (map_feats[..., 0, _LANE_CH] > 0.5) & mk.any(-1)  # (B, P)
    # R: every polyline whose nearest point lies closer than R is in the sample
    near = torch.where(mk, pts.norm(dim=-1), torch.full_like(pts[..., 0], math.inf)).min(-1).values  # (B, P)
    kept = mk.any(-1)  # (B, P)
    far = torch.where(kept, near, torch.zeros_like(near)).max(-1).values  # (B,)
    full = kept.all(-1)  # (B,) all P slots used: polylines beyond the farthest kept one may be missing
    radius = far if map_radius is None else torch.where(full, far, torch.full_like(far, float(map_radius)))
    hw_max = torch.where(lane, hw, torch.zeros_like(hw)).max(-1).values  # (B,)
    p = points[..., :2].float()  # (B, T, 2)
    count = valid.bool() & (p.norm(dim=-1) + hw_max[:, None] <= radius[:, None]) & lane.any(-1)[:, None]

    # segments of the lane pieces; one whose end is not valid shrinks to its start (a lone point counts too)
    a = pts[:, :, :-1]  # (B, P, L-1, 2)
    d = torch.where(mk[..., 1:, None], pts[:, :, 1:], a) - a
    seg_ok = mk[..., :-1] & lane[..., None]  # (B, P, L-1)
    K = int(lane.sum(-1).max()) if B else 0  # only the lane pieces, gathered to the front
    idx = torch.argsort((~lane).to(torch.int8), dim=-1, stable=True)[:, :K]  # (B, K)
    take = idx[..., None, None].expand(B, K, L - 1, 2)
    a = a.gather(1, take).reshape(B, -1, 2)  # (B, S, 2), S = K (L-1)
    d = d.gather(1, take).reshape(B, -1, 2)
    seg_ok = seg_ok.gather(1, idx[..., None].expand(B, K, L - 1)).reshape(B, -1)  # (B, S)
    hw2 = (hw.gather(1, idx) ** 2)[..., None].expand(B, K, L - 1).reshape(B, -1)  # (B, S)
    ad, aa, dd = (a * d).sum(-1), (a * a).sum(-1), (d * d).sum(-1).clamp(min=1e-12)  # (B, S)
    on = torch.zeros_like(count)  # (B, T)
    step = max(1, int(4e6 // max(B * a.shape[1], 1)))  # time steps per chunk: a few million distances
    for t0 in range(0, p.shape[1], step):
        q = p[:, t0 : t0 + step]  # (B, t, 2)
        qa = torch.einsum("btc,bsc->bts", q, a)  # (B, t, S)
        rd = torch.einsum("btc,bsc->bts", q, d) - ad[:, None]  # (q - a) . d
        u = (rd / dd[:, None]).clamp(0.0, 1.0)
        # |q - a - u d|^2 = |q|^2 - 2 q.a + |a|^2 - 2 u (q - a).d + u^2 |d|^2
        dist2 = (q * q).sum(-1)[..., None] - 2 * qa + aa[:, None] - 2 * u * rd + u * u * dd[:, None]
        on[:, t0 : t0 + step] = ((dist2 <= hw2[:, None]) & seg_ok[:, None]).any(-1)  # (B, t)
    return count, on


def _with_anchor(points: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Prepend the anchor position (0, 0) at t_H, always valid: ``(B, T+1, 2)``, ``(B, T+1)``."""
    B = points.shape[0]
    p = torch.cat([points.new_zeros(B, 1, 2), points[..., :2].float()], dim=1)
    v = torch.cat([valid.new_ones(B, 1), valid.bool()], dim=1)
    return p, v


def _p95(values: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """Per-row 95th percentile of ``values (B, K)`` where ``ok``; NaN for a row without one."""
    if values.shape[-1] == 0:
        return values.new_full(values.shape[:1], math.nan)
    return torch.nanquantile(torch.where(ok, values, torch.full_like(values, math.nan)), 0.95, dim=-1)


def jerk_p95(points: torch.Tensor, valid: torch.Tensor, dt: float = 0.1) -> torch.Tensor:
    """95th percentile of |jerk| (m/s^3) along each path: ``points (B, T, 2)``, ``valid (B, T)`` -> ``(B,)``.

    Jerk = third difference of the positions / dt^3, the anchor (0, 0) prepended; a value needs its four
    steps valid. NaN for a path without one.
    """
    p, v = _with_anchor(points, valid)  # (B, T+1, 2)
    j = (p[:, 3:] - 3 * p[:, 2:-1] + 3 * p[:, 1:-2] - p[:, :-3]).norm(dim=-1) / dt**3  # (B, T-2)
    ok = v[:, 3:] & v[:, 2:-1] & v[:, 1:-2] & v[:, :-3]
    return _p95(j, ok)


def curvature_rate_p95(points: torch.Tensor, valid: torch.Tensor, dt: float = 0.1,
                       min_speed: float = MIN_CURVATURE_SPEED) -> torch.Tensor:
    """95th percentile of |d kappa / dt| (1/(m s)) along each path: ``(B, T, 2)``, ``(B, T)`` -> ``(B,)``.

    kappa = (v x a) / |v|^3 with central differences (v, a at the inner steps), the anchor (0, 0)
    prepended; a value needs two consecutive kappas, each with its three steps valid and speed >=
    ``min_speed``. NaN for a path without one.
    """
    p, v = _with_anchor(points, valid)  # (B, T+1, 2)
    vel = (p[:, 2:] - p[:, :-2]) / (2 * dt)  # (B, T-1, 2)
    acc = (p[:, 2:] - 2 * p[:, 1:-1] + p[:, :-2]) / dt**2
    speed = vel.norm(dim=-1)  # (B, T-1)
    kappa = (vel[..., 0] * acc[..., 1] - vel[..., 1] * acc[..., 0]) / speed.clamp(min=1e-6) ** 3
    k_ok = v[:, 2:] & v[:, 1:-1] & v[:, :-2] & (speed >= min_speed)  # (B, T-1)
    rate = (kappa[:, 1:] - kappa[:, :-1]).abs() / dt  # (B, T-2)
    return _p95(rate, k_ok[:, 1:] & k_ok[:, :-1])


@torch.no_grad()
def compute_metrics(
    traj: torch.Tensor,
    logits: torch.Tensor,
    target: torch.Tensor,
    target_mask: torch.Tensor,
    miss_threshold: float = 2.0,
    *,
    map_feats: torch.Tensor | None = None,
    map_mask: torch.Tensor | None = None,
    map_half_width: torch.Tensor | None = None,
    map_radius: float | None = None,
    dt: float = 0.1,
) -> dict[str, torch.Tensor]:
    """Per-sample metrics of :data:`METRICS`, each a float tensor ``(B,)`` (NaN where the sample has no valid
    future step; a :data:`PARTIAL_METRICS` value also where it has nothing to judge).

    Args:
        traj: ``(B, m, T, >=2)`` predictions; only the means ``[..., :2]`` are used.
        logits: ``(B, m)`` raw mode scores (softmax gives the mode probabilities).
        target: ``(B, T, 2)``; target_mask: ``(B, T)`` bool.
        map_feats, map_mask, map_half_width: ``Batch.map`` (B, P, L, F_M), ``Batch.map_mask`` (B, P, L),
            ``Batch.map_half_width`` (B, P) or None, for the off-road rates (NaN without a map);
            map_radius: ``FeatureConfig.map_radius`` (see :func:`offroad_share`).
        dt: seconds per step, for jerk and curvature rate.
    """
    if traj.dim() != 4 or traj.shape[-1] < 2:
        raise ValueError(f"compute_metrics: traj must be (B, m, T, >=2); got {tuple(traj.shape)}")
    B, m, T, _ = traj.shape
    if target.shape != (B, T, 2) or target_mask.shape != (B, T) or logits.shape != (B, m):
        raise ValueError(
            f"compute_metrics: expected target (B, T, 2), target_mask (B, T), logits (B, m) with "
            f"B={B}, m={m}, T={T}; got {tuple(target.shape)}, {tuple(target_mask.shape)}, "
            f"{tuple(logits.shape)}"
        )
    traj = traj[..., :2].float()
    target = target.float()
    mask = target_mask.bool()  # (B, T)
    dist = (traj - target[:, None]).norm(dim=-1)  # (B, m, T)
    dist = torch.where(mask[:, None], dist, torch.zeros_like(dist))
    n_valid = mask.sum(-1)  # (B,)
    ade = dist.sum(-1) / n_valid.clamp(min=1)[:, None].float()  # (B, m)
    min_ade = ade.min(dim=-1).values  # (B,)

    steps = torch.arange(T, device=mask.device)
    last = torch.where(mask, steps, torch.full_like(steps, -1)).max(dim=-1).values.clamp(min=0)  # (B,)
    fde = dist.gather(-1, last.view(B, 1, 1).expand(B, m, 1)).squeeze(-1)  # (B, m)
    min_fde, best = fde.min(dim=-1)  # (B,)
    p = torch.softmax(logits.float(), dim=-1).gather(-1, best[:, None]).squeeze(-1)  # (B,)
    brier = min_fde + (1 - p) ** 2
    miss = (~(min_fde <= miss_threshold)).float()  # a non-finite prediction is a miss, never a hit

    empty = n_valid == 0
    nan = torch.full_like(min_ade, math.nan)
    out = {"minADE6": min_ade, "minFDE6": min_fde, "miss_rate": miss, "brier_minFDE": brier}
    best_path = traj.gather(1, best.view(B, 1, 1, 1).expand(B, 1, T, 2)).squeeze(1)  # (B, T, 2)
    for prefix, path in (("", best_path), ("gt_", target)):
        if map_feats is not None and map_mask is not None:
            out[prefix + "offroad_rate"] = offroad_share(path, mask, map_feats, map_mask, map_half_width,
                                                         map_radius)
        else:
            out[prefix + "offroad_rate"] = nan
        if not prefix:
            out["offroad_all_modes"], out["offroad_modes_25"] = _offroad_modes(
                traj, mask, map_feats, map_mask, map_half_width, map_radius)
        out[prefix + "jerk_p95"] = jerk_p95(path, mask, dt)
        out[prefix + "curvrate_p95"] = curvature_rate_p95(path, mask, dt)
    return {k: torch.where(empty, nan, out[k]) for k in METRICS}


def _offroad_modes(traj, mask, map_feats, map_mask, map_half_width, map_radius):
    """``(share of all modes' points off-road, share of modes > OFFROAD_MODE_SHARE off-road)``, each ``(B,)``
    (NaN without a map or where nothing counts); ``traj (B, m, T, 2)``, ``mask (B, T)``. The m paths are
    judged end to end in one pass against each sample's map; the first value is the mean of the modes'
    shares."""
    B, m, T, _ = traj.shape
    if map_feats is None or map_mask is None:
        nan = torch.full((B,), math.nan, device=traj.device)
        return nan, nan.clone()
    count, on = offroad_points(traj.reshape(B, m * T, 2), mask.repeat(1, m), map_feats, map_mask,
                               map_half_width, map_radius)
    count, on = count.view(B, m, T), on.view(B, m, T)
    n_pts = count.sum(-1)  # (B, m)
    share = torch.where(n_pts > 0, (count & ~on).sum(-1).float() / n_pts.clamp(min=1).float(),
                        torch.full((B, m), math.nan, device=traj.device))  # (B, m)
    ok = torch.isfinite(share)
    n = ok.sum(-1)  # (B,)
    pooled = torch.where(ok, share, torch.zeros_like(share)).sum(-1) / n.clamp(min=1)
    bad = (ok & (share > OFFROAD_MODE_SHARE)).sum(-1).float() / n.clamp(min=1)
    none = torch.full_like(pooled, math.nan)
    return torch.where(n > 0, pooled, none), torch.where(n > 0, bad, none)


def _as_array(v) -> np.ndarray:
    if torch.is_tensor(v):
        v = v.detach().double().cpu().numpy()
    return np.asarray(v, dtype=np.float64).reshape(-1)


def aggregate(per_sample: dict, groups: list[str] | None = None) -> dict[str, dict[str, float]]:
    """Sample-weighted means of the per-sample metrics, overall (``"all"``) and per group (city / dataset).

    ``per_sample`` maps metric names to ``(N,)`` tensors or arrays (e.g. :func:`compute_metrics` outputs of
    several batches concatenated); ``groups`` gives each sample's group name (or None for "all" only).
    A sample counts if all its values of the metrics outside :data:`PARTIAL_METRICS` are finite; each row
    also holds ``n`` (samples counted) and ``n_excluded`` (samples left out). A partial metric's mean is over
    the counted samples where it is finite (``n_offroad``: how many had an off-road rate). A group whose
    samples are all excluded gets NaN means.
    Returns ``{"all": {...}, group: {...}, ...}`` (groups sorted by name after "all").
    """
    cols = {k: _as_array(v) for k, v in per_sample.items()}
    if not cols:
        raise ValueError("aggregate: per_sample is empty")
    lengths = {k: len(v) for k, v in cols.items()}
    N = next(iter(lengths.values()))
    if any(n != N for n in lengths.values()):
        raise ValueError(f"aggregate: per-sample arrays differ in length: {lengths}")
    if groups is not None and len(groups) != N:
        raise ValueError(f"aggregate: {len(groups)} group names for {N} samples")
    ok = np.ones(N, dtype=bool)
    for k, v in cols.items():
        if k not in PARTIAL_METRICS:
            ok &= np.isfinite(v)
    names = np.asarray(["all"] * N if groups is None else [str(g) for g in groups], dtype=object)
    selections = {"all": np.ones(N, dtype=bool)}
    for g in sorted(set(names.tolist()) - {"all"}):
        selections[g] = names == g
    table: dict[str, dict[str, float]] = {}
    for g, sel in selections.items():
        use = sel & ok
        n = int(use.sum())
        row = {}
        for k, v in cols.items():
            has = use & np.isfinite(v)
            row[k] = float(v[has].mean()) if has.any() else math.nan
        row["n"] = n
        if "offroad_rate" in cols:
            row["n_offroad"] = int((use & np.isfinite(cols["offroad_rate"])).sum())
        row["n_excluded"] = int((sel & ~ok).sum())
        table[g] = row
    return table
