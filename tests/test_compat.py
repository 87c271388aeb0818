"""Pins for the LeRobot 0.6.1 workarounds in lerobot_wcm.compat and WCMRewardModel.

If LeRobot fixes one of these upstream, the matching test fails: drop the workaround then.
"""

from __future__ import annotations

import inspect

import torch


def test_return_column_survives_the_preprocessor_conversion():
    import lerobot_wcm.configuration_wcm  # noqa: F401  (applies the workaround)
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    batch = {"observation.state": torch.zeros(2, 3), "return": torch.ones(2), "advantage": torch.ones(2), "task": ["a", "b"]}
    out = transition_to_batch(batch_to_transition(batch))
    assert torch.equal(out["return"], batch["return"]) and torch.equal(out["advantage"], batch["advantage"])


def test_upstream_still_drops_unknown_columns():
    from lerobot.processor import converters

    stock = [k for k in converters._COMPLEMENTARY_KEYS if k not in ("return", "episode_success", "value", "advantage", "advantage_positive")]
    assert "return" not in stock  # upstream has no such key: our extension is still needed


def test_upstream_reward_push_signature_still_needs_the_override():
    from lerobot.rewards.pretrained import PreTrainedRewardModel
    from lerobot.scripts import lerobot_train

    assert "state_dict" not in inspect.signature(PreTrainedRewardModel.push_model_to_hub).parameters
    assert "push_model_to_hub(cfg, state_dict=" in inspect.getsource(lerobot_train)

    from lerobot_wcm.modeling_wcm import WCMRewardModel

    params = inspect.signature(WCMRewardModel.push_model_to_hub).parameters
    assert {"state_dict", "dataset_meta"} <= set(params)


def test_plugin_is_discovered_by_name():
    from importlib.metadata import distribution

    from lerobot.configs.rewards import RewardModelConfig
    from lerobot.utils.import_utils import register_third_party_plugins

    assert distribution("lerobot_policy_wcm").metadata["Name"] == "lerobot_policy_wcm"
    register_third_party_plugins()
    assert "wcm" in RewardModelConfig.get_known_choices()


def test_upstream_sample_weighting_still_lacks_awr_and_is_imported_late():
    import lerobot_wcm.configuration_wcm  # noqa: F401  (wraps the factory)
    from lerobot.scripts import lerobot_train
    from lerobot.utils import sample_weighting
    from lerobot.utils.sample_weighting import SampleWeightingConfig

    stock = sample_weighting.make_sample_weighter.__wrapped__
    try:
        stock(SampleWeightingConfig(type="awr"), None, "cpu")
    except ValueError as e:
        assert "Unknown sample weighting type" in str(e)
    else:  # upstream learned `awr`: drop register_awr_weighting
        raise AssertionError("LeRobot now knows sample weighting 'awr'")
    # lerobot-train must look the factory up at call time, after plugin discovery, to see our wrapper.
    assert "from lerobot.utils.sample_weighting import make_sample_weighter" in inspect.getsource(lerobot_train.train)
