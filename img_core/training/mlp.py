"""B independent MLPs evaluated and trained as one batched computation.

Every stage uses this module: global mapping with B = 1, coarse local mapping with B = 32, fine
local mapping with hundreds (in chunks). Weights are stacked as (B, in, out) tensors and applied
with ``torch.baddbmm``, so one forward/backward/Adam step serves all B networks. The networks stay
independent because the total loss is a sum of per-network terms and Adam is elementwise.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from img_core.training.optim import CosineDecay, adam

WIDTHS = (3, 128, 256, 512, 512, 3)
"""Layer widths of every iMG network (the paper's 3-128-256-512-512-3, ReLU between)."""

Progress = Callable[[str, int, int], None]


class BatchedMLP(nn.Module):
    """``n_models`` MLPs with identical widths: forward (B, N, in) -> (B, N, out).

    ``hidden_dtype`` (e.g. ``torch.bfloat16``) runs the hidden layers' matmuls in that type while
    autograd records, i.e. in training steps; the parameters, the Adam state and the last layer
    stay in ``dtype``. Evaluations under ``torch.no_grad()`` run every layer in ``dtype``, so the
    meshes a stage returns carry no low-precision rounding. When this pays:
    :func:`img_core.api.resolve_precision`.
    """

    def __init__(
        self,
        n_models: int,
        widths: Sequence[int] = WIDTHS,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        hidden_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.n_models = int(n_models)
        self.widths = tuple(int(w) for w in widths)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(self.widths[:-1], self.widths[1:]):
            self.weights.append(
                nn.Parameter(
                    torch.empty(self.n_models, fan_in, fan_out, device=device, dtype=dtype)
                )
            )
            self.biases.append(
                nn.Parameter(torch.empty(self.n_models, 1, fan_out, device=device, dtype=dtype))
            )
        self.hidden_dtype = hidden_dtype
        self.reset(generator=generator)

    @torch.no_grad()
    def reset(
        self, which: torch.Tensor | None = None, generator: torch.Generator | None = None
    ) -> None:
        """Re-draw the parameters of the models picked by the bool mask ``which`` (B,); all if None.

        Same distribution as ``nn.Linear``'s default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        """
        for w, b in zip(self.weights, self.biases):
            bound = 1.0 / math.sqrt(w.shape[1])
            new_w = torch.rand(w.shape, generator=generator, dtype=w.dtype, device="cpu")
            new_b = torch.rand(b.shape, generator=generator, dtype=b.dtype, device="cpu")
            new_w = (new_w * 2 - 1).mul_(bound).to(w.device)
            new_b = (new_b * 2 - 1).mul_(bound).to(b.device)
            if which is None:
                w.copy_(new_w)
                b.copy_(new_b)
            else:
                w[which] = new_w[which]
                b[which] = new_b[which]

    @torch.no_grad()
    def zero_output(self) -> None:
        """Zero the last layer: every model outputs 0 (residual networks start at identity)."""
        self.weights[-1].zero_()
        self.biases[-1].zero_()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, N, in) -> (B, N, out)."""
        last = len(self.weights) - 1
        low = self.hidden_dtype if torch.is_grad_enabled() else None
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            if k < last:
                if low is not None:
                    x, w, b = x.to(low), w.to(low), b.to(low)
                x = torch.baddbmm(b, x, w).relu_()  # in place: one 5-MB pass less per layer
            else:
                x = _narrow_layer(x.to(w.dtype), w, b)
        return x

    def extract(self, i: int) -> nn.Sequential:
        """Model ``i`` as a plain ``nn.Sequential`` of ``nn.Linear``/ReLU (for tests and export)."""
        layers: list[nn.Module] = []
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[i].T)
                lin.bias.copy_(b[i, 0])
            layers.append(lin)
            if k < len(self.weights) - 1:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)


_MIN_COLUMNS = 16


def _narrow_layer(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """b + x w for the 3-wide output layer, on a CPU through zero columns up to 16.

    A CPU GEMM with 3 output columns runs far below the BLAS's speed, padded to 16 columns it
    runs several times faster. The zero columns' outputs are dropped, so the loss and every
    gradient of ``w`` and ``b`` are those of the 3-column layer.
    """
    extra = _MIN_COLUMNS - w.shape[-1]
    if extra <= 0 or x.device.type != "cpu":
        return torch.baddbmm(b, x, w)
    wide = torch.baddbmm(
        torch.nn.functional.pad(b, (0, extra)), x, torch.nn.functional.pad(w, (0, extra)))
    return wide[..., : w.shape[-1]]


@dataclass(frozen=True)
class FixedTargets:
    """A padded batch of (input, target) pairs with per-pair loss weights.

    ``inputs``, ``targets``: (B, N, 3); ``weights``: (B, N), 0 on padding. The loss of model b is
    ``sum_n weights[b, n] * ||f_b(inputs[b, n]) - targets[b, n]||``; weights of 1/n_b give the
    paper's mean distance.
    """

    inputs: torch.Tensor
    targets: torch.Tensor
    weights: torch.Tensor


def pad_sets(sets: Sequence[torch.Tensor], fill: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack ragged (n_i, D) tensors into (B, max n_i, D) and a (B, max n_i) bool validity mask."""
    n_max = max((int(s.shape[0]) for s in sets), default=0)
    n_max = max(n_max, 1)
    ref = sets[0]
    out = torch.full((len(sets), n_max, ref.shape[1]), fill, dtype=ref.dtype, device=ref.device)
    mask = torch.zeros((len(sets), n_max), dtype=torch.bool, device=ref.device)
    for i, s in enumerate(sets):
        out[i, : s.shape[0]] = s
        mask[i, : s.shape[0]] = True
    return out, mask


def per_model_loss(pred: torch.Tensor, data: FixedTargets) -> torch.Tensor:
    """(B,) weighted sum of pair distances for each model."""
    dist = torch.linalg.vector_norm(pred - data.targets, dim=-1)
    return (dist * data.weights).sum(dim=1)


def train_fixed(
    model: BatchedMLP,
    data: FixedTargets,
    epochs: int,
    lr: float,
    progress: Progress | None = None,
    task: str = "train",
    lr_final: float | None = None,
) -> torch.Tensor:
    """Train all models on fixed correspondences with one Adam; returns the final (B,) loss.

    Each model's loss is the paper's mean distance to its matched targets (Eq. 1 / Eq. 3).
    With ``lr_final`` > 0 the learning rate follows a cosine decay from ``lr`` to it; None or
    <= 0 keeps ``lr`` constant.
    """
    opt = adam(model.parameters(), lr)
    sched = CosineDecay(opt, epochs, lr_final) if lr_final is not None and lr_final > 0 else None
    loss_b = torch.zeros(model.n_models)
    for epoch in range(epochs):
        opt.zero_grad(set_to_none=True)
        loss_b = per_model_loss(model(data.inputs), data)
        loss_b.sum().backward()
        opt.step()
        if sched is not None:
            sched.step()
        if progress is not None:
            progress(task, epoch + 1, epochs)
    with torch.no_grad():
        return per_model_loss(model(data.inputs), data).detach()
