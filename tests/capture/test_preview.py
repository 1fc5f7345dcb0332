"""The preview sheet: its panels hold pictures, and far regions carry the colour map's far end."""

from __future__ import annotations

import numpy as np
import pytest

from capture.errors import CaptureError
from capture.outputs.preview import (
    PreviewInputs,
    contact_sheet,
    nice_scale,
    render_sheet,
    sheet_size,
    thumbnail,
    write_contact_sheet,
)
from capture.outputs.render import BACKGROUND, Framing, colour_map
from img_core.reference import icosphere_reference

RADIUS = 0.05


def _sphere_cloud(n: int = 2500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    return RADIUS * d / np.linalg.norm(d, axis=1, keepdims=True)


def _inputs(cloud: np.ndarray | None = None, vertices: np.ndarray | None = None,
            **extra) -> PreviewInputs:
    ref = icosphere_reference(642)
    v = RADIUS * ref.vertices if vertices is None else vertices
    return PreviewInputs("sphere", v, ref.faces, _sphere_cloud() if cloud is None else cloud,
                         **extra)


def _far(pixels: np.ndarray) -> np.ndarray:
    """(..., ) bool: pixels in the map's far end (red; shading darkens but keeps the hue)."""
    p = pixels.astype(np.float64)
    return (p[..., 0] > 60) & (p[..., 0] > 3.0 * p[..., 1]) & (p[..., 0] > 3.0 * p[..., 2])


def _columns(inputs: PreviewInputs, box: tuple[int, int, int, int], x0: float,
             x1: float) -> slice:
    """The panel columns (of a front view) showing output x in [x0, x1]."""
    framing = Framing.around(inputs.vertices, inputs.cloud)
    size = box[2] - box[0]
    col = lambda x: int((x - framing.centre[0]) / framing.half * size / 2 + size / 2)  # noqa: E731
    return slice(col(x0), col(x1))


def _panel(sheet, name: str) -> np.ndarray:
    x0, y0, x1, y1 = sheet.panels[name]
    return sheet.image[y0:y1, x0:x1]


def test_sheet_has_every_panel_and_each_shows_something() -> None:
    ref = icosphere_reference(642)
    v = RADIUS * ref.vertices
    rng = np.random.default_rng(1)
    depth = np.where(rng.random((120, 160)) > 0.2, 0.5 + 0.1 * rng.random((120, 160)), 0.0)
    frames = tuple((depth.astype(np.float32), depth > 0.55) for _ in range(4))
    inputs = _inputs(stages=(("global", 1.1 * v), ("coarse", v), ("fine", v)), seconds=3.0,
                     pm_cloud_to_mesh=1e-4, frames=frames, truth=(1.01 * v, ref.faces),
                     truth_pm=5e-4)
    sheet = render_sheet(inputs)
    assert sheet.image.shape == (sheet_size(inputs)[1], sheet_size(inputs)[0], 3)
    expected = {f"{k}_{view}" for k in ("mesh", "cloud") for view in ("front", "side", "top")}
    expected |= {"colour_bar", "stage_global", "stage_coarse", "stage_fine", "truth"}
    expected |= {f"frame_{k}" for k in range(4)}
    assert set(sheet.panels) == expected
    for name in expected:
        pixels = _panel(sheet, name)
        assert pixels.size and pixels.reshape(-1, 3).std(axis=0).max() > 10, name
        # not blank: a good share of pixels differ from the background
        assert np.any(pixels != BACKGROUND, axis=2).mean() > 0.05, name


def test_a_cloud_region_far_from_the_mesh_carries_the_far_end() -> None:
    cloud = _sphere_cloud()
    cap = cloud[:, 0] > 0.04
    cloud[cap] *= 1.3  # 1.5 cm off the sphere mesh
    inputs = _inputs(cloud)
    sheet = render_sheet(inputs)
    assert sheet.vmax < 0.01
    front = _panel(sheet, "cloud_front")
    box = sheet.panels["cloud_front"]
    shown = np.any(front != BACKGROUND, axis=2)
    far = _far(front) & shown
    outside = _columns(inputs, box, 0.053, 0.064)
    assert shown[:, outside].sum() > 100
    assert far[:, outside].sum() > 0.9 * shown[:, outside].sum()
    inside = _columns(inputs, box, -0.045, 0.03)
    assert far[:, inside].sum() < 0.02 * shown[:, inside].sum()


def test_a_mesh_region_far_from_the_cloud_carries_the_far_end() -> None:
    v = RADIUS * icosphere_reference(642).vertices
    v[v[:, 0] > 0.04] *= 1.3
    inputs = _inputs(vertices=v)
    sheet = render_sheet(inputs)
    front = _panel(sheet, "mesh_front")
    shown = np.any(front != BACKGROUND, axis=2)
    far = _far(front) & shown
    bulge = _columns(inputs, sheet.panels["mesh_front"], 0.055, 0.062)
    assert far[:, bulge].sum() > 0.9 * shown[:, bulge].sum() > 0
    rest = _columns(inputs, sheet.panels["mesh_front"], -0.045, 0.02)
    assert far[:, rest].sum() < 0.02 * shown[:, rest].sum()


def test_colour_map_ends_apart() -> None:
    near, far = colour_map(np.array([0.0, 1.0, 5.0]), 1.0)[[0, 1]], colour_map(
        np.array([5.0]), 1.0)[0]
    np.testing.assert_allclose(near[1], far)  # clipped beyond the end
    assert np.linalg.norm(near[0] - near[1]) > 0.7
    assert [nice_scale(x) for x in (0.0009, 0.0011, 0.0031, 0.006)] == pytest.approx(
        [0.001, 0.0015, 0.004, 0.007])


def test_contact_sheet_grid_and_names(tmp_path) -> None:
    items = [_inputs(), _inputs(vertices=1.1 * RADIUS * icosphere_reference(642).vertices)]
    thumbs = [thumbnail(i, 64) for i in items] * 3
    page = contact_sheet(thumbs, [f"item{k}" for k in range(6)])
    assert page.shape[1] == 3 * 64 and page.shape[0] > 2 * 64
    image = write_contact_sheet(tmp_path / "sheet.png", items, ["a", "b"])
    assert (tmp_path / "sheet.png").stat().st_size > 0 and image.shape[1] == 2 * 180
    with pytest.raises(CaptureError, match="2 thumbnails but 1 names"):
        contact_sheet(thumbs[:2], ["a"])


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(CaptureError, match="preview cloud"):
        render_sheet(_inputs(cloud=np.zeros((0, 3))))
