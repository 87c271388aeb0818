"""The README's main job, end to end at a tiny size (slow: CI runs it too)."""

from __future__ import annotations

import json

import pytest


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path, capsys):
    from lerobot_wcm.demo import TABLE_KEYS, DemoConfig, demo

    out = tmp_path / "demo"
    results = demo(DemoConfig(output_dir=out, quick=True, episodes_per_kind=2, steps=20))
    generation = json.loads((out / "data" / "raw" / "meta" / "wcm_generation.json").read_text())
    assert generation["generator"] == "metaworld" and generation["config"]["tasks"] == ["drawer-open-v3"]
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"wcm", "single_frame"} == set(results)
    for metrics in summary.values():
        assert set(TABLE_KEYS) | {"auroc_by_kind", "monotonicity", "pearson", "mae"} <= set(metrics)
        assert 0.0 <= metrics["mse"] < 4.0
    for name in ("wcm", "single_frame"):
        assert (out / "eval" / name / "value_curves.png").stat().st_size > 0
        assert (out / "eval" / name / "kind_summary.png").stat().st_size > 0
        assert (out / "critics" / name / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert len(list((out / "eval" / "wcm" / "videos").glob("*.mp4"))) == 1
    assert "Held-out evaluation" in capsys.readouterr().out
    with pytest.raises(FileExistsError):
        demo(DemoConfig(output_dir=out, quick=True))


def test_demo_refuses_unknown_env_and_critic(tmp_path):
    from lerobot_wcm.demo import DemoConfig, demo

    with pytest.raises(ValueError, match="--env"):
        demo(DemoConfig(output_dir=tmp_path / "a", env="maniskill"))
    with pytest.raises(ValueError, match="Unknown critics"):
        demo(DemoConfig(output_dir=tmp_path / "b", critics=["wcm", "oracle"]))
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
