"""`openvla_oft`: a tiny checkpoint in the official OpenVLA-OFT layout, loaded, run, trained and saved."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import run_lerobot_train
from safetensors.torch import load_file, save_file
from tiny_models import save_tiny_bpe_tokenizer, save_tiny_oft_checkpoint, tiny_oft_config, tiny_oft_flags

from lerobot_wcm.policies.openvla_oft import checkpoint
from lerobot_wcm.policies.openvla_oft.modeling_openvla_oft import OpenVLAOFTPolicy
from lerobot_wcm.policies.openvla_oft.processor_openvla_oft import make_openvla_oft_pre_post_processors

TOP, WRIST = "observation.images.top", "observation.images.wrist"
UNNORM_KEY = "toy_no_noops"


@pytest.fixture(scope="module")
def oft_tokenizer(tmp_path_factory) -> Path:
    return save_tiny_bpe_tokenizer(tmp_path_factory.mktemp("oft_tok") / "tokenizer")


@pytest.fixture(scope="module")
def oft_checkpoint(oft_tokenizer, tmp_path_factory) -> Path:
    return save_tiny_oft_checkpoint(tmp_path_factory.mktemp("oft") / "tiny-oft", oft_tokenizer)


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _obs(cameras=(TOP,), task="reach the red target", state_dim=2, size=32, seed=0) -> dict:
    g = torch.Generator().manual_seed(seed)
    obs = {c: torch.rand(3, size, size, generator=g) for c in cameras}
    if state_dim:
        obs["observation.state"] = torch.rand(state_dim, generator=g)
    return {**obs, "task": task}


def _stats(action_dim=2, state_dim=2) -> dict:
    return {
        "action": {"q01": torch.full((action_dim,), -2.0), "q99": torch.full((action_dim,), 4.0)},
        "observation.state": {"q01": torch.zeros(state_dim), "q99": torch.ones(state_dim)},
    }


def _loaded(ckpt: Path, **extra) -> tuple[OpenVLAOFTPolicy, object, object]:
    cfg = tiny_oft_config(oft_checkpoint=str(ckpt), unnorm_key=UNNORM_KEY, **extra)
    policy = OpenVLAOFTPolicy(cfg)
    return (policy, *make_openvla_oft_pre_post_processors(cfg))


def test_official_layout_loads_verified_through_the_hub_path(oft_checkpoint, tmp_path, monkeypatch):
    # The written files carry the official key names (pinned here, not derived from the port).
    shards = json.loads((oft_checkpoint / checkpoint.VLA_INDEX).read_text())["weight_map"]
    assert len(set(shards.values())) == 2
    for key in (
        "vision_backbone.featurizer.blocks.0.ls1.scale_factor",
        "vision_backbone.fused_featurizer.attn_pool.latent",
        "projector.fc3.weight",
        "language_model.model.layers.1.self_attn.q_proj.weight",
        "language_model.lm_head.weight",
    ):
        assert key in shards
    head = torch.load(checkpoint.find_head_file(oft_checkpoint, "action_head"), weights_only=True)
    assert "module.model.mlp_resnet_blocks.0.ffn.1.weight" in head
    assert "module.fc1.weight" in torch.load(
        oft_checkpoint / "proprio_projector--150000_checkpoint.pt", weights_only=True
    )

    # A Hub id resolves through huggingface_hub (here its offline cache) to the same folder layout.
    cache = tmp_path / "hub"
    snap = cache / "models--local--tiny-oft" / "snapshots" / ("0" * 40)
    shutil.copytree(oft_checkpoint, snap)
    (cache / "models--local--tiny-oft" / "refs").mkdir()
    (cache / "models--local--tiny-oft" / "refs" / "main").write_text("0" * 40)
    monkeypatch.setattr("huggingface_hub.constants.HF_HUB_CACHE", str(cache))
    assert checkpoint.resolve_checkpoint("local/tiny-oft") == snap

    policy, _, _ = _loaded(oft_checkpoint)
    sd = policy.model.state_dict()
    shard = load_file(oft_checkpoint / shards["vision_backbone.featurizer.blocks.0.ls1.scale_factor"])
    assert torch.equal(
        sd["vision_backbone.featurizer.blocks.0.ls1.gamma"],
        shard["vision_backbone.featurizer.blocks.0.ls1.scale_factor"],
    )
    assert torch.equal(
        sd["action_head.model.mlp_resnet_blocks.0.ffn.1.weight"],
        head["module.model.mlp_resnet_blocks.0.ffn.1.weight"],
    )
    assert policy.config.llm_num_layers == 2 and policy.config.llm_hidden_size == 64  # read from config.json


def test_missing_head_or_mismatched_key_or_shape_is_refused_by_name(oft_checkpoint, tmp_path):
    no_head = _copy(oft_checkpoint, tmp_path / "no_head")
    (no_head / "action_head--150000_checkpoint.pt").unlink()
    with pytest.raises(FileNotFoundError, match=r"action_head--<step>_checkpoint\.pt"):
        _loaded(no_head)

    renamed = _copy(oft_checkpoint, tmp_path / "renamed")
    index = json.loads((renamed / checkpoint.VLA_INDEX).read_text())
    name = index["weight_map"]["projector.fc1.weight"]
    part = load_file(renamed / name)
    part["projector.fc9.weight"] = part.pop("projector.fc1.weight")
    save_file(part, renamed / name)
    with pytest.raises(
        ValueError,
        match=r"(?s)match no parameter: projector\.fc9\.weight.*"
        r"missing from the checkpoint: projector\.fc1\.weight",
    ):
        _loaded(renamed)

    film = _copy(oft_checkpoint, tmp_path / "film")
    torch.save({}, film / "vision_backbone--150000_checkpoint.pt")
    with pytest.raises(ValueError, match=r"FiLM \(OFT\+\) checkpoint"):
        _loaded(film)

    # A 3-d proprio policy cannot take the checkpoint's 2-d proprio projector.
    with pytest.raises(
        ValueError, match=r"shape mismatch.*proprio_projector\.fc1\.weight \(64, 2\) vs \(64, 3\)"
    ):
        _loaded(oft_checkpoint, state_dim=3)


def test_attention_is_bidirectional():
    torch.manual_seed(0)
    model = OpenVLAOFTPolicy(tiny_oft_config(tokenizer_name="unused")).model.eval()
    pixels, proprio = torch.randn(1, 6, 32, 32), torch.randn(1, 2)
    tokens, mask = torch.tensor([[5, 6, 7, 8, 0, 0]]), torch.tensor([[True] * 4 + [False] * 2])
    later = tokens.clone()
    later[0, 3] = 9  # the last prompt token, after every patch
    with torch.no_grad():
        a, b = model.encode(pixels, tokens, mask, proprio), model.encode(pixels, later, mask, proprio)
    assert not torch.allclose(a.hidden[:, :2], b.hidden[:, :2])  # BOS and the first patch see a later token
    # Padding is masked out: extra pad tokens change nothing.
    with torch.no_grad():
        c = model.encode(
            pixels,
            torch.cat([tokens, torch.zeros(1, 3, dtype=torch.long)], 1),
            torch.cat([mask, torch.zeros(1, 3, dtype=torch.bool)], 1),
            proprio,
        )
    assert torch.allclose(a.action_hidden, c.action_hidden, atol=1e-5)


def test_film_starts_as_the_identity_and_then_conditions_the_towers_on_the_task(oft_checkpoint):
    plain, pre, _ = _loaded(oft_checkpoint)
    film, _, _ = _loaded(oft_checkpoint, use_film=True)  # new FiLM layers on a checkpoint without them
    batch = pre(_obs())
    assert torch.allclose(film.predict_action_chunk(batch), plain.predict_action_chunk(batch), atol=1e-5)
    torch.manual_seed(0)
    for p in film.model.vision_backbone.film.parameters():
        torch.nn.init.normal_(p, std=0.05)
    other = pre(_obs(task="open the drawer"))
    vision = film.model.vision_backbone
    with torch.no_grad():
        feats = [
            vision(b[TOP], film.model.llama.get_input_embeddings()(b["observation.language.tokens"]).mean(1))
            for b in (batch, other)
        ]
        plain_feats = [plain.model.vision_backbone(b[TOP]) for b in (batch, other)]
    assert not torch.allclose(*feats) and torch.allclose(*plain_feats)


def test_bfloat16_keeps_the_rotary_frequencies_in_float32():
    policy = OpenVLAOFTPolicy(tiny_oft_config(tokenizer_name="unused", dtype="bfloat16"))
    assert policy.model.projector.fc1.weight.dtype == torch.bfloat16
    rope = dict(policy.model.named_buffers())
    assert rope["language_model.model.rotary_emb.inv_freq"].dtype == torch.float32
    with torch.no_grad():
        enc = policy.model.encode(
            torch.rand(1, 6, 32, 32),
            torch.tensor([[5, 6, 7]]),
            torch.ones(1, 3, dtype=torch.bool),
            torch.rand(1, 2),
        )
        actions = policy.model.action_head(enc.action_hidden)
    assert actions.dtype == torch.bfloat16 and torch.isfinite(actions).all()


def test_select_action_gives_unnormalised_chunks_for_several_cameras(oft_tokenizer):
    torch.manual_seed(0)
    cfg = tiny_oft_config(cameras=(TOP, WRIST), state_dim=2, action_dim=3, tokenizer_name=str(oft_tokenizer))
    policy = OpenVLAOFTPolicy(cfg).eval()
    pre, post = make_openvla_oft_pre_post_processors(cfg, dataset_stats=_stats(action_dim=3))
    batch = pre(_obs((TOP, WRIST)))
    assert batch[TOP].shape == (1, 6, 32, 32)
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (1, 4, 3)
    actions = [post(policy.select_action(batch)) for _ in range(4)]
    assert all(a.shape == (1, 3) for a in actions)
    expected = (chunk + 1) / 2 * 6.0 - 2.0  # q01=-2, q99=4
    assert torch.allclose(torch.stack(actions, 1), expected, atol=1e-5)
    # A sample's action does not depend on the longer prompts padded next to it.
    two = pre(
        {
            **_obs((TOP, WRIST)),
            "task": ["reach the red target", "open the drawer and press the blue button now"],
        }
    )
    two = {
        k: (v[:1].expand(2, *v.shape[1:]) if k in (TOP, WRIST, "observation.state") else v)
        for k, v in two.items()
    }
    assert torch.allclose(policy.predict_action_chunk(two)[0], chunk[0], atol=1e-5)


def test_token_head_logprobs_are_log_softmax_over_the_bins(oft_tokenizer):
    torch.manual_seed(0)
    cfg = tiny_oft_config(tokenizer_name=str(oft_tokenizer), action_head="tokens", sampling_temperature=0.7)
    policy = OpenVLAOFTPolicy(cfg).eval()
    pre, _ = make_openvla_oft_pre_post_processors(cfg, dataset_stats=_stats())
    batch = pre(_obs())
    with torch.no_grad():
        out = policy.sample_tokens(batch, generator=torch.Generator().manual_seed(0))
        enc = policy.encode(batch)
        full = policy.model.llama.lm_head(enc.action_hidden)  # every vocabulary token
    bins = full[..., 400 - 256 :].reshape(1, 4, 2, 256) / 0.7
    assert torch.allclose(
        out["logprob"], torch.log_softmax(bins, -1).gather(-1, out["slots"][..., None])[..., 0], atol=1e-5
    )
    assert out["slots"].shape == (1, 4, 2) and int(out["slots"].max()) < 256
    assert out["action"].abs().max() <= 1 and out["value_feature"].shape == (1, 64)
    # The value feature is the hidden state just before the first action token (the last prompt token).
    n_patches = 16 + 1  # one camera's patches and the proprio token
    last_prompt = n_patches + int(batch["observation.language.attention_mask"].sum()) - 1
    assert torch.allclose(out["value_feature"], enc.hidden[:, last_prompt], atol=1e-5)
    # OpenVLA's bins: a bin's own center encodes back to its slot; the token loss is a per-sample CE.
    slots = torch.arange(1, 256)
    assert torch.equal(policy.bins.encode(policy.bins.decode(slots)), slots)
    target = torch.rand(2, 4, 2) * 2 - 1
    loss, info = policy.forward(
        {**{k: v.expand(2, *v.shape[1:]) for k, v in batch.items() if torch.is_tensor(v)}, "action": target},
        reduction="none",
    )
    assert loss.shape == (2,) and info["token_ce"] > 0


def test_save_and_reload_give_the_same_actions(oft_checkpoint, tmp_path):
    ckpt = _copy(oft_checkpoint, tmp_path / "official")
    policy, pre, post = _loaded(ckpt, lora_rank=2)
    assert any("lora_A" in n for n, _ in policy.named_parameters())
    batch = pre(_obs())
    before = post(policy.predict_action_chunk(batch))
    out = tmp_path / "saved"
    policy.save_pretrained(out)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    assert (out / "model.safetensors").is_file() and json.loads((out / "config.json").read_text())[
        "type"
    ] == "openvla_oft"
    (ckpt / "action_head--150000_checkpoint.pt").unlink(
        missing_ok=True
    )  # reloading must not read the official files

    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(out)
    reloaded = OpenVLAOFTPolicy.from_pretrained(out, config=cfg).eval()
    pre2, post2 = make_pre_post_processors(cfg, pretrained_path=str(out))
    assert torch.allclose(post2(reloaded.predict_action_chunk(pre2(_obs()))), before, atol=1e-6)


def test_bad_inputs_are_refused_clearly(oft_checkpoint, oft_tokenizer):
    with pytest.raises(
        ValueError,
        match=r"unnorm_key 'libero_goal' is not in dataset_statistics\.json; "
        r"choose one of \['other_task', 'toy_no_noops'\]",
    ):
        checkpoint.load_norm_stats(str(oft_checkpoint), "libero_goal")
    cfg = tiny_oft_config(tokenizer_name=str(oft_tokenizer))
    policy = OpenVLAOFTPolicy(cfg)
    pre, _ = make_openvla_oft_pre_post_processors(cfg, dataset_stats=_stats())
    with pytest.raises(ValueError, match=r"configured for 1 camera\(s\) \['observation.images.top'\].*has 2"):
        pre(_obs((TOP, WRIST)))
    with pytest.raises(ValueError, match=r"\(48, 48\) but the model takes 32x32.*resize_images"):
        pre(_obs(size=48))
    batch = pre(_obs())
    with pytest.raises(
        ValueError, match=r"observation.state is 3-d but the policy's proprio projector takes 2-d"
    ):
        policy.predict_action_chunk({**batch, "observation.state": torch.zeros(1, 3)})
    with pytest.raises(ValueError, match=r"takes 1 camera\(s\).*the batch has"):
        policy.predict_action_chunk({**batch, WRIST: batch[TOP]})
    with pytest.raises(ValueError, match=r"\(B, 6, 32, 32\)"):
        policy.predict_action_chunk({**batch, TOP: torch.rand(1, 3, 32, 32)})
    with pytest.raises(ValueError, match="statistics for action are 2-d but the policy's action is 3-d"):
        make_openvla_oft_pre_post_processors(
            tiny_oft_config(action_dim=3, oft_checkpoint=str(oft_checkpoint), unnorm_key=UNNORM_KEY)
        )


@pytest.fixture(scope="module")
def toy_advantages(toy_dataset, tmp_path_factory) -> Path:
    """The toy dataset with a random `advantage` column (AWR only needs one; no critic is trained here)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.data.dataset_io import write_modified_copy

    ds = LeRobotDataset("local/toy", root=toy_dataset)
    adv = np.random.default_rng(0).normal(size=(ds.num_frames, 1)).astype(np.float32)
    out = tmp_path_factory.mktemp("oft_adv") / "toy_adv"
    return write_modified_copy(
        ds, out, "local/toy_adv", add={"advantage": (adv, {"dtype": "float32", "shape": [1], "names": None})}
    )


def _cli(value) -> str:
    return json.dumps(value).replace('"', "")


def test_awr_trains_the_official_checkpoint_through_lerobot_train(oft_checkpoint, toy_advantages, tmp_path):
    flags = tiny_oft_flags()
    log = run_lerobot_train(
        tmp_path / "run",
        2,
        "--policy.type=openvla_oft",
        f"--policy.oft_checkpoint={oft_checkpoint}",
        f"--policy.unnorm_key={UNNORM_KEY}",
        f"--policy.timm_overrides={_cli(flags['timm_overrides'])}",
        "--policy.empty_token_id=null",
        "--policy.stop_token_id=1",
        "--policy.chunk_size=4",
        "--policy.n_action_steps=4",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        "--dataset.repo_id=local/toy_adv",
        f"--dataset.root={toy_advantages}",
        "--batch_size=2",
        "--wandb.enable=false",
        "--sample_weighting.type=awr",
        "--sample_weighting.extra_params={beta: 1.0, w_max: 5.0}",
    )
    assert "Creating sample weighter: awr" in log and "sample_weight_mean_weight" in log
    saved = tmp_path / "run" / "checkpoints" / "last" / "pretrained_model"
    cfg = json.loads((saved / "config.json").read_text())
    assert cfg["type"] == "openvla_oft" and cfg["llm_num_layers"] == 2
    reloaded = OpenVLAOFTPolicy.from_pretrained(saved)
    assert reloaded.model.action_head.model.fc2.out_features == 2


def test_token_adapter_gives_ppo_its_logprob_features_and_greedy_action(oft_tokenizer):
    from lerobot_wcm.rl.onpolicy.policies import make_adapter
    from lerobot_wcm.rl.onpolicy.token_policy import TokenAdapter, center_logprobs

    torch.manual_seed(0)
    cfg = tiny_oft_config(tokenizer_name=str(oft_tokenizer), action_head="tokens")
    policy = OpenVLAOFTPolicy(cfg)
    pre, _ = make_openvla_oft_pre_post_processors(cfg, dataset_stats=_stats())
    batch = pre(_obs())
    adapter = make_adapter(policy, temperature=1.5, noise_level=0.5, num_steps=10)  # as train-onpolicy
    assert isinstance(adapter, TokenAdapter) and adapter.feature_dim == 64
    sample = adapter.rollout(batch, torch.Generator().manual_seed(0))
    assert sample.action.shape == sample.logprob.shape == (1, 4, 2) and sample.features.shape == (1, 64)
    lp = adapter.logprob(batch, sample)
    assert torch.allclose(lp, sample.logprob, atol=1e-5)  # the first PPO ratio is 1
    adapter.chunk_logprob(lp).sum().backward()
    assert policy.model.llama.lm_head.weight.grad.abs().sum() > 0
    assert adapter.act(batch).shape == (1, 4, 2)
    assert torch.allclose(center_logprobs(torch.randn(3, 256), 1.0).exp().sum(-1), torch.ones(3), atol=1e-5)
    with pytest.raises(ValueError, match="action_head=tokens"):
        TokenAdapter(OpenVLAOFTPolicy(tiny_oft_config(tokenizer_name=str(oft_tokenizer))))


def test_token_head_trains_with_train_onpolicy_on_metaworld(oft_tokenizer, tmp_path):
    """The token head through PPO end to end: `train-onpolicy` on `--env.type=metaworld_wcm` (the
    generator's 32 px camera and hand state), with no OFT-specific code in the trainer."""
    from lerobot_wcm.rl.onpolicy import train as T

    torch.manual_seed(0)
    cfg = tiny_oft_config(cameras=("observation.images.corner2",), state_dim=4, action_dim=4,
                          tokenizer_name=str(oft_tokenizer), action_head="tokens", n_action_steps=2)  # fmt: skip
    policy_path = tmp_path / "oft"
    OpenVLAOFTPolicy(cfg).save_pretrained(policy_path)
    for processor in make_openvla_oft_pre_post_processors(cfg, dataset_stats=_stats(action_dim=4, state_dim=4)):
        processor.save_pretrained(policy_path)
    T.main([
        f"--policy.path={policy_path}", "--env.type=metaworld_wcm", "--env.task=reach-v3",
        "--env.obs_type=pixels_agent_pos", "--env.image_size=32", "--env.episode_length=4",
        "--critic.type=wcm", "--critic.dim=16", "--critic.n_heads=2", "--critic.n_layers=1", "--num_envs=2",
        "--rollout_steps=2", "--iterations=1", "--update_epochs=1", f"--output_dir={tmp_path / 'out'}",
    ])  # fmt: skip
    log = json.loads((tmp_path / "out" / "logs.jsonl").read_text().splitlines()[0])
    assert log["first_ratio_max_abs_dev"] < 1e-4 and log["env_steps"] == 2 * 2 * 2
    critic_cfg = json.loads((tmp_path / "out" / "checkpoints/last/critic/config.json").read_text())
    assert critic_cfg["feature_dim"] == 64  # the hidden state before the first action token
    reloaded = OpenVLAOFTPolicy.from_pretrained(tmp_path / "out" / "checkpoints/last/pretrained_model")
    assert reloaded.config.action_head == "tokens"
