"""`lerobot-wcm eval-critic`: how good is a critic? Values over whole episodes, metrics, plots.

    lerobot-wcm eval-critic --critic=PATH_OR_HUB_ID --dataset.repo_id=user/data_returns \
        [--dataset.root=PATH] [--episodes=[0,5,7]] [--videos=2] --output_dir=PATH

Writes summary.json (mse, mae, pearson, spearman, auroc_25/50/75/last, auroc_by_kind,
monotonicity, td_error), value_curves.png, kind_summary.png and, with --videos=N, MP4s that draw
the value curve under the camera frames.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

from lerobot_wcm.data.dataset_io import DatasetSource

logger = logging.getLogger(__name__)


@dataclass
class EvalCriticConfig:
    # Critic: a training output dir, a pretrained_model dir, or a Hub repo id.
    critic: str
    dataset: DatasetSource
    output_dir: Path
    # Episodes to evaluate (held-out ones); None evaluates all.
    episodes: list[int] | None = None
    # Number of episodes rendered as value videos (stalls and failures first).
    videos: int = 0
    batch_size: int = 128
    device: str | None = None


def pick_video_episodes(episodes, n: int) -> list[int]:
    """One episode of each kind first (stall, near-success, random, success), then the rest."""
    chosen: list[int] = []
    for kind in ("stall", "near_success", "random", "success", None):
        chosen += [e.episode_index for e in episodes if e.kind == kind and e.episode_index not in chosen][:1]
    chosen += [e.episode_index for e in episodes if e.episode_index not in chosen]
    return chosen[:n]


def evaluate_critic(cfg: EvalCriticConfig) -> dict:
    """Compute, write and return the summary; the plots go next to it."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.metrics import critic_metrics, to_jsonable
    from lerobot_wcm.evaluation.plots import plot_kind_summary, plot_value_curves, write_value_video
    from lerobot_wcm.evaluation.values import check_dataset_fits_critic, episode_frames, episode_values

    critic, pre = load_critic(cfg.critic, device=cfg.device)
    src = cfg.dataset
    meta = LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)
    check_dataset_fits_critic(critic, meta.features)
    dataset = LeRobotDataset(
        src.repo_id,
        root=src.root,
        revision=src.revision,
        episodes=cfg.episodes,
    )
    episodes = episode_values(critic, pre, dataset, batch_size=cfg.batch_size)
    gamma = critic.config.return_definition.gamma if critic.config.return_definition else 1.0
    summary = to_jsonable(critic_metrics(episodes, gamma=gamma))
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plot_value_curves(episodes, out / "value_curves.png")
    plot_kind_summary(episodes, out / "kind_summary.png")
    if cfg.videos and critic.config.camera_keys:
        camera = critic.config.camera_keys[0]
        by_index = {e.episode_index: e for e in episodes}
        for idx in pick_video_episodes(episodes, cfg.videos):
            ep = by_index[idx]
            title = f"episode {idx} | {ep.kind or ''} | success={ep.success}"
            frames = episode_frames(dataset, idx, camera)
            write_value_video(frames, ep.values, ep.returns, out / "videos" / f"episode_{idx:04d}.mp4", title=title)
    logger.info("Critic evaluation written to %s", out)
    return summary


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(EvalCriticConfig, args=argv)
    summary = evaluate_critic(cfg)
    keys = ("mse", "spearman", "auroc_25", "auroc_50", "auroc_75", "auroc_last", "td_error")
    print("  ".join(f"{k}={summary[k]:.3f}" if summary[k] is not None else f"{k}=n/a" for k in keys))
    print(f"Written to {cfg.output_dir}")
