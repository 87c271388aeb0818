"""`lerobot-wcm demo`: the CPU demo, end to end, on data it generates.

1. generate a small MetaWorld dataset (success, near-success, random-motion and stall episodes;
   `--env=toy` uses the toy reaching task instead, which needs no MuJoCo), 2. label returns,
3. train WCM and the single-frame baseline with `lerobot-train` on the training episodes,
4. evaluate both on held-out episodes, 5. print a comparison table, 6. write plots, a value-curve
video and the critics.

Held-out episodes are split by reset id, so a stall and the success it was paired with stay in
the same split. Every step is an ordinary command; the demo prints each one before running it.
Besides the table it prints the stall gap: per held-out stall/success pair, how often each critic
ranks the success above its stall at the same step (`stall_pair_win_rates`), WCM minus
single-frame, with a 95% bootstrap CI over the pairs (`lerobot_wcm.evaluation.metrics.stall_gap`).

The run is built in a staging folder next to `--output_dir` and renamed into place only when
every step has finished, so a crash leaves no `--output_dir` behind and a rerun just works.
"""

from __future__ import annotations

import importlib.util
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from lerobot_wcm.experiment import (
    ABLATIONS,
    bin_path,
    critic_values,
    episode_reset_ids,
    eval_critic,
    run,
    split_by_reset,
    train_critic,
    write_json_atomic,
)

CRITICS = {name: ABLATIONS[name] for name in ("wcm", "single_frame")}
TABLE_KEYS = ("auroc_25", "auroc_50", "auroc_75", "auroc_last", "spearman", "mse", "td_error")
ENVS = ("metaworld", "toy")
# (env, quick) -> tasks, episodes per kind and task, frames per episode at most, the held-out
# fraction of reset ids, training steps and batch, the generated image size and the size the
# critics encode (smaller is faster; the videos keep the generated size). The quick MetaWorld run
# trades image size (32 px) and episode length (40 frames: drawer-open successes take 22-23) for
# more episodes, and holds out half the reset ids, so that it evaluates on about 60 episodes
# (about 15 stall/success pairs) instead of a handful.
PRESETS: dict[tuple[str, bool], dict] = {
    ("metaworld", False): dict(tasks=["drawer-open-v3", "button-press-v3"], episodes_per_kind=30, max_steps=60,
                               val_fraction=0.25, steps=800, batch_size=32, image_size=64, critic_image_size=32),
    ("metaworld", True): dict(tasks=["drawer-open-v3"], episodes_per_kind=30, max_steps=40, val_fraction=0.5,
                              steps=150, batch_size=16, image_size=32, critic_image_size=32),
    ("toy", False): dict(tasks=None, episodes_per_kind=50, max_steps=60, val_fraction=0.25, steps=1000,
                         batch_size=32, image_size=32, critic_image_size=32),
    ("toy", True): dict(tasks=None, episodes_per_kind=15, max_steps=60, val_fraction=0.5, steps=150,
                        batch_size=16, image_size=32, critic_image_size=32),
}
# The paired stall statistic compares these two critics (when both are run).
GAP_CRITICS = ("wcm", "single_frame")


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
    max_steps: int | None = None
    val_fraction: float | None = None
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
              f"--image_size={cfg.setting('image_size')}", f"--max_steps={cfg.setting('max_steps')}"]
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


def format_gap(gap: dict) -> str:
    a, b = GAP_CRITICS
    if gap["n_pairs"] < 2:
        return f"Stall gap: {gap['n_pairs']} held-out stall/success pair(s), too few for a confidence interval."
    return (
        f"Stall vs its paired success ({gap['n_pairs']} held-out pairs; share of matched steps where the success "
        f"is valued higher, 0.5 = chance):\n  {a} {gap['win_rate_a']:.3f}, {b} {gap['win_rate_b']:.3f}; "
        f"gap {a} - {b} {gap['gap']:+.3f}, {100 * gap['level']:.0f}% bootstrap CI over the pairs "
        f"[{gap['ci_low']:+.3f}, {gap['ci_high']:+.3f}] (one training seed: the CI covers which pairs are held out, "
        "not training noise)"
    )


def format_kinds(results: dict[str, dict]) -> str:
    """The mid-episode AUROC of each failure kind against the successes, per critic."""
    kinds = sorted({k for summary in results.values() for k in summary.get("auroc_by_kind", {})})
    cells = [
        f"{name} " + ", ".join(f"{k} {v:.3f}" if (v := summary["auroc_by_kind"].get(k)) is not None else f"{k} n/a" for k in kinds)
        for name, summary in results.items()
    ]
    return "AUROC by failure kind at mid-episode: " + "; ".join(cells)


def check_config(cfg: DemoConfig) -> None:
    if cfg.env not in ENVS:
        raise ValueError(f"--env must be one of {ENVS}, got {cfg.env!r}")
    unknown = [c for c in cfg.critics if c not in CRITICS]
    if unknown:
        raise ValueError(f"Unknown critics {unknown}; the demo compares {list(CRITICS)}.")
    if not 0.0 < cfg.setting("val_fraction") < 1.0:
        raise ValueError(f"--val_fraction must be in (0, 1), got {cfg.setting('val_fraction')}")
    if cfg.env == "metaworld" and importlib.util.find_spec("metaworld") is None:
        raise ImportError(
            "The MetaWorld demo needs the metaworld extra: pip install 'lerobot_policy_wcm[metaworld]' "
            "(or run the simulator-free demo with --env=toy)."
        )


def build(cfg: DemoConfig, out: Path) -> tuple[dict[str, dict], dict | None, dict[str, float]]:
    """Every step of the demo, written under `out` (the staging folder): summaries, the stall gap
    (None unless both GAP_CRITICS run) and the wall time of each phase."""
    from lerobot_wcm.evaluation.metrics import stall_gap, to_jsonable

    times: dict[str, float] = {}
    tic = time.perf_counter()
    raw, labelled = out / "data" / "raw", out / "data" / "labelled"
    repo_id = make_data(cfg, raw)
    run([bin_path("lerobot-wcm"), "label-returns", f"--dataset.repo_id={repo_id}", f"--dataset.root={raw}",
         f"--output_dir={labelled}", f"--output_repo_id={repo_id}_returns"])
    repo_id += "_returns"
    train_eps, val_eps = split_by_reset(labelled, val_fraction=cfg.setting("val_fraction"), seed=cfg.seed)
    reset_ids = episode_reset_ids(labelled)
    write_json_atomic(out / "split.json", {"train": train_eps, "val": val_eps, "reset_ids": reset_ids})
    print(f"\n{len(train_eps)} training episodes, {len(val_eps)} held-out episodes (split by reset id)")
    times["data"], tic = time.perf_counter() - tic, time.perf_counter()

    results: dict[str, dict] = {}
    steps = cfg.setting("steps")
    run_dirs = {}
    for name in cfg.critics:
        flags = [*CRITICS[name], f"--reward_model.image_size={cfg.setting('critic_image_size')}"]
        run_dirs[name] = train_critic(labelled, repo_id, train_eps, flags, out / "critics" / name, steps, cfg.seed,
                                      cfg.setting("batch_size"))
    times["training"], tic = time.perf_counter() - tic, time.perf_counter()
    for name in cfg.critics:
        results[name] = eval_critic(run_dirs[name], labelled, repo_id, val_eps, out / "eval" / name, videos=int(name == "wcm"))
    write_json_atomic(out / "summary.json", results)

    gap = None
    if all(name in cfg.critics for name in GAP_CRITICS):
        values = {name: critic_values(run_dirs[name], labelled, repo_id, val_eps)[0] for name in GAP_CRITICS}
        gap = to_jsonable({
            "definition": (
                "Per held-out reset id holding a stall and its paired (successful) success episode: the share of the "
                "steps both episodes reach at which the critic values the success above the stall (ties 1/2). "
                f"gap = {GAP_CRITICS[0]} minus {GAP_CRITICS[1]}, mean over pairs; the CI is a percentile bootstrap "
                "over the pairs (10,000 resamples), one training seed."
            ),
            "critics": list(GAP_CRITICS),
            **stall_gap(values[GAP_CRITICS[0]], values[GAP_CRITICS[1]], reset_ids),
        })
        write_json_atomic(out / "stall_gap.json", gap)
    times["evaluation"] = time.perf_counter() - tic
    return results, gap, times


def demo(cfg: DemoConfig) -> dict[str, dict]:
    from lerobot_wcm.data.dataset_io import atomic_output_dir

    check_config(cfg)
    out = Path(cfg.output_dir).resolve()
    if out.exists():
        raise FileExistsError(f"{out} exists; pass a new --output_dir (the demo never overwrites a run).")
    start = time.perf_counter()
    with atomic_output_dir(out) as work:
        print(f"Building the run in {work}; it is moved to {out} once every step has finished.")
        results, gap, times = build(cfg, work)
        repoint_paths(work, out)
    n_val = len(json.loads((out / "split.json").read_text())["val"])
    print(f"\nHeld-out evaluation ({n_val} episodes):\n{format_table(results)}\n{format_kinds(results)}")
    if gap is not None:
        print(f"\n{format_gap(gap)}")
    phases = ", ".join(f"{k} {v:.0f} s" for k, v in times.items())
    print(f"\nDone in {time.perf_counter() - start:.0f} s ({phases}). Summary: {out / 'summary.json'}"
          + (f", stall gap: {out / 'stall_gap.json'}" if gap is not None else ""))
    print(f"Plots: {out / 'eval'}/*/value_curves.png, kind_summary.png; video: {out / 'eval' / 'wcm' / 'videos'}")
    print(f"Trained critics: {out / 'critics'}/*/checkpoints/last/pretrained_model")
    return results


def repoint_paths(work: Path, out: Path) -> None:
    """The tools record their absolute paths (lerobot-train's train_config.json, the generation
    record): point those at where the run ends up, not at the staging folder."""
    for path in work.rglob("*.json"):
        text = path.read_text()
        if str(work) in text:
            path.write_text(text.replace(str(work), str(out)))


def main(argv: list[str] | None = None) -> None:
    import draccus

    demo(draccus.parse(DemoConfig, args=argv))
