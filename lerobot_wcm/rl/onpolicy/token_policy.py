"""PPO adapter for discrete action tokens: an `openvla_oft` policy with `action_head="tokens"`.

The policy decodes every action token of the chunk in one parallel pass, with logits masked to the
256 action bins (RLinf's OpenVLA-OFT PPO variant, DESIGN §7). OpenVLA's decoding maps the two
outermost bin tokens to the same bin center, so the log-prob used here is that of the executed
*action*: the 256 token probabilities merged into the 255 bin centers. It is then a function of
`RolloutSample.action` alone, and the first PPO ratio is exactly 1.

The critic's features are the policy's value feature: the LLM hidden state just before the first
action token, from the same forward pass.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from lerobot_wcm.rl.onpolicy.policies import PolicyAdapter, RolloutSample, _eval_mode


def center_logprobs(logits: Tensor, temperature: float) -> Tensor:
    """[..., n_bins] token logits -> [..., n_bins - 1] log-probs of the bin centers, in slot order 1..n-1
    (slots 0 and 1 both decode to the last center, so their probabilities add)."""
    logp = torch.log_softmax(logits / temperature, dim=-1)
    return torch.cat([torch.logsumexp(logp[..., :2], dim=-1, keepdim=True), logp[..., 2:]], dim=-1)


class TokenAdapter(PolicyAdapter):
    """Temperature sampling of an openvla_oft token head; log π = log p(bin center) per action element.

    Args:
        policy: a loaded OpenVLAOFTPolicy with ``action_head="tokens"``.
        temperature: sampling temperature (default the policy's ``sampling_temperature``).
        executed_steps: actions per chunk the env executes (default ``n_action_steps``).
    """

    def __init__(
        self,
        policy: nn.Module,
        temperature: float | None = None,
        executed_steps: int | None = None,
        noise_level: float | None = None,
        num_steps: int | None = None,
    ):
        # noise_level / num_steps are Flow-SDE's flags, which train-onpolicy hands every non-ACT policy: a
        # token head has no denoiser, so they do not apply (its randomness is the sampling temperature).
        del noise_level, num_steps
        if getattr(policy.config, "type", None) != "openvla_oft" or policy.config.action_head != "tokens":
            raise ValueError(
                "TokenAdapter reads openvla_oft policies with --policy.action_head=tokens; the L1 head has "
                "no "
                "log-prob (train it with AWR instead)"
            )
        super().__init__(policy, executed_steps)
        self.temperature = float(temperature or policy.config.sampling_temperature)
        if self.temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        self.model_action_dim = self.action_dim
        self.feature_dim = int(policy.config.llm_hidden_size)

    def _logprob_of(self, logits: Tensor, action: Tensor) -> Tensor:
        slot = self.policy.bins.encode(action)  # 1..n-1 for bin centers
        return center_logprobs(logits, self.temperature).gather(-1, (slot - 1).unsqueeze(-1)).squeeze(-1)

    @torch.no_grad()
    def rollout(self, batch: dict[str, Any], generator: torch.Generator | None = None) -> RolloutSample:
        with _eval_mode(self.policy):
            out = self.policy.sample_tokens(batch, self.temperature, generator)
        action = out["action"]
        return RolloutSample(
            action=action, logprob=self._logprob_of(out["logits"], action), features=out["value_feature"]
        )

    def logprob(self, batch: dict[str, Any], sample: RolloutSample) -> Tensor:
        """[B, chunk, A] log-probs of the stored actions under the current weights, with grad."""
        with _eval_mode(self.policy):
            logits, _ = self.policy.token_logits(batch)
        return self._logprob_of(logits, sample.action.to(logits.device))

    @torch.no_grad()
    def act(self, batch: dict[str, Any]) -> Tensor:
        """The most likely token per element (the official greedy decoding)."""
        return self.policy.predict_action_chunk(batch)

    @torch.no_grad()
    def features(self, batch: dict[str, Any]) -> Tensor:
        with _eval_mode(self.policy):
            return self.policy.encode(batch).value_feature.detach().float()
