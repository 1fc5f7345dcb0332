"""Headless pictures of meshes and clouds: orthographic views drawn without a display.

Meshes are ray cast (Open3D's ``RaycastingScene``, CPU, no OpenGL context) and Lambert shaded
with per-vertex colours; clouds are splatted into a z-buffer in numpy. Every view of one
sheet shares a :class:`Framing`, so that sizes compare between panels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BACKGROUND = np.array([246, 246, 246], dtype=np.uint8)
"""Colour of pixels that show nothing."""

VIEWS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "front": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "side": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
}
"""Each view's image right and up directions in the output frame (+z up the turntable axis);
it looks along up x right: front along +y, side along -x, top down -z."""

_ANCHORS = np.array([
    [0.19, 0.07, 0.48],
    [0.13, 0.37, 0.80],
    [0.10, 0.66, 0.72],
    [0.42, 0.80, 0.30],
    [0.96, 0.80, 0.16],
    [0.96, 0.45, 0.10],
    [0.80, 0.04, 0.05],
])
"""The distance colour map, near to far: violet, blue, teal, green, yellow, orange, red. The
far end (red) appears nowhere else in the map, so far regions stand out."""

FAR_COLOUR = _ANCHORS[-1]
"""(3,) RGB in [0, 1] of distances at or beyond the scale's end."""


def colour_map(values: np.ndarray, vmax: float) -> np.ndarray:
    """(N, 3) RGB in [0, 1] for ``values`` (N,) on the scale 0 .. ``vmax`` (clipped)."""
    t = np.clip(np.asarray(values, dtype=np.float64) / max(vmax, 1e-12), 0.0, 1.0)
    x = t * (len(_ANCHORS) - 1)
    lo = np.minimum(np.floor(x).astype(np.int64), len(_ANCHORS) - 2)
    w = (x - lo)[:, None]
    return _ANCHORS[lo] * (1.0 - w) + _ANCHORS[lo + 1] * w


@dataclass(frozen=True)
class Framing:
    """The region every view of a sheet shows: a cube of half-width ``half`` about ``centre``."""

    centre: np.ndarray
    half: float

    @staticmethod
    def around(*point_sets: np.ndarray, margin: float = 1.08) -> Framing:
        """The framing that holds every point of ``point_sets`` ((N_k, 3) each) in any view."""
        pts = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1, 3) for p in point_sets])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return Framing((lo + hi) / 2.0, max(float((hi - lo).max()) / 2.0 * margin, 1e-6))


def _axes(view: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    right, up = (np.asarray(a, dtype=np.float64) for a in VIEWS[view])
    return right, up, np.cross(up, right)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, colours: np.ndarray, view: str,
                framing: Framing, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the mesh seen from ``view``, shaded, in ``colours``.

    vertices: (V, 3); faces: (F, 3) int; colours: (V, 3) RGB in [0, 1], interpolated over
    each triangle.
    """
    import open3d as o3d

    right, up, forward = _axes(view)
    scene = o3d.t.geometry.RaycastingScene()
    # Open3D's stubs make Tensor's dtype and device required; they are optional.
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, dtype=np.float32)),  # type: ignore[call-overload]
                        o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)))  # type: ignore[call-overload]
    s = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    gx, gy = np.meshgrid(s * framing.half, -s * framing.half)
    origins = (framing.centre + gx[..., None] * right + gy[..., None] * up
               - 4.0 * framing.half * forward)
    rays = np.concatenate([origins, np.broadcast_to(forward, origins.shape)], axis=-1)
    hit = scene.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6).astype(np.float32)))  # type: ignore[call-overload]
    t = hit["t_hit"].numpy()
    seen = np.isfinite(t)
    ids = hit["primitive_ids"].numpy()[seen].astype(np.int64)
    uv = hit["primitive_uvs"].numpy()[seen].astype(np.float64)
    normals = hit["primitive_normals"].numpy()[seen].astype(np.float64)
    tri = np.asarray(faces, dtype=np.int64)[ids]
    c = np.asarray(colours, dtype=np.float64)
    rgb = (c[tri[:, 0]] * (1.0 - uv[:, :1] - uv[:, 1:]) + c[tri[:, 1]] * uv[:, :1]
           + c[tri[:, 2]] * uv[:, 1:])
    light = forward + 0.4 * up - 0.3 * right
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.abs(normals @ light)
    image = np.tile(BACKGROUND, (size * size, 1))
    image[seen] = np.clip(rgb * shade[:, None] * 255.0, 0, 255).astype(np.uint8)
    return image.reshape(size, size, 3)


def render_points(points: np.ndarray, colours: np.ndarray, view: str, framing: Framing,
                  size: int, radius: int = 1) -> np.ndarray:
    """(size, size, 3) uint8: ``points`` (N, 3) seen from ``view`` as squares of 2 * radius + 1
    pixels in ``colours`` (N, 3) RGB in [0, 1], nearer points in front (a z-buffer)."""
    right, up, forward = _axes(view)
    rel = np.asarray(points, dtype=np.float64) - framing.centre
    col = np.floor((rel @ right / framing.half + 1.0) / 2.0 * size).astype(np.int64)
    row = np.floor((1.0 - rel @ up / framing.half) / 2.0 * size).astype(np.int64)
    depth = rel @ forward
    offsets = np.arange(-radius, radius + 1)
    dr, dc = (a.ravel() for a in np.meshgrid(offsets, offsets))
    rows, cols = (row[:, None] + dr).ravel(), (col[:, None] + dc).ravel()
    which = np.repeat(np.arange(len(rel)), len(dr))
    inside = (rows >= 0) & (rows < size) & (cols >= 0) & (cols < size)
    rows, cols, which = rows[inside], cols[inside], which[inside]
    key = rows * size + cols
    order = np.lexsort((depth[which], key))
    first = np.unique(key[order], return_index=True)[1]
    winners = order[first]
    image = np.tile(BACKGROUND, (size * size, 1))
    rgb = np.clip(np.asarray(colours, dtype=np.float64)[which[winners]] * 255.0, 0, 255)
    image[key[winners]] = rgb.astype(np.uint8)
    return image.reshape(size, size, 3)
