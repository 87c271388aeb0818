"""The recipe runner: variables, includes, rounds, overrides, resuming, reruns that move the old
output aside, interrupted lerobot-train steps resumed from their checkpoint; the shipped recipes."""

from __future__ import annotations

import json
import shlex
import shutil
import sys
from pathlib import Path

import pytest

from lerobot_wcm.cli import COMMANDS
from lerobot_wcm.rl.recipe import SHIPPED, apply_overrides, expand, find_recipe, load_recipe, run_recipe

PY = shlex.quote(sys.executable)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# A tool that, like every real one, refuses an --output_dir that exists; it writes --text, followed
# by the text of its --input's output, to <output_dir>/v.txt.
REFUSING_TOOL = """import pathlib, sys
args = dict(a[2:].split("=", 1) for a in sys.argv[1:])
out = pathlib.Path(args["output_dir"])
if out.exists():
    raise FileExistsError(f"Output directory {out} already exists")
text = args["text"] + (pathlib.Path(args["input"], "v.txt").read_text() if "input" in args else "")
out.mkdir(parents=True)
(out / "v.txt").write_text(text)
"""

# A stand-in for lerobot-train with its rules: it refuses an existing --output_dir unless
# --resume=true, which takes the run's config from --config_path. It saves one checkpoint
# (checkpoints/last/{pretrained_model/train_config.json,training_state}) and can be told to die
# before it ($FAKE_TRAIN_FAIL=early) or after it (=late). Every call's argv goes to calls.jsonl.
FAKE_TRAIN = """import json, os, pathlib, sys
calls = pathlib.Path(__file__).with_name("calls.jsonl")
with calls.open("a") as f:
    f.write(json.dumps(sys.argv[1:]) + "\\n")
args = dict(a[2:].split("=", 1) for a in sys.argv[1:])
if args.get("resume") == "true":
    config = json.loads(pathlib.Path(args["config_path"]).read_text())
    out = pathlib.Path(config["output_dir"])
else:
    out = pathlib.Path(args["output_dir"])
    if out.is_dir():
        raise FileExistsError(f"Output directory {out} already exists and resume is False.")
    config = {"output_dir": str(out), "steps": int(args["steps"])}
out.mkdir(parents=True, exist_ok=True)
fail = os.environ.get("FAKE_TRAIN_FAIL", "")
if fail == "early":
    sys.exit(1)
last = out / "checkpoints" / "last"
(last / "pretrained_model").mkdir(parents=True, exist_ok=True)
(last / "training_state").mkdir(exist_ok=True)
(last / "pretrained_model" / "train_config.json").write_text(json.dumps(config))
if fail == "late":
    sys.exit(1)
(out / "finished").write_text(str(config["steps"]))
"""


def _refusing_recipe(tmp_path: Path) -> Path:
    """Steps a -> b -> c, each refusing an existing output; a's text depends on the variable `tag`."""
    tool = _write(tmp_path / "tool.py", REFUSING_TOOL)
    flags = {"a": "--text=a{tag}", "b": "--input={out}/a --text=b", "c": "--input={out}/b --text=c"}
    steps = "".join(f'\n[[steps]]\nname = "{n}"\nrun = "{PY} {tool} {f} --output_dir={{out}}/{n}"\n' for n, f in flags.items())
    return _write(tmp_path / "refusing.toml", f'[vars]\nout = "{tmp_path / "out"}"\ntag = 1\n{steps}')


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
    state = json.loads((tmp_path / "recipe_state.json").read_text())
    assert {k: v["status"] for k, v in state.items()} == {"a": "done", "b": "done", "c@1": "started"}

    run_recipe(_counting_recipe(tmp_path), {}, [])  # fixed: a and b are done, c1 and c2 run
    assert ran.read_text().split() == ["a", "b", "c1", "c1", "c2"]
    run_recipe(_counting_recipe(tmp_path), {}, [])  # everything done: nothing runs
    assert ran.read_text().split() == ["a", "b", "c1", "c1", "c2"]
    run_recipe(_counting_recipe(tmp_path), {"rounds": "3"}, [])  # one more round: only c3
    assert ran.read_text().split()[-1] == "c3" and len(ran.read_text().split()) == 6
    run_recipe(_counting_recipe(tmp_path), {"rounds": "3"}, [], start_from="b")  # b and all after it
    assert ran.read_text().split()[6:] == ["b", "c1", "c2", "c3"]


def test_a_rerun_moves_the_refused_output_aside_and_really_rewrites_it(tmp_path, capsys):
    """--from and a changed --set rerun steps whose tools refuse an existing output, as every real
    one does: the old output is moved aside, kept, and the step and all later ones really run again."""
    recipe, out = _refusing_recipe(tmp_path), tmp_path / "out"

    def texts() -> list[str]:
        return [(out / n / "v.txt").read_text() for n in "abc"]

    def aside(n: str) -> list[Path]:
        return sorted(out.glob(f"{n}.superseded-*"), key=lambda p: p.stat().st_mtime_ns)

    run_recipe(recipe, {}, [])
    assert texts() == ["a1", "ba1", "cba1"]
    (out / "b" / "first").touch()  # marks the first b
    run_recipe(recipe, {}, [], start_from="b")  # b and c run again; a is done
    assert texts() == ["a1", "ba1", "cba1"]
    assert not (out / "b" / "first").exists()  # b was really rewritten ...
    (b_old,) = aside("b")
    assert (b_old / "first").exists() and (b_old / "v.txt").read_text() == "ba1"  # ... and the old one kept
    assert len(aside("c")) == 1 and aside("a") == []
    assert "moved its old output" in capsys.readouterr().out

    run_recipe(recipe, {"tag": "2"}, [], dry_run=True)  # shows the three moves, does nothing
    shown = capsys.readouterr().out
    assert shown.count("\nmv ") == 3 and f"mv {out / 'a'} {out / 'a'}.superseded-" in shown
    assert "--text=a2" in shown and texts() == ["a1", "ba1", "cba1"] and len(aside("b")) == 1

    run_recipe(recipe, {"tag": "2"}, [])  # a's command changed: a, b and c run again
    assert texts() == ["a2", "ba2", "cba2"]
    assert [(p / "v.txt").read_text() for p in aside("a")] == ["a1"]
    assert [(p / "v.txt").read_text() for p in aside("b")] == ["ba1", "ba1"]  # two names, same second or not
    assert [(p / "v.txt").read_text() for p in aside("c")] == ["cba1", "cba1"]
    state = json.loads((out / "recipe_state.json").read_text())
    assert {k: v["status"] for k, v in state.items()} == {"a": "done", "b": "done", "c": "done"}
    assert "--text=a2" in state["a"]["argv"]

    capsys.readouterr()
    run_recipe(recipe, {"tag": "2"}, [])  # all done: nothing runs, nothing moves
    assert capsys.readouterr().out.count("done, skipped") == 3 and len(aside("c")) == 2


def test_an_interrupted_lerobot_train_step_resumes_from_its_checkpoint(tmp_path, capsys, monkeypatch):
    """A lerobot-train step that died after a checkpoint, with the same command, gets LeRobot's
    --config_path=.../train_config.json --resume=true; before a checkpoint, or after --from or a
    change, it runs afresh with its old output moved aside."""
    (tmp_path / "bin").mkdir()
    fake = _write(tmp_path / "bin" / "lerobot-train", f"#!{sys.executable}\n{FAKE_TRAIN}")
    fake.chmod(0o755)
    out = tmp_path / "out"
    recipe = _write(tmp_path / "train.toml", f'[vars]\nout = "{out}"\nsteps = 4\n[[steps]]\nname = "train"\n'
                    f'run = "{fake} --steps={{steps}} --output_dir={{out}}/train"\n[[steps]]\nname = "after"\n'
                    f'run = "{PY} -c pass --output_dir={{out}}/after"\n')
    ckpt = out / "train" / "checkpoints" / "last"

    def calls() -> list[list[str]]:
        return [json.loads(line) for line in (tmp_path / "bin" / "calls.jsonl").read_text().splitlines()]

    def status() -> str:
        return json.loads((out / "recipe_state.json").read_text())["train"]["status"]

    def dry(*args, **kwargs) -> str:
        capsys.readouterr()
        run_recipe(recipe, *args, dry_run=True, **kwargs)
        return capsys.readouterr().out

    monkeypatch.setenv("FAKE_TRAIN_FAIL", "early")  # killed before its first checkpoint
    with pytest.raises(RuntimeError, match="Command failed"):
        run_recipe(recipe, {}, [])
    assert status() == "started" and (out / "train").is_dir() and not ckpt.exists()
    assert "\nmv " in dry({}, []) and "--resume" not in dry({}, [])  # nothing to resume: afresh

    monkeypatch.setenv("FAKE_TRAIN_FAIL", "late")  # killed after a checkpoint
    with pytest.raises(RuntimeError, match="Command failed"):
        run_recipe(recipe, {}, [])
    assert calls()[-1] == ["--steps=4", f"--output_dir={out}/train"]  # the refusing tool ran: old output moved
    assert len(list(out.glob("train.superseded-*"))) == 1 and status() == "started" and ckpt.is_dir()

    config = ckpt / "pretrained_model" / "train_config.json"
    shown = dry({}, [])
    assert f"# train: interrupted, would resume from {ckpt}\n{fake} --config_path={config} --resume=true\n" in shown
    assert "\nmv " not in shown.split("# after")[0]
    for changed in (dry({"steps": "5"}, []), dry({}, ["train:--seed=1"]), dry({}, [], start_from="train")):
        assert "--resume" not in changed and f"mv {out / 'train'} " in changed  # a fresh run instead

    monkeypatch.delenv("FAKE_TRAIN_FAIL")
    run_recipe(recipe, {}, [])
    assert calls()[-1] == [f"--config_path={config}", "--resume=true"]
    assert (out / "train" / "finished").read_text() == "4" and status() == "done"
    assert len(list(out.glob("train.superseded-*"))) == 1  # resumed in place: nothing more moved aside
    n = len(calls())
    run_recipe(recipe, {}, [])  # done: not run, not resumed again
    assert len(calls()) == n


def test_rounds_count_must_be_a_whole_number(tmp_path):
    def recipe(count: str) -> dict:
        return load_recipe(_write(tmp_path / "r.toml", f'[vars]\nout = "o"\nrounds = "two"\n[rounds]\ncount = {count}\n'
                                  '[[rounds.steps]]\nname = "s"\nrun = "echo {round}"\n'))

    assert [s.name for s in expand(recipe("2"), {})[0]] == ["s@1", "s@2"]
    assert [s.name for s in expand(recipe('"{rounds}"'), {"rounds": "3"})[0]] == ["s@1", "s@2", "s@3"]
    with pytest.raises(ValueError, match=r"count must be a whole number >= 0, got 'two' \(from '\{rounds\}'\)"):
        expand(recipe('"{rounds}"'), {})
    for bad in ("2.5", "-1", "true", '"x"'):
        with pytest.raises(ValueError, match="count must be a whole number"):
            expand(recipe(bad), {})
    with pytest.raises(ValueError, match="undefined variable 'nope'"):
        expand(recipe('"{nope}"'), {})


def test_an_include_cycle_is_refused(tmp_path):
    _write(tmp_path / "self.toml", 'include = ["self.toml"]\n[vars]\nout = "o"\n')
    with pytest.raises(ValueError, match=r"include each other in a cycle \(self.toml -> self.toml\)"):
        load_recipe(tmp_path / "self.toml")
    _write(tmp_path / "a.toml", 'include = ["b.toml"]\n')
    _write(tmp_path / "b.toml", 'include = ["a.toml"]\n')
    with pytest.raises(ValueError, match=r"cycle \(a.toml -> b.toml -> a.toml\)"):
        load_recipe(tmp_path / "a.toml")
    _write(tmp_path / "base.toml", '[vars]\nout = "o"\n[[steps]]\nname = "s"\nrun = "echo"\n')
    _write(tmp_path / "twice.toml", 'include = ["base.toml", "base.toml"]\n')  # a repeat is no cycle
    assert len(load_recipe(tmp_path / "twice.toml")["steps"]) == 2


def test_a_step_may_not_write_over_the_recipe_folder(tmp_path):
    recipe = _write(tmp_path / "r.toml", f'[vars]\nout = "{tmp_path}/o"\n[[steps]]\nname = "s"\nrun = "echo --output_dir={tmp_path}"\n')
    with pytest.raises(ValueError, match="holds the recipe's folder"):
        run_recipe(recipe, {}, [], dry_run=True)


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


@pytest.mark.slow
def test_shipped_wcm_critic_reruns_a_changed_training_afresh_and_keeps_the_old_output(toy_dataset, labelled_dataset, tmp_path, capsys):
    """The shipped wcm_critic, shrunk, on the toy dataset: its real lerobot-train and eval-critic steps
    refuse an existing output; a changed --set trains afresh, with the old critic and its evaluation
    moved aside."""
    out = tmp_path / "wcm"
    sets = {"repo_id": "local/toy", "root": str(toy_dataset), "out": str(out), "critic_steps": "2", "critic_batch_size": "4",
            "critic_device": "cpu"}
    tiny = ["--reward_model.text_encoder=null", "--reward_model.dim_model=32", "--reward_model.cnn_channels=[8,16,16]",
            "--reward_model.sigreg_num_directions=16", "--num_workers=0"]
    overrides = [f"train_critic:{f}" for f in tiny] + ["eval_critic:--episodes=[0,23]"]
    path = find_recipe("wcm_critic")
    steps = apply_overrides(expand(load_recipe(path), sets)[0], overrides)
    assert [s.name for s in steps] == ["label_returns", "train_critic", "eval_critic"]
    # label_returns is done already: its output is the conftest's labelled copy, made by the same tool
    # with the same flags (local/toy -> local/toy_returns). That saves one process.
    shutil.copytree(labelled_dataset, out / "data" / "returns")
    state_file = out / "recipe_state.json"
    state_file.write_text(json.dumps({"label_returns": {"argv": list(steps[0].argv), "status": "done"}}))

    run_recipe(path, sets, overrides)
    ckpts = out / "critic" / "checkpoints"
    assert (ckpts / "last").resolve().name == "000002"
    first_eval = (out / "critic_eval" / "summary.json").read_text()
    capsys.readouterr()
    run_recipe(path, sets, overrides, start_from="train_critic", dry_run=True)
    shown = capsys.readouterr().out
    assert "# label_returns: done, would be skipped" in shown
    assert f"mv {out / 'critic'} {out / 'critic'}.superseded-" in shown
    assert f"mv {out / 'critic_eval'} {out / 'critic_eval'}.superseded-" in shown

    run_recipe(path, {**sets, "critic_steps": "3"}, overrides)  # lerobot-train alone would refuse: the dir exists
    assert (ckpts / "last").resolve().name == "000003"
    assert json.loads((ckpts / "last" / "pretrained_model" / "train_config.json").read_text())["steps"] == 3
    (old_critic,) = out.glob("critic.superseded-*")
    assert (old_critic / "checkpoints" / "last").resolve().name == "000002"
    (old_eval,) = out.glob("critic_eval.superseded-*")
    assert (old_eval / "summary.json").read_text() == first_eval
    assert (out / "critic_eval" / "summary.json").read_text() != first_eval  # the new critic's evaluation
    assert not list((out / "data").glob("returns.superseded-*"))  # label_returns was done: skipped
    state = json.loads(state_file.read_text())
    assert {k: v["status"] for k, v in state.items()} == dict.fromkeys(["label_returns", "train_critic", "eval_critic"], "done")
    assert "--steps=3" in state["train_critic"]["argv"]


@pytest.mark.slow
def test_an_interrupted_lerobot_train_run_is_resumed_by_lerobot_train(labelled_dataset, tmp_path, capsys):
    """A real lerobot-train step killed after its first checkpoint (the state says "started" for the
    same command) is resumed by LeRobot from that checkpoint, in place."""
    out = tmp_path / "run"
    train = ("lerobot-train --reward_model.type=wcm --reward_model.device=cpu --reward_model.text_encoder=null "
             "--reward_model.dim_model=32 --reward_model.cnn_channels=[8,16,16] --reward_model.sigreg_num_directions=16 "
             f"--dataset.repo_id=local/toy_returns --dataset.root={labelled_dataset} --steps=2 --save_freq=1 "
             "--batch_size=4 --num_workers=0 --output_dir={out}/critic")
    recipe = _write(tmp_path / "train.toml", f'[vars]\nout = "{out}"\n[[steps]]\nname = "train"\nrun = "{train}"\n')
    run_recipe(recipe, {}, [])
    ckpts, state_file = out / "critic" / "checkpoints", out / "recipe_state.json"
    assert sorted(p.name for p in ckpts.iterdir()) == ["000001", "000002", "last"]
    # Killed after the first checkpoint:
    shutil.rmtree(ckpts / "000002")
    (ckpts / "last").unlink()
    (ckpts / "last").symlink_to("000001")
    state = json.loads(state_file.read_text())
    state["train"]["status"] = "started"
    state_file.write_text(json.dumps(state))

    capsys.readouterr()
    run_recipe(recipe, {}, [], dry_run=True)
    config = ckpts / "last" / "pretrained_model" / "train_config.json"
    assert capsys.readouterr().out == (f"# train: interrupted, would resume from {ckpts / 'last'}\n"
                                       f"lerobot-train --config_path={config} --resume=true\n\n")
    run_recipe(recipe, {}, [])
    resumed = json.loads((ckpts / "000002" / "pretrained_model" / "train_config.json").read_text())
    assert resumed["resume"] is True and resumed["steps"] == 2
    assert "Resuming data order" in (out / "logs" / "train.log").read_text()
    assert (ckpts / "last").resolve().name == "000002" and not list(out.glob("critic.superseded-*"))
    assert json.loads(state_file.read_text())["train"]["status"] == "done"


def test_the_siglip_gemma_recipe_caches_the_frozen_tower_and_trains_an_lm_trunk():
    steps, _ = expand(load_recipe(find_recipe("wcm_critic_siglip_gemma")), {"repo_id": "me/data", "root": "d", "out": "o"})
    argv = {s.name: s.argv for s in steps}
    assert list(argv) == ["label_returns", "cache_latents", "train_critic", "eval_critic"]
    assert argv["cache_latents"] == (
        "lerobot-wcm", "cache-latents", "--dataset.repo_id=me/data_returns", "--dataset.root=o/data/returns",
        "--vision_pretrained_name=google/siglip-base-patch16-224", "--device=cuda",
        "--output_dir=o/data/latents", "--output_repo_id=me/data_latents",
    )  # fmt: skip
    train = argv["train_critic"]
    assert train[0] == "lerobot-train"
    assert {
        "--reward_model.type=wcm", "--reward_model.vision_encoder=hf",
        "--reward_model.vision_pretrained_name=google/siglip-base-patch16-224",  # the tower the cache was made with
        "--reward_model.freeze_vision_encoder=true", "--reward_model.trunk=hf_lm",
        "--reward_model.trunk_pretrained_name=google/gemma-3-270m", "--reward_model.dim_model=640",
        "--dataset.repo_id=me/data_latents", "--dataset.root=o/data/latents", "--output_dir=o/critic",
    } <= set(train)  # fmt: skip
    # Its --reward_model flags parse into a valid critic config (parsing needs no Hub).
    import draccus

    from lerobot_wcm.critic.configuration_wcm import WCMConfig

    flags = [f"--{a.removeprefix('--reward_model.')}" for a in train if a.startswith("--reward_model.")]
    flags = [f for f in flags if not f.startswith(("--type=", "--device="))] + ["--device=cpu"]
    config = draccus.parse(WCMConfig, args=flags)
    assert (config.trunk, config.trunk_pretrained_name, config.freeze_vision_encoder) == ("hf_lm", "google/gemma-3-270m", True)
    # Evaluation reads the labelled images: the trained critic holds the tower.
    assert "--dataset.root=o/data/returns" in argv["eval_critic"] and "--critic=o/critic" in argv["eval_critic"]
