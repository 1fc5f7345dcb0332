"""A turntable controller on the far side of a pseudo-terminal, for serial rig tests."""

from __future__ import annotations

import contextlib
import os
import select
import threading
import tty


class SerialPeer:
    """Speaks the ``line`` ("ROT <deg>" -> "OK") or ``grbl`` ("G91 G0 X<n>", "G4 P0" -> "ok")
    protocol on a pty; ``port`` is the device path to open.

    ``answer``: how many commands it answers before going silent (None: all);
    ``reply``: a fixed reply instead of the protocol's; ``banner``: sent on start.
    """

    def __init__(
        self,
        protocol: str = "line",
        answer: int | None = None,
        reply: str | None = None,
        banner: str | None = None,
    ) -> None:
        self.protocol, self.answer, self.reply = protocol, answer, reply
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no line editing: a plain byte pipe like a USB serial
        self.port = os.ttyname(self.slave)
        self.commands: list[str] = []
        self._stop = threading.Event()
        if banner:
            os.write(self.master, banner.encode() + b"\r\n")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _respond(self, line: str) -> str | None:
        self.commands.append(line)
        if self.answer is not None and len(self.commands) > self.answer:
            return None  # a controller that stopped answering
        if self.reply is not None:
            return self.reply
        if self.protocol == "grbl":
            ok = line.startswith("G91 G0 X") or line == "G4 P0"
            return "ok" if ok else "error:20"
        return "OK" if line.startswith("ROT ") else "ERR unknown command"

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.master], [], [], 0.02)
            if not ready:
                continue
            try:
                buf += os.read(self.master, 1024)
            except OSError:
                return
            while b"\n" in buf:
                raw, _, buf = buf.partition(b"\n")
                out = self._respond(raw.decode().strip())
                if out is not None:
                    os.write(self.master, out.encode() + b"\r\n")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> SerialPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
