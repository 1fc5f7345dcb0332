"""Adam and its cosine learning-rate decay for every stage's training, without ``torch.optim``.

The first use of ``torch.optim`` in a process imports ``torch._dynamo`` (its optimisers and
schedulers are wrapped for the compiler), seconds of every ``img-capture`` run. :class:`Adam`
calls the same fused kernel that ``torch.optim.Adam(fused=True)`` calls, with the same state and
the same arguments, and :class:`CosineDecay` reproduces ``CosineAnnealingLR``'s recursive update
in the same float64 order, so a seed gives the same mesh bit for bit
(``tests/img_core/test_optim.py``). Where torch has no fused kernel (an old build, a device
without one) :func:`adam` returns ``torch.optim.Adam``, which the schedule drives the same way.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch


class Adam:
    """Adam (no weight decay, no amsgrad) by ``torch._fused_adam_``, one call per device/dtype.

    ``param_groups`` holds one group, ``{"params": [...], "lr": lr}``, as in ``torch.optim``, so
    that :class:`CosineDecay` drives either optimiser.
    """

    def __init__(self, params: Iterable[torch.Tensor], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        self.param_groups: list[dict[str, Any]] = [{"params": list(params), "lr": float(lr)}]
        self.betas = betas
        self.eps = eps
        self._state: dict[int, tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = {}

    def zero_grad(self, set_to_none: bool = True) -> None:
        """Drop every gradient (``set_to_none``) or zero it in place."""
        for p in self.param_groups[0]["params"]:
            if p.grad is None:
                continue
            if set_to_none:
                p.grad = None
            else:
                p.grad.zero_()

    @torch.no_grad()
    def step(self) -> None:
        """One Adam update of every parameter that has a gradient."""
        groups: dict[tuple[torch.device, torch.dtype], list[list[torch.Tensor]]] = {}
        for p in self.param_groups[0]["params"]:
            if p.grad is None:
                continue
            state = self._state.get(id(p))
            if state is None:  # lazily, as torch.optim: step count, first and second moments
                state = (torch.zeros((), dtype=torch.float32, device=p.device),
                         torch.zeros_like(p, memory_format=torch.preserve_format),
                         torch.zeros_like(p, memory_format=torch.preserve_format))
                self._state[id(p)] = state
            lists = groups.setdefault((p.device, p.dtype), [[], [], [], [], []])
            for out, t in zip(lists, (p, p.grad, state[1], state[2], state[0])):
                out.append(t)
        for params, grads, avgs, sqs, steps in groups.values():
            torch._foreach_add_(steps, 1)
            torch._fused_adam_(  # type: ignore[call-overload]
                params, grads, avgs, sqs, [], steps, amsgrad=False,
                lr=self.param_groups[0]["lr"], beta1=self.betas[0], beta2=self.betas[1],
                weight_decay=0.0, eps=self.eps, maximize=False, grad_scale=None, found_inf=None,
            )


class CosineDecay:
    """The learning rate of ``optimizer`` from its value down to ``lr_final`` over ``steps``
    calls of :meth:`step`, along half a cosine (``CosineAnnealingLR(T_max=steps)``'s update)."""

    def __init__(self, optimizer, steps: int, lr_final: float) -> None:
        self.optimizer = optimizer
        self.steps = max(int(steps), 1)
        self.lr_final = float(lr_final)
        self.done = 0

    def step(self) -> None:
        """Advance one step; after ``steps`` of them the rate stays at ``lr_final``."""
        self.done += 1
        e, t, low = self.done, self.steps, self.lr_final
        if e > t:
            return
        for group in self.optimizer.param_groups:  # torch's recursive form, in its order
            group["lr"] = ((1 + math.cos(math.pi * e / t))
                           / (1 + math.cos(math.pi * (e - 1) / t))
                           * (group["lr"] - low) + low)


def adam(params: Iterable[torch.Tensor], lr: float):
    """:class:`Adam` where torch has its fused kernel, else ``torch.optim.Adam``.

    The fused update is several times faster than torch's default multi-tensor one for many
    small MLPs; it is the same update.
    """
    params = list(params)
    if hasattr(torch, "_fused_adam_") and all(
            p.device.type in ("cpu", "cuda") and p.dtype in (torch.float32, torch.float64,
                                                            torch.float16, torch.bfloat16)
            for p in params):
        return Adam(params, lr)
    return torch.optim.Adam(params, lr=lr)
