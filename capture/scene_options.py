"""The CLI's scene options as fusion takes them: a pixel region, turntable angles by hand."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import replace

from capture.errors import CaptureError
from capture.frames import DepthFrame

log = logging.getLogger(__name__)


def parse_roi(text: str | None) -> tuple[int, int, int, int] | None:
    """``"X0,Y0,X1,Y1"`` -> a pixel box (end-exclusive); None stays None."""
    if text is None:
        return None
    try:
        box = tuple(int(v) for v in text.split(","))
    except ValueError:
        raise CaptureError(f"--roi must be four integers X0,Y0,X1,Y1, got {text!r}") from None
    if len(box) != 4 or min(box) < 0 or box[2] <= box[0] or box[3] <= box[1]:
        raise CaptureError(
            f"--roi must be X0,Y0,X1,Y1 with 0 <= X0 < X1 and 0 <= Y0 < Y1, got {text!r}"
        )
    return box  # type: ignore[return-value]


def given_angles(angles: str | None, turn_step: float | None) -> Sequence[float] | float | None:
    """``--angles A0,A1,...`` as a list of degrees, or ``--turn-step DEG`` as one step."""
    if angles is not None:
        try:
            values = [float(v) for v in angles.split(",") if v.strip()]
        except ValueError:
            raise CaptureError(f"--angles must be numbers in degrees, got {angles!r}") from None
        if len(values) < 2 or not all(abs(v) < 1e6 for v in values):
            raise CaptureError(f"--angles needs at least two finite angles, got {angles!r}")
        return values
    if turn_step is not None:
        if not 0.0 < abs(turn_step) < 360.0:
            raise CaptureError(f"--turn-step must be within (0, 360) degrees, got {turn_step}")
        return float(turn_step)
    return None


def with_angles(
    frames: Iterable[DepthFrame], angles: Sequence[float] | float | None
) -> Iterable[DepthFrame]:
    """The frames with the given angles as their ``turntable_deg`` (a first guess for fusion).

    angles: one per frame, or one step (frame k at k * step), or None (frames unchanged). A
    recording with more frames than angles listed is an error, not a silent guess.
    """
    if angles is None:
        return frames
    return _SizedAngled(frames, angles) if hasattr(frames, "__len__") else _Angled(frames, angles)


class _Angled:
    """Iterable over the frames with angles set."""

    def __init__(self, frames: Iterable[DepthFrame], angles: Sequence[float] | float) -> None:
        self.frames, self.angles = frames, angles

    def __iter__(self) -> Iterator[DepthFrame]:
        for k, frame in enumerate(self.frames):
            if isinstance(self.angles, float):
                angle = k * self.angles
            elif k < len(self.angles):
                angle = self.angles[k]
            else:
                raise CaptureError(
                    f"--angles lists {len(self.angles)} angles but the recording has more "
                    "frames; give one angle per frame (or --max-frames)"
                )
            if frame.turntable_deg is not None and k == 0:
                log.info("the recording has turntable angles; the given ones replace them")
            yield replace(frame, turntable_deg=float(angle))


class _SizedAngled(_Angled):
    """The same, for a source that knows its length (fusion's progress bar shows a total)."""

    def __len__(self) -> int:
        return len(self.frames)  # type: ignore[arg-type]
