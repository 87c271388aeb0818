"""PPO's losses and diagnostics, as pure tensor functions (RLinf's embodied-PPO settings by default).

- :func:`normalize_advantages`: (A − mean) / (std + eps) over the batch (population std).
- :func:`policy_loss`: the clipped surrogate with asymmetric clip (``clip_low``/``clip_high``, both 0.2)
  and the dual clip of Ye et al. 2020 ("Mastering Complex Control in MOBA Games with Deep RL"):
  for A < 0 the objective ``min(r·A, clip(r)·A)`` is floored at ``dual_clip·A`` (3.0), so a huge ratio
  on a bad action cannot produce an unbounded loss. RLinf writes the same thing as
  ``min(max(−rA, −clip(r)A), c·|A|)`` on the loss.
- :func:`chunk_logprob`: one log-prob per executed chunk, the sum of the per-element log-probs over
  the executed actions of the chunk and the env's real action dims (RLinf's ``chunk_level``; a
  policy's padded action dims and its unexecuted chunk tail carry no decision and are cut).
- :func:`value_loss`: Huber (δ = 10) with PPO value clipping, the elementwise max of the clipped and
  unclipped losses (clip 0.2 around the rollout's value).
- :func:`explained_variance`: 1 − Var(R − V) / Var(R).

Shapes: ``logprob``/``old_logprob`` are [B] (one ratio per chunk) or [B, ...] (per token / element);
``advantages`` is [B] or the same shape and is broadcast over trailing dims. ``mask`` (bool, the shape
of the loss's elements) selects valid entries; means are over valid entries only. ``old_logprob``,
``advantages``, ``old_values`` and ``returns`` come from the rollout and must carry no gradient
(the functions detach them). Stats are detached 0-dim tensors (no host sync; call ``.item()`` when
logging).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _masked_mean(x: Tensor, mask: Tensor | None) -> Tensor:
    if mask is None:
        return x.mean()
    mask = mask.bool().expand_as(x)
    return torch.where(mask, x, torch.zeros_like(x)).sum() / mask.sum().clamp(min=1)


def _expand_like(a: Tensor, ref: Tensor) -> Tensor:
    """Append trailing singleton dims to a [B] tensor so that it broadcasts against [B, ...]."""
    if a.dim() < ref.dim():
        a = a.reshape(a.shape + (1,) * (ref.dim() - a.dim()))
    return a


def normalize_advantages(adv: Tensor, mask: Tensor | None = None, eps: float = 1e-8) -> Tensor:
    """(A − mean) / (std + eps), mean and population std over all (or the masked) entries.

    Done once per rollout batch (before the minibatch split), as RLinf and CleanRL do. Masked-out
    entries are set to 0 so that they cannot contribute to a loss.
    """
    if mask is None:
        mean = adv.mean()
        std = adv.std(correction=0)
        return (adv - mean) / (std + eps)
    mask = mask.bool().expand_as(adv)
    mean = _masked_mean(adv, mask)
    var = _masked_mean((adv - mean) ** 2, mask)
    out = (adv - mean) / (var.sqrt() + eps)
    return torch.where(mask, out, torch.zeros_like(out))


def chunk_logprob(per_element: Tensor, executed_steps: int, action_dim: int) -> Tensor:
    """[B, chunk, A] per-element log-probs → [B], summed over the executed steps and real action dims.

    ``executed_steps``: how many actions of the chunk the env executed (e.g. 5 of π0's 50);
    ``action_dim``: the env's action dimension (π0 pads actions to 32 dims).
    """
    if per_element.dim() != 3:
        raise ValueError(f"per_element must be [B, chunk, action_dim], got {tuple(per_element.shape)}")
    _, chunk, dims = per_element.shape
    if not 1 <= executed_steps <= chunk:
        raise ValueError(f"executed_steps must be in [1, {chunk}] (the chunk length), got {executed_steps}")
    if not 1 <= action_dim <= dims:
        raise ValueError(
            f"action_dim must be in [1, {dims}] (the policy's action width), got {action_dim}: "
            "the env's action dimension cannot exceed the policy's"
        )
    return per_element[:, :executed_steps, :action_dim].sum(dim=(1, 2))


def policy_loss(
    logprob: Tensor,
    old_logprob: Tensor,
    advantages: Tensor,
    clip_low: float = 0.2,
    clip_high: float = 0.2,
    dual_clip: float | None = 3.0,
    mask: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Clipped (and optionally dual-clipped) PPO surrogate loss, to be minimised.

    With r = exp(logprob − old_logprob)::

        obj = min(r·A, clip(r, 1 − clip_low, 1 + clip_high)·A)
        obj = max(obj, dual_clip·A)   where A < 0   (dual clip; skipped when dual_clip is None)
        loss = −mean(obj)

    On the first minibatch of the first epoch logprob == old_logprob, so r = 1 exactly and the loss is
    −mean(A).

    Stats: ``approx_kl`` = mean((r − 1) − log r), the k3 estimator of KL(π_old ‖ π) (unbiased,
    non-negative); ``clip_fraction`` = share of entries where the clipped term is the active one (its
    gradient is cut); ``dual_clip_fraction`` = share where the dual-clip floor is active; ``ratio_mean``;
    ``policy_loss``.
    """
    if dual_clip is not None and dual_clip <= 1.0:
        raise ValueError(f"dual_clip must be > 1 (RLinf uses 3.0) or None, got {dual_clip}")
    old_logprob = old_logprob.detach()
    advantages = _expand_like(advantages.detach(), logprob).to(logprob.dtype)
    log_ratio = logprob - old_logprob
    ratio = torch.exp(log_ratio)
    surr = ratio * advantages
    surr_clipped = torch.clamp(ratio, 1.0 - clip_low, 1.0 + clip_high) * advantages
    objective = torch.minimum(surr, surr_clipped)
    clipped = surr_clipped < surr
    if dual_clip is not None:
        floor = dual_clip * advantages
        dual_clipped = (advantages < 0) & (objective < floor)
        objective = torch.where(dual_clipped, floor, objective)
    else:
        dual_clipped = torch.zeros_like(clipped)
    if mask is not None:
        mask = mask.bool().expand_as(objective)
    loss = -_masked_mean(objective, mask)
    with torch.no_grad():
        # Broadcast to the objective's shape so that the stats count the same entries as the loss.
        log_ratio_b, ratio_b = log_ratio.expand_as(objective), ratio.expand_as(objective)
        stats = {
            "policy_loss": loss.detach(),
            "approx_kl": _masked_mean((ratio_b - 1.0) - log_ratio_b, mask),
            "clip_fraction": _masked_mean(clipped.to(logprob.dtype), mask),
            "dual_clip_fraction": _masked_mean(dual_clipped.to(logprob.dtype), mask),
            "ratio_mean": _masked_mean(ratio_b, mask),
        }
    return loss, stats


def value_loss(
    values: Tensor,
    old_values: Tensor,
    returns: Tensor,
    clip: float | None = 0.2,
    huber_delta: float = 10.0,
    mask: Tensor | None = None,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Huber value loss with PPO value clipping, to be minimised.

    ``huber(e) = ½e²`` for ``|e| ≤ δ`` and ``δ(|e| − ½δ)`` beyond (``torch.nn.functional.huber_loss``).
    With clipping, ``v_clip = old + clamp(values − old, −clip, clip)`` and the per-element loss is
    ``max(huber(R − values), huber(R − v_clip))``: the update gets no extra credit for moving the value
    further than ``clip`` from the rollout's ``old_values``. ``clip=None`` disables it.

    Returns ``(loss, stats)`` with stats ``value_loss`` and ``value_clip_fraction`` (share of entries
    whose value moved more than ``clip`` from ``old_values``).
    """
    old_values, returns = old_values.detach(), returns.detach()
    loss_el = F.huber_loss(values, returns, reduction="none", delta=huber_delta)
    if clip is not None:
        v_clipped = old_values + torch.clamp(values - old_values, -clip, clip)
        loss_el = torch.maximum(
            loss_el, F.huber_loss(v_clipped, returns, reduction="none", delta=huber_delta)
        )
        moved = ((values - old_values).abs() > clip).to(values.dtype)
    else:
        moved = torch.zeros_like(values)
    loss = _masked_mean(loss_el, mask)
    with torch.no_grad():
        stats = {"value_loss": loss.detach(), "value_clip_fraction": _masked_mean(moved, mask)}
    return loss, stats


def explained_variance(values: Tensor, returns: Tensor, mask: Tensor | None = None) -> Tensor:
    """1 − Var(returns − values) / Var(returns), a detached 0-dim tensor.

    1 for a perfect critic, 0 for one predicting the mean return, negative when worse than that;
    NaN when the returns have no variance (e.g. a batch with no reward at all), as in CleanRL / SB3.
    """
    values, returns = values.detach(), returns.detach()
    mean_r = _masked_mean(returns, mask)
    var_r = _masked_mean((returns - mean_r) ** 2, mask)
    err = returns - values
    mean_e = _masked_mean(err, mask)
    var_e = _masked_mean((err - mean_e) ** 2, mask)
    return torch.where(var_r > 0, 1.0 - var_e / var_r, torch.full_like(var_r, float("nan")))
