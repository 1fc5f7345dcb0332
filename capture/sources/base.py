"""The source interface and the registry that picks a source for a path or URI."""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

from capture.errors import CaptureError, RecordingError
from capture.frames import DepthFrame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SourceOptions:
    """Options every source accepts (a source ignores those that do not apply to it)."""

    depth_topic: str | None = None
    """Depth topic to read when a bag holds several (None: pick the only/obvious one)."""
    max_frames: int | None = None
    """Stop after this many frames (None: all)."""
    min_confidence: int = 2
    """Phone exports: drop pixels whose confidence (0-2) is below this."""
    extra: dict[str, object] = field(default_factory=dict)
    """Source-specific settings (rig, device options, ...)."""


class FrameSource(abc.ABC):
    """A stream of :class:`DepthFrame`, opened as a context manager and iterated lazily.

    Subclasses set ``suffixes`` (e.g. ``(".bag",)``) and/or ``schemes`` (e.g. ``("oak",)``) and
    may override :meth:`accepts` for folders.
    """

    suffixes: ClassVar[tuple[str, ...]] = ()
    schemes: ClassVar[tuple[str, ...]] = ()
    name: ClassVar[str] = "source"

    def __init__(self, location: str | Path, options: SourceOptions | None = None) -> None:
        self.location = location
        self.options = options or SourceOptions()

    @classmethod
    def accepts(cls, location: str | Path) -> bool:
        """Whether this source reads ``location`` (by suffix or URI scheme by default)."""
        text = str(location)
        if "://" in text:
            return text.split("://", 1)[0].lower() in cls.schemes
        return Path(text).suffix.lower() in cls.suffixes

    def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire files/devices; raise :class:`RecordingError` or DeviceError when impossible."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release what :meth:`open` acquired."""

    def __enter__(self) -> FrameSource:
        try:
            self.open()
        except CaptureError:
            raise
        except Exception as err:  # the boundary: a damaged file is one RecordingError
            self.close()
            raise self.damaged(err) from None
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def damaged(self, err: Exception) -> RecordingError:
        """The one-line error for an unexpected failure while reading: the file is damaged
        (or of a layout we do not know); the traceback goes to the debug log."""
        log.debug("reading %s failed", self.location, exc_info=err)
        detail = (str(err).splitlines() or [""])[0][:200]
        return RecordingError(f"cannot read {self.location}: truncated or damaged "
                              f"({type(err).__name__}: {detail})")

    @abc.abstractmethod
    def frames(self) -> Iterator[DepthFrame]:
        """Yield frames one at a time, never loading the whole recording."""

    def __iter__(self) -> Iterator[DepthFrame]:
        try:
            yield from self.frames()
        except CaptureError:
            raise
        except Exception as err:
            raise self.damaged(err) from None

    def __len__(self) -> int:
        """Frame count when known cheaply (for progress bars); 0 when unknown."""
        return 0

    def describe(self) -> dict[str, object]:
        """Facts for the report: format, topics, frame size, depth unit, ..."""
        return {"source": self.name, "location": str(self.location)}


SourceFactory = Callable[[str | Path, SourceOptions | None], FrameSource]

#: Registered source classes, tried in order. Tests may append their own.
SOURCES: list[type[FrameSource]] = []


def register_source(cls: type[FrameSource]) -> type[FrameSource]:
    """Class decorator adding a source to :data:`SOURCES`."""
    if cls not in SOURCES:
        SOURCES.append(cls)
    return cls


def open_source(location: str | Path, options: SourceOptions | None = None) -> FrameSource:
    """Pick the source that reads ``location``; raise :class:`RecordingError` if none does."""
    text = str(location)
    if "://" not in text and not Path(text).exists():
        raise RecordingError(f"recording not found: {text}")
    for cls in SOURCES:
        if cls.accepts(location):
            return cls(location, options)
    known = sorted({s for c in SOURCES for s in c.suffixes})
    if Path(text).is_dir():
        raise RecordingError(
            f"unsupported recording folder {text!r}: expected a ROS2 bag folder (metadata.yaml) "
            "or a Stray Scanner export (depth/ and odometry.csv; camera_matrix.csv)")
    raise RecordingError(
        f"unsupported recording {text!r}: expected one of {', '.join(known) or '(none registered)'}"
    )
