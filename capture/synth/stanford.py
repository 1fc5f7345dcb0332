"""The Stanford bunny's real range scans as a turntable depth recording from one fixed camera.

The Stanford 3D Scanning Repository's bunny (``stanford-bunny/scans`` in the benchmark data) is
six Cyberware 3030MS range grids taken on a turntable (files ``bun000 ... bun315``, named for
the nominal angles 0, 45, 90, 180, 270, 315) plus ``bun.conf``, the registered pose of each
scan. This module turns them into what a depth camera on a tripod would have recorded:

1. Each grid is meshed (two triangles per cell of four valid samples, one for three; edges
   longer than ``max_edge`` dropped), wound towards the scanner (+z of the scan frame).
2. ``bun.conf`` lines ``bmesh NAME tx ty tz qx qy qz qw`` give the world (= ``bunny.off``) frame
   position of scan point ``p`` as ``R(q)^T p + t``: the conjugate of the quaternion, then the
   translation (checked against the truth mesh: the other readings miss it by centimetres).
3. The turntable is fitted to the registered motions (:func:`fit_turntable`): the axis is the
   common rotation axis, its position the point the motions turn about. Views whose motion is
   not a turn about that line (the bunny was moved on the disc for ``bun045`` and ``bun315``)
   are left out of the axis position.
4. The object frame is the turntable frame of :mod:`capture.synth.render` (z up the axis, origin
   on it at the bunny's lowest point); every scan is registered into it. Where the camera sees
   it from (``StanfordConfig.placement``):

   * ``"turntable"``: view ``k`` shows the scan turned by the fitted angle ``a_k`` about the
     axis, so the object moves exactly as on a turntable and the true camera-to-object pose is
     ``Rz(-a_k) @ camera_to_stand``; the registration's leftover motion off the turntable is
     dropped.
   * ``"registered"``: the camera is fixed in the scanner's frame (the raw scan coordinates are
     what the fixed scanner saw), placed as the turntable placement's first view. The pose of
     view ``k`` is ``object_from_world @ world_from_scan_k @ camera_to_scanner``, straight from
     ``bun.conf``: the bunny really moved for ``bun045`` and ``bun315``.

5. A disc (top at z = 0, under the bunny as in the first view; ``StanfordConfig.disc``) turns
   by ``a_k`` about the fitted axis; with the registered placement it cannot follow a moved
   bunny. A fixed pinhole camera ray-casts scan ``k`` and the disc. Rays that meet a scan sheet
   from behind read invalid: the surface that would have hidden it was never scanned.

The frames carry neither angles nor poses, as from a camera that knows nothing of the turntable.
The Stanford turntable turned clockwise seen from above: in this project's counter-clockwise
convention the nominal angle ``n`` is at about ``-n``.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from capture.errors import CaptureError
from capture.frames import DepthFrame
from capture.synth.recording import SynthRecording
from capture.synth.render import TurntableScene, camera_to_stand, render_views, rot_z, true_poses
from capture.synth.sensor import SensorModel

DATA_ENV = "IMG_BENCH_DATA"
"""Environment variable naming the benchmark data folder (as ``img_core.bench_data``)."""
SCANS = ("bun000", "bun045", "bun090", "bun180", "bun270", "bun315")
NOMINAL_DEG = (0.0, 45.0, 90.0, 180.0, 270.0, 315.0)
"""The turntable angles the scans are named for (clockwise seen from above)."""
SCAN_DIR = "stanford-bunny/scans"
TRUTH = "meshes/bunny.off"
PLACEMENTS = ("turntable", "registered")
UP_HINT = np.array([0.0, 1.0, 0.0])
"""The Cyberware frame has +y up: it picks the sign of the fitted axis."""


def default_data_dir() -> Path:
    """``$IMG_BENCH_DATA`` if set, else ``<repo>/../shared/benchmarks``."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[2].parent / "shared" / "benchmarks"


def has_stanford_data(data_dir: Path | None = None) -> bool:
    """True when ``data_dir`` (default :func:`default_data_dir`) holds the scans and the truth."""
    root = Path(data_dir) if data_dir is not None else default_data_dir()
    scans = root / SCAN_DIR
    names = [scans / f"{n}.ply" for n in SCANS] + [scans / "bun.conf", root / TRUTH]
    return all(p.is_file() for p in names)


@dataclass(frozen=True)
class RangeScan:
    """One range scan meshed into an open sheet, in its scanner's frame (m)."""

    name: str
    vertices: np.ndarray
    """(V, 3) float64 samples."""
    faces: np.ndarray
    """(F, 3) int64 triangles wound towards the scanner (+z)."""


def read_range_ply(path: str | Path, max_edge: float = 0.003) -> RangeScan:
    """An ASCII PLY range scan: ``range_grid`` elements (meshed here) or its own faces."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="ascii", errors="replace").splitlines()
        end = lines.index("end_header")
    except (OSError, ValueError) as err:
        raise CaptureError(f"cannot read range scan {path}: {err}") from None
    header = [line.split() for line in lines[:end]]
    if ["format", "ascii", "1.0"] not in header:
        raise CaptureError(f"range scan {path} is not an ASCII PLY")
    counts = {h[1]: int(h[2]) for h in header if h[:1] == ["element"]}
    info = {h[1]: h[2] for h in header if h[:1] == ["obj_info"] and len(h) > 2}
    nv = counts.get("vertex", 0)
    body = lines[end + 1 :]
    try:
        vertices = np.array(" ".join(body[:nv]).split(), dtype=np.float64).reshape(nv, -1)[:, :3]
        if "range_grid" in counts:
            shape = (int(info["num_rows"]), int(info["num_cols"]))
            faces = _grid_faces(_grid(body[nv : nv + counts["range_grid"]]), shape)
        else:
            rows = [line.split() for line in body[nv : nv + counts.get("face", 0)]]
            faces = np.array([r[1:4] for r in rows if r[:1] == ["3"]], dtype=np.int64)
    except (ValueError, KeyError, IndexError) as err:
        raise CaptureError(f"malformed range scan {path}: {err}") from None
    faces = faces[_short(vertices, faces, max_edge)]
    if len(faces) == 0:
        raise CaptureError(f"range scan {path} has no triangles with edges <= {max_edge} m")
    normals = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                       vertices[faces[:, 2]] - vertices[faces[:, 0]])  # fmt: skip
    if normals[:, 2].sum() < 0:
        faces = faces[:, ::-1]
    return RangeScan(path.stem, vertices, np.ascontiguousarray(faces))


def _grid(rows: list[str]) -> np.ndarray:
    """(cells,) vertex index of each range-grid cell (PLY rows ``"0"`` or ``"1 index"``), -1
    where empty."""
    text = re.sub(r"(?m)^\s*0\s*$", "0 -1", "\n".join(rows))
    tokens = np.array(text.split(), dtype=np.int64)
    if tokens.size != 2 * len(rows) or np.any(tokens[0::2] > 1):
        raise ValueError("range_grid cells must hold 0 or 1 sample each")
    return tokens[1::2]


def _grid_faces(grid: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(F, 3) triangles of a range grid: ``grid`` (rows * cols,) vertex indices, -1 empty."""
    if len(grid) != shape[0] * shape[1]:
        raise ValueError(f"range_grid has {len(grid)} cells, not {shape[0]} x {shape[1]}")
    grid = grid.reshape(shape)
    a, b = grid[:-1, :-1].ravel(), grid[:-1, 1:].ravel()
    c, d = grid[1:, :-1].ravel(), grid[1:, 1:].ravel()
    ok = [x >= 0 for x in (a, b, c, d)]
    tris = [
        (a, b, c, ok[0] & ok[1] & ok[2]),
        (b, d, c, ok[1] & ok[3] & ok[2]),
        (a, d, c, ok[0] & ok[3] & ok[2] & ~ok[1]),  # three corners: one triangle
        (a, b, d, ok[0] & ok[1] & ok[3] & ~ok[2]),
    ]
    return np.vstack([np.column_stack([x[m], y[m], z[m]]) for x, y, z, m in tris])


def _short(vertices: np.ndarray, faces: np.ndarray, max_edge: float) -> np.ndarray:
    tri = vertices[faces]
    edges = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
    return edges.max(axis=1) <= max_edge


def read_conf(path: str | Path) -> dict[str, np.ndarray]:
    """``bun.conf``: scan name (no suffix) -> (4, 4) world-from-scan transform."""
    from scipy.spatial.transform import Rotation

    out = {}
    try:
        for line in Path(path).read_text().splitlines():
            parts = line.split()
            if parts[:1] != ["bmesh"]:
                continue
            values = np.array(parts[2:9], dtype=np.float64)
            m = np.eye(4)
            m[:3, :3] = Rotation.from_quat(values[3:]).as_matrix().T
            m[:3, 3] = values[:3]
            out[Path(parts[1]).stem] = m
    except (OSError, ValueError, IndexError) as err:
        raise CaptureError(f"cannot read {path}: {err}") from None
    return out


@dataclass(frozen=True)
class TurntableFit:
    """A turntable fitted to registered scan poses, in the world frame (m, degrees)."""

    axis: np.ndarray
    """(3,) unit axis, up."""
    point: np.ndarray
    """(3,) a point of the axis."""
    angles_deg: np.ndarray
    """(N,) turn of each view about the axis, counter-clockwise seen from above, in [0, 360)."""
    tilt_deg: np.ndarray
    """(N,) rotation left after taking out the turn (the axis wobbles or the object tipped)."""
    offset_m: np.ndarray
    """(N,) distance of each motion from a turn about the fitted axis line (moved objects)."""
    on_axis: np.ndarray
    """(N,) bool: views that fixed the axis position."""


def fit_turntable(world_from_scan: np.ndarray, tolerance: float = 0.002) -> TurntableFit:
    """Fit one turntable to (N, 4, 4) world-from-scan poses; view 0 is the reference.

    The motion of view k, scanner-from-world ``A_k``, is a turn about the fixed axis when the
    object sits still on the disc. Views whose motion misses the fitted axis line by more than
    ``tolerance`` (m) are dropped from the fit one at a time, worst first.
    """
    from scipy.spatial.transform import Rotation

    motions = np.linalg.inv(np.asarray(world_from_scan, dtype=np.float64))
    rotvecs = Rotation.from_matrix(motions[:, :3, :3]).as_rotvec()
    keep = np.linalg.norm(rotvecs, axis=1) > math.radians(5.0)
    if not keep.any():
        raise CaptureError("a turntable fit needs a view turned by more than 5 degrees")
    while True:
        signs = np.where(rotvecs[keep] @ UP_HINT < 0, -1.0, 1.0)
        axis = (rotvecs[keep] * signs[:, None]).sum(axis=0)
        axis /= np.linalg.norm(axis)
        flat = np.eye(3) - np.outer(axis, axis)
        lhs = np.vstack([flat @ (np.eye(3) - m[:3, :3]) for m in motions[keep]])
        rhs = np.concatenate([flat @ m[:3, 3] for m in motions[keep]])
        point = flat @ np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        moved = motions[:, :3, 3] - (point - np.einsum("nij,j->ni", motions[:, :3, :3], point))
        offset = np.linalg.norm(moved @ flat, axis=1)
        worst = int(np.argmax(np.where(keep, offset, -1.0)))
        if offset[worst] <= tolerance or keep.sum() <= 2:
            break
        keep[worst] = False
    quats = Rotation.from_matrix(motions[:, :3, :3]).as_quat()  # x, y, z, w
    turn = 2.0 * np.arctan2(quats[:, :3] @ axis, quats[:, 3])
    swing = Rotation.from_matrix(motions[:, :3, :3]) * Rotation.from_rotvec(-turn[:, None] * axis)
    return TurntableFit(
        axis=axis,
        point=point,
        angles_deg=np.degrees(turn) % 360.0,
        tilt_deg=np.degrees(swing.magnitude()),
        offset_m=offset,
        on_axis=keep,
    )


@dataclass(frozen=True)
class StanfordConfig:
    """The virtual rig the scans are seen through."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0
    camera_distance: float = 0.45
    """From the camera to the point it looks at, half-way up the bunny (m)."""
    elevation_deg: float = 15.0
    """The camera looks down this much; the scanner looked level, so keep it small."""
    placement: str = "turntable"
    """``"turntable"``: pure turns by the fitted angles; ``"registered"``: each scan where
    ``bun.conf`` puts it, seen from a camera fixed in the scanner's frame (module docstring)."""
    disc: bool = True
    """Render the turntable disc under the bunny; False: the scans alone in view."""
    disc_radius: float = 0.12
    disc_thickness: float = 0.02
    max_edge: float = 0.003
    """Longest triangle edge kept when meshing a grid (m): longer ones bridge depth jumps."""
    sensor: SensorModel = field(default_factory=lambda: SensorModel.ideal(depth_unit=0.0001))
    """The scans carry real scanner noise; by default the camera adds only quantisation."""
    color: bool = True
    seconds_per_view: float = 0.5
    seed: int = 0
    room: tuple[tuple[str, Any], ...] = ()
    """Further :class:`TurntableScene` fields, e.g. ``(("wall_distance", 1.6),)`` to put the
    real scans in front of a wall (raise ``sensor.max_range`` to see it)."""


@dataclass(frozen=True)
class StanfordRecording:
    """The converted scans: frames without angles or poses, and the truth to score them."""

    frames: tuple[DepthFrame, ...]
    names: tuple[str, ...]
    scene: TurntableScene
    """The rig, with ``angles`` = the true turns (what the truth files record)."""
    camera_to_object: np.ndarray
    """(N, 4, 4) true camera-to-object pose of each frame."""
    nominal_deg: tuple[float, ...]
    """The angles the files are named for (clockwise)."""
    truth_vertices: np.ndarray
    """(V, 3) ``bunny.off`` in the object frame (m)."""
    truth_faces: np.ndarray
    fit: TurntableFit
    world_to_object: np.ndarray
    """(4, 4) from the scans' world (``bunny.off``) frame to the object frame."""
    placement: str = "turntable"
    camera_to_scanner: np.ndarray | None = None
    """(4, 4) the fixed camera in the scanner's frame (the registered placement), else None."""


def read_off(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (F, 3) of an OFF file."""
    try:
        tokens = path.read_text().split()
        if tokens[0] != "OFF":
            raise ValueError("no OFF header")
        nv, nf = int(tokens[1]), int(tokens[2])
        v = np.array(tokens[4 : 4 + 3 * nv], dtype=np.float64).reshape(nv, 3)
        f = np.array(tokens[4 + 3 * nv : 4 + 3 * nv + 4 * nf], dtype=np.int64).reshape(nf, 4)
    except (OSError, ValueError, IndexError) as err:
        raise CaptureError(f"cannot read mesh {path}: {err}") from None
    return v, f[:, 1:]


def convert(data_dir: str | Path | None = None, config: StanfordConfig | None = None,
            names: tuple[str, ...] = SCANS) -> StanfordRecording:  # fmt: skip
    """Read the scans under ``data_dir`` (default :func:`default_data_dir`) and render them."""
    config = config or StanfordConfig()
    if config.placement not in PLACEMENTS:
        raise CaptureError(f"placement must be one of {', '.join(PLACEMENTS)}, got "
                           f"{config.placement!r}")  # fmt: skip
    root = Path(data_dir) if data_dir is not None else default_data_dir()
    if not has_stanford_data(root):
        raise CaptureError(f"no Stanford bunny scans under {root} ({SCAN_DIR}, {TRUTH})")
    conf = read_conf(root / SCAN_DIR / "bun.conf")
    missing = [n for n in names if n not in conf]
    if missing:
        raise CaptureError(f"bun.conf has no pose for {', '.join(missing)}")
    scans = [read_range_ply(root / SCAN_DIR / f"{n}.ply", config.max_edge) for n in names]
    world_from_scan = np.stack([conf[n] for n in names])
    fit = fit_turntable(world_from_scan)
    truth_v, truth_f = read_off(root / TRUTH)
    to_object = _object_frame(fit, truth_v, world_from_scan[0])
    objects = []
    for scan, m in zip(scans, world_from_scan):
        placed = to_object @ m
        objects.append((scan.vertices @ placed[:3, :3].T + placed[:3, 3], scan.faces))
    truth = truth_v @ to_object[:3, :3].T + to_object[:3, 3]
    scene = TurntableScene(
        angles=tuple(float(a) for a in fit.angles_deg),
        width=config.width,
        height=config.height,
        hfov_deg=config.hfov_deg,
        camera_distance=config.camera_distance,
        elevation_deg=config.elevation_deg,
        look_at_height=float(truth[:, 2].max()) / 2.0,
        disc_radius=config.disc_radius,
        disc_thickness=config.disc_thickness,
        disc=config.disc,
        object_size=None,
        seconds_per_view=config.seconds_per_view,
        color=config.color,
        sensor=config.sensor,
        seed=config.seed,
    )
    scene = replace(scene, **dict(config.room))
    poses, disc_poses, cam_scanner = true_poses(scene), None, None
    if config.placement == "registered":
        poses, disc_poses, cam_scanner = registered_poses(scene, world_from_scan, to_object)
    rendered = render_views(scene, objects, open_surfaces=True, poses=poses,
                            disc_poses=disc_poses if scene.disc else None)  # fmt: skip
    frames = tuple(replace(f, turntable_deg=None, pose=None) for f in rendered)
    nominal = tuple(NOMINAL_DEG[SCANS.index(n)] if n in SCANS else math.nan for n in names)
    return StanfordRecording(frames, tuple(names), scene, poses, nominal, truth, truth_f, fit,
                             to_object, config.placement, cam_scanner)  # fmt: skip


def registered_poses(
    scene: TurntableScene, world_from_scan: np.ndarray, world_to_object: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera fixed in the scanner's frame, each scan where its registration puts it.

    The camera sits where ``scene`` puts it for the first view (``true_poses(scene)[0]``).
    Returns the (N, 4, 4) camera-to-object poses, the (N, 4, 4) disc placements in the object
    frame (the disc turned by ``scene.angles`` about its axis, fixed to the stand) and the
    (4, 4) camera-to-scanner transform.
    """
    first = true_poses(scene)[0]
    cam_scanner = np.linalg.inv(world_to_object @ world_from_scan[0]) @ first
    poses = np.einsum("ij,njk,kl->nil", world_to_object, world_from_scan, cam_scanner)
    stand_from_camera = np.linalg.inv(camera_to_stand(scene))
    if scene.angles is None:
        raise CaptureError("registered_poses needs the scene's turntable angles")
    turns = np.stack([rot_z(float(a)) for a in scene.angles])
    disc = np.einsum("nij,jk,nkl->nil", poses, stand_from_camera, turns)
    return poses, disc, cam_scanner


def _object_frame(fit: TurntableFit, truth: np.ndarray, scanner: np.ndarray) -> np.ndarray:
    """(4, 4) world -> object: z up the axis, the first scanner on the -y side, origin on the
    axis at the truth's lowest point."""
    z = fit.axis
    toward = scanner[:3, :3] @ np.array([0.0, 0.0, 1.0])  # the scanner is on its scan's +z side
    y = -(toward - (toward @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    rot = np.stack([x, y, z])
    origin = fit.point + float(np.min((truth - fit.point) @ z)) * z
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = -rot @ origin
    return out


def write_stanford(out: str | Path, recording: StanfordRecording, options=None) -> SynthRecording:
    """Write the frames to ``out`` (``.bag``, ``.db3``, ``.mcap``) and the truth files beside it."""
    from capture.synth.truth import write_truth
    from capture.synth.writers import write_recording

    path = write_recording(out, recording.frames, options, total=len(recording.frames))
    ply, poses = write_truth(path, recording.truth_vertices, recording.truth_faces,
                             recording.scene, recording.camera_to_object)  # fmt: skip
    return SynthRecording(path, ply, poses)


def main(argv: list[str] | None = None) -> int:
    """``python -m capture.synth.stanford -o stanford.bag``: write the converted recording."""
    p = argparse.ArgumentParser(prog="python -m capture.synth.stanford", description=__doc__
                                .split("\n")[0])  # fmt: skip
    p.add_argument("-o", "--output", required=True, help="stanford.bag, .db3, .mcap or a folder")
    p.add_argument("--data", help=f"benchmark data folder (default ${DATA_ENV} or "
                   "../shared/benchmarks)")  # fmt: skip
    p.add_argument("--size", default="640x480", help="image size WxH")
    p.add_argument("--distance", type=float, default=0.45, help="camera distance (m)")
    p.add_argument("--elevation", type=float, default=15.0, help="camera elevation (degrees)")
    p.add_argument("--placement", choices=PLACEMENTS, default="turntable",
                   help="turntable: pure turns by the fitted angles; registered: each scan where "
                   "bun.conf puts it, from a camera fixed in the scanner's frame")  # fmt: skip
    p.add_argument("--no-disc", action="store_true", help="no turntable disc in view")
    p.add_argument("--no-color", action="store_true", help="depth only")
    args = p.parse_args(argv)
    try:
        width, height = (int(x) for x in args.size.lower().split("x"))
    except ValueError:
        sys.stderr.write(f"error: --size must look like 640x480, got {args.size!r}\n")
        return 1
    config = StanfordConfig(width=width, height=height, camera_distance=args.distance,
                            elevation_deg=args.elevation, color=not args.no_color,
                            placement=args.placement, disc=not args.no_disc)  # fmt: skip
    try:
        made = write_stanford(args.output, convert(args.data, config))
    except CaptureError as err:
        sys.stderr.write(f"error: {err}\n")
        return 1
    sys.stdout.write(f"wrote {made.recording} ({len(SCANS)} views), {made.truth_mesh}, "
                     f"{made.poses}\n")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
