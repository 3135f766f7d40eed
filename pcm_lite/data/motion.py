"""How a target moves in its ground-truth future: the speed and path classes of the motion split.

A data-layer definition, so that the preprocessing cache (:mod:`pcm_lite.data.shards`) stores the same
classes that evaluations report (:mod:`pcm_lite.evaluation.motion`, which adds the per-class metrics).
Every sample gets two labels from its future ``target`` (T, 2) in its own frame (origin: the target at t_H,
+x: its heading then) and ``target_mask`` (T,):

* **speed class**: ``stationary`` -- the last valid future position lies within :data:`STATIONARY_M` (2 m) of
  the origin (the threshold below which the benchmarks drop targets, see
  ``FeatureConfig.min_target_motion``); ``slow`` -- it moved more, at a mean speed (displacement over the
  observed future's duration) below :data:`SLOW_MPS` (5 m/s = 18 km/h: queues, junction crawls, parking
  manoeuvres); ``moving`` -- faster. A sample without a valid future step is ``unknown``.
* **path class** (slow and moving samples): ``turning`` when the direction of the last valid future step
  differs from the heading at t_H by at least :data:`TURN_DEG` (30 degrees, the Waymo Open Dataset's bound for
  a straight trajectory), else ``straight``; stationary ones get ``-``.
"""

from __future__ import annotations

import numpy as np

#: metres: a target whose future ends closer than this to where it was at t_H is ``stationary``
STATIONARY_M = 2.0
#: m/s: below this mean future speed a target that moved is ``slow``, else ``moving``
SLOW_MPS = 5.0
#: degrees: a future heading change at least this large is ``turning``, else ``straight``
TURN_DEG = 30.0
#: the speed classes, then the path classes, in table order
SPEED_CLASSES: tuple[str, ...] = ("stationary", "slow", "moving")
PATH_CLASSES: tuple[str, ...] = ("straight", "turning")


def motion_labels(target: np.ndarray, target_mask: np.ndarray,
                  dt: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """``(speed, path)`` labels (two ``(N,)`` string arrays) of futures ``target (N, T, 2)``, ``target_mask
    (N, T)`` sampled every ``dt`` seconds (module docstring)."""
    t = np.asarray(target, dtype=np.float64).reshape(-1, *np.shape(target)[-2:])  # (N, T, 2)
    m = np.asarray(target_mask, dtype=bool).reshape(t.shape[:2])  # (N, T)
    N, T = m.shape
    has = m.any(1)  # (N,)
    last = T - 1 - np.argmax(m[:, ::-1], axis=1)  # (N,) last valid step
    end = t[np.arange(N), last]  # (N, 2)
    disp = np.hypot(end[:, 0], end[:, 1])  # (N,) metres from the origin
    speed = disp / ((last + 1) * dt)  # (N,) mean m/s over the observed future
    ok = m[:, 1:] & m[:, :-1]  # (N, T - 1) both ends of a step valid
    seg_at = T - 2 - np.argmax(ok[:, ::-1], axis=1) if T > 1 else np.zeros(N, dtype=int)  # (N,)
    seg = np.diff(t, axis=1)[np.arange(N), seg_at] if T > 1 else end  # (N, 2) last valid step
    seg = np.where((ok.any(1) if T > 1 else np.zeros(N, bool))[:, None], seg, end)  # else: origin -> end
    turn = np.degrees(np.abs(np.arctan2(seg[:, 1], seg[:, 0])))  # (N,) |heading change|
    still = disp < STATIONARY_M
    speed_cls = np.where(~has, "unknown", np.where(still, "stationary", np.where(speed < SLOW_MPS, "slow",
                                                                                   "moving")))
    path_cls = np.where(~has | still, "-", np.where(turn >= TURN_DEG, "turning", "straight"))
    return speed_cls.astype(object), path_cls.astype(object)
