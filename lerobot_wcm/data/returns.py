"""The return definition (π*0.6 convention) and its normalisation.

r_t = -1 per step, 0 at the last step of a success and -C_fail at the last step of a failure;
G_t = sum_{t'>=t} gamma^(t'-t) r_t'. Returns are min-max normalised to [-1, 1], either with one
pair of constants for the whole dataset or one pair per task. The constants travel with the
labelled dataset (meta/wcm_returns.json) and with every critic trained on it, so values can
always be mapped back to raw returns.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np

from lerobot_wcm.constants import RETURNS_META_FILE
from lerobot_wcm.data.dataset_io import read_record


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
        check_return_settings(self.gamma, None, self.normalization)
        for task, value in self.c_fail.items():
            check_c_fail(value, f"c_fail of task {task!r}")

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


def _finite_number(x: object) -> bool:
    """True for a finite real number (numpy scalars included); False for NaN, inf, strings, None."""
    try:
        return math.isfinite(float(x))  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return False


def check_c_fail(c_fail: float, name: str = "--c_fail") -> None:
    """Refuse a failure penalty that is negative, NaN or infinite.

    A negative C_fail would rank failures above successes; NaN or inf would make every
    normalised return NaN (the min-max constants become NaN).
    """
    if not _finite_number(c_fail) or float(c_fail) < 0:
        raise ValueError(
            f"{name} must be a finite number >= 0 (the penalty subtracted at a failure's last step), got "
            f"{c_fail!r}. Pass e.g. --c_fail=300, or leave it out to use the longest episode of each task."
        )


def check_return_settings(gamma: float, c_fail: float | None, normalization: str) -> None:
    """Refuse bad `label-returns` settings before any work: γ outside (0, 1], a bad C_fail or normalization."""
    if normalization not in ("global", "task"):
        raise ValueError(f"normalization must be 'global' or 'task', got {normalization!r}. Pass --normalization=global|task.")
    if not _finite_number(gamma) or not 0.0 < float(gamma) <= 1.0:
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}. Pass e.g. --gamma=0.99, or leave it out for 1.0.")
    if c_fail is not None:
        check_c_fail(c_fail)


def definition_differences(
    dataset_def: ReturnDefinition, critic_def: ReturnDefinition, rel_tol: float = 1e-6
) -> list[str]:
    """The fields in which two return definitions differ, as "field: dataset X, critic Y" lines.

    Strings (normalization, task names) compare exactly and numbers to `rel_tol`. Per-task
    constants are compared on the dataset's tasks, which the critic must know: a critic trained
    on more tasks is fine for a dataset that holds some of them with the same constants.
    """
    diffs: list[str] = []
    if dataset_def.normalization != critic_def.normalization:
        diffs.append(f"normalization: dataset {dataset_def.normalization!r}, critic {critic_def.normalization!r}")
    if not math.isclose(dataset_def.gamma, critic_def.gamma, rel_tol=rel_tol, abs_tol=0.0):
        diffs.append(f"gamma: dataset {dataset_def.gamma}, critic {critic_def.gamma}")
    unknown = sorted(set(dataset_def.tasks) - set(critic_def.tasks))
    if unknown:
        diffs.append(f"tasks: the dataset has {unknown}, which the critic has no constants for (critic tasks: {critic_def.tasks})")
    for f in fields(ReturnDefinition):
        if f.name in ("gamma", "normalization"):
            continue
        ours, theirs = getattr(dataset_def, f.name), getattr(critic_def, f.name)
        for task in sorted(set(ours) & set(theirs)):
            if not math.isclose(ours[task], theirs[task], rel_tol=rel_tol, abs_tol=0.0):
                diffs.append(f"{f.name}[{task!r}]: dataset {ours[task]}, critic {theirs[task]}")
    return diffs


def check_same_definition(
    dataset_def: ReturnDefinition | None,
    critic_def: ReturnDefinition | None,
    dataset: str = "the dataset",
    critic: str = "the critic",
    rel_tol: float = 1e-6,
) -> None:
    """Refuse a dataset whose returns were labelled differently from the critic's training data.

    The critic's values live in its own normalised return space (its C_fail, γ and min-max
    constants); the dataset's `reward`/`return` columns in the dataset's. Mixing them (N-step
    advantages, MSE, TD error) is silently wrong unless the two definitions are the same.
    """
    if dataset_def is None:
        raise ValueError(
            f"{dataset} has no {RETURNS_META_FILE}, so its return definition is unknown: label it first with "
            "`lerobot-wcm label-returns`."
        )
    if critic_def is None:
        raise ValueError(
            f"{critic} has no return definition; train it with lerobot-train on a dataset labelled by "
            "`lerobot-wcm label-returns`."
        )
    diffs = definition_differences(dataset_def, critic_def, rel_tol=rel_tol)
    if diffs:
        c_fails = sorted(set(critic_def.c_fail.values()))
        c_fail_flag = f" --c_fail={c_fails[0]:g}" if len(c_fails) == 1 else ""
        raise ValueError(
            f"The return definition of {dataset} differs from the one {critic} was trained with, so the critic's "
            "values and the dataset's rewards/returns are on different scales:\n  "
            + "\n  ".join(diffs)
            + f"\nDataset definition: {dataset_def.to_dict()}\nCritic definition:  {critic_def.to_dict()}\n"
            "Fix: retrain the critic on this labelled dataset (lerobot-train --reward_model.type=wcm), or relabel "
            f"the source dataset with the critic's settings (lerobot-wcm label-returns --gamma={critic_def.gamma:g}"
            f"{c_fail_flag} --normalization={critic_def.normalization}); the min-max constants only match when the "
            "relabelled dataset holds the critic's training episodes."
        )


def read_return_definition(root: str | Path) -> ReturnDefinition | None:
    """The return definition a labelled dataset was written with (meta/wcm_returns.json), if any."""
    record = read_record(root, RETURNS_META_FILE)
    return ReturnDefinition.from_dict(record["definition"]) if record is not None else None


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
    check_return_settings(gamma, c_fail, normalization)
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
