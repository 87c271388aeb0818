"""`lerobot-wcm eval-critic`: how good is a critic? Values over whole episodes, metrics, plots.

    lerobot-wcm eval-critic --critic=PATH_OR_HUB_ID --dataset.repo_id=user/data_returns \
        [--dataset.root=PATH] [--episodes=[0,5,7]] [--videos=2] --output_dir=PATH [--overwrite=true]

Writes summary.json (mse, mae, pearson, spearman, auroc_25/50/75/last, auroc_by_kind,
monotonicity, td_error), value_curves.png, kind_summary.png and, with --videos=N, MP4s (at the
dataset's fps) that draw the value curve under the camera frames. The dataset must be labelled with
the critic's return definition (meta/wcm_returns.json), or MSE and TD error would compare two
scales. The output is written atomically; an existing output dir is refused unless
--overwrite=true, which replaces an earlier eval-critic output only once the new one is complete.

A categorical critic (--reward_model.value_head=categorical) also reports how sure it is: the
summary gains `uncertainty` (entropy by episode kind, how entropy tracks the error, coverage of
the 10-90% interval: `metrics.uncertainty_metrics`), value_curves.png draws the 10-90% band
around V, and value_distribution.json holds per frame the value, return, entropy (nats) and the
10/50/90% quantiles of each episode. An mse critic's output has neither the key nor the file.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass
from pathlib import Path

from lerobot_wcm.data.dataset_io import DatasetSource, atomic_output_dir, check_output_dir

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
    # Replace an existing output dir (an earlier eval-critic output); without it, one is refused.
    overwrite: bool = False


def pick_video_episodes(episodes, n: int) -> list[int]:
    """One episode of each kind first (stall, near-success, random, success), then the rest."""
    chosen: list[int] = []
    for kind in ("stall", "near_success", "random", "success", None):
        chosen += [e.episode_index for e in episodes if e.kind == kind and e.episode_index not in chosen][:1]
    chosen += [e.episode_index for e in episodes if e.episode_index not in chosen]
    return chosen[:n]


def check_episodes(episodes: list[int] | None, total_episodes: int) -> None:
    """Refuse an empty --episodes list, repeated episodes, or episodes the dataset does not have."""
    if episodes is None:
        return
    if not episodes:
        raise ValueError("--episodes is empty; list the episodes to evaluate, or leave it out to evaluate all.")
    repeated = sorted({e for e in episodes if episodes.count(e) > 1})
    if repeated:
        raise ValueError(f"--episodes lists episodes {repeated} more than once; list each episode once.")
    unknown = sorted(e for e in episodes if not 0 <= e < total_episodes)
    if unknown:
        raise ValueError(
            f"--episodes names episodes {unknown[:10]} that the dataset does not have (it has episodes "
            f"0..{total_episodes - 1}). Fix --episodes."
        )


def check_replaceable(output_dir: Path, overwrite: bool) -> None:
    """An existing output needs --overwrite, which deletes the old dir: so it may only ever be an
    earlier evaluation (or an empty dir)."""
    out = Path(output_dir).expanduser().resolve()
    if not out.exists():
        return
    if not overwrite:
        raise FileExistsError(
            f"Output directory {out} already exists. Choose a new --output_dir, or pass --overwrite=true to replace it."
        )
    if not out.is_dir() or (any(out.iterdir()) and not (out / "summary.json").is_file()):
        raise FileExistsError(
            f"{out} is not an earlier eval-critic output (it has no summary.json), so --overwrite=true does "
            "not replace it. Choose another --output_dir."
        )


def value_distribution_record(episodes, value_bins: int) -> dict:
    """value_distribution.json: per episode and frame, V, G, the entropy and the quantiles."""
    from lerobot_wcm.evaluation.metrics import VALUE_QUANTILES

    names = [f"q{round(100 * q)}" for q in VALUE_QUANTILES]
    return {
        "value_bins": value_bins,
        "entropy_max": math.log(value_bins),
        "quantile_levels": list(VALUE_QUANTILES),
        "episodes": [
            {
                "episode_index": e.episode_index,
                "kind": e.kind,
                "success": e.success,
                "value": e.values,
                "return": e.returns,
                "entropy": e.entropy,
                **{name: e.quantiles[:, i] for i, name in enumerate(names)},
            }
            for e in episodes
        ],
    }


def evaluate_critic(cfg: EvalCriticConfig) -> dict:
    """Compute, write and return the summary; the plots go next to it."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.data.returns import check_same_definition, read_return_definition
    from lerobot_wcm.evaluation import plots
    from lerobot_wcm.evaluation.metrics import critic_metrics, to_jsonable
    from lerobot_wcm.evaluation.values import check_dataset_fits_critic, episode_frames, episode_values

    src = cfg.dataset
    meta = LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)
    # Cheap checks first, so a bad flag fails before the critic runs over every episode.
    check_replaceable(cfg.output_dir, cfg.overwrite)
    out = check_output_dir(cfg.output_dir, [meta.root], overwrite=True)
    check_episodes(cfg.episodes, meta.total_episodes)
    critic, pre = load_critic(cfg.critic, device=cfg.device)
    check_dataset_fits_critic(critic, meta.features)
    # V is in the critic's normalised return space, `return` in the dataset's: MSE/TD need one.
    check_same_definition(
        read_return_definition(meta.root),
        critic.config.return_definition,
        dataset=f"dataset {src.repo_id} at {meta.root}",
        critic=f"critic {cfg.critic}",
    )
    dataset = LeRobotDataset(
        src.repo_id,
        root=src.root,
        revision=src.revision,
        episodes=cfg.episodes,
    )
    episodes = episode_values(critic, pre, dataset, batch_size=cfg.batch_size)
    summary = to_jsonable(critic_metrics(episodes, gamma=critic.config.return_definition.gamma))

    def write(work: Path) -> None:
        work.mkdir(parents=True)
        (work / "summary.json").write_text(json.dumps(summary, indent=2))
        if episodes[0].entropy is not None:  # categorical critics only
            record = value_distribution_record(episodes, critic.config.value_bins)
            (work / "value_distribution.json").write_text(json.dumps(to_jsonable(record)))
        plots.plot_value_curves(episodes, work / "value_curves.png")
        plots.plot_kind_summary(episodes, work / "kind_summary.png")
        if cfg.videos and critic.config.camera_keys:
            camera = critic.config.camera_keys[0]
            by_index = {e.episode_index: e for e in episodes}
            for idx in pick_video_episodes(episodes, cfg.videos):
                ep = by_index[idx]
                title = f"episode {idx} | {ep.kind or ''} | success={ep.success}"
                frames = episode_frames(dataset, idx, camera)
                path = work / "videos" / f"episode_{idx:04d}.mp4"
                # At the dataset's own frame rate, so the video plays in real time.
                plots.write_value_video(frames, ep.values, ep.returns, path, fps=int(meta.fps), title=title)

    with atomic_output_dir(out, [meta.root], cfg.overwrite) as work:
        write(work)
    logger.info("Critic evaluation written to %s", out)
    return summary


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(EvalCriticConfig, args=argv)
    summary = evaluate_critic(cfg)
    keys = ("mse", "spearman", "auroc_25", "auroc_50", "auroc_75", "auroc_last", "td_error")
    print("  ".join(f"{k}={summary[k]:.3f}" if summary[k] is not None else f"{k}=n/a" for k in keys))
    if "uncertainty" in summary:
        u = summary["uncertainty"]
        keys = ("mean_entropy", "spearman_entropy_abs_error", "auroc_entropy_worst_quarter", "coverage_10_90")
        print("  ".join(f"{k}={u[k]:.3f}" if u[k] is not None else f"{k}=n/a" for k in keys))
    print(f"Written to {cfg.output_dir}")
