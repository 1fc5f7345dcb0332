"""CLI progress: bars on a terminal (a pseudo-terminal here), a few plain lines elsewhere."""

from __future__ import annotations

import fcntl
import io
import os
import select
import struct
import termios

from capture.progress import Bars


def test_a_log_gets_a_line_per_quarter_not_per_step():
    out = io.StringIO()
    bars = Bars(stream=out)
    for step in range(1, 801):
        bars("global", step, 800)
    for step in range(1, 4):
        bars("fuse views", step, 0)  # total unknown: the start line only
    bars("fine", 1, 3)
    bars("fine", 3, 3)
    bars.close()
    lines = out.getvalue().splitlines()
    assert [ln.split(" (")[0] for ln in lines] == [
        "global: 1/800", "global: 200/800", "global: 400/800", "global: 600/800",
        "global: 800/800", "fuse views: 1", "fine: 1/3", "fine: 3/3"]
    assert all(ln.endswith(" s)") for ln in lines)


def test_disabled_bars_print_nothing():
    out = io.StringIO()
    bars = Bars(enabled=False, stream=out)
    bars("global", 1, 10)
    bars.close()
    assert out.getvalue() == ""


def _drain(fd: int, quiet_s: float = 0.5) -> bytes:
    """Everything written to a pseudo-terminal so far: one read can return only part of it."""
    chunks = []
    while select.select([fd], [], [], quiet_s)[0]:
        chunk = os.read(fd, 65536)
        if not chunk:
            break
        chunks.append(chunk)
    return b"".join(chunks)


def test_a_terminal_gets_a_redrawn_bar():
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 100 columns
    with os.fdopen(slave, "w") as tty:
        assert tty.isatty()
        bars = Bars(stream=tty)
        for step in range(1, 11):
            bars("coarse", step, 10)
        bars.close()
        tty.flush()
        text = _drain(master).decode(errors="replace")
    os.close(master)
    assert "coarse" in text and "10/10" in text
    assert "\r" in text  # redrawn in place, not one line per step
