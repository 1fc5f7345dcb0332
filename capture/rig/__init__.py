"""Turntable rigs: turned by hand, turning at a known speed, or a serial stepper controller."""

from __future__ import annotations

from capture.rig.base import Turntable, open_rig
from capture.rig.manual import ManualTurntable
from capture.rig.stepper import SerialTurntable
from capture.rig.timed import TimedTurntable

__all__ = ["ManualTurntable", "SerialTurntable", "TimedTurntable", "Turntable", "open_rig"]
