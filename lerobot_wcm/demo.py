"""`lerobot-wcm demo`: the CPU demo, end to end, on data it generates.

1. generate a small partially observable dataset (the toy reaching task; success, near-success,
   random-motion and stall episodes), 2. label returns, 3. train WCM and the single-frame
   baseline with `lerobot-train` on the training episodes, 4. evaluate both on held-out episodes,
5. print a comparison table, 6. write plots, a value-curve video and the critics.

Held-out episodes are split by reset id, so a stall and the success it was paired with stay in
the same split. Every step is an ordinary command; the demo prints each one before running it.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# name -> lerobot-train overrides; the ablations are configurations of one model.
CRITICS: dict[str, list[str]] = {
    "wcm": ["--reward_model.n_obs_steps=3", "--reward_model.lambda_pred=0.4"],
    "single_frame": ["--reward_model.n_obs_steps=1", "--reward_model.lambda_pred=0.0"],
}
TABLE_KEYS = ("auroc_25", "auroc_50", "auroc_75", "auroc_last", "spearman", "mse", "td_error")


@dataclass
class DemoConfig:
    output_dir: Path = Path("outputs/wcm_demo")
    # A smaller, faster smoke run (about 3.5 minutes on 2 CPU cores instead of about 12).
    quick: bool = False
    seed: int = 0
    # Overrides of the mode's defaults.
    episodes_per_kind: int | None = None
    steps: int | None = None
    critics: list[str] = field(default_factory=lambda: list(CRITICS))

    @property
    def n_episodes_per_kind(self) -> int:
        return self.episodes_per_kind or (12 if self.quick else 50)

    @property
    def n_steps(self) -> int:
        return self.steps or (200 if self.quick else 1000)


def split_by_reset(root: Path, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Train/val episode indices; episodes that share a reset id land in the same split."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import RESET_ID_KEY

    cols = LeRobotDataset("demo", root=root).hf_dataset.with_format("numpy")
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    reset = np.asarray(cols[RESET_ID_KEY]).reshape(-1)
    resets = np.unique(reset)
    rng = np.random.default_rng(seed)
    val_resets = set(rng.choice(resets, size=max(1, round(val_fraction * len(resets))), replace=False).tolist())
    val = sorted({int(e) for e, r in zip(ep, reset, strict=True) if r in val_resets})
    train = sorted(set(map(int, np.unique(ep))) - set(val))
    return train, val


def run(cmd: list[str]) -> None:
    print(f"\n$ {shlex.join(cmd)}", flush=True)
    # One intra-op thread per process: the data-loader worker has the other core, and two OpenMP
    # threads contending with it for 2 cores make small matmuls tens of times slower.
    subprocess.run(cmd, check=True, env={**os.environ, "OMP_NUM_THREADS": "1"})


def format_table(results: dict[str, dict]) -> str:
    header = f"{'critic':<14}" + "".join(f"{k:>12}" for k in TABLE_KEYS)
    rows = [header, "-" * len(header)]
    for name, summary in results.items():
        cells = "".join(f"{summary[k]:>12.3f}" if summary.get(k) is not None else f"{'n/a':>12}" for k in TABLE_KEYS)
        rows.append(f"{name:<14}{cells}")
    return "\n".join(rows)


def demo(cfg: DemoConfig) -> dict[str, dict]:
    bin_dir = Path(sys.executable).parent
    out = Path(cfg.output_dir).resolve()
    if out.exists():
        raise FileExistsError(f"{out} exists; pass a new --output_dir (the demo never overwrites a run).")
    data, labelled = out / "data" / "toy", out / "data" / "toy_returns"
    start = time.perf_counter()
    wcm = str(bin_dir / "lerobot-wcm")
    run([wcm, "make-dataset", "toy", f"--output_dir={data}", f"--episodes_per_kind={cfg.n_episodes_per_kind}", f"--seed={cfg.seed}"])
    run([wcm, "label-returns", "--dataset.repo_id=local/wcm_toy", f"--dataset.root={data}", f"--output_dir={labelled}", "--output_repo_id=local/wcm_toy_returns"])
    train_eps, val_eps = split_by_reset(labelled, val_fraction=0.25, seed=cfg.seed)
    print(f"\n{len(train_eps)} training episodes, {len(val_eps)} held-out episodes (split by reset id)")

    results: dict[str, dict] = {}
    for name in cfg.critics:
        run_dir = out / "critics" / name
        run(
            [
                str(bin_dir / "lerobot-train"),
                "--reward_model.type=wcm",
                "--dataset.repo_id=local/wcm_toy_returns",
                f"--dataset.root={labelled}",
                f"--dataset.episodes={json.dumps(train_eps).replace(' ', '')}",
                "--reward_model.text_encoder=null",
                "--reward_model.device=cpu",
                "--reward_model.optimizer_lr=1e-3",
                *CRITICS[name],
                f"--output_dir={run_dir}",
                f"--steps={cfg.n_steps}",
                "--batch_size=32",
                "--num_workers=1",
                f"--log_freq={max(cfg.n_steps // 10, 1)}",
                f"--save_freq={cfg.n_steps}",
                f"--seed={cfg.seed}",
                f"--job_name=wcm_demo_{name}",
            ]
        )
        eval_dir = out / "eval" / name
        run(
            [
                wcm,
                "eval-critic",
                f"--critic={run_dir}",
                "--dataset.repo_id=local/wcm_toy_returns",
                f"--dataset.root={labelled}",
                f"--episodes={json.dumps(val_eps).replace(' ', '')}",
                f"--output_dir={eval_dir}",
                f"--videos={1 if name == 'wcm' else 0}",
            ]
        )
        results[name] = json.loads((eval_dir / "summary.json").read_text())

    (out / "summary.json").write_text(json.dumps(results, indent=2))
    print(f"\nHeld-out evaluation ({len(val_eps)} episodes):\n{format_table(results)}")
    print(f"\nDone in {time.perf_counter() - start:.0f} s. Summary: {out / 'summary.json'}")
    print(f"Plots: {out / 'eval'}/*/value_curves.png, kind_summary.png; video: {out / 'eval' / 'wcm' / 'videos'}")
    print(f"Trained critics: {out / 'critics'}/*/checkpoints/last/pretrained_model")
    return results


def main(argv: list[str] | None = None) -> None:
    import draccus

    demo(draccus.parse(DemoConfig, args=argv))
