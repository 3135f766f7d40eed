"""The objective (paper Eq. 5-7): GMM loss of each branch plus the intervention loss L_do.

``gmm_loss`` follows UniTraj's Wayformer criterion (``nll_loss_gmm_direct``, itself MTR's):

* **winner mode** ``i_hat`` = argmin over modes of the displacement ``||mu_i(t) - y(t)||`` summed over the
  valid future steps (invalid steps count 0);
* **regression** = bivariate-Gaussian negative log-likelihood of the winner mode, with
  ``log sigma`` clipped to [-1.609, 5] (sigma in [0.2 m, 148 m]) and ``rho`` to [-0.5, 0.5], **summed** over
  the valid steps of a sample (not divided by their number -- as UniTraj does). Like UniTraj we drop the
  constant ``log(2 pi)`` per step, so ``nll = -log N(y; mu, Sigma) - n_valid * log(2 pi)``;
* **classification** = cross-entropy of the raw ``logits`` with the winner as label;
* the loss is the mean over samples of ``nll + ce``. A sample without any valid future step carries no
  information and is left out of the mean (UniTraj never sees one; with all samples empty the loss is 0).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

LOG_STD_RANGE = (-1.609, 5.0)  #: clip of log sigma_x, log sigma_y (UniTraj / MTR)
RHO_LIMIT = 0.5  #: clip of the correlation rho (UniTraj / MTR)
LOG_2PI = math.log(2 * math.pi)


def _check(traj: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor, name: str) -> None:
    if traj.dim() != 4 or traj.shape[-1] < 2:
        raise ValueError(f"{name}: traj must be (B, m, T, 5); got {tuple(traj.shape)}")
    B, _, T, _ = traj.shape
    if target.shape != (B, T, 2):
        raise ValueError(f"{name}: target must be (B, T, 2) = ({B}, {T}, 2); got {tuple(target.shape)}")
    if target_mask.shape != (B, T):
        raise ValueError(f"{name}: target_mask must be (B, T) = ({B}, {T}); got {tuple(target_mask.shape)}")


@torch.no_grad()
def winner_mode(traj: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor) -> torch.Tensor:
    """Index ``(B,)`` of the mode closest to the ground truth: summed displacement over the valid steps.
    """
    mask = target_mask.bool()
    dist = (traj[..., :2] - target[:, None]).norm(dim=-1)  # (B, m, T)
    dist = torch.where(mask[:, None], dist, torch.zeros_like(dist))  # invalid steps count 0 (even if NaN)
    return dist.sum(-1).argmin(dim=-1)  # (B,)


def bivariate_nll(params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-step NLL (without log 2 pi) of ``target (..., 2)`` under ``params (..., 5)`` = mu_x, mu_y,
    log sigma_x, log sigma_y, rho -- with UniTraj's clipping. Returns ``(...)``.
    """
    dx = target[..., 0] - params[..., 0]
    dy = target[..., 1] - params[..., 1]
    log_s1 = params[..., 2].clamp(*LOG_STD_RANGE)
    log_s2 = params[..., 3].clamp(*LOG_STD_RANGE)
    rho = params[..., 4].clamp(-RHO_LIMIT, RHO_LIMIT)
    s1, s2 = log_s1.exp(), log_s2.exp()
    one_m_rho2 = 1 - rho**2
    log_coef = log_s1 + log_s2 + 0.5 * torch.log(one_m_rho2)
    quad = 0.5 / one_m_rho2 * ((dx / s1) ** 2 + (dy / s2) ** 2 - 2 * rho * dx * dy / (s1 * s2))
    return log_coef + quad


def gmm_loss(
    traj: torch.Tensor, logits: torch.Tensor, target: torch.Tensor, target_mask: torch.Tensor
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """L_GMM (Eq. 6) with UniTraj's details (module docstring).

    Args:
        traj: ``(B, m, T, 5)`` mu_x, mu_y, log sigma_x, log sigma_y, rho.
        logits: ``(B, m)`` raw mode scores.
        target: ``(B, T, 2)`` ground-truth positions; target_mask: ``(B, T)`` bool, valid steps.

    Returns:
        ``(loss, parts)`` with a scalar loss and ``parts`` = ``{'nll', 'ce'}`` (scalar tensors, means over the
        samples used), ``'winner'`` ``(B,)`` and ``'n'`` (number of samples used).
    """
    _check(traj, target, target_mask, "gmm_loss")
    if traj.shape[-1] != 5:
        raise ValueError(f"gmm_loss: traj needs 5 channels (mu, log sigma, rho); got {traj.shape[-1]}")
    if logits.shape != traj.shape[:2]:
        raise ValueError(
            f"gmm_loss: logits must be (B, m) = {tuple(traj.shape[:2])}; got {tuple(logits.shape)}"
        )
    mask = target_mask.bool()
    B = traj.shape[0]
    winner = winner_mode(traj, target, mask)  # (B,)
    best = traj[torch.arange(B, device=traj.device), winner]  # (B, T, 5)
    safe_target = torch.where(mask[..., None], target, best[..., :2].detach())  # no NaN from invalid steps
    nll_t = bivariate_nll(best, safe_target)  # (B, T)
    nll = torch.where(mask, nll_t, torch.zeros_like(nll_t)).sum(-1)  # (B,) summed over valid steps
    ce = F.cross_entropy(logits, winner, reduction="none")  # (B,)
    used = mask.any(-1).to(traj.dtype)  # (B,) samples with at least one valid future step
    n = used.sum()
    denom = n.clamp(min=1.0)
    nll_mean = (nll * used).sum() / denom
    ce_mean = (ce * used).sum() / denom
    return nll_mean + ce_mean, {"nll": nll_mean, "ce": ce_mean, "winner": winner, "n": n}


def intervention_loss(traj: torch.Tensor, traj_do: torch.Tensor, target_mask: torch.Tensor,
                      reduction: str = "sum") -> torch.Tensor:
    """L_do (Eq. 5): squared distance between the predicted means of the two branches, ``||.||^2`` the
    squared 2-D distance of mu = (mu_x, mu_y). Gradients reach both branches.

    ``reduction="mean"``: Eq. 5 as printed, ``(1/T) sum_j ||f(C)_j - f(C~)_j||^2``, averaged over the valid
    steps. ``"sum"`` (default): summed over the valid steps of a sample, the reduction of the GMM NLL that
    L_do is added to in Eq. 7 (summed over the steps, as UniTraj does): both terms are then per-sample sums
    over the horizon, and the NLL of a unit Gaussian is half of this L_do. Either way averaged over the m
    modes and the samples (the value does not grow with B or m).
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"intervention_loss: reduction must be 'sum' or 'mean', got {reduction!r}")
    if traj.shape[:3] != traj_do.shape[:3]:
        raise ValueError(
            f"intervention_loss: traj {tuple(traj.shape)} and traj_do {tuple(traj_do.shape)} "
            "differ in (B, m, T)"
        )
    B, m, T = traj.shape[:3]
    if target_mask.shape != (B, T):
        raise ValueError(
            f"intervention_loss: target_mask must be (B, T) = ({B}, {T}); got {tuple(target_mask.shape)}"
        )
    w = target_mask.to(traj.dtype)[:, None, :]  # (B, 1, T)
    sq = ((traj[..., :2] - traj_do[..., :2]) ** 2).sum(-1)  # (B, m, T)
    sq = torch.where(w > 0, sq, torch.zeros_like(sq))
    if reduction == "mean":
        return (sq * w).sum() / (w.sum() * m).clamp(min=1.0)
    used = (target_mask.sum(-1) > 0).to(traj.dtype).sum()  # samples with a valid step
    return (sq * w).sum() / (used * m).clamp(min=1.0)


def _field(batch, name: str):
    if isinstance(batch, dict):
        return batch[name]
    return getattr(batch, name)


def pcm_loss(out: dict, batch, lambda_do: float,
             do_reduction: str = "sum") -> tuple[torch.Tensor, dict[str, float]]:
    """The overall objective, Eq. (7): ``GMM(Y) + GMM(Y~) + lambda * L_do(Y, Y~)``.

    ``out`` is the model output (``'traj'``, ``'logits'``; and ``'traj_do'`` / ``'logits_do'`` from the
    intervened branch during training). Without ``'traj_do'`` (Wayformer-lite, eval mode) the loss is
    ``GMM(Y)`` alone and ``gmm_do`` / ``l_do`` are logged as 0. Without ``'logits_do'`` the intervened branch
    is scored with ``'logits'``. ``batch`` is a :class:`pcm_lite.data.batch.Batch` (or a dict with ``target``,
    ``target_mask``).

    Returns ``(loss, log)`` with ``log`` = floats ``loss, gmm, gmm_do, l_do, nll, ce`` (nll / ce of the
    original branch).
    """
    target, target_mask = _field(batch, "target"), _field(batch, "target_mask")
    gmm, parts = gmm_loss(out["traj"], out["logits"], target, target_mask)
    loss = gmm
    gmm_do_v, l_do_v = 0.0, 0.0
    if "traj_do" in out:
        gmm_do, _ = gmm_loss(out["traj_do"], out.get("logits_do", out["logits"]), target, target_mask)
        l_do = intervention_loss(out["traj"], out["traj_do"], target_mask, do_reduction)
        loss = gmm + gmm_do + lambda_do * l_do
        gmm_do_v, l_do_v = float(gmm_do.detach()), float(l_do.detach())
    log = {
        "loss": float(loss.detach()),
        "gmm": float(gmm.detach()),
        "gmm_do": gmm_do_v,
        "l_do": l_do_v,
        "nll": float(parts["nll"].detach()),
        "ce": float(parts["ce"].detach()),
    }
    return loss, log
