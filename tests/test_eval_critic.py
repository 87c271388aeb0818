"""`lerobot-wcm eval-critic` on a trained critic: every output, and clear errors on bad input."""

from __future__ import annotations

import json
import shutil

import pytest
from conftest import dir_digest

from lerobot_wcm.data.dataset_io import DatasetSource
from lerobot_wcm.evaluation.eval_critic import EvalCriticConfig, evaluate_critic, main

KEYS = {"mse", "mae", "pearson", "spearman", "auroc_25", "auroc_50", "auroc_75", "auroc_last", "auroc_by_kind", "monotonicity", "td_error"}


def assert_same_summary(got, expected, path="summary"):
    """Nested equality of two summaries: numbers to rel 1e-6, None (NaN) only where expected."""
    if isinstance(expected, dict):
        assert isinstance(got, dict) and set(got) == set(expected), path
        for k in expected:
            assert_same_summary(got[k], expected[k], f"{path}.{k}")
    elif expected is None:
        assert got is None, path
    else:
        assert got == pytest.approx(expected, rel=1e-6, abs=1e-9), path


def test_writes_summary_plots_and_videos(trained, labelled_dataset, tmp_path, monkeypatch):
    import av
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation import plots
    from lerobot_wcm.evaluation.metrics import critic_metrics, to_jsonable
    from lerobot_wcm.evaluation.values import episode_values

    # Record the frame rate each value video is written at (M6: it was always 10 fps).
    fps_used, write_video = [], plots.write_value_video
    monkeypatch.setattr(plots, "write_value_video", lambda *a, **k: fps_used.append(k.get("fps")) or write_video(*a, **k))
    out = tmp_path / "eval"
    episodes = [0, 1, 2, 3, 4, 5, 6, 7]
    main([f"--critic={trained}", "--dataset.repo_id=local/toy_returns", f"--dataset.root={labelled_dataset}", f"--episodes={episodes}".replace(" ", ""), "--videos=2", f"--output_dir={out}"])
    summary = json.loads((out / "summary.json").read_text())
    assert KEYS <= set(summary)
    assert set(summary["auroc_by_kind"]) <= {"near_success", "random", "stall"} and summary["auroc_by_kind"]
    # The summary is exactly the metrics of the critic's values on those episodes, with its own γ.
    critic, pre = load_critic(trained)
    dataset = LeRobotDataset("x", root=labelled_dataset, episodes=episodes)
    expected = to_jsonable(critic_metrics(episode_values(critic, pre, dataset), gamma=critic.config.return_definition.gamma))
    assert_same_summary(summary, expected)
    aurocs = [summary[k] for k in ("auroc_25", "auroc_50", "auroc_75", "auroc_last")] + list(summary["auroc_by_kind"].values())
    assert all(a is None or 0.0 <= a <= 1.0 for a in aurocs) and any(a is not None for a in aurocs)
    for name in ("value_curves.png", "kind_summary.png"):
        assert (out / name).stat().st_size > 0
    videos = sorted((out / "videos").glob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)
    # Videos play at the dataset's frame rate.
    assert fps_used == [dataset.meta.fps] * 2
    with av.open(str(videos[0])) as container:
        assert container.streams.video[0].average_rate == dataset.meta.fps
    assert [p.name for p in tmp_path.iterdir()] == ["eval"], "staging directory left behind"


def test_dataset_without_returns_is_refused(trained, toy_dataset, tmp_path):
    from lerobot_wcm.evaluation.eval_critic import EvalCriticConfig, evaluate_critic

    cfg = EvalCriticConfig(critic=str(trained), dataset=DatasetSource("local/toy", str(toy_dataset)), output_dir=tmp_path / "e")
    with pytest.raises(ValueError, match="label-returns"):
        evaluate_critic(cfg)


def test_critic_cameras_missing_from_dataset_is_refused(trained, labelled_dataset, tmp_path):
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.evaluation.eval_critic import EvalCriticConfig, evaluate_critic

    no_cam = tmp_path / "no_cam"
    remove_feature(LeRobotDataset("x", root=labelled_dataset), "observation.images.top", output_dir=no_cam, repo_id="x")
    cfg = EvalCriticConfig(critic=str(trained), dataset=DatasetSource("x", str(no_cam)), output_dir=tmp_path / "e")
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        evaluate_critic(cfg)


def test_episode_values_equal_the_per_frame_k_window_values(trained, labelled_dataset):
    """Whole-episode evaluation (each frame encoded once) gives each frame's own K-window value."""
    import numpy as np
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.values import episode_values

    critic, pre = load_critic(trained)
    episodes = [0, 3, 7]
    got = episode_values(critic, pre, LeRobotDataset("x", root=labelled_dataset, episodes=episodes), batch_size=16)
    k = critic.config.n_obs_steps
    history = {key: [i / 10 for i in range(1 - k, 1)] for key in critic.config.observation_keys}
    reference = LeRobotDataset("x", root=labelled_dataset, episodes=episodes, delta_timestamps=history)
    assert reference.fps == 10
    items = [reference[i] for i in range(len(reference))]
    expected = critic.compute_reward(pre(torch.utils.data.default_collate(items))).numpy()
    assert [e.episode_index for e in got] == episodes
    assert sum(len(e.values) for e in got) == len(items)
    np.testing.assert_allclose(np.concatenate([e.values for e in got]), expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.concatenate([e.returns for e in got]), [float(i["return"]) for i in items], rtol=1e-6)


def _cfg(trained, root, out, **kw) -> EvalCriticConfig:
    return EvalCriticConfig(critic=str(trained), dataset=DatasetSource("x", str(root)), output_dir=out, **kw)


@pytest.mark.parametrize(
    ("episodes", "match"),
    [
        ([999], r"--episodes names episodes \[999\] that the dataset does not have \(it has episodes 0\.\.23\)"),
        ([0, -1, 24], r"episodes \[-1, 24\]"),
        ([], r"--episodes is empty"),
        ([1, 1], r"lists episodes \[1\] more than once"),
    ],
)
def test_unknown_episodes_are_refused_by_name(episodes, match, trained, labelled_dataset, tmp_path):
    # Before: a raw `datasets` ValueError 'Instruction "train" corresponds to no data!'.
    with pytest.raises(ValueError, match=match):
        evaluate_critic(_cfg(trained, labelled_dataset, tmp_path / "e", episodes=episodes))
    assert not (tmp_path / "e").exists()


def test_a_dataset_labelled_with_another_return_definition_is_refused(trained, labelled_dataset, tmp_path):
    # B1: MSE and TD error compared V (critic's constants) with `return` (the dataset's).
    from lerobot_wcm.constants import RETURNS_META_FILE

    data = tmp_path / "data"
    shutil.copytree(labelled_dataset, data)
    record = json.loads((data / RETURNS_META_FILE).read_text())
    record["definition"]["gamma"] = 0.99
    (data / RETURNS_META_FILE).write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"(?s)gamma: dataset 0\.99, critic 1\.0.*retrain the critic.*label-returns"):
        evaluate_critic(_cfg(trained, data, tmp_path / "e"))
    (data / RETURNS_META_FILE).unlink()
    with pytest.raises(ValueError, match="has no meta/wcm_returns.json.*label it first"):
        evaluate_critic(_cfg(trained, data, tmp_path / "e"))
    assert not (tmp_path / "e").exists()


def test_an_existing_output_dir_is_refused_or_replaced_with_overwrite(trained, labelled_dataset, tmp_path):
    out = tmp_path / "e"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    (out / "old.txt").write_text("from an earlier run")
    before = dir_digest(out)
    with pytest.raises(FileExistsError, match=r"already exists.*--overwrite=true"):
        evaluate_critic(_cfg(trained, labelled_dataset, out, episodes=[0, 1]))
    assert dir_digest(out) == before
    argv = [f"--critic={trained}", "--dataset.repo_id=x", f"--dataset.root={labelled_dataset}", "--episodes=[0,1]", f"--output_dir={out}"]
    main([*argv, "--overwrite=true"])
    assert sorted(p.name for p in out.iterdir()) == ["kind_summary.png", "summary.json", "value_curves.png"]
    assert json.loads((out / "summary.json").read_text())["mse"] >= 0.0
    assert [p.name for p in tmp_path.iterdir()] == ["e"], "staging or old directory left behind"
    # --overwrite never deletes a directory that is not an earlier evaluation.
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match="not an earlier eval-critic output"):
        evaluate_critic(_cfg(trained, labelled_dataset, other, episodes=[0, 1], overwrite=True))
    assert (other / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("existing", [False, True])
def test_a_failure_midway_leaves_no_output_and_keeps_the_old_one(existing, trained, labelled_dataset, tmp_path, monkeypatch):
    from lerobot_wcm.evaluation import plots

    out = tmp_path / "e"
    if existing:
        out.mkdir()
        (out / "summary.json").write_text('{"old": true}')
    before = dir_digest(out) if existing else None

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(plots, "plot_kind_summary", boom)  # after summary.json and the first plot
    with pytest.raises(RuntimeError, match="disk full"):
        evaluate_critic(_cfg(trained, labelled_dataset, out, episodes=[0, 1], overwrite=existing))
    if existing:
        assert dir_digest(out) == before
    else:
        assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == (["e"] if existing else []), "staging directory left behind"
