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
# # 04 · Intervention-based disentanglement: do($\mathbf{Z}_M^-$)
#
# A model trained in one city learns everything that helps it there — including things that are true *only* there:
# the spacing of parking stall ticks, where driveways are, how bike lanes are painted. In a new city those cues
# mislead it. PCM's answer is an **intervention**: it declares part of the map embedding domain-specific and, during
# training, replaces that part with random noise, while asking the prediction not to change. What the decoder can
# still use is, by construction, what survives the intervention. This notebook takes the idea apart: the causal
# picture, the split at $k$, the noise, the intervention loss of Eq. (5), what it does to the context features — and
# a toy experiment that shows when it helps and when it does not.
#
# **Learning goals**
# - read the structural-causal-model picture behind PCM and say what $do(\mathbf{Z}_M^-)$ cuts;
# - split $\mathbf{Z}_M$ at $k$ into $\mathbf{Z}_M^+$ and $\mathbf{Z}_M^-$ and intervene reproducibly with a `torch.Generator`;
# - compute the intervention loss $\mathcal{L}_{do}$ (Eq. 5) with a mask;
# - measure how the context $\tilde{\mathbf{C}}$ departs from $\mathbf{C}$ as $k$ goes from 0 to 1, and check that the
#   original branch is untouched and that the intervened branch exists only while training.
#
# **Prerequisites**: notebook 03 (the embeddings $\mathbf{Z}_X$, $\mathbf{Z}_M$ and the encoder $g_{\theta_1}$); basic
# probability (a standard Gaussian). No causality background needed.
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026), Section III-C (Disentangled scene encoder: "the first $k$ percent of latent
# features … domain-invariant", the intervention $do(\mathbf{Z}_M^-)$ with standard-Gaussian samples), Eq. (5)
# (intervention loss) of III-E, and the choice $k = 0.5$, $\lambda = 1$ of IV-B. Code: `pcm_lite.model.disentangle`,
# `pcm_lite.model.pcm`, `pcm_lite.model.losses`.
#
# **Run time**: about 14 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. `FULL=True` (paper
# sizes, through papermill) takes longer.

# %%
import os

# before torch is imported: idle OpenMP threads sleep instead of spinning. With 2 threads on 2 cores that
# other programs also use, spinning made small-tensor code (ODE rollouts) 10-35x slower in our tests.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Markdown, display
from matplotlib.patches import FancyArrowPatch
from torch import nn

from pcm_lite import paths
from pcm_lite.config import lite, paper
from pcm_lite.data.dataset import sample_batch
from pcm_lite.experiments.shipped import load_shipped
from pcm_lite.model import disentangle, losses
from pcm_lite.model.encoder import PerceiverEncoder, SceneEmbedding
from pcm_lite.model.pcm import PCM, build_model
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (weights, batch choice, intervention noise, toy data)
FULL: bool = False  # True: paper sizes (d = 240, 384 polylines x 20 points, 192 latents)
THREADS: int = 0  # torch CPU threads; 0 = $PCM_LITE_THREADS or 2 (the course laptop)
CITY: str = ""  # city under data/sample/ ("" = the first found); a random batch if none is bundled
DATA_DIR: str = ""  # or any ScenarioNet folder (overrides CITY), e.g. real data
BATCH: int = 8  # samples in the demo batch
K: float = 0.5  # fraction k of Z_M's dims that are domain-invariant (paper: 0.5)
K_GRID: list = [0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0]  # k values of the C-vs-C~ sweep
TOY_STEPS: int = 150  # full-batch Adam steps per toy model
TOY_SAMPLES: int = 1000  # training samples of the toy regression
TOY_SEEDS: int = 2  # seeds per toy variant (the table shows each)
TOY_LAMBDA: float = 1.0  # weight of the toy's intervention loss (the paper's lambda = 1)

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS or None)
cfg = paper() if FULL else lite()
mcfg = dataclasses.replace(cfg.model, k=K)
FIG_DIR = paths.generated_figures_dir()  # git-ignored
print(f"preset {cfg.name}: d = {mcfg.d}, k = {mcfg.k}, latents = {mcfg.num_latents}; threads = {n_threads}")


# %%
batch, source = sample_batch(
    BATCH, cfg.features, torch.Generator().manual_seed(SEED), city=CITY, data_dir=DATA_DIR
)
print(f"batch from {source}: map {tuple(batch.map.shape)}")


# %% [markdown]
# ## 1. The causal picture
#
# **Idea.** A *structural causal model* (SCM) writes each variable as a function of its causes; arrows point from
# cause to effect. For a map seen by the encoder:
#
# * the **scene** $S$ — lanes, the junction ahead, the road's curvature — causes the part of the embedding that matters
#   for the future, $\mathbf{Z}_M^+$, and through it the prediction $\mathbf{Y}$;
# * the **domain** $D$ (the city: its painting conventions, parking ticks, driveway spacing — see
#   `data/sample/README.md` for how our synthetic cities differ) causes a domain-specific part $\mathbf{Z}_M^-$;
# * nothing *forces* a trained network to ignore $\mathbf{Z}_M^-$: in the training city it may correlate with the
#   future (the dashed arrow), a shortcut that breaks in the next city.
#
# The intervention $do(\mathbf{Z}_M^-)$ sets $\mathbf{Z}_M^-$ by hand — here to samples $\boldsymbol\epsilon\sim\mathcal{N}(0, I)$ —
# which cuts every arrow *into* $\mathbf{Z}_M^-$, the one from $D$ included. If the prediction made from the intervened
# features equals the original one (that is what $\mathcal{L}_{do}$ of Eq. 5 asks), the prediction cannot depend on
# $\mathbf{Z}_M^-$, and so not on $D$ through it. Which dims are "+" and which are "−" is not discovered: PCM
# *declares* the first $k$ fraction of the dims invariant, and training has to put what matters there.

# %%
def draw_dag(ax, intervened):
    pos = {
        "D": (0.0, 1.0),
        "S": (0.0, 0.0),
        "Z+": (1.3, 0.0),
        "Z-": (1.3, 1.0),
        "Y": (2.6, 0.5),
        "eps": (1.3, 1.75),
    }
    label = {
        "D": "domain D\n(city)",
        "S": "scene S",
        "Z+": r"$Z_M^+$",
        "Z-": r"$Z_M^-$",
        "Y": "prediction\nY",
        "eps": r"$\epsilon\sim\mathcal{N}(0, I)$",
    }
    edges = [("S", "Z+", "k", "-"), ("Z+", "Y", "k", "-"), ("Z-", "Y", "tab:red", "--")]
    edges.append(("D", "Z-", "0.75" if intervened else "k", ":" if intervened else "-"))
    if intervened:
        edges.append(("eps", "Z-", "tab:blue", "-"))
    for a, b, color, style in edges:
        ax.add_patch(
            FancyArrowPatch(
                pos[a],
                pos[b],
                arrowstyle="-|>",
                mutation_scale=14,
                color=color,
                ls=style,
                lw=1.6,
                shrinkA=22,
                shrinkB=22,
            )
        )
    for n, (x, y) in pos.items():
        if n == "eps" and not intervened:
            continue
        face = "#dbe9f6" if n == "Z-" and intervened else "white"
        ax.text(
            x,
            y,
            label[n],
            ha="center",
            va="center",
            fontsize=9,
            bbox=dict(boxstyle="round,pad=0.4", fc=face, ec="k"),
        )
    if intervened:
        ax.text(0.65, 1.0, "✗", color="tab:red", fontsize=18, ha="center", va="center")
        ax.set_title(r"$do(Z_M^-)$: D's arrow is cut, $Z_M^-$ is noise", fontsize=9)
    else:
        ax.set_title("observational: D reaches Y through a shortcut", fontsize=9)
    ax.text(2.05, 0.9, "shortcut?", color="tab:red", fontsize=8)
    ax.set_xlim(-0.5, 3.1)
    ax.set_ylim(-0.4, 2.1)
    ax.axis("off")


fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
draw_dag(axes[0], intervened=False)
draw_dag(axes[1], intervened=True)
fig.tight_layout()
fig.savefig(FIG_DIR / "04_scm.png", dpi=100)
plt.show()


# %% [markdown]
# ## 2. The split at $k$
#
# **Idea.** "We set the first $k$ percent of latent features to be domain-invariant and the remaining to be
# domain-variant" (Section III-C). Each polyline token of width $d$ is cut after $n_+ = \mathrm{round}(k d)$ dims:
#
# $$\mathbf{Z}_M = [\,\mathbf{Z}_M^+ \mid \mathbf{Z}_M^-\,],\qquad \mathbf{Z}_M^+ = \mathbf{Z}_M[\dots, :n_+],\qquad
# \mathbf{Z}_M^- = \mathbf{Z}_M[\dots, n_+:].$$
#
# Where the paper is silent, `pcm_lite` rounds half up ($k = 0.5$ of $d = 240$ keeps 120 dims), $k = 1$ replaces
# nothing and $k = 0$ replaces everything. The two cells after the table show the package's
# `pcm_lite.model.disentangle.num_invariant` and `split`.
#
# | symbol | code | shape |
# | --- | --- | --- |
# | $\mathbf{Z}_M$ | `z_m` | (B, P, d) |
# | $k$, $n_+$ | `cfg.k`, `disentangle.num_invariant(d, k)` | scalar, int |
# | $\mathbf{Z}_M^+$, $\mathbf{Z}_M^-$ | `z_plus`, `z_minus` | (B, P, n_+), (B, P, d − n_+) |
# | $\boldsymbol\epsilon$ | `eps` | (B, P, d − n_+), i.i.d. $\mathcal{N}(0, 1)$ |
# | $\tilde{\mathbf{Z}}_M = [\mathbf{Z}_M^+ \mid \boldsymbol\epsilon]$ | `z_m_do` | (B, P, d) |

# %%
show_source(disentangle.num_invariant)

# %%
show_source(disentangle.split)

# %%
torch.manual_seed(SEED)
model = PCM(mcfg, cfg.features.history_steps, cfg.features.future_steps).eval()
with torch.no_grad():
    z_x, z_m, agent_valid, map_valid = model.embed(batch)
z_plus, z_minus = disentangle.split(z_m, K)
print(f"Z_M {tuple(z_m.shape)} -> Z_M^+ {tuple(z_plus.shape)}, Z_M^- {tuple(z_minus.shape)}")
print("k:         " + " ".join(f"{k:6.3f}" for k in K_GRID))
for d in (64, 240):
    print(f"n_+ (d={d:3d}) " + " ".join(f"{disentangle.num_invariant(d, k):6d}" for k in K_GRID))

# %%
n_plus = disentangle.num_invariant(mcfg.d, K)
assert z_plus.shape[-1] == n_plus and z_minus.shape[-1] == mcfg.d - n_plus, (
    "the split must keep round(k d) dims"
)
assert torch.equal(torch.cat([z_plus, z_minus], -1), z_m), "[Z+ | Z-] must give back Z_M"
assert disentangle.num_invariant(240, 0.5) == 120 and disentangle.num_invariant(7, 0.5) == 4, "round half up"
print(f"k = {K}: {n_plus} invariant and {mcfg.d - n_plus} variant dims")


# %% [markdown]
# ## 3. The intervention $do(\mathbf{Z}_M^-)$
#
# **Idea.** "Assuming latent features follow multivariate Gaussian distribution, we construct an intervention set
# with data sampled from standard Gaussian distribution" (Section III-C):
#
# $$\tilde{\mathbf{Z}}_M = [\,\mathbf{Z}_M^+ \mid \boldsymbol\epsilon\,],\qquad \boldsymbol\epsilon \sim \mathcal{N}(0, I)
# \ \text{drawn independently per sample, polyline and dim.}$$
#
# The noise comes from an explicit `torch.Generator` when one is given, so an intervention can be replayed exactly;
# it carries no gradient, so the gradient of $\tilde{\mathbf{Z}}_M$ flows only through $\mathbf{Z}_M^+$.
# The package's `pcm_lite.model.disentangle.intervene(z_m, k, generator)` does this. Below we test its three
# promises; you write it yourself in Exercise 2, and its source is shown right after that exercise's check.

# %%
z_do_a = disentangle.intervene(z_m, K, torch.Generator().manual_seed(SEED))
z_do_b = disentangle.intervene(z_m, K, torch.Generator().manual_seed(SEED))  # same seed: same noise
z_do_c = disentangle.intervene(z_m, K, torch.Generator().manual_seed(SEED + 1))  # another seed
print(
    "same seed, same Z~:", torch.equal(z_do_a, z_do_b), "| other seed, same Z~:", torch.equal(z_do_a, z_do_c)
)
print("Z_M^+ untouched:", torch.equal(z_do_a[..., :n_plus], z_m[..., :n_plus]))

# gradient: d(sum of Z~ * w)/dZ_M is w on the invariant dims and 0 on the variant ones
z_leaf = z_m.clone().requires_grad_(True)
w = torch.randn(z_m.shape, generator=torch.Generator().manual_seed(SEED))
(disentangle.intervene(z_leaf, K) * w).sum().backward()
grad_plus, grad_minus = z_leaf.grad[..., :n_plus], z_leaf.grad[..., n_plus:]
print(f"|grad| on Z_M^+: {grad_plus.abs().mean():.3f}, on Z_M^-: {grad_minus.abs().max():.1f}")

# %%
assert torch.equal(z_do_a, z_do_b), "the same generator seed must give the same intervention"
assert not torch.equal(z_do_a[..., n_plus:], z_do_c[..., n_plus:]), "another seed must give other noise"
assert torch.equal(z_do_a[..., :n_plus], z_m[..., :n_plus]), "Z_M^+ must pass through untouched"
assert torch.all(z_leaf.grad[..., n_plus:] == 0), "no gradient may reach Z_M^- (it was replaced)"
check_close("gradient on Z_M^+", z_leaf.grad[..., :n_plus], w[..., :n_plus])
assert torch.equal(disentangle.intervene(z_m, 1.0), z_m), "k = 1 replaces nothing"
print("reproducible, Z+ untouched, gradient only through Z+")

# %% [markdown]
# **What the noise looks like next to the real thing.** The embedding of notebook 03 ends in a LayerNorm: each polyline
# token has mean 0 and variance 1 *over its $d$ dims*, the scale of $\boldsymbol\epsilon$. Per *dimension*, across
# polylines, the real $\mathbf{Z}_M$ is not standard Gaussian: some dims have means far from 0 and spreads far from 1.
# The left panels show one sample before and after; the right panel the per-dimension mean ± std over every valid
# polyline of the batch.

# %%
zv, zdv = z_m[map_valid], z_do_a[map_valid]  # (n_valid, d)
fig, axes = plt.subplots(1, 3, figsize=(12, 3.3), gridspec_kw={"width_ratios": [1, 1, 1.3]})
for ax, z, title in [
    (axes[0], z_m[0], r"$Z_M$ (sample 0)"),
    (axes[1], z_do_a[0], r"$\tilde Z_M = [Z_M^+ | \epsilon]$"),
]:
    ax.imshow(z.T, aspect="auto", cmap="coolwarm", vmin=-3, vmax=3, interpolation="nearest")
    ax.axhline(n_plus - 0.5, color="k", lw=1.2)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("polyline")
    ax.set_ylabel("dim")
    ax.text(1, n_plus / 2, "+", fontsize=12)
    ax.text(1, (n_plus + mcfg.d) / 2, "−", fontsize=12)
dims = np.arange(mcfg.d)
ax = axes[2]
ax.errorbar(dims, zv.mean(0), yerr=zv.std(0), fmt=".", ms=3, lw=0.6, label=r"$Z_M$ per dim")
ax.errorbar(
    dims[n_plus:] + 0.4,
    zdv[:, n_plus:].mean(0),
    yerr=zdv[:, n_plus:].std(0),
    fmt=".",
    ms=3,
    lw=0.6,
    color="tab:orange",
    label=r"$\epsilon$ per dim",
)
ax.axvline(n_plus - 0.5, color="k", lw=1)
ax.set_xlabel("dim")
ax.set_title("per-dimension mean ± std over valid polylines", fontsize=9)
ax.legend(fontsize=7)
fig.tight_layout()
fig.savefig(FIG_DIR / "04_intervention.png", dpi=100)
plt.show()
dim_mean, dim_std = zv[:, n_plus:].mean(0), zv[:, n_plus:].std(0)
print(
    f"Z_M^- per dim: |mean| up to {dim_mean.abs().max():.2f}, "
    f"std from {dim_std.min():.2f} to {dim_std.max():.2f}; "
    f"eps per dim: |mean| up to {zdv[:, n_plus:].mean(0).abs().max():.2f}, "
    f"std from {zdv[:, n_plus:].std(0).min():.2f} to {zdv[:, n_plus:].std(0).max():.2f}"
)


# %% tags=["hide-input"]
eps_mean, eps_std = zdv[:, n_plus:].mean(0), zdv[:, n_plus:].std(0)
display(Markdown(rf"""
**What to see** (computed from this run: lite sizes, untrained embedding, the batch above). The real
$\mathbf{{Z}}_M^-$ has, per dim, means up to about ±{dim_mean.abs().max():.1f} and standard deviations between
{dim_std.min():.2f} and {dim_std.max():.2f}, while $\boldsymbol\epsilon$ has means within ±{eps_mean.abs().max():.2f}
and standard deviations {eps_std.min():.2f}–{eps_std.max():.2f}. So the intervention puts in values of the right
overall scale but of a different distribution per dim: $\tilde{{\mathbf{{Z}}}}_M$ is "out of distribution" dim by
dim. The paper's assumption that the latents are Gaussian holds here for the scale, not for the shape; nothing in
the loss forces the embedding towards $\mathcal{{N}}(0, I)$.
"""))

# %% [markdown]
# ## 4. Two branches and the intervention loss (Eq. 5)
#
# **Idea.** Both the original tokens $\mathbf{Z} = [\mathbf{Z}_X; \mathbf{Z}_M]$ and the intervened ones
# $\tilde{\mathbf{Z}} = [\mathbf{Z}_X; \tilde{\mathbf{Z}}_M]$ go through the *same* encoder and decoder:
# $\mathbf{C} = g_{\theta_1}(\mathbf{Z})$, $\tilde{\mathbf{C}} = g_{\theta_1}(\tilde{\mathbf{Z}})$, and the two
# predictions are pulled together:
#
# $$\mathcal{L}_{do}(\mathbf{Y}, \tilde{\mathbf{Y}}) = \frac{1}{T}\sum_{j=H+1}^{H+T}
# \left\lVert f_{\theta_2}(\mathbf{C}) - f_{\theta_2}(\tilde{\mathbf{C}})\right\rVert^2. \tag{5}$$
#
# `pcm_lite` reads $\lVert\cdot\rVert^2$ as the squared 2-D distance of the predicted means $(\mu_x, \mu_y)$ over the
# *valid* future steps, averaged over the $m$ modes (`losses.intervention_loss`; notebook 06 has the rest of the
# objective, Eq. 7). **One deviation from Eq. (5):** the package *sums* over the steps instead of taking the $1/T$
# mean (`ModelConfig.do_reduction = "sum"`; `"mean"` is Eq. 5 as printed). The GMM term it is added to in Eq. (7) is
# a negative log-likelihood summed over the 60 steps (as UniTraj computes it), so with the mean $\lambda\,\mathcal{L}_{do}$
# would weigh 60 times less than the paper's $\lambda = 1$ suggests; summed, both terms are per-sample sums over the
# horizon (the NLL of a unit Gaussian is half of this $\mathcal{L}_{do}$). Exercise 3 asks for the printed mean. In `PCM.encode` the two token sets are stacked along the batch (2B) and encoded in one pass; the
# intervened branch exists only when `self.training and cfg.use_disentangle` (or when forced with `intervene=True`):
# at test time the original branch predicts and nothing extra is computed. You write that two-branch encoder
# first; the package's `pcm_lite.model.pcm.PCM.encode` is shown after the check.
#
# **Exercise 1 — the two branches as a module.** Write the `forward` of `TwoBranchEncoder(batch, generator)`,
# which returns $(\mathbf{C}, \tilde{\mathbf{C}})$, each (B, num_latents, d): embed the batch with `self.embed`
# (it returns `z_x, z_m, agent_valid, map_valid`), intervene on $\mathbf{Z}_M$ with
# `disentangle.intervene(z_m, self.k, generator)`, and encode both token sets with the *same* `self.encoder`
# (`self.encoder(z_x, z_m, agent_valid, map_valid)` returns `(C, attn)`). Two calls work; one call on the two
# sets stacked along the batch (2B) is what the package does. The check loads the weights of this notebook's PCM
# into your module and compares with its `encode(batch, generator, intervene=True)`, same noise seed.

# %% tags=["solution"]
class TwoBranchEncoder(nn.Module):
    def __init__(self, cfg, history_steps):
        super().__init__()
        self.k = cfg.k
        self.embed = SceneEmbedding(cfg, history_steps)
        self.encoder = PerceiverEncoder(cfg)

    def forward(self, batch, generator):
        ### BEGIN SOLUTION
        z_x, z_m, a_valid, m_valid = self.embed(batch)
        z_m_do = disentangle.intervene(z_m, self.k, generator)  # (B, P, d) = [Z_M^+ | eps]
        both, _ = self.encoder(torch.cat([z_x, z_x]), torch.cat([z_m, z_m_do]),
                               torch.cat([a_valid, a_valid]), torch.cat([m_valid, m_valid]))  # (2B, N_l, d)
        return both[: len(z_x)], both[len(z_x):]
        ### END SOLUTION


# %% tags=["check"]
two = TwoBranchEncoder(mcfg, cfg.features.history_steps).eval()
wanted = {k: v for k, v in model.state_dict().items() if k.startswith(("embed.", "encoder."))}
missing, unexpected = two.load_state_dict(wanted, strict=False)
assert not missing and not unexpected, f"keep the sub-modules of __init__: missing {missing}, unexpected {unexpected}"
model.eval()
with torch.no_grad():
    ref_enc = model.encode(batch, torch.Generator().manual_seed(SEED), intervene=True)
    with forbid(PCM.encode, PCM.forward):  # the package's two-branch code is off while yours runs
        got_c, got_c_do = two(batch, torch.Generator().manual_seed(SEED))
check_close("C (the original branch)", got_c, ref_enc["context"], atol=1e-5)
assert not torch.allclose(got_c, got_c_do), "C~ equals C: did the intervened branch get the intervened Z_M?"
check_close("C~ (the intervened branch, same noise seed)", got_c_do, ref_enc["context_do"], atol=1e-5)
print("TwoBranchEncoder gives PCM's C and C~ with the same weights")

# %% [markdown]
# The package's version, `pcm_lite.model.pcm.PCM.encode` (its `self._do(intervene)` decides whether the
# intervened branch runs):

# %%
show_source(PCM.encode)

# %% [markdown]
# **Predict, then run.** The next cell runs the untrained PCM with both branches. What will $\mathcal{L}_{do}$ be at
# initialisation: about 1 m² (the noise is unit-scale), large, or something else? (Hint: what does the untrained
# decoder predict, notebook 05?)

# %% tags=["instructor"]
# **Answer.** Exactly 0. The residual decoder's offset weights start at zero, so the untrained PCM predicts the
# neural-ODE rollout, which depends on $\mathbf{s}(t_H)$ only, not on $\mathbf{C}$: both branches give the same means
# however different $\tilde{\mathbf{C}}$ is. The intervention shows up first in the context (section 5) and in
# $\mathcal{L}_{do}$ only once training makes $\mu$ depend on $\mathbf{C}$.

# %%
gen = lambda: torch.Generator().manual_seed(SEED)
with torch.no_grad():
    model.train()
    keys_train = sorted(model(batch, generator=gen()))
    model.eval()
    keys_eval = sorted(model(batch))
    out_do = model(batch, generator=gen(), intervene=True)  # eval mode (no dropout), both branches forced
    out_plain = model(batch, intervene=False)
print("train-mode outputs:", keys_train)
print("eval-mode outputs: ", keys_eval)
l_do_init = losses.intervention_loss(out_do["traj"], out_do["traj_do"], batch.target_mask)  # Eq. (5)
print(
    f"untrained PCM: max |Y - Y(no intervention)| = {(out_do['traj'] - out_plain['traj']).abs().max():.1e}, "
    f"L_do = {l_do_init.item():.3g} m^2"
)

# %%
assert "traj_do" in keys_train and "traj_do" not in keys_eval, "the intervened branch is for training only"
check_close(
    "original branch with and without the intervened one", out_do["traj"], out_plain["traj"], atol=1e-4
)
check_close(
    "context C is the same in both calls",
    model.encode(batch, gen(), intervene=True)["context"],
    model.encode(batch, intervene=False)["context"],
    atol=1e-5,
)
print("original branch untouched; intervened branch only in training")

# %% [markdown]
# **Why is $\mathcal{L}_{do}$ exactly 0 here?** The decoder of notebook 05 predicts a *residual* on the physics rollout,
# and the weights of that residual start at zero: an untrained PCM predicts $\mu$ = the neural-ODE rollout, which
# depends only on the current state $\mathbf{s}(t_H)$, not on $\mathbf{C}$. Both branches then predict the same means.
# $\mathcal{L}_{do}$ becomes non-zero as soon as training makes $\mu$ depend on the context. The variant `pcm_direct`
# (`ode_residual=False`, $\mu$ predicted directly from the queries) does not show it at initialisation either: its $\mu$
# rows start at zero too, so untrained it predicts a standing car whatever the context (notebook 05, section 3). The
# next section therefore looks where the intervention acts first, at the context $\mathbf{C}$.

# %% [markdown]
# ## 5. What the intervention does to a trained model: $\mathbf{C}$ against $\tilde{\mathbf{C}}$ as $k$ varies
#
# For each $k$ we intervene on the same $\mathbf{Z}_M$ (same seed), encode with the same weights and compare, per
# latent token, $\tilde{\mathbf{C}}$ with $\mathbf{C}$ (the cosine similarity and the relative distance
# $\lVert\tilde{\mathbf{C}} - \mathbf{C}\rVert / \lVert\mathbf{C}\rVert$) and the two predictions
# ($\mathcal{L}_{do}$, Eq. 5). An untrained PCM would say little: its decoder starts by predicting the physics
# rollout whatever the context, so its $\mathcal{L}_{do}$ is 0 for every $k$ (section 4). So this section uses the
# course's **trained** PCM-lite (`checkpoints/pcm.pt`, trained with $k = 0.5$, $\lambda = 1$; notebook 08 says
# how it was made). $k = 1$ is the identity; $k = 0$ replaces the whole map embedding by noise (the agents'
# tokens $\mathbf{Z}_X$ are never touched). With `FULL = True` (paper sizes, for which no trained model ships)
# an untrained PCM stands in.

# %%
if FULL:
    torch.manual_seed(SEED)
    pcm5, trained5 = build_model("pcm", dataclasses.replace(cfg, model=mcfg)).eval(), False
else:
    pcm5, trained5 = load_shipped("pcm")[0], True
with torch.no_grad():
    zx_d, zm_d, av_d, mv_d = pcm5.embed(batch)
    C = pcm5.encoder(zx_d, zm_d, av_d, mv_d)[0]  # (B, N_l, d)
    rollout = pcm5.decoder.rollout(batch.state0)  # (B, m, T, 4)
    traj = pcm5.decoder(C, rollout)["traj"]  # (B, m, T, 5)
    sweep = {"k": [], "cos": [], "rel": [], "l_do": []}
    C_tilde = {}
    for k in K_GRID:
        zm_do = disentangle.intervene(zm_d, k, torch.Generator().manual_seed(SEED))
        Ct = pcm5.encoder(zx_d, zm_do, av_d, mv_d)[0]
        C_tilde[k] = Ct
        sweep["k"].append(k)
        sweep["cos"].append(float(torch.cosine_similarity(C, Ct, dim=-1).mean()))
        sweep["rel"].append(float((Ct - C).norm() / C.norm()))
        sweep["l_do"].append(
            float(losses.intervention_loss(traj, pcm5.decoder(Ct, rollout)["traj"], batch.target_mask))
        )
print(f" k     cos(C, C~)  |C~-C|/|C|  L_do (m^2, {'trained' if trained5 else 'untrained'} PCM)")
for i, k in enumerate(sweep["k"]):
    print(f"{k:5.3f}  {sweep['cos'][i]:9.4f}  {sweep['rel'][i]:9.4f}  {sweep['l_do'][i]:9.4f}")

# %%
i1, i0 = sweep["k"].index(1.0), sweep["k"].index(0.0)
assert sweep["rel"][i1] == 0.0 and sweep["l_do"][i1] == 0.0, "k = 1 must leave C and Y unchanged"
assert sweep["cos"][i0] < sweep["cos"][i1], "replacing everything (k = 0) should move C~ away from C"
assert sweep["rel"][i0] > sweep["rel"][sweep["k"].index(min(K_GRID, key=lambda k: abs(k - 0.5)))] > 0, (
    "C~ should move less from C as k grows"
)
print("C~ = C at k = 1 and departs from C as k decreases")

# %%
Ck = C_tilde[min(K_GRID, key=lambda k: abs(k - K))]
flat, flat_t = C.reshape(-1, mcfg.d), Ck.reshape(-1, mcfg.d)  # (B * N_l, d)
fig, axes = plt.subplots(1, 2, figsize=(11, 3.3))
ax = axes[0]
ax.plot(sweep["k"], sweep["cos"], "o-", label=r"cos($C$, $\tilde C$) per latent, mean")
ax.plot(sweep["k"], sweep["rel"], "s-", label=r"$\|\tilde C - C\| / \|C\|$")
ax.set_ylim(0, 1.05)
ax2 = ax.twinx()
ax2.plot(sweep["k"], sweep["l_do"], "^-", color="tab:green", label=r"$L_{do}$ (m$^2$, right axis)")
ax2.set_ylabel(r"$L_{do}$ (m$^2$)")
ax2.set_ylim(0, max(sweep["l_do"]) * 1.15 or 1.0)
ax.set_xlabel("k (fraction of invariant dims kept)")
ax.set_ylabel("similarity / relative distance")
ax.grid(alpha=0.3)
ax.legend(fontsize=7, loc="center left")
ax2.legend(fontsize=7, loc="center right")
ax.set_title(f"{'trained' if trained5 else 'untrained'} PCM: the context and L_do as k varies", fontsize=9)
ax = axes[1]
dims = np.arange(mcfg.d)
ax.plot(dims, flat.std(0), lw=1, label=r"std of $C$ per dim")
ax.plot(dims, flat_t.std(0), lw=1, label=rf"std of $\tilde C$ per dim (k = {K})")
ax.plot(dims, (flat_t - flat).abs().mean(0), lw=1, label=r"mean $|\tilde C - C|$ per dim")
ax.set_xlabel("dim of C")
ax.legend(fontsize=7)
ax.grid(alpha=0.3)
ax.set_title("per-dimension statistics over samples and latents", fontsize=9)
fig.tight_layout()
fig.savefig(FIG_DIR / "04_context_vs_k.png", dpi=100)
plt.show()

# %% tags=["hide-input"]
at = {k: i for i, k in enumerate(sweep["k"])}
kh = min(K_GRID, key=lambda k: abs(k - 0.5))
display(Markdown(rf"""
**What this run measured** ({'the trained PCM-lite' if trained5 else 'an untrained PCM'}, one noise draw per
$k$, the batch above). At $k = 1$ nothing changes. At $k = {kh:g}$ the mean cosine similarity between matching
latents of $\mathbf{{C}}$ and $\tilde{{\mathbf{{C}}}}$ is {sweep['cos'][at[kh]]:.2f} and the relative distance
{sweep['rel'][at[kh]]:.2f}; at $k = 0$ (the whole map embedding is noise, only $\mathbf{{Z}}_X$ intact) they are
{sweep['cos'][at[0.0]]:.2f} and {sweep['rel'][at[0.0]]:.2f}. $\mathcal{{L}}_{{do}}$, the mean squared distance
between the two predictions, is {sweep['l_do'][at[kh]]:.3g} m² at $k = {kh:g}$ and {sweep['l_do'][at[0.0]]:.3g} m²
at $k = 0$. The right panel shows that the intervention disturbs **every** dim of $\mathbf{{C}}$, not an
"invariant half": attention and feed-forward layers mix the dims of $\mathbf{{Z}}_M$. What training with
$\mathcal{{L}}_{{do}}$ has to achieve is therefore a decoder (and encoder) whose *prediction* reacts little to
how $\tilde{{\mathbf{{C}}}}$ differs from $\mathbf{{C}}$ at the trained $k$; compare the $\mathcal{{L}}_{{do}}$ at
$k = {kh:g}$ with the one at $k = 0$, a noise level the model never trained against.
"""))

# %% [markdown]
# ## 6. A toy experiment: when does the intervention help?
#
# **Setup.** A regression with 8 input dims. The target is $y = s + 0.1\,\nu$ with a hidden cause $s\sim\mathcal{N}(0,1)$.
# Dims 1–4 are noisy views of the cause, $x_i = s + 0.7\,\nu_i$ (invariant, "+"). Dims 5–8 are a domain-specific
# signal, $x_i = c_D\, y + 0.1\,\nu_i$ ("−"): in the training domain $c_D = 1$ and they give the answer almost for free;
# in test domains $c_D = 0$ (the cue is absent) or $c_D = -1$ (it flips). An MLP is trained for `TOY_STEPS` full-batch
# Adam steps in four ways:
#
# * **plain**: mean squared error (MSE) only;
# * **do, fixed split**: MSE of both branches $+\ \lambda\,\mathcal{L}_{do}$, where the intervened branch replaces dims
#   5–8 (the true "−" dims) by $\mathcal{N}(0, 1)$ noise — the PCM objective, Eq. (7), with MSE in place of the GMM loss;
# * **plain / do, learned embedding**: the same, but the MLP first applies a learned linear map $\mathbf{z} = W\mathbf{x}$,
#   and the split is on $\mathbf{z}$ (like PCM, where $\mathbf{Z}_M$ is a learned embedding).
#
# We report the test MSE in each domain (2000 fresh samples each) and, last column, how much the trained model's
# output still changes under the intervention on its training data (the final $\mathcal{L}_{do}$ term, evaluated for
# every variant).

# %%
def toy_data(n, c_D, gen):
    s = torch.randn(n, 1, generator=gen)  # the invariant cause
    y = s + 0.1 * torch.randn(n, 1, generator=gen)
    x_plus = s + 0.7 * torch.randn(n, 4, generator=gen)  # noisy views of the cause
    x_minus = c_D * y + 0.1 * torch.randn(n, 4, generator=gen)  # domain-specific shortcut
    return torch.cat([x_plus, x_minus], 1), y  # (n, 8), (n, 1)


def train_toy(use_do, learned, seed):
    torch.manual_seed(seed)
    x, y = toy_data(TOY_SAMPLES, 1.0, torch.Generator().manual_seed(seed))
    embed_t = nn.Linear(8, 8) if learned else nn.Identity()
    f = nn.Sequential(nn.Linear(8, 32), nn.ReLU(), nn.Linear(32, 1))
    opt = torch.optim.Adam([*f.parameters(), *embed_t.parameters()], lr=1e-2)
    noise = torch.Generator().manual_seed(seed + 1000)
    for _ in range(TOY_STEPS):
        z = embed_t(x)
        pred = f(z)
        loss = ((pred - y) ** 2).mean()
        if use_do:
            z_do = disentangle.intervene(z, 0.5, noise)  # [z+ | eps]: the second half is replaced
            pred_do = f(z_do)
            loss = loss + ((pred_do - y) ** 2).mean() + TOY_LAMBDA * ((pred - pred_do) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    errors = {}
    with torch.no_grad():
        for name, c_D in [("train domain (c=1)", 1.0), ("shift c=0", 0.0), ("shift c=-1", -1.0)]:
            xt, yt = toy_data(2000, c_D, torch.Generator().manual_seed(10_000 + seed))
            errors[name] = float(((f(embed_t(xt)) - yt) ** 2).mean())
        z = embed_t(x)  # how much does the trained model still react to the intervention?
        errors["L_do (train)"] = float(((f(z) - f(disentangle.intervene(z, 0.5, noise))) ** 2).mean())
    return errors


t0 = time.perf_counter()
toy = {}
for learned in (False, True):
    for use_do in (False, True):
        name = f"{'do' if use_do else 'plain'}, {'learned embedding' if learned else 'fixed split'}"
        toy[name] = [train_toy(use_do, learned, SEED + s) for s in range(TOY_SEEDS)]
domains = [d for d in next(iter(toy.values()))[0] if d != "L_do (train)"]
columns = domains + ["L_do (train)"]
print(f"{'test MSE (one column per seed)':>34} | " + " | ".join(f"{d:>18}" for d in columns))
for name, runs in toy.items():
    print(f"{name:>34} | " + " | ".join(" ".join(f"{r[d]:8.3f}" for r in runs).rjust(18) for d in columns))
print(f"({4 * TOY_SEEDS} models in {time.perf_counter() - t0:.1f} s)")

# %%
mean_err = {name: {d: float(np.mean([r[d] for r in runs])) for d in domains} for name, runs in toy.items()}
assert all(np.isfinite(v) for e in mean_err.values() for v in e.values()), "toy training diverged"
fixed_plain, fixed_do = mean_err["plain, fixed split"], mean_err["do, fixed split"]
print(
    f"fixed split, under the flip (c=-1): plain {fixed_plain['shift c=-1']:.3f}, "
    f"do {fixed_do['shift c=-1']:.3f}"
)
assert fixed_do["shift c=-1"] < fixed_plain["shift c=-1"], "with the true split the intervention should help"

# %%
fig, ax = plt.subplots(figsize=(9, 3.2))
width = 0.2
for i, (name, errs) in enumerate(mean_err.items()):
    ax.bar(np.arange(len(domains)) + (i - 1.5) * width, [errs[d] for d in domains], width, label=name)
ax.set_xticks(range(len(domains)), domains)
ax.set_yscale("log")
ax.set_ylabel(f"test MSE (mean of {TOY_SEEDS} seeds)")
ax.set_title("toy regression: a spurious domain cue, with and without the intervention", fontsize=9)
ax.legend(fontsize=7, ncol=2)
ax.grid(alpha=0.3, axis="y")
fig.tight_layout()
fig.savefig(FIG_DIR / "04_toy.png", dpi=100)
plt.show()


# %% tags=["hide-input"]
lrn_plain, lrn_do = mean_err["plain, learned embedding"], mean_err["do, learned embedding"]
ldo = {name: float(np.mean([r["L_do (train)"] for r in runs])) for name, runs in toy.items()}
display(Markdown(rf"""
**What this run shows** (default parameters, mean of {TOY_SEEDS} seeds; the table above has every seed).

* **Fixed split** -- the plain model leans on the shortcut: test MSE {fixed_plain['train domain (c=1)']:.3f} in
  the training domain, {fixed_plain['shift c=0']:.2f} when the cue is absent and {fixed_plain['shift c=-1']:.2f}
  when it flips. The intervened model gets {fixed_do['shift c=0']:.2f} and {fixed_do['shift c=-1']:.2f} in the two
  shifted domains and pays {fixed_do['train domain (c=1)']:.3f} in the training domain (it gave up a cue that works
  there). Its final $\mathcal{{L}}_{{do}}$ is {ldo['do, fixed split']:.3f}, against {ldo['plain, fixed split']:.2f}
  for the plain model.
* **Learned embedding** -- with the intervention, $\mathcal{{L}}_{{do}}$ is {ldo['do, learned embedding']:.3f}, yet
  the shifted-domain errors are {lrn_do['shift c=0']:.2f} and {lrn_do['shift c=-1']:.2f} (plain:
  {lrn_plain['shift c=0']:.2f} and {lrn_plain['shift c=-1']:.2f}). Where they are as bad as the plain model's, the
  embedding routed the shortcut into the *first* half of $\mathbf{{z}}$, which the intervention never touches.
"""))

# %% [markdown]
# The lesson: $do(\mathbf{Z}_M^-)$ removes what is *in* $\mathbf{Z}_M^-$; it does not decide what goes there. In PCM the
# map embedding is learned, so whether domain-specific information ends up in $\mathbf{Z}_M^-$ depends on training —
# the GMM loss of the intervened branch, the architecture, the data. The paper reports gains from the intervention
# (its ablation tables), which notebook 09 re-measures on our synthetic cities. This toy is one small, honest data
# point about the mechanism, not a verdict on PCM.

# %% [markdown]
# ## 7. Exercises
#
# Exercise 1 stood in section 4. Each exercise has a cell for your code (between the `BEGIN/END SOLUTION` lines) and
# a check cell below it: run both.

# %% [markdown]
# ### Exercise 2 — implement the intervention
#
# Write `my_intervene(z, k, generator)`: return $[\mathbf{Z}^+ \mid \boldsymbol\epsilon]$ for `z` of shape (..., d), with
# $n_+ = $ `disentangle.num_invariant(d, k)` (round half up) and $\boldsymbol\epsilon$ drawn as
# `torch.randn(<shape of Z^->, generator=generator, dtype=z.dtype)` — the same call as the package, so that the same
# seed gives the same numbers. Do not modify `z` in place. For $k = 1$ return `z` unchanged.

# %% tags=["solution"]
def my_intervene(z, k, generator):
    ### BEGIN SOLUTION
    n_plus = disentangle.num_invariant(z.shape[-1], k)
    z_plus, z_minus = z[..., :n_plus], z[..., n_plus:]
    if z_minus.shape[-1] == 0:
        return z
    eps = torch.randn(z_minus.shape, generator=generator, dtype=z.dtype)
    return torch.cat([z_plus, eps], dim=-1)
    ### END SOLUTION


# %% tags=["check"]
z_test = torch.randn(3, 5, 7, generator=torch.Generator().manual_seed(1))
z_copy = z_test.clone()
for k in [0.0, 0.3, 0.5, 0.9, 1.0]:
    want = disentangle.intervene(z_test, k, torch.Generator().manual_seed(SEED))
    with forbid(disentangle.intervene, disentangle.split):  # yours must not call the package's
        got = my_intervene(z_test, k, torch.Generator().manual_seed(SEED))
    assert got.shape == z_test.shape, f"k={k}: shape {tuple(got.shape)}, expected {tuple(z_test.shape)}"
    n_p = disentangle.num_invariant(7, k)
    assert torch.equal(got[..., :n_p], z_test[..., :n_p]), f"k={k}: Z+ (first {n_p} dims) must be untouched"
    check_close(f"my_intervene vs disentangle.intervene at k={k} (same seed)", got, want)
assert torch.equal(z_test, z_copy), "my_intervene modified its input in place"
print("my_intervene matches the package for every k")

# %% [markdown]
# The package's version, `pcm_lite.model.disentangle.intervene`: the same steps through `split`, plus a check that
# the generator lives on the same device as $\mathbf{Z}_M$.

# %%
show_source(disentangle.intervene)


# %% [markdown]
# ### Exercise 3 — the intervention loss with a mask
#
# Write `my_l_do(traj, traj_do, target_mask)` for `traj`, `traj_do` (B, m, T, 5) and `target_mask` (B, T) bool: the
# squared 2-D distance between the means $(\mu_x, \mu_y)$ (channels 0 and 1) of the two branches, averaged over the
# valid steps of every sample and over the $m$ modes — i.e. the sum over valid $(b, j, t)$ divided by
# (number of valid steps × m). Invalid steps may hold garbage (even NaN): they must not leak into the result (use
# `torch.where`, not a multiplication, to drop them). Return 0 when no step is valid.

# %% tags=["solution"]
def my_l_do(traj, traj_do, target_mask):
    ### BEGIN SOLUTION
    m = traj.shape[1]
    valid = target_mask.bool()[:, None, :]  # (B, 1, T)
    sq = ((traj[..., :2] - traj_do[..., :2]) ** 2).sum(-1)  # (B, m, T)
    sq = torch.where(valid, sq, torch.zeros_like(sq))
    n = valid.sum() * m
    return sq.sum() / n.clamp(min=1)
    ### END SOLUTION


# %% tags=["check"]
g_ex = torch.Generator().manual_seed(SEED + 2)
tr, tr_do = torch.randn(4, 6, 60, 5, generator=g_ex), torch.randn(4, 6, 60, 5, generator=g_ex)
tm = torch.rand(4, 60, generator=g_ex) > 0.3
tm[3] = False  # a sample without any valid future step
tr_do[~tm[:, None, :].expand(-1, 6, -1)] = float("nan")  # garbage where the mask is False
want = losses.intervention_loss(tr, tr_do, tm, reduction="mean")  # Eq. (5) as printed
with forbid(losses.intervention_loss):  # yours must not call the package's
    got, got_empty = my_l_do(tr, tr_do, tm), my_l_do(tr[3:], tr_do[3:], tm[3:])
assert torch.is_tensor(got) and got.dim() == 0, "return a scalar tensor"
assert torch.isfinite(got), "NaN leaked from the masked steps: drop them with torch.where"
check_close("my_l_do vs losses.intervention_loss", got, want, rtol=1e-5)
check_close("no valid step -> 0", got_empty, torch.tensor(0.0))
print("my_l_do matches pcm_lite.model.losses.intervention_loss")

# %% [markdown]
# ## 8. Summary
#
# - **The picture**: the domain $D$ causes $\mathbf{Z}_M^-$, the scene causes $\mathbf{Z}_M^+$; $do(\mathbf{Z}_M^-)$
#   replaces $\mathbf{Z}_M^-$ by $\mathcal{N}(0, I)$ noise and so cuts $D$'s arrow; $\mathcal{L}_{do}$ (Eq. 5) asks the
#   prediction not to notice.
# - **In `pcm_lite.model.disentangle`**: `num_invariant(d, k)` (round half up), `split(z_m, k)`,
#   `intervene(z_m, k, generator)` (reproducible noise, gradient only through $\mathbf{Z}_M^+$). In `pcm_lite.model.pcm.PCM`:
#   both branches share the encoder and decoder, are stacked into one 2B pass, and the intervened one runs only in
#   training. In `pcm_lite.model.losses`: `intervention_loss` (masked mean over steps and modes).
# - **What we measured**: an untrained PCM's original branch is identical with and without the intervened one,
#   and its $\mathcal{L}_{do}$ is exactly 0 (the residual decoder predicts the rollout); $\tilde{\mathbf{C}}$ departs
#   from $\mathbf{C}$ smoothly as $k$ decreases, in every dim of $\mathbf{C}$, and section 5 printed by how much; in
#   the toy, the intervention protects against a spurious cue when the split matches the truly domain-specific dims,
#   and not at all when a learned embedding may move the cue into $\mathbf{Z}^+$.
#
# **Next.** Notebook 05 decodes $\mathbf{C}$ (and, in training, $\tilde{\mathbf{C}}$) with neural-ODE rollouts as
# queries; notebook 06 puts $\mathcal{L}_{do}$ into the full objective, Eq. (7); notebook 09 sweeps $k$ and $\lambda$.
#
# ## Further reading
#
# - Pearl, *Causality* (2nd ed., 2009), ch. 1 and 3: structural causal models and the do-operator; Peters, Janzing and
#   Schölkopf, *Elements of Causal Inference* (2017), open access.
# - Schölkopf et al., *Toward Causal Representation Learning*, Proc. IEEE 2021.
# - Chen et al., *Human Trajectory Prediction via Counterfactual Analysis* (ICCV 2021) and the CaDeT paper cited by PCM
#   for causal invariance in motion forecasting.
# - Arjovsky et al., *Invariant Risk Minimization* (2019): another way to learn features that do not depend on the
#   domain, with the same warning as the toy above — invariance needs the right variables.
