"""`lerobot-wcm eval-critic` on a trained critic: every output, and clear errors on bad input."""

from __future__ import annotations

import json

import pytest

from lerobot_wcm.data.dataset_io import DatasetSource
from lerobot_wcm.evaluation.eval_critic import main

KEYS = {"mse", "mae", "pearson", "spearman", "auroc_25", "auroc_50", "auroc_75", "auroc_last", "auroc_by_kind", "monotonicity", "td_error"}


def test_writes_summary_plots_and_videos(trained, labelled_dataset, tmp_path):
    out = tmp_path / "eval"
    main([f"--critic={trained}", "--dataset.repo_id=local/toy_returns", f"--dataset.root={labelled_dataset}", "--episodes=[0,1,2,3,4,5,6,7]", "--videos=2", f"--output_dir={out}"])
    summary = json.loads((out / "summary.json").read_text())
    assert KEYS <= set(summary)
    assert set(summary["auroc_by_kind"]) <= {"near_success", "random", "stall"} and summary["auroc_by_kind"]
    for name in ("value_curves.png", "kind_summary.png"):
        assert (out / name).stat().st_size > 0
    videos = sorted((out / "videos").glob("*.mp4"))
    assert len(videos) == 2 and all(v.stat().st_size > 0 for v in videos)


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
