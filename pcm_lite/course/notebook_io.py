"""Reading and writing course notebooks: the stripped ``.ipynb``, its jupytext ``.py`` pair, cell tags.

Every course notebook is a pair: ``NN_name.py`` (jupytext percent format, the file authors edit and review)
and ``NN_name.ipynb`` (stripped, what learners open). :func:`pair_problems` reports a pair whose two files
disagree; :func:`save` writes generated notebooks (student and nbgrader copies) stripped, with stable ids.
"""

from __future__ import annotations

import copy
import hashlib
import os
from pathlib import Path

import jupytext
import nbformat
from nbformat import NotebookNode

from pcm_lite import paths

KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}
#: the cell metadata :func:`strip` keeps: tags, and the nbgrader fields of an nbgrader source copy
KEPT_CELL_METADATA: tuple[str, ...] = ("tags", "nbgrader")
#: how many differing cells :func:`pair_problems` describes before it only counts them
MAX_PAIR_DIFFS = 3


def load(path: str | os.PathLike) -> NotebookNode:
    """Read a notebook (v4): ``.ipynb`` with nbformat, ``.py`` (jupytext percent format) with jupytext."""
    path = Path(path)
    if path.suffix == ".py":
        return jupytext.read(path)
    return nbformat.read(str(path), as_version=4)


def tags_of(cell: NotebookNode) -> list[str]:
    """The cell's tags (``[]`` if none)."""
    return list(cell.get("metadata", {}).get("tags", []))


def cell_error(cell: NotebookNode) -> str | None:
    """``"Ename: message"`` of the first error output of an executed cell, ``None`` if it did not raise."""
    for out in cell.get("outputs", []):
        if out.get("output_type") == "error":
            return f"{out.get('ename')}: {str(out.get('evalue'))[:200]}"
    return None


def strip(nb: NotebookNode) -> NotebookNode:
    """A copy without outputs, execution counts, and cell metadata other than tags (nbstripout-like).

    Only the keys of :data:`KEPT_CELL_METADATA` survive (an empty tag list is dropped).
    """
    nb = copy.deepcopy(nb)
    for cell in nb.cells:
        meta = cell.get("metadata", {})
        cell["metadata"] = {k: copy.deepcopy(meta[k]) for k in KEPT_CELL_METADATA if meta.get(k)}
        if cell.cell_type == "code":
            cell["outputs"] = []
            cell["execution_count"] = None
    keep = {k: nb.metadata[k] for k in ("kernelspec", "language_info") if k in nb.metadata}
    keep["kernelspec"] = dict(KERNELSPEC)
    keep.setdefault("language_info", {"name": "python"})
    nb.metadata = keep
    return nb


def stable_ids(nb: NotebookNode) -> NotebookNode:
    """Give every cell an id from a hash of its type and source (small diffs on a rebuild); returns ``nb``.

    Deterministic: the student version built twice has the same ids, which is how grading finds the
    instructor's check cells in a submission.
    """
    seen: dict[str, int] = {}
    for cell in nb.cells:
        h = hashlib.sha1(f"{cell.cell_type}\0{cell.source}".encode()).hexdigest()[:8]
        n = seen.get(h, 0)
        seen[h] = n + 1
        cell["id"] = h if n == 0 else f"{h}-{n}"
    return nb


def save(nb: NotebookNode, path: str | os.PathLike) -> Path:
    """Strip, give stable cell ids, validate and write ``nb`` to ``path`` as ``.ipynb`` (nbformat 4.5).

    For generated copies (student version, nbgrader source); a course notebook itself is written by
    ``jupytext --sync`` from its ``.py``.
    """
    path = Path(path)
    nb = strip(nb)
    nb.nbformat, nb.nbformat_minor = 4, 5
    stable_ids(nb)
    nbformat.validate(nb)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = nbformat.writes(nb)
    path.write_text(text if text.endswith("\n") else text + "\n", encoding="utf-8")
    return path


def _shown(path: Path) -> str:
    """``path`` relative to the repository when it lies inside it (for commands users can paste)."""
    try:
        return str(path.resolve().relative_to(paths.repo_root().resolve()))
    except ValueError:
        return str(path)


def _cell_difference(a: NotebookNode, b: NotebookNode) -> str:
    """What differs between two cells: type, tags, or the first differing source line."""
    if a.cell_type != b.cell_type:
        return f"{a.cell_type} in the .ipynb, {b.cell_type} in the .py"
    if tags_of(a) != tags_of(b):
        return f"tags {tags_of(a)} in the .ipynb, {tags_of(b)} in the .py"
    la, lb = a.source.splitlines(), b.source.splitlines()
    k = next((j for j, (x, y) in enumerate(zip(la, lb)) if x != y), min(len(la), len(lb)))
    if k == len(la) == len(lb):
        return "source differs (line endings or a trailing newline)"
    x, y = (la[k] if k < len(la) else ""), (lb[k] if k < len(lb) else "")
    col = next((j for j, (p, q) in enumerate(zip(x, y)) if p != q), min(len(x), len(y)))
    start = max(0, col - 20)  # show the lines from a little before the first differing character

    def show(lines: list[str], line: str) -> str:
        if k >= len(lines):
            return "<end>"
        return ("..." if start else "") + repr(line[start : start + 70])

    return f"source line {k + 1}: .ipynb has {show(la, x)}, .py has {show(lb, y)}"


def pair_problems(path: str | os.PathLike) -> list[str]:
    """Where the jupytext pair of a notebook disagrees: ``[]`` when ``NN.ipynb`` and ``NN.py`` match.

    ``path`` is either file of the pair. Both files are read with jupytext and compared cell by cell: cell
    type, source and tags (outputs, ids and other metadata are ignored). A missing partner is a problem.
    """
    path = Path(path)
    ipynb, script = path.with_suffix(".ipynb"), path.with_suffix(".py")
    missing = [p.name for p in (ipynb, script) if not p.is_file()]
    if missing:
        return [
            f"{' and '.join(missing)} missing: every notebook is a jupytext pair (pair it with "
            f"`jupytext --set-formats ipynb,py:percent {_shown(ipynb if ipynb.is_file() else script)}`)"
        ]
    try:
        have, want = jupytext.read(ipynb), jupytext.read(script)
    except Exception as err:  # noqa: BLE001 - any reader error is a problem of the pair
        return [f"cannot read the pair: {type(err).__name__}: {str(err)[:300]}"]
    problems = []
    if len(have.cells) != len(want.cells):
        problems.append(f"{ipynb.name} has {len(have.cells)} cells, {script.name} has {len(want.cells)}")
    diffs = [
        (i, _cell_difference(a, b))
        for i, (a, b) in enumerate(zip(have.cells, want.cells))
        if (a.cell_type, a.source, tags_of(a)) != (b.cell_type, b.source, tags_of(b))
    ]
    problems += [f"cell {i}: {what}" for i, what in diffs[:MAX_PAIR_DIFFS]]
    if len(diffs) > MAX_PAIR_DIFFS:
        problems.append(f"... and {len(diffs) - MAX_PAIR_DIFFS} more differing cells")
    if problems:
        problems.append(f"edit {script.name}, then sync the pair: jupytext --sync {_shown(script)}")
    return problems
