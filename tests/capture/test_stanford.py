"""The Stanford bunny converter: range-grid meshing, bun.conf poses, the turntable fit, rendering.

The parts that need the real scans (``../shared/benchmarks``) skip cleanly without them; the
reader and the fit are also checked on small inputs made here.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from capture.errors import CaptureError
from capture.sources import open_source
from capture.synth.render import camera_to_stand, rot_z, true_poses
from capture.synth.sensor import SensorModel
from capture.synth.stanford import (
    NOMINAL_DEG,
    SCAN_DIR,
    SCANS,
    TRUTH,
    StanfordConfig,
    convert,
    default_data_dir,
    fit_turntable,
    has_stanford_data,
    main,
    read_conf,
    read_off,
    read_range_ply,
    write_stanford,
)
from capture.synth.truth import load_truth
from capture.synth.writers import WriteOptions

DATA = default_data_dir()
needs_data = pytest.mark.skipif(not has_stanford_data(DATA), reason=f"no Stanford scans in {DATA}")

GRID_PLY = """ply
format ascii 1.0
obj_info num_cols 3
obj_info num_rows 3
element vertex 8
property float x
property float y
property float z
element range_grid 9
property list uchar int vertex_indices
end_header
0 0 0
0.001 0 0
0.002 0 0.0001
0 0.001 0
0.001 0.001 0
0.002 0.001 0
0 0.002 0
0.001 0.002 0.05
1 0
1 1
1 2
1 3
1 4
1 5
1 6
1 7
0
"""


def _distance(vertices, faces, points) -> np.ndarray:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32))
    )
    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def test_range_grid_is_meshed_towards_the_scanner(tmp_path):
    path = tmp_path / "grid.ply"
    path.write_text(GRID_PLY)
    scan = read_range_ply(path, max_edge=0.003)
    # 4 cells: 2 full (2 triangles each), one full with a 5 cm jump in one triangle, one with
    # three samples, the jumping one: the jump's triangles go.
    assert scan.vertices.shape == (8, 3)
    assert len(scan.faces) == 5 and not np.any(scan.faces == 7)
    v = scan.vertices[scan.faces]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.all(normals[:, 2] > 0)  # wound towards +z, where the scanner is
    assert len(read_range_ply(path, max_edge=1.0).faces) == 7


def test_bad_range_scans_are_rejected(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_text(GRID_PLY.replace("element range_grid 9", "element range_grid 8"))
    with pytest.raises(CaptureError, match="malformed range scan"):
        read_range_ply(path)
    path.write_text(GRID_PLY.replace("ascii", "binary_little_endian"))
    with pytest.raises(CaptureError, match="not an ASCII PLY"):
        read_range_ply(path)
    with pytest.raises(CaptureError, match="cannot read range scan"):
        read_range_ply(tmp_path / "missing.ply")


def test_fit_finds_the_turntable_and_the_moved_view():
    rng = np.random.default_rng(0)
    axis = np.array([0.02, 1.0, -0.01])
    axis /= np.linalg.norm(axis)
    point = np.array([0.03, 0.0, -0.02])
    angles = np.array([0.0, 80.0, 150.0, 200.0, 300.0])
    motions = []
    for a in angles:
        m = np.eye(4)
        m[:3, :3] = Rotation.from_rotvec(np.radians(a) * axis).as_matrix()
        m[:3, 3] = point - m[:3, :3] @ point + rng.normal(0, 1e-5, 3)
        motions.append(m)
    motions[3][:3, 3] += [0.02, 0.0, 0.01]  # the object was moved on the disc for this view
    fit = fit_turntable(np.linalg.inv(np.stack(motions)))
    assert fit.axis @ axis > np.cos(np.radians(0.05))
    np.testing.assert_allclose(fit.angles_deg, angles, atol=0.05)
    offset_from_line = np.cross(fit.point - point, axis)
    assert np.linalg.norm(offset_from_line) < 1e-4
    assert list(fit.on_axis) == [False, True, True, False, True]
    assert fit.offset_m[3] > 0.015 and np.all(np.delete(fit.offset_m, 3) < 1e-4)
    np.testing.assert_allclose(fit.tilt_deg, 0.0, atol=1e-6)


def test_missing_data_is_one_clear_error(tmp_path, capsys):
    with pytest.raises(CaptureError, match="no Stanford bunny scans"):
        convert(tmp_path)
    assert main(["-o", str(tmp_path / "s.bag"), "--data", str(tmp_path)]) == 1
    assert capsys.readouterr().err.startswith("error: no Stanford bunny scans")


@pytest.fixture(scope="module")
def stanford():
    if not has_stanford_data(DATA):
        pytest.skip(f"no Stanford scans in {DATA}")
    return convert(DATA, StanfordConfig(width=160, height=120))


@needs_data
def test_registered_scans_lie_on_the_truth_mesh():
    conf = read_conf(DATA / SCAN_DIR / "bun.conf")
    truth_v, truth_f = read_off(DATA / TRUTH)
    for name in SCANS:
        scan = read_range_ply(DATA / SCAN_DIR / f"{name}.ply")
        m = conf[name]
        d = _distance(truth_v, truth_f, scan.vertices @ m[:3, :3].T + m[:3, 3])
        assert d.mean() < 0.5e-3, name
        if name == "bun045":  # the quaternion as it stands (not its conjugate) misses by cm
            wrong = scan.vertices @ m[:3, :3] + m[:3, 3]
            assert _distance(truth_v, truth_f, wrong).mean() > 5e-3


def test_views_are_turntable_turns(stanford):
    fit = stanford.fit
    assert fit.axis[1] > np.cos(np.radians(1.0))  # the Cyberware frame's +y
    assert np.all(fit.tilt_deg < 1.5)
    # Counter-clockwise turns: the files' names count clockwise, bun045 really at about 34.
    clockwise = (-fit.angles_deg) % 360.0
    np.testing.assert_allclose(clockwise, [0, 34.3, 90.2, 180.1, 270.0, 314.8], atol=0.2)
    assert np.all(np.abs(clockwise - np.array(NOMINAL_DEG))[[0, 2, 3, 4, 5]] < 1.0)
    # 0/90/180/270 turn about one line; the bunny sat elsewhere on the disc for 045 and 315.
    assert list(fit.on_axis) == [False, False, True, True, True, False]
    assert np.all(fit.offset_m[fit.on_axis] < 1e-3)
    assert np.all(fit.offset_m[[1, 5]] > 5e-3)


def test_frames_back_project_onto_the_truth(stanford):
    rec = stanford
    assert len(rec.frames) == 6 and rec.nominal_deg == NOMINAL_DEG
    np.testing.assert_allclose(rec.camera_to_object, true_poses(rec.scene))
    assert rec.truth_vertices[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    for frame, pose in zip(rec.frames, rec.camera_to_object):
        assert frame.turntable_deg is None and frame.pose is None
        k = frame.intrinsics
        v, u = np.nonzero(frame.valid_mask)
        z = frame.depth[v, u].astype(np.float64)
        pts = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
        pts = pts @ pose[:3, :3].T + pose[:3, 3]
        on_object = pts[:, 2] > 1e-3
        assert on_object.sum() > 500
        d = _distance(rec.truth_vertices, rec.truth_faces, pts[on_object])
        assert d.mean() < 1e-3 and np.percentile(d, 95) < 2e-3
        # The rest is the disc's top under the bunny (its rim shows too).
        disc = pts[~on_object]
        assert np.mean(np.abs(disc[:, 2]) < 1e-3) > 0.5
        assert np.all(np.hypot(disc[:, 0], disc[:, 1]) < rec.scene.disc_radius + 1e-3)


def _back_project(frame, pose) -> np.ndarray:
    """(N, 3) the frame's valid pixels through ``pose`` (4, 4) camera-to-somewhere."""
    k = frame.intrinsics
    v, u = np.nonzero(frame.valid_mask)
    z = frame.depth[v, u].astype(np.float64)
    pts = np.stack([(u - k.cx) * z / k.fx, (v - k.cy) * z / k.fy, z], axis=1)
    return pts @ pose[:3, :3].T + pose[:3, 3]


@pytest.fixture(scope="module")
def registered():
    if not has_stanford_data(DATA):
        pytest.skip(f"no Stanford scans in {DATA}")
    config = StanfordConfig(width=160, height=120, placement="registered", disc=False)
    return convert(DATA, config)


def test_registered_views_are_what_one_fixed_scanner_saw(registered, stanford):
    rec = registered
    assert rec.placement == "registered" and not rec.scene.disc
    conf = read_conf(DATA / SCAN_DIR / "bun.conf")
    # The camera sits as the turntable placement's first view; the poses come from bun.conf.
    np.testing.assert_allclose(rec.camera_to_object[0], stanford.camera_to_object[0], atol=1e-12)
    for name, frame, pose in zip(SCANS, rec.frames, rec.camera_to_object):
        assert frame.turntable_deg is None and frame.pose is None
        on_truth = _distance(rec.truth_vertices, rec.truth_faces, _back_project(frame, pose))
        assert len(on_truth) > 500 and on_truth.mean() < 1e-3, name  # no disc: all bunny
        assert np.percentile(on_truth, 95) < 2e-3, name
        # Through the one fixed camera, each frame lands on its own raw scan, unmoved.
        scan = read_range_ply(DATA / SCAN_DIR / f"{name}.ply")
        raw = _distance(scan.vertices, scan.faces, _back_project(frame, rec.camera_to_scanner))
        assert np.median(raw) < 0.5e-3, name
        np.testing.assert_allclose(rec.world_to_object @ conf[name] @ rec.camera_to_scanner, pose,
                                   atol=1e-12)  # fmt: skip
    # bun045 and bun315 really moved: the pure turn by the fitted angle misses them.
    turned = stanford.camera_to_object
    shift = np.linalg.norm(rec.camera_to_object[:, :3, 3] - turned[:, :3, 3], axis=1)
    assert np.all(shift[[0, 2, 3, 4]] < 2e-3) and np.all(shift[[1, 5]] > 1e-2)


@needs_data
def test_registered_disc_turns_under_the_moved_bunny():
    config = StanfordConfig(width=160, height=120, placement="registered", color=False)
    rec = convert(DATA, config)
    cam = camera_to_stand(rec.scene)
    for name, frame, pose, a in zip(SCANS, rec.frames, rec.camera_to_object, rec.scene.angles):
        # In the disc's own frame (turned by the fitted angle, fixed to the stand) the disc top
        # is at z = 0 within its radius; the rest is the bunny, on the truth in the object frame.
        disc_frame = _back_project(frame, rot_z(-a) @ cam)
        on_disc = disc_frame[:, 2] < 1e-3
        assert np.mean(np.abs(disc_frame[on_disc, 2]) < 1e-3) > 0.5, name
        assert np.all(np.hypot(*disc_frame[on_disc, :2].T) < rec.scene.disc_radius + 1e-3)
        bunny = _back_project(frame, pose)[~on_disc]
        d = _distance(rec.truth_vertices, rec.truth_faces, bunny)
        assert len(d) > 500 and d.mean() < 1e-3 and np.percentile(d, 95) < 2e-3, name


def test_registered_recording_from_the_command_line(registered, tmp_path, capsys):
    out = tmp_path / "bunny.bag"
    args = ["-o", str(out), "--size", "64x48", "--placement", "registered", "--no-disc"]
    assert main([*args, "--no-color"]) == 0
    assert "6 views" in capsys.readouterr().out
    truth = load_truth(out)
    np.testing.assert_allclose(truth.camera_to_object, registered.camera_to_object, atol=1e-12)
    with open_source(out) as src:
        frames = list(src.frames())
    assert len(frames) == 6
    for frame, pose in zip(frames, truth.camera_to_object):
        d = _distance(truth.vertices, truth.faces, _back_project(frame, pose))
        assert d.mean() < 1.5e-3
    with pytest.raises(CaptureError, match="placement must be one of"):
        convert(DATA, StanfordConfig(placement="moved"))


def test_recording_round_trips_with_its_truth(stanford, tmp_path):
    made = write_stanford(tmp_path / "stanford.bag", stanford, WriteOptions(color=False))
    with open_source(made.recording) as src:
        frames = list(src.frames())
    assert len(frames) == 6 and all(f.turntable_deg is None for f in frames)
    np.testing.assert_array_equal(frames[3].depth, stanford.frames[3].depth)
    truth = load_truth(made.recording)
    np.testing.assert_allclose(truth.camera_to_object, stanford.camera_to_object)
    np.testing.assert_allclose(truth.vertices, stanford.truth_vertices)
    np.testing.assert_allclose((-truth.turntable_deg) % 360, [0, 34.3, 90.2, 180.1, 270, 314.8],
                               atol=0.2)  # fmt: skip


@needs_data
def test_the_scans_can_stand_in_a_room():
    sensor = SensorModel.ideal(depth_unit=0.0001)
    config = StanfordConfig(width=64, height=48, color=False, room=(("wall_distance", 1.0),),
                            sensor=replace(sensor, max_range=3.0))  # fmt: skip
    rec = convert(DATA, config, names=("bun000", "bun090"))
    assert rec.scene.wall_distance == 1.0 and len(rec.frames) == 2
    # Above the disc's horizon, the wall: about 1.4 m away along the view.
    assert np.all(rec.frames[0].depth[:4] > 1.2)
