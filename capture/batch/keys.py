"""What an item's mesh depends on, as one key: its input's bytes and the mesh settings.

A rerun skips an item whose key the dataset already holds, under whatever name (a renamed file
with the same bytes is not meshed again); a changed file or setting is meshed again even under
the same name.
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

SETTINGS = (
    "ref_vertices", "reference", "stages", "seed", "epochs_scale", "fill_holes", "precision",
    "device", "points_target", "depth_topic", "max_frames", "min_depth", "max_depth", "roi",
    "angles", "turn_step",
)
"""The options that change a mesh. Not here: threads, workers, progress, output paths."""

_CHUNK = 1 << 20


def content_digest(path: Path) -> str:
    """sha256 of a file's bytes, or of a folder's files (relative names and bytes, sorted);
    "missing" for a path that does not exist (its row fails, and is retried when it appears)."""
    h = hashlib.sha256()
    if path.is_dir():
        for f in sorted(p for p in path.rglob("*") if p.is_file()):
            h.update(f.relative_to(path).as_posix().encode() + b"\0")
            _feed(h, f)
    elif path.is_file():
        _feed(h, path)
    else:
        return "missing"
    return h.hexdigest()


def _feed(h, path: Path) -> None:
    with path.open("rb") as fh:
        while block := fh.read(_CHUNK):
            h.update(block)


def settings_of(args: argparse.Namespace) -> dict[str, object]:
    """The mesh settings of a command (a reference mesh by its content, not its name)."""
    settings = {name: getattr(args, name, None) for name in SETTINGS}
    if settings["reference"]:
        settings["reference"] = content_digest(Path(str(settings["reference"])))
    return settings


def item_key(kind: str, digest: str, settings: dict[str, object]) -> str:
    """One hex key for (kind, content, settings, the package's version)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        package = version("img-capture")
    except PackageNotFoundError:
        package = "unknown"
    text = json.dumps({"kind": kind, "content": digest, "settings": settings,
                       "version": package}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:32]
