"""The value head: V_t from the trunk output h_t, as a scalar or as a categorical distribution.

`mse` regresses the normalised return directly. `categorical` (π*0.6, RLinf's RECAP) predicts a
distribution over `value_bins` values spread evenly over the normalised return range [-1, 1]; the
target is the two-hot encoding of the return (its mass split between the two nearest bins, so
that the target's expectation is the return itself) and the loss is the cross-entropy. Either way
the critic's value is a scalar, the expectation, so every consumer (compute_reward, streaming,
label-advantages, RECAP, AWR) reads it unchanged.

A categorical head also says how sure it is: `entropy` (nats, in [0, log(bins)]) and `quantiles`
of the distribution over the bins, which `eval-critic` reports as an uncertainty signal.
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

    def check_categorical(self, what: str) -> None:
        """Refuse, naming `what`, to read a distribution off an `mse` head."""
        if self.kind != "categorical":
            raise ValueError(
                f"{what} needs a distribution over values, but this critic's value head is {self.kind!r} (one "
                "scalar per frame). Train the critic with --reward_model.value_head=categorical."
            )

    def entropy(self, out: Tensor) -> Tensor:
        """Entropy [...] in nats of the softmax over the bins: 0 for all mass on one bin, log(bins)
        for a uniform distribution. Categorical heads only."""
        self.check_categorical("ValueHead.entropy")
        p = out.float().softmax(-1)
        # xlogy: a bin with p = 0 adds 0, not NaN; + 0.0 turns a one-hot's -0.0 into 0.0.
        return -torch.special.xlogy(p, p).sum(-1) + 0.0

    def quantiles(self, out: Tensor, qs) -> Tensor:
        """Quantiles [..., len(qs)] of the distribution over the support, for levels 0 < q < 1.

        The distribution is discrete (mass p_i on the support value s_i), so this is its generalised
        inverse CDF, min{s_i : p_0 + ... + p_i >= q}: always a support value, never interpolated.
        All mass on one bin gives that bin for every q; mass split between two neighbours gives the
        left one up to its share of the mass and the right one above it. Categorical heads only.
        """
        self.check_categorical("ValueHead.quantiles")
        levels = torch.as_tensor(qs, dtype=torch.float64, device=out.device).reshape(-1)
        if levels.numel() == 0 or not ((levels > 0) & (levels < 1)).all():
            raise ValueError(f"quantile levels must be a non-empty list of numbers in (0, 1), got {list(qs)}")
        cdf = out.double().softmax(-1).cumsum(-1)  # float64: less rounding where the CDF crosses q
        index = torch.searchsorted(cdf, levels.expand(*cdf.shape[:-1], -1).contiguous())
        return self.support[index.clamp(max=self.support.numel() - 1)]

    def loss(self, out: Tensor, value: Tensor, target: Tensor) -> Tensor:
        """Per-element loss [...]: the squared error, or the two-hot cross-entropy."""
        if self.kind == "mse":
            return (value - target).square()
        return -(two_hot(target.float(), self.support) * out.float().log_softmax(-1)).sum(-1)
