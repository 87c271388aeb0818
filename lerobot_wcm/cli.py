"""`lerobot-wcm`: the plugin's command line. Each subcommand imports its module only when run,
so `lerobot-wcm --help` starts in well under a second."""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module with a `main(argv)`, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("lerobot_wcm.demo", "CPU demo: generate data, label returns, train and evaluate critics"),
    "make-dataset": ("lerobot_wcm.data.datagen.cli", "generate a LeRobotDataset of labelled episodes (toy, metaworld)"),
    "label-returns": ("lerobot_wcm.data.label_returns", "write a dataset copy with per-frame returns"),
    "cache-latents": ("lerobot_wcm.data.latents", "write a dataset copy with a frozen vision tower's latents per camera"),
    "label-advantages": ("lerobot_wcm.data.advantages", "write a dataset copy with a critic's values and N-step advantages"),
    "eval-critic": ("lerobot_wcm.evaluation.eval_critic", "value curves, AUROC and videos of a trained critic"),
    "recipe": ("lerobot_wcm.rl.recipe", "run a recipe (recipes/*.toml): critic, advantages, policy updates, rollouts"),
    "collect-rollouts": ("lerobot_wcm.rl.rollouts", "run a LeRobot policy in MetaWorld: success rates and a rollouts dataset"),
    "push-dataset": ("lerobot_wcm.data.hub", "publish a dataset a lerobot-wcm tool wrote on the Hub, with its card"),
    "train-onpolicy": ("lerobot_wcm.rl.onpolicy.train", "PPO / Flow-SDE on a LeRobot sim env with a WCM or MLP critic"),
}


def usage() -> str:
    width = max(map(len, COMMANDS))
    lines = ["usage: lerobot-wcm <command> [--flag=value ...]", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    lines += ["", "Run `lerobot-wcm <command> --help` for a command's flags."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"lerobot-wcm: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        raise SystemExit(2)
    from lerobot.utils.utils import init_logging

    from lerobot_wcm.compat import apply_workarounds

    init_logging()
    apply_workarounds()
    importlib.import_module(COMMANDS[name][0]).main(rest)


if __name__ == "__main__":
    main()
