"""Sinkhorn correspondences against the exact assignment (scipy) and closed-form cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from img_core.errors import InputError
from img_core.transport.sinkhorn import (
    Match,
    SinkhornConfig,
    SinkhornState,
    match,
    match_batched,
    plan_cost,
)


def _sphere(n: int, gen: torch.Generator) -> torch.Tensor:
    p = torch.randn(n, 3, generator=gen)
    return p / p.norm(dim=1, keepdim=True)


def _exact_cost(x: torch.Tensor, y: torch.Tensor) -> float:
    d = cdist(x.double().numpy(), y.double().numpy())
    rows, cols = linear_sum_assignment(d)
    return float(d[rows, cols].mean())


def _is_permutation(index: torch.Tensor, n: int) -> bool:
    return index.shape == (n,) and torch.equal(torch.sort(index).values, torch.arange(n))


@pytest.mark.parametrize("n", [20, 150, 600])
def test_cost_close_to_exact_assignment_surface(n: int) -> None:
    gen = torch.Generator().manual_seed(n)
    x = _sphere(n, gen)
    y = _sphere(n, gen) * torch.tensor([1.4, 1.0, 0.7]) + torch.tensor([0.1, 0.0, -0.2])
    result = match(x, y)
    assert isinstance(result, Match)
    assert _is_permutation(result.index, n)
    assert result.cost == pytest.approx(float((x - y[result.index]).norm(dim=1).mean()))
    assert result.cost <= 1.05 * _exact_cost(x, y)


def test_large_problem_uses_multiscale_and_stays_close() -> None:
    gen = torch.Generator().manual_seed(7)
    x = _sphere(1500, gen)
    y = _sphere(1500, gen) * torch.tensor([1.3, 1.0, 0.8])
    config = SinkhornConfig(dense_limit=1000)  # force the coarse + sparse path
    result = match(x, y, config)
    assert _is_permutation(result.index, 1500)
    assert result.cost <= 1.05 * _exact_cost(x, y)


def test_volume_clouds_within_squared_cost_gap() -> None:
    # Squared-distance transport is not Euclidean-optimal: allow a wider margin in volumes.
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(100, 3, generator=gen)
    y = torch.randn(100, 3, generator=gen) * torch.tensor([1.3, 1.0, 0.8]) + 0.2
    assert match(x, y).cost <= 1.08 * _exact_cost(x, y)


@pytest.mark.parametrize("dense_limit", [10**9, 100])
def test_identical_sets_map_to_identity(dense_limit: int) -> None:
    x = _sphere(800, torch.Generator().manual_seed(1))
    result = match(x, x.clone(), SinkhornConfig(dense_limit=dense_limit))
    assert torch.equal(result.index, torch.arange(800))
    assert result.cost == 0.0


@pytest.mark.parametrize("dense_limit", [10**9, 100])
def test_permuted_copy_recovers_permutation(dense_limit: int) -> None:
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(700, 3, generator=gen) * torch.tensor([2.0, 1.0, 0.5])
    perm = torch.randperm(700, generator=gen)
    result = match(x, x[perm], SinkhornConfig(dense_limit=dense_limit))
    assert torch.equal(perm[result.index], torch.arange(700))


def test_fewer_sources_than_targets_is_injective() -> None:
    gen = torch.Generator().manual_seed(4)
    x = _sphere(90, gen)
    y = _sphere(130, gen)
    result = match(x, y)
    assert len(set(result.index.tolist())) == 90
    assert int(result.index.max()) < 130


def test_more_sources_than_targets_uses_row_argmax() -> None:
    gen = torch.Generator().manual_seed(5)
    x = _sphere(120, gen)
    y = _sphere(60, gen)
    result = match(x, y)
    assert result.index.shape == (120,)
    assert int(result.index.max()) < 60
    assert len(set(result.index.tolist())) > 40  # spread over the targets, not collapsed


def test_float64_input_and_autograd_input_are_accepted() -> None:
    gen = torch.Generator().manual_seed(6)
    x = _sphere(50, gen).double().requires_grad_()
    y = _sphere(50, gen).double()
    result = match(x, y)
    assert result.index.dtype == torch.int64
    assert result.state.g.dtype == torch.float32


def test_batched_equals_per_problem() -> None:
    gen = torch.Generator().manual_seed(8)
    sizes = [(10, 14), (37, 37), (150, 160), (64, 50)]
    xs = [torch.randn(n, 3, generator=gen) for n, _ in sizes]
    ys = [torch.randn(m, 3, generator=gen) * 1.2 + 0.3 for _, m in sizes]
    # tolerance 0: every problem runs the same iterations, so batching changes nothing.
    config = SinkhornConfig(tolerance=0.0)
    batched = match_batched(xs, ys, config)
    single = [match(x, y, config).index for x, y in zip(xs, ys)]
    assert len(batched) == len(sizes)
    for b, s, (n, _) in zip(batched, single, sizes):
        assert b.shape == (n,)
        assert torch.equal(b, s)


def test_batched_empty_list() -> None:
    assert match_batched([], []) == []


def test_warm_start_same_result_in_fewer_iterations() -> None:
    gen = torch.Generator().manual_seed(9)
    y = _sphere(2000, gen) * torch.tensor([1.2, 1.0, 0.8])
    x = _sphere(2000, gen)
    first = match(x, y)
    moved = x + 0.002 * torch.randn(2000, 3, generator=gen)
    cold = match(moved, y)
    warm = match(moved, y, warm=first.state)
    assert isinstance(warm.state, SinkhornState)
    assert warm.state.iterations < cold.state.iterations
    agree = (warm.index == cold.index).float().mean()
    assert agree > 0.9
    assert warm.cost == pytest.approx(cold.cost, rel=0.02)


def test_warm_start_with_other_target_count_is_ignored() -> None:
    gen = torch.Generator().manual_seed(10)
    x, y = _sphere(40, gen), _sphere(40, gen)
    state = match(x, y).state
    other = _sphere(45, gen)
    assert torch.equal(match(x, other, warm=state).index, match(x, other).index)


def _finite_state(state: SinkhornState) -> bool:
    return bool(torch.isfinite(state.f).all() and torch.isfinite(state.g).all())


def test_warm_start_that_overflows_is_solved_again_cold() -> None:
    """A warm potential that does not fit the new support (here: noise of 50 x epsilon^-1 in
    the exponents) overflows float32 at the final epsilon; the solve must still return finite
    potentials and a near-optimal one-to-one match, or every later warm start inherits NaN."""
    gen = torch.Generator().manual_seed(12)
    y = _sphere(1200, gen) * torch.tensor([1.3, 1.0, 0.8])
    x = _sphere(1200, gen)
    config = SinkhornConfig(dense_limit=1000)
    cold = match(x, y, config)
    noisy = dataclasses.replace(
        cold.state, g=cold.state.g + 0.05 * torch.randn(1200, generator=gen),
        reused=config.support_reuse)  # no reuse left: the support is rebuilt, g0 kept
    warm = match(x, y, config, noisy)
    assert _finite_state(warm.state)
    assert _is_permutation(warm.index, 1200)
    assert warm.cost <= 1.05 * _exact_cost(x, y)


def test_non_finite_warm_start_is_ignored() -> None:
    gen = torch.Generator().manual_seed(13)
    y = _sphere(1200, gen) * torch.tensor([1.3, 1.0, 0.8])
    x = _sphere(1200, gen)
    config = SinkhornConfig(dense_limit=1000)
    cold = match(x, y, config)
    broken = dataclasses.replace(cold.state, g=torch.full((1200,), float("nan")))
    again = match(x, y, config, broken)
    assert _finite_state(again.state)
    assert torch.equal(again.index, cold.index)


def test_scale_invariance_with_normalisation() -> None:
    gen = torch.Generator().manual_seed(11)
    x, y = _sphere(200, gen), _sphere(200, gen) * 1.3
    a = match(x, y).index
    b = match(x * 250.0 + 40.0, y * 250.0 + 40.0).index
    assert (a == b).float().mean() > 0.97


@pytest.mark.parametrize(
    ("x", "message"),
    [
        (torch.zeros(5, 2), r"x must have shape \(N, 3\)"),
        (torch.zeros(0, 3), "x is empty"),
        (torch.tensor([[0.0, 0.0, float("nan")]] * 4), "x contains NaN"),
        (torch.zeros(4, 3, dtype=torch.int64), "x must be floating point"),
        (np.zeros((4, 3)), "x must be a torch.Tensor"),
    ],
)
def test_invalid_points_raise(x: object, message: str) -> None:
    with pytest.raises(InputError, match=message):
        match(x, torch.zeros(4, 3))  # type: ignore[arg-type]


def test_invalid_batched_inputs_raise() -> None:
    with pytest.raises(InputError, match="2 source sets but 1 target sets"):
        match_batched([torch.zeros(3, 3)] * 2, [torch.zeros(3, 3)])
    with pytest.raises(InputError, match=r"ys\[1\] contains NaN"):
        match_batched([torch.zeros(3, 3)] * 2, [torch.zeros(3, 3), torch.full((3, 3), np.inf)])


def test_invalid_config_raises() -> None:
    x = torch.zeros(4, 3)
    with pytest.raises(InputError, match="scaling must be in"):
        match(x, x, SinkhornConfig(scaling=1.5))
    with pytest.raises(InputError, match="epsilon"):
        match(x, x, dataclasses.replace(SinkhornConfig(), epsilon=0.0))


@pytest.mark.parametrize("dense_limit", [10**9, 1000])
def test_plan_cost_close_to_exact(dense_limit: int) -> None:
    gen = torch.Generator().manual_seed(12)
    x = _sphere(400, gen)
    y = _sphere(400, gen) * torch.tensor([1.3, 1.0, 0.8])
    config = SinkhornConfig(dense_limit=dense_limit)
    result = match(x, y, config)
    assert (result.state.support is None) == (dense_limit > 400 * 400)
    cost = plan_cost(x, y, result.state, config)
    exact = _exact_cost(x, y)
    assert 0.98 * exact <= cost <= 1.1 * exact


def test_support_reuse_follows_a_moving_source_and_is_rebuilt_on_schedule() -> None:
    """A source set drifting towards its target, solved warm step after step (as in global
    mapping): reused supports keep the match one-to-one and near the exact assignment, and the
    support is rebuilt after ``support_reuse`` reuses."""
    gen = torch.Generator().manual_seed(11)
    y = _sphere(1200, gen) * torch.tensor([1.3, 1.0, 0.8])
    start = _sphere(1200, gen)
    config = SinkhornConfig(dense_limit=1000, support_reuse=2)
    warm, reused, result = None, [], None
    for t in np.linspace(0.0, 0.6, 7):
        x = start * (1 + t * (torch.tensor([1.3, 1.0, 0.8]) - 1))  # grows towards y
        result = match(x, y, config, warm)
        warm = result.state
        reused.append(warm.reused)
        assert _is_permutation(result.index, 1200)
    assert reused == [0, 1, 2, 0, 1, 2, 0]
    assert result.cost <= 1.10 * _exact_cost(x, y)  # warm chains drift a little (docstring)
    with pytest.raises(InputError, match="support_reuse"):
        match(x, y, SinkhornConfig(support_reuse=-1))
