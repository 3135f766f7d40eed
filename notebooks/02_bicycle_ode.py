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
# # 02 · Bicycle model and neural ODE: Euler, RK4, dopri5, m modes
#
# PCM does not let a network draw trajectories freely. Each of its $m$ prediction modes is a **neural ODE**: the
# kinematic bicycle model keeps the geometry of driving (a car moves along its heading), and a small MLP supplies
# only what the physics cannot know -- how hard the driver turns and accelerates. Whatever the MLP outputs, the
# rollout is a kinematically feasible path (it need not stay on the road: the ODE sees no map). This notebook
# builds that decoder query from the bottom up: the vector field, the numerical integrators that turn it into a
# trajectory (and what their accuracy costs), the $m$ learned modes, and a fit of the learned rows to recorded
# tracks by backpropagating through the ODE solver.
#
# **Learning goals**
# - write the bicycle model of Eq. (1) as a vector field $\Phi(\mathbf{s})$ on the state $(x, y, \theta, v)$;
# - pose prediction as the initial value problem of Eq. (2) and solve it with Euler, RK4 and dopri5;
# - read an error-vs-cost plot: order of convergence, function evaluations (nfe), adaptive tolerances;
# - explain how `pcm_lite.model.neural_ode.NeuralODE` learns $(\dot\theta_i, \dot v_i)$ for $m$ modes at once, and why
#   its outputs are bounded;
# - fit the learned rows to trajectories by backprop through the solver's steps;
# - write the learned rows as an `nn.Module` and check it with the package's weights.
#
# **Prerequisites**: notebook 00; derivatives, a first PyTorch training loop (`loss.backward()`, `optimizer.step()`).
# Notebook 01 is useful for the recorded tracks but not required.
#
# **Paper**: Section III-D (CausalODE decoder, "Physics-guided neural ODE"), Eq. (1)-(2); Section IV-B (6 MLPs of
# width 200 with 3 layers, dopri5) of *A Generalizable Physics-guided Causal Model for Trajectory Prediction in
# Autonomous Driving* (arXiv 2602.13936, ICRA 2026).
#
# **Run time**: about 13 s on 2 CPU cores with the defaults (measured by `pcm-lite course run`, see
# `notebooks/manifest.json`); expect several times longer on a machine busy with other jobs. `FULL = True`:
# about 8 minutes.

# %%
import math
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import Image, Markdown, display
from torchdiffeq import odeint

from pcm_lite import paths
from pcm_lite.config import FeatureConfig, ModelConfig
from pcm_lite.model.neural_ode import BatchedMLP, ModeDynamics, NeuralODE
from pcm_lite.model.ode_fast import native_steps
from pcm_lite.physics.kinematics import (
    STATE_NAMES,
    STATE_UNITS,
    bicycle_field,
    bicycle_field_steer,
    euler_step,
    rk4_step,
    rollout,
)
from pcm_lite.utils import check_close, check_module, forbid, seed_everything, set_threads, show_source

# %% tags=["parameters"]
SEED = 0  # random seed (network initialisation, generated tracks, noise)
FULL = False  # True: paper-size dynamics MLPs (width 200), 6 s horizon, dopri5, a longer fit
THREADS = 1  # torch threads: these tensors are tiny, one thread is fastest (two fight on a busy laptop)
V0 = 10.0  # m/s, speed of the analytic circle test
YAW_RATE = 0.5  # rad/s, yaw rate of the analytic circle test: radius V0 / YAW_RATE = 20 m
DATA_SOURCE = "auto"  # "auto": recorded tracks if a database is found, else "control_law"; or "recorded"
DATA_DIR = ""  # a ScenarioNet database to take tracks from ("" = the first city of data/sample, train split)
FIT_TRACKS = 64  # number of vehicle tracks to fit
FIT_ITERS = 100  # Adam steps of backprop through the solver
FIT_MODES = 6  # m of the fitted NeuralODE (best-of-m loss), as in both presets
FIT_HIDDEN = 32  # width of each dynamics MLP (paper: 200)
FIT_HORIZON_S = 3.0  # seconds of each track that are fitted (paper horizon: 6 s)
FIT_DT = 0.2  # s, RK4 step and output spacing during the fit
FIT_METHOD = "rk4"  # solver for the fit: "rk4", "euler" or "dopri5" (dopri5: torchdiffeq)
LR = 0.01  # Adam learning rate

# %%
seed_everything(SEED)
n_threads = set_threads(THREADS)
if FULL:  # the paper's decoder sizes (Section IV-B) and horizon; about 20x slower
    FIT_HIDDEN, FIT_HORIZON_S, FIT_DT, FIT_METHOD = 200, 6.0, 0.1, "dopri5"
    FIT_TRACKS, FIT_ITERS, LR = 256, 600, 1e-3  # width 200 needs a smaller step; ~7 min on 2 cores
FIG_DIR = paths.generated_figures_dir()  # git-ignored; never a path relative to the working directory
print(f"torch threads = {n_threads}; fit: {FIT_TRACKS} tracks, {FIT_ITERS} steps, m = {FIT_MODES}, "
      f"hidden {FIT_HIDDEN}, {FIT_HORIZON_S} s with {FIT_METHOD} (dt = {FIT_DT} s)")

# %% [markdown]
# ## 1. The state and the bicycle model (Eq. 1)
#
# **Idea.** A car is summarised by four numbers, $\mathbf{s} = (x, y, \theta, v)$: where its wheel centre is,
# where it points, how fast it goes. The *kinematic bicycle model* lumps the two front wheels into one steered
# wheel and the two rear wheels into one fixed wheel, a wheelbase $L$ apart. If nothing slips, the car moves
# along its heading, and the heading turns at the rate set by the steering angle $\delta$:
#
# **Equation (1)** of the paper:
#
# $$
# \Phi(\mathbf{s}(t), t, \phi) = \begin{bmatrix}\dot x\\ \dot y\\ \dot\theta\\ \dot v\end{bmatrix}
# = \begin{bmatrix} v\cos\theta\\ v\sin\theta\\ \dfrac{v\tan\delta}{L}\\ a\end{bmatrix}.
# $$
#
# The first two rows are pure geometry and hold for every driver in every city. The last two depend on the
# driver's unknown controls $\delta(t)$ and $a(t)$; PCM learns them (section 4). Because the network will output
# the yaw rate $\dot\theta$ directly, the package's main field takes $\dot\theta$ instead of $\delta$;
# `bicycle_field_steer` is the paper's steering form, $\dot\theta = v\tan\delta / L$.
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $\mathbf{s} = (x, y, \theta, v)$ | `s` (channels `STATE_NAMES`) | (..., 4) | m, m, rad, m/s |
# | $\dot\theta$ (yaw rate) | `yaw_rate` | (...) or scalar | rad/s |
# | $a = \dot v$ (acceleration) | `accel` | (...) or scalar | m/s² |
# | $\delta$, $L$ (steering angle, wheelbase) | `delta`, `L` | (...), float | rad, m |
# | $\Phi(\mathbf{s})$ | `bicycle_field(s, yaw_rate, accel)` | (..., 4) | m/s, m/s, rad/s, m/s² |

# %%
geometry_png = paths.figures_dir() / "bicycle_geometry.png"
if geometry_png.is_file():
    display(Image(filename=str(geometry_png), width=480))
else:
    print(f"({geometry_png.name} is not in figures/ yet: the diagram is skipped, nothing else depends on it)")
print("state channels:", ", ".join(f"{n} [{u}]" for n, u in zip(STATE_NAMES, STATE_UNITS)))

# %% [markdown]
# The cell below shows the package's `pcm_lite.physics.kinematics.bicycle_field`: rows 1-2 of Eq. (1) computed
# from the state, rows 3-4 taken as given and broadcast to the batch shape.

# %%
show_source(bicycle_field)

# %% [markdown]
# The paper's steering form, `bicycle_field_steer`, turns $\delta$ into $\dot\theta = v\tan\delta / L$ and
# calls `bicycle_field`:

# %%
show_source(bicycle_field_steer)

# %% [markdown]
# The field is evaluated for any batch shape at once: below, one car heading north-east at 10 m/s with a steering
# angle of 5° and a wheelbase of 2.8 m. It turns at $v\tan\delta/L = 10 \cdot \tan 5° / 2.8 \approx 0.31$ rad/s.

# %%
s = torch.tensor([0.0, 0.0, math.pi / 4, 10.0])  # (4,): at the origin, heading 45 deg, 10 m/s
delta = math.radians(5.0)
ds_dt = bicycle_field_steer(s, delta, accel=0.5, L=2.8)  # (4,)
for name, unit, value in zip(STATE_NAMES, STATE_UNITS, ds_dt.tolist()):
    print(f"d{name}/dt = {value:+.3f} {unit}/s")

# %%
check_close("dx/dt = v cos(theta)", ds_dt[0], 10.0 * math.cos(math.pi / 4))
check_close("dy/dt = v sin(theta)", ds_dt[1], 10.0 * math.sin(math.pi / 4))
check_close("dtheta/dt = v tan(delta) / L", ds_dt[2], 10.0 * math.tan(delta) / 2.8)
check_close("steer form = yaw-rate form", ds_dt, bicycle_field(s, 10.0 * math.tan(delta) / 2.8, 0.5))
speed = float(ds_dt[:2].norm())
assert abs(speed - 10.0) < 1e-4, f"the position moves at speed v = 10 m/s, got {speed:.4f}"
print(f"yaw rate {float(ds_dt[2]):.3f} rad/s; the position moves at {speed:.1f} m/s along the heading")


# %% [markdown]
# ## 2. Prediction as an initial value problem (Eq. 2)
#
# **Idea.** Given the current state $\mathbf{s}(t_H)$ and the field, the future is fixed: integrate.
#
# **Equation (2)**:
#
# $$
# \mathbf{s}(t) = \mathbf{s}(t_H) + \int_{t_H}^{t} \Phi\bigl(\mathbf{s}(\tau), \tau, \phi\bigr)\,\mathrm{d}\tau,
# \qquad \mathbf{s}(t_{H+j}) = \operatorname{ODESolve}\bigl(\Phi, \mathbf{s}(t_H), t_H, t_{H+j}\bigr),
# \quad j = 1, \dots, T.
# $$
#
# with $T = 60$ steps of 0.1 s (6 s). `ODESolve` is any numerical integrator. The two simplest, written in plain
# torch in `pcm_lite.physics.kinematics` as the reference, take fixed steps of $\Delta t$:
#
# * **Euler**: $\mathbf{s}_{n+1} = \mathbf{s}_n + \Delta t\,\Phi(\mathbf{s}_n)$ -- one evaluation of $\Phi$ per
#   step, global error $O(\Delta t)$;
# * **classical Runge-Kutta (RK4)**: four evaluations per step, combined so that the error terms cancel up to
#   fourth order: global error $O(\Delta t^4)$.
#
# Their vector field `f(s)` is *autonomous* (no $t$ argument); a control that changes over time is closed over
# by `f`. The cell below shows the package's `euler_step`. The RK4 step you write yourself in exercise 1; the
# package's `rk4_step` is shown right after that exercise's check.

# %%
show_source(euler_step)

# %% [markdown]
# `rollout` repeats one of the two steps `n` times and stacks the states into `(..., n, 4)`:

# %%
show_source(rollout)

# %% [markdown]
# **An analytic test.** With constant speed $v$ and constant yaw rate $\dot\theta$ the car drives a circle of
# radius $R = v / \dot\theta$. From $\mathbf{s}_0 = (0, 0, 0, v)$:
#
# $$
# x(t) = R \sin(\dot\theta t), \qquad y(t) = R\,\bigl(1 - \cos(\dot\theta t)\bigr), \qquad \theta(t) = \dot\theta t.
# $$
#
# With `V0` = 10 m/s and `YAW_RATE` = 0.5 rad/s, $R$ = 20 m and 6 s cover 3 rad, almost half the circle. We
# integrate with a deliberately coarse step of 0.5 s (12 steps) to see the errors. Computations in float64, so
# that only the integrator's error shows.

# %%
def circle_exact(t, v=V0, yaw_rate=YAW_RATE):
    # Exact (x, y) at times t (tensor) of the constant-speed, constant-yaw-rate motion from (0, 0, 0, v).
    R = v / yaw_rate
    return torch.stack([R * torch.sin(yaw_rate * t), R * (1 - torch.cos(yaw_rate * t))], dim=-1)  # (..., 2)


s0 = torch.tensor([0.0, 0.0, 0.0, V0], dtype=torch.float64)  # (4,)
circle_field = lambda s: bicycle_field(s, YAW_RATE, 0.0)  # autonomous f(s) -> ds/dt
T_END, DT_COARSE = 6.0, 0.5
n_coarse = round(T_END / DT_COARSE)
coarse = {m: rollout(circle_field, s0, DT_COARSE, n_coarse, m, include_initial=True)
          for m in ("euler", "rk4")}  # method -> (n + 1, 4)
t_fine = torch.linspace(0, T_END, 200, dtype=torch.float64)
exact_xy = circle_exact(t_fine)  # (200, 2)
R = V0 / YAW_RATE
end_exact = circle_exact(torch.tensor(T_END, dtype=torch.float64))
for m, tr in coarse.items():
    centre = torch.tensor([0.0, R], dtype=torch.float64)
    radius_err = float(((tr[:, :2] - centre).norm(dim=-1) - R).abs().max())
    print(f"{m:>5}, dt = {DT_COARSE} s: end-point error {float((tr[-1, :2] - end_exact).norm()):.4f} m, "
          f"largest radius error {radius_err:.4f} m")

fig, ax = plt.subplots(figsize=(5.5, 4.5))
ax.plot(exact_xy[:, 0], exact_xy[:, 1], "k-", lw=1, label=f"exact circle, R = {R:.0f} m")
for (m, tr), style in zip(coarse.items(), ("o--", "s-")):
    ax.plot(tr[:, 0], tr[:, 1], style, ms=4, label=f"{m}, dt = {DT_COARSE} s")
ax.set_aspect("equal")
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.legend(fontsize=8)
ax.set_title("Euler spirals outwards, RK4 stays on the circle", fontsize=10)
fig.savefig(FIG_DIR / "02_circle.png", dpi=100)
plt.show()

# %%
euler_end = float((coarse["euler"][-1, :2] - end_exact).norm())
rk4_end = float((coarse["rk4"][-1, :2] - end_exact).norm())
assert rk4_end < 0.1 < euler_end, (
    f"at dt = 0.5 s RK4 should be within 0.1 m of the exact end point and Euler further away; "
    f"got RK4 {rk4_end:.3g} m, Euler {euler_end:.3g} m")
straight = rollout(lambda s: bicycle_field(s, 0.0, 0.0), s0, DT_COARSE, n_coarse, "euler")  # (12, 4)
check_close("zero yaw rate: a straight line at speed v (even Euler is exact)", straight[:, 0],
            V0 * DT_COARSE * torch.arange(1, n_coarse + 1, dtype=torch.float64))
print(f"end-point error at dt = {DT_COARSE} s: Euler {euler_end:.2f} m, RK4 {rk4_end:.4f} m")


# %% [markdown]
# ## 3. Accuracy against cost: error vs number of function evaluations
#
# **Idea.** What an integrator costs is the number of evaluations of $\Phi$ (**nfe**): in PCM each one is a
# forward pass of $m$ MLPs, and the backward pass costs as much again. So we compare the solvers by the error they
# reach for a given nfe, on the circle, at $t$ = 6 s:
#
# * Euler and RK4 with $n$ = 6 ... 768 steps (nfe = $n$ and $4n$);
# * **dopri5** (Dormand-Prince 5(4), `torchdiffeq.odeint(method="dopri5")`, the paper's solver): an *adaptive*
#   Runge-Kutta method. Each step computes a 5th- and a 4th-order solution with 6 evaluations (plus a few for
#   the first step size); their difference estimates the local error, and the step grows or shrinks so that the
#   error stays below `atol + rtol * |s|`. We give it tolerances $10^{-2} \dots 10^{-9}$ and count the calls.
#
# `torchdiffeq` calls the field as `func(t, s)`, so we wrap it with a counter.
#
# **Predict, then run.** Euler with 60 steps of 0.1 s and RK4 with 12 steps of 0.5 s cost about the same (60 and
# 48 evaluations). Which one ends closer to the exact circle after 6 s, and by roughly how much?

# %% tags=["instructor"]
# **Answer.** RK4, by orders of magnitude: its error shrinks like $\Delta t^4$, Euler's like $\Delta t$. On the
# table below, Euler at nfe 48-96 is metres off while RK4 at nfe 48 is within centimetres. That is why the lite
# preset takes RK4 steps of 0.5 s (48 evaluations) rather than 60 Euler steps.

# %%
def fixed_step_errors(method, steps):
    # nfe and end-point error (m) of a fixed-step rollout of the circle for each number of steps.
    evals_per_step = {"euler": 1, "rk4": 4}[method]
    rows = []
    for n in steps:
        end = rollout(circle_field, s0, T_END / n, n, method)[-1, :2]
        rows.append((n * evals_per_step, float((end - end_exact).norm())))
    return rows


def dopri5_errors(tolerances, atol=None):
    # Counted nfe and end-point error (m) of torchdiffeq's dopri5 at each rtol (atol = rtol unless given).
    rows = []
    for tol in tolerances:
        calls = [0]

        def func(t, s, calls=calls):  # torchdiffeq's signature func(t, s); counts its calls
            calls[0] += 1
            return circle_field(s)

        t_span = torch.tensor([0.0, T_END], dtype=torch.float64)
        end = odeint(func, s0, t_span, method="dopri5", rtol=tol, atol=tol if atol is None else atol)[-1, :2]
        rows.append((calls[0], float((end - end_exact).norm())))
    return rows


steps = [6 * 2**k for k in range(8)]  # 6 ... 768 steps over 6 s: dt = 1 s ... 7.8 ms
tols = [10.0**-k for k in range(2, 10)]
results = {"euler": fixed_step_errors("euler", steps), "rk4": fixed_step_errors("rk4", steps),
           "dopri5": dopri5_errors(tols)}
for name, rows in results.items():
    print(f"{name:>6}: " + "  ".join(f"{nfe}:{err:.1e}" for nfe, err in rows))

fig, ax = plt.subplots(figsize=(6.5, 4.5))
for (name, rows), marker in zip(results.items(), "o^s"):
    nfe, err = np.array(rows).T
    ax.loglog(nfe, err, marker + "-", label=name)
ax.annotate("rtol = atol = 1e-2", results["dopri5"][0], textcoords="offset points", xytext=(5, 5), fontsize=8)
ax.annotate("1e-9", results["dopri5"][-1], textcoords="offset points", xytext=(5, 5), fontsize=8)
ax.axvline(4 * 12, color="0.6", ls=":", lw=1)
ax.text(4 * 12 * 1.05, 1e-10, "rk4, dt = 0.5 s\n(lite preset)", fontsize=8, color="0.4")
ax.set_xlabel("function evaluations (nfe)")
ax.set_ylabel("end-point error at t = 6 s (m)")
ax.set_title(f"circle of radius {R:.0f} m: error vs cost")
ax.grid(True, which="both", alpha=0.3)
ax.legend()
fig.savefig(FIG_DIR / "02_error_vs_nfe.png", dpi=100)
plt.show()


# %% [markdown]
# **Reading the plot.** On a log-log plot a method of order $p$ is a line of slope $-p$: doubling the nfe halves
# Euler's error and divides RK4's by 16. The check below fits those slopes. Three things to take away:
#
# * with the lite preset's choice, RK4 at $\Delta t$ = 0.5 s (48 nfe for 6 s), the integration error on this
#   circle is about $5\cdot10^{-5}$ m, and about $10^{-7}$ m at 0.1 s (240 nfe) -- the model's error will come
#   from the learned controls, not the solver. Euler at 0.1 s is off by about 1 m;
# * dopri5's tolerance is a *local, per-step* target, so the final error is not the tolerance. At loose
#   tolerances it is no better per nfe than RK4; at tight ones its 5th order wins. With the paper preset's
#   tolerances (`rtol` = 1e-3, `atol` = 1e-4) it needs 32 evaluations here and ends about 7 cm off: cheap, and
#   accurate enough for a prediction whose errors are metres. It also pays off when the dynamics are stiff in
#   places and gentle elsewhere -- it spends evaluations only where needed, and it decides the steps itself;
# * an adaptive solver's cost is not fixed: during training the learned field changes and so does the nfe
#   (`NeuralODE.nfe` reports it after each forward pass).

# %%
def slope(rows):
    # Least-squares slope of log(error) against log(nfe).
    nfe, err = np.log(np.array(rows)).T
    return float(np.polyfit(nfe, err, 1)[0])


euler_slope = slope(results["euler"])
rk4_slope = slope(results["rk4"][:6])  # the last RK4 points reach float64 round-off
assert -1.2 < euler_slope < -0.8, f"Euler is first order: slope -1 expected, got {euler_slope:.2f}"
assert -4.4 < rk4_slope < -3.6, f"RK4 is fourth order: slope -4 expected, got {rk4_slope:.2f}"
dopri_err = [err for _, err in results["dopri5"]]
assert dopri_err[-1] < 1e-6 < dopri_err[0], f"tighter tolerances must give smaller errors, got {dopri_err}"
rk4_lite = rollout(circle_field, s0, 0.1, 60, "rk4")[-1, :2]
euler_lite = rollout(circle_field, s0, 0.1, 60, "euler")[-1, :2]
rk4_lite_err, euler_lite_err = float((rk4_lite - end_exact).norm()), float((euler_lite - end_exact).norm())
assert rk4_lite_err < 1e-3, f"RK4 with dt = 0.1 s should be sub-millimetre here, got {rk4_lite_err:.3g} m"
paper_nfe, paper_err = dopri5_errors([1e-3], atol=1e-4)[0]  # the paper preset's tolerances
assert paper_err < 0.2, f"dopri5 at rtol 1e-3, atol 1e-4 should be within 0.2 m here, got {paper_err:.3g} m"
print(f"slopes: Euler {euler_slope:.2f}, RK4 {rk4_slope:.2f}; at dt = 0.1 s (60 steps): "
      f"RK4 {rk4_lite_err:.1e} m with 240 nfe, Euler {euler_lite_err:.2f} m with 60 nfe; "
      f"dopri5 (rtol 1e-3, atol 1e-4): {paper_err:.3f} m with {paper_nfe} nfe")


# %% [markdown]
# ## 4. The learned rows: one neural ODE per mode
#
# **Idea.** The paper keeps rows 1-2 of Eq. (1) and replaces rows 3-4 by a network: for each mode $i = 1..m$,
#
# $$
# (\dot\theta_i, \dot v_i) = \mathrm{MLP}_i(x_i, y_i, \theta_i, v_i; \phi_i),
# $$
#
# so mode $i$'s vector field is $\Phi_i(\mathbf{s}) = (v\cos\theta,\ v\sin\theta,\ \mathrm{MLP}_i(\mathbf{s}))$ and
# Eq. (2) is solved once per mode. Different parameters $\phi_i$ give different drivers: one that turns left,
# one that brakes, ... -- the $m$ modes of the prediction (the paper: "$m$ neural ODEs with different parameters
# ... such as left turn and right turn").
#
# The paper is silent on the details; `pcm_lite.model.neural_ode` decides (its module docstring lists them all).
#
# | symbol | `pcm_lite` name | shape | unit |
# | --- | --- | --- | --- |
# | $m$ (modes = MLPs) | `ModelConfig.num_modes`, `NeuralODE.m` | int (6) | |
# | $\phi_i$ (MLP weights of mode $i$) | `dynamics.mlp.weights[l][i]` | (in$_l$, out$_l$) | |
# | MLP input features | `ModeDynamics.features(s)` | (B, m, 5) | 1 |
# | raw outputs $u$ | `dynamics.mlp(h)` | (m, B, 2) | 1 |
# | $(\dot\theta_i, \dot v_i)$ | `dynamics(s)` | 2 x (B, m) | rad/s, m/s² |
# | $\mathbf{s}(t_H)$ | `state0` | (B, 4) | m, m, rad, m/s |
# | rollout $\mathbf{s}_i(t_{H+j})$, $j = 1..T$ | `NeuralODE(cfg)(state0)` | (B, m, T, 4) | m, m, rad, m/s |
#
# **Input.** $(x/50, y/50, \sin\theta, \cos\theta, v/10)$: the same information as $\mathbf{s}$, but $O(1)$ and
# without the $2\pi$ jump of $\theta$. The cell below shows the package's `ModeDynamics.features`:

# %%
show_source(ModeDynamics.features)

# %% [markdown]
# **Bounded output.** $\dot\theta = \dot\theta_{max}\tanh(u_0)$, $a = a_{max}\tanh(u_1)$ (1 rad/s and 6 m/s² in
# the presets), and braking fades out near standstill, $a \cdot \tanh(\max(v,0)/1\,\mathrm{m/s})$ when $a < 0$,
# so a stopped car does not reverse. No rollout can blow up, whatever the weights. This is
# `ModeDynamics.forward`: you write its output map in exercise 3, and the package's version is shown right after
# that exercise's check.
#
# **All $m$ MLPs in one batched matrix multiply** (`torch.baddbmm`) per layer, weights stored as
# $(m, \text{in}, \text{out})$. The cell below shows the package's `BatchedMLP.forward` (`BatchedMLP.forward_loop`
# computes the same with a Python loop over the modes):

# %%
show_source(BatchedMLP.forward)

# %% [markdown]
# For the solver, the controls and the kinematics are one field with torchdiffeq's signature `func(t, s)`: count
# the call, `theta_dot, v_dot = dynamics(s)`, return `bicycle_field(s, theta_dot, v_dot)`. That is the readable
# field `NeuralODE.forward_loop` solves with.
#
# `NeuralODE.forward`, shown below, expands $\mathbf{s}(t_H)$ to the $m$ modes, solves Eq. (2) for all of them at
# once (state $(m, B, 4)$; the solver does not care), counts the evaluations, and returns the rollout at
# $t = 0.1, \dots, 6$ s:

# %%
show_source(NeuralODE.forward)

# %% [markdown]
# At batch 1 every tiny tensor operation costs microseconds, so the batched path does not call the readable
# `ModeDynamics.forward`: `ModeDynamics.solver_weights` folds the input scaling into the first layer once per
# solve, and `ModeDynamics.field`, shown below, computes the same $\Phi$ with about 16 operations,
# $\sin\theta, \cos\theta$ only once:

# %%
show_source(ModeDynamics.field)

# %% [markdown]
# The solve itself (`NeuralODE.forward` hands it the field) steps RK4 every `ode_step` = **0.5 s** in the lite
# preset (12 steps, 48 evaluations instead of 240) and fills in the 0.1 s outputs by **cubic Hermite
# interpolation** through each step's state and derivative (`ode_interp = "cubic"`, error $O(\Delta t^4)$ like
# RK4's; within 2 mm of RK4 at 0.1 s on trained weights). `ode_backend = "torchdiffeq"` runs `odeint` instead,
# and dopri5 always does. The default fixed-step loop is plain torch with torchdiffeq's update formulas: the
# package's `pcm_lite.model.ode_fast.native_steps`, shown below (its RK4 is the "3/8 rule", a fourth-order
# variant of the classical step you write in exercise 1):

# %%
show_source(native_steps)

# %% [markdown]
# ## 5. m modes before training, and batched = loop
#
# **Idea.** If all $m$ modes started identical, they would receive identical gradients and stay identical (and
# notebook 06 shows that winner-takes-all training would let one mode win everything). So the last layer starts
# with small weights and per-mode biases: before training, mode $i$ turns at
# $\dot\theta_i = 0.25\,\dot\theta_{max} \cdot \mathrm{linspace}(-1, 1, m)_i$ and accelerates at
# $\pm 0.1\,a_{max}$ (alternating) -- a fan of arcs. Below: the lite preset's `NeuralODE` ($m$ = 6, width 64, RK4
# with $\Delta t$ = 0.5 s, cubic outputs every 0.1 s), untrained, from two initial states.
#
# **The rollouts depend on the speed alone.** PCM predicts in the target's own frame, where the state at $t_H$ is
# always $(0, 0, 0, v)$, and the ODE sees nothing but the state (the paper's $\mathrm{MLP}_i(x_i, y_i, \theta_i,
# v_i)$): no map, no neighbours. So two cars at the same speed get the same $m$ rollouts, wherever they are;
# the scene enters only later, in the decoder's attention (notebook 05). `ModelConfig.ode_context = "kinematic"`
# (off by default) also hands the MLPs the measured yaw rate and acceleration.
#
# **Predict, then run.** The two states below differ only in speed (10 and 4 m/s). Will the slow car's fan be the
# fast car's fan scaled down, the same turn rates on shorter arcs, or something else?

# %% tags=["instructor"]
# **Answer.** Not just scaled: the MLPs read $v/10$ as an input, so their turn rates and accelerations differ with
# the speed (the printout shows the first state's), and braking fades out near standstill. Before training the
# per-mode biases dominate, so both fans look alike, but the slow car's arcs are shorter and curl relatively more:
# the same yaw rate over a shorter distance.

# %%
cfg = ModelConfig()  # the lite preset: m = 6, ode_hidden = 64, ode_layers = 3, rk4 with ode_step = 0.5 s
torch.manual_seed(SEED)
node = NeuralODE(cfg)
state0 = torch.tensor([[0.0, 0.0, 0.0, 10.0], [0.0, 0.0, 0.0, 4.0]])  # (B=2, 4): 10 m/s and 4 m/s
with torch.no_grad():
    fan = node(state0)  # (B, m, T, 4) = (2, 6, 60, 4)
    yaw0, acc0 = node.dynamics(state0[:, None].expand(-1, cfg.num_modes, -1))  # (B, m) each, at t_H
print(f"rollout {tuple(fan.shape)} with {node.nfe} field evaluations",
      "(12 RK4 steps x 4, +1 for the cubic outputs)")
print("initial yaw rate per mode (rad/s):", np.round(yaw0[0].numpy(), 3))
print("initial accel per mode (m/s^2):  ", np.round(acc0[0].numpy(), 3))

fig, axes = plt.subplots(1, 2, figsize=(11, 4))
for b, ax in enumerate(axes):
    for i in range(cfg.num_modes):
        ax.plot(fan[b, i, :, 0], fan[b, i, :, 1], label=f"mode {i}: {float(yaw0[b, i]):+.2f} rad/s")
    ax.plot(0, 0, "k*", ms=12)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"untrained NeuralODE, v(t_H) = {float(state0[b, 3]):.0f} m/s, 6 s")
axes[0].legend(fontsize=7)
fig.savefig(FIG_DIR / "02_untrained_modes.png", dpi=100)
plt.show()


# %%
def best_time(fn, repeats=5):
    # The fastest of a few runs, in milliseconds.
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


state0_batch = torch.tensor([[0.0, 0.0, 0.0, 8.0]]).repeat(32, 1)  # (32, 4)
with torch.no_grad():
    out_batched = node(state0_batch)  # (32, 6, 60, 4): one baddbmm per layer, all modes together
    out_loop = node.forward_loop(state0_batch)  # the same weights, a Python loop over the 6 MLPs
    ms_batched = best_time(lambda: node(state0_batch))
    ms_loop = best_time(lambda: node.forward_loop(state0_batch))
print(f"batched {ms_batched:.0f} ms, loop over modes {ms_loop:.0f} ms for B = 32, m = 6,",
      f"{node.nfe} evaluations "
      f"(ratio {ms_loop / ms_batched:.1f}x)")

node_dopri = NeuralODE(ModelConfig(ode_method="dopri5"))  # the paper's solver, rtol 1e-3, atol 1e-4
node_dopri.load_state_dict(node.state_dict())
with torch.no_grad():
    out_dopri = node_dopri(state0)
gap = float((out_dopri[..., :2] - fan[..., :2]).norm(dim=-1).max())
print(f"dopri5 on the same untrained model: {node_dopri.nfe} evaluations, "
      f"largest distance to RK4 {gap:.4f} m")

# %%
assert fan.shape == (2, cfg.num_modes, 60, 4), f"rollout must be (B, m, T, 4), got {tuple(fan.shape)}"
check_close("batched modes = loop over modes", out_batched, out_loop, rtol=1e-5, atol=1e-4)
end_y = fan[0, :, -1, 1]  # (m,) lateral end points of the fast car
assert (yaw0[0].diff() > 0).all(), f"initial yaw rates should fan out right to left, got {yaw0[0].tolist()}"
assert float(end_y.max() - end_y.min()) > 10.0, "the initial modes should cover more than 10 m sideways"
assert float(fan[..., 3].min()) >= 0.0, "the speed gate keeps v >= 0 (no reversing)"
print(f"the fast car's modes end between y = {float(end_y.min()):.1f} m and {float(end_y.max()):.1f} m")


# %% [markdown]
# ## 6. Fitting the learned rows to trajectories: backprop through the solver
#
# **Idea.** The solver is made of differentiable torch operations, so `loss.backward()` flows through every RK4
# step back into the MLP weights $\phi$. The default backend (`ode_backend = "native"`, section 4) is plain torch, so
# autograd keeps the graph of every step; `torchdiffeq.odeint` is used only for dopri5 or `ode_backend =
# "torchdiffeq"`, where `ModelConfig.ode_adjoint = True` would use the memory-light adjoint method instead). We fit a small `NeuralODE` to vehicle tracks:
#
# * **the data**: with `DATA_SOURCE = "auto"` the tracks are recorded ones -- the prediction targets of a
#   ScenarioNet database, cut out by `pcm_lite.data.dataset.ScenarioDataset` (notebook 01) in the target's own frame,
#   so every track starts at $\mathbf{s}(t_H) = (0, 0, 0, v)$. The database is `DATA_DIR`, else the first city
#   of the bundled sample `data/sample/<city>/train`. If there is none, the tracks are **generated** from the
#   bicycle model under a *known* control law (a driver who steers back to the lane centre $y = 0$ and adapts
#   to 12 m/s), plus 5 cm of position noise -- then we can also check that the network recovers the law;
# * **the loss**: mean squared position error over the valid future steps, for the *best* of the $m$ modes of
#   each track (winner-takes-all; notebook 06 explains why not the average). From $(0, 0, 0, v)$ a
#   deterministic field can only produce one future, so with recorded tracks the modes have to share the work:
#   turning left, going straight, braking;
# * **the sizes** are classroom ones (`FIT_*` parameters): $m$ = 6 as in the presets, width 32 instead of 200, 3 s at $\Delta t$ = 0.2 s.

# %%
def recorded_tracks(n):
    # (state0 (N, 4), target (N, 60, 2), mask (N, 60), where) from a ScenarioNet database, or None if none.
    if DATA_DIR:
        folder = Path(DATA_DIR).expanduser()
        folder = folder if folder.is_absolute() else paths.repo_root() / folder  # relative to the repo root
    else:
        cities = sorted(p for p in paths.sample_dir().glob("*/train")
                        if (p / "dataset_summary.pkl").is_file())
        if not cities:
            return None
        folder = cities[0]
    from pcm_lite.data.dataset import ScenarioDataset, collate  # notebook 01

    ds = ScenarioDataset(folder, FeatureConfig(), verbose=False)
    print(ds.report())
    if len(ds) == 0:
        return None
    b = collate([ds[i] for i in range(min(n, len(ds)))])
    return b.state0, b.target, b.target_mask, str(folder)


V_DES, K_Y, K_THETA, TAU = 12.0, 0.15, 1.5, 3.0  # the known driver: lane centre y = 0, desired speed 12 m/s


def control_law(s):
    # The generated driver's (yaw rate, accel): steer back to y = 0, relax the speed towards V_DES.
    x, y, theta, v = s.unbind(-1)
    yaw_rate = (-K_Y * y - K_THETA * torch.sin(theta)).clamp(-0.6, 0.6)  # rad/s
    accel = ((V_DES - v) / TAU).clamp(-3.0, 2.0)  # m/s^2
    return yaw_rate, accel


def generated_tracks(n, g):
    # Tracks of the known driver from random offsets, headings and speeds, rolled out with RK4 at 0.1 s.
    s0 = torch.stack([torch.zeros(n),  # x (m)
                      torch.empty(n).uniform_(-3.5, 3.5, generator=g),  # y: off the lane centre (m)
                      torch.empty(n).uniform_(-0.2, 0.2, generator=g),  # heading (rad)
                      torch.empty(n).uniform_(4, 16, generator=g)], dim=-1)  # speed (m/s); (N, 4)
    states = rollout(lambda s: bicycle_field(s, *control_law(s)), s0, 0.1, 60, "rk4")  # (N, 60, 4)
    target = states[..., :2] + 0.05 * torch.randn(n, 60, 2, generator=g)  # (N, 60, 2): 5 cm noise
    return s0, target, torch.ones(n, 60, dtype=torch.bool), states


gen = torch.Generator().manual_seed(SEED)
rec = recorded_tracks(FIT_TRACKS) if DATA_SOURCE in ("auto", "recorded") else None
if rec is None and DATA_SOURCE == "recorded":
    raise FileNotFoundError(f"DATA_SOURCE = 'recorded' but no database at DATA_DIR = {DATA_DIR!r} or in "
                            f"{paths.sample_dir()} (run `pcm-lite make-data`, or use DATA_SOURCE = 'auto')")
if rec is not None:
    SOURCE = "recorded"
    fit_state0, fit_target, fit_mask, where = rec
    true_states = None
else:
    SOURCE = "control_law"
    fit_state0, fit_target, fit_mask, true_states = generated_tracks(FIT_TRACKS, gen)
    where = "generated by the known control law"
    where += " (no ScenarioNet database found)" if DATA_SOURCE == "auto" else ""
stride = round(FIT_DT / 0.1)  # target step j is at t = (j + 1) * 0.1 s
K = round(FIT_HORIZON_S / FIT_DT)  # fitted output steps
tgt = fit_target[:, stride - 1::stride][:, :K]  # (N, K, 2) at t = FIT_DT, 2 FIT_DT, ...
msk = fit_mask[:, stride - 1::stride][:, :K]  # (N, K)
print(f"{len(tgt)} tracks, {SOURCE}: {where}")
print(f"fitting {K} steps of {FIT_DT} s; {float(msk.float().mean()):.0%} of the steps are valid; "
      f"speeds at t_H {float(fit_state0[:, 3].min()):.1f} .. {float(fit_state0[:, 3].max()):.1f} m/s")


# %%
def best_of_m(rollout_xy, target, mask):
    # Per-track squared error of the best mode: (N,) values and (N,) winner indices.
    se = ((rollout_xy - target[:, None]) ** 2).sum(-1)  # (N, m, K)
    w = mask[:, None].to(se.dtype)  # (N, 1, K)
    per_mode = (se * w).sum(-1) / w.sum(-1).clamp(min=1)  # (N, m): mean over the valid steps
    return per_mode.min(dim=-1)


torch.manual_seed(SEED)
fit_cfg = ModelConfig(num_modes=FIT_MODES, ode_hidden=FIT_HIDDEN, ode_layers=3, ode_method=FIT_METHOD,
                      ode_step=FIT_DT)
fit_node = NeuralODE(fit_cfg, num_steps=K, dt=FIT_DT)
opt = torch.optim.Adam(fit_node.parameters(), lr=LR)
losses, nfes = [], []
t0 = time.perf_counter()
for _ in range(FIT_ITERS):
    pred = fit_node(fit_state0)  # (N, m, K, 4)
    loss = best_of_m(pred[..., :2], tgt, msk).values.mean()  # m^2
    opt.zero_grad()
    loss.backward()  # through every solver step into the MLP weights
    opt.step()
    losses.append(loss.item())
    nfes.append(fit_node.nfe)
fit_seconds = time.perf_counter() - t0
with torch.no_grad():
    fitted = fit_node(fit_state0)  # (N, m, K, 4)
    final_err, winner = best_of_m(fitted[..., :2], tgt, msk)
print(f"{FIT_ITERS} steps in {fit_seconds:.1f} s ({nfes[-1]} evaluations per forward pass)")
print(f"best-of-{FIT_MODES} mean squared error: {losses[0]:.3f} m^2 -> {float(final_err.mean()):.4f} m^2 "
      f"(RMSE {math.sqrt(losses[0]):.2f} m -> {float(final_err.mean().sqrt()):.2f} m)")
print("tracks won by each mode:", torch.bincount(winner, minlength=FIT_MODES).tolist())

# %%
t_fit = FIT_DT * torch.arange(1, K + 1)
fig, axes = plt.subplots(1, 4, figsize=(16, 3.8), gridspec_kw={"width_ratios": [1.2, 1, 1, 1]})
axes[0].semilogy(losses)
axes[0].set_xlabel("Adam step")
axes[0].set_ylabel("best-of-m MSE (m²)")
axes[0].set_title(f"loss ({SOURCE} tracks)")
axes[0].grid(True, which="both", alpha=0.3)
path_len = (tgt.diff(dim=1).norm(dim=-1) * msk[:, 1:]).sum(-1)  # (N,) metres driven in the fitted window
moving = torch.nonzero(path_len > 10.0).flatten()  # standing cars are trivially fitted: skip them
moving = moving if len(moving) >= 3 else torch.arange(len(tgt))
order = moving[torch.argsort(final_err[moving])]
show = order[torch.linspace(0, len(order) - 1, 3).long()]  # best, median and worst of the moving tracks
for ax, n, rank in zip(axes[1:], show.tolist(), ("best", "median", "worst")):
    ok = msk[n]
    ax.plot(tgt[n, ok, 0], tgt[n, ok, 1], "k.", ms=6, label="recorded" if SOURCE == "recorded" else "data")
    for i in range(FIT_MODES):
        lw = 2.5 if i == int(winner[n]) else 0.8
        ax.plot(fitted[n, i, :, 0], fitted[n, i, :, 1], lw=lw, label=f"mode {i}" + (" (best)" * (lw > 1)))
    ax.plot(float(fit_state0[n, 0]), float(fit_state0[n, 1]), "k*", ms=10)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(f"{rank} moving track ({n}): RMSE {float(final_err[n].sqrt()):.2f} m", fontsize=9)
    ax.set_xlabel("x (m)")
axes[1].legend(fontsize=7)
fig.tight_layout()
fig.savefig(FIG_DIR / "02_fit.png", dpi=100)
plt.show()

# %%
assert all(math.isfinite(v) for v in losses), "the loss became NaN/inf: lower LR or FIT_DT"
tail = float(np.mean(losses[-10:]))
assert tail < 0.5 * losses[0], (
    f"backprop through the solver should at least halve the loss, got {losses[0]:.3f} -> {tail:.3f} m^2; "
    "try more FIT_ITERS or a smaller LR")
if SOURCE == "control_law":  # a known law: compare the winner mode's (yaw rate, accel) with it along the data
    with torch.no_grad():
        states = true_states[:, stride - 1::stride][:, :K]  # (N, K, 4) the true states at the fitted times
        s_m = states[:, :, None].expand(-1, -1, FIT_MODES, -1).reshape(-1, FIT_MODES, 4)  # (N K, m, 4)
        yaw_nn, acc_nn = fit_node.dynamics(s_m)  # (N K, m) each
        pick = winner.repeat_interleave(K)[:, None]  # (N K, 1): each track's best mode
        yaw_nn, acc_nn = yaw_nn.gather(1, pick)[:, 0], acc_nn.gather(1, pick)[:, 0]
        yaw_true, acc_true = control_law(states.reshape(-1, 4))
    r_yaw = float(np.corrcoef(yaw_nn, yaw_true)[0, 1])
    r_acc = float(np.corrcoef(acc_nn, acc_true)[0, 1])
    print(f"learned vs true law along the data: corr(yaw rate) = {r_yaw:.3f}, corr(accel) = {r_acc:.3f}")
    assert r_yaw > 0.8, f"the learned yaw rate should follow the known law (corr > 0.8), got {r_yaw:.2f}"
print(f"loss {losses[0]:.3f} -> {tail:.4f} m^2 ({SOURCE} tracks)")


# %% tags=["hide-input"]
rmse = [math.sqrt(v) for v in losses]  # best-of-m RMSE per Adam step (m)
early = min(40, len(rmse)) - 1
wins = torch.bincount(winner, minlength=FIT_MODES)
origin = (f"recorded tracks of `{Path(where).parent.name}`" if SOURCE == "recorded"
          else "tracks of the known driver")
n_idle = int((wins == 0).sum())
idle = (f"{n_idle} of {FIT_MODES} modes win no track and so never receive a gradient (they keep their initial arc)."
        if n_idle else "every mode wins a track here; a mode that won none would never receive a gradient.")
text = f"""
**What you should see.** Here ({len(tgt)} {origin}) the best-of-{FIT_MODES} RMSE falls from {rmse[0]:.1f} m to
{float(final_err.mean().sqrt()):.2f} m in {FIT_ITERS} steps ({rmse[early]:.2f} m after {early + 1}). The best
moving track is fitted by mode {int(winner[show[0]])}; straight tracks are shared by the modes that go straight at
different speeds; the worst tracks are cars whose speed profile no mode matches -- from $(0, 0, 0, v)$ the field
sees only the state, not the road or the traffic, so it cannot know *why* a car accelerates. `tracks won by each
mode`: {idle} That is the price of winner-takes-all, discussed in notebook 06; in PCM the rollouts are only the
*queries*, and the causal attention decoder (notebook 05) corrects them with the scene context.
"""
if SOURCE == "control_law":
    text += f"""
The tracks come from a known driver, and the learned rows follow the hidden law along the data (correlation
{r_yaw:.2f} for the yaw rate and {r_acc:.2f} for the acceleration): the network recovers how the driver steers
from positions alone.
"""
else:
    text += """
With `DATA_SOURCE = "control_law"` the tracks come from a known driver instead; the cell above then also prints
how closely the learned rows follow the hidden law (the correlation of yaw rate and acceleration along the data):
the network recovers how the driver steers from positions alone.
"""
display(Markdown(text + "\n`DATA_DIR` points the same cell at any ScenarioNet database (e.g. your own, "
                 "notebook 10)."))

# %% [markdown]
# ## 7. Exercises
#
# Each exercise has a cell for your code and a check cell right below it. Nothing after the exercises needs your
# solutions.

# %% [markdown]
# **Exercise 1 -- one RK4 step.** Write `my_rk4_step(f, s, dt)` for an autonomous field `f(s) -> ds/dt`:
#
# $$k_1 = f(s),\quad k_2 = f(s + \tfrac{\Delta t}{2} k_1),\quad k_3 = f(s + \tfrac{\Delta t}{2} k_2),\quad
# k_4 = f(s + \Delta t\, k_3),\qquad s_{n+1} = s + \tfrac{\Delta t}{6}(k_1 + 2k_2 + 2k_3 + k_4).$$
#
# The check compares it with the package's `pcm_lite.physics.kinematics.rk4_step` on a field whose controls
# depend on the state; the package's version is shown after the check.

# %% tags=["solution"]
def my_rk4_step(f, s, dt):
    # One classical Runge-Kutta step of ds/dt = f(s) from s (..., 4) over dt seconds.
    ### BEGIN SOLUTION
    k1 = f(s)
    k2 = f(s + 0.5 * dt * k1)
    k3 = f(s + 0.5 * dt * k2)
    k4 = f(s + dt * k3)
    return s + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    ### END SOLUTION


# %% tags=["check"]
g_ex = torch.Generator().manual_seed(1)
s_ex = torch.randn(5, 4, generator=g_ex, dtype=torch.float64)
s_ex[:, 3] += 8.0  # speeds around 8 m/s
f_ex = lambda s: bicycle_field(s, -0.3 * s[..., 1] - torch.sin(s[..., 2]), 0.5 * (10.0 - s[..., 3]))
want = rk4_step(f_ex, s_ex, 0.3)
with forbid(rk4_step, rollout):  # your step must not call the package's
    got = my_rk4_step(f_ex, s_ex, 0.3)
assert got.shape == s_ex.shape, f"a step keeps the state's shape {tuple(s_ex.shape)}, got {tuple(got.shape)}"
assert not torch.allclose(got, euler_step(f_ex, s_ex, 0.3)), "this is an Euler step: RK4 needs k1..k4"
check_close("my_rk4_step vs pcm_lite.physics.kinematics.rk4_step", got, want, rtol=1e-10, atol=1e-10)
print("my_rk4_step OK")

# %% [markdown]
# The package's version, `pcm_lite.physics.kinematics.rk4_step` (what `rollout(..., method="rk4")` has used all
# along):

# %%
show_source(rk4_step)


# %% [markdown]
# **Exercise 2 -- the exact arc, straight lines included.** For constant speed $v$ and yaw rate $\dot\theta$ from
# $(x_0, y_0, \theta_0, v)$ the car moves on a circle of radius $R = v/\dot\theta$. Write
# `arc_exact(s0, yaw_rate, t)` returning the exact positions `(..., len(t), 2)` for states `s0` `(..., 4)`, yaw
# rates `(...)` and times `t` `(n,)`. It must also work for $\dot\theta = 0$ (a straight line), where $v/\dot\theta$
# divides by zero.
#
# *Hint.* The chord from the start to the position at time $t$ has length $2R\sin(\dot\theta t/2) = v t\,
# \frac{\sin(\dot\theta t / 2)}{\dot\theta t/2}$ and points along $\theta_0 + \dot\theta t / 2$.
# `torch.sinc(u)` is $\sin(\pi u)/(\pi u)$, equal to 1 at $u = 0$.

# %% tags=["solution"]
def arc_exact(s0, yaw_rate, t):
    # Exact (x, y) at times t (n,) of constant-speed, constant-yaw-rate motion: (..., n, 2).
    x0, y0, theta0, v = (c[..., None] for c in s0.unbind(-1))  # each (..., 1)
    w = torch.as_tensor(yaw_rate, dtype=s0.dtype)[..., None]  # (..., 1)
    ### BEGIN SOLUTION
    half = 0.5 * w * t  # (..., n): half the heading change
    chord = v * t * torch.sinc(half / math.pi)  # (..., n): 2 R sin(half), finite at w = 0
    direction = theta0 + half
    return torch.stack([x0 + chord * torch.cos(direction), y0 + chord * torch.sin(direction)], dim=-1)
    ### END SOLUTION


# %% tags=["check"]
s0_ex = torch.tensor([[1.0, -2.0, 0.4, 9.0], [0.0, 3.0, -1.0, 5.0], [2.0, 0.0, 2.5, 7.0]],
                     dtype=torch.float64)  # (3, 4)
w_ex = torch.tensor([0.5, -0.3, 0.0], dtype=torch.float64)  # the last one drives straight
t_ex = 0.1 * torch.arange(1, 61, dtype=torch.float64)  # (60,)
with forbid(rollout, rk4_step):  # the exact formula, not a numerical solve
    got = arc_exact(s0_ex, w_ex, t_ex)
assert got.shape == (3, 60, 2), f"expected (..., n, 2) = (3, 60, 2), got {tuple(got.shape)}"
assert torch.isfinite(got).all(), "yaw rate 0 must give a straight line, not NaN/inf (see the sinc hint)"
ref = rollout(lambda s: bicycle_field(s, w_ex, 0.0), s0_ex, 0.01, 600, "rk4")[:, 9::10, :2]  # (3, 60, 2)
check_close("arc_exact vs a fine RK4 rollout", got, ref, atol=1e-6)
check_close("zero yaw rate: x0 + v t cos(theta0)", got[2, :, 0], 2.0 + 7.0 * t_ex * math.cos(2.5))
print("arc_exact OK")


# %% [markdown]
# **Exercise 3 -- the bounded output map.** Write `bounded_controls(u, v, max_yaw_rate, max_accel, v_eps=1.0)`
# that turns the MLP's raw outputs `u` `(..., 2)` and the speed `v` `(...)` into `(theta_dot, v_dot)` the way
# `ModeDynamics.forward` does (the bounded output of section 4): $\dot\theta = \dot\theta_{max}\tanh(u_0)$,
# $a = a_{max}\tanh(u_1)$, and a braking $a < 0$ is multiplied by $\tanh(\max(v, 0)/v_\varepsilon)$. The check
# feeds it the raw outputs of the lite `NeuralODE`'s MLPs and compares with the package; the package's version is
# shown after the check.

# %% tags=["solution"]
def bounded_controls(u, v, max_yaw_rate, max_accel, v_eps=1.0):
    # Raw MLP outputs u (..., 2) and speed v (...) -> (theta_dot, v_dot), each (...).
    ### BEGIN SOLUTION
    theta_dot = max_yaw_rate * torch.tanh(u[..., 0])
    a = max_accel * torch.tanh(u[..., 1])
    gate = torch.tanh(v.clamp(min=0.0) / v_eps)
    v_dot = torch.where(a < 0, a * gate, a)
    return theta_dot, v_dot
    ### END SOLUTION


# %% tags=["check"]
dyn = NeuralODE(ModelConfig()).dynamics  # a fresh lite model (m = 6)
g_ex = torch.Generator().manual_seed(2)
s_ex = torch.randn(8, dyn.m, 4, generator=g_ex) * torch.tensor([20.0, 20.0, 2.0, 3.0])  # (8, m, 4)
s_ex[..., 3] = s_ex[..., 3].abs()  # speeds 0 .. ~9 m/s, some near standstill
with torch.no_grad():
    u_ex = dyn.mlp(dyn.features(s_ex).transpose(0, 1)).transpose(0, 1)  # (8, m, 2) raw outputs
    u_ex[..., 1] -= 1.0  # make many of them brake, so that the speed gate matters
    want_yaw = dyn.max_yaw_rate * torch.tanh(u_ex[..., 0])
    got_yaw, got_vdot = bounded_controls(u_ex, s_ex[..., 3], dyn.max_yaw_rate, dyn.max_accel, dyn.v_eps)
check_close("theta_dot = max_yaw_rate * tanh(u0)", got_yaw, want_yaw)
a_ex = dyn.max_accel * torch.tanh(u_ex[..., 1])
assert (a_ex < 0).any(), "the check needs braking samples"
assert not torch.allclose(got_vdot, a_ex), "braking must fade out near standstill: multiply a < 0 by the gate"
check_close("v_dot with the braking gate",
            got_vdot, torch.where(a_ex < 0, a_ex * torch.tanh(s_ex[..., 3].clamp(min=0) / dyn.v_eps), a_ex))
print("bounded_controls OK")

# %% [markdown]
# **Exercise 4 -- the learned rows as a module.** Write the `forward` of `MyModeDynamics`, a subclass of the
# package's `ModeDynamics` that keeps its weights (`self.mlp`, a `BatchedMLP`) and its helper `self.features`:
# from states `s` `(B, m, 4)` compute the normalised inputs `(B, m, 5)`, run all $m$ MLPs at once
# (`self.mlp` takes `(m, N, in)`: put the modes first, then back), and turn the raw outputs into
# `(theta_dot, v_dot)` with your `bounded_controls` and `self.max_yaw_rate`, `self.max_accel`, `self.v_eps`.
# The check loads the weights of a package `ModeDynamics` into yours (`load_state_dict`) and compares the outputs
# and the gradients of every weight; `ModeDynamics.forward` is switched off while yours runs.

# %% tags=["solution"]
class MyModeDynamics(ModeDynamics):
    def forward(self, s, context=None, batched=True):
        # s (B, m, 4) -> (theta_dot (B, m), v_dot (B, m))
        ### BEGIN SOLUTION
        u = self.mlp(self.features(s).transpose(0, 1)).transpose(0, 1)  # (B, m, 2) raw outputs
        return bounded_controls(u, s[..., 3], self.max_yaw_rate, self.max_accel, self.v_eps)
        ### END SOLUTION


# %% tags=["check"]
torch.manual_seed(SEED + 4)
ref_dyn = ModeDynamics(m=6, hidden=16, layers=3, max_yaw_rate=1.0, max_accel=6.0)
mine_dyn = MyModeDynamics(m=6, hidden=16, layers=3, max_yaw_rate=1.0, max_accel=6.0)
with torch.no_grad():  # other weights than the ones it was built with: a copy of __init__ cannot pass
    for w in ref_dyn.parameters():
        w.normal_(0.0, 0.5)
s_mod = torch.randn(8, 6, 4, generator=torch.Generator().manual_seed(3)) * torch.tensor([20.0, 20.0, 2.0, 4.0])
s_mod[..., 3] = s_mod[..., 3].abs()  # (8, 6, 4) speeds 0 .. ~12 m/s
check_module("MyModeDynamics", mine_dyn, ref_dyn, s_mod)
print("MyModeDynamics matches ModeDynamics with the same weights: outputs and gradients")

# %% [markdown]
# The package's version is `ModeDynamics.forward`: the MLP's raw outputs for all modes, then the same bounded
# output map:

# %%
show_source(ModeDynamics.forward)

# %% [markdown]
# ## Summary
#
# * Eq. (1), the kinematic bicycle model, is `pcm_lite.physics.kinematics.bicycle_field(s, yaw_rate, accel)`
#   (`bicycle_field_steer` for the steering form); Eq. (2), prediction as an initial value problem, is solved by
#   `kinematics.euler_step / rk4_step / rollout` (plain torch, the reference) or `torchdiffeq.odeint`.
# * Euler is first order, RK4 fourth order (slopes -1 and -4 on the error-vs-nfe plot); RK4 at 0.1 s is
#   sub-millimetre on a 20 m circle. dopri5 adapts its steps to a tolerance; its cost (nfe) varies with the field.
# * `pcm_lite.model.neural_ode.NeuralODE(cfg)` holds $m$ dynamics MLPs (`ModeDynamics`, batched in one `baddbmm` per
#   layer; `forward_loop` is the same in a Python loop) with bounded outputs, starts as a fan of arcs, and maps
#   `state0 (B, 4)` to a rollout `(B, m, 60, 4)`; `.nfe` counts the field evaluations.
# * Backprop through the solver fits the learned rows to trajectories; with a known driver it recovers the law.
#
# **Next.** Notebook 03 encodes the scene (Perceiver); notebook 05 uses these rollouts as the decoder's queries
# (`pcm_lite.model.pcm.PCM` calls `NeuralODE` when `ModelConfig.use_ode` is on); notebook 06 explains the
# winner-takes-all loss used above.
#
# ## Further reading
#
# * R. T. Q. Chen, Y. Rubanova, J. Bettencourt, D. Duvenaud, *Neural Ordinary Differential Equations*, NeurIPS
#   2018 -- and the `torchdiffeq` library (https://github.com/rtqichen/torchdiffeq), its `tests/problems.py` for
#   analytic test problems.
# * J. Kong, M. Pfeiffer, G. Schildbach, F. Borrelli, *Kinematic and dynamic vehicle models for autonomous driving
#   control design*, IEEE IV 2015 (the bicycle model and when it is accurate).
# * E. Hairer, S. P. Nørsett, G. Wanner, *Solving Ordinary Differential Equations I*, ch. II (Runge-Kutta methods,
#   Dormand-Prince, step-size control).
# * R. Tumu et al., *Physics constrained motion prediction with uncertainty quantification*, IEEE IV 2023 (a
#   bicycle-model decoder, cited by the paper).
