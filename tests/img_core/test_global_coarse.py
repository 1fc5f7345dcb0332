"""Global and coarse mapping on small inputs: ellipsoid start, determinism, accuracy, errors."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from img_core.errors import InputError
from img_core.geometry.mesh_ops import vertex_normals
from img_core.geometry.metrics import point_to_mesh
from img_core.reference import icosphere_reference
from img_core.steps.coarse_map import CoarseConfig, coarse_mapping, split_cloud
from img_core.steps.global_map import (
    GlobalConfig,
    _fit_ellipsoid,
    _map_vertices,
    global_mapping,
    normal_agreement,
    principal_ellipsoid,
    random_rotation,
)
from img_core.training.mlp import BatchedMLP
from img_core.transport.sinkhorn import SinkhornConfig, match

AXES = np.array([0.9, 0.6, 0.45])
CPU = torch.device("cpu")


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _bumpy(n: int, seed: int, bump: float = 0.12) -> np.ndarray:
    """``n`` points on an ellipsoid with smooth bumps, inside the unit sphere."""
    d = np.random.default_rng(seed).normal(size=(n, 3))
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    r = 1 + bump * np.sin(3 * u[:, 0]) * np.cos(3 * u[:, 1])
    return u * AXES * r[:, None] / (1 + bump)


def _ellipsoid_level(x: np.ndarray, centre: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """|R^T (x - c) / a|: 1 on the ellipsoid of semi-axes AXES rotated by ``rot``."""
    return np.linalg.norm((x - centre) @ rot / AXES, axis=1)


def test_principal_ellipsoid_recovers_a_rotated_ellipsoid():
    rot, centre = _rotation(1), np.array([0.05, -0.1, 0.02])
    d = np.random.default_rng(0).normal(size=(4000, 3))
    points = (d / np.linalg.norm(d, axis=1, keepdims=True) * AXES) @ rot.T + centre
    dirs = np.random.default_rng(1).normal(size=(300, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    level = _ellipsoid_level(principal_ellipsoid(points, dirs), centre, rot)
    assert np.abs(level - 1).max() < 0.06


def test_ellipsoid_start_gives_an_untwisted_map_near_the_ellipsoid():
    ref = icosphere_reference(642)
    points = _bumpy(800, 2) @ _rotation(3).T
    cfg = GlobalConfig()
    model = BatchedMLP(1, generator=torch.Generator().manual_seed(0))
    before = _map_vertices(model, cfg.beta * ref.vertices, CPU)
    _fit_ellipsoid(model, points, cfg, CPU)
    after = _map_vertices(model, cfg.beta * ref.vertices, CPU)
    target = principal_ellipsoid(points, ref.vertices)
    assert np.linalg.norm(after - target, axis=1).mean() < 0.05
    assert np.linalg.norm(before - target, axis=1).mean() > 0.3  # the fit did the work
    assert normal_agreement(ref.vertices, after, ref.faces) > 0.9


@pytest.fixture(scope="module")
def small():
    ref = icosphere_reference(642)
    points = _bumpy(1200, 4)
    # 160 epochs: short runs end wherever the matching has led them. On the Intel CI machine
    # seed 7 ended at 0.58 x the ellipsoid start's distance after 80 epochs and 1.09 x after
    # 120; after 160, seeds 1, 2, 3 and 7 end at 0.12-0.18 x.
    cfg = GlobalConfig(epochs=160, check_epochs=20)
    runs = [
        global_mapping(points, ref, cfg, SinkhornConfig(), torch.Generator().manual_seed(7), CPU)
        for _ in range(2)
    ]
    return ref, points, runs


def test_global_mapping_fits_the_cloud_and_repeats_with_the_seed(small):
    ref, points, (a, b) = small
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert a.restarts == 0 and a.normal_agreement > 0.7
    assert a.vertices.shape == ref.vertices.shape
    assert len(a.losses) == 160 and a.loss < a.losses[0]
    # the kept state is the best of the steps on all samples, not of the early, lighter ones
    assert a.loss == min(a.losses[80:])
    start = point_to_mesh(points, principal_ellipsoid(points, ref.vertices), ref.faces).mean()
    fitted = point_to_mesh(points, a.vertices, ref.faces).mean()
    assert fitted < 0.5 * start and fitted < 0.015


def test_early_steps_match_fewer_samples_and_bad_shares_are_refused(small, monkeypatch):
    ref, points, _ = small
    import img_core.steps.global_map as gm

    sizes = []

    def spy(x, *args, **kwargs):
        sizes.append(x.shape[0])
        return match(x, *args, **kwargs)

    monkeypatch.setattr(gm, "match", spy)
    cfg = GlobalConfig(epochs=20, check_epochs=20, early_share=0.25, early_samples=0.4)
    out = global_mapping(points, ref, cfg, SinkhornConfig(), torch.Generator().manual_seed(0), CPU)
    assert sizes == [480] * 5 + [1200] * 15
    assert np.isfinite(out.vertices).all() and out.loss == min(out.losses[5:])
    sizes.clear()
    global_mapping(points, ref, replace(cfg, early_share=0.0), SinkhornConfig(),
                   torch.Generator().manual_seed(0), CPU)
    assert sizes == [1200] * 20
    for bad in ({"early_share": 1.0}, {"early_share": -0.1}, {"early_samples": 0.0},
                {"early_samples": 1.5}):
        with pytest.raises(InputError, match="early_"):
            GlobalConfig(**bad)


def test_random_rotations_are_proper_uniform_and_repeat_with_the_generator():
    draws = [random_rotation(torch.Generator().manual_seed(5)) for _ in range(2)]
    torch.testing.assert_close(draws[0], draws[1], rtol=0, atol=0)
    gen = torch.Generator().manual_seed(0)
    rots = torch.stack([random_rotation(gen) for _ in range(3000)]).double()
    eye = torch.eye(3, dtype=torch.float64).expand(3000, 3, 3)
    assert torch.allclose(rots @ rots.transpose(1, 2), eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(rots), torch.ones(3000, dtype=torch.float64), atol=1e-5)
    # uniform: the image of a fixed axis is spread evenly over the sphere
    z = rots[:, :, 2]
    assert z.mean(0).abs().max() < 0.05
    assert (z.pow(2).mean(0) - 1 / 3).abs().max() < 0.03


def test_fixed_samples_are_still_available(small):
    ref, points, _ = small
    cfg = GlobalConfig(epochs=20, check_epochs=20, rotate_samples=False)
    runs = [global_mapping(points, ref, cfg, SinkhornConfig(), torch.Generator().manual_seed(1),
                           CPU) for _ in range(2)]
    np.testing.assert_array_equal(runs[0].vertices, runs[1].vertices)
    rotated = global_mapping(points, ref, replace(cfg, rotate_samples=True), SinkhornConfig(),
                             torch.Generator().manual_seed(1), CPU)
    assert not np.allclose(rotated.vertices, runs[0].vertices)
    assert np.isfinite(runs[0].vertices).all() and len(runs[0].losses) == 20


def test_random_start_is_still_available_and_bad_init_is_refused(small):
    ref, points, _ = small
    cfg = GlobalConfig(epochs=5, check_epochs=5, init="random", max_restarts=0)
    out = global_mapping(points, ref, cfg, SinkhornConfig(), torch.Generator().manual_seed(0), CPU)
    assert np.isfinite(out.vertices).all()
    with pytest.raises(InputError, match="init"):
        global_mapping(points, ref, replace(cfg, init="sphere"), SinkhornConfig(),
                       torch.Generator(), CPU)


def test_split_cloud_gives_each_local_mesh_the_points_nearest_its_vertices(small):
    ref, points, (r1, _) = small
    nearest, clouds = split_cloud(points, r1.vertices, ref.coarse.members)
    covered = np.zeros(len(points), bool)
    for members, ids in zip(ref.coarse.members, clouds):
        expect = np.flatnonzero(np.isin(nearest, members))
        np.testing.assert_array_equal(ids, expect)
        covered[ids] = True
    assert covered.all()  # every vertex is in a local mesh, so every point is in a cloud


def test_coarse_mapping_brings_a_crude_r1_onto_the_cloud(small):
    ref, points, _ = small
    r1 = principal_ellipsoid(points, ref.vertices)  # misses the bumps
    cfg = CoarseConfig(epochs=30, refine_epochs=15)
    out = coarse_mapping(points, ref, r1, cfg, SinkhornConfig(), torch.Generator().manual_seed(0),
                         np.random.default_rng(0), CPU)
    before = point_to_mesh(points, r1, ref.faces).mean()
    after = point_to_mesh(points, out.vertices, ref.faces).mean()
    assert out.trained == len(ref.coarse)
    assert after < 0.6 * before


def test_closest_point_pairs_pull_across_the_surface_not_along_it(small):
    """The Sinkhorn-matched samples alone scatter R2 along the surface (a one-to-one match
    between two samplings of it is off by about a spacing); with half the loss on the points'
    closest-point pairs the vertices slide 3x less and R2 ends closer to the cloud (0.0039
    against 0.0047 here)."""
    ref, points, _ = small
    r1 = principal_ellipsoid(points, ref.vertices)
    normals = vertex_normals(r1, ref.faces)
    fits = {}
    for share in (0.0, 0.5):
        out = coarse_mapping(
            points, ref, r1, CoarseConfig(epochs=30, refine_epochs=15, closest_point_share=share),
            SinkhornConfig(), torch.Generator().manual_seed(0), np.random.default_rng(0), CPU)
        d = out.vertices - r1
        along = d - (d * normals).sum(axis=1, keepdims=True) * normals
        fits[share] = (np.linalg.norm(along, axis=1).mean(),
                       point_to_mesh(points, out.vertices, ref.faces).mean())
    assert fits[0.5][0] < 0.5 * fits[0.0][0]
    assert fits[0.5][1] < fits[0.0][1]
    with pytest.raises(InputError, match="closest_point_share"):
        CoarseConfig(closest_point_share=1.5)


def test_fused_second_pass_pulls_r2_off_the_cloud(small):
    """The paper's second pass retrains on the weight-fused outputs; those average the feet's
    outputs (on their points) with the samples' (scattered around them), so R2 ends farther
    from the cloud than after the first pass alone (the default): 0.0023 against 0.0008 here,
    seeds 0-2 alike."""
    ref, points, _ = small
    r1 = principal_ellipsoid(points, ref.vertices)
    runs = {}
    for refine in (0, 30):
        out = coarse_mapping(
            points, ref, r1, CoarseConfig(epochs=30, refine_epochs=refine), SinkhornConfig(),
            torch.Generator().manual_seed(0), np.random.default_rng(0), CPU)
        assert out.epochs == (30, refine)
        runs[refine] = point_to_mesh(points, out.vertices, ref.faces).mean()
    assert runs[0] < 0.6 * runs[30]
    with pytest.raises(InputError, match="refine_epochs"):
        CoarseConfig(refine_epochs=-1)


def test_sample_ratio_sets_the_lloyd_samples_per_local_cloud_point(small):
    """Each local mesh draws round(ratio x its local cloud's points) samples, at least
    min_points; the paper's one per point is ratio 1."""
    ref, points, (r1, _) = small
    _, clouds = split_cloud(points, r1.vertices, ref.coarse.members)
    sizes = np.array([len(c) for c in clouds])
    least = 8
    sizes = sizes[sizes >= least]  # smaller local clouds are not trained
    halved = np.maximum(least, np.round(0.5 * sizes)).sum()
    for ratio, expect in ((1.0, sizes.sum()), (0.5, halved)):
        cfg = CoarseConfig(epochs=1, sample_ratio=ratio, min_points=least, keep_better=False)
        out = coarse_mapping(points, ref, r1.vertices, cfg, SinkhornConfig(),
                             torch.Generator().manual_seed(0), np.random.default_rng(0), CPU)
        assert out.trained == len(sizes)
        assert out.samples == expect
    with pytest.raises(InputError, match="sample_ratio"):
        CoarseConfig(sample_ratio=0.0)


def test_coarse_mapping_keeps_an_r1_it_cannot_improve():
    """R1 exactly on the sampled ellipsoid: a few high-rate steps only shake it, so R1 comes
    back unchanged; without the check the shaken mesh is returned."""
    ref = icosphere_reference(642)
    d = np.random.default_rng(8).normal(size=(1500, 3))
    points = d / np.linalg.norm(d, axis=1, keepdims=True) * AXES
    u = ref.directions
    r1 = u / np.sqrt(((u / AXES) ** 2).sum(axis=1))[:, None]
    cfg = CoarseConfig(epochs=3, refine_epochs=0, lr=1e-2, lr_final=0.0)
    run = lambda c: coarse_mapping(  # noqa: E731
        points, ref, r1, c, SinkhornConfig(), torch.Generator().manual_seed(0),
        np.random.default_rng(0), CPU)
    kept = run(cfg)
    assert kept.kept_r1 and np.array_equal(kept.vertices, r1)
    shaken = run(replace(cfg, keep_better=False))
    assert not shaken.kept_r1
    assert point_to_mesh(points, shaken.vertices, ref.faces).mean() > point_to_mesh(
        points, r1, ref.faces).mean()


def test_coarse_mapping_trains_on_the_inliers_of_a_noisy_cloud():
    """60 % of the points moved by up to 0.12 (about 2.5 point spacings), R1 a little inside
    the surface: fitted to all points the local MLPs follow the moved ones; fitted to the points
    near R1 they end twice as close to the surface the cloud came from (0.0049 against 0.0103
    here). A clean cloud reads under max_noise and loses no points."""
    ref = icosphere_reference(642)
    truth = _bumpy(700, 6)
    rng = np.random.default_rng(7)
    moved = rng.choice(len(truth), 420, replace=False)
    points = truth.copy()
    points[moved] += rng.uniform(-0.12, 0.12, (len(moved), 3))
    u = ref.directions  # the bumpy surface along each reference direction, shrunk 3 %
    r1 = 0.97 * u * AXES * (1 + 0.12 * np.sin(3 * u[:, :1]) * np.cos(3 * u[:, 1:2])) / 1.12
    cfg = CoarseConfig(epochs=40)
    run = lambda c, p: coarse_mapping(  # noqa: E731
        p, ref, r1, c, SinkhornConfig(), torch.Generator().manual_seed(0),
        np.random.default_rng(0), CPU)
    inliers, every = run(cfg, points), run(replace(cfg, max_noise=np.inf), points)
    assert inliers.noise > cfg.max_noise and 0 < inliers.outliers < len(moved)
    assert every.outliers == 0 and every.noise == inliers.noise
    to_truth = {k: point_to_mesh(truth, r.vertices, ref.faces).mean()
                for k, r in (("inliers", inliers), ("every", every))}
    assert to_truth["inliers"] < 0.7 * to_truth["every"]
    assert to_truth["inliers"] < 0.5 * point_to_mesh(truth, r1, ref.faces).mean()
    clean = run(cfg, truth)
    assert clean.noise < cfg.max_noise and clean.outliers == 0
    with pytest.raises(InputError, match="outlier_factors"):
        CoarseConfig(outlier_factors=(2.0, 0.0))
