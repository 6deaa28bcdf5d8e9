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
    assert len(value.elts) == len(TAB_MODULES)
