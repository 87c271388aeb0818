"""`recap_act` uses ACT's processors unchanged.

The indicator needs no processor step: the boolean `advantage_positive` column passes LeRobot's
preprocessor as complementary data (lerobot_wcm.compat lets `TRAINING_COLUMNS` through, and
RecapFields refuses any other advantage_key), and the policy reads it in `forward`.
"""

from __future__ import annotations

from typing import Any

from lerobot.policies.act.processor_act import make_act_pre_post_processors

from lerobot_wcm.rl.recap.configuration_recap_act import RecapACTConfig


def make_recap_act_pre_post_processors(
    config: RecapACTConfig, dataset_stats: dict | None = None
) -> tuple[Any, Any]:
    """ACT's pre- and post-processors (found by LeRobot's factory through this name)."""
    return make_act_pre_post_processors(config, dataset_stats=dataset_stats)
