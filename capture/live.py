"""Live scanning: turn the table, let it settle, grab a view, tag its angle; optionally record.

The CLI's ``--live`` opens the camera with :func:`capture.sources.open_source` (``oak://ID``
or a depthai ``.mcap`` replay) and the rig with :func:`capture.rig.open_rig`, then runs
:func:`run_live_scan`, which returns the views as a :class:`LiveScan`. When the
rig or the camera fails part-way, :func:`scan` raises :class:`ScanAbortedError` carrying the views
taken so far; :func:`run_live_scan` catches it and returns those views with the error, so the
caller can still fuse and record them (the recording is always closed properly).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import typing
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

from capture.errors import CaptureError, DeviceError
from capture.frames import DepthFrame
from capture.rig.base import Turntable
from capture.sources.base import FrameSource

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]


class Camera(Protocol):
    """Anything that returns one fresh frame on demand (an OAK camera, a depthai replay)."""

    def grab(self) -> DepthFrame: ...


class ScanAbortedError(DeviceError):
    """The rig or camera failed during a scan; ``frames`` holds the views taken before."""

    def __init__(self, message: str, frames: Iterable[DepthFrame]) -> None:
        super().__init__(message)
        self.frames: tuple[DepthFrame, ...] = tuple(frames)


@dataclass(frozen=True)
class LiveScan:
    """What a live session captured.

    ``frames``: views in capture order, each tagged with ``turntable_deg``; ``error``: why the
    scan stopped early (None when all views were taken); ``recording``: the file written, if any.
    """

    frames: list[DepthFrame]
    error: ScanAbortedError | None = None
    recording: Path | None = None


def _check_scan(views: int, step_deg: float | None, settle_s: float) -> float:
    if not isinstance(views, int) or views < 1:
        raise CaptureError(f"views must be a positive integer, got {views!r}")
    if settle_s < 0:
        raise CaptureError(f"settle time must be >= 0 s, got {settle_s}")
    step = 360.0 / views if step_deg is None else float(step_deg)
    if not step > 0:
        raise CaptureError(f"turntable step must be > 0 degrees, got {step}")
    return step


def _grabber(camera: Camera | FrameSource) -> Callable[[], DepthFrame]:
    grab = getattr(camera, "grab", None)
    if callable(grab):
        return grab
    # A replayed recording stands in for the camera: one frame per view.
    it = iter(typing.cast(FrameSource, camera))

    def next_frame() -> DepthFrame:
        try:
            return next(it)
        except StopIteration:
            raise DeviceError("the camera source has no more frames") from None

    return next_frame


def scan(
    camera: Camera | FrameSource,
    rig: Turntable,
    views: int,
    progress: Progress | None = None,
    settle_s: float = 1.0,
    step_deg: float | None = None,
    sleep: Callable[[float], None] = time.sleep,
) -> Iterator[DepthFrame]:
    """Capture ``views`` views: grab, then rotate by ``step_deg`` (default 360/views), repeat.

    Each yielded frame has ``index`` = view number and ``turntable_deg`` from the rig. After
    each rotation the loop waits ``settle_s`` so the object stops wobbling before the grab.

    Raises:
        ScanAbortedError: the rig or camera raised :class:`DeviceError` (or the user interrupted);
            ``.frames`` holds the views already yielded.
    """
    step = _check_scan(views, step_deg, settle_s)
    grab = _grabber(camera)
    taken: list[DepthFrame] = []
    for i in range(views):
        try:
            if i > 0:
                rig.rotate(step)
                if settle_s:
                    sleep(settle_s)
            frame = grab()
            deg = rig.angle_for(i, frame.timestamp)
        except (DeviceError, KeyboardInterrupt) as exc:
            why = str(exc) or "interrupted"
            msg = f"scan stopped after {len(taken)} of {views} views: {why}"
            log.error(msg)
            raise ScanAbortedError(msg, taken) from exc
        frame = replace(frame, index=i, turntable_deg=float(deg))
        taken.append(frame)
        if progress is not None:
            progress("scan", i + 1, views)
        yield frame


_END = object()


def record_frames(
    frames: Iterable[DepthFrame], path: str | Path, options: object | None = None
) -> Iterator[DepthFrame]:
    """Yield ``frames`` unchanged while writing them to ``path`` (``.bag``/``.db3``/``.mcap``).

    Uses :func:`capture.synth.writers.write_recording` (``options``: its ``WriteOptions``) in a
    writer thread, so frames are written as they pass. The file is finished when the input ends,
    fails or the consumer stops early, so what was captured is kept; ``--replay`` reads it.
    """
    from capture.synth.writers import write_recording

    path = Path(path)
    q: queue.Queue = queue.Queue()
    failure: list[BaseException] = []
    count = 0
    ended = threading.Event()

    def feed() -> Iterator[DepthFrame]:
        while (item := q.get()) is not _END:
            yield item
        ended.set()

    def write() -> None:
        try:
            write_recording(path, feed(), options)  # type: ignore[arg-type]
        except BaseException as exc:  # handed to the main thread
            failure.append(exc)
            while not ended.is_set() and q.get() is not _END:
                pass  # keep draining so that the producer never waits on a dead writer

    worker = threading.Thread(target=write, name=f"record {path.name}", daemon=True)
    worker.start()
    cut_short = False  # the writer failed before the input ended
    try:
        for frame in frames:
            if failure:
                cut_short = True
                break
            q.put(frame)
            count += 1
            yield frame
    finally:
        q.put(_END)
        worker.join()
        if failure and (count or cut_short):
            raise CaptureError(f"recording to {path} failed: {failure[0]}") from failure[0]
        if count:
            log.info("recorded %d frames to %s", count, path)
        else:
            log.warning("nothing captured, so %s was not written", path)


def run_live_scan(
    camera: Camera | FrameSource,
    rig: Turntable,
    views: int,
    record: str | Path | None = None,
    progress: Progress | None = None,
    settle_s: float = 1.0,
    step_deg: float | None = None,
    sleep: Callable[[float], None] = time.sleep,
    on_frame: Callable[[int, DepthFrame], None] | None = None,
) -> LiveScan:
    """Run :func:`scan` to the end (or to a rig/camera failure), recording to ``record``.

    Returns every view taken; ``LiveScan.error`` says why it stopped early. Errors other than
    a device failure (bad arguments, a failing recording) propagate. ``on_frame(k, frame)``
    sees each view as it is taken (a live viewer).
    """
    stream: Iterable[DepthFrame] = scan(camera, rig, views, progress, settle_s, step_deg, sleep)
    if record is not None:
        stream = record_frames(stream, record)
    frames: list[DepthFrame] = []
    error: ScanAbortedError | None = None
    try:
        for frame in stream:
            frames.append(frame)
            if on_frame is not None:
                on_frame(len(frames) - 1, frame)
    except ScanAbortedError as exc:
        error = exc
    recording = Path(record) if record is not None and frames else None
    return LiveScan(frames, error, recording)
