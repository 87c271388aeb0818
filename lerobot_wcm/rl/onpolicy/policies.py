"""Stochastic policy adapters: one interface the PPO trainer calls for any LeRobot policy whose actions
have a log-probability.

Every adapter is an ``nn.Module`` holding the policy (``adapter.policy``), so ``adapter.parameters()``
is what PPO optimises (the policy's weights, plus the Gaussian adapter's log-std). Batches are the
policy's *preprocessed* batches (its ``policy_preprocessor``: normalised state, tokenised prompt,
images in [0, 1]); actions are in the policy's normalised action space, and the trainer
un-normalises them with the policy's postprocessor before the env sees them.

- :meth:`PolicyAdapter.rollout` (no grad): the action chunk to execute [B, chunk, A] (A: the env's
  action dims), what the update needs to recompute its log-prob, the per-element log-prob
  [B, chunk, A_model] and, for VLA policies, the critic's features from the same forward pass.
- :meth:`PolicyAdapter.logprob` (with grad): the per-element log-prob of a stored sample under the
  current weights; with unchanged weights it equals the rollout's, so the first PPO ratio is 1.
- :meth:`PolicyAdapter.act`: deterministic evaluation (the plain ODE; the Gaussian's mean).
- :meth:`PolicyAdapter.features`: the detached features a critic reads for this decision, or None.
- :meth:`PolicyAdapter.chunk_logprob`: [B, chunk, A_model] → [B], summed over the executed steps and
  the env's real action dims (:func:`lerobot_wcm.rl.onpolicy.ppo.chunk_logprob`).

Adapters run the policy in ``eval()`` for the duration of each call and restore its mode after: the
rollout and the update must compute the same function (ACT's dropout and its VAE-encoder path are
train-mode only), and π's prefix KV-cache pass needs ``use_cache``, which Hugging Face layers turn off
under gradient checkpointing in train mode.

**Flow-SDE for π0 / π0.5 / SmolVLA** (:class:`FlowSDEAdapter`; DESIGN §7, :mod:`.flow_sde`). Per call
the prefix (images and language, SmolVLA's state too; π0's state goes to the suffix) runs once through
the VLM with ``use_cache=True``, exactly as ``sample_actions`` does; the velocity handed to
:func:`.flow_sde.sample_chain` / :func:`.flow_sde.recompute_logprob` is the same closure over the
policy's own ``denoise_step`` that ``sample_actions`` hands to ``euler_integrate``, and :meth:`act` is
``euler_integrate`` itself. LeRobot 0.6.1 exposes no method for the prefix KV pass (it is inline in
``sample_actions``, under ``@torch.no_grad``, which the update cannot use), so
:meth:`FlowSDEAdapter._prefix` repeats those few lines; it is the one wrapper. Its VLM output also
gives the critic's features at no extra cost: the mean over the valid image and language tokens, as
:class:`lerobot_wcm.critic.vla_prefix.VLAPrefix` pools it (``pooling="mean"``).

**Gaussian for ACT / weighted_act** (:class:`GaussianAdapter`): the mean is the policy's own
``predict_action_chunk`` (unwrapped from its ``@torch.no_grad`` for the update), with a learned
state-independent log-std per action dim; log π = Normal(mean, std).log_prob(a).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from lerobot_wcm.critic.vla_prefix import Prefix, mean_pool, prefix_pass, vlm_hidden_size
from lerobot_wcm.rl.onpolicy import flow_sde, ppo

ACTION = "action"  # lerobot.utils.constants.ACTION
SUPPORTED = (
    "flow-matching π0 (pi0), π0.5 (pi05) and SmolVLA (smolvla) through Flow-SDE, and ACT (act, "
    "weighted_act) through a learned Gaussian, or policies built on them such as recap_pi0 / recap_pi05"
)


@dataclass
class RolloutSample:
    """What one rollout call returns and the PPO update reads back (tensors with batch dim first).

    - ``action``: [B, chunk, A] the chunk to execute, A = the env's action dims, normalised units;
      the env executes its first ``executed_steps`` actions.
    - ``logprob``: [B, chunk, A_model] per-element log-prob (π pads actions to ``max_action_dim``).
    - ``chain``: [B, N + 1, chunk, A_model] Flow-SDE's latents (chain[:, 0] the noise); None for
      Gaussian policies, whose sampled chunk is ``action`` itself.
    - ``stochastic_index``: [B] Flow-SDE's stochastic step per sample; None for Gaussian policies.
    - ``features``: [B, D] the critic's detached features from the same pass, or None where the
      policy gives none (the critic then encodes the observation itself).
    """

    action: Tensor
    logprob: Tensor
    chain: Tensor | None = None
    stochastic_index: Tensor | None = None
    features: Tensor | None = None

    def _map(self, fn) -> RolloutSample:
        changes = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                changes[f.name] = fn(value)
        return replace(self, **changes)

    def __getitem__(self, index: Any) -> RolloutSample:
        """The samples at ``index`` (int tensor, slice or mask over the batch dim): a minibatch."""
        return self._map(lambda t: t[index])

    def to(self, device: torch.device | str) -> RolloutSample:
        return self._map(lambda t: t.to(device))

    def __len__(self) -> int:
        return self.action.shape[0]

    @classmethod
    def cat(cls, samples: Sequence[RolloutSample]) -> RolloutSample:
        """Samples of several rollout calls as one batch (e.g. T steps × N envs, flattened)."""
        kw = {}
        for f in fields(cls):
            values = [getattr(s, f.name) for s in samples]
            kw[f.name] = None if values[0] is None else torch.cat(values)
        return cls(**kw)


@contextmanager
def _eval_mode(module: nn.Module) -> Iterator[None]:
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


class PolicyAdapter(nn.Module):
    """The interface the PPO trainer calls; see the module docstring.

    Attributes: ``chunk_size``; ``executed_steps`` (actions of a chunk the env executes, default the
    policy's ``n_action_steps``); ``action_dim`` (the env's, = the policy's action feature);
    ``model_action_dim`` (the width of the log-prob's last dim); ``feature_dim`` (of
    :meth:`features`, None when it gives none).
    """

    model_action_dim: int
    feature_dim: int | None

    def __init__(self, policy: nn.Module, executed_steps: int | None = None):
        super().__init__()
        self.policy = policy
        config = policy.config
        self.chunk_size = int(config.chunk_size)
        self.executed_steps = int(config.n_action_steps if executed_steps is None else executed_steps)
        if not 1 <= self.executed_steps <= self.chunk_size:
            raise ValueError(
                f"executed_steps must be in [1, chunk_size={self.chunk_size}], got {self.executed_steps}"
            )
        self.action_dim = int(config.output_features[ACTION].shape[0])

    def rollout(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> RolloutSample:
        raise NotImplementedError

    def logprob(self, batch: dict[str, Any], sample: RolloutSample) -> Tensor:
        raise NotImplementedError

    def act(self, batch: dict[str, Any]) -> Tensor:
        raise NotImplementedError

    def features(self, batch: dict[str, Any]) -> Tensor | None:
        return None

    def chunk_logprob(self, per_element: Tensor) -> Tensor:
        """[B, chunk, A_model] → [B]: one log-prob per chunk, over what the env executed."""
        return ppo.chunk_logprob(per_element, self.executed_steps, self.action_dim)


class FlowSDEAdapter(PolicyAdapter):
    """Flow-SDE over a π0 / π0.5 / SmolVLA policy's own denoiser: one stochastic denoising step per rollout.

    Args:
        policy: a loaded PI0Policy / PI05Policy / SmolVLAPolicy (or a subclass, e.g. RECAP's with
            ``cfg_beta=1``).
        noise_level: Flow-SDE's a in σ_t = a·sqrt(t/(1 − t)) (RLinf: 0.5).
        num_steps: denoising steps N (default the policy's ``num_inference_steps``, SmolVLA's
            ``num_steps``, which ``lerobot-eval`` uses too); ≥ 2, since the last step is never stochastic.
        executed_steps: actions per chunk the env executes (default ``n_action_steps``).
    """

    def __init__(
        self,
        policy: nn.Module,
        noise_level: float = 0.5,
        num_steps: int | None = None,
        executed_steps: int | None = None,
    ):
        from lerobot.policies.pi0.configuration_pi0 import PI0Config
        from lerobot.policies.pi05.configuration_pi05 import PI05Config
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

        config = policy.config
        if not isinstance(config, PI0Config | PI05Config | SmolVLAConfig):
            raise ValueError(f"FlowSDEAdapter reads π0 / π0.5 / SmolVLA policies, got {config.type!r}")
        super().__init__(policy, executed_steps)
        smolvla = isinstance(config, SmolVLAConfig)
        if smolvla and not config.use_cache:
            raise ValueError("SmolVLA with use_cache=False re-encodes the prefix per step: set use_cache=True")
        if smolvla and config.adapt_to_pi_aloha:
            raise ValueError("adapt_to_pi_aloha re-encodes the sampled actions: set it to False for PPO")
        if policy._rtc_enabled():  # noqa: SLF001
            raise ValueError(
                "Real-time chunking (rtc_config.enabled) changes the sampler: disable it for PPO"
            )
        if getattr(config, "cfg_beta", 1.0) != 1.0:
            raise ValueError(
                f"cfg_beta={config.cfg_beta}: PPO trains the conditional (positive-prompt) policy, not a "
                "guided one; set --policy.cfg_beta=1 for on-policy RL"
            )
        self.noise_level = float(noise_level)
        default_steps = config.num_steps if smolvla else config.num_inference_steps
        self.num_steps = int(default_steps if num_steps is None else num_steps)
        if self.num_steps < 2:
            raise ValueError(
                f"Flow-SDE needs num_steps >= 2 (the last step is never stochastic), got {self.num_steps}"
            )
        if noise_level <= 0:
            raise ValueError(f"noise_level must be > 0, got {noise_level}")
        # π0's denoise_step embeds the state; π0.5's prompt and SmolVLA's prefix hold it.
        self.reads_state = isinstance(config, PI0Config)
        self.model_action_dim = int(config.max_action_dim)
        self.feature_dim = vlm_hidden_size(policy)

    def _noise_shape(self, bsize: int) -> tuple[int, int, int]:
        return (bsize, self.chunk_size, self.model_action_dim)

    def _prefix(self, batch: dict[str, Any]) -> tuple[Prefix, Tensor | None]:
        """The policy's prefix pass with its KV cache (`vla_prefix.prefix_pass`) and π0's padded
        state (None for π0.5 and SmolVLA, whose prefix holds it)."""
        state = self.policy.prepare_state(batch) if self.reads_state else None
        return prefix_pass(self.policy, batch, use_cache=True), state

    def _velocity(self, prefix: Prefix, state: Tensor | None) -> flow_sde.Denoise:
        """The closure ``sample_actions`` hands to ``euler_integrate``, over the policy's denoise_step."""
        model = self.policy.model
        extra = {} if state is None else {"state": state}
        return lambda x_t, t: model.denoise_step(
            prefix_pad_masks=prefix.pad, past_key_values=prefix.cache, x_t=x_t, timestep=t, **extra
        )

    def denoiser(self, batch: dict[str, Any]) -> flow_sde.Denoise:
        """The policy's velocity function for this batch (prefix computed once), ``(x_t, t [B]) -> v``."""
        return self._velocity(*self._prefix(batch))

    @torch.no_grad()
    def rollout(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> RolloutSample:
        """One Flow-SDE sample per row: the noise, the stochastic index and the step's ε, all drawn from
        ``generator`` (on the policy's device; None: torch's global RNG)."""
        with _eval_mode(self.policy):
            prefix, state = self._prefix(batch)
            bsize, device = prefix.pad.shape[0], prefix.pad.device
            noise = torch.randn(
                self._noise_shape(bsize), generator=generator, device=device, dtype=torch.float32
            )
            index = flow_sde.draw_stochastic_index(bsize, self.num_steps, generator, device)
            velocity = self._velocity(prefix, state)
            actions, chain, logprob = flow_sde.sample_chain(
                velocity, noise, self.num_steps, index, self.noise_level, generator
            )
        return RolloutSample(
            action=actions[..., : self.action_dim],
            logprob=logprob,
            chain=chain,
            stochastic_index=index,
            features=mean_pool(prefix.out.detach().float(), prefix.valid),
        )

    def logprob(self, batch: dict[str, Any], sample: RolloutSample) -> Tensor:
        """Per-element log-prob [B, chunk, A_model] of the stored transition under the current weights."""
        if sample.chain is None or sample.stochastic_index is None:
            raise ValueError("A Flow-SDE log-prob needs the rollout's chain and stochastic_index")
        with _eval_mode(self.policy):
            return flow_sde.recompute_logprob(
                self.denoiser(batch), sample.chain, sample.stochastic_index, self.num_steps, self.noise_level
            )

    @torch.no_grad()
    def act(
        self, batch: dict[str, Any], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """The plain ODE, [B, chunk, A]: LeRobot's ``euler_integrate`` over the policy's denoiser.

        ``noise`` [B, chunk, max_action_dim] as ``predict_action_chunk(batch, noise=...)`` takes it;
        else drawn from ``generator``, or without one by the policy's own ``sample_noise`` (torch's
        global RNG), so that under the same seed this equals ``predict_action_chunk(batch)``.
        """
        from lerobot.policies.common.flow_matching import euler_integrate

        with _eval_mode(self.policy):
            prefix, state = self._prefix(batch)
            bsize, device = prefix.pad.shape[0], prefix.pad.device
            if noise is None and generator is not None:
                noise = torch.randn(
                    self._noise_shape(bsize), generator=generator, device=device, dtype=torch.float32
                )
            elif noise is None:
                noise = self.policy.model.sample_noise(self._noise_shape(bsize), device)
            actions = euler_integrate(self._velocity(prefix, state), noise, self.num_steps)
        return actions[..., : self.action_dim]

    @torch.no_grad()
    def features(self, batch: dict[str, Any]) -> Tensor:
        """[B, feature_dim]: the VLM prefix output's mean over valid image and language tokens (=
        ``VLAPrefix(pooling="mean")`` on the same policy, squeezed), detached."""
        with _eval_mode(self.policy):
            prefix, _ = self._prefix(batch)
        return mean_pool(prefix.out.detach().float(), prefix.valid)


class GaussianAdapter(PolicyAdapter):
    """A learned Gaussian around a deterministic chunking policy (ACT / weighted_act).

    mean = the policy's predicted chunk [B, chunk, A]; std = exp(log_std), one learned,
    state-independent ``log_std`` per action dim (an ``nn.Parameter``; the adapter's, not the policy's
    state dict: save it with the trainer's state). In normalised action units.

    Args:
        policy: a loaded ACTPolicy (or a subclass / ACT-config policy such as weighted_act).
        init_std: the initial std (log_std = log(init_std)), e.g. 0.5 normalised units.
        executed_steps: actions per chunk the env executes (default ``n_action_steps``).
    """

    def __init__(self, policy: nn.Module, init_std: float = 0.5, executed_steps: int | None = None):
        from lerobot.policies.act.configuration_act import ACTConfig

        if not isinstance(policy.config, ACTConfig):
            raise ValueError(f"GaussianAdapter reads ACT-config policies, got {policy.config.type!r}")
        if init_std <= 0:
            raise ValueError(f"init_std must be > 0, got {init_std}")
        super().__init__(policy, executed_steps)
        if policy.config.temporal_ensemble_coeff is not None:
            raise ValueError(
                "temporal_ensemble_coeff executes a blend of chunks, not one chunk: set it to None for PPO"
            )
        self.model_action_dim = self.action_dim
        self.feature_dim = None
        device = next(policy.parameters()).device
        self.log_std = nn.Parameter(torch.full((self.action_dim,), math.log(init_std), device=device))
        # The policy's own predict_action_chunk without its @torch.no_grad, so the update has a graph.
        self._predict = inspect.unwrap(type(policy).predict_action_chunk)

    def mean(self, batch: dict[str, Any]) -> Tensor:
        """[B, chunk, A]: the policy's predicted chunk in eval mode, with grad when enabled."""
        with _eval_mode(self.policy):
            return self._predict(self.policy, batch)

    def distribution(self, batch: dict[str, Any]) -> Normal:
        mean = self.mean(batch)
        return Normal(mean, self.log_std.exp().to(mean).expand_as(mean))

    @torch.no_grad()
    def rollout(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> RolloutSample:
        dist = self.distribution(batch)
        eps = torch.randn(dist.loc.shape, generator=generator, device=dist.loc.device, dtype=dist.loc.dtype)
        action = dist.loc + dist.scale * eps
        return RolloutSample(action=action, logprob=dist.log_prob(action))

    def logprob(self, batch: dict[str, Any], sample: RolloutSample) -> Tensor:
        """Normal(mean, std).log_prob(sample.action) per element, with grad into the policy and log_std."""
        return self.distribution(batch).log_prob(sample.action)

    @torch.no_grad()
    def act(self, batch: dict[str, Any]) -> Tensor:
        """The mean: the policy's own ``predict_action_chunk``."""
        return self.mean(batch)

    def entropy(self) -> Tensor:
        """Per action dim [A], state-independent: log std + ½ log(2πe)."""
        return self.log_std + 0.5 * math.log(2 * math.pi * math.e)


def make_adapter(policy: nn.Module, **kwargs: Any) -> PolicyAdapter:
    """The adapter for ``policy``, chosen by its config class (subclasses included); ``kwargs`` go to it
    (FlowSDEAdapter: noise_level, num_steps, executed_steps; GaussianAdapter: init_std, executed_steps)."""
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    config = policy.config
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    if isinstance(config, PI0Config | PI05Config | SmolVLAConfig):
        return FlowSDEAdapter(policy, **kwargs)
    if callable(getattr(policy, "ppo_adapter", None)):  # a policy that brings its own (openvla_oft's token head)
        return policy.ppo_adapter(**kwargs)
    if isinstance(config, ACTConfig):
        return GaussianAdapter(policy, **kwargs)
    raise ValueError(
        f"Policy {config.type!r} ({type(config).__name__}) is a policy with no stochastic head or log-prob "
        f"that on-policy RL can train. Supported: {SUPPORTED}."
    )
