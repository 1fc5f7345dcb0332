"""atheris driver: ``python -m fuzz.run READER [libFuzzer options]`` (see fuzz/README.md).

Every input the reader refuses with anything but our own errors, or that runs past
``HANG_S``, is a finding: the first input of each distinct (error type, place) is saved under
``fuzz/findings/READER/`` and counted. Findings do not stop the run, so one run counts them
all; ``stats.json`` there is rewritten every 500 inputs and at exit.
"""

from __future__ import annotations

import atexit
import hashlib
import json
import logging
import shutil
import signal
import sys
import tempfile
import traceback
import warnings
from pathlib import Path

import atheris

HANG_S = 5.0
FINDINGS = Path(__file__).resolve().parent / "findings"


class HangError(Exception):
    """An input that kept the reader busy for more than HANG_S."""


def _signature(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "/capture/" in f.filename or "/img_core/" in f.filename]
    where = ours[-1] if ours else (frames[-1] if frames else None)
    place = f"{Path(where.filename).name}:{where.lineno}" if where else "?"
    return f"{type(exc).__name__} at {place}"


def main() -> None:
    reader = sys.argv[1]
    libfuzzer_args = [sys.argv[0], *sys.argv[2:]]
    logging.disable(logging.CRITICAL)
    warnings.simplefilter("ignore")
    import numpy  # noqa: F401 - imported before instrumentation: not ours to fuzz
    import open3d  # noqa: F401
    import scipy  # noqa: F401

    with atheris.instrument_imports(include=["capture", "img_core", "rosbags", "fuzz"]):
        from capture.sources import open_source  # noqa: F401 - registers the sources
        from fuzz import targets

    assert reader in targets.READERS, f"reader must be one of {targets.READERS}"
    out = FINDINGS / reader
    out.mkdir(parents=True, exist_ok=True)
    stats = {"reader": reader, "inputs": 0, "refused": 0, "read": 0, "findings": {}}
    scratch = Path(tempfile.mkdtemp(prefix=f"fuzz-{reader}-", dir="/dev/shm"))

    def save() -> None:
        (out / "stats.json").write_text(json.dumps(stats, indent=1) + "\n")

    def finish() -> None:
        save()
        shutil.rmtree(scratch, ignore_errors=True)

    atexit.register(finish)

    def on_alarm(signum, frame):
        raise HangError(f"more than {HANG_S} s")

    signal.signal(signal.SIGALRM, on_alarm)

    def one(data: bytes) -> None:
        stats["inputs"] += 1
        work = Path(tempfile.mkdtemp(dir=scratch))
        try:
            path = targets.materialise(reader, data, work)
            signal.setitimer(signal.ITIMER_REAL, HANG_S)
            try:
                targets.read(reader, path)
                stats["read"] += 1
            finally:
                signal.setitimer(signal.ITIMER_REAL, 0)
        except targets.OURS:
            stats["refused"] += 1
        except (Exception, HangError) as exc:  # a finding: keep the first input of its kind
            sig = _signature(exc)
            seen = stats["findings"].setdefault(sig, {"count": 0, "message": str(exc)[:200]})
            seen["count"] += 1
            if seen["count"] == 1:
                name = hashlib.sha1(sig.encode()).hexdigest()[:12]
                (out / f"crash-{name}").write_bytes(data)
                seen["file"] = f"crash-{name}"
                save()
        finally:
            shutil.rmtree(work, ignore_errors=True)
        if stats["inputs"] % 500 == 0:
            save()

    atheris.Setup([*libfuzzer_args, "-timeout=0"], one)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
