"""The memory: entries on disk with revisions, a trash and a cached retrieval index
(:class:`MemoryStore`), bundles to share a selection of entries (:func:`export_bundle`,
:func:`import_bundle`), and the index rule both the store and :func:`index_from_entries` use."""

from grim.memory._codec import EntrySummary
from grim.memory.bundle import (
    Bundle,
    BundleEntryInfo,
    BundleFile,
    BundleManifest,
    export_bundle,
    import_bundle,
    read_bundle,
)
from grim.memory.index import index_from_entries
from grim.memory.store import ON_CONFLICT, MemoryStore

__all__ = [
    "ON_CONFLICT",
    "Bundle",
    "BundleEntryInfo",
    "BundleFile",
    "BundleManifest",
    "EntrySummary",
    "MemoryStore",
    "export_bundle",
    "import_bundle",
    "index_from_entries",
    "read_bundle",
]
