"""``--env.type=metaworld_wcm``: MetaWorld as the plugin's generator records it, as a LeRobot env.

LeRobot's own ``--env.type=metaworld`` steps at 80 Hz, renders 480 px frames on every step (about
25 ms each on a CPU, against 0.3 ms for the physics) and exposes only the hand (``agent_pos``: hand
xyz and gripper), so a policy must see the object in the image. This config is the same simulator
with the choices in one documented place:

- ``action_repeat``: MetaWorld control steps per env step (the action is held; the env stops early
  at a success). fps = 80 / action_repeat; the default 4 gives the generator's 20 fps.
- ``obs_type``: ``state`` (no rendering: ``agent_pos`` and ``environment_state``),
  ``pixels_agent_pos`` (the image and ``agent_pos``: exactly what ``make-dataset metaworld`` records) or
  ``pixels_state`` (all three). The image is ``pixels[camera]``, ``image_size`` px, flipped as LeRobot
  flips the ``corner*`` views; LeRobot maps it to ``observation.images.<camera>``.
- ``episode_length``: env steps per episode (truncation); a success terminates.

The observation is the **current frame only**: ``agent_pos`` (hand xyz, gripper: the generator's
``observation.state``) and ``environment_state`` (the objects' positions and quaternions, 14 D, then
the goal, 3 D). MetaWorld's raw 39-D observation also repeats the previous frame (18:36); that half is
dropped, so velocities and progress are not observed: a partially observed task, which is where a
critic with history can help. ``info["is_success"]`` is the env's own success flag.

Reset states are drawn by MetaWorld from the env's seeded generator (``reset(seed=...)``; the vector
env seeds env i with seed + i), so the same seeds give the same episodes. A caller that keys reset
states itself (``collect-rollouts``) sets ``env.reset_key`` (a numpy seed list; per sub-env with
``VectorEnv.set_attr``): the next reset draws from ``numpy.random.default_rng(reset_key)``, as the
generator does, and clears it. The raw 39-D observation of the last step is kept in ``env.raw_obs`` for
MetaWorld's scripted policies.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig

from lerobot_wcm.data.datagen import metaworld as mw
from lerobot_wcm.data.datagen.common import Episode
from lerobot_wcm.data.datagen.metaworld import ACTION_DIM, AGENT_POS_DIM, ENV_STATE_DIM, OBS_TYPES

_DEMO_NOISE_STREAM = 4  # numpy seed-list tag of scripted_episodes' action noise (the generator uses 1-3)


def split_obs(raw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(agent_pos [4], environment_state [17]) of MetaWorld's raw 39-D observation, current frame only."""
    return mw.proprio(raw), mw.environment_state(raw)


class MetaWorldWCMGymEnv(gym.Env):
    """One MetaWorld v3 task with action repeat and current-frame observations (module docstring)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"]}

    def __init__(self, task: str, action_repeat: int = 4, episode_length: int = 60, obs_type: str = "state",
                 image_size: int = 64, camera: str = "corner2"):  # fmt: skip
        if task not in mw.valid_tasks():
            raise ValueError(f"unknown MetaWorld task {task!r}; valid: {', '.join(mw.valid_tasks())}")
        self.task, self.action_repeat, self.episode_length = task, action_repeat, episode_length
        self.obs_type, self.camera = obs_type, camera
        self.metadata = {**self.metadata, "render_fps": mw.CONTROL_HZ // action_repeat}
        self.task_description = mw.task_instruction(task)
        self._env = mw._make_env(task, camera, image_size)
        box = functools.partial(spaces.Box, -np.inf, np.inf, dtype=np.float32)
        obs: dict[str, spaces.Space] = {"agent_pos": box(shape=(AGENT_POS_DIM,))}
        if mw.has_env_state(obs_type):
            obs["environment_state"] = box(shape=(ENV_STATE_DIM,))
        if mw.has_pixels(obs_type):
            obs["pixels"] = spaces.Dict({camera: spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)})
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self._max_episode_steps = episode_length  # what lerobot-eval reads as its rollout length
        self.raw_obs: np.ndarray | None = None
        self.reset_key: list[int] | None = None
        self.rand_vec: np.ndarray | None = None
        self._t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        agent_pos, env_state = split_obs(self.raw_obs)
        out: dict[str, Any] = {"agent_pos": agent_pos}
        if mw.has_env_state(self.obs_type):
            out["environment_state"] = env_state
        if mw.has_pixels(self.obs_type):
            out["pixels"] = {self.camera: mw._render(self._env, self.camera)}
        return out

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        rng = self.np_random if self.reset_key is None else np.random.default_rng(self.reset_key)
        self.reset_key = None
        self.rand_vec = mw._draw_reset(self._env, rng)  # the reset state (object / goal positions)
        self.raw_obs = mw._reset(self._env, self.rand_vec, self.episode_length * self.action_repeat)
        self._t = 0
        return self._obs(), {"is_success": False}

    def step(self, action: np.ndarray):
        action = np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)
        success = False
        with warnings.catch_warnings():
            # MetaWorld raises when stepped past max_path_length; truncation below comes first.
            warnings.simplefilter("ignore")
            for _ in range(self.action_repeat):
                self.raw_obs, _, _, _, info = self._env.step(action)
                success = bool(info["success"])
                if success:
                    break
        self._t += 1
        truncated = not success and self._t >= self.episode_length
        return self._obs(), float(success), success, truncated, {"is_success": success}

    def render(self) -> np.ndarray:
        return mw._render(self._env, self.camera)

    def close(self) -> None:
        self._env.close()


def _make(kwargs: dict[str, Any]) -> MetaWorldWCMGymEnv:  # module level: AsyncVectorEnv pickles it
    return MetaWorldWCMGymEnv(**kwargs)


@EnvConfig.register_subclass("metaworld_wcm")
@dataclass
class MetaWorldWCMEnv(EnvConfig):
    """``--env.type=metaworld_wcm --env.task=drawer-open-v3 [--env.obs_type=state] [--env.action_repeat=4]``
    (module docstring)."""

    task: str = "drawer-open-v3"
    action_repeat: int = 4
    episode_length: int = 60
    obs_type: str = "state"
    image_size: int = 64
    camera: str = "corner2"
    fps: int = 0  # derived: 80 / action_repeat
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {
            "action": "action",
            "agent_pos": "observation.state",
            "environment_state": "observation.environment_state",
        }
    )

    def __post_init__(self):
        if self.obs_type not in OBS_TYPES:
            raise ValueError(f"--env.obs_type must be one of {OBS_TYPES}, got {self.obs_type!r}")
        if self.action_repeat < 1 or mw.CONTROL_HZ % self.action_repeat:
            raise ValueError(f"--env.action_repeat must divide {mw.CONTROL_HZ}, got {self.action_repeat}")
        if self.episode_length < 1:
            raise ValueError(f"--env.episode_length must be >= 1, got {self.episode_length}")
        self.task = self.task.removeprefix("metaworld-")  # LeRobot's task names carry the suite prefix
        self.fps = mw.CONTROL_HZ // self.action_repeat
        self.features = {
            "action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,)),
            "agent_pos": PolicyFeature(FeatureType.STATE, (AGENT_POS_DIM,)),
        }
        if mw.has_env_state(self.obs_type):
            self.features["environment_state"] = PolicyFeature(FeatureType.ENV, (ENV_STATE_DIM,))
        if mw.has_pixels(self.obs_type):
            pixels = f"pixels/{self.camera}"
            self.features[pixels] = PolicyFeature(FeatureType.VISUAL, (self.image_size, self.image_size, 3))
            self.features_map[pixels] = mw.image_key(self.camera)

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task, "action_repeat": self.action_repeat, "episode_length": self.episode_length,
            "obs_type": self.obs_type, "image_size": self.image_size, "camera": self.camera,
        }  # fmt: skip

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        from gymnasium.vector import AutoresetMode

        fns = [functools.partial(_make, self.gym_kwargs) for _ in range(n_envs)]
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP, context="forkserver")
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=AutoresetMode.SAME_STEP)
        return {self.type: {0: vec}}


def scripted_episodes(cfg: MetaWorldWCMEnv, seeds: list[int], noise: float = 0.0) -> list[Episode]:
    """MetaWorld's scripted policy in this env, one episode per reset seed, recorded as this env's
    LeRobot features (``observation.state`` = agent_pos, ``observation.environment_state``).

    ``noise``: std of Gaussian action noise (action units, before clipping), drawn from the episode's
    seed, so the same seeds give the same episodes. Kind ``success`` (the scripted demonstration);
    whether it succeeded is the env's ``next.success``.
    """
    from metaworld import policies

    env = MetaWorldWCMGymEnv(**cfg.gym_kwargs)
    policy = getattr(policies, mw._policy_class_name(cfg.task))()
    episodes = []
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            rng = np.random.default_rng([seed, _DEMO_NOISE_STREAM])
            rows: dict[str, list] = {"agent_pos": [], "environment_state": [], "action": [], "success": []}
            images = []
            done = False
            while not done:
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
                    action = policy.get_action(env.raw_obs) + noise * rng.normal(size=ACTION_DIM)
                action = np.clip(action, -1.0, 1.0).astype(np.float32)
                rows["agent_pos"].append(obs["agent_pos"])
                if "environment_state" in obs:
                    rows["environment_state"].append(obs["environment_state"])
                if "pixels" in obs:
                    images.append(obs["pixels"][cfg.camera])
                obs, _, terminated, truncated, info = env.step(action)
                rows["action"].append(action)
                rows["success"].append(info["is_success"])
                done = terminated or truncated
            episodes.append(Episode(
                task=env.task_description, kind="success", reset_id=seed,
                images={mw.image_key(cfg.camera): np.stack(images)} if images else {},
                state=np.stack(rows["agent_pos"]), action=np.stack(rows["action"]),
                success=np.array(rows["success"]),
                extra={"observation.environment_state": np.stack(rows["environment_state"])}
                if rows["environment_state"] else {},
            ))  # fmt: skip
    finally:
        env.close()
    return episodes


def dataset_features(cfg: MetaWorldWCMEnv) -> dict:
    """The LeRobotDataset features of :func:`scripted_episodes` (and of this env's rollouts)."""
    return mw.dataset_features(cfg.camera, cfg.image_size, cfg.obs_type)
