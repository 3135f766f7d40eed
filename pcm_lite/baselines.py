"""Physics-only baselines: constant velocity (CV) and constant turn rate and velocity (CTRV).

Both read the target's history ``batch.agents[:, 0]`` (channels :data:`pcm_lite.batch.AGENT_FEATURES`,
respecting ``batch.agents_mask``) and return the model's output format, so every metric applies:
``{'traj': (B, m, T, 5), 'logits': (B, m)}`` with T = 60 steps of 0.1 s.

* Start: position ``(x, y)`` and velocity ``(vx, vy)`` at the **last valid** history step (t_H for real
  samples); the course angle ``phi_0 = atan2(vy, vx)`` and speed ``v = |(vx, vy)|`` (so a reversing car keeps
  reversing). A sample whose target has no valid history step predicts standing still.
* CTRV's yaw rate ``omega`` = mean of the wrapped heading differences ``(theta_{k+1} - theta_k) / dt_k`` over
  the consecutive valid pairs of the last ``history_window`` steps (1 s), ``dt_k`` from the ``time`` channel
  (0.1 s when that is not increasing), clipped to +-``max_yaw_rate`` (1 rad/s; 0 when no pair is valid).
  Exact on circular arcs; on a straight line omega = 0 and CTRV equals CV.
* Closed form (exact, no integration):
  ``p(t) = p_0 + v t [cos, sin](phi_0 + omega t / 2) * sinc(omega t / 2)``.
* Modes spread deterministically, with k = 0, -1, +1, -2, +2, -3, ... for modes 0, 1, 2, ...:
  CV scales the speed by ``1 + 0.2 k`` (x1, 0.8, 1.2, 0.6, 1.4, 0.4; never below 0),
  CTRV offsets the yaw rate by ``0.08 k`` rad/s. Mode 0 is the pure physics prediction.
* ``logits = -|k|``: mode 0 has the highest probability (0.30 for m = 6), its neighbours less.
* ``log sigma_x = log sigma_y = 0`` (sigma = 1 m, :data:`LOG_SIGMA`), ``rho = 0`` -- only used by the NLL.

Both are parameter-free ``nn.Module`` s, so evaluation treats them like trained models.

Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from pcm_lite.batch import AGENT_FEATURES

LOG_SIGMA = 0.0  #: log sigma (m) of every baseline prediction
DT = 0.1  #: s, the future grid and the fallback history step
_CH = {n: i for i, n in enumerate(AGENT_FEATURES)}


def mode_offsets(m: int) -> torch.Tensor:
    """``k`` = 0, -1, +1, -2, +2, ... for modes 0..m-1 (a float tensor ``(m,)``).

    Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
    """
    k = [0.0] + [(-1.0 if j % 2 else 1.0) * ((j + 1) // 2) for j in range(1, m)]
    return torch.tensor(k)


def _last_valid(agents0: torch.Tensor, mask0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Features ``(B, F)`` of the target at its last valid history step, and whether one exists ``(B,)``."""
    H = mask0.shape[-1]
    steps = torch.arange(H, device=mask0.device)
    last = torch.where(mask0, steps, torch.full_like(steps, -1)).max(dim=-1).values  # (B,)
    has = last >= 0
    idx = last.clamp(min=0)
    feat = agents0[torch.arange(agents0.shape[0], device=agents0.device), idx]  # (B, F)
    return torch.where(has[:, None], feat, torch.zeros_like(feat)), has


def estimate_yaw_rate(
    agents0: torch.Tensor, mask0: torch.Tensor, window: int = 10, max_yaw_rate: float = 1.0
) -> torch.Tensor:
    """Yaw rate ``(B,)`` in rad/s from the heading history of ``agents0 (B, H, F_A)`` (see module docstring).

    Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
    """
    a = agents0[:, -(window + 1):]  # (B, w + 1, F_A) the last `window` intervals
    mk = mask0[:, -(window + 1):].bool()
    theta = torch.atan2(a[..., _CH["sin_theta"]], a[..., _CH["cos_theta"]])  # (B, w + 1)
    dtheta = torch.remainder(theta[:, 1:] - theta[:, :-1] + math.pi, 2 * math.pi) - math.pi  # wrapped
    dt = a[:, 1:, _CH["time"]] - a[:, :-1, _CH["time"]]
    dt = torch.where(dt > 1e-6, dt, torch.full_like(dt, DT))
    pair = mk[:, 1:] & mk[:, :-1]  # (B, w)
    rate = torch.where(pair, dtheta / dt, torch.zeros_like(dt))
    n = pair.sum(-1)
    omega = rate.sum(-1) / n.clamp(min=1)
    return omega.clamp(-max_yaw_rate, max_yaw_rate)


def ctrv_positions(
    p0: torch.Tensor, phi0: torch.Tensor, v: torch.Tensor, omega: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """Closed-form CTRV positions ``(..., T, 2)``; ``p0 (..., 2)``, ``phi0 / v / omega (...)``, ``t (T,)``.

    Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
    """
    half = omega[..., None] * t / 2  # (..., T)
    safe = torch.where(half.abs() > 1e-9, half, torch.ones_like(half))
    sinc = torch.where(half.abs() > 1e-9, torch.sin(safe) / safe, torch.ones_like(half))
    chord = v[..., None] * t * sinc  # (..., T) straight-line distance from p0
    ang = phi0[..., None] + half
    return p0[..., None, :] + torch.stack([chord * torch.cos(ang), chord * torch.sin(ang)], dim=-1)


class _PhysicsBaseline(nn.Module):
    """Shared plumbing: read the start state, build the (B, m, T, 5) output.

    Subclasses define ``_speed_omega(batch, v (B,), k (m,)) -> (speed (B, m), omega (B, m))``.
    """

    def __init__(self, num_modes: int = 6, num_steps: int = 60, dt: float = DT):
        super().__init__()
        if num_modes < 1:
            raise ValueError(f"num_modes must be >= 1, got {num_modes}")
        self.num_modes, self.num_steps, self.dt = num_modes, num_steps, dt

    def forward(self, batch) -> dict[str, torch.Tensor]:
        """``{'traj': (B, m, T, 5), 'logits': (B, m)}`` for a :class:`pcm_lite.batch.Batch`."""
        agents0, mask0 = batch.agents[:, 0], batch.agents_mask[:, 0].bool()  # (B, H, F_A), (B, H)
        feat, has = _last_valid(agents0, mask0)
        p0 = feat[:, [_CH["x"], _CH["y"]]]  # (B, 2)
        vx, vy = feat[:, _CH["vx"]], feat[:, _CH["vy"]]
        v = torch.hypot(vx, vy) * has  # (B,)
        phi0 = torch.atan2(vy, vx)
        k = mode_offsets(self.num_modes).to(agents0)  # (m,)
        speed, omega = self._speed_omega(batch, v, k)  # (B, m) each
        t = torch.arange(1, self.num_steps + 1, device=agents0.device, dtype=agents0.dtype) * self.dt
        xy = ctrv_positions(p0[:, None].expand(-1, self.num_modes, -1), phi0[:, None].expand_as(speed),
                            speed, omega, t)  # (B, m, T, 2)
        B, m, T = xy.shape[:3]
        extra = xy.new_zeros(B, m, T, 3)
        extra[..., :2] = LOG_SIGMA
        traj = torch.cat([xy, extra], dim=-1)  # (B, m, T, 5)
        logits = (-k.abs())[None].expand(B, m).clone()
        return {"traj": traj, "logits": logits}


class ConstantVelocity(_PhysicsBaseline):
    """Constant velocity: straight line at the last observed velocity; modes scale the speed by 1 + 0.2 k.

    Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
    """

    def _speed_omega(self, batch, v, k):
        speed = v[:, None] * (1 + 0.2 * k).clamp(min=0.0)  # (B, m)
        return speed, torch.zeros_like(speed)


class CTRV(_PhysicsBaseline):
    """Constant turn rate and velocity; modes offset the estimated yaw rate by 0.08 k rad/s.

    Introduced in ``notebooks/08_zero_shot_eval.ipynb``.
    """

    def __init__(self, num_modes: int = 6, num_steps: int = 60, dt: float = DT, history_window: int = 10,
                 max_yaw_rate: float = 1.0, yaw_spread: float = 0.08):
        super().__init__(num_modes, num_steps, dt)
        self.history_window, self.max_yaw_rate, self.yaw_spread = history_window, max_yaw_rate, yaw_spread

    def _speed_omega(self, batch, v, k):
        omega = estimate_yaw_rate(batch.agents[:, 0], batch.agents_mask[:, 0], self.history_window,
                                  self.max_yaw_rate)  # (B,)
        omega = omega[:, None] + self.yaw_spread * k  # (B, m)
        return v[:, None].expand_as(omega), omega
