"""Bundles panel, a folder of the Memory tab: export the entries the tab's search finds as a
``.zip`` browser download, and import an uploaded bundle (validated by
:func:`grim.memory.import_bundle`; a refusal is shown and the store is left unchanged)."""

from __future__ import annotations

import logging
import re
import tempfile
from pathlib import Path

import viser

from grim import export_bundle, import_bundle
from grim.errors import BundleError, InputError
from grim.memory import CatalogQuery, MemoryCatalog
from grim_studio.panels.base import Panel, Services, human_bytes, over_limit
from grim_studio.panels.services import refuse_uploads_over

log = logging.getLogger(__name__)

MAX_BUNDLE_UPLOAD_BYTES = 512 * 1024 * 1024


def bundle_filename(query: CatalogQuery) -> str:
    """A download name that says what the bundle holds, e.g. ``grim-mug-pour.zip``."""
    parts = [query.object_contains, query.task_contains, query.text, query.source or ""]
    slug = "-".join(
        p for p in (re.sub(r"[^a-zA-Z0-9]+", "_", p).strip("_").lower() for p in parts) if p
    )
    return f"grim-{slug or 'all'}.zip"


class BundlesPanel(Panel):
    """Controls of the *Bundles* folder of the Memory tab."""

    title = "Bundles"

    def __init__(self, services: Services) -> None:
        super().__init__(services)
        self.catalog: MemoryCatalog = MemoryCatalog((), (), (), ())
        self.query = CatalogQuery()
        """The Memory tab's search (:meth:`on_memory_search`): a bundle holds what it finds."""
        self.selected_ids: list[str] = []
        self.last_export: bytes | None = None
        gui = services.client.gui
        cb = services.callback

        self.selection = gui.add_markdown("")
        self.export_button = gui.add_button("Export bundle (download)", icon=viser.Icon.DOWNLOAD)
        # a folder hides the import in read-only mode (viser draws an upload button created
        # with visible=False all the same)
        with gui.add_folder("Import", visible=not services.read_only):
            gui.add_markdown(
                "Upload a `.zip` bundle: it is checked completely before anything is written."
            )
            self.upload = gui.add_upload_button(
                "Import a bundle", icon=viser.Icon.UPLOAD, mime_type=".zip"
            )
            self.import_result = gui.add_markdown("")

        self.export_button.on_click(cb(lambda _: self.export()))
        self.upload.on_upload(cb(lambda _: self._on_upload()))
        refuse_uploads_over(
            services.client, self.upload, MAX_BUNDLE_UPLOAD_BYTES, self._refuse_upload
        )
        self.refresh()

    def on_memory_changed(self) -> None:
        self.refresh()

    def on_memory_search(self, query: CatalogQuery) -> None:
        if query != self.query:
            self.query = query
            self._update_selection()

    def refresh(self) -> None:
        """Re-read the memory's catalog (its names only) and redo the selection."""
        self.catalog = self.services.memory.read(lambda s: s.catalog())
        with self.services.client.atomic():
            self._update_selection()

    def _update_selection(self) -> None:
        query = self.query
        matches = self.catalog.search(query)
        self.selected_ids = [str(self.catalog.ids[i]) for i in matches]
        n = len(self.selected_ids)
        what = "every entry" if query.empty else "the entries the search above finds"
        self.selection.content = f"Export: **{n:,}** of {len(self.catalog):,} entries ({what})"
        self.export_button.disabled = n == 0

    def export(self) -> bytes:
        """Export the selection and send it to this tab as a download; returns the bytes."""
        ids, name = list(self.selected_ids), bundle_filename(self.query)
        if not ids:
            raise InputError("nothing to export: no entry matches the search")
        with tempfile.TemporaryDirectory(prefix="grim-export-") as tmp:
            out = Path(tmp) / "bundle.zip"
            manifest = self.services.memory.read(lambda s: export_bundle(s, out, ids=ids))
            data = out.read_bytes()
        self.last_export = data
        self.services.client.send_file_download(name, data, save_immediately=True)
        n = len(manifest.entries)
        log.info(
            "client %s: exported %d entries as %s (%d bytes)",
            self.services.client.client_id,
            n,
            name,
            len(data),
        )
        self.services.notify(
            "Bundle exported", f"{name}: {n} entries, {human_bytes(len(data))}", seconds=5
        )
        return data

    def _refuse_upload(self, filename: str, size: int) -> None:
        """Called as the browser announces a bundle over the limit (before any byte is kept)."""
        name = Path(filename).name or "bundle.zip"
        self.import_result.content = f"**Refused** `{name}`: too large"
        self.services.notify(
            "Upload refused",
            f"bundle {name!r}: {over_limit(size, MAX_BUNDLE_UPLOAD_BYTES)}",
            color="red",
            seconds=None,
        )

    def _on_upload(self) -> None:
        file = self.upload.value
        name = Path(file.name).name or "bundle.zip"
        if len(file.content) > MAX_BUNDLE_UPLOAD_BYTES:
            raise InputError(f"{name}: {over_limit(len(file.content), MAX_BUNDLE_UPLOAD_BYTES)}")
        try:
            ids = self.services.memory.write(lambda s: import_bundle(s, file.content, name=name))
        except BundleError as exc:
            self.import_result.content = f"**Refused** `{name}`: {exc}"
            log.info("client %s: refused the bundle %s", self.services.client.client_id, name)
            raise
        log.info(
            "client %s: imported %d entries from %s", self.services.client.client_id, len(ids), name
        )
        self.import_result.content = f"Imported **{len(ids)}** entries from `{name}`: " + ", ".join(
            f"`{i}`" for i in ids[:10]
        )
        self.services.notify("Bundle imported", f"{len(ids)} entries from {name}", seconds=5)
        self.services.memory_changed()
