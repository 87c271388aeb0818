"""Deterministic MetaWorld episodes for critic training and benchmarking, written as a LeRobotDataset v3.

For every task, `episodes_per_kind` episodes of each kind in `EPISODE_KINDS` (DESIGN §5):

- ``success``: the task's scripted policy (``metaworld.policies``).
- ``near_success``: the scripted policy steered to a perturbed object/goal position, so the hand
  approaches the scene but misses.
- ``random``: piecewise-constant random end-effector and gripper actions.
- ``stall``: the scripted policy from the same reset state as a ``success`` episode (same
  ``reset_id``), frozen with a little jitter from a random step on.

With ``demo_noise=[σ_1, ...]``, each group also holds one ``noisy`` episode per level: the scripted
policy from the success's reset state with Gaussian action noise of std σ_j (action units, before
clipping), so that a buffer holds demonstrations that succeed quickly, slowly, barely or not at all
from the same start: the mixed-quality data a critic has to rank (the paper's SFT buffer).

``obs_type`` is the ``--env.type=metaworld_wcm`` observation the dataset records: ``pixels_agent_pos``
(the default: the camera image and the 4-D hand state), ``state`` (no rendering: the hand state and
``observation.environment_state``, the objects' and goal's 17-D current-frame positions; about 20x
cheaper to generate and to train on) or ``pixels_state`` (all three).

The success column comes from the environment (``info["success"]``) only. An episode ends on its
first success frame or after ``max_steps`` frames. ``near_success`` and ``stall`` attempts are first
run without rendering (cheap) and re-drawn, up to a few times, while they would succeed; the chosen
attempt is then replayed with rendering. MuJoCo is deterministic, so the replay has the same outcome.
Every random draw is seeded from (seed, reset_id, kind, attempt), so the dataset does not depend
on `num_workers` or on which process simulated which episode.

Frame t holds o_t (image and proprioception), the action a_t taken from it, and
``next.success`` = the environment's success flag after a_t. Each action is held for
``action_repeat`` MetaWorld control steps (80 Hz: frame_skip 5 x 2.5 ms), and one frame is recorded
per action, so the dataset fps is 80 / action_repeat and timestamps are physical seconds. At 80 Hz
consecutive 64 px frames differ by less than a pixel (the hand moves at most 1 cm per step), which
leaves the world head nothing to predict and a K=3 history only 25 ms of context; the default of
4 (20 fps) gives both something to see. The scripted policies are P-controllers whose gains stay
stable under a 4-step hold. The camera image follows LeRobot's MetaWorld env: ``corner2`` is moved closer
and the upside-down ``corner*`` cameras are rotated by 180 degrees.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import itertools
import json
import logging
import multiprocessing
import os
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_wcm.constants import EPISODE_KINDS, NOISY_KIND
from lerobot_wcm.data.datagen.common import Episode, episode_features, write_dataset
from lerobot_wcm.data.hub import HubFlags, publish

logger = logging.getLogger(__name__)

CONTROL_HZ = 80  # MetaWorld's env.step rate
# What a frame records (the observation types of --env.type=metaworld_wcm).
OBS_TYPES = ("state", "pixels_agent_pos", "pixels_state")
ENV_STATE_KEY = "observation.environment_state"
AGENT_POS_DIM, ENV_STATE_DIM, ACTION_DIM = 4, 17, 4
# Cameras of MetaWorld's shared scene (metaworld/assets/objects/assets/xyz_base.xml).
CAMERAS = ("corner", "corner2", "corner3", "topview", "behindGripper", "gripperPOV")
# near_success / stall attempts drawn before giving up and keeping one that succeeds.
MAX_ATTEMPTS = 5
# Every kind the generator writes, in the order that gives each its index in the actor seeds
# (fixed: appending keeps the seeds, hence the episodes, of datasets made before).
GENERATED_KINDS = (*EPISODE_KINDS, NOISY_KIND)
# near_success: distance (m) by which the object and goal positions the policy reads are shifted.
# Below ~4 cm the scripted policies still succeed most of the time; above ~10 cm the hand no
# longer gets near the object. Each redraw widens the range by half (large buttons, handles and
# doors still succeed at 10 cm).
NEAR_OFFSET_RANGE = (0.05, 0.10)
STALL_JITTER = 0.05  # action units; 0.05 moves the hand by about 0.5 mm per step
# Policy class names that do not follow "Sawyer<CamelTaskName>Policy".
_POLICY_NAME_OVERRIDES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}

# Separate random streams for reset states and actors (numpy seed lists that differ only by
# trailing zeros give the same stream, so a tag goes first). `collect-rollouts` draws its reset
# states from a third one, so rollouts never start from the generated episodes' states.
_RESET_STREAM, _ACTOR_STREAM, ROLLOUT_STREAM = 1, 2, 3

# (39-D env observation, the frame's rendered image or None when not rendering) -> action.
# Only a learned policy looks at the image; the scripted actors read the observation.
Actor = Callable[[np.ndarray, np.ndarray | None], np.ndarray]


@dataclass
class MetaWorldGenConfig(HubFlags):
    """What to generate. The same config and seed always give the same dataset."""

    output_dir: Path
    # MetaWorld v3 task names (see `valid_tasks()`).
    tasks: list[str] = field(default_factory=lambda: ["drawer-open-v3", "button-press-v3", "door-open-v3"])
    # Episodes of each kind per task. DESIGN §5: about 150 per kind avoids critics memorising
    # each configuration's outcome; the default is sized for a demo of a few minutes.
    episodes_per_kind: int = 10
    image_size: int = 64
    # One of CAMERAS. corner2 is the view of LeRobot's MetaWorld env.
    camera: str = "corner2"
    # One of OBS_TYPES: what each frame records (module docstring).
    obs_type: str = "pixels_agent_pos"
    # Action-noise stds of the `noisy` demonstrations: one episode per level and group (none by default).
    demo_noise: list[float] = field(default_factory=list)
    seed: int = 0
    # Frames per episode at most; failures run to it. With action_repeat=4, scripted successes
    # take 14-30 frames on the default tasks.
    max_steps: int = 60
    # MetaWorld control steps per recorded frame (the action is held); fps = 80 / action_repeat.
    action_repeat: int = 4
    # stall: the freeze step is drawn uniformly in this fraction [lo, hi) of the paired success
    # episode's length. The default spreads freezes over the whole approach, so at the
    # mid-episode AUROC step most stalls have not frozen yet; (0.2, 0.5) freezes each one in
    # the first half of its success, about where auroc_50 looks (half the median success length).
    stall_freeze_range: tuple[float, float] = (0.2, 0.8)
    repo_id: str = "local/wcm_metaworld"
    # Processes that simulate and render while the main process writes; 0 = all in-process.
    # The output does not depend on it.
    num_workers: int = 0


@dataclass
class _Rollout:
    states: list[np.ndarray]
    actions: list[np.ndarray]
    images: list[np.ndarray]
    successes: list[bool]
    env_states: list[np.ndarray] = field(default_factory=list)

    @property
    def success(self) -> bool:
        return bool(self.successes) and self.successes[-1]

    def to_episode(self, task: str, kind: str, reset_id: int, image_key: str, obs_type: str = "pixels_agent_pos") -> Episode:
        """The dataset episode, with the columns `obs_type` records."""
        return Episode(
            task=task_instruction(task),
            kind=kind,
            reset_id=reset_id,
            images={image_key: np.stack(self.images)} if has_pixels(obs_type) else {},
            state=np.stack(self.states),
            action=np.stack(self.actions),
            success=np.array(self.successes),
            extra={ENV_STATE_KEY: np.stack(self.env_states)} if has_env_state(obs_type) else {},
        )


def has_pixels(obs_type: str) -> bool:
    return obs_type != "state"


def has_env_state(obs_type: str) -> bool:
    return obs_type != "pixels_agent_pos"


def fps(cfg: MetaWorldGenConfig) -> int:
    return CONTROL_HZ // cfg.action_repeat


def valid_tasks() -> list[str]:
    """MetaWorld v3 task names that have a scripted policy."""
    from metaworld import policies
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return [t for t in ALL_V3_ENVIRONMENTS if hasattr(policies, _policy_class_name(t))]


@functools.cache
def _lerobot_task_descriptions() -> dict[str, str]:
    """LeRobot's MetaWorld task descriptions (read once per process)."""
    import importlib.resources

    table = importlib.resources.files("lerobot") / "envs" / "metaworld_config.json"
    try:
        return json.loads(table.read_text())["TASK_DESCRIPTIONS"]
    except (OSError, KeyError, ValueError):
        return {}


def task_instruction(task: str) -> str:
    """Natural-language instruction for a task: LeRobot's MetaWorld wording, else from the name."""
    # Same strings as LeRobot's MetaWorld env, so that evaluation there sees the training text.
    descriptions = _lerobot_task_descriptions()
    if task in descriptions:
        return descriptions[task]
    return task.removesuffix("-v3").replace("-", " ").capitalize()


def _policy_class_name(task: str) -> str:
    camel = "".join(part.capitalize() for part in task.split("-"))
    return _POLICY_NAME_OVERRIDES.get(task, f"Sawyer{camel}Policy")


def _make_env(task: str, camera: str, size: int) -> Any:
    """A goal-observable MetaWorld env whose reset state we set ourselves, with cheap rendering."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must precede the first mujoco import
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    env = ALL_V3_ENVIRONMENTS[task](render_mode="rgb_array", camera_name=camera, width=size, height=size)
    # What metaworld's goal-observable wrapper does, minus its global-RNG reset: the scripted
    # policies of goal-directed tasks read the goal from the observation.
    env._partially_observable = False
    del env.sawyer_observation_space  # cached property that depends on _partially_observable
    env._set_task_called = True
    env._freeze_rand_vec = True  # reset() uses _last_rand_vec, which we draw per reset_id
    # Shadows and multisampling make offscreen rendering about 6x slower on Mesa, and the
    # reflection pass costs another ~40% while changing no pixel of the default views.
    env.model.vis.quality.shadowsize = 0
    env.model.vis.quality.offsamples = 0
    env.model.light_castshadow[:] = 0
    env.model.mat_reflectance[:] = 0
    if camera == "corner2":
        env.model.cam_pos[2] = [0.75, 0.075, 0.7]  # LeRobot's MetaWorld env view
    return env


def _draw_reset(env: Any, rng: np.random.Generator) -> np.ndarray:
    """Let the env draw a reset state from `rng`; return its random vector (object/goal positions)."""
    # Some envs (reach, push, pick-place...) re-draw in reset_model until object and goal are far
    # enough apart; with a frozen vector drawn by us, an invalid one would loop forever.
    env._freeze_rand_vec, env.seeded_rand_vec, env.np_random = False, True, rng
    env.reset()
    env._freeze_rand_vec = True
    return env._last_rand_vec.copy()


def _reset(env: Any, rand_vec: np.ndarray, control_steps: int) -> np.ndarray:
    env._last_rand_vec = np.array(rand_vec, dtype=np.float64)
    env.max_path_length = control_steps
    obs, _ = env.reset()
    return obs


def _render(env: Any, camera: str) -> np.ndarray:
    img = env.render()
    if camera.startswith("corner"):
        img = img[::-1, ::-1]  # these cameras are defined upside down (LeRobot flips corner2 too)
    return np.ascontiguousarray(img)


def proprio(obs: np.ndarray) -> np.ndarray:
    """The recorded `observation.state`: hand xyz and gripper of the current frame."""
    # The 39-D observation repeats the previous frame at 18:36; keep only the current hand state.
    return obs[:AGENT_POS_DIM].astype(np.float32)


def environment_state(obs: np.ndarray) -> np.ndarray:
    """The recorded `observation.environment_state`: objects (14-D) and goal (3-D) of the current frame."""
    obs = np.asarray(obs, dtype=np.float32)
    return np.concatenate([obs[AGENT_POS_DIM:18], obs[36:39]])


def _rollout(env: Any, obs: np.ndarray, actor: Actor, max_steps: int, repeat: int, camera: str | None) -> _Rollout:
    """Run `actor` from `obs` until the first env success or `max_steps` frames; render if `camera`.

    Each action is held for `repeat` control steps, stopping early at a success.
    """
    out = _Rollout([], [], [], [])
    for _ in range(max_steps):
        image = _render(env, camera) if camera is not None else None
        if image is not None:
            out.images.append(image)
        out.states.append(proprio(obs))
        out.env_states.append(environment_state(obs))
        action = np.clip(actor(obs, image), -1.0, 1.0).astype(np.float32)
        for _ in range(repeat):
            obs, _, _, _, info = env.step(action)
            if info["success"]:
                break
        out.actions.append(action)
        out.successes.append(bool(info["success"]))
        if out.successes[-1]:
            break
    return out


# ── Actors. Each is built from its own generator, so that a replay repeats it exactly. ──


def _scripted(policy: Any) -> Actor:
    return lambda obs, image: policy.get_action(obs)


def _noisy(policy: Any, rng: np.random.Generator, noise: float) -> Actor:
    return lambda obs, image: policy.get_action(obs) + noise * rng.normal(size=ACTION_DIM)


def _near_success(policy: Any, rng: np.random.Generator, attempt: int) -> Actor:
    direction = rng.normal(size=3)
    scale = 1.0 + 0.5 * attempt
    offset = scale * rng.uniform(*NEAR_OFFSET_RANGE) * direction / np.linalg.norm(direction)

    def act(obs: np.ndarray, image: np.ndarray | None) -> np.ndarray:
        seen = obs.copy()
        seen[4:7] += offset  # first object (handle, button, puck...): where the policy grasps
        seen[36:39] += offset  # goal position
        return policy.get_action(seen)

    return act


def _random(rng: np.random.Generator) -> Actor:
    state = {"left": 0, "action": np.zeros(4)}

    def act(obs: np.ndarray, image: np.ndarray | None) -> np.ndarray:
        # Hold each random action for 5-15 steps: smooth motion, like a (bad) controller.
        if state["left"] == 0:
            state["action"] = rng.uniform(-1.0, 1.0, size=4)
            state["left"] = int(rng.integers(5, 16))
        state["left"] -= 1
        return state["action"]

    return act


def _stall(policy: Any, rng: np.random.Generator, success_len: int, freeze_range: tuple[float, float]) -> Actor:
    lo, hi = freeze_range
    first = max(1, int(lo * success_len))
    freeze_at = int(rng.integers(first, max(first + 1, int(hi * success_len))))
    state = {"t": 0, "grip": 0.0}

    def act(obs: np.ndarray, image: np.ndarray | None) -> np.ndarray:
        state["t"] += 1
        if state["t"] <= freeze_at:
            action = policy.get_action(obs)
            state["grip"] = float(action[3])
            return action
        # Hold still, keeping the gripper command so a grasped object is not dropped.
        return np.append(rng.normal(0.0, STALL_JITTER, size=3), state["grip"])

    return act


def _validate(cfg: MetaWorldGenConfig) -> None:
    try:
        valid = valid_tasks()
    except ImportError as e:
        raise ImportError(
            "The MetaWorld generator needs `pip install metaworld==3.0.0 mujoco==3.3.7` "
            "(mujoco 4 breaks metaworld 3.0.0) and an EGL/Mesa OpenGL for offscreen rendering."
        ) from e
    unknown = [t for t in cfg.tasks if t not in valid]
    if unknown:
        raise ValueError(f"Unknown MetaWorld task(s) {unknown}. Valid tasks: {', '.join(valid)}")
    if cfg.camera not in CAMERAS:
        raise ValueError(f"Unknown MetaWorld camera {cfg.camera!r}. Valid cameras: {', '.join(CAMERAS)}")
    if cfg.obs_type not in OBS_TYPES:
        raise ValueError(f"--obs_type must be one of {OBS_TYPES}, got {cfg.obs_type!r}")
    if any(not (np.isfinite(s) and s > 0) for s in cfg.demo_noise):
        raise ValueError(f"--demo_noise must list action-noise stds > 0 (e.g. '[0.3,0.6,1.0]'), got {cfg.demo_noise}")
    if (
        not cfg.tasks
        or cfg.episodes_per_kind < 1
        or cfg.max_steps < 2
        or cfg.image_size < 8
        or cfg.num_workers < 0
        or cfg.action_repeat < 1
        or CONTROL_HZ % cfg.action_repeat
    ):
        raise ValueError(
            "Need at least one task, episodes_per_kind >= 1, max_steps >= 2, image_size >= 8, "
            f"num_workers >= 0 and an action_repeat that divides {CONTROL_HZ}; got {cfg}"
        )
    lo, hi = cfg.stall_freeze_range
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(
            f"stall_freeze_range must be [lo, hi] with 0 <= lo < hi <= 1 (fractions of the success "
            f"length), got {list(cfg.stall_freeze_range)}; for example --stall_freeze_range='[0.2,0.5]'"
        )


def _episode(
    env: Any,
    cfg: MetaWorldGenConfig,
    rand_vec: np.ndarray,
    make_actor: Callable,
    seed: list[int],
    attempts: int,
) -> _Rollout:
    """Render an episode from `rand_vec`; with `attempts` > 1, first redraw actors that would succeed.

    `make_actor(rng, attempt)` builds the actor. Attempts are tried without rendering (about 20x
    cheaper); the last one is kept regardless.
    """
    control_steps = cfg.max_steps * cfg.action_repeat
    for attempt in range(attempts):
        if attempt == attempts - 1:
            break
        actor = make_actor(np.random.default_rng([*seed, attempt]), attempt)
        if not _rollout(env, _reset(env, rand_vec, control_steps), actor, cfg.max_steps, cfg.action_repeat, None).success:
            break
    actor = make_actor(np.random.default_rng([*seed, attempt]), attempt)
    camera = cfg.camera if has_pixels(cfg.obs_type) else None
    return _rollout(env, _reset(env, rand_vec, control_steps), actor, cfg.max_steps, cfg.action_repeat, camera)


# The env of the current task in this process. Only one is kept: closing an env whose GL
# context is not the current one fails, and groups come ordered by task anyway.
_ENV: dict[tuple[str, str, int], Any] = {}


def _get_env(task: str, camera: str, size: int, render: bool = True) -> Any:
    if (task, camera, size) not in _ENV:
        _close_envs()
        env = _ENV[(task, camera, size)] = _make_env(task, camera, size)
        if render:
            env.render()  # creates the GL context, and with the first one mujoco's atexit eglTerminate
        # Close our contexts at exit before that eglTerminate runs (atexit is last in, first out).
        atexit.unregister(_close_envs)
        atexit.register(_close_envs)
    return _ENV[(task, camera, size)]


def _close_envs() -> None:
    while _ENV:
        _ENV.popitem()[1].close()


def _generate_group(
    cfg: MetaWorldGenConfig, task: str, first_reset_id: int
) -> list[tuple[str, int, list, _Rollout]]:
    """One episode of each kind for `task`: (kind, reset_id, rand_vec, rollout), in writing order.

    A group depends only on its arguments, so groups can run in any process and order.
    """
    from metaworld import policies

    with warnings.catch_warnings():
        # The scripted policies warn on every step that their gains exceed the action range.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
        env = _get_env(task, cfg.camera, cfg.image_size, render=has_pixels(cfg.obs_type))
        policy = getattr(policies, _policy_class_name(task))()
        rand_vecs = [
            _draw_reset(env, np.random.default_rng([cfg.seed, _RESET_STREAM, first_reset_id + i]))
            for i in range(3)
        ]

        out = []

        def run(kind: str, i: int, make_actor: Callable, level: int | None = None) -> _Rollout:
            k = GENERATED_KINDS.index(kind)
            attempts = MAX_ATTEMPTS if kind in ("near_success", "stall") else 1
            seed = [cfg.seed, _ACTOR_STREAM, first_reset_id + i, k, *([] if level is None else [level])]
            ep = _episode(env, cfg, rand_vecs[i], make_actor, seed, attempts)
            out.append((kind, first_reset_id + i, rand_vecs[i].tolist(), ep))
            return ep

        success = run("success", 0, lambda rng, attempt: _scripted(policy))
        n = len(success.actions)  # a failed success ran to max_steps: stall somewhere in it
        run("stall", 0, lambda rng, attempt: _stall(policy, rng, n, cfg.stall_freeze_range))  # same reset state as the success
        run("near_success", 1, lambda rng, attempt: _near_success(policy, rng, attempt))
        run("random", 2, lambda rng, attempt: _random(rng))
        for j, noise in enumerate(cfg.demo_noise):  # from the success's reset state, like the stall
            run(NOISY_KIND, 0, lambda rng, attempt, noise=noise: _noisy(policy, rng, noise), level=j)
    return out


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


def kinds(cfg: MetaWorldGenConfig) -> tuple[str, ...]:
    """The episode kinds each group writes."""
    return GENERATED_KINDS if cfg.demo_noise else EPISODE_KINDS


def dataset_features(camera: str, image_size: int, obs_type: str = "pixels_agent_pos") -> dict:
    """The features of a MetaWorld dataset (generated or rolled out): one camera and/or the 17-D
    environment state (by `obs_type`), the 4-D hand state and the 4-D action."""
    cameras = {image_key(camera): (image_size, image_size)} if has_pixels(obs_type) else {}
    features = episode_features(cameras, state_dim=AGENT_POS_DIM, action_dim=ACTION_DIM)
    if has_env_state(obs_type):
        features[ENV_STATE_KEY] = {"dtype": "float32", "shape": [ENV_STATE_DIM], "names": None}
    return features


def generate(cfg: MetaWorldGenConfig) -> Path:
    """Generate the episodes of `cfg` and write them atomically to `cfg.output_dir`; return it."""
    _validate(cfg)
    features = dataset_features(cfg.camera, cfg.image_size, cfg.obs_type)
    total = len(cfg.tasks) * (len(EPISODE_KINDS) + len(cfg.demo_noise)) * cfg.episodes_per_kind
    # _episodes() fills in the per-task counts and reset states while the episodes are written.
    meta = {
        "generator": "metaworld",
        "config": {**asdict(cfg), "output_dir": str(cfg.output_dir)},
        "fps": fps(cfg),
    }
    try:
        with contextlib.closing(_episodes(cfg, image_key(cfg.camera), meta)) as episodes:
            out = write_dataset(cfg.output_dir, cfg.repo_id, fps(cfg), features, episodes, total, meta)
    finally:
        _close_envs()
    publish(cfg, out, cfg.repo_id)
    return out


def _episodes(cfg: MetaWorldGenConfig, image_key: str, meta: dict) -> Iterator[Episode]:
    """All episodes in writing order; records reset states and per-task counts in `meta`."""
    # Three reset states per group (success+stall, near_success, random), numbered in order.
    groups = [
        (cfg, task, 3 * (t * cfg.episodes_per_kind + i))
        for t, task in enumerate(cfg.tasks)
        for i in range(cfg.episodes_per_kind)
    ]
    counts = {t: {k: {"episodes": 0, "env_successes": 0} for k in kinds(cfg)} for t in cfg.tasks}
    # The reset state of every reset_id, so that any episode can be replayed from its actions.
    resets: list[dict] = []
    meta.update(counts_per_task=counts, intended_success_failures=0, resets=resets)
    results = _run_groups(cfg, groups)
    try:
        for (_, task, _), group in zip(groups, results, strict=True):
            for kind, reset_id, rand_vec, ep in group:
                if kind not in ("stall", NOISY_KIND):  # these reuse their success's reset state
                    resets.append({"reset_id": reset_id, "task": task, "rand_vec": rand_vec})
                counts[task][kind]["episodes"] += 1
                counts[task][kind]["env_successes"] += int(ep.success)
                meta["intended_success_failures"] += kind == "success" and not ep.success
                yield ep.to_episode(task, kind, reset_id, image_key, cfg.obs_type)
    finally:
        results.close()  # stops the workers early if writing failed
    if meta["intended_success_failures"]:
        logger.warning(
            "%d intended-success episode(s) failed in the env; kept as failures (kind stays 'success').",
            meta["intended_success_failures"],
        )


def _run_groups(cfg: MetaWorldGenConfig, groups: list[tuple]) -> Iterator[list]:
    """Yield `_generate_group(*g)` for each group in order, in-process or in `cfg.num_workers` processes."""
    if cfg.num_workers == 0:
        for group in groups:
            yield _generate_group(*group)
        return
    # Spawned workers create their own GL contexts. As with any spawn pool, a script that calls
    # generate() with num_workers > 0 needs an `if __name__ == "__main__":` guard.
    ctx = multiprocessing.get_context("spawn")
    executor = ProcessPoolExecutor(cfg.num_workers, mp_context=ctx)
    todo = iter(groups)
    try:
        # A bounded window of submitted groups keeps memory flat when writing is the bottleneck.
        pending = deque(
            executor.submit(_generate_group, *g) for g in itertools.islice(todo, 2 * cfg.num_workers)
        )
        while pending:
            result = pending.popleft().result()
            pending.extend(executor.submit(_generate_group, *g) for g in itertools.islice(todo, 1))
            yield result
    finally:
        executor.shutdown(cancel_futures=True)
