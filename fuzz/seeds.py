"""Write the fuzzers' seed inputs: one small, valid sample per reader, by our own writers.

``python fuzz/seeds.py DIR`` writes ``DIR/<reader>/seed`` for every reader in
:data:`fuzz.targets.READERS` (a Stray folder is packed into one file, see ``targets.py``).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

from fuzz.targets import pack_folder


def _frames(views: int = 2):
    from capture.synth import TurntableScene, render_turntable
    from capture.synth.shapes import superquadric

    v, f = superquadric(subdivisions=1)
    scene = TurntableScene(views=views, width=16, height=12, seconds_per_view=0.4)
    return list(render_turntable(v, f, scene))


def _cloud() -> np.ndarray:
    rng = np.random.default_rng(0)
    d = rng.normal(size=(40, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def write_seeds(root: Path) -> list[Path]:
    """One seed file per reader under ``root``; returns their paths."""
    from capture.sources.oak import write_depthai_recording
    from capture.synth.exports import write_r3d, write_stray
    from capture.synth.writers import write_recording
    from img_core.io import write_points_ply

    frames = _frames()
    cloud = _cloud()
    out: list[Path] = []

    def put(reader: str, data: bytes) -> None:
        d = root / reader
        d.mkdir(parents=True, exist_ok=True)
        (d / "seed").write_bytes(data)
        out.append(d / "seed")

    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        for reader, name in (("bag", "s.bag"), ("db3", "s.db3"), ("mcap", "s.mcap")):
            put(reader, write_recording(t / name, frames).read_bytes())
        write_depthai_recording(frames, t / "dai.mcap")
        put("depthai", (t / "dai.mcap").read_bytes())
        put("r3d", write_r3d(frames, t / "s.r3d", rgb_scale=2.0).read_bytes())
        put("stray", pack_folder(write_stray(frames, t / "stray", rgb_size=(32, 24))))
        write_points_ply(t / "c.ply", cloud)
        put("ply", (t / "c.ply").read_bytes())
        header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
                  f"WIDTH {len(cloud)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(cloud)}\n"
                  "DATA binary\n")
        put("pcd", header.encode() + cloud.astype("<f4").tobytes())
        put("xyz", "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in cloud).encode())
        put("obj", ("".join(f"v {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in cloud)
                    + "f 1 2 3\nf 2 3 4\n").encode())
    return out


if __name__ == "__main__":
    for p in write_seeds(Path(sys.argv[1] if len(sys.argv) > 1 else "fuzz/corpus")):
        sys.stdout.write(f"{p} {p.stat().st_size}\n")
