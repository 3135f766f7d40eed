"""Paths resolved from the package location, so that no code depends on the working directory.

nbval runs notebooks in ``notebooks/``, papermill in the caller's directory: every path the course uses is
derived here instead of from ``'../data'``.
"""

from __future__ import annotations

import os
from pathlib import Path

#: Repository root (the folder that holds ``pcm_lite/``, ``data/``, ``notebooks/``).
REPO_ROOT: Path = Path(__file__).resolve().parent.parent


def repo_root() -> Path:
    """Return the repository root."""
    return REPO_ROOT


def sample_dir() -> Path:
    """Return ``data/sample``, the bundled synthetic ScenarioNet databases (one train/test pair per city)."""
    return REPO_ROOT / "data" / "sample"


def checkpoints_dir() -> Path:
    """Return ``checkpoints/``, the trained lite models that ship with the course (and their records)."""
    return REPO_ROOT / "checkpoints"


def figures_dir() -> Path:
    """Return ``figures/``, the committed static diagrams."""
    return REPO_ROOT / "figures"


def generated_figures_dir() -> Path:
    """Return (and create) ``figures/generated``, the git-ignored folder for figures that code draws."""
    path = REPO_ROOT / "figures" / "generated"
    path.mkdir(parents=True, exist_ok=True)
    return path


def cache_dir() -> Path:
    """Return (and create) the preprocessing/data cache folder.

    ``$PCM_LITE_CACHE`` overrides the default ``<repo>/.cache`` (git-ignored).
    """
    path = Path(os.environ.get("PCM_LITE_CACHE", REPO_ROOT / ".cache"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def results_dir() -> Path:
    """Return (and create) ``results/``, where experiments write tables (git-ignored)."""
    path = REPO_ROOT / "results"
    path.mkdir(parents=True, exist_ok=True)
    return path


def shared_real_dir() -> Path | None:
    """Return ``../shared/scenarionet-real`` (real Waymo scenarios for tests) if present, else ``None``."""
    path = Path(os.environ.get("PCM_LITE_REAL_DATA", REPO_ROOT.parent / "shared" / "scenarionet-real"))
    return path if path.is_dir() else None
