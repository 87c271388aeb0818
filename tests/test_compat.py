"""Pins for the LeRobot 0.6.1 workarounds in lerobot_wcm.compat and WCMRewardModel.

If LeRobot fixes one of these upstream, the matching test fails: drop the workaround then.
"""

from __future__ import annotations

import inspect
import subprocess
import sys

import torch

from lerobot_wcm.constants import TRAINING_COLUMNS


def _fresh_python(code: str) -> str:
    """Run code in an interpreter that has not imported the plugin (discovery is not triggered)."""
    return subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout.strip()


def test_return_column_survives_the_preprocessor_conversion():
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    batch = {"observation.state": torch.zeros(2, 3), "task": ["a", "b"]}
    batch |= {key: torch.arange(2.0) + i for i, key in enumerate(TRAINING_COLUMNS)}
    out = transition_to_batch(batch_to_transition(batch))
    for key in TRAINING_COLUMNS:
        assert torch.equal(out[key], batch[key]), key


def test_upstream_still_drops_unknown_columns():
    # In a process that never imported lerobot_wcm, LeRobot's own key list has none of our columns.
    stock = _fresh_python(
        "from lerobot.processor import converters; print(','.join(converters._COMPLEMENTARY_KEYS))"
    ).split(",")
    assert not set(TRAINING_COLUMNS) & set(stock)  # upstream keeps none: our extension is still needed


def test_workarounds_are_applied_by_the_entry_points_not_by_imports():
    # Importing the configuration (and the model) has no side effect; the shim and the CLI apply them.
    probe = (
        "from lerobot.processor import converters; from lerobot.utils import sample_weighting as sw; "
        "print('return' in converters._COMPLEMENTARY_KEYS, getattr(sw.make_sample_weighter, '_wcm_awr', False))"
    )
    assert _fresh_python("import lerobot_wcm.critic.modeling_wcm; " + probe) == "False False"
    assert _fresh_python("import lerobot_policy_wcm; " + probe) == "True True"
    cli = "import sys; from lerobot_wcm.cli import main; sys.argv = ['lerobot-wcm', 'demo', '--help']\ntry: main()\nexcept SystemExit: pass\n"
    assert _fresh_python(cli + probe).splitlines()[-1] == "True True"


def test_upstream_reward_push_signature_still_needs_the_override():
    from lerobot.rewards.pretrained import PreTrainedRewardModel
    from lerobot.scripts import lerobot_train

    assert "state_dict" not in inspect.signature(PreTrainedRewardModel.push_model_to_hub).parameters
    assert "push_model_to_hub(cfg, state_dict=" in inspect.getsource(lerobot_train)

    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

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


def test_upstream_resume_still_drops_reward_model_stats_and_our_factory_restores_them(labelled_meta):
    from lerobot.scripts import lerobot_train

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import fill_config_from_dataset
    from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

    # lerobot-train passes dataset_stats only when not resuming from a pretrained path.
    assert '(processor_pretrained_path and not cfg.resume) or not processor_pretrained_path' in inspect.getsource(
        lerobot_train.train
    )
    config = WCMConfig(text_encoder=None, device="cpu")
    fill_config_from_dataset(config, labelled_meta)
    state = torch.tensor([[0.25, 0.75]])
    batch = {"observation.state": state, "task": ["reach the red target"]}
    resumed, _ = make_wcm_pre_post_processors(config, dataset_meta=labelled_meta)  # what resume passes
    fresh, _ = make_wcm_pre_post_processors(config, dataset_stats=labelled_meta.stats)
    stats = labelled_meta.stats["observation.state"]
    expected = (state - torch.as_tensor(stats["mean"]).float()) / torch.as_tensor(stats["std"]).float()
    assert torch.allclose(resumed(batch)["observation.state"], expected, atol=1e-5)
    assert torch.allclose(fresh(batch)["observation.state"], expected, atol=1e-5)


def test_window_queries_skip_the_column_copies_and_return_lerobots_tensors(labelled_dataset, labelled_meta, monkeypatch):
    import datasets.arrow_dataset
    from lerobot.datasets import dataset_reader
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.compat import apply_workarounds

    apply_workarounds()
    dt = 1 / labelled_meta.fps
    windows = {"action": [i * dt for i in range(4)], "observation.state": [-2 * dt, -dt, 0.0], "return": [0.0, dt]}
    # Episodes 1 and 2 only: the reader then maps absolute frame indices to the filtered dataset's rows.
    data = LeRobotDataset("local/toy_returns", root=labelled_dataset, episodes=[1, 2], delta_timestamps=windows)
    reader = data.reader
    stock = dataset_reader.DatasetReader._query_hf_dataset.__wrapped__
    columns, init = [], datasets.arrow_dataset.Column.__init__

    def counting_init(self, *args):
        columns.append(args[-1])
        init(self, *args)

    monkeypatch.setattr(datasets.arrow_dataset.Column, "__init__", counting_init)
    for idx in (0, 5, len(data) - 1):
        item = reader.hf_dataset[idx]
        query, _ = reader._get_query_indices(item["index"].item(), item["episode_index"].item())
        ours = dataset_reader.DatasetReader._query_hf_dataset(reader, query)
        assert not columns  # no datasets.Column built, so no feature deep copies
        theirs = stock(reader, query)
        assert columns  # upstream still reads through Column: if not, drop read_windows_directly
        columns.clear()
        assert ours.keys() == theirs.keys() == set(windows)
        for key in windows:
            assert ours[key].dtype == theirs[key].dtype and torch.equal(ours[key], theirs[key]), key
        assert ours["action"].shape[0] == 4 and ours["observation.state"].shape[0] == 3
