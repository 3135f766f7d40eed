"""The package's layers: imports at module top, no import cycle, nothing pointing back up.

Layers, bottom to top: core (config, paths, utils, outputs) -> data -> physics -> model -> evaluation ->
training -> bench -> experiments -> course -> cli. A module may import from its own layer and the layers
below it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "pcm_lite"
LAYERS = (
    "core", "data", "physics", "model", "evaluation", "training", "bench", "experiments", "course", "cli",
)
CORE = {"config", "paths", "utils", "outputs", "__init__"}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer_of(module: str) -> int:
    """Index in LAYERS of ``pcm_lite.<room>...``; the core modules and the package itself are layer 0."""
    parts = module.split(".")
    room = parts[1] if len(parts) > 1 else "__init__"
    if room == "__main__":  # ``python -m pcm_lite`` is the command line
        return LAYERS.index("cli")
    return 0 if room in CORE else LAYERS.index(room)


def pcm_imports(tree: ast.AST) -> list[tuple[ast.AST, str]]:
    """Every (node, imported pcm_lite module); ``from pcm_lite import x`` resolved to its submodule."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("pcm_lite"):
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                is_module = (ROOT.parent / Path(*sub.split("."))).with_suffix(".py").exists() or (
                    ROOT.parent / Path(*sub.split(".")) / "__init__.py").exists()
                out.append((node, sub if is_module else node.module))
        elif isinstance(node, ast.Import):
            out += [(node, a.name) for a in node.names if a.name.startswith("pcm_lite")]
    return out


MODULES = {module_name(p): ast.parse(p.read_text(), str(p)) for p in sorted(ROOT.rglob("*.py"))}


def graph() -> dict[str, set[str]]:
    g = {}
    for mod, tree in MODULES.items():
        deps = {dep for _, dep in pcm_imports(tree) if dep != mod}
        g[mod] = {d for d in deps if d in MODULES}
    return g


def test_every_import_of_pcm_lite_is_at_module_top():
    """Imports inside functions hide the real dependency graph (and the cycles it may hold)."""
    bad = []
    for mod, tree in MODULES.items():
        top = set(tree.body)
        for node, dep in pcm_imports(tree):
            if node not in top:
                bad.append(f"{mod}:{node.lineno} imports {dep} inside a function or block")
    assert not bad, "\n".join(bad)


def test_no_import_cycle():
    g = graph()
    state: dict[str, int] = {}
    cycles = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(g[node]):
            if state.get(dep) == 1:
                cycles.append(" -> ".join(stack[stack.index(dep):] + [dep]))
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = 2

    for node in sorted(g):
        if node not in state:
            visit(node, [node])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


def test_no_upward_import():
    bad = [f"{mod} (layer {LAYERS[layer_of(mod)]}) imports {dep} (layer {LAYERS[layer_of(dep)]})"
           for mod, deps in graph().items() for dep in deps if layer_of(dep) > layer_of(mod)]
    assert not bad, "\n".join(bad)


def test_detectors_catch_a_cycle_and_an_upward_import(monkeypatch):
    """The checks above can fail: a model module importing the CLI is upward, and a cycle when the CLI
    module imports it back."""
    fake = {"pcm_lite.model.fake": {"pcm_lite.cli.fake"}, "pcm_lite.cli.fake": {"pcm_lite.model.fake"}}
    monkeypatch.setattr(f"{__name__}.graph", lambda: fake)
    with pytest.raises(AssertionError, match="imports pcm_lite.cli.fake"):
        test_no_upward_import()
    with pytest.raises(AssertionError, match="import cycles"):
        test_no_import_cycle()


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_module_size_and_docstrings(mod):
    """Modules stay readable: <= 600 lines, a docstring on the module and on every public function/class."""
    tree = MODULES[mod]
    path = ROOT.parent / Path(*mod.split("."))
    path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
    n_lines = len(path.read_text().splitlines())
    assert n_lines <= 600, f"{path.name}: {n_lines} lines (split it: at most 600)"
    assert ast.get_docstring(tree), f"{mod}: no module docstring"
    missing = [node.name for node in tree.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))
               and not node.name.startswith("_") and not ast.get_docstring(node)]
    assert not missing, f"{mod}: public names without a docstring: {missing}"
