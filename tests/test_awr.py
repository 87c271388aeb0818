"""AWR: the weights, the `awr` sample-weighting type, and ACT's per-sample loss, through lerobot-train."""

from __future__ import annotations

import json
import math
import re

import pytest
import torch
from conftest import run_lerobot_train

from lerobot_wcm.rl.awr import AWRWeighter, awr_weights, check_per_sample_loss


def test_weights_are_exp_of_advantage_over_beta_clipped_at_w_max():
    adv = torch.tensor([-2.0, 0.0, 1.0, 2.0, 50.0])
    w = awr_weights(adv, beta=2.0, w_max=2.0)
    expected = torch.tensor([math.exp(-1.0), 1.0, math.exp(0.5), 2.0, 2.0])
    assert torch.allclose(w, expected)
    assert torch.isfinite(awr_weights(torch.tensor([1e6]), 1.0, 20.0)).all()  # no overflow before the clip


def test_weighter_standardises_with_the_dataset_statistics():
    weighter = AWRWeighter(mean=1.0, std=2.0, beta=1.0, w_max=20.0)
    w, stats = weighter.compute_batch_weights({"advantage": torch.tensor([[1.0], [3.0], [101.0]])})
    assert torch.allclose(w, torch.tensor([1.0, math.e, 20.0]))
    assert stats["clipped_fraction"] == pytest.approx(1 / 3)
    assert weighter.get_stats()["mean_weight"] == pytest.approx((1 + math.e + 20) / 3)
    with pytest.raises(KeyError, match="label-advantages"):
        weighter.compute_batch_weights({"action": torch.zeros(3, 2)})
    with pytest.raises(ValueError, match="std 0.0"):
        AWRWeighter(mean=0.0, std=0.0, beta=1.0, w_max=20.0)


def _act(policy_type: str):
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_policy_config

    cfg = make_policy_config(
        policy_type, pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64, latent_dim=8,
        n_encoder_layers=1, n_decoder_layers=1, chunk_size=4, n_action_steps=4, device="cpu",
        input_features={"observation.state": PolicyFeature(FeatureType.STATE, (3,)),
                        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, 32, 32))},
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )
    return get_policy_class(policy_type)(cfg)


def _act_batch(pad_from: int | None = None) -> dict:
    g = torch.Generator().manual_seed(0)
    batch = {"observation.state": torch.randn(3, 3, generator=g), "observation.images.top": torch.rand(3, 3, 32, 32, generator=g),
             "action": torch.randn(3, 4, 2, generator=g), "action_is_pad": torch.zeros(3, 4, dtype=torch.bool)}
    if pad_from is not None:
        batch["action_is_pad"][0, pad_from:] = True
    return batch


def test_weighted_act_per_sample_loss_matches_the_stock_loss():
    import lerobot_wcm.rl.weighted.configuration_weighted  # noqa: F401  (registers weighted_act)

    policy, batch = _act("weighted_act"), _act_batch()
    policy.train()
    torch.manual_seed(1)  # ACT's VAE samples its latent: same draw for both calls
    stock, _ = policy.forward(batch)
    torch.manual_seed(1)
    per_sample, info = policy.forward(batch, reduction="none")
    assert per_sample.shape == (3,) and info["l1_loss"] > 0
    assert torch.allclose(per_sample.mean(), stock, atol=1e-6)
    # A padded step counts for nothing: sample 0's loss is the mean over its first two steps only.
    torch.manual_seed(1)
    padded, _ = policy.forward(_act_batch(pad_from=2), reduction="none")
    assert torch.allclose(padded[1:], per_sample[1:], atol=1e-6) and not torch.allclose(padded[0], per_sample[0])
    with pytest.raises(ValueError, match="reduction"):
        policy.forward(batch, reduction="sum")


def test_policies_without_a_per_sample_loss_are_refused_by_name():
    with pytest.raises(ValueError, match="Policy 'act' has no per-sample loss.*weighted_act"):
        check_per_sample_loss(_act("act"))
    import lerobot_wcm.rl.weighted.configuration_weighted  # noqa: F401

    check_per_sample_loss(_act("weighted_act"))


def _train_act(advantages, out, *flags):
    return run_lerobot_train(
        out, 4, "--policy.type=weighted_act", "--dataset.repo_id=local/toy_returns_advantages", f"--dataset.root={advantages}",
        "--policy.pretrained_backbone_weights=null", "--policy.dim_model=32", "--policy.n_heads=2",
        "--policy.dim_feedforward=64", "--policy.n_encoder_layers=1", "--policy.n_decoder_layers=1",
        "--policy.chunk_size=4", "--policy.n_action_steps=4", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--batch_size=4", "--wandb.enable=false", *flags,
    )


def _logged(log: str, name: str) -> list[float]:
    """Every value of a metric in lerobot-train's log lines ("... name:1.234 ...")."""
    return [float(v) for v in re.findall(rf"\b{name}:(\S+)", log)]


def test_awr_trains_weighted_act_through_lerobot_train(advantages, tmp_path):
    log = _train_act(advantages, tmp_path / "awr", "--sample_weighting.type=awr",
                     "--sample_weighting.extra_params={beta: 0.5, w_max: 5.0}")
    assert "Creating sample weighter: awr" in log
    # The weights reached the loss and are not uniform: lerobot-train logs the weighter's batch
    # statistics (sample_weight_*) only on the weighted-loss path, and uniform weights would give
    # mean = max = 1. Each log line averages one step here (log_freq=1).
    means, maxes = _logged(log, "sample_weight_mean_weight"), _logged(log, "sample_weight_max_weight")
    clipped = _logged(log, "sample_weight_clipped_fraction")
    assert len(means) == len(maxes) == len(clipped) == 4
    assert all(0 < m <= w <= 5.0 for m, w in zip(means, maxes, strict=True))  # w = min(exp(Â/β), w_max)
    assert any(m != 1.0 for m in means) and any(w > m for m, w in zip(means, maxes, strict=True))
    assert all(0 <= c <= 1 for c in clipped)
    saved = tmp_path / "awr" / "checkpoints" / "last" / "pretrained_model"
    assert json.loads((saved / "config.json").read_text())["type"] == "weighted_act"
    train_cfg = json.loads((saved / "train_config.json").read_text())["sample_weighting"]
    assert train_cfg["type"] == "awr" and train_cfg["extra_params"] == {"beta": 0.5, "w_max": 5.0}

    from lerobot.policies.factory import get_policy_class

    reloaded = get_policy_class("weighted_act").from_pretrained(saved)
    assert reloaded.name == "weighted_act"


def test_awr_errors_name_the_fix(advantages, labelled_dataset, tmp_path):
    from lerobot.utils.sample_weighting import SampleWeightingConfig, make_sample_weighter


    policy = _act("weighted_act")
    cfg = SampleWeightingConfig(type="awr", extra_params={"temperature": 1.0})
    with pytest.raises(ValueError, match="Unknown AWR parameters.*temperature"):
        make_sample_weighter(cfg, policy, "cpu", str(advantages), "local/toy_returns_advantages")
    with pytest.raises(ValueError, match="has no 'advantage' column.*label-advantages"):
        make_sample_weighter(SampleWeightingConfig(type="awr"), policy, "cpu", str(labelled_dataset), "local/toy_returns")
    with pytest.raises(ValueError, match="Policy 'act' has no per-sample loss"):
        make_sample_weighter(SampleWeightingConfig(type="awr"), _act("act"), "cpu", str(advantages), "x")
    weighter = make_sample_weighter(SampleWeightingConfig(type="awr"), policy, "cpu", str(advantages), "local/toy_returns_advantages")
    assert isinstance(weighter, AWRWeighter) and weighter.std > 0


def test_rwr_weighs_by_the_return_column_with_its_own_statistics(labelled_dataset):
    """`column: return` is reward-weighted regression: no critic, the return's stats, the return's column."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.utils.sample_weighting import SampleWeightingConfig, make_sample_weighter

    cfg = SampleWeightingConfig(type="awr", extra_params={"column": "return", "beta": 2.0})
    weighter = make_sample_weighter(cfg, _act("weighted_act"), "cpu", str(labelled_dataset), "local/toy_returns")
    stats = LeRobotDatasetMetadata("local/toy_returns", root=labelled_dataset).stats["return"]
    mean, std = float(stats["mean"][0]), float(stats["std"][0])
    assert weighter.column == "return" and weighter.mean == pytest.approx(mean) and weighter.std == pytest.approx(std)
    # The advantage column, present or not, is ignored: one return at the mean, one a std above it.
    w, _ = weighter.compute_batch_weights({"return": torch.tensor([[mean], [mean + std]]), "advantage": torch.full((2, 1), 1e3)})
    assert torch.allclose(w, torch.tensor([1.0, math.exp(0.5)]), atol=1e-5)
    with pytest.raises(KeyError, match="'return' column.*label-returns"):
        weighter.compute_batch_weights({"advantage": torch.zeros(2, 1)})
    with pytest.raises(ValueError, match="one of \\['advantage', 'return'\\], not 'value'"):
        make_sample_weighter(SampleWeightingConfig(type="awr", extra_params={"column": "value"}), _act("weighted_act"), "cpu",
                             str(labelled_dataset), "local/toy_returns")  # fmt: skip
