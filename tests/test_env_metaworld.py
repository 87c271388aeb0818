"""`--env.type=metaworld_wcm`: LeRobot's env factory builds it, its observation is the current frame
only, action repeat and episode length are what the config says, scripted demos are deterministic,
and LeRobot's own `lerobot-eval` runs a policy trained on its features."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")
pytest.importorskip("metaworld")

import lerobot_policy_wcm  # noqa: F401  (registers the plugin, as LeRobot's discovery does)
from lerobot_wcm.envs.metaworld import (
    ENV_STATE_DIM,
    MetaWorldWCMEnv,
    MetaWorldWCMGymEnv,
    dataset_features,
    scripted_episodes,
    split_obs,
)


def test_make_env_builds_a_seeded_vector_env_of_current_frame_observations():
    from lerobot.envs.factory import make_env, make_env_config

    cfg = make_env_config("metaworld_wcm", task="metaworld-reach-v3", episode_length=7)
    assert cfg.task == "reach-v3" and cfg.fps == 20
    vec = make_env(cfg, n_envs=2)["metaworld_wcm"][0]
    try:
        obs, _ = vec.reset(seed=3)
        again, _ = vec.reset(seed=3)
        assert obs["agent_pos"].shape == (2, 4) and obs["environment_state"].shape == (2, ENV_STATE_DIM)
        np.testing.assert_array_equal(obs["environment_state"], again["environment_state"])
        assert not np.allclose(obs["environment_state"][0], obs["environment_state"][1])  # env i: seed + i
        # The same observation as a single env with that seed, split from the raw 39-D one.
        single = MetaWorldWCMGymEnv("reach-v3", episode_length=7)
        one, _ = single.reset(seed=4)
        _, env_state = split_obs(single.raw_obs)
        np.testing.assert_array_equal(one["environment_state"], env_state)
        np.testing.assert_array_equal(obs["environment_state"][1], env_state)
        np.testing.assert_array_equal(env_state[-3:], single.raw_obs[36:39].astype(np.float32))  # the goal
        assert not np.isin(single.raw_obs[18:36], env_state).all()
        single.close()
        assert vec.call("task_description")[0] == "Reach a goal position"  # LeRobot's wording
    finally:
        vec.close()


def test_action_repeat_and_truncation_follow_the_config():
    env = MetaWorldWCMGymEnv("reach-v3", action_repeat=2, episode_length=3)
    env.reset(seed=0)
    for t in range(3):
        _, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        assert env._env.curr_path_length == 2 * (t + 1)  # two control steps per env step
        assert (reward, terminated, info["is_success"]) == (0.0, False, False)
        assert truncated == (t == 2)
    env.close()
    with pytest.raises(ValueError, match="action_repeat must divide 80"):
        MetaWorldWCMEnv(action_repeat=3)
    with pytest.raises(ValueError, match="obs_type must be one of"):
        MetaWorldWCMEnv(obs_type="pixels")
    with pytest.raises(ValueError, match="unknown MetaWorld task 'reach-v9'"):
        MetaWorldWCMGymEnv("reach-v9")


def test_scripted_demos_succeed_terminate_and_are_deterministic():
    cfg = MetaWorldWCMEnv(task="reach-v3", episode_length=40)
    a = scripted_episodes(cfg, [0, 1], noise=0.3)
    b = scripted_episodes(cfg, [0, 1], noise=0.3)
    clean = scripted_episodes(cfg, [0], noise=0.0)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.action, y.action)
        np.testing.assert_array_equal(x.extra["observation.environment_state"], y.extra["observation.environment_state"])
    assert not np.allclose(a[0].action[: len(clean[0])], clean[0].action[: len(a[0])])  # the noise is there
    for ep in [*a, *clean]:
        assert ep.success[-1] and not ep.success[:-1].any()  # the episode ends at its first success
        assert ep.state.shape == (len(ep), 4) and ep.extra["observation.environment_state"].shape == (len(ep), 17)
    feats = dataset_features(cfg)
    assert feats["observation.environment_state"]["shape"] == [17] and "observation.image" not in feats


@pytest.mark.slow
def test_lerobot_eval_runs_a_policy_trained_on_the_env_features(tmp_path):
    """The recipe a user follows: demos -> LeRobotDataset -> lerobot-train -> lerobot-eval --env.type=metaworld_wcm."""
    from lerobot_wcm.data.datagen.common import write_dataset

    cfg = MetaWorldWCMEnv(task="reach-v3", episode_length=10)
    episodes = scripted_episodes(cfg, [0, 1], noise=0.0)
    data = write_dataset(tmp_path / "demos", "local/demos", cfg.fps, dataset_features(cfg), episodes, 2, {})
    bins = os.path.dirname(sys.executable)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"}
    subprocess.run([
        f"{bins}/lerobot-train", "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.use_vae=false", "--policy.dim_model=16", "--policy.n_heads=2", "--policy.dim_feedforward=32",
        "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1", "--policy.chunk_size=4",
        "--policy.n_action_steps=2", "--dataset.repo_id=local/demos", f"--dataset.root={data}",
        f"--output_dir={tmp_path / 'train'}", "--steps=2", "--batch_size=4", "--num_workers=0",
        "--save_freq=2", "--wandb.enable=false",
    ], check=True, env=env)  # fmt: skip
    policy = tmp_path / "train" / "checkpoints" / "last" / "pretrained_model"
    subprocess.run([
        f"{bins}/lerobot-eval", f"--policy.path={policy}", "--policy.device=cpu", "--env.type=metaworld_wcm",
        "--env.task=reach-v3", "--env.episode_length=10", "--eval.n_episodes=2", "--eval.batch_size=2",
        f"--output_dir={tmp_path / 'eval'}",
    ], check=True, env=env)  # fmt: skip
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2
    assert torch.tensor(info["overall"]["pc_success"]).isfinite()
