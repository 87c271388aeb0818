"""`lerobot-wcm label-advantages`: a dataset copy with a critic's values and N-step or GAE advantages.

    lerobot-wcm label-advantages --critic=PATH_OR_HUB_ID --dataset.repo_id=user/data_returns \
        [--dataset.root=PATH] [--n_step=10 | --n_step=inf | --gae_lambda=0.95] \
        [--normalize=none|per_task|per_episode] \
        [--positive_fraction=0.3] [--threshold=per_task|global] --output_dir=PATH

A_t = norm(Σ_{k<N} γ^k r_{t+k}) + γ^N V_{t+N} − V_t (RECAP, π*0.6), with V from the critic over
its own K-history; past an episode's end the sum stops and V is 0, and N = inf is the Monte Carlo
advantage G_t − V_t. With --gae_lambda=λ (0 ≤ λ ≤ 1; exclusive with --n_step, whose default is 10)
it is GAE-λ instead: A_t = Σ_k (γλ)^k δ_{t+k}, δ_t = r_t + γ V_{t+1} − V_t, V = 0 past the end
(λ = 0 is the 1-step, λ = 1 the Monte Carlo advantage). The arithmetic runs on the raw return scale
and the result is scaled by the task's normalisation factor, so advantages live in the critic's
units; --normalize=per_task|per_episode then standardises them, (A − mean) / max(std, 1e-6) over
the task's or the episode's frames. New columns: `value`, `advantage` (after --normalize) and
`advantage_positive` (above the per-task, or global, percentile that leaves `positive_fraction` of
the frames positive). The estimator, the thresholds and the fractions positive per task and per
episode kind go to meta/wcm_advantages.json, a histogram to meta/wcm_advantages.png.

γ is the critic's (there is no --gamma: any other γ is inconsistent with the values). The
dataset's return definition (meta/wcm_returns.json: C_fail, γ, normalisation, min-max constants)
must equal the critic's, or the dataset is refused: its rewards would be on another scale than the
critic's values. A NaN or infinite value, reward or advantage is refused, naming episode and frame.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lerobot_wcm.constants import (
    ADVANTAGE_KEY,
    ADVANTAGES_META_FILE,
    ADVANTAGES_PLOT_FILE,
    ALL_EPISODE_KINDS,
    EPISODE_KIND_KEY,
    POSITIVE_KEY,
    REWARD_KEY,
    VALUE_KEY,
)
from lerobot_wcm.data.dataset_io import DatasetSource, check_output_dir, write_modified_copy
from lerobot_wcm.data.hub import HubFlags
from lerobot_wcm.evaluation.plots import pyplot

logger = logging.getLogger(__name__)

THRESHOLDS = ("per_task", "global")
NORMALIZATIONS = ("none", "per_task", "per_episode")
DEFAULT_N_STEP = 10
# The std floor of --normalize: a constant group (e.g. a perfect critic's zeros) becomes 0, not NaN.
STD_FLOOR = 1e-6


@dataclass
class LabelAdvantagesConfig(HubFlags):
    # Critic: a training output dir, a pretrained_model dir, or a Hub repo id.
    critic: str
    # A dataset labelled by `lerobot-wcm label-returns`.
    dataset: DatasetSource
    # Where the copy is written (must not exist).
    output_dir: Path
    # repo_id of the copy; defaults to "<repo_id>_advantages".
    output_repo_id: str | None = None
    # N of the N-step advantage (unset: 10); inf gives the Monte Carlo advantage G_t - V_t.
    # None rather than 10 so that an explicit --n_step next to --gae_lambda can be refused.
    n_step: float | None = None
    # λ of a GAE-λ advantage in [0, 1], used instead of the N-step one; exclusive with --n_step.
    gae_lambda: float | None = None
    # Standardise the advantages (critic units) before thresholding: "none", "per_task" or
    # "per_episode" ((A - mean) / std over the task's or the episode's frames).
    normalize: str = "none"
    # Fraction of frames labelled advantage_positive (RECAP: the top 30%).
    positive_fraction: float = 0.3
    # "per_task": one percentile threshold per task; "global": one for the whole dataset.
    threshold: str = "per_task"
    batch_size: int = 128
    device: str | None = None
    # Revision (branch, tag or commit) of a Hub critic; recorded with the labels.
    critic_revision: str | None = None


def n_step_advantages(values: np.ndarray, rewards: np.ndarray, n_step: float, gamma: float) -> np.ndarray:
    """Raw-scale A_t of one episode: Σ_{k<N} γ^k r_{t+k} + γ^N V_{t+N} − V_t, with V = 0 past the end."""
    values, rewards = np.asarray(values, np.float64), np.asarray(rewards, np.float64)
    t = len(rewards)
    n = t if math.isinf(n_step) else min(int(n_step), t)
    r = np.concatenate([rewards, np.zeros(n)])
    v = np.concatenate([values, np.zeros(n)])
    advantage = sum(gamma**k * r[k : k + t] for k in range(n)) - values
    if not math.isinf(n_step):
        advantage = advantage + gamma**n * v[n : n + t]
    return advantage


def gae_advantages(values: np.ndarray, rewards: np.ndarray, lam: float, gamma: float) -> np.ndarray:
    """Raw-scale GAE-λ of one episode: Σ_k (γλ)^k δ_{t+k}, δ_t = r_t + γ V_{t+1} − V_t, V = 0 past the end."""
    values, rewards = np.asarray(values, np.float64), np.asarray(rewards, np.float64)
    delta = rewards + gamma * np.append(values[1:], 0.0) - values
    advantage = np.empty_like(delta)
    acc = 0.0
    for t in range(len(delta) - 1, -1, -1):
        acc = delta[t] + gamma * lam * acc
        advantage[t] = acc
    return advantage


def normalize_advantages(advantages: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(A − mean) / max(std, STD_FLOOR) within each group (a task or an episode) of frames."""
    advantages = np.asarray(advantages, np.float64)
    out = np.empty_like(advantages)
    for g in np.unique(groups):
        mask = groups == g
        a = advantages[mask]
        out[mask] = (a - a.mean()) / max(float(a.std()), STD_FLOOR)
    return out


def estimator_name(cfg: LabelAdvantagesConfig) -> str:
    """The estimator recorded in the meta record: "gae", "monte_carlo" (N = inf) or "n_step"."""
    if cfg.gae_lambda is not None:
        return "gae"
    return "monte_carlo" if cfg.n_step is not None and math.isinf(cfg.n_step) else "n_step"


def positive_thresholds(advantages: np.ndarray, tasks: np.ndarray, fraction: float, mode: str) -> dict[str, float]:
    """The percentile above which `fraction` of the frames are positive: per task, or one global."""
    q = 1.0 - fraction
    if mode == "global":
        thr = float(np.quantile(advantages, q))
        return {str(task): thr for task in np.unique(tasks)}
    return {str(task): float(np.quantile(advantages[tasks == task], q)) for task in np.unique(tasks)}


def _validate(cfg: LabelAdvantagesConfig) -> None:
    if cfg.threshold not in THRESHOLDS:
        raise ValueError(f"--threshold must be one of {THRESHOLDS}, got {cfg.threshold!r}")
    if not 0.0 < cfg.positive_fraction < 1.0:
        raise ValueError(f"--positive_fraction must be in (0, 1), got {cfg.positive_fraction}")
    if cfg.normalize not in NORMALIZATIONS:
        raise ValueError(f"--normalize must be one of {NORMALIZATIONS}, got {cfg.normalize!r}")
    if cfg.gae_lambda is not None:
        if cfg.n_step is not None:
            raise ValueError(
                f"--n_step={cfg.n_step:g} and --gae_lambda={cfg.gae_lambda:g} pick two advantage estimators; pass one "
                "(--gae_lambda=1 is the Monte Carlo advantage, --gae_lambda=0 the 1-step one)"
            )
        if not 0.0 <= cfg.gae_lambda <= 1.0:  # NaN fails this too
            raise ValueError(f"--gae_lambda must be in [0, 1], got {cfg.gae_lambda}")
    elif cfg.n_step is not None and not (math.isinf(cfg.n_step) or (cfg.n_step >= 1 and float(cfg.n_step).is_integer())):
        raise ValueError(f"--n_step must be a positive integer or inf, got {cfg.n_step}")


def label_advantages(cfg: LabelAdvantagesConfig) -> Path:
    """Write the copy with values and advantages; return its path."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.data.returns import check_same_definition, read_return_definition
    from lerobot_wcm.evaluation.values import check_dataset_fits_critic, episode_values

    _validate(cfg)
    src = cfg.dataset
    meta = LeRobotDatasetMetadata(src.repo_id, root=src.root, revision=src.revision)
    check_output_dir(cfg.output_dir, [meta.root])
    present = [c for c in (VALUE_KEY, ADVANTAGE_KEY, POSITIVE_KEY) if c in meta.features]
    if present:
        raise ValueError(f"Dataset already has the columns {present}; label advantages on the returns-labelled dataset.")
    critic, pre = load_critic(cfg.critic, device=cfg.device, revision=cfg.critic_revision)
    check_dataset_fits_critic(critic, meta.features)
    if REWARD_KEY not in meta.features:
        raise ValueError("The dataset has no `reward` column: label it first with `lerobot-wcm label-returns`.")
    definition = critic.config.return_definition
    # The rewards come from the dataset, V from the critic: both must use one return definition.
    check_same_definition(
        read_return_definition(meta.root), definition, dataset=f"dataset {src.repo_id} at {meta.root}", critic=f"critic {cfg.critic}"
    )
    gamma = definition.gamma
    n_step = DEFAULT_N_STEP if cfg.n_step is None else cfg.n_step

    dataset = LeRobotDataset(src.repo_id, root=meta.root, revision=src.revision)
    episodes = episode_values(critic, pre, dataset, batch_size=cfg.batch_size)
    cols = dataset.hf_dataset.with_format("numpy")
    index = np.asarray(cols["index"]).reshape(-1)
    if not np.array_equal(index, np.arange(len(index))):
        raise ValueError(f"Dataset at {meta.root} has non-contiguous frame indices; re-save it with LeRobot first.")
    rewards = np.asarray(cols[REWARD_KEY], np.float64).reshape(-1)
    kinds = np.asarray(cols[EPISODE_KIND_KEY]).reshape(-1) if EPISODE_KIND_KEY in meta.features else None
    task_of = {int(i): str(t) for t, i in zip(meta.tasks.index, meta.tasks["task_index"], strict=True)}
    tasks = np.array([task_of[int(i)] for i in np.asarray(cols["task_index"]).reshape(-1)])

    value = np.empty(len(index), np.float32)
    advantage = np.empty(len(index), np.float64)
    episode_of = np.empty(len(index), np.int64)
    for ep in episodes:
        info = meta.episodes[ep.episode_index]
        rows = np.arange(int(info["dataset_from_index"]), int(info["dataset_to_index"]))
        task = tasks[rows[0]]
        scale, _ = definition.scale_offset(task)
        # A NaN would make the percentile threshold NaN and every frame of the task negative.
        _check_finite(ep.values, "the critic's value", ep.episode_index, "the critic or its inputs are broken")
        _check_finite(rewards[rows], "the dataset's reward", ep.episode_index, "relabel it with `lerobot-wcm label-returns`")
        raw_values = definition.denormalize(ep.values, task)
        if cfg.gae_lambda is not None:
            raw = gae_advantages(raw_values, rewards[rows], cfg.gae_lambda, gamma)
        else:
            raw = n_step_advantages(raw_values, rewards[rows], n_step, gamma)
        value[rows], advantage[rows], episode_of[rows] = ep.values, scale * raw, ep.episode_index
        _check_finite(advantage[rows], "the advantage", ep.episode_index, "check the critic's return constants")
    # Standardised before thresholding, so the positives are picked on the normalised scale.
    if cfg.normalize == "per_task":
        advantage = normalize_advantages(advantage, tasks)
    elif cfg.normalize == "per_episode":
        advantage = normalize_advantages(advantage, episode_of)
    thresholds = positive_thresholds(advantage, tasks, cfg.positive_fraction, cfg.threshold)
    positive = advantage > np.array([thresholds[t] for t in tasks])

    record = {
        "critic": cfg.critic,
        "critic_revision": cfg.critic_revision,
        "estimator": estimator_name(cfg),
        "n_step": None if cfg.gae_lambda is not None or math.isinf(n_step) else int(n_step),
        "gae_lambda": cfg.gae_lambda,
        "gamma": gamma,
        "normalize": cfg.normalize,
        "threshold": cfg.threshold,
        "positive_fraction": cfg.positive_fraction,
        "thresholds": thresholds,
        "fraction_positive_by_task": {t: float(positive[tasks == t].mean()) for t in thresholds},
        "fraction_positive_by_kind": (
            {ALL_EPISODE_KINDS[int(k)]: float(positive[kinds == k].mean()) for k in np.unique(kinds)} if kinds is not None else {}
        ),
        "source_dataset": src.repo_id,
    }
    scalar = {"shape": [1], "names": None}
    add = {
        VALUE_KEY: (value, {"dtype": "float32", **scalar}),
        ADVANTAGE_KEY: (advantage.astype(np.float32), {"dtype": "float32", **scalar}),
        POSITIVE_KEY: (positive, {"dtype": "bool", **scalar}),
    }
    repo_id = cfg.output_repo_id or f"{src.repo_id}_advantages"
    out = write_modified_copy(
        dataset, cfg.output_dir, repo_id, add=add, records={ADVANTAGES_META_FILE: record},
        finish=lambda root: _plot_histogram(advantage, tasks, thresholds, root / ADVANTAGES_PLOT_FILE, cfg.normalize),
    )
    for name, fractions in (("task", record["fraction_positive_by_task"]), ("kind", record["fraction_positive_by_kind"])):
        for key, frac in fractions.items():
            logger.info("advantage_positive by %s %-32s %.3f", name, key, frac)
    return out


def _check_finite(x: np.ndarray, what: str, episode: int, fix: str) -> None:
    """Refuse NaN or inf in one episode's per-frame array, naming the episode and its frames."""
    bad = np.flatnonzero(~np.isfinite(np.asarray(x, np.float64).reshape(-1)))
    if len(bad):
        raise ValueError(
            f"Episode {episode}: {what} is {np.asarray(x).reshape(-1)[bad[0]]} at frame {int(bad[0])} "
            f"({len(bad)} non-finite frames: {bad[:10].tolist()}); nothing was written. Fix: {fix}."
        )


def _plot_histogram(advantage: np.ndarray, tasks: np.ndarray, thresholds: dict[str, float], path: Path, normalize: str = "none") -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    bins = np.linspace(advantage.min(), advantage.max() + 1e-9, 60)
    for i, (task, thr) in enumerate(thresholds.items()):
        color = f"C{i}"
        ax.hist(advantage[tasks == task], bins=bins, alpha=0.5, color=color, label=task)
        ax.axvline(thr, color=color, linestyle="--")
    units = "normalised return units" if normalize == "none" else f"standardised {normalize.replace('_', ' ')}"
    ax.set_xlabel(f"advantage ({units}); dashed: positive threshold")
    ax.set_ylabel("frames")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(LabelAdvantagesConfig, args=argv)
    path = label_advantages(cfg)
    print(f"Advantage-labelled dataset written to {path}")
