"""An isomorphic-mesh dataset on disk, and loading it for training.

Every mesh of a dataset deforms one reference, so the meshes stack into one array:

- ``vertices.npy``: (N, V, 3) float32, row ``i`` the mesh of the manifest's ``i``-th finished
  item (rows follow the manifest's order; failed items have no row);
- ``faces.npy``: (F, 3) int32, the triangles every row shares;
- ``manifest.jsonl``: one JSON object per input (name, source, status, error, seconds, points,
  cloud-to-mesh distance, self-intersections, seed, frame, ``row``), which pandas
  (``read_json(path, lines=True)``) and Arrow (``pyarrow.json.read_json``) read as they are;
- ``items/NAME/``: each item's outputs as a single run writes them.

``img-capture --batch`` writes it (``capture.batch``); this module only reads it, so that a
training script needs neither the capture application nor Open3D.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from img_core.errors import InputError

VERTICES = "vertices.npy"
FACES = "faces.npy"
MANIFEST = "manifest.jsonl"
ITEMS = "items"
SUMMARY = "summary.json"


@dataclass(frozen=True)
class MeshDataset:
    """A loaded dataset: ``vertices`` (N, V, 3) float32 memory-mapped, ``faces`` (F, 3) int32,
    ``manifest`` one dict per input (failed ones included), ``rows`` the manifest entries of
    the N finished items in row order."""

    root: Path
    vertices: np.ndarray
    faces: np.ndarray
    manifest: list[dict[str, Any]]

    @property
    def rows(self) -> list[dict[str, Any]]:
        return [m for m in self.manifest if m.get("row") is not None]

    def __len__(self) -> int:
        return int(self.vertices.shape[0])

    def torch(self, names: bool = False):
        """A ``torch.utils.data.Dataset`` over the rows (see :func:`torch_dataset`)."""
        return torch_dataset(self, names=names)


def read_manifest(path: str | Path) -> list[dict[str, Any]]:
    """The manifest's entries, in order; a damaged line is an :class:`InputError`."""
    entries = []
    with Path(path).open() as fh:
        for number, line in enumerate(fh, 1):
            if not line.strip():
                continue
            try:
                entries.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise InputError(f"manifest {path} line {number} is not JSON: {exc.msg}") from None
    return entries


def load(root: str | Path, mmap: bool = True) -> MeshDataset:
    """Open the dataset folder ``root`` (vertices memory-mapped unless ``mmap`` is False).

    Checks that the arrays and the manifest agree (row count, vertex count, face indices), so
    that a dataset whose files come from different runs is refused rather than misread.
    """
    folder = Path(root)
    for name in (VERTICES, FACES, MANIFEST):
        if not (folder / name).is_file():
            raise InputError(f"{folder} is not an isomorphic-mesh dataset: {name} is missing")
    try:
        vertices = np.load(folder / VERTICES, mmap_mode="r" if mmap else None)
        faces = np.load(folder / FACES)
    except (OSError, ValueError) as exc:
        raise InputError(f"dataset {folder}: unreadable array ({exc})") from None
    manifest = read_manifest(folder / MANIFEST)
    rows = [m.get("row") for m in manifest if m.get("row") is not None]
    if vertices.ndim != 3 or vertices.shape[2] != 3:
        raise InputError(f"dataset {folder}: {VERTICES} has shape {vertices.shape}, not (N, V, 3)")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"dataset {folder}: {FACES} has shape {faces.shape}, not (F, 3)")
    if rows != list(range(len(vertices))):
        raise InputError(f"dataset {folder}: the manifest names {len(rows)} rows, "
                         f"{VERTICES} holds {len(vertices)} (files from different runs?)")
    if faces.size and (faces.min() < 0 or faces.max() >= vertices.shape[1]):
        raise InputError(f"dataset {folder}: face indices outside the {vertices.shape[1]} "
                         "vertices")
    return MeshDataset(folder, vertices, faces, manifest)


def torch_dataset(dataset: MeshDataset, names: bool = False):
    """A ``torch.utils.data.Dataset`` whose items are the rows as float32 tensors (V, 3), or
    ``(tensor, name)`` when ``names`` is set; ``.faces`` holds the shared triangles (int64).

    Rows are copied out of the memory map one at a time, so a dataset larger than memory trains
    fine. Built on first use, so that loading a dataset does not import torch.
    """
    import torch
    from torch.utils.data import Dataset

    class MeshRows(Dataset):
        def __init__(self) -> None:
            self.dataset = dataset
            self.names = [m["name"] for m in dataset.rows]
            self.faces = torch.from_numpy(np.asarray(dataset.faces, dtype=np.int64))

        def __len__(self) -> int:
            return len(dataset)

        def __getitem__(self, index: int):
            row = torch.from_numpy(np.array(dataset.vertices[index], dtype=np.float32))
            return (row, self.names[index]) if names else row

    return MeshRows()
