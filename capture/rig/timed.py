"""A turntable turning continuously at a known speed: the angle follows from the timestamp."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from capture.errors import DeviceError


class TimedTurntable:
    """``angle = start_deg + deg_per_s * (timestamp - first timestamp)``.

    The first frame asked about fixes the time origin, so frame timestamps only need a
    consistent clock (seconds). :meth:`rotate` cannot command the table: it waits for the
    time the table needs to turn that far (``sleep`` is injectable for tests).
    """

    def __init__(
        self,
        deg_per_s: float,
        start_deg: float = 0.0,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if not (math.isfinite(deg_per_s) and deg_per_s > 0):
            raise DeviceError(f"timed rig speed must be positive (deg/s), got {deg_per_s}")
        self.deg_per_s = float(deg_per_s)
        self.start_deg = float(start_deg)
        self._sleep = sleep
        self._t0: float | None = None
        self._commanded = self.start_deg

    def rotate(self, deg: float) -> float:
        self._sleep(abs(deg) / self.deg_per_s)
        self._commanded += abs(deg)
        return self._commanded

    def angle_for(self, frame_index: int, timestamp: float) -> float:
        if self._t0 is None:
            self._t0 = float(timestamp)
        return self.start_deg + self.deg_per_s * (float(timestamp) - self._t0)

    def close(self) -> None:
        """Nothing to release."""
