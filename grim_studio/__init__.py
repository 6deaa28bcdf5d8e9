"""GRIM Studio: the Viser web app and the ``grim-studio`` command line around :mod:`grim`."""

__version__ = "0.1.0"
