"""Train and evaluate critics through the ordinary commands (`lerobot-train`, `lerobot-wcm
eval-critic`), as a user would: the shared runner of `lerobot-wcm demo` and
`benchmarks/critic_quality.py`. Every command is printed before it runs."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shlex
import subprocess
import sys
import tempfile
import time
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


def run(cmd: list[str], log: Path | None = None, echo: bool = False, single_thread: bool = True) -> None:
    """Run a command, failing loudly. Its output goes to `log` when given (and to the terminal too
    with `echo`). `single_thread` pins one intra-op thread per process: with the data-loader worker
    on the other core, two OpenMP threads contending for 2 cores make small matmuls tens of times
    slower."""
    shown = [_abbreviate(arg) for arg in cmd]
    print(f"\n$ {shlex.join(shown)}" + (f"  > {log}" if log else ""), flush=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"} if single_thread else None
    if log is None:
        subprocess.run(cmd, check=True, env=env)
        return
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "wb") as f:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        for chunk in iter(lambda: proc.stdout.read1(1 << 16), b""):
            f.write(chunk)
            if echo:
                sys.stdout.buffer.write(chunk)
                sys.stdout.flush()
    if proc.wait():
        raise RuntimeError(f"Command failed ({proc.returncode}); the end of {log}:\n{log.read_text()[-3000:]}")


def _abbreviate(arg: str, keep: int = 8) -> str:
    """Shorten a long --dataset.episodes list for display (the command itself gets all of it)."""
    flag, _, value = arg.partition("=")
    if flag != "--dataset.episodes" or value.count(",") < 2 * keep:
        return arg
    items = value.strip("[]").split(",")
    return f"{flag}=[{','.join(items[:keep])},...]  # {len(items)} episodes"


def make_metaworld_data(data_dir: Path, tasks: list[str], episodes_per_kind: int, image_size: int, repo_id: str) -> tuple[Path, str]:
    """`make-dataset metaworld` + `label-returns` under data_dir, once: a later call with the same
    settings reuses the data. Returns the labelled copy's (root, repo_id)."""
    raw, labelled = data_dir / "raw", data_dir / "labelled"
    wanted = {"tasks": tasks, "episodes_per_kind": episodes_per_kind, "image_size": image_size, "seed": 0}
    record = raw / "meta" / "wcm_generation.json"
    if record.is_file():
        have = json.loads(record.read_text())["config"]
        if {k: have[k] for k in wanted} != wanted:
            raise ValueError(f"{raw} was generated with {have}, not {wanted}: use another output folder.")
    else:
        run([bin_path("lerobot-wcm"), "make-dataset", "metaworld", f"--output_dir={raw}", f"--repo_id={repo_id}",
             f"--tasks=[{','.join(tasks)}]", f"--episodes_per_kind={episodes_per_kind}", f"--image_size={image_size}",
             "--num_workers=2"])
    if not labelled.exists():
        run([bin_path("lerobot-wcm"), "label-returns", f"--dataset.repo_id={repo_id}", f"--dataset.root={raw}",
             f"--output_dir={labelled}", f"--output_repo_id={repo_id}_returns"])
    return labelled, f"{repo_id}_returns"


def split_by_reset(root: Path, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train/val episode indices; episodes that share a reset id land in the same split."""
    reset_of = episode_reset_ids(root)
    resets = np.unique(list(reset_of.values()))
    rng = np.random.default_rng(seed)
    val_resets = set(rng.choice(resets, size=max(1, round(val_fraction * len(resets))), replace=False).tolist())
    val = sorted(e for e, r in reset_of.items() if r in val_resets)
    train = sorted(set(reset_of) - set(val))
    return train, val


def episode_reset_ids(root: Path) -> dict[int, int]:
    """Episode index -> reset id of a generated dataset (a stall shares its success's reset id)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import RESET_ID_KEY

    cols = LeRobotDataset("split", root=root).hf_dataset.with_format("numpy")
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    reset = np.asarray(cols[RESET_ID_KEY]).reshape(-1)
    return {int(e): int(r) for e, r in zip(ep, reset, strict=True)}


def episodes_flag(episodes: list[int]) -> str:
    """A `--dataset.episodes` / `--episodes` value: the list as compact JSON (draccus reads it so)."""
    return json.dumps(episodes).replace(" ", "")


def train_critic(
    dataset: Path,
    repo_id: str,
    episodes: list[int] | None,
    overrides: list[str],
    output_dir: Path,
    steps: int,
    seed: int,
    batch_size: int = 32,
    log: Path | None = None,
) -> Path:
    """`lerobot-train --reward_model.type=wcm` on `episodes` (None: all); returns the run directory."""
    run(
        [
            bin_path("lerobot-train"),
            "--reward_model.type=wcm",
            f"--dataset.repo_id={repo_id}",
            f"--dataset.root={dataset}",
            *([f"--dataset.episodes={episodes_flag(episodes)}"] if episodes is not None else []),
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
            f"--episodes={episodes_flag(episodes)}",
            f"--output_dir={output_dir}",
            f"--videos={videos}",
        ],
        log,
    )
    return json.loads((Path(output_dir) / "summary.json").read_text())


def critic_values(critic: Path, dataset: Path, repo_id: str, episodes: list[int]) -> tuple[list, float]:
    """In-process: the critic's values on `episodes` (as eval-critic computes them) and its gamma.
    One intra-op thread, as `run` gives the commands (several times faster on 2 busy cores)."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.values import episode_values

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, pre = load_critic(critic, device="cpu")
        data = LeRobotDataset(repo_id, root=dataset, episodes=episodes)
        gamma = model.config.return_definition.gamma if model.config.return_definition else 1.0
        return episode_values(model, pre, data), gamma
    finally:
        torch.set_num_threads(threads)


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate."""
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def success_summary(per_seed: dict[int, list[bool]]) -> dict:
    """Success over seeds (each seed's episodes): mean and sample std (ddof=1; None for one seed) of
    the per-seed rates, and a 95% Wilson interval over all episodes pooled."""
    rates = np.array([np.mean(v) for v in per_seed.values()])
    k, n = sum(sum(v) for v in per_seed.values()), sum(len(v) for v in per_seed.values())
    lo, hi = wilson(k, n)
    return {
        "success_mean": float(rates.mean()),
        "success_std": float(rates.std(ddof=1)) if len(rates) > 1 else None,
        "wilson95": [lo, hi], "episodes": n, "seeds": len(rates),
        "per_seed": {str(s): float(np.mean(v)) for s, v in per_seed.items()},
    }  # fmt: skip


def finish(results: dict, json_path: Path | None, start: float) -> None:
    """End of a benchmark: report the elapsed time and write the results to `json_path`, if given."""
    print(f"\nDone in {time.perf_counter() - start:.0f} s.")
    if json_path:
        write_json_atomic(json_path, results)
        print(f"Written to {json_path}")


def write_json_atomic(path: Path, obj) -> Path:
    """Write `obj` as JSON to `path` atomically: a temp file in the same folder, then `os.replace`,
    so a crash never leaves a truncated file (nor a half-written one that a resumable run trusts)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o644)  # mkstemp makes it owner-only; a results file is meant to be read
        with os.fdopen(fd, "w") as f:
            f.write(json.dumps(obj, indent=2))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path
