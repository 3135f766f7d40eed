"""Probes of a trained PCM: what its physics predicts alone, and which half of Z_M its predictions use.

* :class:`RolloutOnly` -- a predictor whose modes are the neural-ODE rollouts S_j themselves (the decoder's
  correction switched off), scored with the model's own mode probabilities: the physics part of the
  prediction, measured like any other row of a table.
* :func:`latent_sensitivity` -- how far the predicted means move (m^2, per step, averaged over modes and
  samples) when Z_M^- is redrawn from N(0, I), as do(Z_M^-) does, against when Z_M^+ is redrawn instead.
  A model trained with the intervention should move little under the first and much under the second; a
  model that ignores both halves of the map does neither.
* :func:`without_marking`, :func:`marking_reliance` -- the spurious-feature test's counterfactual: the same
  batch with the datasets' marking (``speed_bump`` polylines) masked out, and how far predictions move.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from pcm_lite.data.batch import MAP_FEATURES
from pcm_lite.evaluation.metrics import compute_metrics
from pcm_lite.model import disentangle


class RolloutOnly(nn.Module):
    """``RolloutOnly(model)``: the modes of a PCM with ``use_ode`` are its rollouts ``S (B, m, T, 4)``.

    ``forward(batch) -> {'traj': (B, m, T, 5), 'logits': (B, m)}``: mu = the rollout's positions, the
    uncertainty channels and the logits those of the full model (they do not move the paths).
    """

    def __init__(self, model: nn.Module):
        super().__init__()
        if not getattr(getattr(model, "cfg", None), "use_ode", False):
            raise ValueError("RolloutOnly needs a model with a neural ODE (ModelConfig.use_ode=True)")
        self.model = model

    def forward(self, batch) -> dict:
        """Predict with the model, then replace each mode's mean by its rollout."""
        out = self.model(batch)
        traj = torch.cat([out["rollout"][..., :2], out["traj"][..., 2:]], dim=-1)  # (B, m, T, 5)
        return {"traj": traj, "logits": out["logits"]}


def _decode(model: nn.Module, z_m: torch.Tensor, enc: tuple, rollout: torch.Tensor | None) -> torch.Tensor:
    """Predicted means (B, m, T, 2) with the map embedding replaced by ``z_m`` (B, P, d)."""
    z_x, _, agent_valid, map_valid = enc
    ctx, _ = model.encoder(z_x, z_m, agent_valid, map_valid, False)  # (B, num_latents, d)
    return model.decoder(ctx, rollout)["traj"][..., :2]


@torch.no_grad()
def latent_sensitivity(model: nn.Module, loader, draws: int = 2, seed: int = 0) -> dict[str, float]:
    """``{'z_minus': m^2, 'z_plus': m^2, 'n': samples}``: mean squared displacement of the predicted means
    when Z_M^- (resp. Z_M^+) is replaced by N(0, I) draws, over ``draws`` draws per batch of ``loader``.

    Uses the model's own ``k`` for the split; the model's train/eval mode is restored afterwards.
    """
    was = model.training
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    tot = {"z_minus": 0.0, "z_plus": 0.0}
    n = 0
    try:
        for batch in loader:
            enc = model.embed(batch)
            z_m = enc[1]  # (B, P, d)
            n_plus = disentangle.num_invariant(z_m.shape[-1], model.cfg.k)
            rollout = model.rollout(batch)  # (B, m, T, 4): independent of Z_M, computed once per batch
            base = _decode(model, z_m, enc, rollout)  # (B, m, T, 2)
            valid = batch.target_mask.bool()[:, None, :]  # (B, 1, T)
            w = valid.expand(-1, base.shape[1], -1).float()
            for _ in range(draws):
                for key, sl in (("z_minus", slice(n_plus, None)), ("z_plus", slice(0, n_plus))):
                    z = z_m.clone()
                    z[..., sl] = torch.randn(z[..., sl].shape, generator=gen)
                    moved = ((_decode(model, z, enc, rollout) - base) ** 2).sum(-1)  # (B, m, T)
                    per = (moved * w).sum((-1, -2)) / w.sum((-1, -2)).clamp(min=1)  # (B,)
                    tot[key] += float(per.sum()) / draws
            n += len(batch)
    finally:
        model.train(was)
    return {"z_minus": tot["z_minus"] / max(n, 1), "z_plus": tot["z_plus"] / max(n, 1), "n": n}


def marking_polylines(batch) -> torch.Tensor:
    """``(B, P)`` bool: the polylines of ``batch.map`` of type ``speed_bump`` (the datasets' marking)."""
    ch = MAP_FEATURES.index("is_speed_bump")
    return (batch.map[..., 0, ch] > 0.5) & batch.map_mask.any(-1)


def without_marking(batch):
    """The counterfactual twin of ``batch``: the same samples with every marking polyline masked out.

    The rest of the scene is untouched, so a prediction that moves between the two reads the marking.
    """
    drop = marking_polylines(batch)  # (B, P)
    return dataclasses.replace(batch, map_mask=batch.map_mask & ~drop[..., None])


@torch.no_grad()
def marking_reliance(predictor, loader) -> dict[str, float]:
    """How much ``predictor`` reads the marking, on the samples of ``loader`` whose map holds one.

    Returns ``{'n': samples with a marking, 'shift': mean over those samples and modes of the per-step
    squared displacement (m^2) between the predictions with and without the marking, 'minFDE6',
    'minFDE6_without': the error with and without it}``.
    """
    was = getattr(predictor, "training", False)
    if hasattr(predictor, "eval"):
        predictor.eval()
    n, shift, fde, fde_wo = 0, 0.0, 0.0, 0.0
    try:
        for batch in loader:
            has = marking_polylines(batch).any(-1)  # (B,)
            if not bool(has.any()):
                continue
            a, b = predictor(batch), predictor(without_marking(batch))
            w = batch.target_mask.float()[:, None, :]  # (B, 1, T)
            d2 = ((a["traj"][..., :2] - b["traj"][..., :2]) ** 2).sum(-1)  # (B, m, T)
            per = (d2 * w).sum((-1, -2)) / (w.sum(-1) * d2.shape[1]).squeeze(-1).clamp(min=1)  # (B,)
            ma = compute_metrics(a["traj"], a["logits"], batch.target, batch.target_mask)["minFDE6"]
            mb = compute_metrics(b["traj"], b["logits"], batch.target, batch.target_mask)["minFDE6"]
            ok = has & torch.isfinite(ma) & torch.isfinite(mb)
            n += int(ok.sum())
            shift += float(per[ok].sum())
            fde += float(ma[ok].sum())
            fde_wo += float(mb[ok].sum())
    finally:
        if was and hasattr(predictor, "train"):
            predictor.train()
    k = max(n, 1)
    return {"n": n, "shift": shift / k, "minFDE6": fde / k, "minFDE6_without": fde_wo / k}
