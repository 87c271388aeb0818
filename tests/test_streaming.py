"""The streaming critic gives the full recomputation's values, and resets per env."""

from __future__ import annotations

import pytest
import torch
from test_model import make_critic

from lerobot_wcm.critic.streaming import StreamingCritic

CAM, STATE = "observation.images.front", "observation.state"


def _episode(t: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {CAM: torch.rand(t, 3, 32, 32, generator=g), STATE: torch.randn(t, 4, generator=g)}


def _full_values(critic, ep: dict, task: str) -> torch.Tensor:
    """V_t for every t from its padded K-window, the way LeRobot's delta indices build it."""
    k, t = critic.config.n_obs_steps, len(ep[STATE])
    idx = (torch.arange(t)[:, None] + torch.arange(1 - k, 1)[None]).clamp(min=0)  # [T, K]
    pad = (torch.arange(t)[:, None] + torch.arange(1 - k, 1)[None]) < 0
    batch = {key: v[idx] for key, v in ep.items()}
    batch.update({f"{CAM}_is_pad": pad, f"{STATE}_is_pad": pad, "task": [task] * t})
    return critic.compute_reward(batch)


@pytest.mark.parametrize("k", [1, 3])
def test_streaming_equals_full_recomputation_and_resets_per_env(k, trunk_flags):
    critic = make_critic(n_obs_steps=k, **trunk_flags)
    tasks = ["reach the red target", "reach the blue target"]
    # Env 0 runs one episode of 7 steps; env 1 runs episodes of 3 and 4 steps (auto-reset).
    env0 = _episode(7, seed=1)
    env1a, env1b = _episode(3, seed=2), _episode(4, seed=3)
    env1 = {key: torch.cat([env1a[key], env1b[key]]) for key in env0}
    expected0 = _full_values(critic, env0, tasks[0])
    expected1 = torch.cat([_full_values(critic, env1a, tasks[1]), _full_values(critic, env1b, tasks[1])])

    stream = StreamingCritic(critic, num_envs=2)
    got = []
    for t in range(7):
        obs = {key: torch.stack([env0[key][t], env1[key][t]]) for key in env0}
        first = torch.tensor([t == 0, t in (0, 3)])
        got.append(stream.step(obs, tasks, first=first))
    got = torch.stack(got)  # [T, N]
    assert torch.allclose(got[:, 0], expected0, atol=1e-5)
    assert torch.allclose(got[:, 1], expected1, atol=1e-5)


def test_without_reset_the_history_carries_over():
    critic = make_critic()
    ep = _episode(4, seed=0)
    stream = StreamingCritic(critic, num_envs=1)
    for t in range(4):
        v_carry = stream.step({key: v[t : t + 1] for key, v in ep.items()}, "reach the red target")
    stream.reset()
    v_fresh = stream.step({key: v[3:4] for key, v in ep.items()}, "reach the red target")
    assert not torch.allclose(v_carry, v_fresh)


def test_missing_camera_is_a_clear_error():
    stream = StreamingCritic(make_critic(), num_envs=1)
    with pytest.raises(KeyError, match="the critic reads"):
        stream.step({STATE: torch.zeros(1, 4)}, "reach the red target")


def _frame(seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {CAM: torch.rand(2, 3, 32, 32, generator=g), STATE: torch.randn(2, 4, generator=g)}


@pytest.mark.parametrize(
    ("key", "bad", "match"),
    [
        (CAM, lambda x: torch.rand(2, 3, 64, 64), r"observation\.images\.front: .*\[3, 32, 32\], got \[2, 3, 64, 64\]"),
        (CAM, lambda x: x[:, :1], r"observation\.images\.front: .*\[3, 32, 32\], got \[2, 1, 32, 32\].*3-channel"),
        (CAM, lambda x: x * 255, r"observation\.images\.front: float images must be in \[0, 1\]"),
        (CAM, lambda x: x[:, None], r"observation\.images\.front has shape \(2, 1, 3, 32, 32\); step takes one frame per env"),
        (STATE, lambda x: torch.randn(2, 6), r"observation\.state: .*\[4\], got \[2, 6\]"),
    ],
    ids=["64px", "1-channel", "float-0-255", "time-axis", "state-6"],
)
def test_step_refuses_observations_unlike_the_training_data_and_keeps_its_history(key, bad, match):
    critic = make_critic()
    stream, reference = StreamingCritic(critic, num_envs=2), StreamingCritic(critic, num_envs=2)
    for s in range(2):
        stream.step(_frame(s), "reach the red target")
        reference.step(_frame(s), "reach the red target")
    obs = _frame(2)
    with pytest.raises(ValueError, match=match):
        stream.step(dict(obs, **{key: bad(obs[key])}), "reach the red target", first=torch.tensor([True, True]))
    # The refused step neither reset nor advanced the history.
    assert torch.equal(stream.step(obs, "reach the red target"), reference.step(obs, "reach the red target"))


def test_step_on_uint8_frames_equals_step_on_the_same_frames_in_0_1():
    critic = make_critic()
    on_uint8, on_float = StreamingCritic(critic, num_envs=2), StreamingCritic(critic, num_envs=2)
    for s in range(4):
        obs = _frame(s)
        u8 = (obs[CAM] * 255).round().to(torch.uint8)
        v_uint8 = on_uint8.step(dict(obs, **{CAM: u8}), "reach the red target")
        v_float = on_float.step(dict(obs, **{CAM: u8.float() / 255}), "reach the red target")
        assert torch.equal(v_uint8, v_float), s
