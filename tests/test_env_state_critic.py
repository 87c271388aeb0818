"""A state-only critic that reads `observation.environment_state` (LeRobot's FeatureType.ENV).

MetaWorld's state datasets hold the hand (`observation.state`, 4-D) and the objects and goal
(`observation.environment_state`, 17-D) and no camera; the critic must read both.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import lerobot_train

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

STATE, ENV = "observation.state", "observation.environment_state"
TASK = "open the drawer"
STATE_DIM, ENV_DIM, ACTION_DIM = 4, 17, 4


def _write_state_dataset(root: Path, repo_id: str, env_dim: int, n_episodes: int = 4, length: int = 12) -> Path:
    """A tiny camera-less dataset (state, env state, action, success), labelled with label-returns."""
    from lerobot_wcm.data.datagen.common import Episode, episode_features, write_dataset
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    rng = np.random.default_rng(0)
    features = episode_features({}, state_dim=STATE_DIM, action_dim=ACTION_DIM)
    features[ENV] = {"dtype": "float32", "shape": [env_dim], "names": None}
    episodes = []
    for i in range(n_episodes):
        success = np.zeros(length, dtype=bool)
        if i % 2 == 0:  # half of the episodes succeed at their last frame
            success[-1] = True
        episodes.append(
            Episode(
                task=TASK,
                kind="success" if success.any() else "random",
                reset_id=i,
                images={},
                state=rng.normal(size=(length, STATE_DIM)).astype(np.float32),
                action=rng.uniform(-1, 1, size=(length, ACTION_DIM)).astype(np.float32),
                success=success,
                # Objects far from the hand's scale, so that normalisation matters.
                extra={ENV: (10.0 + 5.0 * rng.normal(size=(length, env_dim))).astype(np.float32)},
            )
        )
    raw = write_dataset(root / "raw", repo_id, 20, features, episodes, len(episodes), {"generator": "test"})
    cfg = LabelReturnsConfig(
        dataset=DatasetSource(repo_id=repo_id, root=str(raw)), output_dir=root / "labelled", output_repo_id=f"{repo_id}_returns"
    )
    return label_returns(cfg)


def _meta(root: Path, repo_id: str):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(repo_id, root=root)


@pytest.fixture(scope="module")
def state_dataset(tmp_path_factory) -> Path:
    return _write_state_dataset(tmp_path_factory.mktemp("env_state"), "local/mw_state", ENV_DIM)


@pytest.fixture(scope="module")
def trained_state_critic(state_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train_env_state") / "wcm"
    lerobot_train(
        "local/mw_state_returns", state_dataset, out, 4,
        "--reward_model.dim_model=32", "--reward_model.n_heads=2", "--reward_model.dim_feedforward=64",
        "--reward_model.value_hidden_dim=32", "--reward_model.action_hidden_dim=16",
        "--reward_model.sigreg_num_directions=64", "--reward_model.chunk_size=2", "--batch_size=4",
    )  # fmt: skip
    return out


def _small_critic(meta) -> WCMRewardModel:
    torch.manual_seed(0)
    config = WCMConfig(
        text_encoder=None, device="cpu", dim_model=32, n_heads=2, dim_feedforward=64, value_hidden_dim=32,
        action_hidden_dim=16, sigreg_num_directions=64,
    )  # fmt: skip
    return WCMRewardModel(config, dataset_meta=meta).eval()


def test_config_reads_state_and_env_state(state_dataset):
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(_meta(state_dataset, "local/mw_state_returns").features)
    config = WCMConfig(input_features=features, text_encoder=None, device="cpu")
    config.validate_features()  # no camera: state and env state are enough
    assert config.camera_keys == []
    assert config.env_state_key == ENV
    assert config.observation_keys == [STATE, ENV]
    assert config.normalization_mapping["ENV"].value == "MEAN_STD"
    # Without the feature (every critic trained before it existed) nothing changes.
    no_env = WCMConfig(input_features={k: v for k, v in features.items() if k != ENV}, text_encoder=None)
    assert no_env.env_state_key is None and no_env.observation_keys == [STATE]
    assert WCMConfig(input_features=features, text_encoder=None, use_state=False).env_state_key is None


def test_value_reads_the_env_state_and_not_the_action(state_dataset):
    critic = _small_critic(_meta(state_dataset, "local/mw_state_returns"))
    assert critic.model.obs_encoder.encoder is None  # no camera at all
    g = torch.Generator().manual_seed(0)
    b, t = 3, critic.config.n_obs_steps + 1
    obs = {STATE: torch.randn(b, t, STATE_DIM, generator=g), ENV: torch.randn(b, t, ENV_DIM, generator=g)}
    valid = torch.ones(b, t, dtype=torch.bool)
    tasks = [TASK] * b

    def value(o: dict, action: torch.Tensor | None = None) -> torch.Tensor:
        with torch.no_grad():
            return critic.model(o, tasks, valid, action=action).value

    base = value(obs)
    other_env = value({**obs, ENV: torch.randn(b, t, ENV_DIM, generator=g)})
    assert (base - other_env).abs().max() > 1e-6
    a1, a2 = (torch.randn(b, t - 1, ACTION_DIM, generator=g) for _ in range(2))
    torch.testing.assert_close(value(obs, a1), base, rtol=0, atol=0)
    torch.testing.assert_close(value(obs, a2), base, rtol=0, atol=0)
    # The streaming critic reads it too, frame by frame, and agrees with the full window.
    from lerobot_wcm.critic.streaming import StreamingCritic

    stream = StreamingCritic(critic, num_envs=b)
    for f in range(t):
        streamed = stream.step({key: x[:, f] for key, x in obs.items()}, tasks)
    torch.testing.assert_close(streamed, base[:, -1], rtol=1e-5, atol=1e-6)


def test_lerobot_train_checkpoint_reloads_with_env_state_stats(trained_state_critic, state_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import NormalizerProcessorStep

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.values import episode_values

    critic, pre = load_critic(trained_state_critic, device="cpu")
    assert critic.config.observation_keys == [STATE, ENV]
    normalizer = next(s for s in pre.steps if isinstance(s, NormalizerProcessorStep))
    assert ENV in normalizer.stats and "mean" in normalizer.stats[ENV]
    meta = _meta(state_dataset, "local/mw_state_returns")
    np.testing.assert_allclose(np.asarray(normalizer.stats[ENV]["mean"]), np.asarray(meta.stats[ENV]["mean"]), rtol=1e-5)
    # The preprocessor standardises it (the raw values sit around 10).
    x = torch.as_tensor(np.asarray(meta.stats[ENV]["mean"]), dtype=torch.float32)[None]
    normalised = pre({STATE: torch.zeros(1, STATE_DIM), ENV: x, "task": [TASK]})[ENV]
    assert normalised.abs().max() < 1e-4
    ds = LeRobotDataset("local/mw_state_returns", root=state_dataset)
    episodes = episode_values(critic, pre, ds)
    assert len(episodes) == meta.total_episodes
    assert all(np.isfinite(ep.values).all() and len(ep.values) == len(ep.returns) for ep in episodes)


def test_env_state_of_another_size_is_refused(trained_state_critic, tmp_path):
    from lerobot_wcm.critic.inputs import check_frames
    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.values import check_dataset_fits_critic

    critic, _ = load_critic(trained_state_critic, device="cpu")
    other = _write_state_dataset(tmp_path, "local/mw_state9", env_dim=9, n_episodes=2, length=4)
    with pytest.raises(ValueError, match=rf"{ENV}.*\[17\].*\[9\]"):
        check_dataset_fits_critic(critic, _meta(other, "local/mw_state9_returns").features)
    with pytest.raises(ValueError, match=rf"{ENV}.*environment-state vector"):
        check_frames(critic.config, ENV, torch.zeros(2, 9))
