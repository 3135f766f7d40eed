"""CV and CTRV are exact on the motions they assume, and speak the model's output format."""

import math

import pytest
import torch

from pcm_lite.baselines import CTRV, ConstantVelocity, estimate_yaw_rate, mode_offsets
from pcm_lite.batch import AGENT_FEATURES, F_A, F_M, Batch
from pcm_lite.metrics import compute_metrics

CH = {n: i for i, n in enumerate(AGENT_FEATURES)}
H, T, DT = 21, 60, 0.1


def arc(v: float, omega: float, t: torch.Tensor, theta0: float = 0.0):
    """Exact pose and velocity along an arc through the origin with heading theta0 at t = 0."""
    th = theta0 + omega * t
    if abs(omega) < 1e-12:
        x, y = v * t * math.cos(theta0), v * t * math.sin(theta0)
    else:
        x = (v / omega) * (torch.sin(th) - math.sin(theta0))
        y = -(v / omega) * (torch.cos(th) - math.cos(theta0))
    return x, y, th


def make_batch(motions, first_valid=0, reverse=False) -> Batch:
    """One sample per (v, omega, theta0): history and future on the exact arc; agent 1 is padding."""
    B = len(motions)
    agents = torch.zeros(B, 2, H, F_A)
    mask = torch.zeros(B, 2, H, dtype=torch.bool)
    target = torch.zeros(B, T, 2)
    t_past = (torch.arange(H) - (H - 1)) * DT
    t_fut = torch.arange(1, T + 1) * DT
    for b, (v, omega, theta0) in enumerate(motions):
        x, y, th = arc(v, omega, t_past, theta0)
        course = th + (math.pi if reverse else 0.0)
        speed = -v if reverse else v  # reversing: moves against its heading
        if reverse:
            x, y, _ = arc(-v, omega, t_past, theta0)
        agents[b, 0, :, CH["x"]], agents[b, 0, :, CH["y"]] = x, y
        agents[b, 0, :, CH["sin_theta"]], agents[b, 0, :, CH["cos_theta"]] = torch.sin(th), torch.cos(th)
        agents[b, 0, :, CH["vx"]] = abs(speed) * torch.cos(course)
        agents[b, 0, :, CH["vy"]] = abs(speed) * torch.sin(course)
        agents[b, 0, :, CH["time"]] = t_past
        mask[b, 0, first_valid:] = True
        fx, fy, _ = arc(speed, omega, t_fut, theta0)
        target[b, :, 0], target[b, :, 1] = fx, fy
    agents = agents * mask[..., None]
    return Batch(
        agents=agents, agents_mask=mask,
        map=torch.zeros(B, 1, 2, F_M), map_mask=torch.zeros(B, 1, 2, dtype=torch.bool),
        state0=torch.zeros(B, 4), target=target, target_mask=torch.ones(B, T, dtype=torch.bool),
        meta=[{}] * B,
    )


def test_cv_is_exact_on_straight_lines():
    batch = make_batch([(10.0, 0.0, 0.0), (4.0, 0.0, 0.7)])
    out = ConstantVelocity()(batch)
    assert out["traj"].shape == (2, 6, T, 5) and out["logits"].shape == (2, 6)
    err = (out["traj"][:, 0, :, :2] - batch.target).norm(dim=-1)
    assert err.max() < 1e-4
    m = compute_metrics(out["traj"], out["logits"], batch.target, batch.target_mask)
    assert m["minADE6"].max() < 1e-4
    # CTRV sees a zero yaw rate and reduces to CV
    ctrv = CTRV()(batch)
    assert torch.allclose(ctrv["traj"][:, 0], out["traj"][:, 0], atol=1e-4)


def test_ctrv_is_exact_on_circles_and_cv_is_not():
    batch = make_batch([(8.0, 0.3, 0.0), (5.0, -0.5, 0.0), (12.0, 0.1, 0.2)])
    om = estimate_yaw_rate(batch.agents[:, 0], batch.agents_mask[:, 0])
    assert torch.allclose(om, torch.tensor([0.3, -0.5, 0.1]), atol=1e-4)
    ctrv = CTRV()(batch)["traj"][:, 0, :, :2]
    assert (ctrv - batch.target).norm(dim=-1).max() < 2e-3
    radius = (ctrv - torch.tensor([0.0, 8.0 / 0.3])).norm(dim=-1)[0]
    assert torch.allclose(radius, torch.full_like(radius, 8.0 / 0.3), rtol=1e-4)  # on the circle
    cv = ConstantVelocity()(batch)["traj"][:, 0, :, :2]
    assert (cv - batch.target).norm(dim=-1)[:, -1].min() > 3.0  # straight line misses the arc


def test_partial_history_and_heading_wrap_and_reversing():
    # only the last 4 history steps valid; heading crosses +-pi; still exact
    batch = make_batch([(6.0, 0.4, math.pi - 0.2)], first_valid=H - 4)
    om = estimate_yaw_rate(batch.agents[:, 0], batch.agents_mask[:, 0])
    assert float(om) == pytest.approx(0.4, abs=1e-4)
    assert (CTRV()(batch)["traj"][:, 0, :, :2] - batch.target).norm(dim=-1).max() < 2e-3
    # reversing on an arc: the course is opposite the heading, the turn rate the same
    rev = make_batch([(3.0, 0.2, 0.0)], reverse=True)
    assert (CTRV()(rev)["traj"][:, 0, :, :2] - rev.target).norm(dim=-1).max() < 2e-3
    # a target with no valid history stands still
    still = make_batch([(6.0, 0.0, 0.0)], first_valid=H)
    assert torch.all(CTRV()(still)["traj"][..., :2] == 0)


def test_modes_spread_deterministically_and_mode_0_is_most_likely():
    assert mode_offsets(6).tolist() == [0.0, -1.0, 1.0, -2.0, 2.0, -3.0]
    batch = make_batch([(10.0, 0.2, 0.0)])
    for model in (ConstantVelocity(), CTRV()):
        assert isinstance(model, torch.nn.Module) and len(list(model.parameters())) == 0
        out = model(batch)
        assert int(out["logits"].argmax(-1)) == 0
        end = out["traj"][0, :, -1, :2]
        assert torch.cdist(end, end)[~torch.eye(6, dtype=torch.bool)].min() > 0.5  # distinct modes
        assert torch.equal(out["traj"], model(batch)["traj"])  # deterministic
        assert torch.all(out["traj"][..., 2:4] == 0.0) and torch.all(out["traj"][..., 4] == 0.0)
    speeds = ConstantVelocity()(batch)["traj"][0, :, -1, 0] / 6.0
    assert torch.allclose(speeds, 10.0 * torch.tensor([1.0, 0.8, 1.2, 0.6, 1.4, 0.4]), rtol=1e-5)
    assert CTRV(num_modes=3)(batch)["traj"].shape == (1, 3, T, 5)
