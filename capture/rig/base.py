"""The turntable interface the capture loop drives, and :func:`open_rig` for ``--rig`` specs."""

from __future__ import annotations

import sys
from typing import Protocol, TextIO, runtime_checkable

from capture.errors import DeviceError


@runtime_checkable
class Turntable(Protocol):
    """A turntable under the object. Angles in degrees, positive as the rig turns."""

    def rotate(self, deg: float) -> float:
        """Turn by ``deg`` (relative) and return once it has turned; returns the new angle."""
        ...

    def angle_for(self, frame_index: int, timestamp: float) -> float:
        """The angle at which frame ``frame_index``, taken at ``timestamp`` (s), was seen."""
        ...

    def close(self) -> None:
        """Release the controller (serial port, ...)."""
        ...


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise DeviceError(f"{what} must be a number, got {text!r}") from None


def open_rig(spec: str, prompt: TextIO | None = None, answers: TextIO | None = None) -> Turntable:
    """The turntable named by a ``--rig`` spec.

    * ``manual``: ask on ``prompt`` to turn the table by hand; Enter on ``answers`` confirms.
    * ``timed:DEG_PER_S``: a table turning continuously at that speed.
    * ``serial:PORT[,baud=115200,steps_per_deg=1,protocol=line|grbl,timeout=30]``: a stepper
      controller on a serial port (see :class:`capture.rig.stepper.SerialTurntable`).

    ``prompt``/``answers`` default to stderr/stdin (manual mode only).
    """
    kind, _, rest = spec.strip().partition(":")
    kind = kind.lower()
    if kind == "manual":
        from capture.rig.manual import ManualTurntable

        return ManualTurntable(prompt or sys.stderr, answers or sys.stdin)
    if kind == "timed":
        from capture.rig.timed import TimedTurntable

        if not rest:
            raise DeviceError("timed rig needs a speed: --rig timed:DEG_PER_S (e.g. timed:12)")
        return TimedTurntable(_number(rest, "timed rig speed (deg/s)"))
    if kind == "serial":
        from capture.rig.stepper import SerialTurntable

        port, *pairs = [p.strip() for p in rest.split(",")]
        if not port:
            raise DeviceError("serial rig needs a port: --rig serial:/dev/ttyUSB0[,baud=...]")
        opts: dict[str, str] = {}
        for pair in pairs:
            key, eq, value = pair.partition("=")
            if not eq:
                raise DeviceError(f"serial rig option must be key=value, got {pair!r}")
            opts[key.strip().lower()] = value.strip()
        known = {"baud", "steps_per_deg", "protocol", "timeout"}
        unknown = sorted(set(opts) - known)
        if unknown:
            raise DeviceError(
                f"unknown serial rig option {unknown[0]!r} (known: {', '.join(sorted(known))})"
            )
        return SerialTurntable(
            port,
            baud=int(_number(opts.get("baud", "115200"), "baud")),
            steps_per_deg=_number(opts.get("steps_per_deg", "1"), "steps_per_deg"),
            protocol=opts.get("protocol", "line"),
            timeout_s=_number(opts.get("timeout", "30"), "timeout"),
        )
    raise DeviceError(f"unknown rig {spec!r}: expected manual, timed:DEG_PER_S or serial:PORT")
