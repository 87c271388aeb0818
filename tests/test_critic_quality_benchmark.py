"""The benchmark scripts: sweep aliases are honest, the plot groups the sweeps, and the JSONs hold
per-seed values and sample stds, written atomically."""

import importlib.util
import itertools
import json
import shutil
import sys
import threading
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "critic_quality.py"


def _load(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def bench():
    return _load(SCRIPT)


@pytest.fixture(scope="module")
def offpolicy():
    return _load(SCRIPT.with_name("offpolicy.py"))


def _flags(flags: list[str]) -> dict[str, str | float]:
    parsed = {}
    for flag in flags:
        key, value = flag.split("=", 1)
        try:
            parsed[key] = float(value)
        except ValueError:
            parsed[key] = value
    return parsed


def test_sweep_aliases_train_the_critic_they_report(bench):
    # An alias is trained once under its target's name, so the flags must mean the same model.
    for alias, target in bench.SAME_AS.items():
        assert _flags(bench.CRITICS[alias]) == _flags(bench.CRITICS[target]), alias


def test_panels_group_and_sort_the_sweeps(bench):
    names = ["single_frame", "wcm_k5", "wcm_k1", "wcm_lambda0.5", "wcm_lambda0", "wcm"]
    assert bench.panels(names) == {
        "critic": [(0, "single_frame"), (5, "wcm")],
        "K (λ = 0.4)": [(1, "wcm_k1"), (5, "wcm_k5")],
        "λ (K = 3)": [(0.0, "wcm_lambda0"), (0.5, "wcm_lambda0.5")],
    }
    assert list(bench.panels(["wcm"])) == ["critic"]


def test_plot_results_writes_a_png_with_missing_stall_scores(bench, tmp_path):
    stat = {"mean": 0.8, "std": 0.02}
    none = {"mean": None, "std": None}  # a split without stall episodes
    results = {
        name: {"auroc_50": stat, "auroc_stall": none if name == "wcm_k2" else stat, "spearman": stat, "seeds": 3}
        for name in ["single_frame", "wcm", "wcm_k1", "wcm_k2", "wcm_lambda0.1"]
    }
    path = bench.plot_results(results, tmp_path / "sub" / "quality.png", "test")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _scores(**kw):
    base = {"auroc_50": 0.8, "auroc_stall": 0.7, "spearman": 0.3, "auroc_25": 0.6, "auroc_75": 0.9, "auroc_last": 1.0,
            "auroc_near_success": 0.85, "auroc_random": 0.95, "mse": 0.2, "td_error": 0.05}
    return base | kw


def test_scores_keep_every_metric_the_readme_quotes(bench):
    summary = {"auroc_25": 0.6, "auroc_50": 0.8, "auroc_75": 0.9, "auroc_last": 1.0, "spearman": 0.3, "mse": 0.2,
               "td_error": 0.05, "mae": 0.3, "auroc_by_kind": {"stall": 0.7, "near_success": 0.85}}
    assert bench.scores(summary) == _scores(auroc_random=None)


def test_aggregate_sample_std_per_seed_values_and_counts(bench):
    per_seed = {0: _scores(auroc_50=0.80, auroc_stall=0.70), 1: _scores(auroc_50=0.84, auroc_stall=None),
                2: _scores(auroc_50=0.86, auroc_stall=0.74)}
    out = bench.aggregate(per_seed)
    assert out["seed_ids"] == [0, 1, 2]
    a50 = out["auroc_50"]
    assert a50["mean"] == pytest.approx(0.8333333) and a50["seeds"] == 3
    assert a50["std"] == pytest.approx(np.std([0.80, 0.84, 0.86], ddof=1))
    assert a50["per_seed"] == {"0": 0.80, "1": 0.84, "2": 0.86}
    stall = out["auroc_stall"]  # seed 1's split had no stall: it is left out, and counted out
    assert stall["seeds"] == 2 and stall["per_seed"]["1"] is None
    assert stall["mean"] == pytest.approx(0.72) and stall["std"] == pytest.approx(np.std([0.70, 0.74], ddof=1))
    assert set(out) == {*bench.METRICS, *bench.EXTRA_METRICS, "seed_ids"}
    one = bench.aggregate({0: _scores()})
    assert one["mse"]["std"] is None and one["mse"]["seeds"] == 1  # no sample std from one seed
    table = bench.format_table({"wcm": out})
    assert "0.720 ± 0.028 (n=2)" in table and "0.833 ± 0.031" in table
    assert "n/a" in bench.format_table({"wcm": one})


def test_success_summary_uses_the_sample_std_and_wilson_intervals():
    from lerobot_wcm.experiment import success_summary, wilson

    r = success_summary({0: [True] * 5 + [False] * 1, 1: [True] * 1 + [False] * 5})
    assert r["success_mean"] == pytest.approx(0.5) and r["success_std"] == pytest.approx(np.std([5 / 6, 1 / 6], ddof=1))
    assert r["seeds"] == 2 and r["episodes"] == 12 and r["per_seed"] == {"0": 5 / 6, "1": 1 / 6}
    assert r["wilson95"] == pytest.approx(wilson(6, 12))
    assert success_summary({0: [True, False]})["success_std"] is None
    # Known values: 0 of 50 still allows up to 7.1%; 25 of 50 is 0.366-0.634.
    assert wilson(0, 50) == pytest.approx((0.0, 0.0713), abs=1e-4)
    assert wilson(25, 50) == pytest.approx((0.3664, 0.6336), abs=1e-4)


def test_offpolicy_report_pools_the_finished_seeds_per_round_task_and_arm(offpolicy):
    from lerobot_wcm.experiment import wilson

    results = {"a": {"0": {"1": {"bc": [True, False], "awr_wcm": [True, True]}, "2": {"bc": [False, False]}},
                     "1": {"1": {"bc": [True, True]}}},
               "b": {}}  # fmt: skip
    table = offpolicy.report(results, ["bc", "awr_wcm"])
    assert set(table) == {"1", "2"} and set(table["1"]) == {"a"}  # task b has no finished cell yet
    assert table["1"]["a"]["bc"]["per_seed"] == {"0": 0.5, "1": 1.0} and table["1"]["a"]["bc"]["episodes"] == 4
    assert table["1"]["a"]["awr_wcm"]["seeds"] == 1 and table["2"]["a"]["bc"]["success_mean"] == 0.0
    # The committed run resumes with the default flags: its arms are the default grid's.
    committed = json.loads((SCRIPT.parent / "results" / "offpolicy.json").read_text())["settings"]["arms"]
    assert offpolicy.DEFAULT_ARMS == committed and "recap_lambda0" not in committed
    # The README's tables: task a's bc over its 2 seeds, and pooled over every finished cell (here
    # task b's one seed too): mean of the cell rates 0.5, 1.0, 0.0 and Wilson over 3 of 6 episodes.
    results["b"] = {"0": {"1": {"bc": [False, False]}}}
    text = offpolicy.markdown({"table": offpolicy.report(results, ["bc", "awr_wcm"]), "per_episode": results}, ["bc", "awr_wcm"])
    (lo_a, hi_a), (lo, hi) = wilson(3, 4), wilson(3, 6)
    assert f"| bc | 0.75 ± 0.35 [{lo_a:.2f}, {hi_a:.2f}] | 0.00 [0.00, 0.66] | 0.50 ± 0.50 [{lo:.2f}, {hi:.2f}] |" in text
    assert "| awr_wcm | 1.00 [0.34, 1.00] |  | 1.00 [0.34, 1.00] |" in text
    assert "seeds per task: a 2, b 1" in text and "**Round 2**" in text


def test_offpolicy_ranking_pairs_the_arms_episode_by_episode(offpolicy):
    rng = np.random.default_rng(0)
    episodes = {s: list(rng.random(50) < 0.5) for s in "012"}
    # b equals a episode by episode (the same resets): an unpaired bootstrap would give a wide
    # interval around 0, the paired one gives exactly 0.
    same = {"t": {s: {"1": {"a": e, "b": e}} for s, e in episodes.items()}}
    d = offpolicy.ranking(same, pairs=[("a", "b")], n_boot=500)["1"]["a - b"]
    assert d["diff"] == 0 and d["ci95"] == [0, 0] and d["p_diff_gt_0"] == 0 and d["cells"] == 3
    # a succeeds on every episode b fails, b on none: +1 exactly. Then a real difference.
    flip = {"t": {s: {"1": {"a": [True] * 50, "b": [False] * 50}} for s in "012"}}
    assert offpolicy.ranking(flip, pairs=[("a", "b")], n_boot=200)["1"]["a - b"]["ci95"] == [1, 1]
    better = {"t": {s: {"1": {"a": [x or i % 4 == 0 for i, x in enumerate(e)], "b": e}} for s, e in episodes.items()},
              "u": {"0": {"1": {"a": [True, False], "b": [False, False]}}, "1": {"2": {"a": [True]}}}}  # fmt: skip
    out = offpolicy.ranking(better, pairs=[("a", "b"), ("a", "missing")], n_boot=2000)
    d = out["1"]["a - b"]
    gain = np.mean([np.mean([x or i % 4 == 0 for i, x in enumerate(e)]) - np.mean(e) for e in episodes.values()])
    assert d["diff"] == pytest.approx((3 * gain + 0.5) / 4) and d["cells"] == 4  # "u" seed 1 has no round 1
    assert 0 < d["ci95"][0] < d["diff"] < d["ci95"][1] and d["p_diff_gt_0"] == 1
    assert set(out) == {"1"} and "a - missing" not in out["1"]  # round 2 has no pair with both arms
    # The draws follow sorted tasks and seeds, not the order the cells finished in.
    shuffled = {t: dict(reversed(better[t].items())) for t in reversed(better)}
    assert offpolicy.ranking(shuffled, pairs=[("a", "b")], n_boot=2000) == {"1": {"a - b": d}}


def test_offpolicy_loop_gain_pairs_each_arms_rounds_episode_by_episode(offpolicy):
    rng = np.random.default_rng(1)
    episodes = {s: list(rng.random(50) < 0.5) for s in "01"}
    # bc is the same in both rounds (paired: exactly 0); awr succeeds in round 2 on every episode it
    # failed in round 1 (exactly +1 - its round-1 rate); recap has no round 2; seed 2 has no round 2.
    results = {"t": {s: {"1": {"bc": e, "awr": e, "recap": e}, "2": {"bc": e, "awr": [True] * 50}} for s, e in episodes.items()}}
    results["t"]["2"] = {"1": {"bc": [False] * 50, "awr": [False] * 50}}
    out = offpolicy.loop_gain(results, ["bc", "awr", "recap"], n_boot=500)
    assert set(out) == {"2 - 1"} and set(out["2 - 1"]) == {"bc", "awr"}
    bc, awr = out["2 - 1"]["bc"], out["2 - 1"]["awr"]
    assert bc["diff"] == 0 and bc["ci95"] == [0, 0] and bc["cells"] == 2
    assert awr["diff"] == pytest.approx(1 - np.mean([np.mean(e) for e in episodes.values()])) and awr["p_diff_gt_0"] == 1
    text = offpolicy.markdown({"per_episode": results, "table": offpolicy.report(results, ["bc", "awr"])}, ["bc", "awr"])
    assert "**The loop's gain, round 2 - 1**" in text and "| bc | +0.000 | [+0.000, +0.000] | 0.00 | 2 |" in text
    assert "Against the SFT policy" not in text and "Round 0" not in text  # no SFT policy recorded


def test_offpolicy_gain_over_sft_pairs_each_arm_with_the_sft_policy_episode_by_episode(offpolicy):
    """Round 0 is the SFT policy the loop starts from; each later round's arm is paired with it by
    reset, and round 0 enters neither the goal's pairs nor the loop's gain."""
    sft = [True, False] * 25
    results = {"t": {s: {"0": {"sft": sft}, "1": {"bc": sft, "awr": [True] * 50}, "2": {"bc": [False] * 50}} for s in "01"}}
    results["t"]["2"] = {"1": {"bc": [True] * 50}}  # no SFT record: not in the gain over it
    out = offpolicy.gain_over_sft(results, ["bc", "awr"], n_boot=500)
    assert set(out) == {"1", "2"} and set(out["1"]) == {"bc", "awr"} and set(out["2"]) == {"bc"}
    assert out["1"]["bc"]["diff"] == 0 and out["1"]["bc"]["ci95"] == [0, 0] and out["1"]["bc"]["cells"] == 2
    awr = out["1"]["awr"]  # it wins every reset the SFT policy lost, and keeps those it won
    assert awr["diff"] == 0.5 and 0.3 < awr["ci95"][0] < 0.5 < awr["ci95"][1] < 0.7 and awr["p_diff_gt_0"] == 1
    assert out["2"]["bc"]["diff"] == -0.5 and out["2"]["bc"]["p_diff_gt_0"] == 0
    assert set(offpolicy.ranking(results, pairs=[("awr", "bc"), ("sft", "bc")], n_boot=100)) == {"1"}
    assert set(offpolicy.loop_gain(results, ["sft", "bc"], n_boot=100)) == {"2 - 1"}  # no "1 - 0"
    table = offpolicy.report(results, [offpolicy.SFT_ARM, "bc", "awr"])
    assert set(table["0"]["t"]) == {"sft"} and table["0"]["t"]["sft"]["seeds"] == 2
    text = offpolicy.markdown({"per_episode": results, "table": table}, ["bc", "awr"])
    round0 = text.split("**Round 1**")[0]
    assert "**Round 0: the SFT policy the loop starts from**" in round0 and "| sft | 0.50 ± 0.00 [" in round0
    assert "**Against the SFT policy, round 1**" in text and "| awr | +0.500 | [+0.400, +0.600] | 1.00 | 2 |" in text


def test_offpolicy_resumes_from_an_earlier_sessions_json_without_its_outputs(offpolicy, tmp_path):
    settings = {"seeds": [0, 1], "tasks": ["a"], "arms": ["bc"]}
    selection = {"choice": {"estimator": "mc", "normalize": "per_task", "beta": 1.0}}
    previous = {"settings": settings, "selection": selection, "per_episode": {"a": {"1": {"1": {"bc": [True, False]}}}}}
    dev = offpolicy.Cell.under(tmp_path, "dev", 0, {})
    offpolicy.restore(previous, settings, tmp_path, dev)
    # The recorded round is done (run_round returns it without running anything), the selection too.
    cell = offpolicy.Cell.under(tmp_path, "a", 1, {})
    assert offpolicy.run_round(cell, ["bc"], 1, selection["choice"]) == {"bc": [True, False]}
    assert offpolicy.select_estimator(dev) == selection
    # A recorded result file is never overwritten, and other settings are refused, not merged.
    offpolicy.restore({**previous, "per_episode": {"a": {"1": {"1": {"bc": [False]}}}}}, settings, tmp_path, dev)
    assert offpolicy.run_round(cell, ["bc"], 1, selection["choice"]) == {"bc": [True, False]}
    with pytest.raises(SystemExit, match="other settings"):
        offpolicy.restore(previous, {**settings, "seeds": [0]}, tmp_path, dev)
    # Arms may be added to a recorded run (only those run), not dropped from it.
    offpolicy.restore(previous, {**settings, "arms": ["bc", "filtered_awr_wcm"]}, tmp_path, dev)
    with pytest.raises(SystemExit, match="other settings"):
        offpolicy.restore(previous, {**settings, "arms": ["awr_wcm"]}, tmp_path, dev)
    # Of 2 rounds only round 1 is recorded, and its policies are gone: the cell must run again whole
    # (retrained round-1 policies are another draw); with them on disk, or all rounds recorded, it stays.
    offpolicy.write_json_atomic(cell.result(0), {"sft": [True, True]})
    offpolicy.write_json_atomic(cell.result(1), {"bc": [True, False], "awr_wcm": [False, False]})
    for arm in ("bc", "awr_wcm"):
        cell.policy(f"{arm}_r1").mkdir(parents=True)
    assert not offpolicy.drop_stale_rounds(cell, ["bc", "awr_wcm"], rounds=2)
    assert not offpolicy.drop_stale_rounds(cell, ["bc"], rounds=1)
    assert (cell.root / "result_r1.json").is_file()
    shutil.rmtree(cell.root / "policy_awr_wcm_r1")
    assert offpolicy.drop_stale_rounds(cell, ["bc", "awr_wcm"], rounds=2)
    assert not (cell.root / "result_r1.json").exists() and not cell.result(0).exists()
    assert not offpolicy.drop_stale_rounds(cell, ["bc", "awr_wcm"], rounds=2)  # nothing recorded: a fresh cell


def test_offpolicy_cells_lacking_an_added_arm_are_not_queued_as_recorded(offpolicy):
    whole = {"0": {"sft": [True]}, "1": {"bc": [True]}, "2": {"bc": [False]}}
    assert offpolicy.cell_order(whole, ["bc"], rounds=2) == 0
    assert offpolicy.cell_order({r: whole[r] for r in "12"}, ["bc"], rounds=2) == 2  # the SFT policy not evaluated
    assert offpolicy.cell_order(whole, ["bc", "filtered_rwr"], rounds=2) == 2  # both rounds, not every arm
    assert offpolicy.cell_order({"1": {"bc": [True]}}, ["bc"], rounds=2) == 2
    assert offpolicy.cell_order({}, ["bc"], rounds=2) == 1


def test_write_json_atomic_replaces_whole_files_only(tmp_path):
    from lerobot_wcm.experiment import write_json_atomic

    path = tmp_path / "sub" / "results.json"
    write_json_atomic(path, {"a": 1})
    write_json_atomic(path, {"a": 2})
    assert json.loads(path.read_text()) == {"a": 2}
    with pytest.raises(TypeError):
        write_json_atomic(path, {"a": object()})  # fails half-way: the old file stays whole
    assert json.loads(path.read_text()) == {"a": 2}
    assert [p.name for p in path.parent.iterdir()] == ["results.json"]  # no temp file left
    assert path.stat().st_mode & 0o777 == 0o644


def test_stored_results_carry_sample_stds():
    # The stored runs predate per-seed values; their population stds were converted exactly.
    results = SCRIPT.parent / "results"
    for name in ("critic_quality_main_1600steps.json", "critic_quality_main_400steps.json",
                 "critic_quality_sigreg_h_1600steps.json"):
        for critic in json.loads((results / name).read_text()).values():
            for m in ("auroc_50", "auroc_stall", "spearman"):
                stat = critic[m]
                assert stat["seeds"] == 3 and "std_note" in stat
                assert stat["std"] == pytest.approx(stat["std_population"] * np.sqrt(3 / 2))
    for r in json.loads((results / "offpolicy_v1_pixels.json").read_text()).values():
        assert r["success_std"] == pytest.approx(np.std(list(r["per_seed"].values()), ddof=1))


@pytest.fixture
def fake_cell(offpolicy):
    """A Cell class that records its steps in `Fake.calls` instead of running them."""
    lock = threading.Lock()

    class Fake(offpolicy.Cell):
        calls: ClassVar[list] = []  # a new class, so a new list, per test

        def buffer(self):
            return self.root / "data" / "round0"

        def returns(self, buffer):
            return buffer

        def critic(self, name, returns):
            return Path(f"critic_{name}_on_{returns.name}")

        side_by_side: ClassVar[threading.Barrier | None] = None  # set: the labellings must run together

        def advantages(self, critic, returns, estimator, normalize):
            if self.side_by_side:
                self.side_by_side.wait()
            with lock:
                self.calls.append(("adv", critic.name, estimator))

        def arm(self, arm, buffer, choice, tag):
            with lock:
                self.calls.append(("arm", arm, tag))
            return Path(arm)

        def evaluate(self, policy, name):
            return [name.startswith("awr"), True]

    return Fake


def test_offpolicy_round_runs_arms_side_by_side_after_labelling_shared_advantages_once(offpolicy, fake_cell, tmp_path):
    calls = fake_cell.calls
    arms = ["bc", "awr_wcm", "recap_wcm", "awr_single_frame"]
    fake_cell.side_by_side = threading.Barrier(2, timeout=10)  # the two critics train and label together
    out = offpolicy.run_round(fake_cell("t", 0, {}, tmp_path), arms, 1, {"estimator": "mc", "normalize": "per_task"}, jobs=3)
    fake_cell.side_by_side = None
    assert list(out) == arms and out["awr_wcm"] == [True, True] and out["bc"] == [False, True]
    # One labelling per critic, all before any arm trains (AWR and RECAP of WCM share it).
    assert sorted(calls[:2]) == [("adv", "critic_single_frame_on_round0", "mc"), ("adv", "critic_wcm_on_round0", "mc")]
    assert sorted(c[1] for c in calls[2:]) == sorted(arms) and all(c[0] == "arm" for c in calls[2:])
    assert json.loads((tmp_path / "result_r1.json").read_text()) == out
    calls.clear()
    sft = offpolicy.run_round(fake_cell("t", 0, {}, tmp_path), offpolicy.round_arms(0, arms), 0, {})
    assert sft == {"sft": [False, True]} and calls == [("arm", "sft", "r0")]  # no critic, no labelling
    assert offpolicy.round_arms(2, arms) == arms


def test_offpolicy_a_round_recorded_without_some_arms_runs_only_those(offpolicy, fake_cell, tmp_path):
    """A result file that lacks arms (e.g. results found invalid and removed) is completed, not
    rerun; a cell whose lacking arms have lost what they build on runs again whole."""
    cell = fake_cell("t", 0, {}, tmp_path)
    choice = {"estimator": "mc", "normalize": "per_task"}
    offpolicy.write_json_atomic(cell.result(0), {"sft": [True, False]})
    offpolicy.write_json_atomic(cell.result(1), {"bc": [False, False], "extra": [True]})
    out = offpolicy.run_round(cell, ["awr_wcm", "bc"], 1, choice)
    assert out == {"awr_wcm": [True, True], "bc": [False, False], "extra": [True]}  # the recorded arms are kept as is
    assert list(out) == ["awr_wcm", "bc", "extra"]
    assert fake_cell.calls == [("adv", "critic_wcm_on_round0", "mc"), ("arm", "awr_wcm", "r1")]
    assert json.loads(cell.result(1).read_text()) == out
    fake_cell.calls.clear()
    assert offpolicy.run_round(cell, ["awr_wcm", "bc"], 1, choice) == out and fake_cell.calls == []

    arms = ["bc", "awr_wcm"]
    offpolicy.write_json_atomic(cell.result(2), {"bc": [True, True]})  # round 2 lacks awr_wcm
    assert not offpolicy.drop_stale_rounds(cell, ["bc"], rounds=2)  # whole for these arms
    cell.policy("awr_wcm_r1").mkdir(parents=True)
    assert not offpolicy.drop_stale_rounds(cell, arms, rounds=2)  # its round-1 policy is there
    shutil.rmtree(cell.root / "policy_awr_wcm_r1")
    assert offpolicy.drop_stale_rounds(cell, arms, rounds=2)
    assert not cell.result(1).exists() and not cell.result(2).exists()
    offpolicy.write_json_atomic(cell.result(1), {"bc": [True]})  # round 1 lacks an arm: needs the round-0 buffer
    (cell.root / "data" / "round0" / "meta").mkdir(parents=True)
    assert not offpolicy.drop_stale_rounds(cell, arms, rounds=1)
    shutil.rmtree(cell.root / "data" / "round0")  # gone, and bc's record of one outcome cannot check a rebuilt one
    assert offpolicy.drop_stale_rounds(cell, arms, rounds=1) and not cell.result(1).exists()
    # Rounds recorded before round 0 existed: the SFT policy is evaluated if it (or the buffer) is there.
    for r in (1, 2):
        offpolicy.write_json_atomic(cell.result(r), {"bc": [False, False], "awr_wcm": [True, False]})
    cell.policy("sft").mkdir(parents=True)
    assert not offpolicy.drop_stale_rounds(cell, arms, rounds=2)
    shutil.rmtree(cell.root / "policy_sft")
    assert offpolicy.drop_stale_rounds(cell, arms, rounds=2) and not cell.result(2).exists()


def test_offpolicy_a_gone_buffer_is_rebuilt_and_kept_when_the_critic_free_arms_repeat_their_round(offpolicy, fake_cell, tmp_path):
    """A cell recorded without an added arm, its round-0 buffer gone: the buffer is rebuilt and the
    recorded critic-free arms retrained on it; if each repeats its recorded evaluation episode for
    episode (and one of those records holds both outcomes) the recorded rounds stay, else the cell
    runs again whole."""
    cell, arms = fake_cell("t", 0, {}, tmp_path), ["bc", "filtered_bc", "awr_wcm"]
    choice = {"estimator": "mc", "normalize": "per_task"}
    recorded = {"bc": [False, True], "filtered_bc": [False, True]}  # the fake evaluates both to [False, True]
    offpolicy.write_json_atomic(cell.result(1), recorded)
    offpolicy.write_json_atomic(cell.result(2), recorded)
    assert not offpolicy.drop_stale_rounds(cell, arms, rounds=2)
    assert fake_cell.calls == [("arm", "bc", "r1"), ("arm", "filtered_bc", "r1")]  # the witnesses alone were retrained
    assert json.loads(cell.result(2).read_text()) == recorded
    fake_cell.calls.clear()
    assert offpolicy.run_round(cell, arms, 1, choice) == {**recorded, "awr_wcm": [True, True]}
    assert [c for c in fake_cell.calls if c[0] == "arm"] == [("arm", "awr_wcm", "r1")]  # only the added arm

    def dropped(round1: dict) -> bool:
        for r in (1, 2):
            offpolicy.write_json_atomic(cell.result(r), round1)
        fake_cell.calls.clear()
        out = offpolicy.drop_stale_rounds(cell, arms, rounds=2)
        assert out == (not cell.result(1).exists()) == (not cell.result(2).exists())
        return out

    assert dropped({"bc": [False, True], "filtered_bc": [True, True]})  # filtered BC does not repeat
    assert fake_cell.calls == [("arm", "bc", "r1"), ("arm", "filtered_bc", "r1")]
    assert dropped({"bc": [False, False]}) and fake_cell.calls == []  # one outcome only: it proves nothing
    assert dropped({"awr_wcm": [True, True]}) and fake_cell.calls == []  # no critic-free arm to check with


@pytest.fixture
def tool_calls(offpolicy, monkeypatch) -> list[list[str]]:
    """The benchmark's tool commands, recorded instead of run; each leaves behind what the tool would
    (a checkpoint and a dataset's info.json in its --output_dir), so that the next step finds it."""
    cmds: list[list[str]] = []

    def fake_run(cmd, log):
        cmds.append(cmd)
        out = Path(next(a for a in cmd if a.startswith("--output_dir=")).split("=", 1)[1])
        (out / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
        (out / "meta").mkdir()
        (out / "meta" / "info.json").write_text("{}")

    monkeypatch.setattr(offpolicy, "run", fake_run)
    return cmds


def test_offpolicy_round2_arms_of_one_critic_each_train_it_on_their_own_rollouts(offpolicy, tmp_path, tool_calls):
    """Round 2's AWR and RECAP arms of one critic have different buffers (each holds its own round-1
    policy's rollouts): each must get a critic trained on its buffer and advantages labelled on it.
    In round 1 they share the buffer, so they share one critic and one labelling."""
    ran = tool_calls
    cell = offpolicy.Cell.under(tmp_path, "t", 0, {"critic_steps": 4, "policy_steps": 4})
    choice = {"estimator": "mc", "normalize": "per_task", "beta": 1.0}
    data = cell.root / "data"

    def steps(tool):
        rows = []
        for cmd in ran:
            flags = dict(a.removeprefix("--").split("=", 1) for a in cmd[1:] if a.startswith("--") and "=" in a)
            name = Path(cmd[0]).name + (f" {cmd[1]}" if Path(cmd[0]).name == "lerobot-wcm" else "")
            rows.append((name, flags.get("dataset.root"), flags.get("critic"), Path(flags["output_dir"]).name))
        return [r for r in rows if r[0] == tool]

    for arm in ("awr_wcm", "recap_wcm"):
        cell.arm(arm, data / "round0", choice, "r1")
    assert len(steps("lerobot-wcm label-advantages")) == 1  # shared in round 1
    ran.clear()
    for arm in ("awr_wcm", "recap_wcm"):
        cell.arm(arm, data / f"round1_{arm}", choice, "r2")
    critics = [(root, out) for _, root, _, out in steps("lerobot-train") if out.startswith("critic_")]
    assert critics == [(str(data / f"round1_{arm}_returns"), f"critic_wcm_on_round1_{arm}") for arm in ("awr_wcm", "recap_wcm")]
    labels = [(root, Path(critic).name) for _, root, critic, _ in steps("lerobot-wcm label-advantages")]
    assert labels == [(str(data / f"round1_{arm}_returns"), f"critic_wcm_on_round1_{arm}") for arm in ("awr_wcm", "recap_wcm")]
    policies = {out: Path(root).name for _, root, _, out in steps("lerobot-train") if out.startswith("policy_")}
    assert policies == {f"policy_{arm}_r2": f"adv_critic_wcm_on_round1_{arm}_mc_per_task" for arm in ("awr_wcm", "recap_wcm")}


def test_offpolicy_filtered_awr_weights_the_successes_only_with_the_critic_of_every_episode(offpolicy, tmp_path, monkeypatch,
                                                                                             tool_calls):
    """Filtered AWR shares AWR's critic and advantages (trained and labelled on the whole buffer:
    the value needs the failures) and trains the policy on the success episodes only."""
    cmds = tool_calls
    monkeypatch.setattr(offpolicy, "successes_flag", lambda root: f"[successes of {Path(root).name}]")
    assert offpolicy.split_arm("filtered_awr_lambda0") == ("filtered_awr", "lambda0")
    assert offpolicy.split_arm("filtered_bc") == ("filtered_bc", None)
    assert offpolicy.critic_names(["bc", "filtered_awr_wcm", "awr_wcm", "recap_single_frame"]) == ["wcm", "single_frame"]
    cell = offpolicy.Cell.under(tmp_path, "t", 0, {"critic_steps": 4, "policy_steps": 4})
    choice = {"estimator": "mc", "normalize": "per_task", "beta": 0.5}
    for arm in ("awr_wcm", "filtered_awr_wcm"):
        cell.arm(arm, cell.root / "data" / "round0", choice, "r1")
    outs = [(Path(c[0]).name, Path(next(a for a in c if a.startswith("--output_dir="))).name) for c in cmds]
    assert outs == [("lerobot-wcm", "round0_returns"), ("lerobot-train", "critic_wcm_on_round0"),
                    ("lerobot-wcm", "adv_critic_wcm_on_round0_mc_per_task"), ("lerobot-train", "policy_awr_wcm_r1"),
                    ("lerobot-train", "policy_filtered_awr_wcm_r1")]  # one critic and one labelling for both  # fmt: skip
    policies = {out: c for (_, out), c in zip(outs, cmds, strict=True) if out.startswith("policy_")}
    flags = {name: [a for a in c if a.startswith(("--dataset.", "--sample_weighting."))] for name, c in policies.items()}
    adv = "adv_critic_wcm_on_round0_mc_per_task"
    assert flags["policy_awr_wcm_r1"] == ["--dataset.repo_id=local/advantages", f"--dataset.root={cell.root / adv}",
                                          *offpolicy.awr_flags(0.5)]  # fmt: skip
    assert flags["policy_filtered_awr_wcm_r1"] == [*flags["policy_awr_wcm_r1"][:2], f"--dataset.episodes=[successes of {adv}]",
                                                   *offpolicy.awr_flags(0.5)]  # fmt: skip
    # The control: the successes weighted by their return, with no critic trained or read.
    cmds.clear()
    cell.arm("filtered_rwr", cell.root / "data" / "round0", choice, "r1")
    assert [Path(next(a for a in c if a.startswith("--output_dir="))).name for c in cmds] == ["policy_filtered_rwr_r1"]
    assert [a for a in cmds[0] if a.startswith(("--dataset.", "--sample_weighting."))] == [
        "--dataset.repo_id=local/returns", f"--dataset.root={cell.root / 'data' / 'round0_returns'}",
        "--dataset.episodes=[successes of round0_returns]", "--sample_weighting.type=awr",
        "--sample_weighting.extra_params={beta: 0.5, w_max: 20.0, column: return}"]  # fmt: skip


def test_offpolicy_init_sft_fine_tunes_the_sft_policy_then_each_arms_previous_round(offpolicy, tmp_path, monkeypatch,
                                                                                     tool_calls):
    """With --init sft, round 1 starts from the SFT policy's weights and round r from the arm's round
    r - 1 policy (the paper's loop updates its policy); the SFT policy itself, and every policy by
    default, starts from random weights. RECAP's indicator is not in the SFT policy: refused."""
    monkeypatch.setattr(offpolicy, "successes_flag", lambda root: "[0]")
    choice = {"estimator": "mc", "normalize": "per_task", "beta": 1.0}

    def inits(cfg: dict, arm: str, tag: str) -> dict[str, list[str]]:
        cell = offpolicy.Cell.under(tmp_path / str(len(cfg)), "t", 0, {"critic_steps": 4, "policy_steps": 4, **cfg})
        tool_calls.clear()
        cell.arm(arm, cell.root / "data" / "round0", choice, tag)
        return {Path(next(a for a in c if a.startswith("--output_dir="))).name: [a for a in c if a.startswith(("--policy.type", "--policy.path"))]
                for c in tool_calls if Path(c[0]).name == "lerobot-train" and "--reward_model.type=wcm" not in c}  # fmt: skip

    assert inits({}, "filtered_bc", "r1") == {"policy_filtered_bc_r1": ["--policy.type=weighted_act"]}
    ft = {"init": "sft"}
    cell = offpolicy.Cell.under(tmp_path / "1", "t", 0, {"critic_steps": 4, "policy_steps": 4, **ft})  # `inits`' cell
    assert inits(ft, "filtered_awr_wcm", "r1") == {"policy_sft": ["--policy.type=weighted_act"],
                                                   "policy_filtered_awr_wcm_r1": [f"--policy.path={cell.policy('sft')}"]}  # fmt: skip
    previous = cell.policy("filtered_awr_wcm_r1")
    assert inits(ft, "filtered_awr_wcm", "r2") == {"policy_filtered_awr_wcm_r2": [f"--policy.path={previous}"]}
    with pytest.raises(ValueError, match="no recap_act indicator: leave the RECAP arms out of --arms"):
        inits(ft, "recap_wcm", "r1")
    # The control for the fine-tuned arms' extra steps: the SFT policy trained on, on its own data.
    tool_calls.clear()
    cell.arm("sft_data", cell.root / "data" / "round0", choice, "r1")
    (cmd,) = tool_calls
    assert [a for a in cmd if a.startswith(("--policy.path", "--dataset."))] == [
        f"--policy.path={cell.policy('sft')}", "--dataset.repo_id=local/gen",
        f"--dataset.root={cell.root / 'data' / 'generated'}", "--dataset.episodes=[0]"]  # fmt: skip
    assert "sft_data" not in offpolicy.DEFAULT_ARMS and "sft_data" in offpolicy.ALL_ARMS


def test_offpolicy_markdown_prints_a_row_per_recorded_arm_and_round(offpolicy):
    results = {"a": {"0": {"1": {"bc": [True, False], "awr_wcm": [True, True]}, "2": {"bc": [False, False]}}}}
    text = offpolicy.markdown({"per_episode": results, "table": offpolicy.report(results, ["bc", "awr_wcm"])}, ["bc", "awr_wcm"])
    round1, round2 = text.split("**Round 2**")[0], text.split("**Round 2**")[1].split("**The goal")[0]
    assert "| bc | 0.50 [0.09, 0.91] | 0.50 [0.09, 0.91] |" in round1 and "| awr_wcm | 1.00" in round1
    assert "| bc | 0.00" in round2 and "awr_wcm" not in round2  # no empty row for an arm round 2 lacks
    assert "| awr_wcm - awr_lambda0" not in text and "| filtered_bc - bc" not in text  # pairs need both arms


def test_offpolicy_plot_labels_every_arm_when_a_round_lacks_some(offpolicy, tmp_path):
    results = {"a": {"0": {"1": {"bc": [True, False], "recap_wcm": [True, True]}, "2": {"bc": [False, False]}}}}
    from lerobot_wcm.evaluation.plots import pyplot

    fig = offpolicy.plot(offpolicy.report(results, ["bc", "recap_wcm"]), {}, tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 0 and fig.number not in pyplot().get_fignums()  # closed: a run plots after every round
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["bc", "recap_wcm"]
    bars = [[(round(b.get_x() + b.get_width() / 2, 2), b.get_height()) for b in c] for c in fig.axes[0].containers if hasattr(c, "patches")]
    assert bars == [[(0.0, 0.5), (1.0, 1.0)], [(0.38, 0.0)]]  # round 2's bar sits beside bc's, under its label
    # The SFT policy (round 0) is a dashed level across the panel, not a bar; three rounds share a slot.
    results["a"]["0"]["0"] = {"sft": [True, False]}
    results["a"]["0"]["3"] = {"bc": [True, True]}
    fig = offpolicy.plot(offpolicy.report(results, ["sft", "bc", "recap_wcm"]), {}, tmp_path / "p.png")
    assert [t.get_text() for t in fig.axes[0].get_xticklabels()] == ["bc", "recap_wcm"]
    assert [tuple(line.get_ydata()) for line in fig.axes[0].lines if line.get_linestyle() == "--"] == [(0.5, 0.5)]
    edges = sorted((b.get_x(), b.get_x() + b.get_width()) for c in fig.axes[0].containers if hasattr(c, "patches") for b in c)
    assert len(edges) == 4 and all(right < left for (_, right), (left, _) in itertools.pairwise(edges))
    # A fresh run writes its plot after a cell's round 0 too, when the SFT policy is all there is.
    fig = offpolicy.plot(offpolicy.report({"a": {"0": {"0": {"sft": [True]}}}}, ["sft", "bc"]), {}, tmp_path / "p.png")
    assert [line.get_ydata()[0] for line in fig.axes[0].lines] == [1.0] and not fig.axes[0].containers
    # A task whose rounds 1+ have not run yet, beside one whose have: its panel has the SFT level only.
    results["b"] = {"0": {"0": {"sft": [False, True]}}}
    fig = offpolicy.plot(offpolicy.report(results, ["sft", "bc", "recap_wcm"]), {}, tmp_path / "p.png")
    assert len([c for c in fig.axes[0].containers if hasattr(c, "patches")]) == 3 and not fig.axes[1].containers
    assert [t.get_text() for t in fig.axes[1].get_legend().get_texts()] == ["SFT policy (round 0)"]


def write_advantages(root, adv, frame_index=None, column="advantage"):
    """A two-episode advantage dataset as label-advantages writes it (label-returns' with `column="return"`):
    a success of 8 frames, then a failure of 4."""
    import pandas as pd

    frames = pd.DataFrame({column: [np.array([a], np.float32) for a in adv],
                           "next.success": [np.array([i == 7]) for i in range(12)],
                           "episode_kind": [np.array([0])] * 8 + [np.array([1])] * 4, "episode_index": [0] * 8 + [1] * 4,
                           "frame_index": frame_index or [*range(8), *range(4)]})  # fmt: skip
    (root / "data" / "chunk-000").mkdir(parents=True)
    frames.to_parquet(root / "data" / "chunk-000" / "file-000.parquet")
    (root / "meta").mkdir()
    (root / "meta" / "stats.json").write_text(json.dumps({column: {"mean": [1.0], "std": [0.5]}}))
    return root


def test_offpolicy_phase_weights_bin_each_success_by_quarter_as_awr_weighs_it(offpolicy, tmp_path):
    out = offpolicy.phase_weights(write_advantages(tmp_path, [4, 4, 3, 3, 2, 2, 0, 0] + [-1] * 4))
    assert out["advantage"] == pytest.approx([4, 3, 2, 0])  # the raw advantage, by quarter of the success
    std = (np.array([4, 3, 2, 0]) - 1.0) / 0.5  # AWR weighs the standardised one: min(exp(Â / 1), 20)
    assert out["weight"] == pytest.approx(np.minimum(np.exp(std), 20), rel=1e-5)
    wins = 2 * np.minimum(np.exp(std), 20).sum()
    assert out["success_weight_share"] == pytest.approx(wins / (wins + 4 * np.exp(-4.0)), rel=1e-5)
    assert out["success_frame_share"] == pytest.approx(8 / 12)
    w = np.r_[np.repeat(np.minimum(np.exp(std), 20), 2), [np.exp(-4.0)] * 4]  # every frame's weight
    assert out["effective_frame_share"] == pytest.approx(w.sum() ** 2 / (w**2).sum() / 12, rel=1e-5)
    assert 0 < out["effective_frame_share"] < 8 / 12  # uneven weights leave fewer frames than the successes
    assert out["by_kind"] == {"success/success": {"frame_share": pytest.approx(8 / 12), "weight_share": pytest.approx(w[:8].sum() / w.sum(), rel=1e-5),
                                                  "standardised_advantage": pytest.approx(std.mean())},
                              "near_success/failure": {"frame_share": pytest.approx(4 / 12), "weight_share": pytest.approx(w[8:].sum() / w.sum(), rel=1e-5),
                                                       "standardised_advantage": pytest.approx(-4.0)}}  # fmt: skip


def test_offpolicy_phase_weights_of_the_return_column_are_rwrs(offpolicy, tmp_path):
    ret = [0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 1.0] + [0.0] * 4
    out = offpolicy.phase_weights(write_advantages(tmp_path, ret, column="return"), column="return")
    assert out["return"] == pytest.approx([0.55, 0.75, 0.875, 0.975]) and "advantage" not in out
    std = (np.array(ret[:8]) - 1.0) / 0.5  # standardised by the return's own stats, as RWR weighs it
    assert out["weight"] == pytest.approx(np.exp(std).reshape(4, 2).mean(1), rel=1e-5)
    assert np.all(np.diff(out["weight"]) > 0)  # rising along the success
    assert out["by_kind"]["near_success/failure"]["standardised_return"] == pytest.approx(-2.0)
    with pytest.raises(ValueError, match="no 'return' column: --phases_column return reads label-returns"):
        offpolicy.phase_weights(write_advantages(tmp_path / "adv", ret), column="return")


def test_offpolicy_advantage_correlations_pair_folders_of_one_buffer_only(offpolicy, tmp_path):
    adv = np.arange(12.0)
    a = write_advantages(tmp_path / "a", adv)
    b = write_advantages(tmp_path / "b", 3 * adv + 1)
    c = write_advantages(tmp_path / "c", adv[::-1])
    assert offpolicy.advantage_correlations([a, b, c]) == pytest.approx({"a ~ b": 1.0, "a ~ c": -1.0, "b ~ c": -1.0})
    other = write_advantages(tmp_path / "other", adv, frame_index=[*range(1, 9), *range(4)])
    with pytest.raises(ValueError, match="labels other frames than .*one buffer"):
        offpolicy.advantage_correlations([a, other])


@pytest.fixture(scope="module")
def offpolicy_steps(offpolicy):
    """benchmarks/offpolicy_steps.py, importing its sibling as `python benchmarks/...` finds it: the
    `offpolicy` module of these tests, so that their fakes of its `run` apply."""
    sys.modules["offpolicy"] = offpolicy
    try:
        return _load(SCRIPT.with_name("offpolicy_steps.py"))
    finally:
        del sys.modules["offpolicy"]


def test_offpolicy_steps_trains_each_arm_once_and_evaluates_every_checkpoint(offpolicy, offpolicy_steps, tmp_path,
                                                                               monkeypatch):  # fmt: skip
    """One run per arm, saving every `save_every` steps; each checkpoint is evaluated (its success at
    step k is a k-step run's), and a finished run is not trained again. The benchmark's own policies
    save once, at their end."""
    cmds: list[list[str]] = []

    def fake_run(cmd, log):  # lerobot-train leaves checkpoints/<step>/ at each save, the dataset tools meta/
        cmds.append(cmd)
        flags = dict(a.removeprefix("--").split("=", 1) for a in cmd[1:] if a.startswith("--") and "=" in a)
        out = Path(flags["output_dir"])
        if "steps" not in flags:
            (out / "meta").mkdir(parents=True)
            (out / "meta" / "info.json").write_text("{}")
            return
        for step in [*range(int(flags["save_freq"]), int(flags["steps"]) + 1, int(flags["save_freq"])), "last"]:
            (out / "checkpoints" / (step if step == "last" else f"{step:06d}") / "pretrained_model").mkdir(parents=True)

    monkeypatch.setattr(offpolicy, "run", fake_run)
    monkeypatch.setattr(offpolicy, "successes_flag", lambda root: "[0]")
    evaluated = []

    class Scored(offpolicy.Cell):
        def evaluate(self, policy, name):
            evaluated.append((policy.parent.name, name))
            return [int(policy.parent.name) >= 20, True]

    cell = Scored.under(tmp_path, "t", 0, {"critic_steps": 4, "policy_steps": 30, "save_every": 10})
    buffer = cell.root / "data" / "round0"
    out = offpolicy_steps.curve(cell, "sft_data", buffer, {})
    assert out == {"10": [False, True], "20": [True, True], "30": [True, True]}
    assert evaluated == [(f"0000{k}0", f"sft_data_steps30_at{k}0") for k in (1, 2, 3)]
    (train,) = [c for c in cmds if Path(c[0]).name == "lerobot-train"]
    assert {"--steps=30", "--save_freq=10", f"--output_dir={cell.root / 'policy_sft_data_steps30'}"} <= set(train)
    cmds.clear()
    assert offpolicy_steps.curve(cell, "sft_data", buffer, {}) == out and cmds == []  # resumed: nothing trains again
    plain = Scored.under(tmp_path / "plain", "t", 0, {"critic_steps": 4, "policy_steps": 30})
    assert list(offpolicy_steps.curve(plain, "filtered_bc", buffer, {})) == ["30"]
    assert "--save_freq=30" in next(c for c in cmds if Path(c[0]).name == "lerobot-train")
    assert list(offpolicy_steps.checkpoints(cell.root / "policy_sft_data_steps30")) == [10, 20, 30]  # not "last"


def test_offpolicy_steps_pairs_each_checkpoint_with_the_control_and_the_arms_budget_step(offpolicy_steps):
    per_episode = {"c": {"10": [False, False, True, True], "20": [True] * 4},
                   "a": {"10": [True, False, True, True], "20": [True, True, False, True], "30": [True] * 4}}  # fmt: skip
    out = offpolicy_steps.summarize(per_episode, control="c", budget=10, n_boot=2000)
    assert out["success"]["a"]["10"] == {"rate": 0.75, "wilson95": pytest.approx(list(offpolicy_steps.wilson(3, 4)))}
    minus = out["minus_control"]
    assert list(minus) == ["a"] and list(minus["a"]) == ["10", "20"]  # the control has no step 30
    assert (minus["a"]["10"]["diff"], minus["a"]["20"]["diff"]) == (pytest.approx(0.25), pytest.approx(-0.25))
    lo, hi = minus["a"]["10"]["ci95"]
    assert 0 <= lo < 0.25 < hi <= 1  # episode pairs (+1, 0, 0, 0): no draw of them is below 0 or above 1
    over = out["over_budget"]
    assert {arm: {s: d["diff"] for s, d in steps.items()} for arm, steps in over.items()} == {
        "c": {"20": pytest.approx(0.5)}, "a": {"20": pytest.approx(0.0), "30": pytest.approx(0.25)}}  # fmt: skip
    # c is at its best (1.0) from step 20; a's 0.75 is below 0.9 of its best (1.0, at step 30).
    assert out["saturated_at"] == {"c": 20, "a": 30} and out["saturated_at_all_arms"] == 30
    low = offpolicy_steps.summarize({"a": {"10": [True] * 9 + [False], "20": [True] * 10}}, "a", 10, n_boot=10)
    assert low["saturated_at"] == {"a": 10}  # 0.9 of the best is saturated


def test_offpolicy_steps_plot_draws_a_curve_per_arm_and_its_pairs(offpolicy_steps, tmp_path):
    import warnings

    from lerobot_wcm.evaluation.plots import pyplot

    per_episode = {"c": {"10": [False, True], "20": [True, True]}, "a": {"10": [True, True], "20": [False, True]}}
    fig = offpolicy_steps.plot(offpolicy_steps.summarize(per_episode, "c", 10, n_boot=100), tmp_path / "s.png", 10, "c")
    assert (tmp_path / "s.png").stat().st_size > 0 and fig.number not in pyplot().get_fignums()
    curves = [(line.get_label(), tuple(line.get_ydata())) for line in fig.axes[0].lines if not line.get_label().startswith("_")]
    assert curves == [("c", (0.5, 1.0)), ("a", (1.0, 0.5))]
    assert [c.get_label() for c in fig.axes[1].containers] == ["a"]
    colour = {line.get_label(): line.get_color() for line in fig.axes[0].lines}
    assert fig.axes[1].containers[0].lines[0].get_color() == colour["a"] != colour["c"]  # an arm's colour in both
    with warnings.catch_warnings():  # the first arm to finish is plotted alone, with no pair yet
        warnings.simplefilter("error")
        offpolicy_steps.plot(offpolicy_steps.summarize({"c": per_episode["c"]}, "c", 10), tmp_path / "s.png", 10, "c")


def test_offpolicy_steps_markdown_prints_successes_and_pairs_by_step(offpolicy_steps):
    per_episode = {"c": {"10": [False, True], "20": [True, True]}, "a": {"10": [True, True], "20": [False, True], "30": [True, False]}}
    payload = {"settings": {"control": "c", "eval_episodes": 2}, "per_episode": per_episode,
               "summary": offpolicy_steps.summarize(per_episode, "c", 10, n_boot=100)}  # fmt: skip
    lines = offpolicy_steps.markdown(payload).splitlines()
    assert lines[:4] == ["| success of 2, by step | 10 | 20 | 30 |", "|---|---|---|---|", "| c | 1 | 2 |  |", "| a | 2 | 1 | 1 |"]
    assert lines[5] == "| minus c, by step | 10 | 20 | 30 |" and lines[7].startswith("| a | +0.50 [") and lines[7].endswith("|  |")


def test_offpolicy_flags_left_at_their_defaults_keep_the_committed_jsons_settings(offpolicy):
    """A flag adds a setting only when it changes one, so the committed results still resume; a new
    policy budget is a new run (its own --json)."""
    from argparse import Namespace

    default = Namespace(quick=False, seeds=None, policy_steps=None, init="scratch")
    committed = json.loads((SCRIPT.parent / "results" / "offpolicy.json").read_text())["settings"]
    assert offpolicy.config(default) == {k: v for k, v in committed.items() if k not in ("arms", "rounds", "tasks", "dev_task")}
    changed = offpolicy.config(Namespace(quick=False, seeds=[1], policy_steps=5000, init="sft"))
    assert changed == {**offpolicy.PRESETS[False], "seeds": [1], "policy_steps": 5000, "init": "sft"}


def test_offpolicy_plot_png_holds_the_pairs_panel_labels(offpolicy, tmp_path):
    import matplotlib.image
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    arms = offpolicy.DEFAULT_ARMS  # every pair of the grid: long names squeeze the pairs' axes
    results = {"a": {"0": {"1": {arm: [i % 3 == j % 3 for i in range(10)] for j, arm in enumerate(arms)}}}}
    fig = offpolicy.plot(offpolicy.report(results, arms), {}, tmp_path / "p.png", offpolicy.ranking(results, n_boot=50))
    tight = fig.get_tightbbox(FigureCanvasAgg(fig).get_renderer())  # inches: every label and tick drawn
    height, width = matplotlib.image.imread(tmp_path / "p.png").shape[:2]
    pad = 2 * matplotlib.rcParams["savefig.pad_inches"]  # dpi 120: cropped to what is drawn, plus the pad
    assert abs(width - (tight.width + pad) * 120) <= 2 and abs(height - (tight.height + pad) * 120) <= 2
    assert tight.x1 > fig.get_figwidth()  # the pairs' labels do reach past the figure's edge, so a plain save clips
