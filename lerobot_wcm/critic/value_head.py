"""The value head: V_t from the trunk output h_t, as a scalar or as a categorical distribution.

`mse` regresses the normalised return directly. `categorical` (π*0.6, RLinf's RECAP) predicts a
distribution over `value_bins` values spread evenly over the normalised return range [-1, 1]; the
target is the two-hot encoding of the return (its mass split between the two nearest bins, so
that the target's expectation is the return itself) and the loss is the cross-entropy. Either way
the critic's value is a scalar, the expectation, so every consumer (compute_reward, streaming,
label-advantages, RECAP, AWR) reads it unchanged.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

VALUE_HEADS = ("mse", "categorical")
# The normalised return range (ReturnDefinition's min-max map sends every return into it).
RETURN_RANGE = (-1.0, 1.0)


def two_hot(target: Tensor, support: Tensor) -> Tensor:
    """[..., bins] weights on the two bins of `support` around each target (clamped to its range),
    with sum 1 and expectation equal to the target."""
    lo, hi, n = support[0], support[-1], support.numel()
    pos = (target.clamp(lo, hi) - lo) / (hi - lo) * (n - 1)
    left = pos.floor().clamp(max=n - 2)
    right_weight = (pos - left).unsqueeze(-1)
    left = left.long().unsqueeze(-1)
    out = torch.zeros(*target.shape, n, dtype=support.dtype, device=target.device)
    out.scatter_(-1, left, 1.0 - right_weight)
    out.scatter_add_(-1, left + 1, right_weight)
    return out


class ValueHead(nn.Sequential):
    """MLP(h) -> one output (mse) or `bins` logits (categorical); calling it gives V [...]."""

    def __init__(self, dim: int, hidden: int, kind: str = "mse", bins: int = 201):
        if kind not in VALUE_HEADS:
            raise ValueError(f"value_head must be one of {VALUE_HEADS}, got {kind!r}")
        # The layers sit at the same indices as the plain MLP head, so `mse` checkpoints keep their keys.
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1 if kind == "mse" else bins))
        self.kind = kind
        self.register_buffer("support", torch.linspace(*RETURN_RANGE, bins), persistent=False)

    def outputs(self, h: Tensor) -> Tensor:
        """The raw head output [..., 1] (mse) or the logits [..., bins] (categorical)."""
        return super().forward(h)

    def expectation(self, out: Tensor) -> Tensor:
        """V [...] from the head's output."""
        if self.kind == "mse":
            return out.squeeze(-1)
        return out.float().softmax(-1) @ self.support

    def forward(self, h: Tensor) -> Tensor:
        return self.expectation(self.outputs(h))

    def loss(self, out: Tensor, value: Tensor, target: Tensor) -> Tensor:
        """Per-element loss [...]: the squared error, or the two-hot cross-entropy."""
        if self.kind == "mse":
            return (value - target).square()
        return -(two_hot(target.float(), self.support) * out.float().log_softmax(-1)).sum(-1)
