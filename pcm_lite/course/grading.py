"""Exercise verification and grading: every ``check`` cell fails on the stub and passes with the solution.

:func:`verify_exercises` proves it in one fresh kernel per notebook (CI runs it for every notebook);
:func:`grade` scores a student's notebook with the instructor's check cells put back by cell id, with points
and hidden tests; :func:`write_gradebook` writes the scores as CSV.
"""

from __future__ import annotations

import copy
import csv
import io
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import nbformat
from nbclient import NotebookClient
from nbclient.exceptions import CellTimeoutError, DeadKernelError
from nbformat import NotebookNode

from pcm_lite.course.catalog import CELL_TIMEOUT_S
from pcm_lite.course.hygiene import exercise_name, exercise_pairs
from pcm_lite.course.notebook_io import cell_error, load, stable_ids, strip, tags_of
from pcm_lite.course.shortcuts import SHORTCUTS
from pcm_lite.course.student import points_of, stub_source, student_notebook
from pcm_lite.utils import atomic_write_text


@dataclass
class ExerciseResult:
    """What happened to one exercise in :func:`verify_exercises` (``None`` = the cell did not raise)."""

    solution_cell: int
    check_cell: int | None
    stub_error: str | None = None  #: error raised by the stub cell itself (often NotImplementedError)
    check_error_on_stub: str | None = (
        None  #: error raised by the check cell after the stub (must not be None)
    )
    solution_error: str | None = None  #: must be None
    check_error_on_solution: str | None = None  #: must be None
    name: str = ""  #: what the exercise defines (:func:`pcm_lite.course.hygiene.exercise_name`)
    shortcut: bool = False  #: a package-calling shortcut (:mod:`pcm_lite.course.shortcuts`) was run
    check_error_on_shortcut: str | None = None  #: error of the check on the shortcut (must not be None)

    @property
    def ok(self) -> bool:
        """The check failed on the stub and passed with the solution."""
        return (
            self.check_cell is not None
            and self.check_error_on_stub is not None
            and (not self.shortcut or self.check_error_on_shortcut is not None)
            and self.solution_error is None
            and self.check_error_on_solution is None
        )


@dataclass
class ExerciseReport:
    """Result of :func:`verify_exercises` for one notebook."""

    path: str
    seconds: float = 0.0
    exercises: list[ExerciseResult] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """No problem anywhere (and at least one exercise)."""
        return not self.problems and bool(self.exercises) and all(e.ok for e in self.exercises)

    def summary(self) -> str:
        """One line per exercise plus every problem."""
        lines = [
            f"{self.path}: {len(self.exercises)} exercises, {self.seconds:.1f} s, "
            f"{'OK' if self.ok else 'FAILED'}"
        ]
        for e in self.exercises:
            lines.append(
                f"  cells {e.solution_cell}/{e.check_cell} {e.name}: stub -> {e.stub_error or 'no error'}, "
                f"check on stub -> {e.check_error_on_stub or 'PASSED (bad)'}, "
                + (f"check on the package shortcut -> {e.check_error_on_shortcut or 'PASSED (bad)'}, "
                   if e.shortcut else "")
                + f"solution -> {e.solution_error or 'ok'}, check -> {e.check_error_on_solution or 'ok'}"
            )
        lines += [f"  problem: {p}" for p in self.problems]
        return "\n".join(lines)



def verify_exercises(
    nb_path: str | os.PathLike,
    timeout: int = CELL_TIMEOUT_S,
    kernel_name: str = "python3",
    cwd: str | os.PathLike | None = None,
    parameters: dict | None = None,
    shortcuts: dict[int, str] | None = None,
) -> ExerciseReport:
    """Prove that every ``check`` cell fails on the student stub and passes with the solution, in one kernel.

    The notebook runs top to bottom once in a fresh kernel (cwd: the notebook's folder unless ``cwd``). At
    each exercise four cells run instead of two:

    1. the stub (the student version of the solution cell) -- it may raise (NotImplementedError) or not
       (when the region sits inside a ``def``);
    2. the check cell -- it MUST raise, else it does not test the exercise;
    3. the package shortcut, when the exercise has one (``shortcuts``: solution cell index -> source; default
       :data:`pcm_lite.course.shortcuts.SHORTCUTS` for the notebook's number), then the check -- it MUST
       raise: a "solution" that only calls the package's reference does not pass;
    4. the original solution -- must not raise;
    5. the check cell again -- must not raise.

    So later cells see the real solution, and the cost is one run of the notebook plus four to six cells per
    exercise (rather than one instructor run and one run per exercise). Any other cell that raises is a
    problem unless tagged ``raises-exception``; execution stops at the first such error (later cells would
    only cascade). ``parameters`` are injected after the parameters cell, like papermill.
    """
    nb_path = Path(nb_path)
    nb = strip(load(nb_path))
    report = ExerciseReport(path=str(nb_path))
    if parameters:
        pidx = next((i for i, c in enumerate(nb.cells) if "parameters" in tags_of(c)), None)
        if pidx is None:
            report.problems.append("parameters given but the notebook has no parameters cell")
            return report
        injected = "\n".join(f"{k} = {v!r}" for k, v in parameters.items())
        nb.cells.insert(pidx + 1, nbformat.v4.new_code_cell(injected))
    pairs = dict(exercise_pairs(nb))
    if not pairs:
        report.problems.append("no solution cells")
    if shortcuts is None:
        shortcuts = {i: SHORTCUTS[key] for i in pairs
                     if (key := (nb_path.name[:2], exercise_name(nb.cells[i].source))) in SHORTCUTS}
    checks = {c: s for s, c in pairs.items() if c is not None}
    client = NotebookClient(
        nb,
        timeout=timeout,
        kernel_name=kernel_name,
        allow_errors=True,
        resources={"metadata": {"path": str(cwd or nb_path.parent)}},
    )
    t0 = time.perf_counter()

    def run(cell: NotebookNode, index: int) -> str | None:
        cell = copy.deepcopy(cell)
        client.execute_cell(cell, index)
        return cell_error(cell)

    try:
        with client.setup_kernel():
            for i, cell in enumerate(nb.cells):
                if cell.cell_type != "code" or i in checks:
                    continue  # check cells run with their solution
                if i in pairs:
                    res = ExerciseResult(solution_cell=i, check_cell=pairs[i],
                                         name=exercise_name(cell.source), shortcut=i in shortcuts)
                    report.exercises.append(res)
                    stub = copy.deepcopy(cell)
                    stub.source = stub_source(cell.source)
                    res.stub_error = run(stub, i)
                    if res.check_cell is None:
                        report.problems.append(f"cell {i}: solution without a check cell")
                        res.solution_error = run(cell, i)
                        continue
                    check = nb.cells[res.check_cell]
                    res.check_error_on_stub = run(check, res.check_cell)
                    if res.check_error_on_stub is None:
                        report.problems.append(
                            f"cell {res.check_cell}: check PASSES on the stub of cell {i} "
                            "(does it test a name defined before the exercise?)"
                        )
                    if res.shortcut:
                        cheat = copy.deepcopy(cell)
                        cheat.source = shortcuts[i]
                        run(cheat, i)
                        res.check_error_on_shortcut = run(check, res.check_cell)
                        if res.check_error_on_shortcut is None:
                            report.problems.append(
                                f"cell {res.check_cell}: check PASSES when the solution only calls the "
                                "package (run the learner's code inside utils.forbid(...)): "
                                f"{shortcuts[i][:80]!r}"
                            )
                    res.solution_error = run(cell, i)
                    if res.solution_error:
                        report.problems.append(f"cell {i}: solution raises {res.solution_error}")
                    res.check_error_on_solution = run(check, res.check_cell)
                    if res.check_error_on_solution:
                        report.problems.append(
                            f"cell {res.check_cell}: check FAILS with the solution: "
                            f"{res.check_error_on_solution}"
                        )
                    continue
                err = run(cell, i)
                if err and "raises-exception" not in tags_of(cell):
                    report.problems.append(f"cell {i}: {err}")
                    break
    except (CellTimeoutError, DeadKernelError, TimeoutError) as err:
        report.problems.append(f"{type(err).__name__}: {str(err)[:300]}")
    report.seconds = time.perf_counter() - t0
    return report


def instructor_checks(source: str | os.PathLike) -> dict[str, tuple[str, float]]:
    """The instructor's check cells of a notebook by the cell id they carry in the student version.

    ``{id: (full check source, hidden tests included; points)}``. The student version's ids are a hash of each
    cell (:func:`pcm_lite.course.notebook_io.stable_ids`), so the copy a learner was handed and this rebuild
    agree, and :func:`grade` can put the instructor's checks back into a submission.
    """
    nb = strip(load(source))
    kept = [c for c in nb.cells if "instructor" not in tags_of(c)]
    handed = stable_ids(student_notebook(nb, where=str(source)))
    return {
        stu["id"]: (full.source, points_of(full.source))
        for full, stu in zip(kept, handed.cells)
        if "check" in tags_of(full)
    }


def grade(
    nb_path: str | os.PathLike,
    timeout: int = CELL_TIMEOUT_S,
    cwd: str | os.PathLike | None = None,
    source: str | os.PathLike | None = None,
) -> list[dict]:
    """Run a (student's) notebook top to bottom in a fresh kernel and score each check cell.

    With ``source`` (the instructor notebook), every check cell is first replaced, by cell id, with the
    instructor's version (:func:`instructor_checks`, hidden tests included), so a submission that rewrote or
    deleted its checks scores as if it had not; without it, the submission's own ``check`` cells are run.
    Errors never stop the run (``allow_errors``), so every exercise is graded. One dict per check:
    ``{"cell", "id", "points", "max_points", "passed", "error"}`` (``cell`` None for a deleted check).
    """
    nb_path = Path(nb_path)
    nb = strip(load(nb_path))
    nb.nbformat_minor = max(nb.nbformat_minor, 5)
    wanted = instructor_checks(source) if source is not None else None
    if wanted is not None:
        for cell in nb.cells:
            if cell.get("id") in wanted:
                cell.cell_type, cell.source = "code", wanted[cell["id"]][0]
                cell.setdefault("outputs", [])
                cell.setdefault("execution_count", None)
                cell.metadata["tags"] = sorted(set(tags_of(cell)) | {"check"})
    client = NotebookClient(
        nb,
        timeout=timeout,
        kernel_name="python3",
        allow_errors=True,
        resources={"metadata": {"path": str(cwd or nb_path.parent)}},
    )
    client.execute()
    rows, seen = [], set()
    for i, cell in enumerate(nb.cells):
        cid = cell.get("id")
        if wanted is not None and cid not in wanted:
            continue
        if wanted is None and "check" not in tags_of(cell):
            continue
        seen.add(cid)
        err = cell_error(cell)
        ran = cell.get("execution_count") is not None
        points = wanted[cid][1] if wanted is not None else points_of(cell.source)
        ok = ran and err is None
        rows.append({"cell": i, "id": cid, "points": points if ok else 0.0, "max_points": points,
                     "passed": ok, "error": err or ("" if ran else "not run")})
    for cid, (_, points) in (wanted or {}).items():
        if cid not in seen:
            rows.append({"cell": None, "id": cid, "points": 0.0, "max_points": points, "passed": False,
                         "error": "check cell missing from the submission"})
    return rows


def write_gradebook(results: dict[str, list[dict]], path: str | os.PathLike) -> Path:
    """Write ``{submission: grade rows}`` as a CSV gradebook: one row per submission, its score, the maximum,
    then the points of each check (columns by cell id, in first-seen order). Returns the path."""
    ids: list[str] = []
    for rows in results.values():
        ids += [r["id"] for r in rows if r["id"] not in ids]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["submission", "score", "max_score", *ids])
    for name, rows in results.items():
        by_id = {r["id"]: r["points"] for r in rows}
        w.writerow([name, sum(r["points"] for r in rows), sum(r["max_points"] for r in rows),
                    *(by_id.get(i, "") for i in ids)])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_text(path, buf.getvalue())
