"""`label-advantages`: the N-step and GAE arithmetic, normalisation, the percentile thresholds, and the labelled copy."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_wcm.data.advantages import (
    gae_advantages,
    n_step_advantages,
    normalize_advantages,
    positive_thresholds,
)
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


def _copy_with_definition(src, dst, **change):
    """A copy of a labelled dataset whose meta/wcm_returns.json definition has `change` applied."""
    import shutil

    from lerobot_wcm.constants import RETURNS_META_FILE

    shutil.copytree(src, dst)
    record = json.loads((dst / RETURNS_META_FILE).read_text())
    record["definition"] |= change
    (dst / RETURNS_META_FILE).write_text(json.dumps(record))
    return dst


@pytest.mark.parametrize(
    ("change", "line"),
    [
        ({"gamma": 0.99}, "gamma: dataset 0.99, critic 1.0"),
        ({"normalization": "task"}, "normalization: dataset 'task', critic 'global'"),
        ({"c_fail": {"reach the blue target": 300.0, "reach the red target": 60.0}}, "c_fail['reach the blue target']: dataset 300.0, critic 60.0"),
        ({"raw_min": {"reach the blue target": -119.0, "reach the red target": -120.0}}, "raw_min['reach the red target']: dataset -120.0, critic -119.0"),
    ],
)
def test_a_dataset_labelled_with_another_return_definition_is_refused(change, line, trained, labelled_dataset, tmp_path):
    # B1: the rewards (dataset's C_fail, γ) were added to V denormalised with the critic's constants.
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    critic_def = json.loads((labelled_dataset / "meta" / "wcm_returns.json").read_text())["definition"]
    assert critic_def["c_fail"] == {"reach the blue target": 60.0, "reach the red target": 60.0}  # what `line` assumes
    data = _copy_with_definition(labelled_dataset, tmp_path / "data", **change)
    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(data)), output_dir=tmp_path / "o")
    with pytest.raises(ValueError) as e:
        label_advantages(cfg)
    msg = str(e.value)
    assert line in msg and "retrain the critic" in msg and "lerobot-wcm label-returns --gamma=1" in msg
    assert not (tmp_path / "o").exists()


def test_a_relabelled_dataset_with_another_c_fail_is_refused(trained, toy_dataset, tmp_path):
    """The real case: the same episodes labelled again with --c_fail=300 (so C_fail and min differ)."""
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.label_returns import LabelReturnsConfig, label_returns

    data = label_returns(LabelReturnsConfig(DatasetSource("local/toy", str(toy_dataset)), tmp_path / "data", c_fail=300))
    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(data)), output_dir=tmp_path / "o")
    with pytest.raises(ValueError, match=r"(?s)c_fail\['reach the blue target'\]: dataset 300\.0, critic 60\.0.*raw_min"):
        label_advantages(cfg)
    assert not (tmp_path / "o").exists()


def test_gamma_flag_is_gone_the_critics_gamma_is_used(trained, labelled_dataset, tmp_path):
    # Overriding γ broke consistency with the γ the critic's values were trained for (B1).
    from lerobot_wcm.data.advantages import main

    with pytest.raises(SystemExit):
        main([f"--critic={trained}", "--dataset.repo_id=x", f"--dataset.root={labelled_dataset}", "--gamma=0.9", f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()


def _perfect_values(dataset, nan_at=None):
    """EpisodeValues whose V is the dataset's own return (a perfect critic), optionally NaN at (episode, frame)."""
    from lerobot_wcm.evaluation.metrics import EpisodeValues

    cols = dataset.hf_dataset.with_format("numpy")
    ep = np.asarray(cols["episode_index"]).reshape(-1)
    ret = np.asarray(cols["return"], np.float64).reshape(-1)
    success = np.asarray(cols["episode_success"]).reshape(-1)
    out = []
    for e in range(dataset.meta.total_episodes):
        values = ret[ep == e].copy()
        if nan_at is not None and nan_at[0] == e:
            values[nan_at[1]] = np.nan
        out.append(EpisodeValues(e, values, ret[ep == e], bool(success[ep == e][0])))
    return out


@pytest.mark.parametrize("where", ["value", "reward"])
def test_a_nan_value_or_reward_is_an_error_naming_episode_and_frame(where, trained, labelled_dataset, tmp_path, monkeypatch):
    # B6: a NaN made the percentile threshold NaN, so every frame of the task was labelled negative.
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    import lerobot_wcm.evaluation.values as values_mod
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    data = tmp_path / "data"
    shutil.copytree(labelled_dataset, data)
    if where == "reward":
        (path,) = (data / "data").rglob("*.parquet")
        table = pq.read_table(path)
        ep, t = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
        reward = table["reward"].to_numpy().copy()
        reward[(ep == 2) & (t == 3)] = np.nan
        i = table.schema.get_field_index("reward")
        pq.write_table(table.set_column(i, table.schema.field(i), pa.array(reward, type=pa.float32())), path)
    # The trained critic is replaced by a perfect one, NaN at episode 2 frame 3 for the value case.
    nan_at = (2, 3) if where == "value" else None
    monkeypatch.setattr(values_mod, "episode_values", lambda critic, pre, dataset, batch_size=128: _perfect_values(dataset, nan_at))
    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(data)), output_dir=tmp_path / "o")
    what = "the critic's value" if where == "value" else "the dataset's reward"
    with pytest.raises(ValueError, match=rf"Episode 2: {what} is nan at frame 3 \(1 non-finite frames: \[3\]\)"):
        label_advantages(cfg)
    assert not (tmp_path / "o").exists()


def test_perfect_critic_gives_zero_monte_carlo_advantage(trained, labelled_dataset, tmp_path, monkeypatch):
    """The checks above let a clean labelling through: V = G gives A = 0 for N = inf on every frame."""
    import pandas as pd

    import lerobot_wcm.evaluation.values as values_mod
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    monkeypatch.setattr(values_mod, "episode_values", lambda critic, pre, dataset, batch_size=128: _perfect_values(dataset))
    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(labelled_dataset)), output_dir=tmp_path / "o", n_step=math.inf)
    out = label_advantages(cfg)
    df = pd.concat(pd.read_parquet(f) for f in sorted((out / "data").rglob("*.parquet")))
    np.testing.assert_allclose(df["advantage"].to_numpy(), 0.0, atol=1e-5)


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_gae_at_lambda_0_and_1_is_the_one_step_and_the_monte_carlo_advantage(gamma):
    rng = np.random.default_rng(1)
    rewards = episode_rewards(8, success=False, c_fail=20)
    values = rng.normal(size=8)
    np.testing.assert_allclose(gae_advantages(values, rewards, 0.0, gamma), n_step_advantages(values, rewards, 1, gamma), atol=1e-12)
    np.testing.assert_allclose(gae_advantages(values, rewards, 1.0, gamma), n_step_advantages(values, rewards, math.inf, gamma), atol=1e-12)


def test_hand_made_gae():
    rewards = np.array([-1.0, -1.0, 0.0])
    values = np.array([-1.5, -0.5, 0.5])
    # γ = 0.9, λ = 0.5: δ = [-1 - 0.45 + 1.5, -1 + 0.45 + 0.5, 0 - 0.5] = [0.05, -0.05, -0.5], γλ = 0.45.
    a2 = -0.5
    a1 = -0.05 + 0.45 * a2
    a0 = 0.05 + 0.45 * a1
    np.testing.assert_allclose(gae_advantages(values, rewards, 0.5, 0.9), [a0, a1, a2])
    np.testing.assert_allclose([a0, a1, a2], [-0.07375, -0.275, -0.5])


@pytest.mark.parametrize("lam", [0.0, 0.7, 1.0])
def test_a_perfect_critic_has_zero_gae(lam):
    rewards = episode_rewards(9, success=True, c_fail=30)
    np.testing.assert_allclose(gae_advantages(discounted_returns(rewards, 0.95), rewards, lam, 0.95), 0.0, atol=1e-12)


def test_normalize_standardises_each_group_and_a_constant_group_is_zero():
    rng = np.random.default_rng(2)
    adv = np.concatenate([rng.normal(3, 2, 50), np.full(7, 4.2), rng.normal(-1, 0.1, 20)])
    groups = np.array([0] * 50 + [1] * 7 + [2] * 20)
    out = normalize_advantages(adv, groups)
    for g in (0, 2):
        assert out[groups == g].mean() == pytest.approx(0, abs=1e-12) and out[groups == g].std() == pytest.approx(1)
    np.testing.assert_array_equal(out[groups == 1], 0.0)  # the std floor: zeros, not NaN


def test_estimator_flags_are_checked_before_anything_is_loaded(tmp_path):
    # Validation runs first: the critic path does not even exist.
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages, main
    from lerobot_wcm.data.dataset_io import DatasetSource

    def run(**kw):
        return label_advantages(LabelAdvantagesConfig(critic=str(tmp_path / "nope"), dataset=DatasetSource("x", str(tmp_path)), output_dir=tmp_path / "o", **kw))

    # An explicit --n_step, even the default 10, next to --gae_lambda is two estimators.
    for n in (10, math.inf):
        with pytest.raises(ValueError, match=r"--n_step=.* and --gae_lambda=0\.9 pick two advantage estimators"):
            run(n_step=n, gae_lambda=0.9)
    for lam in (-0.1, 1.5, math.nan):
        with pytest.raises(ValueError, match=r"--gae_lambda must be in \[0, 1\]"):
            run(gae_lambda=lam)
    with pytest.raises(ValueError, match="--normalize must be one of"):
        run(normalize="global")
    with pytest.raises(ValueError, match="pick two advantage estimators"):
        main([f"--critic={tmp_path / 'nope'}", "--dataset.repo_id=x", "--n_step=10", "--gae_lambda=0.95", f"--output_dir={tmp_path / 'o'}"])
    assert not (tmp_path / "o").exists()


def test_the_cli_still_parses_n_step_10_and_inf():
    import draccus

    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, estimator_name

    base = ["--critic=c", "--dataset.repo_id=x", "--output_dir=o"]
    cfgs = {a: draccus.parse(LabelAdvantagesConfig, args=[*base, *a]) for a in [(), ("--n_step=10",), ("--n_step=inf",), ("--gae_lambda=0.95",)]}
    assert [(c.n_step, c.gae_lambda, c.normalize, estimator_name(c)) for c in cfgs.values()] == [
        (None, None, "none", "n_step"), (10, None, "none", "n_step"), (math.inf, None, "none", "monte_carlo"), (None, 0.95, "none", "gae"),
    ]


def _read_copy(out):
    import pandas as pd

    df = pd.concat(pd.read_parquet(f) for f in sorted((out / "data").rglob("*.parquet"))).sort_values("index")
    return df, json.loads((out / "meta" / "wcm_advantages.json").read_text())


def test_per_episode_normalisation_standardises_each_episode_before_thresholding(trained, labelled_dataset, tmp_path):
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(labelled_dataset)), output_dir=tmp_path / "o", normalize="per_episode")
    df, record = _read_copy(label_advantages(cfg))
    assert record["normalize"] == "per_episode" and record["estimator"] == "n_step" and record["n_step"] == 10 and record["gae_lambda"] is None
    for e, ep in df.groupby("episode_index"):
        a = ep["advantage"].to_numpy(np.float64)
        assert np.isfinite(a).all() and a.mean() == pytest.approx(0, abs=1e-5), e
        assert a.std() == pytest.approx(1, abs=1e-4) or np.allclose(a, 0, atol=1e-5), e
    # The thresholds are on the normalised scale.
    tasks = df["task_index"].map({int(i): t for t, i in zip(*_tasks(labelled_dataset), strict=True)})
    thr = tasks.map(record["thresholds"]).to_numpy(np.float32)
    np.testing.assert_array_equal(df["advantage_positive"].to_numpy(), df["advantage"].to_numpy() > thr)
    for task, frac in record["fraction_positive_by_task"].items():
        assert frac == pytest.approx(0.3, abs=0.05), task


def _tasks(root):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    tasks = LeRobotDatasetMetadata("x", root=root).tasks
    return list(tasks.index), [int(i) for i in tasks["task_index"]]


def test_gae_labelling_records_the_estimator_and_matches_gae_advantages(trained, labelled_dataset, tmp_path):
    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig, label_advantages
    from lerobot_wcm.data.dataset_io import DatasetSource

    cfg = LabelAdvantagesConfig(critic=str(trained), dataset=DatasetSource("x", str(labelled_dataset)), output_dir=tmp_path / "o", gae_lambda=0.9)
    df, record = _read_copy(label_advantages(cfg))
    assert record["estimator"] == "gae" and record["gae_lambda"] == 0.9 and record["n_step"] is None and record["normalize"] == "none"
    definition = load_critic(trained)[0].config.return_definition
    names, indices = _tasks(labelled_dataset)
    ep = df[df["episode_index"] == 2]
    task = names[indices.index(int(ep["task_index"].iloc[0]))]
    scale, _ = definition.scale_offset(task)
    raw = gae_advantages(definition.denormalize(ep["value"].to_numpy(), task), ep["reward"].to_numpy(), 0.9, definition.gamma)
    np.testing.assert_allclose(ep["advantage"].to_numpy(), scale * raw, rtol=1e-4, atol=1e-5)
