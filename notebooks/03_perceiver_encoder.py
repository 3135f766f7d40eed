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
# # 03 · The Perceiver scene encoder: attention, learned latents, masks, cost
#
# Before PCM can predict where a car goes, it has to *read the scene*: the recent histories of up to 16 (paper: 32)
# agents and the shapes of 64 (paper: 384) nearby map polylines. Each of them becomes one **token**, a vector of width
# $d$. The scene encoder $g_{\theta_1}$ turns this variable, partly padded set of tokens into a fixed-size context
# $\mathbf{C}$ that the decoder (notebook 05) queries. PCM uses a **Perceiver**: a small array of *learned latent
# vectors* attends to the tokens once (cross-attention), then the latents attend to each other. The cost then grows
# linearly with the number of tokens instead of quadratically. This notebook builds the encoder from the one formula
# behind it, scaled dot-product attention.
#
# **Learning goals**
# - compute scaled dot-product attention by hand and match `torch.nn.functional.scaled_dot_product_attention`;
# - explain how agents become $\mathbf{Z}_X$ (1-layer MLP) and polylines become $\mathbf{Z}_M$ (2-layer, PointNet-style);
# - explain the Perceiver idea (learned latents, cross- then self-attention) and measure its cost against full
#   self-attention, in FLOPs and in wall time;
# - use key padding masks, and see why a query whose keys are *all* masked needs a guard.
#
# **Prerequisites**: notebook 01 (the `Batch`: agents, map, masks); matrix products and softmax; PyTorch basics.
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026), Section III-C (Disentangled scene encoder: embeddings $\mathbf{Z}_X$,
# $\mathbf{Z}_M$ and the Perceiver-like encoder $g_{\theta_1}$) and IV-B (sizes). The attention formula is the
# paper's Eq. (4). Code: `pcm_lite.model.attention` (attention blocks) and `pcm_lite.model.encoder`.
#
# **Run time**: about 13 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. `FULL=True` (paper
# sizes, through papermill) takes longer.

# %%
import os

# before torch is imported: idle OpenMP threads sleep instead of spinning. With 2 threads on 2 cores that
# other programs also use, spinning made small-tensor code (ODE rollouts) 10-35x slower in our tests.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import copy
import dataclasses
import math
import statistics
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn.functional as F
from IPython.display import Markdown, display
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from pcm_lite import paths
from pcm_lite.config import lite, paper
from pcm_lite.data.dataset import sample_batch
from pcm_lite.model.attention import AttentionBlock, MultiHeadAttention
from pcm_lite.model.encoder import AgentEmbedding, MapEmbedding, PerceiverEncoder, SceneEmbedding
from pcm_lite.utils import check_close, check_module, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (weights, batch choice, toy tensors)
FULL: bool = False  # True: the paper's d = 240, 384 x 20-point polylines (+ pcm_lite's 32 agents, 192 latents)
THREADS: int = 0  # torch CPU threads; 0 = $PCM_LITE_THREADS or 2 (the course laptop)
CITY: str = ""  # city under data/sample/ ("" = the first found); a random batch if none is bundled
DATA_DIR: str = ""  # or any ScenarioNet folder (overrides CITY), e.g. real data
BATCH: int = 8  # samples in the demo batch
COST_AGENTS: int = 16  # agent tokens in the cost study
COST_POLYLINES: list = [64, 128, 192, 256, 384]  # polyline tokens in the cost study (N = agents + polylines)
COST_LATENTS: list = [32, 192]  # Perceiver latent array sizes compared (lite, paper)
COST_BATCH: int = 4  # batch size of the timed calls
COST_REPEATS: int = 7  # timed calls per point (the median is plotted)

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS or None)
cfg = paper() if FULL else lite()
mcfg = cfg.model
FIG_DIR = paths.generated_figures_dir()  # git-ignored
print(
    f"preset {cfg.name}: d = {mcfg.d}, heads = {mcfg.num_heads}, latents = {mcfg.num_latents}, "
    f"A = {cfg.features.max_agents}, P = {cfg.features.max_polylines}, L = {cfg.features.polyline_points}; "
    f"torch threads = {n_threads}"
)


# %%
batch, source = sample_batch(
    BATCH, cfg.features, torch.Generator().manual_seed(SEED), city=CITY, data_dir=DATA_DIR
)
print(f"batch from {source}: agents {tuple(batch.agents.shape)}, map {tuple(batch.map.shape)}")

# %% [markdown]
# ## 1. Attention from first principles
#
# **Idea.** A *query* asks a question, every *key* says how well it answers it, and the answer is the average of the
# *values*, weighted by those matches. With $L_q$ queries $\mathbf{Q}\in\mathbb{R}^{L_q\times d_k}$ and $L_k$ keys and
# values $\mathbf{K},\mathbf{V}\in\mathbb{R}^{L_k\times d_k}$:
#
# $$\mathbf{A}=\texttt{Softmax}\!\left(\mathbf{Q}\mathbf{K}^\top/\sqrt{d_k}\right)\in\mathbb{R}^{L_q\times L_k},
# \qquad \text{out}=\mathbf{A}\mathbf{V}\in\mathbb{R}^{L_q\times d_k}. \tag{4}$$
#
# (This is Eq. (4) of the paper, written there for the decoder; the encoder uses the same formula.) Each row of
# $\mathbf{A}$ is a probability distribution over the keys. Dividing by $\sqrt{d_k}$ keeps the scores' spread
# independent of the width: a dot product of two random $d_k$-vectors with unit-variance entries has variance $d_k$.
#
# Below: 3 queries, 4 keys, $d_k = 2$, every step written out, then torch's fused kernel.

# %%
q = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])  # (L_q=3, d_k=2)
k = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-1.0, 0.0], [0.5, 0.5]])  # (L_k=4, d_k=2)
v = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])  # (L_k=4, d_k=2)
d_k = q.shape[-1]

scores = q @ k.T / math.sqrt(d_k)  # (3, 4): how well key i answers query j
weights = torch.exp(scores - scores.max(dim=-1, keepdim=True).values)  # subtract the row max: no overflow
weights = weights / weights.sum(dim=-1, keepdim=True)  # softmax over the keys
out_by_hand = weights @ v  # (3, 2)
out_torch = F.scaled_dot_product_attention(q[None], k[None], v[None])[0]  # torch wants (..., L, d_k)
print("scores\n", scores.numpy().round(3))
print("A (rows sum to 1)\n", weights.numpy().round(3))
print("out by hand\n", out_by_hand.numpy().round(4))
print("out from torch\n", out_torch.numpy().round(4))

# %%
check_close("attention by hand vs torch", out_by_hand, out_torch, rtol=1e-5, atol=1e-6)
check_close("rows of A sum to 1", weights.sum(-1), torch.ones(3))
assert weights[0].argmax() == 0 and weights[1].argmax() == 1, (
    "query 0 = (1,0) should prefer key 0, (0,1) key 1"
)
print("by hand = torch; query (1, 0) attends most to key (1, 0), query (0, 1) to key (0, 2)")

# %%
fig, ax = plt.subplots(figsize=(4.2, 2.8))
im = ax.imshow(weights, cmap="viridis", vmin=0, vmax=1)
for (j, i), w in np.ndenumerate(weights.numpy()):
    ax.text(i, j, f"{w:.2f}", ha="center", va="center", color="w" if w < 0.5 else "k", fontsize=9)
ax.set_xticks(range(4), [f"k{i}={tuple(k[i].tolist())}" for i in range(4)], fontsize=7, rotation=20)
ax.set_yticks(range(3), [f"q{j}={tuple(q[j].tolist())}" for j in range(3)], fontsize=7)
ax.set_title("attention weights A (each row sums to 1)", fontsize=9)
fig.colorbar(im, ax=ax, shrink=0.8)
fig.tight_layout()
fig.savefig(FIG_DIR / "03_attention_toy.png", dpi=100)
plt.show()


# %% [markdown]
# ### Multi-head attention in `pcm_lite`
#
# In a network, queries, keys and values are *learned linear maps* of the inputs: $\mathbf{Q}=\mathbf{X}_q\mathbf{W}_Q$,
# $\mathbf{K}=\mathbf{X}_{kv}\mathbf{W}_K$, $\mathbf{V}=\mathbf{X}_{kv}\mathbf{W}_V$ (the paper's Eq. (3)). With $H$ heads
# the width $d$ is cut into $H$ slices of $d_k = d/H$, attention runs in each slice independently (each head can look
# for something different), and the heads are concatenated and mixed by $\mathbf{W}_O$. The cell below shows the
# package's `pcm_lite.model.attention.MultiHeadAttention`, used by the encoder *and* the decoder. It has two code paths: the fused `F.scaled_dot_product_attention` (fast), and,
# with `return_attn=True`, the same maths written out so that the weights can be returned for plots. The guard for
# rows whose keys are all masked is in section 5.
#
# | symbol | code | shape | note |
# | --- | --- | --- | --- |
# | $\mathbf{X}_q$, $\mathbf{X}_{kv}$ | `x_q`, `x_kv` | (B, L_q, d), (B, L_k, d) | queries' and keys' inputs |
# | $\mathbf{W}_Q$; $\mathbf{W}_K,\mathbf{W}_V$; $\mathbf{W}_O$ | `w_q`; `w_kv`; `w_o` | d→d; d→2d; d→d | `nn.Linear` (with bias) |
# | $\mathbf{Q}$, $\mathbf{K}$, $\mathbf{V}$ | `q`, `k`, `v` | (B, H, L, d_k) | $d_k = d/H$ |
# | key padding mask | `key_valid` | (B, L_k) bool | True = this key takes part |
# | $\mathbf{A}$ | `attn` | (B, H, L_q, L_k) | rows sum to 1 |

# %%
show_source(MultiHeadAttention)

# %%
torch.manual_seed(SEED)
mha = MultiHeadAttention(d=mcfg.d, num_heads=mcfg.num_heads).eval()
x_q, x_kv = torch.randn(2, 5, mcfg.d), torch.randn(2, 9, mcfg.d)  # (B, L_q, d), (B, L_k, d)
out_fast, _ = mha(x_q, x_kv)
out_slow, attn = mha(x_q, x_kv, return_attn=True)
print(
    "out",
    tuple(out_fast.shape),
    "attn",
    tuple(attn.shape),
    "max |fused - explicit| =",
    f"{(out_fast - out_slow).abs().max().item():.2e}",
)

# %%
check_close("fused vs explicit attention path", out_fast, out_slow, rtol=1e-4, atol=1e-5)
check_close(
    "rows of the per-head weights sum to 1", attn.sum(-1), torch.ones(2, mcfg.num_heads, 5), atol=1e-5
)
print("both code paths agree")


# %% [markdown]
# ## 2. Tokens: the embeddings $\mathbf{Z}_X$ and $\mathbf{Z}_M$
#
# **Idea.** Attention works on sets of equal-width vectors, so every agent and every polyline first becomes one
# $d$-dimensional token. The paper: "we use 1-layer and 2-layer MLP respectively to project agents trajectories and map
# polylines into hidden spaces" (Section IV-B). Where it is silent, `pcm_lite` decided (the cell after the table
# shows the package's `pcm_lite.model.encoder.AgentEmbedding`; you write `MapEmbedding` yourself right after):
#
# * inputs are divided by fixed constants first (positions by 20 m, velocities by 10 m/s, accelerations by 5 m/s²,
#   sizes by 5 m), looked up by channel *name*;
# * **$\mathbf{Z}_X$, one token per agent**: one `Linear + ReLU` over the *flattened* history, 21 steps × (17 features
#   + 1 validity flag) = 378 numbers → $d$. One layer over the whole history can still read velocities and turns;
# * **$\mathbf{Z}_M$, one token per polyline, PointNet-style**: a per-point `Linear`, a *masked* max-pool over the
#   polyline's valid points, ReLU, a second `Linear`, then a LayerNorm without affine parameters, so every polyline
#   embedding has zero mean and unit variance over its $d$ dims (the scale of the $\mathcal{N}(0, I)$ samples that
#   the intervention of notebook 04 substitutes). The max-pool works for any number of points $L$;
# * a padded agent / polyline (no valid step / point) gets a zero embedding and `valid = False`.
#
# | symbol | code | shape | unit |
# | --- | --- | --- | --- |
# | $\mathbf{X}$ (agent histories) | `batch.agents`, `batch.agents_mask` | (B, A, 21, F_A = 17), (B, A, 21) | m, m/s, m/s², s, one-hots |
# | $\mathbf{M}$ (map polylines) | `batch.map`, `batch.map_mask` | (B, P, L, F_M = 13), (B, P, L) | m, unit vectors, one-hots |
# | $\mathbf{Z}_X$ | `z_x`, `agent_valid` | (B, A, d), (B, A) | — (normalised) |
# | $\mathbf{Z}_M$ | `z_m`, `map_valid` | (B, P, d), (B, P) | — (zero mean, unit variance per token) |

# %%
show_source(AgentEmbedding)

# %% [markdown]
# ### Exercise 1 — the polyline embedding $\mathbf{Z}_M$ as a module
#
# Write the `forward` of `MyMapEmbedding(map_, map_mask)`: `map_` (B, P, L, F_M), `map_mask` (B, P, L) bool →
# `(z_m (B, P, d), map_valid (B, P))`, with the layers `__init__` gives you, as the list above says: divide by
# `self.scale`, zero the invalid points (`torch.where`, so that garbage there cannot leak), `self.point` on every
# point, a max-pool over the **valid** points only, ReLU, `self.out`, `self.norm`; a polyline without a valid
# point is padding (`map_valid` False, embedding exactly 0). The check loads the weights of a package
# `MapEmbedding` into yours and compares both outputs and the gradients of every weight on this notebook's
# batch; the package's version is shown after it.

# %% tags=["solution"]
class MyMapEmbedding(nn.Module):
    def __init__(self, d):
        super().__init__()
        self.register_buffer("scale", MapEmbedding(d).scale, persistent=False)  # (F_M,) channel divisors
        self.point = nn.Linear(self.scale.numel(), d)  # per-point layer
        self.out = nn.Linear(d, d)
        self.norm = nn.LayerNorm(d, elementwise_affine=False)

    def forward(self, map_, map_mask):
        ### BEGIN SOLUTION
        valid_pt = map_mask.bool()[..., None]  # (B, P, L, 1)
        x = torch.where(valid_pt, map_ / self.scale, torch.zeros(()))  # (B, P, L, F_M)
        h = self.point(x).masked_fill(~valid_pt, float("-inf"))  # (B, P, L, d)
        pooled = torch.relu(h.max(dim=2).values)  # (B, P, d): -inf of empty polylines -> 0
        valid = map_mask.bool().any(dim=-1)  # (B, P)
        return torch.where(valid[..., None], self.norm(self.out(pooled)), torch.zeros(())), valid
        ### END SOLUTION


# %% tags=["check"]
torch.manual_seed(SEED + 5)
ref_map = MapEmbedding(mcfg.d)
garbage = batch.map.masked_fill(~batch.map_mask.bool()[..., None], float("nan"))  # NaN at invalid points
check_module("MyMapEmbedding", MyMapEmbedding(mcfg.d), ref_map, garbage, batch.map_mask)
print("MyMapEmbedding matches MapEmbedding with the same weights (outputs and gradients), NaN-safe")

# %% [markdown]
# The package's version, `pcm_lite.model.encoder.MapEmbedding` (it pools before the ReLU: the two orders give the
# same numbers because ReLU is monotone, and pooling first is one pass over (B, P, d) instead of (B, P, L, d)):

# %%
show_source(MapEmbedding)

# %%
torch.manual_seed(SEED)
embed = SceneEmbedding(mcfg, cfg.features.history_steps)
z_x, z_m, agent_valid, map_valid = embed(batch)
print("Z_X", tuple(z_x.shape), f"valid agents {int(agent_valid.sum())}/{agent_valid.numel()}")
print("Z_M", tuple(z_m.shape), f"valid polylines {int(map_valid.sum())}/{map_valid.numel()}")
zm_valid = z_m[map_valid]  # (n_valid, d)
print(
    f"valid polylines: mean over dims {zm_valid.mean(-1).abs().max():.1e} (max |.|), "
    f"std over dims {zm_valid.std(-1, unbiased=False).mean():.3f}"
)

# %%
assert z_x.shape == (BATCH, cfg.features.max_agents, mcfg.d), f"Z_X has shape {tuple(z_x.shape)}"
assert z_m.shape == (BATCH, cfg.features.max_polylines, mcfg.d), f"Z_M has shape {tuple(z_m.shape)}"
assert torch.all(z_m[~map_valid] == 0) and torch.all(z_x[~agent_valid] == 0), (
    "padded tokens must be exactly zero"
)
check_close("per-polyline mean over d", zm_valid.mean(-1), torch.zeros(len(zm_valid)), atol=1e-5)
check_close("per-polyline std over d", zm_valid.std(-1, unbiased=False), torch.ones(len(zm_valid)), atol=1e-3)
# max-pool then ReLU = ReLU then max-pool (ReLU is monotone): the trick in MapEmbedding.forward
h = torch.randn(3, 7, 5)
check_close("max(ReLU(h)) = ReLU(max(h))", torch.relu(h).amax(1), torch.relu(h.amax(1)))
print("token shapes, zero padding and the per-token normalisation hold")

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.2), gridspec_kw={"width_ratios": [2.2, 1]})
ax = axes[0]
im = ax.imshow(z_m[0].detach().T, aspect="auto", cmap="coolwarm", vmin=-3, vmax=3, interpolation="nearest")
n_pad = int((~map_valid[0]).sum())
ax.set_title(f"Z_M of sample 0 ({n_pad} padded polylines = zero columns)", fontsize=9)
ax.set_xlabel("polyline index")
ax.set_ylabel("embedding dim")
fig.colorbar(im, ax=ax, shrink=0.8)
ax = axes[1]
ax.hist(zm_valid.detach().flatten().numpy(), bins=60, density=True, alpha=0.7, label="Z_M (valid polylines)")
g = np.linspace(-4, 4, 200)
ax.plot(g, np.exp(-(g**2) / 2) / np.sqrt(2 * np.pi), "k--", label="N(0, 1)")
ax.set_title("values of Z_M vs a standard Gaussian", fontsize=9)
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(FIG_DIR / "03_map_embedding.png", dpi=100)
plt.show()


# %% [markdown]
# The histogram is *not* a Gaussian: the values of $\mathbf{Z}_M$ are normalised per token (mean 0, variance 1 over
# its $d$ dims), not shaped. What this means for the intervention (which puts true $\mathcal{N}(0, I)$ samples in
# place of some dims) is the topic of notebook 04.

# %% [markdown]
# ## 3. Cross-attention to learned latents: the Perceiver idea
#
# **Idea.** Full self-attention over $N = A + P$ tokens compares every token with every other: $N^2$ scores per head
# and layer. A Perceiver (Jaegle et al., 2021) keeps a small **latent array** of $N_\ell$ learned vectors. One
# *cross-attention* layer lets the latents read the tokens (queries = latents, keys/values = tokens: $N_\ell \cdot N$
# scores), then *self-attention* layers mix the latents among themselves ($N_\ell^2$ scores, independent of $N$). The
# output $\mathbf{C}\in\mathbb{R}^{N_\ell\times d}$ has a fixed size whatever the number of tokens (the paper's
# $\mathbf{C}\in\mathbb{R}^{d\times h}$: "$d$ the spatial latent dimension", our `num_latents`, "$h$ the hidden
# dimension", our `d`). PCM: 1 cross- then 2 self-attention layers (Section IV-B).
#
# Each layer is a pre-LayerNorm transformer block, $x \leftarrow x + \mathrm{Attn}(\mathrm{LN}(x), \mathrm{LN}(kv))$, then
# $x \leftarrow x + \mathrm{FFN}(\mathrm{LN}(x))$. A learned *modality embedding* (one vector for agent tokens, one for
# map tokens) is added to the tokens so that the encoder can tell the two kinds apart.
#
# | symbol | code | shape |
# | --- | --- | --- |
# | latent array | `PerceiverEncoder.latents` | (N_ℓ = `num_latents`, d) |
# | token set $[\mathbf{Z}_X; \mathbf{Z}_M]$ | `tokens`, `valid` | (B, A + P, d), (B, A + P) |
# | context $\mathbf{C}$ | returned `C` | (B, N_ℓ, d) |
# | cross-attention weights | `attn["cross"][0]` | (B, H, N_ℓ, A + P) |
#
# The two cells below show the package's `pcm_lite.model.attention.AttentionBlock` (one layer) and
# `pcm_lite.model.encoder.PerceiverEncoder` (the latents, the modality embedding and the layer stack).

# %%
show_source(AttentionBlock)

# %%
show_source(PerceiverEncoder)

# %%
torch.manual_seed(SEED)
g_theta1 = PerceiverEncoder(mcfg).eval()
with torch.no_grad():
    C, enc_attn = g_theta1(z_x, z_m, agent_valid, map_valid, return_attn=True)
cross = enc_attn["cross"][0]  # (B, H, N_l, A + P)
A_ = cfg.features.max_agents
print(
    "C",
    tuple(C.shape),
    "| cross-attention",
    tuple(cross.shape),
    "| self-attention",
    [tuple(a.shape) for a in enc_attn["self"]],
)
tok_valid = torch.cat([agent_valid, map_valid], 1)  # (B, A + P)
print(f"weight on padded tokens: {cross.masked_select(~tok_valid[:, None, None, :]).abs().max():.1e}")

# %%
assert C.shape == (BATCH, mcfg.num_latents, mcfg.d), f"C has shape {tuple(C.shape)}"
check_close("cross-attention rows sum to 1", cross.sum(-1), torch.ones(cross.shape[:-1]), atol=1e-5)
assert torch.all(cross.masked_select(~tok_valid[:, None, None, :]) == 0), "padded tokens must get zero weight"
assert torch.isfinite(C).all(), "C must be finite"
print("C has a fixed size; padded tokens get exactly zero attention")

# %%
w0 = cross[0].mean(0)  # (N_l, A + P), averaged over heads
fig, ax = plt.subplots(figsize=(10, 3))
im = ax.imshow(w0, aspect="auto", cmap="magma", interpolation="nearest")
ax.axvline(A_ - 0.5, color="cyan", lw=1)
ax.text(A_ / 2, -1.2, "agents", ha="center", color="C0", fontsize=8)
ax.text(A_ + (w0.shape[1] - A_) / 2, -1.2, "polylines", ha="center", color="C0", fontsize=8)
ax.set_xlabel("token (agents, then polylines); black columns = padded")
ax.set_ylabel("latent")
ax.set_title(
    "untrained encoder: cross-attention of the latents over the tokens, sample 0", fontsize=9, pad=14
)
fig.colorbar(im, ax=ax, shrink=0.8)
fig.tight_layout()
fig.savefig(FIG_DIR / "03_cross_attention.png", dpi=100)
plt.show()


# %% [markdown]
# Before training the weights are nearly uniform over the valid tokens (each latent spreads its attention) and exactly
# zero on the padded ones (black columns). After training (notebook 07) the latents specialise.

# %% [markdown]
# ## 4. Cost: Perceiver against full self-attention
#
# **Idea.** Count multiply-adds (MACs; 1 MAC = 2 FLOPs) of one attention layer with $L_q$ queries, $L_k$ keys, width
# $d$: the projections cost $\propto (L_q + L_k)\,d^2$ and the scores plus the weighted sum $2\,L_q L_k d$. For the
# encoder with $N$ tokens and 3 layers:
#
# * **full self-attention**: 3 layers with $L_q = L_k = N$: the $N^2 d$ term dominates as $N$ grows;
# * **Perceiver**: 1 cross layer ($L_q = N_\ell$, $L_k = N$) plus 2 self layers over the latents ($N_\ell^2$):
#   linear in $N$.
#
# We count FLOPs with `torch.utils.flop_counter.FlopCounterMode` and time forward passes (no gradient), for 16 agents
# and 64 … 384 polylines. Caveat we measured: in this torch version the counter does **not** see the fused CPU
# attention kernel, so we count on the explicit path (`return_attn=True`, the same maths); wall times use the fused
# path. Wall times on a shared machine are noisy: the plot shows the median of `COST_REPEATS` calls.
#
# **Predict, then run.** Going from 64 to 384 polylines multiplies the tokens by about 5. By about how much will
# the Perceiver's FLOPs grow with 32 latents, and will 192 latents always be cheaper than full self-attention?

# %% tags=["instructor"]
# **Answer.** Much less than 5×: only the one cross-attention layer sees the tokens, and its cost is linear in
# $N$; the two latent self-attention layers do not depend on $N$ at all (the printed growth exponent is well below 1).
# And no: with 192 latents the Perceiver costs *more* than full self-attention below about 200 tokens — latents
# pay off only when there are more tokens than latents.

# %%
class FullSelfAttention(nn.Module):
    # the baseline: 1 + 2 = 3 self-attention blocks over all N tokens (same width, heads and FFN)
    def __init__(self, cfg, n_layers):
        super().__init__()
        self.blocks = nn.ModuleList(
            AttentionBlock(cfg.d, cfg.num_heads, cfg.ff_mult) for _ in range(n_layers)
        )

    def forward(self, tokens, valid, return_attn=False):
        x = tokens
        for blk in self.blocks:
            x, _ = blk(x, None, valid, return_attn)
        return x


def count_flops(mdl, args):
    # forward FLOPs only; the counter's module hooks need grad mode on (they fail in no_grad / inference_mode)
    with torch.enable_grad(), FlopCounterMode(display=False) as counter:
        mdl(*args, True)  # return_attn=True: the explicit attention path, which the counter sees
    return counter.get_total_flops()


def median_ms(mdl, args, repeats):
    mdl(*args)  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        mdl(*args)
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


repeats = COST_REPEATS * (3 if FULL else 1)
n_layers = mcfg.enc_cross_layers + mcfg.enc_self_layers
torch.manual_seed(SEED)
models = {"full self-attention": FullSelfAttention(mcfg, n_layers).eval()}
for n_lat in COST_LATENTS:
    models[f"Perceiver, {n_lat} latents"] = PerceiverEncoder(
        dataclasses.replace(mcfg, num_latents=n_lat)
    ).eval()
cost = {name: {"N": [], "gflop": [], "ms": []} for name in models}
t_start = time.perf_counter()
for P in COST_POLYLINES:
    zx = torch.randn(COST_BATCH, COST_AGENTS, mcfg.d)
    zm = torch.randn(COST_BATCH, P, mcfg.d)
    va = torch.ones(COST_BATCH, COST_AGENTS, dtype=torch.bool)
    vm = torch.ones(COST_BATCH, P, dtype=torch.bool)
    for name, mdl in models.items():
        if name.startswith("full"):
            args = (torch.cat([zx, zm], 1), torch.cat([va, vm], 1))  # one token set of N tokens
        else:
            args = (zx, zm, va, vm)
        cost[name]["N"].append(COST_AGENTS + P)
        cost[name]["gflop"].append(count_flops(mdl, args) / 1e9 / COST_BATCH)  # per sample
        with torch.inference_mode():
            cost[name]["ms"].append(median_ms(mdl, args, repeats))
print(
    f"measured in {time.perf_counter() - t_start:.1f} s (d = {mcfg.d}, batch {COST_BATCH}, {repeats} repeats)"
)
print(f"{'model':>26} " + " ".join(f"N={n:>4}" for n in cost["full self-attention"]["N"]))
for name, c in cost.items():
    print(f"{name + ' MFLOP':>26} " + " ".join(f"{1e3 * g:6.1f}" for g in c["gflop"]))
for name, c in cost.items():
    print(f"{name + ' ms':>26} " + " ".join(f"{t:6.2f}" for t in c["ms"]))

# %%
full, perc = cost["full self-attention"], cost[f"Perceiver, {COST_LATENTS[0]} latents"]
N = np.array(full["N"], dtype=float)
# growth exponent of FLOPs in N between the smallest and the largest token count
slope = lambda y: math.log(y[-1] / y[0]) / math.log(N[-1] / N[0])
print(
    f"FLOP growth exponent: full self-attention {slope(full['gflop']):.2f}, "
    f"Perceiver {slope(perc['gflop']):.2f}"
)
inc_full = np.diff(full["gflop"]) / np.diff(N)  # FLOPs of one extra token, between measured points
inc_perc = np.diff(perc["gflop"]) / np.diff(N)
assert np.all(np.diff(inc_full) > 0), "full self-attention: each extra token should cost more (the N^2 term)"
check_close(
    "Perceiver: every extra token costs the same (linear in N)",
    inc_perc,
    np.full(len(inc_perc), inc_perc[0]),
    rtol=1e-6,
)
assert full["gflop"][-1] > perc["gflop"][-1], "at the largest N the Perceiver should need fewer FLOPs"

# %%
fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
for name, c in cost.items():
    axes[0].plot(c["N"], np.array(c["gflop"]) * 1e3, "o-", label=name)
    axes[1].plot(c["N"], c["ms"], "o-", label=name)
axes[0].set_ylabel("MFLOP per sample (FlopCounterMode)")
axes[1].set_ylabel(f"median wall time (ms), batch {COST_BATCH}")
for ax in axes:
    ax.set_xlabel(f"tokens N = {COST_AGENTS} agents + polylines")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
axes[0].set_title(f"FLOPs, d = {mcfg.d}", fontsize=9)
axes[1].set_title(f"wall time, {n_threads} thread(s), shared machine: noisy", fontsize=9)
fig.tight_layout()
fig.savefig(FIG_DIR / "03_cost.png", dpi=100)
plt.show()


# %% tags=["hide-input"]
big = cost[f"Perceiver, {COST_LATENTS[-1]} latents"]
dearer = [n for n, b, f in zip(N, big["gflop"], full["gflop"]) if b > f]  # token counts where latents cost more
if dearer:
    crossing = (f"with {COST_LATENTS[-1]} latents the Perceiver costs *more* than full self-attention up to "
                f"$N = {int(max(dearer))}$ of the measured token counts")
else:
    crossing = f"with {COST_LATENTS[-1]} latents the Perceiver is cheaper at every measured $N$"
display(Markdown(rf"""
**What this run measured** (FLOPs are exact counts, times one noisy run; $d = {mcfg.d}$). At $N = {int(N[-1])}$
tokens full self-attention needs {1e3 * full['gflop'][-1]:.1f} MFLOP per sample, the Perceiver with
{COST_LATENTS[0]} latents {1e3 * perc['gflop'][-1]:.1f} MFLOP ({full['gflop'][-1] / perc['gflop'][-1]:.1f}×
fewer) and with {COST_LATENTS[-1]} latents {1e3 * big['gflop'][-1]:.1f} MFLOP. From $N = {int(N[0])}$ to
${int(N[-1])}$ the full model's FLOPs grow with exponent {slope(full['gflop']):.2f}, not yet 2: at this width the
projections and feed-forward layers (linear in $N$) are still a large share, and the $N^2 d$ term takes over as
$N$ grows. The Perceiver's grow with exponent {slope(perc['gflop']):.2f}: its latent self-attention does not
depend on $N$ at all. Note the crossing: {crossing} -- latents pay off only when there are more tokens than
latents. Wall times ({n_threads} thread(s), median of {repeats} calls) follow the same order: at
$N = {int(N[-1])}$, {full['ms'][-1]:.1f} ms for full self-attention against {perc['ms'][-1]:.1f} ms for
{COST_LATENTS[0]} latents; on another machine they differ, the order should not.
"""))

# %% [markdown]
# The paper-scale preset has $32 + 384 = 416$ tokens (the paper's 384 polylines, `pcm_lite`'s 32 agents) and
# 192 latents (`pcm_lite`'s choice; the paper gives no number): past the crossing.

# %% [markdown]
# ## 5. Masks: padded tokens must not matter
#
# **Idea.** A batch stacks scenes with different numbers of agents and polylines, so most scenes are padded. Two things
# must hold: (1) a padded token — whatever garbage its features hold — changes nothing, and (2) a sample whose tokens
# are *all* padded still gets a finite context. `pcm_lite` does (1) twice over: masked entries are replaced by zeros
# *before* the first layer (`torch.where`, so even NaN cannot leak through a matmul), and padded tokens are removed from
# attention by the key padding mask (their scores become $-\infty$, their weights 0).
#
# Test (1): mask polyline `j` of sample 0, then fill its features with NaN and huge numbers: $\mathbf{C}$ must not
# change at all. As a control, change a *valid* polyline: $\mathbf{C}$ must change.
#
# **Predict, then run.** If padded polylines were only zeroed (no key padding mask), would $\mathbf{C}$ still be
# unchanged when we add more padding?

# %% tags=["instructor"]
# **Answer.** No. A zero token is still a key: it gets the score $q \cdot (W_K\,\mathrm{LN}(0) + b_K)$, a share of
# the softmax, and adds its value to the output, so more padding would dilute the attention to the real tokens.
# Zeroing protects the matmuls from NaN; only the mask removes the token from the softmax.

# %%
def context_of(b):
    with torch.no_grad():
        return g_theta1(*embed(b))[0]


j = int(map_valid[0].nonzero()[0])  # a valid polyline of sample 0
base = copy.deepcopy(batch)
base.map_mask[0, j] = False  # polyline j is now padding
garbage = copy.deepcopy(base)
garbage.map[0, j] = float("nan")
garbage.map[0, j, ::2] = 1e9
garbage.agents[0, 1, ~garbage.agents_mask[0, 1]] = float("nan")  # an agent's invalid steps too
control = copy.deepcopy(base)
k_ = int(map_valid[0].nonzero()[1])
control.map[0, k_, :, :2] += 5.0  # move a valid polyline by 5 m
C_base, C_garbage, C_control = context_of(base), context_of(garbage), context_of(control)
print(f"garbage in a masked polyline: max |dC| = {(C_base - C_garbage).abs().max():.1e}")
print(f"a valid polyline moved 5 m:   max |dC| = {(C_base - C_control).abs().max():.1e}")

# %%
assert torch.equal(C_base, C_garbage), "garbage in a masked polyline changed C: masking leaks"
assert (C_base - C_control).abs().max() > 1e-4, "moving a valid polyline should change C"
assert torch.equal(C_base[1:], C_garbage[1:]), "other samples must not be affected"
print("masked garbage changes nothing (bit for bit); a valid polyline does")

# %% [markdown]
# **The all-masked row.** If *every* key of a query is masked, the softmax is over nothing: all scores are $-\infty$ and
# $e^{-\infty}/\sum e^{-\infty} = 0/0$ = NaN. Below: the explicit softmax gives NaN; what the fused kernel returns is
# version-dependent (we print it); the package does not rely on either. `MultiHeadAttention` lets such a row attend to
# the padding and then multiplies its output (and weights) by 0: the latents keep only their residual, so the context of
# an empty scene is computed from the learned latents alone — the same for every empty scene.

# %%
s = torch.full((1, 3), float("-inf"))  # one query whose 3 keys are all masked
print("explicit softmax over all-masked scores:", s.softmax(-1))
qq, kk, vv = torch.randn(1, 1, 1, 4), torch.randn(1, 1, 3, 4), torch.randn(1, 1, 3, 4)
fused = F.scaled_dot_product_attention(qq, kk, vv, attn_mask=torch.zeros(1, 1, 1, 3, dtype=torch.bool))
print(f"fused kernel, torch {torch.__version__}:", fused.flatten())

empty = copy.deepcopy(batch)
empty.agents_mask[:2] = False  # samples 0 and 1: nothing valid at all
empty.map_mask[:2] = False
empty.map[1] = float("nan")  # and garbage in sample 1
C_empty = context_of(empty)
with torch.no_grad():
    _, attn_empty = g_theta1(*embed(empty), return_attn=True)
print(
    "C finite:",
    bool(torch.isfinite(C_empty).all()),
    "| cross-attention weights of sample 0 sum to",
    float(attn_empty["cross"][0][0].sum()),
)

# %%
assert torch.isfinite(C_empty).all(), "an empty scene must give a finite context"
assert torch.equal(C_empty[0], C_empty[1]), "two empty scenes should get the same (latents-only) context"
assert float(attn_empty["cross"][0][:2].abs().sum()) == 0.0, "an empty scene attends to nothing"
check_close("other samples unchanged", C_empty[2:], context_of(batch)[2:])
print("empty scenes get a finite, latents-only context; the rest of the batch is untouched")


# %% [markdown]
# ## 6. Exercises
#
# Exercise 1 stood in section 2. Each exercise has a cell for your code (between the `BEGIN/END SOLUTION` lines) and a
# check cell below it: run both.

# %% [markdown]
# ### Exercise 2 — masked scaled dot-product attention
#
# Write `masked_attention(q, k, v, key_valid)` for `q` (B, H, L_q, d_k), `k`, `v` (B, H, L_k, d_k) and `key_valid`
# (B, L_k) bool. Return `(out, weights)`: `out` (B, H, L_q, d_k) and the weights (B, H, L_q, L_k). Masked keys must get
# weight exactly 0, and a sample whose keys are *all* masked must get `out = 0` and weights 0 (the package's guard),
# not NaN. Hint: `masked_fill` with `-inf`, then take care of the empty rows (`torch.nan_to_num` or `torch.where`).
# The check compares with `F.scaled_dot_product_attention(q, k, v, attn_mask=...)` on the samples with valid keys.

# %% tags=["solution"]
def masked_attention(q, k, v, key_valid):
    ### BEGIN SOLUTION
    d_k = q.shape[-1]
    scores = q @ k.transpose(-2, -1) / math.sqrt(d_k)  # (B, H, L_q, L_k)
    mask = key_valid[:, None, None, :]  # (B, 1, 1, L_k)
    scores = scores.masked_fill(~mask, float("-inf"))
    weights = torch.nan_to_num(scores.softmax(dim=-1), nan=0.0)  # all-masked rows: 0/0 -> 0
    out = weights @ v  # (B, H, L_q, d_k)
    return out, weights
    ### END SOLUTION


# %% tags=["check"]
gen = torch.Generator().manual_seed(SEED + 1)
qt = torch.randn(3, 2, 5, 8, generator=gen)  # (B, H, L_q, d_k)
kt, vt = torch.randn(3, 2, 7, 8, generator=gen), torch.randn(3, 2, 7, 8, generator=gen)  # (B, H, L_k, d_k)
kv = torch.rand(3, 7, generator=gen) > 0.4  # (B, L_k)
kv[0, 0], kv[1, 3] = True, True
kv[2] = False  # sample 2: every key masked
got_out, got_w = masked_attention(qt, kt, vt, kv)
assert got_out.shape == (3, 2, 5, 8) and got_w.shape == (3, 2, 5, 7), (
    f"shapes {tuple(got_out.shape)}, {tuple(got_w.shape)}; expected (3, 2, 5, 8) and (3, 2, 5, 7)"
)
want = F.scaled_dot_product_attention(qt[:2], kt[:2], vt[:2], attn_mask=kv[:2, None, None, :])
check_close(
    "masked_attention output vs torch (samples with valid keys)", got_out[:2], want, rtol=1e-4, atol=1e-5
)
assert torch.all(got_w[:2].masked_select(~kv[:2, None, None, :]) == 0), (
    "masked keys must get weight exactly 0"
)
check_close("weights rows sum to 1", got_w[:2].sum(-1), torch.ones(2, 2, 5), atol=1e-5)
assert torch.isfinite(got_out).all(), "all-masked sample gives NaN: guard the empty rows"
assert torch.all(got_out[2] == 0) and torch.all(got_w[2] == 0), (
    "an all-masked sample must give out = 0, weights = 0"
)
print("masked_attention matches torch and guards empty rows")


# %% [markdown]
# ### Exercise 3 — count the cost of attention
#
# Write `attention_macs(L_q, L_k, d)`: the multiply-adds of **one** `MultiHeadAttention` call (one sample) with $L_q$
# queries, $L_k$ keys and width $d$ — the four projections $\mathbf{W}_Q$ ($L_q$ rows), $\mathbf{W}_K$, $\mathbf{W}_V$
# ($L_k$ rows each), $\mathbf{W}_O$ ($L_q$ rows), each $d\times d$, plus the scores $\mathbf{Q}\mathbf{K}^\top$ and the
# weighted sum $\mathbf{A}\mathbf{V}$ over all heads (the number of heads cancels out). Ignore biases, softmax and
# scaling. The check compares with what `FlopCounterMode` measures (FLOPs / 2). Then use it to fill `ratio_paper`:
# how many times more attention MACs a full self-attention layer over $N = 32 + 384$ tokens costs than the Perceiver's
# cross-attention layer with 192 latents over the same tokens, at $d = 240$ (the paper-scale preset: the paper's
# $d$ and 384 polylines; 32 agents and 192 latents are `pcm_lite`'s choices, the paper gives neither).

# %% tags=["solution"]
def attention_macs(L_q, L_k, d):
    ### BEGIN SOLUTION
    projections = (2 * L_q + 2 * L_k) * d * d  # W_Q and W_O on the queries, W_K and W_V on the keys
    scores_and_sum = 2 * L_q * L_k * d  # Q K^T and A V, summed over heads (H * d_k = d)
    return projections + scores_and_sum
    ### END SOLUTION


N_paper = 32 + 384
### BEGIN SOLUTION
ratio_paper = attention_macs(N_paper, N_paper, 240) / attention_macs(192, N_paper, 240)
### END SOLUTION
print(f"full self-attention / Perceiver cross-attention at paper size: {ratio_paper:.2f}x")


# %% tags=["check"]
def measured_macs(L_q, L_k, d, heads=4):
    mha_t = MultiHeadAttention(d, heads).eval()
    with FlopCounterMode(display=False) as fc:
        mha_t(torch.randn(1, L_q, d), torch.randn(1, L_k, d), return_attn=True)  # explicit path: all counted
    return fc.get_total_flops() // 2


for L_q, L_k, d in [(3, 5, 8), (32, 80, 64), (10, 10, 16), (192, 416, 240)]:
    got, want = attention_macs(L_q, L_k, d), measured_macs(L_q, L_k, d)
    assert got == want, f"attention_macs({L_q}, {L_k}, {d}) = {got}, FlopCounterMode says {want}"
want_ratio = measured_macs(N_paper, N_paper, 240) / measured_macs(192, N_paper, 240)
check_close("ratio_paper", ratio_paper, want_ratio, rtol=1e-9)
print("attention_macs matches FlopCounterMode; ratio ok")

# %% [markdown]
# ## 7. Summary
#
# - **Attention** is $\texttt{Softmax}(\mathbf{Q}\mathbf{K}^\top/\sqrt{d_k})\mathbf{V}$ (Eq. 4); multi-head attention runs
#   it in $H$ slices of the width. `pcm_lite.model.attention.MultiHeadAttention` has a fused path and an explicit one (for the
#   weights), and a guard for all-masked rows.
# - **Tokens**: `AgentEmbedding` ($\mathbf{Z}_X$: one `Linear + ReLU` over each agent's flattened history) and
#   `MapEmbedding` ($\mathbf{Z}_M$: per-point layer, masked max-pool, second layer, LayerNorm: each polyline token has
#   mean 0 and variance 1 over its dims).
# - **Perceiver** (`PerceiverEncoder`, $g_{\theta_1}$): learned latents read the tokens once (cross-attention), then
#   attend to each other twice; $\mathbf{C}$ has a fixed size and the cost grows linearly in the number of tokens
#   (section 4's measurement gives the FLOPs against full self-attention).
# - **Masks**: padded tokens are zeroed before any layer and removed from attention; empty scenes get a finite context.
#
# **Next.** Notebook 04 splits $\mathbf{Z}_M$ into $\mathbf{Z}_M^+$ and $\mathbf{Z}_M^-$ and intervenes on the latter before
# this encoder runs; notebook 05 decodes $\mathbf{C}$ with ODE rollouts as queries. Both import the encoder from
# `pcm_lite.model.encoder` and the attention blocks from `pcm_lite.model.attention`.
#
# ## Further reading
#
# - Vaswani et al., *Attention Is All You Need*, NeurIPS 2017; the annotated transformer (harvardnlp) for a line-by-line
#   reading.
# - Jaegle et al., *Perceiver: General Perception with Iterative Attention*, ICML 2021 (the latent array); Perceiver IO
#   (ICLR 2022).
# - Nayakanti et al., *Wayformer*, ICRA 2023: scene encoders for motion forecasting, early fusion and latent queries.
# - Qi et al., *PointNet*, CVPR 2017: the max-pool over points used by `MapEmbedding`.
# - PyTorch docs: `torch.nn.functional.scaled_dot_product_attention`, `torch.utils.flop_counter.FlopCounterMode`.
