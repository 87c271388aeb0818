"""`weighted_act`: LeRobot's ACT with a per-sample loss, so `--sample_weighting.type=awr` can train it.

The config is ACT's, unchanged; only the policy type differs, so every `--policy.*` flag of ACT
works and the weights are ACT's state dict.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.act.configuration_act import ACTConfig


@PreTrainedConfig.register_subclass("weighted_act")
@dataclass
class WeightedACTConfig(ACTConfig):
    """ACT whose forward also takes reduction="none" (one loss per sample)."""
