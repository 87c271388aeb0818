"""Generalised advantage estimation (GAE) over executed action chunks, for vector envs with autoreset.

Conventions (time-major, T rollout steps × N envs):

- **One step is one executed action chunk.** ``rewards[t, n]`` is the sum of the env rewards over the
  actions of chunk t that were executed (the caller sums them; no discounting inside a chunk, as in
  RLinf's chunk-level PPO). γ and λ therefore discount per chunk, not per env step.
- ``values[t, n]`` is V(s_t): the critic's value of the observation the policy acted on at step t,
  computed *before* acting. ``last_values[n]`` is V(s_T), the value of the observation that follows
  the last step of the batch (used only where step T-1 did not end an episode).
- ``dones[t, n]`` is True when the episode *terminated* during chunk t (success or failure, the MDP
  really ended): the target is ``r_t`` alone, no bootstrap.
- ``truncated[t, n]`` is True when the episode hit its time limit during chunk t. The state was not
  terminal, so the target bootstraps from the value of the episode's real final observation,
  ``bootstrap_values[t, n]``. A gymnasium vector env with autoreset returns the *next* episode's
  first observation in that slot (in ``AutoresetMode.SAME_STEP`` the real final one arrives in
  ``infos["final_obs"]``); the caller evaluates the critic on it and passes it here. Entries of
  ``bootstrap_values`` at non-truncated steps are ignored. If a step is both terminated and
  truncated, termination wins.
- Any episode end (``dones | truncated``) at step t cuts the recursion: step t+1 belongs to the next
  episode of that env and neither its value nor its advantage leaks back into step t.

The recursion, with ``next_v`` = V(s_{t+1}) (``values[t+1]``, or ``last_values`` at t = T-1)::

    target_t = r_t + γ · (0 if done_t else bootstrap_values_t if truncated_t else next_v)
    δ_t      = target_t − V(s_t)
    A_t      = δ_t + γλ · (0 if done_t or truncated_t else A_{t+1})
    R_t      = A_t + V(s_t)                     # the value target ("returns")

RLinf's ``compute_gae_advantages_and_returns`` uses the same recursion with ``dones`` shifted by one
(``dones[t+1]`` marks the end of step t) and no truncation bootstrap ("does not support
auto-reset"); with no truncations the two agree. Normalisation is separate
(:func:`lerobot_wcm.rl.onpolicy.ppo.normalize_advantages`), since the value targets use raw returns.
With autoreset in ``AutoresetMode.NEXT_STEP`` the step after an episode end is a reset step whose
action is ignored by the env: the caller must drop those steps before calling this function.
"""

from __future__ import annotations

import torch
from torch import Tensor


def gae(
    rewards: Tensor,
    values: Tensor,
    dones: Tensor,
    truncated: Tensor,
    last_values: Tensor,
    bootstrap_values: Tensor | None = None,
    gamma: float = 0.99,
    lam: float = 0.95,
) -> tuple[Tensor, Tensor]:
    """GAE(γ, λ) advantages and value targets, each [T, N], for a batch with episode ends inside it.

    Args:
        rewards: [T, N] summed reward of each executed chunk.
        values: [T, N] V(s_t) of the observation acted on at step t.
        dones: [T, N] bool (or 0/1), episode terminated during step t: no bootstrap.
        truncated: [T, N] bool (or 0/1), time limit hit during step t: bootstrap from
            ``bootstrap_values[t]``.
        last_values: [N] V(s_T) of the observation after the batch's last step.
        bootstrap_values: [T, N] value of the real final observation at truncated steps (ignored
            elsewhere). Required when any step is truncated and not terminated.
        gamma: per-chunk discount.
        lam: GAE λ.

    Returns:
        ``(advantages, returns)``, each [T, N] in the dtype of ``values``; ``returns = advantages +
        values`` are the critic's targets.
    """
    if rewards.dim() != 2:
        raise ValueError(f"rewards must be [T, N], got shape {tuple(rewards.shape)}")
    shape = rewards.shape
    for name, x in (("values", values), ("dones", dones), ("truncated", truncated)):
        if x.shape != shape:
            raise ValueError(f"{name} must have the shape of rewards {tuple(shape)}, got {tuple(x.shape)}")
    if last_values.shape != shape[1:]:
        raise ValueError(f"last_values must be [N] = {tuple(shape[1:])}, got {tuple(last_values.shape)}")
    terminated = dones.bool()
    truncated_only = truncated.bool() & ~terminated
    if bootstrap_values is None:
        if bool(truncated_only.any()):
            raise ValueError(
                "some steps are truncated (time limit) but no bootstrap_values were given: pass the "
                "critic's value of each truncated episode's final observation (0 would wrongly treat "
                "the time limit as a termination)"
            )
        bootstrap_values = torch.zeros_like(values)
    elif bootstrap_values.shape != shape:
        raise ValueError(
            f"bootstrap_values must have the shape of rewards {tuple(shape)}, "
            f"got {tuple(bootstrap_values.shape)}"
        )

    dtype = values.dtype
    rewards, last_values = rewards.to(dtype), last_values.to(dtype)
    bootstrap_values = bootstrap_values.to(dtype)
    ended = terminated | truncated_only
    next_values = torch.cat([values[1:], last_values[None]], dim=0)
    next_values = torch.where(truncated_only, bootstrap_values, next_values)
    next_values = torch.where(terminated, torch.zeros_like(next_values), next_values)
    deltas = rewards + gamma * next_values - values
    carry = gamma * lam * (~ended).to(dtype)

    advantages = torch.empty_like(values)
    running = torch.zeros_like(last_values)
    for t in range(shape[0] - 1, -1, -1):
        running = deltas[t] + carry[t] * running
        advantages[t] = running
    return advantages, advantages + values
