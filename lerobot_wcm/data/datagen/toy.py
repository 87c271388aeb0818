"""A tiny, fast, partially observable reaching task for tests and the CPU quick start.

A point agent moves on a 2-D plane toward a target disk; one camera sees both, the state is the
agent's current position only. The four episode kinds of the paper's protocol are reproduced:
success (scripted controller), near_success (steered to an offset target), random motion, and
stall (the success episode's reset, frozen from a random step on). A single stall frame looks
like a normal mid-trajectory frame; only the history shows that nothing moves.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_wcm.data.datagen.common import Episode, episode_features, write_dataset
from lerobot_wcm.data.hub import HubFlags, publish

TASKS = {"reach the red target": (220, 40, 40), "reach the blue target": (40, 80, 220)}
CAMERA = "observation.images.top"
STEP = 0.03  # distance moved per step at full speed; a success takes about 15-25 steps


@dataclass
class ToyGenConfig(HubFlags):
    output_dir: Path
    repo_id: str = "local/wcm_toy"
    episodes_per_kind: int = 8
    image_size: int = 32
    max_steps: int = 60
    seed: int = 0
    fps: int = 10
    tasks: tuple[str, ...] = tuple(TASKS)


def _render(agent: np.ndarray, target: np.ndarray, color: tuple[int, int, int], size: int) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / (size - 1)
    img = np.full((size, size, 3), 235, dtype=np.uint8)
    img[(xx - target[0]) ** 2 + (yy - target[1]) ** 2 < 0.1**2] = color
    img[(xx - agent[0]) ** 2 + (yy - agent[1]) ** 2 < 0.05**2] = (20, 20, 20)
    return img


def _rollout(cfg: ToyGenConfig, rng: np.random.Generator, task: str, kind: str, reset: tuple, stall_at: int | None):
    agent, target = (x.copy() for x in reset)
    aim = target + (rng.uniform(0.15, 0.25) * rng.choice([-1, 1], size=2) if kind == "near_success" else 0.0)
    aim = np.clip(aim, 0.0, 1.0)
    images, states, actions, success = [], [], [], []
    for t in range(cfg.max_steps):
        images.append(_render(agent, target, TASKS[task], cfg.image_size))
        states.append(agent.copy())
        reached = bool(np.linalg.norm(agent - target) < 0.05)
        success.append(reached)
        if reached:
            actions.append(np.zeros(2))
            break
        if kind == "random":
            action = rng.uniform(-1, 1, size=2)
        elif stall_at is not None and t >= stall_at:
            action = rng.normal(0, 0.02, size=2)
        else:
            action = np.clip((aim - agent) / 0.04, -1, 1)
        action = action + rng.normal(0, 0.05, size=2)
        actions.append(action)
        agent = np.clip(agent + STEP * action, 0.0, 1.0)
    return images, np.array(states), np.array(actions), np.array(success)


def _episodes(cfg: ToyGenConfig) -> Iterator[Episode]:
    rng = np.random.default_rng(cfg.seed)
    reset_id = 0
    for task in cfg.tasks:
        for _ in range(cfg.episodes_per_kind):
            plans = []
            paired = (rng.uniform(0.1, 0.4, size=2), rng.uniform(0.6, 0.9, size=2))
            plans.append(("success", paired, None, reset_id))
            # Freeze somewhere in the first two thirds of the paired success's path.
            path = int(np.abs(paired[1] - paired[0]).max() / STEP)
            plans.append(("stall", paired, int(rng.integers(3, max(4, 2 * path // 3))), reset_id))
            for kind in ("near_success", "random"):
                reset_id += 1
                plans.append((kind, (rng.uniform(0.1, 0.4, size=2), rng.uniform(0.6, 0.9, size=2)), None, reset_id))
            reset_id += 1
            for kind, reset, stall_at, rid in plans:
                images, state, action, success = _rollout(cfg, rng, task, kind, reset, stall_at)
                yield Episode(
                    task=task,
                    kind=kind,
                    reset_id=rid,
                    images={CAMERA: np.stack(images)},
                    state=state.astype(np.float32),
                    action=action.astype(np.float32),
                    success=success,
                )


def generate(cfg: ToyGenConfig) -> Path:
    """Write the toy dataset atomically; deterministic for a given seed."""
    unknown = [t for t in cfg.tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"Unknown toy tasks {unknown}; choose from {list(TASKS)}.")
    # Smaller values give an empty dataset, or a division by zero in _render.
    if not cfg.tasks or cfg.episodes_per_kind < 1 or cfg.max_steps < 2 or cfg.image_size < 8 or cfg.fps < 1:
        raise ValueError(
            "The toy generator needs at least one task, --episodes_per_kind >= 1, --max_steps >= 2, "
            f"--image_size >= 8 and --fps >= 1; got {cfg}"
        )
    features = episode_features({CAMERA: (cfg.image_size, cfg.image_size)}, state_dim=2, action_dim=2)
    total = 4 * cfg.episodes_per_kind * len(cfg.tasks)
    meta = {"generator": "toy", "config": {k: str(v) for k, v in vars(cfg).items()}}
    out = write_dataset(cfg.output_dir, cfg.repo_id, cfg.fps, features, _episodes(cfg), total, meta)
    publish(cfg, out, cfg.repo_id)
    return out
