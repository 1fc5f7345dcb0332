"""A turntable turned by hand: the tool says how far, the user presses Enter."""

from __future__ import annotations

from typing import TextIO

from capture.errors import DeviceError


class ManualTurntable:
    """Prompts "rotate the turntable by N degrees, then press Enter" and records that angle.

    The user may type the angle actually turned instead of just pressing Enter, or ``q`` to
    stop the scan (raises :class:`DeviceError`, which keeps the views taken so far).
    """

    def __init__(self, prompt: TextIO, answers: TextIO, start_deg: float = 0.0) -> None:
        self.prompt = prompt
        self.answers = answers
        self.angle = float(start_deg)

    def rotate(self, deg: float) -> float:
        question = (
            f"rotate the turntable by {deg:g} degrees, then press Enter "
            "(or type the angle you turned, or q to stop): "
        )
        while True:
            self.prompt.write(question)
            self.prompt.flush()
            line = self.answers.readline()
            if not line:
                raise DeviceError("no answer to the turntable prompt (end of input)")
            text = line.strip()
            if text.lower() in ("q", "quit", "stop"):
                raise DeviceError("scan stopped at the turntable prompt")
            if not text:
                break
            try:
                deg = float(text)
                break
            except ValueError:
                self.prompt.write(f"not understood: {text!r}\n")
        self.angle += deg
        return self.angle

    def angle_for(self, frame_index: int, timestamp: float) -> float:
        return self.angle

    def close(self) -> None:
        """Nothing to release (the streams belong to the caller)."""
