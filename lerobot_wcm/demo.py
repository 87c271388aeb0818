"""`lerobot-wcm demo`: the CPU demo, end to end, on data it generates.

1. generate a small MetaWorld dataset (success, near-success, random-motion and stall episodes;
   `--env=toy` uses the toy reaching task instead, which needs no MuJoCo), 2. label returns,
3. train WCM and the single-frame baseline with `lerobot-train` on the training episodes,
4. evaluate both on held-out episodes, 5. print a comparison table, 6. write plots, a value-curve
video and the critics.

Held-out episodes are split by reset id, so a stall and the success it was paired with stay in
the same split. Every step is an ordinary command; the demo prints each one before running it.
"""

from __future__ import annotations

import importlib.util
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_wcm.experiment import ABLATIONS, bin_path, eval_critic, run, split_by_reset, train_critic

CRITICS = {name: ABLATIONS[name] for name in ("wcm", "single_frame")}
TABLE_KEYS = ("auroc_25", "auroc_50", "auroc_75", "auroc_last", "spearman", "mse", "td_error")
ENVS = ("metaworld", "toy")
# (env, quick) -> tasks, episodes per kind and task, training steps and batch, the generated image
# size and the size the critics encode (smaller is faster; the videos keep the generated size).
PRESETS: dict[tuple[str, bool], dict] = {
    ("metaworld", False): dict(tasks=["drawer-open-v3", "button-press-v3"], episodes_per_kind=30, steps=800,
                               batch_size=32, image_size=64, critic_image_size=32),
    ("metaworld", True): dict(tasks=["drawer-open-v3"], episodes_per_kind=8, steps=150,
                              batch_size=16, image_size=64, critic_image_size=32),
    ("toy", False): dict(tasks=None, episodes_per_kind=50, steps=1000, batch_size=32, image_size=32, critic_image_size=32),
    ("toy", True): dict(tasks=None, episodes_per_kind=12, steps=150, batch_size=16, image_size=32, critic_image_size=32),
}


@dataclass
class DemoConfig:
    output_dir: Path = Path("outputs/wcm_demo")
    # A short smoke run instead of the full demo (see the README for measured times).
    quick: bool = False
    # "metaworld" (MuJoCo, rendered camera) or "toy" (a 2-D reaching task, no simulator).
    env: str = "metaworld"
    seed: int = 0
    # Overrides of the preset of (env, quick).
    tasks: list[str] | None = None
    episodes_per_kind: int | None = None
    steps: int | None = None
    batch_size: int | None = None
    image_size: int | None = None
    critic_image_size: int | None = None
    critics: list[str] = field(default_factory=lambda: list(CRITICS))

    def setting(self, name: str):
        value = getattr(self, name)
        return PRESETS[(self.env, self.quick)][name] if value is None else value


def make_data(cfg: DemoConfig, raw: Path) -> str:
    """Run the generator; return the dataset's repo id."""
    common = [f"--output_dir={raw}", f"--episodes_per_kind={cfg.setting('episodes_per_kind')}", f"--seed={cfg.seed}",
              f"--image_size={cfg.setting('image_size')}"]
    if cfg.env == "toy":
        run([bin_path("lerobot-wcm"), "make-dataset", "toy", *common, "--repo_id=local/wcm_demo"])
    else:
        tasks = json.dumps(cfg.setting("tasks")).replace(" ", "").replace('"', "")
        run([bin_path("lerobot-wcm"), "make-dataset", "metaworld", *common, f"--tasks={tasks}", "--num_workers=2", "--repo_id=local/wcm_demo"])
    return "local/wcm_demo"


def format_table(results: dict[str, dict]) -> str:
    header = f"{'critic':<14}" + "".join(f"{k:>12}" for k in TABLE_KEYS)
    rows = [header, "-" * len(header)]
    for name, summary in results.items():
        cells = "".join(f"{summary[k]:>12.3f}" if summary.get(k) is not None else f"{'n/a':>12}" for k in TABLE_KEYS)
        rows.append(f"{name:<14}{cells}")
    return "\n".join(rows)


def demo(cfg: DemoConfig) -> dict[str, dict]:
    if cfg.env not in ENVS:
        raise ValueError(f"--env must be one of {ENVS}, got {cfg.env!r}")
    unknown = [c for c in cfg.critics if c not in CRITICS]
    if unknown:
        raise ValueError(f"Unknown critics {unknown}; the demo compares {list(CRITICS)}.")
    if cfg.env == "metaworld" and importlib.util.find_spec("metaworld") is None:
        raise ImportError(
            "The MetaWorld demo needs the metaworld extra: pip install 'lerobot_policy_wcm[metaworld]' "
            "(or run the simulator-free demo with --env=toy)."
        )
    out = Path(cfg.output_dir).resolve()
    if out.exists():
        raise FileExistsError(f"{out} exists; pass a new --output_dir (the demo never overwrites a run).")
    raw, labelled = out / "data" / "raw", out / "data" / "labelled"
    start = time.perf_counter()
    repo_id = make_data(cfg, raw)
    run([bin_path("lerobot-wcm"), "label-returns", f"--dataset.repo_id={repo_id}", f"--dataset.root={raw}",
         f"--output_dir={labelled}", f"--output_repo_id={repo_id}_returns"])
    repo_id += "_returns"
    train_eps, val_eps = split_by_reset(labelled, val_fraction=0.25, seed=cfg.seed)
    print(f"\n{len(train_eps)} training episodes, {len(val_eps)} held-out episodes (split by reset id)")

    results: dict[str, dict] = {}
    steps = cfg.setting("steps")
    for name in cfg.critics:
        flags = [*CRITICS[name], f"--reward_model.image_size={cfg.setting('critic_image_size')}"]
        run_dir = train_critic(labelled, repo_id, train_eps, flags, out / "critics" / name, steps, cfg.seed, cfg.setting("batch_size"))
        results[name] = eval_critic(run_dir, labelled, repo_id, val_eps, out / "eval" / name, videos=int(name == "wcm"))

    (out / "summary.json").write_text(json.dumps(results, indent=2))
    print(f"\nHeld-out evaluation ({len(val_eps)} episodes):\n{format_table(results)}")
    print(f"\nDone in {time.perf_counter() - start:.0f} s. Summary: {out / 'summary.json'}")
    print(f"Plots: {out / 'eval'}/*/value_curves.png, kind_summary.png; video: {out / 'eval' / 'wcm' / 'videos'}")
    print(f"Trained critics: {out / 'critics'}/*/checkpoints/last/pretrained_model")
    return results


def main(argv: list[str] | None = None) -> None:
    import draccus

    demo(draccus.parse(DemoConfig, args=argv))
