"""Tests of the course tooling (:mod:`pcm_lite.course`, ``pcm-lite course``): notebook I/O and jupytext
pairs, hygiene, the student builder, exercise verification, papermill runs, sweep and manifest. The notebooks
themselves are tested in tests/test_notebooks.py. Tests marked ``notebooks`` execute small notebooks.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import json
import subprocess
import textwrap
from pathlib import Path

import jupytext
import nbformat
import pytest

from pcm_lite import course
from pcm_lite.course import save


def md(text, tags=()):
    """A markdown cell for a test notebook."""
    cell = nbformat.v4.new_markdown_cell(textwrap.dedent(text).strip("\n"))
    if tags:
        cell.metadata["tags"] = list(tags)
    return cell


def code(source, tags=()):
    """A code cell for a test notebook."""
    cell = nbformat.v4.new_code_cell(textwrap.dedent(source).strip("\n"))
    if tags:
        cell.metadata["tags"] = list(tags)
    return cell


def new_notebook(cells):
    """A v4 notebook with kernel python3 holding ``cells``."""
    nb = nbformat.v4.new_notebook()
    nb.cells = list(cells)
    nb.metadata = {"kernelspec": dict(course.KERNELSPEC), "language_info": {"name": "python"}}
    return nb

TITLE = md("""
# 99 · A test notebook

**Learning goals**: none. **Prerequisites**: none. **Paper**: none. **Run time**: 1 s.
""")
ENDING = md("## Summary\n\nDone.\n\n## Further reading\n\nNothing.")


def good_cells(extra=()):
    """A small notebook that passes every hygiene check (two exercises)."""
    return [
        TITLE,
        code(
            "import math\nseed_everything = set_threads = lambda *args: None  # stand-ins: no torch import"
        ),
        code("SEED = 0  # seed\nFULL = False  # paper scale\nN = 3  # size", tags=["parameters"]),
        code("seed_everything(SEED)\nset_threads(1)"),
        md("Exercise 1"),
        code(
            "def double(x):\n    ### BEGIN SOLUTION\n    return 2 * x\n    ### END SOLUTION",
            tags=["solution"],
        ),
        code('assert double(N) == 6, "double(3) should be 6"', tags=["check"]),
        md("Instructor only", tags=["instructor"]),
        code("### BEGIN SOLUTION\ntotal = N + 1\n### END SOLUTION\nprint(total)", tags=["solution"]),
        code('assert total == 4, f"N + 1 is 4, got {total}"', tags=["check"]),
        *extra,
        ENDING,
    ]


def write(tmp_path, cells, name="99_test.ipynb"):
    return save(new_notebook(cells), tmp_path / name)


def cli(capsys, *args):
    """Run ``pcm-lite <args>`` in this process; return (returncode, printed output)."""
    from pcm_lite.cli.main import main

    capsys.readouterr()
    rc = main(list(args))
    captured = capsys.readouterr()
    return rc, captured.out + captured.err


# ---------------------------------------------------------------------------------------------------------
# the package itself: one module per job, public API only (sizes, docstrings, cycles: tests/test_layers.py)


COURSE_MODULES = sorted((Path(course.__file__).parent).glob("*.py"))


@pytest.mark.parametrize("path", COURSE_MODULES, ids=[p.stem for p in COURSE_MODULES])
def test_course_modules_import_everything_at_the_top(path):
    tree = ast.parse(path.read_text())
    nested = [
        f"line {n.lineno}"
        for f in ast.walk(tree)
        if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
        for n in ast.walk(f)
        if isinstance(n, (ast.Import, ast.ImportFrom))
    ]
    assert not nested, f"{path.name}: imports inside functions at {nested} (imports go at the top)"


def test_public_api_is_public_and_documented():
    assert course.__all__ and not [n for n in course.__all__ if n.startswith("_")], "private re-exports"
    missing = [n for n in course.__all__ if not hasattr(course, n)]
    assert not missing, f"course.__all__ names {missing}, which course does not define"
    for name in course.__all__:
        obj = getattr(course, name)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            assert (obj.__doc__ or "").strip(), f"course.{name} has no docstring"
    assert callable(course.sweep) and callable(course.environment_report)


# ---------------------------------------------------------------------------------------------------------
# notebook I/O, jupytext pairs, stubs


def test_save_strips_sets_kernel_and_stable_ids(tmp_path):
    nb = new_notebook(good_cells())
    nb.cells[1].outputs = [nbformat.v4.new_output("stream", text="hi")]
    nb.cells[1].execution_count = 3
    nb.cells[1].metadata["collapsed"] = True
    p1 = save(nb, tmp_path / "a.ipynb")
    p2 = save(nb, tmp_path / "b.ipynb")
    assert p1.read_text() == p2.read_text(), "saving the same cells twice must give identical files"
    out = course.load(p1)
    nbformat.validate(out)
    assert out.metadata.kernelspec.name == "python3"
    assert out.cells[1].outputs == [] and out.cells[1].execution_count is None
    assert out.cells[1].metadata == {}, "only tags survive in cell metadata"
    assert len({c.id for c in out.cells}) == len(out.cells), "cell ids must be unique"


def write_pair(folder, cells, stem="99_test"):
    """Write ``stem.ipynb`` (stripped) and its jupytext ``stem.py`` (percent format); return both paths."""
    ipynb = save(new_notebook(cells), Path(folder) / f"{stem}.ipynb")
    script = ipynb.with_suffix(".py")
    jupytext.write(course.load(ipynb), script, fmt="py:percent")
    return ipynb, script


def test_pair_problems(tmp_path):
    ipynb, script = write_pair(tmp_path, good_cells())
    assert course.pair_problems(ipynb) == [] and course.pair_problems(script) == []
    assert course.load(script).cells[2].source == course.load(ipynb).cells[2].source, "load reads a .py too"
    text = script.read_text()
    script.write_text(text.replace("return 2 * x", "return x + x"))
    probs = course.pair_problems(ipynb)
    assert probs[0].startswith("cell 5: source line 3:") and "return x + x" in probs[0], probs
    assert "jupytext --sync" in probs[-1] and script.name in probs[-1], probs
    script.write_text(text.replace('# %% tags=["check"]', "# %%", 1))
    assert any("tags ['check'] in the .ipynb, [] in the .py" in p for p in course.pair_problems(ipynb))
    script.write_text(text + '\n# %%\nprint("one more cell")\n')
    assert course.pair_problems(ipynb)[0] == "99_test.ipynb has 11 cells, 99_test.py has 12"
    script.unlink()
    (msg,) = course.pair_problems(ipynb)
    assert "99_test.py missing" in msg and "jupytext --set-formats" in msg, msg


def test_stub_source_follows_nbgrader():
    src = textwrap.dedent("""\
        import math
        def f(x):
            y = x + 1
            ### BEGIN SOLUTION
            return y * 2
            ### END SOLUTION
        z = 1
        ### BEGIN SOLUTION
        z = f(z)
        ### END SOLUTION
        print(z)""")
    stub = course.stub_source(src)
    assert "BEGIN SOLUTION" not in stub and "return y * 2" not in stub and "z = f(z)" not in stub
    assert "    # YOUR CODE HERE\n    raise NotImplementedError()" in stub, "stub indented like its delimiter"
    assert stub.startswith("import math\ndef f(x):\n    y = x + 1\n"), "code before the region is kept"
    assert stub.rstrip().endswith("print(z)") and "z = 1" in stub, "code after the region is kept"
    assert stub.count("raise NotImplementedError()") == 2
    compile(stub, "<stub>", "exec")
    for bad in (
        "### BEGIN SOLUTION\nx = 1",
        "x = 1\n### END SOLUTION",
        "x = 1",
        "### BEGIN SOLUTION\n### BEGIN SOLUTION\n### END SOLUTION",
    ):
        with pytest.raises(ValueError):
            course.stub_source(bad)


def test_student_notebook_replaces_drops_strips_and_tags(tmp_path):
    nb = new_notebook(good_cells())
    nb.cells[5].outputs = [nbformat.v4.new_output("stream", text="old output")]
    nb.cells[5].execution_count = 7
    before = json.dumps(nb, sort_keys=True)
    st = course.student_notebook(nb)
    assert json.dumps(nb, sort_keys=True) == before, "the instructor notebook must not be modified"
    text = "\n".join(c.source for c in st.cells)
    assert "BEGIN SOLUTION" not in text and "return 2 * x" not in text and "total = N + 1" not in text
    assert text.count("# YOUR CODE HERE\n    raise NotImplementedError()") == 1, "indented inside the def"
    assert text.count("# YOUR CODE HERE\nraise NotImplementedError()\nprint(total)") == 1, (
        "code after is kept"
    )
    assert "Instructor only" not in text, "instructor cells are dropped"
    assert len(st.cells) == len(nb.cells) - 1
    assert all(
        c.get("outputs", []) == [] and c.get("execution_count") is None
        for c in st.cells
        if c.cell_type == "code"
    )
    for c in st.cells:
        tags = course.tags_of(c)
        if "solution" in tags or "check" in tags:
            assert "raises-exception" in tags, f"stub and check cells carry raises-exception: {c.source[:40]}"
        else:
            assert "raises-exception" not in tags


def test_build_student_on_repo_notebooks(tmp_path):
    written = course.build_student(tmp_path)
    assert [p.name for p in written] == [p.name for p in course.list_notebooks()]
    for p, src in zip(written, course.list_notebooks()):
        st, orig = course.load(p), course.load(src)
        n_solutions = sum("solution" in course.tags_of(c) for c in orig.cells)
        joined = "\n".join(c.source for c in st.cells)
        assert "### BEGIN SOLUTION" not in joined, p.name
        assert joined.count("raise NotImplementedError()") >= n_solutions, p.name
        assert not any("instructor" in course.tags_of(c) for c in st.cells), p.name
        assert course.hygiene_problems(p)["outputs"] == [], p.name
        assert st.metadata.kernelspec.name == "python3"


def test_nbgrader_metadata(tmp_path):
    cells = good_cells()
    cells[6] = code('# points: 2\nassert double(N) == 6, "double(3) should be 6"', tags=["check"])
    nb = course.nbgrader_notebook(new_notebook(cells))
    nb = course.load(save(nb, tmp_path / "source.ipynb"))  # what `pcm-lite course nbgrader` writes
    meta = [c.metadata.get("nbgrader") for c in nb.cells]
    sol = [m for m in meta if m and m["solution"]]
    chk = [m for m in meta if m and m["grade"]]
    assert len(sol) == 2 and len(chk) == 2 and all(m["locked"] for m in chk)
    assert [m["points"] for m in chk] == [2.0, 1.0]
    assert [m["grade_id"] for m in meta if m] == ["double", "test-double", "total", "test-total"]
    assert not any("Instructor only" in c.source for c in nb.cells)


def test_exercise_names_and_leaks():
    nb = new_notebook(good_cells())
    names = [course.exercise_name(nb.cells[i].source) for i, _ in course.exercise_pairs(nb)]
    assert names == ["double", "total"], names
    assert course.leak_problems(nb) == []
    nb.cells.insert(3, code("print(N + 1)\ndoubled_value_of_x = 2 * x  # shown before the exercise"))
    nb.cells[6].source = (  # a line of >= MIN_LEAK_CHARS characters (whitespace removed)
        "def double(x):\n    ### BEGIN SOLUTION\n    doubled_value_of_x = 2 * x\n"
        "    return doubled_value_of_x\n    ### END SOLUTION"
    )
    assert any("already stands in cell 3" in p for p in course.leak_problems(nb))


def test_forbid_and_check_module():
    import torch

    from pcm_lite.model import disentangle
    from pcm_lite.utils import PackageCallError, check_module, forbid

    z = torch.randn(2, 3, 8)
    intervene = disentangle.intervene  # a stored reference is switched off too
    with forbid(disentangle.intervene), pytest.raises(PackageCallError, match="disentangle.intervene"):
        intervene(z, 0.5)
    assert intervene(z, 1.0) is not None, "restored after the block"
    ref = torch.nn.Linear(4, 3)

    class Mine(torch.nn.Linear):
        def forward(self, x):
            return x @ self.weight.T + self.bias

    class Wrong(torch.nn.Linear):
        def forward(self, x):
            return x @ self.weight.T

    x = torch.randn(5, 4)
    check_module("linear", Mine(4, 3), ref, x)
    with pytest.raises(AssertionError, match="output of your module"):
        check_module("linear", Wrong(4, 3), ref, x)
    with pytest.raises(AssertionError, match="missing"):
        check_module("linear", torch.nn.Linear(4, 3, bias=False), ref, x)


# ---------------------------------------------------------------------------------------------------------
# parameters, hygiene


def test_parse_parameters():
    src = "SEED = 0  # s\nFULL: bool = False  # f\nSIZES = (1, -2.5, 'a')  # t\nD = {'k': [1, None]}  # d"
    assert course.parse_parameters(src) == {
        "SEED": 0,
        "FULL": False,
        "SIZES": (1, -2.5, "a"),
        "D": {"k": [1, None]},
    }
    for bad in ("import os", "N = 2 * 3", "N = len('ab')", "A = B = 1", "x.y = 1", "N = (", "print(1)"):
        with pytest.raises(ValueError):
            course.parse_parameters(bad)
    assert course.parse_value("0.5") == 0.5 and course.parse_value("True") is True
    assert course.parse_value("some/dir") == "some/dir"


def test_good_notebook_has_no_problems(tmp_path):
    probs = course.hygiene_problems(write(tmp_path, good_cells()))
    assert all(v == [] for v in probs.values()), probs


def _mutate(cells, i, **kw):
    cells = [c.copy() for c in cells]
    c = nbformat.from_dict(json.loads(json.dumps(cells[i])))
    for k, v in kw.items():
        if k == "tags":
            c.metadata["tags"] = v
        else:
            c[k] = v
    cells[i] = c
    return cells


@pytest.mark.parametrize(
    "check, cells",
    [
        ("parameters", _mutate(good_cells(), 2, source="SEED = 0  # s\nFULL = False  # f\nN = 1 + 2  # n")),
        ("parameters", _mutate(good_cells(), 2, source="SEED = 0  # s\nFULL = False\n")),
        ("parameters", _mutate(good_cells(), 2, source="SEED = 0  # s")),
        ("parameters", _mutate(good_cells(), 3, tags=["parameters"])),
        ("setup", _mutate(good_cells(), 3, source="set_threads(1)")),
        ("exercises", _mutate(good_cells(), 6, tags=[])),  # solution without a check
        ("exercises", _mutate(good_cells(), 5, source="def double(x):\n    return 2 * x")),  # no delimiters
        ("exercises", _mutate(good_cells(), 6, source="assert double(N) == 6")),  # assert without a message
        ("exercises", _mutate(good_cells(), 8, tags=[])),  # only one exercise left + stray delimiters
        ("tags", _mutate(good_cells(), 1, tags=["solutions"])),
        ("title", _mutate(good_cells(), 0, source="# 99 · title without the required words")),
        (
            "title",
            _mutate(good_cells(), 0, source="Learning goals, prerequisites, paper, run time (no heading)"),
        ),
        ("ending", good_cells()[:-1]),
        ("network", good_cells([code("import urllib.request")])),
        ("network", good_cells([code("import requests as r")])),
        ("network", good_cells([code("x = 'https://example.org/data.zip'")])),
        ("network", good_cells([code("!pip install torch")])),
        ("network", good_cells([code("%pip install torch")])),
        *[
            (check, good_cells([code(src)]))
            for check, src in [
                ("private", "from pcm_lite.data.canonical import _Ctx, canonicalize"),
                ("private", "from pcm_lite.model.neural_ode import (\n    NeuralODE,\n    _FoldedField,\n)"),
                ("private", "import pcm_lite.data\neps = pcm_lite.data.features._LOOSE_EPS"),
                ("private", "from pcm_lite.model import neural_ode as no\nshow(no._FoldedField)"),
                ("private", "from pcm_lite.model.pcm import PCM\nshow(PCM._check_cfg)"),
                ("private", "from pcm_lite.data import features\ngetattr(features, '_LOOSE_EPS')"),
                ("private", "import pcm_lite._private"),
                ("pasted", "# pcm_lite: utils.check_close\ndef check_close(name, got, want): ..."),
                ("pasted", "#pcm_lite:physics.kinematics.bicycle_field\ndef bicycle_field(): ..."),
            ]
        ],
        *[
            ("numbers", good_cells([md(text)]))
            for text in [
                "In our run the loss fell from 2171 to 236, minFDE6 from 7.1 m to 3.8 m.",
                "**What the run above shows**: 201.5 MFLOP against 16.1 MFLOP.",
                "**What we measured** (your printout differs): a cosine of 0.98.",
                "The mean is about 0.74 (your printout has the numbers of your run).",
                "p = 0.26.\n\nOur runs were on a busy machine.",  # anywhere in the same cell
            ]
        ],
    ],
)
def test_each_hygiene_problem_is_found(tmp_path, check, cells):
    probs = course.hygiene_problems(write(tmp_path, cells))
    assert probs[check], f"{check} problem not detected: {probs}"


def test_outputs_kernel_size_and_validity_are_found(tmp_path):
    p = write(tmp_path, good_cells())
    nb = json.loads(p.read_text())
    nb["cells"][1]["outputs"] = [{"output_type": "stream", "name": "stdout", "text": "x"}]
    nb["cells"][1]["execution_count"] = 1
    nb["metadata"]["kernelspec"]["name"] = "python2"
    p.write_text(json.dumps(nb))
    probs = course.hygiene_problems(p)
    assert len(probs["outputs"]) == 2 and probs["kernel"]
    big = write(tmp_path, good_cells([code("x = '" + "a" * course.MAX_NOTEBOOK_BYTES + "'")]), "99_big.ipynb")
    assert course.hygiene_problems(big)["size"]
    broken = tmp_path / "99_broken.ipynb"
    broken.write_text("{not json")
    assert course.hygiene_problems(broken)["valid"]


def test_run_numbers_may_be_formatted_in_code_or_stated_without_a_run_phrase():
    ok = new_notebook(
        [
            md("The lane is 2.9 m wide (the preset); the paper reports 1.25 m."),  # a number, no run phrase
            md("In our run the loss falls; your printout has the numbers."),  # a run phrase, no decimal
            md("Version 2.1.0 of torch; v1.2 of the spec (what we measured: nothing)."),  # no decimal number
            code('display(Markdown(f"In our run the loss fell to {x:.2f}, ~4.52"))', tags=["hide-input"]),
            code("# what we measured: 0.98", tags=["instructor"]),  # code cells are never checked
        ]
    )
    assert course.run_number_problems(ok) == []
    bad = new_notebook([md("ok"), md("What the run shows: 3.456 and 3.466.")])
    probs = course.run_number_problems(bad)
    assert len(probs) == 1 and probs[0].startswith("cell 1:") and "3.456" in probs[0], probs


def test_network_check_ignores_comments_and_markdown():
    assert course.network_problems("x = 1  # data from https://example.org, see urllib docs") == []
    assert course.network_problems("# import requests") == []
    assert course.network_problems("requests_total = 3") == [], "a name that merely contains 'requests'"
    assert course.network_problems("from http import client")


def test_public_package_names_and_show_source_are_fine():
    ok = new_notebook(
        [
            code("import pcm_lite\nfrom pcm_lite import paths\nfrom pcm_lite.utils import show_source"),
            code("from pcm_lite.model.neural_ode import NeuralODE\nshow_source(NeuralODE.forward)"),
            code("print(pcm_lite.__version__, paths.repo_root())  # dunder names are public"),
            code("class Mine:\n    def f(self):\n        return self._cache  # the learner's own name"),
            code("import numpy as np\nx = np.random._bit_generator if False else None  # not pcm_lite"),
            code("# a comment first\n# pcm_lite: only the first line counts"),
            code("!echo pcm_lite._x  # shell lines are not Python"),
            md("# pcm_lite: markdown is not checked"),
        ]
    )
    assert course.private_name_problems(ok) == []
    assert course.pasted_source_problems(ok) == []
    bad = new_notebook(
        [
            code("from pcm_lite.data import features\nfrom pcm_lite.physics.kinematics import _STEPS, f"),
            code("eps = features._LOOSE_EPS"),
        ]
    )
    probs = course.private_name_problems(bad)
    assert len(probs) == 2 and probs[0].startswith("cell 0: line 2:") and "_STEPS" in probs[0], probs
    assert probs[1].startswith("cell 1: line 1:") and "features._LOOSE_EPS" in probs[1], probs


# ---------------------------------------------------------------------------------------------------------
# verify_exercises and nbval on a small notebook


@pytest.mark.notebooks
def test_verify_exercises_finds_vacuous_and_failing_checks(tmp_path):
    cells = good_cells(
        [
            md("Exercise 3: vacuous check (N existed before)"),
            code("### BEGIN SOLUTION\nN = 3\n### END SOLUTION", tags=["solution"]),
            code('assert N == 3, "N is 3"', tags=["check"]),
            md("Exercise 4: wrong solution"),
            code("### BEGIN SOLUTION\nfour = 5\n### END SOLUTION", tags=["solution"]),
            code('assert four == 4, f"four is 4, got {four}"', tags=["check"]),
            code("after = double(2)  # later cells still see the real solutions"),
            code("1 / 0  # a broken ordinary cell is a problem"),
        ]
    )
    rep = course.verify_exercises(write(tmp_path, cells))
    assert [e.ok for e in rep.exercises] == [True, True, False, False], rep.summary()
    e1, e2, e3, e4 = rep.exercises
    assert e1.stub_error is None and e1.check_error_on_stub.startswith("NotImplementedError"), rep.summary()
    assert e2.stub_error.startswith("NotImplementedError") and e2.check_error_on_stub.startswith("NameError")
    assert e3.check_error_on_stub is None
    assert e4.check_error_on_solution.startswith("AssertionError: four is 4, got 5")
    assert not rep.ok and len(rep.problems) == 3 and "PASSES on the stub" in rep.problems[0]
    assert "ZeroDivisionError" in rep.problems[2], rep.summary()


def _nbval(*paths):
    proc = subprocess.run(
        course.nbval_command(*paths),
        capture_output=True,
        text=True,
        cwd=paths[0].parent,
        timeout=300,
    )
    return proc.returncode, proc.stdout[-4000:] + proc.stderr[-2000:]


@pytest.mark.notebooks
def test_student_version_passes_nbval_only_with_raises_exception(tmp_path):
    """nbval --nbval-lax accepts the student version; without its raises-exception tags it fails (one run)."""
    cells = good_cells([code("print(N * 2)  # a later cell that does not need the solutions")])
    src = write(tmp_path, cells)
    (st,) = course.build_student(tmp_path / "student", [src])
    nb = course.load(st)
    for c in nb.cells:
        c.metadata["tags"] = [t for t in course.tags_of(c) if t != "raises-exception"]
    untagged = save(nb, tmp_path / "student" / "98_untagged.ipynb")
    rc, out = _nbval(st, untagged)
    assert rc != 0 and "FAILED 98_untagged.ipynb::" in out and "NotImplementedError" in out, out
    assert "FAILED 99_test.ipynb" not in out, f"student version fails under nbval --nbval-lax:\n{out}"
    assert out.count("FAILED 98_untagged.ipynb::") == 3, "check 1, stub 2 and check 2 raise without the tags"


# ---------------------------------------------------------------------------------------------------------
# CLI, papermill, sweep, manifest


def test_cli_check_and_student(tmp_path, capsys):
    rc, out = cli(capsys, "course", "check", "--only", "00")
    assert rc == 0 and "00_overview.ipynb: OK" in out, out
    rc, out = cli(capsys, "course", "student", "--out", str(tmp_path), "--only", "00")
    assert rc == 0 and (tmp_path / "00_overview.ipynb").is_file(), out
    bad = tmp_path / "bad"
    bad.mkdir()
    write(bad, good_cells()[:-1], "01_bad.ipynb")
    rc, out = cli(capsys, "course", "check", "--notebooks", str(bad))
    assert rc == 1 and "[ending]" in out and "[pair] 01_bad.py missing" in out, out
    good = tmp_path / "good"
    _, script = write_pair(good, good_cells(), "02_good")
    rc, out = cli(capsys, "course", "check", "--notebooks", str(good))
    assert rc == 0 and "02_good.ipynb: OK (" in out and "2 exercises" in out, out
    script.write_text(script.read_text().replace("N = 3  # size", "N = 4  # size"))
    rc, out = cli(capsys, "course", "check", "--notebooks", str(good))
    assert rc == 1 and "[pair] cell 2: source line 3" in out and "jupytext --sync" in out, out
    (good / "03_lonely.py").write_text(script.read_text())
    rc, out = cli(capsys, "course", "check", "--notebooks", str(good), "--only", "03")
    assert rc == 1 and "[pair] 03_lonely.ipynb missing" in out, out
    rc, out = cli(capsys, "course", "check", "--notebooks", str(tmp_path / "empty"))
    assert rc == 1 and "no notebooks" in out


@pytest.mark.notebooks
def test_cli_run_with_non_default_parameters(tmp_path, capsys, monkeypatch):
    """papermill runs notebook 00 with SEED = 1, N_CITIES = 1 elsewhere; the manifest is kept."""
    manifest_before = course.manifest_path().read_text() if course.manifest_path().is_file() else None
    monkeypatch.chdir(tmp_path)  # nothing may depend on the caller's working directory
    rc, out = cli(
        capsys,
        "course",
        "run",
        "--only",
        "00",
        "-p",
        "SEED",
        "1",
        "-p",
        "N_CITIES",
        "1",
        "--out",
        str(tmp_path),
    )
    assert rc == 0, out
    nb = course.load(tmp_path / "00_overview.ipynb")
    injected = [c for c in nb.cells if "injected-parameters" in course.tags_of(c)]
    assert len(injected) == 1 and "SEED = 1" in injected[0].source and "N_CITIES = 1" in injected[0].source
    assert not any(o.get("output_type") == "error" for c in nb.cells for o in c.get("outputs", []))
    rec = json.loads((tmp_path / "manifest.json").read_text())
    assert rec[0]["overrides"] == {"SEED": 1, "N_CITIES": 1} and rec[0]["seconds"] > 0
    after = course.manifest_path().read_text() if course.manifest_path().is_file() else None
    assert after == manifest_before, "a run with -p must not rewrite notebooks/manifest.json"
    rc, out = cli(capsys, "course", "run", "--only", "00", "-p", "NO_SUCH_PARAM", "1", "--out", str(tmp_path))
    assert rc == 1 and "NO_SUCH_PARAM" in out, out


SWEEP_NB = [
    md("# 09 · fake ablations\n\nLearning goals, prerequisites, paper, run time."),
    code(
        "import json",
    ),
    code(
        "SEED = 0  # s\nFULL = False  # f\nK = 0.5  # k\nLAMBDA_DO = 1.0  # lambda\nRESULTS_JSON = ''  # out",
        tags=["parameters"],
    ),
    code("if RESULTS_JSON:\n    open(RESULTS_JSON, 'w').write(json.dumps({'minADE6': K + 10 * LAMBDA_DO}))"),
]


@pytest.mark.notebooks
def test_sweep_runs_notebook_09_over_k_and_lambda(tmp_path):
    nbdir = tmp_path / "nbs"
    write(nbdir, SWEEP_NB, "09_fake.ipynb")
    rows = course.sweep(
        tmp_path / "out", ks=(0.2, 0.5), lambdas=(0.0, 1.0), folder=nbdir, log=lambda *_: None
    )
    assert [(r["k"], r["lambda"]) for r in rows] == [(0.2, 1.0), (0.5, 1.0), (0.5, 0.0)]
    for r in rows:
        assert r["minADE6"] == pytest.approx(r["k"] + 10 * r["lambda"]), r
    assert (tmp_path / "out" / "sweep.csv").read_text().startswith("k,lambda,minADE6,seconds")
    assert len(course.sweep_points((1, 2), (3, 4, 5), 1, 3, grid=True)) == 6


def test_sweep_without_notebook_09_or_its_parameters(tmp_path, capsys):
    rc, out = cli(
        capsys, "course", "run", "--sweep", "--notebooks", str(tmp_path), "--out", str(tmp_path / "o")
    )
    assert rc == 1 and "notebook 09" in out and "not in" in out, out
    nb = [SWEEP_NB[0], SWEEP_NB[1], code("SEED = 0  # s\nFULL = False  # f", tags=["parameters"])]
    write(tmp_path, nb, "09_fake.ipynb")
    with pytest.raises(ValueError, match="LAMBDA_DO"):
        course.sweep(tmp_path / "o", folder=tmp_path)


def test_update_manifest(tmp_path):
    nbdir = tmp_path / "nbs"
    write(nbdir, good_cells(), "00_a.ipynb")
    write(nbdir, good_cells(), "01_b.ipynb")
    recs = [
        course.RunRecord("00_a.ipynb", 2.5, {"SEED": 0}, {}, "x"),
        course.RunRecord("01_b.ipynb", 3.0, {"SEED": 1}, {"SEED": 1}, "y"),  # overridden: not recorded
        course.RunRecord("02_gone.ipynb", 1.0, {}, {}, "z"),
    ]  # no such file: dropped
    man = course.update_manifest(recs, tmp_path / "manifest.json", folder=nbdir)
    assert [e["notebook"] for e in man["notebooks"]] == ["00_a.ipynb"] and man["total_seconds"] == 2.5
    not_run = {e["notebook"] for e in man["NOT_RUN"]}
    assert "02_bicycle_ode.ipynb" in not_run and "00_overview.ipynb" not in not_run
    assert json.loads((tmp_path / "manifest.json").read_text()) == man


def test_course_map():
    assert [les.number for les in course.COURSE] == [f"{i:02d}" for i in range(11)]
    table = course.course_map_markdown()
    assert table.count("\n") == 12 and "III-D, Eq. (1)-(2)" in table and "`physics.kinematics`" in table


@pytest.mark.parametrize(
    "module", sorted({m for les in course.COURSE for m in les.modules}), ids=lambda m: m
)
def test_course_map_names_importable_modules(module):
    """Each module of the course map is a dotted path under pcm_lite that imports."""
    importlib.import_module(f"pcm_lite.{module}")


@pytest.mark.notebooks
def test_grade_scores_check_cells(tmp_path, capsys):
    src = write(tmp_path, good_cells())
    (st,) = course.build_student(tmp_path / "student", [src])
    rows = course.grade(st, source=src)
    assert [r["passed"] for r in rows] == [False, False], rows
    assert rows[0]["error"].startswith("NotImplementedError") and rows[1]["error"].startswith("NameError")
    nb = course.load(st)  # a student solves exercise 2 only
    nb.cells[7].source = "total = N + 1\nprint(total)"
    save(nb, st)
    rc, out = cli(capsys, "course", "grade", str(st), "--source", str(src), "--csv", str(tmp_path / "g.csv"))
    assert rc == 0 and "1/2 points, 1/2 checks" in out, out
    lines = (tmp_path / "g.csv").read_text().splitlines()
    assert lines[0].startswith("submission,score,max_score,"), lines
    assert lines[1].split(",")[1:3] == ["1.0", "2.0"], lines


@pytest.mark.notebooks
def test_grade_restores_the_instructors_checks_with_points_and_hidden_tests(tmp_path):
    """A submission that rewrites (or deletes) its checks scores what the instructor's checks give it."""
    cells = good_cells()
    cells[6] = code(
        '# points: 3\nassert double(N) == 6, "double(3) should be 6"\n### BEGIN HIDDEN TESTS\n'
        'assert double(-2) == -4, "double(-2) is -4"\n### END HIDDEN TESTS',
        tags=["check"],
    )
    src = write(tmp_path, cells)
    (st,) = course.build_student(tmp_path / "student", [src])
    handed = course.load(st)
    assert not any("double(-2)" in c.source for c in handed.cells), "a hidden test is shown"
    nb = course.load(st)  # solves exercise 1 wrongly (passes the visible test only) and guts the checks
    nb.cells[5].source = "def double(x):\n    return 6 if x == 3 else 0"
    honest = tmp_path / "honest.ipynb"
    save(nb, honest)
    for c in nb.cells:
        if "check" in course.tags_of(c):
            c.source = 'print("OK")'
    cheat = tmp_path / "cheat.ipynb"
    nbformat.write(nb, str(cheat))  # the learner's ids are kept as JupyterLab keeps them
    by_own = course.grade(cheat)
    assert sum(r["points"] for r in by_own) == 2, "its own rewritten checks pass"
    restored = course.grade(cheat, source=src)
    want = course.grade(honest, source=src)
    assert [(r["id"], r["points"], r["max_points"]) for r in restored] == [
        (r["id"], r["points"], r["max_points"]) for r in want
    ]
    assert [r["max_points"] for r in restored] == [3.0, 1.0] and sum(r["points"] for r in restored) == 0
    assert "double(-2)" in restored[0]["error"] or "AssertionError" in restored[0]["error"], restored
    del nb.cells[6]  # a deleted check scores 0
    nbformat.write(nb, str(cheat))
    rows = course.grade(cheat, source=src)
    assert any(r["error"] == "check cell missing from the submission" for r in rows), rows


def test_readme_and_notebook_00_show_the_current_course_map():
    table = course.course_map_markdown()
    readme = (course.notebooks_dir() / "README.md").read_text()
    assert table in readme, "paste pcm_lite.course.course_map_markdown() into notebooks/README.md"
    nb00 = course.load(course.notebooks_dir() / "00_overview.py")
    as_text = any(table in c.source for c in nb00.cells if c.cell_type == "markdown")
    as_call = any("course_map_markdown()" in c.source for c in nb00.cells if c.cell_type == "code")
    assert as_text or as_call, (
        "notebook 00 shows an old course map: paste course_map_markdown() into it (or display it from a "
        "code cell), then `jupytext --sync notebooks/00_overview.py`"
    )
