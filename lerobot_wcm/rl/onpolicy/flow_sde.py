"""Flow-SDE: a Gaussian log-likelihood for flow-matching policies (π0, π0.5, SmolVLA), for PPO.

A flow-matching policy samples actions by integrating a velocity field with a deterministic ODE, so
its actions have no tractable density. Flow-SDE (RLinf's πRL) makes **one** denoising step per
rollout call stochastic; that step is a Gaussian transition whose log-prob PPO can use as the
action's log-prob, while every other step stays the plain ODE step.

**Direction conventions** (checked against LeRobot 0.6.1). LeRobot's π0 / π0.5 / SmolVLA train with
``x_t = t·ε + (1 − t)·a`` and target velocity ``u = ε − a`` (``modeling_pi0.py``: ``x_t = time*noise +
(1-time)*actions``, ``u_t = noise - actions``), so t = 1 is pure noise and t = 0 the action.
``lerobot.policies.common.flow_matching.euler_integrate`` integrates from t = 1 to 0 with
``dt = -1/N``, ``time = 1.0 + step·dt`` and ``x_{t+dt} = x_t + dt·v_t``, calling the velocity function
(π0's ``denoise_step``) with a float32 ``[B]`` time tensor. RLinf's openpi PyTorch model uses the
same parametrisation, so with v the predicted velocity:

- ``x0_pred = x_t − v·t`` is the predicted clean action (t = 0 end) and ``x1_pred = x_t + v·(1 − t)``
  the predicted noise (t = 1 end);
- RLinf's step size is ``Δ = t_k − t_{k+1} > 0``; LeRobot's ``dt = t_{k+1} − t_k = −Δ < 0``. This
  module's ``dt`` arguments use LeRobot's sign (``t_next = t + dt``).
- With σ = 0 the transition mean ``x0_pred·(1 − t_next) + x1_pred·t_next`` equals ``x_t + dt·v``
  algebraically (RLinf's "eval" step). The deterministic steps here use LeRobot's expression
  ``x_t + dt·v`` itself, so that the ODE steps and evaluation equal ``euler_integrate`` bit for bit.

**Schedule**: ``t_k = 1 + k·dt`` for k < N (LeRobot's exact floats; ``linspace(1, 1/N, N)`` up to
rounding), then ``t_N = 0``.

**Stochastic step** at index k (t = t_k, t_next = t_{k+1}, Δ = t − t_next, DESIGN §7)::

    σ_k  = noise_level · sqrt(t / (1 − t))        (at t = 1: sqrt(t / (1 − t_next)), as RLinf)
    mean = x0_pred·(1 − t_next) + x1_pred·(t_next − σ_k²·Δ / (2t))
    std  = sqrt(Δ)·σ_k
    x_{k+1} = mean + std·ε,   log π = log N(x_{k+1}; mean, std²) per element

**Rollout / update protocol.** The trainer draws one index per sample in ``[0, N − 2]``
(:func:`draw_stochastic_index`; never the last step, per DESIGN §7; RLinf's ``ignore_last``),
calls :func:`sample_chain` under ``torch.no_grad()`` (not ``inference_mode``: the stored chain is an
input of the update's autograd graph), stores the chain ``[B, N + 1, ...]``, the index and the
per-element log-prob, and in the PPO update calls :func:`recompute_logprob` with the current policy's
velocity function. Both go through the same transition code, so an unchanged policy reproduces the
rollout's log-prob and the first PPO ratio is exactly 1. Per-element log-probs are reduced to one per
chunk by :func:`lerobot_wcm.rl.onpolicy.ppo.chunk_logprob`. Evaluation: ``stochastic_index=None``,
which is exactly ``euler_integrate``.

``denoise(x_t, t)`` is any LeRobot-style velocity function: for π0 it is the same lambda over
``denoise_step`` that ``PI0Pytorch.sample_actions`` hands to ``euler_integrate`` (the prefix KV cache
computed once per call).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

Denoise = Callable[[Tensor, Tensor], Tensor]


def _times(num_steps: int) -> list[float]:
    """LeRobot's exact time values ``1.0 + k·(−1/N)`` for k < N, then 0.0 (Python floats)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    dt = -1.0 / num_steps
    return [1.0 + k * dt for k in range(num_steps)] + [0.0]


def time_schedule(num_steps: int, device: torch.device | str | None = None) -> Tensor:
    """[N + 1] float64 times, t_0 = 1 (noise) … t_{N−1} = 1/N, t_N = 0 (action): LeRobot's values."""
    return torch.tensor(_times(num_steps), dtype=torch.float64, device=device)


def sde_sigma(t: Tensor | float, t_next: Tensor | float, noise_level: float = 0.5) -> Tensor:
    """σ_t = noise_level·sqrt(t / (1 − t)); at t = 1 the next time is used in the denominator.

    σ is finite for every stochastic step: ``noise_level·sqrt(1 / (1 − t_next))`` at t = 1.
    """
    t = t if isinstance(t, Tensor) else torch.tensor(t, dtype=torch.float64)
    t_next = torch.as_tensor(t_next, dtype=t.dtype, device=t.device)
    denom = 1.0 - torch.where(t == 1.0, t_next, t)
    return noise_level * torch.sqrt(t / denom)


def _per_sample(val: Tensor | float, x: Tensor) -> Tensor:
    """A float, a 0-dim or a [B] tensor, as x's dtype, broadcastable against x [B, ...]."""
    val = torch.as_tensor(val, device=x.device).to(x.dtype)
    if val.dim() == 1 and x.dim() > 1:
        val = val.reshape(val.shape + (1,) * (x.dim() - 1))
    return val


def _mean_std(x_t: Tensor, v: Tensor, t: Tensor, dt: Tensor, sigma: Tensor) -> tuple[Tensor, Tensor]:
    delta = -dt
    t_next = t + dt
    x0_pred = x_t - v * t
    x1_pred = x_t + v * (1 - t)
    mean = x0_pred * (1 - t_next) + x1_pred * (t_next - sigma**2 * delta / (2 * t))
    std = (torch.sqrt(delta) * sigma).expand_as(mean)
    return mean, std


def sde_step_mean_std(
    x_t: Tensor, v: Tensor, t: Tensor | float, dt: Tensor | float, sigma: Tensor | float
) -> tuple[Tensor, Tensor]:
    """Mean and std (expanded to x_t's shape) of the Flow-SDE transition from time t to t + dt.

    ``x0_pred = x_t − v·t``, ``x1_pred = x_t + v·(1 − t)``, ``Δ = −dt``; mean =
    ``x0_pred·(1 − (t − Δ)) + x1_pred·(t − Δ − σ²Δ/(2t))``, std = ``sqrt(Δ)·σ`` (DESIGN §7).
    ``t``, ``dt`` and ``sigma`` are floats, 0-dim or [B] tensors; ``dt`` is LeRobot's signed step
    (negative: t runs from 1 to 0).
    """
    if (torch.as_tensor(dt) >= 0).any():
        raise ValueError(
            f"dt must be negative (LeRobot's convention: t runs 1 → 0, t_next = t + dt), got {dt}"
        )
    return _mean_std(x_t, v, _per_sample(t, x_t), _per_sample(dt, x_t), _per_sample(sigma, x_t))


def gaussian_logprob(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """Per-element log N(x; mean, std²) (the formula of ``torch.distributions.Normal.log_prob``)."""
    var = std**2
    return -((x - mean) ** 2) / (2 * var) - torch.log(std) - math.log(math.sqrt(2 * math.pi))


def draw_stochastic_index(
    batch_size: int,
    num_steps: int,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """One stochastic denoising index per sample, uniform in [0, N − 2] (never the last step)."""
    if num_steps < 2:
        raise ValueError(
            f"Flow-SDE needs num_steps >= 2 (the last step is never stochastic), got {num_steps}"
        )
    return torch.randint(0, num_steps - 1, (batch_size,), generator=generator, device=device)


def _as_index(stochastic_index: int | Tensor, batch_size: int, num_steps: int, device) -> Tensor:
    if num_steps < 2:
        raise ValueError(
            f"Flow-SDE needs num_steps >= 2 (the last step is never stochastic), got {num_steps}"
        )
    idx = torch.as_tensor(stochastic_index, device=device)
    if idx.dtype.is_floating_point or idx.dtype == torch.bool:
        raise ValueError(f"stochastic_index must be an integer or an integer tensor, got dtype {idx.dtype}")
    if idx.dim() == 0:
        idx = idx.expand(batch_size)
    if idx.shape != (batch_size,):
        raise ValueError(
            f"stochastic_index must be an int or a [B={batch_size}] tensor, got {tuple(idx.shape)}"
        )
    idx = idx.long()
    if bool((idx < 0).any()) or bool((idx > num_steps - 2).any()):
        raise ValueError(
            f"stochastic_index must be in [0, {num_steps - 2}] for {num_steps} denoising steps (never the "
            f"last step), got min {int(idx.min())}, max {int(idx.max())}"
        )
    return idx


def _tables(num_steps: int, noise_level: float, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per-step t_k, dt_k = t_{k+1} − t_k and σ_k [N], computed in float64 on the CPU, as x's dtype."""
    times = time_schedule(num_steps)
    sigma = sde_sigma(times[:-1], times[1:], noise_level)
    return tuple(a.to(device=x.device, dtype=x.dtype) for a in (times[:-1], times[1:] - times[:-1], sigma))


def _transition(
    x: Tensor, v: Tensor, idx: Tensor, tables: tuple[Tensor, Tensor, Tensor]
) -> tuple[Tensor, Tensor]:
    """The stochastic transition at per-sample indices idx [B]; shared by rollout and recompute."""
    t, dt, sigma = (_per_sample(a[idx], x) for a in tables)
    return _mean_std(x, v, t, dt, sigma)


def sample_chain(
    denoise: Denoise,
    noise: Tensor,
    num_steps: int,
    stochastic_index: int | Tensor | None = None,
    noise_level: float = 0.5,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """Denoise ``noise`` (x at t = 1) in ``num_steps`` steps, one of them stochastic per sample.

    Args:
        denoise: velocity function ``(x_t [B, ...], t [B] float32) -> v [B, ...]`` (LeRobot's).
        noise: [B, ...] the initial latent x_1.
        num_steps: N denoising steps.
        stochastic_index: int or [B] integer tensor in [0, N − 2], the step made stochastic for each
            sample; ``None`` for the plain ODE (evaluation), equal to ``euler_integrate``.
        noise_level: Flow-SDE's a in σ_t = a·sqrt(t/(1 − t)).
        generator: for the one Gaussian draw ε [B, ...] per call (the only randomness here); sample b's
            stochastic transition is ``mean + std·ε[b]``.

    Returns:
        ``(actions, chain, logprob)``: actions [B, ...] = x at t = 0; chain [B, N + 1, ...], chain[:, k]
        the latent entering step k (chain[:, 0] = noise, chain[:, N] = actions); logprob [B, ...] the
        per-element log-prob of the sampled transition chain[:, k] → chain[:, k + 1] at each sample's
        stochastic index k, or ``None`` when ``stochastic_index`` is None.

    Steps other than a sample's stochastic index are ``x + dt·v`` with LeRobot's ``dt`` and time
    tensor, so chain[:, :k + 1] is exactly the ODE trajectory, chain[:, k + 1] the Gaussian sample, and
    chain[:, k + 2:] the ODE continued from it.
    """
    bsize, device = noise.shape[0], noise.device
    times = _times(num_steps)
    idx = None if stochastic_index is None else _as_index(stochastic_index, bsize, num_steps, device)
    stochastic_steps = set() if idx is None else set(idx.unique().tolist())
    tables = None if idx is None else _tables(num_steps, noise_level, noise)
    dt = -1.0 / num_steps
    x = noise
    chain = [x]
    logprob = eps = None
    if idx is not None:
        logprob = torch.zeros_like(noise)
        # One draw per call, whatever the indices: sample b's transition uses eps[b].
        eps = torch.randn(noise.shape, generator=generator, device=device, dtype=noise.dtype)
    for step in range(num_steps):
        time_tensor = torch.tensor(times[step], dtype=torch.float32, device=device).expand(bsize)
        v = denoise(x, time_tensor)
        x_next = x + dt * v
        if step in stochastic_steps:
            mean, std = _transition(x, v, torch.full_like(idx, step), tables)
            x_sde = mean + std * eps
            here = (idx == step).reshape((bsize,) + (1,) * (x.dim() - 1))
            x_next = torch.where(here, x_sde, x_next)
            logprob = torch.where(here, gaussian_logprob(x_sde, mean, std), logprob)
        x = x_next
        chain.append(x)
    return x, torch.stack(chain, dim=1), logprob


def recompute_logprob(
    denoise: Denoise,
    chain: Tensor,
    stochastic_index: int | Tensor,
    num_steps: int,
    noise_level: float = 0.5,
) -> Tensor:
    """Per-element log-prob [B, ...] of the stored transition chain[:, k] → chain[:, k + 1] under ``denoise``.

    One velocity call per sample, at its own stochastic index k and time t_k (the same float32 time
    the rollout used); differentiable through ``denoise``. With the rollout's velocity function this
    reproduces :func:`sample_chain`'s log-prob.
    """
    if chain.dim() < 2 or chain.shape[1] != num_steps + 1:
        raise ValueError(
            f"chain must be [B, num_steps + 1 = {num_steps + 1}, ...] as sample_chain returns it, "
            f"got {tuple(chain.shape)}"
        )
    bsize, device = chain.shape[0], chain.device
    idx = _as_index(stochastic_index, bsize, num_steps, device)
    times = _times(num_steps)
    rows = torch.arange(bsize, device=device)
    x_k, x_next = chain[rows, idx], chain[rows, idx + 1]
    time_tensor = torch.tensor(times, dtype=torch.float32, device=device)[idx]
    v = denoise(x_k, time_tensor)
    mean, std = _transition(x_k, v, idx, _tables(num_steps, noise_level, x_k))
    return gaussian_logprob(x_next, mean, std)
