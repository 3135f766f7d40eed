"""The CausalODE decoder f_theta2: neural-ODE rollouts as queries, N causal attention layers, a GMM head.

 Paper Section III-D, Eq. (3)-(4)::

    S_j = ODESolve(Phi_j, s(t_H))                    (B, m, 60, 4)   one rollout per mode j (neural_ode.py)
    q_j = QueryMLP(S_j) + e_j                        (B, m, d)        e_j: learned per-mode embedding
    N x [ q <- q + CrossAttn(q, C)    Q_j = q_j W_Q, K_i = C_i W_K, V_i = C_i W_V,
                                      A = softmax(Q K^T / sqrt(d_k))       (Eq. 3-4)
          q <- q + SelfAttn(q)        among the m modes
          q <- q + FFN(q) ]
    Y = Linear(q)  -> (mu_x, mu_y, log sigma_x, log sigma_y, rho) x 60 steps, plus one logit per mode
                      (mu: the rollout with its heading and speed corrected by Phi W_c q, integrated;
                       Phi a fixed cubic B-spline basis)

Decisions where the paper is silent (quoted in notebook 05):

* **Query embedding.** Each mode's rollout is normalised per step to ``(x / 20 m, y / 20 m, sin theta,
  cos theta, v / 10 m/s)`` and flattened (60 x 5 = 300 numbers); a 2-layer MLP maps it to d, and a learned
  per-mode embedding e_j is added so that two modes with similar rollouts still get distinct queries.
  The rollout is *not* detached: the ODE learns from the losses through the queries (and the residual).
* **Residual on the rollout** (``cfg.ode_residual``, default True): mu is the rollout S_j corrected by the
  head (how: the next bullet); the correction's weights start at zero, so an untrained decoder predicts
  exactly the physics rollout and training learns corrections. With ``ode_residual=False`` (the paper's
  literal "final linear projection to produce Y") the head predicts ``mu = 20 m * out`` directly and the
  rollout only shapes the queries.
* **Drivable modes** (``cfg.residual_basis``, default ``"control"``, :class:`ControlResidualHead`): a
  deviation from the paper. Its "final linear projection to produce Y" adds the head's output to the
  positions; here the head's output corrects each rollout's *heading and speed*, and the positions are
  integrated from them (``theta = theta_S + (pi/2) tanh(Phi c_theta)``, ``v = max(v_S + 10 m/s Phi c_v,
  0)``, ``p = p_S + int (v e(theta) - v_S e(theta_S)) dt``). Every mode is then a path a car can drive: its
  tangent is its heading, it never runs backwards, a car at rest does not slide sideways, and an error of
  the correction costs what a steering or throttle error costs at that speed. The price, measured against
  the map-frame head with the same data, recipe and seed: about 0.25 m more minFDE6 on the generated
  validation and development sets, and no clear change on real recordings (the README gives the numbers).
  ``Phi`` is a clamped cubic B-spline over the horizon (:func:`bspline_basis`, ``cfg.residual_basis_size``
  = 8 control points per channel, 0 with zero slope at t_H, weights zero at init: an untrained decoder
  predicts exactly the rollout). ``"frenet"``: along- and across-track offsets in the rollout's frame, the
  across-track one bounded to +-3.5 m. ``"bspline"``: the head before this one, the same spline as a
  map-frame offset of the positions, ``mu = rollout + 20 m * Phi c`` (:class:`SplineResidualHead`);
  ``"per_step"``: 60 free offsets (the oldest head, which let the best modes zig-zag; checkpoints made
  before the spline load with it). ``log sigma`` and ``rho`` stay per step: they do not move the path.
  Direct heads (Wayformer-lite, ``pcm_no_ode``, ``pcm_direct``) are per step either way, their mu rows zero
  at init (a standing car; with nn.Linear's random init each step got its own ~12 m offset and the best
  modes zig-zagged).
* **Output channels.** ``log sigma`` is the raw head output (the loss clips it to [-1.609, 5], as UniTraj
  does); ``rho = 0.5 tanh(.)`` so that it is always a valid correlation in [-0.5, 0.5], UniTraj's range.
* **Context.** C is layer-normed once at the end of the encoder; K and V are linear maps of C (Eq. 3)
  with no further normalisation; the m queries use pre-LayerNorm blocks with residuals.
* **The ODE sees only the state** s(t_H), as in the paper (``MLP_i(x_i, y_i, theta_i, v_i)``); it is
  not conditioned on the scene context. In the target's own frame s(t_H) = (0, 0, 0, v), so every rollout
  is a function of the speed alone. ``cfg.ode_context = "kinematic"`` (an extension, off by default) also
  hands each MLP the target's *measured* yaw rate and acceleration at t_H (:func:`kinematic_context`,
  2 numbers from its own history, no map, no neighbours): physics that holds in every city, and what a
  CTRV model extrapolates.
* **Without the ODE** (``cfg.use_ode=False``, Wayformer-style): m learned query vectors, mu predicted
  directly, no rollout.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from pcm_lite.config import ModelConfig
from pcm_lite.data.batch import AGENT_FEATURES
from pcm_lite.model.attention import FeedForward, MultiHeadAttention
from pcm_lite.model.encoder import POS_SCALE, VEL_SCALE
from pcm_lite.model.losses import RHO_LIMIT
from pcm_lite.model.neural_ode import NeuralODE
from pcm_lite.physics.baselines import estimate_yaw_rate, recent_window

ODE_CONTEXTS: tuple[str, ...] = ("none", "kinematic")  #: values of ModelConfig.ode_context
#: values of ModelConfig.residual_basis: "control" and "frenet" correct the rollout in its own frame (see
#: :class:`ControlResidualHead`), "bspline" and "per_step" add a map-frame offset to its positions
RESIDUAL_BASES: tuple[str, ...] = ("control", "frenet", "bspline", "per_step")
MAX_HEADING_CHANGE: float = math.pi / 2  #: rad; bound of the "control" head's heading correction
SPEED_SCALE: float = 10.0  #: m/s per unit of the "control" head's speed correction
MAX_LATERAL_OFFSET: float = 3.5  #: m; bound of the "frenet" head's across-track offset (one lane)
DT: float = 0.1  #: s between two predicted steps
YAW_RATE_SCALE: float = 0.5  #: rad/s; the measured yaw rate enters the ODE MLPs divided by this
ACCEL_SCALE: float = 3.0  #: m/s^2; the measured acceleration enters the ODE MLPs divided by this
_AGENT_CH = {n: i for i, n in enumerate(AGENT_FEATURES)}  # channel name -> index of Batch.agents


def kinematic_context(agents: torch.Tensor, agents_mask: torch.Tensor, window_s: float = 1.0) -> torch.Tensor:
    """The target's measured yaw rate and acceleration at t_H, normalised: ``(B, 2)``.

    ``agents (B, A, H, F_A)``, ``agents_mask (B, A, H)``; the target is agent 0. Channel 0: the least-squares
    yaw rate of the last ``window_s`` seconds (:func:`pcm_lite.physics.baselines.estimate_yaw_rate`, the CTRV
    baseline's estimate) / :data:`YAW_RATE_SCALE`; channel 1: the mean longitudinal acceleration (the
    ``ax, ay`` channels projected on the heading) over the same steps
    (:func:`pcm_lite.physics.baselines.recent_window`) / :data:`ACCEL_SCALE`. Both
    clipped to [-3, 3]; 0 where the history has no valid step.
    """

    a0, mk = agents[:, 0], agents_mask[:, 0].bool()  # (B, H, F_A), (B, H)
    omega = estimate_yaw_rate(a0, mk, window_s=window_s)  # (B,) rad/s
    _, w = recent_window(a0, mk, window_s)  # (B, H) weights of the same steps
    ch = _AGENT_CH
    a_lon = a0[..., ch["ax"]] * a0[..., ch["cos_theta"]] + a0[..., ch["ay"]] * a0[..., ch["sin_theta"]]
    accel = (w * a_lon).sum(-1) / w.sum(-1).clamp(min=1.0)  # (B,) m/s^2
    ctx = torch.stack([omega / YAW_RATE_SCALE, accel / ACCEL_SCALE], dim=-1)  # (B, 2)
    return torch.nan_to_num(ctx).clamp(-3.0, 3.0)


def bspline_basis(num_steps: int, size: int, degree: int = 3) -> torch.Tensor:
    """The residual's basis ``Phi``: ``(num_steps, size)``, a clamped uniform B-spline at t = 1 .. T steps.

    ``size + 2`` control points over [0, T] with uniform interior knots; the first two (the only functions
    with a value or a slope at t = 0, i.e. t_H) are dropped, so every combination ``Phi c`` is 0 at t_H and
    leaves it with zero velocity: the path starts where the car is, with the rollout's (measured) velocity.
    Rows sum to 1 less the dropped functions' share (the full basis is a partition of unity).
    """
    n = size + 2  # control points, the first two pinned to 0
    if size < max(degree - 1, 1):
        raise ValueError(f"ModelConfig.residual_basis_size must be >= {max(degree - 1, 1)} for a "
                         f"degree-{degree} spline, got {size}")
    inner = np.linspace(0.0, 1.0, n - degree + 1)[1:-1]  # (n - degree - 1,) interior knots
    knots = np.concatenate([np.zeros(degree + 1), inner, np.ones(degree + 1)])  # (n + degree + 1,)
    tau = np.arange(1, num_steps + 1) / num_steps  # (T,) t_H + 1 .. t_H + T on [0, 1]
    basis = ((knots[None, :-1] <= tau[:, None]) & (tau[:, None] < knots[None, 1:])).astype(np.float64)
    basis[tau >= 1.0] = 0.0
    basis[tau >= 1.0, np.flatnonzero(knots[:-1] < knots[1:])[-1]] = 1.0  # tau = 1 ends the last interval
    for p in range(1, degree + 1):  # Cox-de Boor
        nxt = np.zeros((num_steps, len(knots) - 1 - p))
        for i in range(nxt.shape[1]):
            if knots[i + p] > knots[i]:
                nxt[:, i] += (tau - knots[i]) / (knots[i + p] - knots[i]) * basis[:, i]
            if knots[i + p + 1] > knots[i + 1]:
                nxt[:, i] += (knots[i + p + 1] - tau) / (knots[i + p + 1] - knots[i + 1]) * basis[:, i + 1]
        basis = nxt  # (T, n) at the end
    return torch.from_numpy(basis[:, 2:]).float()  # (T, size)


class SplineResidualHead(nn.Module):
    """The final linear projection with a smooth mu: ``h (..., d) -> (..., T * 5)``, as the per-step head.

    Per step ``(offset_x, offset_y, log sigma_x, log sigma_y, rho_raw)``; the offsets are
    ``Phi (W_c h + b_c)`` (:func:`bspline_basis`, ``weight`` = W_c (2K, d) and ``bias`` = b_c, both zero at
    init so that the untrained offset is exactly 0), the other three channels a per-step ``nn.Linear``
    (``scale``). The
    decoder turns the offsets into ``mu = rollout + 20 m * offset`` as it does for the per-step head.
    """

    def __init__(self, d: int, future_steps: int, size: int):
        super().__init__()
        self.future_steps, self.size = future_steps, size
        self.weight = nn.Parameter(torch.zeros(2 * size, d))  # W_c: K control points x (x, y)
        self.bias = nn.Parameter(torch.zeros(2 * size))
        self.scale = nn.Linear(d, future_steps * 3)  # log sigma_x, log sigma_y, rho per step
        self.register_buffer("basis", bspline_basis(future_steps, size), persistent=False)  # (T, K)

    def offsets(self, h: torch.Tensor) -> torch.Tensor:
        """The smooth offsets ``Phi c``: ``h (..., d) -> (..., T, 2)`` (in units of 20 m)."""
        c = nn.functional.linear(h, self.weight, self.bias).unflatten(-1, (self.size, 2))  # (..., K, 2)
        return torch.einsum("tk,...kc->...tc", self.basis, c)  # (..., T, 2)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        """Offsets and per-step uncertainty, flattened as the per-step head's ``(..., T * 5)``."""
        rest = self.scale(h).unflatten(-1, (self.future_steps, 3))  # (..., T, 3)
        return torch.cat([self.offsets(h), rest], dim=-1).flatten(-2)  # (..., T * 5)


class ControlResidualHead(SplineResidualHead):
    """A correction of each mode's rollout in the rollout's own frame, so that every mode stays drivable.

    Same parameters as :class:`SplineResidualHead` (``Phi (W_c h + b_c)``, zero at t_H with zero slope, zero
    at init), read in one of two ways (``kind``):

    * ``"control"``: the two channels correct the rollout's heading and speed,
      ``theta = theta_S + (pi/2) tanh(Phi c_theta)`` and ``v = max(v_S + 10 m/s * Phi c_v, 0)``, and the
      positions are integrated from them (trapezoid, dt = 0.1 s): ``p = p_S + int (v e(theta) - v_S
      e(theta_S)) dt``. The path's tangent is always the heading, a car at rest does not slide sideways,
      and a wrong correction costs what a wrong steering or throttle input costs, at the car's own speed.
    * ``"frenet"``: the channels are an along-track offset (units of 20 m) and an across-track offset
      bounded to +-3.5 m (one lane), both along the rollout's heading at that step.

    :meth:`positions` returns the corrected positions given the rollout; the decoder uses them in place of
    ``rollout + 20 m * offset``.
    """

    def __init__(self, d: int, future_steps: int, size: int, kind: str):
        super().__init__(d, future_steps, size)
        self.kind = kind

    def positions(self, h: torch.Tensor, rollout: torch.Tensor) -> torch.Tensor:
        """Corrected mode positions ``(..., T, 2)`` from ``h (..., d)`` and ``rollout (..., T, 4)``."""
        off = self.offsets(h)  # (..., T, 2)
        xy, theta_s, v_s = rollout[..., :2], rollout[..., 2], rollout[..., 3]  # (..., T, 2), (..., T) x 2
        if self.kind == "frenet":
            along = off[..., 0] * POS_SCALE  # (..., T) m
            across = MAX_LATERAL_OFFSET * torch.tanh(off[..., 1])  # (..., T) m, bounded
            c, s = torch.cos(theta_s), torch.sin(theta_s)
            return xy + torch.stack([along * c - across * s, along * s + across * c], dim=-1)
        theta = theta_s + MAX_HEADING_CHANGE * torch.tanh(off[..., 0])  # (..., T)
        v = (v_s + SPEED_SCALE * off[..., 1]).clamp(min=0.0)  # (..., T) never backwards
        vel = torch.stack([v * torch.cos(theta), v * torch.sin(theta)], -1)  # (..., T, 2)
        vel_s = torch.stack([v_s * torch.cos(theta_s), v_s * torch.sin(theta_s)], -1)
        dv = vel - vel_s  # (..., T, 2): 0 at t_H (the correction starts at 0), so the first half step adds
        # dt/2 * dv_1 and each later step dt * (dv_{t-1} + dv_t) / 2
        prev = torch.cat([torch.zeros_like(dv[..., :1, :]), dv[..., :-1, :]], dim=-2)
        return xy + torch.cumsum(0.5 * DT * (prev + dv), dim=-2)


def rollout_features(rollout: torch.Tensor) -> torch.Tensor:
    """Normalised per-step features of a rollout: (..., T, 4) = (x, y, theta, v) -> (..., T, 5).

    Channels ``(x / POS_SCALE, y / POS_SCALE, sin theta, cos theta, v / VEL_SCALE)``.
    """
    x, y, theta, v = rollout.unbind(-1)
    return torch.stack([x / POS_SCALE, y / POS_SCALE, torch.sin(theta), torch.cos(theta), v / VEL_SCALE], -1)


class RolloutQuery(nn.Module):
    """S_j -> q_j: a 2-layer MLP over the flattened normalised rollout plus a learned per-mode embedding.

    ``forward(rollout (B, m, T, 4)) -> (B, m, d)``.
    """

    def __init__(self, d: int, num_modes: int, future_steps: int = 60):
        super().__init__()
        self.future_steps = future_steps
        self.mlp = nn.Sequential(nn.Linear(future_steps * 5, d), nn.ReLU(), nn.Linear(d, d))
        self.mode_embedding = nn.Parameter(torch.randn(num_modes, d) * 0.02)  # e_j

    def forward(self, rollout):
        """Embed each mode's rollout; see the class docstring."""
        B, m, T, _ = rollout.shape
        if T != self.future_steps or m != self.mode_embedding.shape[0]:
            raise ValueError(
                f"rollout has shape {tuple(rollout.shape)}; the decoder was built for "
                f"(B, {self.mode_embedding.shape[0]}, {self.future_steps}, 4)"
            )
        feats = rollout_features(rollout).reshape(B, m, T * 5)  # (B, m, T*5)
        return self.mlp(feats) + self.mode_embedding


class CausalAttentionLayer(nn.Module):
    """One causal attention layer: cross-attention of the m queries to C, self-attention among the modes, FFN.

    ``forward(q (B, m, d), context (B, N_c, d), return_attn=False) -> (q, attn_cross, attn_self)`` with
    weights (B, H, m, N_c) and (B, H, m, m) when asked.
    """

    def __init__(self, d: int, num_heads: int, ff_mult: int, dropout: float = 0.0):
        super().__init__()
        self.norm_cross = nn.LayerNorm(d)
        self.cross = MultiHeadAttention(d, num_heads, dropout)  # Q_j = S_j W_Q, K_i = C_i W_K, V_i = C_i W_V
        self.norm_self = nn.LayerNorm(d)
        self.self_attn = MultiHeadAttention(d, num_heads, dropout)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = FeedForward(d, ff_mult, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, q, context, return_attn: bool = False):
        """Update the m mode queries; see the class docstring."""
        a, attn_c = self.cross(self.norm_cross(q), context, None, return_attn)
        q = q + self.drop(a)
        h = self.norm_self(q)
        a, attn_s = self.self_attn(h, h, None, return_attn)
        q = q + self.drop(a)
        q = q + self.drop(self.ff(self.norm_ff(q)))
        return q, attn_c, attn_s


class CausalODEDecoder(nn.Module):
    """f_theta2: ODE-rollout (or learned) queries, ``cfg.dec_layers`` causal attention layers, GMM head.

    * ``rollout(state0 (B, 4)) -> (B, m, T, 4)``: the neural ODE (only when ``cfg.use_ode``); computed once
      and shared by the original and the intervened branch.
    * ``forward(context (B, N_c, d), rollout (B, m, T, 4) | None, return_attn=False)`` -> dict
      ``traj`` (B, m, T, 5) = (mu_x, mu_y, log sigma_x, log sigma_y, rho), ``logits`` (B, m) and, when asked,
      ``attn = {"cross": [(B, H, m, N_c)] * N, "self": [(B, H, m, m)] * N}``.
    """

    def __init__(self, cfg: ModelConfig, future_steps: int = 60):
        super().__init__()
        self.cfg, self.future_steps, self.m = cfg, future_steps, cfg.num_modes
        d = cfg.d
        if cfg.ode_context not in ODE_CONTEXTS:
            raise ValueError(f"ModelConfig.ode_context must be one of {ODE_CONTEXTS}, "
                             f"got {cfg.ode_context!r}")
        self.ode_context_dim = 2 if cfg.ode_context == "kinematic" else 0
        if cfg.use_ode:
            self.ode = NeuralODE(cfg, context_dim=self.ode_context_dim, num_steps=future_steps)
            self.query = RolloutQuery(d, cfg.num_modes, future_steps)
        else:
            self.ode = None
            self.learned_queries = nn.Parameter(torch.randn(cfg.num_modes, d))  # Wayformer-style
        self.layers = nn.ModuleList(
            CausalAttentionLayer(d, cfg.num_heads, cfg.ff_mult, cfg.dropout) for _ in range(cfg.dec_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.logit_head = nn.Linear(d, 1)
        self.residual = bool(cfg.use_ode and cfg.ode_residual)
        if cfg.residual_basis not in RESIDUAL_BASES:
            raise ValueError(f"ModelConfig.residual_basis must be one of {RESIDUAL_BASES}, "
                             f"got {cfg.residual_basis!r}")
        if self.residual and cfg.residual_basis == "bspline":  # final linear projection, smooth mu
            self.head = SplineResidualHead(d, future_steps, cfg.residual_basis_size)
            return
        if self.residual and cfg.residual_basis in ("control", "frenet"):  # in the rollout's own frame
            self.head = ControlResidualHead(d, future_steps, cfg.residual_basis_size, cfg.residual_basis)
            return
        self.head = nn.Linear(d, future_steps * 5)  # final linear projection to Y, one row per step
        # The mu rows of the head start at zero. Residual head: the untrained decoder predicts exactly
        # the physics rollout. Direct head (Wayformer-lite, pcm_no_ode, pcm_direct): it predicts a
        # standing car, and the 60 steps start equal. With nn.Linear's random init, each step would get
        # its own offset of about 0.6 x 20 m = 12 m. Training never fully removes that: the best modes
        # stay zig-zags.
        with torch.no_grad():
            w = self.head.weight.view(future_steps, 5, d)
            b = self.head.bias.view(future_steps, 5)
            w[:, :2].zero_()
            b[:, :2].zero_()

    def rollout(self, state0, context=None):
        """Roll out the m neural ODEs from s(t_H) (B, 4) -> (B, m, T, 4); ``context`` (B, 2) from
        :func:`kinematic_context` when ``cfg.ode_context = "kinematic"``."""
        if self.ode is None:
            raise RuntimeError("this decoder was built with ModelConfig.use_ode=False: it has no neural ODE")
        if self.ode_context_dim and context is None:
            raise ValueError("ModelConfig.ode_context='kinematic': pass "
                             "kinematic_context(agents, agents_mask) as context")
        return self.ode(state0, context if self.ode_context_dim else None)

    def forward(self, context, rollout=None, return_attn: bool = False):
        """Decode m modes from the context; see the class docstring."""
        B = context.shape[0]
        if self.ode is not None:
            if rollout is None:
                raise ValueError("use_ode=True: pass the rollout (B, m, T, 4) from decoder.rollout(state0)")
            q = self.query(rollout)  # (B, m, d)
        else:
            q = self.learned_queries.expand(B, -1, -1)  # (B, m, d)
        maps = {"cross": [], "self": []}
        for layer in self.layers:
            q, a_c, a_s = layer(q, context, return_attn)
            maps["cross"].append(a_c)
            maps["self"].append(a_s)
        h = self.norm(q)
        y = self.head(h).view(B, self.m, self.future_steps, 5)  # (B, m, T, 5)
        if isinstance(self.head, ControlResidualHead):
            mu = self.head.positions(h, rollout)  # (B, m, T, 2), the rollout corrected in its own frame
        else:
            mu = y[..., :2] * POS_SCALE
            if self.residual:
                mu = mu + rollout[..., :2]
        rho = RHO_LIMIT * torch.tanh(y[..., 4:5])
        traj = torch.cat([mu, y[..., 2:4], rho], dim=-1)  # (B, m, T, 5)
        out = {"traj": traj, "logits": self.logit_head(h).squeeze(-1)}  # logits (B, m)
        if return_attn:
            out["attn"] = maps
        return out
