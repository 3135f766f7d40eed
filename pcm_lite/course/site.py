"""The course as a static website: Sphinx + MyST-NB over the notebooks executed at build time, offline.

``build_site(out)`` runs each notebook once with papermill (cached by the notebook's content, the package's
source and the bundled data, so an unchanged notebook is not re-run), removes what the public must not see
(``instructor`` cells; solution regions become the student stubs, their outputs kept), and renders the pages
with Sphinx: the course map as the landing page, one page per notebook with its outputs and figures, the
README's results and the instructors' guide, search, and per-page download links to the notebook and its
student version. MathJax is served from the site itself (``sphinx-mathjax-offline``), so neither the build
nor a page view fetches anything from the network. ``instructor=True`` keeps solutions and instructor notes.

The output folder is claimed with :func:`pcm_lite.outputs.claim_output`: a new or empty folder, or one an
earlier ``course site`` made; a rebuild deletes only the files its marker lists (the previous build) and
copies the new build over, so anything else in the folder survives. ``force=True`` writes into another
folder too, replacing only same-named files.
"""

from __future__ import annotations

import copy
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from nbformat import NotebookNode

try:  # the site's tools come with the site extra; the rest of the course tooling works without them
    from sphinx.cmd.build import build_main
except ImportError:  # pragma: no cover - exercised only without the dev extra
    build_main = None

from pcm_lite import __version__, paths
from pcm_lite.course.catalog import CELL_TIMEOUT_S, COURSE, course_map_markdown, list_notebooks, notebooks_dir
from pcm_lite.course.notebook_io import load, strip, tags_of
from pcm_lite.course.runner import run_notebook
from pcm_lite.course.student import CODE_STUB, TEXT_STUB, stub_source, student_notebook
from pcm_lite.outputs import (
    Claim,
    check_output,
    claim_output,
    copy_into,
    list_tree,
    record_output,
    remove_recorded,
)
from pcm_lite.utils import atomic_write_bytes

#: the README sections that become the site's results page
RESULTS_SECTIONS = ("Results",)
#: the command that claims the site's output folder (its marker names it)
COMMAND = "course site"
#: theme and extensions; every one ships its assets in its Python package (nothing from a CDN)
SPHINX_EXTENSIONS = ("myst_nb", "sphinx.ext.mathjax", "sphinx-mathjax-offline")


@dataclass
class SiteReport:
    """What :func:`build_site` did: pages written, notebooks executed vs taken from the cache."""

    out: Path
    executed: list[str] = field(default_factory=list)
    cached: list[str] = field(default_factory=list)
    pages: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """One line for the command line."""
        return (f"site in {self.out}: {len(self.pages)} pages; notebooks executed {len(self.executed)}, "
                f"from the cache {len(self.cached)}")


def source_fingerprint() -> str:
    """A hash of what outputs depend on besides the notebook itself: the package source, the bundled data."""
    h = hashlib.sha256(__version__.encode())
    pkg = Path(__file__).resolve().parents[1]
    for p in sorted(pkg.rglob("*.py")):
        h.update(str(p.relative_to(pkg)).encode())
        h.update(p.read_bytes())
    sums = paths.sample_dir() / "SHA256SUMS"
    if sums.is_file():
        h.update(sums.read_bytes())
    return h.hexdigest()[:16]


def executed_notebook(src: Path, cache: Path, fingerprint: str, timeout: int = CELL_TIMEOUT_S):
    """The executed version of ``src`` (a path in ``cache``) and whether it came from the cache.

    The key is the notebook's bytes plus :func:`source_fingerprint`; a failed run raises ``RuntimeError``
    naming the notebook and the cell.
    """
    key = hashlib.sha256(src.read_bytes() + fingerprint.encode()).hexdigest()[:16]
    out = cache / f"{src.stem}-{key}.ipynb"
    if out.is_file():
        return out, True
    for old in cache.glob(f"{src.stem}-*.ipynb"):  # an older version of the same notebook
        old.unlink()
    tmp = cache / f".{src.stem}-{key}.running.ipynb"
    rec = run_notebook(src, tmp, timeout=timeout)
    if not rec.ok:
        raise RuntimeError(f"{src.name} failed while building the site: {rec.error}")
    tmp.replace(out)
    return out, False


def public_version(nb: NotebookNode, instructor: bool) -> NotebookNode:
    """What the site shows of an executed notebook: without ``instructor`` cells and with solutions stubbed
    (outputs kept), unless ``instructor``."""
    nb = copy.deepcopy(nb)
    if instructor:
        return nb
    cells = []
    for cell in nb.cells:
        tags = tags_of(cell)
        if "instructor" in tags:
            continue
        if "solution" in tags:
            cell.source = stub_source(cell.source, CODE_STUB if cell.cell_type == "code" else TEXT_STUB)
        cells.append(cell)
    nb.cells = cells
    return nb


def _write_if_changed(path: Path, text: str | bytes) -> None:
    """Write ``path`` only when its content changes, so Sphinx's incremental build skips unchanged pages."""
    data = text.encode() if isinstance(text, str) else text
    if path.is_file() and path.read_bytes() == data:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)


def _download_cell(stem: str, instructor: bool) -> NotebookNode:
    """The markdown cell at the top of each page: download links (files under the site's ``downloads/``)."""
    full = "the notebook (with solutions)" if instructor else "the notebook as shown here"
    text = (f'<p class="pcm-downloads">Download: <a href="../downloads/{stem}.ipynb" download>{full}</a> · '
            f'<a href="../downloads/{stem}_student.ipynb" download>the student version</a> '
            "(open either in JupyterLab)</p>")
    return NotebookNode(cell_type="markdown", metadata={}, source=text, id=f"download-{stem}"[:64])


def _markdown_links_to_pages(text: str) -> str:
    """Repository-relative links of the README / guide rewritten for the site: notebooks become their pages,
    other repository files become code (the site has no copy of them)."""
    def repl(m: re.Match) -> str:
        label, target = m.group(1), m.group(2)
        if re.match(r"^[a-z]+://", target) or target.startswith("#"):
            return m.group(0)
        name = Path(target.split("#")[0]).name
        if re.match(r"^\d\d_.*\.ipynb$", name):
            return f"[{label}](notebooks/{name[:-6]}.ipynb)"
        if name == "INSTRUCTORS.md":
            return f"[{label}](instructors.md)"
        return f"{label} (`{target}`)" if label.strip("`") != target else f"`{target}`"
    return re.sub(r"(?<!!)\[([^\]]+)\]\(([^)\s]+)\)", repl, text)


def _readme_sections(names: tuple[str, ...]) -> str:
    """The ``## name`` sections of the repository README (each up to the next ``## `` heading)."""
    text = (paths.repo_root() / "README.md").read_text()
    parts = re.split(r"(?m)^## ", text)
    keep = [p for p in parts[1:] if p.split("\n", 1)[0].strip() in names]
    return "\n".join("## " + p for p in keep)


def _index_page() -> str:
    """The landing page: what the course is, the course map with links to the pages, the other pages."""
    readme = (paths.repo_root() / "README.md").read_text()
    intro = readme.split("\n## ", 1)[0].split("\n", 1)[1].strip()  # below the title, above the first section
    toc = "\n".join(f"notebooks/{les.slug}" for les in COURSE)
    return f"""# pcm-lite: the course

{_markdown_links_to_pages(intro)}

Each page below is a notebook of the course, run when this site was built, with its outputs and figures.
Every page has links to download the notebook and its student version (exercises as stubs).

## The course map

{course_map_markdown(link_prefix="notebooks/")}

Also: [results of `pcm-lite reproduce`](results.md) and the [instructors' guide](instructors.md).

```{{toctree}}
:maxdepth: 1
:caption: Notebooks
:hidden:

{toc}
```

```{{toctree}}
:maxdepth: 1
:caption: More
:hidden:

results
instructors
```
"""


def _conf_py(instructor: bool) -> str:
    """Sphinx configuration: MyST-NB renders the executed notebooks as they are (no execution by Sphinx)."""
    return f'''# Generated by pcm_lite.course.site; edit that module, not this file.
project = "pcm-lite{' (instructor version)' if instructor else ''}"
author = "pcm-lite"
extensions = {list(SPHINX_EXTENSIONS)!r}
exclude_patterns = ["_build", "**.ipynb_checkpoints"]
nb_execution_mode = "off"
nb_ipywidgets_js = {{}}
myst_enable_extensions = ["dollarmath", "amsmath"]
nb_render_markdown_format = "myst"  # Markdown printed by a cell typesets its $math$ too
myst_heading_anchors = 3
html_theme = "sphinx_book_theme"
html_title = project
html_theme_options = {{
    "use_download_button": False,
    "use_fullscreen_button": False,
    "use_repository_button": False,
    "home_page_in_toc": True,
    "show_navbar_depth": 1,
}}
html_context = {{"default_mode": "light"}}
html_extra_path = ["_extra"]
html_show_sourcelink = False
suppress_warnings = ["mystnb.unknown_mime_type", "myst.header"]


def setup(app):
    # MathJax on every page: the navigation shows notebook titles with math on pages that have none
    app.set_html_assets_policy("always")
'''


def install_site(html: str | Path, claim: Claim) -> list[str]:
    """Put the built ``html`` tree into the claimed output folder; return the files written.

    The previous build's files (listed in the folder's marker) that this build does not have are deleted,
    the new build is copied over (same-named files replaced), folders the previous build made and left empty
    are removed, and the marker then lists exactly this build. Nothing the marker does not list is deleted.
    """
    out, prev = claim.folder, claim.previous
    if prev is not None:
        new_files = set(list_tree(html)[0])
        remove_recorded(out, [f for f in prev.files if f not in new_files])
    files, dirs, made = copy_into(html, out)
    old_dirs = set(prev.dirs) if prev is not None else set()
    remove_recorded(out, [], sorted(old_dirs - set(dirs)))
    record_output(out, COMMAND, files=files, dirs=[d for d in dirs if d in made or d in old_dirs])
    return files


def build_site(out: str | Path, instructor: bool = False, cache: str | Path | None = None,
               notebooks: list[Path] | None = None, quiet: bool = True, force: bool = False) -> SiteReport:
    """Build the site into ``out`` (HTML) and return a :class:`SiteReport`.

    ``cache`` (default ``<cache_dir>/site``) holds the executed notebooks and the Sphinx source; a second
    build with nothing changed re-runs no notebook and re-renders no page. ``out`` must be new, empty or a
    site built before (else :class:`pcm_lite.outputs.OutputFolderError`, unless ``force``): see
    :func:`install_site` for what a rebuild replaces.
    """
    out = Path(out).resolve()
    check_output(out, COMMAND, force)  # refuse before the long build
    if build_main is None:
        raise RuntimeError('building the site needs Sphinx and MyST-NB: pip install -e ".[site]"')
    cache = Path(cache) if cache else paths.cache_dir() / "site"
    kind = "instructor" if instructor else "public"
    src, executed_dir = cache / f"src-{kind}", cache / "executed"
    executed_dir.mkdir(parents=True, exist_ok=True)
    report = SiteReport(out)
    fingerprint = source_fingerprint()
    for nb_path in notebooks if notebooks is not None else list_notebooks():
        nb_path = Path(nb_path)
        done, hit = executed_notebook(nb_path, executed_dir, fingerprint)
        (report.cached if hit else report.executed).append(nb_path.name)
        page = public_version(load(done), instructor)
        page.cells.insert(1, _download_cell(nb_path.stem, instructor))
        _write_if_changed(src / "notebooks" / nb_path.name, json.dumps(page, indent=1, sort_keys=True))
        shown = strip(public_version(load(nb_path), instructor))
        _write_if_changed(src / "_extra" / "downloads" / nb_path.name, json.dumps(shown, indent=1))
        student = student_notebook(load(nb_path), where=str(nb_path))
        _write_if_changed(src / "_extra" / "downloads" / f"{nb_path.stem}_student.ipynb",
                          json.dumps(student, indent=1))
        report.pages.append(f"notebooks/{nb_path.stem}")
    figures = paths.repo_root() / "figures"
    for png in sorted(figures.glob("*.png")):  # the static diagrams the notebooks' markdown shows
        _write_if_changed(src / "figures" / png.name, png.read_bytes())
    guide = (notebooks_dir() / "INSTRUCTORS.md").read_text()
    _write_if_changed(src / "index.md", _index_page())
    _write_if_changed(src / "results.md", "# Results\n\n" + _markdown_links_to_pages(
        _readme_sections(RESULTS_SECTIONS).replace("## Results", "", 1)))
    _write_if_changed(src / "instructors.md", _markdown_links_to_pages(guide))
    _write_if_changed(src / "conf.py", _conf_py(instructor))
    report.pages += ["index", "results", "instructors"]
    html = cache / f"build-{kind}" / "html"  # MyST-NB writes its jupyter_execute/ beside html/, not in out
    args = [str(src), str(html), "-b", "html", "-d", str(cache / f"build-{kind}" / "doctrees"), "-j", "1"]
    if quiet:
        args.append("-q")
    if build_main(args) != 0:
        raise RuntimeError(f"sphinx-build failed for {src} (run `pcm-lite course site` without --quiet)")
    install_site(html, claim_output(out, COMMAND, force))
    return report
