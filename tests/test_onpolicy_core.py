"""The on-policy algorithm's pure functions: GAE, PPO losses, Flow-SDE (lerobot_wcm.rl.onpolicy)."""

from __future__ import annotations

import math

import pytest
import torch
from lerobot.policies.common.flow_matching import euler_integrate
from torch.distributions import Normal

from lerobot_wcm.rl.onpolicy.flow_sde import (
    draw_stochastic_index,
    gaussian_logprob,
    recompute_logprob,
    sample_chain,
    sde_sigma,
    sde_step_mean_std,
    time_schedule,
)
from lerobot_wcm.rl.onpolicy.gae import gae
from lerobot_wcm.rl.onpolicy.ppo import (
    chunk_logprob,
    explained_variance,
    normalize_advantages,
    policy_loss,
    value_loss,
)

# --------------------------------------------------------------------------------------------- GAE


def _gae_example():
    """T=4 steps × 2 envs; env 0 terminates at step 1, env 1 is truncated at step 2 (bootstrap 1.0)."""
    rewards = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    values = torch.tensor([[0.5, 0.25], [0.25, 0.5], [0.5, 0.25], [0.25, 0.5]])
    dones = torch.tensor([[False, False], [True, False], [False, False], [False, False]])
    truncated = torch.tensor([[False, False], [False, False], [False, True], [False, False]])
    last_values = torch.tensor([1.0, 0.5])
    # Only [2, 1] is read; the 99s must be ignored.
    bootstrap = torch.full((4, 2), 99.0)
    bootstrap[2, 1] = 1.0
    return rewards, values, dones, truncated, last_values, bootstrap


def test_gae_hand_computed_with_termination_and_truncation_inside_the_batch():
    rewards, values, dones, truncated, last_values, bootstrap = _gae_example()
    adv, ret = gae(rewards, values, dones, truncated, last_values, bootstrap, gamma=0.5, lam=0.5)
    # γ = λ = 0.5 (γλ = 0.25), by hand:
    # env 0: t3 δ = 0 + .5·1.0 − .25 = .25 (A .25); t2 δ = .5·.25 − .5 = −.375, A = −.375 + .25·.25
    #        t1 terminated: A = δ = 1 − .25 = .75 (cut); t0 δ = .5·.25 − .5, A = −.375 + .25·.75
    # env 1: t3 δ = 1 + .5·.5 − .5 = .75; t2 truncated: A = δ = .5·1.0 − .25 = .25 (cut)
    #        t1 δ = .5·.25 − .5, A = −.375 + .25·.25; t0 δ = .5·.5 − .25 = 0, A = .25·(−.3125)
    expected_adv = torch.tensor([[-0.1875, -0.078125], [0.75, -0.3125], [-0.3125, 0.25], [0.25, 0.75]])
    assert torch.equal(adv, expected_adv)
    assert torch.equal(ret, expected_adv + values)


def _reference_gae(rewards, values, dones, truncated, last_values, bootstrap, gamma, lam):
    """Per env, per episode, in plain Python: the textbook recursion on each episode segment."""
    T, N = rewards.shape
    adv = torch.zeros(T, N, dtype=torch.float64)
    for n in range(N):
        running = 0.0
        for t in reversed(range(T)):
            if dones[t, n]:
                target, carry = rewards[t, n].item(), 0.0
            elif truncated[t, n]:
                target, carry = rewards[t, n].item() + gamma * bootstrap[t, n].item(), 0.0
            else:
                nxt = values[t + 1, n].item() if t + 1 < T else last_values[n].item()
                target, carry = rewards[t, n].item() + gamma * nxt, running
            running = target - values[t, n].item() + gamma * lam * carry
            adv[t, n] = running
    return adv


def test_gae_matches_reference_on_random_batch_with_default_gamma_lambda():
    g = torch.Generator().manual_seed(0)
    T, N = 12, 5
    rewards = (torch.rand(T, N, generator=g) < 0.2).double()
    values = torch.rand(T, N, generator=g, dtype=torch.float64)
    dones = torch.rand(T, N, generator=g) < 0.15
    truncated = (torch.rand(T, N, generator=g) < 0.15) & ~dones
    last_values = torch.rand(N, generator=g, dtype=torch.float64)
    bootstrap = torch.rand(T, N, generator=g, dtype=torch.float64)
    adv, ret = gae(rewards, values, dones, truncated, last_values, bootstrap)
    ref = _reference_gae(rewards, values, dones, truncated, last_values, bootstrap, 0.99, 0.95)
    torch.testing.assert_close(adv, ref, rtol=0, atol=1e-12)
    torch.testing.assert_close(ret, ref + values, rtol=0, atol=1e-12)


def test_gae_termination_wins_over_truncation_and_truncation_needs_bootstrap():
    rewards, values, dones, truncated, last_values, bootstrap = _gae_example()
    both = truncated.clone()
    both[1, 0] = True  # env 0 step 1 is terminated and truncated: no bootstrap (99 would show)
    adv, _ = gae(rewards, values, dones, both, last_values, bootstrap, gamma=0.5, lam=0.5)
    assert adv[1, 0] == 0.75
    with pytest.raises(ValueError, match="bootstrap_values"):
        gae(rewards, values, dones, truncated, last_values, None)
    # Without truncations, bootstrap_values may be omitted.
    gae(rewards, values, dones, torch.zeros_like(truncated), last_values, None)
    with pytest.raises(ValueError, match="last_values"):
        gae(rewards, values, dones, truncated, last_values[:1], bootstrap)


# --------------------------------------------------------------------------------------------- PPO


def test_normalize_advantages_plain_and_masked():
    adv = torch.tensor([1.0, 2.0, 3.0, 4.0, 100.0])
    out = normalize_advantages(adv)
    torch.testing.assert_close(out.mean(), torch.tensor(0.0), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.std(correction=0), torch.tensor(1.0), atol=1e-6, rtol=0)
    mask = torch.tensor([True, True, True, True, False])
    out = normalize_advantages(adv, mask)
    expected = (adv[:4] - 2.5) / math.sqrt(1.25)
    torch.testing.assert_close(out[:4], expected, atol=1e-6, rtol=0)
    assert out[4] == 0.0


def test_ppo_ratio_is_exactly_one_on_the_first_minibatch():
    g = torch.Generator().manual_seed(1)
    old = torch.randn(8, generator=g)
    adv = normalize_advantages(torch.randn(8, generator=g))
    logprob = old.clone().requires_grad_(True)  # first minibatch of the first epoch: same policy
    loss, stats = policy_loss(logprob, old, adv)
    assert stats["ratio_mean"] == 1.0
    assert stats["approx_kl"] == 0.0
    assert stats["clip_fraction"] == 0.0 and stats["dual_clip_fraction"] == 0.0
    assert loss == -adv.mean()
    loss.backward()
    torch.testing.assert_close(logprob.grad, -adv / 8, rtol=0, atol=0)


def test_ppo_clip_and_dual_clip_regions():
    ratio = torch.tensor([1.5, 0.5, 1.5, 0.5, 5.0])
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0, -1.0])
    old = torch.zeros(5)
    logprob = ratio.log().requires_grad_(True)
    loss, stats = policy_loss(logprob, old, adv, dual_clip=3.0)
    # objectives: A>0,r>1+ε → (1+ε)A (clipped); A>0,r<1 → rA; A<0,r>1 → rA (not yet at the floor);
    # A<0,r<1−ε → (1−ε)A (clipped); A<0, r = 5 → max(min(−5, −1.2), 3·−1) = −3 (dual clip).
    objective = torch.tensor([1.2, 0.5, -1.5, -0.8, -3.0])
    torch.testing.assert_close(loss, -objective.mean())
    torch.testing.assert_close(stats["clip_fraction"], torch.tensor(2 / 5))
    torch.testing.assert_close(stats["dual_clip_fraction"], torch.tensor(1 / 5))
    loss.backward()
    # Gradient d(−obj/5)/dlogp = −rA/5 on unclipped entries, 0 where a clip is active.
    torch.testing.assert_close(logprob.grad, torch.tensor([0.0, -0.5, 1.5, 0.0, 0.0]) / 5)

    loss_nodual, stats = policy_loss(ratio.log(), old, adv, dual_clip=None)
    torch.testing.assert_close(loss_nodual, -torch.tensor([1.2, 0.5, -1.5, -0.8, -5.0]).mean())
    assert stats["dual_clip_fraction"] == 0.0
    # Asymmetric clip.
    loss_asym, _ = policy_loss(ratio[:1].log(), old[:1], adv[:1], clip_low=0.1, clip_high=0.3)
    torch.testing.assert_close(loss_asym, torch.tensor(-1.3))
    with pytest.raises(ValueError, match="dual_clip"):
        policy_loss(ratio.log(), old, adv, dual_clip=0.5)


def test_ppo_approx_kl_is_k3_and_mask_and_broadcast():
    ratio = torch.tensor([2.0, 0.5])
    _, stats = policy_loss(ratio.log(), torch.zeros(2), torch.zeros(2))
    k3 = ((2.0 - 1 - math.log(2.0)) + (0.5 - 1 - math.log(0.5))) / 2
    torch.testing.assert_close(stats["approx_kl"], torch.tensor(k3))
    # Per-token log-probs [B, L] with per-sample advantages [B]; masked entries are ignored.
    logprob = torch.tensor([[0.0, 10.0], [0.0, 0.0]])
    mask = torch.tensor([[True, False], [True, True]])
    loss, stats = policy_loss(logprob, torch.zeros(2, 2), torch.tensor([1.0, -1.0]), mask=mask)
    torch.testing.assert_close(loss, torch.tensor(1 / 3))  # −(1 − 1 − 1)/3
    assert stats["ratio_mean"] == 1.0


def test_chunk_logprob_cuts_to_executed_steps_and_env_dims():
    per_element = torch.arange(2 * 4 * 5, dtype=torch.float32).reshape(2, 4, 5)
    out = chunk_logprob(per_element, executed_steps=2, action_dim=3)
    assert torch.equal(out, per_element[:, :2, :3].sum(dim=(1, 2)))
    assert out.shape == (2,)
    with pytest.raises(ValueError, match="action_dim"):
        chunk_logprob(per_element, executed_steps=2, action_dim=6)
    with pytest.raises(ValueError, match="executed_steps"):
        chunk_logprob(per_element, executed_steps=0, action_dim=3)


def test_value_loss_clipping_takes_the_max():
    old = torch.zeros(3)
    values = torch.tensor([0.5, 0.5, 0.1], requires_grad=True)
    returns = torch.tensor([1.0, 0.0, 1.0])
    loss, stats = value_loss(values, old, returns, clip=0.2, huber_delta=10.0)
    # [0] unclipped ½·.5² = .125, clipped (v=.2) ½·.8² = .32 → .32 (clipped, no gradient)
    # [1] unclipped ½·.5² = .125, clipped ½·.2² = .02 → .125; [2] inside the clip: ½·.9² = .405
    torch.testing.assert_close(loss, torch.tensor([0.32, 0.125, 0.405]).mean())
    torch.testing.assert_close(stats["value_clip_fraction"], torch.tensor(2 / 3))
    loss.backward()
    torch.testing.assert_close(values.grad, torch.tensor([0.0, 0.5, -0.9]) / 3)


def test_value_loss_huber_vs_squared():
    zeros = torch.zeros(2)
    values = torch.tensor([3.0, 20.0])
    loss, _ = value_loss(values, zeros, zeros, clip=None, huber_delta=10.0)
    torch.testing.assert_close(loss, torch.tensor([0.5 * 9.0, 10.0 * (20.0 - 5.0)]).mean())  # ½e², δ(|e|−½δ)
    loss, _ = value_loss(values[:1], zeros[:1], zeros[:1], clip=None, huber_delta=1.0)
    torch.testing.assert_close(loss, torch.tensor(1.0 * (3.0 - 0.5)))


def test_explained_variance():
    returns = torch.tensor([0.0, 1.0, 3.0, 2.0])
    assert explained_variance(returns, returns) == 1.0
    torch.testing.assert_close(
        explained_variance(torch.full_like(returns, returns.mean()), returns), torch.tensor(0.0)
    )
    assert explained_variance(-returns, returns) < 0
    assert torch.isnan(explained_variance(returns, torch.ones(4)))


# ---------------------------------------------------------------------------------------- Flow-SDE

B, CHUNK, ADIM, N = 6, 4, 3, 5


def _denoise(x, t):
    """A nonlinear, time-dependent, elementwise velocity field (batch-independent: bit-reproducible)."""
    return torch.sin(2.0 * x + x.roll(1, dims=-1)) * (1.0 + t[:, None, None]) - 0.3 * x


def _noise(seed=0):
    return torch.randn(B, CHUNK, ADIM, generator=torch.Generator().manual_seed(seed))


def _ode_from(x, start, num_steps=N):
    """LeRobot's Euler steps start..N−1, written out."""
    dt = -1.0 / num_steps
    out = [x]
    for step in range(start, num_steps):
        t = torch.tensor(1.0 + step * dt, dtype=torch.float32).expand(x.shape[0])
        x = x + dt * _denoise(x, t)
        out.append(x)
    return torch.stack(out, dim=1)


def test_schedule_and_sigma_values():
    times = time_schedule(5)
    torch.testing.assert_close(times, torch.tensor([1.0, 0.8, 0.6, 0.4, 0.2, 0.0], dtype=torch.float64))
    torch.testing.assert_close(
        times[:-1].float(), torch.linspace(1, 1 / 5, 5), rtol=0, atol=1e-7
    )  # linspace(1, 1/N, N) then 0
    torch.testing.assert_close(
        sde_sigma(1.0, 0.8), torch.tensor(0.5 * math.sqrt(1 / 0.2), dtype=torch.float64)
    )
    torch.testing.assert_close(sde_sigma(0.8, 0.6), torch.tensor(1.0, dtype=torch.float64))
    torch.testing.assert_close(sde_sigma(0.5, 0.3), torch.tensor(0.5, dtype=torch.float64))
    torch.testing.assert_close(sde_sigma(0.2, 0.0, noise_level=1.0), torch.tensor(0.5, dtype=torch.float64))
    sig = sde_sigma(times[:-1], times[1:])
    assert torch.isfinite(sig).all() and (sig[1:].diff() < 0).all()


def test_sde_mean_std_formula_and_zero_noise_is_the_euler_step():
    x, v = _noise(1), _noise(2)
    t, dt, sigma = 0.6, -0.2, 0.7
    mean, std = sde_step_mean_std(x, v, t, dt, sigma)
    x0, x1, delta = x - v * t, x + v * (1 - t), 0.2
    torch.testing.assert_close(mean, x0 * (1 - (t - delta)) + x1 * (t - delta - sigma**2 * delta / (2 * t)))
    torch.testing.assert_close(std, torch.full_like(x, math.sqrt(delta) * sigma))
    mean0, _ = sde_step_mean_std(x, v, t, dt, 0.0)
    torch.testing.assert_close(mean0, x + dt * v)  # RLinf's σ=0 step = LeRobot's x + dt·v
    with pytest.raises(ValueError, match="negative"):
        sde_step_mean_std(x, v, t, 0.2, sigma)


def test_gaussian_logprob_matches_normal():
    x, mean = _noise(3), _noise(4)
    std = torch.rand(B, CHUNK, ADIM, generator=torch.Generator().manual_seed(5)) + 0.1
    torch.testing.assert_close(gaussian_logprob(x, mean, std), Normal(mean, std).log_prob(x))


def test_ode_equals_lerobot_euler_integrate_bit_for_bit():
    noise = _noise()
    actions, chain, logprob = sample_chain(_denoise, noise, N, stochastic_index=None)
    assert logprob is None
    assert torch.equal(actions, euler_integrate(_denoise, noise, N))
    assert chain.shape == (B, N + 1, CHUNK, ADIM)
    assert torch.equal(chain, _ode_from(noise, 0))


@pytest.mark.parametrize("per_sample", [False, True])
def test_sde_logprob_is_the_sampled_transitions_gaussian_density(per_sample):
    noise = _noise()
    index = torch.tensor([0, 1, 2, 3, 0, 2]) if per_sample else torch.full((B,), 2)
    seed = 7
    actions, chain, logprob = sample_chain(
        _denoise, noise, N, index if per_sample else 2, generator=torch.Generator().manual_seed(seed)
    )
    assert torch.equal(actions, chain[:, -1])
    ode = _ode_from(noise, 0)
    eps = torch.randn(noise.shape, generator=torch.Generator().manual_seed(seed))
    times = time_schedule(N)
    for b, k in enumerate(index.tolist()):
        # Steps before k are the plain ODE, bit for bit.
        assert torch.equal(chain[b, : k + 1], ode[b, : k + 1])
        # The transition at k is Gaussian: its density in closed form, from the public functions.
        t, t_next = times[k].item(), times[k + 1].item()
        x_k = chain[b : b + 1, k]
        v = _denoise(x_k, torch.tensor([t], dtype=torch.float32))
        mean, std = sde_step_mean_std(x_k, v, t, t_next - t, sde_sigma(t, t_next).item())
        x_next = chain[b : b + 1, k + 1]
        torch.testing.assert_close(logprob[b : b + 1], Normal(mean, std).log_prob(x_next), rtol=0, atol=1e-6)
        # The sample is mean + std·ε with ε the generator's one draw, and differs from the ODE step.
        torch.testing.assert_close(x_next, mean + std * eps[b : b + 1], rtol=0, atol=1e-6)
        assert not torch.equal(chain[b, k + 1], ode[b, k + 1])
        # Steps after k are the plain ODE continued from the sample, bit for bit.
        assert torch.equal(chain[b, k + 1 :], _ode_from(chain[b : b + 1, k + 1], k + 1)[0])


def test_sde_randomness_is_only_at_the_stochastic_index():
    noise, k = _noise(), 1
    _, chain_a, lp_a = sample_chain(_denoise, noise, N, k, generator=torch.Generator().manual_seed(0))
    _, chain_b, lp_b = sample_chain(_denoise, noise, N, k, generator=torch.Generator().manual_seed(1))
    _, chain_a2, lp_a2 = sample_chain(_denoise, noise, N, k, generator=torch.Generator().manual_seed(0))
    assert torch.equal(chain_a[:, : k + 1], chain_b[:, : k + 1])  # up to the latent entering step k
    assert (chain_a[:, k + 1] != chain_b[:, k + 1]).all()  # the Gaussian draw
    assert not torch.equal(lp_a, lp_b)
    assert torch.equal(chain_a, chain_a2) and torch.equal(lp_a, lp_a2)  # same generator, same chain


def test_recompute_logprob_reproduces_the_rollout_and_gives_ratio_one():
    noise = _noise()
    index = draw_stochastic_index(B, N, generator=torch.Generator().manual_seed(3))
    _, chain, logprob = sample_chain(_denoise, noise, N, index, generator=torch.Generator().manual_seed(4))
    scale = torch.nn.Parameter(torch.tensor(1.0))

    def policy(x, t):
        return scale * _denoise(x, t)

    again = recompute_logprob(policy, chain, index, N)
    assert torch.equal(again, logprob)
    old = chunk_logprob(logprob, executed_steps=2, action_dim=2)
    new = chunk_logprob(again, executed_steps=2, action_dim=2)
    loss, stats = policy_loss(new, old, torch.ones(B))
    assert stats["ratio_mean"] == 1.0 and stats["approx_kl"] == 0.0
    loss.backward()
    assert scale.grad is not None and scale.grad != 0
    with torch.no_grad():
        scale.fill_(1.1)  # a changed policy changes the transition's log-prob
        assert not torch.allclose(recompute_logprob(policy, chain, index, N), logprob)


def test_stochastic_index_validation():
    noise = _noise()
    idx = draw_stochastic_index(1000, N, generator=torch.Generator().manual_seed(0))
    assert set(idx.tolist()) == set(range(N - 1))  # 0..N−2, never the last
    with pytest.raises(ValueError, match="never the"):
        sample_chain(_denoise, noise, N, N - 1)
    with pytest.raises(ValueError, match="integer"):
        sample_chain(_denoise, noise, N, torch.zeros(B))
    with pytest.raises(ValueError, match="num_steps >= 2"):
        sample_chain(_denoise, noise, 1, 0)
    with pytest.raises(ValueError, match="chain must be"):
        recompute_logprob(_denoise, torch.zeros(B, N, CHUNK, ADIM), 0, N)
