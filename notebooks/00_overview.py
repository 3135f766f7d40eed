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
# # 00 · Overview: zero-shot trajectory prediction with PCM
#
# A self-driving car must guess where the cars around it will be in the next six seconds. Models trained on the
# streets of one city often fail in the next: lanes are narrower, roads bend differently, traffic is denser.
# This course rebuilds, at laptop scale, the **Physics-guided Causal Model (PCM)**, which predicts better in
# cities it has never seen by relying on two things that do not change from city to city: **vehicle kinematics**
# and **domain-invariant scene features**. This notebook shows the problem, the paper's idea and the map of the
# course, and checks that your machine is ready.
#
# **Learning goals**
# - state the trajectory-prediction problem (inputs, outputs, horizon, modes) and what *zero-shot* adds;
# - name PCM's two components and where the physics and the causal intervention enter;
# - find your way through the course: which notebook teaches which part of the paper and which `pcm_lite`
#   module;
# - check your environment (Python, torch, torchdiffeq, threads, data).
#
# **Prerequisites**: Python and NumPy; a first look at PyTorch helps. No driving or causality background needed.
#
# **Paper**: Sections I (Introduction, Fig. 1), III-A (Problem statement) and III-B (Overall architecture, Fig.
# 2) of *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*
# (arXiv 2602.13936, ICRA 2026).
#
# **Run time**: about 7 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs.

# %%
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Image, display

import pcm_lite
from pcm_lite import paths
from pcm_lite.course import environment_report
from pcm_lite.data import scenarionet
from pcm_lite.data.scenario import MapFeature, Scenario, Track
from pcm_lite.evaluation.metrics import compute_metrics
from pcm_lite.utils import check_close, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED: int = 0  # random seed (toy scene jitter, the intervention demo)
FULL: bool = False  # no paper-scale variant of this notebook; kept so every notebook takes the same flags
THREADS: int = 2  # torch CPU threads: the course's laptop has 2 cores
N_CITIES: int = 2  # cities drawn side by side in the problem figure (1 to 3)

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
FIG_DIR = paths.generated_figures_dir()  # git-ignored; never a path relative to the working directory
print(f"pcm_lite {pcm_lite.__version__} from {paths.repo_root()}; torch threads = {n_threads}")


# %% [markdown]
# ## 1. The problem: predict the next 6 s, in a city the model has never seen
#
# **Idea.** A scene holds $n$ agents and a map. We observe each agent for 2 s and predict the future of one
# target agent $e$ for 6 s. The future is uncertain (turn or go straight?), so a model outputs $m = 6$ candidate
# trajectories with probabilities. *Zero-shot* means: train on scenes of one city (or dataset), test on another
# one without any fine-tuning.
#
# **Equation** (Section III-A). The state of agent $i$ at step $t_j$ (10 Hz) is $\mathbf{s}_i(t_j) = [x_i, y_i,
# \theta_i, v_i]^\top$; the history is $\mathcal{D}_H = \{X_1, \dots, X_n\}$ with $X_i = [\mathbf{s}_i(t_0),
# \dots, \mathbf{s}_i(t_H)]^\top$; given the map $M$ the model predicts $Y_e = [\mathbf{s}_e(t_{H+1}), \dots,
# \mathbf{s}_e(t_{H+T})]^\top$.
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $X$ (histories, 21 steps $t_0..t_H$) | `Batch.agents` | (B, A, 21, F_A) | m, m/s, rad |
# | $M$ (map polylines) | `Batch.map` | (B, P, L, F_M) | m |
# | $\mathbf{s}(t_H) = (x, y, \theta, v)$ | `Batch.state0` | (B, 4) | m, m, rad, m/s |
# | $\hat Y$ (ground-truth future, $T = 60$ steps = 6 s) | `Batch.target` | (B, 60, 2) | m |
# | $Y$ ($m = 6$ modes: $\mu_x, \mu_y, \log\sigma_x, \log\sigma_y, \rho$) | `out['traj']` | (B, 6, 60, 5) | m |
#
# Everything is in the target's own frame: it sits at the origin at $t_H$, heading along $+x$.
#
# **Code.** Below: one scene per city. If the bundled sample (`data/sample/<city>/test`, made by `pcm-lite
# make-data`) is there, the scenes come from it; otherwise a toy scene is drawn by hand, with a wider lane, a
# wider turn and parking-lane clutter in city B -- the kind of difference the paper's Fig. 1 describes.

# %% tags=["hide-input"]
def toy_city(name, lane_width, turn_radius, speed, clutter, rng):
    # A right turn at an intersection as a canonical pcm_lite.data.scenario.Scenario (91 steps at 10 Hz).
    R, w = turn_radius, lane_width

    def centreline(s):  # arc length s (m) -> x, y, heading: +x until x = 0, a right turn of radius R, then -y
        s = np.asarray(s, float)
        a = np.clip(s / R, 0.0, np.pi / 2)  # angle turned so far
        after = np.clip(s - R * np.pi / 2, 0.0, None)  # metres driven after the turn
        x = np.where(s < 0, s, R * np.sin(a))
        y = np.where(s < 0, 0.0, -R * (1 - np.cos(a))) - after
        return x, y, -a

    cx, cy, ch = centreline(np.linspace(-70.0, R * np.pi / 2 + 50.0, 200))
    nx, ny = -np.sin(ch), np.cos(ch)  # left normal
    feats = {"lane": MapFeature("lane", "LANE_SURFACE_STREET", np.stack([cx, cy], -1))}
    for side, off in (("left", 0.5), ("right", -0.5)):
        feats[f"edge_{side}"] = MapFeature(f"edge_{side}", "ROAD_EDGE_BOUNDARY",
                                           np.stack([cx + off * w * nx, cy + off * w * ny], -1))
    yy = np.linspace(-R - 50.0, 40.0, 50)  # the road the target turns into: centre line and far edge
    feats["cross_centre"] = MapFeature("cross_centre", "ROAD_LINE_BROKEN_SINGLE_WHITE",
                                       np.stack([np.full(50, R + 0.5 * w), yy], -1))
    feats["cross_edge"] = MapFeature("cross_edge", "ROAD_EDGE_BOUNDARY",
                                     np.stack([np.full(50, R + 1.5 * w), yy], -1))
    if clutter:  # parking-lane lines and driveways: "unimportant" polylines that differ between cities
        for j, x0 in enumerate(np.arange(-65.0, -5.0, 6.0)):
            seg = np.array([[x0, 1.6 * w], [x0 + 4.5, 1.6 * w]])
            feats[f"park_{j}"] = MapFeature(f"park_{j}", "ROAD_LINE_SOLID_SINGLE_WHITE", seg)
        for j, x0 in enumerate((-50.0, -28.0)):
            poly = np.array([[x0, -0.5 * w], [x0 + 3, -0.5 * w], [x0 + 3, -0.5 * w - 4], [x0, -0.5 * w - 4],
                             [x0, -0.5 * w]])
            feats[f"driveway_{j}"] = MapFeature(f"driveway_{j}", "DRIVEWAY", poly, is_polygon=True)
    T, t = 91, np.arange(91) * 0.1
    ones = np.ones(T)

    def track(tid, x, y, heading, v):
        vel = np.stack([v * np.cos(heading), v * np.sin(heading)], -1)  # (T, 2)
        valid = np.ones(T, bool)
        return Track(tid, "VEHICLE", np.stack([x, y], -1), heading, vel, valid, 4.6 * ones, 1.9 * ones)

    v0 = speed * (1 + 0.05 * rng.standard_normal())
    tracks = {  # the target is 8 m before the turn at t_H = 2 s; a lead car; one car in the opposite lane
        "target": track("target", *centreline(v0 * (t - 2.0) - 8.0), v0 * ones),
        "lead": track("lead", *centreline(v0 * (t - 2.0) + 12.0), v0 * ones),
        "oncoming": track("oncoming", np.full(T, R + w), -R - 28.0 + 0.8 * v0 * t, np.full(T, np.pi / 2),
                          0.8 * v0 * ones),
    }
    return Scenario(id=f"toy-{name}", dataset="toy", length=T, tracks=tracks, map_features=feats,
                    current_time_index=20, tracks_to_predict=["target"], city=name)


def sample_scenes(n):
    # One test scenario per bundled city, or [] when data/sample is empty or the reader is not there yet.
    root = paths.sample_dir()
    cities = sorted(p.name for p in root.glob("*") if (p / "test" / "dataset_summary.pkl").is_file())
    if not cities or not hasattr(scenarionet, "iter_scenarios"):
        return []
    return [next(iter(scenarionet.iter_scenarios(root / c / "test"))) for c in cities[:n]]


# %%
def pick_target(sc):
    # (track id, t_H): the first track to predict that is valid at the current step, else the longest vehicle.
    t_H = sc.current_time_index if sc.current_time_index is not None else min(20, sc.length - 2)
    ids = [i for i in sc.tracks_to_predict + ([sc.sdc_id] if sc.sdc_id else []) if i in sc.tracks]
    ids = [i for i in ids if sc.tracks[i].valid[t_H]] or sorted(
        (i for i, tr in sc.tracks.items() if tr.type == "VEHICLE" and tr.valid[t_H]),
        key=lambda i: -sc.tracks[i].valid[t_H:].sum())
    return ids[0], t_H


def draw_scene(ax, sc):
    # Map in grey, other agents in blue (2 s history), the target's past (solid) and future (dashed) in red.
    tid, t_H = pick_target(sc)
    for f in sc.map_features.values():
        kind = f.type.upper()
        if "LANE" in kind:
            style = {"color": "0.75", "lw": 0.8, "ls": ":"}  # lane centre lines
        elif "EDGE" in kind or "BOUNDARY" in kind:
            style = {"color": "0.2", "lw": 1.2}  # road edges
        else:
            style = {"color": "0.55", "lw": 0.8}  # road lines, crosswalks, driveways, ...
        ax.plot(f.points[:, 0], f.points[:, 1], **style)
    for i, tr in sc.tracks.items():
        h = slice(max(0, t_H - 20), t_H + 1)
        ok = tr.valid[h]
        if i == tid or not tr.valid[t_H]:
            continue
        ax.plot(tr.position[h][ok, 0], tr.position[h][ok, 1], color="tab:blue", lw=2)
        ax.plot(*tr.position[t_H], "s", color="tab:blue", ms=5)
    tr = sc.tracks[tid]
    hist = tr.position[max(0, t_H - 20): t_H + 1][tr.valid[max(0, t_H - 20): t_H + 1]]  # (<= 21, 2)
    fut_valid = tr.valid[t_H + 1: t_H + 61]
    fut = tr.position[t_H + 1: t_H + 61][fut_valid]  # (<= 60, 2)
    ax.plot(hist[:, 0], hist[:, 1], color="tab:red", lw=2.5, label="target: history (2 s)")
    ax.plot(fut[:, 0], fut[:, 1], "--", color="tab:red", lw=1.8, label="target: future to predict (6 s)")
    ax.plot(*tr.position[t_H], "*", color="tab:red", ms=14)
    c = tr.position[t_H]
    ax.set_xlim(c[0] - 45, c[0] + 45)
    ax.set_ylim(c[1] - 45, c[1] + 45)
    ax.set_aspect("equal")
    ax.set_title(f"city {sc.city or sc.dataset}: {sc.id}"[:60], fontsize=10)
    return hist, fut


rng = np.random.default_rng(SEED)
scenes = sample_scenes(N_CITIES)
source = "the bundled sample (data/sample)" if scenes else "a toy scene drawn by hand (no data/sample yet)"
if not scenes:
    presets = [("A", 3.0, 10.0, 8.0, False), ("B", 3.8, 16.0, 10.0, True), ("C", 3.4, 13.0, 9.0, True)]
    scenes = [toy_city(*p, rng=rng) for p in presets[:N_CITIES]]
fig, axes = plt.subplots(1, len(scenes), figsize=(5.2 * len(scenes), 5), squeeze=False)
drawn = [draw_scene(ax, sc) for ax, sc in zip(axes[0], scenes)]
axes[0, 0].legend(loc="lower left", fontsize=8)
fig.suptitle(f"Train in one city, predict in another -- scenes from {source}", fontsize=11)
fig.tight_layout()
fig.savefig(FIG_DIR / "00_problem.png", dpi=100)
plt.show()

# %%
for sc, (hist, fut) in zip(scenes, drawn):
    assert 1 <= len(hist) <= 21, f"{sc.id}: the history holds at most 21 steps (2 s + now), got {len(hist)}"
    assert len(fut) <= 60, f"{sc.id}: the horizon is T = 60 steps (6 s at 10 Hz), got {len(fut)}"
    assert np.isfinite(fut).all(), f"{sc.id}: future positions must be finite where valid"
print(f"{len(scenes)} scenes from {source}; history/future steps:", [(len(h), len(f)) for h, f in drawn])

# %% [markdown]
# ## 2. The paper's idea: physics as the query, causality for the map
#
# PCM (Fig. 2 of the paper, redrawn below) is an encoder-decoder transformer with two changes:
#
# **(a) Disentangled Scene Encoder** (Section III-C, notebooks 03-04). Agent histories and map polylines are
# embedded by MLPs into $Z_X$ and $Z_M$. The first $k$ (a fraction, $k = 0.5$) of $Z_M$'s channels are declared
# *domain-invariant* ($Z_M^+$), the rest *domain-variant* ($Z_M^-$). The **intervention** $do(Z_M^-)$ replaces
# $Z_M^-$ by samples of $\mathcal{N}(0, I)$. Both the original and the intervened embeddings go through the same
# Perceiver encoder $g_{\theta_1}$, giving context $C$ and $\tilde C$; the loss asks both to give the same
# prediction, Eq. (5), so whatever the model needs must live in $Z_M^+$.
#
# **(b) CausalODE Decoder** (Section III-D, notebooks 02 and 05). Each of the $m$ modes is a neural ODE: the
# bicycle model of Eq. (1) with the unknown yaw rate and acceleration learned by an MLP,
#
# $$\dot x = v\cos\theta,\quad \dot y = v\sin\theta,\quad \dot\theta = \mathrm{MLP}_i(\mathbf{s})_1,\quad
# \dot v = \mathrm{MLP}_i(\mathbf{s})_2,$$
#
# integrated from $\mathbf{s}(t_H)$ over 6 s (Eq. 2). The rollouts $S_j$ are the decoder's **queries** ($Q_j = S_j W_Q$, Eq. 3), attending to the context $C$ (Eq. 4). The loss
# (Eq. 7) is a Gaussian-mixture NLL on both branches plus $\lambda\,\mathcal{L}_{do}$.

# %%
display(Image(filename=str(paths.figures_dir() / "architecture.png"), width=950))
display(Image(filename=str(paths.figures_dir() / "bicycle_geometry.png"), width=480))


# %% [markdown]
# ### A first taste of both ideas (the real versions come in notebooks 02 and 04)
#
# **Physics as a prior.** Integrate Eq. (1) with Euler steps, $\mathbf{s}_{t+1} = \mathbf{s}_t + \Delta t\,
# \Phi(\mathbf{s}_t)$, for four "modes", each with a constant yaw rate $\dot\theta$ and acceleration $a$.
# Whatever the MLP outputs, the rollout is a kinematically feasible path of the bicycle model: the car moves
# along its heading, turns and speeds up smoothly, never sideways. That is what the ODE query buys. It is not a
# promise to stay on the road: the rollout sees no map. PCM's decoder then corrects each rollout's heading and
# speed from the scene (a smooth spline over the 6 s, notebook 05) and integrates the path again, so every mode
# stays a path a car can drive, but it can still leave the drivable area when the correction steers it there.
#
# **Predict, then run.** The "keep lane" mode ($\dot\theta = 0$, $a = 0$) is the *constant-velocity*
# baseline that notebook 08 compares every model with. (1) How far apart are the end points of "keep lane" and
# "brake" ($a = -2$ m/s²) after 6 s? (2) Why is constant velocity hard to beat when the road is straight?

# %%
def bicycle_euler(s0, yaw_rate, accel, dt=0.1, steps=60):
    # Euler rollout of Eq. (1) with constant (theta_dot, a): the states at t = 0.1 .. 6.0 s, (steps, 4).
    s, out = np.array(s0, dtype=float), []
    for _ in range(steps):
        x, y, theta, v = s
        s = s + dt * np.array([v * np.cos(theta), v * np.sin(theta), yaw_rate, accel])
        s[3] = max(s[3], 0.0)  # no reversing
        out.append(s.copy())
    return np.stack(out)


s0 = (0.0, 0.0, 0.0, 10.0)  # the target frame: at the origin, heading +x, 10 m/s
modes = {"keep lane": (0.0, 0.0), "turn right": (-0.3, -1.0), "turn left": (0.25, -0.5), "brake": (0.0, -2.0)}
rollouts = {name: bicycle_euler(s0, *p) for name, p in modes.items()}  # name -> (60, 4)
fig, ax = plt.subplots(figsize=(9, 4))
for name, r in rollouts.items():
    ax.plot(r[:, 0], r[:, 1], label=f"{name}: theta_dot={modes[name][0]}, a={modes[name][1]}")
ax.plot(0, 0, "k*", ms=12)
ax.set_aspect("equal")
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
ax.set_title("m = 4 bicycle rollouts from s(t_H): candidate queries")
fig.savefig(FIG_DIR / "00_rollouts.png", dpi=100)
plt.show()
for name, r in rollouts.items():
    print(f"{name:>10}: ends at ({r[-1, 0]:5.1f}, {r[-1, 1]:+5.1f}) m, speed {r[-1, 3]:4.1f} m/s")

# %% [markdown] tags=["instructor"]
# **Answer.** (1) About 35 m: "keep lane" covers $10 \times 6 = 60$ m; "brake" stops after 5 s (the speed is
# clipped at 0) having covered $10 \cdot 5 - \frac12 \cdot 2 \cdot 5^2 = 25$ m (Euler: slightly more). Over
# 6 s small differences in speed become tens of metres along the road, which is why most of the error of a
# good prediction is *longitudinal*. (2) On a straight road at steady speed constant velocity is exact, and most
# 6-s futures are close to that: the car keeps its lane and changes speed a little. A learned model must match
# that and spend its other modes on turns and braking; any wobble in its heading or speed costs it on exactly
# the samples where the baseline is right. It earns its keep only on turns, junctions and stops (the manoeuvre
# table of `pcm-lite reproduce`, notebook 09).

# %%
straight = bicycle_euler(s0, 0.0, 0.0)
check_close("y of a straight rollout", straight[:, 1], np.zeros(60), atol=1e-12)
check_close("x of a straight rollout", straight[:, 0], 10.0 * 0.1 * np.arange(1, 61))
circle = bicycle_euler(s0, 0.5, 0.0)  # constant yaw rate: circle of radius v / theta_dot = 20 m at (0, 20)
radius = np.hypot(circle[:, 0], circle[:, 1] - 20.0)
assert np.all(np.abs(radius - 20.0) < 0.05 * 20.0), (
    f"Euler should stay within 5 % of the 20 m circle, worst {np.abs(radius - 20).max():.2f} m; "
    "notebook 02 shows why RK4 does far better")
print(f"circle radius after 6 s: {radius[-1]:.2f} m (exact 20 m): Euler drifts outwards")

# %% [markdown]
# **The intervention.** $Z_M$ has one row per polyline and $d$ channels. Keep the first $k\,d$ channels
# ($Z_M^+$), replace the others by fresh standard-Gaussian noise: $do(Z_M^-)$.

# %%
d, k = 8, 0.5
Z_M = torch.randn(5, d)  # (P, d): five polyline embeddings
n_plus = int(k * d)  # number of domain-invariant channels
Z_M_plus, Z_M_minus = Z_M[:, :n_plus], Z_M[:, n_plus:]  # (P, k d), (P, (1 - k) d)
Z_M_do = torch.cat([Z_M_plus, torch.randn_like(Z_M_minus)], dim=-1)  # (P, d): do(Z_M^-)
print("original  :", Z_M[0].numpy().round(2))
print("intervened:", Z_M_do[0].numpy().round(2))

# %%
check_close("Z_M^+ is kept", Z_M_do[:, :n_plus], Z_M[:, :n_plus])
assert not torch.allclose(Z_M_do[:, n_plus:], Z_M[:, n_plus:]), "Z_M^- must be replaced by fresh noise"
assert Z_M_do.shape == Z_M.shape, f"the intervention keeps the shape (P, d), got {tuple(Z_M_do.shape)}"


# %% [markdown] tags=["instructor"]
# **Instructor note** (dropped from the student version). Spend the time on Fig. 2: students should leave able
# to say *where* the physics sits (the queries, not a loss term) and *what* the intervention replaces (half of
# the map embedding's channels, not whole polylines). The toy figure appears until `data/sample` exists; both
# are fine.

# %% [markdown]
# ## 3. The course map
#
# Each notebook runs alone: it imports the reference code of the earlier ones from `pcm_lite`, so a broken exercise in 03 cannot break 04.
#
# | # | notebook | paper | pcm_lite modules |
# | --- | --- | --- | --- |
# | 00 | [Overview: the problem, the paper's idea, the course map, environment check](00_overview.ipynb) | I, III-A, III-B (Fig. 2) | `paths`, `utils`, `course` |
# | 01 | [Scenarios: ScenarioNet format, cities side by side, agent-centric features](01_scenarios.ipynb) | III-A, IV-A | `data.scenarionet`, `data.canonical`, `data.scenario`, `data.synthetic`, `data.features`, `data.dataset`, `data.batch`, `data.viz` |
# | 02 | [Bicycle model and neural ODE: Euler, RK4, dopri5, m modes](02_bicycle_ode.ipynb) | III-D, Eq. (1)-(2) | `physics.kinematics`, `model.neural_ode`, `model.ode_fast` |
# | 03 | [Perceiver scene encoder: attention, latents, masks, cost](03_perceiver_encoder.ipynb) | III-C, IV-B | `model.attention`, `model.encoder` |
# | 04 | [Intervention-based disentanglement: SCM, do(Z_M^-), split at k](04_disentanglement.ipynb) | III-C, Eq. (5) | `model.disentangle` |
# | 05 | [CausalODE decoder: rollouts as queries, attention maps](05_causal_ode_decoder.ipynb) | III-D, Eq. (3)-(4) | `model.decoder`, `model.pcm` |
# | 06 | [GMM loss: bivariate Gaussian NLL, winner-takes-all, stability](06_gmm_loss.ipynb) | III-E, Eq. (6)-(7) | `model.losses` |
# | 07 | [Training PCM on a source city: loss curves, checkpoints](07_training.ipynb) | IV-B | `model.pcm`, `training.loop`, `model.checkpoint`, `data.dataset` |
# | 08 | [Zero-shot evaluation: the four metrics, baselines, datasets that differ, qualitative figure](08_zero_shot_eval.ipynb) | IV-C, IV-D, IV-E, IV-G | `evaluation.metrics`, `physics.baselines`, `evaluation.evaluate`, `data.synthetic.domains`, `experiments.shipped`, `experiments.shift`, `experiments.tables`, `experiments.figures` |
# | 09 | [Ablations and sensitivity: the two components, k and lambda (papermill sweep)](09_ablations.ipynb) | IV-F (ablation and k tables, lambda figure) | `model.pcm`, `training.loop`, `evaluation.evaluate`, `experiments.runs`, `course` |
# | 10 | [Your own ScenarioNet data: conversion, the pipeline on DATA_DIR](10_your_own_data.ipynb) | IV-A | `data.scenarionet`, `data.dataset`, `evaluation.evaluate` |

# %% [markdown]
# ## 4. Environment check
#
# The cell below shows the package's `pcm_lite.course.environment_report`, the function that also records the
# machine in `notebooks/manifest.json`. `show_source` displays the live source of a package object: what you
# read is exactly what runs when the next cell calls it. You will meet `show_source` in every notebook; to change
# what a function does, edit the package, not the displayed text.

# %%
show_source(environment_report)

# %%
env = environment_report()
for key, value in env.items():
    print(f"{key:>14}: {value}")
path_functions = ["repo_root", "sample_dir", "figures_dir", "generated_figures_dir", "cache_dir"]
path_functions.append("shared_real_dir")
for name in path_functions:
    print(f"{'paths.' + name:>30}() = {getattr(paths, name)()}")
if not env["sample_cities"]:
    print("\nNo bundled sample yet: `pcm-lite make-data` writes data/sample (notebook 01 needs it).")

# %%
py = tuple(int(p) for p in env["python"].split(".")[:2])
assert py >= (3, 10), f"pcm-lite needs Python >= 3.10, this kernel runs {env['python']}"
assert env["torchdiffeq"] is not None, "torchdiffeq is missing: pip install torchdiffeq (for notebook 02)"
assert os.path.samefile(env["repo_root"], paths.repo_root()), "pcm_lite is imported from another checkout"
assert Path(pcm_lite.__file__).resolve().parent == (paths.repo_root() / "pcm_lite").resolve(), (
    "pcm_lite is not imported from this repository: run `pip install -e .` in the repo root")
assert 1 <= env["torch_threads"] <= THREADS, f"torch uses {env['torch_threads']} threads, want <= {THREADS}"
print("environment OK")


# %% [markdown]
# ## 5. Exercises
#
# Each exercise has a cell for your code and a check cell below it: run both.

# %% [markdown]
# **Exercise 1 -- displacement errors by hand.** The metrics of notebook 08 start here. For one predicted
# trajectory `pred` (T, 2) and the ground truth `gt` (T, 2), in metres, the **average displacement error** is
# the mean over the steps of the Euclidean distance, $\mathrm{ADE} = \frac1T \sum_t \lVert \mathrm{pred}_t -
# \mathrm{gt}_t\rVert$, and the **final displacement error** is the distance at the last step, $\mathrm{FDE} =
# \lVert \mathrm{pred}_T - \mathrm{gt}_T\rVert$. Complete `displacement_errors` (one line of NumPy is enough).
# With $m$ modes, minADE and minFDE take the best mode.

# %% tags=["solution"]
def displacement_errors(pred, gt):
    # ADE and FDE (metres) of one trajectory pred (T, 2) against the ground truth gt (T, 2).
    ### BEGIN SOLUTION
    dist = np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=-1)  # (T,) metres at each step
    return float(dist.mean()), float(dist[-1])
    ### END SOLUTION


# %% tags=["check"]
gt_line = np.stack([np.arange(1.0, 7.0), np.zeros(6)], axis=-1)  # (6, 2): 1 m per step along x
with forbid(compute_metrics):  # the package's metrics are switched off while yours run
    ade, fde = displacement_errors(gt_line, gt_line)
    assert abs(ade) < 1e-9 and abs(fde) < 1e-9, f"a perfect prediction has ADE = FDE = 0, got {ade}, {fde}"
    ade, fde = displacement_errors(gt_line + np.array([3.0, 4.0]), gt_line)
    assert abs(ade - 5.0) < 1e-9, f"every point is off by (3, 4) m, so ADE = 5 m; got {ade} (Euclidean distance?)"
    ade, fde = displacement_errors(0.5 * gt_line, gt_line)  # lagging behind: off by 0.5, 1.0, ..., 3.0 m
    assert abs(fde - 3.0) < 1e-9, f"FDE is the distance at the LAST step (3 m here), got {fde}"
    assert abs(ade - 1.75) < 1e-9, f"ADE is the MEAN over steps of the distances (1.75 m here), got {ade}"
print("displacement_errors OK")

# %% [markdown]
# **Exercise 2 -- cores and threads.** Training and the notebooks are timed on 2 cores. Set `usable_cores` to
# the number of CPU cores *this process may use* (hint: `os.sched_getaffinity(0)` where it exists, else
# `os.cpu_count()`), then make torch use `min(THREADS, usable_cores)` threads with `set_threads` -- more threads
# than cores only slows things down.

# %% tags=["solution"]
### BEGIN SOLUTION
usable_cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
set_threads(min(THREADS, usable_cores))
### END SOLUTION
print(f"{usable_cores} usable cores; torch uses {torch.get_num_threads()} threads")

# %% tags=["check"]
expected = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
assert usable_cores == expected, (
    f"usable_cores = {usable_cores}, but this process may use {expected} cores "
    "(os.cpu_count() counts the machine's cores, os.sched_getaffinity(0) the ones we may use)")
assert torch.get_num_threads() == min(THREADS, expected), (
    f"torch uses {torch.get_num_threads()} threads; call set_threads(min(THREADS, usable_cores))")
print("threads OK")

# %% [markdown]
# ## Summary
#
# - Trajectory prediction: from 2 s of history (21 steps) of every agent and the map, predict $m = 6$ futures of
#   6 s (60 steps) for the target, in its own frame. Zero-shot: test in a city never seen in training.
# - PCM keeps what transfers: **kinematics** (neural-ODE bicycle rollouts as decoder queries) and
#   **domain-invariant map features** (the intervention $do(Z_M^-)$ and the loss $\mathcal{L}_{do}$ push what
#   matters into $Z_M^+$).
# - In `pcm_lite` now: `paths` (no path depends on the working directory), `utils` (`seed_everything`,
#   `set_threads`, `check_close`), `course` (these tools). Notebook 01 opens the ScenarioNet data that all later
#   notebooks use.
#
# ## Further reading
#
# - The paper: *A Generalizable Physics-guided Causal Model for Trajectory Prediction in Autonomous Driving*,
#   arXiv 2602.13936 (ICRA 2026), Sections I and III; its code release is linked in the abstract.
# - ScenarioNet (Li et al., NeurIPS 2023 datasets track), the unified format used throughout this course.
# - UniTraj (Feng et al., ECCV 2024): the metrics and the cross-dataset evaluation protocol.
# - Wayformer (Nayakanti et al., ICRA 2023), the encoder-decoder PCM starts from; Perceiver (Jaegle et al., ICML
#   2021).
# - Neural ODEs (Chen et al., NeurIPS 2018) and `torchdiffeq`.
# - The course's conventions: `notebooks/README.md`; for teachers: `notebooks/INSTRUCTORS.md`.
