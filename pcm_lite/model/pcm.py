"""PCM, the Physics-guided Causal Model (paper Fig. 2), with its ablation switches; Wayformer-lite.

The forward pass::

    batch --SceneEmbedding--> Z_X, Z_M                                           (encoder.py)
    Z_M --do(Z_M^-)--> Z_M~                       training only, cfg.use_disentangle (disentangle.py)
    [Z_X; Z_M] --g_theta1--> C          [Z_X; Z_M~] --g_theta1--> C~    same weights (Eq. 5)
    s(t_H) --neural ODE--> S (B, m, 60, 4)                                cfg.use_ode (neural_ode.py)
    (C, S) --f_theta2--> Y = traj, logits       (C~, S) --f_theta2--> Y~ = traj_do, logits_do (decoder.py)

Decisions where the paper is silent:

* **Which branch predicts.** The original branch C -> Y, always. The intervened branch C~ -> Y~ exists only
  to train (its GMM loss and L_do of Eq. 5/7): it is computed when ``self.training and
  cfg.use_disentangle`` (or when forced with ``intervene=True``, e.g. in a notebook), never by default in
  eval mode, so inference costs nothing extra.
* **One pass for both branches.** When both branches are computed, the original and the intervened token
  sets are stacked along the batch (2B) and go through the encoder and decoder together: the same weights by
  construction, and one set of matmuls instead of two. The ODE rollout depends only on s(t_H), so it is
  computed once and shared.
* **Intervention noise** comes from the ``generator`` passed to :meth:`PCM.forward` (reproducible), else
  from torch's global generator.
* **Sizes.** History length and horizon come from the :class:`pcm_lite.config.FeatureConfig` when
  :func:`build_model` gets a full :class:`pcm_lite.config.Config` (default 21 and 60); input channel counts
  from :data:`pcm_lite.data.batch.F_A` / :data:`pcm_lite.data.batch.F_M`. Input normalisation constants are in
  :mod:`pcm_lite.model.encoder` (20 m, 10 m/s, 5 m/s^2, 5 m).
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from pcm_lite.config import Config, ModelConfig
from pcm_lite.data.batch import Batch
from pcm_lite.model import disentangle
from pcm_lite.model.decoder import CausalODEDecoder, kinematic_context
from pcm_lite.model.encoder import PerceiverEncoder, SceneEmbedding


class PCM(nn.Module):
    """The Physics-guided Causal Model: ``PCM(cfg: ModelConfig, history_steps=21, future_steps=60)``.

    ``forward(batch, generator=None, intervene=None, return_attn=False) -> dict``:

    * ``traj`` (B, m, 60, 5) = (mu_x, mu_y, log sigma_x, log sigma_y, rho) in metres, ``logits`` (B, m):
      the original branch C;
    * ``traj_do``, ``logits_do``: the intervened branch C~, when ``intervene`` (default
      ``self.training and cfg.use_disentangle``);
    * ``rollout`` (B, m, 60, 4): the neural-ODE rollouts S, when ``cfg.use_ode``;
    * ``attn`` when ``return_attn``: the original branch's attention weights, a dict of lists
      ``enc_cross`` [(B, H, num_latents, A+P)], ``enc_self`` [(B, H, num_latents, num_latents)],
      ``dec_cross`` [(B, H, m, num_latents)], ``dec_self`` [(B, H, m, m)]; every row sums to 1.

    Ablations: ``use_ode=False`` -> learned queries; ``use_disentangle=False`` -> no intervention (no L_do).
    """

    def __init__(self, cfg: ModelConfig, history_steps: int = 21, future_steps: int = 60):
        super().__init__()
        if isinstance(cfg, Config):
            cfg = cfg.model
        disentangle.num_invariant(cfg.d, cfg.k)  # validates k
        self.cfg = cfg
        self.embed = SceneEmbedding(cfg, history_steps)
        self.encoder = PerceiverEncoder(cfg)
        self.decoder = CausalODEDecoder(cfg, future_steps)

    def _do(self, intervene: bool | None) -> bool:
        return bool(self.training and self.cfg.use_disentangle) if intervene is None else bool(intervene)

    def encode(self, batch: Batch, generator=None, intervene: bool | None = None,
               return_attn: bool = False) -> dict:
        """Embeddings and context(s): dict with ``z_x`` (B, A, d), ``z_m`` (B, P, d), ``agent_valid``,
        ``map_valid``, ``context`` C (B, num_latents, d) and, when intervening, ``z_m_do`` and ``context_do``
        C~; ``attn`` (the original branch's encoder weights) when ``return_attn``.
        """
        z_x, z_m, agent_valid, map_valid = self.embed(batch)
        out = {"z_x": z_x, "z_m": z_m, "agent_valid": agent_valid, "map_valid": map_valid}
        B = z_x.shape[0]
        if self._do(intervene):
            z_m_do = disentangle.intervene(z_m, self.cfg.k, generator)  # Z_M~ = [Z_M^+ | eps]
            ctx, attn = self.encoder(
                torch.cat([z_x, z_x]), torch.cat([z_m, z_m_do]),
                torch.cat([agent_valid, agent_valid]), torch.cat([map_valid, map_valid]), return_attn,
            )  # (2B, num_latents, d): original then intervened
            out.update(z_m_do=z_m_do, context=ctx[:B], context_do=ctx[B:])
        else:
            ctx, attn = self.encoder(z_x, z_m, agent_valid, map_valid, return_attn)
            out["context"] = ctx
        if return_attn:
            out["attn"] = {k: [a[:B] for a in v] for k, v in attn.items()}
        return out

    def rollout(self, batch: Batch) -> torch.Tensor | None:
        """The neural-ODE rollouts S ``(B, m, T, 4)`` from s(t_H) (and, with ``cfg.ode_context =
        "kinematic"``, the measured yaw rate and acceleration); None without ``cfg.use_ode``."""
        if not self.cfg.use_ode:
            return None
        kin = None
        if self.decoder.ode_context_dim:
            kin = kinematic_context(batch.agents, batch.agents_mask)  # (B, 2)
        return self.decoder.rollout(batch.state0, kin)

    def forward(self, batch: Batch, generator=None, intervene: bool | None = None,
                return_attn: bool = False) -> dict:
        """Predict m modes for every sample; see the class docstring."""
        enc = self.encode(batch, generator, intervene, return_attn)
        ctx = enc["context"]
        B = ctx.shape[0]
        do = "context_do" in enc
        if do:
            ctx = torch.cat([ctx, enc["context_do"]])  # (2B, num_latents, d)
        rollout = self.rollout(batch)  # (B, m, 60, 4) or None, shared by both branches
        rollout_in = torch.cat([rollout, rollout]) if do and rollout is not None else rollout
        dec = self.decoder(ctx, rollout_in, return_attn)
        out = {"traj": dec["traj"][:B], "logits": dec["logits"][:B]}
        if do:
            out["traj_do"], out["logits_do"] = dec["traj"][B:], dec["logits"][B:]
        if rollout is not None:
            out["rollout"] = rollout
        if return_attn:
            out["attn"] = {
                "enc_cross": enc["attn"]["cross"], "enc_self": enc["attn"]["self"],
                "dec_cross": [a[:B] for a in dec["attn"]["cross"]],
                "dec_self": [a[:B] for a in dec["attn"]["self"]],
            }
        return out


def _model_cfg(cfg: Config | ModelConfig) -> tuple[ModelConfig, int, int]:
    if isinstance(cfg, Config):
        return cfg.model, cfg.features.history_steps, cfg.features.future_steps
    if isinstance(cfg, ModelConfig):
        return cfg, 21, 60
    raise TypeError(f"expected a pcm_lite.config.Config or ModelConfig, got {type(cfg).__name__}")


#: The one registry of model variants: name -> ModelConfig switches. ``build_model``, ``resolve_config``, the
#: CLI's ``--model`` and the experiments all read it.
MODEL_VARIANTS: dict[str, dict] = {
    "pcm": {},
    "wayformer": {"use_ode": False, "use_disentangle": False},
    "pcm_no_ode": {"use_ode": False},
    "pcm_no_dis": {"use_disentangle": False},
    "pcm_direct": {"ode_residual": False},  # ODE queries, mu predicted directly (the paper's literal head)
}
#: other spellings accepted wherever a variant name is
MODEL_ALIASES: dict[str, str] = {"wayformer_lite": "wayformer"}


def variant_name(name: str) -> str:
    """The registry name of ``name`` (an alias resolved); a ValueError listing the valid names otherwise."""
    key = MODEL_ALIASES.get(name, name)
    if key not in MODEL_VARIANTS:
        raise ValueError(f"unknown model name {name!r}; choose one of "
                         f"{sorted(MODEL_VARIANTS) + sorted(MODEL_ALIASES)}")
    return key


def resolve_config(cfg: Config, model_name: str = "pcm") -> Config:
    """Return ``cfg`` with the switches of variant ``model_name`` applied.

    Checkpoints store this resolved config, so :func:`build` rebuilds any variant from it without its name.
    """
    switches = MODEL_VARIANTS[variant_name(model_name)]
    return cfg.replace(**switches) if switches else cfg


def build_model(name: str, cfg: Config | ModelConfig) -> PCM:
    """Build variant ``name`` of :data:`MODEL_VARIANTS` from a :class:`Config` or :class:`ModelConfig`.

    With a full Config the history and horizon come from its features; the variant's switches override the
    config's.
    """
    mcfg, t_h, t = _model_cfg(cfg)
    return PCM(dataclasses.replace(mcfg, **MODEL_VARIANTS[variant_name(name)]), t_h, t)


def build(cfg: Config | ModelConfig) -> PCM:
    """Build the network that ``cfg`` describes as it stands (its use_ode / use_disentangle switches)."""
    return build_model("pcm", cfg)


def wayformer_lite(cfg: Config | ModelConfig) -> PCM:
    """Wayformer-lite, the data-driven baseline: PCM without the ODE queries and without the intervention."""
    return build_model("wayformer", cfg)


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
