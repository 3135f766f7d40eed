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
# # 07 · Training PCM on a source city: loss curves, checkpoints
#
# Notebooks 02-06 built every piece of PCM: the scene embedding, the Perceiver encoder, the intervention
# $do(Z_M^-)$, the CausalODE decoder and the objective of Eq. (7). This notebook makes them learn. We assemble
# the model from a config, cut training samples out of one **source city**, take one optimisation step by hand
# (forward, the three loss terms, backward, gradient clipping, AdamW, the OneCycle learning-rate schedule), then
# let `pcm_lite.training.loop.train` do the same for a few epochs, watch the loss curves, and open the checkpoints it
# writes. Notebook 08 evaluates such a model in the cities it has never seen.
#
# **Learning goals**
# - build PCM from a `Config` and compare the classroom (`lite`) and paper sizes by parameter count;
# - build a training set with `ScenarioDataset`, read its skip report, split it by *scenario* for validation;
# - write one training step: Eq. (7) and its components, `backward`, `clip_grad_norm_`, `AdamW`, `OneCycleLR`;
# - run `train()`, read its progress bar, its loss curves and its validation brier-minFDE;
# - know what a checkpoint holds, load it safely (`weights_only=True`) and resume an interrupted run exactly.
#
# **Prerequisites**: notebooks 01 (datasets, `Batch`), 05 (the model) and 06 (the loss); PyTorch's training loop
# (`zero_grad`, `backward`, `step`).
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*,
# arXiv 2602.13936 (ICRA 2026): Section IV-B (implementation details: AdamW, OneCycleLR, 100 epochs) and the
# objective Eq. (7) of Section III-E.
#
# **Run time**: about 10 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. `FULL = True`
# trains on the whole source split for 10 epochs (about a minute).

# %%
import copy
import csv
import dataclasses
import math
import shutil

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Markdown, display
from torch.utils.data import Subset

from pcm_lite import paths
from pcm_lite.config import Config, ModelConfig, lite, paper
from pcm_lite.data.dataset import ScenarioDataset, collate
from pcm_lite.data.features import SKIP_REASONS
from pcm_lite.evaluation.evaluate import evaluate
from pcm_lite.experiments.plans import course_data
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.model.losses import pcm_loss
from pcm_lite.model.pcm import build_model, count_parameters
from pcm_lite.training.loop import epoch_batches, sample_meta, split_by_scenario, train, train_step
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (weights, intervention noise, data order)
FULL: bool = False  # True: the whole source train split with the lite preset's recipe (10 epochs, batch 32)
THREADS: int = 1  # torch CPU threads; this small model is as fast on 1 and stays fast on a busy machine
SOURCE: str = ""  # source (training) city; empty: the first city with data
TRAIN_SCENARIOS: int = 8  # scenarios of the source train split for training and validation (0: all)
EPOCHS: int = 3  # passes over the training samples
BATCH_SIZE: int = 16  # samples per optimiser step
LR: float = 3e-3  # OneCycleLR peak learning rate (lite preset: 1e-3; a 15-step cycle needs a higher peak)
VAL_FRACTION: float = 0.25  # share of the scenarios held out for validation

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
if FULL:  # the lite preset's own recipe on the whole split
    TRAIN_SCENARIOS, EPOCHS, BATCH_SIZE, LR = 0, lite().train.epochs, lite().train.batch_size, lite().train.lr
FIG_DIR = paths.generated_figures_dir()  # git-ignored
RUN_DIR = paths.cache_dir() / "notebook_runs" / "07_training"  # git-ignored; emptied for a fresh run
shutil.rmtree(RUN_DIR, ignore_errors=True)
# {city: {"train": folder, "test": folder}}: the bundled data/sample, else small generated cities
DATA, SOURCE, DATA_ORIGIN = course_data(SOURCE)
print(f"cities {list(DATA)} from {DATA_ORIGIN}; source city: {SOURCE}; torch threads = {n_threads}")


# %% [markdown]
# ## 1. The model, assembled from the config
#
# Everything an experiment needs sits in one dataclass, `pcm_lite.config.Config`: `features` (how a sample is
# cut: agents $A$, polylines $P$, points per polyline $L$), `model` (widths, layers, solver, $k$, $\lambda$) and
# `train` (epochs, batch, learning rate, clipping). Two presets exist: `lite()`, the classroom size that trains
# on 2 CPU cores, and `paper()`, the sizes of Section IV-B (width $d = 240$, 384 polylines of 20 points, 8
# decoder layers, six 3-layer ODE MLPs of width 200, dopri5). `build_model(name, cfg)` turns a config into a
# network; `name` picks a variant of Table III (`pcm`, `wayformer`, `pcm_no_ode`, `pcm_no_dis`).

# %%
def config_diff(a: Config, b: Config) -> list[tuple[str, object, object]]:
    # (section.field, a's value, b's value) for every field where the two configs differ
    rows = []
    for section in ("features", "model", "train"):
        da, db = dataclasses.asdict(getattr(a, section)), dataclasses.asdict(getattr(b, section))
        rows += [(f"{section}.{k}", da[k], db[k]) for k in da if da[k] != db[k]]
    return rows


cfg_lite, cfg_paper = lite(), paper()
lines = ["| field | lite | paper |", "| --- | --- | --- |"]
lines += [f"| `{name}` | {va} | {vb} |" for name, va, vb in config_diff(cfg_lite, cfg_paper)]
display(Markdown("\n".join(lines)))

# %%
models = {"lite": build_model("pcm", cfg_lite), "paper": build_model("pcm", cfg_paper)}
parts = {name: {part: count_parameters(mod) for part, mod in m.named_children()}
         for name, m in models.items()}
parts["lite"]["  of which ODE MLPs"] = count_parameters(models["lite"].decoder.ode)
parts["paper"]["  of which ODE MLPs"] = count_parameters(models["paper"].decoder.ode)
print(f"{'module':>22} {'lite':>12} {'paper':>12}")
for part in parts["lite"]:
    print(f"{part:>22} {parts['lite'][part]:>12,} {parts['paper'][part]:>12,}")
totals = {name: count_parameters(m) for name, m in models.items()}
print(f"{'total':>22} {totals['lite']:>12,} {totals['paper']:>12,}   (paper / lite = "
      f"{totals['paper'] / totals['lite']:.0f}x)")
wf = build_model("wayformer", cfg_lite)
print(f"Wayformer-lite (no ODE queries, no intervention) at lite size: {count_parameters(wf):,} parameters")

# %%
for name, m in models.items():
    assert sum(count_parameters(c) for c in m.children()) == totals[name], (
        f"{name}: the parts must add up to the total")
assert totals["paper"] > 10 * totals["lite"], "the paper's model is more than ten times larger"
del models  # the paper-sized model is not needed below

# %% tags=["hide-input"]
share = parts["paper"]["decoder"] / totals["paper"]
display(Markdown(f"""
The lite model has {totals['lite'] / 1e6:.1f} M parameters, the paper's {totals['paper'] / 1e6:.1f} M --
{totals['paper'] / totals['lite']:.0f} times more, {share:.0%} of it in the decoder ({cfg_paper.model.dec_layers}
layers of width {cfg_paper.model.d}). Wayformer-lite has learned queries instead of ODE rollouts and no
intervention branch; the ODE MLPs themselves are small ({parts['lite']['  of which ODE MLPs'] / 1e3:.0f} k
parameters at lite size). What makes PCM slower to train is not its size but the ODE solve of every rollout,
forward and back (the lite preset: RK4 steps of 0.5 s, outputs every 0.1 s).
"""))


# %% [markdown]
# ## 2. The data: one source city, split by scenario
#
# Here we train on one bundled city, the classroom recipe; the zero-shot protocol of notebook 08 and `pcm-lite
# reproduce` trains on a generated source *dataset* that mixes four cities. `ScenarioDataset` reads a ScenarioNet database, cuts one
# agent-centric sample per prediction target (notebook 01) and caches the arrays. Targets that cannot give a
# sample are **counted, never dropped silently**: the report names every reason. On the bundled cities every
# listed target is valid over the whole window, so nothing is skipped; to see the counter at work, ask for
# pedestrian targets in a city whose `tracks_to_predict` lists only vehicles.

# %%
feature_cfg = cfg_lite.features
source_train = ScenarioDataset(DATA[SOURCE]["train"], feature_cfg, verbose=False)
print(f"{SOURCE}/train:", source_train.report())
pedestrians_only = dataclasses.replace(feature_cfg, predict_types=("PEDESTRIAN",))
no_vehicles = ScenarioDataset(DATA[SOURCE]["test"], pedestrians_only, cache=False, verbose=False)
print(f"{SOURCE}/test, pedestrian targets only:", no_vehicles.report())
display(Markdown("| skip reason | meaning |\n| --- | --- |\n"
                 + "\n".join(f"| `{k}` | {v} |" for k, v in SKIP_REASONS.items())))


# %% [markdown]
# For a classroom run we keep the first `TRAIN_SCENARIOS` scenarios (sorted by id) of the source split. The
# trainer holds out `VAL_FRACTION` of the **scenarios** -- not of the samples -- for validation:
# `split_by_scenario` takes the scenarios with the smallest hash of their id (dataset, city and scenario id), so
# no scene is seen on both sides and every method and seed shares the split:

# %%
show_source(split_by_scenario)

# %%
scenario_ids = sorted({m["scenario_id"] for m in source_train.meta})
keep = set(scenario_ids[:TRAIN_SCENARIOS] if TRAIN_SCENARIOS else scenario_ids)
train_set = Subset(source_train, [i for i, m in enumerate(source_train.meta) if m["scenario_id"] in keep])
metas = sample_meta(train_set)
train_idx, val_idx = split_by_scenario(metas, VAL_FRACTION)
val_scenarios = sorted({metas[i]["scenario_id"] for i in val_idx})
print(f"{len(keep)} of {len(scenario_ids)} scenarios -> {len(train_set)} samples: "
      f"{len(train_idx)} for training, {len(val_idx)} for validation (scenarios {val_scenarios})")

# %%
train_scen = {metas[i]["scenario_id"] for i in train_idx}
assert not train_scen & set(val_scenarios), "a scenario must never be on both sides of the split"
assert len(train_idx) + len(val_idx) == len(train_set), "every sample is either training or validation"
assert len(val_idx) > 0 and len(train_idx) >= BATCH_SIZE, "need validation samples and one full batch"


# %% [markdown]
# ## 3. One training step by hand
#
# **Idea.** A step is: predict, score, differentiate, clip, update, advance the schedule. In training mode PCM
# runs **two branches** on the same batch: the original context $\mathbf{C}$ gives $\mathbf{Y}$, the intervened
# context $\tilde{\mathbf{C}}$ (with $Z_M^-$ replaced by noise) gives $\tilde{\mathbf{Y}}$.
#
# **Equation** (7), the overall objective:
#
# $$\mathcal{L} = \mathcal{L}_{GMM}(\mathbf{Y}, \hat{\mathbf{Y}}) + \mathcal{L}_{GMM}(\tilde{\mathbf{Y}},
# \hat{\mathbf{Y}}) + \lambda\,\mathcal{L}_{do}(\mathbf{Y}, \tilde{\mathbf{Y}}),$$
#
# with $\mathcal{L}_{GMM}$ the winner-mode Gaussian NLL plus the mode cross-entropy (Eq. 6, notebook 06) and
# $\mathcal{L}_{do} = \frac1T\sum_j \lVert f_{\theta_2}(\mathbf{C}) - f_{\theta_2}(\tilde{\mathbf{C}})\rVert^2$
# (Eq. 5). The optimiser is AdamW with weight decay $10^{-2}$; the gradient is clipped to norm 5 before the
# step.
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $\mathbf{Y}$ (means, log sigmas, rho of $m = 6$ modes) | `out["traj"]` | (B, 6, 60, 5) | m |
# | mode scores (softmax -> $p_i$) | `out["logits"]` | (B, 6) | -- |
# | $\tilde{\mathbf{Y}}$, intervened branch | `out["traj_do"]`, `out["logits_do"]` | (B, 6, 60, 5), (B, 6) | m |
# | $\hat{\mathbf{Y}}$, ground truth | `batch.target` | (B, 60, 2) | m |
# | valid future steps | `batch.target_mask` | (B, 60) | bool |
# | $\lambda$ | `cfg.model.lambda_do` | scalar | -- |
# | learning rate $\eta_t$ | `scheduler.get_last_lr()[0]` | scalar | -- |
# | max gradient norm | `cfg.train.grad_clip` | scalar (5.0) | -- |
#
# The loss as the package computes it (notebook 06 built it), `pcm_lite.model.losses.pcm_loss`:

# %%
show_source(pcm_loss)

# %%
cfg = dataclasses.replace(cfg_lite, train=dataclasses.replace(
    cfg_lite.train, epochs=EPOCHS, batch_size=BATCH_SIZE, lr=LR, val_fraction=VAL_FRACTION, seed=SEED))
torch.manual_seed(SEED)
model = build_model("pcm", cfg)
batch = collate([train_set[i] for i in train_idx[:BATCH_SIZE]])
model.train()  # training mode: the intervened branch runs too
torch.manual_seed(SEED)  # the intervention noise comes from torch's global generator
out = model(batch)
for key, value in out.items():
    print(f"out[{key!r}]: {tuple(value.shape)}")
loss, log = pcm_loss(out, batch, cfg.model.lambda_do)
print({k: round(v, 3) for k, v in log.items()})

# %%
check_close("L = GMM(Y) + GMM(Y~) + lambda L_do", log["loss"],
            log["gmm"] + log["gmm_do"] + cfg.model.lambda_do * log["l_do"], rtol=1e-5)
assert log["l_do"] >= 0 and "traj_do" in out, "training mode must run the intervened branch"

# %% [markdown]
# The GMM terms are in the thousands because the regression NLL is **summed** over the 60 future steps (as in
# UniTraj) and an untrained model is metres off with sigmas of about a metre. $\mathcal{L}_{do}$ is exactly 0 at
# the start: the decoder predicts an offset on top of the ODE rollout, and that offset's weights start at zero
# (`pcm_lite.model.decoder`), so both branches predict the physics rollout itself. It becomes positive as soon as the
# decoder starts reading the map.
#
# **Backward, clip, step.** `clip_grad_norm_` returns the norm *before* clipping; the schedule's learning rate
# is the one `optimizer.step()` uses, then `scheduler.step()` moves it along.

# %%
optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
total_steps = cfg.train.epochs * math.ceil(len(train_idx) / cfg.train.batch_size)
scheduler = torch.optim.lr_scheduler.OneCycleLR(optimizer, max_lr=cfg.train.lr, total_steps=total_steps)
before = copy.deepcopy(model.state_dict())

torch.manual_seed(SEED)  # the same intervention noise as above: the package's step (you write one in exercise 1)
step = train_step(model, batch, optimizer, scheduler, lambda o, b: pcm_loss(o, b, cfg.model.lambda_do),
                  cfg.train.grad_clip)
grad_norm, lr_used = step["grad_norm"], step["lr"]

moved = max(float((model.state_dict()[k] - v).abs().max()) for k, v in before.items())
torch.manual_seed(SEED)  # same noise, same batch: the loss after the step
with torch.no_grad():
    loss_after, _ = pcm_loss(model(batch), batch, cfg.model.lambda_do)
print(f"gradient norm {float(grad_norm):.1f} -> clipped to {cfg.train.grad_clip}; lr used {lr_used:.2e}, "
      f"next {scheduler.get_last_lr()[0]:.2e}; largest weight change {moved:.2e}")
print(f"loss on the same batch: {float(loss.detach()):.1f} before, {float(loss_after):.1f} after one step")

# %%
clipped = torch.sqrt(sum((p.grad ** 2).sum() for p in model.parameters() if p.grad is not None))
assert float(clipped) <= cfg.train.grad_clip * (1 + 1e-4), f"gradient not clipped: norm {float(clipped)}"
assert moved > 0, "optimizer.step() must change the weights"
check_close("first learning rate = max_lr / 25 (OneCycleLR's div_factor)", lr_used, cfg.train.lr / 25)


# %% [markdown]
# **The OneCycle schedule.** OneCycleLR starts at $\eta_{max}/25$, rises along half a cosine to $\eta_{max}$
# over the first 30 % of the steps, then falls along another half cosine to $\eta_{max}/(25\cdot 10^4)$ at the
# last step. The first step therefore moves each weight by only about $\eta_{max}/25$ (AdamW's first step is
# about $\eta$ per weight, whatever the gradient's size); the big changes come at the peak. `train()` lays one
# cycle over the whole run (`epochs x steps per epoch`, or `max_steps` when smaller). Our classroom run peaks at
# $3\cdot10^{-3}$, three times the lite preset's $10^{-3}$: a cycle of 15 steps needs a higher peak to get
# anywhere (with $10^{-3}$ the validation error after 15 steps was clearly higher in our trials).

# %% tags=["hide-input"]
def schedule(total, max_lr):
    # the learning rate of each of `total` optimiser steps under OneCycleLR (defaults of torch)
    opt = torch.optim.AdamW([torch.zeros(1, requires_grad=True)], lr=max_lr)
    sch = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=max_lr, total_steps=total)
    lrs = []
    for _ in range(total):
        lrs.append(sch.get_last_lr()[0])
        opt.step()
        sch.step()
    return np.array(lrs)


fig, axes = plt.subplots(1, 2, figsize=(10, 3))
axes[0].plot(np.arange(1, total_steps + 1), schedule(total_steps, cfg.train.lr), marker="o")
axes[0].set(title=f"this notebook's run: {total_steps} steps", xlabel="optimiser step",
            ylabel="learning rate")
paper_steps = cfg_paper.train.epochs * 10  # 100 epochs of (say) 10 steps
axes[1].plot(np.arange(1, paper_steps + 1), schedule(paper_steps, cfg_paper.train.lr))
axes[1].set(title="paper preset: 100 epochs x 10 steps, max lr 2e-4", xlabel="optimiser step", yscale="log")
fig.tight_layout()
fig.savefig(FIG_DIR / "07_onecycle.png", dpi=100)
plt.show()


# %% [markdown]
# ## 4. `train()`: the same step, for a few epochs
#
# `pcm_lite.training.loop.train(cfg, train_folders, ...)` runs exactly that step over every batch, validates after each
# epoch, and writes `last.pt` (every epoch), `best.pt` (lowest validation brier-minFDE), `train_log.csv` (one
# row per step) and `history.json` (one row per epoch). It accepts folders or a ready dataset, here our subset.
# Decisions the paper leaves open (documented in the module): the data order of epoch $e$ is a permutation
# seeded by a hash of `(seed, e)`, and torch's generator (the intervention noise) is re-seeded from `(seed, e)`
# at every epoch -- that is what makes a resumed run replay the same epochs:

# %%
show_source(epoch_batches)

# %%
order_1 = epoch_batches(list(range(10)), 4, SEED, epoch=1)
order_2 = epoch_batches(list(range(10)), 4, SEED, epoch=2)
print(f"epoch 1: {order_1}\nepoch 2: {order_2}")
assert epoch_batches(list(range(10)), 4, SEED, epoch=1) == order_1, "the same (seed, epoch) gives the same batches"
assert sorted(sum(order_1, [])) == list(range(10)), "every index once per epoch"

# %% [markdown]
# **Predict, then run.** (1) `best.pt` is the epoch with the lowest *validation brier-minFDE*. Why not the epoch
# with the lowest training loss, and which of the three epochs do you expect it to be here? (2) Had we set
# $\lambda = 0$ (no $\mathcal{L}_{do}$ term), would the validation curves of this short run look different?

# %% [markdown] tags=["instructor"]
# **Answer.** (1) The training loss is measured on the samples the model is fitted to and includes the
# intervened branch and $\mathcal{L}_{do}$; it says nothing about scenes the model has not seen. Validation
# brier-minFDE is computed on held-out *scenarios* (no scene on both sides) and scores what the evaluation
# scores: the best mode's end point and the probability given to it. With a OneCycle schedule over three epochs
# the weights still improve in the last, annealed epoch, so expect the last one -- but with a few dozen validation
# samples an earlier epoch can win by noise; that is exactly the case `best.pt` is for. (2) Hardly: the GMM
# terms are in the thousands (the NLL is summed over 60 steps) while $\mathcal{L}_{do}$ starts at exactly 0 and
# stays small next to them, so its gradient barely moves the weights in a run this short; the intervened branch trains through its
# own GMM loss either way. What $\lambda$ does with real training budgets is notebook 09's sweep.

# %%
res = train(cfg, train_set, out_dir=RUN_DIR, model_name="pcm", threads=THREADS, progress=True)
print(f"\n{res['steps']} steps in {res['epochs']} epochs on {res['n_train']} samples "
      f"({res['n_val']} for validation) in {res['wall_s']:.1f} s")
best = res["best_metrics"]
print(f"best epoch {best['epoch']}: validation minADE6 {best['val_minADE6']:.2f} m, minFDE6 "
      f"{best['val_minFDE6']:.2f} m, brier-minFDE {best['val_brier_minFDE']:.2f}, "
      f"miss rate {best['val_miss_rate']:.2f}")

# %% tags=["hide-input"]
def per_epoch(key, fmt):  # one metric over the epochs, "a -> b -> c"
    return " → ".join(format(h[key], fmt) for h in res["history"])


display(Markdown(f"""
**What you should see** ({res['epochs']} epochs of {res['steps'] // res['epochs']} steps): the progress bar shows
the loss, the learning rate and the samples per second; after each epoch one line with the training loss and the
validation metrics. Here the mean training loss per epoch went {per_epoch('train_loss', '.0f')}, the validation
brier-minFDE {per_epoch('val_brier_minFDE', '.2f')} and minFDE6 {per_epoch('val_minFDE6', '.1f')} m; `best.pt`
is epoch {best['epoch']}, the one with the lowest validation brier-minFDE. With {res['n_val']} validation samples
from {len(val_scenarios)} scenes, a step of a few tenths between epochs is within the noise. This is a model
trained for seconds on {res['n_train']} samples: it has learned the scale of the motion, not the roads; notebook
08 compares it with constant velocity. `FULL = True` or `pcm-lite reproduce` train longer.
"""))

# %% tags=["hide-input"]
with open(RUN_DIR / "train_log.csv") as f:
    log_rows = [{k: float(v) for k, v in row.items()} for row in csv.DictReader(f)]
step = [r["step"] for r in log_rows]
fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
axes[0].plot(step, [r["loss"] for r in log_rows], label="L (Eq. 7)", color="k")
axes[0].plot(step, [r["loss_gmm"] for r in log_rows], label="GMM(Y)", ls="--")
axes[0].plot(step, [r["loss_gmm_do"] for r in log_rows], label="GMM(Y~)", ls=":")
axes[0].set(yscale="log", xlabel="step", ylabel="loss", title="training loss per step")
axes[0].legend(fontsize=8)
axes[1].plot(step, [r["loss_l_do"] for r in log_rows], color="tab:purple")
axes[1].set(xlabel="step", ylabel="L_do (m^2)", title="intervention loss L_do (Eq. 5)")
ep = [h["epoch"] for h in res["history"]]
axes[2].plot(ep, [h["val_brier_minFDE"] for h in res["history"]], marker="o", label="brier-minFDE")
axes[2].plot(ep, [h["val_minFDE6"] for h in res["history"]], marker="s", label="minFDE6 (m)")
axes[2].plot(ep, [h["val_minADE6"] for h in res["history"]], marker="^", label="minADE6 (m)")
axes[2].set(xlabel="epoch", title=f"validation ({res['n_val']} samples of {SOURCE})", xticks=ep)
axes[2].legend(fontsize=8)
fig.tight_layout()
fig.savefig(FIG_DIR / "07_loss_curves.png", dpi=100)
plt.show()

# %%
hist = res["history"]
assert len(hist) == EPOCHS and res["completed"], f"expected {EPOCHS} finished epochs, got {len(hist)}"
assert hist[-1]["train_loss"] < hist[0]["train_loss"], "the training loss should fall over the epochs"
assert all(math.isfinite(h["val_brier_minFDE"]) for h in hist), "every epoch has a finite validation score"
print(f"training loss per epoch: {[round(h['train_loss'], 1) for h in hist]}; "
      f"validation brier-minFDE: {[round(h['val_brier_minFDE'], 2) for h in hist]}")

# %% [markdown]
# ## 5. Checkpoints: what is inside, loading them safely, resuming
#
# A checkpoint is a plain dict saved with `torch.save`: the weights, the config as a dict (so the model can be
# rebuilt without the code that trained it), the per-epoch metrics and per-step log, the epoch and step
# counters, the optimiser and scheduler states and the random-generator states -- **only tensors and builtins**,
# so it loads with `torch.load(..., weights_only=True)`. That flag matters: a `.pt` file is a pickle, and
# unpickling an arbitrary file can run arbitrary code; `weights_only=True` refuses anything but tensors and
# plain containers.

# %%
ckpt = torch.load(RUN_DIR / "best.pt", map_location="cpu", weights_only=True)


def describe(value):
    # a one-line summary of a checkpoint entry
    if isinstance(value, dict):
        keys = ", ".join(map(str, list(value)[:4])) + (", ..." if len(value) > 4 else "")
        return f"dict of {len(value)} ({keys})"
    if isinstance(value, list):
        return f"list of {len(value)}"
    return repr(value)


for key, value in ckpt.items():
    print(f"{key:>12}: {describe(value)}")
n_weights = sum(t.numel() for t in ckpt["state_dict"].values())
stored = Config.from_dict(ckpt["config"])  # the config travels with the weights
print(f"\n{n_weights:,} weights; stored config: preset {stored.name!r}, d = {stored.model.d}, "
      f"k = {stored.model.k}, lambda = {stored.model.lambda_do}, epochs = {stored.train.epochs}")


# %%
class NotATensor:  # any custom object: a pickle of it could run code when loaded
    pass


bad_path = RUN_DIR / "not_weights_only.pt"
torch.save({"state_dict": {}, "payload": NotATensor()}, bad_path)
try:
    torch.load(bad_path, weights_only=True)
    print("loaded?!")
except Exception as err:  # torch raises pickle.UnpicklingError
    print(f"refused: {type(err).__name__}: {str(err).splitlines()[0][:150]}")


# %% [markdown]
# `load_checkpoint` does the safe load, rebuilds the model from the stored config and puts it in eval mode (only
# the original branch runs at test time). As a check, the best checkpoint must give back, on the validation
# samples, exactly the score the trainer recorded for its epoch:

# %%
show_source(load_checkpoint)

# %%
best_model, best_cfg, best_ckpt = load_checkpoint(RUN_DIR / "best.pt")
val_result = evaluate(best_model, None, best_cfg, dataset=Subset(train_set, val_idx))
recorded = best_ckpt["metrics"][best_ckpt["epoch"] - 1]["val_brier_minFDE"]
print(f"best.pt (epoch {best_ckpt['epoch']}): brier-minFDE {val_result['groups']['all']['brier_minFDE']:.4f} "
      f"re-evaluated, {recorded:.4f} recorded")
check_close("re-evaluated vs recorded validation brier-minFDE", val_result["groups"]["all"]["brier_minFDE"],
            recorded, rtol=1e-4)

# %% [markdown]
# **Resuming.** `train(..., resume="last.pt")` restores the weights, the optimiser (AdamW's moment estimates),
# the scheduler position and the random generators, then carries on with the next epoch. Because the data order
# and the noise of every epoch depend only on `(seed, epoch)`, an interrupted and resumed run ends with **the
# same weights** as an uninterrupted one. We prove it on a tiny run -- a small PCM (width 16, Euler steps, so
# that it takes a second) on the first 8 training samples, batch 4, two epochs: once straight through, once
# stopped after epoch 1 (`stop_after_epoch=1`, as if the laptop had been closed) and resumed.

# %%
tiny_set = Subset(train_set, train_idx[:8])
small_model = ModelConfig(d=16, num_heads=2, num_latents=4, enc_self_layers=1, dec_layers=1, ode_hidden=16,
                          ode_layers=2, ode_method="euler")  # a small PCM, intervention included
cfg_tiny = dataclasses.replace(cfg, model=small_model, train=dataclasses.replace(
    cfg.train, epochs=2, batch_size=4, val_fraction=0.0))
straight = train(cfg_tiny, tiny_set, out_dir=RUN_DIR / "straight", threads=THREADS, progress=False)
cut = train(cfg_tiny, tiny_set, out_dir=RUN_DIR / "resumed", threads=THREADS, progress=False,
            stop_after_epoch=1)
print(f"interrupted: {cut['steps']} of {cut['total_steps']} steps, completed = {cut['completed']}")
resumed = train(cfg_tiny, tiny_set, out_dir=RUN_DIR / "resumed", threads=THREADS, progress=False,
                resume=RUN_DIR / "resumed" / "last.pt")
print(f"resumed: {resumed['steps']} of {resumed['total_steps']} steps, completed = {resumed['completed']}")
w_straight = torch.load(straight["last"], weights_only=True)["state_dict"]
w_resumed = torch.load(resumed["last"], weights_only=True)["state_dict"]
diff = max(float((w_straight[k] - w_resumed[k]).abs().max()) for k in w_straight)
print(f"largest weight difference, straight vs interrupted + resumed: {diff:.2e}")

# %%
assert resumed["completed"] and resumed["steps"] == straight["steps"], "the resumed run finishes the schedule"
for k in w_straight:
    check_close(f"weight {k}", w_resumed[k], w_straight[k], rtol=1e-5, atol=1e-6)
print("resume is exact")


# %% [markdown] tags=["instructor"]
# **Instructor note** (dropped from the student version). The point of Section 4 is the *mechanics* (what a step
# does, what the progress bar and the curves show, what a checkpoint holds), not the numbers: a few steps on a
# few dozen samples cannot teach roads. If the class has 10 minutes, run it with `-p FULL True` (papermill)
# before the lesson and show the curves of that run. If a student's run is much slower than ~3 s per epoch,
# check `THREADS`: on a busy 2-core machine, 2 torch threads can be 10-40x slower than 1 for this model (OpenMP
# threads spin on each other).

# %% [markdown]
# ## 6. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- the training step.** Write `training_step(model, batch, optimizer, scheduler, lambda_do,
# grad_clip)` that does one step of Section 3 and returns a dict with the float values `loss` (Eq. 7, before
# the update), `grad_norm` (the gradient norm *before* clipping, as `clip_grad_norm_` returns it) and `lr` (the
# learning rate this step used). Order: training mode, forward once, `pcm_loss`, zero the gradients, backward,
# clip, optimiser step, scheduler step. The check compares your step with a reference on a small PCM and then
# runs five more of your steps on one fixed batch: the loss must fall.

# %% tags=["solution"]
def training_step(model, batch, optimizer, scheduler, lambda_do, grad_clip):
    # one optimisation step on `batch`; returns {'loss', 'grad_norm', 'lr'} as floats
    ### BEGIN SOLUTION
    model.train()
    out = model(batch)
    loss, _ = pcm_loss(out, batch, lambda_do)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    lr = scheduler.get_last_lr()[0]
    optimizer.step()
    scheduler.step()
    return {"loss": float(loss.detach()), "grad_norm": float(grad_norm), "lr": float(lr)}
    ### END SOLUTION


# %% tags=["check"]
small = ModelConfig(d=16, num_heads=2, num_latents=4, enc_self_layers=1, dec_layers=1, ode_hidden=16,
                    ode_layers=2, ode_method="euler")  # a small PCM: the check takes a second
torch.manual_seed(0)
m0 = build_model("pcm", small)
fixed = collate([train_set[i] for i in train_idx[:8]])


def fresh(m):  # AdamW at a constant learning rate of 1e-3
    opt = torch.optim.AdamW(m.parameters(), lr=1e-3, weight_decay=1e-2)
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)


mine, ref = copy.deepcopy(m0), copy.deepcopy(m0)
opt_mine, sch_mine = fresh(mine)
opt_ref, sch_ref = fresh(ref)
torch.manual_seed(1)
with forbid(train_step):  # yours must not call the package's step
    got = training_step(mine, fixed, opt_mine, sch_mine, lambda_do=1.0, grad_clip=5.0)
assert isinstance(got, dict) and {"loss", "grad_norm", "lr"} <= set(got), (
    f"return a dict with 'loss', 'grad_norm' and 'lr', got {got!r}")
torch.manual_seed(1)  # the reference step, with the same intervention noise
ref.train()
ref_loss, _ = pcm_loss(ref(fixed), fixed, 1.0)
opt_ref.zero_grad()
ref_loss.backward()
ref_norm = torch.nn.utils.clip_grad_norm_(ref.parameters(), 5.0)
opt_ref.step()
sch_ref.step()
check_close("loss (Eq. 7 before the update; call the model once, in training mode)", got["loss"],
            float(ref_loss.detach()))
check_close("grad_norm (the norm before clipping)", got["grad_norm"], float(ref_norm), rtol=1e-4)
check_close("lr (the rate this step used)", got["lr"], 1e-3)
for (name, p), q in zip(mine.named_parameters(), ref.parameters()):
    check_close(f"{name} after the step (clip before optimizer.step?)", p, q, rtol=1e-4, atol=1e-6)
assert sch_mine.last_epoch == 1, "call scheduler.step() once per training step, after optimizer.step()"
with forbid(train_step):
    losses = [training_step(mine, fixed, opt_mine, sch_mine, 1.0, 5.0)["loss"] for _ in range(5)]
assert losses[-1] < got["loss"], f"the loss should fall on a fixed batch: {[got['loss'], *losses]}"
print("training_step OK; loss on the fixed batch:", [round(x, 1) for x in [got["loss"], *losses]])


# %% [markdown]
# **Exercise 2 -- the OneCycle learning rate at step $s$.** With torch's defaults (`pct_start = 0.3`,
# `div_factor = 25`, `final_div_factor = 1e4`, cosine annealing), `OneCycleLR` gives optimiser step $s = 0, 1,
# \dots, N-1$ the rate
#
# $$\eta(s) = \begin{cases} \mathrm{cos\_anneal}(\eta_0, \eta_{max}, s / s_1) & s \le s_1 \\
# \mathrm{cos\_anneal}(\eta_{max}, \eta_{min}, (s - s_1) / (N - 1 - s_1)) & s > s_1 \end{cases}$$
#
# with $\eta_0 = \eta_{max}/25$, $\eta_{min} = \eta_0 / 10^4$, $s_1 = 0.3 N - 1$ (a float) and
# $\mathrm{cos\_anneal}(a, b, x) = b + \frac{a - b}{2}(1 + \cos \pi x)$. Write `onecycle_lr(step, total_steps,
# max_lr)`. The check compares it with torch's scheduler at every step of a 15- and a 1000-step run.

# %% tags=["solution"]
def onecycle_lr(step, total_steps, max_lr):
    # learning rate of optimiser step `step` (0-based) under torch's OneCycleLR defaults
    ### BEGIN SOLUTION
    eta0 = max_lr / 25.0
    eta_min = eta0 / 1e4
    s1 = 0.3 * total_steps - 1

    def cos_anneal(a, b, x):
        return b + (a - b) / 2 * (1 + math.cos(math.pi * x))

    if step <= s1:
        return cos_anneal(eta0, max_lr, step / s1)
    return cos_anneal(max_lr, eta_min, (step - s1) / (total_steps - 1 - s1))
    ### END SOLUTION


# %% tags=["check"]
for n, peak in ((15, 1e-3), (1000, 2e-4)):
    want = schedule(n, peak)  # torch's OneCycleLR, from Section 3
    with forbid(schedule):  # the formula, not the torch scheduler of section 3
        got = np.array([onecycle_lr(s, n, peak) for s in range(n)])
    check_close(f"onecycle_lr over a {n}-step run (is s1 = 0.3 N - 1?)", got, want, rtol=1e-6, atol=1e-12)
assert abs(onecycle_lr(0, 100, 1e-3) - 4e-5) < 1e-12, "step 0 starts at max_lr / 25"
print(f"onecycle_lr OK: peak {max(onecycle_lr(s, 1000, 2e-4) for s in range(1000)):.2e} at step "
      f"{int(np.argmax([onecycle_lr(s, 1000, 2e-4) for s in range(1000)]))} of 1000")

# %% [markdown]
# ## Summary
#
# - `Config` = features + model + train; `lite()` trains on a laptop, `paper()` has the paper's sizes (section 1
#   prints both parameter counts). `build_model(name, cfg)` builds PCM or a Table III variant.
# - The training data here come from **one** bundled city (the zero-shot protocol's source dataset mixes four);
#   the validation split is by scenario, skips are counted in the dataset report.
# - One step = forward (two branches in training mode) -> Eq. (7) -> backward -> clip to norm 5 -> AdamW ->
#   OneCycleLR. `pcm_lite.training.loop.train` runs it for every batch, validates each epoch (brier-minFDE picks
#   `best.pt`), logs per step and per epoch, and resumes exactly from `last.pt`.
# - Checkpoints hold only tensors and builtins: load them with `torch.load(..., weights_only=True)` or
#   `pcm_lite.model.checkpoint.load_checkpoint`.
# - At the classroom budget the model is trained for seconds: the curves fall, the numbers are far from the
#   paper's. **Notebook 08** evaluates the course's trained models in-domain and on datasets that differ, next
#   to constant velocity and CTRV; **notebook 09** trains the ablations and the $k$ / $\lambda$ sweeps.
# - From the command line: `pcm-lite train --city <city> --epochs 4 --out runs/pcm_city` (and `--resume
#   runs/pcm_city/last.pt`).
#
# ## Further reading
#
# - Loshchilov and Hutter, *Decoupled Weight Decay Regularization* (AdamW), ICLR 2019.
# - Smith and Topin, *Super-Convergence* (the one-cycle policy), 2018; `torch.optim.lr_scheduler.OneCycleLR`.
# - Pascanu et al., *On the difficulty of training recurrent neural networks* (gradient clipping), ICML 2013.
# - PyTorch: *Saving and loading models*, and the `weights_only` section of `torch.load`'s documentation.
# - UniTraj (Feng et al., ECCV 2024): the training recipe and model selection by brier-minFDE.
