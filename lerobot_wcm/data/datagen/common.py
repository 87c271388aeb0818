"""Writing generated episodes as a LeRobotDataset v3 (shared by every generator)."""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_wcm.constants import (
    ALL_EPISODE_KINDS,
    EPISODE_KIND_KEY,
    GENERATION_META_FILE,
    RESET_ID_KEY,
    SUCCESS_KEY,
)
from lerobot_wcm.data.dataset_io import atomic_output_dir, command_line


@dataclass
class Episode:
    """One generated episode: per-frame arrays, its instruction, intended kind and reset id."""

    task: str
    kind: str
    reset_id: int
    images: dict[str, np.ndarray]  # camera key -> [T, H, W, 3] uint8
    state: np.ndarray  # [T, S] float32
    action: np.ndarray  # [T, A] float32
    success: np.ndarray  # [T] bool, the environment's own success signal
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # more per-frame features, key -> [T, D]

    def __len__(self) -> int:
        return len(self.action)


@contextlib.contextmanager
def _no_datasets_progress_bars() -> Iterator[None]:
    """Silence the `datasets` bars: one "Map" bar per saved episode would drown the episode bar."""
    import datasets

    was_on = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was_on:
            datasets.enable_progress_bars()


def episode_features(cameras: dict[str, tuple[int, int]], state_dim: int, action_dim: int) -> dict:
    """LeRobot feature spec of the generated datasets (`cameras`: key -> (height, width))."""
    features = {
        key: {"dtype": "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
        for key, (h, w) in cameras.items()
    }
    features.update(
        {
            "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
            "action": {"dtype": "float32", "shape": [action_dim], "names": None},
            SUCCESS_KEY: {"dtype": "bool", "shape": [1], "names": None},
            EPISODE_KIND_KEY: {"dtype": "int64", "shape": [1], "names": None},
            RESET_ID_KEY: {"dtype": "int64", "shape": [1], "names": None},
        }
    )
    return features


def write_dataset(
    output_dir: Path,
    repo_id: str,
    fps: int,
    features: dict,
    episodes: Iterable[Episode],
    total: int,
    generation_meta: dict,
) -> Path:
    """Write the episodes atomically to `output_dir`; return its path."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    counts: dict[str, dict[str, int]] = {}
    with _no_datasets_progress_bars(), atomic_output_dir(output_dir) as root:
        ds = LeRobotDataset.create(repo_id=repo_id, fps=fps, features=features, root=root, use_videos=False)
        for ep in tqdm(episodes, total=total, desc="Generating episodes", unit="ep"):
            kind_code = ALL_EPISODE_KINDS.index(ep.kind)
            for t in range(len(ep)):
                frame = {key: ep.images[key][t] for key in ep.images}
                frame.update({key: np.asarray(arr[t], dtype=np.float32) for key, arr in ep.extra.items()})
                frame.update(
                    {
                        "observation.state": ep.state[t].astype(np.float32),
                        "action": ep.action[t].astype(np.float32),
                        SUCCESS_KEY: np.array([bool(ep.success[t])]),
                        EPISODE_KIND_KEY: np.array([kind_code], dtype=np.int64),
                        RESET_ID_KEY: np.array([ep.reset_id], dtype=np.int64),
                        "task": ep.task,
                    }
                )
                ds.add_frame(frame)
            ds.save_episode()
            c = counts.setdefault(ep.kind, {"episodes": 0, "env_successes": 0})
            c["episodes"] += 1
            c["env_successes"] += int(bool(ep.success.any()))
        ds.finalize()
        meta = {**generation_meta, "counts": counts, "command": command_line()}
        (root / GENERATION_META_FILE).write_text(json.dumps(meta, indent=2, default=str))
    return Path(output_dir).resolve()
