"""The categorical value head's uncertainty: entropy and quantiles, compute_value_distribution,
and what eval-critic reports and writes with them (issue 12 §3)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from test_model import fit, make_batch, make_critic

from lerobot_wcm.critic.value_head import ValueHead
from lerobot_wcm.evaluation.metrics import VALUE_QUANTILES, EpisodeValues, critic_metrics, uncertainty_metrics

UNCERTAINTY_KEYS = {
    "mean_entropy", "mean_entropy_by_kind", "spearman_entropy_abs_error", "auroc_entropy_worst_quarter",
    "episode_spearman_entropy_abs_error", "coverage_10_90", "mean_width_10_90",
}  # fmt: skip


def _logits(probs) -> torch.Tensor:
    return torch.tensor(probs, dtype=torch.float64).log().float()  # log(0) = -inf: no mass at all


# ---------------------------------------------------------------- ValueHead.entropy / quantiles


def test_entropy_and_quantiles_of_hand_built_distributions():
    head = ValueHead(4, 8, "categorical", bins=5)  # support -1, -0.5, 0, 0.5, 1
    levels = (0.01, 0.1, 0.29, 0.31, 0.5, 0.9, 0.99)
    # All mass on one bin: entropy 0, and that bin for every level.
    one_hot = _logits([0, 0, 0, 1, 0])
    assert head.entropy(one_hot).item() == 0.0
    assert head.quantiles(one_hot, levels).tolist() == [0.5] * len(levels)
    # 0.3 / 0.7 on two neighbours: the step CDF gives the left one up to q = 0.3, the right one above.
    two_hot = _logits([0, 0.3, 0.7, 0, 0])
    assert head.entropy(two_hot).item() == pytest.approx(-(0.3 * math.log(0.3) + 0.7 * math.log(0.7)), rel=1e-6)
    assert head.quantiles(two_hot, levels).tolist() == [-0.5, -0.5, -0.5, 0.0, 0.0, 0.0, 0.0]
    # Uniform: the largest entropy, log(bins); CDF 0.2, 0.4, ..., 1.
    uniform = torch.zeros(5)
    assert head.entropy(uniform).item() == pytest.approx(math.log(5), rel=1e-6)
    assert head.quantiles(uniform, (0.1, 0.5, 0.9)).tolist() == [-1.0, 0.0, 1.0]
    # Leading dimensions are kept.
    logits = torch.randn(2, 3, 5)
    assert head.entropy(logits).shape == (2, 3) and head.quantiles(logits, VALUE_QUANTILES).shape == (2, 3, 3)


def test_quantiles_equal_a_reference_inverse_cdf_and_entropy_is_bounded():
    head = ValueHead(4, 8, "categorical", bins=201)
    logits = torch.randn(64, 201, generator=torch.Generator().manual_seed(0)) * 3
    levels = (0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95)
    got = head.quantiles(logits, levels).numpy()
    cdf = np.cumsum(torch.softmax(logits.double(), -1).numpy(), -1)
    support = np.linspace(-1, 1, 201)
    expected = np.array([[support[np.argmax(row >= q)] for q in levels] for row in cdf])
    np.testing.assert_allclose(got, expected, atol=1e-6)
    assert (np.diff(got, axis=-1) >= 0).all()  # nondecreasing in q
    h = head.entropy(logits)
    p = torch.softmax(logits.double(), -1)
    torch.testing.assert_close(h.double(), -(p * p.log()).sum(-1), rtol=1e-5, atol=1e-6)
    assert ((h >= 0) & (h <= math.log(201) + 1e-5)).all()


def test_entropy_and_quantiles_are_refused_for_an_mse_head_and_bad_levels():
    mse = ValueHead(4, 8, "mse")
    for call in (lambda: mse.entropy(torch.zeros(3, 1)), lambda: mse.quantiles(torch.zeros(3, 1), (0.5,))):
        with pytest.raises(ValueError, match=r"value head is 'mse'.*--reward_model.value_head=categorical"):
            call()
    head = ValueHead(4, 8, "categorical", bins=5)
    for bad in ((0.0, 0.5), (0.5, 1.0), (), (float("nan"),)):
        with pytest.raises(ValueError, match=r"quantile levels must be .* in \(0, 1\)"):
            head.quantiles(torch.zeros(5), bad)


# ---------------------------------------------------------------- compute_value_distribution


def test_compute_value_distribution_gives_compute_reward_s_value_and_its_uncertainty():
    critic = make_critic(value_head="categorical", value_bins=51)
    head = critic.model.value_head
    for t in (critic.config.n_obs_steps, None):  # an inference window, a training chunk
        batch = make_batch(critic, t=t)
        dist = critic.compute_value_distribution(batch)
        assert set(dist) == {"value", "entropy", "quantiles"}
        assert torch.equal(dist["value"], critic.compute_reward(batch))
        # The distribution of the same frame: the head's logits at the window ending at position K-1.
        obs, tasks, valid = critic._prepare(batch)
        logits = head.outputs(critic.model(obs, tasks, valid).h[:, 0])
        torch.testing.assert_close(dist["entropy"], head.entropy(logits))
        torch.testing.assert_close(dist["quantiles"], head.quantiles(logits, (0.1, 0.5, 0.9)))
        assert dist["entropy"].shape == (4,) and dist["quantiles"].shape == (4, 3)
        assert ((dist["entropy"] >= 0) & (dist["entropy"] <= math.log(51) + 1e-5)).all()
    assert critic.compute_value_distribution(batch, quantiles=(0.25, 0.75))["quantiles"].shape == (4, 2)
    with pytest.raises(ValueError, match="compute_value_distribution needs a distribution"):
        make_critic().compute_value_distribution(batch)


# ---------------------------------------------------------------- metrics and plots


def _episodes_with_uncertainty() -> list[EpisodeValues]:
    """Entropy equals the error |V - G| exactly; the 10-90% band is G ± 0.1 for half the episodes."""
    rng = np.random.default_rng(0)
    eps = []
    for i, kind in enumerate(["success", "success", "stall", "random"]):
        g = np.linspace(-0.5, 1.0 if kind == "success" else -0.9, 20)
        v = g + rng.normal(0, 0.2, 20)
        width = 0.1 if i % 2 == 0 else 0.0
        q = np.stack([v - abs(v - g) - width, v, v + abs(v - g) + width], axis=1) if width else np.stack([v, v, v], axis=1)
        eps.append(EpisodeValues(i, v, g, kind == "success", kind, entropy=np.abs(v - g), quantiles=q))
    return eps


def test_uncertainty_metrics_on_a_critic_whose_entropy_is_its_error():
    eps = _episodes_with_uncertainty()
    u = critic_metrics(eps)["uncertainty"]
    assert set(u) == UNCERTAINTY_KEYS and u == uncertainty_metrics(eps)
    assert u["spearman_entropy_abs_error"] == pytest.approx(1.0)
    assert u["episode_spearman_entropy_abs_error"] == pytest.approx(1.0)
    assert u["auroc_entropy_worst_quarter"] == 1.0
    assert u["mean_entropy"] == pytest.approx(np.mean(np.concatenate([e.entropy for e in eps])))
    assert set(u["mean_entropy_by_kind"]) == {"success", "stall", "random"}
    assert u["mean_entropy_by_kind"]["stall"] == pytest.approx(eps[2].entropy.mean())
    # Episodes 0 and 2 cover their return (band V ± (|V - G| + 0.1)); 1 and 3 (zero width) almost never.
    covered = [np.mean((e.quantiles[:, 0] <= e.returns) & (e.returns <= e.quantiles[:, 2])) for e in eps]
    assert covered[0] == covered[2] == 1.0 and covered[1] == covered[3] == 0.0
    assert u["coverage_10_90"] == pytest.approx(0.5)
    assert u["mean_width_10_90"] == pytest.approx(np.mean([np.mean(e.quantiles[:, 2] - e.quantiles[:, 0]) for e in eps]))
    # An mse critic's episodes (no entropy) add no key; a mix of the two is refused.
    plain = [EpisodeValues(e.episode_index, e.values, e.returns, e.success, e.kind) for e in eps]
    assert "uncertainty" not in critic_metrics(plain)
    with pytest.raises(ValueError, match=r"episodes \[0\] have no entropy"):
        critic_metrics([plain[0], *eps[1:]])
    with pytest.raises(ValueError, match="quantiles"):
        EpisodeValues(0, np.zeros(5), np.zeros(5), True, entropy=np.zeros(5), quantiles=np.zeros((5, 2)))
    with pytest.raises(ValueError, match="entropy"):
        EpisodeValues(0, np.zeros(5), np.zeros(5), True, entropy=np.zeros(4))


def test_value_curves_draw_the_10_90_band_only_for_categorical_critics(tmp_path, monkeypatch):
    from matplotlib.axes import Axes

    from lerobot_wcm.evaluation import plots

    bands, fill_between = [], Axes.fill_between
    monkeypatch.setattr(Axes, "fill_between", lambda self, x, lo, hi, **k: bands.append((lo, hi)) or fill_between(self, x, lo, hi, **k))
    eps = _episodes_with_uncertainty()
    plots.plot_value_curves(eps, tmp_path / "a.png")
    assert len(bands) == len(eps)
    np.testing.assert_array_equal(bands[2][0], eps[2].quantiles[:, 0])
    np.testing.assert_array_equal(bands[2][1], eps[2].quantiles[:, 2])
    bands.clear()
    plots.plot_value_curves([EpisodeValues(e.episode_index, e.values, e.returns, e.success, e.kind) for e in eps], tmp_path / "b.png")
    assert bands == [] and (tmp_path / "b.png").stat().st_size > 0


# ---------------------------------------------------------------- eval-critic


def save_small_critic(out, labelled_dataset, labelled_meta, value_head: str, steps: int = 30):
    """A small critic for the labelled toy dataset, fitted in-process for `steps` steps on its
    frames' K-windows, saved with its processors as lerobot-train saves one (a real lerobot-train
    run takes minutes on 2 busy cores)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel, fill_config_from_dataset
    from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

    torch.manual_seed(0)
    config = WCMConfig(
        text_encoder=None, device="cpu", value_head=value_head, value_bins=51, lambda_pred=0.0, dim_model=32,
        n_heads=2, cnn_channels=(8, 16), dim_feedforward=64, value_hidden_dim=32, sigreg_num_directions=64,
    )  # fmt: skip
    fill_config_from_dataset(config, labelled_meta)
    critic = WCMRewardModel(config)
    critic.preprocessor, critic.postprocessor = make_wcm_pre_post_processors(config, dataset_stats=labelled_meta.stats)
    k = config.n_obs_steps
    history = {key: [i / 10 for i in range(1 - k, 1)] for key in config.observation_keys}
    data = LeRobotDataset("x", root=labelled_dataset, delta_timestamps=history)
    rows = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))[:48].tolist()
    batch = critic.preprocessor(torch.utils.data.default_collate([data[i] for i in rows]))
    batch.pop("action")  # the current frame's only; lambda_pred=0 needs none
    fit(critic, batch, torch.optim.Adam(critic.parameters(), lr=3e-3), steps=steps)
    critic.save_pretrained(out)
    return out


@pytest.fixture(scope="module")
def categorical(labelled_dataset, labelled_meta, tmp_path_factory):
    return save_small_critic(tmp_path_factory.mktemp("critic") / "categorical", labelled_dataset, labelled_meta, "categorical")


def test_eval_critic_reports_a_categorical_critic_s_uncertainty(categorical, labelled_dataset, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.eval_critic import main

    out = tmp_path / "eval"
    episodes = [0, 3, 6, 9, 12, 15]
    main([f"--critic={categorical}", "--dataset.repo_id=x", f"--dataset.root={labelled_dataset}", f"--episodes={episodes}".replace(" ", ""), f"--output_dir={out}"])
    assert sorted(p.name for p in out.iterdir()) == ["kind_summary.png", "summary.json", "value_curves.png", "value_distribution.json"]
    u = json.loads((out / "summary.json").read_text())["uncertainty"]
    assert set(u) == UNCERTAINTY_KEYS
    assert 0.0 <= u["mean_entropy"] <= math.log(51)
    assert all(0.0 <= h <= math.log(51) for h in u["mean_entropy_by_kind"].values()) and u["mean_entropy_by_kind"]
    assert 0.0 <= u["coverage_10_90"] <= 1.0 and 0.0 <= u["mean_width_10_90"] <= 2.0
    for key in ("spearman_entropy_abs_error", "episode_spearman_entropy_abs_error"):
        assert u[key] is None or -1.0 <= u[key] <= 1.0
    assert u["auroc_entropy_worst_quarter"] is None or 0.0 <= u["auroc_entropy_worst_quarter"] <= 1.0

    record = json.loads((out / "value_distribution.json").read_text())
    assert record["value_bins"] == 51 and record["quantile_levels"] == [0.1, 0.5, 0.9]
    assert record["entropy_max"] == pytest.approx(math.log(51))
    assert [e["episode_index"] for e in record["episodes"]] == episodes
    support, inside = np.linspace(-1, 1, 51), []
    for e in record["episodes"]:
        v, h, q10, q50, q90 = (np.array(e[k]) for k in ("value", "entropy", "q10", "q50", "q90"))
        assert len(v) == len(h) == len(q10) == len(q50) == len(q90) == len(e["return"])
        assert ((h >= 0) & (h <= math.log(51) + 1e-5)).all()
        assert ((q10 <= q50) & (q50 <= q90)).all() and (np.abs(v) <= 1).all()
        assert np.abs(q10[:, None] - support).min(1).max() < 1e-6  # quantiles are support values
        inside.append((q10 - 1e-6 <= v) & (v <= q90 + 1e-6))
    # The mean V of a (near-unimodal) distribution lies in its 10-90% band on nearly every frame.
    assert np.concatenate(inside).mean() >= 0.9

    # The per-frame entropy and quantiles are those of each frame's own K-window (compute_value_distribution).
    critic, pre = load_critic(categorical)
    k = critic.config.n_obs_steps
    history = {key: [i / 10 for i in range(1 - k, 1)] for key in critic.config.observation_keys}
    reference = LeRobotDataset("x", root=labelled_dataset, episodes=episodes[:2], delta_timestamps=history)
    items = [reference[i] for i in range(len(reference))]
    dist = critic.compute_value_distribution(pre(torch.utils.data.default_collate(items)))
    n = len(items)
    got = {name: np.concatenate([e[name] for e in record["episodes"][:2]]) for name in ("value", "entropy", "q10", "q90")}
    assert len(got["value"]) == n
    np.testing.assert_allclose(got["value"], dist["value"].numpy(), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(got["entropy"], dist["entropy"].numpy(), rtol=1e-4, atol=1e-5)
    for col, name in ((0, "q10"), (2, "q90")):
        # A CDF within rounding of a level may pick the neighbouring bin: at most one bin apart, rarely.
        diff = np.abs(got[name] - dist["quantiles"][:, col].numpy())
        assert diff.max() <= 2 / 50 + 1e-6 and (diff > 1e-6).mean() <= 0.05


def test_eval_critic_on_an_mse_critic_writes_no_uncertainty(labelled_dataset, labelled_meta, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.evaluation.eval_critic import main
    from lerobot_wcm.evaluation.values import episode_values

    mse = save_small_critic(tmp_path / "mse", labelled_dataset, labelled_meta, "mse", steps=0)
    critic, pre = load_critic(mse)
    eps = episode_values(critic, pre, LeRobotDataset("x", root=labelled_dataset, episodes=[0, 1]))
    assert all(e.entropy is None and e.quantiles is None for e in eps)
    out = tmp_path / "eval"
    main([f"--critic={mse}", "--dataset.repo_id=x", f"--dataset.root={labelled_dataset}", "--episodes=[0,1]", f"--output_dir={out}"])
    assert sorted(p.name for p in out.iterdir()) == ["kind_summary.png", "summary.json", "value_curves.png"]
    summary = json.loads((out / "summary.json").read_text())
    assert "uncertainty" not in summary and "mse" in summary
