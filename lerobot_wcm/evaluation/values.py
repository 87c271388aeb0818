"""Run a critic over whole episodes: V_t at every frame, from the critic's own K-history."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from tqdm import tqdm

from lerobot_wcm.constants import EPISODE_KIND_KEY, EPISODE_KINDS, EPISODE_SUCCESS_KEY, RETURN_KEY
from lerobot_wcm.evaluation.metrics import EpisodeValues

if TYPE_CHECKING:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.processor import PolicyProcessorPipeline

    from lerobot_wcm.modeling_wcm import WCMRewardModel


def check_dataset_fits_critic(critic: WCMRewardModel, features: dict) -> None:
    """Refuse a dataset that lacks what the critic reads or what evaluation needs."""
    missing = [k for k in critic.config.observation_keys if k not in features]
    if missing:
        raise ValueError(
            f"The critic reads {missing}, which the dataset does not have (it has {sorted(features)}). "
            "Evaluate on a dataset recorded with the same cameras/state, or rename its features."
        )
    if RETURN_KEY not in features or EPISODE_SUCCESS_KEY not in features:
        raise ValueError("The dataset has no returns: label it first with `lerobot-wcm label-returns`.")


def history_timestamps(critic: WCMRewardModel, fps: float) -> dict[str, list[float]]:
    """delta_timestamps for the K history frames only (no next frame: evaluation needs no target)."""
    k = critic.config.n_obs_steps
    return {key: [i / fps for i in range(1 - k, 1)] for key in critic.config.observation_keys}


@torch.no_grad()
def episode_values(
    critic: WCMRewardModel,
    preprocessor: PolicyProcessorPipeline,
    dataset: LeRobotDataset,
    batch_size: int = 128,
    num_workers: int = 0,
) -> list[EpisodeValues]:
    """Values for every frame of the dataset's episodes (open it with `history_timestamps`)."""
    check_dataset_fits_critic(critic, dataset.meta.features)
    critic.eval()
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=num_workers)
    cols: dict[str, list[np.ndarray]] = {"ep": [], "t": [], "v": [], "g": [], "s": [], "k": []}
    has_kind = EPISODE_KIND_KEY in dataset.meta.features
    for batch in tqdm(loader, desc="Critic values", unit="batch"):
        for cam in critic.config.camera_keys:
            if batch[cam].dtype == torch.uint8:
                batch[cam] = batch[cam].float() / 255.0
        values = critic.compute_reward(preprocessor(dict(batch)))
        cols["v"].append(values.float().cpu().numpy())
        cols["ep"].append(batch["episode_index"].numpy().reshape(-1))
        cols["t"].append(batch["frame_index"].numpy().reshape(-1))
        cols["g"].append(batch[RETURN_KEY].float().numpy().reshape(-1))
        cols["s"].append(batch[EPISODE_SUCCESS_KEY].numpy().reshape(-1))
        if has_kind:
            cols["k"].append(batch[EPISODE_KIND_KEY].numpy().reshape(-1))
    arr = {name: np.concatenate(parts) if parts else None for name, parts in cols.items()}
    out = []
    for ep in np.unique(arr["ep"]):
        m = arr["ep"] == ep
        order = np.argsort(arr["t"][m])
        kind = EPISODE_KINDS[int(arr["k"][m][0])] if has_kind else None
        out.append(
            EpisodeValues(
                episode_index=int(ep),
                values=arr["v"][m][order],
                returns=arr["g"][m][order],
                success=bool(arr["s"][m][0]),
                kind=kind,
            )
        )
    return out


def episode_frames(dataset: LeRobotDataset, episode_index: int, camera: str) -> np.ndarray:
    """One camera's frames of an episode as uint8 [T, H, W, 3] (current frames, no history)."""
    ep = dataset.meta.episodes[int(episode_index)]
    rel = dataset.absolute_to_relative_idx
    rows = [rel[i] if rel else i for i in range(int(ep["dataset_from_index"]), int(ep["dataset_to_index"]))]
    frames = torch.stack([dataset.hf_dataset[i][camera] for i in rows])  # [T, C, H, W]
    if frames.dtype != torch.uint8:
        frames = (frames * 255).round().clamp(0, 255).to(torch.uint8)
    return frames.permute(0, 2, 3, 1).numpy()
