"""The batch's inputs: each path, folder or glob on the command line -> items to mesh."""

from __future__ import annotations

import glob
import re
from dataclasses import dataclass
from pathlib import Path

from capture.errors import CaptureError
from img_core.io import POINT_SUFFIXES

SIDECARS = (".truth.ply", ".poses.json")
"""Files kept beside a synthetic recording (its ground truth), never inputs of their own."""


@dataclass(frozen=True)
class BatchItem:
    """One input: ``name`` (unique in the batch, the folder under ``items/``), ``path``, and
    ``kind``: "cloud" (meshed as it is) or "recording" (fused first)."""

    name: str
    path: Path
    kind: str


def _recording_suffixes() -> set[str]:
    from capture.sources import SOURCES  # importing the package registers every reader

    return {s.lower() for cls in SOURCES for s in cls.suffixes}


def _is_recording_folder(path: Path) -> bool:
    from capture.sources import SOURCES

    return any(cls.accepts(path) for cls in SOURCES)


def _kind(path: Path, recordings: set[str]) -> str | None:
    name = path.name.lower()
    if name.startswith(".") or name.endswith(SIDECARS):
        return None
    if path.is_dir():
        return "recording" if _is_recording_folder(path) else None
    if path.suffix.lower() in POINT_SUFFIXES:
        return "cloud"
    if path.suffix.lower() in recordings:
        return "recording"
    return None


def _walk(folder: Path, recordings: set[str]) -> list[tuple[Path, str]]:
    """Inputs inside ``folder``, sorted; a recording folder (Stray, ROS2 bag) is one input."""
    found = []
    for entry in sorted(folder.iterdir()):
        kind = _kind(entry, recordings)
        if kind is not None:
            found.append((entry, kind))
        elif entry.is_dir() and not entry.name.startswith("."):
            found.extend(_walk(entry, recordings))
    return found


def _name(path: Path, taken: set[str]) -> str:
    stem = path.name if path.is_dir() else path.stem
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", stem).strip("._") or "item"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}-{k}", k + 1
    taken.add(name)
    return name


def expand_inputs(inputs: list[str]) -> tuple[list[BatchItem], list[str]]:
    """Items in command-line order (a folder's and a glob's in sorted order, each path once),
    and a warning line for each glob that matched nothing.

    A path that does not exist stays an item: it becomes a failed row naming the problem, as
    any other bad input would. A file of an unknown kind named on its own is a cloud or a
    recording by its reader's verdict (also a failed row if neither reads it).
    """
    recordings = _recording_suffixes()
    seen: set[Path] = set()
    chosen: list[tuple[Path, str]] = []
    warnings: list[str] = []

    def add(path: Path, kind: str) -> None:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            chosen.append((path, kind))

    for text in inputs:
        path = Path(text)
        if path.exists():
            kind = _kind(path, recordings) if not path.name.startswith(".") else None
            if path.is_dir() and kind is None:
                for entry, k in _walk(path, recordings):
                    add(entry, k)
            else:
                add(path, kind or ("cloud" if path.suffix.lower() in POINT_SUFFIXES
                                   else "recording"))
        elif glob.has_magic(text):
            matches = sorted(Path(m) for m in glob.glob(text, recursive=True))  # noqa: PTH207 - a user's pattern, absolute or relative
            usable = [(m, found) for m in matches
                      if (found := _kind(m, recordings)) is not None]
            if not usable:
                warnings.append(f"{text!r} matches no recording or cloud")
            for m, found in usable:
                add(m, found)
        else:
            add(path, "cloud" if path.suffix.lower() in POINT_SUFFIXES else "recording")
    if not chosen:
        raise CaptureError("--batch found no input: " + ", ".join(repr(t) for t in inputs))
    taken: set[str] = set()
    return [BatchItem(_name(p, taken), p, k) for p, k in chosen], warnings
