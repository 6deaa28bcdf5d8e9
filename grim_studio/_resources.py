"""Where the shipped data lives: the default memory and the example scenes.

The repository keeps them at its top level (``memory_store/``, ``examples/scenes/``); a wheel
carries the same files as the data packages ``grim_studio._memory_store`` and
``grim_studio._example_scenes`` (``pyproject.toml`` maps the two folders onto them at build
time). Both are found through :mod:`importlib.resources` first; a checkout (run from source,
or an editable install, whose finder cannot map a data package inside a regular one) falls back
to its top-level folders, which hold the same files.

The shipped memory of an installed copy lies inside site-packages and must never be written:
:func:`is_installed_shipped_memory` tells the commands to open it read-only.
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

MEMORY_PACKAGE = "grim_studio._memory_store"
"""The data package holding the shipped memory in a wheel."""

SCENES_PACKAGE = "grim_studio._example_scenes"
"""The data package holding the example scenes in a wheel."""

_CHECKOUT = Path(__file__).resolve().parents[1]
"""The folder above the ``grim_studio`` package: the repository root in a checkout."""


def _package_dir(package: str) -> Path | None:
    """The folder of an installed data package, or ``None`` where it is not installed (a
    checkout run from source) or not a plain folder (a zip import cannot be opened as a store)."""
    try:
        root = importlib.resources.files(package)
    except (ModuleNotFoundError, TypeError):
        return None
    if isinstance(root, Path):
        return root if root.is_dir() else None
    # the data packages hold no __init__.py: a namespace package, seen as a MultiplexedPath
    for child in root.iterdir():
        if isinstance(child, Path):
            return child.parent
    return None


def is_checkout() -> bool:
    """Whether ``grim_studio`` runs from a source checkout (its repository around it)."""
    return (_CHECKOUT / "pyproject.toml").is_file() and (_CHECKOUT / "memory_store").is_dir()


def shipped_memory() -> Path | None:
    """The shipped default memory (40 entries): the data package, else a checkout's
    ``memory_store/``; ``None`` when neither is there."""
    found = _package_dir(MEMORY_PACKAGE)
    if found is not None:
        return found
    own = _CHECKOUT / "memory_store"
    return own if is_checkout() and (own / "store.json").is_file() else None


def example_scenes() -> Path:
    """The example scenes: the data package, else a checkout's ``examples/scenes`` (a folder
    that may not exist, which the studio shows as no examples)."""
    found = _package_dir(SCENES_PACKAGE)
    return _CHECKOUT / "examples" / "scenes" if found is None else found


def is_installed_shipped_memory(path: Path) -> bool:
    """Whether ``path`` is the shipped memory inside an installed copy (never to be written;
    a checkout's own ``memory_store/`` is the developer's to edit)."""
    if is_checkout():
        return False
    installed = _package_dir(MEMORY_PACKAGE)
    if installed is None:
        return False
    try:
        return path.resolve() == installed.resolve()
    except OSError:
        return False
