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
shown in full by --dry_run, so it can be copied by hand. A finished step is recorded with its
exact command in `{out}/recipe_state.json` and skipped next time; change its command (a --set or
--override) or pass --from=STEP to run it again. Each step's output also goes to `{out}/logs/`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import string
import tomllib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from lerobot_wcm.experiment import bin_path, run

STATE_FILE = "recipe_state.json"
SHIPPED = resources.files("lerobot_wcm.recipes")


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


def load_recipe(path: Path) -> dict:
    """The recipe with its includes resolved: their vars are defaults, their steps come first."""
    recipe = tomllib.loads(path.read_text())
    unknown = set(recipe) - {"description", "include", "vars", "steps", "rounds"}
    if unknown:
        raise ValueError(f"{path}: unknown top-level keys {sorted(unknown)}.")
    merged = {"vars": {}, "steps": [], "rounds": None}
    for inc in recipe.get("include", []):
        sub = load_recipe(find_recipe(str(path.parent / inc)))  # next to this file, else a shipped one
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
    count = string.Formatter().vformat(str(rounds["count"]), (), variables)  # may be "{rounds}"
    for r in range(1, int(count) + 1):
        steps += [_step(s, f"{s['name']}@{r}", {**variables, "round": str(r), "prev": str(r - 1)}) for s in rounds["steps"]]
    names = [s.name for s in steps]
    if len(set(names)) != len(names):
        raise ValueError(f"Step names must be unique, got {names}.")
    return steps, variables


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


def run_recipe(path: Path, sets: dict[str, str], overrides: list[str], start_from: str | None = None, dry_run: bool = False) -> Path:
    """Run the recipe's unfinished steps; return its output folder ({out})."""
    steps, variables = expand(load_recipe(path), sets)
    steps = apply_overrides(steps, overrides)
    if "out" not in variables:
        raise ValueError(f"{path} defines no `out` variable: it names the folder for the state and the logs.")
    out = Path(variables["out"])
    if start_from is not None and start_from not in {s.name for s in steps}:
        raise ValueError(f"--from names no step {start_from!r}; the steps are {[s.name for s in steps]}.")
    state_file = out / STATE_FILE
    done: dict[str, list[str]] = json.loads(state_file.read_text()) if state_file.is_file() else {}
    rerun = False
    for step in steps:
        rerun |= step.name == start_from
        if dry_run:
            print(f"# {step.name}\n{shlex.join(step.argv)}\n")
            continue
        if not rerun and done.get(step.name) == list(step.argv):
            print(f"[recipe] {step.name}: done, skipped", flush=True)
            continue
        rerun = True  # a step that runs again invalidates everything after it
        print(f"[recipe] {step.name}", flush=True)
        run(_command(step), log=out / "logs" / f"{step.name}.log", echo=True, single_thread=False)
        done[step.name] = list(step.argv)
        out.mkdir(parents=True, exist_ok=True)
        tmp = state_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(done, indent=1))
        tmp.replace(state_file)
    return out


def main(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="lerobot-wcm recipe", description=__doc__.split("\n\n")[0])
    parser.add_argument("recipe", help="a recipe file, or the name of a shipped one: " + ", ".join(
        sorted(p.name.removesuffix(".toml") for p in SHIPPED.iterdir() if p.name.endswith(".toml"))))
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override a [vars] entry")
    parser.add_argument("--override", action="append", default=[], metavar="STEP:--flag=value",
                        help="replace or add one argument of a step")
    parser.add_argument("--from", dest="start_from", metavar="STEP", help="run again from this step on")
    parser.add_argument("--dry_run", action="store_true", help="print every resolved command and run nothing")
    args = parser.parse_args(argv)
    sets = {}
    for item in args.set:
        name, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--set wants NAME=VALUE, got {item!r}")
        sets[name] = value
    run_recipe(find_recipe(args.recipe), sets, args.override, args.start_from, args.dry_run)
