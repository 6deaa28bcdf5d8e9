"""The installed distribution's version, read once from its metadata (``pyproject.toml`` is the
only place the number is written). A leaf module, so subpackages can stamp files with it without
importing :mod:`grim` itself."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

DISTRIBUTION = "grim-studio"
"""The distribution name in ``pyproject.toml`` (``[project] name``)."""

UNKNOWN_VERSION = "0+unknown"
"""The version reported when the distribution is not installed (e.g. run from a bare source
tree); a PEP 440 local version that sorts before every release."""


def installed_version() -> str:
    """``grim-studio``'s installed version, or :data:`UNKNOWN_VERSION` when not installed."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:
        return UNKNOWN_VERSION


__version__ = installed_version()
