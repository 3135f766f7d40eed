"""Notebook hygiene: the parameters cell, exercises, tags, title, network use, private package names, answers
that stand before their exercise, a run's numbers in static prose.

:func:`hygiene_problems` runs every check on one ``.ipynb`` and returns ``{check: [problems]}``;
``tests/test_notebooks.py`` and ``pcm-lite course check`` report them. The conventions themselves are in
``notebooks/README.md``.
"""

from __future__ import annotations

import ast
import io
import os
import re
import tokenize
from pathlib import Path

import nbformat
from nbformat import NotebookNode

from pcm_lite.course.notebook_io import load, tags_of
from pcm_lite.course.shortcuts import REFERENCES

#: Cell tags in use. Any other tag is reported by :func:`hygiene_problems` (typos: "solutions").
TAGS: tuple[str, ...] = ("parameters", "solution", "check", "instructor", "raises-exception", "hide-input")
BEGIN_SOLUTION = "### BEGIN SOLUTION"
END_SOLUTION = "### END SOLUTION"
#: Parameters every notebook declares (papermill injects overrides after the ``parameters`` cell).
REQUIRED_PARAMETERS: tuple[str, ...] = ("SEED", "FULL")
#: Words the title cell must contain (case-insensitive regular expressions) and what they stand for.
TITLE_WORDS: dict[str, str] = {
    r"learning goals|you will learn": "learning goals",
    r"prerequisite": "prerequisites",
    r"paper": "the paper section",
    r"run ?time": "run time",
}
MAX_NOTEBOOK_BYTES = 200_000
#: The first line of a cell that pasted package source (the old convention; now ``show_source(obj)``).
PASTED_SOURCE_RE = re.compile(r"^#\s*pcm_lite\s*:")
#: The checks of :func:`hygiene_problems`, in the order they are reported.
CHECKS: tuple[str, ...] = (
    "valid",
    "kernel",
    "size",
    "tags",
    "outputs",
    "parameters",
    "setup",
    "exercises",
    "title",
    "ending",
    "network",
    "private",
    "pasted",
    "leaks",
    "numbers",
)
#: solution lines shorter than this (whitespace removed) may repeat earlier code by chance (``return out``)
MIN_LEAK_CHARS = 20
#: Phrases by which static prose presents a number as a result of the notebook's own run ("in our run the
#: loss fell to 4.52"). Such a number goes stale the moment the code, the data or the seed changes: compute
#: it in the run and format it into the text (a ``hide-input`` code cell that shows ``Markdown(f"...")``).
RUN_PHRASE_RE = re.compile(
    r"\b(?:in\s+)?our\s+(?:own\s+)?runs?\b|\b(?:what\s+)?we\s+measured\b|\bthe\s+run\s+(?:above\s+)?shows\b"
    r"|\byour\s+printout\b",
    re.IGNORECASE,
)
#: A decimal number (``4.52``, ``0.98``), not part of a version or a dotted name (``2.1.0``, ``v1.2``).
DECIMAL_RE = re.compile(r"(?<![\w.])\d+\.\d+(?!\w|\.\d)")
_NETWORK_NAMES = {"urllib", "urllib2", "urllib3", "requests", "httpx", "http", "socket", "ftplib", "aiohttp"}
_SHELL_NETWORK_RE = re.compile(r"^\s*[!%]+\s*(pip|conda|mamba|wget|curl|git\s+clone|apt)", re.MULTILINE)


# ------------------------------------------------------------------------------------------------------------
# Parameters
# ------------------------------------------------------------------------------------------------------------


def parse_parameters(source: str, where: str = "parameters cell") -> dict:
    """The ``NAME = literal`` assignments of a parameters cell as a dict; ``ValueError`` on anything else."""
    try:
        tree = ast.parse(source)
    except SyntaxError as err:
        raise ValueError(f"{where}: syntax error: {err}") from None
    params = {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name, value = node.targets[0].id, node.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            name, value = node.target.id, node.value
        else:
            raise ValueError(
                f"{where}: line {node.lineno}: only `NAME = literal` assignments are allowed, "
                f"got {ast.unparse(node)!r}"
            )
        try:
            params[name] = ast.literal_eval(value)
        except ValueError:
            raise ValueError(
                f"{where}: line {node.lineno}: {name} = {ast.unparse(value)} is not a literal "
                "(papermill can only document and override literals)"
            ) from None
    return params


def parameters_of(nb: NotebookNode, where: str = "notebook") -> dict:
    """The defaults of the notebook's single ``parameters`` cell."""
    cells = [c for c in nb.cells if "parameters" in tags_of(c)]
    if len(cells) != 1:
        raise ValueError(f"{where}: expected exactly one cell tagged 'parameters', found {len(cells)}")
    return parse_parameters(cells[0].source, f"{where}: parameters cell")


def parse_value(text: str):
    """A command-line parameter value: a Python literal if it parses (``1``, ``0.5``, ``True``), else str."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


_TRUE, _FALSE = {"true", "yes", "on", "1"}, {"false", "no", "off", "0"}


def typed_parameter(name: str, value, default, where: str = "notebook"):
    """``value`` as the type of the parameter's ``default``, or a ``ValueError`` naming both.

    A bool takes ``True``/``False`` or the strings true/false, yes/no, on/off, 1/0 (any case), so that
    ``-p FULL false`` is False and not the true-ish string ``"false"``; an int takes an int; a float an int or
    a float; a str anything (as text); other types their own. What a command line passes as text is parsed
    first (:func:`parse_value`).
    """
    def bad(want: str):
        return ValueError(f"{where}: parameter {name} must be {want} (its default is {default!r}), "
                          f"got {value!r}")

    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        text = str(value).strip().lower()
        if text in _TRUE or text in _FALSE:
            return text in _TRUE
        raise bad("True or False")
    if isinstance(default, int):
        if isinstance(value, str):
            value = parse_value(value)
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise bad("an integer")
    if isinstance(default, float):
        if isinstance(value, str):
            value = parse_value(value)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise bad("a number")
    if isinstance(default, str):
        return value if isinstance(value, str) else str(value)
    if default is not None and not isinstance(value, type(default)):
        raise bad(f"a {type(default).__name__}")
    return value



# ------------------------------------------------------------------------------------------------------------
# Cell checks
# ------------------------------------------------------------------------------------------------------------


def _without_magics(source: str) -> str:
    """``source`` with IPython ``!``/``%`` lines blanked (line numbers are kept)."""
    return "\n".join("" if ln.lstrip().startswith(("!", "%")) else ln for ln in source.splitlines())


def _code_tokens(source: str) -> list[tokenize.TokenInfo]:
    """Tokens of ``source`` without comments (IPython ``!``/``%`` lines removed first)."""
    try:
        toks = list(tokenize.generate_tokens(io.StringIO(_without_magics(source) + "\n").readline))
    except (tokenize.TokenError, IndentationError, SyntaxError):
        return []
    return [t for t in toks if t.type != tokenize.COMMENT]


def network_problems(source: str) -> list[str]:
    """Network use in a code cell: ``urllib``/``requests``/... ``http(s)://`` strings, ``!pip``, ``!wget``.

    Comments are ignored, so ``# see https://...`` is fine; markdown cells are never checked.
    """
    found = []
    for m in _SHELL_NETWORK_RE.finditer(source):
        found.append(f"shell command {m.group(0).strip()!r}")
    for tok in _code_tokens(source):
        if tok.type == tokenize.NAME and tok.string in _NETWORK_NAMES:
            found.append(f"line {tok.start[0]}: uses {tok.string!r}")
        elif tok.type == tokenize.STRING and re.search(r"(https?|ftp)://", tok.string):
            found.append(f"line {tok.start[0]}: URL in code {tok.string[:60]!r}")
    return found


def solution_problems(source: str) -> list[str]:
    """Delimiter errors of one solution cell (missing, unpaired, nested)."""
    depth, n, problems = 0, 0, []
    for i, line in enumerate(source.splitlines(), 1):
        if BEGIN_SOLUTION in line:
            if depth:
                problems.append(f"line {i}: nested {BEGIN_SOLUTION!r}")
            depth, n = 1, n + 1
        elif END_SOLUTION in line:
            if not depth:
                problems.append(f"line {i}: {END_SOLUTION!r} without {BEGIN_SOLUTION!r}")
            depth = 0
    if depth:
        problems.append(f"{BEGIN_SOLUTION!r} without {END_SOLUTION!r}")
    if n == 0:
        problems.append(f"no {BEGIN_SOLUTION!r} / {END_SOLUTION!r} delimiters")
    return problems


def exercise_pairs(nb: NotebookNode) -> list[tuple[int, int | None]]:
    """``(solution cell index, check cell index or None)``: the check is the next *code* cell, if tagged."""
    pairs = []
    for i, cell in enumerate(nb.cells):
        if "solution" not in tags_of(cell):
            continue
        nxt = next((j for j in range(i + 1, len(nb.cells)) if nb.cells[j].cell_type == "code"), None)
        pairs.append((i, nxt if nxt is not None and "check" in tags_of(nb.cells[nxt]) else None))
    return pairs


def _assert_messages(source: str) -> list[str]:
    try:
        tree = ast.parse(_without_magics(source))
    except SyntaxError as err:
        return [f"syntax error: {err}"]
    bare = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Assert) and n.msg is None]
    calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call)]
    asserts = [n for n in ast.walk(tree) if isinstance(n, ast.Assert)]
    problems = [f"line {ln}: assert without a message (say what went wrong and a hint)" for ln in bare]
    if not asserts and not any(
        getattr(c.func, "id", getattr(c.func, "attr", "")) in ("check_close", "check_module") for c in calls
    ):
        problems.append("no assert, check_close(...) or check_module(...) in the check cell")
    return problems


def _parameter_comments(source: str) -> list[str]:
    lines = source.splitlines()
    problems = []
    try:
        tree = ast.parse(source)
    except SyntaxError:
        return []
    for node in tree.body:
        span = lines[node.lineno - 1 : (node.end_lineno or node.lineno)]
        if not any("#" in ln for ln in span):
            name = ast.unparse(node).split("=")[0].strip()
            problems.append(f"parameter {name} has no comment (papermill --help-notebook shows it)")
    return problems




# ------------------------------------------------------------------------------------------------------------
# Package code in notebooks: public names only, shown with show_source
# ------------------------------------------------------------------------------------------------------------


def _is_private(name: str) -> bool:
    """``_x`` and ``__x`` are private; ``__dunder__`` names (``__version__``) are not."""
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _is_pcm_lite(module: str | None) -> bool:
    return module is not None and (module == "pcm_lite" or module.startswith("pcm_lite."))


def private_name_problems(nb: NotebookNode) -> list[str]:
    """Private names (``_x``) of ``pcm_lite`` that a notebook's code cells import or use.

    Finds ``from pcm_lite.x import _y``, ``import pcm_lite._x``, and attributes such as ``pcm_lite.x._y`` or
    ``mod._y`` / ``getattr(mod, "_y")`` where ``mod`` (or any name) was imported from ``pcm_lite``. A notebook
    uses the package's public API; to show private code, show the public object that uses it.
    """
    trees = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        try:
            trees.append((i, ast.parse(_without_magics(cell.source))))
        except SyntaxError:
            continue  # not Python (or meant to fail): nothing to check
    found: list[str] = []
    roots: set[str] = set()  # names bound to pcm_lite modules or objects
    for i, tree in trees:
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    if _is_pcm_lite(alias.name):
                        if any(_is_private(part) for part in alias.name.split(".")):
                            found.append(f"cell {i}: line {node.lineno}: `import {alias.name}` is private")
                        roots.add(alias.asname or alias.name.split(".")[0])
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and _is_pcm_lite(node.module):
                names = [a.name for a in node.names if _is_private(a.name)]
                if any(_is_private(part) for part in node.module.split(".")):
                    names.insert(0, node.module)
                if names:
                    found.append(
                        f"cell {i}: line {node.lineno}: `from {node.module} import ...` imports private "
                        f"{', '.join(names)}"
                    )
                roots.update(a.asname or a.name for a in node.names if a.name != "*")
    for i, tree in trees:
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and _is_private(node.attr):
                base = node.value
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(base, ast.Name) and base.id in roots:
                    found.append(f"cell {i}: line {node.lineno}: uses private `{ast.unparse(node)}`")
            elif (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id == "getattr"
                and len(node.args) >= 2
                and isinstance(node.args[1], ast.Constant)
                and isinstance(node.args[1].value, str)
                and _is_private(node.args[1].value)
            ):
                base = node.args[0]
                while isinstance(base, ast.Attribute):
                    base = base.value
                if isinstance(base, ast.Name) and base.id in roots:
                    found.append(f"cell {i}: line {node.lineno}: uses private `{ast.unparse(node)}`")
    return found


def pasted_source_problems(nb: NotebookNode) -> list[str]:
    """Code cells that start with the old ``# pcm_lite: module.qualname`` marker of pasted package source.

    Package code is shown with ``show_source(obj)`` (:func:`pcm_lite.utils.show_source`), never pasted: a
    pasted copy drifts from the package and re-running it needs the module's private names.
    """
    found = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code" and PASTED_SOURCE_RE.match(cell.source.lstrip()):
            first = cell.source.lstrip().partition("\n")[0]
            found.append(
                f"cell {i}: starts with {first!r}: show package code with show_source(obj) "
                "(pcm_lite.utils) instead of pasting it"
            )
    return found


def exercise_name(source: str) -> str:
    """The name an exercise defines: its cell's first ``def`` / ``class``, else the first name assigned in
    the solution region (``""`` if none)."""
    body = "\n".join(ln for ln in source.split("\n") if BEGIN_SOLUTION not in ln and END_SOLUTION not in ln)
    try:
        tree = ast.parse(_without_magics(body))
    except SyntaxError:
        return ""
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            return node.name
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            return node.targets[0].id
    return ""


def _solution_lines(source: str, inside: bool = True) -> list[str]:
    """The code lines inside (or outside) the solution regions of ``source``, whitespace and comments gone."""
    out, now = [], False
    for line in source.split("\n"):
        if BEGIN_SOLUTION in line:
            now = True
        elif END_SOLUTION in line:
            now = False
        elif now == inside:
            code = re.sub(r"\s+", "", line.split("  #")[0] if "  #" in line else line)
            if code and not code.startswith("#"):
                out.append(code)
    return out


def leak_problems(nb: NotebookNode, number: str = "") -> list[str]:
    """Answers that stand before their exercise: a solution line in an earlier code cell, or a
    ``show_source`` of the package code the exercise asks for (:data:`pcm_lite.course.shortcuts.REFERENCES`)
    before it. Earlier solution regions do not count (learners see stubs there).
    """
    found = []
    for si, _ in exercise_pairs(nb):
        name = exercise_name(nb.cells[si].source)
        lines = [ln for ln in _solution_lines(nb.cells[si].source) if len(ln) >= MIN_LEAK_CHARS]
        refs = REFERENCES.get((number, name), ())
        for j, cell in enumerate(nb.cells[:si]):
            if cell.cell_type != "code":
                continue
            earlier = set(_solution_lines(cell.source, inside=False))
            for ln in lines:
                if ln in earlier:
                    found.append(f"cell {si} ({name}): its solution line {ln!r} already stands in cell {j}")
            for ref in refs:
                if re.search(rf"show_source\(\s*([\w.]+\.)?{re.escape(ref)}\b", cell.source):
                    found.append(f"cell {si} ({name}): cell {j} shows the package's {ref} before the "
                                 "exercise (show it after the check)")
    return found


def run_number_problems(nb: NotebookNode) -> list[str]:
    """Markdown cells that quote a decimal number as a result of the notebook's own run.

    A cell is reported when it holds a phrase of :data:`RUN_PHRASE_RE` ("in our run", "we measured", "the run
    above shows", "your printout", ...) and a decimal number (:data:`DECIMAL_RE`) anywhere in it. Numbers that
    are not run outputs (presets, the paper's results) are fine without such a phrase; a run's numbers belong
    in a code cell that formats them into the text (``display(Markdown(f"..."))``), which is never checked.
    """
    found = []
    for i, cell in enumerate(nb.cells):
        if cell.cell_type != "markdown":
            continue
        phrases = [m.group(0) for m in RUN_PHRASE_RE.finditer(cell.source)]
        numbers = DECIMAL_RE.findall(cell.source)
        if phrases and numbers:
            found.append(
                f"cell {i}: {phrases[0]!r} next to {', '.join(numbers[:4])}"
                f"{' ...' if len(numbers) > 4 else ''}: a run's numbers must come from the run (format them "
                "into the text in a hide-input code cell: display(Markdown(f\"...\")))"
            )
    return found


# ------------------------------------------------------------------------------------------------------------
# All checks of one notebook
# ------------------------------------------------------------------------------------------------------------


def hygiene_problems(path: str | os.PathLike) -> dict[str, list[str]]:
    """Every hygiene check of one notebook: ``{check name: [problems]}`` (an empty list means it passes).

    Checks: ``valid`` (nbformat), ``kernel`` (python3), ``size`` (< 200 KB), ``tags`` (only :data:`TAGS`),
    ``outputs`` (none, no execution counts), ``parameters`` (exactly one cell, literal assignments with a
    comment each, declares SEED and FULL), ``setup`` (seed_everything and set_threads called after it),
    ``exercises`` (>= 2; delimiters; each followed by a check cell with messages), ``title`` (first cell
    names the goals, prerequisites, paper section and run time), ``ending`` (summary and further reading),
    ``network`` (:func:`network_problems`), ``private`` (:func:`private_name_problems`), ``pasted``
    (:func:`pasted_source_problems`), ``leaks`` (:func:`leak_problems`) and ``numbers`` (a run's numbers in
    static markdown, :func:`run_number_problems`). The keys are :data:`CHECKS`.
    """
    path = Path(path)
    out: dict[str, list[str]] = {k: [] for k in CHECKS}
    size = path.stat().st_size
    if size >= MAX_NOTEBOOK_BYTES:
        out["size"].append(
            f"{size} bytes >= {MAX_NOTEBOOK_BYTES} (strip outputs; keep data out of notebooks)"
        )
    try:
        nb = load(path)
        nbformat.validate(nb)
    except Exception as err:  # noqa: BLE001 - report any reader/validator error as a problem
        out["valid"].append(f"{type(err).__name__}: {str(err)[:300]}")
        return out
    ks = nb.metadata.get("kernelspec", {})
    if ks.get("name") != "python3":
        out["kernel"].append(f"kernelspec.name is {ks.get('name')!r}, expected 'python3'")
    for i, cell in enumerate(nb.cells):
        for t in tags_of(cell):
            if t not in TAGS:
                out["tags"].append(f"cell {i}: unknown tag {t!r} (allowed: {', '.join(TAGS)})")
        if cell.cell_type == "code":
            if cell.get("outputs"):
                out["outputs"].append(f"cell {i}: has outputs")
            if cell.get("execution_count") is not None:
                out["outputs"].append(f"cell {i}: execution_count {cell.execution_count}")
            out["network"] += [f"cell {i}: {p}" for p in network_problems(cell.source)]
        if (BEGIN_SOLUTION in cell.source or END_SOLUTION in cell.source) and "solution" not in tags_of(cell):
            out["exercises"].append(f"cell {i}: solution delimiters in a cell not tagged 'solution'")
    # parameters + setup
    pidx = [i for i, c in enumerate(nb.cells) if "parameters" in tags_of(c)]
    if len(pidx) != 1:
        out["parameters"].append(f"expected exactly one cell tagged 'parameters', found {len(pidx)}")
    else:
        pcell = nb.cells[pidx[0]]
        if pcell.cell_type != "code":
            out["parameters"].append("the parameters cell is not a code cell")
        else:
            try:
                params = parse_parameters(pcell.source)
                missing = [p for p in REQUIRED_PARAMETERS if p not in params]
                if missing:
                    out["parameters"].append(f"missing required parameters {missing}")
                out["parameters"] += _parameter_comments(pcell.source)
            except ValueError as err:
                out["parameters"].append(str(err))
        later = "\n".join(c.source for c in nb.cells[pidx[0] + 1 :] if c.cell_type == "code")
        for fn in ("seed_everything(SEED", "set_threads("):
            if fn not in later:
                out["setup"].append(f"no {fn}...) call after the parameters cell")
    # exercises
    pairs = exercise_pairs(nb)
    if len(pairs) < 2:
        out["exercises"].append(f"{len(pairs)} exercise(s); at least 2 solution cells are required")
    for si, ci in pairs:
        cell = nb.cells[si]
        if cell.cell_type != "code":
            out["exercises"].append(f"cell {si}: solution cell must be a code cell")
        out["exercises"] += [f"cell {si}: {p}" for p in solution_problems(cell.source)]
        if ci is None:
            out["exercises"].append(f"cell {si}: solution cell is not followed by a code cell tagged 'check'")
        else:
            out["exercises"] += [f"cell {ci} (check): {p}" for p in _assert_messages(nb.cells[ci].source)]
    checked = {ci for _, ci in pairs if ci is not None}
    for i, cell in enumerate(nb.cells):
        if "check" in tags_of(cell) and i not in checked:
            out["exercises"].append(f"cell {i}: check cell does not directly follow a solution cell")
        if "solution" in tags_of(cell) and "check" in tags_of(cell):
            out["exercises"].append(f"cell {i}: a cell cannot be both 'solution' and 'check'")
    # title and ending
    first = nb.cells[0] if nb.cells else None
    if first is None or first.cell_type != "markdown" or not first.source.lstrip().startswith("# "):
        out["title"].append("the first cell must be markdown starting with '# <NN> <title>'")
    else:
        for pattern, what in TITLE_WORDS.items():
            if not re.search(pattern, first.source, re.IGNORECASE):
                out["title"].append(f"title cell does not mention {what} (/{pattern}/)")
    mds = "\n".join(c.source for c in nb.cells if c.cell_type == "markdown")
    for heading in ("summary", "further reading"):
        if not re.search(rf"^#+\s.*{heading}", mds, re.IGNORECASE | re.MULTILINE):
            out["ending"].append(f"no markdown heading containing {heading!r}")
    out["private"] = private_name_problems(nb)
    out["pasted"] = pasted_source_problems(nb)
    out["leaks"] = leak_problems(nb, path.name[:2])
    out["numbers"] = run_number_problems(nb)
    return out

