"""Off-policy RL on MetaWorld: behaviour cloning vs AWR with a single-frame critic vs AWR with WCM.

    python benchmarks/offpolicy.py [--quick] [--json PATH] [--tasks drawer-open-v3] [--seeds 0 1] \
        [--episodes_per_kind 40] [--critic_steps 400] [--policy_steps 1000] [--rollouts 30]

The data is `make-dataset metaworld`'s mixed-quality buffer (scripted successes, near-success,
random-motion and stall failures), so plain behaviour cloning imitates failures too. For each seed:

1. two critics are trained on the whole buffer with `lerobot-train --reward_model.type=wcm`: the
   single-frame critic and WCM (lerobot_wcm.experiment.ABLATIONS);
2. `lerobot-wcm label-advantages` labels the buffer with each critic's N-step advantages;
3. three ACT policies (`weighted_act`, the same network and steps) are trained with `lerobot-train`:
   `bc` (no weights), `single_frame` and `wcm` (`--sample_weighting.type=awr` on that critic's
   advantages);
4. each policy runs the same `--rollouts` episodes per task in simulation, from reset states that
   the buffer does not hold (lerobot_wcm.rl.rollouts.evaluate_policy); the success rate is reported.

It prints mean ± sample std (ddof=1) of the success rate over seeds; `--json` writes
{method: {"success_mean", "success_std", "seeds", "per_seed"}} (`success_std` is None for a single
seed; `per_seed` maps each seed to its rate) and writes it atomically. Runs are resumable
(finished steps are kept under --out_dir).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from lerobot_wcm.experiment import (
    ABLATIONS,
    bin_path,
    finish,
    make_metaworld_data,
    run,
    train_critic,
    write_json_atomic,
)

METHODS = ("bc", "single_frame", "wcm")
# A CPU-sized ACT: 32 px frames, a small transformer, 10-step chunks (half a second at 20 fps), and
# a learning rate of 1e-4 for the whole network: ACT's 1e-5 suits a pretrained backbone, not a
# from-scratch one trained for a thousand steps.
ACT_FLAGS = [
    "--policy.type=weighted_act", "--policy.device=cpu", "--policy.push_to_hub=false",
    "--policy.pretrained_backbone_weights=null", "--policy.dim_model=128", "--policy.n_heads=4",
    "--policy.dim_feedforward=512", "--policy.n_encoder_layers=2", "--policy.n_decoder_layers=1",
    "--policy.chunk_size=10", "--policy.n_action_steps=10", "--policy.optimizer_lr=1e-4",
    "--policy.optimizer_lr_backbone=1e-4",
]
PRESETS = {
    False: {"episodes_per_kind": 40, "critic_steps": 400, "policy_steps": 1000, "rollouts": 30, "seeds": [0, 1]},
    True: {"episodes_per_kind": 3, "critic_steps": 20, "policy_steps": 20, "rollouts": 2, "seeds": [0]},
}


def label_advantages(critic: Path, data: Path, repo_id: str, out: Path, n_step: int, log: Path) -> tuple[Path, str]:
    if not out.exists():
        run([bin_path("lerobot-wcm"), "label-advantages", f"--critic={critic}", f"--dataset.repo_id={repo_id}",
             f"--dataset.root={data}", f"--n_step={n_step}", "--device=cpu", f"--output_dir={out}",
             f"--output_repo_id={repo_id}_advantages"], log)
    return out, f"{repo_id}_advantages"


def train_policy(data: Path, repo_id: str, out: Path, steps: int, seed: int, batch_size: int, extra: list[str], log: Path) -> Path:
    policy = out / "checkpoints" / "last" / "pretrained_model"
    if not policy.is_dir():
        run([bin_path("lerobot-train"), *ACT_FLAGS, f"--dataset.repo_id={repo_id}", f"--dataset.root={data}", *extra,
             f"--output_dir={out}", f"--steps={steps}", f"--batch_size={batch_size}", "--num_workers=1",
             f"--log_freq={max(steps // 10, 1)}", f"--save_freq={steps}", f"--seed={seed}", "--wandb.enable=false"], log)
    return policy


def summarize(per_seed: dict[int, float]) -> dict:
    """Mean and sample std (ddof=1; None for one seed) of the success rates, with every seed's value."""
    v = np.array(list(per_seed.values()), dtype=float)
    return {
        "success_mean": float(v.mean()),
        "success_std": float(v.std(ddof=1)) if len(v) > 1 else None,
        "seeds": len(v),
        "per_seed": {str(seed): rate for seed, rate in per_seed.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="a smoke run of every step (numbers are meaningless)")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--out_dir", type=Path, default=Path("outputs/offpolicy"))
    parser.add_argument("--tasks", nargs="+", default=["drawer-open-v3"])
    parser.add_argument("--image_size", type=int, default=32)
    parser.add_argument("--episodes_per_kind", type=int)
    parser.add_argument("--critic_steps", type=int)
    parser.add_argument("--policy_steps", type=int)
    parser.add_argument("--batch_size", type=int, default=32)
    parser.add_argument("--n_step", type=int, default=10)
    parser.add_argument("--awr_beta", type=float, default=1.0)
    parser.add_argument("--rollouts", type=int, help="evaluation episodes per task and policy")
    parser.add_argument("--seeds", type=int, nargs="+")
    args = parser.parse_args()
    cfg = {k: getattr(args, k) if getattr(args, k, None) is not None else v for k, v in PRESETS[args.quick].items()}
    out = args.out_dir / f"{len(args.tasks)}tasks_{cfg['episodes_per_kind']}eps_{args.image_size}px"
    start = time.perf_counter()

    from lerobot_wcm.rl.rollouts import evaluate_policy

    data, repo_id = make_metaworld_data(out / "data", args.tasks, cfg["episodes_per_kind"], args.image_size, "local/offpolicy")
    budget = f"critic{cfg['critic_steps']}_policy{cfg['policy_steps']}_bs{args.batch_size}_beta{args.awr_beta}"
    awr = ["--sample_weighting.type=awr", f"--sample_weighting.extra_params={{beta: {args.awr_beta}, w_max: 20.0}}"]
    success: dict[str, dict[int, float]] = {m: {} for m in METHODS}
    for seed in cfg["seeds"]:
        run_dir = out / budget / f"seed{seed}"
        inputs = {"bc": (data, repo_id, [])}
        for critic in METHODS[1:]:
            critic_dir = run_dir / f"critic_{critic}"
            if not (critic_dir / "checkpoints").is_dir():
                train_critic(data, repo_id, None, ABLATIONS[critic] + [f"--reward_model.image_size={args.image_size}"],
                             critic_dir, cfg["critic_steps"], seed, args.batch_size, log=run_dir / f"critic_{critic}.log")
            adv, adv_repo = label_advantages(critic_dir, data, repo_id, run_dir / f"data_{critic}", args.n_step,
                                             run_dir / f"advantages_{critic}.log")
            inputs[critic] = (adv, adv_repo, awr)
        for method, (root, rid, extra) in inputs.items():
            result_file = run_dir / f"policy_{method}" / "rollouts.json"
            if not result_file.is_file():
                policy = train_policy(root, rid, run_dir / f"policy_{method}", cfg["policy_steps"], seed, args.batch_size,
                                      extra, run_dir / f"policy_{method}.log")
                result = evaluate_policy(policy, args.tasks, cfg["rollouts"], seed=1000 + seed, image_size=args.image_size)
                write_json_atomic(result_file, result)  # its presence marks the step done: never half-written
            success[method][seed] = json.loads(result_file.read_text())["success_rate"]
            print(f"seed {seed} {method:<13} success {success[method][seed]:.3f}", flush=True)

    results = {m: summarize(v) for m, v in success.items()}
    print(f"\nSuccess rate over {cfg['rollouts']} rollouts per task ({', '.join(args.tasks)}), mean ± sample std over seeds "
          f"{cfg['seeds']}; ACT trained {cfg['policy_steps']} steps, critics {cfg['critic_steps']} steps:")
    for m, r in results.items():
        std = f"{r['success_std']:.3f}" if r["success_std"] is not None else "n/a"
        per_seed = [round(v, 3) for v in r["per_seed"].values()]
        print(f"  {m:<13} {r['success_mean']:.3f} ± {std}   per seed {per_seed}")
    finish(results, args.json, start)


if __name__ == "__main__":
    main()
