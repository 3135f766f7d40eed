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
# # 06 · GMM loss: bivariate Gaussian NLL, winner-takes-all, stability
#
# A car at a junction may turn left or right. A predictor that outputs one trajectory and minimises the squared
# error learns the *average* -- straight into the kerb between the two roads. PCM, like most modern predictors,
# outputs $m$ trajectories with probabilities and a Gaussian uncertainty at every step, and trains them with the
# **GMM loss**: pick the mode closest to what really happened, make it likelier (cross-entropy) and fit its
# Gaussians (negative log-likelihood). This notebook derives that loss from the density, shows with a toy
# junction why *winner-takes-all* avoids averaging (and what it costs), why the log-likelihood needs clipping to
# stay finite, and how the pieces add up to the paper's overall objective.
#
# **Learning goals**
# - derive the bivariate Gaussian negative log-likelihood in terms of $(\mu_x, \mu_y, \log\sigma_x, \log\sigma_y,
#   \rho)$ and read the package function that computes it;
# - explain winner-takes-all mode selection: averaging without it, dead modes with it;
# - train mode probabilities with cross-entropy on raw logits;
# - see why $\log\sigma$ is clipped to $[-1.609, 5]$ and $\rho$ to $[-0.5, 0.5]$, and what happens otherwise;
# - assemble Eq. (6)-(7): $\mathcal{L}_{GMM}$ of both branches plus $\lambda\,\mathcal{L}_{do}$ (Eq. 5), and relate
#   the loss to the four metrics.
#
# **Prerequisites**: notebook 00; the Gaussian density, `torch.optim`. Notebooks 02 (modes) and 04 (the
# intervened branch, $\tilde Y$) help but are not required.
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*,
# arXiv 2602.13936 (ICRA 2026): Section III-E (Objective function), Eq. (5), (6), (7); Section IV-C (metrics).
# Implementation details follow UniTraj / MTR, which the paper builds on.
#
# **Run time**: about 9 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs.

# %%
import math

import matplotlib.pyplot as plt
import torch
import torch.nn.functional as F
from IPython.display import Markdown, display
from matplotlib.patches import Ellipse
from torch import nn
from torch.distributions import MultivariateNormal

from pcm_lite import paths
from pcm_lite.config import ModelConfig
from pcm_lite.data.testing import random_batch
from pcm_lite.evaluation.metrics import compute_metrics
from pcm_lite.model import losses
from pcm_lite.model.losses import (
    LOG_2PI,
    LOG_STD_RANGE,
    RHO_LIMIT,
    bivariate_nll,
    gmm_loss,
    pcm_loss,
)
from pcm_lite.model.pcm import build_model
from pcm_lite.physics.kinematics import bicycle_field, rollout
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED = 0  # random seed (toy data, initial modes, random batch)
FULL = False  # no paper-scale variant: True only trains the toy predictors longer, on more samples
THREADS = 1  # torch threads: the toy tensors are tiny, one thread is fastest
TOY_N = 256  # samples of the toy junction
TOY_P_LEFT = 0.7  # share of the toy cars that turn left (the others turn right)
TOY_ITERS = 200  # Adam steps per toy predictor
LR_MU = 1.0  # Adam learning rate of the toy means (metres)
LR_SIGMA = 0.05  # Adam learning rate of log sigma, rho and the logits

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
if FULL:
    TOY_N, TOY_ITERS = 1024, 600
FIG_DIR = paths.generated_figures_dir()  # git-ignored; never a path relative to the working directory
print(f"torch threads = {n_threads}; toy: {TOY_N} samples, {TOY_ITERS} Adam steps; "
      f"clips: log sigma in {LOG_STD_RANGE}, |rho| <= {RHO_LIMIT}")


# %% [markdown]
# ## 1. What the decoder predicts, and its likelihood
#
# **Idea.** For each sample the decoder outputs $m$ modes. Mode $i$ is a trajectory of $T = 60$ steps; at each
# step $t$ it is not a point but a 2-D Gaussian over the position, with mean $(\mu_x, \mu_y)$, standard deviations
# $(\sigma_x, \sigma_y)$ and correlation $\rho$. The network outputs $\log\sigma$ (any real number gives a
# positive $\sigma$) and one score (logit) per mode; softmax of the logits gives the mode probabilities $p_i$.
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $Y$: $\mu_x, \mu_y, \log\sigma_x, \log\sigma_y, \rho$ of $m$ modes | `out['traj']` | (B, m, T, 5) | m, m, log m, log m, 1 |
# | mode scores; $p = \mathrm{softmax}$ | `out['logits']` | (B, m) | 1 |
# | $\hat Y$ (ground truth) | `batch.target` | (B, T, 2) | m |
# | valid future steps | `batch.target_mask` | (B, T) bool | |
# | $\hat i$ (winner mode) | `losses.winner_mode(...)` | (B,) long | |
# | $\tilde Y$ (intervened branch, notebook 04) | `out['traj_do']`, `out['logits_do']` | (B, m, T, 5), (B, m) | as $Y$ |
#
# **Derivation.** With the residual $d_x = \hat y_x - \mu_x$, $d_y = \hat y_y - \mu_y$ the bivariate normal
# density is
#
# $$
# \mathcal{N}(\hat{\mathbf y}; \boldsymbol\mu, \Sigma) = \frac{1}{2\pi\,\sigma_x\sigma_y\sqrt{1-\rho^2}}
# \exp\!\Big(-\frac{q}{2(1-\rho^2)}\Big),\qquad
# q = \frac{d_x^2}{\sigma_x^2} + \frac{d_y^2}{\sigma_y^2} - \frac{2\rho\, d_x d_y}{\sigma_x\sigma_y},
# \qquad \Sigma = \begin{bmatrix}\sigma_x^2 & \rho\sigma_x\sigma_y\\ \rho\sigma_x\sigma_y & \sigma_y^2\end{bmatrix}.
# $$
#
# (the general form $\frac{1}{2\pi\sqrt{\det\Sigma}}\exp(-\frac12 \mathbf d^\top\Sigma^{-1}\mathbf d)$ with
# $\det\Sigma = \sigma_x^2\sigma_y^2(1-\rho^2)$). Taking $-\log$:
#
# $$
# -\log\mathcal{N} = \log 2\pi + \underbrace{\log\sigma_x + \log\sigma_y + \tfrac12\log(1-\rho^2)}_{\text{pays for
# being vague}} + \underbrace{\frac{q}{2(1-\rho^2)}}_{\text{pays for being wrong}}.
# $$
#
# The first bracket rewards small $\sigma$, the second punishes a residual relative to $\sigma$: the optimum
# $\sigma$ matches the size of the error. Like UniTraj, the package drops the constant $\log 2\pi$ and clips
# $\log\sigma$ and $\rho$ (section 4). The cell below shows the package's `pcm_lite.model.losses.bivariate_nll`;
# the next one compares it with `torch.distributions`:

# %%
show_source(bivariate_nll)

# %%
g = torch.Generator().manual_seed(SEED)
params = torch.stack([torch.randn(1000, generator=g), torch.randn(1000, generator=g),  # mu_x, mu_y (m)
                      torch.empty(1000).uniform_(-1.5, 2.0, generator=g),  # log sigma_x inside the clip range
                      torch.empty(1000).uniform_(-1.5, 2.0, generator=g),  # log sigma_y
                      torch.empty(1000).uniform_(-0.45, 0.45, generator=g)],  # rho
                     dim=-1).double()  # (1000, 5)
y = (params[:, :2] + torch.randn(1000, 2, generator=g).double() * 2.0)  # (1000, 2) targets
sx, sy, r = params[:, 2].exp(), params[:, 3].exp(), params[:, 4]
cov = torch.stack([torch.stack([sx**2, r * sx * sy], -1),
                   torch.stack([r * sx * sy, sy**2], -1)], -2)  # (1000, 2, 2)
nll_torch = -MultivariateNormal(params[:, :2], covariance_matrix=cov).log_prob(y)  # (1000,)
nll_pkg = bivariate_nll(params, y)  # (1000,) without log(2 pi)
max_diff = float((nll_pkg + LOG_2PI - nll_torch).abs().max())
print(f"package NLL + log(2 pi) vs torch.distributions: max |diff| = {max_diff:.2e}")

# %%
check_close("bivariate_nll + log(2 pi) = -MultivariateNormal.log_prob", nll_pkg + LOG_2PI, nll_torch,
            rtol=1e-9, atol=1e-9)
at_mean = bivariate_nll(torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0]), torch.zeros(2))
check_close("at the mean with sigma = 1 m, rho = 0 the NLL (without log 2 pi) is 0", at_mean, 0.0)
print("the package NLL is the bivariate normal's, up to the constant log(2 pi) per step")

# %% tags=["hide-input"]
xs = torch.linspace(-3, 3, 121)
X, Yg = torch.meshgrid(xs, xs, indexing="xy")
grid = torch.stack([X, Yg], -1)  # (121, 121, 2)
settings = [(0.0, 0.0, 0.0), (0.5, -0.5, 0.0), (0.0, 0.0, 0.5), (0.3, -0.3, -0.5)]  # log sx, log sy, rho
fig, axes = plt.subplots(1, len(settings), figsize=(13, 3.2))
for ax, (lsx, lsy, rho) in zip(axes, settings):
    p = torch.tensor([0.0, 0.0, lsx, lsy, rho]).expand(121, 121, 5)
    dens = torch.exp(-(bivariate_nll(p, grid) + LOG_2PI))  # (121, 121) the density itself
    ax.contourf(X, Yg, dens, levels=12, cmap="Blues")
    ax.set_title(f"sigma = ({math.exp(lsx):.2f}, {math.exp(lsy):.2f}) m, rho = {rho}", fontsize=9)
    ax.set_aspect("equal")
fig.suptitle("one step of one mode: the Gaussian around the predicted position", fontsize=10)
fig.tight_layout()
plt.show()


# %% [markdown]
# ## 2. Winner-takes-all: which mode pays (Eq. 6)
#
# **Equation (6).** With $\hat i$ the index of the mode nearest to the ground truth $\hat Y$:
#
# $$
# \mathcal{L}_{GMM}(Y, \hat Y) = \mathbb{E}_{(x, y)}\bigl[\mathcal{L}_{reg}(Y_{\hat i}, \hat Y) +
# \mathcal{L}_{cls}(p_{\hat i})\bigr],
# $$
#
# where $\mathcal{L}_{reg}$ is the NLL of $\hat Y$ under the Gaussians of mode $\hat i$ (summed over the valid
# steps) and $\mathcal{L}_{cls} = -\log p_{\hat i}$ the cross-entropy. The paper leaves "nearest" open; the package
# follows UniTraj (and MTR): the summed distance $\sum_t \lVert \mu_i(t) - \hat y(t)\rVert$ over the valid steps.
# Only the winner's Gaussians receive a regression gradient; all logits receive one through the softmax.
#
# The package's `pcm_lite.model.losses.gmm_loss` checks the shapes, picks the winner with `losses.winner_mode`,
# sums the winner's NLL over the valid steps, adds the cross-entropy of the raw logits and averages over the
# samples that have at least one valid future step. You write the winner in exercise 2 and the whole loss as a
# module in exercise 4; the package's versions are shown after their checks.

# %% [markdown]
# **A toy junction.** Every car arrives at 10 m/s heading $+x$; `TOY_P_LEFT` = 70 % turn left, the others right
# (yaw rate $\pm 0.25$ rad/s, a little spread in speed and turn rate, 0.2 m of position noise). The "predictor"
# has no input at all: its parameters *are* the $m = 2$ modes (means, $\log\sigma$, $\rho$ per step) and 2 logits,
# so we see exactly what each loss makes of them. Three runs:
#
# 1. **averaging** -- every mode regressed on every sample, $\frac1m\sum_i \mathcal{L}_{reg}(Y_i, \hat Y)$, no
#    mode selection;
# 2. **winner-takes-all** (`gmm_loss`), modes starting near the constant-velocity line with a random offset of
#    about 1 m;
# 3. **winner-takes-all with a badly placed mode**: mode 1 starts as a parked car (all means at the origin).
#
# **Predict, then run.** (1) With *averaging*, where do the two modes end after 6 s: one on each road, or
# somewhere else? (2) In the third run mode 1 sits at the origin, far from every car. Will winner-takes-all move
# it towards the cars?

# %% [markdown] tags=["instructor"]
# **Answer.** (1) Both on the *mean* path, between the roads: the averaged NLL treats every mode alike, and the
# mean that minimises a Gaussian NLL over all samples is their average, so both modes land where no car drives
# (with a wide $\sigma_y$ to cover both roads). (2) Never. The regression loss reaches only the winner; a mode
# that is nowhere near any car never wins, gets no gradient on its means and stays put -- a *dead* mode. Only its
# logit learns (to be unlikely). This is why the modes must start spread out (notebook 02's fan of arcs).

# %%
def toy_junction(n, p_left, g):
    # Targets (n, 60, 2) and masks of cars turning left / right at 10 m/s; and which ones turn left (n,).
    left = torch.rand(n, generator=g) < p_left
    v = 9.7 + 0.6 * torch.rand(n, generator=g)  # m/s
    yaw = torch.where(left, 0.25, -0.25) * (0.95 + 0.1 * torch.rand(n, generator=g))  # rad/s
    s0 = torch.stack([torch.zeros(n), torch.zeros(n), torch.zeros(n), v], dim=-1)  # (n, 4)
    states = rollout(lambda s: bicycle_field(s, yaw, 0.0), s0, 0.1, 60, "rk4")  # (n, 60, 4)
    target = states[..., :2] + 0.2 * torch.randn(n, 60, 2, generator=g)
    return target, torch.ones(n, 60, dtype=torch.bool), left


class ToyPredictor(torch.nn.Module):
    # Input-free predictor: its parameters are m modes; forward(B) returns PCM's output dict.
    def __init__(self, mu_init):  # mu_init: (m, T, 2) metres
        super().__init__()
        m, T, _ = mu_init.shape
        self.mu = torch.nn.Parameter(mu_init.clone())  # (m, T, 2)
        self.spread = torch.nn.Parameter(torch.zeros(m, T, 3))  # log sigma_x, log sigma_y, rho
        self.logits = torch.nn.Parameter(torch.zeros(m))  # (m,)

    def forward(self, B):
        traj = torch.cat([self.mu, self.spread], dim=-1)  # (m, T, 5)
        return {"traj": traj.expand(B, -1, -1, -1),  # (B, m, T, 5)
                "logits": self.logits.expand(B, -1)}  # (B, m)


def averaging_loss(traj, logits, target, target_mask):
    # Every mode regressed on every sample: the mean over modes of the summed NLL, no selection, no CE.
    nll = bivariate_nll(traj, target[:, None])  # (B, m, T)
    return (nll * target_mask[:, None]).sum(-1).mean(), {}


def fit_toy(loss_fn, mu_init):
    # Train a ToyPredictor with Adam; return it and its loss history.
    torch.manual_seed(SEED)
    model = ToyPredictor(mu_init)
    opt = torch.optim.Adam([{"params": [model.mu], "lr": LR_MU},
                            {"params": [model.spread, model.logits], "lr": LR_SIGMA}], betas=(0.9, 0.99))
    history = []
    for _ in range(TOY_ITERS):
        out = model(len(toy_target))
        loss, _ = loss_fn(out["traj"], out["logits"], toy_target, toy_mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(loss.item())
    return model, history


g = torch.Generator().manual_seed(SEED)
toy_target, toy_mask, toy_left = toy_junction(TOY_N, TOY_P_LEFT, g)
t = 0.1 * torch.arange(1, 61)  # (60,) seconds
cv_line = torch.stack([10.0 * t, torch.zeros(60)], dim=-1)  # (60, 2): constant velocity, straight ahead
near_cv = cv_line + torch.randn(2, 1, 2, generator=g)  # (2, 60, 2): two modes, ~1 m apart
parked = torch.stack([cv_line + 0.5, torch.zeros(60, 2)])  # (2, 60, 2): mode 1 sits at the origin
runs = {
    "averaging": fit_toy(averaging_loss, near_cv),
    "winner-takes-all": fit_toy(gmm_loss, near_cv),
    "WTA, mode 1 parked": fit_toy(gmm_loss, parked),
}
for name, (model, hist) in runs.items():
    p = torch.softmax(model.logits.detach(), 0)
    ends = model.mu.detach()[:, -1]  # (m, 2)
    ends_txt = ", ".join(f"({float(e[0]):.1f}, {float(e[1]):+.1f}) m p={float(pi):.2f}"
                         for e, pi in zip(ends, p))
    print(f"{name:>20}: loss {hist[0]:9.1f} -> {hist[-1]:7.1f}; end points {ends_txt}")
print(f"share of left turns in the data: {float(toy_left.float().mean()):.3f}")

# %% tags=["hide-input"]
fig, axes = plt.subplots(1, 3, figsize=(14, 4.2), sharey=True)
for ax, (name, (model, _)) in zip(axes, runs.items()):
    for k in range(0, TOY_N, 4):
        ax.plot(toy_target[k, :, 0], toy_target[k, :, 1], color="0.8", lw=0.5)
    p = torch.softmax(model.logits.detach(), 0)
    mu, sig = model.mu.detach(), model.spread.detach()[..., :2].clamp(*LOG_STD_RANGE).exp()
    for i, (color, ls) in enumerate((("tab:red", "-"), ("tab:blue", "--"))):
        ax.plot(mu[i, :, 0], mu[i, :, 1], color=color, ls=ls, lw=2.5,
                label=f"mode {i}, p = {float(p[i]):.2f}")
        for k in range(9, 60, 10):  # 1-sigma ellipses (axis-aligned part) every second
            width, height = 2 * float(sig[i, k, 0]), 2 * float(sig[i, k, 1])
            ax.add_patch(Ellipse(mu[i, k].numpy(), width, height, fill=False, color=color, lw=0.8))
    ax.set_title(name)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.legend(fontsize=8, loc="lower left")
axes[0].set_ylabel("y (m)")
fig.suptitle("toy junction (grey: every 4th sample; ellipses: 1 sigma every second): what each loss makes of "
             "m = 2 modes", fontsize=11)
fig.tight_layout()
fig.savefig(FIG_DIR / "06_wta_vs_averaging.png", dpi=100)
plt.show()

# %%
avg_end = runs["averaging"][0].mu.detach()[:, -1]  # (2, 2) end points
wta_end = runs["winner-takes-all"][0].mu.detach()[:, -1]
dead_model = runs["WTA, mode 1 parked"][0]
mean_end_y = float(toy_target[:, -1, 1].mean())
assert (avg_end[:, 1] - mean_end_y).abs().max() < 3.0, (
    f"averaging should put both modes near the mean end point y = {mean_end_y:.1f} m, "
    f"got {avg_end[:, 1].tolist()}")
assert float(wta_end[:, 1].max()) > 25 and float(wta_end[:, 1].min()) < -25, (
    f"winner-takes-all should send one mode left and one right, end y = {wta_end[:, 1].tolist()}")
assert float(dead_model.mu.detach()[1].abs().max()) < 1e-6, "the parked mode never wins, so it never moves"
p_left_mode = torch.softmax(runs["winner-takes-all"][0].logits.detach(), 0)[int(wta_end[:, 1].argmax())]
share_left = float(toy_left.float().mean())
assert abs(float(p_left_mode) - share_left) < 0.05, (
    f"the cross-entropy should learn p(left) ~ {share_left:.2f}, got {float(p_left_mode):.2f}")
print(f"averaging: both modes end near y = {mean_end_y:.1f} m (nobody drives there); WTA: y = "
      f"{float(wta_end[:, 1].min()):.1f} and {float(wta_end[:, 1].max()):+.1f} m, "
      f"p(left) = {float(p_left_mode):.2f}")

# %% tags=["hide-input"]
display(Markdown(rf"""
**What you should see.** *Averaging* pulls both modes onto the mean path (they lie on top of each other and end
near $y \approx {float(avg_end[:, 1].mean()):.0f}$ m after 6 s, between the two roads) with a large $\sigma_y$ to
cover both: a prediction no car follows. With *winner-takes-all* each sample trains only the mode nearest to it,
so the modes specialise: one ends {float(wta_end[:, 1].max()):.0f} m left, one {-float(wta_end[:, 1].min()):.0f} m
right, and the logits learn the frequencies, $p \approx {float(p_left_mode):.2f} / {1 - float(p_left_mode):.2f}$
(this sample of {TOY_N} cars has {share_left:.0%} left turns; `TOY_P_LEFT` = {TOY_P_LEFT} is the probability).
The third run shows the price: a mode that starts where it never wins gets **no gradient at all** and stays where
it was (a *dead* mode, the mode-collapse problem of WTA), while the other mode averages the two roads. That is
why `pcm_lite.model.neural_ode.NeuralODE` initialises its $m$ rollouts as a fan of arcs (notebook 02), and why
notebook 02's fit had modes that won no track. (The full mixture likelihood, $-\log\sum_i p_i\,\mathcal{{N}}_i$,
would give every mode a soft share of the gradient; UniTraj and the paper use the hard winner.)
"""))

# %% [markdown]
# ## 3. Mode classification: cross-entropy on raw logits
#
# **Idea.** $\mathcal{L}_{cls}(p_{\hat i}) = -\log p_{\hat i} = -z_{\hat i} + \log\sum_j e^{z_j}$ for the logits
# $z$. `F.cross_entropy(logits, winner)` computes exactly that from the **raw** logits, with the log-sum-exp trick
# (subtract $\max_j z_j$ first) so that large logits do not overflow. Two classic mistakes:
#
# * applying `softmax` first and passing probabilities as "logits" -- a double softmax: the loss can no longer
#   go below $\log(1 + (m-1)/e)$ and its gradients shrink;
# * computing `torch.log(torch.softmax(z))` by hand -- fine for small $z$, `-inf`/NaN for large ones.

# %%
winner, loser = torch.tensor([0]), torch.tensor([1])
print(f"{'z_0':>5} | {'CE(z), mode 0 wins':>18} {'CE(softmax(z))':>15} | {'CE(z), mode 1 wins':>18} "
      f"{'-log softmax(z)_1':>18}")
for z0 in (2.0, 20.0, 200.0):
    z = torch.tensor([[z0, 0.0, 0.0, 0.0, 0.0, 0.0]])  # (1, m = 6): the model is confident in mode 0
    ce_win, double = F.cross_entropy(z, winner), F.cross_entropy(torch.softmax(z, -1), winner)
    ce_lose, naive = F.cross_entropy(z, loser), -torch.log(torch.softmax(z, -1)[0, 1])
    print(f"{z0:5.0f} | {float(ce_win):18.2e} {float(double):15.3f} | "
          f"{float(ce_lose):18.1f} {float(naive):18.1f}")
floor = math.log(1 + 5 / math.e)
print(f"the double softmax never goes below log(1 + 5/e) = {floor:.3f}; "
      "the hand-made log softmax overflows to inf")

# %%
z = torch.tensor([[100.0, 0, 0, 0, 0, 0]])
assert float(F.cross_entropy(z, winner)) < 1e-6, "CE on raw logits reaches ~0 for a confident correct mode"
assert float(F.cross_entropy(torch.softmax(z, -1), winner)) > floor - 1e-6, "double softmax has a floor"
check_close("F.cross_entropy = -z_win + logsumexp(z)", F.cross_entropy(z * 0.01, winner),
            -(z[0, 0] * 0.01) + torch.logsumexp(z[0] * 0.01, 0))
print("cross-entropy takes raw logits")


# %% [markdown]
# ## 4. Numerical stability: clipping $\log\sigma$ and $\rho$
#
# **Idea.** The NLL has two singularities:
#
# * $\sigma \to 0$: the "vague" term $\log\sigma \to -\infty$. If the mean is exactly right (a parked car, whose
#   future is trivially "stay here"), nothing stops the model from shrinking $\sigma$ forever and the loss has no
#   lower bound; if the mean is slightly wrong, the "wrong" term $d^2/\sigma^2$ and its gradient $d/\sigma^2$
#   explode. In float32 $e^{\log\sigma}$ underflows to 0 below $\log\sigma \approx -104$ and $0/0$ is NaN;
# * $|\rho| \to 1$: $1 - \rho^2 \to 0$, so $\log(1-\rho^2) \to -\infty$ and $q/(1-\rho^2) \to \infty$; for $|\rho| > 1$
#   the log of a negative number is NaN at once.
#
# UniTraj (from MTR) clips $\log\sigma$ to $[-1.609, 5]$, i.e. $\sigma \in [0.2, 148]$ m, and $\rho$ to
# $[-0.5, 0.5]$. Then each step's NLL is bounded below by $2(-1.609) + \frac12\log(0.75) \approx -3.36$. Below: the
# same formula without the clamps, then a table of values.

# %%
def nll_unclipped(params, target):
    # bivariate_nll without the clamps (for this demonstration only).
    dx, dy = target[..., 0] - params[..., 0], target[..., 1] - params[..., 1]
    log_s1, log_s2, rho = params[..., 2], params[..., 3], params[..., 4]
    s1, s2 = log_s1.exp(), log_s2.exp()
    one_m_rho2 = 1 - rho**2
    quad = 0.5 / one_m_rho2 * ((dx / s1) ** 2 + (dy / s2) ** 2 - 2 * rho * dx * dy / (s1 * s2))
    return log_s1 + log_s2 + 0.5 * torch.log(one_m_rho2) + quad


cases = [  # (residual d along x and y (m), log sigma, rho, what it is)
    (0.5, 0.0, 0.0, "ordinary"),
    (0.0, -10.0, 0.0, "exact mean, tiny sigma"),
    (0.5, -10.0, 0.0, "slightly wrong, tiny sigma"),
    (0.0, -110.0, 0.0, "exp underflows in float32"),
    (0.5, 0.0, 0.999, "rho close to 1"),
    (0.5, 0.0, 1.0, "rho = 1"),
    (0.5, 0.0, 1.2, "rho > 1"),
]
print(f"{'case':>28} | {'unclipped NLL':>14} {'|dNLL/dmu|':>11} | {'clipped NLL':>11} {'|dNLL/dmu|':>11}")
table = []
for d, log_s, rho, what in cases:
    row = []
    for fn in (nll_unclipped, bivariate_nll):
        p = torch.tensor([0.0, 0.0, log_s, log_s, rho], requires_grad=True)  # float32, as in training
        val = fn(p, torch.tensor([d, d]))
        val.backward()
        row += [val.item(), float(p.grad[:2].norm())]
    table.append(row)
    print(f"{what:>28} | {row[0]:14.4g} {row[1]:11.3g} | {row[2]:11.4g} {row[3]:11.3g}")


# %% [markdown]
# **A parked car in training.** One sample whose future is "stay at the origin" for 60 steps, and a mode whose
# means are exactly right. Only $\log\sigma_x, \log\sigma_y, \rho$ (per step) are learned, with Adam at
# learning rate 0.1, starting from $\sigma = 1$ m and $\rho = 0.1$. Three versions: no clip, only $\rho$
# clipped, both clipped (the package).
#
# **Predict, then run.** The mode's means are exactly right, so the "wrong" term $d^2/\sigma^2$ is 0. With only
# $\rho$ clipped, what will the loss do as Adam trains $\log\sigma$ -- settle at a minimum, or something else?

# %% [markdown] tags=["instructor"]
# **Answer.** It falls without bound. With $d = 0$ the NLL is $\log\sigma_x + \log\sigma_y + \dots$, whose
# gradient never vanishes: every step lowers $\log\sigma$ by about the learning rate (Adam's step size), so the
# loss falls linearly, forever. In a batch such a sample would dominate the mean and drag the $\sigma$ head of
# the whole network with it. A mode that is slightly wrong fares the opposite way: $d^2/\sigma^2$ and its
# gradient explode as $\sigma$ shrinks. The clip of $\log\sigma$ gives the loss a floor.

# %%
def fit_parked(fn, steps=150):
    # Adam on log sigma and rho of one exactly-right mode; the loss per step of training (NaN once broken).
    spread = torch.zeros(60, 3)  # (T, 3): log sigma_x, log sigma_y, rho
    spread[:, 2] = 0.1
    spread.requires_grad_()
    opt = torch.optim.Adam([spread], lr=0.1)
    target = torch.zeros(60, 2)  # the parked car's future
    hist = []
    for _ in range(steps):
        params = torch.cat([torch.zeros(60, 2), spread], dim=-1)  # (T, 5): the means are exactly right
        loss = fn(params, target).sum()  # summed over the 60 steps, as in gmm_loss
        hist.append(loss.item())
        if not math.isfinite(hist[-1]):
            break
        opt.zero_grad()
        loss.backward()
        opt.step()
    return hist


def rho_clipped_only(params, target):
    # Only rho clipped: shows the sigma -> 0 failure on its own.
    rho = params[..., 4].clamp(-RHO_LIMIT, RHO_LIMIT)
    return nll_unclipped(torch.cat([params[..., :4], rho[..., None]], -1), target)


parked_runs = {"no clip": fit_parked(nll_unclipped), "rho clipped only": fit_parked(rho_clipped_only),
               "both clipped (package)": fit_parked(bivariate_nll)}
fig, ax = plt.subplots(figsize=(7, 3.8))
for name, hist in parked_runs.items():
    ax.plot(hist, label=f"{name}: {len(hist)} steps, last {hist[-1]:.4g}")
ax.set_yscale("symlog")
ax.set_xlabel("Adam step")
ax.set_ylabel("NLL of the parked car (60 steps)")
ax.axhline(-3.362 * 60, color="0.5", ls=":", lw=1)
ax.legend(fontsize=8)
ax.set_title("an exactly-right mode: without clipping the NLL has no floor")
fig.savefig(FIG_DIR / "06_clipping.png", dpi=100)
plt.show()
for name, hist in parked_runs.items():
    print(f"{name:>24}: {len(hist)} steps, final loss {hist[-1]:.4g}")

# %%
no_clip, rho_only, both = parked_runs.values()
assert not math.isfinite(no_clip[-1]) and len(no_clip) < 30, (
    f"without any clip rho passes 1 within a few steps and the loss is NaN; got {len(no_clip)} steps")
assert rho_only[-1] < -1000, f"with only rho clipped the loss falls without bound, got {rho_only[-1]:.0f}"
floor = 60 * (2 * LOG_STD_RANGE[0] + 0.5 * math.log(1 - RHO_LIMIT**2))
assert abs(both[-1] - floor) < 1.0 and all(math.isfinite(v) for v in both), (
    f"with both clips the loss should stop at the floor {floor:.1f}, got {both[-1]:.2f}")
assert all(math.isfinite(v) for v in table[3][2:]) and not math.isfinite(table[3][0]), (
    "the underflow case must be NaN/inf unclipped and finite clipped")
print(f"floor of the clipped loss for 60 steps: {floor:.1f}; reached: {both[-1]:.1f}")


# %% tags=["hide-input"]
display(Markdown(rf"""
**What you should see.** Without any clip the loss is NaN after {len(no_clip)} steps ($\rho$ crosses 1) -- one
such sample in a batch turns every weight into NaN. With only $\rho$ clipped, the loss of one parked car falls
linearly without bound (to {rho_only[-1]:.0f} after {len(rho_only)} steps) as $\log\sigma$ marches to
$-\infty$: in a real batch this sample would dominate the mean and drag the network's $\sigma$ head with it
until $e^{{\log\sigma}}$ underflows. With both clips the loss stops at the floor
$60 \times ({floor / 60:.2f}) = {floor:.1f}$. One caveat of `clamp`: its gradient is 0 outside the range, so an
output that is pushed beyond the clip stops receiving a gradient through $\sigma$ (the mean still learns).
"""))

# %% [markdown]
# ## 5. The overall objective (Eq. 5-7)
#
# **Equations.** PCM runs the decoder twice during training: on the context $C$ of the original map embedding
# ($Y$) and on the context $\tilde C$ of the intervened one, $do(Z_M^-)$ (notebook 04; $\tilde Y$). The
# intervention loss asks the two predictions to agree, Eq. (5):
#
# $$
# \mathcal{L}_{do}(Y, \tilde Y) = \frac{1}{T}\sum_{j=H+1}^{H+T} \bigl\lVert f_{\theta_2}(C) - f_{\theta_2}(\tilde C)\bigr\rVert^2,
# $$
#
# and the overall objective, Eq. (7), adds both branches' GMM losses:
#
# $$
# \mathcal{L} = \mathcal{L}_{GMM}(Y, \hat Y) + \mathcal{L}_{GMM}(\tilde Y, \hat Y) + \lambda\,\mathcal{L}_{do}(Y, \tilde Y),
# \qquad \lambda = 1 \text{ in the paper}.
# $$
#
# Where the paper is silent, the package decides: $\lVert\cdot\rVert^2$ is the squared 2-D distance of the means,
# **summed** over the valid steps, like the GMM NLL it is added to (which UniTraj sums over the steps; Eq. 5's
# $1/T$ mean would make $\lambda\,\mathcal{L}_{do}$ 60 times weaker than $\lambda$ says, `do_reduction="mean"` keeps
# it), and averaged over the $m$ modes and the samples (so it does not grow with $m$ or the batch); the intervened
# branch has its own logits when the model provides them. Without a `traj_do` (Wayformer-lite, evaluation) the loss
# is $\mathcal{L}_{GMM}(Y)$ alone. The cell below shows the package's `pcm_lite.model.losses.intervention_loss`
# (Eq. 5):

# %%
show_source(losses.intervention_loss)

# %% [markdown]
# and `pcm_lite.model.losses.pcm_loss` puts Eq. (7) together from two calls of `gmm_loss` and one of
# `intervention_loss`, and logs each term as a float:

# %%
show_source(pcm_loss)

# %%
batch = random_batch(B=8, generator=torch.Generator().manual_seed(SEED))  # a Batch: target (8, 60, 2), mask
g = torch.Generator().manual_seed(SEED + 1)
B, m = 8, 6
mu = batch.target[:, None] + 2.0 * torch.randn(B, m, 60, 2, generator=g)  # (B, m, T, 2) rough guesses
traj = torch.cat([mu, torch.zeros(B, m, 60, 3)], dim=-1).requires_grad_()  # sigma = 1 m, rho = 0
noise = torch.cat([0.3 * torch.randn(B, m, 60, 2, generator=g), torch.zeros(B, m, 60, 3)], dim=-1)
traj_do = (traj.detach() + noise).requires_grad_()  # the intervened branch: 0.3 m away
out = {"traj": traj, "logits": torch.zeros(B, m), "traj_do": traj_do}
print(f"{'lambda':>6} | {'loss':>8} {'gmm':>8} {'gmm_do':>8} {'l_do':>6}")
logs = {}
for lam in (0.0, 0.5, 1.0):
    loss, log = pcm_loss(out, batch, lambda_do=lam)
    logs[lam] = log
    print(f"{lam:6.1f} | {log['loss']:8.2f} {log['gmm']:8.2f} {log['gmm_do']:8.2f} {log['l_do']:6.3f}")
loss.backward()  # lambda = 1: gradients reach both branches
print(f"|grad| on Y: {float(traj.grad.norm()):.2f}, on Y~: {float(traj_do.grad.norm()):.2f}")

# %%
for lam, log in logs.items():
    want = log["gmm"] + log["gmm_do"] + lam * log["l_do"]
    check_close(f"Eq. (7) at lambda = {lam}", log["loss"], want, rtol=1e-5)
check_close("L_do of identical branches is 0", losses.intervention_loss(traj, traj, batch.target_mask), 0.0)
valid = batch.target_mask[:, None].expand(-1, m, -1)  # (B, m, T)
n_used = int(batch.target_mask.any(-1).sum())  # samples with a valid future step
want_ldo = ((traj[..., :2] - traj_do[..., :2]) ** 2).sum(-1)[valid].sum() / (n_used * m)
check_close("L_do = squared distance summed over valid steps, mean over modes and samples", logs[1.0]["l_do"],
            want_ldo, rtol=1e-5)
alone, _ = pcm_loss({"traj": traj, "logits": torch.zeros(B, m)}, batch, lambda_do=1.0)
check_close("without traj_do the loss is GMM(Y) alone", alone, logs[1.0]["gmm"], rtol=1e-5)
assert float(traj_do.grad.norm()) > 0, "the intervened branch must receive gradients (its GMM loss and L_do)"
print("Eq. (7) = GMM(Y) + GMM(Y~) + lambda L_do")

# %% [markdown]
# ## 6. How the loss relates to the four metrics (briefly; notebook 08 teaches them)
#
# The paper reports UniTraj's metrics over the $m = 6$ modes (Section IV-C): **minADE6** / **minFDE6**, the
# average / final L2 error of the best mode; **miss rate**, the share of samples with minFDE6 > 2 m; and
# **brier-minFDE**, minFDE6 + $(1 - p)^2$ with $p$ the probability of the min-FDE mode. The regression part of the
# loss trains the winner, i.e. exactly the mode that minADE / minFDE look at -- averaging optimises something
# else. The cross-entropy trains $p$, which only brier-minFDE looks at. `pcm_lite.evaluation.metrics.compute_metrics` on the
# three toy predictors ($m$ = 2 here, the names keep the "6"):

# %%
rows = {}
for name, (model, _) in runs.items():
    with torch.no_grad():
        out_toy = model(TOY_N)
        met = compute_metrics(out_toy["traj"], out_toy["logits"], toy_target, toy_mask)  # each (N,)
    rows[name] = {k: float(v.mean()) for k, v in met.items()}
print(f"{'predictor':>20} | " + " ".join(f"{k:>12}" for k in next(iter(rows.values()))))
for name, r in rows.items():
    print(f"{name:>20} | " + " ".join(f"{v:12.3f}" for v in r.values()))

# %%
wta_m, avg_m, dead_m = rows["winner-takes-all"], rows["averaging"], rows["WTA, mode 1 parked"]
assert wta_m["minFDE6"] < 0.5 * avg_m["minFDE6"], "WTA must beat averaging on minFDE by a wide margin"
assert wta_m["minFDE6"] < 0.5 * dead_m["minFDE6"], "a dead mode wastes half of the m = 2 guesses"
expected = share_left * (1 - share_left) ** 2 + (1 - share_left) * share_left**2  # E[(1 - p)^2], calibrated p
assert abs(wta_m["brier_minFDE"] - wta_m["minFDE6"] - expected) < 0.05, (
    f"with calibrated p the brier penalty is about {expected:.2f}, "
    f"got {wta_m['brier_minFDE'] - wta_m['minFDE6']:.2f}")
print(f"minFDE: WTA {wta_m['minFDE6']:.2f} m vs averaging {avg_m['minFDE6']:.2f} m")


# %% tags=["hide-input"]
pl = float(p_left_mode)
display(Markdown(rf"""
**What you should see.** Winner-takes-all has by far the lowest errors (minADE {wta_m['minADE6']:.1f} m,
minFDE {wta_m['minFDE6']:.1f} m: the spread of speeds and turn rates in the toy data; a share of
{wta_m['miss_rate']:.0%} of the cars is still missed by more than 2 m), while averaging and the dead mode miss the
cars by {avg_m['minFDE6']:.0f} m (averaging) and {dead_m['minFDE6']:.0f} m (dead mode) at 6 s. Brier-minFDE adds
$\mathbb{{E}}[(1-p)^2] = {pl:.2f} \cdot {1 - pl:.2f}^2 + {1 - pl:.2f} \cdot {pl:.2f}^2 \approx
{pl * (1 - pl) ** 2 + (1 - pl) * pl ** 2:.2f}$ to WTA's minFDE: with calibrated $p$ that is the least the data
allow -- the penalty rewards probabilities that are right, not ones that are sharp. (Averaging's brier penalty is
$(1 - 0.5)^2 = 0.25$: its logits never learned.)
"""))

# %% [markdown]
# ## 7. Exercises
#
# Each exercise has a cell for your code and a check cell right below it. Nothing after the exercises needs your
# solutions.

# %% [markdown]
# **Exercise 1 -- the NLL from the covariance matrix.** Write `my_bivariate_nll(mu, log_sigma, rho, y)` for
# `mu`, `log_sigma`, `y` of shape `(..., 2)` and `rho` `(...)`, returning the full $-\log\mathcal{N}(y; \mu,
# \Sigma)$ (with the $\log 2\pi$, without clipping) computed from the **matrix** form: build $\Sigma$ `(..., 2, 2)`,
# then $\frac12 \mathbf d^\top \Sigma^{-1}\mathbf d + \frac12\log\det\Sigma + \log 2\pi$ with `torch.linalg.solve`
# (or `inv`) and `torch.logdet` (or `det`). The check compares it with `torch.distributions.MultivariateNormal` and
# with the package's closed form of section 1.

# %% tags=["solution"]
def my_bivariate_nll(mu, log_sigma, rho, y):
    # -log N(y; mu, Sigma) from Sigma's matrix form; mu, log_sigma, y (..., 2), rho (...) -> (...).
    ### BEGIN SOLUTION
    s = log_sigma.exp()  # (..., 2)
    off = rho * s[..., 0] * s[..., 1]
    Sigma = torch.stack([torch.stack([s[..., 0] ** 2, off], -1), torch.stack([off, s[..., 1] ** 2], -1)], -2)
    d = (y - mu)[..., None]  # (..., 2, 1)
    maha = (d.transpose(-1, -2) @ torch.linalg.solve(Sigma, d))[..., 0, 0]  # (...)
    return 0.5 * maha + 0.5 * torch.logdet(Sigma) + math.log(2 * math.pi)
    ### END SOLUTION


# %% tags=["check"]
g_ex = torch.Generator().manual_seed(3)
mu_ex = torch.randn(50, 2, generator=g_ex, dtype=torch.float64)
ls_ex = torch.empty(50, 2, dtype=torch.float64).uniform_(-1.5, 1.5, generator=g_ex)
rho_ex = torch.empty(50, dtype=torch.float64).uniform_(-0.45, 0.45, generator=g_ex)
y_ex = mu_ex + 1.5 * torch.randn(50, 2, generator=g_ex, dtype=torch.float64)
with forbid(losses.bivariate_nll):  # the matrix form, not the package's closed form
    got = my_bivariate_nll(mu_ex, ls_ex, rho_ex, y_ex)
assert got.shape == (50,), f"one NLL per sample: expected shape (50,), got {tuple(got.shape)}"
sd = ls_ex.exp()
cov_ex = torch.stack([torch.stack([sd[:, 0] ** 2, rho_ex * sd[:, 0] * sd[:, 1]], -1),
                      torch.stack([rho_ex * sd[:, 0] * sd[:, 1], sd[:, 1] ** 2], -1)], -2)
check_close("my_bivariate_nll vs -MultivariateNormal.log_prob", got,
            -MultivariateNormal(mu_ex, covariance_matrix=cov_ex).log_prob(y_ex), rtol=1e-8, atol=1e-8)
package = losses.bivariate_nll(torch.cat([mu_ex, ls_ex, rho_ex[:, None]], -1), y_ex) + LOG_2PI
check_close("my_bivariate_nll vs the package's closed form + log(2 pi)", got, package, rtol=1e-8, atol=1e-8)
print("my_bivariate_nll OK: the matrix form and the closed form agree")


# %% [markdown]
# **Exercise 2 -- winner selection with masks.** Write `my_winner(traj, target, target_mask)` returning the index
# `(B,)` of the mode whose means are closest to the target: the sum over the **valid** steps of the Euclidean
# distance $\lVert \mu_i(t) - \hat y(t) \rVert$, argmin over modes. Careful: a recorded target may hold NaN at
# invalid steps, and `NaN * 0` is NaN -- use `torch.where`. The check compares with `pcm_lite.model.losses.winner_mode`
# on data where invalid steps are NaN and where the best mode is only best on the valid steps.

# %% tags=["solution"]
def my_winner(traj, target, target_mask):
    # traj (B, m, T, >=2), target (B, T, 2), target_mask (B, T) -> (B,) index of the nearest mode.
    ### BEGIN SOLUTION
    dist = (traj[..., :2] - target[:, None]).norm(dim=-1)  # (B, m, T)
    dist = torch.where(target_mask[:, None], dist, torch.zeros_like(dist))
    return dist.sum(-1).argmin(-1)
    ### END SOLUTION


# %% tags=["check"]
g_ex = torch.Generator().manual_seed(4)
B_ex, m_ex, T_ex = 64, 6, 60
target_ex = 5 * torch.randn(B_ex, T_ex, 2, generator=g_ex)
n_valid = torch.randint(5, T_ex + 1, (B_ex, 1), generator=g_ex)
mask_ex = torch.arange(T_ex)[None] < n_valid  # (B, T): a valid prefix of 5..60 steps
traj_ex = torch.cat([target_ex[:, None] + 3 * torch.randn(B_ex, m_ex, T_ex, 2, generator=g_ex),
                     torch.zeros(B_ex, m_ex, T_ex, 3)], dim=-1)  # (B, m, T, 5)
best_ex = torch.randint(0, m_ex, (B_ex,), generator=g_ex)
idx_ex = torch.arange(B_ex)
traj_ex[idx_ex, best_ex, :, :2] = target_ex + 0.1  # nearest on the valid steps ...
traj_ex[idx_ex, best_ex] = torch.where(mask_ex[..., None], traj_ex[idx_ex, best_ex],
                                       torch.full_like(traj_ex[:, 0], 1e3))  # ... far on the invalid ones
target_nan = torch.where(mask_ex[..., None], target_ex, torch.full_like(target_ex, float("nan")))
want = losses.winner_mode(traj_ex, target_nan, mask_ex)
with forbid(losses.winner_mode, gmm_loss):  # yours must not call the package's
    got = my_winner(traj_ex, target_nan, mask_ex)
    got_zero = my_winner(traj_ex, torch.where(mask_ex[..., None], target_ex, torch.zeros_like(target_ex)), mask_ex)
assert got.shape == (B_ex,) and got.dtype == torch.long, f"expected (B,) long, got {got.shape} {got.dtype}"
assert torch.equal(got, want), (
    "differs from pcm_lite.model.losses.winner_mode: count only the valid steps "
    "(torch.where, not * mask: NaN * 0 is NaN)")
assert torch.equal(got, best_ex), "the planted best mode must win"
assert torch.equal(got_zero, best_ex), (  # finite junk (zeros) at the invalid steps instead of NaN
    "invalid steps must not count even when they hold finite values: use target_mask")
print("my_winner OK")


# %% [markdown]
# The package's version, `pcm_lite.model.losses.winner_mode` (it runs under `torch.no_grad()`: the choice of the
# winner is not differentiated, only the winner's NLL is):

# %%
show_source(losses.winner_mode)


# %% [markdown]
# **Exercise 3 -- a stable cross-entropy.** Write `my_cross_entropy(logits, winner)` = the mean over the batch of
# $-z_{\hat i} + \log\sum_j e^{z_j}$ for raw logits `(B, m)` and winner indices `(B,)`, **without**
# `F.cross_entropy` / `log_softmax` / `logsumexp`: subtract the row maximum before exponentiating (the log-sum-exp
# trick), so that logits of 1000 do not overflow.

# %% tags=["solution"]
def my_cross_entropy(logits, winner):
    # Mean over B of -log softmax(logits)[winner], stable for large logits.
    ### BEGIN SOLUTION
    z_max = logits.max(dim=-1, keepdim=True).values  # (B, 1)
    lse = z_max[:, 0] + torch.log(torch.exp(logits - z_max).sum(-1))  # (B,)
    return (lse - logits.gather(-1, winner[:, None])[:, 0]).mean()
    ### END SOLUTION


# %% tags=["check"]
g_ex = torch.Generator().manual_seed(5)
z_ex = 3 * torch.randn(32, 6, generator=g_ex)
w_ex = torch.randint(0, 6, (32,), generator=g_ex)
want, want_big = F.cross_entropy(z_ex, w_ex), F.cross_entropy(1000 * z_ex, w_ex)
with forbid(F.cross_entropy, F.log_softmax):  # by hand: yours must not call torch's
    got, big = my_cross_entropy(z_ex, w_ex), my_cross_entropy(1000 * z_ex, w_ex)
check_close("my_cross_entropy vs F.cross_entropy", got, want, rtol=1e-5)
assert torch.isfinite(big), "logits of ~1000 overflow exp(): subtract the row maximum first"
check_close("large logits", big, want_big, rtol=1e-5)
print("my_cross_entropy OK")


# %% [markdown]
# **Exercise 4 -- the GMM loss as a module.** Write the `forward` of `MyGMMLoss(traj, logits, target, target_mask)`
# returning `(loss, nll, ce)`, Eq. (6) with the package's details (section 2): the winner mode (your `my_winner`),
# the winner's NLL summed over the valid steps (`bivariate_nll`, with its clipping), the cross-entropy of the raw
# logits with the winner as label, each averaged over the samples that have at least one valid future step (0 when
# none has), and `loss = nll + ce`. Invalid target steps may hold NaN: no NaN may reach the loss *or its
# gradient*. The check runs a PCM with fixed weights on a batch and compares your loss and its gradient with
# respect to every weight of the model with the package's `gmm_loss`, which is switched off while yours runs.

# %% tags=["solution"]
class MyGMMLoss(nn.Module):
    def forward(self, traj, logits, target, target_mask):
        # traj (B, m, T, 5), logits (B, m), target (B, T, 2), target_mask (B, T) -> (loss, nll, ce) scalars
        ### BEGIN SOLUTION
        mask = target_mask.bool()
        winner = my_winner(traj, target, mask)  # (B,)
        best = traj[torch.arange(len(traj)), winner]  # (B, T, 5)
        safe = torch.where(mask[..., None], target, best[..., :2].detach())  # no NaN at invalid steps
        nll_t = bivariate_nll(best, safe)  # (B, T)
        nll = torch.where(mask, nll_t, torch.zeros_like(nll_t)).sum(-1)  # (B,)
        ce = F.cross_entropy(logits, winner, reduction="none")  # (B,)
        used = mask.any(-1)  # (B,)
        n = used.sum().clamp(min=1)
        nll_mean = torch.where(used, nll, torch.zeros_like(nll)).sum() / n
        ce_mean = torch.where(used, ce, torch.zeros_like(ce)).sum() / n
        return nll_mean + ce_mean, nll_mean, ce_mean
        ### END SOLUTION


# %% tags=["check"]
torch.manual_seed(SEED + 7)
pcm_ex = build_model("pcm", ModelConfig(d=32, num_heads=2, num_latents=8, enc_self_layers=1, dec_layers=1,
                                        ode_hidden=16)).eval()  # fixed reference weights
with torch.no_grad():
    pcm_ex.decoder.head.weight.normal_(0.0, 0.02)  # the mu rows start at 0: make them matter
b_ex = random_batch(B=6, generator=torch.Generator().manual_seed(SEED + 7))
b_ex.target_mask[0] = False  # a sample without any valid future step
b_ex.target_mask[1, 30:] = False
b_ex.target[~b_ex.target_mask] = float("nan")  # garbage at the invalid steps
out_ex = pcm_ex(b_ex)
weights = dict(pcm_ex.named_parameters())
want_loss, want_parts = gmm_loss(out_ex["traj"], out_ex["logits"], b_ex.target, b_ex.target_mask)
want_grads = torch.autograd.grad(want_loss, list(weights.values()), retain_graph=True, allow_unused=True)
with forbid(gmm_loss):
    got_loss, got_nll, got_ce = MyGMMLoss()(out_ex["traj"], out_ex["logits"], b_ex.target, b_ex.target_mask)
check_close("loss", got_loss, want_loss, rtol=1e-5)
check_close("nll (mean over the samples used)", got_nll, want_parts["nll"], rtol=1e-5)
check_close("ce (mean over the samples used)", got_ce, want_parts["ce"], rtol=1e-5)
got_grads = torch.autograd.grad(got_loss, list(weights.values()), allow_unused=True)
for name, g_got, g_want in zip(weights, got_grads, want_grads):
    zero = torch.zeros_like(weights[name])
    assert g_got is None or torch.isfinite(g_got).all(), f"NaN in the gradient of {name}: use torch.where"
    check_close(f"gradient of the loss w.r.t. {name}", zero if g_got is None else g_got,
                zero if g_want is None else g_want, rtol=1e-4, atol=1e-6)
print(f"MyGMMLoss = gmm_loss on a PCM's output, gradients of all {len(weights)} weights included")

# %% [markdown]
# The package's version, `pcm_lite.model.losses.gmm_loss` (it also returns the winner and the number of samples
# used):

# %%
show_source(gmm_loss)

# %% [markdown]
# ## Summary
#
# * `pcm_lite.model.losses.bivariate_nll(params, target)`: the per-step bivariate Gaussian NLL in closed form, without
#   $\log 2\pi$, with $\log\sigma \in [-1.609, 5]$ and $\rho \in [-0.5, 0.5]$ (UniTraj / MTR).
# * `losses.winner_mode`: the mode with the smallest summed displacement over the valid steps;
#   `losses.gmm_loss(traj, logits, target, target_mask)`: Eq. (6) -- the winner's NLL summed over valid steps plus
#   the cross-entropy of the raw logits, averaged over the samples that have a valid step.
# * Winner-takes-all lets modes specialise where averaging collapses them onto a path nobody drives; its price
#   is dead modes, which a diverse initialisation (notebook 02's fan) avoids.
# * Without clipping, an exactly-right mode drives the NLL to $-\infty$ and $|\rho| \to 1$ makes it NaN.
# * `losses.intervention_loss` is $\mathcal{L}_{do}$ (Eq. 5) and `losses.pcm_loss(out, batch, lambda_do)` the
#   overall objective, Eq. (7).
#
# **Next.** Notebook 07 trains PCM with `pcm_loss` on a source city (`pcm_lite.training.loop`); notebook 08 evaluates it
# with the four metrics (`pcm_lite.evaluation.metrics`) in unseen cities; notebook 09 varies $\lambda$.
#
# ## Further reading
#
# * Y. Chai, B. Sapp, M. Bansal, D. Anguelov, *MultiPath: Multiple probabilistic anchor trajectory hypotheses for
#   behavior prediction*, CoRL 2019 -- the GMM loss with a hard mode assignment.
# * S. Shi, L. Jiang, D. Dai, B. Schiele, *Motion Transformer with global intention localization and local movement
#   refinement*, NeurIPS 2022 -- the `nll_loss_gmm_direct` with the clips used here.
# * N. Nayakanti et al., *Wayformer*, ICRA 2023, and L. Feng et al., *UniTraj*, ECCV 2024 -- the code base and
#   metrics the paper follows.
# * C. M. Bishop, *Mixture density networks*, 1994; and for WTA's dead modes: C. Rupprecht et al., *Learning in
#   an uncertain world: representing ambiguity through multiple hypotheses*, ICCV 2017.
