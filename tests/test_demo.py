"""The README's main job, end to end at a tiny size (slow: CI runs it too), and its stall statistic."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_wcm.evaluation.metrics import EpisodeValues, bootstrap_mean_ci, stall_gap, stall_pair_win_rates


def _assert_same(a, b, path="summary"):
    """Equal JSON trees, floats to rel 1e-6."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _assert_same(a[k], b[k], f"{path}.{k}")
    elif a is None or b is None:
        assert a is b, path
    else:
        assert math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9), (path, a, b)


def _pair_set(stall_offsets: list[float], n: int = 10, freeze: int = 4) -> list[EpisodeValues]:
    """One success (reset id r) and its stall per offset: equal values up to `freeze`, then the
    stall's value is the success's plus the offset (negative: the stall is ranked lower)."""
    eps = []
    for r, off in enumerate(stall_offsets):
        v = np.linspace(-1, 1, n)
        stall = np.r_[v[:freeze], v[freeze:] + off, np.full(5, v[-1] + off)]  # the stall runs longer
        eps.append(EpisodeValues(2 * r, v, v, True, "success"))
        eps.append(EpisodeValues(2 * r + 1, stall, np.zeros(len(stall)), False, "stall"))
    return eps


def test_stall_pair_win_rates_counts_matched_steps_and_ties():
    eps = _pair_set([-0.1, 0.1, 0.0])
    eps.append(EpisodeValues(6, np.zeros(8), np.zeros(8), False, "random"))  # not part of any pair
    eps.append(EpisodeValues(7, np.zeros(8), np.zeros(8), False, "stall"))  # no success with its reset id
    reset_ids = {0: 0, 1: 0, 2: 1, 3: 1, 4: 2, 5: 2, 6: 3, 7: 4}
    # 10 matched steps (the success's length): 4 ties before the freeze, then 6 wins / 6 losses / 6 ties.
    assert stall_pair_win_rates(eps, reset_ids) == {0: pytest.approx(0.8), 1: pytest.approx(0.2), 2: 0.5}
    # An intended success that failed in the env pairs with nothing.
    eps[0].success = False
    assert set(stall_pair_win_rates(eps, reset_ids)) == {1, 2}


def test_stall_gap_is_paired_with_a_bootstrap_ci():
    offsets = [-0.1, -0.1, -0.1, 0.1, 0.0, -0.1]
    reset_ids = {i: i // 2 for i in range(2 * len(offsets))}
    a = _pair_set(offsets)  # ranks 4 of 6 stalls below their success
    b = _pair_set([0.0] * len(offsets))  # no discrimination: 0.5 everywhere
    gap = stall_gap(a, b, reset_ids, n_boot=2000)
    per_pair = np.array([0.8, 0.8, 0.8, 0.2, 0.5, 0.8]) - 0.5
    assert gap["n_pairs"] == 6 and gap["gap"] == pytest.approx(per_pair.mean())
    assert gap["win_rate_a"] == pytest.approx(0.65) and gap["win_rate_b"] == 0.5
    assert gap["ci_low"] < gap["gap"] < gap["ci_high"]
    assert per_pair.min() <= gap["ci_low"] and gap["ci_high"] <= per_pair.max()
    assert (gap["ci_low"], gap["ci_high"]) == bootstrap_mean_ci(per_pair, n_boot=2000)[1:]
    # Swapping the critics flips the sign; the same critic gives exactly 0 with a zero-width CI.
    assert stall_gap(b, a, reset_ids, n_boot=2000)["gap"] == pytest.approx(-gap["gap"])
    same = stall_gap(a, a, reset_ids, n_boot=2000)
    assert same["gap"] == same["ci_low"] == same["ci_high"] == 0.0
    # Fewer than two pairs: no CI.
    one = stall_gap(a[:2], b[:2], reset_ids)
    assert one["n_pairs"] == 1 and math.isnan(one["ci_low"]) and math.isnan(one["ci_high"])


def test_bootstrap_ci_covers_the_mean_at_its_width():
    x = np.random.default_rng(0).normal(1.0, 1.0, size=400)
    mean, lo, hi = bootstrap_mean_ci(x)
    # Close to the normal-theory interval mean ± 1.96 s / sqrt(n).
    half = 1.96 * x.std(ddof=1) / math.sqrt(len(x))
    assert mean == pytest.approx(x.mean())
    assert lo == pytest.approx(mean - half, abs=0.02) and hi == pytest.approx(mean + half, abs=0.02)


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path, capsys, monkeypatch):
    import lerobot_wcm.demo as demo_module
    from lerobot_wcm.data.dataset_io import STAGING_INFIX
    from lerobot_wcm.demo import TABLE_KEYS, DemoConfig, demo
    from lerobot_wcm.evaluation.metrics import critic_metrics, to_jsonable
    from lerobot_wcm.experiment import critic_values

    out = tmp_path / "demo"
    tiny = dict(output_dir=out, quick=True, episodes_per_kind=2, steps=20)

    # A crash mid-run leaves neither the output nor the staging folder behind, so a rerun works.
    def crash(cfg, raw):
        raw.mkdir(parents=True)
        (raw / "partial").write_text("half-written")
        raise RuntimeError("simulated crash")

    with monkeypatch.context() as m:
        m.setattr(demo_module, "make_data", crash)
        with pytest.raises(RuntimeError, match="simulated crash"):
            demo(DemoConfig(**tiny))
    assert list(tmp_path.iterdir()) == []

    results = demo(DemoConfig(**tiny))
    assert [p.name for p in tmp_path.iterdir()] == ["demo"]  # the staging folder is gone
    generation = json.loads((out / "data" / "raw" / "meta" / "wcm_generation.json").read_text())
    assert generation["generator"] == "metaworld" and generation["config"]["tasks"] == ["drawer-open-v3"]
    assert generation["config"]["max_steps"] == 40 and generation["config"]["image_size"] == 32
    # Recorded paths point at the final run, not at the staging folder.
    train_config = out / "critics" / "wcm" / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
    assert str(out) in train_config.read_text()
    assert not [p for p in out.rglob("*.json") if STAGING_INFIX in p.read_text()]

    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"wcm", "single_frame"} == set(results)
    split = json.loads((out / "split.json").read_text())
    assert split["val"] and not set(split["val"]) & set(split["train"])
    reset_ids = {int(e): r for e, r in split["reset_ids"].items()}
    values = {}
    for name, metrics in summary.items():
        assert set(TABLE_KEYS) | {"auroc_by_kind", "monotonicity", "pearson", "mae"} <= set(metrics)
        # The printed summary is the metrics of this critic's values on the held-out episodes.
        values[name], gamma = critic_values(out / "critics" / name, out / "data" / "labelled", "local/wcm_demo_returns", split["val"])
        assert sorted(e.episode_index for e in values[name]) == split["val"]
        _assert_same(metrics, to_jsonable(critic_metrics(values[name], gamma=gamma)))
    gap = json.loads((out / "stall_gap.json").read_text())
    _assert_same({k: gap[k] for k in ("gap", "n_pairs", "win_rate_a", "win_rate_b", "per_pair")},
                 to_jsonable({k: v for k, v in stall_gap(values["wcm"], values["single_frame"], reset_ids).items()
                              if k in ("gap", "n_pairs", "win_rate_a", "win_rate_b", "per_pair")}))
    for name in ("wcm", "single_frame"):
        assert (out / "eval" / name / "value_curves.png").stat().st_size > 0
        assert (out / "eval" / name / "kind_summary.png").stat().st_size > 0
        assert (out / "critics" / name / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
    assert len(list((out / "eval" / "wcm" / "videos").glob("*.mp4"))) == 1
    printed = capsys.readouterr().out
    assert "Held-out evaluation" in printed and "Stall" in printed
    with pytest.raises(FileExistsError):
        demo(DemoConfig(output_dir=out, quick=True))


def test_demo_refuses_unknown_env_and_critic(tmp_path):
    from lerobot_wcm.demo import DemoConfig, demo

    with pytest.raises(ValueError, match="--env"):
        demo(DemoConfig(output_dir=tmp_path / "a", env="maniskill"))
    with pytest.raises(ValueError, match="Unknown critics"):
        demo(DemoConfig(output_dir=tmp_path / "b", critics=["wcm", "oracle"]))
    with pytest.raises(ValueError, match="--val_fraction"):
        demo(DemoConfig(output_dir=tmp_path / "c", val_fraction=1.0))
    assert list(tmp_path.iterdir()) == []
