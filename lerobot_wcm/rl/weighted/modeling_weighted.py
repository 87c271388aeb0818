"""ACT with `forward(batch, reduction="none")`, the hook lerobot-train's sample weighting calls."""

from __future__ import annotations

import torch
from lerobot.policies.act.modeling_act import ACTPolicy
from lerobot.utils.constants import ACTION, OBS_IMAGES

from lerobot_wcm.rl.weighted.configuration_weighted import WeightedACTConfig


class WeightedACTPolicy(ACTPolicy):
    """ACT; reduction="mean" is the stock loss, "none" gives each sample's L1 (+ β·KL) of shape (B,)."""

    config_class = WeightedACTConfig
    name = "weighted_act"

    def forward(self, batch: dict[str, torch.Tensor], reduction: str = "mean") -> tuple[torch.Tensor, dict]:
        if reduction == "mean":
            return super().forward(batch)
        if reduction != "none":
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        if self.config.image_features:
            batch = {**batch, OBS_IMAGES: [batch[key] for key in self.config.image_features]}
        actions_hat, (mu, log_sigma_x2) = self.model(batch)
        # The stock loss averages over every valid (step, dim) of the batch; here over each sample's own.
        valid = (~batch["action_is_pad"]).unsqueeze(-1).to(actions_hat.dtype)
        abs_err = (batch[ACTION] - actions_hat).abs() * valid
        l1 = abs_err.sum(dim=(1, 2)) / (valid.sum(dim=(1, 2)) * abs_err.shape[-1]).clamp_min(1)
        loss, info = l1, {"l1_loss": l1.mean().item()}
        if self.config.use_vae and log_sigma_x2 is not None:
            kld = (-0.5 * (1 + log_sigma_x2 - mu.pow(2) - log_sigma_x2.exp())).sum(-1)
            loss = l1 + kld * self.config.kl_weight
            info["kld_loss"] = kld.mean().item()
        return loss, info
