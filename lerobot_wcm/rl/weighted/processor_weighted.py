"""`weighted_act` uses ACT's processors unchanged."""

from __future__ import annotations

from typing import Any

from lerobot.policies.act.processor_act import make_act_pre_post_processors

from lerobot_wcm.rl.weighted.configuration_weighted import WeightedACTConfig


def make_weighted_act_pre_post_processors(config: WeightedACTConfig, dataset_stats: dict | None = None) -> tuple[Any, Any]:
    return make_act_pre_post_processors(config, dataset_stats=dataset_stats)
