"""GRIM Studio: the Viser web app and the ``grim-studio`` command line around :mod:`grim`."""

from grim import __version__

__all__ = ["__version__"]
