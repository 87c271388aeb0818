"""`label-advantages`: the N-step arithmetic, the percentile thresholds, and the labelled copy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_wcm.data.advantages import n_step_advantages, positive_thresholds
from lerobot_wcm.data.returns import discounted_returns, episode_rewards


def brute_force(values, rewards, n, gamma):
    t_len = len(rewards)
    out = []
    for t in range(t_len):
        end = t_len if math.isinf(n) else min(t + int(n), t_len)
        a = sum(gamma ** (k - t) * rewards[k] for k in range(t, end)) - values[t]
        if not math.isinf(n) and t + int(n) < t_len:
            a += gamma**n * values[t + int(n)]
        out.append(a)
    return np.array(out)


@pytest.mark.parametrize("n", [1, 3, 10, math.inf])
@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_n_step_advantage_matches_its_definition(n, gamma):
    rng = np.random.default_rng(0)
    rewards = episode_rewards(7, success=False, c_fail=20)  # -1, ..., -1, -20
    values = rng.normal(size=7)
    np.testing.assert_allclose(n_step_advantages(values, rewards, n, gamma), brute_force(values, rewards, n, gamma))


def test_hand_made_one_step_and_monte_carlo():
    rewards = np.array([-1.0, -1.0, 0.0])  # a success of 3 steps: G = [-2, -1, 0]
    values = np.array([-1.5, -0.5, 0.5])
    np.testing.assert_allclose(n_step_advantages(values, rewards, 1, 1.0), [-1 - 0.5 + 1.5, -1 + 0.5 + 0.5, 0 - 0.5])
    np.testing.assert_allclose(n_step_advantages(values, rewards, math.inf, 1.0), [-2 + 1.5, -1 + 0.5, 0 - 0.5])


@pytest.mark.parametrize("n", [1, 4, math.inf])
def test_a_perfect_critic_has_zero_advantage(n):
    rewards = episode_rewards(9, success=True, c_fail=30)
    returns = discounted_returns(rewards, 0.95)
    np.testing.assert_allclose(n_step_advantages(returns, rewards, n, 0.95), 0.0, atol=1e-12)


def test_thresholds_per_task_and_global():
    rng = np.random.default_rng(0)
    adv = np.concatenate([rng.normal(0, 1, 1000), rng.normal(5, 1, 1000)])
    tasks = np.array(["a"] * 1000 + ["b"] * 1000)
    per_task = positive_thresholds(adv, tasks, 0.3, "per_task")
    for t in ("a", "b"):
        assert (adv[tasks == t] > per_task[t]).mean() == pytest.approx(0.3, abs=0.002)
    glob = positive_thresholds(adv, tasks, 0.3, "global")
    assert glob["a"] == glob["b"] and (adv > glob["a"]).mean() == pytest.approx(0.3, abs=0.002)
    assert (adv[tasks == "a"] > glob["a"]).mean() < 0.05  # task b takes nearly all positives


def test_labelled_copy_holds_values_advantages_and_report(advantages, trained, labelled_dataset):
    import pandas as pd
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.values import episode_values

    df = pd.concat(pd.read_parquet(f) for f in sorted((advantages / "data").rglob("*.parquet"))).sort_values("index")
    record = json.loads((advantages / "meta" / "wcm_advantages.json").read_text())
    assert record["n_step"] == 5 and record["threshold"] == "per_task"
    for task, frac in record["fraction_positive_by_task"].items():
        assert frac == pytest.approx(0.3, abs=0.05), task
    assert set(record["fraction_positive_by_kind"]) == {"success", "near_success", "random", "stall"}
    assert (advantages / "meta" / "wcm_advantages.png").stat().st_size > 0
    assert (advantages / "meta" / "wcm_returns.json").is_file()  # the return definition travels along

    critic, pre = load_critic(trained)
    values = episode_values(critic, pre, LeRobotDataset("x", root=labelled_dataset))
    np.testing.assert_allclose(df["value"].to_numpy(), np.concatenate([e.values for e in values]), rtol=1e-5, atol=1e-6)
    # Recompute one episode's advantage by hand on the raw scale.
    definition = critic.config.return_definition
    ep = df[df["episode_index"] == 2]
    task = definition.tasks[0] if len(definition.tasks) == 1 else None
    if task is None:
        tasks = LeRobotDataset("x", root=labelled_dataset).meta.tasks
        task = str(tasks.index[tasks["task_index"] == int(ep["task_index"].iloc[0])][0])
    scale, _ = definition.scale_offset(task)
    raw = brute_force(definition.denormalize(ep["value"].to_numpy(), task), ep["reward"].to_numpy(), 5, definition.gamma)
    np.testing.assert_allclose(ep["advantage"].to_numpy(), scale * raw, rtol=1e-4, atol=1e-5)
    thr = record["thresholds"][task]
    np.testing.assert_array_equal(ep["advantage_positive"].to_numpy(), ep["advantage"].to_numpy() > np.float32(thr))


def test_bad_inputs_are_refused(trained, toy_dataset, labelled_dataset, advantages, tmp_path):
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    def run(root, **kw):
        return label_advantages(LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(root)), output_dir=tmp_path / "o", **kw))

    with pytest.raises(ValueError, match="label-returns"):
        run(toy_dataset)
    with pytest.raises(ValueError, match="already has the columns"):
        run(advantages)
    with pytest.raises(ValueError, match="--threshold"):
        run(labelled_dataset, threshold="per_episode")
    with pytest.raises(ValueError, match="--n_step"):
        run(labelled_dataset, n_step=2.5)
    with pytest.raises(ValueError, match="--positive_fraction"):
        run(labelled_dataset, positive_fraction=1.0)
    assert not (tmp_path / "o").exists()
