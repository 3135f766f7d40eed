"""Course tooling for instructors and CI (not taught): hygiene, student version, grading, batch runs.

Every course notebook is a jupytext pair, ``notebooks/NN_name.py`` (edited) + ``NN_name.ipynb`` (stripped);
the conventions are in ``notebooks/README.md``, the instructors' guide in ``notebooks/INSTRUCTORS.md``, and
notebook 00 introduces these tools. One module per job:

* :mod:`~pcm_lite.course.catalog`     -- the course map :data:`COURSE`, notebook locations, time budgets;
* :mod:`~pcm_lite.course.notebook_io` -- load / strip / save, tags, :func:`pair_problems` (the jupytext pair);
* :mod:`~pcm_lite.course.hygiene`     -- the parameters cell and :func:`hygiene_problems` (tags, exercises,
  title, network, private ``pcm_lite`` names, answers before their exercise, a run's numbers in prose, ...);
* :mod:`~pcm_lite.course.student`     -- the student version and nbgrader metadata;
* :mod:`~pcm_lite.course.shortcuts`   -- the package-calling shortcut of every exercise (checks refuse it);
* :mod:`~pcm_lite.course.grading`     -- :func:`verify_exercises`, :func:`grade` (the instructor's checks
  restored by cell id, points, hidden tests) and :func:`write_gradebook`;
* :mod:`~pcm_lite.course.runner`      -- papermill runs, ``notebooks/manifest.json``,
  :func:`environment_report`;
* :mod:`~pcm_lite.course.sweeps`      -- notebook 09 over k and lambda (:func:`sweep`).

``pcm-lite course ...`` (:mod:`pcm_lite.cli.course`) is the command line for all of them.
"""

from pcm_lite.course.catalog import (
    CELL_TIMEOUT_S,
    CI_NOTEBOOK_BUDGET_S,
    CI_PASSES,
    COURSE,
    NOTEBOOK_BUDGET_S,
    SUITE_BUDGET_S,
    Lesson,
    course_map_markdown,
    list_notebooks,
    manifest_path,
    notebooks_dir,
)
from pcm_lite.course.grading import (
    ExerciseReport,
    ExerciseResult,
    grade,
    instructor_checks,
    verify_exercises,
    write_gradebook,
)
from pcm_lite.course.hygiene import (
    BEGIN_SOLUTION,
    CHECKS,
    END_SOLUTION,
    MAX_NOTEBOOK_BYTES,
    REQUIRED_PARAMETERS,
    TAGS,
    TITLE_WORDS,
    exercise_name,
    exercise_pairs,
    hygiene_problems,
    leak_problems,
    network_problems,
    parameters_of,
    parse_parameters,
    parse_value,
    pasted_source_problems,
    private_name_problems,
    run_number_problems,
    solution_problems,
)
from pcm_lite.course.notebook_io import (
    KERNELSPEC,
    cell_error,
    load,
    pair_problems,
    save,
    stable_ids,
    strip,
    tags_of,
)
from pcm_lite.course.runner import (
    RunRecord,
    environment_report,
    format_table,
    load_manifest,
    nbval_command,
    python_executable,
    run_notebook,
    run_notebooks,
    update_manifest,
)
from pcm_lite.course.shortcuts import NO_SHORTCUT, REFERENCES, SHORTCUTS
from pcm_lite.course.student import (
    BEGIN_HIDDEN,
    CODE_STUB,
    END_HIDDEN,
    TEXT_STUB,
    build_student,
    hide_tests,
    nbgrader_notebook,
    points_of,
    stub_source,
    student_notebook,
)
from pcm_lite.course.sweeps import (
    SWEEP_K,
    SWEEP_K_GRID,
    SWEEP_LAMBDA,
    SWEEP_LAMBDA_GRID,
    SWEEP_RESULTS,
    sweep,
    sweep_points,
)

__all__ = [
    # catalog
    "CELL_TIMEOUT_S",
    "CI_NOTEBOOK_BUDGET_S",
    "CI_PASSES",
    "COURSE",
    "NOTEBOOK_BUDGET_S",
    "SUITE_BUDGET_S",
    "Lesson",
    "course_map_markdown",
    "list_notebooks",
    "manifest_path",
    "notebooks_dir",
    # notebook_io
    "KERNELSPEC",
    "cell_error",
    "load",
    "pair_problems",
    "save",
    "stable_ids",
    "strip",
    # shortcuts
    "NO_SHORTCUT",
    "REFERENCES",
    "SHORTCUTS",
    "tags_of",
    # hygiene
    "BEGIN_SOLUTION",
    "CHECKS",
    "END_SOLUTION",
    "MAX_NOTEBOOK_BYTES",
    "REQUIRED_PARAMETERS",
    "TAGS",
    "TITLE_WORDS",
    "exercise_name",
    "exercise_pairs",
    "hygiene_problems",
    "leak_problems",
    "network_problems",
    "parameters_of",
    "parse_parameters",
    "parse_value",
    "pasted_source_problems",
    "private_name_problems",
    "run_number_problems",
    "solution_problems",
    # student
    "BEGIN_HIDDEN",
    "CODE_STUB",
    "END_HIDDEN",
    "TEXT_STUB",
    "build_student",
    "hide_tests",
    "nbgrader_notebook",
    "points_of",
    "student_notebook",
    "stub_source",
    # grading
    "ExerciseReport",
    "ExerciseResult",
    "grade",
    "instructor_checks",
    "verify_exercises",
    "write_gradebook",
    # runner
    "RunRecord",
    "environment_report",
    "format_table",
    "load_manifest",
    "nbval_command",
    "python_executable",
    "run_notebook",
    "run_notebooks",
    "update_manifest",
    # sweeps
    "SWEEP_K",
    "SWEEP_K_GRID",
    "SWEEP_LAMBDA",
    "SWEEP_LAMBDA_GRID",
    "SWEEP_RESULTS",
    "sweep",
    "sweep_points",
]
