"""The course map and the course's budgets: which notebook teaches what, where the notebooks live.

:data:`COURSE` lists the eleven lessons (number, planned file name, title, paper sections, the ``pcm_lite``
modules each teaches); ``notebooks/README.md`` and notebook 00 show it as :func:`course_map_markdown`.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from pcm_lite import paths

CELL_TIMEOUT_S = 180  #: per-cell limit for nbval / nbclient / papermill in CI
NOTEBOOK_BUDGET_S = 90  #: a notebook's default run on 2 cores
#: how many times CI executes each notebook: nbval (instructor), verify_exercises, nbval (student)
CI_PASSES = 3
SUITE_BUDGET_S = 720  #: every notebook once with its defaults (the whole suite <= 12 minutes)
CI_NOTEBOOK_BUDGET_S = 1500  #: the CI_PASSES executions together, so that CI stays near 30 minutes


@dataclass(frozen=True)
class Lesson:
    """One notebook of the course map (planned name; the file on disk is found by its number)."""

    number: str  #: "00" .. "10"
    slug: str  #: planned file stem, e.g. "02_bicycle_ode"
    title: str
    paper: str  #: sections / equations of the paper it covers
    modules: tuple[str, ...]  #: the pcm_lite modules it teaches, dotted paths such as "physics.kinematics"


#: The course map. ``notebooks/README.md``, notebook 00 and ``pcm-lite course check`` use it.
COURSE: tuple[Lesson, ...] = (
    Lesson(
        "00",
        "00_overview",
        "Overview: the problem, the paper's idea, the course map, environment check",
        "I, III-A, III-B (Fig. 2)",
        ("paths", "utils", "course"),
    ),
    Lesson(
        "01",
        "01_scenarios",
        "Scenarios: ScenarioNet format, cities side by side, agent-centric features",
        "III-A, IV-A",
        (
            "data.scenarionet",
            "data.canonical",
            "data.scenario",
            "data.synthetic",
            "data.features",
            "data.dataset",
            "data.batch",
            "data.viz",
        ),
    ),
    Lesson(
        "02",
        "02_bicycle_ode",
        "Bicycle model and neural ODE: Euler, RK4, dopri5, m modes",
        "III-D, Eq. (1)-(2)",
        ("physics.kinematics", "model.neural_ode", "model.ode_fast"),
    ),
    Lesson(
        "03",
        "03_perceiver_encoder",
        "Perceiver scene encoder: attention, latents, masks, cost",
        "III-C, IV-B",
        ("model.attention", "model.encoder"),
    ),
    Lesson(
        "04",
        "04_disentanglement",
        "Intervention-based disentanglement: SCM, do(Z_M^-), split at k",
        "III-C, Eq. (5)",
        ("model.disentangle",),
    ),
    Lesson(
        "05",
        "05_causal_ode_decoder",
        "CausalODE decoder: rollouts as queries, attention maps",
        "III-D, Eq. (3)-(4)",
        ("model.decoder", "model.pcm"),
    ),
    Lesson(
        "06",
        "06_gmm_loss",
        "GMM loss: bivariate Gaussian NLL, winner-takes-all, stability",
        "III-E, Eq. (6)-(7)",
        ("model.losses",),
    ),
    Lesson(
        "07",
        "07_training",
        "Training PCM on a source city: loss curves, checkpoints",
        "IV-B",
        ("model.pcm", "training.loop", "model.checkpoint", "data.dataset"),
    ),
    Lesson(
        "08",
        "08_zero_shot_eval",
        "Zero-shot evaluation: the four metrics, baselines, datasets that differ, qualitative figure",
        "IV-C, IV-D, IV-E, IV-G",
        (
            "evaluation.metrics",
            "physics.baselines",
            "evaluation.evaluate",
            "data.synthetic.domains",
            "experiments.shipped",
            "experiments.shift",
            "experiments.tables",
            "experiments.figures",
        ),
    ),
    Lesson(
        "09",
        "09_ablations",
        "Ablations and sensitivity: the two components, k and lambda (papermill sweep)",
        "IV-F (ablation and k tables, lambda figure)",
        ("model.pcm", "training.loop", "evaluation.evaluate", "experiments.runs", "course"),
    ),
    Lesson(
        "10",
        "10_your_own_data",
        "Your own ScenarioNet data: conversion, the pipeline on DATA_DIR",
        "IV-A",
        ("data.scenarionet", "data.dataset", "evaluation.evaluate"),
    ),
)


def notebooks_dir() -> Path:
    """Return ``notebooks/`` (resolved from the package, never from the working directory)."""
    return paths.repo_root() / "notebooks"


def manifest_path() -> Path:
    """Return ``notebooks/manifest.json``, the committed list of notebooks with measured run times."""
    return notebooks_dir() / "manifest.json"


def list_notebooks(
    folder: str | os.PathLike | None = None, only: Sequence[str] | None = None, suffix: str = ".ipynb"
) -> list[Path]:
    """The course notebooks ``NN_*.ipynb`` in ``folder`` (default ``notebooks/``), sorted, ``only`` by NN.

    ``suffix=".py"`` lists the jupytext halves ``NN_*.py`` of the pairs instead.
    """
    folder = Path(folder) if folder else notebooks_dir()
    nbs = sorted(p for p in folder.glob(f"[0-9][0-9]_*{suffix}") if p.is_file())
    if only:
        wanted = {str(n).zfill(2) for n in only}
        nbs = [p for p in nbs if p.name[:2] in wanted]
    return nbs


def course_map_markdown(link_prefix: str = "") -> str:
    """The course map as a markdown table (notebook -> paper sections -> pcm_lite modules)."""
    rows = ["| # | notebook | paper | pcm_lite modules |", "| --- | --- | --- | --- |"]
    for les in COURSE:
        mods = ", ".join(f"`{m}`" for m in les.modules)
        rows.append(f"| {les.number} | [{les.title}]({link_prefix}{les.slug}.ipynb) | {les.paper} | {mods} |")
    return "\n".join(rows)
