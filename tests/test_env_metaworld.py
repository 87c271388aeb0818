"""`--env.type=metaworld_wcm`: LeRobot's env factory builds it, its observation is the current frame
only, action repeat and episode length are what the config says, scripted demos are deterministic,
and `train-onpolicy` runs on it."""

from __future__ import annotations

import json
import os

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


def test_train_onpolicy_runs_on_the_state_env(tmp_path):
    """A tiny state-only ACT on the demos' features, 1 PPO iteration on `--env.type=metaworld_wcm`: the
    critic reads the 4 + 17 normalised state features and the checkpoint reloads (LeRobot's eval on
    this env is in tests/test_rollouts.py, on the generator's pixels)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config, make_pre_post_processors

    from lerobot_wcm.rl.onpolicy import train as T

    inputs = {"observation.state": PolicyFeature(FeatureType.STATE, (4,)),
              "observation.environment_state": PolicyFeature(FeatureType.ENV, (ENV_STATE_DIM,))}  # fmt: skip
    cfg = make_policy_config(
        "act", dim_model=16, n_heads=2, dim_feedforward=32, n_encoder_layers=1, n_decoder_layers=1,
        chunk_size=4, n_action_steps=2, use_vae=False, device="cpu", input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (4,))},
    )  # fmt: skip
    stats = {k: {"mean": torch.zeros(f.shape), "std": torch.ones(f.shape)}
             for k, f in {**inputs, **cfg.output_features}.items()}  # fmt: skip
    policy_path = tmp_path / "act"
    get_policy_class("act")(cfg).save_pretrained(policy_path)
    for processor in make_pre_post_processors(cfg, dataset_stats=stats):
        processor.save_pretrained(policy_path)
    stats_out = T.main([
        f"--policy.path={policy_path}", "--env.type=metaworld_wcm", "--env.task=reach-v3", "--env.episode_length=6",
        "--critic.type=wcm", "--critic.dim=16", "--critic.n_heads=2", "--critic.n_layers=1", "--num_envs=2",
        "--rollout_steps=4", "--iterations=1", "--update_epochs=1", f"--output_dir={tmp_path / 'out'}",
    ])  # fmt: skip
    assert stats_out is None
    log = [json.loads(x) for x in (tmp_path / "out" / "logs.jsonl").read_text().splitlines()]
    assert log[0]["env_steps"] == 2 * 4 * 2 and log[0]["episodes"] >= 2  # 6-step episodes end inside
    critic_cfg = json.loads((tmp_path / "out" / "checkpoints/last/critic/config.json").read_text())
    assert critic_cfg["feature_dim"] == 4 + ENV_STATE_DIM
