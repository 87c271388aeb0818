"""Tests for the critic-evaluation metrics and plots."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from lerobot_wcm.evaluation.metrics import (
    EpisodeValues,
    auroc,
    critic_metrics,
    matched_step_auroc,
    pearson,
    rankdata,
    spearman,
    to_jsonable,
)

AUROC_KEYS = ("auroc_25", "auroc_50", "auroc_75", "auroc_last")


def _rising(T: int, end: float, start: float = -1.0) -> np.ndarray:
    return np.linspace(start, end, T)


def _perfect_set() -> list[EpisodeValues]:
    """Successes rise to +1; failures of three kinds stay low. values == returns."""
    rng = np.random.default_rng(0)
    eps = []
    idx = 0
    for _ in range(6):
        g = _rising(int(rng.integers(18, 24)), 1.0, start=-0.2)
        eps.append(EpisodeValues(idx, g.copy(), g, True, "success"))
        idx += 1
    for kind in ("near_success", "random", "stall"):
        for _ in range(4):
            g = _rising(int(rng.integers(25, 35)), -0.8, start=-0.5)
            eps.append(EpisodeValues(idx, g.copy(), g, False, kind))
            idx += 1
    return eps


# ---------------------------------------------------------------- helpers


def test_rankdata_averages_ties():
    np.testing.assert_allclose(rankdata([10, 20, 20, 5]), [2, 3.5, 3.5, 1])


def test_auroc_basic_and_ties():
    assert auroc([0.9, 0.8, 0.1, 0.2], [1, 1, 0, 0]) == 1.0
    assert auroc([0.1, 0.2, 0.9, 0.8], [1, 1, 0, 0]) == 0.0
    # All tied -> 0.5; one tied pair out of four pairs -> (3 + 0.5) / 4.
    assert auroc([0.5, 0.5, 0.5, 0.5], [1, 1, 0, 0]) == 0.5
    assert auroc([0.9, 0.5, 0.5, 0.1], [1, 1, 0, 0]) == pytest.approx(3.5 / 4)
    assert math.isnan(auroc([0.1, 0.2], [1, 1]))


def test_correlations():
    x = np.arange(10.0)
    assert pearson(x, 2 * x + 1) == pytest.approx(1.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -np.exp(x)) == pytest.approx(-1.0)
    assert math.isnan(pearson(x, np.ones(10)))


# ---------------------------------------------------------------- critic_metrics


def test_perfect_critic():
    m = critic_metrics(_perfect_set())
    assert set(m) == {
        "mse", "mae", "pearson", "spearman", "per_episode", *AUROC_KEYS,
        "auroc_by_kind", "monotonicity", "td_error",
    }  # fmt: skip
    for key in AUROC_KEYS:
        assert m[key] == 1.0, key
    assert m["mse"] == 0.0 and m["mae"] == 0.0
    assert m["pearson"] == pytest.approx(1.0) and m["spearman"] == pytest.approx(1.0)
    assert m["per_episode"]["pearson"] == pytest.approx(1.0)
    assert m["per_episode"]["spearman"] == pytest.approx(1.0)
    assert m["monotonicity"]["frac_nondecreasing"] == 1.0
    assert m["monotonicity"]["spearman_time"] == pytest.approx(1.0)
    assert m["td_error"] == pytest.approx(0.0, abs=1e-12)
    assert m["auroc_by_kind"] == {"near_success": 1.0, "random": 1.0, "stall": 1.0}


def test_td_error_zero_with_discount_and_nonzero_with_offset():
    eps = _perfect_set()
    assert critic_metrics(eps, gamma=0.9)["td_error"] == pytest.approx(0.0, abs=1e-12)
    # A constant offset c gives |c - gamma c| = c (1 - gamma) on every transition.
    shifted = [EpisodeValues(e.episode_index, e.returns + 0.1, e.returns, e.success, e.kind) for e in eps]
    assert critic_metrics(shifted, gamma=0.9)["td_error"] == pytest.approx(0.01)
    assert critic_metrics(shifted, gamma=1.0)["td_error"] == pytest.approx(0.0, abs=1e-12)


def test_constant_critic_is_chance():
    eps = [
        EpisodeValues(e.episode_index, np.zeros(len(e)), e.returns, e.success, e.kind) for e in _perfect_set()
    ]
    m = critic_metrics(eps)
    for key in AUROC_KEYS:
        assert m[key] == 0.5, key
    assert all(v == 0.5 for v in m["auroc_by_kind"].values())
    # Constant arrays have no correlation: per-episode means skip them, pooled gives NaN.
    assert math.isnan(m["pearson"]) and math.isnan(m["per_episode"]["spearman"])


def test_matched_step_ignores_ended_episodes():
    succ = [EpisodeValues(i, np.full(10, 0.5), np.zeros(10), True) for i in range(3)]
    long_fail = EpisodeValues(3, np.zeros(20), np.zeros(20), False)
    # Ended before step 5 with a high value: counting it (e.g. by its last value) would give 0.5.
    short_fail = EpisodeValues(4, np.full(4, 0.9), np.zeros(4), False)
    eps = [*succ, long_fail, short_fail]
    assert matched_step_auroc(eps, 5) == 1.0
    assert critic_metrics(eps)["auroc_50"] == 1.0  # step round(0.5 * 10) = 5
    assert math.isnan(matched_step_auroc([*succ, short_fail], 5))  # no failure running at step 5
    assert math.isnan(matched_step_auroc(eps, 10))  # every success has ended


def test_absolute_step_avoids_length_confound():
    """Short successes vs long failures: per-fraction comparison inverts, matched-step does not."""
    rng = np.random.default_rng(1)
    eps = []
    for i in range(8):  # success: 10 steps, V rises fast (0.1 per step)
        v = 0.1 * np.arange(10) + rng.normal(0, 0.005, 10)
        eps.append(EpisodeValues(i, v, v.copy(), True, "success"))
    for i in range(8, 16):  # failure: 40 steps, V rises slowly (0.04 per step) and saturates
        v = np.minimum(0.04 * np.arange(40), 0.95) + rng.normal(0, 0.005, 40)
        eps.append(EpisodeValues(i, v, v.copy(), False, "stall"))

    labels = np.array([e.success for e in eps])
    for q in (0.25, 0.5, 0.75):
        per_fraction = auroc([e.values[round(q * (len(e) - 1))] for e in eps], labels)
        assert per_fraction == 0.0, q  # the confounded comparison says "failures look better"
    m = critic_metrics(eps)
    for key in ("auroc_25", "auroc_50", "auroc_75"):
        assert m[key] == 1.0, key
    assert m["auroc_by_kind"] == {"stall": 1.0}
    assert m["auroc_last"] == 0.0  # last frames: failures saturate at 0.95 > successes' 0.9


def test_auroc_by_kind_one_entry_per_failure_kind():
    eps = _perfect_set()
    # Drop "random" failures; add an unknown-kind failure, which has no kind entry.
    eps = [e for e in eps if e.kind != "random"]
    eps.append(EpisodeValues(99, np.full(30, -0.6), np.full(30, -0.6), False, None))
    by_kind = critic_metrics(eps)["auroc_by_kind"]
    assert set(by_kind) == {"near_success", "stall"}


def test_missing_class_is_nan_and_json_safe():
    eps = [EpisodeValues(i, _rising(10, 1.0), _rising(10, 1.0), True, "success") for i in range(3)]
    m = critic_metrics(eps)
    assert all(math.isnan(m[k]) for k in AUROC_KEYS)
    assert m["auroc_by_kind"] == {}
    text = json.dumps(to_jsonable(m), allow_nan=False)
    back = json.loads(text)
    assert back["auroc_50"] is None and back["mse"] == 0.0
    assert to_jsonable({"a": np.float32(1.5), "b": np.arange(2), "c": np.bool_(True)}) == {
        "a": 1.5,
        "b": [0, 1],
        "c": True,
    }


# ---------------------------------------------------------------- plots


def test_plots_write_files(tmp_path):
    from lerobot_wcm.evaluation.plots import plot_kind_summary, plot_value_curves

    eps = _perfect_set()
    p1 = plot_value_curves(eps, tmp_path / "a" / "curves.png", max_episodes=5)
    p2 = plot_kind_summary(eps, tmp_path / "b" / "kinds.png")
    unknown = [EpisodeValues(e.episode_index, e.values, e.returns, e.success, None) for e in eps]
    p3 = plot_kind_summary(unknown, tmp_path / "kinds_unknown.png")
    for p in (p1, p2, p3):
        assert p.exists() and p.stat().st_size > 1000


def test_value_video_roundtrip(tmp_path):
    import av

    from lerobot_wcm.evaluation.plots import write_value_video

    T = 25
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 255, size=(T, 64, 64, 3), dtype=np.uint8)
    g = _rising(T, 1.0)
    path = write_value_video(frames, g + 0.05, g, tmp_path / "v" / "ep.mp4", fps=10, title="ep 0")
    assert path.exists() and path.stat().st_size > 0
    with av.open(str(path)) as container:
        decoded = list(container.decode(video=0))
    assert len(decoded) == T
    assert decoded[0].width == 256  # 64 px upscaled x4
    assert decoded[0].height > 256  # camera frame plus the value plot underneath


def test_an_unknown_episode_kind_code_is_named():
    from lerobot_wcm.constants import ALL_EPISODE_KINDS
    from lerobot_wcm.evaluation.values import episode_kind_name

    assert [episode_kind_name(i, 0) for i in range(len(ALL_EPISODE_KINDS))] == list(ALL_EPISODE_KINDS)
    with pytest.raises(ValueError, match="Episode 7 has episode_kind=9.*Fix the column"):
        episode_kind_name(9, 7)
    with pytest.raises(ValueError, match="episode_kind=-1"):
        episode_kind_name(-1, 7)
