"""Tests of the objective: GMM NLL against torch.distributions, winner selection, L_do, Eq. (7)."""

import math

import pytest
import torch
import torch.nn.functional as F
from torch.distributions import MultivariateNormal

from pcm_lite.model.losses import LOG_2PI, gmm_loss, intervention_loss, pcm_loss, winner_mode


def mvn_nll(params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """-log N(target; mu, Sigma) per step, by hand with MultivariateNormal. params (T, 5), target (T, 2)."""
    s1, s2, rho = params[:, 2].exp(), params[:, 3].exp(), params[:, 4]
    cov = torch.stack([torch.stack([s1**2, rho * s1 * s2], -1), torch.stack([rho * s1 * s2, s2**2], -1)], -2)
    return -MultivariateNormal(params[:, :2], covariance_matrix=cov).log_prob(target)


def test_single_component_nll_equals_the_closed_form_bivariate_gaussian():
    g = torch.Generator().manual_seed(0)
    T = 7
    params = torch.zeros(1, 1, T, 5, dtype=torch.float64)
    params[..., :2] = torch.randn(1, 1, T, 2, generator=g, dtype=torch.float64)
    params[..., 2:4] = 0.8 * torch.randn(1, 1, T, 2, generator=g, dtype=torch.float64)  # inside the clip
    params[..., 4] = 0.4 * torch.rand(1, 1, T, generator=g, dtype=torch.float64) - 0.2
    target = torch.randn(1, T, 2, generator=g, dtype=torch.float64)
    mask = torch.ones(1, T, dtype=torch.bool)
    loss, parts = gmm_loss(params, torch.zeros(1, 1, dtype=torch.float64), target, mask)
    want = mvn_nll(params[0, 0], target[0]).sum() - T * LOG_2PI  # UniTraj drops log(2 pi) per step
    assert torch.allclose(parts["nll"], want, rtol=1e-10)
    assert abs(float(parts["ce"])) < 1e-12  # one mode: cross-entropy 0
    assert torch.allclose(loss, want)


def test_nll_is_summed_over_valid_steps_only():
    params = torch.zeros(1, 1, 4, 5)
    target = torch.ones(1, 4, 2)
    full, _ = gmm_loss(params, torch.zeros(1, 1), target, torch.ones(1, 4, dtype=torch.bool))
    half, _ = gmm_loss(params, torch.zeros(1, 1), target, torch.tensor([[True, True, False, False]]))
    assert float(full) == pytest.approx(2 * float(half))  # per step 0.5 * (1 + 1) = 1
    assert float(full) == pytest.approx(4.0)


def test_log_sigma_and_rho_are_clipped_like_unitraj():
    target = torch.tensor([[[0.5, -0.3]]])
    mask = torch.ones(1, 1, dtype=torch.bool)
    p = torch.tensor([[[[0.0, 0.0, 9.0, -7.0, 0.9]]]], requires_grad=True)
    clipped = torch.tensor([[[[0.0, 0.0, 5.0, -1.609, 0.5]]]])
    a, _ = gmm_loss(p, torch.zeros(1, 1), target, mask)
    b, _ = gmm_loss(clipped, torch.zeros(1, 1), target, mask)
    assert torch.allclose(a, b)
    a.backward()
    assert torch.all(p.grad[..., 2:] == 0) and torch.any(p.grad[..., :2] != 0)


def test_winner_ignores_invalid_steps_and_ce_uses_it_as_label():
    T = 5
    target = torch.zeros(1, T, 2)
    target[0, 3:] = 100.0  # garbage where the mask is False
    mask = torch.tensor([[True, True, True, False, False]])
    traj = torch.zeros(1, 2, T, 5)
    traj[0, 0, :, 0] = 0.1  # close on the valid steps
    traj[0, 1, :3, 0] = 1.0  # further on the valid steps ...
    traj[0, 1, 3:, :2] = 100.0  # ... but exact on the invalid ones
    assert int(winner_mode(traj, target, mask)) == 0
    logits = torch.tensor([[0.3, 1.2]])
    _, parts = gmm_loss(traj, logits, target, mask)
    assert int(parts["winner"]) == 0
    assert torch.allclose(parts["ce"], F.cross_entropy(logits, torch.tensor([0])))
    # NaN in the target at invalid steps changes nothing
    target_nan = target.clone()
    target_nan[0, 3:] = float("nan")
    l1, _ = gmm_loss(traj, logits, target, mask)
    l2, _ = gmm_loss(traj, logits, target_nan, mask)
    assert torch.isfinite(l2) and torch.allclose(l1, l2)


def test_samples_without_valid_steps_are_left_out_of_the_mean():
    g = torch.Generator().manual_seed(1)
    traj = torch.randn(2, 3, 6, 5, generator=g) * 0.3
    logits = torch.randn(2, 3, generator=g)
    target = torch.randn(2, 6, 2, generator=g)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1] = False
    both, parts = gmm_loss(traj, logits, target, mask)
    first, _ = gmm_loss(traj[:1], logits[:1], target[:1], mask[:1])
    assert torch.allclose(both, first) and int(parts["n"]) == 1
    empty, _ = gmm_loss(traj[1:], logits[1:], target[1:], mask[1:])
    assert float(empty) == 0.0


def test_batch_loss_is_the_mean_over_samples():
    g = torch.Generator().manual_seed(2)
    traj = torch.randn(3, 2, 4, 5, generator=g) * 0.5
    logits = torch.randn(3, 2, generator=g)
    target = torch.randn(3, 4, 2, generator=g)
    mask = torch.rand(3, 4, generator=g) > 0.3
    mask[:, 0] = True
    total, _ = gmm_loss(traj, logits, target, mask)
    each = [gmm_loss(traj[i:i + 1], logits[i:i + 1], target[i:i + 1], mask[i:i + 1])[0] for i in range(3)]
    assert torch.allclose(total, torch.stack(each).mean())


def test_intervention_loss_by_hand():
    traj = torch.zeros(1, 2, 3, 5)
    traj_do = torch.zeros(1, 2, 3, 5)
    traj_do[0, 0, 0, :2] = torch.tensor([3.0, 4.0])  # squared distance 25 at a valid step
    traj_do[0, 1, 2, :2] = 10.0  # at an invalid step: ignored
    traj_do[..., 2:] = 7.0  # sigma / rho do not count
    mask = torch.tensor([[True, True, False]])
    got = intervention_loss(traj, traj_do, mask, reduction="mean")
    assert float(got) == pytest.approx(25.0 / (2 * 2))  # Eq. 5: mean over 2 modes x 2 valid steps
    summed = intervention_loss(traj, traj_do, mask)  # default: summed over the steps, mean over modes
    assert float(summed) == pytest.approx(25.0 / 2)
    with pytest.raises(ValueError, match="reduction"):
        intervention_loss(traj, traj_do, mask, reduction="max")
    assert float(intervention_loss(traj, traj, mask)) == 0.0
    a = traj.clone().requires_grad_()
    b = traj_do.clone().requires_grad_()
    intervention_loss(a, b, mask).backward()
    assert a.grad.abs().sum() > 0 and b.grad.abs().sum() > 0  # both branches are pulled together
    with pytest.raises(ValueError, match="traj_do"):
        intervention_loss(traj, traj_do[:, :1], mask)


def test_pcm_loss_is_eq7():
    g = torch.Generator().manual_seed(3)
    B, m, T = 2, 3, 5
    batch = {"target": torch.randn(B, T, 2, generator=g), "target_mask": torch.ones(B, T, dtype=torch.bool)}
    out = {"traj": torch.randn(B, m, T, 5, generator=g) * 0.3, "logits": torch.randn(B, m, generator=g)}
    loss0, log0 = pcm_loss(out, batch, lambda_do=1.0)
    gmm, parts = gmm_loss(out["traj"], out["logits"], batch["target"], batch["target_mask"])
    assert torch.allclose(loss0, gmm)
    assert set(log0) == {"loss", "gmm", "gmm_do", "l_do", "nll", "ce"}
    assert log0["gmm_do"] == 0.0 and log0["l_do"] == 0.0
    assert log0["nll"] + log0["ce"] == pytest.approx(log0["gmm"], rel=1e-6)
    out["traj_do"] = out["traj"] + 0.5
    out["logits_do"] = torch.randn(B, m, generator=g)
    loss1, log1 = pcm_loss(out, batch, lambda_do=1.0)
    loss2, log2 = pcm_loss(out, batch, lambda_do=3.0)
    gmm_do, _ = gmm_loss(out["traj_do"], out["logits_do"], batch["target"], batch["target_mask"])
    l_do = intervention_loss(out["traj"], out["traj_do"], batch["target_mask"])
    assert float(l_do) == pytest.approx(0.5 * T)  # (0.5^2 + 0.5^2) per step, summed over the T steps
    assert torch.allclose(loss1, gmm + gmm_do + l_do)
    assert float(loss2 - loss1) == pytest.approx(2 * float(l_do), rel=1e-5)
    assert log1["loss"] == pytest.approx(float(loss1)) and log1["l_do"] == pytest.approx(0.5 * T)
    _, log_mean = pcm_loss(out, batch, lambda_do=1.0, do_reduction="mean")  # Eq. 5 as printed
    assert log_mean["l_do"] == pytest.approx(0.5)
    assert all(isinstance(v, float) and math.isfinite(v) for v in log1.values())


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="target"):
        gmm_loss(torch.zeros(2, 3, 5, 5), torch.zeros(2, 3), torch.zeros(2, 4, 2), torch.ones(2, 5))
    with pytest.raises(ValueError, match="logits"):
        gmm_loss(torch.zeros(2, 3, 5, 5), torch.zeros(2, 2), torch.zeros(2, 5, 2), torch.ones(2, 5))
