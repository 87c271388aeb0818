"""Train and evaluate critics through the ordinary commands (`lerobot-train`, `lerobot-wcm
eval-critic`), as a user would: the shared runner of `lerobot-wcm demo` and
`benchmarks/critic_quality.py`. Every command is printed before it runs."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np

# The critics compared by the demo and the benchmark: lerobot-train overrides of one model.
ABLATIONS: dict[str, list[str]] = {
    "single_frame": ["--reward_model.n_obs_steps=1", "--reward_model.lambda_pred=0.0"],
    "frame_stack": ["--reward_model.trunk=frame_stack", "--reward_model.n_obs_steps=3", "--reward_model.lambda_pred=0.0"],
    "history_lambda0": ["--reward_model.n_obs_steps=3", "--reward_model.lambda_pred=0.0"],
    "wcm": ["--reward_model.n_obs_steps=3", "--reward_model.lambda_pred=0.4"],
}


def bin_path(name: str) -> str:
    return str(Path(sys.executable).parent / name)


def run(cmd: list[str], log: Path | None = None) -> None:
    """Run a command (its output to `log` when given), failing loudly."""
    shown = [_abbreviate(arg) for arg in cmd]
    print(f"\n$ {shlex.join(shown)}" + (f"  > {log}" if log else ""), flush=True)
    # One intra-op thread per process: the data-loader worker has the other core, and two OpenMP
    # threads contending with it for 2 cores make small matmuls tens of times slower.
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if log is None:
        subprocess.run(cmd, check=True, env=env)
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as f:
        proc = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT)
    if proc.returncode:
        raise RuntimeError(f"Command failed ({proc.returncode}); the end of {log}:\n{log.read_text()[-3000:]}")


def _abbreviate(arg: str, keep: int = 8) -> str:
    """Shorten a long --dataset.episodes list for display (the command itself gets all of it)."""
    flag, _, value = arg.partition("=")
    if flag != "--dataset.episodes" or value.count(",") < 2 * keep:
        return arg
    items = value.strip("[]").split(",")
    return f"{flag}=[{','.join(items[:keep])},...]  # {len(items)} episodes"


def split_by_reset(root: Path, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train/val episode indices; episodes that share a reset id land in the same split."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import RESET_ID_KEY

    cols = LeRobotDataset("split", root=root).hf_dataset.with_format("numpy")
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    reset = np.asarray(cols[RESET_ID_KEY]).reshape(-1)
    resets = np.unique(reset)
    rng = np.random.default_rng(seed)
    val_resets = set(rng.choice(resets, size=max(1, round(val_fraction * len(resets))), replace=False).tolist())
    val = sorted({int(e) for e, r in zip(ep, reset, strict=True) if r in val_resets})
    train = sorted(set(map(int, np.unique(ep))) - set(val))
    return train, val


def _episodes_flag(episodes: list[int]) -> str:
    return json.dumps(episodes).replace(" ", "")


def train_critic(
    dataset: Path,
    repo_id: str,
    episodes: list[int],
    overrides: list[str],
    output_dir: Path,
    steps: int,
    seed: int,
    batch_size: int = 32,
    log: Path | None = None,
) -> Path:
    """`lerobot-train --reward_model.type=wcm` on `episodes`; returns the run directory."""
    run(
        [
            bin_path("lerobot-train"),
            "--reward_model.type=wcm",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={dataset}",
            f"--dataset.episodes={_episodes_flag(episodes)}",
            "--reward_model.text_encoder=null",
            "--reward_model.device=cpu",
            "--reward_model.optimizer_lr=1e-3",
            *overrides,
            f"--output_dir={output_dir}",
            f"--steps={steps}",
            f"--batch_size={batch_size}",
            "--num_workers=1",
            f"--log_freq={max(steps // 10, 1)}",
            f"--save_freq={steps}",
            f"--seed={seed}",
            f"--job_name={Path(output_dir).name}",
        ],
        log,
    )
    return Path(output_dir)


def eval_critic(
    critic: Path, dataset: Path, repo_id: str, episodes: list[int], output_dir: Path, videos: int = 0, log: Path | None = None
) -> dict:
    """`lerobot-wcm eval-critic` on `episodes`; returns its summary."""
    run(
        [
            bin_path("lerobot-wcm"),
            "eval-critic",
            f"--critic={critic}",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={dataset}",
            f"--episodes={_episodes_flag(episodes)}",
            f"--output_dir={output_dir}",
            f"--videos={videos}",
        ],
        log,
    )
    return json.loads((Path(output_dir) / "summary.json").read_text())
