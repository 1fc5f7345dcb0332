"""Fine local mapping end to end on small inputs: batching, residual start, accuracy, errors."""

from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from img_core.errors import InputError
from img_core.geometry.closest import mean_distance_to_mesh
from img_core.geometry.inliers import drop_outliers
from img_core.geometry.intersections import self_intersections
from img_core.geometry.metrics import pm_distance
from img_core.geometry.sampling import fibonacci_sphere
from img_core.reference import geodesic_icosphere, icosphere_reference
from img_core.steps.fine.batches import LocalTraining, chunks, improves
from img_core.steps.fine.config import FineConfig
from img_core.steps.fine.finish import cloud_distance
from img_core.steps.fine.stage import fine_mapping, hole_interior


@pytest.fixture(scope="module")
def case(ellipsoid):
    """1200 points on an ellipsoid; R2 = R0 on the ellipsoid plus a smooth 8 % bump."""
    rng = np.random.default_rng(0)
    ref = icosphere_reference(642)
    d = rng.normal(size=(1200, 3))
    points = ellipsoid.points(d)
    u = ref.directions
    on = ellipsoid.radial(u)
    r2 = on * (1 + 0.08 * np.sin(3 * u[:, 0]) * np.cos(2 * u[:, 1]))[:, None]
    tv, tf = geodesic_icosphere(24)
    return ref, points, r2, tv * ellipsoid.axes, tf


def test_chunks_bound_padded_rows_and_keep_every_item():
    sizes = np.array([5, 400, 30, 31, 390, 7, 6, 100])
    groups = chunks(sizes, max_rows=800)
    assert sorted(np.concatenate(groups).tolist()) == list(range(len(sizes)))
    for g in groups:
        assert len(g) * sizes[g].max() <= 800 or len(g) == 1
        assert sizes[g].max() <= 1.25 * sizes[g].min()
    assert max(len(g) for g in chunks(np.full(10, 5), 10_000, max_items=3)) == 3


def test_holdout_verdict_looks_along_the_normals_only():
    """Samples 0.1 above the plane z = 0 with matches a spacing away tangentially: moving them
    onto the plane counts as better, sliding them sideways onto their matches does not."""
    rng = np.random.default_rng(0)
    points = np.column_stack([rng.uniform(-1, 1, (40, 2)), np.zeros(40)])
    normals = np.tile([0.0, 0.0, 1.0], (40, 1))
    samples = points + np.array([0.2, 0.0, 0.1])
    lm = SimpleNamespace(points=lambda j: np.arange(40))
    loc = LocalTraining(np.zeros(3), 1.0, samples, samples, samples, np.arange(40),
                 np.ones(40, bool), samples)
    assert improves(points, normals, lm, 0, loc, samples - np.array([0.0, 0.0, 0.1]))
    assert not improves(points, normals, lm, 0, loc, samples - np.array([0.2, 0.0, 0.0]))
    assert not improves(points, normals, lm, 0, loc, samples + np.array([0.0, 0.0, 0.05]))


def test_untrained_residual_networks_leave_r2_in_place(case):
    ref, points, r2, _, _ = case
    res = fine_mapping(points, ref, r2, FineConfig(epochs=0, epochs_second=0,
                                                   final_projection=False),
                       generator=torch.Generator().manual_seed(0))
    assert np.allclose(res.vertices, r2, atol=1e-9)
    assert res.n_local >= 2 and res.local_sizes.shape == (res.n_local, 2)


def test_fine_mapping_brings_r2_closer_to_the_surface(case):
    ref, points, r2, tv, tf = case
    cfg = FineConfig(epochs=30, max_rows_per_chunk=3000)
    res = fine_mapping(points, ref, r2, cfg, generator=torch.Generator().manual_seed(1))
    assert res.vertices.shape == r2.shape and np.isfinite(res.vertices).all()
    before = pm_distance(r2, ref.faces, tv, tf).value
    after = pm_distance(res.vertices, ref.faces, tv, tf).value
    assert after < 0.7 * before
    assert self_intersections(res.vertices, ref.faces) <= self_intersections(r2, ref.faces)
    assert set(res.seconds) == {"divide", "prepare", "train", "fuse"}
    assert not res.kept_r2


def test_paper_polynomial_targets_and_second_pass_still_run(case):
    """The paper's form (polynomial-surface targets, alpha 0.5, a second pass) as an option."""
    ref, points, r2, tv, tf = case
    cfg = FineConfig(surface_targets="polynomial", alpha=0.5, epochs=30, epochs_second=10,
                     keep_better=False, max_rows_per_chunk=3000)
    res = fine_mapping(points, ref, r2, cfg, generator=torch.Generator().manual_seed(1))
    assert np.isfinite(res.vertices).all() and res.loss_second != res.loss_first
    assert pm_distance(res.vertices, ref.faces, tv, tf).value < pm_distance(
        r2, ref.faces, tv, tf).value
    with pytest.raises(InputError, match="surface_targets"):
        FineConfig(surface_targets="plane")


def test_fine_mapping_keeps_an_r2_it_cannot_improve(case, ellipsoid):
    """R2 exactly on the sampled ellipsoid: a few steps at a high learning rate only shake it,
    so R2 comes back unchanged; without the check the shaken mesh is returned. (The final
    projection is off: it would put the shaken vertices back on the surface.)"""
    ref, points, _, tv, tf = case
    exact = ellipsoid.radial(ref.directions)
    cfg = FineConfig(epochs=3, epochs_second=0, lr=1e-2, max_strain=np.inf, untangle=False,
                     final_projection=False)
    kept = fine_mapping(points, ref, exact, cfg, generator=torch.Generator().manual_seed(2))
    assert kept.kept_r2 and np.array_equal(kept.vertices, exact)
    shaken = fine_mapping(points, ref, exact, replace(cfg, keep_better=False),
                          generator=torch.Generator().manual_seed(2))
    assert not shaken.kept_r2
    assert pm_distance(shaken.vertices, ref.faces, tv, tf).value > pm_distance(
        exact, ref.faces, tv, tf).value


def test_a_noisy_cloud_returns_r2_untrained(case):
    """Half the points moved by U[-0.05, 0.05] (about 1.5 point spacings): the quadric targets
    would follow the noise, so nothing is trained and R2 comes back as it was."""
    ref, points, r2, _, _ = case
    rng = np.random.default_rng(4)
    noisy = points.copy()
    moved = rng.choice(len(points), len(points) // 2, replace=False)
    noisy[moved] += rng.uniform(-0.05, 0.05, (len(moved), 3))
    res = fine_mapping(noisy, ref, r2, FineConfig(epochs=30, outlier_factors=()))
    assert res.skipped and res.noise > FineConfig().max_noise
    assert np.array_equal(res.vertices, r2) and res.n_local == 0
    clean = fine_mapping(points, ref, r2, FineConfig(epochs=0))
    assert not clean.skipped and clean.noise < FineConfig().max_noise and clean.outliers == 0
    assert clean.isolated == 0


def test_drop_outliers_keeps_the_points_on_the_mesh(move_points):
    """40 % of the points moved by up to 0.05: every unmoved point stays, most moved ones go."""
    rng = np.random.default_rng(8)
    ref = icosphere_reference(642)
    d = rng.normal(size=(1500, 3))
    noisy, moved = move_points(d / np.linalg.norm(d, axis=1, keepdims=True), rng, 0.4, 0.05)
    kept = drop_outliers(noisy, ref.directions, ref.faces, 2.0)
    kept_set = {tuple(p) for p in kept}
    assert all(tuple(p) in kept_set for p in noisy[~moved])
    assert sum(tuple(p) in kept_set for p in noisy[moved]) < 0.3 * moved.sum()


def _fine_on_moved(case, ellipsoid, move_points, share: float, amplitude: float, seed: int):
    """Fine mapping from an R2 already close to the surface (R0 on the ellipsoid plus a smooth
    1.5 % bump) on the case's points with ``share`` of them moved by up to ``amplitude``.
    Returns the result, the moved mask, and whether R3 is closer to the truth than R2."""
    ref, points, _, tv, tf = case
    u = ref.directions
    on = ellipsoid.radial(u)
    r2 = on * (1 + 0.015 * np.sin(3 * u[:, 0]) * np.cos(2 * u[:, 1]))[:, None]
    noisy, moved = move_points(points, np.random.default_rng(seed), share, amplitude)
    res = fine_mapping(noisy, ref, r2, FineConfig(epochs=30, max_rows_per_chunk=3000),
                       generator=torch.Generator().manual_seed(3))
    closer = pm_distance(res.vertices, ref.faces, tv, tf).value < pm_distance(
        r2, ref.faces, tv, tf).value
    return res, moved, closer


def test_a_noisy_cloud_is_refined_from_its_inliers(case, ellipsoid, move_points):
    """With R2 already close, the points far from it are dropped, the rest is clean enough for
    the quadric targets, and R3 gets closer to the true surface."""
    res, moved, closer = _fine_on_moved(case, ellipsoid, move_points, 0.4, 0.05, 5)
    assert not res.skipped and res.noise > FineConfig().max_noise
    assert 0.5 * moved.sum() < res.outliers < moved.sum() + 0.05 * len(case[1])
    assert closer


def test_sparse_noise_that_reads_low_is_refined_without_its_isolated_points(
        case, ellipsoid, move_points):
    """20 % of the points moved by up to 0.03 (half a point spacing): the median-based noise
    reading stays under max_noise, so every point would train; the moved ones that stand off
    R2 alone are left out instead, and R3 gets closer to the true surface."""
    res, moved, closer = _fine_on_moved(case, ellipsoid, move_points, 0.2, 0.03, 6)
    assert not res.skipped and res.noise < FineConfig().max_noise and res.outliers == 0
    assert 0.3 * moved.sum() < res.isolated <= 1.01 * moved.sum()
    assert closer


def test_the_isolated_test_is_floored_on_meshes_much_denser_than_the_cloud(case, move_points):
    """The same sparse noise, but with ``isolated_max_density`` under the case's vertices per
    point (as a 36,002-vertex R2 for 2,500 points is against the default): the cloud's robust
    std is floored at ``isolated_dense_floor`` spacings, so a floor far above the moves leaves
    nothing out, and a zero floor leaves out what the usual test does."""
    ref, points, r2, _, _ = case
    noisy, moved = move_points(points, np.random.default_rng(6), 0.2, 0.03)
    density = len(ref.vertices) / len(noisy)
    cfg = FineConfig(epochs=2, epochs_second=0)
    assert density < cfg.isolated_max_density
    usual = fine_mapping(noisy, ref, r2, cfg)
    assert usual.isolated > 0.2 * moved.sum()
    dense = replace(cfg, isolated_max_density=0.5 * density)
    high = fine_mapping(noisy, ref, r2, replace(dense, isolated_dense_floor=10.0))
    assert high.isolated == 0 and not high.skipped
    zero = fine_mapping(noisy, ref, r2, replace(dense, isolated_dense_floor=0.0))
    assert zero.isolated == usual.isolated
    for bad in ({"isolated_max_density": 0.0}, {"isolated_dense_floor": -1.0},
                {"isolated_max_side_share": 0.4}, {"isolated_max_side_share": 1.5}):
        with pytest.raises(InputError, match=next(iter(bad))):
            FineConfig(**bad)


def test_the_two_sided_cloud_distance_does_not_reward_vertices_off_the_surface():
    """A coarse sphere whose vertices stand 0.1 % or 0.3 % outside the sampled sphere has its
    chords closer to the points than the interpolating one: the points' side alone prefers it.
    Against the sphere itself it is worse, and so it is by ``cloud_distance``."""
    ref, points = icosphere_reference(642), fibonacci_sphere(2500)
    tv, tf = geodesic_icosphere(40)
    on = ref.vertices
    for off in (1.001 * on, 1.003 * on):
        assert pm_distance(on, ref.faces, tv, tf).value < pm_distance(off, ref.faces, tv, tf).value
        assert mean_distance_to_mesh(off, ref.faces, points) < mean_distance_to_mesh(
            on, ref.faces, points)
        assert cloud_distance(points, on, ref.faces, FineConfig()) < cloud_distance(
            points, off, ref.faces, FineConfig())


def test_final_projection_moves_untrained_r3_onto_the_cloud(case):
    """With no training R3 = R2 (an 8 % bump off the ellipsoid); the final projection alone puts
    it back on the ellipsoid, without self-intersections R2 lacks."""
    ref, points, r2, tv, tf = case
    cfg = FineConfig(epochs=0, max_rows_per_chunk=3000)
    off = fine_mapping(points, ref, r2, replace(cfg, final_projection=False))
    assert off.kept_r2 and np.array_equal(off.vertices, r2)
    on = fine_mapping(points, ref, r2, cfg)
    before = pm_distance(r2, ref.faces, tv, tf).value
    assert not on.kept_r2
    assert pm_distance(on.vertices, ref.faces, tv, tf).value < 0.3 * before
    assert self_intersections(on.vertices, ref.faces) <= self_intersections(r2, ref.faces)
    # Wider final quadrics are other surfaces, and on a smooth cloud they still fit it.
    wide = fine_mapping(points, ref, r2, replace(cfg, final_bandwidth_scale=2.0))
    assert not np.allclose(wide.vertices, on.vertices)
    assert pm_distance(wide.vertices, ref.faces, tv, tf).value < 0.3 * before
    # So are the usual Tukey weights (c = 4.685, 2 refits) instead of the final default's.
    usual = fine_mapping(points, ref, r2, replace(cfg, final_tukey=4.685, final_robust=2))
    assert not np.allclose(usual.vertices, on.vertices)
    assert pm_distance(usual.vertices, ref.faces, tv, tf).value < 0.3 * before
    # The standard-error shrink at 2 keeps the clean ellipsoid's moves (they are far beyond
    # its fits' uncertainty); at 1e6 standard errors no move is significant: R3 stays R2.
    shrunk = fine_mapping(points, ref, r2, replace(cfg, final_stderr=2.0))
    assert pm_distance(shrunk.vertices, ref.faces, tv, tf).value < 0.3 * before
    none = fine_mapping(points, ref, r2, replace(cfg, final_stderr=1e6))
    assert none.kept_r2 and np.array_equal(none.vertices, r2)
    with pytest.raises(InputError, match="final_stderr"):
        FineConfig(final_stderr=-1.0)
    with pytest.raises(InputError, match="final_bandwidth_scale"):
        FineConfig(final_bandwidth_scale=0.0)
    with pytest.raises(InputError, match="final_tukey"):
        FineConfig(final_tukey=0.0)
    with pytest.raises(InputError, match="final_robust"):
        FineConfig(final_robust=-1)


def _bottom_hole(ellipsoid):
    """The ellipsoid's cloud without its bottom (z < -0.3: a turntable scan's unseen base) and
    an R2 on the ellipsoid with the bottom's vertices flattened onto z = -0.3, as the hole
    fill spans it; the hole's triangles are those with every corner below z = -0.28."""
    rng = np.random.default_rng(4)
    ref = icosphere_reference(642)
    on = ellipsoid.points(rng.normal(size=(1500, 3)))
    points = on[on[:, 2] > -0.3]
    r2 = ellipsoid.radial(ref.directions)
    r2[:, 2] = np.maximum(r2[:, 2], -0.3)
    holes = np.all(r2[ref.faces][..., 2] < -0.28, axis=1)
    return ref, points, r2, holes


def test_hole_interior_is_the_vertices_with_only_hole_triangles_around_them():
    ref = icosphere_reference(642)
    holes = np.all(ref.directions[ref.faces][..., 2] < -0.5, axis=1)
    inside = hole_interior(ref.faces, holes, ref.n_vertices)
    for v in range(ref.n_vertices):
        around = np.any(ref.faces == v, axis=1)
        assert inside[v] == bool(holes[around].all())
    rim = np.unique(ref.faces[holes])
    assert 0 < inside.sum() < len(rim)  # the rim's vertices touch the surface too
    assert not hole_interior(ref.faces, np.zeros(len(ref.faces), bool), ref.n_vertices).any()


def test_fine_mapping_leaves_a_filled_hole_where_the_fill_put_it(ellipsoid):
    """Without the hole's triangles the quadrics of the rim's points drag the flat bottom's
    vertices (a hole's width from every point) off it; with them each stays exactly, and
    the rest still moves onto the cloud."""
    ref, points, r2, holes = _bottom_hole(ellipsoid)
    inside = hole_interior(ref.faces, holes, ref.n_vertices)
    assert inside.sum() >= 10
    cfg = FineConfig(epochs=20, keep_better=False, max_rows_per_chunk=3000)
    free = fine_mapping(points, ref, r2, cfg, generator=torch.Generator().manual_seed(0))
    kept = fine_mapping(points, ref, r2, cfg, generator=torch.Generator().manual_seed(0),
                        skip_faces=holes)
    drag = np.linalg.norm(free.vertices[inside] - r2[inside], axis=1)
    assert drag.max() > 0.02  # 2 % of the ellipsoid's largest semi-axis
    assert np.array_equal(kept.vertices[inside], r2[inside])
    surface = ~np.isin(np.arange(ref.n_vertices), np.unique(ref.faces[holes]))
    assert np.abs(kept.vertices[surface] - r2[surface]).max() > 0
    with pytest.raises(InputError, match="skip_faces"):
        fine_mapping(points, ref, r2, cfg, skip_faces=holes[:-1])


def test_bad_inputs_raise(case):
    ref, points, r2, _, _ = case
    with pytest.raises(InputError, match="R2 must be finite"):
        fine_mapping(points, ref, r2[:-1])
    with pytest.raises(InputError, match="finite \\(N, 3\\)"):
        fine_mapping(points[:, :2], ref, r2)


@pytest.mark.slow
def test_generate_with_fine_keeps_isomorphism_and_does_not_lose_accuracy(ellipsoid):
    from img_core.api import generate
    from img_core.config import ImgConfig, scaled_epochs
    from img_core.geometry.metrics import is_isomorphic

    rng = np.random.default_rng(3)
    d = rng.normal(size=(700, 3))
    points = 40.0 * ellipsoid.points(d) + 5.0
    ref = icosphere_reference(642)
    cfg = scaled_epochs(ImgConfig(), 0.15)
    cfg = replace(cfg, fine=FineConfig())
    gen = generate(points, ref, ("global", "coarse", "fine"), cfg, seed=0, device="cpu")
    tv, tf = geodesic_icosphere(24)
    tv = 40.0 * tv * ellipsoid.axes + 5.0
    coarse, fine = gen.stage("coarse").vertices, gen.stage("fine").vertices
    assert fine.shape == coarse.shape
    assert is_isomorphic(gen.faces, ref.faces, len(fine), ref.n_vertices)
    pm_coarse = pm_distance(coarse, ref.faces, tv, tf).value
    pm_fine = pm_distance(fine, ref.faces, tv, tf).value
    assert pm_fine <= 1.02 * pm_coarse
    assert self_intersections(fine, ref.faces) <= self_intersections(coarse, ref.faces)


def test_sparse_noise_is_projected_onto_wider_quadrics(case, move_points):
    """40 % of the points moved by up to a third of a point spacing (the noise reads 0.13
    spacings, under ``final_max_noise``), the isolated test off, no training: the final
    projection alone. The narrow quadrics follow the moved points; with the
    sparse-noise test (the default) most vertices take wider ones and R3 ends closer to the
    ellipsoid, while on the clean cloud the test changes nothing."""
    ref, points, r2, tv, tf = case
    noisy, _ = move_points(points, np.random.default_rng(7), 0.4, 0.02)
    cfg = FineConfig(epochs=0, isolated_share=1.0, max_rows_per_chunk=3000)
    off = replace(cfg, final_scale_gate=0.0)
    narrow = fine_mapping(noisy, ref, r2, off)
    wide = fine_mapping(noisy, ref, r2, cfg)
    pm = {k: pm_distance(r.vertices, ref.faces, tv, tf).value
          for k, r in (("narrow", narrow), ("wide", wide))}
    assert not narrow.kept_r2 and not wide.kept_r2
    assert pm["wide"] < 0.9 * pm["narrow"]  # 0.0052 against 0.0061
    # keep_better's cloud distance on sparse noise measures the vertices against the quadrics
    # each needs, and so it ranks the two meshes as the truth does.
    assert wide.wider > 0 and narrow.wider == 0
    assert cloud_distance(noisy, wide.vertices, ref.faces, cfg, sparse=True) < cloud_distance(
        noisy, narrow.vertices, ref.faces, cfg, sparse=True)
    clean = fine_mapping(points, ref, r2, cfg)
    assert np.array_equal(clean.vertices, fine_mapping(points, ref, r2, off).vertices)
    for bad in ({"final_scale_gate": -1.0}, {"final_scale_margin": 0.0},
                {"final_scales": ((5, 1.5),)}):
        with pytest.raises(InputError, match=next(iter(bad))):
            FineConfig(**bad)
