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
# # 09 · Ablations and sensitivity: the two components, k and λ (papermill sweep)
#
# PCM adds two things to a Wayformer-style predictor: (a) the **disentangled scene encoder** with the
# intervention loss, and (b) the **CausalODE decoder**. Section IV-F of the paper asks which of them matters
# (Table III: each one removed, then both), how large the domain-invariant share $k$ of the map embedding should
# be (Table IV), and how strongly the intervention loss should weigh (Fig. 4: $\lambda$). Each cell of those
# tables is a full training run. This notebook trains **one** configuration -- chosen by its parameters `K`,
# `LAMBDA_DO`, `USE_DISENTANGLE`, `USE_ODE` -- at a classroom budget, evaluates it zero-shot, and writes its
# numbers to `RESULTS_JSON`; papermill runs it once per table cell (`pcm-lite course run --sweep`), and
# `pcm-lite reproduce` runs the whole study. If such results exist on this machine, the notebook loads and plots
# them.
#
# **Learning goals**
# - map the rows of Table III to model switches and see what each switch removes from the forward pass;
# - say what $k$ and $\lambda$ do (how many of $Z_M$'s channels are kept under $do(\cdot)$; the weight of
#   $\mathcal{L}_{do}$ in Eq. 7);
# - run one configuration end to end (train on the source city, evaluate on the unseen cities) and write a flat
#   metrics JSON;
# - run the study as a batch: the papermill sweep and `pcm-lite reproduce`, and read their tables;
# - aggregate seeds into mean ± std, pick the best $k$ and compute a relative improvement.
#
# **Prerequisites**: notebooks 04 (the intervention, $k$), 06 (Eq. 7, $\lambda$), 07 (training) and 08
# (zero-shot evaluation).
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026), Section IV-F (ablation study: Table III, Table IV "impact of $k$", Fig. 4
# "sensitivity of $\lambda$").
#
# **Run time**: about 23 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. A sweep of the
# paper's grids is 9 such runs; `FULL = True` trains on the whole source split for 10 epochs.

# %%
import csv
import dataclasses
import json
import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from IPython.display import Image, Markdown, display
from torch.utils.data import Subset

from pcm_lite import paths
from pcm_lite.config import lite
from pcm_lite.course import SWEEP_K_GRID, SWEEP_LAMBDA_GRID, sweep_points
from pcm_lite.data.dataset import ScenarioDataset
from pcm_lite.data.synthetic.domains import SOURCE as SOURCE_DATASET
from pcm_lite.data.testing import random_batch
from pcm_lite.evaluation.evaluate import markdown_table
from pcm_lite.evaluation.metrics import METRICS
from pcm_lite.experiments.figures import plot_ablation, plot_sweep
from pcm_lite.experiments.plans import ABLATION_ROWS, course_data, full_plan, quick_plan
from pcm_lite.experiments.runs import RunRegistry, evaluate_cities
from pcm_lite.experiments.shipped import course_test_sets, load_shipped
from pcm_lite.experiments.tables import METRIC_COLUMNS, mean_std, relative_margin, unseen_mean
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.model.disentangle import num_invariant
from pcm_lite.model.pcm import MODEL_VARIANTS, build_model, count_parameters
from pcm_lite.training.loop import train
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads

# %% tags=["parameters"]
SEED: int = 0  # random seed (weights, intervention noise, data order)
FULL: bool = False  # True: the whole source train split with the lite preset's recipe (10 epochs, batch 32)
THREADS: int = 1  # torch CPU threads; this small model is as fast on 1 and stays fast on a busy machine
K: float = 0.5  # fraction k of Z_M's channels that are domain-invariant (Table IV: 0.2, 0.4, 0.5, 0.6, 0.8)
LAMBDA_DO: float = 1.0  # weight lambda of L_do in Eq. (7) (Fig. 4: 0, 0.25, 0.5, 0.75, 1)
USE_DISENTANGLE: bool = True  # component (a) of Table III: intervention do(Z_M^-) + L_do
USE_ODE: bool = True  # component (b) of Table III: CausalODE rollouts as decoder queries
RESULTS_JSON: str = ""  # if set: write this run's metrics there as flat JSON (pcm-lite course run --sweep)
SOURCE: str = ""  # source (training) city; empty: the first city with data
TRAIN_SCENARIOS: int = 8  # scenarios of the source train split for training and validation (0: all)
EPOCHS: int = 3  # passes over the training samples
BATCH_SIZE: int = 16  # samples per optimiser step
LR: float = 3e-3  # OneCycleLR peak learning rate (lite preset: 1e-3; a 15-step cycle needs a higher peak)
VAL_FRACTION: float = 0.25  # share of the training scenarios held out to pick best.pt

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
if FULL:  # the lite preset's own recipe on the whole split
    TRAIN_SCENARIOS, EPOCHS, BATCH_SIZE, LR = 0, lite().train.epochs, lite().train.batch_size, lite().train.lr
FIG_DIR = paths.generated_figures_dir()  # git-ignored
# {city: {"train": folder, "test": folder}}: the bundled data/sample, else small generated cities
DATA, SOURCE, DATA_ORIGIN = course_data(SOURCE)
UNSEEN = [c for c in DATA if c != SOURCE]
VARIANT = {(dis, ode): v for dis, ode, v in ABLATION_ROWS}[(USE_DISENTANGLE, USE_ODE)]
RUN_DIR = paths.cache_dir() / "notebook_runs" / f"09_{VARIANT}_k{K:g}_lambda{LAMBDA_DO:g}_seed{SEED}"
shutil.rmtree(RUN_DIR, ignore_errors=True)  # git-ignored; a fresh run every time
print(f"this run: {VARIANT} (disentangle={USE_DISENTANGLE}, ode={USE_ODE}), k = {K}, lambda = {LAMBDA_DO}, "
      f"seed {SEED}; source {SOURCE}, unseen {UNSEEN} ({DATA_ORIGIN}); torch threads = {n_threads}")

# %% [markdown]
# ## 1. The study of Section IV-F
#
# **Table III -- the two components.** (a) = disentangled scene encoder with the intervention loss, (b) =
# CausalODE decoder. Removing a component is a switch of `ModelConfig`; `pcm_lite.model.pcm.MODEL_VARIANTS` names
# the four rows. The paper's numbers (nuPlan -> nuScenes; the quoted values are the paper's, not ours):
#
# | (a) | (b) | variant | switches | minADE6 | minFDE6 | brier-minFDE | Miss Rate |
# | --- | --- | --- | --- | ---: | ---: | ---: | ---: |
# | × | × | `wayformer` | `use_disentangle=False, use_ode=False` | 1.484 | 3.907 | 4.567 | 0.667 |
# | × | ✓ | `pcm_no_dis` | `use_disentangle=False` | 1.031 | 2.652 | 3.309 | 0.400 |
# | ✓ | × | `pcm_no_ode` | `use_ode=False` | 1.010 | 2.526 | 3.196 | 0.453 |
# | ✓ | ✓ | `pcm` (ours) | -- | **0.853** | **2.012** | **2.653** | **0.353** |
#
# **Table IV -- the share $k$.** The first $\mathrm{round}(k\,d)$ channels of every map embedding are
# domain-invariant ($Z_M^+$, kept), the rest ($Z_M^-$) are replaced by noise in the intervened branch. The paper
# finds an optimum at $k = 0.5$: too small and the encoder has too little left to describe the map with; too
# large and the domain-specific information has no room of its own and leaks into $Z_M^+$.
#
# **Fig. 4 -- the weight $\lambda$** of $\mathcal{L}_{do}$ in Eq. (7), $\mathcal{L} = \mathcal{L}_{GMM}(\mathbf
# Y) + \mathcal{L}_{GMM}(\tilde{\mathbf Y}) + \lambda\,\mathcal{L}_{do}$, over $\{0, 0.25, 0.5, 0.75, 1\}$. The
# figure has no numbers in the text; the paper reports that minADE is stable for $\lambda > 0$, clearly worse at
# $\lambda = 0$, and best at $\lambda = 1$. Note that $\lambda = 0$ still trains the intervened branch on its
# GMM loss; it only drops the term that ties the two branches together.

# %%
cfg = lite()
d = cfg.model.d
print(f"k -> invariant channels of d = {d}: " + ", ".join(
    f"k={k:g}: {num_invariant(d, k)}" for k in SWEEP_K_GRID))
batch = random_batch(cfg.features, B=2, generator=torch.Generator().manual_seed(SEED))
rows = []
for dis, ode, variant in ABLATION_ROWS:
    model = build_model(variant, cfg).train()  # training mode: the intervened branch runs when switched on
    torch.manual_seed(SEED)
    out = model(batch)
    marks = f"| {'✓' if dis else '×'} | {'✓' if ode else '×'} | `{variant}` | {MODEL_VARIANTS[variant]} |"
    rows.append(f"{marks} {count_parameters(model):,} | {', '.join(sorted(out))} |")
display(Markdown("| (a) | (b) | variant | overrides | parameters | outputs in training mode |\n"
                 "| --- | --- | --- | --- | ---: | --- |\n" + "\n".join(rows)))

# %% [markdown]
# Switching (a) off removes the intervened branch (`traj_do`, `logits_do`) and with it $\mathcal{L}_{do}$; it
# adds no parameters (the same encoder and decoder run twice). Switching (b) off removes the rollout and
# replaces the ODE queries by learned query vectors. At inference all four variants run one branch; only (b)
# changes the cost (the paper's inference-time comparison, Section IV-H).

# %% [markdown]
# ## 2. The ablation with trained models
#
# The course ships the four rows of Table III as trained lite models (`checkpoints/`, made by `pcm-lite
# checkpoints make`: the same generated source data, seed and recipe for each -- at most 30 epochs, stopped when
# 4 epochs in a row bring no better validation score -- so they differ only in the two switches). Evaluated
# zero-shot on the target datasets of notebook 08 (each shifts one factor of the
# source; `all` shifts them all), this is Table III at laptop scale with **one seed**: a difference of a few
# per cent is within what another seed would move (the full, 3-seed table is `pcm-lite reproduce`'s).

# %% [markdown]
# **Predict, then run.** Which row do you expect to lose most on the `spurious` target (the marking that no
# longer means "stop"), and which to lose least? Write your guess down before the table appears.

# %% [markdown] tags=["instructor"]
# **Answer.** The argument of the paper: the rows *without* the disentangled encoder (`wayformer`,
# `pcm_no_dis`) have nothing that pushes them to ignore a map feature that predicts well in the source, so they
# should lose most there; the intervention replaces $\mathbf{Z}_M^-$ by noise during training and asks the
# prediction not to change, which penalises leaning on it -- *if* the marking ends up in $\mathbf{Z}_M^-$
# (notebook 04's toy shows it need not). At one seed and 12 test scenes a difference of a few per cent is noise;
# the point is to compare the guess with the per-target numbers of `pcm-lite reproduce` (README).

# %%
TESTS = course_test_sets()  # {dataset: 12 generated test scenarios}, cached after the first run
TARGETS = [t for t in TESTS if t != SOURCE_DATASET.name]
abl_rows, abl_fde = [], {}
for dis, ode, variant in ABLATION_ROWS:
    model_v, cfg_v, rec = load_shipped(variant)
    per_set = evaluate_cities(model_v, cfg_v, TESTS)
    mean = {m: float(np.mean([per_set[t][m] for t in TARGETS])) for m in METRICS}
    abl_fde[variant] = {t: per_set[t]["minFDE6"] for t in TESTS}
    abl_rows.append({"a": "✓" if dis else "×", "b": "✓" if ode else "×", "variant": variant,
                     **{m: (mean[m], 0.0) for m in METRICS}, "all": per_set["all"]["minFDE6"],
                     "in_domain": per_set[SOURCE_DATASET.name]["minFDE6"]})
core = [c for c in METRIC_COLUMNS if c[0] in ("minADE6", "minFDE6", "brier_minFDE", "miss_rate", "offroad_rate")]
display(Markdown("**Table III with the shipped models: mean over the target datasets (one seed)**\n\n"
                 + markdown_table(abl_rows, [("a", "(a)"), ("b", "(b)"), ("variant", "variant"), *core,
                                             ("all", "minFDE6 on all"), ("in_domain", "minFDE6 in-domain")])))
fig_path = FIG_DIR / "09_ablation_shipped.png"
plot_ablation(abl_rows, fig_path)
display(Image(filename=str(fig_path), width=700))

# %% tags=["hide-input"]
mean_fde = {r["variant"]: r["minFDE6"][0] for r in abl_rows}
order = sorted(mean_fde, key=mean_fde.get)
gain_ode = relative_margin(mean_fde["pcm_no_dis"], mean_fde["wayformer"])
gain_dis = relative_margin(mean_fde["pcm_no_ode"], mean_fde["wayformer"])
gain_both = relative_margin(mean_fde["pcm"], mean_fde["wayformer"])
display(Markdown(f"""
**Reading it** (computed from this run). Mean minFDE6 over the targets, best first:
{", ".join(f"`{v}` {mean_fde[v]:.2f} m" for v in order)}. Against Wayformer-lite (neither component), the
CausalODE decoder alone changes minFDE6 by {100 * -gain_ode:+.1f} %, the disentangled encoder alone by
{100 * -gain_dis:+.1f} %, both together by {100 * -gain_both:+.1f} % (negative = lower = better). The paper's
Table III has both components helping and the full model best; where this one-seed laptop table disagrees,
the 3-seed table of `pcm-lite reproduce` (README) says whether the difference is larger than the seeds' spread.
"""))

# %% [markdown]
# ## 3. One configuration, end to end
#
# The configuration of this run comes from the parameters cell; papermill changes them (`papermill
# 09_ablations.ipynb out.ipynb -p K 0.2 -p RESULTS_JSON /tmp/k02.json`). Same recipe as notebooks 07-08: the
# first `TRAIN_SCENARIOS` scenarios of the source city, `EPOCHS` epochs, `best.pt` by validation brier-minFDE on
# held-out source scenarios. At the defaults this is **seconds** of training: one run says little about $k$ or
# $\lambda$ -- differences between configurations at this budget are mostly noise (change `SEED` and watch them
# move). The point here is the machinery; the numbers need the trained models of Section 2 and the longer runs of Section 4.

# %%
cfg_run = cfg.replace(k=K, lambda_do=LAMBDA_DO, use_disentangle=USE_DISENTANGLE, use_ode=USE_ODE)
cfg_run = dataclasses.replace(cfg_run, train=dataclasses.replace(
    cfg_run.train, epochs=EPOCHS, batch_size=BATCH_SIZE, lr=LR, val_fraction=VAL_FRACTION, seed=SEED))
source_train = ScenarioDataset(DATA[SOURCE]["train"], cfg_run.features, verbose=False)
scenario_ids = sorted({m["scenario_id"] for m in source_train.meta})
keep = set(scenario_ids[:TRAIN_SCENARIOS] if TRAIN_SCENARIOS else scenario_ids)
train_set = Subset(source_train, [i for i, m in enumerate(source_train.meta) if m["scenario_id"] in keep])
res = train(cfg_run, train_set, out_dir=RUN_DIR, model_name=VARIANT, threads=THREADS, progress=False)
for h in res["history"]:
    print(f"epoch {h['epoch']}: training loss {h['train_loss']:.1f}, validation brier-minFDE "
          f"{h['val_brier_minFDE']:.2f}, minFDE6 {h['val_minFDE6']:.2f} m")
print(f"{VARIANT}: {res['steps']} steps on {res['n_train']} samples of {SOURCE} in {res['wall_s']:.1f} s")

# %% [markdown]
# **Zero-shot evaluation.** The best checkpoint on every city's test split; the headline numbers are the
# **unseen-city mean** (equal weight per city), the same aggregation as the zero-shot table of notebook 08 and
# of `pcm-lite reproduce`. They go into one flat dict -- the contract with the sweep.

# %%
model, cfg_best, _ = load_checkpoint(res["best"])
per_city = evaluate_cities(model, cfg_best, {c: DATA[c]["test"] for c in DATA})
metrics = {m: unseen_mean(per_city, SOURCE, m) for m in METRICS}  # the sweep's four numbers
metrics.update({f"in_domain_{m}": per_city[SOURCE][m] for m in METRICS})
metrics.update({f"minFDE6_{c}": per_city[c]["minFDE6"] for c in DATA})
metrics.update(variant=VARIANT, k=K, lambda_do=LAMBDA_DO, use_disentangle=USE_DISENTANGLE, use_ode=USE_ODE,
               seed=SEED, source=SOURCE, train_steps=res["steps"], train_seconds=round(res["wall_s"], 1))
rows = [{"group": f"{c} (in-domain)" if c == SOURCE else c, **per_city[c]} for c in DATA]
rows.append({"group": "unseen mean", **{m: metrics[m] for m in METRICS}})
display(Markdown(markdown_table(rows, [("group", "test city"), *METRIC_COLUMNS, ("n", "samples")])))
if RESULTS_JSON:
    out_path = Path(RESULTS_JSON).expanduser()
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps(metrics, indent=1) + "\n")
    print(f"wrote {out_path}")
print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in metrics.items()}))

# %%
for m in ("minADE6", "minFDE6", "miss_rate", "brier_minFDE"):
    assert isinstance(metrics[m], float) and math.isfinite(metrics[m]), f"{m} must be a finite float"
assert all(isinstance(v, (int, float, str, bool)) for v in metrics.values()), "the JSON must be flat"
check_close("unseen minFDE6 = mean of the unseen cities", metrics["minFDE6"],
            np.mean([per_city[c]["minFDE6"] for c in UNSEEN]))
if RESULTS_JSON:
    assert json.loads(Path(RESULTS_JSON).expanduser().read_text()) == json.loads(json.dumps(metrics)), (
        "RESULTS_JSON must hold exactly this run's metrics")

# %% [markdown]
# ## 4. The full tables: the papermill sweep and `pcm-lite reproduce`
#
# **The sweep.** `pcm-lite course run --sweep` runs this notebook with papermill once per point -- $k$ over
# $\{0.2, 0.4, 0.5, 0.6, 0.8\}$ at the default $\lambda$, then $\lambda$ over $\{0, 0.25, 0.5, 0.75, 1\}$ at the
# default $k$ (the paper varies one at a time; `--grid` runs the product) -- passing `-p K ... -p LAMBDA_DO ...
# -p RESULTS_JSON <out>/sweep/k..._lambda....json` and collecting every JSON into `sweep.csv` / `sweep.json`.
# Other parameters go along (`-p SEED 1`, `-p USE_ODE False`, `-p FULL True`). A small grid to try first:
#
# ```bash
# pcm-lite course run --sweep --k 0.2 0.8 --lambdas 0 1                       # 4 runs of this notebook, ~2 minutes
# pcm-lite course run --sweep                                                 # the paper's grids: 9 runs
# pcm-lite course run --sweep -p FULL True -p SEED 1 --out /tmp/sweep_s1     # longer runs, another seed
# ```
#
# **`pcm-lite reproduce`** runs the whole study in one process and shares training runs where the configuration
# is identical (the full PCM at $k = 0.5$, $\lambda = 1$ is the zero-shot PCM, the ablation's last row and a
# point of both sweeps): `--quick` (1 seed, 3 values each of $k$ and $\lambda$, small generated datasets, about a minute on 2 cores:
# the README's Run times)
# or the full plan (3 seeds for the zero-shot table and the ablation, every sweep point, larger generated
# datasets, about 1 h 45 min; `--skip k` about 1.5 h). It writes markdown + CSV tables (`ablation`, `k_sensitivity`, `lambda_sensitivity`,
# `zero_shot`, ...), figures and `SUMMARY.md`. One table is a diagnosis rather than a paper table: `manoeuvre`
# splits each test set's minFDE6 by how much the future turns (straight < 10°, gentle 10-45°, turn > 45°,
# `pcm_lite.experiments.tables.heading_change_deg`), which shows *where* a zero-shot model loses to constant velocity.

# %%
points = sweep_points(SWEEP_K_GRID, SWEEP_LAMBDA_GRID, K, LAMBDA_DO)
print(f"the sweep around (k={K:g}, lambda={LAMBDA_DO:g}): {len(points)} runs: "
      + ", ".join(f"({k:g}, {lam:g})" for k, lam in points))
with tempfile.TemporaryDirectory() as tmp:
    for plan in (quick_plan(), full_plan()):
        reg = RunRegistry(plan, DATA, SOURCE, Path(tmp), progress=False)  # registers runs; trains nothing
        n_cells = 0
        for variant in ("pcm", "wayformer"):
            n_cells += len([reg.request(variant, s) for s in plan.seeds])
        for _, _, variant in ABLATION_ROWS:
            n_cells += len([reg.request(variant, s) for s in plan.ablation_seeds])
        for k in plan.k_values:
            n_cells += len([reg.request("pcm", s, k=k) for s in plan.sweep_seeds])
        for lam in plan.lambda_values:
            n_cells += len([reg.request("pcm", s, lambda_do=lam) for s in plan.sweep_seeds])
        print(f"reproduce {plan.name:>5}: {n_cells} table cells need {len(reg.specs)} distinct training runs "
              f"({plan.epochs} epochs each, data: {plan.data})")


# %% [markdown]
# **Results on this machine.** The cell below looks for the tables of a `pcm-lite reproduce` run in
# `pcm_lite.paths.results_dir()` (the full plan writes to `results/`, `--quick` to `results/quick/`) and for a
# sweep in `results/course_run/sweep/`. It plots what it finds; if nothing is there it says how to make it. Such
# results are not committed (`results/` is git-ignored), so on a fresh clone you will see the instructions.

# %%
def read_table(path):
    # rows of a table CSV written by pcm-lite reproduce; "<m>" and "<m>_std" become one (mean, std) cell
    with open(path, newline="") as f:
        raw = list(csv.DictReader(f))
    rows = []
    for r in raw:
        row = {}
        for key, value in r.items():
            if key.endswith("_std"):
                continue
            try:
                val = float(value)
            except (TypeError, ValueError):
                row[key] = value
                continue
            std = r.get(f"{key}_std")
            row[key] = (val, float(std)) if std not in (None, "") else val
        rows.append(row)
    return rows


found = []
for folder in (paths.results_dir(), paths.results_dir() / "quick"):
    tables = {name: folder / f"{name}.csv" for name in ("ablation", "k_sensitivity", "lambda_sensitivity")}
    if not any(p.is_file() for p in tables.values()):
        continue
    found.append(folder)
    summary = folder / "SUMMARY.md"
    print(f"pcm-lite reproduce results in {folder}" + (f" (see {summary})" if summary.is_file() else ""))
    for name, path in tables.items():
        if not path.is_file():
            continue
        md_file = path.with_suffix(".md")
        if md_file.is_file():
            display(Markdown(md_file.read_text()))
        rows = read_table(path)
        fig_path = FIG_DIR / f"09_{folder.name}_{name}.png"
        if name == "ablation":
            plot_ablation(rows, fig_path)
        else:
            plot_sweep(rows, "k" if name == "k_sensitivity" else "lambda", fig_path)
        display(Image(filename=str(fig_path), width=700))

sweep_file = paths.results_dir() / "course_run" / "sweep" / "sweep.json"
if sweep_file.is_file():
    found.append(sweep_file)
    rows = [r for r in json.loads(sweep_file.read_text()) if "error" not in r and "minFDE6" in r]
    print(f"papermill sweep in {sweep_file}: {len(rows)} finished runs")
    display(Markdown(markdown_table(rows, [("k", "k"), ("lambda", "λ"), *METRIC_COLUMNS, ("seconds", "s")])))
    for param, other, default in (("k", "lambda", LAMBDA_DO), ("lambda", "k", K)):
        line = sorted((r for r in rows if math.isclose(r[other], default)), key=lambda r: r[param])
        if len(line) >= 2:
            fig_path = FIG_DIR / f"09_sweep_{param}.png"
            plot_sweep([{param: r[param], **{m: (r[m], 0.0) for m in METRICS}} for r in line],
                                   param, fig_path)
            display(Image(filename=str(fig_path), width=700))
if not found:
    print("No results on this machine yet. Make them with\n"
          "  pcm-lite course run --sweep --k 0.2 0.8 --lambdas 0 1   # this notebook, 4 runs (~2 min)\n"
          "  pcm-lite reproduce --quick                              # every table, 1 seed (~1 min)\n"
          "  pcm-lite reproduce                                      # the full plan, 3 seeds (~1 h 45 min)\n"
          "and run this cell again.")


# %% [markdown]
# **Reading them.** A quick run (1 seed, 4 epochs) or a classroom sweep (15 steps per run) is labelled as such
# for a reason: with one seed you cannot tell a 5 % difference from noise. Look at the spread over seeds first
# (the full plan reports mean ± std over 3 seeds), then at the trend. Whether the ablation order and the optimum
# at $k = 0.5$ of the paper appear at laptop scale is an open question this notebook lets you test, not a result
# it promises.

# %% [markdown] tags=["instructor"]
# **Instructor note** (dropped from the student version). For a class, split the sweep: each group runs one
# point with papermill (`-p K 0.2 -p RESULTS_JSON /data/class/k0.2_s<group>.json`, different `SEED`s), then the
# class aggregates the JSON files with exercise 1. With ~10 groups and 3 seeds per point the noise becomes
# visible, which is the lesson.

# %% [markdown]
# ## 5. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- seeds to mean ± std.** The paper averages every number over three random seeds. Write
# `seed_summary(per_seed)` that takes `{seed: {metric: value}}` and returns `{metric: (mean, std)}` with the
# **sample** standard deviation (ddof = 1; the convention of `pcm_lite.experiments.tables`), and std = 0.0 when there
# is a single seed. Use only the metrics present in every seed.

# %% tags=["solution"]
def seed_summary(per_seed):
    # {seed: {metric: value}} -> {metric: (mean, sample std)}
    ### BEGIN SOLUTION
    metrics_in_all = set.intersection(*(set(v) for v in per_seed.values()))
    out = {}
    for m in sorted(metrics_in_all):
        values = np.array([per_seed[s][m] for s in per_seed], dtype=float)
        out[m] = (float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0)
    return out
    ### END SOLUTION


# %% tags=["check"]
three = {0: {"minADE6": 1.0, "minFDE6": 2.0, "miss_rate": 0.40},
         1: {"minADE6": 1.2, "minFDE6": 2.6, "miss_rate": 0.45},
         2: {"minADE6": 0.8, "minFDE6": 2.3, "miss_rate": 0.50, "extra": 7.0}}
with forbid(mean_std, relative_margin):  # yours must not call the package's
    got = seed_summary(three)
    one = seed_summary({5: {"minFDE6": 3.0}})
assert set(got) == {"minADE6", "minFDE6", "miss_rate"}, f"only metrics in every seed, got {sorted(got)}"
for m in got:
    want = mean_std([three[s][m] for s in three])
    check_close(f"{m} mean", got[m][0], want[0])
    check_close(f"{m} std (sample std, ddof = 1?)", got[m][1], want[1])
assert one == {"minFDE6": (3.0, 0.0)}, f"a single seed has std 0.0, got {one}"
print("seed_summary OK:", {m: f"{v[0]:.3f} ± {v[1]:.3f}" for m, v in got.items()})


# %% [markdown]
# **Exercise 2 -- the best $k$ and how much better it is.** Write `best_row(rows, metric)`, the row with the
# smallest `metric` (lower is better for all four metrics), and `relative_improvement(best, other)` $= 1 -
# \text{best}/\text{other}$ (0.10 = 10 % lower). The check uses the paper's Table IV: the best $k$ for minFDE6,
# and how much lower its minFDE6 is than at $k = 0.2$.

# %% tags=["solution"]
def best_row(rows, metric):
    # the row (a dict) with the smallest value of `metric`
    ### BEGIN SOLUTION
    return min(rows, key=lambda r: r[metric])
    ### END SOLUTION


def relative_improvement(best, other):
    # 1 - best / other: the share by which `best` is lower than `other`
    ### BEGIN SOLUTION
    return 1.0 - best / other
    ### END SOLUTION


# %% tags=["check"]
PAPER_TABLE_IV = [  # Table IV of the paper (nuPlan -> nuScenes)
    {"k": 0.2, "minADE6": 1.115, "minFDE6": 2.756, "brier_minFDE": 3.381, "miss_rate": 0.533},
    {"k": 0.4, "minADE6": 0.999, "minFDE6": 2.573, "brier_minFDE": 3.252, "miss_rate": 0.480},
    {"k": 0.5, "minADE6": 0.853, "minFDE6": 2.012, "brier_minFDE": 2.653, "miss_rate": 0.353},
    {"k": 0.6, "minADE6": 0.972, "minFDE6": 2.439, "brier_minFDE": 3.105, "miss_rate": 0.493},
    {"k": 0.8, "minADE6": 1.012, "minFDE6": 2.560, "brier_minFDE": 3.228, "miss_rate": 0.487},
]
with forbid(mean_std, relative_margin):  # yours must not call the package's
    best = best_row(PAPER_TABLE_IV, "minFDE6")
    best_mr = best_row(PAPER_TABLE_IV[:2], "miss_rate")
    k02 = next(r for r in PAPER_TABLE_IV if r["k"] == 0.2)
    gain = relative_improvement(best["minFDE6"], k02["minFDE6"])
assert best["k"] == 0.5, f"the paper's best k for minFDE6 is 0.5, got {best.get('k')}"
assert best_mr["k"] == 0.4, "best_row must minimise the metric it is given"
check_close("relative improvement of k = 0.5 over k = 0.2", gain, relative_margin(2.012, 2.756))
assert 0 < gain < 1, f"a lower (better) value gives a positive share below 1, got {gain}"
print(f"best k = {best['k']}: minFDE6 {100 * gain:.0f} % lower than at k = 0.2")

# %% [markdown]
# ## Summary
#
# - Table III's rows are model switches: `use_disentangle` (component (a): the intervened branch and
#   $\mathcal{L}_{do}$) and `use_ode` (component (b): ODE queries); `pcm_lite.model.pcm.MODEL_VARIANTS` names them
#   (`wayformer`, `pcm_no_dis`, `pcm_no_ode`, `pcm`). $k$ sets how many of $Z_M$'s channels survive $do(\cdot)$
#   ($\mathrm{round}(k d)$), $\lambda$ weighs $\mathcal{L}_{do}$ in Eq. (7).
# - This notebook is one table cell: the parameters `K`, `LAMBDA_DO`, `USE_DISENTANGLE`, `USE_ODE` pick the
#   configuration; it trains on the source city, evaluates on every city and writes the unseen-city means (plus
#   in-domain and per-city numbers) to `RESULTS_JSON`.
# - `pcm-lite course run --sweep` runs it over $k$ and $\lambda$ with papermill (`pcm_lite.course.sweep`);
#   `pcm-lite reproduce` (`pcm_lite.experiments.reproduce.reproduce`) runs the whole study with shared runs, seeds and
#   tables; exercise 1's mean ± std and exercise 2's relative improvement are how their tables are read.
# - At the classroom budget single runs are noise; conclusions need seeds and longer training. **Notebook 10**
#   points the same pipeline at your own ScenarioNet data (`pcm-lite reproduce --data-root ...`).
#
# ## Further reading
#
# - Sections IV-F and Tables III-IV of the paper; its Fig. 4 for $\lambda$.
# - Bouthillier et al., *Accounting for variance in machine learning benchmarks* (MLSys 2021): why seeds matter.
# - papermill documentation: parameterising and executing notebooks (`papermill --help-notebook`).
# - Meyes et al., *Ablation studies in artificial neural networks* (2019).
