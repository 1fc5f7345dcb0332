"""``preview.png``: one sheet that shows whether a scan worked, drawn headless.

Rows, top to bottom: a title line; the final mesh from the front, side and top coloured by each
vertex's distance to the cloud, with the colour bar in millimetres; the cloud from the same
views coloured by each point's distance to the mesh; the mesh after each iMG step, and with a
truth mesh the final mesh coloured by its distance to the truth; for recordings, a few depth
frames with the object mask fusion kept. :func:`contact_sheet` puts many runs' thumbnails on
one page (the batch mode).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw, ImageFont
from scipy.spatial import cKDTree

from capture.errors import CaptureError
from capture.outputs.render import (
    BACKGROUND,
    Framing,
    colour_map,
    render_mesh,
    render_points,
)

PANEL = 240
"""Side (pixels) of the mesh and cloud views."""
SMALL = 180
"""Side (pixels) of the per-step and truth views; width of a depth frame."""
BAR = 120
"""Width (pixels) of the colour bar column."""
TITLE = 44
"""Height (pixels) of the title band."""
LABEL = 18
"""Height (pixels) of the label above each row."""
WIDTH = 3 * PANEL + BAR
"""Width of the sheet."""
DEPTH_FRAMES = 4
"""Depth frames in the strip, at most."""
NEIGHBOURS = 6
"""Cloud points whose centroid stands for the surface near a vertex."""
SCALE_TYPICAL = 5.0
"""The colour scale ends at this many times the median distance (see :func:`distances`)."""
SCALE_FLOOR = 0.005
"""... and at least at this share of the mesh's largest extent (a near-perfect fit)."""


@dataclass(frozen=True)
class PreviewInputs:
    """What one run shows. Arrays in the run's output frame and units (metres for recordings).

    ``vertices`` (V, 3) and ``faces`` (F, 3) the final mesh; ``cloud`` (N, 3) the points it was
    fitted to; ``stages``: (name, (V, 3) vertices) of each step, sharing ``faces``;
    ``frames``: (depth (h, w) metres, object mask (h, w) bool) of a few views; ``truth``: the
    truth mesh (vertices, faces) in the same frame, with ``truth_pm`` its PM distance.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    cloud: np.ndarray
    stages: tuple[tuple[str, np.ndarray], ...] = ()
    seconds: float | None = None
    pm_cloud_to_mesh: float | None = None
    frames: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    truth: tuple[np.ndarray, np.ndarray] | None = None
    truth_pm: float | None = None
    unit_m: float = 1.0
    """Metres per unit of the arrays (1 for recordings; a --points cloud's unit is unknown and
    taken as metres)."""


@dataclass(frozen=True)
class Sheet:
    """A drawn preview: ``image`` (H, W, 3) uint8, each panel's box (x0, y0, x1, y1) by name,
    and ``vmax`` the distance (input units) at the colour bar's far end."""

    image: np.ndarray
    panels: dict[str, tuple[int, int, int, int]] = field(default_factory=dict)
    vmax: float = 0.0


def _check(inputs: PreviewInputs) -> None:
    for name in ("vertices", "cloud"):
        a = np.asarray(getattr(inputs, name))
        if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
            raise CaptureError(f"preview {name} must be a non-empty (N, 3) array, got {a.shape}")
    f = np.asarray(inputs.faces)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise CaptureError(f"preview faces must be a non-empty (F, 3) array, got {f.shape}")


def nice_scale(value: float) -> float:
    """The smallest of 1, 1.5, 2, 3, 4, 5 or 7 times a power of ten at or above ``value``."""
    value = max(float(value), 1e-9)
    power = 10.0 ** math.floor(math.log10(value))
    for step in (1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.0, 10.0):
        if step * power >= value * (1 - 1e-9):
            return step * power
    return 10.0 * power


def vertex_to_cloud(vertices: np.ndarray, faces: np.ndarray, cloud: np.ndarray) -> np.ndarray:
    """(V,) each vertex's distance to the surface the cloud samples, not to its nearest sample.

    Near the cloud it is the offset along the vertex normal to the centroid of its
    :data:`NEIGHBOURS` nearest points (a vertex between samples on the surface reads about 0,
    not half the spacing); where the mesh spans a region with no points, the distance to the
    nearest point less two sample spacings (a random cloud's gaps) counts when larger.
    """
    from img_core.geometry.mesh_ops import vertex_normals

    tree = cKDTree(cloud)
    spacing = float(np.median(tree.query(cloud, k=2)[0][:, 1]))
    gaps, nearest = tree.query(vertices, k=min(NEIGHBOURS, len(cloud)))
    gaps, nearest = gaps.reshape(len(vertices), -1), nearest.reshape(len(vertices), -1)
    centroid = cloud[nearest].mean(axis=1)
    along = np.abs(np.sum((vertices - centroid) * vertex_normals(vertices, faces), axis=1))
    return np.maximum(along, gaps[:, 0] - 2.0 * spacing)


def distances(inputs: PreviewInputs) -> tuple[np.ndarray, np.ndarray, float]:
    """Each mesh vertex's distance to the cloud (:func:`vertex_to_cloud`), each cloud point's
    distance to the mesh surface ((V,), (N,)), and the colour scale's end.

    The scale ends at five times the typical (median) distance, at least 0.5 % of the object's
    size, rounded up: the fit's noise floor reads violet to green and a region five times
    worse than typical reads red, however large it is."""
    from img_core.geometry.closest import point_to_mesh

    to_cloud = vertex_to_cloud(inputs.vertices, inputs.faces, inputs.cloud)
    to_mesh = point_to_mesh(inputs.cloud, inputs.vertices, inputs.faces)
    typical = float(np.median(np.concatenate([to_cloud, to_mesh])))
    size = float(np.ptp(inputs.vertices, axis=0).max())
    top = max(SCALE_TYPICAL * typical, SCALE_FLOOR * size)
    return to_cloud, to_mesh, nice_scale(top * inputs.unit_m) / inputs.unit_m


def _font(size: int) -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _colour_bar(height: int, vmax: float, unit_m: float) -> Image.Image:
    """The bar, near at the bottom, far at the top, ticks in millimetres."""
    img = Image.new("RGB", (BAR, height), tuple(int(c) for c in BACKGROUND))
    draw = ImageDraw.Draw(img)
    top, bottom, x0, x1 = 28, height - 16, 14, 34
    t = np.linspace(1.0, 0.0, bottom - top)
    rgb = (colour_map(t * vmax, vmax) * 255).astype(np.uint8)
    img.paste(Image.fromarray(np.repeat(rgb[:, None], x1 - x0, axis=1)), (x0, top))
    draw.text((6, 6), "distance, mm", fill=(0, 0, 0), font=_font(12))
    vmax_mm = vmax * unit_m * 1000.0
    for k in range(5):
        y = bottom - (bottom - top) * k / 4
        draw.line([(x1, y), (x1 + 4, y)], fill=(0, 0, 0))
        label = f"{vmax_mm * k / 4:.3g}" + ("+" if k == 4 else "")
        draw.text((x1 + 7, y - 7), label, fill=(0, 0, 0), font=_font(12))
    return img


def _depth_image(depth: np.ndarray, mask: np.ndarray, width: int) -> np.ndarray:
    """(h, width, 3) uint8: depth in grey (near light, none: background), the object mask
    tinted orange."""
    d = np.asarray(depth, dtype=np.float64)
    valid = d > 0
    grey = np.zeros(d.shape)
    if valid.any():
        lo, hi = np.percentile(d[valid], [2, 98])
        grey[valid] = 0.9 - 0.7 * np.clip((d[valid] - lo) / max(hi - lo, 1e-9), 0, 1)
    rgb = np.repeat(grey[..., None], 3, axis=2)
    rgb[~valid] = BACKGROUND / 255.0
    m = np.asarray(mask, dtype=bool) & valid
    rgb[m] = 0.45 * rgb[m] + 0.55 * np.array([1.0, 0.55, 0.1])
    img = Image.fromarray((rgb * 255).astype(np.uint8))
    height = max(1, round(width * d.shape[0] / d.shape[1]))
    # Image.NEAREST: set at runtime where mypy cannot see it (Resampling needs pillow >= 9.1).
    return np.asarray(img.resize((width, height), Image.NEAREST))  # type: ignore[attr-defined]


def sheet_size(inputs: PreviewInputs) -> tuple[int, int]:
    """(width, height) in pixels of the sheet :func:`render_sheet` draws for ``inputs``."""
    height = TITLE + 2 * (LABEL + PANEL)
    if inputs.stages or inputs.truth is not None:
        height += LABEL + SMALL
    if inputs.frames:
        d = inputs.frames[0][0]
        height += LABEL + max(1, round(SMALL * d.shape[0] / d.shape[1]))
    return WIDTH, height


def _title(inputs: PreviewInputs) -> list[str]:
    first = f"{inputs.name}:  {len(inputs.cloud)} points, {len(inputs.vertices)} vertices"
    if inputs.seconds is not None:
        first += f", {inputs.seconds:.1f} s"
    figures = []
    if inputs.pm_cloud_to_mesh is not None:
        figures.append(f"cloud to mesh mean {inputs.pm_cloud_to_mesh * inputs.unit_m * 1e3:.2f} mm")
    if inputs.truth_pm is not None:
        figures.append(f"PM distance to truth {inputs.truth_pm * inputs.unit_m * 1e3:.2f} mm")
    return [first, ",  ".join(figures)]


def render_sheet(inputs: PreviewInputs) -> Sheet:
    """Draw the preview sheet of one run (see the module docstring for its rows)."""
    from img_core.geometry.closest import point_to_mesh

    _check(inputs)
    to_cloud, to_mesh, vmax = distances(inputs)
    framing = Framing.around(inputs.vertices, inputs.cloud)
    width, height = sheet_size(inputs)
    sheet = Image.new("RGB", (width, height), tuple(int(c) for c in BACKGROUND))
    draw = ImageDraw.Draw(sheet)
    panels: dict[str, tuple[int, int, int, int]] = {}

    def put(name: str, pixels: np.ndarray, x: int, y: int) -> None:
        sheet.paste(Image.fromarray(pixels), (x, y))
        panels[name] = (x, y, x + pixels.shape[1], y + pixels.shape[0])

    for k, line in enumerate(_title(inputs)):
        draw.text((8, 5 + 19 * k), line, fill=(0, 0, 0), font=_font(15 if k == 0 else 13))
    y = TITLE
    vertex_rgb = colour_map(to_cloud, vmax)
    point_rgb = colour_map(to_mesh, vmax)
    rows = (("mesh", "mesh: each vertex's distance to the cloud"),
            ("cloud", "cloud: each point's distance to the mesh"))
    for kind, label in rows:
        draw.text((8, y + 2), label, fill=(60, 60, 60), font=_font(13))
        y += LABEL
        for k, view in enumerate(("front", "side", "top")):
            if kind == "mesh":
                pixels = render_mesh(inputs.vertices, inputs.faces, vertex_rgb, view, framing,
                                     PANEL)
            else:
                pixels = render_points(inputs.cloud, point_rgb, view, framing, PANEL)
            put(f"{kind}_{view}", pixels, k * PANEL, y)
            draw.text((k * PANEL + 6, y + 4), view, fill=(90, 90, 90), font=_font(12))
        y += PANEL
    sheet.paste(_colour_bar(2 * (LABEL + PANEL), vmax, inputs.unit_m), (3 * PANEL, TITLE))
    panels["colour_bar"] = (3 * PANEL, TITLE, WIDTH, TITLE + 2 * (LABEL + PANEL))

    if inputs.stages or inputs.truth is not None:
        draw.text((8, y + 2), "after each step (front; grey)", fill=(60, 60, 60), font=_font(13))
        y += LABEL
        grey = np.full((len(inputs.vertices), 3), 0.72)
        for k, (name, v) in enumerate(inputs.stages[:3]):
            put(f"stage_{name}", render_mesh(v, inputs.faces, grey, "front", framing, SMALL),
                k * SMALL, y)
            draw.text((k * SMALL + 6, y + 4), name, fill=(40, 40, 40), font=_font(12))
        if inputs.truth is not None:
            tv, tf = inputs.truth
            to_truth = point_to_mesh(inputs.vertices, tv, tf)
            pixels = render_mesh(inputs.vertices, inputs.faces, colour_map(to_truth, vmax),
                                 "front", framing, SMALL)
            put("truth", pixels, 3 * SMALL, y)
            pm = ("" if inputs.truth_pm is None
                  else f": PM {inputs.truth_pm * inputs.unit_m * 1e3:.2f} mm")
            draw.text((3 * SMALL + 6, y + 4), f"distance to truth{pm}", fill=(40, 40, 40),
                      font=_font(12))
        y += SMALL

    if inputs.frames:
        draw.text((8, y + 2), "depth frames; orange: the object fusion kept", fill=(60, 60, 60),
                  font=_font(13))
        y += LABEL
        for k, (depth, mask) in enumerate(inputs.frames[:DEPTH_FRAMES]):
            put(f"frame_{k}", _depth_image(depth, mask, SMALL)[: height - y], k * SMALL, y)
    return Sheet(np.asarray(sheet), panels, vmax)


def thumbnail(inputs: PreviewInputs, size: int = SMALL) -> np.ndarray:
    """(size, size, 3) uint8: the final mesh from the front, coloured by its distance to the
    cloud as on the sheet, for a contact sheet."""
    _check(inputs)
    to_cloud, _, vmax = distances(inputs)
    framing = Framing.around(inputs.vertices, inputs.cloud)
    return render_mesh(inputs.vertices, inputs.faces, colour_map(to_cloud, vmax), "front",
                       framing, size)


def contact_sheet(thumbnails: list[np.ndarray], names: list[str],
                  columns: int | None = None) -> np.ndarray:
    """(H, W, 3) uint8: ``thumbnails`` ((s, s, 3) uint8 each, e.g. :func:`thumbnail`) in a
    grid, each with its name below; ``columns`` default: about a square grid."""
    if len(thumbnails) != len(names):
        raise CaptureError(f"contact sheet: {len(thumbnails)} thumbnails but {len(names)} names")
    if not thumbnails:
        raise CaptureError("contact sheet: no thumbnails")
    side = max(max(t.shape[0], t.shape[1]) for t in thumbnails)
    cols = columns or math.ceil(math.sqrt(len(thumbnails)))
    rows = math.ceil(len(thumbnails) / cols)
    cell_h = side + LABEL
    page = Image.new("RGB", (cols * side, rows * cell_h), (255, 255, 255))
    draw = ImageDraw.Draw(page)
    font = _font(12)
    for k, (thumb, name) in enumerate(zip(thumbnails, names)):
        x, y = (k % cols) * side, (k // cols) * cell_h
        page.paste(Image.fromarray(np.asarray(thumb, dtype=np.uint8)), (x, y))
        text = name if len(name) <= side // 7 else "…" + name[-(side // 7 - 1):]
        draw.text((x + 4, y + side + 2), text, fill=(0, 0, 0), font=font)
    return np.asarray(page)


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write (H, W, 3) uint8 ``image`` as a PNG at ``path``: zlib's default level, without
    Pillow's optimize pass (it costs more than drawing the sheet, for a few per cent)."""
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(path, format="PNG", compress_level=6)


def write_preview(path: str | Path, inputs: PreviewInputs) -> Sheet:
    """Draw :func:`render_sheet` and write it to ``path`` (PNG); returns the sheet."""
    sheet = render_sheet(inputs)
    write_png(path, sheet.image)
    return sheet


def write_contact_sheet(path: str | Path, items: list[PreviewInputs] | list[np.ndarray],
                        names: list[str], columns: int | None = None) -> np.ndarray:
    """Write the contact sheet of ``items`` (each a :class:`PreviewInputs` or a thumbnail
    already drawn) to ``path`` (PNG); returns the image."""
    thumbs = [thumbnail(i) if isinstance(i, PreviewInputs) else np.asarray(i) for i in items]
    image = contact_sheet(thumbs, names, columns)
    write_png(path, image)
    return image
