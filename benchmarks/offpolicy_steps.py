"""Is the off-policy benchmark's policy budget enough? Success against training steps, on one cell.

    python benchmarks/offpolicy_steps.py --out_dir outputs/offpolicy_dev_fawr --task push-v3 --seed 0 \
        --arms sft_data filtered_awr_wcm filtered_bc filtered_awr_single_frame --steps 8000 --every 1000 \
        --json benchmarks/results/offpolicy_steps.json --plot benchmarks/results/offpolicy_steps.png

``benchmarks/offpolicy.py`` trains every policy for ``policy_steps`` (1,000). On its development cell
the SFT policy trained on for another 1,000 steps on its own data rose from 10 to 25 of 50, as much
as any post-trained arm did: the budget, not the critic, may be what limits the arms (measured here:
every arm saturates by 4,000 steps, ``benchmarks/results/offpolicy_steps.json``). This script
trains each arm of one benchmark cell once, for ``--steps``, keeping a checkpoint every ``--every``
steps, on that cell's round-0 buffer (``benchmarks/offpolicy.py``'s ``--out_dir``; built at the
benchmark's settings when absent) with the benchmark's frozen estimator (``--choice``), and
evaluates every checkpoint with ``lerobot-eval`` on the benchmark's reset seeds, so that every
checkpoint of every arm pairs episode by episode. ACT trains at a constant learning rate (no
schedule) and AWR weighs the loss without changing the data order, so the checkpoint at step k is
the policy a k-step run gives: the JSON's ``budget_checkpoint_is_the_sft_policy`` compares the
``sft_data`` run's weights at ``policy_steps`` with the benchmark's SFT policy, byte for byte.

Run it on the development cell only: a step budget is a setting, chosen where nothing is reported.
The report, per arm and checkpoint: the success (95% Wilson), the difference from ``--control``
(``sft_data``, the SFT policy's own data: the SFT policy trained longer) and from the arm's own
checkpoint at the benchmark's budget, with 95% paired bootstrap intervals over the episodes.
Every step is resumable (trained runs and evaluations are kept under ``--out_dir``) and ``--json``
is rewritten as each arm finishes.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from offpolicy import ALL_ARMS, PRESETS, Cell, paired_bootstrap, parse_choice, say

from lerobot_wcm.experiment import wilson, write_json_atomic

BENCHMARK_JSON = Path(__file__).with_name("results") / "offpolicy.json"
SATURATION = 0.9  # an arm has saturated from its first checkpoint at 90% of its best success


def checkpoints(run_dir: Path) -> dict[int, Path]:
    """A lerobot-train run's saved policies by step (``checkpoints/<step>/pretrained_model``)."""
    found = {int(d.name): d / "pretrained_model" for d in (run_dir / "checkpoints").iterdir() if d.name.isdigit()}
    return dict(sorted(found.items()))


def tag(cell: Cell) -> str:
    """The name of a curve's runs and evaluations: one run per arm and step budget."""
    return f"steps{cell.cfg['policy_steps']}"


def curve(cell: Cell, arm: str, buffer: Path, choice: dict) -> dict[str, list[bool]]:
    """Train `arm` on `buffer` for the cell's ``policy_steps`` and evaluate every checkpoint:
    {step: per-episode successes}."""
    run_dir = cell.arm(arm, buffer, choice, tag(cell)).parents[2]
    out = {}
    for step, policy in checkpoints(run_dir).items():
        out[str(step)] = cell.evaluate(policy, f"{arm}_{tag(cell)}_at{step}")
        say(f"{cell.task} seed {cell.seed} {arm:<26} step {step:>6}: success {np.mean(out[str(step)]):.2f}")
    return out


def summarize(per_episode: dict[str, dict[str, list[bool]]], control: str, budget: int, n_boot: int = 10_000,
              seed: int = 0) -> dict:  # fmt: skip
    """Per arm and step: the success rate with its 95% Wilson interval, and, with `paired_bootstrap`'s
    interval, the difference from `control` at the same step and from the arm's own `budget` step;
    and the step where each arm (and every arm) has saturated (`SATURATION`)."""
    rng = np.random.default_rng(seed)

    def diff(a: list[bool], b: list[bool]) -> dict:
        return paired_bootstrap({"cell": [np.array(a, float) - np.array(b, float)]}, rng, n_boot)

    out: dict = {"success": {}, "minus_control": {}, "over_budget": {}}
    for arm, steps in per_episode.items():
        for step, s in steps.items():
            out["success"].setdefault(arm, {})[step] = {"rate": float(np.mean(s)), "wilson95": list(wilson(sum(s), len(s)))}
            if arm != control and step in per_episode.get(control, {}):
                out["minus_control"].setdefault(arm, {})[step] = diff(s, per_episode[control][step])
            if str(budget) in steps and step != str(budget):
                out["over_budget"].setdefault(arm, {})[step] = diff(s, steps[str(budget)])
    # The budget to choose: the first step where every arm has `SATURATION` of its best success.
    out["saturated_at"] = {arm: next(int(k) for k, v in steps.items() if v["rate"] >= SATURATION * max(x["rate"] for x in steps.values()))
                           for arm, steps in out["success"].items()}  # fmt: skip
    out["saturated_at_all_arms"] = max(out["saturated_at"].values(), default=None)
    return out


def markdown(payload: dict) -> str:
    """The README's tables from a results JSON: successes per arm and checkpoint, then each arm minus
    the control at each step (95% paired bootstrap)."""
    summary, per_episode, control = payload["summary"], payload["per_episode"], payload["settings"]["control"]
    steps = sorted({int(s) for arm in per_episode.values() for s in arm})
    n = payload["settings"]["eval_episodes"]
    lines = [f"| success of {n}, by step | {' | '.join(map(str, steps))} |", "|---" * (len(steps) + 1) + "|"]
    for arm, rows in per_episode.items():
        lines.append(f"| {arm} | {' | '.join(str(sum(rows[str(s)])) if str(s) in rows else '' for s in steps)} |")
    lines += ["", f"| minus {control}, by step | {' | '.join(map(str, steps))} |", "|---" * (len(steps) + 1) + "|"]
    for arm, rows in summary["minus_control"].items():
        cells = [f"{rows[str(s)]['diff']:+.2f} [{rows[str(s)]['ci95'][0]:+.2f}, {rows[str(s)]['ci95'][1]:+.2f}]"
                 if str(s) in rows else "" for s in steps]  # fmt: skip
        lines.append(f"| {arm} | {' | '.join(cells)} |")
    return "\n".join(lines)


def plot(summary: dict, path: Path, budget: int, control: str):
    """Success against steps per arm (95% Wilson bands); each arm minus the control per step.
    Returns the figure, closed."""
    from lerobot_wcm.evaluation.plots import pyplot

    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    color = {arm: f"C{i}" for i, arm in enumerate(summary["success"])}  # an arm's colour in both panels
    for arm, steps in summary["success"].items():
        x = np.array([int(s) for s in steps])
        rate = np.array([v["rate"] for v in steps.values()])
        lo, hi = np.array([v["wilson95"] for v in steps.values()]).T
        ax.plot(x, rate, marker="o", label=arm, color=color[arm])
        ax.fill_between(x, lo, hi, color=color[arm], alpha=0.12)
    for j, (arm, steps) in enumerate(summary["minus_control"].items()):
        x = np.array([int(s) for s in steps]) + 60 * (j - (len(summary["minus_control"]) - 1) / 2)  # side by side
        d = np.array([v["diff"] for v in steps.values()])
        err = np.abs(np.array([v["ci95"] for v in steps.values()]).T - d)
        bx.errorbar(x, d, yerr=err, fmt="o", capsize=2, label=arm, color=color[arm])
    for a in (ax, bx):
        a.axvline(budget, color="gray", ls="--", lw=1)
        a.set_xlabel("policy training steps (dashed: the benchmark's budget)")
        if a.get_legend_handles_labels()[0]:  # no arm is paired with the control until both finish
            a.legend(fontsize=7)
    bx.axhline(0, color="gray", lw=0.8)
    ax.set(ylabel="success rate", ylim=(0, 1.05))
    ax.set_title("success per checkpoint (95% Wilson)", fontsize=9)
    bx.set(ylabel=f"success minus {control}")
    bx.set_title(f"each arm minus {control}, same step (95% paired bootstrap)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return fig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out_dir", type=Path, default=Path("outputs/offpolicy_v2"), help="benchmarks/offpolicy.py's")
    parser.add_argument("--task", default="push-v3", help="the development task: a budget is chosen where nothing is reported")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--arms", nargs="+", default=["sft_data", "filtered_awr_wcm", "filtered_bc"], choices=ALL_ARMS)
    parser.add_argument("--control", default="sft_data", choices=ALL_ARMS, help="every arm is paired with it step by step")
    parser.add_argument("--steps", type=int, default=8000)
    parser.add_argument("--every", type=int, default=1000, help="steps between checkpoints, each evaluated")
    parser.add_argument("--choice", help="EST/NORM/BETA (default: the frozen choice in benchmarks/results/offpolicy.json)")
    parser.add_argument("--jobs", type=int, default=2, help="arms trained side by side")
    parser.add_argument("--json", type=Path)
    parser.add_argument("--plot", type=Path)
    parser.add_argument("--markdown", action="store_true", help="print the README's tables from --json and exit")
    args = parser.parse_args()
    if args.markdown:
        print(markdown(json.loads(args.json.read_text())))
        return
    if args.steps % args.every:
        parser.error(f"--steps {args.steps} is not a multiple of --every {args.every}")
    choice = parse_choice(args.choice) if args.choice else json.loads(BENCHMARK_JSON.read_text())["selection"]["choice"]
    start = time.perf_counter()
    base = Cell.under(args.out_dir / "full", args.task, args.seed, PRESETS[False])
    budget = base.cfg["policy_steps"]
    buffer = base.buffer()  # the benchmark's: its SFT policy and rollouts at the benchmark's budget
    cell = Cell(args.task, args.seed, {**base.cfg, "policy_steps": args.steps, "save_every": args.every}, base.root)
    settings = {"task": args.task, "seed": args.seed, "arms": args.arms, "control": args.control, "steps": args.steps,
                "every": args.every, "budget": budget, "choice": choice, "eval_episodes": base.cfg["eval_episodes"]}  # fmt: skip
    sft = base.evaluate(base.sft(), "sft_r0")  # the policy the loop starts from, for reference
    results: dict[str, dict[str, list[bool]]] = {}
    lock = threading.Lock()

    def write() -> None:
        done = {arm: results[arm] for arm in args.arms if arm in results}  # --arms' order, not the finishing one
        summary = summarize(done, args.control, budget)
        same = None
        if "sft_data" in done and str(budget) in done["sft_data"]:
            ckpt = checkpoints(cell.policy(f"sft_data_{tag(cell)}").parents[2])[budget]
            same = filecmp.cmp(ckpt / "model.safetensors", base.sft() / "model.safetensors", shallow=False)
        payload = {"settings": settings, "budget_checkpoint_is_the_sft_policy": same, "summary": summary,
                   "sft_policy": sft, "per_episode": done}  # fmt: skip
        if args.json:
            write_json_atomic(args.json, payload)
        if args.plot:
            plot(summary, args.plot, budget, args.control)

    def one(arm: str) -> None:
        out = curve(cell, arm, buffer, choice)
        with lock:
            results[arm] = out
            write()

    with ThreadPoolExecutor(max(args.jobs, 1)) as pool:
        for job in [pool.submit(one, arm) for arm in args.arms]:
            job.result()
    for arm, steps in ((arm, results[arm]) for arm in args.arms):
        print(f"  {arm:<26} " + "  ".join(f"{s}: {np.mean(v):.2f}" for s, v in steps.items()))
    print(f"Done in {time.perf_counter() - start:.0f} s.")


if __name__ == "__main__":
    main()
