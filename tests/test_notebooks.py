"""Every course notebook (``notebooks/NN_*.ipynb`` + its jupytext ``NN_*.py``, picked up as they are added):
the pair in sync, hygiene, manifest, and -- marked ``notebooks`` -- execution: nbval on the instructor and the
student versions and notebook 10 on the real ScenarioNet data when it is present. The proof of every exercise
(stub fails, solution passes, package shortcut fails) is in ``tests/test_exercises.py``.

Deselect the executions with ``-m "not notebooks"``; CI (``.ci/run`` -> ``python -m pytest``) runs them all.
"""

from __future__ import annotations

import subprocess

import pytest

from pcm_lite import course, paths

NOTEBOOKS = course.list_notebooks()
IDS = [p.stem for p in NOTEBOOKS]
CHECKS = list(course.CHECKS)
#: every NN_name of a pair half on disk (an .ipynb without its .py, or the reverse, is a failing pair)
PAIRS = sorted({p.stem for p in NOTEBOOKS} | {p.stem for p in course.list_notebooks(suffix=".py")})


def test_there_are_notebooks():
    assert NOTEBOOKS and NOTEBOOKS[0].name == "00_overview.ipynb", NOTEBOOKS
    numbers = [p.name[:2] for p in NOTEBOOKS]
    assert len(numbers) == len(set(numbers)), f"two notebooks share a number: {numbers}"
    assert set(numbers) <= {les.number for les in course.COURSE}, "a notebook outside the course map"


@pytest.mark.parametrize("check", CHECKS)
@pytest.mark.parametrize("nb", NOTEBOOKS, ids=IDS)
def test_hygiene(nb, check):
    problems = course.hygiene_problems(nb)[check]
    assert not problems, f"{nb.name} [{check}]:\n  " + "\n  ".join(problems)


@pytest.mark.parametrize("stem", PAIRS)
def test_pair_in_sync(stem):
    """``NN.ipynb`` and ``NN.py`` exist and hold the same cells (type, source, tags), read with jupytext."""
    problems = course.pair_problems(course.notebooks_dir() / f"{stem}.ipynb")
    assert not problems, f"{stem}: the jupytext pair differs:\n  " + "\n  ".join(problems)


# ---------------------------------------------------------------------------------------------------------
# manifest


def test_manifest_lists_every_notebook():
    man = course.load_manifest()
    timed = {e["notebook"]: e for e in man["notebooks"]}
    skipped = {e["notebook"]: e["reason"] for e in man["NOT_RUN"]}
    for nb in NOTEBOOKS:
        if nb.name in skipped:
            assert skipped[nb.name].strip(), f"{nb.name} is in NOT_RUN without a reason"
            continue
        assert nb.name in timed, (
            f"{nb.name} has no measured run time: run `pcm-lite course run --only {nb.name[:2]}`"
        )
        entry = timed[nb.name]
        assert entry["seconds"] > 0
        assert entry["parameters"] == course.parameters_of(course.load(nb), nb.name), (
            f"{nb.name}: defaults changed since it was timed: run `pcm-lite course run --only {nb.name[:2]}`"
        )
    stale = set(timed) - {nb.name for nb in NOTEBOOKS}
    assert not stale, f"manifest lists notebooks that do not exist: {stale}"


def test_manifest_within_budget():
    man = course.load_manifest()
    slow = {e["notebook"]: e["seconds"] for e in man["notebooks"] if e["seconds"] > course.NOTEBOOK_BUDGET_S}
    assert not slow, f"notebooks over {course.NOTEBOOK_BUDGET_S} s with default parameters: {slow}"
    total = sum(e["seconds"] for e in man["notebooks"])
    budget = course.SUITE_BUDGET_S
    assert total <= budget, f"the suite takes {total:.0f} s, over the course's {budget} s"
    assert course.CI_PASSES * total <= course.CI_NOTEBOOK_BUDGET_S, (
        f"CI runs each notebook {course.CI_PASSES} times: {course.CI_PASSES} x {total:.0f} s exceeds the "
        f"{course.CI_NOTEBOOK_BUDGET_S} s CI budget; make the defaults smaller (FULL=True: papermill)"
    )


# ---------------------------------------------------------------------------------------------------------
# execution (marked: deselect with -m "not notebooks")


def _pytest_nbval(folder, timeout_s):
    cmd = course.nbval_command(folder)
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=folder, timeout=timeout_s)
    return proc.returncode, " ".join(cmd[2:]), proc.stdout[-6000:] + proc.stderr[-3000:]


def _suite_timeout():
    return 60 + 3 * course.NOTEBOOK_BUDGET_S * max(1, len(NOTEBOOKS))


@pytest.mark.notebooks
def test_nbval_lax_instructor_notebooks():
    """``pytest --nbval-lax notebooks/`` (cwd notebooks/, as in JupyterLab): every cell runs without error."""
    rc, cmd, out = _pytest_nbval(course.notebooks_dir(), _suite_timeout())
    assert rc == 0, f"{cmd} failed:\n{out}"


@pytest.mark.notebooks
def test_nbval_lax_student_version(tmp_path_factory):
    """The student build runs under nbval: stubs and their checks raise (tagged raises-exception), rest runs.

    It is built into a temporary folder outside the repository, which also proves no notebook depends on its
    own location or the working directory.
    """
    out = tmp_path_factory.mktemp("student")
    course.build_student(out)
    rc, cmd, log = _pytest_nbval(out, _suite_timeout())
    assert rc == 0, (
        f"{cmd} failed. A cell after an exercise must not use names that only the solution "
        f"defines (students run it unsolved):\n{log}"
    )


@pytest.mark.notebooks
@pytest.mark.real
def test_notebook_10_on_real_scenarionet(tmp_path):
    """Notebook 10 with DATA_DIR = the real ScenarioNet folder (papermill; skipped when either is absent)."""
    nbs = course.list_notebooks(only=["10"])
    if not nbs:
        pytest.skip("notebook 10 is not written yet")
    real = paths.shared_real_dir()
    if real is None:
        pytest.skip("no real ScenarioNet folder (paths.shared_real_dir())")
    defaults = course.parameters_of(course.load(nbs[0]), nbs[0].name)
    assert "DATA_DIR" in defaults, f"{nbs[0].name} must take a DATA_DIR parameter"
    rec = course.run_notebook(nbs[0], tmp_path / nbs[0].name, {"DATA_DIR": str(real)}, cwd=tmp_path)
    assert rec.ok, f"{nbs[0].name} on {real}: {rec.error}"
