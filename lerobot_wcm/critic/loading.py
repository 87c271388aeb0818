"""Load a trained critic and its preprocessor from a local folder or a Hub repo id (one code path)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel


def resolve_pretrained_dir(path: str | Path) -> str:
    """Accept a training output dir or checkpoint dir as well as a pretrained_model dir or repo id."""
    p = Path(path)
    for candidate in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (candidate / "config.json").is_file():
            return str(candidate)
    return str(path)  # a Hub repo id


def load_critic(
    name_or_path: str | Path, device: str | None = None, revision: str | None = None
) -> tuple[WCMRewardModel, PolicyProcessorPipeline]:
    """The critic in eval mode and the preprocessor it was trained with."""
    from lerobot.configs.rewards import RewardModelConfig
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    source = resolve_pretrained_dir(name_or_path)
    # Parse through the base class: the saved config carries its "type" for the registry.
    config = RewardModelConfig.from_pretrained(source, revision=revision)
    if not isinstance(config, WCMConfig):
        raise ValueError(f"{name_or_path} holds a {config.type!r} reward model, not a WCM critic.")
    if device is not None:
        config.device = device
    critic = WCMRewardModel.from_pretrained(source, config=config, revision=revision)
    overrides = {"device_processor": {"device": config.device}}
    preprocessor = PolicyProcessorPipeline.from_pretrained(
        source, config_filename="policy_preprocessor.json", revision=revision, overrides=overrides
    )
    return critic, preprocessor
