"""A stepper-motor turntable on a serial port (pyserial): a line protocol or GRBL G-code.

Protocols (one command per line, ``\\n``-terminated, replies read line by line; lines that are
not a reply, such as banners or ``[MSG:...]``, are skipped):

* ``line``: ``ROT <deg>`` -> ``OK`` once the move has finished; ``ERR <text>`` on failure.
  Degrees are sent as they are (the controller knows its steps per degree).
* ``grbl``: ``G91 G0 X<units>`` -> ``ok`` (queued), then ``G4 P0`` -> ``ok`` once the planner
  is empty, i.e. the move has finished. ``units = deg * steps_per_deg`` rounded to whole
  steps; configure the board so that one X unit is one step (``$100=1``) or give
  ``steps_per_deg`` in the board's own X units. ``error:N`` / ``ALARM:N`` fail.

A controller that does not reply within ``timeout_s`` raises :class:`DeviceError`; the rig is
then unusable (the capture loop keeps the views taken so far).
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

from capture.errors import DeviceError

log = logging.getLogger(__name__)

PROTOCOLS = ("line", "grbl")


class SerialTurntable:
    """A turntable driven over a serial port; see the module docstring for the protocols."""

    def __init__(
        self,
        port: str,
        baud: int = 115200,
        steps_per_deg: float = 1.0,
        protocol: str = "line",
        timeout_s: float = 30.0,
        start_deg: float = 0.0,
    ) -> None:
        _check_args(port, baud, steps_per_deg, protocol, timeout_s)
        self.port = port
        self.baud = int(baud)
        self.steps_per_deg = float(steps_per_deg)
        self.protocol = protocol
        self.timeout_s = float(timeout_s)
        self.angle = float(start_deg)
        self._serial: Any = None
        self._buf = b""
        self._broken: str | None = None
        self._open()

    def _open(self) -> None:
        try:
            import serial
        except ImportError as exc:
            raise DeviceError("pyserial is not installed; pip install pyserial") from exc
        try:
            self._serial = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0.05)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DeviceError(f"cannot open turntable serial port {self.port}: {exc}") from exc

    def _readline(self, deadline: float) -> str | None:
        """One reply line (stripped), or None when ``deadline`` passes first."""
        while b"\n" not in self._buf:
            if time.monotonic() > deadline:
                return None
            try:
                chunk = self._serial.read(self._serial.in_waiting or 1)
            except Exception as exc:  # pyserial raises SerialException/OSError on unplug
                raise DeviceError(f"turntable serial port {self.port} failed: {exc}") from exc
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode("ascii", "replace").strip()

    def _command(self, text: str, ok: str, errors: tuple[str, ...]) -> None:
        if self._broken:
            raise DeviceError(self._broken)
        try:
            self._serial.write(text.encode("ascii") + b"\n")
            self._serial.flush()
        except Exception as exc:
            raise DeviceError(f"cannot write to turntable serial port {self.port}: {exc}") from exc
        deadline = time.monotonic() + self.timeout_s
        while True:
            line = self._readline(deadline)
            if line is None:
                self._broken = (
                    f"turntable controller on {self.port} did not answer {text!r} within "
                    f"{self.timeout_s:g} s; check its power, the cable, the port, the baud rate "
                    f"({self.baud}) and the protocol ({self.protocol})"
                )
                raise DeviceError(self._broken)
            if line.lower() == ok.lower():
                return
            if line.lower().startswith(errors):
                raise DeviceError(f"turntable controller on {self.port} refused {text!r}: {line}")
            if line:
                log.debug("turntable %s: skipped %r", self.port, line)

    def rotate(self, deg: float) -> float:
        """Turn by ``deg`` and wait until the controller reports the move done."""
        if not math.isfinite(deg):
            raise DeviceError(f"rotation must be a finite number of degrees, got {deg}")
        if self.protocol == "grbl":
            steps = round(deg * self.steps_per_deg)
            self._command(f"G91 G0 X{steps}", "ok", ("error", "alarm"))
            self._command("G4 P0", "ok", ("error", "alarm"))
            self.angle += steps / self.steps_per_deg  # the angle whole steps achieve
        else:
            self._command(f"ROT {deg:.4f}", "OK", ("err",))
            self.angle += deg
        return self.angle

    def angle_for(self, frame_index: int, timestamp: float) -> float:
        return self.angle

    def close(self) -> None:
        if self._serial is not None:
            try:
                self._serial.close()
            except Exception as exc:  # closing a vanished port: nothing left to release
                log.debug("closing %s: %s", self.port, exc)
            self._serial = None

    def __enter__(self) -> SerialTurntable:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _check_args(port: str, baud: int, steps_per_deg: float, protocol: str, timeout_s: float):
    if not port:
        raise DeviceError("serial turntable needs a port (e.g. /dev/ttyUSB0 or COM3)")
    if protocol not in PROTOCOLS:
        raise DeviceError(f"serial turntable protocol must be line or grbl, got {protocol!r}")
    if not baud > 0:
        raise DeviceError(f"serial turntable baud rate must be positive, got {baud}")
    if not (math.isfinite(steps_per_deg) and steps_per_deg > 0):
        raise DeviceError(f"steps_per_deg must be positive, got {steps_per_deg}")
    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise DeviceError(f"serial turntable timeout must be positive (s), got {timeout_s}")
