"""The hf_lm trunk: a pretrained causal LM (here a tiny local Gemma-3) over the K frames.

Chunked == per-window and streaming == full recomputation for this trunk are in test_chunked.py
and test_streaming.py (the `trunk_flags` fixture).
"""

from __future__ import annotations

import sys

import pytest
import torch
from test_model import CAMS, fit, make_batch, make_critic
from test_train import _batches

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

CAM, STATE = CAMS[0], "observation.state"


def lm_critic(tiny_gemma, **kw) -> WCMRewardModel:
    return make_critic(trunk="hf_lm", trunk_pretrained_name=str(tiny_gemma), **kw)


def _pad_start(batch: dict, n: int) -> dict:
    """Sample 0's episode starts at frame n: its first n frames are padding."""
    b, t = batch[STATE].shape[:2]
    pad = torch.zeros(b, t, dtype=torch.bool)
    pad[0, :n] = True
    return dict(batch, **{f"{CAM}_is_pad": pad, f"{STATE}_is_pad": pad, "action_is_pad": pad[:, :-1].clone()})


def test_shapes_and_finite_losses_with_padding_at_an_episode_start(tiny_gemma):
    critic = lm_critic(tiny_gemma)
    trunk = critic.model.trunk
    assert type(trunk.lm).__name__ == "Gemma3TextModel"
    # 48-wide LM, 32-wide critic: a projection each way; the unused token embeddings are gone.
    assert trunk.hidden_size == 48
    assert trunk.proj_in.weight.shape == (48, 32) and trunk.proj_out.weight.shape == (32, 48)
    assert not any("embed_tokens" in k for k in critic.state_dict())
    assert critic.model.pos_embedding is None  # the LM has its own (rotary) positions
    batch = _pad_start(make_batch(critic), n=2)
    obs, tasks, valid = critic._prepare(batch)
    w = critic.config.chunk_size + 1
    out = critic.model(obs, tasks, valid, batch["action"], ~batch["action_is_pad"], critic.window_returns(batch["return"], tasks, w))
    assert out.value.shape == (4, w) and out.h.shape == (4, w, 32)
    assert torch.isfinite(out.value).all() and torch.isfinite(out.h).all()
    for term in (out.loss, out.loss_value, out.loss_pred, out.loss_sigreg):
        assert torch.isfinite(term)
    # Every LM parameter and both projections get a gradient (the LM is trained by default).
    out.loss.backward()
    assert all(p.grad is not None for p in trunk.parameters())


def test_the_value_ignores_padded_frames(tiny_gemma):
    critic = lm_critic(tiny_gemma)
    batch = make_batch(critic, b=2, t=3)
    pad = torch.tensor([[True, True, False], [True, False, False]])
    padded = dict(batch, **{f"{k}_is_pad": pad for k in (CAM, STATE)})
    noisy = dict(padded, **{CAM: batch[CAM].clone(), STATE: batch[STATE].clone()})
    noisy[CAM][pad] = torch.rand(3, 3, 32, 32)
    noisy[STATE][pad] = 100.0
    assert torch.allclose(critic.compute_reward(padded), critic.compute_reward(noisy), atol=1e-6)
    assert not torch.allclose(critic.compute_reward(padded), critic.compute_reward(batch), atol=1e-4)
    # At the trunk itself: not even a NaN or inf in a padded latent reaches h.
    x = torch.randn(2, 3, 32)
    h = critic.model.trunk_windows(x, ~pad)
    bad = x.clone()
    bad[0, 0], bad[0, 1], bad[1, 0] = float("nan"), float("inf"), -1e30
    assert torch.equal(critic.model.trunk_windows(bad, ~pad), h)


def test_the_explicit_mask_is_the_lms_own_causal_mask_when_every_frame_exists(tiny_gemma):
    trunk = lm_critic(tiny_gemma).model.trunk
    x, valid = torch.randn(5, 3, 32), torch.ones(5, 3, dtype=torch.bool)
    own = trunk.lm(inputs_embeds=trunk.proj_in(x), use_cache=False).last_hidden_state[:, -1]
    assert torch.allclose(trunk(x, valid), trunk.proj_out(own), atol=1e-6)
    # Causal: the first frame's output does not see the later ones.
    first = trunk.lm(inputs_embeds=trunk.proj_in(x[:, :1]), use_cache=False).last_hidden_state[:, 0]
    assert torch.allclose(trunk(x[:, :1], valid[:, :1]), trunk.proj_out(first), atol=1e-6)


def test_a_frozen_lm_is_not_optimised_but_its_projections_are(tiny_gemma):
    critic = lm_critic(tiny_gemma, freeze_trunk=True).train()
    trunk = critic.model.trunk
    assert not trunk.lm.training and trunk.proj_in.training  # train() keeps the frozen LM in eval mode
    trainable = {id(p) for p in critic.get_optim_params()}
    assert not any(id(p) in trainable for p in trunk.lm.parameters())
    assert {id(trunk.proj_in.weight), id(trunk.proj_out.weight)} <= trainable
    loss, _ = critic.forward(make_batch(critic))
    loss.backward()
    assert all(p.grad is None for p in trunk.lm.parameters())
    # The gradient still flows through the frozen LM to everything before it.
    assert trunk.proj_in.weight.grad.abs().sum() > 0
    assert critic.model.obs_encoder.encoder.proj.weight.grad.abs().sum() > 0


def test_lora_trains_only_its_adapters(tiny_gemma):
    critic = lm_critic(tiny_gemma, trunk_lora_rank=4).train()
    lm = critic.model.trunk.lm
    assert not lm.training
    trainable = {n for n, p in lm.named_parameters() if p.requires_grad}
    assert trainable and all(".lora_A." in n or ".lora_B." in n for n in trainable)
    adapted = {n.split(".lora_")[0].rsplit(".", 1)[-1] for n in trainable}
    assert adapted == {"q_proj", "k_proj", "v_proj", "o_proj"}
    base = {n: p.detach().clone() for n, p in lm.named_parameters() if not p.requires_grad}
    lora = {n: p.detach().clone() for n, p in lm.named_parameters() if p.requires_grad}
    fit(critic, make_batch(critic), torch.optim.Adam(critic.get_optim_params(), lr=1e-2), steps=2)
    params = dict(lm.named_parameters())
    assert all(torch.equal(params[n], v) for n, v in base.items())
    assert any(not torch.equal(params[n], v) for n, v in lora.items())


def test_lora_without_peft_names_the_extra(tiny_gemma, monkeypatch):
    monkeypatch.setitem(sys.modules, "peft", None)  # `import peft` raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'lerobot_policy_wcm\[lora\]'"):
        lm_critic(tiny_gemma, trunk_lora_rank=4)


def test_an_lm_as_wide_as_the_critic_still_gets_projections(tmp_path):
    from tiny_models import save_tiny_gemma3_text

    critic = lm_critic(save_tiny_gemma3_text(tmp_path / "gemma32", hidden_size=32))
    trunk = critic.model.trunk
    assert trunk.hidden_size == 32 and trunk.proj_in.weight.shape == trunk.proj_out.weight.shape == (32, 32)
    assert torch.isfinite(critic.compute_reward(make_batch(critic))).all()


@pytest.mark.parametrize("flags", [{}, {"trunk_lora_rank": 4}], ids=["trained", "lora"])
def test_save_and_load_round_trip_gives_identical_values(tiny_gemma, tmp_path, flags):
    critic = lm_critic(tiny_gemma, **flags)
    batch = make_batch(critic)
    # Move the weights off their initial values (LoRA's B starts at zero) so the load is checked.
    fit(critic, batch, torch.optim.Adam(critic.get_optim_params(), lr=1e-2), steps=2)
    critic.save_pretrained(tmp_path / "critic")
    loaded = WCMRewardModel.from_pretrained(tmp_path / "critic").eval()
    assert loaded.config.trunk == "hf_lm" and loaded.config.trunk_lora_rank == critic.config.trunk_lora_rank
    assert torch.equal(loaded.compute_reward(batch), critic.compute_reward(batch))


def test_a_short_training_on_the_toy_dataset_lowers_the_loss(tiny_gemma, labelled_dataset, labelled_meta):
    torch.manual_seed(0)
    config = WCMConfig(
        trunk="hf_lm", trunk_pretrained_name=str(tiny_gemma), text_encoder=None, device="cpu", dim_model=32,
        n_heads=2, cnn_channels=(8, 16), value_hidden_dim=32, action_hidden_dim=16, sigreg_num_directions=64,
        chunk_size=4,
    )  # fmt: skip
    critic = WCMRewardModel(config, dataset_meta=labelled_meta)
    batch = critic.preprocessor(_batches(critic, labelled_dataset, n=1, batch_size=16)[0])
    critic.eval()
    before, _ = critic.forward(batch)
    fit(critic, batch, torch.optim.Adam(critic.get_optim_params(), lr=1e-3), steps=30)
    after, _ = critic.forward(batch)
    assert after < 0.6 * before, (before.item(), after.item())  # measured 0.24 -> 0.10


def test_bad_lm_trunk_configs_raise():
    with pytest.raises(ValueError, match="trunk_pretrained_name"):
        WCMConfig(trunk="hf_lm", device="cpu")
    with pytest.raises(ValueError, match="only apply to trunk='hf_lm'"):
        WCMConfig(trunk_lora_rank=4, device="cpu")
    with pytest.raises(ValueError, match="already freezes"):
        WCMConfig(trunk="hf_lm", trunk_pretrained_name="x", trunk_lora_rank=4, freeze_trunk=True, device="cpu")
    with pytest.raises(ValueError, match="trunk_lora_rank must be >= 0"):
        WCMConfig(trunk="hf_lm", trunk_pretrained_name="x", trunk_lora_rank=-1, device="cpu")
    with pytest.raises(ValueError, match="trunk_lora_alpha"):
        WCMConfig(trunk="hf_lm", trunk_pretrained_name="x", trunk_lora_alpha=8.0, device="cpu")


def test_the_model_card_names_the_trunk(tiny_gemma):
    from lerobot_wcm.critic.hub import render_model_card

    card = render_model_card(lm_critic(tiny_gemma, trunk_lora_rank=4).config)
    assert f"| Trunk | pretrained causal LM {tiny_gemma} (frozen, with LoRA rank 4 adapters on its attention)" in card.text
    assert "trunk: hf_lm" in str(card)
    assert "| Trunk | causal transformer, 2 layers, 2 heads |" in render_model_card(make_critic().config).text
    assert "| Trunk | frame stack" in render_model_card(make_critic(trunk="frame_stack").config).text
