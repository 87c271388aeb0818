"""`collect-rollouts`: a tiny ACT trained by lerobot-train runs in MetaWorld; its episodes look like
generated data, carry the env's success, are deterministic for a seed and merge with the generator's."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from conftest import dir_digest, run_lerobot_train  # noqa: E402
from test_datagen_metaworld import _col, _episodes, _frames  # noqa: E402

from lerobot_wcm.constants import ALL_EPISODE_KINDS, EPISODE_KIND_KEY, RESET_ID_KEY, ROLLOUT_KIND, SUCCESS_KEY  # noqa: E402
from lerobot_wcm.data.datagen import metaworld as mw  # noqa: E402
from lerobot_wcm.data.dataset_io import DatasetSource  # noqa: E402
from lerobot_wcm.rl import rollouts  # noqa: E402

TASK = "button-press-v3"  # the shortest scripted successes: a short max_steps still has them
MAX_STEPS = 25
SIM = dict(image_size=32, max_steps=MAX_STEPS)  # the generator settings of the training data


@pytest.fixture(scope="module")
def generated(tmp_path_factory) -> Path:
    cfg = mw.MetaWorldGenConfig(output_dir=tmp_path_factory.mktemp("gen") / "ds", tasks=[TASK], episodes_per_kind=1, **SIM)
    return mw.generate(cfg)


@pytest.fixture(scope="module")
def policy(generated, tmp_path_factory) -> Path:
    """A 2-step ACT from a real lerobot-train run on the generated data (it will not succeed)."""
    out = tmp_path_factory.mktemp("train") / "act"
    run_lerobot_train(
        out, 2, "--policy.type=act", "--dataset.repo_id=local/wcm_metaworld", f"--dataset.root={generated}",
        "--policy.pretrained_backbone_weights=null", "--policy.dim_model=32", "--policy.n_heads=2",
        "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
        "--policy.chunk_size=5", "--policy.n_action_steps=5", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--batch_size=2", "--wandb.enable=false",
    )
    return out / "checkpoints" / "last" / "pretrained_model"


def _cfg(policy: Path, output_dir: Path | None, **kw) -> rollouts.CollectRolloutsConfig:
    return rollouts.CollectRolloutsConfig(policy=str(policy), output_dir=output_dir, **{"tasks": [TASK], "episodes": 2, **SIM, **kw})


@pytest.fixture(scope="module")
def collected(policy, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ro") / "rollouts"
    return out, rollouts.collect_rollouts(_cfg(policy, out))


def _info(root: Path) -> dict:
    return json.loads((root / "meta/info.json").read_text())


@pytest.fixture
def no_simulation(monkeypatch) -> None:
    """Any simulated rollout fails the test: the refusals below must come before the first step."""

    def rollout(*args, **kwargs):
        raise AssertionError("an episode was simulated before the bad input was refused")

    monkeypatch.setattr(rollouts, "_run_batch", rollout)


def _assert_replays(root: Path, report: dict) -> None:
    """Each episode ends at its first env success or max_steps, and its recorded actions, replayed
    in a fresh env from its reset state, give the recorded states and success flags."""
    rand_vecs = {r["reset_id"]: r["rand_vec"] for r in report["rollouts"]}
    env = mw._make_env(TASK, "corner2", 32)
    try:
        for ep, record in zip(_episodes(_frames(root)).values(), report["rollouts"], strict=True):
            success, actions = _col(ep, SUCCESS_KEY)[:, 0], iter(_col(ep, "action"))
            assert not success[:-1].any() and (success[-1] or len(ep) == MAX_STEPS)
            assert (record["success"], record["length"]) == (bool(success[-1]), len(ep))
            obs = mw._reset(env, rand_vecs[int(_col(ep, RESET_ID_KEY)[0, 0])], MAX_STEPS * 4)
            replay = mw._rollout(env, obs, lambda obs, image: next(actions), len(ep), 4, None)
            np.testing.assert_array_equal(np.stack(replay.states), _col(ep, "observation.state"))
            assert replay.successes == success.tolist()
    finally:
        env.close()


def test_features_kind_and_task_match_generated_data(collected, generated):
    root, _ = collected
    assert _info(root)["features"] == _info(generated)["features"]
    assert _info(root)["fps"] == _info(generated)["fps"] == 20
    assert _info(root)["total_episodes"] == 2
    frames = _frames(root)
    assert set(np.asarray(frames[EPISODE_KIND_KEY]).tolist()) == {ALL_EPISODE_KINDS.index(ROLLOUT_KIND)}
    assert set(_frames(generated)[EPISODE_KIND_KEY]).isdisjoint(set(frames[EPISODE_KIND_KEY]))
    # Reset ids name the rollouts' own reset states, none of the generator's.
    assert frames[RESET_ID_KEY].nunique() == 2
    assert set(frames[RESET_ID_KEY]).isdisjoint(set(_frames(generated)[RESET_ID_KEY]))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    item = LeRobotDataset("local/wcm_rollouts", root=root)[0]
    assert item["task"] == "Press a button"
    assert item["observation.images.corner2"].shape == (3, 32, 32)


def test_success_column_is_the_envs_and_report_agrees(collected):
    root, report = collected
    _assert_replays(root, report)
    assert json.loads((root / rollouts.ROLLOUTS_META_FILE).read_text()) == report
    lengths = [len(ep) for ep in _episodes(_frames(root)).values()]
    successes = [bool(_col(ep, SUCCESS_KEY)[-1, 0]) for ep in _episodes(_frames(root)).values()]
    expected = {"episodes": 2, "successes": sum(successes), "success_rate": sum(successes) / 2, "mean_length": np.mean(lengths)}
    assert report["per_task"] == {TASK: expected} and report["overall"] == expected
    assert report["success_rate"] == expected["success_rate"]


def test_reset_states_are_new_and_seeded(collected, generated):
    _, report = collected
    generated_resets = [r["rand_vec"] for r in json.loads((generated / "meta/wcm_generation.json").read_text())["resets"]]
    ours = [r["rand_vec"] for r in report["rollouts"]]
    assert not any(np.allclose(a, b) for a in ours for b in generated_resets)
    assert not np.allclose(*ours)
    # The stream keys on the task name, not its place in --tasks.
    assert rollouts._reset_key(0, TASK, 1) == [0, mw.ROLLOUT_STREAM, *rollouts._reset_key(5, TASK, 1)[2:]]


@pytest.mark.slow
def test_evaluate_policy_is_deterministic_and_resets_the_policy(collected, policy, monkeypatch):
    load = rollouts.load_policy
    resets = []

    def spied(*args):
        loaded = load(*args)
        reset = loaded[0].reset
        loaded[0].reset = lambda: (resets.append(1), reset())
        return loaded

    monkeypatch.setattr(rollouts, "load_policy", spied)
    again = rollouts.evaluate_policy(policy, [TASK], 2, seed=0, **SIM)
    assert again == collected[1]  # the same episodes and report; nothing written
    assert len(resets) == 2  # once per episode: no action queue leaks into the next one


def test_vector_env_rollouts_equal_sequential_ones(collected, policy, tmp_path):
    """The same seeds with 2 envs side by side (and a last batch of 1, padded) give the same episodes."""
    root, report = collected
    sequential = rollouts.evaluate_policy(policy, [TASK], 3, seed=0, **SIM)
    side_by_side = rollouts.collect_rollouts(_cfg(policy, tmp_path / "vec", episodes=3, num_envs=2))
    assert sequential["rollouts"][:2] == report["rollouts"]  # evaluation and collection agree
    for a, b in zip(sequential["rollouts"], side_by_side["rollouts"], strict=True):
        assert (a["reset_id"], a["success"], a["length"]) == (b["reset_id"], b["success"], b["length"])
        np.testing.assert_array_equal(a["rand_vec"], b["rand_vec"])
    frames_seq, frames_vec = _episodes(_frames(root)), _episodes(_frames(tmp_path / "vec"))
    for ep_a, ep_b in zip(frames_seq.values(), list(frames_vec.values())[:2], strict=True):
        # A batch of 2 runs ACT's matmuls at another batch size: equal up to float rounding.
        np.testing.assert_allclose(_col(ep_a, "action"), _col(ep_b, "action"), atol=1e-5)
        np.testing.assert_allclose(_col(ep_a, "observation.state"), _col(ep_b, "observation.state"), atol=1e-5)
    with pytest.raises(ValueError, match="--num_envs must be >= 1"):
        rollouts.collect_rollouts(_cfg(policy, None, num_envs=0))


@pytest.mark.slow
def test_lerobot_eval_runs_a_policy_trained_on_generated_data(policy, tmp_path):
    """LeRobot's own evaluator on the generator's sim settings (`--env.obs_type=pixels_agent_pos`)."""
    import os
    import subprocess
    import sys

    out = tmp_path / "eval"
    subprocess.run([
        f"{os.path.dirname(sys.executable)}/lerobot-eval", f"--policy.path={policy}", "--policy.device=cpu",
        "--env.type=metaworld_wcm", f"--env.task={TASK}", "--env.obs_type=pixels_agent_pos",
        f"--env.image_size={SIM['image_size']}", "--env.episode_length=3", "--eval.n_episodes=2",
        "--eval.batch_size=2", f"--output_dir={out}",
    ], check=True, env={**os.environ, "OMP_NUM_THREADS": "1", "HF_HUB_OFFLINE": "1"})  # fmt: skip
    metrics = json.loads((out / "eval_info.json").read_text())["per_task"][0]["metrics"]
    assert metrics["successes"] == [False, False]  # 3 steps cannot press the button


def test_cli_prints_success_rates_without_writing(policy, tmp_path, monkeypatch, capsys):
    from lerobot_wcm.cli import main

    monkeypatch.chdir(tmp_path)
    main(["collect-rollouts", f"--policy={policy}", f"--tasks=[{TASK}]", "--episodes=1", "--image_size=32", "--max_steps=3"])
    table = capsys.readouterr().out.splitlines()[-3:]  # after the loaders' own prints
    assert table[0].split() == ["task", "episodes", "success_rate", "mean_length"]
    assert table[1].split() == [TASK, "1", "0.000", "3.0"] and table[2].split() == ["overall", "1", "0.000", "3.0"]
    assert list(tmp_path.iterdir()) == []


def test_successful_policy_stops_at_first_success(policy, tmp_path, monkeypatch):
    from metaworld.policies import SawyerButtonPressV3Policy

    # The scripted expert in place of the network (reading each env's raw observation): the same
    # vector-env loop, with successes to record, two envs side by side.
    expert = SawyerButtonPressV3Policy()

    def actor(policy, pipe):
        return lambda obs, vec: np.stack([expert.get_action(raw) for raw in vec.get_attr("raw_obs")])

    monkeypatch.setattr(rollouts, "_policy_actor", actor)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        report = rollouts.collect_rollouts(_cfg(policy, tmp_path / "expert", episodes=3, num_envs=2))
    assert report["overall"]["success_rate"] == 1.0
    assert report["overall"]["mean_length"] < MAX_STEPS
    _assert_replays(tmp_path / "expert", report)


@pytest.mark.slow
def test_merge_appends_rollouts_and_leaves_the_input_untouched(collected, generated, policy, tmp_path):
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    before = dir_digest(generated)
    merged = tmp_path / "merged"
    source = DatasetSource("local/wcm_metaworld", str(generated))
    report = rollouts.collect_rollouts(_cfg(policy, merged, merge_with=source))
    assert dir_digest(generated) == before
    assert _info(merged)["total_episodes"] == 4 + 2 and report["first_episode_index"] == 4
    eps, gen, ro = _episodes(_frames(merged)), _episodes(_frames(generated)), _episodes(_frames(collected[0]))
    for i, ep in enumerate([*gen.values(), *ro.values()]):  # the old episodes, then the (same-seed) rollouts
        np.testing.assert_array_equal(_col(eps[i], "action"), _col(ep, "action"))
        assert eps[i][RESET_ID_KEY].tolist() == ep[RESET_ID_KEY].tolist()
    assert (merged / "meta/wcm_generation.json").read_bytes() == (generated / "meta/wcm_generation.json").read_bytes()
    assert report["merged_with"]["episodes"] == 4 and report["previous_rounds"] == []

    # A second round on the merged buffer keeps the first round's report.
    second = rollouts.collect_rollouts(
        _cfg(policy, tmp_path / "round2", episodes=1, seed=1, merge_with=DatasetSource("local/wcm_rollouts", str(merged)))
    )
    assert _info(tmp_path / "round2")["total_episodes"] == 7
    assert [r["rollouts"] for r in second["previous_rounds"]] == [report["rollouts"]]
    new, old = second["rollouts"][0], report["rollouts"][0]  # seed 1: other reset states
    assert new["reset_id"] != old["reset_id"] and not np.allclose(new["rand_vec"], old["rand_vec"])

    # The buffer labels like generated data; a labelled one cannot take more rollouts.
    labelled = label_returns(LabelReturnsConfig(dataset=DatasetSource("local/wcm_rollouts", str(merged)), output_dir=tmp_path / "lab"))
    assert _info(labelled)["total_episodes"] == 6
    with pytest.raises(ValueError, match=r"\['episode_success', 'return', 'return_raw', 'reward'\]"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "bad", merge_with=DatasetSource("x", str(labelled))))
    assert not (tmp_path / "bad").exists()


def test_merge_into_an_output_dir_named_rollouts(generated, policy, tmp_path):
    """Review B3: the scratch copy of the rollouts was `<staging>/rollouts`, the output's own path
    when --output_dir ends in `rollouts`, so the merge failed on an existing directory."""
    out = tmp_path / "rollouts"
    source = DatasetSource("local/wcm_metaworld", str(generated))
    report = rollouts.collect_rollouts(_cfg(policy, out, episodes=1, max_steps=3, merge_with=source))
    assert _info(out)["total_episodes"] == 4 + 1 and report["first_episode_index"] == 4
    assert json.loads((out / rollouts.ROLLOUTS_META_FILE).read_text()) == report
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rollouts"]  # no scratch copy left behind


def _edited_copy(src: Path, dst: Path, edit) -> Path:
    """A copy of the dataset at src whose info.json is changed by edit(info)."""
    shutil.copytree(src, dst)
    info = _info(dst)
    edit(info)
    (dst / "meta/info.json").write_text(json.dumps(info, indent=4))
    return dst


def test_merge_problems_are_refused_before_simulating(generated, policy, tmp_path, no_simulation):
    """What aggregate_datasets would refuse only after every rollout ran: the robot type, and a
    feature entry that differs beyond dtype and shape (here the state's names)."""
    robot = _edited_copy(generated, tmp_path / "robot", lambda info: info.update(robot_type="so100"))
    with pytest.raises(ValueError, match="robot_type is 'so100'"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "a", merge_with=DatasetSource("x", str(robot))))

    def rename_state(info: dict) -> None:
        info["features"]["observation.state"]["names"] = ["a", "b", "c", "d"]

    names = _edited_copy(generated, tmp_path / "names", rename_state)
    with pytest.raises(ValueError, match=r"entries of \['observation\.state'\] differ"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "b", merge_with=DatasetSource("x", str(names))))

    broken = _edited_copy(generated, tmp_path / "broken", lambda info: None)
    (broken / rollouts.ROLLOUTS_META_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="wcm_rollouts.json is not valid JSON"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "c", merge_with=DatasetSource("x", str(broken))))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken", "names", "robot"]


def test_bad_inputs_are_refused(policy, collected, tmp_path, no_simulation):
    from lerobot_wcm.cli import main

    with pytest.raises(ValueError, match="drawer-open-v3"):  # lists the valid names
        main(["collect-rollouts", f"--policy={policy}", "--tasks=[button-pres-v3]", f"--output_dir={tmp_path / 'a'}"])
    with pytest.raises(FileExistsError):
        rollouts.collect_rollouts(_cfg(policy, collected[0]))
    with pytest.raises(ValueError, match=r"observation\.images\.corner2.*--camera=corner2"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "b", camera="corner3"))
    with pytest.raises(ValueError, match="--image_size"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "c", image_size=64))
    with pytest.raises(ValueError, match="--output_dir"):
        rollouts.collect_rollouts(_cfg(policy, None, merge_with=DatasetSource("x", str(collected[0]))))
    # A repeated task would replay its reset states (they are keyed on the task name).
    with pytest.raises(ValueError, match=r"--tasks lists \['button-press-v3'\] more than once"):
        rollouts.collect_rollouts(_cfg(policy, tmp_path / "d", tasks=[TASK, "drawer-open-v3", TASK]))
    with pytest.raises(ValueError, match="more than once"):  # also when only evaluating
        rollouts.collect_rollouts(_cfg(policy, None, tasks=[TASK, TASK]))
    with pytest.raises(FileNotFoundError, match=r"'outputs/no_such_policy' is neither a local policy folder"):
        rollouts.collect_rollouts(_cfg("outputs/no_such_policy", tmp_path / "e"))
    assert list(tmp_path.iterdir()) == []


def test_state_rollouts_merge_into_a_state_buffer(tmp_path, monkeypatch):
    """The off-policy benchmark's loop without rendering: a state-only ACT trained on a `--obs_type=state`
    buffer with noisy demos collects `--obs_type=state` rollouts merged into it; a buffer at another fps,
    or the pixel env, is refused before any step."""
    gen = mw.generate(mw.MetaWorldGenConfig(output_dir=tmp_path / "gen", tasks=[TASK], episodes_per_kind=1,
                                            max_steps=MAX_STEPS, obs_type="state", demo_noise=[1.0]))  # fmt: skip
    out = tmp_path / "act"
    run_lerobot_train(
        out, 2, "--policy.type=act", "--dataset.repo_id=local/wcm_metaworld", f"--dataset.root={gen}",
        "--policy.dim_model=32", "--policy.n_heads=2", "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1",
        "--policy.n_decoder_layers=1", "--policy.chunk_size=5", "--policy.n_action_steps=5", "--policy.use_vae=false",
        "--policy.device=cpu", "--policy.push_to_hub=false", "--batch_size=2", "--wandb.enable=false",
    )
    state_policy = out / "checkpoints" / "last" / "pretrained_model"
    merged = tmp_path / "merged"
    cfg = {"tasks": [TASK], "episodes": 2, "max_steps": MAX_STEPS, "obs_type": "state", "num_envs": 2}
    report = rollouts.collect_rollouts(rollouts.CollectRolloutsConfig(
        policy=str(state_policy), output_dir=merged, merge_with=DatasetSource("local/wcm_metaworld", str(gen)), **cfg))
    assert report["first_episode_index"] == 5 and _info(merged)["total_episodes"] == 7
    frames = _frames(merged)
    kinds = frames.groupby("episode_index")[EPISODE_KIND_KEY].first().map(lambda k: ALL_EPISODE_KINDS[int(k)])
    assert kinds.tolist() == ["success", "stall", "near_success", "random", "noisy", ROLLOUT_KIND, ROLLOUT_KIND]
    rolled = frames[frames["episode_index"] >= 5]
    env_state = np.stack(rolled[mw.ENV_STATE_KEY].to_numpy())
    assert env_state.shape[1] == mw.ENV_STATE_DIM and np.isfinite(env_state).all()
    assert len(np.unique(env_state[:, 14:], axis=0)) == 2  # the goal: one per rollout's reset state

    monkeypatch.setattr(rollouts, "_run_batch", lambda *a, **k: pytest.fail("simulated before refusing"))

    def refuse(match: str, **kw) -> None:
        with pytest.raises(ValueError, match=match):
            rollouts.collect_rollouts(rollouts.CollectRolloutsConfig(
                policy=str(state_policy), output_dir=tmp_path / "refused", **{**cfg, **kw}))
        assert not (tmp_path / "refused").exists()

    # A buffer mixing fps: 40 fps rollouts into the 20 fps buffer.
    refuse(r"is at 20 fps; set --action_repeat=4", action_repeat=2, merge_with=DatasetSource("x", str(gen)))
    # The pixel env does not give the environment state this policy reads.
    refuse(r"observation\.environment_state.*--obs_type", obs_type="pixels_agent_pos")
