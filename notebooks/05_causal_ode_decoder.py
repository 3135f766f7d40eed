# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     notebook_metadata_filter: kernelspec,-jupytext.text_representation.jupytext_version
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 05 · The CausalODE decoder: neural-ODE rollouts as queries
#
# A transformer decoder for trajectories needs *queries*: one per predicted mode, each asking the scene context
# "where would I go?". Wayformer-style models learn $m$ free query vectors. PCM instead starts each query from
# **physics**: the $m$ neural ODEs of notebook 02 roll the car forward from its current state, and each rollout, embedded,
# becomes a query that attends to the scene context $\mathbf{C}$ of notebooks 03–04. The attention layers then learn
# how the scene bends each physically plausible rollout. This notebook builds that decoder, looks at its attention, and
# assembles the whole PCM.
#
# **Learning goals**
# - embed $m = 6$ ODE rollouts into $d$-dimensional queries and explain why each mode gets its own embedding;
# - write Eq. (3)–(4) — $\mathbf{Q}_j = \mathbf{S}_j\mathbf{W}_Q$, $\mathbf{K}_i = \mathbf{C}_i\mathbf{W}_K$,
#   $\mathbf{V}_i = \mathbf{C}_i\mathbf{W}_V$, $\mathbf{A} = \texttt{Softmax}(\mathbf{Q}\mathbf{K}^\top/\sqrt{d_k})$ —
#   as one cross-attention step by hand and match the package;
# - read the output head $(\mu_x, \mu_y, \log\sigma_x, \log\sigma_y, \rho)$ + logits and the *residual on the rollout*;
# - read attention maps of an untrained and a trained model;
# - assemble `PCM` with its ablation switches, count its parameters at lite and paper sizes, and contrast it with
#   Wayformer-lite.
#
# **Prerequisites**: notebook 02 (neural ODE, $m$ modes), 03 (attention, the encoder, $\mathbf{C}$), 04 (the intervened
# branch).
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026), Section III-D (CausalODE decoder: physics-guided neural ODE, causal attention
# module, Eq. (3)–(4)), and IV-B (8 decoder layers, sizes). Code: `pcm_lite.model.decoder`, `pcm_lite.model.pcm`.
#
# **Run time**: about 10 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. `FULL=True` (paper
# sizes, through papermill) takes longer.

# %%
import os

# before torch is imported: idle OpenMP threads sleep instead of spinning. With 2 threads on 2 cores that
# other programs also use, spinning made small-tensor code (ODE rollouts) 10-35x slower in our tests.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import math

import matplotlib.pyplot as plt
import torch
from IPython.display import Markdown, display
from torch import nn

from pcm_lite import paths
from pcm_lite.config import lite, paper
from pcm_lite.data.dataset import sample_batch
from pcm_lite.experiments.shipped import load_shipped
from pcm_lite.model import decoder, losses
from pcm_lite.model.attention import FeedForward, MultiHeadAttention
from pcm_lite.model.decoder import CausalAttentionLayer, CausalODEDecoder, RolloutQuery, rollout_features
from pcm_lite.model.encoder import POS_SCALE
from pcm_lite.model.losses import RHO_LIMIT
from pcm_lite.model.neural_ode import NeuralODE
from pcm_lite.model.pcm import MODEL_VARIANTS, PCM, build_model, count_parameters, wayformer_lite
from pcm_lite.utils import check_close, check_module, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (weights, batch choice, training order)
FULL: bool = False  # True: paper-size model (d = 240, 8 layers, dopri5) in the demos, 10x training steps
THREADS: int = 0  # torch CPU threads; 0 = $PCM_LITE_THREADS or 2 (the course laptop)
CITY: str = ""  # city under data/sample/ ("" = the first found); a random batch if none is bundled
DATA_DIR: str = ""  # or any ScenarioNet folder (overrides CITY), e.g. real data
BATCH: int = 8  # samples in the demo batch

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS or None)
cfg = paper() if FULL else lite()
mcfg = cfg.model
FIG_DIR = paths.generated_figures_dir()  # git-ignored
T_H, T = cfg.features.history_steps, cfg.features.future_steps
print(
    f"preset {cfg.name}: d = {mcfg.d}, m = {mcfg.num_modes}, decoder layers = {mcfg.dec_layers}, "
    f"heads = {mcfg.num_heads}, latents = {mcfg.num_latents}, ODE {mcfg.ode_method}; threads = {n_threads}"
)


# %%
batch, source = sample_batch(
    BATCH, cfg.features, torch.Generator().manual_seed(SEED), city=CITY, data_dir=DATA_DIR
)
print(f"batch from {source}: state0 {tuple(batch.state0.shape)}, target {tuple(batch.target.shape)}")

# %% [markdown]
# ## 1. ODE rollouts as queries
#
# **Idea.** The $m$ neural ODEs (notebook 02, Eq. 1–2) each integrate the bicycle model with their own learned
# $(\dot\theta, \dot v)$ from the current state $\mathbf{s}(t_H) = (x, y, \theta, v)$, giving $m$ rollouts
# $\mathbf{S}_j$ over the 6 s horizon. Before training they fan out (the package initialises the modes to turn at
# different rates). The decoder turns each rollout into a query vector:
#
# $$q_j = \mathrm{MLP}\big(\mathrm{flatten}(x/20\,\mathrm{m},\ y/20\,\mathrm{m},\ \sin\theta,\ \cos\theta,\ v/10\,\mathrm{m/s})_{t=1..60}\big) + e_j,$$
#
# a 2-layer MLP over the 60 × 5 normalised numbers plus a learned per-mode embedding $e_j$ (so that two modes with
# similar rollouts still get distinct queries).
#
# | symbol | code | shape | unit |
# | --- | --- | --- | --- |
# | $\mathbf{s}(t_H)$ | `batch.state0` | (B, 4) | m, m, rad, m/s (agent frame: (0, 0, 0, v)) |
# | $\mathbf{S}_j$, rollout of mode $j$ | `rollout` | (B, m, 60, 4) | m, m, rad, m/s at t = 0.1 … 6.0 s |
# | normalised rollout | `rollout_features(rollout)` | (B, m, 60, 5) | — |
# | query $q_j$ | `q` | (B, m, d) | — |
# | $e_j$ | `RolloutQuery.mode_embedding` | (m, d) | — |
# | context $\mathbf{C}$ | `context` | (B, N_ℓ, d) | — (notebook 03) |
#
# **Predict, then run.** Every sample's $\mathbf{s}(t_H)$ is $(0, 0, 0, v)$ in its own frame. On what, then, do its
# $m$ rollouts — and so its queries $q_j$ — depend?

# %% tags=["instructor"]
# **Answer.** On the speed $v$ alone (and on the learned weights). The ODE sees only the state, as in the paper, and
# the agent frame puts every target at the origin heading along $+x$: two samples at the same speed get identical
# rollouts and identical queries, whatever the map or the neighbours. Everything scene-specific must come from the
# context $\mathbf{C}$ through the cross-attention of section 2 — which is why it matters that $\mathbf{C}$ carries
# what generalises. (`ModelConfig.ode_context = "kinematic"` adds the measured yaw rate and acceleration.)

# %%
torch.manual_seed(SEED)
ode = NeuralODE(mcfg, num_steps=T)
with torch.no_grad():
    rollout = ode(batch.state0)  # (B, m, 60, 4)
print(f"rollout {tuple(rollout.shape)}, {ode.nfe} vector-field evaluations ({mcfg.ode_method})")

fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
for ax, b in zip(axes, range(min(3, BATCH))):
    for j in range(mcfg.num_modes):
        ax.plot(rollout[b, j, :, 0], rollout[b, j, :, 1], lw=1.5, label=f"mode {j}")
    tgt = batch.target[b][batch.target_mask[b]]
    ax.plot(tgt[:, 0], tgt[:, 1], "k--", lw=1.2, label="ground truth")
    ax.plot(0, 0, "ko", ms=4)
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.set_title(f"sample {b}: v = {batch.state0[b, 3]:.1f} m/s", fontsize=9)
    ax.set_xlabel("x (m, heading direction)")
axes[0].set_ylabel("y (m)")
axes[0].legend(fontsize=6)
fig.suptitle("m = 6 untrained neural-ODE rollouts over 6 s (agent frame)", fontsize=10)
fig.tight_layout()
fig.savefig(FIG_DIR / "05_rollouts.png", dpi=100)
plt.show()


# %% [markdown]
# The two cells below show the package's `pcm_lite.model.decoder.rollout_features` (the normalisation in the formula
# above) and `pcm_lite.model.decoder.RolloutQuery` (the MLP over the flattened features, plus $e_j$).

# %%
show_source(rollout_features)

# %%
show_source(RolloutQuery)

# %%
torch.manual_seed(SEED)
query = RolloutQuery(mcfg.d, mcfg.num_modes, T)
with torch.no_grad():
    q = query(rollout)  # (B, m, d)
    q_no_e = query.mlp(rollout_features(rollout).reshape(BATCH, mcfg.num_modes, T * 5))  # without e_j
cos = torch.cosine_similarity(q[0, :, None], q[0, None, :], dim=-1)  # (m, m) for sample 0
print("q", tuple(q.shape), "| cosine similarity between the 6 queries of sample 0:")
print(cos.numpy().round(3))

# %%
assert q.shape == (BATCH, mcfg.num_modes, mcfg.d), f"q has shape {tuple(q.shape)}"
check_close("q = MLP(flattened features) + e_j", q, q_no_e + query.mode_embedding)
feats = rollout_features(rollout)
check_close(
    "sin^2 + cos^2 = 1 in the features", feats[..., 2] ** 2 + feats[..., 3] ** 2, torch.ones(feats.shape[:-1])
)
check_close("x channel is x / 20 m", feats[..., 0], rollout[..., 0] / POS_SCALE)
print("one d-vector per mode; the queries differ because the rollouts do (and e_j)")


# %% [markdown]
# ## 2. The causal attention layer: Eq. (3)–(4)
#
# **Idea.** "For each prediction mode $j = 1, \dots, m$ and spatial index $i = 1, \dots, d$ [our latent index
# $i = 1, \dots, N_\ell$], the query, key and value for the decoder are"
#
# $$\mathbf{Q}_j = \mathbf{S}_j\mathbf{W}_Q,\qquad \mathbf{K}_i = \mathbf{C}_i\mathbf{W}_K,\qquad \mathbf{V}_i = \mathbf{C}_i\mathbf{W}_V, \tag{3}$$
#
# $$\mathbf{A} = \texttt{Softmax}\big(\mathbf{Q}\mathbf{K}^\top/\sqrt{d_k}\big). \tag{4}$$
#
# $\mathbf{A}_{j,i}$ says how much context latent $\mathbf{C}_i$ influences mode $j$. In `pcm_lite` the rollout
# $\mathbf{S}_j$ enters through its query vector $q_j$ (section 1), layer-normed first (pre-LN); the heads' outputs are
# concatenated and projected by $\mathbf{W}_O$ (the same `MultiHeadAttention` as the encoder, notebook 03). "We follow
# each cross-attention block with a self-attention block to enhance the physics query internal relationship": after
# reading the context, the $m$ modes attend to each other (so they can spread out), then a feed-forward layer; each
# sub-layer has a residual. The paper stacks $N = 8$ such layers, lite uses 2.
#
# "Causal" here means that the context $\mathbf{C}$ is what *causes* the prediction (the latents the ODE queries
# attend to); it is **not** a causal mask. Nothing is masked in this layer: every mode attends to every latent, and
# every mode to every other mode (the $m$ modes have no order in time that a mask could respect).
#
# **Exercise 1 — a causal attention layer as a module.** Write the `forward` of `MyCausalAttentionLayer(q, context)`:
# `q` (B, m, d) the mode queries, `context` (B, N_ℓ, d); return the updated `q` (B, m, d). Use the sub-modules of
# `__init__` (its attention modules are notebook 03's `MultiHeadAttention`: `mha(x_q, x_kv)` returns `(out, attn)`),
# pre-LayerNorm and a residual around each of the three sub-layers: cross-attention from
# `norm_cross(q)` to the context (the context is used as it is, no LayerNorm: the encoder normed it already), then
# self-attention among the modes on `norm_self(q)`, then the feed-forward layer on `norm_ff(q)`. The check loads the
# weights of a package `CausalAttentionLayer` into yours and compares the outputs and every weight's gradient.

# %% tags=["solution"]
class MyCausalAttentionLayer(nn.Module):
    def __init__(self, d, num_heads, ff_mult):
        super().__init__()
        self.norm_cross, self.cross = nn.LayerNorm(d), MultiHeadAttention(d, num_heads)
        self.norm_self, self.self_attn = nn.LayerNorm(d), MultiHeadAttention(d, num_heads)
        self.norm_ff, self.ff = nn.LayerNorm(d), FeedForward(d, ff_mult)

    def forward(self, q, context):
        ### BEGIN SOLUTION
        q = q + self.cross(self.norm_cross(q), context)[0]  # (B, m, d): read the context
        h = self.norm_self(q)
        q = q + self.self_attn(h, h)[0]  # the modes look at each other
        return q + self.ff(self.norm_ff(q))
        ### END SOLUTION


# %% tags=["check"]
torch.manual_seed(SEED + 6)
ref_layer = CausalAttentionLayer(mcfg.d, mcfg.num_heads, mcfg.ff_mult)
q_ex = torch.randn(BATCH, mcfg.num_modes, mcfg.d)  # (B, m, d)
c_ex = torch.nn.functional.layer_norm(torch.randn(BATCH, mcfg.num_latents, mcfg.d), (mcfg.d,))  # (B, N_l, d)
check_module("MyCausalAttentionLayer", MyCausalAttentionLayer(mcfg.d, mcfg.num_heads, mcfg.ff_mult), ref_layer,
             q_ex, c_ex)
print("MyCausalAttentionLayer matches CausalAttentionLayer with the same weights (outputs and gradients)")

# %% [markdown]
# The package's version, `pcm_lite.model.decoder.CausalAttentionLayer` (it also returns both attention maps when
# asked, for section 5):

# %%
show_source(CausalAttentionLayer)

# %%
torch.manual_seed(SEED)
layer = CausalAttentionLayer(mcfg.d, mcfg.num_heads, mcfg.ff_mult).eval()
context = torch.nn.functional.layer_norm(
    torch.randn(BATCH, mcfg.num_latents, mcfg.d), (mcfg.d,)
)  # stand-in C
with torch.no_grad():
    q1, a_cross, a_self = layer(q, context, return_attn=True)
print(
    f"q {tuple(q.shape)} -> {tuple(q1.shape)}; cross-attention A {tuple(a_cross.shape)} (B, H, m, N_l); "
    f"self-attention {tuple(a_self.shape)} (B, H, m, m)"
)

# %%
check_close("rows of A (cross) sum to 1", a_cross.sum(-1), torch.ones(a_cross.shape[:-1]), atol=1e-5)
check_close(
    "rows of the modes' self-attention sum to 1", a_self.sum(-1), torch.ones(a_self.shape[:-1]), atol=1e-5
)
assert q1.shape == q.shape, "a layer keeps the queries' shape (B, m, d)"
print("each mode distributes one unit of attention over the latents, and one over the modes")


# %% [markdown]
# ## 3. The decoder $f_{\theta_2}$ and its output head
#
# "After repeating this process for $N$ layers, we apply a final linear projection to produce the predicted trajectory
# $\mathbf{Y}$." Per mode and step the head gives 5 numbers, and one extra linear layer gives a logit per mode:
#
# | channel | code | transform | unit |
# | --- | --- | --- | --- |
# | $\mu_x, \mu_y$ | `traj[..., 0:2]` | the rollout with its heading and speed corrected by $\Phi\,\mathbf{c}_j$ (a cubic B-spline over the 60 steps), positions integrated (below) | m |
# | $\log\sigma_x, \log\sigma_y$ | `traj[..., 2:4]` | raw head output; the loss clips it to $[-1.609, 5]$, i.e. $\sigma\in[0.2, 148]$ m | log m |
# | $\rho$ | `traj[..., 4]` | $0.5\tanh(\cdot)$: always a valid correlation in $[-0.5, 0.5]$ | — |
# | mode score | `logits` (B, m) | raw; `softmax` gives the mode probabilities | — |
#
# Decisions where the paper is silent, quoted from the docstring of `pcm_lite.model.decoder` (printed from the package
# below, so the quote stays current):

# %%
def decision(title, doc=decoder.__doc__):
    # the bullet "* **<title>** ..." of a module docstring, up to the next bullet
    lines, out = doc.splitlines(), []
    for line in lines:
        if line.startswith(f"* **{title}"):
            out = [line]
        elif out and (line.startswith("* ") or not line.strip()):
            break
        elif out:
            out.append(line.strip())
    if not out:
        raise LookupError(f"no bullet {title!r} in the docstring")
    return "> " + " ".join(out)[2:]


display(
    Markdown(
        "\n\n".join(
            decision(t) for t in ("Residual on the rollout", "Drivable modes", "Output channels",
                                  "The ODE sees only the state")
        )
    )
)


# %% [markdown]
# `pcm_lite.model.decoder.CausalODEDecoder` is $f_{\theta_2}$: the rollout queries (or, with `use_ode=False`, $m$
# learned vectors), `cfg.dec_layers` causal attention layers and the head. Its constructor, below, builds these parts
# and starts the $\mu$ part of the head at zero:

# %%
show_source(CausalODEDecoder.__init__)

# %% [markdown]
# The default head, `ControlResidualHead.positions`: the spline's two channels correct the rollout's heading
# $\theta_j(t)$ and speed $v_j(t)$, and the positions are the integral of the corrected velocity
# $v\,(\cos\theta, \sin\theta)$ (trapezoid rule, $\Delta t$ = 0.1 s), written as the rollout's positions plus the
# integral of the velocity's *change*. This is Eq. (2)'s kinematics once more: each mode stays a path that a car
# can drive, whatever the attention layers put into its control points.

# %%
show_source(decoder.ControlResidualHead.positions)

# %% [markdown]
# `rollout(state0)` runs the $m$ neural ODEs once per sample; `PCM` shares that rollout between the original and the
# intervened branch (section 4). `forward(context, rollout)` embeds the rollout into queries, runs the layers and turns
# the head's output into `traj` as in the table above; you rebuild that last step in Exercise 2, and the package's
# `forward` is shown right after that exercise's check.

# %%
show_source(CausalODEDecoder.rollout)

# %%
torch.manual_seed(SEED)
dec = CausalODEDecoder(mcfg, T).eval()
torch.manual_seed(SEED)
dec_direct = CausalODEDecoder(dataclasses.replace(mcfg, ode_residual=False), T).eval()
with torch.no_grad():
    S = dec.rollout(batch.state0)  # (B, m, T, 4)
    out = dec(context, S, return_attn=True)
    out_direct = dec_direct(context, S)
traj = out["traj"]
print("traj", tuple(traj.shape), "logits", tuple(out["logits"].shape))
print(f"residual head, untrained: max |mu - rollout| = {(traj[..., :2] - S[..., :2]).abs().max():.1e} m")
off_direct = (out_direct["traj"][..., :2] - S[..., :2]).abs().max()
print(f"direct head, untrained:   max |mu - rollout| = {off_direct:.1f} m")
print(
    f"rho in [{traj[..., 4].min():.3f}, {traj[..., 4].max():.3f}], log sigma in "
    f"[{traj[..., 2:4].min():.2f}, {traj[..., 2:4].max():.2f}]"
)

# %%
assert traj.shape == (BATCH, mcfg.num_modes, T, 5), f"traj has shape {tuple(traj.shape)}"
assert torch.equal(traj[..., :2], S[..., :2]), (
    "an untrained residual decoder must predict exactly the rollout"
)
assert (out_direct["traj"][..., :2] - S[..., :2]).abs().max() > 0.1, (
    "the direct head should not equal the rollout"
)
assert traj[..., 4].abs().max() <= RHO_LIMIT, "rho must stay in [-0.5, 0.5]"
print("untrained: PCM predicts the physics rollout, corrections start at zero")


# %% [markdown]
# ## 4. The whole PCM, its switches, its size
#
# `pcm_lite.model.pcm.PCM` wires notebooks 02–05 together (paper Fig. 2): embeddings → (training only) $do(\mathbf{Z}_M^-)$ →
# Perceiver encoder ($\mathbf{C}$, $\tilde{\mathbf{C}}$) → neural ODE ($\mathbf{S}$, computed once, shared by both
# branches) → CausalODE decoder ($\mathbf{Y}$, $\tilde{\mathbf{Y}}$). Two switches give the ablations of the paper:
# `use_ode=False` replaces the rollout queries by $m$ learned vectors, `use_disentangle=False` drops the intervened
# branch. With both off it is **Wayformer-lite**, the baseline PCM starts from. The cell below shows the package's
# `pcm_lite.model.pcm.PCM.forward`; its first line is `PCM.encode` of notebook 04.

# %%
show_source(PCM.forward)

# %%
rows = []
for preset in (lite(), paper()):
    for name in MODEL_VARIANTS:
        torch.manual_seed(SEED)
        mdl = build_model(name, preset)
        parts = {"embed": mdl.embed, "encoder": mdl.encoder, "decoder": mdl.decoder}
        ode_n = count_parameters(mdl.decoder.ode) if mdl.decoder.ode is not None else 0
        rows.append(
            {
                "preset": preset.name,
                "model": name,
                "total": count_parameters(mdl),
                **{k: count_parameters(v) for k, v in parts.items()},
                "of which ODE": ode_n,
            }
        )
header = ["preset", "model", "total", "embed", "encoder", "decoder", "of which ODE"]
widths = [6, 11, 10, 9, 9, 10, 12]
print(" ".join(f"{h:>{w}}" for h, w in zip(header, widths)))
for r in rows:
    print(
        f"{r['preset']:>6} {r['model']:>11} {r['total']:>10,} {r['embed']:>9,} {r['encoder']:>9,} "
        f"{r['decoder']:>10,} {r['of which ODE']:>12,}"
    )

torch.manual_seed(SEED)
pcm = PCM(mcfg, T_H, T)
wf = wayformer_lite(cfg)
shapes = {}
for name, mdl in [("PCM", pcm), ("Wayformer-lite", wf)]:
    for mode in ("train", "eval"):
        mdl.train(mode == "train")
        with torch.no_grad():
            o = mdl(batch, generator=torch.Generator().manual_seed(SEED))
        shapes[(name, mode)] = {k: tuple(v.shape) for k, v in o.items()}
        print(f"{name:>14} {mode:>5}: " + ", ".join(f"{k} {s}" for k, s in shapes[(name, mode)].items()))

# %%
by = {(r["preset"], r["model"]): r["total"] for r in rows}
assert by[("paper", "pcm")] > 10 * by[("lite", "pcm")], "the paper-size PCM should be far larger than lite"
assert by[("lite", "pcm")] == by[("lite", "pcm_no_dis")], "the intervention adds no parameters"
assert (
    "rollout" not in shapes[("Wayformer-lite", "train")]
    and "traj_do" not in shapes[("Wayformer-lite", "train")]
), "Wayformer-lite has neither rollouts nor an intervened branch"
assert shapes[("PCM", "train")]["traj_do"] == (BATCH, mcfg.num_modes, T, 5), (
    "PCM trains with the intervened branch"
)
assert "traj_do" not in shapes[("PCM", "eval")], "at test time only the original branch runs"
print(f"lite PCM {by[('lite', 'pcm')]:,} parameters, paper PCM {by[('paper', 'pcm')]:,}")


# %% tags=["hide-input"]
row = {(r["preset"], r["model"]): r for r in rows}
lp, pp = row[("lite", "pcm")], row[("paper", "pcm")]
lw, pw = row[("lite", "wayformer")], row[("paper", "wayformer")]
display(Markdown(
    f"**What to see** (counted above). The lite PCM has {lp['total']:,} parameters, the paper-size one "
    f"{pp['total']:,} ({pp['total'] / lp['total']:.0f}× more). At paper size the decoder dominates "
    f"({pp['decoder'] / 1e6:.2f} M: 8 layers of width 240 with a 4 × 240 feed-forward); the $m = 6$ ODE MLPs are "
    f"small ({lp['of which ODE']:,} lite, {pp['of which ODE']:,} paper), and the intervention adds no parameter "
    f"(`pcm_no_dis` has the same count as `pcm`). Wayformer-lite ({lw['total']:,} / {pw['total']:,}) has neither "
    "the ODE nor the rollout-query MLP, but 6 learned query vectors. In training mode PCM returns both branches "
    "(`traj`, `traj_do`) and the rollouts; in eval mode only the original branch; Wayformer-lite never returns "
    "`rollout` or `traj_do`."))

# %% [markdown]
# ## 5. Attention maps: untrained and trained
#
# Which context latents does each mode read, and how do the modes look at each other? We plot, for one sample, the
# last decoder layer's cross-attention (6 modes × $N_\ell$ latents) and the modes' self-attention (6 × 6), averaged
# over heads -- first for an untrained lite PCM, then for the course's **trained** PCM-lite (`checkpoints/pcm.pt`,
# trained on 400 generated scenes of the source dataset with early stopping; notebook 08 says how it was made and
# evaluates it). With `FULL = True` (paper sizes, for which no trained model ships) only the untrained maps are
# drawn.

# %%
def attention_maps(mdl, b):
    mdl.eval()
    with torch.no_grad():
        o = mdl(b, return_attn=True)
    return o["attn"]["dec_cross"][-1][0].mean(0), o["attn"]["dec_self"][-1][0].mean(0)  # (m, N_l), (m, m)


def row_entropy(a):  # mean entropy (nats) of the attention rows; log(N) = uniform
    return float(-(a * a.clamp_min(1e-12).log()).sum(-1).mean())


def latent_spread(mdl, b):  # how different are the N_l rows of C? |C - mean over latents| / |C|
    mdl.eval()
    with torch.no_grad():
        C_ = mdl.encode(b)["context"]  # (B, N_l, d)
    return float((C_ - C_.mean(1, keepdim=True)).norm() / C_.norm())


torch.manual_seed(SEED)
untrained = PCM(mcfg, T_H, T)
models5 = {"untrained": untrained}
if not FULL:
    models5["trained"] = load_shipped("pcm")[0]
maps = {name: attention_maps(mdl, batch) for name, mdl in models5.items()}
spread = {name: latent_spread(mdl, batch) for name, mdl in models5.items()}
stats = {}
for name, (a_c, a_s) in maps.items():
    n_l = a_c.shape[1]
    stats[name] = {"cross_entropy": row_entropy(a_c), "cross_uniform": math.log(n_l),
                   "cross_dev": float((n_l * a_c - 1).abs().mean()), "cross_max": float(a_c.max()),
                   "self_entropy": row_entropy(a_s), "self_uniform": math.log(a_s.shape[1]),
                   "spread": spread[name]}
    print(f"{name:>9}: entropy of cross rows {stats[name]['cross_entropy']:.3f} (uniform "
          f"{stats[name]['cross_uniform']:.3f}), mean |N_l A - 1| = {stats[name]['cross_dev']:.2f}; self rows "
          f"{stats[name]['self_entropy']:.3f} (uniform {stats[name]['self_uniform']:.3f}); spread of C across "
          f"latents {spread[name]:.2f}")

# %%
for name, (a_c, a_s) in maps.items():
    check_close(f"{name}: cross rows sum to 1", a_c.sum(-1), torch.ones(a_c.shape[0]), atol=1e-5)
    check_close(f"{name}: self rows sum to 1", a_s.sum(-1), torch.ones(a_s.shape[0]), atol=1e-5)
print("attention rows are distributions")

# %%
fig, axes = plt.subplots(
    len(maps), 2, figsize=(11, 2.6 * len(maps)), squeeze=False, gridspec_kw={"width_ratios": [4, 1.2]}
)
for r, (name, (a_c, a_s)) in enumerate(maps.items()):
    n_l = a_c.shape[1]
    im = axes[r, 0].imshow(a_c, aspect="auto", cmap="magma", vmin=0, vmax=4 / n_l, interpolation="nearest")
    axes[r, 0].set_title(
        f"{name}: last layer's cross-attention, modes over latents "
        f"(uniform = 1/{n_l}; colour scale 0 to 4/{n_l})",
        fontsize=9,
    )
    axes[r, 0].set_ylabel("mode j")
    axes[r, 0].set_xlabel("latent i")
    fig.colorbar(im, ax=axes[r, 0], shrink=0.8)
    im = axes[r, 1].imshow(a_s, cmap="magma", vmin=0, vmax=4 / a_s.shape[1], interpolation="nearest")
    axes[r, 1].set_title(f"{name}: modes' self-attention", fontsize=9)
    axes[r, 1].set_xlabel("key mode")
    axes[r, 1].set_ylabel("query mode")
    fig.colorbar(im, ax=axes[r, 1], shrink=0.8)
fig.tight_layout()
fig.savefig(FIG_DIR / "05_attention_maps.png", dpi=100)
plt.show()

# %% tags=["hide-input"]
u = stats["untrained"]
text = (f"**What this run shows.** Untrained, the maps are close to uniform: the cross rows' entropy is "
        f"{u['cross_entropy']:.3f} nats against {u['cross_uniform']:.3f} for uniform, and the weights differ from "
        f"$1/N_\\ell$ by {100 * u['cross_dev']:.0f} % on average. ")
if "trained" in stats:
    t = stats["trained"]
    text += (f"Trained, the cross rows' entropy is {t['cross_entropy']:.3f} nats, the mean deviation from uniform "
             f"{100 * t['cross_dev']:.0f} % and the largest weight {t['cross_max']:.3f} "
             f"(uniform: {1 / maps['trained'][0].shape[1]:.3f}); the modes' self-attention has entropy "
             f"{t['self_entropy']:.3f} (uniform {t['self_uniform']:.3f}). ")
text += (f"A mode can only prefer some latents if their keys differ, i.e. if the rows of $\\mathbf{{C}}$ differ: "
         f"their spread around their mean is {100 * u['spread']:.0f} % of $\\lVert\\mathbf{{C}}\\rVert$ untrained"
         + (f" and {100 * stats['trained']['spread']:.0f} % trained." if "trained" in stats else "."))
display(Markdown(text))

# %% [markdown]
# That spread needs the Perceiver's learned latents to start at **unit scale**. An earlier version of `pcm_lite`
# started them at 0.02 (as DeepMind's Perceiver IO does): the pre-LayerNorm hides the scale from the
# cross-attention's queries, but not from its residual, so every latent received almost the same average of the
# tokens, the rows of $\mathbf{C}$ stayed within a few per cent of their mean and the decoder's attention within
# 0.1 % of uniform: Eq. (4) reduced to mean-pooling $\mathbf{C}$. A lesson for any attention map: with an automatic
# colour scale, a map that differs from uniform by 0.1 % looks just as structured as a sharp one -- read the scale
# (the plots above use a fixed one, $0$ to $4\times$ uniform).

# %% [markdown]
# ## 6. Exercises
#
# Exercise 1 stood in section 2. Each exercise has a cell for your code (between the `BEGIN/END SOLUTION` lines) and
# a check cell below it: run both.

# %% [markdown]
# ### Exercise 2 — one cross-attention step by hand
#
# Write `cross_attention_step(layer, q, context)` for a `CausalAttentionLayer` `layer`, queries `q` (B, m, d) and
# context `context` (B, N, d). Return `(q_new, A)`: `q_new = q + W_O(concat_h(A_h V_h))` (the layer's first residual
# sub-layer only) and `A` (B, H, m, N), using the layer's own weights and *only* matrix products, `softmax` and reshapes
# (no call to `layer.cross`):
#
# * `h = layer.norm_cross(q)`; $\mathbf{Q} = h\,\mathbf{W}_Q^\top + b$ with `layer.cross.w_q`;
# * `layer.cross.w_kv` maps `context` to $2d$ numbers: the first $d$ are $\mathbf{K}$, the last $d$ are $\mathbf{V}$;
# * split $d$ into $H$ = `layer.cross.h` heads of $d_k$ = `layer.cross.d_k`: (B, L, d) → (B, H, L, d_k);
# * $\mathbf{A} = \texttt{Softmax}(\mathbf{Q}\mathbf{K}^\top/\sqrt{d_k})$ (Eq. 4), then `layer.cross.w_o` on the
#   concatenated heads.

# %% tags=["solution"]
def cross_attention_step(layer, q, context):
    ### BEGIN SOLUTION
    mha = layer.cross
    B, m, d = q.shape
    N = context.shape[1]
    h = layer.norm_cross(q)
    Q = mha.w_q(h).view(B, m, mha.h, mha.d_k).transpose(1, 2)  # (B, H, m, d_k)
    kv = mha.w_kv(context)  # (B, N, 2d)
    K = kv[..., :d].view(B, N, mha.h, mha.d_k).transpose(1, 2)  # (B, H, N, d_k)
    V = kv[..., d:].view(B, N, mha.h, mha.d_k).transpose(1, 2)  # (B, H, N, d_k)
    A = (Q @ K.transpose(-2, -1) / math.sqrt(mha.d_k)).softmax(dim=-1)  # (B, H, m, N)
    heads = (A @ V).transpose(1, 2).reshape(B, m, d)  # concatenate the heads
    return q + mha.w_o(heads), A
    ### END SOLUTION


# %% tags=["check"]
torch.manual_seed(SEED + 3)
layer_t = CausalAttentionLayer(16, 4, 2).eval()
q_t, c_t = torch.randn(2, 6, 16), torch.randn(2, 10, 16)
with torch.no_grad():
    ref_a, ref_A = layer_t.cross(layer_t.norm_cross(q_t), c_t, None, True)
    with forbid(MultiHeadAttention.forward, CausalAttentionLayer.forward):  # by hand, not the package's
        got_q, got_A = cross_attention_step(layer_t, q_t, c_t)
assert got_A.shape == (2, 4, 6, 10), (
    f"A has shape {tuple(got_A.shape)}, expected (B, H, m, N) = (2, 4, 6, 10)"
)
check_close("A vs the package's attention weights", got_A, ref_A, atol=1e-5)
check_close("q + cross-attention vs the package layer", got_q, q_t + ref_a, atol=1e-5)
print("your cross-attention step equals the package's")


# %% [markdown]
# ### Exercise 3 — the output head's parameterisation
#
# Write `head_to_traj(y, rollout, residual=True)` for the map-frame head (`residual_basis="bspline"`, the head whose
# offsets are added to the positions; the default's heading-and-speed correction is integrated instead): from the raw
# head output `y` (B, m, T, 5) and the rollout (B, m, T, 4) build `traj` (B, m, T, 5) as the package does:
# $\mu = $ `POS_SCALE * y[..., :2]`, plus `rollout[..., :2]` when `residual`; $\log\sigma$ = `y[..., 2:4]` unchanged; $\rho$ = `RHO_LIMIT * tanh(y[..., 4:5])`.
# Then fill `sigma_range`: the smallest and largest $\sigma$ in metres that the loss can use after it clips
# $\log\sigma$ to `losses.LOG_STD_RANGE`. The check captures the real head output of a decoder (with non-zero head
# weights) through a forward hook and compares.

# %% tags=["solution"]
def head_to_traj(y, rollout, residual=True):
    ### BEGIN SOLUTION
    mu = y[..., :2] * POS_SCALE
    if residual:
        mu = mu + rollout[..., :2]
    rho = RHO_LIMIT * torch.tanh(y[..., 4:5])
    return torch.cat([mu, y[..., 2:4], rho], dim=-1)
    ### END SOLUTION


### BEGIN SOLUTION
sigma_range = (math.exp(losses.LOG_STD_RANGE[0]), math.exp(losses.LOG_STD_RANGE[1]))
### END SOLUTION
print(f"sigma in [{sigma_range[0]:.2f}, {sigma_range[1]:.1f}] m")

# %% tags=["check"]
captured = {}


def keep_head_output(module, inputs, output):
    captured["y"] = output


for residual in (True, False):
    torch.manual_seed(SEED + 4)
    dec_t = CausalODEDecoder(dataclasses.replace(mcfg, ode_residual=residual, residual_basis="bspline"), T).eval()
    nn.init.normal_(dec_t.head.weight, std=0.05)  # non-zero offsets, as after training
    captured.clear()
    hook = dec_t.head.register_forward_hook(keep_head_output)
    with torch.no_grad():
        S_t = dec_t.rollout(batch.state0)
        want = dec_t(context, S_t)["traj"]
    hook.remove()
    y_raw = captured["y"].view(BATCH, mcfg.num_modes, T, 5)  # (B, m, T, 5)
    got = head_to_traj(y_raw, S_t, residual)
    assert got.shape == want.shape, f"traj has shape {tuple(got.shape)}, expected {tuple(want.shape)}"
    check_close(f"head_to_traj (residual={residual}) vs CausalODEDecoder", got, want, atol=1e-4)
check_close("sigma_range", torch.tensor(sigma_range), torch.tensor([0.2, 148.41]), rtol=1e-3)
print("head_to_traj reproduces the decoder's output; sigma in [0.2 m, 148 m]")

# %% [markdown]
# The package's version, `pcm_lite.model.decoder.CausalODEDecoder.forward`: the queries, the layers, then the head:
# the parameterisation of `head_to_traj` for the map-frame heads, `ControlResidualHead.positions` (section 3) for the
# default.

# %%
show_source(CausalODEDecoder.forward)

# %% [markdown]
# ## 7. Summary
#
# - **Queries from physics**: `decoder.RolloutQuery` embeds each of the $m$ neural-ODE rollouts (normalised, flattened,
#   2-layer MLP) and adds a per-mode embedding $e_j$.
# - **Eq. (3)–(4)**: `decoder.CausalAttentionLayer` = cross-attention of the $m$ queries to $\mathbf{C}$
#   ($\mathbf{Q}_j$ from the rollout's query, $\mathbf{K}_i, \mathbf{V}_i$ from $\mathbf{C}_i$), self-attention among the
#   modes, feed-forward; `cfg.dec_layers` of them (paper 8, lite 2).
# - **Output head**: $(\mu_x, \mu_y, \log\sigma_x, \log\sigma_y, \rho)$ per step + one logit per mode; $\mu$ is the
#   rollout with its heading and speed corrected in a smooth cubic B-spline basis (8 control points per channel, 0
#   at $t_H$), the positions integrated from them, so every mode is a drivable path (a deviation from the paper's
#   map-frame projection, kept selectable as `residual_basis="bspline"`); the correction's weights start at zero,
#   so an untrained PCM predicts the physics rollout exactly; $\rho = 0.5\tanh(\cdot)$.
# - **`model.PCM`** assembles notebooks 02–05; `use_ode` / `use_disentangle` give the ablations; `wayformer_lite` is
#   the learned-query baseline; section 4 prints their sizes. Section 5 compares the decoder's attention maps of an
#   untrained and the trained lite model; they can differ only because the rows of $\mathbf{C}$ do (unit-scale
#   latents; at scale 0.02 the rows were nearly identical and Eq. (4) was mean-pooling).
#
# **Next.** Notebook 06 scores `traj` and `logits` with the GMM loss (Eq. 6) and adds $\mathcal{L}_{do}$ (Eq. 7);
# notebook 07 trains the model properly.
#
# ## Further reading
#
# - Nayakanti et al., *Wayformer: Motion Forecasting via Simple & Efficient Attention Networks*, ICRA 2023 (learned
#   queries, the decoder PCM modifies).
# - Chen et al., *Neural Ordinary Differential Equations*, NeurIPS 2018; `torchdiffeq`.
# - Chai et al., *MultiPath*, CoRL 2019, and Shi et al., *MTR*, NeurIPS 2022: multi-modal Gaussian outputs and mode
#   scores.
# - Carion et al., *DETR*, ECCV 2020: object queries that attend to an encoded context — the same pattern.
