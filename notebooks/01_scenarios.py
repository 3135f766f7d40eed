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
# # 01 · Scenarios: the ScenarioNet format, cities side by side, agent-centric features
#
# Every number in this course starts as a file on disk: a *scenario* of about 8 s of recorded (or, here,
# simulated) traffic with its map. Real datasets (Waymo, nuScenes, nuPlan) are converted by ScenarioNet into one
# pickle format, and the course's four synthetic cities are written in exactly that format. This notebook opens
# the files, shows why they must be unpickled with care, turns every converter variant into one canonical form,
# puts the four cities side by side to see **what differs** (speeds, lane widths, curvature, clutter) and **what
# stays the same** (vehicle kinematics), and finally cuts the agent-centric samples that every model in the
# course is trained on.
#
# **Learning goals**
# - read a ScenarioNet database (`dataset_summary.pkl`, `dataset_mapping.pkl`, `sd_*.pkl`) and name the parts of
#   one scenario: `tracks`, `map_features`, `metadata`;
# - explain why a pickle from the internet must go through a restricted unpickler, and see one refused;
# - canonicalise converter variants (float `valid`, `(T, 1)` sizes, 2-D list polylines, int ids, a legacy top
#   level) into one `pcm_lite.data.scenario.Scenario`;
# - measure how the synthetic cities differ, and check that the bicycle kinematics of Eq. (1) hold in all of
#   them;
# - build an agent-centric sample: the frame at $t_H$, polyline splitting and resampling, masks, and the
#   `Batch` contract every later notebook uses.
#
# **Prerequisites**: notebook 00; NumPy arrays and a 2-D rotation matrix.
#
# **Paper**: Section III-A (problem statement: states $\mathbf{s} = (x, y, \theta, v)$, histories
# $\mathcal{D}_H$, map $M$), Eq. (1) (bicycle model), Section IV-A (datasets converted with ScenarioNet) of
# *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving* (arXiv 2602.13936,
# ICRA 2026).
#
# **Run time**: about 11 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs.

# %%
import copy
import io
import os
import pickle
import pickletools
import tempfile
from collections import Counter
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Markdown, display

from pcm_lite import paths
from pcm_lite.config import FeatureConfig
from pcm_lite.data import dataset, features, scenarionet, synthetic, viz
from pcm_lite.data.batch import AGENT_FEATURES, MAP_FEATURES, MAP_TYPES
from pcm_lite.experiments.tables import MANOEUVRE_BINS, heading_change_deg
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (nothing here is random except the fallback data generator)
FULL: bool = False  # True: city statistics over the train AND test splits (else the test splits only)
THREADS: int = 2  # torch CPU threads: the course's laptop has 2 cores

# %%
seed_everything(SEED)
set_threads(THREADS)
FIG_DIR = paths.generated_figures_dir()  # git-ignored; never a path relative to the working directory
SAMPLE = paths.sample_dir()
cities = sorted(p.name for p in SAMPLE.glob("*") if (p / "test" / scenarionet.SUMMARY_FILE).is_file())
if cities:  # the bundled sample: one train and one test database per city
    DB = {c: {s: SAMPLE / c / s for s in ("train", "test")} for c in cities}
else:  # no data/sample in this copy: generate 3 small test scenes per city into a temporary folder
    tmp = Path(tempfile.mkdtemp(prefix="pcm01-"))
    cities = sorted(synthetic.CITIES)
    DB = {c: {"test": tmp / c / "test"} for c in cities}
    for c in cities:
        synthetic.make_dataset(DB[c]["test"], c, n=3, seed=2, split="test")
    print(f"no bundled sample: generated 3 test scenes per city in {tmp} (run `pcm-lite make-data --sample`)")
SPLITS = [s for s in (("train", "test") if FULL else ("test",)) if all(s in DB[c] for c in cities)]
print(f"cities: {cities}; statistics over the {' + '.join(SPLITS)} split(s)")


def table(header, rows):
    # Show a list of rows as a markdown table below the cell.
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in row) + " |" for row in rows]
    display(Markdown("\n".join(lines)))


def describe(value):
    # One line for a value of a scenario dict: type, shape and dtype of arrays, size of containers.
    if isinstance(value, np.ndarray):
        return f"ndarray {value.shape} {value.dtype}"
    if isinstance(value, (dict, list, tuple, set)):
        return f"{type(value).__name__} of {len(value)}"
    return f"{type(value).__name__} `{value!r}`"[:70]


# %% [markdown]
# ## 1. A ScenarioNet database on disk
#
# A **database** is a folder. `dataset_summary.pkl` maps each scenario file name to that scenario's metadata;
# `dataset_mapping.pkl` maps each file name to the sub-folder that holds it (`''` = this folder; a *merged*
# database points into its sub-databases). The scenarios themselves are `sd_<dataset>_<version>_<id>.pkl`, one
# pickled `dict` each. `pcm_lite.data.scenarionet.read_dataset_summary` returns the same `(summary, files, mapping)`
# triple as MetaDrive's reader.

# %%
folder = DB[cities[0]]["test"]
on_disk = sorted(folder.iterdir())
print(f"{folder.relative_to(folder.parents[2])}: {len(on_disk)} files")
for p in on_disk[:4] + [Path("...")] + on_disk[-1:]:
    print(f"  {p.name:<48} {p.stat().st_size / 1e3:8.1f} kB" if p.name != "..." else "  ...")
summary, files, mapping = scenarionet.read_dataset_summary(folder)
print(f"\nsummary: {len(summary)} scenario files; mapping values: {dict(Counter(mapping.values()))}")
print("one summary entry (= that scenario's metadata) has keys:", sorted(summary[files[0]]))

# %%
assert all(scenarionet.is_scenario_file(f) for f in files), "every listed name should be sd_*.pkl"
assert set(files) == {p.name for p in on_disk if p.name.startswith("sd_")}, "summary and disk should agree"
assert set(mapping.values()) == {""}, "a plain (unmerged) database keeps its scenarios in the folder itself"

# %% [markdown]
# ## 2. One scenario: top level, tracks, map features, metadata
#
# Read with `read_scenario` (restricted unpickler, next section), a scenario is a plain dict of builtins and
# numpy arrays. Every per-step array has $T$ = `length` rows at $\Delta t$ = 0.1 s. Values at steps where
# `valid` is False are garbage, never NaN: always mask.

# %%
raw = scenarionet.read_scenario(folder, mapping, files[0])
table(["top-level key", "value"], [(f"`{k}`", describe(v)) for k, v in raw.items()])
sdc = raw["metadata"]["sdc_id"]
track = raw["tracks"][sdc]
table([f"`tracks['{sdc}']` (the SDC)", "value"],
      [("`type`", describe(track["type"]))]
      + [(f"`state/{k}`", describe(v)) for k, v in track["state"].items()])
lane_id = next(k for k, f in raw["map_features"].items() if f["type"] == "LANE_SURFACE_STREET")
table([f"`map_features['{lane_id}']` (a lane)", "value"],
      [(f"`{k}`", describe(v)) for k, v in raw["map_features"][lane_id].items()])
print("map feature types:", dict(Counter(f["type"] for f in raw["map_features"].values()).most_common()))
meta = raw["metadata"]
print({k: meta[k] for k in ("dataset", "city", "current_time_index", "track_length", "sdc_id")},
      f"| {len(meta['tracks_to_predict'])} tracks_to_predict | ts {describe(meta['ts'])}")

# %%
T = raw["length"]
for tid, tr in raw["tracks"].items():
    assert tr["state"]["position"].shape[0] == T, f"track {tid}: every per-step array has T = {T} rows"
assert meta["current_time_index"] == 20 and T == 81, "synthetic files: 20 past + current + 60 future steps"
assert set(meta["tracks_to_predict"]) <= set(raw["tracks"]), "tracks_to_predict names tracks of this file"


# %% [markdown]
# ## 3. Why a restricted unpickler
#
# `pickle.load` is a small virtual machine: its `GLOBAL`/`STACK_GLOBAL` opcodes import any function by name
# and `REDUCE` calls it. A file downloaded with a dataset can therefore run `os.system(...)` the moment it is
# loaded.
# ScenarioNet files only ever need numpy arrays, `defaultdict(int)` and sets, so the package's
# `pcm_lite.data.scenarionet.RestrictedUnpickler` (shown below) overrides `find_class` -- the one place where
# pickle turns a name into code -- to allow exactly those and refuse everything else, *before* anything runs:

# %%
show_source(scenarionet.RestrictedUnpickler)

# %%
class Exploit:  # what an attacker puts in a file: unpickling it calls os.system(<command>)
    def __reduce__(self):
        return (os.system, ("echo this shell command ran while unpickling",))


evil_bytes = pickle.dumps({"id": "innocent-looking", "tracks": {}, "payload": Exploit()}, protocol=4)
evil_path = Path(tempfile.mkdtemp(prefix="pcm01-")) / "sd_evil_v0_0.pkl"
evil_path.write_bytes(evil_bytes)
listing = io.StringIO()
pickletools.dis(evil_bytes, out=listing)
print("opcodes that would import and call it:")
shown = ("system", "REDUCE", "GLOBAL")
print("\n".join(ln for ln in listing.getvalue().splitlines() if any(w in ln for w in shown)))
refusal = None
try:  # never pickle.load(...) it: that would run the command
    scenarionet.safe_load(evil_path)
except scenarionet.UnsafePickleError as err:
    refusal = err
print(f"\nRestrictedUnpickler: {type(refusal).__name__}: {str(refusal)[:160]} ...")

# %%
assert refusal is not None, "the restricted unpickler must refuse a pickle that names os.system"
assert "system" in str(refusal) and str(evil_path) in str(refusal), "the error names the global and the file"
assert isinstance(scenarionet.safe_load(scenarionet.scenario_path(folder, mapping, files[0])), dict), (
    "a real scenario file loads fine under the same rules")
print("allowed globals:", sorted({f"{m}.{n}" for m, n in scenarionet.ALLOWED_GLOBALS}))


# %% [markdown]
# ## 4. Canonicalisation: many converter variants, one form
#
# Converters of different generations write the same information differently:
# nuScenes stores `valid` as float 0/1 and sizes as `(T, 1)`, some polylines are 2-D Python lists, the nuScenes
# ego has length and width swapped, and early MetaDrive exports have no `metadata` at all, int track keys, one
# `size` array and `CROSS_WALK`. `scenarionet.canonicalize` maps all of them onto the dataclasses of
# `pcm_lite.data.scenario` and counts every fix and skip in `metadata["pcm_lite_counts"]`:
#
# | `Track` field | shape | unit | | `MapFeature` field | shape | unit |
# | --- | --- | --- | --- | --- | --- | --- |
# | `position` | (T, 2) float64 | m | | `points` | (N, 2) float64 | m |
# | `heading` | (T,) | rad, CCW from +x | | `type` | str | ScenarioNet type |
# | `velocity` | (T, 2) | m/s | | `is_polygon` | bool | closed ring |
# | `valid` | (T,) bool | | | `entry_lanes`, `exit_lanes` | list[str] | lane ids |
# | `length`, `width` | (T,) | m | | | | |
#
# Below, the package's `canonicalize` (in `pcm_lite.data.canonical`). A per-step array may come as `(T,)` or
# `(T, 1)` (positions as `(T, >= 2)`); any other shape, a missing key or a non-finite value at a valid step raises
# `ScenarioFormatError` naming the file and the key path.

# %%
show_source(scenarionet.canonicalize)

# %%
def nuscenes_style(raw):
    # The scene as a nuScenes converter writes it: float valid, (T, 1) sizes, 2-D list polylines, ego swap.
    out = copy.deepcopy(raw)
    out["metadata"]["dataset"] = "nuscenes"
    for tid, tr in out["tracks"].items():
        st = tr["state"]
        st["valid"] = st["valid"].astype(np.float64)  # 0.0 / 1.0
        st["length"], st["width"] = st["length"][:, None].astype(float), st["width"][:, None].astype(float)
        if tid == out["metadata"]["sdc_id"]:  # every nuScenes converter swaps the ego's length and width
            st["length"], st["width"] = st["width"], st["length"]
    for f in out["map_features"].values():
        if "polyline" in f:
            f["polyline"] = f["polyline"][:, :2].tolist()  # (N, 2) list of lists, no z
    return out


def legacy_style(raw):
    # An early-2023 MetaDrive export: no metadata, int keys, one (T, 3) size, (T, 1) heading, CROSS_WALK.
    md_, keys = raw["metadata"], list(raw["tracks"])
    tracks = {}
    for tid, tr in raw["tracks"].items():
        st = tr["state"]
        size = np.stack([st["length"], st["width"], st["height"]], axis=1)  # (T, 3)
        tracks[int(tid)] = {"type": tr["type"], "state": {
            "position": st["position"], "heading": st["heading"][:, None], "velocity": st["velocity"],
            "valid": st["valid"][:, None], "size": size}}
    feats = {int(k): dict(f, type="CROSS_WALK" if f["type"] == "CROSSWALK" else f["type"])
             for k, f in raw["map_features"].items()}
    return {"id": raw["id"], "version": "old format", "ts": list(md_["ts"]),
            "sdc_track_index": int(keys[md_["sdc_track_index"]]), "tracks": tracks,
            "dynamic_map_states": [[{}]], "map_features": feats}


variants = {"modern (as written)": raw, "nuScenes-style": nuscenes_style(raw),
            "legacy MetaDrive": legacy_style(raw)}
canon = {name: scenarionet.canonicalize(r, source=name) for name, r in variants.items()}
sdc_raw = {name: (r["tracks"].get(sdc) or r["tracks"][int(sdc)]) for name, r in variants.items()}
table(["variant", "track keys", "`valid`", "`length`", "a polyline", "fixes / skips counted",
       "canonical `valid`, `length`, `points`"],
      [(name, type(next(iter(variants[name]["tracks"]))).__name__,
        describe(sdc_raw[name]["state"]["valid"]),
        describe(sdc_raw[name]["state"].get("length", sdc_raw[name]["state"].get("size"))),
        describe(next(f["polyline"] for f in variants[name]["map_features"].values() if "polyline" in f)),
        sc.metadata["pcm_lite_counts"] or "none",
        f"{describe(sc.tracks[sdc].valid)}, {describe(sc.tracks[sdc].length)}, "
        f"{describe(next(iter(sc.map_features.values())).points)}") for name, sc in canon.items()])

# %%
ref = canon["modern (as written)"]
for name, sc in canon.items():
    assert list(sc.tracks) == list(ref.tracks), f"{name}: track ids become the same strings"
    for tid, tr in sc.tracks.items():
        check_close(f"{name}: tracks/{tid}/position", tr.position, ref.tracks[tid].position)
        check_close(f"{name}: tracks/{tid}/length", tr.length, ref.tracks[tid].length)
        assert (tr.valid == ref.tracks[tid].valid).all(), f"{name}: tracks/{tid}/valid differs"
    assert set(sc.map_features) == set(ref.map_features), f"{name}: map feature ids differ"
    check_close(f"{name}: map points", np.concatenate([f.points for f in sc.map_features.values()]),
                np.concatenate([f.points for f in ref.map_features.values()]))
assert canon["nuScenes-style"].metadata["pcm_lite_counts"], "the swapped ego size is fixed and counted"
print("three variants -> one canonical Scenario")


# %% [markdown]
# ## 5. The four cities side by side
#
# The zero-shot experiment trains in some cities and tests in the others, so the cities must differ the way real
# ones do (lane width, road alignment, speeds, traffic, the layout of "unimportant" polylines such as parking
# lines and driveways) while sharing what a good model should rely on. One test scene per city, the SDC in red,
# the `tracks_to_predict` in orange (solid: past, dashed: future):

# %%
def load_city(city):
    # Every scenario of the city's SPLITS as (raw dict, canonical Scenario).
    out = []
    for split in SPLITS:
        db = DB[city][split]
        _, names, mp = scenarionet.read_dataset_summary(db)
        for name in names:
            r = scenarionet.read_scenario(db, mp, name)
            out.append((r, scenarionet.canonicalize(r, source=str(db / name))))
    return out


data = {c: load_city(c) for c in cities}
fig, axes = plt.subplots(1, len(cities), figsize=(4.6 * len(cities), 4.8), squeeze=False)
for i, (ax, c) in enumerate(zip(axes[0], cities)):
    sc = data[c][0][1]
    viz.plot_scenario(sc, ax=ax, radius=55, legend=(i == 0), title=f"{c}: {sc.id}")
fig.tight_layout()
fig.savefig(FIG_DIR / "01_cities.png", dpi=90)
plt.show()

# %% [markdown]
# Now measure each city from the files alone (the generator's presets are shown only for comparison):
#
# * **lane width**: the lanes' `width` field (left + right half-widths), road lanes only;
# * **speed**: $|\mathbf{v}|$ of vehicles at valid steps; the **posted limits** are the lanes' `speed_limit_kmh`
#   (side streets - main streets);
# * **curvature** of road lanes: total turning angle / total length, $\bar\kappa = \sum |\Delta\psi| / \sum
#   \Delta s$ (1/km; 0 = straight streets);
# * **clutter**: polylines of the "unimportant" kinds per scene: parking and bike-lane lines
#   (`ROAD_LINE_SOLID_SINGLE_WHITE`), bike lanes, `DRIVEWAY` polygons;
# * **density**: vehicles valid at $t_H$ per km of road lane.

# %%
CLUTTER = ("ROAD_LINE_SOLID_SINGLE_WHITE", "LANE_BIKE_LANE", "DRIVEWAY")


def road_lanes(r):
    # Road lanes of a raw scenario (junction connectors have interpolating=True): (N, 2) points, widths.
    for f in r["map_features"].values():
        if f["type"] == "LANE_SURFACE_STREET" and not f.get("interpolating", False):
            yield np.asarray(f["polyline"], float)[:, :2], np.asarray(f["width"], float).sum(axis=1)


def city_stats(city):
    widths, limits, speeds, turn, length, clutter, density, targets = [], [], [], 0.0, 0.0, [], [], []
    for r, sc in data[city]:
        lane_km = 0.0
        for pts, w in road_lanes(r):
            seg = np.diff(pts, axis=0)  # (N-1, 2)
            ds = np.hypot(seg[:, 0], seg[:, 1])
            psi = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))  # direction of each segment
            turn, length = turn + np.abs(np.diff(psi)).sum(), length + ds.sum()
            lane_km += ds.sum() / 1e3
            widths.append(w.mean())
        limits += [f["speed_limit_kmh"] for f in r["map_features"].values()
                   if f["type"] == "LANE_SURFACE_STREET" and "speed_limit_kmh" in f]
        vehicles = [tr for tr in sc.tracks.values() if tr.type == "VEHICLE"]
        speeds += [np.hypot(tr.velocity[tr.valid, 0], tr.velocity[tr.valid, 1]) * 3.6 for tr in vehicles]
        clutter.append(sum(f.type in CLUTTER for f in sc.map_features.values()))
        density.append(sum(tr.valid[sc.current_time_index] for tr in vehicles) / lane_km)
        targets.append(len(sc.tracks_to_predict))
    speeds = np.concatenate(speeds)
    return dict(scenes=len(data[city]), lane_width=np.mean(widths), limit=max(limits), side=min(limits),
                speeds=speeds, speed=speeds.mean(), speed90=np.percentile(speeds, 90),
                kappa=1e3 * turn / length,
                clutter=np.mean(clutter), density=np.mean(density), targets=np.mean(targets))


stats = {c: city_stats(c) for c in cities}
table(["city", "scenes", "lane width (m) [preset]", "posted limits (km/h)", "speed mean / p90 (km/h)",
       "lane curvature (1/km)", "clutter polylines / scene", "vehicles / km of lane", "targets / scene"],
      [(c, s["scenes"], f"{s['lane_width']:.2f} [{synthetic.CITIES[c].lane_width}]",
        f"{s['side']:.0f}-{s['limit']:.0f}",
        f"{s['speed']:.0f} / {s['speed90']:.0f}", f"{s['kappa']:.1f}", f"{s['clutter']:.1f}",
        f"{s['density']:.1f}", f"{s['targets']:.1f}") for c, s in stats.items()])

# %%
for c, s in stats.items():
    assert abs(s["lane_width"] - synthetic.CITIES[c].lane_width) < 0.3, f"{c}: lane width far from preset"
    assert 0 < s["speed"] < s["speed90"] < 1.3 * s["limit"] + 10, f"{c}: speeds should sit below the limit"
lw = [s["lane_width"] for s in stats.values()]
assert max(lw) - min(lw) > 0.5, "the cities should differ in lane width by more than half a metre"

# %% tags=["hide-input"]
def extreme(key, pick):  # (city, value) with the smallest (min) or largest (max) statistic
    city = pick(stats, key=lambda c: stats[c][key])
    return f"`{city}`", stats[city][key]


preset_gap = max(abs(s["lane_width"] - synthetic.CITIES[c].lane_width) for c, s in stats.items())
display(Markdown("""
**What you should see** ({} split(s)): {} has the narrowest lanes ({:.2f} m); {} the lowest speeds (mean {:.0f}
km/h), {} the highest ({:.0f} km/h); {} the curviest lanes ({:.1f} /km), {} the straightest ({:.1f} /km); {}
the most clutter ({:.0f} polylines per scene), {} the least ({:.0f}). The largest gap between a measured lane
width and the generator's preset is {:.3f} m: the files carry what the cities were built with.
""".format(" + ".join(SPLITS), *extreme("lane_width", min), *extreme("speed", min), *extreme("speed", max),
           *extreme("kappa", max), *extreme("kappa", min), *extreme("clutter", max), *extreme("clutter", min),
           preset_gap)))

# %% [markdown]
# **Predict, then run.** Models are scored on the *future* of each target: 6 s from $t_H$. In which city does
# the largest share of those futures turn by more than 45°: `gridtown`, a grid of 90° junctions, or one of the
# cities with curvy lanes? The next cell measures the heading change between $t_H$ and the end of every target's
# future (`pcm_lite.experiments.tables.heading_change_deg`; `pcm-lite reproduce` reports errors in the same bins).

# %% [markdown] tags=["instructor"]
# **Answer.** `riverside`, and by far, though many students pick `gridtown`. A 90° turn needs a junction within
# reach in 6 s *and* a driver who turns there; most gridtown targets drive straight along an avenue. Riverside's
# arterial winds, so a car that merely follows its lane turns by tens of degrees in 6 s, and its T-junctions add
# turns on top. Lane curvature (the table above) predicts the share better than junction geometry. For the
# zero-shot protocol this matters: a model trained on `gridtown` alone rarely sees a curving future, so testing
# it on `riverside` asks it to extrapolate.

# %%
turn_rows = []
for c in cities:
    ds_c = dataset.ScenarioDataset([DB[c][s] for s in SPLITS], FeatureConfig(), verbose=False)
    fut = np.stack([ds_c[i]["target"] for i in range(len(ds_c))])  # (N, 60, 2) in each target's frame
    fut_mask = np.stack([ds_c[i]["target_mask"] for i in range(len(ds_c))])  # (N, 60)
    dh = heading_change_deg(fut, fut_mask)  # (N,) degrees
    turn_rows.append((c, len(ds_c), *(f"{np.mean((dh >= lo) & (dh < hi)):.0%}" for _, lo, hi in MANOEUVRE_BINS)))
table(["city", "targets", *(label for label, _, _ in MANOEUVRE_BINS)], turn_rows)

# %% [markdown]
# ## 6. What differs and what stays the same
#
# **Differs: speed.** The speed distributions are far apart (dashed: each city's main-street limit; the peak
# at 0 is traffic waiting at junctions):

# %% tags=["hide-input"]
fig, ax = plt.subplots(figsize=(9, 3.6))
bins = np.linspace(0, 90, 46)
for i, (c, s) in enumerate(stats.items()):
    ax.hist(s["speeds"], bins=bins, density=True, histtype="step", lw=2, color=f"C{i}", label=c)
    ax.axvline(s["limit"], color=f"C{i}", ls="--", lw=1)
ax.set_xlabel("vehicle speed |v| (km/h)")
ax.set_ylabel("density")
ax.legend()
ax.set_title("speed distributions per city (dashed: main-street limit)")
fig.savefig(FIG_DIR / "01_speeds.png", dpi=90)
plt.show()


# %% [markdown]
# **Stays the same: kinematics.** The paper models a vehicle with the kinematic bicycle model, Eq. (1):
#
# $$\dot x = v\cos\theta,\quad \dot y = v\sin\theta,\quad \dot\theta = \frac{v\tan\delta}{L},\quad \dot v = a,$$
#
# with $(x, y)$ the position of the (rear) wheel centre, $\delta$ the steering angle and $L$ the wheelbase. The
# files record neither $\delta$ nor $L$, but the first two rows say that the wheel centre moves along its
# heading, so its path has curvature $\kappa = \tan\delta / L$. That gives a check from data alone: the
# **yaw rate measured from the heading**, $\dot\theta$, must equal **$v\kappa$ measured from the positions**.
# The files store the box centre; we move it back to the rear axle by $0.3 \times$ length (a wheelbase of about
# $0.6 \times$ length), then compare over $\pm 0.5$ s windows of vehicles faster than 3 m/s. The implied
# steering angle is $\delta = \arctan(L\kappa)$.
#
# | symbol | code | shape | unit |
# | --- | --- | --- | --- |
# | $\dot\theta$ (from `heading`) | `yaw` | (n,) | rad/s |
# | $v\kappa$ (from `position`) | `v_kappa` | (n,) | rad/s |
# | $\delta = \arctan(L\kappa)$ | `delta` | (n,) | rad |

# %%
def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def yaw_rate_pairs(sc, k=5, v_min=3.0):
    # (yaw, v_kappa, delta) for vehicles at steps whose +-k window is valid and whose speed exceeds v_min.
    rows = []
    for tr in sc.tracks.values():
        if tr.type != "VEHICLE":
            continue
        u = np.stack([np.cos(tr.heading), np.sin(tr.heading)], axis=-1)  # (T, 2) unit heading
        rear = tr.position - 0.3 * tr.length[:, None] * u  # (T, 2) rear-axle centre
        full = np.convolve(tr.valid, np.ones(2 * k + 1), mode="valid") == 2 * k + 1
        i = np.arange(k, sc.length - k)[full]
        after, before = rear[i + k] - rear[i], rear[i] - rear[i - k]  # (n, 2) chords of 0.5 s
        ds = 0.5 * (np.hypot(*after.T) + np.hypot(*before.T))  # (n,) metres in 0.5 s
        keep = ds / (k * sc.dt) > v_min
        i, after, before, ds = i[keep], after[keep], before[keep], ds[keep]
        kappa = wrap(np.arctan2(after[:, 1], after[:, 0]) - np.arctan2(before[:, 1], before[:, 0])) / ds
        v = ds / (k * sc.dt)
        yaw = wrap(tr.heading[i + k] - tr.heading[i - k]) / (2 * k * sc.dt)
        rows.append(np.stack([yaw, v * kappa, np.arctan(0.6 * tr.length[i] * kappa)], axis=-1))
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def principal_slope(x, y):
    # Slope of the principal axis through the origin: treats the noise in x and y alike (total least squares).
    w, V = np.linalg.eigh(np.array([[x @ x, x @ y], [x @ y, y @ y]]))
    return V[1, 1] / V[0, 1]


kin = {c: np.concatenate([yaw_rate_pairs(sc) for _, sc in data[c]]) for c in cities}
fig, axes = plt.subplots(1, len(cities), figsize=(3.6 * len(cities), 3.5), sharex=True, sharey=True,
                         squeeze=False)
rows = []
for ax, (c, a) in zip(axes[0], kin.items()):
    yaw, v_kappa, delta = a.T
    slope = principal_slope(v_kappa, yaw)
    rows.append((c, len(a), f"{slope:.2f}", f"{np.corrcoef(v_kappa, yaw)[0, 1]:.3f}",
                 f"{np.degrees(np.percentile(np.abs(delta), 99)):.0f}"))
    ax.plot(v_kappa, yaw, ".", ms=1.5, alpha=0.3)
    ax.plot([-0.8, 0.8], [-0.8, 0.8], "k--", lw=1, label="yaw = v kappa")
    ax.set_title(f"{c}: slope {slope:.2f}", fontsize=10)
    ax.set_xlabel("v kappa from positions (rad/s)")
axes[0, 0].set_ylabel("yaw rate from heading (rad/s)")
axes[0, 0].legend(loc="upper left", fontsize=8)
axes[0, 0].set_xlim(-0.8, 0.8)
axes[0, 0].set_ylim(-0.8, 0.8)
fig.tight_layout()
fig.savefig(FIG_DIR / "01_kinematics.png", dpi=90)
plt.show()
table(["city", "windows", "slope of yaw vs v kappa", "correlation", "implied steering, 99th pct (deg)"], rows)

# %%
slopes = {c: float(slope) for c, _, slope, _, _ in rows}
for c, _, slope, corr, _ in rows:
    assert 0.85 < float(slope) < 1.1, f"{c}: yaw rate and v*kappa should agree (slope {slope})"
    assert float(corr) > 0.85, f"{c}: yaw rate and v*kappa should be strongly correlated ({corr})"
speed_means = [s["speed"] for s in stats.values()]
print(f"mean speed differs by x{max(speed_means) / min(speed_means):.1f} between cities; "
      f"the kinematic slope stays within {min(slopes.values()):.2f}-{max(slopes.values()):.2f}")


# %% [markdown]
# The slope is close to 1 in every city although the mean speeds differ by the factor printed above: the
# *physics* transfers, the speed distribution does not. That is the bet PCM makes: kinematics goes into the decoder's
# queries (notebooks 02, 05); the city-specific parts of the map embedding are pushed out by the intervention
# (notebook 04). The remaining gap from 1 comes from heading noise and the guessed rear-axle offset.

# %% [markdown]
# ## 7. Agent-centric features: the frame at $t_H$
#
# A model sees one **sample** per predicted agent (the *target*): everything is expressed in the target's own
# frame at the anchor step $t_H$ (the file's `current_time_index`, 20 here): origin at its position
# $\mathbf{p}_0$, $+x$ along its heading $\theta_0$,
#
# $$\mathbf{p}_{\text{local}} = R(-\theta_0)\,(\mathbf{p}_{\text{world}} - \mathbf{p}_0), \qquad
# R(\alpha) = \begin{bmatrix}\cos\alpha & -\sin\alpha\\ \sin\alpha & \cos\alpha\end{bmatrix},$$
#
# and back with $\mathbf{p}_{\text{world}} = R(\theta_0)\,\mathbf{p}_{\text{local}} + \mathbf{p}_0$. A scene
# from any city, at any place and orientation, then looks alike to the model: the target at the origin, driving
# along $+x$ at speed $v$, $\mathbf{s}(t_H) = (0, 0, 0, v)$.
#
# | paper | `pcm_lite` | shape (one sample) | unit |
# | --- | --- | --- | --- |
# | $X_i = [\mathbf{s}_i(t_0) .. \mathbf{s}_i(t_H)]$, target 1st | `sample["agents"]` | (A, 21, F_A) | m, m/s |
# | map polylines $M$ | `sample["map"]` | (P, L, F_M) | m |
# | $\mathbf{s}(t_H)$ | `sample["state0"]` | (4,) | m, m, rad, m/s |
# | $\hat Y$ (future positions $t_{H+1} .. t_{H+60}$) | `sample["target"]` | (60, 2) | m |
# | valid steps / points | `agents_mask`, `map_mask`, `target_mask` | (A, 21), (P, L), (60,) | bool |
#
# The way back is the package's `pcm_lite.data.features.to_world`:

# %%
show_source(features.to_world)

# %%
cfg = FeatureConfig()  # the lite sizes: A = 16 agents, P = 64 polylines of L = 10 points within 80 m
sc0 = data[cities[0]][0][1]
targets = features.candidate_targets(sc0, cfg)
others = [t for t in targets if t[0] != sc0.sdc_id] or targets  # (not the SDC, which plot_scenario draws red)
tid, anchor = max(others, key=lambda t: np.abs(np.diff(sc0.tracks[t[0]].heading[t[1]:])).sum())  # turning
sample = features.featurize(sc0, tid, anchor, cfg)
print(f"{sc0.id}: {len(targets)} targets; showing track {tid} at t_H = {anchor};",
      {k: v.shape for k, v in sample.items() if k != "meta"})

fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5.5))
viz.plot_scenario(sc0, ax=a1, t=anchor, targets=[tid], radius=45, legend=False,
                  title="world frame (as in the file)")
a2.set_title("the sample: target's frame at t_H")
for p, m in zip(sample["map"], sample["map_mask"]):  # polylines (P, L, F_M): x, y in channels 0, 1
    if m.any():
        a2.plot(p[m, 0], p[m, 1], color="0.7", lw=0.8)
for a, (hist, m) in enumerate(zip(sample["agents"], sample["agents_mask"])):  # (A, 21, F_A)
    if m.any():
        a2.plot(hist[m, 0], hist[m, 1], color="tab:orange" if a == 0 else "tab:blue", lw=2 if a == 0 else 1)
tm = sample["target_mask"]
a2.plot(*sample["target"][tm].T, "--", color="tab:orange", lw=2, label="future (6 s)")
a2.arrow(0, 0, 6, 0, width=0.6, color="tab:red", zorder=5, label="heading at t_H = +x")
a2.set_xlim(-45, 45)
a2.set_ylim(-45, 45)
a2.set_aspect("equal")
a2.set_xlabel("x local [m]")
a2.legend(loc="upper right", fontsize=8)
fig.tight_layout()
fig.savefig(FIG_DIR / "01_frame.png", dpi=90)
plt.show()

# %%
tr = sc0.tracks[tid]
future_world = tr.position[anchor + 1: anchor + 61]  # (60, 2)
check_close("to_world(target) = the file's future positions",
            features.to_world(sample["target"], sample["meta"])[tm], future_world[tm], atol=1e-3)
check_close("the target sits at the origin at t_H", sample["agents"][0, -1, :2], np.zeros(2), atol=1e-5)
ch = {n: i for i, n in enumerate(AGENT_FEATURES)}
check_close("and heads along +x (sin, cos)", sample["agents"][0, -1, [ch["sin_theta"], ch["cos_theta"]]],
            [0, 1], atol=1e-5)
check_close("state0 = (0, 0, 0, v)", sample["state0"][:3], np.zeros(3))
print(f"v = {sample['state0'][3]:.2f} m/s; world heading of +x: theta0 = {sample['meta']['theta']:.3f} rad")


# %% [markdown]
# ## 8. Polylines: splitting and resampling
#
# Map features have any number of points at any spacing (2 m here; Waymo ~0.5 m; a crosswalk has 5). The
# encoder needs a fixed `L` points per polyline, and a 300 m road edge should not be one token. So each feature
# is **split** into $\lceil \text{length} / 20\,\text{m} \rceil$ pieces of equal arc length and each piece is
# **resampled** to `L` points equally spaced by arc length (endpoints kept). All polylines of a scenario go
# through one vectorised call, the package's `pcm_lite.data.features.resample_polylines` shown below:

# %%
show_source(features.resample_polylines)

# %%
def arc_length(pts):
    return float(np.hypot(*np.diff(pts, axis=0).T).sum())


def turning(pts):
    seg = np.diff(pts, axis=0)
    return float(np.abs(np.diff(np.unwrap(np.arctan2(seg[:, 1], seg[:, 0])))).sum())


# a curvy feature of 60-150 m from the first scene of each city: the one that turns most
candidates = [f for c in cities for f in data[c][0][1].map_features.values()
              if 60 < arc_length(f.points) < 150]
curvy = max(candidates, key=lambda f: turning(f.points))
pieces, owner, pvalid = features.resample_polylines([curvy.points], cfg.polyline_max_length,
                                                    cfg.polyline_points)  # (K, L, 2), (K,), (K, L)
print(f"{curvy.type} {curvy.id}: {len(curvy.points)} points, {arc_length(curvy.points):.0f} m, turning "
      f"{np.degrees(turning(curvy.points)):.0f} deg -> {len(pieces)} pieces x {cfg.polyline_points} points")
fig, ax = plt.subplots(figsize=(7, 5))
ax.plot(*curvy.points.T, "k.", ms=3, label=f"file: {len(curvy.points)} points")
for j, p in enumerate(pieces):
    ax.plot(*p.T, "o-", ms=4, lw=1, color=f"C{j % 10}")
ax.set_aspect("equal")
ax.legend(loc="best", fontsize=8)
ax.set_title(f"{len(pieces)} pieces of <= {cfg.polyline_max_length:.0f} m, {cfg.polyline_points} points each")
fig.savefig(FIG_DIR / "01_polylines.png", dpi=90)
plt.show()

# %%
gaps = np.hypot(*np.diff(pieces, axis=1).transpose(2, 0, 1))  # (K, L-1) spacing inside each piece
assert (gaps.sum(axis=1) <= cfg.polyline_max_length + 1e-6).all(), "no piece may be longer than max_length"
assert gaps.std(axis=1).max() < 0.15 * gaps.mean(), "points are (nearly) equally spaced along each piece"
check_close("the first point is kept", pieces[0, 0], curvy.points[0])
check_close("the last point is kept", pieces[-1, -1], curvy.points[-1])
check_close("pieces join up", pieces[1:, 0], pieces[:-1, -1], atol=1e-9)

# %% [markdown]
# ## 9. Masks
#
# A sample has fixed shapes, so missing things are **padded with zeros and masked**: neighbours that do not
# exist or are not observed at a step (`agents_mask`, $A \times 21$) and polylines beyond the nearest ones
# within 80 m, or points of a degenerate polyline such as a one-point stop sign (`map_mask`, $P \times L$).
# The encoder's attention ignores masked entries (notebook 03); the loss and the metrics ignore masked future
# steps (`target_mask`).

# %%
# among every sample of the first scene of each city, show the one with the most padding
pool = [s for c in cities for s in features.featurize_scenario(data[c][0][1], cfg)[0]]


def partial(mask):  # rows (agents / polylines) that are valid only in part
    return int((mask.any(1) & ~mask.all(1)).sum())


masked = max(pool, key=lambda s: (partial(s["agents_mask"]) > 0, partial(s["map_mask"]) > 0,
                                  partial(s["agents_mask"]) + partial(s["map_mask"])))
print(f"{masked['meta']['scenario_id']}, track {masked['meta']['track_id']}: "
      f"{partial(masked['agents_mask'])} agents observed part of the time; "
      f"{partial(masked['map_mask'])} polylines with a single valid point (stop signs); "
      f"{(~masked['map_mask'].any(1)).sum()} of {cfg.max_polylines} polyline slots empty")
fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [21, 16]})
a1.imshow(masked["agents_mask"], aspect="auto", cmap="Greens", vmin=0, vmax=1, interpolation="nearest")
a1.set_xlabel("history step (0 = t_H - 2 s, 20 = t_H)")
a1.set_ylabel("agent (0 = target)")
a1.set_title(f"agents_mask {masked['agents_mask'].shape}: {masked['agents_mask'].any(1).sum()} agents")
a2.imshow(masked["map_mask"].T, aspect="auto", cmap="Blues", vmin=0, vmax=1, interpolation="nearest")
a2.set_xlabel("polyline (nearest first)")
a2.set_ylabel("point")
a2.set_title(f"map_mask (transposed) {masked['map_mask'].shape}: {masked['map_mask'].any(1).sum()} polylines")
fig.tight_layout()
plt.show()

# %%
for s in pool:
    assert not s["agents"][~s["agents_mask"]].any(), "agent features are zero wherever the mask is False"
    assert not s["map"][~s["map_mask"]].any(), "map features are zero wherever the mask is False"
    assert s["agents_mask"][0, -1], "the target is always valid at t_H"

# %% [markdown]
# ## 10. The `Batch` contract
#
# `pcm_lite.data.dataset.ScenarioDataset` does all of the above for every target of one or more databases (with a
# cache, and a report of everything it skipped), and `collate` stacks samples into a `pcm_lite.data.batch.Batch`.
# Every model, loss, metric and baseline in the course consumes exactly these fields:

# %%
ds = dataset.ScenarioDataset(DB[cities[0]]["test"], cfg, verbose=False)
print(ds.report())
batch = dataset.collate([ds[i] for i in range(min(8, len(ds)))])
meaning = {
    "agents": "histories of the target (0) and its nearest neighbours, channels AGENT_FEATURES",
    "agents_mask": "valid history steps", "map": "nearest polyline pieces, channels MAP_FEATURES",
    "map_mask": "valid map points", "state0": "s(t_H) = (0, 0, 0, v) in the target's frame",
    "target": "future positions t_H+1 .. t_H+60 (target frame)", "target_mask": "valid future steps",
}
table(["field", "shape", "dtype", "meaning"],
      [(f"`{k}`", tuple(getattr(batch, k).shape), str(getattr(batch, k).dtype).replace("torch.", ""), v)
       for k, v in meaning.items()]
      + [("`meta`", f"list of {len(batch.meta)}", "dict", ", ".join(batch.meta[0]))])
print("AGENT_FEATURES:", dict(enumerate(AGENT_FEATURES)))
print("MAP_FEATURES:  ", dict(enumerate(MAP_FEATURES)))

# %%
B = len(batch)
for k, (shape, _) in dataset.field_shapes(cfg).items():
    assert tuple(getattr(batch, k).shape) == (B, *shape), f"Batch.{k} should have shape {(B, *shape)}"
assert batch.agents_mask.dtype == torch.bool and batch.map_mask.dtype == torch.bool, "masks are bool tensors"
assert len(MAP_FEATURES) == 4 + len(MAP_TYPES), "map channels: x, y, direction, type one-hot"


# %% [markdown]
# ## 11. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- into the agent frame.** Write `to_agent_frame(points, origin, theta)` that maps world points
# `points` (N, 2) into the frame of an agent at `origin` (2,) with heading `theta` (rad):
# $\mathbf{p}_{\text{local}} = R(-\theta)(\mathbf{p} - \mathbf{p}_0)$. The check compares it with the
# target's history in `sample["agents"]` (channels x, y) and with `features.to_world`.

# %% tags=["solution"]
def to_agent_frame(points, origin, theta):
    # World points (N, 2) -> the frame of an agent at origin (2,) heading theta: R(-theta) (p - origin).
    ### BEGIN SOLUTION
    c, s = np.cos(theta), np.sin(theta)
    d = np.asarray(points, dtype=float) - np.asarray(origin, dtype=float)  # (N, 2)
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=-1)
    ### END SOLUTION


# %% tags=["check"]
m0 = sample["agents_mask"][0]
hist_world = sc0.tracks[tid].position[anchor - 20: anchor + 1]  # (21, 2) the target's history in the world
with forbid(features.to_world, features.featurize):  # yours must not call the package's
    got = to_agent_frame(hist_world, sample["meta"]["origin"], sample["meta"]["theta"])
    mine = to_agent_frame(np.array([[3.0, -4.0], [100.0, 20.0]]), [1.0, 2.0], 0.7)
assert np.shape(got) == (21, 2), f"to_agent_frame should return (N, 2), got {np.shape(got)}"
check_close("your history vs sample['agents'][0, :, :2]", got[m0], sample["agents"][0, m0, :2], atol=1e-3)
pts = np.array([[3.0, -4.0], [100.0, 20.0]])
back = features.to_world(mine, {"origin": [1.0, 2.0], "theta": 0.7})
check_close("to_world undoes it", back, pts)
ahead = to_agent_frame([[0.0, 5.0]], [0.0, 0.0], np.pi / 2)  # heading north, a point 5 m north
check_close("a point straight ahead lands on +x", ahead, [[5.0, 0.0]], atol=1e-9)
print("to_agent_frame OK")


# %% [markdown]
# **Exercise 2 -- resample a polyline.** Write `resample_polyline(points, L)` that returns `L` points (L, 2)
# equally spaced by **arc length** along `points` (N, 2), the first and last points included (no splitting).
# Hint: cumulative segment lengths with `np.cumsum`, then `np.interp` for x and y. The check compares it with
# `features.resample_polylines([points], max_length=inf, num_points=L)`.

# %% tags=["solution"]
def resample_polyline(points, L):
    # L points equally spaced by arc length along points (N, 2), endpoints kept.
    ### BEGIN SOLUTION
    p = np.asarray(points, dtype=float)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])  # (N,) arc length
    u = np.linspace(0.0, s[-1], L)
    return np.stack([np.interp(u, s, p[:, 0]), np.interp(u, s, p[:, 1])], axis=-1)
    ### END SOLUTION


# %% tags=["check"]
l_shape = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 1.0], [10.0, 5.0]])  # 10 m east, then 5 m north
for pts, L in ((l_shape, 7), (curvy.points, 10), (sc0.map_features[lane_id].points, 20)):
    want = features.resample_polylines([pts], max_length=np.inf, num_points=L)[0][0]
    with forbid(features.resample_polylines):  # yours must not call the package's
        got = resample_polyline(pts, L)
    assert np.shape(got) == (L, 2), f"resample_polyline should return ({L}, 2), got {np.shape(got)}"
    check_close(f"resampled polyline of {len(pts)} points to L = {L}", got, want, atol=1e-6)
print("resample_polyline OK")

# %% [markdown]
# ## Summary
#
# - A ScenarioNet **database** is a folder with `dataset_summary.pkl`, `dataset_mapping.pkl` and one
#   `sd_*.pkl` per scenario: a dict with `tracks` (per-step `position`, `heading`, `velocity`, `valid`, sizes),
#   `map_features` (polylines and polygons by type) and `metadata` (`current_time_index`, `sdc_id`,
#   `tracks_to_predict`, ...). Read it only through a **restricted unpickler**: the malicious pickle above was
#   refused before it could run.
# - `scenarionet.canonicalize` turns every converter variant into one `Scenario`, counting each fix and skip.
# - The four cities differ in lane width, posted and driven speed, curvature, clutter and density, yet the
#   bicycle relation $\dot\theta = v\tan\delta / L = v\kappa$ holds with a slope near 1 in all of them.
# - A sample is cut in the target's frame at $t_H$; polylines are split to $\le$ 20 m and resampled to `L`
#   points; masks mark what is padding; `collate` gives the `Batch` every later notebook consumes.
# - In `pcm_lite` now: `scenarionet` (reading, writing, the unpickler), `canonical` + `scenario`, `synthetic`
#   (the cities), `features`, `dataset`, `batch`, `viz.plot_scenario`. Notebook 02 integrates the bicycle model;
#   notebook 10 runs this pipeline on your own ScenarioNet data.
#
# ## Further reading
#
# - The module docstring of `pcm_lite.data.canonical`: every converter variant it handles and the decisions the
#   format leaves open.
# - ScenarioNet (Li et al., NeurIPS 2023 datasets track) and MetaDrive's `ScenarioDescription`.
# - Python's `pickle` documentation, section "Restricting Globals".
# - The kinematic bicycle model: Rajamani, *Vehicle Dynamics and Control*, ch. 2; Kong et al., "Kinematic and
#   dynamic vehicle models for autonomous driving control design" (IV 2015).
# - UniTraj (Feng et al., ECCV 2024) for the agent-centric preprocessing used across datasets.
