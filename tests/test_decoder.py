"""Tests of pcm_lite.model.decoder: rollout queries, causal attention layers, the residual GMM head."""

import dataclasses

import pytest
import torch

from pcm_lite.config import lite
from pcm_lite.model.decoder import (
    CausalODEDecoder,
    RolloutQuery,
    SplineResidualHead,
    bspline_basis,
    rollout_features,
)
from pcm_lite.model.losses import RHO_LIMIT


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)
    torch.manual_seed(0)


def _ctx(B=2):
    cfg = lite().model
    return cfg, torch.randn(B, cfg.num_latents, cfg.d, generator=torch.Generator().manual_seed(0))


def _state0(B=2):
    return torch.tensor([[0.0, 0.0, 0.0, 8.0], [0.0, 0.0, 0.0, 2.0]])[:B]


def test_rollout_features_normalise():
    r = torch.tensor([[20.0, -40.0, 0.0, 10.0]])
    assert torch.allclose(rollout_features(r), torch.tensor([[1.0, -2.0, 0.0, 1.0, 1.0]]))


def test_query_has_per_mode_embedding():
    q = RolloutQuery(16, 6)
    same = torch.zeros(1, 6, 60, 4)  # identical rollouts for all modes
    out = q(same)
    assert out.shape == (1, 6, 16)
    assert not torch.allclose(out[0, 0], out[0, 1])
    with pytest.raises(ValueError, match="rollout"):
        q(torch.zeros(1, 6, 30, 4))


@pytest.mark.parametrize("residual,basis", [(True, "control"), (True, "frenet"), (True, "bspline"),
                                            (True, "per_step"), (False, "bspline")])
def test_shapes_attention_and_residual_prior(residual, basis):
    cfg, C = _ctx()
    dec = CausalODEDecoder(dataclasses.replace(cfg, ode_residual=residual, residual_basis=basis)).eval()
    with torch.no_grad():
        S = dec.rollout(_state0())
        out = dec(C, S, return_attn=True)
    m, H = cfg.num_modes, cfg.num_heads
    assert S.shape == (2, m, 60, 4)
    assert out["traj"].shape == (2, m, 60, 5) and out["logits"].shape == (2, m)
    assert out["traj"][..., 4].abs().max() <= RHO_LIMIT
    assert len(out["attn"]["cross"]) == cfg.dec_layers
    for a in out["attn"]["cross"]:
        assert a.shape == (2, H, m, cfg.num_latents)
        assert torch.allclose(a.sum(-1), torch.ones(2, H, m), atol=1e-5)
    for a in out["attn"]["self"]:
        assert a.shape == (2, H, m, m) and torch.allclose(a.sum(-1), torch.ones(2, H, m), atol=1e-5)
    dist = (out["traj"][..., :2] - S[..., :2]).abs().max()
    if residual:  # untrained residual decoder = the physics rollout exactly
        assert dist < 1e-5
    else:
        assert dist > 1.0


def test_learned_queries_without_ode():
    cfg, C = _ctx()
    dec = CausalODEDecoder(dataclasses.replace(cfg, use_ode=False))
    assert dec.ode is None
    out = dec(C)
    assert out["traj"].shape == (2, cfg.num_modes, 60, 5)
    assert not torch.allclose(out["traj"][:, 0], out["traj"][:, 1])  # modes differ
    # mu starts at zero for every step: no random per-step offsets (they made zig-zag trajectories)
    assert torch.equal(out["traj"][..., :2], torch.zeros_like(out["traj"][..., :2]))
    with pytest.raises(RuntimeError, match="use_ode=False"):
        dec.rollout(_state0())


def test_ode_decoder_needs_rollout_and_backprops_into_ode():
    cfg, C = _ctx()
    dec = CausalODEDecoder(cfg)
    with pytest.raises(ValueError, match="rollout"):
        dec(C)
    out = dec(C.requires_grad_(True), dec.rollout(_state0()))
    (out["traj"].square().mean() + out["logits"].square().mean()).backward()
    assert C.grad is not None and C.grad.abs().sum() > 0
    ode_grad = sum(float(p.grad.abs().sum()) for p in dec.ode.parameters())
    assert ode_grad > 0
    for name, p in dec.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def _circling_history(omega: float, accel: float, v_end: float = 8.0, H: int = 21, A: int = 3):
    """Agents (1, A, H, F_A) whose target turns at ``omega`` rad/s and speeds up at ``accel`` m/s^2."""
    from pcm_lite.data.batch import AGENT_FEATURES, F_A

    ch = {n: i for i, n in enumerate(AGENT_FEATURES)}
    t = torch.arange(-(H - 1), 1, dtype=torch.float32) * 0.1  # (H,) seconds, 0 at t_H
    theta = omega * t  # heading 0 at t_H: the target's own frame
    agents = torch.zeros(1, A, H, F_A)
    a = agents[0, 0]
    a[:, ch["time"]] = t
    a[:, ch["sin_theta"]], a[:, ch["cos_theta"]] = torch.sin(theta), torch.cos(theta)
    a[:, ch["ax"]], a[:, ch["ay"]] = accel * torch.cos(theta), accel * torch.sin(theta)
    a[:, ch["vx"]] = v_end + accel * t
    mask = torch.zeros(1, A, H, dtype=torch.bool)
    mask[0, 0] = True
    return agents, mask


@pytest.mark.parametrize("omega,accel", [(0.3, 1.5), (-0.2, -2.0), (0.0, 0.0)])
def test_kinematic_context_measures_yaw_rate_and_acceleration(omega, accel):
    from pcm_lite.model.decoder import ACCEL_SCALE, YAW_RATE_SCALE, kinematic_context

    agents, mask = _circling_history(omega, accel)
    ctx = kinematic_context(agents, mask)
    assert ctx.shape == (1, 2)
    assert ctx[0, 0] * YAW_RATE_SCALE == pytest.approx(omega, abs=1e-3)
    assert ctx[0, 1] * ACCEL_SCALE == pytest.approx(accel, abs=1e-3)
    # only the last second counts: an old, different manoeuvre does not leak in
    agents2, mask2 = _circling_history(omega, accel)
    agents2[0, 0, :5, 6] = 50.0  # ax 1.5-2 s before t_H
    assert torch.allclose(kinematic_context(agents2, mask2), ctx, atol=1e-5)
    # an empty history gives zeros, never NaN
    assert torch.equal(kinematic_context(agents, torch.zeros_like(mask)), torch.zeros(1, 2))


def test_kinematic_context_conditions_the_rollout():
    from pcm_lite.model.decoder import kinematic_context

    cfg = dataclasses.replace(lite().model, ode_context="kinematic")
    dec = CausalODEDecoder(cfg)
    with pytest.raises(ValueError, match="kinematic_context"):
        dec.rollout(_state0(1))
    left, right = (kinematic_context(*_circling_history(w, 0.0)) for w in (0.3, -0.3))
    r_left, r_right = dec.rollout(_state0(1), left), dec.rollout(_state0(1), right)
    assert r_left.shape == (1, cfg.num_modes, 60, 4)
    assert (r_left - r_right).abs().max() > 1e-3  # the measured yaw rate reaches the dynamics MLPs
    with pytest.raises(ValueError, match="ode_context"):
        CausalODEDecoder(dataclasses.replace(lite().model, ode_context="map"))
    # the paper's form ignores a context argument it was not built for
    plain = CausalODEDecoder(lite().model)
    assert torch.equal(plain.rollout(_state0(1), left), plain.rollout(_state0(1)))


def test_spline_basis_starts_at_zero_sums_to_one_and_is_smooth():
    T, K = 60, 8
    phi = bspline_basis(T, K)  # (T, K)
    assert phi.shape == (T, K) and (phi >= 0).all()
    # 0 at t_H and leaving it with zero slope: the first steps grow like t^2
    assert phi[0].sum() < 0.03 and phi[1].sum() / phi[0].sum() == pytest.approx(4.0, rel=0.1)
    assert torch.allclose(phi[T // 2 :].sum(-1), torch.ones(T - T // 2), atol=1e-5)  # partition of unity
    assert phi[-1, -1] == pytest.approx(1.0)  # clamped: the last control point is the end point
    d3 = torch.diff(phi, n=3, dim=0).abs().max()
    assert d3 < 0.02  # a unit control point moves the third difference by < 2 %, a per-step offset by 100 %
    with pytest.raises(ValueError, match="residual_basis_size"):
        bspline_basis(T, 1)


def test_the_spline_residual_is_zero_when_untrained_and_smooth_when_trained():
    cfg, C = _ctx()
    assert cfg.residual_basis == "control"  # the default corrects heading and speed (test_drivable_modes)
    cfg = dataclasses.replace(cfg, residual_basis="bspline")
    dec = CausalODEDecoder(cfg).eval()
    assert isinstance(dec.head, SplineResidualHead)
    with torch.no_grad():
        S = dec.rollout(_state0())
        assert torch.equal(dec(C, S)["traj"][..., :2], S[..., :2])  # untrained: exactly the rollout
        torch.nn.init.normal_(dec.head.weight, std=0.05)  # as after training: non-zero control points
        smooth = dec(C, S)["traj"][..., :2] - S[..., :2]  # (B, m, T, 2) the residual, metres
    old = CausalODEDecoder(dataclasses.replace(cfg, residual_basis="per_step")).eval()
    with torch.no_grad():
        torch.nn.init.normal_(old.head.weight, std=0.05)
        wobbly = old(C, S)["traj"][..., :2] - S[..., :2]
    assert smooth.abs().max() > 0.1  # a real correction, metres
    # jerk of the residual per metre of correction: bounded by the basis, far below the per-step head's
    jerk = lambda r: torch.diff(r, n=3, dim=-2).norm(dim=-1).amax(-1) / r.norm(dim=-1).amax(-1)  # noqa: E731
    assert (jerk(smooth) <= 8 * 0.02).all()
    assert float(jerk(smooth).max()) < 0.1 * float(jerk(wobbly).min())
    # zero value and slope at t_H: the offset grows like t^2 over the first steps (a kink would give t)
    first, second = smooth[..., 0, :].norm(dim=-1), smooth[..., 1, :].norm(dim=-1)
    assert (second > 3 * first).all()


def test_direct_heads_stay_per_step_and_bad_values_are_refused():
    cfg, _ = _ctx()
    for over in ({"use_ode": False}, {"ode_residual": False}):
        dec = CausalODEDecoder(dataclasses.replace(cfg, **over))
        assert isinstance(dec.head, torch.nn.Linear) and dec.head.out_features == 60 * 5
    with pytest.raises(ValueError, match="residual_basis"):
        CausalODEDecoder(dataclasses.replace(cfg, residual_basis="dct"))
