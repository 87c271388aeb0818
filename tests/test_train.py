"""A real `lerobot-train --reward_model.type=wcm` run on a tiny dataset, and its checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch


def _batches(critic, root: Path, n: int = 4, batch_size: int = 32):
    """Fixed, preprocessed training batches (the same windows lerobot-train builds)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("local/toy_returns", root=root, delta_timestamps=resolve_delta_timestamps(critic.config, critic_meta(root)))
    g = torch.Generator().manual_seed(0)
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, shuffle=True, generator=g)
    return [b for _, b in zip(range(n), loader, strict=False)]


def critic_meta(root: Path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/toy_returns", root=root)


def test_checkpoint_has_weights_config_processors_and_return_definition(trained):
    ckpt = trained / "checkpoints" / "last" / "pretrained_model"
    names = {p.name for p in ckpt.iterdir()}
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "train_config.json"} <= names
    assert not any(n.endswith((".pt", ".pth", ".bin", ".pkl")) for n in names)
    config = json.loads((ckpt / "config.json").read_text())
    assert config["type"] == "wcm"
    assert config["return_definition"]["normalization"] == "global"
    assert config["tasks"] == ["reach the blue target", "reach the red target"]


def test_training_beats_the_untrained_critic_and_the_mean_baseline(trained, labelled_dataset):
    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    critic, pre = load_critic(trained)
    torch.manual_seed(0)
    untrained = WCMRewardModel(critic.config).eval()
    batches = [pre(b) for b in _batches(critic, labelled_dataset)]

    def value_mse(model) -> float:
        errs = [(model.compute_reward(b) - b["return"].float()).square() for b in batches]
        return torch.cat(errs).mean().item()

    returns = torch.cat([b["return"].float() for b in batches])
    baseline = (returns - returns.mean()).square().mean().item()  # best constant predictor
    trained_mse, untrained_mse = value_mse(critic), value_mse(untrained)
    assert trained_mse < 0.5 * untrained_mse
    assert trained_mse < baseline, (trained_mse, baseline)
    # The logged training loss fell too.
    losses = [float(tok.split(":")[1]) for tok in (trained / "train.log").read_text().split() if tok.startswith("loss:")]
    assert len(losses) >= 2 and losses[-1] < losses[0]


def test_from_pretrained_round_trip_is_bit_exact(trained, labelled_dataset, tmp_path):
    from lerobot_wcm.critic.loading import load_critic
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    critic, pre = load_critic(trained)
    raw = _batches(critic, labelled_dataset, n=1)[0]
    batch = pre(dict(raw))
    critic.save_pretrained(tmp_path / "copy")
    again = WCMRewardModel.from_pretrained(tmp_path / "copy")
    assert torch.equal(critic.compute_reward(batch), again.compute_reward(batch))
    # The copy carries the processors load_critic attached, so it loads as a whole too.
    again, again_pre = load_critic(tmp_path / "copy")
    assert torch.equal(again_pre(dict(raw))["observation.state"], batch["observation.state"])
    assert torch.equal(critic.compute_reward(batch), again.compute_reward(batch))
    assert again.config.return_definition == critic.config.return_definition
    rd = again.config.return_definition
    assert rd.raw_min and rd.denormalize(1.0, rd.tasks[0]) == pytest.approx(rd.raw_max[rd.tasks[0]])


def test_the_critic_builds_the_processors_lerobot_train_saves(trained, tmp_path):
    # lerobot-train writes (and pushes) its own processors over the critic's: they must be equal,
    # so the checkpoint and the Hub repo agree whichever wrote last.
    from lerobot.configs.train import TrainPipelineConfig
    from lerobot.datasets.factory import make_train_eval_datasets
    from lerobot.rewards import make_reward_model
    from safetensors.torch import load_file

    from lerobot_wcm.critic.loading import resolve_pretrained_dir

    ckpt = Path(resolve_pretrained_dir(trained))
    # The calls lerobot-train makes: its dataset factory (which swaps in ImageNet camera stats)
    # and make_reward_model with that dataset's stats and metadata.
    cfg = TrainPipelineConfig.from_pretrained(ckpt)
    dataset, _ = make_train_eval_datasets(cfg)
    critic = make_reward_model(cfg.reward_model, dataset_stats=dataset.meta.stats, dataset_meta=dataset.meta)
    critic.save_pretrained(tmp_path / "own")
    ours = {p.name for p in (tmp_path / "own").glob("policy_*processor*")}
    assert {"policy_preprocessor.json", "policy_postprocessor.json"} <= ours
    assert ours == {p.name for p in ckpt.glob("policy_*processor*")}
    for name in sorted(ours):
        if name.endswith(".json"):
            assert json.loads((tmp_path / "own" / name).read_text()) == json.loads((ckpt / name).read_text()), name
        else:
            mine, theirs = load_file(tmp_path / "own" / name), load_file(ckpt / name)
            assert mine.keys() == theirs.keys(), name
            assert all(torch.equal(mine[k], theirs[k]) for k in mine), name


def test_mismatched_checkpoint_config_is_refused(trained):
    from lerobot.configs.rewards import RewardModelConfig

    from lerobot_wcm.critic.loading import resolve_pretrained_dir
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    path = resolve_pretrained_dir(trained)
    config = RewardModelConfig.from_pretrained(path)
    config.dim_model = 32
    with pytest.raises(ValueError, match="does not match the critic's config"):
        WCMRewardModel.from_pretrained(path, config=config)
