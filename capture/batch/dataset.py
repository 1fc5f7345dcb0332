"""Writing the dataset folder (layout: :mod:`img_core.dataset`), item by item.

Each item is staged in a temporary folder and swapped into ``items/NAME/`` whole; its
``item.json`` (the manifest entry) says whether it is done or failed and under which key. The
top-level arrays and manifest are rebuilt from the items at each commit, each file written to a
temporary name and renamed, so an interrupted batch leaves a valid dataset of the items
finished so far.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import CaptureError
from img_core.dataset import FACES, ITEMS, MANIFEST, SUMMARY, VERTICES
from img_core.errors import OutputError
from img_core.io import held_interrupts

ITEM_FILE = "item.json"
THUMBNAIL = "thumbnail.png"
CONTACT_SHEET = "contact_sheet.png"
ARRAYS = "arrays.npz"
"""Per item: the final mesh's vertices (float32) and faces, for stacking without a PLY reader."""


def stage_item(items: Path, name: str, outputs) -> Path:
    """Write one item's outputs (:class:`capture.app.ItemOutputs`) into a new staging folder
    under ``items`` and return it; the driver adds ``item.json`` and swaps it in. Local
    workers call this themselves, so that only a small result crosses the process pipe (a
    worker stopped mid-send of a large one could leave a partial message that blocks the
    pool for good)."""
    from capture.app import write_outputs
    from capture.outputs.preview import write_png

    stage = Path(tempfile.mkdtemp(prefix=f".{name}.partial-", dir=items))
    try:
        write_outputs(stage, outputs)
        np.savez(stage / ARRAYS, vertices=np.asarray(outputs.vertices, np.float32),
                 faces=np.asarray(outputs.faces, np.int32))
        if outputs.thumbnail is not None:
            write_png(stage / THUMBNAIL, outputs.thumbnail)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    return stage


def faces_digest(faces: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(faces, dtype="<i4").tobytes()).hexdigest()[:16]


class DatasetWriter:
    """The dataset folder ``root``: reads back what earlier runs finished, writes new items."""

    def __init__(self, root: str | Path) -> None:
        from img_core.io import check_outdir

        self.root = check_outdir(root)
        self.items = self.root / ITEMS
        self.last_commit = 0.0

    def ensure(self) -> None:
        """Create the folders on the first write (a batch refused before any item leaves no
        empty dataset behind)."""
        try:
            self.items.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"cannot create dataset folder {self.root}: {exc.strerror}") \
                from None

    # -- what is there -------------------------------------------------------------------

    def stored(self) -> dict[str, dict[str, Any]]:
        """Every item's entry on disk by name (an unreadable ``item.json`` counts as absent)."""
        found: dict[str, dict[str, Any]] = {}
        if not self.items.is_dir():
            return found
        self.clear_staging()
        for folder in sorted(self.items.iterdir()):
            path = folder / ITEM_FILE
            if folder.name.startswith(".") or not path.is_file():
                continue
            try:
                entry = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            usable = isinstance(entry, dict) and (
                entry.get("status") == "failed"
                or (entry.get("status") == "done" and (folder / ARRAYS).is_file()))
            if usable:
                found[folder.name] = entry
        return found

    # -- writing an item -----------------------------------------------------------------

    def _swap_in(self, stage: Path, name: str) -> None:
        target = self.items / name
        old = None
        with held_interrupts(then_raise=True):
            if target.exists():
                old = Path(tempfile.mkdtemp(prefix=f".{name}.old-", dir=self.items))
                target.replace(old / name)
            stage.replace(target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    @contextlib.contextmanager
    def _staged(self, name: str, stage: Path | None = None) -> Iterator[Path]:
        self.ensure()
        if stage is None:
            stage = Path(tempfile.mkdtemp(prefix=f".{name}.partial-", dir=self.items))
        try:
            yield stage
            self._swap_in(stage, name)
        except OSError as exc:
            raise OutputError(f"cannot write item {name} in {self.items}: {exc.strerror}") \
                from None
        finally:
            shutil.rmtree(stage, ignore_errors=True)

    def write_item(self, entry: dict[str, Any], outputs=None, staged: Path | None = None
                   ) -> None:
        """Write one finished item, ``item.json`` last: its outputs (sent back by a Ray
        actor), or the folder a local worker ``staged``, or nothing but the entry (failed)."""
        self.ensure()
        if staged is None and outputs is not None:
            staged = stage_item(self.items, entry["name"], outputs)
        with self._staged(entry["name"], staged) as stage:
            (stage / ITEM_FILE).write_text(json.dumps(entry, indent=2) + "\n")

    def clear_staging(self) -> None:
        """Remove staging and replaced folders left by stopped workers or a killed run."""
        if not self.items.is_dir():
            return
        for left in self.items.glob(".*.*-*"):
            if left.is_dir() and (".partial-" in left.name or ".old-" in left.name):
                shutil.rmtree(left, ignore_errors=True)

    def copy_item(self, source: str, entry: dict[str, Any]) -> None:
        """An item done under another name (same content and settings): copied, not meshed."""
        with self._staged(entry["name"]) as stage:
            for f in (self.items / source).iterdir():
                if f.is_file() and f.name != ITEM_FILE:
                    shutil.copy2(f, stage / f.name)
            (stage / ITEM_FILE).write_text(json.dumps(entry, indent=2) + "\n")

    # -- the stacked arrays ----------------------------------------------------------------

    def commit(self, entries: list[dict[str, Any]], summary: dict[str, Any] | None = None
               ) -> int:
        """Rebuild ``vertices.npy``, ``faces.npy`` and the manifest from ``entries`` (manifest
        order; each done entry's arrays read from its item folder). Returns the row count."""
        self.ensure()
        done = [e for e in entries if e["status"] == "done"]
        digests = {e.get("faces_digest") for e in done}
        if len(digests) > 1:
            raise CaptureError("items of this batch have different triangles; "
                               "was the dataset folder written with another reference?")
        rows: list[dict[str, Any]] = []
        tmp: list[tuple[Path, Path]] = []
        try:
            faces = None
            vertices = None
            for i, entry in enumerate(done):
                with np.load(self.items / entry["name"] / ARRAYS) as arrays:
                    if vertices is None:
                        faces = arrays["faces"]
                        path = self._tmp(VERTICES)
                        tmp.append((path, self.root / VERTICES))
                        vertices = np.lib.format.open_memmap(
                            path, mode="w+", dtype=np.float32,
                            shape=(len(done), *arrays["vertices"].shape))
                    vertices[i] = arrays["vertices"]
            if vertices is None:
                path = self._tmp(VERTICES)
                tmp.append((path, self.root / VERTICES))
                np.save(path, np.zeros((0, 0, 3), np.float32))
                faces = np.zeros((0, 3), np.int32)
            else:
                vertices.flush()
                del vertices
            path = self._tmp(FACES)
            tmp.append((path, self.root / FACES))
            np.save(path, np.asarray(faces, np.int32))
            row = 0
            for entry in entries:
                shown = {k: v for k, v in entry.items() if k != "faces_digest"}
                shown["row"] = None
                if entry["status"] == "done":
                    shown["row"], row = row, row + 1
                rows.append(shown)
            path = self._tmp(MANIFEST)
            tmp.append((path, self.root / MANIFEST))
            path.write_text("".join(json.dumps(r) + "\n" for r in rows))
            if summary is not None and (sheet := self._contact_sheet(done)) is not None:
                path = self._tmp(CONTACT_SHEET)
                tmp.append((path, self.root / CONTACT_SHEET))
                from capture.outputs.preview import write_png

                write_png(path, sheet)
            if summary is not None:
                path = self._tmp(SUMMARY)
                tmp.append((path, self.root / SUMMARY))
                path.write_text(json.dumps(summary, indent=2) + "\n")
            with held_interrupts(then_raise=True):
                for source, target in tmp:
                    source.replace(target)
            tmp.clear()
        except OSError as exc:
            raise OutputError(f"cannot write the dataset in {self.root}: {exc.strerror}") \
                from None
        finally:
            for source, _ in tmp:
                source.unlink(missing_ok=True)
        self.last_commit = time.monotonic()
        return len(done)

    def _contact_sheet(self, done: list[dict[str, Any]]) -> np.ndarray | None:
        """Every done item's thumbnail (the final mesh coloured by its distance to the cloud)
        in one grid, in row order; None when no item has one (``--no-preview``)."""
        from PIL import Image

        from capture.outputs.preview import contact_sheet

        thumbs, names = [], []
        for entry in done:
            path = self.items / entry["name"] / THUMBNAIL
            if path.is_file():
                with Image.open(path) as image:
                    thumbs.append(np.asarray(image.convert("RGB")))
                names.append(entry["name"])
        return contact_sheet(thumbs, names) if thumbs else None

    def _tmp(self, name: str) -> Path:
        # The name ends as the real one (.npy): np.save would append ".npy" otherwise.
        handle, path = tempfile.mkstemp(prefix=f".{name}.partial-", suffix=Path(name).suffix,
                                        dir=self.root)
        os.close(handle)
        return Path(path)
