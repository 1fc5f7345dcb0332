"""Batched MLPs behave exactly like separate networks."""

from __future__ import annotations

import torch

from img_core.training.mlp import BatchedMLP, FixedTargets, pad_sets, per_model_loss, train_fixed


def test_batched_forward_matches_separate_modules() -> None:
    gen = torch.Generator().manual_seed(3)
    model = BatchedMLP(4, widths=(3, 16, 32, 3), generator=gen)
    x = torch.randn(4, 10, 3, generator=gen)
    out = model(x)
    for i in range(4):
        torch.testing.assert_close(out[i], model.extract(i)(x[i]), rtol=1e-5, atol=1e-6)


def test_batched_training_equals_separate_training() -> None:
    gen = torch.Generator().manual_seed(0)
    widths = (3, 16, 16, 3)
    model = BatchedMLP(3, widths=widths, generator=gen)
    sets_in = [torch.randn(n, 3, generator=gen) for n in (5, 9, 7)]
    sets_out = [s * 0.5 + 0.1 for s in sets_in]
    inputs, mask = pad_sets(sets_in)
    targets, _ = pad_sets(sets_out)
    weights = mask / mask.sum(1, keepdim=True)
    separate = [model.extract(i) for i in range(3)]
    train_fixed(model, FixedTargets(inputs, targets, weights), epochs=20, lr=1e-2)
    for i, net in enumerate(separate):
        opt = torch.optim.Adam(net.parameters(), lr=1e-2)
        for _ in range(20):
            opt.zero_grad()
            torch.linalg.vector_norm(net(sets_in[i]) - sets_out[i], dim=1).mean().backward()
            opt.step()
        n = sets_in[i].shape[0]
        torch.testing.assert_close(model(inputs)[i, :n], net(sets_in[i]), rtol=1e-4, atol=1e-5)


def test_padding_does_not_leak_into_loss() -> None:
    model = BatchedMLP(2, widths=(3, 8, 3), generator=torch.Generator().manual_seed(1))
    a = torch.randn(2, 4, 3)
    inputs, mask = pad_sets([a[0], a[1, :2]], fill=1e3)
    data = FixedTargets(inputs, torch.zeros_like(inputs), mask / mask.sum(1, keepdim=True))
    loss = per_model_loss(model(inputs), data)
    expected = torch.linalg.vector_norm(model.extract(1)(a[1, :2]), dim=-1).mean()
    torch.testing.assert_close(loss[1], expected)


def test_reset_only_selected_models() -> None:
    model = BatchedMLP(3, widths=(3, 8, 3), generator=torch.Generator().manual_seed(1))
    before = [w.detach().clone() for w in model.weights]
    model.reset(torch.tensor([False, True, False]), generator=torch.Generator().manual_seed(9))
    for b, w in zip(before, model.weights):
        torch.testing.assert_close(b[0], w[0])
        torch.testing.assert_close(b[2], w[2])
        assert not torch.equal(b[1], w[1])


def _fit(hidden_dtype: torch.dtype | None) -> tuple[BatchedMLP, FixedTargets]:
    gen = torch.Generator().manual_seed(5)
    model = BatchedMLP(2, widths=(3, 64, 64, 3), generator=gen, hidden_dtype=hidden_dtype)
    x = torch.rand(2, 300, 3, generator=gen) * 2 - 1
    data = FixedTargets(x, torch.sin(2 * x) * 0.5, torch.full((2, 300), 1 / 300))
    return model, data


def test_bfloat16_hidden_layers_round_in_training_only() -> None:
    low, _ = _fit(torch.bfloat16)
    exact, data = _fit(None)
    train_out = low(data.inputs)
    assert train_out.dtype == torch.float32
    ref = exact(data.inputs).detach()
    err = (train_out.detach() - ref).abs().max() / ref.abs().max()
    assert 0 < err < 0.03  # bfloat16 rounding shows, and stays small
    with torch.no_grad():  # evaluations are exact float32
        torch.testing.assert_close(low(data.inputs), ref, rtol=0, atol=0)


def test_bfloat16_hidden_layers_train_as_well_as_float32() -> None:
    losses = {}
    for name, dtype in (("bf16", torch.bfloat16), ("fp32", None)):
        model, data = _fit(dtype)
        start = per_model_loss(model(data.inputs), data).detach()
        losses[name] = train_fixed(model, data, epochs=300, lr=3e-3)
        assert (losses[name] < 0.1 * start).all()
    assert (losses["bf16"] < 1.5 * losses["fp32"] + 2e-3).all()


def test_padded_output_layer_has_the_narrow_layers_values_and_gradients() -> None:
    from img_core.training.mlp import _narrow_layer

    gen = torch.Generator().manual_seed(5)
    x = torch.randn(2, 50, 64, generator=gen)
    w = torch.randn(2, 64, 3, generator=gen, requires_grad=True)
    b = torch.randn(2, 1, 3, generator=gen, requires_grad=True)
    padded = _narrow_layer(x, w, b)
    assert padded.shape == (2, 50, 3)
    g_w, g_b = torch.autograd.grad(padded.square().sum(), (w, b))
    plain = torch.baddbmm(b, x, w)
    p_w, p_b = torch.autograd.grad(plain.square().sum(), (w, b))
    torch.testing.assert_close(padded, plain, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(g_w, p_w, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(g_b, p_b, rtol=1e-5, atol=1e-4)
