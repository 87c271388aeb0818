"""`lerobot-wcm recipe`: run a recipe file's steps in order, resuming after the finished ones.

    lerobot-wcm recipe awr_act                                  # a shipped recipe, by name
    lerobot-wcm recipe my_recipe.toml --set out=outputs/run2    # a file; override a variable
    lerobot-wcm recipe awr_act --override train_policy:--steps=500 --dry_run

A recipe is a TOML file (see recipes/):

    description = "..."
    include = ["wcm_critic.toml"]          # optional: another recipe's vars and steps come first
    [vars]                                  # {name} in any step is replaced by its value
    out = "outputs/recipes/x"
    [[steps]]
    name = "label_returns"                  # unique; what --override and --from refer to
    run = "lerobot-wcm label-returns --dataset.repo_id={repo_id} ..."
    [rounds]                                # optional: the off-policy loop
    count = "{rounds}"                      # a number or a variable; these steps run for
                                            # {round} = 1..count, with {prev} = round - 1
    [[rounds.steps]]
    ...

Every step is an ordinary `lerobot-train` / `lerobot-wcm` command, printed before it runs and
shown in full by --dry_run, so it can be copied by hand. A step's output is its `--output_dir`.
Each step is recorded with its exact command in `{out}/recipe_state.json`, as "started" before it
runs and "done" after; a done step is skipped next time. Change its command (a --set or
--override) or pass --from=STEP to run it, and every step after it, again: the tools never
overwrite, so the runner first moves the step's old output aside, to a sibling
`<output_dir>.superseded-<UTC time>` (nothing is deleted). A `lerobot-train` step that was
interrupted (still "started", with the same command) after saving a checkpoint is resumed instead,
with `--config_path=<output_dir>/checkpoints/last/pretrained_model/train_config.json --resume=true`.
--dry_run also prints what would be skipped, moved aside (`mv ...`) or resumed.
Each step's terminal output also goes to `{out}/logs/<step>.log`.
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import string
import tomllib
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import resources
from pathlib import Path

from lerobot_wcm.experiment import bin_path, run

STATE_FILE = "recipe_state.json"
SHIPPED = resources.files("lerobot_wcm.recipes")
SUPERSEDED = ".superseded-"  # an old output moved aside: <output_dir>.superseded-<UTC time>
STARTED, DONE = "started", "done"


@dataclass(frozen=True)
class Step:
    name: str  # unique in the expanded recipe ("train_policy", "train_policy@2" in round 2)
    argv: tuple[str, ...]


def find_recipe(name_or_path: str) -> Path:
    """A path to a recipe file, or the name of a shipped one (`awr_act` -> recipes/awr_act.toml)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    shipped = SHIPPED / f"{path.stem}.toml"
    if shipped.is_file():
        return Path(str(shipped))
    names = sorted(p.name.removesuffix(".toml") for p in SHIPPED.iterdir() if p.name.endswith(".toml"))
    raise FileNotFoundError(f"No recipe file {name_or_path!r}; the shipped recipes are {names}.")


def load_recipe(path: Path, _chain: tuple[Path, ...] = ()) -> dict:
    """The recipe with its includes resolved: their vars are defaults, their steps come first."""
    here = Path(path).resolve()
    if here in _chain:
        cycle = " -> ".join(p.name for p in (*_chain[_chain.index(here):], here))
        raise ValueError(f"{path}: recipes include each other in a cycle ({cycle}).")
    recipe = tomllib.loads(path.read_text())
    unknown = set(recipe) - {"description", "include", "vars", "steps", "rounds"}
    if unknown:
        raise ValueError(f"{path}: unknown top-level keys {sorted(unknown)}.")
    merged = {"vars": {}, "steps": [], "rounds": None}
    for inc in recipe.get("include", []):
        sub = load_recipe(find_recipe(str(path.parent / inc)), (*_chain, here))  # next to this file, else a shipped one
        merged["vars"].update(sub["vars"])
        merged["steps"] += sub["steps"]
    merged["vars"].update(recipe.get("vars", {}))
    merged["steps"] += recipe.get("steps", [])
    merged["rounds"] = recipe.get("rounds")
    return merged


def expand(recipe: dict, overrides: dict[str, str]) -> tuple[list[Step], dict]:
    """Substitute the variables into every step; rounds become `name@round` steps."""
    variables = {k: str(v) for k, v in recipe["vars"].items()}
    unknown = set(overrides) - set(variables)
    if unknown:
        raise ValueError(f"--set of unknown variables {sorted(unknown)}; this recipe's are {sorted(variables)}.")
    variables.update(overrides)
    steps = [_step(s, s["name"], variables) for s in recipe["steps"]]
    rounds = recipe["rounds"] or {"count": 0, "steps": []}
    if "count" not in rounds:
        raise ValueError("[rounds] needs a count: a whole number, or a variable such as \"{rounds}\".")
    for r in range(1, _round_count(rounds["count"], variables) + 1):
        steps += [_step(s, f"{s['name']}@{r}", {**variables, "round": str(r), "prev": str(r - 1)}) for s in rounds["steps"]]
    names = [s.name for s in steps]
    if len(set(names)) != len(names):
        raise ValueError(f"Step names must be unique, got {names}.")
    return steps, variables


def _round_count(count, variables: dict[str, str]) -> int:
    """`rounds.count`: a whole number >= 0, given directly or through a variable ("{rounds}")."""
    try:
        text = string.Formatter().vformat(str(count), (), variables)
    except KeyError as e:
        raise ValueError(f"[rounds] count {count!r} uses the undefined variable {e}; define it under [vars].") from None
    if re.fullmatch(r"\s*[0-9]+\s*", text) is None:
        via = f" (from {count!r})" if text != str(count) else ""
        raise ValueError(f"[rounds] count must be a whole number >= 0, got {text!r}{via}.")
    return int(text)


def _step(spec: dict, name: str, variables: dict[str, str]) -> Step:
    try:
        text = string.Formatter().vformat(spec["run"], (), variables)
    except KeyError as e:
        raise ValueError(f"Step {name!r} uses the undefined variable {e}; define it under [vars].") from None
    return Step(name, tuple(shlex.split(text)))


def apply_overrides(steps: list[Step], overrides: list[str]) -> list[Step]:
    """`STEP:--flag=value` replaces that flag in STEP (every round of it), or appends it."""
    for item in overrides:
        target, sep, arg = item.partition(":")
        if not sep or not arg.startswith("--"):
            raise ValueError(f"--override wants STEP:--flag=value, got {item!r}.")
        hits = [i for i, s in enumerate(steps) if s.name.split("@")[0] == target]
        if not hits:
            raise ValueError(f"--override names no step {target!r}; the steps are {sorted({s.name.split('@')[0] for s in steps})}.")
        flag = arg.split("=", 1)[0]
        for i in hits:
            kept = [a for a in steps[i].argv if a.split("=", 1)[0] != flag]
            steps[i] = Step(steps[i].name, (*kept, arg))
    return steps


def _command(step: Step) -> list[str]:
    """The step's argv, with the plugin's own console scripts taken from this environment."""
    exe, *rest = step.argv
    return [bin_path(exe) if exe.startswith("lerobot-") else exe, *rest]


def step_output(argv: tuple[str, ...]) -> Path | None:
    """A step's output: its `--output_dir` (None for a step without one)."""
    found = None
    for i, arg in enumerate(argv):
        if arg.startswith("--output_dir="):
            found = arg.split("=", 1)[1]
        elif arg == "--output_dir" and i + 1 < len(argv):
            found = argv[i + 1]
    return Path(found) if found else None


def resume_config(argv: tuple[str, ...]) -> Path | None:
    """For a lerobot-train step: its last checkpoint's train_config.json, if one was saved."""
    output = step_output(argv)
    if Path(argv[0]).name != "lerobot-train" or output is None:
        return None
    last = output / "checkpoints" / "last"
    config = last / "pretrained_model" / "train_config.json"
    return config if config.is_file() and (last / "training_state").is_dir() else None


def superseded_path(output: Path) -> Path:
    """Where an old output is moved aside: a sibling `<name>.superseded-<UTC time>[-n]`."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    aside, n = output.with_name(f"{output.name}{SUPERSEDED}{stamp}"), 2
    while aside.exists() or aside.is_symlink():
        aside, n = output.with_name(f"{output.name}{SUPERSEDED}{stamp}-{n}"), n + 1
    return aside


@dataclass(frozen=True)
class Action:
    """What the runner does with one step."""

    argv: tuple[str, ...] | None  # what runs; None: done, skipped
    move: tuple[Path, Path] | None = None  # (old output, where it goes) before it runs
    resume_from: Path | None = None  # the checkpoint an interrupted lerobot-train step resumes from


def _decide(step: Step, record: dict | None, rerun: bool) -> Action:
    same = record is not None and record["argv"] == list(step.argv)
    if not rerun and same and record["status"] == DONE:
        return Action(None)
    if not rerun and same and record["status"] == STARTED and (config := resume_config(step.argv)):
        # The same lerobot-train command was interrupted after a checkpoint: LeRobot's own resume,
        # which takes everything (--output_dir included) from the checkpoint's train_config.json.
        return Action((step.argv[0], f"--config_path={config}", "--resume=true"), resume_from=config.parent.parent)
    output = step_output(step.argv)
    if output is not None and (output.exists() or output.is_symlink()):
        return Action(step.argv, move=(output, superseded_path(output)))
    return Action(step.argv)


def _load_state(state_file: Path) -> dict[str, dict]:
    """{step: {"argv": [...], "status": "started" | "done"}}; an older file's bare argv lists are done."""
    state = json.loads(state_file.read_text()) if state_file.is_file() else {}
    return {k: v if isinstance(v, dict) else {"argv": v, "status": DONE} for k, v in state.items()}


def _save_state(state_file: Path, state: dict[str, dict]) -> None:
    state_file.parent.mkdir(parents=True, exist_ok=True)
    tmp = state_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    tmp.replace(state_file)  # atomic: a kill leaves the old state or the new one


def run_recipe(path: Path, sets: dict[str, str], overrides: list[str], start_from: str | None = None, dry_run: bool = False) -> Path:
    """Run the recipe's unfinished steps; return its output folder ({out})."""
    steps, variables = expand(load_recipe(path), sets)
    steps = apply_overrides(steps, overrides)
    if "out" not in variables:
        raise ValueError(f"{path} defines no `out` variable: it names the folder for the state and the logs.")
    out = Path(variables["out"])
    if start_from is not None and start_from not in {s.name for s in steps}:
        raise ValueError(f"--from names no step {start_from!r}; the steps are {[s.name for s in steps]}.")
    for step in steps:
        output = step_output(step.argv)
        if output is not None and out.resolve().is_relative_to(output.resolve()):
            raise ValueError(f"Step {step.name!r} writes to {output}, which holds the recipe's folder {out} "
                             "(its state and logs); give the step an --output_dir of its own.")
    state_file = out / STATE_FILE
    state = _load_state(state_file)
    rerun = False
    for step in steps:
        rerun |= step.name == start_from
        action = _decide(step, state.get(step.name), rerun)
        if action.argv is None:
            print(f"# {step.name}: done, would be skipped\n{shlex.join(step.argv)}\n" if dry_run
                  else f"[recipe] {step.name}: done, skipped", flush=True)
            continue
        rerun = True  # a step that runs again invalidates everything after it
        if dry_run:
            note = f": interrupted, would resume from {action.resume_from}" if action.resume_from else ""
            move = f"mv {shlex.join(map(str, action.move))}\n" if action.move else ""
            print(f"# {step.name}{note}\n{move}{shlex.join(action.argv)}\n")
            continue
        if action.move:
            old, aside = action.move
            old.rename(aside)  # a sibling: same filesystem, nothing copied or lost
            print(f"[recipe] {step.name}: moved its old output {old} aside to {aside}", flush=True)
        print(f"[recipe] {step.name}" + (f": resuming from {action.resume_from}" if action.resume_from else ""), flush=True)
        state[step.name] = {"argv": list(step.argv), "status": STARTED}
        _save_state(state_file, state)
        run(_command(Step(step.name, action.argv)), log=out / "logs" / f"{step.name}.log", echo=True, single_thread=False)
        state[step.name]["status"] = DONE
        _save_state(state_file, state)
    return out


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="lerobot-wcm recipe", description=__doc__.split("\n\n")[0])
    parser.add_argument("recipe", help="a recipe file, or the name of a shipped one: " + ", ".join(
        sorted(p.name.removesuffix(".toml") for p in SHIPPED.iterdir() if p.name.endswith(".toml"))))
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a [vars] entry")
    parser.add_argument("--override", action="append", default=[], metavar="STEP:--flag=value",
                        help="replace or add one argument of a step")
    parser.add_argument("--from", dest="start_from", metavar="STEP", help="run this step and every later one again (their old outputs are moved aside)")
    parser.add_argument("--dry_run", action="store_true", help="print every resolved command and run nothing")
    args = parser.parse_args(argv)
    sets = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set wants NAME=VALUE, got {item!r}")
        sets[name] = value
    run_recipe(find_recipe(args.recipe), sets, args.override, args.start_from, args.dry_run)
