"""The student version of a notebook (nbgrader's ``ClearSolutions``) and nbgrader cell metadata.

``### BEGIN SOLUTION`` .. ``### END SOLUTION`` becomes ``# YOUR CODE HERE`` + ``raise NotImplementedError()``,
``instructor`` cells are dropped, outputs stripped; the stubs and their checks are tagged
``raises-exception`` so that "Run All" (and nbval) carry on past an unsolved exercise.
"""

from __future__ import annotations

import copy
import os
import re
from collections.abc import Sequence
from pathlib import Path

from nbformat import NotebookNode

from pcm_lite.course.catalog import list_notebooks
from pcm_lite.course.hygiene import (
    BEGIN_SOLUTION,
    END_SOLUTION,
    exercise_name,
    exercise_pairs,
    solution_problems,
)
from pcm_lite.course.notebook_io import load, save, strip, tags_of

#: nbgrader's default Python stub and text stub.
CODE_STUB = "# YOUR CODE HERE\nraise NotImplementedError()"
TEXT_STUB = "YOUR ANSWER HERE"
#: nbgrader's delimiters of the part of a check cell that learners do not see (graded all the same)
BEGIN_HIDDEN = "### BEGIN HIDDEN TESTS"
END_HIDDEN = "### END HIDDEN TESTS"
#: a check cell's points: a line ``# points: 2`` (default 1)
POINTS_RE = re.compile(r"^\s*#\s*points\s*[:=]\s*(\d+(?:\.\d+)?)\s*$", re.MULTILINE)


def points_of(source: str) -> float:
    """The points of a check cell: its ``# points: N`` line, else 1."""
    m = POINTS_RE.search(source)
    return float(m.group(1)) if m else 1.0


def hide_tests(source: str) -> str:
    """``source`` without its ``### BEGIN HIDDEN TESTS`` .. ``### END HIDDEN TESTS`` regions (as nbgrader)."""
    out, inside = [], False
    for line in source.split("\n"):
        if BEGIN_HIDDEN in line:
            inside = True
        elif END_HIDDEN in line:
            inside = False
        elif not inside:
            out.append(line)
    return "\n".join(out)


def stub_source(source: str, stub: str = CODE_STUB) -> str:
    """Replace each solution region by ``stub``, indented like its ``### BEGIN SOLUTION`` line (nbgrader).

    Code before and after the region is kept. Raises ``ValueError`` on missing or nested delimiters.
    """
    problems = solution_problems(source)
    if problems:
        raise ValueError("; ".join(problems))
    out, inside = [], False
    for line in source.split("\n"):
        if BEGIN_SOLUTION in line:
            inside = True
            indent = re.match(r"\s*", line).group(0)
            out += [indent + s for s in stub.split("\n")]
        elif END_SOLUTION in line:
            inside = False
        elif not inside:
            out.append(line)
    return "\n".join(out)


def student_notebook(nb: NotebookNode, where: str = "notebook") -> NotebookNode:
    """The student version of ``nb``: solution stubs, no ``instructor`` cells, no hidden tests, no outputs.

    Stub cells and the check cell after each stub are tagged ``raises-exception``: nbval (CI), nbclient and
    JupyterLab's "Run All" then carry on past an unsolved exercise, so every other cell still runs.
    """
    nb = strip(nb)
    cells = []
    pairs = dict(exercise_pairs(nb))
    raise_next = set()
    for i, cell in enumerate(nb.cells):
        tags = tags_of(cell)
        if "instructor" in tags:
            continue
        cell = copy.deepcopy(cell)
        if "solution" in tags:
            try:
                cell.source = stub_source(cell.source, CODE_STUB if cell.cell_type == "code" else TEXT_STUB)
            except ValueError as err:
                raise ValueError(f"{where}: cell {i}: {err}") from None
            if cell.cell_type == "code":
                tags.append("raises-exception")
                if pairs.get(i) is not None:
                    raise_next.add(pairs[i])
        if "check" in tags:
            cell.source = hide_tests(cell.source)
        if i in raise_next and "raises-exception" not in tags:
            tags.append("raises-exception")
        if tags:
            cell.metadata["tags"] = tags
        cells.append(cell)
    nb.cells = cells
    return nb


def build_student(
    out_dir: str | os.PathLike, notebooks: Sequence[str | os.PathLike] | None = None
) -> list[Path]:
    """Write the student version of each notebook (default: every course notebook) into ``out_dir``.

    Markdown images that point into ``../figures`` keep working when ``out_dir`` is a sibling of ``figures/``;
    the code never depends on the folder (it resolves everything through :mod:`pcm_lite.paths`).
    """
    out_dir = Path(out_dir)
    written = []
    for src in notebooks if notebooks is not None else list_notebooks():
        src = Path(src)
        nb = student_notebook(load(src), where=str(src))
        written.append(save(nb, out_dir / src.name))
    return written


def nbgrader_notebook(nb: NotebookNode) -> NotebookNode:
    """A copy of the instructor notebook with nbgrader cell metadata, for ``nbgrader generate_assignment``.

    ``solution`` -> autograded answer (``solution: true``); ``check`` -> autograder tests (``grade: true``,
    locked, :func:`points_of` points; its hidden-test regions stay, nbgrader removes them from the release);
    ``instructor`` cells are removed (nbgrader has no such type); other cells carry no nbgrader metadata.
    Grade ids are ``<exercise name>`` / ``test-<exercise name>`` (the cell index added where a name repeats),
    so that a rebuild after an edit keeps them. :func:`pcm_lite.course.notebook_io.save` keeps the metadata.
    """
    nb = strip(nb)
    nb.cells = [c for c in nb.cells if "instructor" not in tags_of(c)]
    checks = {c: s for s, c in exercise_pairs(nb) if c is not None}
    used: set[str] = set()

    def grade_id(base: str, i: int) -> str:
        gid = re.sub(r"[^A-Za-z0-9_-]", "-", base) or f"cell-{i:03d}"
        gid = gid if gid not in used else f"{gid}-{i:03d}"
        used.add(gid)
        return gid

    for i, cell in enumerate(nb.cells):
        tags = tags_of(cell)
        meta = {"schema_version": 3, "locked": False, "solution": False, "grade": False, "task": False}
        if "solution" in tags:
            meta.update(solution=True, grade_id=grade_id(exercise_name(cell.source) or f"cell-{i:03d}", i))
        elif "check" in tags:
            name = exercise_name(nb.cells[checks[i]].source) if i in checks else ""
            meta.update(grade=True, locked=True, points=points_of(cell.source),
                        grade_id=grade_id(f"test-{name}" if name else f"test-cell-{i:03d}", i))
        else:
            continue
        cell.metadata["nbgrader"] = meta
    return nb
