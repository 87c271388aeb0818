"""`lerobot-wcm eval-critic` on a trained critic: every output, and clear errors on bad input."""

from __future__ import annotations

import json

import pytest

from lerobot_wcm.dataset_io import DatasetSource
from lerobot_wcm.eval_critic import main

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
    from lerobot_wcm.eval_critic import EvalCriticConfig, evaluate_critic

    cfg = EvalCriticConfig(critic=str(trained), dataset=DatasetSource("local/toy", str(toy_dataset)), output_dir=tmp_path / "e")
    with pytest.raises(ValueError, match="label-returns"):
        evaluate_critic(cfg)


def test_critic_cameras_missing_from_dataset_is_refused(trained, labelled_dataset, tmp_path):
    from lerobot.datasets.dataset_tools import remove_feature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.eval_critic import EvalCriticConfig, evaluate_critic

    no_cam = tmp_path / "no_cam"
    remove_feature(LeRobotDataset("x", root=labelled_dataset), "observation.images.top", output_dir=no_cam, repo_id="x")
    cfg = EvalCriticConfig(critic=str(trained), dataset=DatasetSource("x", str(no_cam)), output_dir=tmp_path / "e")
    with pytest.raises(ValueError, match=r"observation\.images\.top"):
        evaluate_critic(cfg)
