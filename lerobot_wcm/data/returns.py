"""The return definition (π*0.6 convention) and its normalisation.

r_t = -1 per step, 0 at the last step of a success and -C_fail at the last step of a failure;
G_t = sum_{t'>=t} gamma^(t'-t) r_t'. Returns are min-max normalised to [-1, 1], either with one
pair of constants for the whole dataset or one pair per task. The constants travel with the
labelled dataset (meta/wcm_returns.json) and with every critic trained on it, so values can
always be mapped back to raw returns.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from lerobot_wcm.constants import RETURNS_META_FILE


@dataclass
class ReturnDefinition:
    """Everything needed to recompute, normalise and invert the returns of a labelled dataset."""

    gamma: float = 1.0
    # "global": one min/max for the dataset; "task": one min/max per task.
    normalization: str = "global"
    # The failure penalty actually used, per task (resolved from --c_fail or the longest episode).
    c_fail: dict[str, float] = field(default_factory=dict)
    # Min and max of the raw returns, per task (equal for all tasks in global mode).
    raw_min: dict[str, float] = field(default_factory=dict)
    raw_max: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.normalization not in ("global", "task"):
            raise ValueError(f"normalization must be 'global' or 'task', got {self.normalization!r}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")

    @property
    def tasks(self) -> list[str]:
        return sorted(self.raw_min)

    def scale_offset(self, task: str) -> tuple[float, float]:
        """(a, b) such that normalised = a * raw + b for this task."""
        if task not in self.raw_min:
            raise KeyError(
                f"Task {task!r} has no return constants; known tasks: {self.tasks}. "
                "Label the dataset that contains it with `lerobot-wcm label-returns`."
            )
        lo, hi = self.raw_min[task], self.raw_max[task]
        span = max(hi - lo, 1e-8)
        return 2.0 / span, -1.0 - 2.0 * lo / span

    def normalize(self, raw: np.ndarray, task: str) -> np.ndarray:
        a, b = self.scale_offset(task)
        return a * np.asarray(raw, dtype=np.float64) + b

    def denormalize(self, norm: np.ndarray, task: str) -> np.ndarray:
        a, b = self.scale_offset(task)
        return (np.asarray(norm, dtype=np.float64) - b) / a

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ReturnDefinition:
        return cls(**d)


def read_return_definition(root: str | Path) -> ReturnDefinition | None:
    """The return definition a labelled dataset was written with (meta/wcm_returns.json), if any."""
    path = Path(root) / RETURNS_META_FILE
    return ReturnDefinition.from_dict(json.loads(path.read_text())["definition"]) if path.is_file() else None


def episode_rewards(length: int, success: bool, c_fail: float) -> np.ndarray:
    """Per-step rewards of one episode: -1, and 0 (success) or -C_fail (failure) at the last step."""
    if length < 1:
        raise ValueError("An episode must have at least one frame.")
    rewards = -np.ones(length, dtype=np.float64)
    rewards[-1] = 0.0 if success else -float(c_fail)
    return rewards


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma * G_{t+1}, computed backwards."""
    returns = np.empty_like(rewards, dtype=np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + gamma * acc
        returns[t] = acc
    return returns


def compute_returns(
    lengths: dict[int, int],
    success: dict[int, bool],
    tasks: dict[int, str],
    gamma: float = 1.0,
    c_fail: float | None = None,
    normalization: str = "global",
) -> tuple[dict[int, dict[str, np.ndarray]], ReturnDefinition]:
    """Label every episode; return per-episode arrays and the definition with its constants.

    Args:
        lengths, success, tasks: per episode index.
        c_fail: failure penalty; None means the longest episode of the episode's task.
    """
    task_names = sorted(set(tasks.values()))
    longest = {t: max(n for e, n in lengths.items() if tasks[e] == t) for t in task_names}
    c_fail_per_task = {t: float(c_fail) if c_fail is not None else float(longest[t]) for t in task_names}

    raw: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for ep, n in lengths.items():
        r = episode_rewards(n, success[ep], c_fail_per_task[tasks[ep]])
        raw[ep] = (r, discounted_returns(r, gamma))

    def bounds(eps: list[int]) -> tuple[float, float]:
        values = np.concatenate([raw[e][1] for e in eps])
        return float(values.min()), float(values.max())

    if normalization == "global":
        lo, hi = bounds(list(raw))
        raw_min = dict.fromkeys(task_names, lo)
        raw_max = dict.fromkeys(task_names, hi)
    elif normalization == "task":
        per_task = {t: bounds([e for e in raw if tasks[e] == t]) for t in task_names}
        raw_min = {t: b[0] for t, b in per_task.items()}
        raw_max = {t: b[1] for t, b in per_task.items()}
    else:
        raise ValueError(f"normalization must be 'global' or 'task', got {normalization!r}")

    definition = ReturnDefinition(
        gamma=gamma, normalization=normalization, c_fail=c_fail_per_task, raw_min=raw_min, raw_max=raw_max
    )
    labelled = {
        ep: {"reward": r, "return_raw": g, "return": definition.normalize(g, tasks[ep])}
        for ep, (r, g) in raw.items()
    }
    return labelled, definition
