"""Dataclass configs with two presets: ``lite`` (trains on 2 CPU cores in minutes) and ``paper``.

``paper`` uses the sizes of the paper's Section IV-B: d = 240, 384 polylines x 20 points, 6 ODE MLPs of
hidden 200 (3 layers), a Perceiver encoder with 1 cross- and 2 self-attention layers, 8 decoder layers,
dopri5, k = 0.5, lambda = 1. Where the paper is silent the choice is documented on the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import asdict, dataclass, field


@dataclass
class FeatureConfig:
    """How one agent-centric sample is cut out of a scenario (see :mod:`pcm_lite.data.features`)."""

    history_steps: int = 21  #: T_H + 1 observed steps, including the anchor t_H
    future_steps: int = 60  #: T predicted steps (6 s at 10 Hz)
    max_agents: int = 16  #: A, target included (index 0); nearest neighbours at t_H first
    max_polylines: int = 64  #: P, nearest polylines to the target at t_H
    polyline_points: int = 10  #: L, points per polyline after resampling
    polyline_max_length: float = 20.0  #: metres; longer polylines are split into pieces first
    map_radius: float = 80.0  #: metres around the target within which polylines are considered
    agent_radius: float = 60.0  #: metres around the target within which neighbours are considered
    predict_types: tuple[str, ...] = ("VEHICLE",)  #: agent types that become prediction targets
    min_future_steps: int = 10  #: fewer valid future steps -> target skipped, counted
    #: how targets are chosen in a file without ``tracks_to_predict`` (a file that lists them always uses
    #: them): "benchmark" -- vehicles valid at t_H and at every future step that move >= min_target_motion
    #: metres between t_H and the end of the future (parked cars are no targets, as in the benchmarks);
    #: "all" -- every predict-type track valid at t_H with >= min_future_steps valid future steps
    target_rule: str = "benchmark"
    min_target_motion: float = 2.0  #: metres; the "benchmark" rule's threshold (UniTraj drops < 2 m)
    #: steps between anchors in a long file without ``tracks_to_predict`` (10 = 1 s at 10 Hz): a window at
    #: every anchor t_H = first, first + stride, ... that leaves a full future (a 20 s scene: 12 windows);
    #: 0 = one window per file, at the first anchor. Files with tracks_to_predict keep their one anchor
    anchor_stride: int = 10

    def key(self) -> str:
        """A short stable hash of this config, used to key the preprocessing cache."""
        return config_hash(self)


@dataclass
class ModelConfig:
    """The PCM network (see :mod:`pcm_lite.model.pcm`)."""

    d: int = 64  #: embedding width (paper: 240)
    num_modes: int = 6  #: m, prediction modes = number of ODE MLPs
    num_heads: int = 4  #: attention heads
    ff_mult: int = 2  #: feed-forward width = ff_mult * d
    dropout: float = 0.0
    num_latents: int = 32  #: Perceiver latent array length (the "spatial" size of C)
    enc_cross_layers: int = 1  #: paper: 1 cross-attention layer
    enc_self_layers: int = 2  #: paper: then 2 self-attention layers
    dec_layers: int = 2  #: N causal attention layers (paper: 8)
    ode_hidden: int = 64  #: hidden width of each dynamics MLP (paper: 200)
    ode_layers: int = 3  #: layers of each dynamics MLP (paper: 3)
    ode_method: str = "rk4"  #: torchdiffeq method: "dopri5", "rk4" or "euler"
    ode_rtol: float = 1e-3  #: dopri5 relative tolerance
    ode_atol: float = 1e-4  #: dopri5 absolute tolerance
    #: fixed step (s) for rk4 / euler. 0.5 s (12 RK4 steps, 49 evaluations with the cubic outputs) stays
    #: within ~2 mm of RK4 at 0.1 s (240 evaluations) on trained lite weights; see pcm_lite/neural_ode.py
    ode_step: float = 0.5
    #: fixed-step outputs on the 0.1 s grid between the solver's steps: "cubic" (Hermite through the steps'
    #: states and derivatives, O(step^4)) or "linear" (torchdiffeq's default; first order); see neural_ode.py
    ode_interp: str = "cubic"
    #: fixed-step rk4 / euler / midpoint: "native" (a plain-torch loop with torchdiffeq's update formulas,
    #: ~0.5 ms less per rollout at batch 1) or "torchdiffeq" (odeint); dopri5 and the adjoint: always odeint
    ode_backend: str = "native"
    ode_adjoint: bool = False  #: use torchdiffeq.odeint_adjoint for memory-light gradients
    #: what the dynamics MLPs see besides the state: "none" (the paper's Eq. 2, MLP_i(x, y, theta, v)) or
    #: "kinematic" (an extension: also the target's measured yaw rate and acceleration at t_H, see
    #: pcm_lite.model.decoder.kinematic_context), so that a mode can keep turning the way the car turns now
    ode_context: str = "none"
    max_yaw_rate: float = 1.0  #: rad/s bound on the learned theta-dot (tanh-scaled)
    max_accel: float = 6.0  #: m/s^2 bound on the learned v-dot (tanh-scaled)
    k: float = 0.5  #: fraction of Z_M's dims that are domain-invariant (Z_M^+)
    use_ode: bool = True  #: CausalODE queries; False -> learned queries (Wayformer-style)
    use_disentangle: bool = True  #: intervention do(Z_M^-) + L_do; False -> neither
    ode_residual: bool = True  #: decoder predicts a residual on top of the ODE rollout
    #: the residual's form (ode_residual heads only; direct heads are per step), each a cubic B-spline over
    #: the horizon, 0 at t_H: "control" (corrects each rollout's heading and speed, positions integrated:
    #: every mode drivable), "frenet" (along- and bounded across-track offsets in the rollout's frame),
    #: "bspline" (a map-frame offset added to the positions) or "per_step" (60 free offsets, the oldest
    #: head); see pcm_lite/model/decoder.py. A stored config without this key predates it: per_step
    residual_basis: str = "control"
    residual_basis_size: int = 8  #: free control points per channel of the spline residuals (>= 2)
    lambda_do: float = 1.0  #: lambda, weight of L_do in Eq. (7)
    #: L_do's reduction over the horizon: "sum" (summed over the valid steps, the scale of the GMM NLL it is
    #: added to, which UniTraj sums over the steps) or "mean" (Eq. 5's 1/T, 60 times smaller)
    do_reduction: str = "sum"


@dataclass
class TrainConfig:
    """Optimisation (see :mod:`pcm_lite.training.loop`)."""

    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-3  #: OneCycleLR max learning rate
    weight_decay: float = 1e-2  #: AdamW
    grad_clip: float = 5.0  #: max gradient norm
    seed: int = 0
    num_workers: int = 0
    val_fraction: float = 0.1  #: share of the training scenarios held out for validation
    #: early stopping: stop after this many epochs without a lower validation brier-minFDE (``epochs`` is
    #: then an upper bound); 0 runs every epoch
    patience: int = 0


@dataclass
class Config:
    """Everything one experiment needs."""

    features: FeatureConfig = field(default_factory=FeatureConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    name: str = "lite"

    def to_dict(self) -> dict:
        """A plain (JSON-able) dict, stored inside checkpoints."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Config:
        """Rebuild from :meth:`to_dict` output (unknown keys are an error, missing keys take defaults; one
        exception: a model config without ``residual_basis`` predates it and gets ``"per_step"``)."""
        feats = dict(d.get("features", {}))
        if "predict_types" in feats:
            feats["predict_types"] = tuple(feats["predict_types"])
        return cls(
            features=FeatureConfig(**feats),
            model=ModelConfig(**_stored_model(d.get("model", {}))),
            train=TrainConfig(**d.get("train", {})),
            name=d.get("name", "custom"),
        )

    def replace(self, **model_overrides) -> Config:
        """Return a copy with some ``ModelConfig`` fields changed (for ablations and sweeps)."""
        return dataclasses.replace(self, model=dataclasses.replace(self.model, **model_overrides))


def _stored_model(model: dict) -> dict:
    """A stored model config as :class:`ModelConfig` reads it: one without ``residual_basis`` was written
    before that field existed, when the residual head was per step, so it gets ``"per_step"``."""
    model = dict(model)
    if model and "residual_basis" not in model:
        model["residual_basis"] = "per_step"
    if model and "do_reduction" not in model:  # written when L_do was Eq. 5's per-step mean
        model["do_reduction"] = "mean"
    return model


def lite() -> Config:
    """The classroom preset: small enough to train on 2 CPU cores in minutes."""
    return Config(name="lite")


def paper() -> Config:
    """The paper's sizes (Section IV-B)."""
    return Config(
        features=FeatureConfig(max_agents=32, max_polylines=384, polyline_points=20, map_radius=150.0),
        model=ModelConfig(
            d=240, num_heads=4, ff_mult=4, dropout=0.1, num_latents=192, dec_layers=8,
            ode_hidden=200, ode_method="dopri5",
        ),
        train=TrainConfig(epochs=100, batch_size=128, lr=2e-4),
        name="paper",
    )


PRESETS = {"lite": lite, "paper": paper}


def get_config(name: str) -> Config:
    """Return a fresh preset by name (``lite`` or ``paper``)."""
    try:
        return PRESETS[name]()
    except KeyError:
        raise ValueError(f"unknown config preset {name!r}; choose one of {sorted(PRESETS)}") from None


def config_hash(obj) -> str:
    """A 12-hex-digit hash of a dataclass's fields."""
    blob = json.dumps(asdict(obj), sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:12]
