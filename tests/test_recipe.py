"""The recipe runner: variables, includes, rounds, overrides, resuming; the shipped recipes parse."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import pytest

from lerobot_wcm.cli import COMMANDS
from lerobot_wcm.rl.recipe import SHIPPED, apply_overrides, expand, find_recipe, load_recipe, run_recipe

PY = shlex.quote(sys.executable)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _counting_recipe(tmp_path: Path, fail_at: str = "") -> Path:
    """Steps a, b, then c1..c{rounds}, each appending its name to ran.txt; the rounds' step exits 1 at `fail_at`."""
    step = PY + r''' -c "import sys; open('{out}/ran.txt', 'a').write('%s '); sys.exit('%s' == '%s')"'''
    steps = "".join(f'\n[[steps]]\nname = "{n}"\nrun = """{step % (n, n, "")}"""\n' for n in ("a", "b"))
    loop = step % ("c{round}", "c{round}", "{fail}")
    rounds = f'\n[rounds]\ncount = "{{rounds}}"\n[[rounds.steps]]\nname = "c"\nrun = """{loop}"""\n'
    return _write(tmp_path / "r.toml", f'[vars]\nout = "{tmp_path}"\nfail = "{fail_at}"\nrounds = 2\n{steps}{rounds}')


def test_variables_includes_and_rounds_expand_in_order(tmp_path):
    _write(tmp_path / "base.toml", '[vars]\nout = "o"\nx = 1\n[[steps]]\nname = "first"\nrun = "echo {x} {out}"\n')
    top = _write(tmp_path / "top.toml", 'include = ["base.toml"]\n[vars]\nx = 2\n[[steps]]\nname = "second"\nrun = "echo \'a b\' {x}"\n'
                 '[rounds]\ncount = 2\n[[rounds.steps]]\nname = "loop"\nrun = "echo {round} {prev}"\n')
    steps, variables = expand(load_recipe(top), {"out": "elsewhere"})
    assert [(s.name, s.argv) for s in steps] == [
        ("first", ("echo", "2", "elsewhere")), ("second", ("echo", "a b", "2")),
        ("loop@1", ("echo", "1", "0")), ("loop@2", ("echo", "2", "1")),
    ]
    assert variables["x"] == "2"
    with pytest.raises(ValueError, match="unknown variables.*'y'"):
        expand(load_recipe(top), {"y": "1"})
    bad = _write(tmp_path / "bad.toml", '[vars]\nout = "o"\n[[steps]]\nname = "s"\nrun = "echo {missing}"\n')
    with pytest.raises(ValueError, match="undefined variable 'missing'"):
        expand(load_recipe(bad), {})


def test_overrides_replace_or_append_a_flag_in_every_round(tmp_path):
    recipe = {"vars": {"out": "o"}, "steps": [{"name": "train", "run": "lerobot-train --steps=10 --batch_size=4"}],
              "rounds": {"count": 2, "steps": [{"name": "loop", "run": "lerobot-train --steps=5"}]}}
    steps, _ = expand(recipe, {})
    steps = apply_overrides(steps, ["train:--steps=99", "loop:--seed=3"])
    assert steps[0].argv == ("lerobot-train", "--batch_size=4", "--steps=99")
    assert steps[1].argv == steps[2].argv == ("lerobot-train", "--steps=5", "--seed=3")
    with pytest.raises(ValueError, match="no step 'nope'"):
        apply_overrides(steps, ["nope:--x=1"])
    with pytest.raises(ValueError, match="STEP:--flag=value"):
        apply_overrides(steps, ["train--x=1"])


def test_runner_resumes_after_the_finished_steps(tmp_path):
    ran = tmp_path / "ran.txt"
    with pytest.raises(RuntimeError, match="Command failed"):
        run_recipe(_counting_recipe(tmp_path, fail_at="c1"), {}, [])
    assert ran.read_text().split() == ["a", "b", "c1"]
    assert set(json.loads((tmp_path / "recipe_state.json").read_text())) == {"a", "b"}

    run_recipe(_counting_recipe(tmp_path), {}, [])  # fixed: a and b are done, c1 and c2 run
    assert ran.read_text().split() == ["a", "b", "c1", "c1", "c2"]
    run_recipe(_counting_recipe(tmp_path), {}, [])  # everything done: nothing runs
    assert ran.read_text().split() == ["a", "b", "c1", "c1", "c2"]
    run_recipe(_counting_recipe(tmp_path), {"rounds": "3"}, [])  # one more round: only c3
    assert ran.read_text().split()[-1] == "c3" and len(ran.read_text().split()) == 6
    run_recipe(_counting_recipe(tmp_path), {"rounds": "3"}, [], start_from="b")  # b and all after it
    assert ran.read_text().split()[6:] == ["b", "c1", "c2", "c3"]


@pytest.mark.parametrize("name", sorted(p.name.removesuffix(".toml") for p in SHIPPED.iterdir() if p.name.endswith(".toml")))
def test_shipped_recipes_are_ordinary_commands(name, capsys):
    path = find_recipe(name)
    steps, variables = expand(load_recipe(path), {})
    assert "out" in variables and steps
    for step in steps:
        exe = step.argv[0]
        assert exe in ("lerobot-train", "lerobot-wcm"), step
        if exe == "lerobot-wcm":
            assert step.argv[1] in COMMANDS, step
        assert all("{" not in a or "beta" in a for a in step.argv), step  # every variable substituted
    run_recipe(path, {}, [], dry_run=True)
    assert capsys.readouterr().out.count("# ") == len(steps)


def test_required_shipped_recipes_exist():
    with pytest.raises(FileNotFoundError, match="shipped recipes are"):
        find_recipe("no_such_recipe")
    shipped = {p.name.removesuffix(".toml") for p in SHIPPED.iterdir()}
    assert {"wcm_critic", "wcm_advantages", "recap_pi05", "recap_pi0", "awr_pi0", "awr_act"} <= shipped


@pytest.mark.slow
def test_awr_act_recipe_runs_end_to_end_and_resumes(tmp_path, monkeypatch):
    """The CPU recipe, shrunk: data, critic, advantages, AWR ACT and rollouts merged into the buffer."""
    monkeypatch.setenv("MUJOCO_GL", "egl")
    sets = {"out": str(tmp_path), "episodes_per_kind": "1", "critic_steps": "2", "critic_batch_size": "4",
            "policy_steps": "2", "policy_batch_size": "4", "rollouts": "1", "rounds": "1"}
    tiny_act = ["--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1"]
    overrides = [f"train_policy:{f}" for f in tiny_act] + ["train_critic:--reward_model.dim_model=32", "collect_rollouts:--max_steps=8"]
    path = find_recipe("awr_act")
    run_recipe(path, sets, overrides)
    report = json.loads((tmp_path / "data" / "round1" / "meta" / "wcm_rollouts.json").read_text())
    assert report["overall"]["episodes"] == 1 and 0.0 <= report["success_rate"] <= 1.0
    info = json.loads((tmp_path / "data" / "round1" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4 + 1  # the generated buffer (1 per kind) plus the rollout
    state = json.loads((tmp_path / "recipe_state.json").read_text())
    assert list(state) == ["make_dataset", "label_returns@1", "train_critic@1", "label_advantages@1", "train_policy@1", "collect_rollouts@1"]
    before = (tmp_path / "data" / "round1" / "meta" / "info.json").stat().st_mtime_ns
    run_recipe(path, sets, overrides)  # everything is done: nothing runs again
    assert (tmp_path / "data" / "round1" / "meta" / "info.json").stat().st_mtime_ns == before
