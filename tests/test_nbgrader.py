"""nbgrader's own tools on the course: ``pcm-lite course nbgrader`` -> ``nbgrader generate_assignment`` ->
``nbgrader autograde`` in a temporary course folder, on a solved and an unsolved submission of notebook 00.

The solved submission (the release with the instructor's solutions put back by grade id) must get full marks,
the unsolved one (the release as handed out) zero.
Marked ``notebooks``: autograde executes the notebook twice.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import nbformat
import pytest

from pcm_lite import course

NOTEBOOK = "00_overview.ipynb"


def _run(args, cwd):
    proc = subprocess.run(args, cwd=cwd, capture_output=True, text=True, timeout=600)
    what = " ".join(map(str, args))
    assert proc.returncode == 0, f"{what} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


def _submit(release: Path, source: Path, out: Path, solved: bool) -> None:
    nb = nbformat.read(str(release), as_version=4)
    if solved:
        answers = {
            c.metadata["nbgrader"]["grade_id"]: c.source
            for c in nbformat.read(str(source), as_version=4).cells
            if c.metadata.get("nbgrader", {}).get("solution")
        }
        for c in nb.cells:
            gid = c.metadata.get("nbgrader", {}).get("grade_id")
            if c.metadata.get("nbgrader", {}).get("solution"):
                c.source = answers[gid]
    out.parent.mkdir(parents=True)
    nbformat.write(nb, str(out))


@pytest.mark.notebooks
def test_nbgrader_generate_assignment_and_autograde(tmp_path):
    pytest.importorskip("nbgrader", reason="nbgrader is in the dev extra")
    from nbgrader.api import Gradebook

    (tmp_path / "nbgrader_config.py").write_text(
        "c = get_config()\n"
        f"c.CourseDirectory.root = {str(tmp_path)!r}\n"
        "c.CourseDirectory.course_id = 'pcm-lite'\n"
        f"c.ExecutePreprocessor.timeout = {course.CELL_TIMEOUT_S}\n"
    )
    src = course.save(course.nbgrader_notebook(course.load(course.notebooks_dir() / NOTEBOOK)),
                      tmp_path / "source" / "ps1" / NOTEBOOK)
    meta = [c.metadata.get("nbgrader") for c in course.load(src).cells if c.metadata.get("nbgrader")]
    assert meta and all(m["grade_id"] for m in meta), "save() must keep the nbgrader metadata"
    nbgrader = [sys.executable, "-m", "nbgrader"]
    _run([*nbgrader, "generate_assignment", "ps1", "--force"], tmp_path)
    release = tmp_path / "release" / "ps1" / NOTEBOOK
    assert release.is_file()
    assert "### BEGIN SOLUTION" not in release.read_text(), "nbgrader removed the solutions"
    _submit(release, src, tmp_path / "submitted" / "solved" / "ps1" / NOTEBOOK, solved=True)
    _submit(release, src, tmp_path / "submitted" / "unsolved" / "ps1" / NOTEBOOK, solved=False)
    _run([*nbgrader, "autograde", "ps1", "--create", "--force"], tmp_path)
    n_checks = sum(1 for m in meta if m["grade"])
    with Gradebook(f"sqlite:///{tmp_path / 'gradebook.db'}", course_id="pcm-lite") as gb:
        solved = gb.find_submission("ps1", "solved")
        unsolved = gb.find_submission("ps1", "unsolved")
        assert solved.max_score == sum(m["points"] for m in meta if m["grade"]) and n_checks >= 2
        assert solved.score == solved.max_score, f"solutions: {solved.score}/{solved.max_score}"
        assert unsolved.score == 0, f"stubs: {unsolved.score}/{unsolved.max_score}"
