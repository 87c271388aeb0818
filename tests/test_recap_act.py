"""recap_act (ACT with a learned RECAP indicator token) and the filtered-BC episode selection."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_lerobot_train
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from lerobot_wcm.rl.recap.configuration_recap_act import RecapACTConfig
from lerobot_wcm.rl.recap.modeling_recap_act import (
    NEGATIVE,
    POSITIVE,
    UNCONDITIONAL,
    RecapACTPolicy,
    training_states,
)
from lerobot_wcm.rl.weighted.modeling_weighted import WeightedACTPolicy

CAMERA = "observation.images.top"
TINY = {
    "pretrained_backbone_weights": None, "dim_model": 32, "n_heads": 2, "dim_feedforward": 64,
    "latent_dim": 8, "n_encoder_layers": 1, "n_decoder_layers": 1, "n_vae_encoder_layers": 1,
    "chunk_size": 4, "n_action_steps": 4, "device": "cpu",
}  # fmt: skip


def tiny_config(image: bool = False, **fields) -> RecapACTConfig:
    """State + environment state (no camera, fast), or state + a 32 px camera."""
    second = (CAMERA, PolicyFeature(FeatureType.VISUAL, (3, 32, 32))) if image else (
        OBS_ENV_STATE, PolicyFeature(FeatureType.ENV, (3,)))  # fmt: skip
    features = {OBS_STATE: PolicyFeature(FeatureType.STATE, (2,)), second[0]: second[1]}
    return RecapACTConfig(
        **{**TINY, **fields}, input_features=features,
        output_features={ACTION: PolicyFeature(FeatureType.ACTION, (2,))},
    )  # fmt: skip


def tiny_policy(seed: int = 0, image: bool = False, **fields) -> RecapACTPolicy:
    torch.manual_seed(seed)
    return RecapACTPolicy(tiny_config(image, **fields))


def batch(n: int, seed: int = 0, image: bool = False, positive: list[bool] | None = None) -> dict:
    g = torch.Generator().manual_seed(seed)
    out = {OBS_STATE: torch.randn(n, 2, generator=g), ACTION: torch.randn(n, 4, 2, generator=g),
           "action_is_pad": torch.zeros(n, 4, dtype=torch.bool)}  # fmt: skip
    if image:
        out[CAMERA] = torch.rand(n, 3, 32, 32, generator=g)
    else:
        out[OBS_ENV_STATE] = torch.randn(n, 3, generator=g)
    if positive is not None:
        out["advantage_positive"] = torch.tensor(positive).reshape(n, 1)  # as the dataloader gives it
    return out


def chunk(policy: RecapACTPolicy, b: dict, state: int) -> torch.Tensor:
    policy.eval()
    with torch.no_grad():
        return policy.conditioned_chunk(policy._model_inputs(b), torch.full((len(b[OBS_STATE]),), state))


# --- Configuration ---------------------------------------------------------------------------


def test_config_is_registered_and_refuses_pi_only_and_bad_fields(tmp_path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    assert PreTrainedConfig.get_choice_class("recap_act") is RecapACTConfig
    assert get_policy_class("recap_act") is RecapACTPolicy
    with pytest.raises(ValueError, match="base_model must be unset"):
        tiny_config(base_model="lerobot/pi05_base")
    with pytest.raises(ValueError, match="tokenizer_name must be unset"):
        tiny_config(tokenizer_name="google/paligemma-3b-pt-224")
    for fields, message in [({"indicator_dropout": 1.0}, "indicator_dropout must be in"),
                            ({"cfg_beta": 2.0, "indicator_dropout": 0.0}, "set indicator_dropout > 0"),
                            ({"advantage_key": "mine"}, "would be dropped")]:  # fmt: skip
        with pytest.raises(ValueError, match=message):  # RecapFields' own checks
            tiny_config(**fields)


# --- The indicator ---------------------------------------------------------------------------


def test_indicator_conditions_the_chunk_at_init():
    policy, b = tiny_policy(), batch(3)
    chunks = [chunk(policy, b, s) for s in (NEGATIVE, POSITIVE, UNCONDITIONAL)]
    for i in range(3):
        for j in range(i):
            assert not torch.allclose(chunks[i], chunks[j], atol=1e-4)
    # Sampling is conditioned on positive, whatever labels a dataset batch carries.
    labelled = batch(3, positive=[False] * 3)
    torch.testing.assert_close(policy.predict_action_chunk(labelled), chunks[1], rtol=0, atol=0)


def test_indicator_is_learned_when_it_predicts_the_action():
    """Same observations, action +1 where the indicator is positive and -1 where negative: after a
    short training the positive and negative chunks follow the indicator."""
    policy = tiny_policy(use_vae=False, indicator_dropout=0.0, dropout=0.0)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(1)
    policy.train()
    for _ in range(150):
        b = batch(32, seed=int(torch.randint(0, 10**6, (1,), generator=g)))
        positive = torch.rand(32, generator=g) < 0.5
        b[ACTION] = torch.where(positive, 1.0, -1.0)[:, None, None].expand(32, 4, 2).clone()
        b["advantage_positive"] = positive[:, None]
        loss, _ = policy.forward(b)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    test = batch(8, seed=123)
    assert (chunk(policy, test, POSITIVE) - 1).abs().max() < 0.3
    assert (chunk(policy, test, NEGATIVE) + 1).abs().max() < 0.3


def test_dropout_is_bernoulli_and_comes_from_torchs_rng():
    n, p = 20000, 0.3
    labels = torch.arange(n) % 3 == 0
    torch.manual_seed(5)
    states = training_states(labels[:, None], p)
    dropped = states == UNCONDITIONAL
    # Bernoulli(p), independent of the label: 4.5 standard errors at most.
    for rows in (labels, ~labels, torch.ones(n, dtype=torch.bool)):
        assert abs(dropped[rows].float().mean().item() - p) < 4.5 * (p * (1 - p) / rows.sum().item()) ** 0.5
    kept = ~dropped
    assert torch.equal(states[kept], torch.where(labels[kept], POSITIVE, NEGATIVE))
    torch.manual_seed(5)
    assert torch.equal(training_states(labels, p), states)  # the same seed gives the same draws
    assert torch.equal(training_states(labels, 0.0), torch.where(labels, POSITIVE, NEGATIVE))

    # The loss trains on exactly these states: forward equals the indicator-conditioned stock loss.
    policy = tiny_policy(indicator_dropout=0.5).eval()
    b = batch(16, positive=[i % 2 == 0 for i in range(16)])
    torch.manual_seed(9)
    ours, _ = policy.forward(b, reduction="none")
    torch.manual_seed(9)
    drawn = training_states(b["advantage_positive"], 0.5)
    assert len(set(drawn.tolist())) == 3  # seed 9 gives every state
    with policy.indicator.conditioned(drawn):
        stock, _ = WeightedACTPolicy.forward(policy, b, reduction="none")
    torch.testing.assert_close(ours, stock, rtol=0, atol=0)


def test_missing_advantage_column_and_direct_model_calls_are_refused():
    policy = tiny_policy()
    with pytest.raises(KeyError, match="lerobot-wcm label-advantages"):
        policy.forward(batch(2))
    with pytest.raises(ValueError, match="3 'advantage_positive' values for a batch of 2"):
        policy.forward({**batch(2), "advantage_positive": torch.tensor([True, False, True])})
    with pytest.raises(RuntimeError, match="without an advantage indicator"):
        policy.model(batch(2))


# --- Guidance, per-sample loss ---------------------------------------------------------------


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.5])
def test_cfg_equals_the_two_passes_combined(beta):
    policy = tiny_policy(image=True, cfg_beta=beta)
    b = batch(3, image=True)
    a_pos, a_uncond = chunk(policy, b, POSITIVE), chunk(policy, b, UNCONDITIONAL)
    guided = policy.predict_action_chunk(b)  # one pass over the doubled batch
    torch.testing.assert_close(guided, a_uncond + beta * (a_pos - a_uncond), rtol=0, atol=1e-5)
    assert guided.shape == (3, 4, 2)
    policy.reset()
    torch.testing.assert_close(policy.select_action(b), guided[:, 0], rtol=0, atol=0)


def test_per_sample_loss_and_its_mean():
    policy = tiny_policy().train()  # with the VAE: the KL term is per sample too
    b = batch(5, positive=[True, False, True, True, False])
    torch.manual_seed(1)  # the same dropout draws and VAE latent for both calls
    per_sample, info = policy.forward(b, reduction="none")
    torch.manual_seed(1)
    mean, _ = policy.forward(b)
    assert per_sample.shape == (5,) and per_sample.requires_grad and "kld_loss" in info
    # Relative: the two reductions sum in another order, and at a loss of ~25 one float32 ulp is ~2e-6.
    torch.testing.assert_close(per_sample.mean(), mean, rtol=1e-6, atol=0)
    with pytest.raises(ValueError, match="reduction"):
        policy.forward(b, reduction="sum")


def test_save_load_round_trip(tmp_path):
    from lerobot.policies.factory import get_policy_class
    from safetensors.torch import load_file

    policy = tiny_policy(image=True, cfg_beta=1.5)
    policy.save_pretrained(tmp_path / "p")
    weights = load_file(tmp_path / "p" / "model.safetensors")
    assert {"indicator.embed.weight", "indicator.pos_embed.weight"} <= set(weights)
    saved = json.loads((tmp_path / "p" / "config.json").read_text())
    assert saved["type"] == "recap_act" and saved["cfg_beta"] == 1.5 and saved["tokenizer_name"] is None
    reloaded = get_policy_class("recap_act").from_pretrained(tmp_path / "p")
    b = batch(2, seed=3, image=True)
    policy.eval().reset()
    torch.testing.assert_close(reloaded.select_action(b), policy.select_action(b), rtol=0, atol=0)
    torch.testing.assert_close(
        reloaded.predict_action_chunk(b), policy.predict_action_chunk(b), rtol=0, atol=0
    )


# --- Datasets: a small labelled toy, lerobot-train, filtered BC -----------------------------


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    """8 toy episodes (4 reach the target), 30 steps at most."""
    from lerobot_wcm.data.datagen.toy import ToyGenConfig, generate

    root = tmp_path_factory.mktemp("recap_act_data") / "toy"
    cfg = ToyGenConfig(output_dir=root, repo_id="local/recap_act_toy", episodes_per_kind=1, max_steps=30)
    return generate(cfg)


@pytest.fixture(scope="module")
def labelled(toy, tmp_path_factory) -> Path:
    """The toy with the two columns `label-advantages` writes (arbitrary values: only their types matter)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.data.dataset_io import write_modified_copy

    dataset = LeRobotDataset("local/recap_act_toy", root=toy)
    n = dataset.num_frames
    scalar = {"shape": [1], "names": None}
    advantage = np.random.default_rng(0).normal(size=n).astype(np.float32)
    add = {"advantage_positive": (np.arange(n) % 3 == 0, {"dtype": "bool", **scalar}),
           "advantage": (advantage, {"dtype": "float32", **scalar})}  # fmt: skip
    out = tmp_path_factory.mktemp("recap_act_adv") / "adv"
    return write_modified_copy(dataset, out, "local/recap_act_adv", add=add)


def test_lerobot_train_recap_act_with_awr(labelled, tmp_path):
    from lerobot.policies.factory import make_pre_post_processors

    flags = [f"--policy.{k}={'null' if v is None else v}" for k, v in TINY.items()]
    log = run_lerobot_train(
        tmp_path / "out", 2, "--policy.type=recap_act", *flags, "--policy.cfg_beta=1.5",
        "--policy.push_to_hub=false", "--dataset.repo_id=local/recap_act_adv", f"--dataset.root={labelled}",
        "--sample_weighting.type=awr", "--batch_size=4", "--wandb.enable=false",
    )  # fmt: skip
    assert "step:2" in log and "sample_weight_mean_weight" in log  # AWR ran on the per-sample loss
    saved = tmp_path / "out" / "checkpoints" / "last" / "pretrained_model"
    policy = RecapACTPolicy.from_pretrained(saved)
    assert policy.config.cfg_beta == 1.5
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(saved))
    # The boolean column passes the preprocessor (so the loss sees it), and the policy samples.
    obs = {CAMERA: torch.rand(3, 32, 32), OBS_STATE: torch.tensor([0.4, 0.6]), "task": "reach the red target"}
    processed = pre({**obs, ACTION: torch.zeros(4, 2), "advantage_positive": torch.tensor([True])})
    assert processed["advantage_positive"].tolist() == [True]
    action = post(policy.select_action(pre(obs)))
    assert action.shape == (1, 2) and torch.isfinite(action).all()


def test_success_episodes_selects_exactly_the_successes(toy, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import ALL_EPISODE_KINDS
    from lerobot_wcm.data.dataset_io import write_modified_copy
    from lerobot_wcm.data.label_returns import success_episodes

    dataset = LeRobotDataset("local/recap_act_toy", root=toy)
    cols = dataset.hf_dataset.with_format("numpy")
    episode = np.asarray(cols["episode_index"]).reshape(-1)
    success = np.asarray(cols["next.success"]).reshape(-1)
    kind = np.asarray(cols["episode_kind"]).reshape(-1)
    expected = sorted({int(e) for e in episode[success]})
    scripted = sorted({int(e) for e in episode[kind == ALL_EPISODE_KINDS.index("success")]})
    found = success_episodes(toy, "local/recap_act_toy")
    assert found == expected and set(scripted) <= set(found) and len(found) < dataset.meta.total_episodes
    assert success_episodes(toy) == found  # the repo id is only a name for a local root

    no_success = write_modified_copy(
        dataset, tmp_path / "no_success", "local/no_success", remove=["next.success"]
    )
    with pytest.raises(ValueError, match="no success column 'next.success'"):
        success_episodes(no_success)
