"""On-policy RL (PPO, Flow-SDE) with a WCM or MLP critic: the algorithm's pure tensor functions.

- `gae`: generalised advantage estimation over executed action chunks, with terminations and
  time-limit truncations (bootstrapped) inside the batch.
- `ppo`: advantage normalisation, the clipped / dual-clipped policy loss, the per-chunk log-prob,
  the clipped Huber value loss and explained variance.
- `flow_sde`: Flow-SDE for flow-matching policies (π0, π0.5, SmolVLA): the time schedule, σ_t, the
  Gaussian transition of the one stochastic denoising step, the rollout sampler that stores the
  chain of latents, and the log-prob recomputation the PPO update calls.

Everything here is stateless and free of env, policy and trainer code; the trainer imports it.
"""
