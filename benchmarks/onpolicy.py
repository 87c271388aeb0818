"""On-policy RL on partially observed MetaWorld: does WCM beat λ=0, and λ=0 the single-frame MLP, as
the critic of PPO?

    python benchmarks/onpolicy.py [--quick] [--tasks drawer-open-v3 button-press-v3] [--seeds 0 1 2] \
        [--iterations 150] [--json benchmarks/results/onpolicy.json] [--plot benchmarks/results/onpolicy.png]

The env is ``--env.type=metaworld_wcm`` with ``obs_type=state``: the hand, the objects and the goal of
the **current frame only** (MetaWorld's previous-frame half is dropped), 20 fps with action repeat 4,
no rendering. For each task and seed:

1. **Few-shot SFT.** ``--demos`` scripted demonstrations with action noise ``--demo_noise`` (the
   successful ones are kept), from reset seeds no later step uses, written as a LeRobotDataset; a
   state-only ACT is trained on them with ``lerobot-train`` (``SFT_FLAGS``).
2. **PPO**, one run per arm from that same SFT policy, with ``lerobot-wcm train-onpolicy``: the same
   env steps, envs, seeds and PPO settings; only ``--critic.*`` differs (``ARMS``): ``mlp`` (RLinf's
   single-frame value MLP), ``wcm_lambda0`` (the history transformer without the prediction loss) and
   ``wcm`` (history + prediction of the next decision's features from the executed chunk).
3. **Evaluation** of the SFT policy and of each final policy with LeRobot's own ``lerobot-eval``
   (deterministic: ACT's mean chunk), ``--eval_episodes`` episodes from reset seeds that neither the
   demos nor PPO used.

The JSON keeps every seed's final success, its training curve (success rate of the episodes that
finished in each iteration, against env steps) and, per task and arm, the mean, the sample std
(ddof=1) over seeds and a 95% Wilson interval over all evaluation episodes. The plot draws the
training curves (mean over seeds, min-max band) and the final success with its interval. Every step
is resumable: finished steps are kept under ``--out_dir`` and skipped on a rerun.

The settings (demos, noise, SFT steps, PPO learning rates, init std, iterations) were chosen on the
development task ``reach-v3`` only, which the reported table leaves out.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lerobot_wcm.experiment import bin_path, finish, run, success_summary, write_json_atomic

ARMS = {
    "mlp": ["--critic.type=mlp"],
    "wcm_lambda0": ["--critic.type=wcm", "--critic.lambda_pred=0.0"],
    "wcm": ["--critic.type=wcm"],
    # Not one of the arms: WCM's network reading one decision (K=1, λ=0). It separates what
    # the history adds from what WCM's trunk (normalised, a transformer) adds over RLinf's plain MLP.
    "wcm_k1": ["--critic.type=wcm", "--critic.history=1", "--critic.lambda_pred=0.0"],
}
DEFAULT_ARMS = ["mlp", "wcm_lambda0", "wcm"]
# A state-only ACT small enough for PPO on one core: chunks of 10 actions (half a second at 20 fps),
# of which the env executes 5 per decision; no VAE (few demonstrations, one mode).
SFT_FLAGS = [
    "--policy.type=act", "--policy.device=cpu", "--policy.push_to_hub=false", "--policy.use_vae=false",
    "--policy.pretrained_backbone_weights=null", "--policy.dim_model=64", "--policy.n_heads=4",
    "--policy.dim_feedforward=256", "--policy.n_encoder_layers=2", "--policy.n_decoder_layers=1",
    "--policy.chunk_size=10", "--policy.n_action_steps=5", "--policy.optimizer_lr=3e-4",
    "--policy.optimizer_lr_backbone=3e-4", "--policy.dropout=0.0",
]
DEMO_SEED, EVAL_SEED = 10_000_000, 20_000_000  # reset-seed ranges; PPO's envs use seed + i
PRESETS = {
    False: {"demos": 8, "demo_noise": 0.3, "sft_steps": 1000, "iterations": 150, "eval_episodes": 50, "seeds": [0, 1, 2]},
    True: {"demos": 2, "demo_noise": 0.3, "sft_steps": 20, "iterations": 2, "eval_episodes": 2, "seeds": [0]},
}


def env_flags(task: str, episode_length: int) -> list[str]:
    return ["--env.type=metaworld_wcm", f"--env.task={task}", f"--env.episode_length={episode_length}"]


def make_demos(task: str, seed: int, n: int, noise: float, episode_length: int, out: Path) -> tuple[Path, int]:
    """The SFT dataset (successful noisy demos only) under `out`; returns (root, demos kept)."""
    from lerobot_wcm.data.datagen.common import write_dataset
    from lerobot_wcm.envs.metaworld import MetaWorldWCMEnv, dataset_features, scripted_episodes

    cfg = MetaWorldWCMEnv(task=task, episode_length=episode_length)
    if not (out / "meta" / "info.json").is_file():
        seeds = [DEMO_SEED + 1000 * seed + i for i in range(4 * n)]  # enough to keep n successes
        episodes = [ep for ep in scripted_episodes(cfg, seeds, noise) if ep.success.any()][:n]
        if not episodes:
            raise RuntimeError(f"no scripted demo of {task} succeeded with noise {noise}")
        meta = {"generator": "benchmarks/onpolicy.py", "task": task, "noise": noise, "seeds": seeds}
        write_dataset(out, "local/onpolicy_sft", cfg.fps, dataset_features(cfg), episodes, len(episodes), meta)
    info = json.loads((out / "meta" / "info.json").read_text())
    return out, int(info["total_episodes"])


def train_sft(data: Path, out: Path, steps: int, seed: int, log: Path) -> Path:
    policy = out / "checkpoints" / "last" / "pretrained_model"
    if not policy.is_dir():
        run([bin_path("lerobot-train"), *SFT_FLAGS, "--dataset.repo_id=local/onpolicy_sft", f"--dataset.root={data}",
             f"--output_dir={out}", f"--steps={steps}", "--batch_size=64", "--num_workers=0",
             f"--log_freq={max(steps // 10, 1)}", f"--save_freq={steps}", f"--seed={seed}", "--wandb.enable=false"], log)
    return policy


def train_ppo(policy: Path, task: str, arm: str, seed: int, args: argparse.Namespace, out: Path, log: Path) -> Path:
    """One PPO run (resumed if interrupted); returns the final policy."""
    last = out / "checkpoints" / "last"
    done = out / "logs.jsonl"
    finished = done.is_file() and len(done.read_text().splitlines()) >= args.iterations
    if not finished:
        resume = (last / "training_state" / "train_state.json").is_file()
        run([bin_path("lerobot-wcm"), "train-onpolicy", f"--policy.path={policy}", *env_flags(task, args.episode_length),
             *ARMS[arm], f"--output_dir={out}", f"--seed={seed}", "--device=cpu", f"--num_envs={args.num_envs}",
             f"--rollout_steps={args.rollout_steps}", f"--iterations={args.iterations}",
             f"--policy.lr={args.policy_lr}", f"--policy.init_std={args.init_std}", f"--critic.lr={args.critic_lr}",
             f"--update_epochs={args.update_epochs}", f"--num_minibatches={args.num_minibatches}",
             f"--resume={str(resume).lower()}"], log)
    return last / "pretrained_model"


def evaluate(policy: Path, task: str, seed: int, args: argparse.Namespace, out: Path, log: Path) -> list[bool]:
    """Per-episode successes of ``lerobot-eval`` (deterministic policy) from held-out reset seeds."""
    info_file = out / "eval_info.json"
    if not info_file.is_file():
        run([bin_path("lerobot-eval"), f"--policy.path={policy}", "--policy.device=cpu", *env_flags(task, args.episode_length),
             f"--eval.n_episodes={args.eval_episodes}", f"--eval.batch_size={min(10, args.eval_episodes)}",
             "--eval.use_async_envs=false",  # 10 worker processes would crowd 2 cores
             f"--seed={EVAL_SEED + 1000 * seed}", f"--output_dir={out}"], log)
    info = json.loads(info_file.read_text())
    return [bool(s) for s in info["per_task"][0]["metrics"]["successes"]]


def auc_summary(curves: dict[str, dict]) -> dict:
    """Mean training success over all iterations (the area under the curve, per iteration) per seed:
    mean, sample std and a 95% t-interval over seeds. It separates arms whose final success saturates."""
    from scipy import stats

    per_seed = {seed: float(np.nanmean(c["success_rate"])) for seed, c in curves.items()}
    v = np.array(list(per_seed.values()))
    out = {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if len(v) > 1 else None, "per_seed": per_seed}
    if len(v) > 1:
        half = float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / np.sqrt(len(v)))
        out["t95"] = [out["mean"] - half, out["mean"] + half]
    return out


def curve(log_jsonl: Path) -> dict[str, list[float]]:
    rows = [json.loads(line) for line in log_jsonl.read_text().splitlines()]
    return {"env_steps": [r["env_steps"] for r in rows], "success_rate": [r["success_rate"] for r in rows],
            "explained_variance": [r["explained_variance"] for r in rows],
            "value_loss": [r["value_loss"] for r in rows]}  # fmt: skip


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results["tasks"])
    fig, axes = plt.subplots(3, len(tasks), figsize=(5.5 * len(tasks), 11), squeeze=False)
    colours = {"sft": "0.5", "mlp": "tab:blue", "wcm_lambda0": "tab:orange", "wcm": "tab:green", "wcm_k1": "tab:purple"}
    for col, task in enumerate(tasks):
        res = results["tasks"][task]
        ax = axes[0, col]
        for arm in res["curves"]:
            curves = [c for c in res["curves"].get(arm, {}).values()]
            if not curves:
                continue
            n = min(len(c["success_rate"]) for c in curves)
            x = np.array(curves[0]["env_steps"][:n])
            ys = np.array([_smooth(c["success_rate"][:n]) for c in curves])
            ax.plot(x, ys.mean(0), color=colours[arm], label=arm)
            ax.fill_between(x, ys.min(0), ys.max(0), color=colours[arm], alpha=0.15)
        ax.set(title=f"{task}: PPO training episodes", xlabel="env steps", ylabel="success rate (smoothed)", ylim=(0, 1))
        ax.legend(loc="lower right")
        ax = axes[2, col]
        for arm, by_seed in res["curves"].items():
            for i, c in enumerate(by_seed.values()):
                ax.plot(c["env_steps"], c["value_loss"], color=colours[arm], alpha=0.6, lw=0.8, label=arm if i == 0 else None)
        ax.set(title=f"{task}: critic value loss (each seed)", xlabel="env steps", ylabel="value loss", yscale="log")
        ax.legend(loc="upper left")
        ax = axes[1, col]
        names = ["sft", *res["curves"]]
        for i, name in enumerate(names):
            s = res["final"].get(name)
            if s is None:
                continue
            lo, hi = s["wilson95"]
            ax.bar(i, s["success_mean"], color=colours[name], alpha=0.8)
            ax.errorbar(i, s["success_mean"], yerr=[[s["success_mean"] - lo], [hi - s["success_mean"]]], color="k", capsize=4)
            ax.scatter([i] * len(s["per_seed"]), list(s["per_seed"].values()), color="k", s=10, zorder=3)
        ax.set_xticks(range(len(names)), names)
        ax.set(title=f"{task}: final success (lerobot-eval, 95% Wilson)", ylim=(0, 1))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _smooth(y: list[float], width: int = 10) -> np.ndarray:
    y = np.array(y, dtype=float)
    y = np.where(np.isnan(y), np.nanmean(y) if np.isfinite(y).any() else 0.0, y)
    kernel = np.ones(min(width, len(y))) / min(width, len(y))
    return np.convolve(np.pad(y, (len(kernel) - 1, 0), mode="edge"), kernel, mode="valid")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke run of every step (numbers are meaningless)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--out_dir", type=Path, default=Path("outputs/onpolicy"))
    parser.add_argument("--tasks", nargs="+", default=["drawer-open-v3", "button-press-v3"])
    parser.add_argument("--arms", nargs="+", default=DEFAULT_ARMS, choices=list(ARMS))
    parser.add_argument("--seeds", type=int, nargs="+")
    parser.add_argument("--demos", type=int)
    parser.add_argument("--demo_noise", type=float)
    parser.add_argument("--sft_steps", type=int)
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--eval_episodes", type=int)
    parser.add_argument("--episode_length", type=int, default=50)
    parser.add_argument("--num_envs", type=int, default=16)
    parser.add_argument("--rollout_steps", type=int, default=10)
    parser.add_argument("--update_epochs", type=int, default=2)
    parser.add_argument("--num_minibatches", type=int, default=2)
    parser.add_argument("--policy_lr", type=float, default=1e-5)
    parser.add_argument("--critic_lr", type=float, default=3e-4)
    parser.add_argument("--init_std", type=float, default=0.3)
    args = parser.parse_args()
    for key, value in PRESETS[args.quick].items():
        if getattr(args, key) is None:
            setattr(args, key, value)
    start = time.perf_counter()
    # The SFT policies depend on the demo and SFT settings only, so PPO settings can change around them.
    sft_budget = f"sft_demos{args.demos}_noise{args.demo_noise}_steps{args.sft_steps}"
    budget = (f"ppo_it{args.iterations}_env{args.num_envs}x{args.rollout_steps}_ep{args.update_epochs}"
              f"x{args.num_minibatches}_lr{args.policy_lr}_{args.critic_lr}_std{args.init_std}")
    results: dict = {"settings": {k: v for k, v in vars(args).items() if k not in ("json", "plot", "out_dir")}, "tasks": {}}
    for task in args.tasks:
        finals: dict[str, dict[int, list[bool]]] = {name: {} for name in ["sft", *args.arms]}
        curves: dict[str, dict[str, dict]] = {arm: {} for arm in args.arms}
        demos_kept = {}
        for seed in args.seeds:
            sft_dir = args.out_dir / sft_budget / task / f"seed{seed}"
            run_dir = args.out_dir / sft_budget / budget / task / f"seed{seed}"
            data, demos_kept[str(seed)] = make_demos(task, seed, args.demos, args.demo_noise, args.episode_length, sft_dir / "demos")
            sft = train_sft(data, sft_dir / "sft", args.sft_steps, seed, sft_dir / "sft.log")
            finals["sft"][seed] = evaluate(sft, task, seed, args, sft_dir / "eval_sft", sft_dir / "eval_sft.log")
            print(f"{task} seed {seed} sft          success {np.mean(finals['sft'][seed]):.3f}", flush=True)
            for arm in args.arms:
                policy = train_ppo(sft, task, arm, seed, args, run_dir / f"ppo_{arm}", run_dir / f"ppo_{arm}.log")
                curves[arm][str(seed)] = curve(run_dir / f"ppo_{arm}" / "logs.jsonl")
                finals[arm][seed] = evaluate(policy, task, seed, args, run_dir / f"eval_{arm}", run_dir / f"eval_{arm}.log")
                print(f"{task} seed {seed} {arm:<12} success {np.mean(finals[arm][seed]):.3f}", flush=True)
        results["tasks"][task] = {"demos_kept": demos_kept, "final": {k: success_summary(v) for k, v in finals.items()},
                                  "train_auc": {arm: auc_summary(c) for arm, c in curves.items()},
                                  "curves": curves}  # fmt: skip
        if args.json:  # written after each task: a partial table survives an interrupted run
            write_json_atomic(args.json, results)

    print(f"\nFinal success ({args.eval_episodes} lerobot-eval episodes per seed, seeds {args.seeds}, "
          f"{args.iterations} PPO iterations): mean ± sample std over seeds [95% Wilson over all episodes]")
    for task, res in results["tasks"].items():
        for name, s in res["final"].items():
            std = f"{s['success_std']:.3f}" if s["success_std"] is not None else "n/a"
            lo, hi = s["wilson95"]
            print(f"  {task:<18} {name:<12} {s['success_mean']:.3f} ± {std} [{lo:.3f}, {hi:.3f}]  per seed {s['per_seed']}")
    print("Training success, mean over iterations (stochastic policy): mean ± sample std over seeds [95% t]")
    for task, res in results["tasks"].items():
        for arm, a in res["train_auc"].items():
            std = f"{a['std']:.3f}" if a["std"] is not None else "n/a"
            ci = "[{:.3f}, {:.3f}]".format(*a["t95"]) if "t95" in a else ""
            print(f"  {task:<18} {arm:<12} {a['mean']:.3f} ± {std} {ci}  per seed {a['per_seed']}")
    if args.plot:
        plot(results, args.plot)
        print(f"Plot written to {args.plot}")
    finish(results, args.json, start)


if __name__ == "__main__":
    main()
