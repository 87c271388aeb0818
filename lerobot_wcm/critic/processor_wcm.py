"""Pre- and post-processors of the WCM critic (LeRobot's processor pipeline)."""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    policy_action_to_transition,
    transition_to_policy_action,
)

from lerobot_wcm.critic.configuration_wcm import WCMConfig


def make_wcm_pre_post_processors(
    config: WCMConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    **kwargs: Any,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Normalise state, environment state and action with the dataset's stats (images stay in
    [0, 1]), move to device.

    The `return` column passes through as complementary data (see `lerobot_wcm.compat`).
    """
    if dataset_stats is None and kwargs.get("dataset_meta") is not None:
        # LeRobot 0.6.1 workaround: on `--resume=true`, lerobot-train passes a reward model's
        # factory the dataset metadata but not `dataset_stats` (lerobot_train.py builds
        # processor_kwargs for policies, which reload their saved processors), so a resumed critic
        # would train on unnormalised state and action. Take the same stats from the metadata.
        dataset_stats = kwargs["dataset_meta"].stats
    pre = [
        AddBatchDimensionProcessorStep(),
        DeviceProcessorStep(device=config.device),
        NormalizerProcessorStep(
            features=config.input_features, norm_map=config.normalization_mapping, stats=dataset_stats
        ),
    ]
    post = [DeviceProcessorStep(device="cpu")]
    return (
        PolicyProcessorPipeline(steps=pre, name="policy_preprocessor"),
        PolicyProcessorPipeline(
            steps=post,
            name="policy_postprocessor",
            to_transition=policy_action_to_transition,
            to_output=transition_to_policy_action,
        ),
    )
