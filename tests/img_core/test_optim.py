"""The stages' Adam and cosine decay: torch.optim's fused Adam and CosineAnnealingLR bit for bit,
without importing torch._dynamo."""

from __future__ import annotations

import subprocess
import sys

import torch

from img_core.training.mlp import BatchedMLP
from img_core.training.optim import Adam, CosineDecay, adam


def _train(make_opt, make_sched, steps: int = 30) -> tuple[list[torch.Tensor], list[float]]:
    gen = torch.Generator().manual_seed(3)
    model = BatchedMLP(2, widths=(3, 16, 8, 3), generator=gen)
    opt = make_opt(list(model.parameters()))
    sched = make_sched(opt)
    rates = []
    for k in range(steps):
        x = torch.randn(2, 40, 3, generator=gen)
        opt.zero_grad(set_to_none=True)
        torch.linalg.vector_norm(model(x) - 0.5 * x.flip(-1) - k * 0.01, dim=-1).mean().backward()
        opt.step()
        sched.step()
        rates.append(opt.param_groups[0]["lr"])
    return [p.detach().clone() for p in model.parameters()], rates


def test_adam_and_cosine_decay_match_torch_optim_bit_for_bit():
    ours, our_rates = _train(lambda p: Adam(p, 1e-2), lambda o: CosineDecay(o, 30, 1e-4))
    theirs, their_rates = _train(
        lambda p: torch.optim.Adam(p, lr=1e-2, fused=True),
        lambda o: torch.optim.lr_scheduler.CosineAnnealingLR(o, T_max=30, eta_min=1e-4))
    assert our_rates == their_rates
    assert our_rates[-1] == 1e-4
    for a, b in zip(ours, theirs):
        assert torch.equal(a, b)
    moved, _ = _train(lambda p: Adam(p, 1e-2), lambda o: CosineDecay(o, 30, 1e-4), steps=1)
    assert not all(torch.equal(a, b) for a, b in zip(moved, ours))


def test_the_decay_stays_at_its_final_rate_and_a_missing_gradient_is_skipped():
    w = torch.nn.Parameter(torch.ones(3))
    unused = torch.nn.Parameter(torch.ones(2))
    opt = adam([w, unused], 0.1)
    assert isinstance(opt, Adam)
    sched = CosineDecay(opt, 4, 0.01)
    for _ in range(6):
        opt.zero_grad()
        (w ** 2).sum().backward()
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] == 0.01
    assert torch.equal(unused.detach(), torch.ones(2))  # no gradient, no state, no update
    assert (w.detach() < 1).all()
    opt.zero_grad(set_to_none=False)
    assert torch.equal(w.grad, torch.zeros(3))
    opt.zero_grad()
    assert w.grad is None


def test_training_does_not_import_the_compiler():
    """torch.optim's first use imports torch._dynamo (about 2 s); the stages never do."""
    code = (
        "import sys, torch\n"
        "from img_core.training.mlp import BatchedMLP, FixedTargets, train_fixed\n"
        "m = BatchedMLP(2, widths=(3, 8, 3))\n"
        "x = torch.randn(2, 10, 3)\n"
        "train_fixed(m, FixedTargets(x, x, torch.full((2, 10), 0.1)), 3, 1e-3, lr_final=1e-4)\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
