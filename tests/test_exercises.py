"""Every exercise of every notebook tests the learner, not the package.

For each exercise (``solution`` cell + ``check`` cell), in one fresh kernel per notebook
(:func:`pcm_lite.course.verify_exercises`): the check fails on the student stub, fails on a solution that only
calls the package (:data:`pcm_lite.course.SHORTCUTS`, run in place of the solution), and passes with the
solution. Statically: every exercise has a shortcut or a reason why none exists
(:data:`pcm_lite.course.NO_SHORTCUT`), and no solution line or package source of the answer stands in an
earlier cell (:func:`pcm_lite.course.leak_problems`, also the hygiene check ``leaks``).
"""

from __future__ import annotations

import pytest

from pcm_lite import course

NOTEBOOKS = course.list_notebooks()
IDS = [p.stem for p in NOTEBOOKS]


def _exercises(nb_path):
    nb = course.load(nb_path)
    pairs = course.exercise_pairs(nb)
    return [(nb_path.name[:2], course.exercise_name(nb.cells[i].source)) for i, _ in pairs]


@pytest.mark.parametrize("nb", NOTEBOOKS, ids=IDS)
def test_every_exercise_has_a_package_shortcut_or_a_reason(nb):
    keys = _exercises(nb)
    assert all(name for _, name in keys), f"{nb.name}: an exercise defines no name: {keys}"
    missing = [k for k in keys if k not in course.SHORTCUTS and k not in course.NO_SHORTCUT]
    assert not missing, (
        f"{nb.name}: add a package-calling shortcut for {missing} to course/shortcuts.py (SHORTCUTS), "
        "or say in NO_SHORTCUT why there is no package function to call"
    )


def test_no_stale_shortcuts():
    known = {k for nb in NOTEBOOKS for k in _exercises(nb)}
    stale = (set(course.SHORTCUTS) | set(course.NO_SHORTCUT) | set(course.REFERENCES)) - known
    assert not stale, f"shortcuts for exercises that no longer exist: {sorted(stale)}"


@pytest.mark.parametrize("nb", NOTEBOOKS, ids=IDS)
def test_no_answer_stands_before_its_exercise(nb):
    problems = course.leak_problems(course.load(nb), nb.name[:2])
    assert not problems, f"{nb.name}:\n  " + "\n  ".join(problems)


def test_notebooks_02_to_06_build_a_module_checked_with_reference_weights():
    for nb_path in NOTEBOOKS:
        if not "02" <= nb_path.name[:2] <= "06":
            continue
        nb = course.load(nb_path)
        modules = [
            (s, c) for s, c in course.exercise_pairs(nb)
            if "nn.Module" in nb.cells[s].source or "(ModeDynamics)" in nb.cells[s].source
        ]
        with_weights = ("load_state_dict", "check_module(", "named_parameters()")  # fixed reference weights
        assert any(any(w in nb.cells[c].source for w in with_weights) for _, c in modules), (
            f"{nb_path.name}: no module exercise checked with reference weights"
        )


@pytest.mark.notebooks
@pytest.mark.parametrize("nb", NOTEBOOKS, ids=IDS)
def test_checks_fail_on_stub_and_shortcut_and_pass_with_solution(nb):
    report = course.verify_exercises(nb)
    assert report.ok, report.summary()
    with_shortcut = [e for e in report.exercises if e.shortcut]
    assert all(e.check_error_on_shortcut for e in with_shortcut), report.summary()
