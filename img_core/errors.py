"""Errors raised by img_core; the CLI turns each into one ``error: ...`` line."""

from __future__ import annotations


class ImgError(Exception):
    """Base class for img_core errors."""


class InputError(ImgError):
    """The point cloud or reference mesh given to iMG is unusable (empty, non-finite, too small)."""


class OutputError(ImgError):
    """An output folder cannot be written: a file in its place, no permission, a full disk."""
