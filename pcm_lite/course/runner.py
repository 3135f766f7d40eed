"""Batch runs of the notebooks: papermill with the course's defaults, timings, ``notebooks/manifest.json``.

:func:`run_notebooks` is ``pcm-lite course run``; :func:`update_manifest` records default-parameter runs;
:func:`environment_report` describes the machine (notebook 00 shows it, the manifest records it);
:func:`nbval_command` is the ``pytest --nbval-lax`` line CI uses.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import papermill as pm
import torch
from nbformat import NotebookNode

import pcm_lite
from pcm_lite import paths
from pcm_lite.course.catalog import (
    CELL_TIMEOUT_S,
    CI_NOTEBOOK_BUDGET_S,
    CI_PASSES,
    COURSE,
    NOTEBOOK_BUDGET_S,
    SUITE_BUDGET_S,
    list_notebooks,
    manifest_path,
    notebooks_dir,
)
from pcm_lite.course.hygiene import parameters_of, typed_parameter
from pcm_lite.course.notebook_io import cell_error, load, tags_of
from pcm_lite.utils import atomic_write_text

try:
    import torchdiffeq
except ImportError:  # environment_report says so; notebook 00 tells the learner how to install it
    torchdiffeq = None


def nbval_command(*targets) -> list[str]:
    """The ``pytest --nbval-lax`` command line CI uses on notebooks or folders (per-cell timeout included)."""
    return [
        sys.executable, "-m", "pytest", "-q", "-rf", "-p", "no:cacheprovider", "--nbval-lax",
        f"--nbval-cell-timeout={CELL_TIMEOUT_S}", *map(str, targets),
    ]


def python_executable() -> str:
    """The interpreter running pcm-lite (used for nbval subprocesses)."""
    return sys.executable


def environment_report() -> dict:
    """Versions, cores, threads and data folders of this machine (notebook 00; the manifest)."""
    tdq = None if torchdiffeq is None else getattr(torchdiffeq, "__version__", "installed")
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    sample = paths.sample_dir()
    cities = sorted(p.name for p in sample.iterdir() if p.is_dir()) if sample.is_dir() else []
    real = paths.shared_real_dir()
    return {
        "python": platform.python_version(),
        "platform": platform.platform(terse=True),
        "torch": torch.__version__,
        "torchdiffeq": tdq,
        "cpu_cores": cores,
        "torch_threads": torch.get_num_threads(),
        "pcm_lite": pcm_lite.__version__,
        "repo_root": str(paths.repo_root()),
        "sample_cities": cities,
        "real_data": str(real) if real else None,
    }


@dataclass
class RunRecord:
    """One papermill run of one notebook."""

    notebook: str  #: file name
    seconds: float
    parameters: dict  #: the effective parameters (defaults + overrides)
    overrides: dict  #: what was passed with -p
    output: str  #: the executed notebook
    ok: bool = True
    error: str = ""


def _allowed_errors_only(nb: NotebookNode) -> bool:
    errors = [c for c in nb.cells if c.cell_type == "code" and cell_error(c)]
    return all("raises-exception" in tags_of(c) for c in errors)


def run_notebook(
    src: str | os.PathLike,
    out: str | os.PathLike,
    parameters: dict | None = None,
    cwd: str | os.PathLike | None = None,
    timeout: int = CELL_TIMEOUT_S,
    kernel_name: str = "python3",
) -> RunRecord:
    """Run one notebook with papermill (``cwd`` defaults to the notebook's folder) and time it.

    papermill reports every error output as a failure, even in a ``raises-exception`` cell; such runs are
    accepted here when every error sits in a cell tagged ``raises-exception``.
    """
    src, out = Path(src), Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    nb = load(src)
    defaults = parameters_of(nb, str(src))
    overrides = dict(parameters or {})
    unknown = sorted(set(overrides) - set(defaults))
    if unknown:
        raise ValueError(f"{src.name}: unknown parameter(s) {unknown}; it declares {sorted(defaults)}")
    overrides = {k: typed_parameter(k, v, defaults[k], src.name) for k, v in overrides.items()}
    t0 = time.perf_counter()
    ok, error = True, ""
    try:
        pm.execute_notebook(
            str(src),
            str(out),
            parameters=overrides,
            kernel_name=kernel_name,
            cwd=str(cwd or src.parent),
            progress_bar=False,
            log_output=False,
            request_save_on_cell_execute=False,
            execution_timeout=timeout,
        )
    except pm.PapermillExecutionError as err:
        if not (out.is_file() and _allowed_errors_only(load(out))):
            ok, error = False, f"cell {err.exec_count}: {err.ename}: {str(err.evalue)[:300]}"
    seconds = time.perf_counter() - t0
    return RunRecord(src.name, round(seconds, 1), {**defaults, **overrides}, overrides, str(out), ok, error)


def load_manifest(path: str | os.PathLike | None = None) -> dict:
    """Read ``notebooks/manifest.json`` (an empty manifest if it does not exist)."""
    path = Path(path) if path else manifest_path()
    if not path.is_file():
        return {"notebooks": [], "NOT_RUN": []}
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _not_run(present: set[str]) -> list[dict]:
    out = [
        {"notebook": f"{les.slug}.ipynb", "reason": "not written yet (planned in the course map)"}
        for les in COURSE
        if les.number not in present
    ]
    out.append(
        {
            "notebook": "10_your_own_data.ipynb on the real ScenarioNet data ($PCM_LITE_REAL_DATA)",
            "reason": "real data is not bundled; the tests run it (tests/test_notebooks.py) only when the "
            "folder exists, and it is not timed here",
        }
    )
    return out


def update_manifest(
    records: Sequence[RunRecord],
    path: str | os.PathLike | None = None,
    folder: str | os.PathLike | None = None,
) -> dict:
    """Merge successful default-parameter runs into the manifest; refresh NOT_RUN; write it atomically."""
    path = Path(path) if path else manifest_path()
    man = load_manifest(path)
    entries = {e["notebook"]: e for e in man.get("notebooks", [])}
    env = environment_report()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    for r in records:
        if r.ok and not r.overrides:
            entries[r.notebook] = {
                "notebook": r.notebook,
                "seconds": r.seconds,
                "parameters": r.parameters,
                "measured": time.strftime("%Y-%m-%d"),
                "machine": f"{env['cpu_cores']} cores, {env['torch_threads']} torch threads, "
                f"torch {env['torch']}, python {env['python']}",
                "load_avg_1min": round(load, 2),  # other work on the machine makes every time longer
            }
    existing = {p.name for p in list_notebooks(folder)}
    entries = {k: v for k, v in entries.items() if k in existing}
    man = {
        "about": "Measured run time of each notebook with its default parameters (pcm-lite course run). "
        f"Budget: <= {NOTEBOOK_BUDGET_S} s each and <= {SUITE_BUDGET_S} s for the suite on 2 cores; CI "
        f"executes each notebook {CI_PASSES} times (nbval, verify_exercises, student nbval) within "
        f"{CI_NOTEBOOK_BUDGET_S} s in all.",
        "total_seconds": round(sum(e["seconds"] for e in entries.values()), 1),
        "notebooks": [entries[k] for k in sorted(entries)],
        "NOT_RUN": _not_run({k[:2] for k in existing}),
    }
    atomic_write_text(path, json.dumps(man, indent=2) + "\n")
    return man


def run_notebooks(
    out_dir: str | os.PathLike,
    only: Sequence[str] | None = None,
    parameters: dict | None = None,
    cwd: str | os.PathLike | None = None,
    folder: str | os.PathLike | None = None,
    timeout: int = CELL_TIMEOUT_S,
    log=print,
) -> list[RunRecord]:
    """Run every (or ``only`` the chosen) notebook with papermill into ``out_dir``.

    A parameter is passed to the notebooks that declare it; naming one that no chosen notebook declares is an
    error (a typo must not be silently ignored).
    """
    nbs = list_notebooks(folder, only)
    if not nbs:
        raise FileNotFoundError(f"no notebooks {list(only or [])} in {folder or notebooks_dir()}")
    parameters = dict(parameters or {})
    declared = {p.name: parameters_of(load(p), str(p)) for p in nbs}
    unused = [k for k in parameters if not any(k in d for d in declared.values())]
    if unused:
        raise ValueError(f"parameter(s) {unused} are declared by none of {[p.name for p in nbs]}")
    records = []
    for p in nbs:
        ov = {k: v for k, v in parameters.items() if k in declared[p.name]}
        log(f"running {p.name} {ov or ''} ...")
        rec = run_notebook(p, Path(out_dir) / p.name, ov, cwd=cwd, timeout=timeout)
        log(
            f"  {'ok' if rec.ok else 'FAILED'} in {rec.seconds:.1f} s"
            + (f" -- {rec.error}" if rec.error else "")
        )
        records.append(rec)
    return records


def format_table(rows: Sequence[dict], columns: Sequence[str] | None = None) -> str:
    """A markdown table of ``rows`` (floats with 3 decimals)."""
    if not rows:
        return "(no rows)"
    columns = list(columns or rows[0].keys())
    fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join(lines)

