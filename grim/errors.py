"""One exception family for everything GRIM raises on purpose.

Every message says what was wrong and, where there is a fixed set of choices, lists them.
"""

from __future__ import annotations


class GrimError(Exception):
    """Base class of every error GRIM raises deliberately."""


class InputError(GrimError, ValueError):
    """An argument or an array had the wrong shape, dtype, range or value."""


class LoadError(GrimError):
    """A file could not be read or did not hold what it should (names the file)."""


class MemoryStoreError(GrimError):
    """The memory store on disk is inconsistent, locked, or asked for something it lacks."""


class BundleError(GrimError):
    """A memory bundle was refused (traversal, checksum, size, schema ...)."""


class ModelUnavailableError(GrimError):
    """A backbone or text encoder was unknown or could not be loaded (lists the choices)."""


class FeatureMismatchError(GrimError):
    """Two feature sets came from different models or have different dimensions."""


class PipelineError(GrimError):
    """A pipeline stage could not run on what it was given (empty memory after filters ...)."""


class RegistrationError(PipelineError):
    """A view could not be registered to a memory entry well enough to merge it (says how
    well it fit and what was needed)."""
