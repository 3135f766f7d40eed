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
# # 10 · Your own ScenarioNet data: conversion, the pipeline on DATA_DIR
#
# The course trains and tests on four synthetic cities, but everything it builds reads the ScenarioNet format,
# the same one the paper used to put nuScenes, nuPlan and Waymo side by side (Section IV-A). This notebook
# shows how a real dataset is converted with ScenarioNet, which converter variants `pcm_lite` understands, and
# then runs the whole pipeline of the course on **a folder you choose** (`DATA_DIR`): find the databases in it,
# count what is there, canonicalise, choose targets and windows as the benchmarks do, featurise (with every skip
# counted), split the samples by how they move, and evaluate the physics baselines and a PCM checkpoint on it --
# a zero-shot test, because no model here has seen your data. It ends with what to change for a full dataset.
#
# **Learning goals**
# - convert Waymo / nuScenes / nuPlan with ScenarioNet's documented commands and merge databases;
# - know the on-disk variants the reader handles (and what it skips and counts);
# - point the pipeline at any folder of databases (papermill `-p DATA_DIR ...`) and read the skip report;
# - know how targets and windows are chosen in long real scenes, and why parked cars must not count;
# - evaluate CV / CTRV and a checkpoint with the four metrics, split by motion, and estimate a full run's cost.
#
# **Prerequisites**: notebook 01 (format, features, `Batch`); notebook 08 for the metrics (minADE6, minFDE6,
# miss rate, brier-minFDE) -- this notebook uses them from `pcm_lite` and recalls each in one line.
#
# **Paper**: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026), Section IV-A (datasets converted with ScenarioNet and UniTraj; cross-dataset
# evaluation) and IV-C (metrics).
#
# **Run time**: about 9 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs.

# %%
import dataclasses
import hashlib
import os
import pickle
import tempfile
import time
import warnings
from collections import Counter
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Markdown, display

from pcm_lite import paths
from pcm_lite.cli.inspect import collect_stats, format_stats
from pcm_lite.config import get_config
from pcm_lite.data import dataset, features, scenarionet, viz
from pcm_lite.data.scenario import Scenario, Track
from pcm_lite.evaluation.evaluate import evaluate, markdown_table
from pcm_lite.evaluation.metrics import METRIC_LABELS, METRICS, aggregate, compute_metrics
from pcm_lite.evaluation.motion import SPEED_CLASSES, motion_labels, motion_markdown
from pcm_lite.experiments.shipped import shipped_path
from pcm_lite.model.checkpoint import load_checkpoint
from pcm_lite.physics.baselines import CTRV, ConstantVelocity
from pcm_lite.training.loop import train
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (the classroom training run)
FULL: bool = False  # True: every file of every database; a 10x longer classroom run at the lite model size
THREADS: int = 2  # torch CPU threads: the course's laptop has 2 cores
DATA_DIR: str = ""  # a ScenarioNet database or a folder of databases (empty: data/sample/<SAMPLE_CITY>/test)
SAMPLE_CITY: str = "oldtown"  # the bundled city used when DATA_DIR is empty
MAX_FILES: int = 100  # read at most this many scenario files per database (0 or FULL: all of them)
CHECKPOINT: str = ""  # a pcm-lite checkpoint (best.pt) to evaluate (empty: the shipped one, else a tiny PCM)
TRAIN_CITY: str = "gridtown"  # bundled city the classroom PCM trains on when CHECKPOINT is empty
TRAIN_STEPS: int = 20  # optimiser steps of that classroom run (batch 16)

# %%
seed_everything(SEED)
set_threads(THREADS)
FIG_DIR = paths.generated_figures_dir()


def resolve_data_dir(data_dir):
    # "" -> the bundled sample; a relative path is tried in the working directory, then the repository root.
    if not data_dir:
        return paths.sample_dir() / SAMPLE_CITY / "test"
    p = Path(data_dir).expanduser()
    if not p.is_absolute() and not p.exists():
        p = paths.repo_root() / p  # e.g. "data/sample/gridtown/test"
    return p.resolve()


data_root = resolve_data_dir(DATA_DIR)
if not data_root.is_dir():
    raise FileNotFoundError(f"DATA_DIR={DATA_DIR!r}: {data_root} is not a folder")
limit = None if (FULL or MAX_FILES <= 0) else MAX_FILES
print(f"DATA_DIR -> {data_root}; files per database: {'all' if limit is None else f'<= {limit}'}")


def table(header, rows):
    # Show a list of rows as a markdown table below the cell.
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    display(Markdown("\n".join(lines)))


# %% [markdown]
# ## 1. Converting a real dataset with ScenarioNet
#
# ScenarioNet (`pip install metadrive-simulator scenarionet`, plus the dataset's own toolkit: `tensorflow` +
# `waymo-open-dataset` for Waymo, `nuscenes-devkit`, `nuplan-devkit`) ships one converter per dataset. Nothing
# in this notebook downloads or converts -- run these on a machine with the raw data (ScenarioNet docs,
# "Operations"):
#
# ```bash
# # Waymo Open Motion Dataset: a folder of scenario tfrecords (e.g. .../uncompressed/scenario/training_20s)
# python -m scenarionet.convert_waymo -d /data/scenarionet/waymo --raw_data_path /data/womd/training_20s \
#     --num_workers 8 [--num_files 10]           # --num_files: try a few tfrecords first
#
# # nuScenes (full 20 s logs: v1.0-mini | v1.0-trainval | v1.0-test;
# #           prediction-challenge windows of 2 s + 6 s: mini_train | mini_val | train | train_val | val)
# python -m scenarionet.convert_nuscenes -d /data/scenarionet/nuscenes --split v1.0-mini \
#     --dataroot /data/nuscenes --num_workers 8
#
# # nuPlan (.db log files)
# python -m scenarionet.convert_nuplan -d /data/scenarionet/nuplan --raw_data_path /data/nuplan/splits/mini \
#     --num_workers 8
#
# # merge several databases into one (a *merged* database: a summary + a mapping into the sub-databases)
# python -m scenarionet.merge -d /data/scenarionet/all --from /data/scenarionet/waymo /data/scenarionet/nuscenes
#
# python -m scenarionet.num -d /data/scenarionet/all   # how many scenarios
# ```
#
# Each converter writes a **database**: `dataset_summary.pkl`, `dataset_mapping.pkl` and `sd_*.pkl` files
# (notebook 01, section 1), often split over `<db>/<db>_0`, `<db>_1`, ... sub-folders by worker. Then, with
# `pcm_lite`:
#
# ```bash
# pcm-lite inspect /data/scenarionet/waymo --plot          # the counts below, and one scene drawn
# pcm-lite evaluate --baseline cv --data /data/scenarionet/nuscenes   # + the motion split
# pcm-lite train --data /data/scenarionet/waymo ...        # see `pcm-lite train -h`
# pcm-lite reproduce --real /data/scenarionet              # sim-to-real and real-to-real tables
# ```
#
# Every command takes the same folders: a database, a folder of `sd_*.pkl` without a summary, a merged
# database, or a folder of databases (the converters' `<db>_0`, `<db>_1`, ...). Or this notebook:
# `papermill notebooks/10_your_own_data.ipynb out.ipynb -p DATA_DIR /data/scenarionet`.

# %% [markdown]
# ## 2. The variants `pcm_lite` reads
#
# Five generations of converters were checked against real Waymo and nuScenes files. What differs, and what
# `pcm_lite.data.scenarionet` / `canonicalize` does:
#
# | what | variants seen | `pcm_lite` |
# | --- | --- | --- |
# | database files | summary + mapping; summary only (no mapping); neither (only `sd_*.pkl`); merged (mapping into sub-databases); summary values `{}` | missing summary rebuilt from file names, missing mapping = same folder, merged followed; a listed file missing on disk is an error, or skipped and **counted** with `skip_missing` |
# | unpickling | protocol 4, numpy 1.x or 2.x names, `defaultdict(int)`, sets | restricted unpickler: only those; anything else refused (notebook 01) |
# | `valid` | bool (Waymo) / float 0.0-1.0 (nuScenes) / `(T, 1)` (legacy) | `(T,)` bool |
# | sizes | `length`, `width` `(T,)` / `(T, 1)` / one `size` `(T, 3)` | `(T,)` each; nuScenes ego's swapped length/width **fixed and counted** |
# | positions, polylines | `(T, 3)` float32 / `(N, 2)` float64 / Python lists of lists | `(T, 2)`, `(N, 2)` float64 |
# | ids | str; int (legacy) | str |
# | object types | MetaDrive strings; nuScenes categories (`vehicle.car`, ...); Waymo int codes | VEHICLE / PEDESTRIAN / CYCLIST / OTHER |
# | map types | `CROSS_WALK` (old), `polygon` areas, one-point `STOP_SIGN`, features without geometry | `CROSSWALK`; polygons closed; points kept; no geometry **skipped and counted** |
# | top level | modern (`metadata`); legacy (no `metadata`, `ts` and `sdc_track_index` on top) | legacy adapted and counted |
# | time | 91 steps, `current_time_index` 10 (Waymo motion); 198-200 steps, index 0 (Waymo 20 s); nuScenes 10 Hz interpolated, no index | first anchor $t_H$ = the index if it leaves 20 past steps, else step 20; then, in long files without `tracks_to_predict`, a window every `FeatureConfig.anchor_stride` = 10 steps (1 s) while 6 s of future fit (12 per 20 s scene); truncated windows without an index **skipped and counted** |
# | targets | `tracks_to_predict` filled (Waymo motion); empty (20 s files, full nuScenes scenes) | the listed vehicles; when none are listed, `FeatureConfig.target_rule = "benchmark"`: vehicles valid over the whole 6 s future that move >= 2 m (`min_target_motion`), as UniTraj selects; `"all"`: every vehicle valid at $t_H$ |

# %% [markdown]
# ## 3. The databases under `DATA_DIR`
#
# `DATA_DIR` may be one database or a folder of them (CI runs this notebook on a folder holding three real Waymo
# databases). `scenarionet.find_databases` finds them with one rule: a folder is a database if it holds
# `dataset_summary.pkl`, or scenario files (`sd_*.pkl`, `<digits>.pkl`) without one. A folder with a summary is
# not searched further: a merged database lists its sub-databases itself, and counting them again would read
# every scenario twice. A folder without one is still searched below (converters split a database over
# `<db>_0`, `<db>_1`, ... sub-folders). Hidden folders (`.cache`, `.git`, ...) are skipped. The cell below shows
# the package's `pcm_lite.data.scenarionet.find_databases`; `scenarionet.resolve_databases` calls it for every
# command (`inspect`, `train`, `evaluate`, `reproduce --real`), and so do the next cells on `DATA_DIR`:

# %%
show_source(scenarionet.find_databases)

# %% [markdown]
# With more than `MAX_FILES` files, a database is read through a small *view* database whose mapping points back
# into it -- the same mechanism a merged database uses.

# %%
def view_of(db, n):
    # db itself, or (when it lists more than n files) a small database of its first n files: a summary and a
    # mapping that point back into db -- the same trick ScenarioNet's merge uses. Kept under the cache folder.
    summary, names, mapping = scenarionet.read_dataset_summary(db, check_file_existence=False)
    if n is None or len(names) <= n:
        return db
    view = paths.cache_dir() / "views" / f"{db.name}-{hashlib.sha1(str(db).encode()).hexdigest()[:8]}-{n}"
    view.mkdir(parents=True, exist_ok=True)
    keep = names[:n]
    rel = {name: os.path.relpath(scenarionet.scenario_path(db, mapping, name).parent, view) for name in keep}
    for file, obj in ((scenarionet.SUMMARY_FILE, {k: {} for k in keep}), (scenarionet.MAPPING_FILE, rel)):
        with open(view / file, "wb") as f:
            pickle.dump(obj, f, protocol=4)  # plain dicts of str: readable by the restricted unpickler
    return view


databases = scenarionet.resolve_databases(data_root)  # raises, naming the folder, when it holds none
name_of = {db: (str(db.relative_to(data_root)) if db != data_root else db.name) for db in databases}
rows = []
for db in databases:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        summary, names, mapping = scenarionet.read_dataset_summary(db, skip_missing=True)
    missing = sum(len(getattr(w.message, "missing", [])) for w in caught)
    rows.append((name_of[db], len(names) + missing, missing, (db / scenarionet.SUMMARY_FILE).is_file(),
                 (db / scenarionet.MAPPING_FILE).is_file(), any(v for v in mapping.values())))
table(["database", "files listed", "listed but missing", "summary file", "mapping file", "merged"], rows)
views = {db: view_of(db, limit) for db in databases}

# %%
assert all(data_root in db.parents or db == data_root for db in databases), "databases lie under DATA_DIR"
assert len({str(db) for db in databases}) == len(databases), "no database is listed twice"
for db, v in views.items():
    n = len(scenarionet.read_dataset_summary(v)[1])
    assert limit is None or n <= limit, f"{name_of[db]}: the view should hold at most {limit} files, has {n}"

# %% [markdown]
# ## 4. What is in them: `pcm-lite inspect` counts
#
# The same report as `pcm-lite inspect DIR` (`pcm_lite.cli.inspect.collect_stats` / `format_stats`), per
# database. Look at the scenario lengths, the object types and whether `tracks_to_predict` is filled:

# %%
stats = {}
for db in databases:
    stats[db] = collect_stats(views[db], skip_missing=True, progress=False)
    print(format_stats(stats[db]).replace(str(views[db]), name_of[db]), "\n")

# %% [markdown]
# ## 5. Canonicalisation: what was fixed, skipped or refused
#
# Every file goes through the restricted unpickler and `canonicalize`; a file that fails is named with its error
# and counted, never dropped silently. Per scenario we also see the first anchor step $t_H$ the features use
# (`features.choose_anchor`: `current_time_index` if it leaves 20 past steps, else 20), how many windows it is
# cut into (`features.anchor_steps`: one per second in a long file without `tracks_to_predict`) and how many
# samples it yields over all its windows (`features.target_selection`):

# %%
cfg = get_config("lite")  # the features of every model in the course: 21 past steps, 60 future, A=16, P=64
rows, per_scenario = [], []
for db in databases:
    s = stats[db]
    notes = "; ".join(f"{k}: {v}" for k, v in sorted(s["counts"].items())) or "none"
    rows.append((name_of[db], s["read"], len(s["errors"]), len(s["missing"]), notes))
    for sc in scenarionet.iter_scenarios(views[db], skip_missing=True):
        targets, skipped = features.target_selection(sc, cfg.features)
        anchor = features.choose_anchor(sc, cfg.features)
        per_scenario.append((name_of[db], sc.id, sc.length, sc.current_time_index, anchor, len(sc.tracks),
                             len(sc.tracks_to_predict), len(targets), dict(skipped) or "-",
                             len(features.anchor_steps(sc, cfg.features))))
table(["database", "read", "failed", "missing", "fixes / skips in canonicalisation"], rows)
table(["database", "scenario", "T", "current_time_index", "first anchor t_H", "tracks", "tracks_to_predict",
       "samples", "candidates skipped", "windows"], [(r[0], r[1][:24], *r[2:]) for r in per_scenario[:12]])
if len(per_scenario) > 12:
    print(f"... {len(per_scenario) - 12} more scenarios")

# %%
assert sum(s["read"] for s in stats.values()) > 0, f"no scenario could be read under {data_root}"
for db, s in stats.items():
    assert s["read"] + len(s["errors"]) == s["listed"] - len(s["missing"]), (
        f"{name_of[db]}: every listed file is read, failed or missing -- nothing lost")

# %% [markdown]
# ## 6. Features and the dataset: the skip report
#
# `ScenarioDataset` featurises every target of every database (agent-centric frame, polylines, masks: notebook
# 01) and counts each candidate it could not use, by reason:

# %%
ds = dataset.ScenarioDataset([views[db] for db in databases], cfg.features, verbose=False)
print(ds.report())
reasons = {**features.SKIP_REASONS, "unreadable_scenario": "the file failed to read or canonicalise",
           "missing_file": "listed in the summary, not on disk"}
table(["skip reason", "count", "meaning"],
      [(f"`{k}`", n, reasons.get(k, "")) for k, n in ds.skipped.most_common()] or [("none", 0, "")])


def database_of(meta):
    # The database (name) a sample came from: the one whose folder holds its file (views point back into it).
    folder = Path(meta["source"]).resolve().parent
    return next(name_of[db] for db in sorted(databases, key=lambda d: -len(d.parts))
                if db == folder or db in folder.parents)


groups = [database_of(m) for m in ds.meta]
table(["database", "samples", "scenarios"],
      [(g, n, len({m["scenario_id"] for m, gg in zip(ds.meta, groups) if gg == g}))
       for g, n in sorted(Counter(groups).items())])

# %%
assert len(ds) > 0, f"no sample could be cut from {data_root}: see the skip report above"
assert len(groups) == len(ds) and set(groups) <= set(name_of.values()), "every sample belongs to a database"
print(f"{len(ds)} samples from {ds.num_scenarios} scenarios in {len(databases)} database(s)")

# %% [markdown]
# ### 6b. Which targets, and how they move
#
# On full real scenes the choice of targets decides what a number means. Without `tracks_to_predict`, the old
# rule -- every vehicle valid at one anchor -- makes mostly parked and queueing cars targets: constant velocity
# predicts a parked car perfectly, and a learned model that sets it in motion looks bad. The benchmarks (UniTraj,
# which the paper follows) take the listed agents, or moving vehicles valid over the window, and cut long
# recordings into many windows. `pcm_lite` does the same by default (`FeatureConfig.target_rule = "benchmark"`,
# `min_target_motion = 2.0` m, `anchor_stride = 10` steps). The cell below cuts the same files both ways and
# splits every sample by how its ground-truth future moves (`pcm_lite.evaluation.motion`): **stationary** (ends
# < 2 m from where it was), **slow** (< 5 m/s on average), **moving**; and, for those that moved,
# **straight** or **turning** (>= 30 degrees of heading change). Every evaluation below reports this split.

# %% [markdown]
# **Predict, then run.** Under the old rule, what share of the targets of a real recording will be stationary
# (parked or waiting)? And which method will that share flatter: constant velocity or a learned model?

# %% [markdown] tags=["instructor"]
# **Answer.** On real city scenes a large share, often more than half of the old rule's targets: they never
# move 2 m, because parked cars line every street and are valid for the whole recording (the table below
# counts them for `DATA_DIR`). Constant velocity predicts a standing car perfectly (its velocity is ~0), so the share flatters it;
# a learned model that has seen moving cars tends to set them in motion and is punished for it. That is why the
# benchmarks take moving targets and why every evaluation here prints the motion split.

# %%
old_rule = dataclasses.replace(cfg.features, target_rule="all", anchor_stride=0)  # one window, every vehicle
ds_old = dataset.ScenarioDataset([views[db] for db in databases], old_rule, verbose=False)


def motion_counts(d):
    # Samples of a dataset per speed class and path class of their ground-truth future.
    if len(d) == 0:
        return Counter(), Counter()
    speed, path = motion_labels(np.stack([d[i]["target"] for i in range(len(d))]),
                                np.stack([d[i]["target_mask"] for i in range(len(d))]))
    return Counter(speed), Counter(path)


rows = []
for label, d in (("every vehicle at one anchor (old rule)", ds_old), ("benchmark targets, 1 s windows", ds)):
    sp, pa = motion_counts(d)
    rows.append((label, len(d), d.num_scenarios, *(sp[c] for c in SPEED_CLASSES), pa["straight"],
                 pa["turning"]))
table(["targets", "samples", "scenarios", *SPEED_CLASSES, "straight", "turning"], rows)

# %%
sp_new, _ = motion_counts(ds)
assert ds_old.num_scenarios == ds.num_scenarios, "both rules read the same scenarios"
assert sum(sp_new.values()) == len(ds), "every sample has a speed class"
if not any(r[6] for r in per_scenario):  # no file lists tracks_to_predict: the benchmark rule chose them all
    assert sp_new["stationary"] == 0, "the benchmark rule takes no target that stays within 2 m"

# %% [markdown]
# ## 7. One scene
#
# The scenario with the most targets, drawn as in notebook 01 (SDC red, targets orange; solid: past, dashed:
# future):

# %%
best = max(per_scenario, key=lambda r: r[7])  # most samples
db = next(d for d in databases if name_of[d] == best[0])
scene = next(sc for sc in scenarionet.iter_scenarios(views[db], skip_missing=True) if sc.id == best[1])
t_H = features.choose_anchor(scene, cfg.features)
fig, ax = plt.subplots(figsize=(7.5, 7.5))
targets = [t for t, a in features.candidate_targets(scene, cfg.features) if a == t_H]  # the first window
viz.plot_scenario(scene, ax=ax, t=t_H, targets=targets, radius=70,
                  title=f"{name_of[db]}: {scene.id} at t_H = {t_H} ({t_H * scene.dt:.1f} s)")
fig.savefig(FIG_DIR / "10_scene.png", dpi=90)
plt.show()


# %% [markdown]
# ## 8. Physics baselines on your data
#
# Constant velocity (CV) and constant turn rate and velocity (CTRV) need no training, so they are the honest
# floor on any data. The four metrics (Section IV-C, notebook 08), per database, lower is better: **minADE6** /
# **minFDE6** -- the average / final distance (m) of the best of the 6 modes; **miss rate** -- share of samples
# whose minFDE6 exceeds 2 m; **brier-minFDE** -- minFDE6 + $(1 - p)^2$ with $p$ the probability given to the
# best mode.

# %%
def metric_rows(name, res):
    # Table rows of one evaluation: "all", then one per database when there are several.
    by_db = aggregate({k: res["per_sample"][k] for k in METRICS}, [database_of(m) for m in res["meta"]])
    order = ["all"] + (sorted(g for g in by_db if g != "all") if len(by_db) > 2 else [])
    return [{"predictor": name, "database": g, **by_db[g]} for g in order]


COLUMNS = [("predictor", "predictor"), ("database", "database"),
           *[(k, METRIC_LABELS[k]) for k in METRICS], ("n", "samples")]
results, eval_s = {}, {}  # evaluations and their wall times (s)
for name, predictor in (("CV", ConstantVelocity()), ("CTRV", CTRV())):
    t0 = time.perf_counter()
    results[name] = evaluate(predictor, None, cfg, dataset=ds)
    eval_s[name] = time.perf_counter() - t0
    print(f"{name}: {results[name]['n']} samples in {eval_s[name]:.1f} s")
display(Markdown(markdown_table([r for n, res in results.items() for r in metric_rows(n, res)], COLUMNS)))

# %%
for name, res in results.items():
    assert res["n"] == len(ds), f"{name}: every sample is scored"
    assert np.isfinite(res["per_sample"]["minFDE6"]).all(), f"{name}: finite errors on every sample"
    assert (res["per_sample"]["minADE6"] <= res["per_sample"]["minFDE6"] + 1e-6).mean() > 0.5, (
        f"{name}: the error usually grows along the horizon, so minADE6 < minFDE6 for most samples")

# %% [markdown]
# What you should see: on the bundled `oldtown` test split CV reaches minFDE6 of about 7.4 m with a miss rate
# near 0.84 (narrow curvy streets, 6 s horizon), and CTRV does a little better (about 7.0 m): the turn rate it
# holds helps on curvy streets. On a few real Waymo and nuScenes scenes with benchmark targets (moving
# vehicles only, a window every second) the errors are larger -- CV around 10 m minFDE6 on Waymo 20 s scenes,
# about 4 m on nuScenes city traffic -- because the parked cars that CV predicts perfectly are no longer
# averaged in (section 6b). The per-database rows show how different the databases are.

# %% [markdown]
# ## 9. A PCM model, zero-shot on your data
#
# With `CHECKPOINT` set (e.g. `runs/.../best.pt` from notebook 07 or `pcm-lite train`), that model is loaded
# (`weights_only=True`) with the config stored inside it and evaluated; left empty, the checkpoint shipped with
# the repository (`SHIPPED`, trained on the generated source data) is used when this copy has it. Otherwise a
# **tiny PCM is trained for a few seconds** on the bundled `TRAIN_CITY` training split -- a classroom run that
# shows the pipeline end to end, *not* a trained model. Either way the model has never seen `DATA_DIR`.

# %%
SHIPPED = shipped_path("pcm")  # checkpoints/pcm.pt, made by `pcm-lite checkpoints make` (one line to swap)
checkpoint = CHECKPOINT or (str(SHIPPED) if SHIPPED.is_file() else "")
# one thread for the tiny classroom model: it gains nothing from two; on a busy machine two can be 10x slower
model_threads = THREADS if (checkpoint or FULL) else 1
if checkpoint:
    model, mcfg, ckpt = load_checkpoint(checkpoint)
    label = f"checkpoint {Path(checkpoint).name} (epoch {ckpt.get('epoch', '?')})"
else:
    mcfg = get_config("lite")
    if not FULL:  # a model small enough to take a few optimiser steps in seconds on 2 cores
        mcfg = mcfg.replace(d=32, num_heads=2, num_latents=16, dec_layers=1, ode_hidden=32, ode_step=0.5)
    mcfg.train.batch_size, mcfg.train.seed = 16, SEED
    steps = TRAIN_STEPS * (10 if FULL else 1)
    run = train(mcfg, [paths.sample_dir() / TRAIN_CITY / "train"], out_dir=tempfile.mkdtemp(prefix="pcm10-"),
                max_steps=steps, progress=False, threads=model_threads)
    model, mcfg, ckpt = load_checkpoint(run["best"])
    label = f"PCM, {run['steps']} steps on {TRAIN_CITY}/train ({run['wall_s']:.0f} s): classroom run"
    print(f"trained {run['steps']} steps in {run['wall_s']:.1f} s on {run['n_train']} samples")
same = mcfg.features == cfg.features  # reuse the samples above; a checkpoint with other sizes cuts them again
t0 = time.perf_counter()
results[label] = evaluate(model, [views[db] for db in databases], mcfg, dataset=ds if same else None,
                          threads=model_threads)
eval_s[label] = time.perf_counter() - t0
set_threads(THREADS)
display(Markdown(markdown_table([r for n, res in results.items() for r in metric_rows(n, res)], COLUMNS)))

# %%
res = results[label]
assert res["n"] > 0 and np.isfinite(res["per_sample"]["minFDE6"]).all(), "the model scores every sample"
print(f"{label}: minFDE6 {np.mean(res['per_sample']['minFDE6']):.2f} m vs CV "
      f"{np.mean(results['CV']['per_sample']['minFDE6']):.2f} m on {res['n']} samples of {data_root.name}")


# %% [markdown]
# The same evaluations split by motion (section 6b): how many samples each class has, and minFDE6 on them. A
# method can win "all" by doing well on the common class only; read the rows with their counts.

# %%
rows = []
for cls, row in results["CV"]["motion"].items():
    rows.append((cls, row["n"], *(f"{res['motion'][cls]['minFDE6']:.2f}" if res["motion"][cls]["n"] else "–"
                                  for res in results.values())))
table(["motion", "samples", *(f"{n} minFDE6" for n in results)], rows)
print(motion_markdown(results[label]["motion"], label))

# %%
for name, res in results.items():
    assert sum(res["motion"][c]["n"] for c in SPEED_CLASSES) == res["n"], f"{name}: every sample in one class"

# %% tags=["hide-input"]
fde_model = float(np.mean(res["per_sample"]["minFDE6"]))
fde_cv = float(np.mean(results["CV"]["per_sample"]["minFDE6"]))
if checkpoint:
    what = (f"The PCM row is a trained model ({label}) that has never seen `{data_root.name}`: its minFDE6 is "
            f"{fde_model:.2f} m against constant velocity's {fde_cv:.2f} m, "
            f"{'lower' if fde_model < fde_cv else 'higher'} by {abs(fde_model - fde_cv):.2f} m. On a few scenes "
            "a difference like this can come from one or two recordings: the README's real-data table gives "
            "intervals from resampling scenes, and says where the shipped model loses.")
else:
    what = ("With these parameters the PCM row is a seconds-long classroom run on one synthetic city (a model with "
            "d = 32, a few optimiser steps), so whether it lands above or below CV says nothing about PCM's "
            "zero-shot quality: its rollouts start from the bicycle-model prior of notebook 02, which alone is "
            "close to a physics baseline. It only shows that a checkpoint goes through the same pipeline as the "
            "baselines.")
display(Markdown(f"**Reading the table** (from this run). {what} For a model of your own, train with notebook 07 "
                 "or `pcm-lite train` and pass its checkpoint as `CHECKPOINT`; the paper's cross-dataset tables "
                 "(Section IV-E) compare exactly such rows."))

# %% [markdown]
# ## 10. From a few scenes to a full nuScenes or Waymo
#
# What changes when `DATA_DIR` is a whole converted dataset instead of a few scenes:
#
# - **Conversion**: section 1's commands (`convert_nuscenes --split v1.0-trainval`, `convert_waymo` on the
#   `training_20s` or motion tfrecords), one database per worker; point every command at the parent folder.
# - **Targets**: keep the benchmark rule for files without `tracks_to_predict` (the default). Waymo motion files
#   list their own targets and keep them. `pcm-lite evaluate --targets all --stride 0` gives the old selection
#   (every vehicle at one anchor), e.g. to see how much parked cars change a number.
# - **Stride**: 10 steps (1 s) gives 12 overlapping windows per 20 s scene; a larger stride gives fewer, less
#   correlated samples (`FeatureConfig.anchor_stride`, `pcm-lite evaluate --stride`). Windows of one recording
#   are always split together (`pcm_lite.data.dataset.scene_key`), so validation never sees a training scene.
# - **Run time**: the cell below measures, on `DATA_DIR`, what one scenario costs to featurise and one sample to
#   evaluate, and scales it up. Real scenes hold more agents and map than the synthetic ones, so measure on a
#   few real scenes before planning a full run.

# %%
t0 = time.perf_counter()
fresh = dataset.ScenarioDataset([views[db] for db in databases], cfg.features, cache=False, verbose=False)
feat_s = (time.perf_counter() - t0) / max(fresh.num_scenarios, 1)  # s per scenario
per_scene = len(fresh) / max(fresh.num_scenarios, 1)  # samples per scenario
per_sample = {name: eval_s[name] / max(results[name]["n"], 1) for name in eval_s}  # s per sample
rows = []
for what, scenes in (("this DATA_DIR", fresh.num_scenarios), ("nuScenes v1.0-trainval (850 scenes)", 850),
                     ("10,000 Waymo 20 s scenes", 10_000)):
    row = [what, scenes, f"{scenes * per_scene:,.0f}", f"{scenes * feat_s / 60:.1f}"]
    row += [f"{scenes * per_scene * per_sample[n] / 60:.1f}" for n in per_sample]
    rows.append(row)
table(["data", "scenarios", "samples (est.)", "featurise (min)", *(f"evaluate {n} (min)" for n in per_sample)],
      rows)
print(f"measured on {data_root.name}: {feat_s:.3f} s per scenario to featurise (cache off), {per_scene:.1f} "
      f"samples per scenario; per sample: " + ", ".join(f"{n} {1000 * v:.2f} ms" for n, v in per_sample.items()))

# %%
assert len(fresh) == len(ds) and fresh.num_scenarios == ds.num_scenarios, "the cache changes nothing"
assert feat_s > 0 and all(v > 0 for v in per_sample.values())

# %% [markdown]
# ## 11. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- the anchor step of a file.** Files disagree about "now" (section 2, row *time*): Waymo motion
# files store `current_time_index` 10 in 91 steps, Waymo 20 s files store 0 in about 199 steps, nuScenes files
# store none. Write `anchor_step(current_time_index, length, history_steps=21, future_steps=60)` returning the
# anchor step $t_H$ that `pcm_lite` cuts a file's samples at, or `None` when the file gives no sample:
#
# - the file's `current_time_index` when at least `history_steps - 1` steps come before it;
# - otherwise the first step that has `history_steps - 1` steps before it;
# - but `None` when the file stores no index (`current_time_index is None`) **and** has fewer than
#   `history_steps + future_steps` steps: such a truncated window (a nuScenes prediction window of 20 past +
#   1 + 60 future steps, cut to 66, 71 or 76 steps where the scene ran out) does not say where "now" is, so
#   its targets are skipped and counted as `ambiguous_anchor`.
#
# The check compares your function with what `pcm_lite` does (`features.choose_anchor` and the
# `ambiguous_anchor` count of `features.target_selection`) on the scenarios of section 5 and on hand-made files
# -- with the course's 21 + 60 steps and with shorter windows.

# %% tags=["solution"]
def anchor_step(current_time_index, length, history_steps=21, future_steps=60):
    # The anchor step t_H of a file of `length` steps, or None when its anchor is ambiguous.
    ### BEGIN SOLUTION
    need = history_steps - 1  # steps that must come before the anchor
    if current_time_index is None and length < history_steps + future_steps:
        return None  # a truncated window that does not say where "now" is
    if current_time_index is not None and current_time_index >= need:
        return int(current_time_index)
    return need
    ### END SOLUTION


# %% tags=["check"]
def hand_made(length, current_time_index):
    # A file of `length` steps holding one parked car, valid throughout: a target at any anchor.
    car = Track("car", "VEHICLE", np.zeros((length, 2)), np.zeros(length), np.zeros((length, 2)),
                np.ones(length, dtype=bool), np.full(length, 4.5), np.full(length, 1.9))
    return Scenario(f"hand-{length}-{current_time_index}", "hand-made", length, {"car": car}, {},
                    current_time_index=current_time_index)


def pcm_lite_anchor(sc, fcfg):
    # What the package does with a file: its anchor, or None when every target is skipped as ambiguous.
    _, skipped = features.target_selection(sc, fcfg)
    return None if skipped["ambiguous_anchor"] else features.choose_anchor(sc, fcfg)


H, F = cfg.features.history_steps, cfg.features.future_steps
compared = 0
for db_name, sid, T, cti, anchor, _, _, n_targets, skipped, _ in per_scenario:  # the scenarios of section 5
    if n_targets == 0 and skipped == "-":
        continue  # no vehicle to predict: the package's answer cannot be told apart from None here
    want = None if isinstance(skipped, dict) and skipped.get("ambiguous_anchor") else anchor
    with forbid(features.choose_anchor, features.target_selection):  # yours must not call the package's
        got = anchor_step(cti, T, history_steps=H, future_steps=F)
    assert got == want, f"{db_name}/{sid} (T = {T}, current_time_index = {cti}): expected {want}, got {got}"
    compared += 1
assert compared > 0, "at least one scenario of section 5 should be compared"
shorter = dataclasses.replace(cfg.features, history_steps=11, future_steps=30)
cases = [(91, 10), (91, 20), (91, 35), (199, 0), (41, 3), (45, 12),  # (length, current_time_index)
         (200, None), (81, None), (80, None), (76, None), (50, None), (41, None), (40, None)]
for fcfg in (cfg.features, shorter):
    H, F = fcfg.history_steps, fcfg.future_steps
    for length, cti in cases:
        want = pcm_lite_anchor(hand_made(length, cti), fcfg)
        with forbid(features.choose_anchor, features.target_selection):
            got = anchor_step(cti, length, history_steps=H, future_steps=F)
        assert got is None or isinstance(got, (int, np.integer)), "anchor_step should return an int or None"
        call = f"anchor_step({cti}, {length}, history_steps={H}, future_steps={F})"
        assert got == want, f"{call}: pcm_lite uses {want}, got {got}"
print(f"anchor_step OK on {compared} scenarios of {data_root.name} and {2 * len(cases)} hand-made files")


# %% [markdown]
# **Exercise 2 -- minADE6 by hand.** For a batch of predictions `traj` (B, m, T, >= 2), ground truth `target`
# (B, T, 2) and `target_mask` (B, T), write `min_ade(traj, target, target_mask)` returning a tensor (B,): for
# each mode the mean Euclidean distance over the **valid** steps only, then the minimum over the modes. The
# check compares it with `pcm_lite.evaluation.metrics.compute_metrics` on CV's predictions for samples of `DATA_DIR`.

# %% tags=["solution"]
def min_ade(traj, target, target_mask):
    # (B, m, T, >=2), (B, T, 2), (B, T) bool -> (B,) minADE over the modes, valid steps only.
    ### BEGIN SOLUTION
    dist = torch.linalg.norm(traj[..., :2] - target[:, None], dim=-1)  # (B, m, T) metres
    mask = target_mask[:, None]  # (B, 1, T) bool
    dist = torch.where(mask, dist, torch.zeros_like(dist))  # not dist * mask: NaN * 0 is NaN
    ade = dist.sum(-1) / mask.sum(-1).clamp(min=1)  # (B, m)
    return ade.min(dim=1).values
    ### END SOLUTION


# %% tags=["check"]
batch = dataset.collate([ds[i] for i in range(min(32, len(ds)))])
out = ConstantVelocity()(batch)
fake = torch.zeros(1, 2, 3, 2)  # two modes: one perfect, one 1 m off -- but only at an invalid step
fake[0, 1, 2] = 1.0
with forbid(compute_metrics):  # yours must not call the package's
    got = min_ade(out["traj"], batch.target, batch.target_mask)
    got_fake = min_ade(fake, torch.zeros(1, 3, 2), torch.tensor([[True, True, False]]))
want = compute_metrics(out["traj"], out["logits"], batch.target, batch.target_mask)["minADE6"]
assert torch.is_tensor(got) and got.shape == want.shape, f"min_ade should return a tensor {tuple(want.shape)}"
if (~batch.target_mask).any():
    print(f"{int((~batch.target_mask).sum())} invalid future steps in this batch: the mask matters")
check_close("min_ade vs compute_metrics['minADE6']", got, want, atol=1e-4)
check_close("invalid steps are ignored, best mode taken", got_fake, torch.zeros(1))
print("min_ade OK")

# %% [markdown]
# ## Summary
#
# - Real data enters the course through ScenarioNet: `python -m scenarionet.convert_waymo | convert_nuscenes |
#   convert_nuplan -d DB ...`, then `python -m scenarionet.merge -d ALL --from DB1 DB2`. Any such folder -- one
#   database, a merged one, or a folder of many -- is `DATA_DIR` here.
# - `pcm_lite` reads every converter variant it has seen through a restricted unpickler, canonicalises it, and
#   counts what it fixes and skips (`pcm-lite inspect`, `ScenarioDataset.report()`); targets and the anchor step
#   follow stated rules when a file leaves them open: the listed `tracks_to_predict`, else moving vehicles valid
#   over the window (benchmark rule), in a window every second of a long scene.
# - Every evaluation is split by motion (stationary / slow / moving, straight / turning) with counts, so parked
#   cars can neither hide nor dominate a number; windows of one recording never straddle a split.
# - The evaluation is the same for baselines and models: `pcm_lite.evaluation.evaluate.evaluate` on a `ScenarioDataset`,
#   aggregated per database with `pcm_lite.evaluation.metrics.aggregate`. A seconds-long classroom PCM does not beat CV;
#   a checkpoint from notebook 07 / `pcm-lite train` is what to evaluate here.
# - Used from `pcm_lite`: `scenarionet` (`resolve_databases` / `find_databases`: every database under a folder,
#   merged ones once), `features` (`choose_anchor`, `anchor_steps`, `target_selection`), `dataset`, `evaluate`,
#   `evaluation.motion`, `metrics`, `baselines`, `train`,
#   `viz`, `cli.inspect`. This is the last notebook: the course map in `notebooks/README.md` sends you back
#   to any part.
#
# ## Further reading
#
# - ScenarioNet documentation, "Operations" and the per-dataset pages (Waymo, nuScenes, nuPlan); Li et al.,
#   *ScenarioNet*, NeurIPS 2023 datasets track.
# - UniTraj (Feng et al., ECCV 2024): the cross-dataset protocol and metrics the paper follows.
# - The module docstrings of `pcm_lite.data.scenarionet`, `pcm_lite.data.canonical` and `pcm_lite.data.features`:
#   the converter variants this reader handles and the decisions it makes where the format leaves them open.
# - The paper's Section IV-A/IV-E: nuScenes, nuPlan (Pittsburgh) and WOMD, trained on one and tested on another.
