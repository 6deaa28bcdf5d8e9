"""The memory: entries on disk with revisions, a trash and a cached retrieval index
(:class:`MemoryStore`), a catalog of their names to search and page (:class:`MemoryCatalog`),
bundles to share a selection of entries (:func:`export_bundle`, :func:`import_bundle`), the
index rule both the store and :func:`index_from_entries` use, and partial entries grown by more
views of their object (:func:`merge_view`, :class:`EntryViews`), and the point budget of a
new entry's cloud (:func:`thin_to_entry_budget`)."""

from grim.memory._codec import EntrySummary
from grim.memory.budget import (
    DEFAULT_ENTRY_POINTS,
    ENTRY_VOXEL,
    budget_indices,
    thin_to_entry_budget,
)
from grim.memory.bundle import (
    ON_DUPLICATE,
    Bundle,
    BundleEntryInfo,
    BundleFile,
    BundleManifest,
    export_bundle,
    import_bundle,
    read_bundle,
)
from grim.memory.catalog import CatalogPage, CatalogQuery, CatalogRow, MemoryCatalog
from grim.memory.index import index_from_entries
from grim.memory.store import ON_CONFLICT, BulkAddReport, MemoryStore, content_id
from grim.memory.views import (
    EntryViews,
    MergedView,
    ViewMergeConfig,
    ViewRegistration,
    camera_direction,
    entry_views,
    merge_view,
    register_view,
    single_view,
    with_views,
)

__all__ = [
    "DEFAULT_ENTRY_POINTS",
    "ENTRY_VOXEL",
    "ON_CONFLICT",
    "ON_DUPLICATE",
    "Bundle",
    "BundleEntryInfo",
    "BundleFile",
    "BundleManifest",
    "BulkAddReport",
    "CatalogPage",
    "CatalogQuery",
    "CatalogRow",
    "EntrySummary",
    "EntryViews",
    "MemoryCatalog",
    "MemoryStore",
    "MergedView",
    "ViewMergeConfig",
    "ViewRegistration",
    "budget_indices",
    "camera_direction",
    "content_id",
    "entry_views",
    "export_bundle",
    "import_bundle",
    "index_from_entries",
    "merge_view",
    "read_bundle",
    "register_view",
    "single_view",
    "thin_to_entry_budget",
    "with_views",
]
