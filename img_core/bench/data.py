"""Protocol helpers of the iMG benchmark (``python -m img_core.bench``): data, noise, tables.

The paper's protocol (``../shared/paper/img-paper.tex``, section "Experiment"):

- Ground truths scaled to the paper's sizes in mm: the rabbit to a largest extent of 98.0 mm, Max
  Planck to 98.9 mm tall (its largest extent: in ``decimated-max.obj`` that is the y axis, giving
  56.0 x 98.9 x 71.0 mm against the paper's 72.5 x 59.2 x 98.9 mm from another decimation), the box
  as given (a 100 mm cube).
- Input clouds: the ground truth's vertices reduced to about 2,500 points. We take a
  farthest-point subset (an even spread, like the paper's mesh down-sampling) from a fixed data
  seed, so every iMG seed sees the same cloud, as in the paper (one cloud, five iMG runs). The box
  input is the authors' own 2,402-point cloud, used as is.
- The box's PM distance is taken against ``box100_fine.stl`` (6,146 welded vertices), not the
  8-vertex ``box100.stl``: the PM's truth->mesh term averages over the ground truth's
  *vertices*, and with 8 corners it would measure the mesh only at the corners. Both files are the
  same surface, so the mesh->truth term is identical.
- The authors' box cloud lies on an axis-aligned cube of side 99.99 mm centred 0.235 mm from the
  origin, so the cube at the origin scores PM 0.12 mm against a perfect copy of the cloud's cube,
  more than the paper's coarse and fine figures (0.10, 0.11). The paper's truth was evidently the
  cube its cloud lies on. The box is therefore also scored against that cube
  (``Shape.aligned_truth_vertices``, fitted by ``fit_axis_box``); the tables keep the cube at the
  origin as the main figure, as ``../shared/benchmarks/README.md`` asks.
- Noise: a fraction delta of the points, chosen at random, gets uniform noise in [-sigma, sigma] mm
  added to each coordinate.

Without the data folder the benchmark falls back to procedural shapes (an ellipsoid and a rounded
box) built here, so it still runs end to end.
"""

from __future__ import annotations

import datetime
import os
import platform
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from img_core.errors import InputError
from img_core.io import read_mesh, read_points
from img_core.reference import geodesic_icosphere

DATA_ENV = "IMG_BENCH_DATA"
"""Environment variable naming the benchmark data folder."""

PAPER_SHAPES = ("rabbit", "maxplanck", "box")
PROCEDURAL_SHAPES = ("ellipsoid", "roundbox")
LABELS = {
    "rabbit": "Rabbit",
    "maxplanck": "Max Planck",
    "box": "Box",
    "ellipsoid": "Ellipsoid",
    "roundbox": "Rounded box",
}

# The paper's numbers (PM distance in mm, mean and std over five runs).
PAPER_TABLE1 = {  # Experiment 1, 36,002 vertices, clean: (global, coarse, fine)
    "rabbit": ((0.39, 0.01), (0.12, 0.00), (0.07, 0.00)),
    "maxplanck": ((0.48, 0.03), (0.20, 0.02), (0.08, 0.01)),
    "box": ((0.39, 0.02), (0.10, 0.00), (0.11, 0.01)),
}
PAPER_TABLE4_CLEAN = {"rabbit": (0.13, 0.00), "maxplanck": (0.16, 0.00), "box": (0.23, 0.01)}
PAPER_TABLE4_NOISY = {"rabbit": (0.56, 0.02), "maxplanck": (0.58, 0.02), "box": (1.21, 0.06)}
"""Table 4 (2,562 vertices, after fine mapping); noisy: delta = 40 %, sigma = 3 mm."""
PAPER_TABLE3_BOX: dict[str, float | tuple[float, float]] = {
    "scanned_mesh": 2.35, "img": (1.47, 0.08)}
NOISE_GRID = tuple((d, s) for d in (20.0, 40.0, 60.0) for s in (1.0, 3.0, 5.0))
"""Experiment 2: (delta %, sigma mm); the paper shows this grid only as a figure."""
TABLE4_NOISE = (40.0, 3.0)

_FILES = {
    "rabbit": ("meshes/bunny.off", None),
    "maxplanck": ("meshes/decimated-max.obj", None),
    "box": ("meshes/box100_fine.stl", "img-reference/box_manipulated_moved.obj"),
}
_SIZES_MM = {"rabbit": 98.0, "maxplanck": 98.9}
SCAN_BOX = "img-reference/scanned_box_iphone11_low_100mm_aligned.obj"
AUTHORS_NOISY_BOX = "img-reference/noised_box_manipulated_moved.obj"


@dataclass(frozen=True)
class Shape:
    """One benchmark case: the input ``points`` (N, 3) and the ground truth, both in mm."""

    name: str
    points: np.ndarray
    truth_vertices: np.ndarray
    """(V, 3) float64 ground-truth vertices (welded), mm."""
    truth_faces: np.ndarray
    """(F, 3) int64 ground-truth triangles."""
    source: str
    """Where it came from, for the report."""
    aligned_truth_vertices: np.ndarray | None = None
    """(V, 3) the truth moved and scaled onto the cube the input cloud lies on (same faces), when
    the two differ (the authors' box); None otherwise."""


def default_data_dir(repo_root: Path | None = None) -> Path:
    """``$IMG_BENCH_DATA`` if set, else ``<repo>/../shared/benchmarks``."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    root = repo_root or Path(__file__).resolve().parents[2]
    return root.parent / "shared" / "benchmarks"


def has_paper_data(data_dir: Path | None) -> bool:
    """True when ``data_dir`` holds every file the paper shapes need."""
    if data_dir is None:
        return False
    needed = [p for pair in _FILES.values() for p in pair if p]
    return all((data_dir / p).is_file() for p in needed)


def scale_to_extent(vertices: np.ndarray, target: float, axis: int | None = None) -> np.ndarray:
    """Centre ``vertices`` (N, 3) on their bounding box and scale so the extent is ``target``.

    ``axis`` picks the extent that is matched (0, 1, 2); None: the largest one.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    extent = hi - lo
    size = float(extent.max() if axis is None else extent[axis])
    if not size > 0:
        raise InputError("cannot scale a shape with zero extent")
    return (v - (lo + hi) / 2.0) * (target / size)


def weld(
    vertices: np.ndarray, faces: np.ndarray, tol: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (per coordinate grid); STL files repeat every corner.

    Returns (V', 3) vertices and (F, 3) faces re-indexed onto them.
    """
    v = np.asarray(vertices, dtype=np.float64)
    key = np.round(v / tol).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    return v[first], inverse.reshape(-1)[np.asarray(faces, dtype=np.int64)]


def farthest_point_subset(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,) int64 indices of a farthest-point subset of ``points`` (N, 3), random first point.

    All N indices (shuffled) when n >= N.
    """
    p = np.asarray(points, dtype=np.float64)
    if n >= p.shape[0]:
        return rng.permutation(p.shape[0])
    if n < 1:
        raise InputError(f"point count must be >= 1, got {n}")
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = rng.integers(p.shape[0])
    dist = np.linalg.norm(p - p[chosen[0]], axis=1)
    for k in range(1, n):
        chosen[k] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(p - p[chosen[k]], axis=1))
    return chosen


def add_uniform_noise(
    points: np.ndarray, delta_percent: float, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    """The paper's noise: round(delta % of N) random points get U[-sigma, sigma] per coordinate.

    Returns a new (N, 3) float64 array; the other points are unchanged.
    """
    if not 0.0 <= delta_percent <= 100.0 or sigma < 0:
        raise InputError(
            f"noise needs 0 <= delta <= 100 and sigma >= 0, got {delta_percent}, {sigma}"
        )
    p = np.array(points, dtype=np.float64)
    k = round(p.shape[0] * delta_percent / 100.0)
    idx = rng.choice(p.shape[0], size=k, replace=False)
    p[idx] += rng.uniform(-sigma, sigma, size=(k, 3))
    return p


def data_rng(data_seed: int, *keys: str | float) -> np.random.Generator:
    """A generator fixed by the data seed and the case (shape, noise), stable across runs."""
    words = [zlib.crc32(str(k).encode()) for k in keys]
    return np.random.default_rng([int(data_seed), *words])


def _procedural(name: str) -> tuple[np.ndarray, np.ndarray]:
    v, f = geodesic_icosphere(40)  # 16,002 vertices
    if name == "ellipsoid":
        return v * np.array([50.0, 40.0, 30.0]), f
    # Rounded box: the sphere pushed out to |x/a|^p + |y/b|^p + |z/c|^p = 1 (star-shaped).
    a, p = np.array([50.0, 40.0, 30.0]), 6.0
    r = np.sum(np.abs(v / a) ** p, axis=1) ** (-1.0 / p)
    return v * r[:, None], f


def load_shape(name: str, data_dir: Path | None, n_points: int = 2500, data_seed: int = 0) -> Shape:
    """The benchmark case ``name`` (a paper shape from ``data_dir`` or a procedural one)."""
    if name in PROCEDURAL_SHAPES:
        v, f = _procedural(name)
        source = "procedural (built in)"
    elif name in PAPER_SHAPES:
        if data_dir is None or not has_paper_data(data_dir):
            raise InputError(f"shape {name!r} needs the benchmark data, not found: {data_dir}")
        truth_file, points_file = _FILES[name]
        v, f = weld(*read_mesh(data_dir / truth_file))
        if name in _SIZES_MM:
            v = scale_to_extent(v, _SIZES_MM[name])
        source = truth_file
        if points_file:
            pts = read_points(data_dir / points_file)
            centre, sides = fit_axis_box(pts)
            lo, hi = v.min(axis=0), v.max(axis=0)
            aligned = centre + (v - (lo + hi) / 2.0) * (sides / (hi - lo))
            return Shape(name, pts, v, f, f"{points_file} vs {truth_file}", aligned)
    else:
        known = ", ".join(PAPER_SHAPES + PROCEDURAL_SHAPES)
        raise InputError(f"unknown benchmark shape {name!r}; use {known}")
    idx = farthest_point_subset(v, n_points, data_rng(data_seed, name))
    return Shape(name, v[idx], v, f, source)


def fit_axis_box(points: np.ndarray, band: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and side lengths (3,) of the axis-aligned box whose faces ``points`` (N, 3)
    lie on: per axis, the median coordinate of the points within ``band`` of each extreme (the
    median: the band also holds the neighbouring faces' points next to the edges).

    Meant for clean clouds of a box (the authors' box cloud gives sides 99.99 mm and centre
    (-0.093, 0.207, 0.060) mm); a noisy cloud's extremes are its outliers.
    """
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 6:
        raise InputError(f"fitting a box needs (N >= 6, 3) points, got shape {p.shape}")
    lo_hi = np.empty((2, 3))
    for k in range(3):
        x = p[:, k]
        lo_hi[0, k] = np.median(x[x <= x.min() + band])
        lo_hi[1, k] = np.median(x[x >= x.max() - band])
    return lo_hi.mean(axis=0), lo_hi[1] - lo_hi[0]


def load_scan_box(data_dir: Path | None) -> Shape | None:
    """Experiment 3: the authors' iPhone 11 scan of the printed box vs the 100 mm cube, or None."""
    if data_dir is None or not has_paper_data(data_dir) or not (data_dir / SCAN_BOX).is_file():
        return None
    v, f = weld(*read_mesh(data_dir / _FILES["box"][0]))
    return Shape("box", read_points(data_dir / SCAN_BOX), v, f, SCAN_BOX)


def load_authors_noisy_box(data_dir: Path | None) -> np.ndarray | None:
    """(2402, 3) the authors' own noised box cloud (their noise: about 26 % of the points moved,
    std about 3 mm, not the paper's uniform [-3, 3]), or None when absent."""
    if data_dir is None or not (data_dir / AUTHORS_NOISY_BOX).is_file():
        return None
    return read_points(data_dir / AUTHORS_NOISY_BOX)


def mean_std(values: Sequence[float], digits: int = 2) -> str:
    """``"m ± s"`` of finite values (population std as the paper's five runs), ``"m"`` for one."""
    a = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if a.size == 0:
        return "n/a"
    if a.size == 1:
        return f"{a[0]:.{digits}f}"
    return f"{a.mean():.{digits}f} ± {a.std():.{digits}f}"


def paper_cell(value: tuple[float, float] | float | None, digits: int = 2) -> str:
    """The paper's number as printed in its tables, or an em dash where it has none."""
    if value is None:
        return "—"
    if isinstance(value, tuple):
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"
    return f"{value:.{digits}f}"


def format_table(
    headers: Sequence[str], rows: Sequence[Sequence[str]], markdown: bool = False
) -> str:
    """A GitHub markdown table, or a plain table with aligned columns."""
    cells = [list(map(str, headers)), *[list(map(str, r)) for r in rows]]
    if markdown:
        lines = ["| " + " | ".join(r) + " |" for r in cells]
        lines.insert(1, "| " + " | ".join("---" for _ in headers) + " |")
        return "\n".join(lines)
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


@dataclass(frozen=True)
class Section:
    """One table of the report (or preformatted ``text``), with notes printed under it."""

    title: str
    headers: tuple[str, ...] = ()
    rows: tuple[tuple[str, ...], ...] = ()
    notes: tuple[str, ...] = ()
    text: str = ""


def render(sections: Sequence[Section], info: dict[str, str], markdown: bool) -> str:
    parts = ["# iMG benchmark" if markdown else "iMG benchmark", ""]
    parts.append(
        format_table(("", ""), tuple(info.items()), markdown)
        if markdown
        else "\n".join(f"{k}: {v}" for k, v in info.items())
    )
    for s in sections:
        parts += ["", f"## {s.title}" if markdown else f"== {s.title} ==", ""]
        if s.text:  # preformatted: fenced in markdown unless it already is a markdown table
            fence = markdown and not s.text.lstrip().startswith("|")
            parts.append(f"```\n{s.text.rstrip()}\n```" if fence else s.text.rstrip())
        if s.headers:
            parts.append(format_table(s.headers, s.rows, markdown))
        if s.notes:
            parts += ["", *(f"- {n}" if markdown else f"  {n}" for n in s.notes)]
    return "\n".join(parts) + "\n"


def machine_info(device: str) -> dict[str, str]:
    """CPU model, cores, Python / torch versions, the compute device and today's date."""
    import torch

    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text(errors="replace").splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    dev = device
    if device.startswith("cuda") and torch.cuda.is_available():
        dev = f"{device} ({torch.cuda.get_device_name(0)})"
    return {
        "date": datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
        "cpu": cpu,
        "cores": str(os.cpu_count()),
        "torch threads": str(torch.get_num_threads()),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "device": dev,
    }
