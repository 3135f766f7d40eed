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
# # 08 · Zero-shot evaluation: the four metrics, baselines, datasets that differ, qualitative figure
#
# A predictor is only as good as the data you test it on. The paper's protocol (Section IV-E, Tables I-II):
# **train on one dataset, test on another one, without any fine-tuning** -- nuPlan to nuScenes, WOMD to nuPlan.
# Those datasets record the same kinds of driving but differ in their cities, map conventions, recording and
# driving culture. Our laptop version does the same with generated datasets: a *source* dataset, and target
# datasets that each shift one of those factors (plus one that shifts them all). This notebook computes the four
# UniTraj metrics by hand and with `pcm_lite.evaluation.metrics`, then evaluates the course's **trained**
# PCM-lite and Wayformer-lite (shipped in `checkpoints/`) against two physics baselines (constant velocity,
# CTRV) in tables shaped like Tables I-II, one column per factor, and draws the same unseen scenes for every
# method in the spirit of Fig. 3.
#
# **Learning goals**
# - compute minADE6, minFDE6, miss rate (2 m) and brier-minFDE by hand, with masks (the *last valid* step);
# - explain sample-weighted aggregation and why samples without a valid future are excluded and counted;
# - run the zero-shot protocol: trained models and physics baselines, in-domain vs each target dataset;
# - tell a dataset *shift* from a harder test set, with the physics baseline as the yardstick;
# - draw and read the qualitative figure (best of 6 modes vs ground truth, on the map).
#
# **Prerequisites**: notebook 07 (training, checkpoints); notebook 00's exercise (ADE / FDE of one trajectory).
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*,
# arXiv 2602.13936 (ICRA 2026): Section IV-C (metrics), IV-D (baselines), IV-E (Tables I-II), IV-G
# (qualitative examples, Fig. 3).
#
# **Run time**: about 16 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. The models are
# loaded, not trained, and evaluated on 12 development test scenarios per dataset; `FULL = True` evaluates them on
# the 40 final test scenarios per dataset that the README and the models' records report; the tables with three
# seeds are `pcm-lite reproduce`'s.

# %%
import math

import numpy as np
import torch
from IPython.display import Image, Markdown, display

from pcm_lite import paths
from pcm_lite.data.dataset import ScenarioDataset
from pcm_lite.data.synthetic.domains import DATASETS, SOURCE
from pcm_lite.evaluation.evaluate import fmt, markdown_table
from pcm_lite.evaluation.metrics import aggregate, compute_metrics
from pcm_lite.experiments.figures import plot_city_bars, qualitative_figure
from pcm_lite.experiments.plans import prepare_datasets
from pcm_lite.experiments.runs import evaluate_cities
from pcm_lite.experiments.shift import shift_bite, shift_rows
from pcm_lite.experiments.shipped import (
    COURSE_TESTS,
    RECIPE,
    course_test_sets,
    load_shipped,
    recipe_plan,
    record_test_sets,
    shipped_path,
)
from pcm_lite.experiments.tables import METRIC_COLUMNS, relative_margin, zero_shot_tables
from pcm_lite.physics.baselines import CTRV, ConstantVelocity, ctrv_positions
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (the evaluation itself is deterministic)
FULL: bool = False  # True: the final test sets of the README and the shipped records (40 scenarios per dataset)
THREADS: int = 1  # torch CPU threads; these small models are as fast on 1 and stay fast on a busy machine
CHECKPOINTS: str = ""  # folder of the trained models (empty: the shipped checkpoints/)
TEST_SCENARIOS: int = 12  # development test scenarios per dataset (FULL = False)
FIGURE_SCENES: int = 4  # unseen scenes in the qualitative figure

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
FIG_DIR = paths.generated_figures_dir()  # git-ignored
CKPT_DIR = CHECKPOINTS or None
# {dataset: test folder}: generated in a few seconds the first time, then cached. The development test sets
# (generator seed 1001) are where designs were compared; the final ones (seed 1002) only report.
if FULL:
    TESTS, TEST_SCENARIOS = record_test_sets(), RECIPE["n_test"]
elif TEST_SCENARIOS == COURSE_TESTS["n_test"]:
    TESTS = course_test_sets()
else:
    TESTS = {n: d["test"] for n, d in prepare_datasets(recipe_plan(TEST_SCENARIOS, test_offset=1),
                                                       train=False).items()}
TARGETS = [n for n in TESTS if n != SOURCE.name]
print(f"source dataset {SOURCE.name!r}; target datasets {TARGETS}; {TEST_SCENARIOS} test scenarios each; "
      f"torch threads = {n_threads}")

# %% [markdown]
# ## 1. The four metrics, by hand
#
# **Idea.** A prediction is $m = 6$ trajectories (modes) with probabilities. All four metrics of UniTraj (the
# paper's Section IV-C) look at the **best** mode, so a model is not punished for also proposing other plausible
# futures; brier-minFDE adds a penalty when the model did not believe in its best mode. Real futures have gaps
# (a car leaves the sensor range), so only **valid** steps count, and the "final" step is the **last valid**
# one.
#
# **Equations.** For one sample with predicted means $\boldsymbol\mu_i(t)$, ground truth $\hat{\mathbf y}(t)$,
# valid steps $V$, last valid step $t^* = \max V$ and mode probabilities $p = \mathrm{softmax}(\text{logits})$:
#
# $$\mathrm{minADE}_6 = \min_i \frac{1}{|V|}\sum_{t\in V}\lVert\boldsymbol\mu_i(t) - \hat{\mathbf y}(t)\rVert,
# \qquad \mathrm{minFDE}_6 = \min_i \lVert\boldsymbol\mu_i(t^*) - \hat{\mathbf y}(t^*)\rVert,$$
#
# $$\mathrm{MR} = \mathbb 1[\mathrm{minFDE}_6 > 2\,\mathrm m], \qquad
# \text{brier-minFDE} = \mathrm{minFDE}_6 + (1 - p_{\hat\imath})^2,\quad \hat\imath = \arg\min_i
# \lVert\boldsymbol\mu_i(t^*) - \hat{\mathbf y}(t^*)\rVert.$$
#
# Each is averaged over samples (MR becomes the *miss rate*).
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $\boldsymbol\mu_i(t)$ | `traj[..., :2]` | (B, m, T, 2) | m |
# | logits (softmax -> $p_i$) | `logits` | (B, m) | -- |
# | $\hat{\mathbf y}(t)$ | `target` | (B, T, 2) | m |
# | $V$ (valid steps) | `target_mask` | (B, T) bool | -- |
# | miss threshold | `miss_threshold` | 2.0 | m |
#
# **A tiny example**: 2 samples, 2 modes, 4 steps. Sample 0 drives straight along $x$; its last step is
# *invalid* (mask False), so $t^*$ is step 3 of 4. Mode A drifts sideways, mode B lags behind. Sample 1 turns
# left; both modes miss the turn.

# %%
target = torch.tensor([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0], [4.0, 0.0]],    # sample 0: straight
                       [[1.0, 0.5], [1.8, 1.5], [2.4, 2.8], [2.8, 4.4]]])   # sample 1: turns left
target_mask = torch.tensor([[True, True, True, False], [True, True, True, True]])
mode_A = torch.tensor([[1.0, 0.5], [2.0, 1.0], [3.0, 1.5], [4.0, 2.0]])  # drifts sideways
mode_B = torch.tensor([[1.0, 0.0], [2.0, 0.0], [2.5, 0.0], [3.0, 0.0]])  # lags behind
traj = torch.stack([torch.stack([mode_A, mode_B])] * 2)  # (B=2, m=2, T=4, 2): the same two modes for both
logits = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # the model prefers mode A: p = (0.73, 0.27)

# by hand, with NumPy
dist = np.linalg.norm(traj.numpy() - target.numpy()[:, None], axis=-1)  # (B, m, T) metres
valid = target_mask.numpy()
for b in range(2):
    t_star = int(np.nonzero(valid[b])[0][-1])  # last valid step
    ade = dist[b][:, valid[b]].mean(axis=-1)  # (m,) mean over the valid steps
    fde = dist[b][:, t_star]  # (m,)
    best = int(np.argmin(fde))
    p = np.exp(logits[b].numpy()) / np.exp(logits[b].numpy()).sum()
    print(f"sample {b}: distances A {dist[b, 0].round(2)}, B {dist[b, 1].round(2)}; t* = step {t_star + 1}")
    print(f"   ADE per mode {ade.round(3)} -> minADE {ade.min():.3f} m;  FDE per mode {fde.round(3)} -> "
          f"minFDE {fde.min():.3f} m (mode {'AB'[best]}); miss {int(fde.min() > 2.0)}; "
          f"brier-minFDE {fde.min():.3f} + (1 - {p[best]:.3f})^2 = {fde.min() + (1 - p[best]) ** 2:.3f}")

# %%
got = compute_metrics(traj, logits, target, target_mask)
check_close("minADE6", got["minADE6"], [1 / 6, min(np.mean(dist[1], axis=-1))])
check_close("minFDE6 (sample 0 at its last VALID step, 0.5 m; not step 4, 1.0 m)", got["minFDE6"][0], 0.5)
check_close("miss rate", got["miss_rate"], [0.0, 1.0])
p_B = 1 / (1 + math.e)  # softmax([1, 0])[1]
check_close("brier-minFDE of sample 0", got["brier_minFDE"][0], 0.5 + (1 - p_B) ** 2, rtol=1e-5)
print({k: v.numpy().round(3).tolist() for k, v in got.items()})


# %% [markdown]
# Sample 0: mode B is best (0.5 m at the last valid step) although the model gave it only 27 %, so brier-minFDE
# adds $(1 - 0.27)^2 = 0.53$. Had we used step 4, which has no ground truth, minFDE would read 1.0 m. Sample 1
# misses: the best mode ends 2.7 m from the ground truth. The package's `pcm_lite.evaluation.metrics.compute_metrics`,
# checked above, does the same for a whole batch (and returns NaN for a sample with no valid step at all);
# exercises 1 and 2 ask you to write its minFDE and brier-minFDE, and its source is shown after them.
#
# **Averaging.** `aggregate` turns per-sample values into table rows: sample-weighted means overall (`"all"`)
# and per group (here: per city). A sample whose metrics are NaN (no valid future step) is left out and
# **counted** in `n_excluded`, never dropped silently.

# %%
per_sample = {k: torch.tensor([1.0, 3.0, float("nan")]) for k in ("minADE6", "minFDE6")}
table = aggregate(per_sample, groups=["gridtown", "oldtown", "oldtown"])
for group, row in table.items():
    print(f"{group:>9}: {row}")
assert table["oldtown"]["n_excluded"] == 1 and table["all"]["minFDE6"] == 2.0, "NaN samples are excluded"


# %% [markdown]
# ## 2. The physics baselines
#
# Two predictors with no parameters at all, read from the target's last observed state. **Constant velocity
# (CV)** drives straight on at the last velocity; **CTRV** (constant turn rate and velocity) also keeps the yaw
# rate, the least-squares slope of the last second of headings, bounded so that no car turns tighter than a 5 m
# radius (which shrinks it to 0 at walking speed, where headings are mostly jitter). Both have a closed form,
#
# $$\mathbf p(t) = \mathbf p_0 + v\,t\,\mathrm{sinc}\!\left(\tfrac{\omega t}{2}\right)
# \begin{bmatrix}\cos(\varphi_0 + \omega t/2)\\ \sin(\varphi_0 + \omega t/2)\end{bmatrix},$$
#
# which is a straight line for $\omega = 0$ (CV) and an arc of radius $v/\omega$ otherwise. Their six "modes"
# spread the speed (CV: $\times 1, 0.8, 1.2, 0.6, 1.4, 0.4$) or speed and yaw rate (CTRV: $\times 1, 0.8, 1.2$,
# then $\pm 0.08$ rad/s at $\times 1$, then $\times 0.6$), with the same fixed probabilities (mode 0: 30 %).
# They are the yardstick a learned model must beat: no training, no map, and nothing city-specific, so they do
# not suffer from a domain gap. The cell below shows the package's closed form,
# `pcm_lite.physics.baselines.ctrv_positions`; the cell after it checks a line and a circle:

# %%
show_source(ctrv_positions)

# %%
t = torch.arange(1, 61) * 0.1  # the 60 future steps, s
p0, phi0, v = torch.zeros(2), torch.tensor(0.0), torch.tensor(10.0)
line = ctrv_positions(p0, phi0, v, torch.tensor(0.0), t)  # omega = 0: constant velocity
check_close("CV after 6 s at 10 m/s", line[-1], [60.0, 0.0], atol=1e-4)
arc = ctrv_positions(p0, phi0, v, torch.tensor(0.5), t)  # a circle of radius v / omega = 20 m around (0, 20)
check_close("CTRV stays on its circle", torch.hypot(arc[:, 0], arc[:, 1] - 20.0), torch.full((60,), 20.0),
            atol=1e-3)

# %% [markdown]
# ## 3. Datasets that differ the way real ones do
#
# Every generated dataset mixes the same four city layouts of notebook 01 (grid, organic, radial and winding
# streets), so straight roads, gentle curves, junction turns and stops occur in each. The targets differ from
# the source in **one factor each**, so that each column of the table can be read alone, and `all` shifts every
# factor at once (`pcm_lite.data.synthetic.domains`):

# %%
display(Markdown(markdown_table(
    [{"name": n, "factor": st.factor, "what": st.description} for n, st in DATASETS.items()],
    [("name", "dataset"), ("factor", "factor shifted"), ("what", "what differs from the source")])))

# %% [markdown]
# The `spurious` target is the case the paper's intervention $do(\mathbf{Z}_M^-)$ is designed for. In the
# source a transverse marking lies on every approach to a stop-controlled junction and nowhere else: a model can
# learn "marking ahead, so the car stops". In the target the same marking lies on approaches drawn at random,
# with no link to stopping, so a model that leans on it predicts stops that do not happen. No dataset writes stop
# signs: in the source the marking is the map's only stop cue (the junction's shape and the cars queuing there are
# the others), so a model has every reason to read it, and the test can show whether it does. The marking has a map
# type of its own (`speed_bump`), and `pcm_lite.evaluation.probes.without_marking` removes it from a batch: the same
# scene without it, the counterfactual that `pcm-lite reproduce`'s spurious-feature table uses.
#
# ## 4. The trained models
#
# Training a model well takes minutes, not seconds (notebook 07 trains live, briefly). The course ships four
# trained lite models in `checkpoints/`, made by one command, `pcm-lite checkpoints make`, from generated data
# only; each `.pt` has a `.json` record beside it with its data, seed, epochs, SHA-256 and the metrics it
# scores on the test sets used here. `load_shipped` checks the SHA-256 and loads with `weights_only=True`.

# %%
models, records = {}, {}
for name, variant in (("PCM-lite", "pcm"), ("Wayformer-lite", "wayformer")):
    models[name], cfg, records[name] = load_shipped(variant, CKPT_DIR)
    r = records[name]
    print(f"{name:>15}: {r['data']['samples']} samples ({100 * r['data']['val_fraction']:.0f} % of the scenes "
          f"held out for validation) from {r['data']['train_scenarios']} {r['data']['dataset']} scenarios, "
          f"seed {r['seed']}, {r.get('epochs_run', r['epochs'])} of at most {r['epochs']} epochs (early "
          f"stopping; best: epoch {r['best_epoch']}), {r['bytes'] / 1e6:.1f} MB, made {r['made']['date']}")

# %% [markdown]
# ## 5. The zero-shot tables
#
# Every method is evaluated on the **test** split of every dataset: the source (in-domain) and the targets. As
# in the paper's Tables I-II, the first table reports each metric **averaged over the targets** (equal weight;
# one seed here, so std = 0; `pcm-lite reproduce` runs three). Model selection (`best.pt`) looked only at
# held-out *source* scenarios: nothing here was tuned on a target.

# %% [markdown]
# **Predict, then run.** (1) Which target will hurt *constant velocity* most, and why -- it reads no map and
# learns nothing? (2) On the `spurious` target, should a model that leaned on the marking do better or worse
# than in-domain?

# %% [markdown] tags=["instructor"]
# **Answer.** (1) `culture` (and `all`, which contains it): faster drivers make every 6-second future longer,
# so the same heading or speed error ends further away; the map and recording shifts barely touch a model that
# uses only the last velocity (`recording` can even help it: interpolated key frames give a smoother last
# velocity). (2) Worse: where the marking now lies on an approach without a stop, such a model brakes for
# nothing. Whether the trained models do depends on what they learned -- the table below says, per model; a
# ratio above constant velocity's on `spurious` is the sign.

# %%
predictors = dict(models)
predictors["Constant velocity"] = ConstantVelocity(num_modes=cfg.model.num_modes)
predictors["CTRV"] = CTRV(num_modes=cfg.model.num_modes)
results = {name: {SEED: evaluate_cities(pred, cfg, TESTS)} for name, pred in predictors.items()}
tabs = zero_shot_tables(results, SOURCE.name)
core = [c for c in METRIC_COLUMNS if c[0] in ("minADE6", "minFDE6", "brier_minFDE", "miss_rate", "offroad_rate")]
display(Markdown(f"**Zero-shot: trained on {SOURCE.name}, mean over the targets**\n\n"
                 + markdown_table(tabs["main"], [("method", "Method"), *core])))
cols = [("method", "Method")] + [(c, f"{c} (in-domain)" if c == SOURCE.name else c) for c in TESTS]
display(Markdown("**minFDE6 (m) per test set: one target per factor**\n\n" + markdown_table(tabs["cities"], cols)))
shift = shift_rows(results, SOURCE.name, TARGETS)
display(Markdown("**Does the shift bite? minFDE6 on the target / minFDE6 in-domain**\n\n"
                 + markdown_table(shift, [("method", "Method"), *[(t, t) for t in TARGETS]])))

# %%
counts = {c: len(ScenarioDataset(TESTS[c], cfg.features, verbose=False)) for c in TESTS}
for name, per_seed in results.items():
    for city, row in per_seed[SEED].items():
        assert row["n"] == counts[city], f"{name} on {city}: {row['n']} scored, {counts[city]} in the split"
        assert all(math.isfinite(row[k]) for k in ("minADE6", "minFDE6")), f"{name} on {city}: not finite"
main = {r["method"]: r for r in tabs["main"]}
check_close("the table's CV minFDE6 = equal-weight mean over the targets", main["Constant velocity"]["minFDE6"][0],
            np.mean([results["Constant velocity"][SEED][t]["minFDE6"] for t in TARGETS]))
if FULL and not CHECKPOINTS:  # the shipped record was made on these test sets
    for name in models:
        check_close(f"{name} reproduces its record", results[name][SEED]["all"]["minFDE6"],
                    records[name]["metrics"]["all"]["minFDE6"], atol=1e-4)
print(f"test samples per dataset: {counts}")

# %% tags=["hide-input"]
path = plot_city_bars(tabs["summary"], SOURCE.name, FIG_DIR / "08_city_bars.png")
display(Image(filename=str(path), width=900))

# %% tags=["hide-input"]
fde = {name: {t: results[name][SEED][t]["minFDE6"] for t in TESTS} for name in results}
best_all = sorted(fde, key=lambda n: fde[n]["all"])
ratio = {r["method"]: {t: r[t][0] for t in TARGETS} for r in shift}
bite = {t: shift_bite(shift, t) for t in TARGETS}
worst = max(TARGETS, key=lambda t: ratio["Wayformer-lite"][t] - ratio["Constant velocity"][t])
vs_wf = relative_margin(fde["PCM-lite"]["all"], fde["Wayformer-lite"]["all"])
vs_cv = relative_margin(fde["PCM-lite"]["all"], fde["Constant velocity"]["all"])
wins = [t for t in TARGETS if fde["PCM-lite"][t] < min(fde["Wayformer-lite"][t], fde["Constant velocity"][t])]
display(Markdown(f"""
**Reading the tables** (computed from this run). On the target that shifts every factor (`all`) the ranking is
{", ".join(f"{n} {fmt(fde[n]['all'], 2)} m" for n in best_all)}: PCM-lite is {fmt(100 * abs(vs_wf), 0)} %
{"below" if vs_wf >= 0 else "above"} Wayformer-lite and {fmt(100 * abs(vs_cv), 0)} %
{"below" if vs_cv >= 0 else "above"} constant velocity. In-domain ({SOURCE.name}) the learned models score
{fmt(fde["PCM-lite"][SOURCE.name], 2)} m (PCM-lite) and {fmt(fde["Wayformer-lite"][SOURCE.name], 2)} m
(Wayformer-lite) against {fmt(fde["Constant velocity"][SOURCE.name], 2)} m for constant velocity. PCM-lite is
the best of the four on {len(wins)} of the {len(TARGETS)} targets{": " + ", ".join(wins) if wins else ""}.

**A shift or a harder test set?** Some targets are harder for *every* method: faster drivers (`culture`) make
every 6-second future longer. Constant velocity learns nothing, so its ratio (target / in-domain) measures only
how much harder the target is; a learned model's ratio *above* it is what the shift itself costs. The gap
between Wayformer-lite's ratio and constant velocity's is largest on `{worst}`
({fmt(ratio["Wayformer-lite"][worst], 2)} vs {fmt(ratio["Constant velocity"][worst], 2)}); on `all`,
Wayformer-lite's ratio is {fmt(bite["all"], 2)} x constant velocity's, PCM-lite's
{fmt(ratio["PCM-lite"]["all"] / ratio["Constant velocity"]["all"], 2)} x. These are 12 scenarios per dataset
and one seed: differences of a few per cent are noise here; `pcm-lite reproduce` has three seeds and larger
test sets (its tables are in the README).
"""))

# %% [markdown]
# ## 6. The qualitative figure (in the spirit of Fig. 3)
#
# The same unseen scenes for every method: per target dataset, the test samples whose ground truth turns the
# most (largest lateral end displacement, one per scenario), drawn in the target's frame over the map polylines
# of the sample. For each method **all 6 modes** are drawn, each as opaque as it is probable, with its probability
# at its end where it is at least 10 %; the **best** mode (smallest final displacement) is bold. Green is the ground
# truth, black the history; grey lines and squares are the neighbours' histories.

# %%
path = qualitative_figure({name: shipped_path(v, CKPT_DIR) for name, v in (("PCM-lite", "pcm"),
                                                                         ("Wayformer-lite", "wayformer"))},
                          {t: TESTS[t] for t in TARGETS}, FIG_DIR / "08_qualitative.png", n_scenes=FIGURE_SCENES)
display(Image(filename=str(path), width=950))


# %% [markdown]
# **What to look for.** Does the best mode turn when the ground truth turns? Do the *other* modes stay on the lanes,
# or does the fan spread over the pavement? Does the most probable mode agree with the best one? PCM-lite's modes
# are neural-ODE rollouts whose heading and speed the decoder corrects (notebook 05), integrated into positions, so
# each is a path a car can drive; Wayformer-lite places each of its 60 steps freely. CTRV follows the arc that began
# before $t_H$. The table below measures what the picture shows, over every test sample.

# %% tags=["hide-input"]
off_cols = [("method", "Method"), ("offroad_rate", "best mode"), ("offroad_all_modes", "all modes"),
            ("offroad_modes_25", "modes > 25 % off-road"), ("gt_offroad_rate", "ground truth")]
off_rows = [{"method": n, **{k: results[n][SEED]["all"][k] for k, _ in off_cols[1:]}} for n in results]
display(Markdown("**Off the road, on the `all` target** (share of the points outside every lane; of the modes, "
                 "the share with more than a quarter of their points off)\n\n" + markdown_table(off_rows, off_cols)))
off = {r["method"]: r for r in off_rows}
worst_fan = max(off, key=lambda n: off[n]["offroad_modes_25"])
display(Markdown(f"""
**Reading it** (from this run). The ground truth leaves the lanes at {fmt(100 * off["PCM-lite"]["gt_offroad_rate"], 1)}
% of its points: that is the rule's own error (lane widths, corner cuts), the floor every method is measured
against. Over all six modes, {fmt(100 * off["PCM-lite"]["offroad_all_modes"], 1)} % of PCM-lite's points and
{fmt(100 * off["Wayformer-lite"]["offroad_all_modes"], 1)} % of Wayformer-lite's are off the road, against
{fmt(100 * off["PCM-lite"]["offroad_rate"], 1)} % and {fmt(100 * off["Wayformer-lite"]["offroad_rate"], 1)} % for their
best modes: the best mode alone hides the modes that leave the road. The widest fan off the road is
{worst_fan}'s ({fmt(100 * off[worst_fan]["offroad_modes_25"], 0)} % of its modes have more than a quarter of their
points off). A mode off the road is not always wrong (a car may turn into a driveway the map does not list), but
a model whose modes leave the road much more often than the ground truth does is spending modes on paths no car
takes.
"""))

# %% [markdown] tags=["instructor"]
# **Instructor note** (dropped from the student version). Students tend to read one table as a verdict on the
# paper. Make them say what was trained (how much data, how many epochs, one seed, 12 test scenarios per
# dataset) before they interpret it, and ask which column the paper's claim is about (the targets, not the
# source). A good homework: run `pcm-lite reproduce --quick`, then read the shift and overlap tables of its
# `SUMMARY.md` and say for each factor whether it is a shift or only a harder test set.

# %% [markdown]
# ## 7. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- minFDE with masks.** Write `min_fde(traj, target, target_mask)` returning a float tensor
# `(B,)`: for every sample, the distance between each mode's predicted mean and the ground truth **at the
# sample's last valid step** (the largest index where `target_mask` is True -- there may be gaps before it),
# minimised over the modes. `traj` is `(B, m, T, >=2)` (use `traj[..., :2]`), `target` `(B, T, 2)`,
# `target_mask` `(B, T)` bool; every sample here has at least one valid step. Hint: `torch.arange(T)` and
# `torch.where` find the last valid index without a Python loop (a loop is fine too).

# %% tags=["solution"]
def min_fde(traj, target, target_mask):
    # minFDE6 (B,): best mode's distance at the last valid future step
    ### BEGIN SOLUTION
    B, m, T, _ = traj.shape
    steps = torch.arange(T)
    last = torch.where(target_mask, steps, torch.full_like(steps, -1)).max(dim=-1).values  # (B,)
    pred_end = traj[torch.arange(B), :, last, :2]  # (B, m, 2)
    true_end = target[torch.arange(B), last]  # (B, 2)
    return (pred_end - true_end[:, None]).norm(dim=-1).min(dim=-1).values
    ### END SOLUTION


# %% tags=["check"]
g = torch.Generator().manual_seed(0)
B, m, T = 6, 6, 60
traj_r = torch.randn(B, m, T, 5, generator=g) * 3
target_r = torch.randn(B, T, 2, generator=g) * 3
mask_r = torch.ones(B, T, dtype=torch.bool)
mask_r[1, 40:] = False  # the future ends early
mask_r[2, 10:30] = False  # a gap; the last valid step is still T - 1
mask_r[3, :] = False
mask_r[3, 5] = True  # a single valid step
mask_r[4, 59] = False  # only the very last step is missing
want = compute_metrics(traj_r, torch.zeros(B, m), target_r, mask_r)["minFDE6"]
with forbid(compute_metrics):  # yours must not call the package's
    got = min_fde(traj_r, target_r, mask_r)
    got_tiny = min_fde(traj, target, target_mask)
assert got.shape == (B,), f"min_fde must return one value per sample, shape ({B},), got {tuple(got.shape)}"
check_close("min_fde vs pcm_lite.evaluation.metrics (is the final step the LAST VALID one?)", got, want, rtol=1e-5)
check_close("min_fde on the tiny example", got_tiny, [0.5, 2.683282], rtol=1e-5)
print("min_fde OK")


# %% [markdown]
# **Exercise 2 -- brier-minFDE.** Write `brier_min_fde(traj, logits, target, target_mask)` returning `(B,)`:
# minFDE6 plus $(1 - p_{\hat\imath})^2$, where $\hat\imath$ is the mode with the smallest final displacement
# (at the last valid step, as in exercise 1) and $p = \mathrm{softmax}(\text{logits})$ over the modes. Write it
# from scratch (do not call your `min_fde`: you need the index $\hat\imath$, not only the distance). A perfect
# and fully confident prediction scores 0; a perfect prediction with uniform probabilities over 6 modes scores
# $(5/6)^2 \approx 0.69$.

# %% tags=["solution"]
def brier_min_fde(traj, logits, target, target_mask):
    # brier-minFDE (B,): minFDE6 + (1 - p)^2, p = probability of the min-FDE mode
    ### BEGIN SOLUTION
    B, m, T, _ = traj.shape
    steps = torch.arange(T)
    last = torch.where(target_mask, steps, torch.full_like(steps, -1)).max(dim=-1).values  # (B,)
    fde = (traj[torch.arange(B), :, last, :2] - target[torch.arange(B), last][:, None]).norm(dim=-1)  # (B, m)
    min_fde_value, best = fde.min(dim=-1)
    p = torch.softmax(logits, dim=-1).gather(-1, best[:, None]).squeeze(-1)  # (B,)
    return min_fde_value + (1 - p) ** 2
    ### END SOLUTION


# %% tags=["check"]
g = torch.Generator().manual_seed(1)
B, m, T = 6, 6, 60
traj_r = torch.randn(B, m, T, 5, generator=g) * 3
target_r = torch.randn(B, T, 2, generator=g) * 3
logits_r = torch.randn(B, m, generator=g) * 2
mask_r = torch.ones(B, T, dtype=torch.bool)
mask_r[0, 30:] = False
mask_r[5, 20:50] = False
want = compute_metrics(traj_r, logits_r, target_r, mask_r)["brier_minFDE"]
perfect = target_r[:, None].expand(B, m, T, 2)
with forbid(compute_metrics):  # yours must not call the package's
    got = brier_min_fde(traj_r, logits_r, target_r, mask_r)
    got_perfect = brier_min_fde(perfect, torch.zeros(B, m), target_r, mask_r)
assert got.shape == (B,), f"brier_min_fde must return shape ({B},), got {tuple(got.shape)}"
check_close("brier_min_fde vs pcm_lite.evaluation.metrics (probability of the min-FDE mode, after softmax?)", got, want,
            rtol=1e-5)
check_close("perfect prediction, uniform probabilities", got_perfect, torch.full((B,), (5 / 6) ** 2),
            rtol=1e-5, atol=1e-6)
print("brier_min_fde OK")

# %% [markdown]
# The package's version of both, `pcm_lite.evaluation.metrics.compute_metrics`: the last valid step with
# `torch.where` and `max`, the min-FDE mode's probability with `gather`, and NaN for a sample without any valid
# future step:

# %%
show_source(compute_metrics)

# %% [markdown]
# ## Summary
#
# - The four UniTraj metrics use the **best of 6 modes**; minFDE and the miss rate (2 m) look at the **last
#   valid** step; brier-minFDE adds $(1 - p)^2$ for the best mode's probability.
#   `pcm_lite.evaluation.metrics.compute_metrics` computes them per sample, `aggregate` per city with NaN samples excluded
#   and counted.
# - `pcm_lite.physics.baselines` holds CV and CTRV (closed form, no parameters); `pcm_lite.evaluation.evaluate.evaluate` scores any
#   predictor on any ScenarioNet folder; `pcm_lite.experiments.tables.zero_shot_tables` turns the results into the
#   tables of the paper's shape (mean over the targets, per test set, in-domain vs unseen gap) and
#   `pcm_lite.experiments.figures.qualitative_figure` draws Fig. 3.
# - The course's trained models are loaded from `checkpoints/` (`load_shipped`; remake them with `pcm-lite
#   checkpoints make`); the target datasets shift one factor each (`pcm_lite.data.synthetic.domains`), and the
#   ratio target / in-domain, read against constant velocity's, tells a shift from a harder test set. The full
#   protocol (three seeds, larger test sets, the extrapolation stress test) is `pcm-lite reproduce`; single
#   models: `pcm-lite evaluate --checkpoint checkpoints/pcm.pt --data <folder>`.
# - **Notebook 09** asks which of PCM's two components matters, and how $k$ and $\lambda$ change the unseen-city
#   numbers.
#
# ## Further reading
#
# - UniTraj (Feng et al., ECCV 2024): the metrics, the cross-dataset protocol and the unified data format.
# - Argoverse / Waymo motion-forecasting challenges: minADE / minFDE / miss rate and brier-minFDE (Argoverse 2,
#   Wilson et al., NeurIPS 2021 datasets track).
# - Schöller et al., *What the constant velocity model can teach us about pedestrian motion prediction* (RA-L
#   2020): why a physics baseline belongs in every table.
# - Schubert et al., *Comparison and evaluation of advanced motion models for vehicle tracking* (2008): CV, CTRV
#   and friends.
