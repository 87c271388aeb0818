"""Vector envs from LeRobot's env factory as the plugin's loops step them, and the observation/action
path of ``lerobot-eval`` (shared by ``train-onpolicy`` and ``collect-rollouts``).

- :func:`make_vector_env`: the env of ``make_env(env_cfg)`` (first suite, first task) rebuilt with
  ``AutoresetMode.SAME_STEP`` (an ended episode's real final observation arrives in
  ``infos["final_obs"]``), each sub-env wrapped in :class:`ChunkGate`.
- ``ChunkGate``: a sub-env stepped with an all-NaN action is held (its cached observation, reward 0,
  no simulator work). The plugin's loops step every env in lockstep and hold the ones whose episode
  ended until the others are done (a PPO chunk; a batch of rollouts). LeRobot's eval path does this
  with ``FreezeAfterEpisodeEnd`` (which ``_LazyAsyncVectorEnv`` adds); the gate needs no reset marker.
- :class:`Pipeline`: env observation -> ``preprocess_observation`` -> task strings -> env
  preprocessor -> policy preprocessor; normalised actions -> policy postprocessor -> env postprocessor.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from torch import Tensor

logger = logging.getLogger(__name__)

ACTION = "action"


def _chunk_gate_cls():
    import gymnasium as gym

    class ChunkGate(gym.Wrapper):
        """Holds a sub-env for the rest of a chunk after its episode ended: a step with an all-NaN
        action returns the cached observation (the next episode's first, after the vector env's
        SAME_STEP autoreset) with reward 0 and no simulator work."""

        def __init__(self, env):
            super().__init__(env)
            self._obs = None

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self._obs = obs
            return obs, info

        def step(self, action):
            if np.isnan(np.asarray(action, dtype=np.float64)).all():
                return self._obs, 0.0, False, False, {}
            obs, reward, terminated, truncated, info = self.env.step(action)
            self._obs = obs
            return obs, reward, terminated, truncated, info

    return ChunkGate


def make_vector_env(
    env_cfg: Any, num_envs: int, use_async: bool = False, max_episode_steps: int | None = None
):
    """The env of ``make_env(env_cfg)`` (first suite, first task) rebuilt with SAME_STEP autoreset,
    each sub-env in :class:`ChunkGate` (and ``TimeLimit`` when ``max_episode_steps``)."""
    import gymnasium as gym
    from lerobot.envs.factory import make_env

    envs = make_env(env_cfg, n_envs=num_envs, use_async_envs=False)
    suite = next(iter(envs.values()))
    vec = next(iter(suite.values()))
    if len(envs) > 1 or len(suite) > 1:
        logger.warning("The env config makes several suites/tasks; training on the first one only.")
    fns = getattr(vec, "env_fns", None) or getattr(vec, "_env_fns", None)
    if fns is None:
        raise ValueError(f"Cannot read the env factories of {type(vec).__name__} to rebuild it for PPO")
    for other in suite.values():
        other.close()
    gate = _chunk_gate_cls()

    def wrap(fn):
        def build():
            env = fn()
            if max_episode_steps is not None:
                env = gym.wrappers.TimeLimit(env, max_episode_steps)
            return gate(env)

        return build

    cls = gym.vector.AsyncVectorEnv if use_async and num_envs > 1 else gym.vector.SyncVectorEnv
    return cls([wrap(fn) for fn in fns], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


def step_successes(info: dict[str, Any], ended: np.ndarray) -> np.ndarray:
    """[N] bool: each env's ``is_success`` after a vector step. Under SAME_STEP autoreset an env
    whose episode ended reports its next episode's reset info, so its own flag is in ``final_info``."""
    n = len(ended)
    success = np.asarray(info.get("is_success", np.zeros(n, dtype=bool)), dtype=bool)
    if "final_info" in info and ended.any():
        final = np.asarray(info["final_info"].get("is_success", np.zeros(n, dtype=bool)), dtype=bool)
        success = np.where(ended, final, success)
    return success


def task_strings(vec, n: int) -> list[str]:
    for attr in ("task_description", "task"):
        try:
            return [str(t) for t in vec.call(attr)]
        except (AttributeError, NotImplementedError):
            continue
    return [""] * n


class Pipeline:
    """Env observation → the policy's preprocessed batch; normalised chunk → env actions (as lerobot-eval)."""

    def __init__(self, pre, post, env_pre, env_post, tasks: list[str]):
        self.pre, self.post, self.env_pre, self.env_post, self.tasks = pre, post, env_pre, env_post, tasks

    def batch(self, obs: dict[str, Any], rows: list[int] | None = None) -> dict[str, Any]:
        from lerobot.envs.utils import preprocess_observation

        observation = preprocess_observation(obs)
        tasks = self.tasks if rows is None else [self.tasks[i] for i in rows]
        observation["task"] = list(tasks)
        return self.pre(self.env_pre(observation))

    def actions(self, chunk: Tensor) -> np.ndarray:
        n, c, a = chunk.shape
        action = self.post(chunk.reshape(n * c, a))
        action = self.env_post({ACTION: action})[ACTION]
        return action.reshape(n, c, -1).detach().cpu().numpy()


def stack_obs(items: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in items[0]:
        if isinstance(items[0][key], dict):
            out[key] = stack_obs([x[key] for x in items])
        else:
            out[key] = np.stack([np.asarray(x[key]) for x in items])
    return out
