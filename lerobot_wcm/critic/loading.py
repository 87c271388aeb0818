"""Load a trained critic and its processors from a local folder or a Hub repo id (one code path)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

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


def read_pretrained_config(base: type, name_or_path: str | Path, revision: str | None = None, what: str = "critic") -> tuple[str, Any]:
    """(source, config): `base.from_pretrained` (a LeRobot config registry) on a training output,
    checkpoint or pretrained_model folder, or a Hub repo id; a clear error when it is none of them."""
    from huggingface_hub.errors import HFValidationError

    source = resolve_pretrained_dir(name_or_path)
    try:
        # Parse through the base class: the saved config carries its "type" for the registry.
        return source, base.from_pretrained(source, revision=revision)
    except (FileNotFoundError, HFValidationError) as e:
        # Offline, huggingface_hub raises LocalEntryNotFoundError, whose message names neither the
        # repo nor the local folders that were tried.
        import huggingface_hub.constants as hf_constants

        offline = " (HF_HUB_OFFLINE is set and it is not in the local cache)" if hf_constants.HF_HUB_OFFLINE else ""
        raise FileNotFoundError(
            f"{str(name_or_path)!r} is neither a local {what} folder (config.json in it, in pretrained_model/ or "
            f"in checkpoints/last/pretrained_model/) nor a model repo reachable on the Hub{offline}: {e}"
        ) from e


def load_critic(
    name_or_path: str | Path, device: str | None = None, revision: str | None = None
) -> tuple[WCMRewardModel, PolicyProcessorPipeline]:
    """The critic in eval mode and the preprocessor it was trained with.

    The critic also keeps both processors (`critic.preprocessor`, `critic.postprocessor`), so
    saving or pushing it again carries them.
    """
    from lerobot.configs.rewards import RewardModelConfig
    from lerobot.processor import (
        PolicyProcessorPipeline,
        policy_action_to_transition,
        transition_to_policy_action,
    )

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.hub import POSTPROCESSOR_FILE, PREPROCESSOR_FILE
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    source, config = read_pretrained_config(RewardModelConfig, name_or_path, revision)
    if not isinstance(config, WCMConfig):
        raise ValueError(f"{name_or_path} holds a {config.type!r} reward model, not a WCM critic.")
    if device is not None:
        config.device = device
    critic = WCMRewardModel.from_pretrained(source, config=config, revision=revision)
    overrides = {"device_processor": {"device": config.device}}
    try:
        preprocessor = PolicyProcessorPipeline.from_pretrained(
            source, config_filename=PREPROCESSOR_FILE, revision=revision, overrides=overrides
        )
        # The same converters as make_wcm_pre_post_processors: from_pretrained defaults to batch ones.
        postprocessor = PolicyProcessorPipeline.from_pretrained(
            source,
            config_filename=POSTPROCESSOR_FILE,
            revision=revision,
            to_transition=policy_action_to_transition,
            to_output=transition_to_policy_action,
        )
    except FileNotFoundError as e:
        raise FileNotFoundError(
            f"{str(name_or_path)!r} holds a WCM critic but not its processors ({PREPROCESSOR_FILE}, "
            f"{POSTPROCESSOR_FILE}): {e}. Critics pushed with push_critic or push_to_hub before the processors "
            "were uploaded lack them; push it again from the training output: "
            "`critic, _ = load_critic('<output_dir>'); push_critic(critic, '<repo_id>')`."
        ) from e
    critic.preprocessor, critic.postprocessor = preprocessor, postprocessor
    return critic, preprocessor
