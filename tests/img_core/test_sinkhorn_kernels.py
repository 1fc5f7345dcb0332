"""The compiled CPU kernels of the sparse match against the torch code they replace."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from img_core.errors import InputError
from img_core.transport import kernels
from img_core.transport import multiscale as ms
from img_core.transport import sinkhorn as sk
from img_core.transport.assignment import sparse_assign

COMPILED = sk.SinkhornConfig()
TORCH = dataclasses.replace(COMPILED, kernels="torch")


def _surface(n: int, seed: int, squash=(1.3, 1.0, 0.8)) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen)
    return (p / p.norm(dim=1, keepdim=True) * torch.tensor(squash)).float()


def _problem(n: int = 900, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, ms.Edges]:
    """Two normalised surfaces and the support the multiscale solve would search."""
    x = _surface(n, seed) * 0.6
    gen = torch.Generator().manual_seed(seed + 1)  # a jittered, shuffled copy of x
    y = (x + 0.01 * torch.randn(n, 3, generator=gen))[torch.randperm(n, generator=gen)]
    rows = ms.knn(y, [x, x], [12, 2])
    cols = ms.knn(x, [y], [12])
    return x, y, ms.sparse_support(x, y, rows, cols, COMPILED)


@pytest.mark.parametrize("k", [1, 5, 12])
def test_grid_neighbours_are_the_exact_nearest(k: int) -> None:
    rng = np.random.default_rng(k)
    points = _surface(1500, k).numpy()
    # Queries on, near, far outside and exactly at the points.
    queries = np.concatenate([
        points[:200] + rng.normal(scale=0.02, size=(200, 3)),
        rng.uniform(-3, 3, size=(100, 3)),
        points[200:250],
    ]).astype(np.float32)
    found = kernels.knn(points, *kernels.grid(points), queries, k)
    assert found.shape == (len(queries), k)
    dist, _ = cKDTree(points).query(queries, k=k)
    got = np.linalg.norm(points[found] - queries[:, None], axis=2)
    np.testing.assert_allclose(got, np.asarray(dist).reshape(len(queries), k), atol=1e-6)
    assert (np.diff(got, axis=1) >= -1e-7).all()  # nearest first
    assert (found[-50:, 0] == np.arange(200, 250)).all()


def test_grid_neighbours_of_a_tiny_or_flat_set() -> None:
    flat = np.zeros((7, 3), np.float32)
    flat[:, 0] = np.arange(7)
    queries = np.array([[2.2, 0.0, 0.0], [100.0, 5.0, -5.0]], np.float32)
    found = kernels.knn(flat, *kernels.grid(flat), queries, 12)  # k > points: all of them
    assert found.shape == (2, 7)
    assert list(found[0, :3]) == [2, 3, 1]
    assert found[1, 0] == 6
    assert sorted(found[0]) == list(range(7))


def test_support_is_the_torch_support() -> None:
    x, y, _ = _problem()
    rows = ms.knn(y, [x, x], [12, 2])
    cols = ms.knn(x, [y], [12])
    compiled = ms.sparse_support(x, y, rows, cols, COMPILED)
    reference = ms.sparse_support(x, y, rows, cols, TORCH)
    for field in dataclasses.fields(reference):
        name = field.name
        assert torch.equal(getattr(compiled, name), getattr(reference, name)), name


@pytest.mark.parametrize("omega", [1.0, 1.8])
def test_sparse_solve_matches_the_torch_solve(omega: float) -> None:
    x, y, edges = _problem()
    n, m = len(x), len(y)
    a, b, g = torch.ones(n), torch.full((m,), n / m), torch.zeros(m)
    epsilons = ms.schedule(0.02, 1e-3, 0.5)
    config = dataclasses.replace(COMPILED, over_relaxation=omega, iterations=400)
    f1, g1, it1 = ms.sparse_solve(edges, a, b, g, epsilons, config)
    f2, g2, it2 = ms.sparse_solve(edges, a, b, g, epsilons, dataclasses.replace(config,
                                                                                  kernels="torch"))
    assert it1 == it2 < 400 + 2 * len(epsilons)  # stopped by the tolerance
    np.testing.assert_allclose(f1.numpy(), f2.numpy(), atol=1e-6)
    np.testing.assert_allclose(g1.numpy(), g2.numpy(), atol=1e-6)
    # Solved: the sources' plan rows sum to their masses.
    rows = torch.zeros(n).index_add_(0, edges.row, ((f1[edges.row] + g1[edges.col]
                                                     - edges.cost) / 1e-3).exp())
    assert float((rows - 1).abs().mean()) < 1.5 * config.tolerance


def test_compiled_exponential_is_within_two_ulp_and_clamped() -> None:
    z = np.concatenate([np.linspace(-80, 60, 400_001), [-1e4, -87.5, -80.0, 0.0, 60.0, 1e4],
                        np.random.default_rng(0).normal(0, 10, 10_000)]).astype(np.float32)
    exact = np.exp(np.clip(z.astype(np.float64), -80, 60))
    out = z.copy()
    kernels._exp_clamped(out, np.empty(len(z), np.int32))
    ulp = np.abs(out.astype(np.float64) - exact) / exact / 2.0**-24
    assert ulp.max() <= 2.0
    assert np.all(np.isfinite(out)) and out.min() > 0


def test_compiled_logarithm_and_over_relaxation() -> None:
    rng = np.random.default_rng(1)
    x = np.concatenate([np.exp(rng.uniform(-87, 88, 100_000)), [1.0, 0.5, 2.0, 1.5e-38,
                                                               3.4e38]]).astype(np.float32)
    out = np.empty_like(x)
    kernels._log_into(x, out, np.empty(len(x), np.int32))
    exact = np.log(x.astype(np.float64))
    assert np.abs(out - exact).max() <= 2.0 * 2.0**-24 * np.maximum(np.abs(exact), 1.0).max()
    assert out[-5] == 0.0
    # new^1.8 old^-0.8 where the mass is positive; zero, subnormal, infinite and NaN scalings
    # and results beyond the exponential's range as powf gives them.
    new = np.exp(rng.normal(0, 3, 3000)).astype(np.float32)
    old = np.exp(rng.normal(0, 3, 3000)).astype(np.float32)
    new[:5] = [0.0, 1e-40, np.inf, np.nan, 1e30]
    mass = np.ones(3000, np.float32)
    mass[7] = 0.0
    got = new.copy()
    kernels._relaxed(got, old, mass, np.float32(1.8))
    with np.errstate(all="ignore"):
        want = np.where(mass > 0, new.astype(np.float64) ** 1.8 * old.astype(np.float64) ** -0.8,
                        0.0)
    assert got[0] == 0.0 and got[2] == np.inf and np.isnan(got[3]) and got[4] == np.inf
    assert got[7] == 0.0
    np.testing.assert_allclose(got[8:], want[8:], rtol=1e-5)


@pytest.mark.parametrize("cells", [(40, 55), (290, 310)])
def test_dense_coarse_solve_matches_the_torch_solve(cells: tuple[int, int]) -> None:
    """The multiscale solve's problem between cell centroids, both ways: the same iterations,
    potentials and plan barycentres up to float32 rounding."""
    gen = torch.Generator().manual_seed(cells[0])
    xc, yc = _surface(cells[0], 5) * 0.7, _surface(cells[1], 6) * 0.75 + 0.05
    ax = torch.randint(1, 12, (cells[0],), generator=gen).float()
    by = torch.randint(1, 12, (cells[1],), generator=gen).float()
    by = by * ax.sum() / by.sum()
    epsilons = ms.schedule(COMPILED.epsilon_start, COMPILED.coarse_epsilon, COMPILED.scaling)
    g1, it1, to1, from1 = ms.coarse_solve(xc, yc, ax, by, epsilons, COMPILED)
    g2, it2, to2, from2 = ms.coarse_solve(xc, yc, ax, by, epsilons, TORCH)
    assert it1 == it2
    np.testing.assert_allclose(g1.numpy(), g2.numpy(), atol=1e-6)
    np.testing.assert_allclose(to1.numpy(), to2.numpy(), atol=2e-6)
    np.testing.assert_allclose(from1.numpy(), from2.numpy(), atol=2e-6)
    # Barycentres are convex combinations of the other set's points.
    assert bool((to1 >= yc.amin(0) - 1e-6).all() and (to1 <= yc.amax(0) + 1e-6).all())
    assert bool((from1 >= xc.amin(0) - 1e-6).all() and (from1 <= xc.amax(0) + 1e-6).all())


def test_compiled_cells_are_the_torch_cells() -> None:
    x = _surface(2500, 7) * 0.9
    for cell in (0.15, 0.05):
        config = dataclasses.replace(COMPILED, coarse_cell=cell)
        compiled = ms.cell_centroids(x, config)
        reference = ms.cell_centroids(x, dataclasses.replace(config, kernels="torch"))
        assert torch.equal(compiled[2], reference[2]) and torch.equal(compiled[1], reference[1])
        np.testing.assert_allclose(compiled[0].numpy(), reference[0].numpy(), atol=1e-6)


def test_threaded_kernels_give_the_serial_results_bit_for_bit() -> None:
    """The parallel loops split independent rows and queries, so the thread count changes no
    value: the same neighbours and the same potentials, hence the same match and mesh."""
    x, y, edges = _problem()
    pts, queries = y.numpy(), x.numpy()
    n, m = len(x), len(y)
    args = (edges, torch.ones(n), torch.full((m,), n / m), torch.zeros(m),
            ms.schedule(0.02, 1e-3, 0.5), COMPILED)
    results, before = [], torch.get_num_threads()
    try:
        for threads in (1, 2):  # the wrappers run the kernels on torch's thread count
            torch.set_num_threads(threads)
            kernels.use_threads(threads)
            results.append((kernels.knn(pts, *kernels.grid(pts), queries, 12),
                            *ms.sparse_solve(*args)[:2]))
    finally:
        torch.set_num_threads(before)
        kernels.use_threads(before)
    (nn1, f1, g1), (nn2, f2, g2) = results
    assert np.array_equal(nn1, nn2)
    assert torch.equal(f1, f2) and torch.equal(g1, g2)


def test_assignment_is_the_torch_assignment() -> None:
    x, y, edges = _problem()
    n, m = len(x), len(y)
    f, g, _ = ms.sparse_solve(edges, torch.ones(n), torch.full((m,), n / m), torch.zeros(m),
                               ms.schedule(0.02, 1e-3, 0.5), TORCH)
    compiled = sparse_assign(edges, x, y, f, g, COMPILED)
    reference = sparse_assign(edges, x, y, f, g, TORCH)
    assert torch.equal(compiled, reference)
    assert torch.equal(torch.sort(compiled).values, torch.arange(n))
    # Potentials that make every source want target 0 leave most without a free candidate on
    # the support: they must fall back to their best free target over all of them.
    skew = g.clone()
    skew[0] += 50.0
    skew[edges.col[edges.row == 0]] += 10.0
    compiled = sparse_assign(edges, x, y, f, skew, COMPILED)
    assert torch.equal(compiled, sparse_assign(edges, x, y, f, skew, TORCH))
    assert torch.equal(torch.sort(compiled).values, torch.arange(n))
    many_to_one = sparse_assign(edges, x, y, f, g, dataclasses.replace(COMPILED,
                                                                            one_to_one=False))
    assert torch.equal(many_to_one, sparse_assign(
        edges, x, y, f, g, dataclasses.replace(TORCH, one_to_one=False)))


def test_match_is_the_same_with_either_kernels() -> None:
    x = _surface(1500, 3)
    y = _surface(1500, 4) * 1.1 + 0.05
    compiled = dataclasses.replace(COMPILED, dense_limit=1000)  # the multiscale path
    reference = dataclasses.replace(compiled, kernels="torch")
    cold = sk.match(x, y, compiled)
    cold_ref = sk.match(x, y, reference)
    assert torch.equal(cold.index, cold_ref.index)
    # Warm, reusing the support repriced at moved sources.
    warm = sk.match(x * 1.01, y, compiled, cold.state)
    assert warm.state.reused == 1
    assert torch.equal(warm.index, sk.match(x * 1.01, y, reference, cold_ref.state).index)
    # More sources than targets: the plain row argmax.
    assert torch.equal(sk.match(x, y[:1400], compiled).index,
                       sk.match(x, y[:1400], reference).index)


def test_unknown_kernels_are_refused() -> None:
    with pytest.raises(InputError, match="kernels"):
        sk.match(_surface(10, 0), _surface(10, 1), sk.SinkhornConfig(kernels="numba"))
