"""Critic quality on MetaWorld: the paper's four critics, WCM's K sweep and λ sweep, several seeds.

    python benchmarks/critic_quality.py [--quick] [--json PATH] [--plot PNG] [--steps N] [--seeds 0 1 2] \
        [--episodes_per_kind 150] [--tasks drawer-open-v3 button-press-v3 door-open-v3] \
        [--critics single_frame wcm ...] [--out_dir outputs/critic_quality] [--train_flags=...]

Every critic is the same model under other lerobot-train flags (lerobot_wcm.experiment.ABLATIONS
plus the sweeps below), trained with the same data, steps, batch and seed, and evaluated with
`lerobot-wcm eval-critic` on held-out episodes. Each seed draws its own train/val split by reset
id (a stall stays with its paired success) and seeds its own training. The table gives mean ±
sample std (ddof=1) over seeds of the mid-episode matched-step AUROC (auroc_50), of its
stall-vs-success part, and of the Spearman correlation with the return; --plot draws the AUROCs
per critic and along each sweep. --json also stores, for these and for auroc_25/75/last, the
near-success and random AUROCs, MSE and TD error: every seed's value, and per metric the number
of seeds that have it (`seeds`; a metric is None for a seed whose split lacks that kind).

Runs are resumable: a (critic, seed) whose summary.json exists under --out_dir is not trained
again, and the generated data is reused when its generation settings match.
"""

from __future__ import annotations

import argparse
import json
import textwrap
import time
from pathlib import Path

import numpy as np

from lerobot_wcm.evaluation.plots import pyplot
from lerobot_wcm.experiment import (
    ABLATIONS,
    eval_critic,
    finish,
    make_metaworld_data,
    split_by_reset,
    train_critic,
)

LAMBDA = "--reward_model.lambda_pred"
K = "--reward_model.n_obs_steps"
# What each sweep holds fixed: WCM's own λ and K, so that one point of each sweep is `wcm`.
K_SWEEP_LAMBDA, LAMBDA_SWEEP_K = 0.4, 3
CRITICS: dict[str, list[str]] = {
    **ABLATIONS,
    **{f"wcm_k{k}": [f"{K}={k}", f"{LAMBDA}={K_SWEEP_LAMBDA}"] for k in (1, 2, 3, 5)},
    **{f"wcm_lambda{lam}": [f"{K}={LAMBDA_SWEEP_K}", f"{LAMBDA}={lam}"] for lam in (0, 0.1, 0.3, 0.4, 0.5, 0.9)},
    # The categorical value head (201 bins, two-hot cross-entropy) beside the MSE critics.
    **{f"{name}_categorical": [*ABLATIONS[name], "--reward_model.value_head=categorical"] for name in ("single_frame", "wcm")},
}
# Sweep points that are one of the four critics: trained once, reported under both names.
SAME_AS = {"wcm_k3": "wcm", "wcm_lambda0.4": "wcm", "wcm_lambda0": "history_lambda0"}
MAIN = ("single_frame", "frame_stack", "history_lambda0", "wcm")
METRICS = ("auroc_50", "auroc_stall", "spearman")
# Also stored per seed in --json (the README quotes them from the same runs), not in the table.
EXTRA_METRICS = ("auroc_25", "auroc_75", "auroc_last", "auroc_near_success", "auroc_random", "mse", "td_error")
KIND_METRICS = {"auroc_stall": "stall", "auroc_near_success": "near_success", "auroc_random": "random"}


def scores(summary: dict) -> dict[str, float | None]:
    out = {m: summary[m] for m in (*METRICS, *EXTRA_METRICS) if m not in KIND_METRICS}
    out |= {m: summary["auroc_by_kind"].get(kind) for m, kind in KIND_METRICS.items()}
    return {m: out[m] for m in (*METRICS, *EXTRA_METRICS)}


def aggregate(per_seed: dict[int, dict[str, float | None]]) -> dict[str, dict]:
    """Per metric: the value of every seed (None where the metric is undefined, e.g. a split
    without stall episodes), `seeds` = how many seeds have it, their mean and sample std (ddof=1;
    None with fewer than 2)."""
    out: dict = {}
    for m in (*METRICS, *EXTRA_METRICS):
        by_seed = {seed: s.get(m) for seed, s in per_seed.items()}
        vals = np.array([v for v in by_seed.values() if v is not None], dtype=float)
        out[m] = {
            "mean": float(vals.mean()) if len(vals) else None,
            "std": float(vals.std(ddof=1)) if len(vals) > 1 else None,
            "seeds": len(vals),
            "per_seed": {str(seed): v for seed, v in by_seed.items()},
        }
    out["seed_ids"] = list(per_seed)
    return out


def format_table(results: dict[str, dict]) -> str:
    """mean ± sample std over the seeds that have the metric; (n=k) where that is fewer than were run."""
    header = f"{'critic':<18}" + "".join(f"{m:>24}" for m in METRICS) + f"{'seeds':>7}"
    rows = [header, "-" * len(header)]
    for name, r in results.items():
        cells = []
        for m in METRICS:
            stat = r[m]
            if stat["mean"] is None:
                cells.append(f"{'n/a':>24}")
                continue
            std = f"{stat['std']:.3f}" if stat["std"] is not None else "n/a"
            short = f" (n={stat['seeds']})" if stat["seeds"] < len(r["seed_ids"]) else ""
            cell = f"{stat['mean']:.3f} ± {std}{short}"
            cells.append(f"{cell:>24}")
        rows.append(f"{name:<18}{''.join(cells)}{len(r['seed_ids']):>7}")
    return "\n".join(rows)


def panels(names: list[str]) -> dict[str, list[tuple[float, str]]]:
    """Group critic names for plotting: the K sweep and the λ sweep (sorted by their value), then the rest."""
    k_label, lambda_label = f"K (λ = {K_SWEEP_LAMBDA:g})", f"λ (K = {LAMBDA_SWEEP_K})"
    groups: dict[str, list[tuple[float, str]]] = {"critic": [], k_label: [], lambda_label: []}
    for i, name in enumerate(names):
        if name.startswith("wcm_k"):
            groups[k_label].append((int(name.removeprefix("wcm_k")), name))
        elif name.startswith("wcm_lambda"):
            groups[lambda_label].append((float(name.removeprefix("wcm_lambda")), name))
        else:
            groups["critic"].append((i, name))
    return {label: sorted(points) for label, points in groups.items() if points}


def plot_results(results: dict[str, dict], path: Path, title: str) -> Path:
    """auroc_50 and its stall-vs-success part, mean ± sample std over seeds: one panel per sweep, one for the rest."""
    plt = pyplot()
    groups = panels(list(results))
    width = max(6.0, 4.2 * len(groups))
    fig, axes = plt.subplots(1, len(groups), figsize=(width, 3.8), sharey=True, squeeze=False)
    for ax, (label, points) in zip(axes[0], groups.items()):
        sweep = label != "critic"
        x = [v for v, _ in points] if sweep else list(range(len(points)))
        for metric, color in (("auroc_50", "C0"), ("auroc_stall", "C3")):
            stats = [results[name][metric] for _, name in points]
            mean = [np.nan if s["mean"] is None else s["mean"] for s in stats]
            std = [0.0 if s["std"] is None else s["std"] for s in stats]
            ax.errorbar(x, mean, yerr=std, color=color, marker="o", capsize=3, linestyle="-" if sweep else "none", label=metric)
        if sweep:
            ax.set_xticks(x, [f"{v:g}" for v in x])
        else:
            ax.set_xticks(x, [name for _, name in points], rotation=25, ha="right", fontsize=8)
        ax.set_xlabel(label)
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("held-out AUROC, mean ± sample std over seeds")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(textwrap.fill(title, int(width * 11)), fontsize=9)  # about 11 characters per inch at 9 pt, with margins
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke run: 12 episodes/kind, 2 seeds, 100 steps, the four critics")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path, help="write a PNG of auroc_50 and auroc_stall per critic and along each sweep")
    parser.add_argument("--out_dir", type=Path, default=Path("outputs/critic_quality"))
    parser.add_argument("--tasks", nargs="+", default=["drawer-open-v3", "button-press-v3", "door-open-v3"])
    parser.add_argument("--episodes_per_kind", type=int)
    parser.add_argument("--image_size", type=int, default=64)
    parser.add_argument("--seeds", type=int, nargs="+")
    parser.add_argument("--steps", type=int)
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--critics", nargs="+", choices=list(CRITICS))
    # One flag per --train_flags=...: argparse cannot take values that start with "--" otherwise.
    parser.add_argument("--train_flags", action="extend", nargs="*", default=[],
                        help="an extra lerobot-train flag for every critic, e.g. --train_flags=--reward_model.image_size=32 "
                             "(repeat it for more)")
    args = parser.parse_args()
    episodes = args.episodes_per_kind or (12 if args.quick else 150)
    seeds = args.seeds or ([0, 1] if args.quick else [0, 1, 2])
    steps = args.steps or (100 if args.quick else 1000)
    critics = args.critics or (list(MAIN) if args.quick else list(CRITICS))
    out = args.out_dir / f"{len(args.tasks)}tasks_{episodes}eps_{args.image_size}px"
    start = time.perf_counter()

    data, repo_id = make_metaworld_data(out / "data", args.tasks, episodes, args.image_size, "local/wcm_quality")
    splits = {seed: split_by_reset(data, val_fraction=0.2, seed=seed) for seed in seeds}
    budget = f"steps{steps}_bs{args.batch_size}" + "".join(f"_{f.removeprefix('--reward_model.')}" for f in args.train_flags)
    per_seed: dict[str, dict[int, dict]] = {}
    # Critic-major order: an interrupted run already holds every seed of the first critics.
    for name in critics:
        trained_as = SAME_AS.get(name, name)
        for seed in seeds:
            train_eps, val_eps = splits[seed]
            run_dir = out / budget / f"{trained_as}_seed{seed}"
            summary_file = run_dir / "eval" / "summary.json"
            if not summary_file.is_file():
                print(f"\n== {trained_as}, seed {seed} ({len(train_eps)} train / {len(val_eps)} held-out episodes)", flush=True)
                train_critic(data, repo_id, train_eps, CRITICS[trained_as] + args.train_flags, run_dir / "train", steps,
                             seed, args.batch_size, log=run_dir / "train.log")
                eval_critic(run_dir / "train", data, repo_id, val_eps, run_dir / "eval", log=run_dir / "eval.log")
            per_seed.setdefault(name, {})[seed] = scores(json.loads(summary_file.read_text()))

    results = {name: aggregate(per_seed[name]) for name in critics}
    setting = (f"{len(args.tasks)} tasks x {episodes} episodes/kind, {steps} steps x {args.batch_size} chunks "
               f"{' '.join(args.train_flags)}, seeds {seeds}")
    print(f"\nHeld-out critic quality, {setting}, mean ± sample std over seeds:\n{format_table(results)}")
    if args.plot:
        print(f"Plot written to {plot_results(results, args.plot, setting)}")
    finish(results, args.json, start)


if __name__ == "__main__":
    main()
