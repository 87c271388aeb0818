"""Run a critic over whole episodes: V_t at every frame, from the critic's own K-history."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from lerobot_wcm.constants import ALL_EPISODE_KINDS, EPISODE_KIND_KEY, EPISODE_SUCCESS_KEY, RETURN_KEY
from lerobot_wcm.critic.inputs import check_dataset_features
from lerobot_wcm.evaluation.metrics import VALUE_QUANTILES, EpisodeValues

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel


def episode_kind_name(code: int, episode: int) -> str:
    """The name of an `episode_kind` code, or a clear error for a code no generator writes."""
    if not 0 <= code < len(ALL_EPISODE_KINDS):
        raise ValueError(
            f"Episode {episode} has {EPISODE_KIND_KEY}={code}, which is none of the codes 0..{len(ALL_EPISODE_KINDS) - 1} "
            f"({list(ALL_EPISODE_KINDS)}) that lerobot-wcm's generators write. Fix the column, or drop it."
        )
    return ALL_EPISODE_KINDS[code]


def check_dataset_fits_critic(critic: WCMRewardModel, features: dict) -> None:
    """Refuse a dataset that lacks what the critic reads, holds it in other shapes, or lacks what
    evaluation needs. `features` is LeRobot's `meta.features` (images [H, W, C], state [n])."""
    missing = [k for k in critic.config.observation_keys if k not in features]
    if missing:
        raise ValueError(
            f"The critic reads {missing}, which the dataset does not have (it has {sorted(features)}). "
            "Evaluate on a dataset recorded with the same cameras/state, or rename its features."
        )
    check_dataset_features(critic.config, features)
    if RETURN_KEY not in features or EPISODE_SUCCESS_KEY not in features:
        raise ValueError("The dataset has no returns: label it first with `lerobot-wcm label-returns`.")


def _episode_rows(dataset: LeRobotDataset, episode_index: int) -> list[int]:
    """Rows of hf_dataset that hold the episode's frames, in time order."""
    ep = dataset.meta.episodes[int(episode_index)]
    rel = dataset.absolute_to_relative_idx
    return [rel[i] if rel else i for i in range(int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))]


def _episode_columns(dataset: LeRobotDataset, rows: list[int], keys: list[str]) -> dict[str, torch.Tensor]:
    """The episode's columns [T, ...]: one sliced read for stored columns, a decode per frame for videos."""
    video = [k for k in keys if k in dataset.meta.video_keys]
    stored = dataset.hf_dataset[rows[0] : rows[-1] + 1] if rows == list(range(rows[0], rows[-1] + 1)) else dataset.hf_dataset[rows]
    cols = {k: torch.stack(list(stored[k])) for k in keys if k not in video}
    if video:
        # LeRobotDataset rows are absolute frame indices; absolute == relative without an episode filter.
        absolute = {r: a for a, r in (dataset.absolute_to_relative_idx or {}).items()}
        frames = [dataset[absolute.get(r, r)] for r in rows]
        cols.update({k: torch.stack([f[k] for f in frames]) for k in video})
    return cols


@torch.no_grad()
def episode_values(
    critic: WCMRewardModel,
    preprocessor: PolicyProcessorPipeline,
    dataset: LeRobotDataset,
    batch_size: int = 128,
) -> list[EpisodeValues]:
    """Values for every frame of the dataset's episodes, each from the critic's own K-history.

    Each episode is read once and every frame encoded once: the episode goes through the critic
    as one sequence whose first K-1 frames are padding (masked exactly as LeRobot's episode-start
    padding is), in segments of `batch_size` windows. `tests/test_eval_critic.py` checks that
    this equals the per-frame K-window computation. A categorical critic's episodes also carry
    each frame's entropy and VALUE_QUANTILES quantiles of its value distribution.
    """
    check_dataset_fits_critic(critic, dataset.meta.features)
    critic.eval()
    k = critic.config.n_obs_steps
    keys = critic.config.observation_keys
    head = critic.model.value_head
    categorical = head.kind == "categorical"
    has_kind = EPISODE_KIND_KEY in dataset.meta.features
    extra = [RETURN_KEY, EPISODE_SUCCESS_KEY, "task_index"] + ([EPISODE_KIND_KEY] if has_kind else [])
    tasks = {int(i): str(t) for t, i in zip(dataset.meta.tasks.index, dataset.meta.tasks["task_index"], strict=True)}
    episodes = dataset.episodes if dataset.episodes is not None else range(dataset.meta.total_episodes)
    out = []
    for ep in tqdm(list(episodes), desc="Critic values", unit="episode"):
        cols = _episode_columns(dataset, _episode_rows(dataset, ep), keys + extra)
        n = len(cols[RETURN_KEY])
        frames = {key: torch.cat([cols[key][:1].expand(k - 1, *cols[key].shape[1:]), cols[key]]) for key in keys}
        pad = torch.arange(n + k - 1) < k - 1
        values, entropy, quantiles = [], [], []
        for s in range(0, n, batch_size):  # windows s..e-1 need padded frames s..e+k-2
            e = min(s + batch_size, n)
            # uint8 images are converted (and every frame checked) inside the critic: check_frames.
            batch = {key: x[None, s : e + k - 1] for key, x in frames.items()}
            batch |= {f"{key}_is_pad": pad[None, s : e + k - 1] for key in keys}
            batch["task"] = [tasks[int(cols["task_index"][0])]]
            run = critic._run(preprocessor(batch), with_losses=False)
            values.append(run.value[0].float().cpu())
            if categorical:  # the same logits the value is the expectation of
                logits = head.outputs(run.h[0])
                entropy.append(head.entropy(logits).cpu())
                quantiles.append(head.quantiles(logits, VALUE_QUANTILES).float().cpu())
        out.append(
            EpisodeValues(
                episode_index=int(ep),
                values=torch.cat(values).numpy(),
                returns=cols[RETURN_KEY].float().numpy().reshape(-1),
                success=bool(cols[EPISODE_SUCCESS_KEY].reshape(-1)[0]),
                kind=episode_kind_name(int(cols[EPISODE_KIND_KEY].reshape(-1)[0]), int(ep)) if has_kind else None,
                entropy=torch.cat(entropy).numpy() if categorical else None,
                quantiles=torch.cat(quantiles).numpy() if categorical else None,
            )
        )
    return out


def episode_frames(dataset: LeRobotDataset, episode_index: int, camera: str) -> np.ndarray:
    """One camera's frames of an episode as uint8 [T, H, W, 3] (current frames, no history)."""
    frames = _episode_columns(dataset, _episode_rows(dataset, episode_index), [camera])[camera]  # [T, C, H, W]
    if frames.dtype != torch.uint8:
        frames = (frames * 255).round().clamp(0, 255).to(torch.uint8)
    return frames.permute(0, 2, 3, 1).numpy()
