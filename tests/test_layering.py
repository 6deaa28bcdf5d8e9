"""The layers never point upward (ARCHITECTURE.md): ``grim`` imports no viser, click or
grim_studio; ``grim_studio`` uses only grim's public API -- no ``grim._x`` and no ``grim.x._y``
module. Read from the sources with ``ast``, so imports inside functions count too."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UI_AND_CLI = ("viser", "click", "grim_studio")


def imported_modules(source: str) -> list[tuple[int, str]]:
    """``(line, dotted name)`` of everything ``source`` imports, anywhere in it (module level,
    functions, ``if TYPE_CHECKING``); ``from a.b import c`` gives ``a.b.c`` (c may be a module).
    Relative imports are skipped: they stay inside their own package."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out += [(node.lineno, f"{node.module}.{alias.name}") for alias in node.names]
    return out


def upward_imports(source: str) -> list[str]:
    """Imports of the UI or the CLI (forbidden in ``grim``)."""
    return [
        f"line {line}: {name}"
        for line, name in imported_modules(source)
        if name.split(".")[0] in UI_AND_CLI
    ]


def private_grim_imports(source: str) -> list[str]:
    """Imports of a private part of ``grim`` (forbidden in ``grim_studio``)."""
    return [
        f"line {line}: {name}"
        for line, name in imported_modules(source)
        if name.split(".")[0] == "grim" and any(_is_private(p) for p in name.split(".")[1:])
    ]


def _is_private(part: str) -> bool:
    """``_x`` is private; a dunder such as ``__version__`` is public."""
    return part.startswith("_") and not (part.startswith("__") and part.endswith("__"))


def _sources(package: str) -> list[Path]:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no sources under {package}/"
    return files


def test_the_checker_sees_every_kind_of_import():
    src = (
        "import viser\n"
        "from click import command\n"
        "def f():\n"
        "    import grim_studio.app\n"
        "    from grim._atomic import atomic_write\n"
        "    from grim.memory import _codec\n"
        "    from grim.memory._codec import x\n"
        "from grim.align import align\n"
        "from grim import __version__\n"
        "from . import _local\n"
    )
    assert upward_imports(src) == [
        "line 1: viser",
        "line 2: click.command",
        "line 4: grim_studio.app",
    ]
    assert private_grim_imports(src) == [
        "line 5: grim._atomic.atomic_write",
        "line 6: grim.memory._codec",
        "line 7: grim.memory._codec.x",
    ]


@pytest.mark.parametrize("path", _sources("grim"), ids=lambda p: str(p.relative_to(ROOT)))
def test_grim_imports_no_ui_and_no_cli(path: Path):
    assert upward_imports(path.read_text()) == []


@pytest.mark.parametrize("path", _sources("grim_studio"), ids=lambda p: str(p.relative_to(ROOT)))
def test_grim_studio_uses_only_the_public_api_of_grim(path: Path):
    assert private_grim_imports(path.read_text()) == []


PANELS = ROOT / "grim_studio" / "panels"
PANEL_INFRASTRUCTURE = {"__init__", "base", "services", "memory_view", "session"}
"""Modules of ``grim_studio/panels`` that are not tabs: the leaf (``base``), the session's
services and the session itself, which alone knows the tabs (its ``TABS`` list)."""
TAB_MODULES = sorted(p.stem for p in PANELS.glob("*.py") if p.stem not in PANEL_INFRASTRUCTURE)


def panel_imports(source: str) -> set[str]:
    """The ``grim_studio.panels`` modules ``source`` imports (``from grim_studio.panels.x import
    y`` gives ``x``), anywhere in it, type-checking imports included."""
    prefix = "grim_studio.panels."
    return {
        name[len(prefix) :].split(".")[0]
        for _, name in imported_modules(source)
        if name.startswith(prefix)
    }


def test_the_tabs_are_found():
    assert {"scene", "memory", "query", "alignment", "grasps"} <= set(TAB_MODULES)


@pytest.mark.parametrize("tab", TAB_MODULES)
def test_a_tab_imports_neither_the_session_nor_another_tab(tab: str):
    imported = panel_imports((PANELS / f"{tab}.py").read_text())
    assert imported & ({"session"} | set(TAB_MODULES)) - {tab} == set()


@pytest.mark.parametrize("leaf", ["base", "services", "memory_view"])
def test_the_shared_panel_modules_import_no_tab_and_not_the_session(leaf: str):
    imported = panel_imports((PANELS / f"{leaf}.py").read_text())
    assert imported & ({"session"} | set(TAB_MODULES)) == set()


def test_the_session_builds_every_tab_from_one_tabs_list():
    tree = ast.parse((PANELS / "session.py").read_text())
    tabs = [
        node
        for node in tree.body
        if isinstance(node, ast.AnnAssign | ast.Assign)
        and "TABS"
        in [
            t.id
            for t in (node.targets if isinstance(node, ast.Assign) else [node.target])
            if isinstance(t, ast.Name)
        ]
    ]
    assert len(tabs) == 1, "session.py must define TABS once, at module level"
    value = tabs[0].value
    assert isinstance(value, ast.Tuple | ast.List)
    # each item is Tab("label", (PanelClass, ...), "K"): every tab module's panel is placed once
    placed = [
        panel.id
        for tab in value.elts
        if isinstance(tab, ast.Call) and len(tab.args) >= 2
        for panel in getattr(tab.args[1], "elts", [])
        if isinstance(panel, ast.Name)
    ]
    assert len(placed) == len(set(placed)) == len(TAB_MODULES), placed


def import_graph(package: str) -> dict[str, set[str]]:
    """Module -> the modules of ``package`` it imports at run time (lazy imports inside functions
    included; ``if TYPE_CHECKING:`` imports and a package's imports of its own submodules, its
    re-exports, left out). ``from a.b import c`` points at ``a.b.c`` when that is a module."""
    modules: dict[str, Path] = {}
    for path in _sources(package):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join(parts)] = path
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        type_only = {
            id(inner)
            for node in ast.walk(tree)
            if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.dump(node.test)
            for stmt in node.body
            for inner in ast.walk(stmt)
        }
        for node in ast.walk(tree):
            if id(node) in type_only:
                continue
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                targets = [
                    f"{node.module}.{a.name}"
                    if f"{node.module}.{a.name}" in modules
                    else node.module
                    for a in node.names
                ]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target != name and not target.startswith(name + "."):
                    graph[name].add(target)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    order: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        order[v] = low[v] = len(order)
        stack.append(v)
        for w in graph[v]:
            if w not in order:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], order[w])
        if low[v] == order[v]:
            component = []
            while True:
                w = stack.pop()
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in graph:
        if v not in order:
            visit(v)
    return cycles


def test_the_cycle_finder_finds_a_cycle_through_a_lazy_import():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_cycles(graph) == [["a", "b", "c"]]
    assert import_cycles({"a": {"b"}, "b": set()}) == []


@pytest.mark.parametrize("package", ["grim", "grim_studio"])
def test_no_module_imports_itself_through_others(package: str):
    graph = import_graph(package)
    assert "grim.eval.scorers" in graph or package != "grim"
    assert import_cycles(graph) == []


def top_level_imports(source: str, package: str) -> list[str]:
    """Names taken from ``package``'s own ``__init__`` (``from grim import X`` where ``X`` is
    not a submodule): a module inside the package that does this imports the package that is
    loading it."""
    submodules = {p.stem for p in (ROOT / package).iterdir() if p.suffix == ".py" or p.is_dir()}
    return [
        f"line {node.lineno}: from {package} import {alias.name}"
        for node in ast.walk(ast.parse(source))
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module == package
        for alias in node.names
        if alias.name not in submodules
    ]


def test_the_top_level_check_sees_a_lazy_import_of_the_package():
    src = "def f():\n    from grim import __version__\nfrom grim import io\n"
    assert top_level_imports(src, "grim") == ["line 2: from grim import __version__"]


@pytest.mark.parametrize(
    "path",
    [p for p in _sources("grim") if p != ROOT / "grim" / "__init__.py"],
    ids=lambda p: str(p.relative_to(ROOT)),
)
def test_no_grim_module_imports_the_top_level_grim_package(path: Path):
    assert top_level_imports(path.read_text(), "grim") == []
