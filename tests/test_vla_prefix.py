"""The VLA-prefix encoder: a tiny π0 / π0.5 / SmolVLA's own prefix as WCM's frame encoder, live, cached and streamed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch
from conftest import dir_digest
from tiny_models import save_tiny_pi_vla, save_tiny_smolvla_vla, save_tiny_smolvlm

from lerobot_wcm.critic.configuration_wcm import WCMConfig
from lerobot_wcm.critic.modeling_wcm import WCMRewardModel
from lerobot_wcm.critic.streaming import StreamingCritic

CAMERA = "observation.images.top"
TESTS = Path(__file__).parent
# SmolVLA's processor (SmolVLMProcessor) needs num2words: the test extra installs lerobot[smolvla].
SMOLVLA = "smolvla"


@pytest.fixture(scope="module")
def smolvlm(tmp_path_factory) -> Path:
    """The tiny local SmolVLM folder that SmolVLA's vlm_model_name names."""
    return save_tiny_smolvlm(tmp_path_factory.mktemp("smolvlm") / "smolvlm")


@pytest.fixture(scope="module")
def vla(tiny_pi, tokenizer, smolvlm, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("vla")
    paths = {t: save_tiny_pi_vla(root / t, t, tokenizer) for t in ("pi05", "pi0")}
    paths["smolvla"] = save_tiny_smolvla_vla(root / "smolvla", smolvlm)
    return paths


def critic_on(meta, vla_path: Path, **fields) -> WCMRewardModel:
    torch.manual_seed(0)
    config = WCMConfig(
        vision_encoder="vla_prefix", vla_path=str(vla_path), dim_model=32, n_heads=2, dim_feedforward=64,
        value_hidden_dim=32, action_hidden_dim=32, sigreg_num_directions=64, device="cpu", **fields,
    )  # fmt: skip
    return WCMRewardModel(config, dataset_meta=meta)


def frames(b: int, t: int, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        CAMERA: torch.rand(b, t, 3, 32, 32, generator=g),
        "observation.state": torch.rand(b, t, 2, generator=g) * 2 - 1,
        "task": ["reach the red target"] * b,
    }


@pytest.mark.parametrize("policy_type", ["pi05", "pi0", SMOLVLA])
def test_prefix_critic_reads_the_policy_prefix_and_holds_no_copy_of_it(vla, labelled_meta, policy_type):
    critic = critic_on(labelled_meta, vla[policy_type]).eval()
    prefix = critic.model.obs_encoder.encoder.backbone
    config = critic.config
    # The instruction is in the prefix (no text conditioner); the critic leaves the state to the policy.
    assert critic.model.language is None and config.text_encoder is None and config.freeze_vision_encoder
    assert config.normalization_mapping["STATE"].value == "IDENTITY" and config.vla_fingerprint == prefix.fingerprint()
    assert not any(k.startswith("model.obs_encoder.encoder.backbone") for k in critic.state_dict())
    trainable = {id(p) for p in critic.get_optim_params()}
    assert not any(id(p) in trainable for p in prefix.policy.parameters())

    batch = frames(2, config.n_obs_steps)
    v = critic.compute_reward(batch)
    assert v.shape == (2,) and torch.isfinite(v).all()
    # One latent per frame from the VLM's prefix output: the image and the instruction move it.
    flat = {CAMERA: batch[CAMERA][:, -1], "observation.state": batch["observation.state"][:, -1]}
    feats = prefix(flat, batch["task"])
    assert feats.shape == (2, 1, prefix.feature_dim) == (2, 1, 64)
    assert not torch.allclose(feats, prefix({**flat, CAMERA: flat[CAMERA].flip(-1)}, batch["task"]))
    assert not torch.allclose(feats, prefix(flat, ["open the drawer"] * 2))
    # π0.5's prompt carries the discretised state; π0's prefix does not read it. SmolVLA's prefix
    # embeds it (reads_state) as a token in a later attention block, which the pooled image and
    # language tokens do not attend to (test_smolvla_pools_only_its_image_and_language_tokens).
    assert prefix.reads_state == (policy_type != "pi0")
    moved = prefix({**flat, "observation.state": -flat["observation.state"]}, batch["task"])
    assert torch.allclose(feats, moved) == (policy_type in ("pi0", "smolvla"))


def test_per_camera_pooling_and_bad_input(vla, labelled_meta, tmp_path):
    critic = critic_on(labelled_meta, vla["pi05"], vla_pooling="per_camera").eval()
    assert critic.model.obs_encoder.encoder.backbone.tokens == [CAMERA]
    assert torch.isfinite(critic.compute_reward(frames(2, 3))).all()

    with pytest.raises(ValueError, match="needs --reward_model.vla_path"):
        WCMConfig(vision_encoder="vla_prefix")
    with pytest.raises(ValueError, match="vla_pooling must be one of"):
        WCMConfig(vision_encoder="vla_prefix", vla_path="x", vla_pooling="max")
    # Not a π policy: the error names the supported types.
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.act import ACTConfig, ACTPolicy

    features = {CAMERA: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)), "observation.state": PolicyFeature(FeatureType.STATE, (2,))}
    act = ACTConfig(input_features=features, output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))}, pretrained_backbone_weights=None)
    ACTPolicy(act).save_pretrained(tmp_path / "act")
    with pytest.raises(ValueError, match=r"holds a 'act' policy.*π0 \(pi0\), π0.5 \(pi05\) and SmolVLA \(smolvla\)"):
        critic_on(labelled_meta, tmp_path / "act")
    # A camera the VLA does not read.
    with pytest.raises(ValueError, match=r"does not read cameras \['observation.images.top'\]"):
        other = dict(json.loads((vla["pi05"] / "config.json").read_text()))
        other["input_features"] = {"observation.images.wrist": other["input_features"][CAMERA], "observation.state": other["input_features"]["observation.state"]}
        folder = tmp_path / "wrist_vla"
        folder.mkdir()
        for f in vla["pi05"].iterdir():
            (folder / f.name).write_bytes(f.read_bytes())
        (folder / "config.json").write_text(json.dumps(other))
        critic_on(labelled_meta, folder)


@pytest.mark.parametrize("special_tokens", [True, False])
def test_smolvla_pools_only_its_image_and_language_tokens(smolvlm, tmp_path, special_tokens):
    """SmolVLA's prefix is, per camera, [<fake><global-img>] its image tokens [<fake>], then the
    language, the state token and padding to prefix_length. `mean` averages the valid image and
    language tokens only; `per_camera` each camera's own image tokens, in the critic's order."""
    from lerobot_wcm.critic.vla_prefix import VLAPrefix, prefix_pass

    wrist = "observation.images.wrist"
    path = save_tiny_smolvla_vla(
        tmp_path / "smolvla", smolvlm, cameras=(CAMERA, wrist), add_image_special_tokens=special_tokens,
        prefix_length=40 if special_tokens else -1,
    )  # fmt: skip
    g = torch.Generator().manual_seed(0)
    obs = {c: torch.rand(3, 3, 32, 32, generator=g) for c in (CAMERA, wrist)}
    obs["observation.state"] = torch.rand(3, 2, generator=g) * 2 - 1
    tasks = ["reach the red target", "open the drawer", "press the blue button"]  # padded to the longest
    mean = VLAPrefix(str(path), None, [CAMERA, wrist], "mean", freeze=True)
    per_camera = VLAPrefix(str(path), None, [wrist, CAMERA], "per_camera", freeze=True)

    # The VLM output over the whole prefix, and its layout from the tiny config alone: 16 patches
    # pixel-shuffled (scale 2) to 4 tokens per image.
    batch = mean.preprocessor({**obs, "task": tasks})
    out = prefix_pass(mean.policy, batch)[0].float()
    lang_mask = batch["observation.language.attention_mask"].bool()
    assert not lang_mask.all()
    start, n_img, end = (2, 4, 1) if special_tokens else (0, 4, 0)
    block = start + n_img + end
    images = [list(range(i * block + start, i * block + start + n_img)) for i in range(2)]
    lang = list(range(2 * block, 2 * block + lang_mask.shape[1]))
    state = lang[-1] + 1
    assert out.shape[1] == (40 if special_tokens else state + 1)  # padding only with prefix_length

    keep = torch.zeros(out.shape[:2], dtype=torch.bool)
    keep[:, images[0] + images[1]] = True
    keep[:, lang] = lang_mask
    want = (out * keep.unsqueeze(-1)).sum(1) / keep.sum(1, keepdim=True)
    torch.testing.assert_close(mean(obs, tasks)[:, 0], want)
    feats = per_camera(obs, tasks)
    assert per_camera.tokens == [wrist, CAMERA] and feats.shape == (3, 2, per_camera.feature_dim)
    torch.testing.assert_close(feats[:, 0], out[:, images[1]].mean(1))
    torch.testing.assert_close(feats[:, 1], out[:, images[0]].mean(1))

    # The state reaches the prefix (its token's output moves) but not the pooled tokens, which do
    # not attend to it. (Padded tokens attend to everything and move: they are not pooled.)
    moved = {**obs, "observation.state": -obs["observation.state"]}
    out_moved = prefix_pass(mean.policy, mean.preprocessor({**moved, "task": tasks}))[0].float()
    assert not torch.allclose(out_moved[:, state], out[:, state])
    torch.testing.assert_close(out_moved[keep], out[keep])
    torch.testing.assert_close(mean(moved, tasks), mean(obs, tasks))


def test_checkpoint_records_the_vla_and_refuses_another(vla, labelled_meta, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    critic = critic_on(labelled_meta, vla["pi05"]).eval()
    critic.save_pretrained(tmp_path / "critic")
    saved = json.loads((tmp_path / "critic" / "config.json").read_text())
    assert saved["vla_path"] == str(vla["pi05"]) and saved["vla_fingerprint"] == critic.config.vla_fingerprint
    # The frozen prefix is hashed once; a dtype change (which changes its bytes) hashes it again.
    prefix = critic.model.obs_encoder.encoder.backbone
    assert prefix.fingerprint() is prefix.fingerprint()
    assert prefix.double().fingerprint() != critic.config.vla_fingerprint
    assert prefix.float().fingerprint() == critic.config.vla_fingerprint
    card = (tmp_path / "critic" / "README.md").read_text()
    assert f"the prefix of the VLA {vla['pi05']} (frozen, mean pooling)" in card
    reloaded = WCMRewardModel.from_pretrained(tmp_path / "critic").eval()
    batch = frames(2, 3, seed=1)
    assert torch.equal(reloaded.compute_reward(batch), critic.compute_reward(batch))

    # The same path now holds other weights: the critic is refused, naming the fix.
    changed = tmp_path / "changed_vla"
    shutil.copytree(vla["pi05"], changed)
    weights = load_file(changed / "model.safetensors")
    name = next(k for k in weights if k.endswith("weight") and weights[k].dim() == 2)
    weights[name] = weights[name] + 1e-3
    save_file(weights, changed / "model.safetensors")
    config = json.loads((tmp_path / "critic" / "config.json").read_text())
    (tmp_path / "critic" / "config.json").write_text(json.dumps({**config, "vla_path": str(changed)}))
    with pytest.raises(ValueError, match="fingerprint.*Pin --reward_model.vla_revision"):
        WCMRewardModel.from_pretrained(tmp_path / "critic")


@pytest.fixture(scope="module")
def prefix_cache(vla, labelled_dataset, tmp_path_factory) -> Path:
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.latents import CacheLatentsConfig, cache_latents

    before = dir_digest(labelled_dataset)
    out = tmp_path_factory.mktemp("vla_cache") / "toy_prefix"
    cfg = CacheLatentsConfig(
        DatasetSource("local/toy_returns", str(labelled_dataset)), out, vla_path=str(vla["pi05"]),
        output_repo_id="local/toy_prefix", batch_size=37,
    )  # fmt: skip
    path = cache_latents(cfg)
    assert dir_digest(labelled_dataset) == before
    return path


def test_cached_prefix_values_equal_live_values(vla, prefix_cache, labelled_dataset, labelled_meta):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    record = json.loads((prefix_cache / "meta" / "wcm_latents.json").read_text())
    assert record["kind"] == "vla_prefix" and record["latent_features"] == {"vla_prefix": "observation.latents.vla_prefix"}
    cache_meta = LeRobotDatasetMetadata("local/toy_prefix", root=prefix_cache)
    assert CAMERA not in cache_meta.features  # training never decodes an image
    cached_critic = critic_on(cache_meta, vla["pi05"]).eval()
    assert cached_critic.config.latent_features == {"vla_prefix": "observation.latents.vla_prefix"}
    live_critic = critic_on(labelled_meta, vla["pi05"]).eval()
    live_critic.load_state_dict(cached_critic.state_dict())

    k = cached_critic.config.n_obs_steps
    delta = {key: [i / 10 for i in range(1 - k, 1)] for key in ("observation.latents.vla_prefix", CAMERA, "observation.state")}
    cached = LeRobotDataset("local/toy_prefix", root=prefix_cache, delta_timestamps={kk: v for kk, v in delta.items() if kk != CAMERA})
    images = LeRobotDataset("local/toy_returns", root=labelled_dataset, delta_timestamps={kk: v for kk, v in delta.items() if "latents" not in kk})
    rows = [0, 5, 17, 40]
    collate = torch.utils.data.default_collate
    cached_batch, image_batch = collate([cached[i] for i in rows]), collate([images[i] for i in rows])
    v_cached = cached_critic.compute_reward(cached_batch)
    v_live = live_critic.compute_reward(image_batch)
    torch.testing.assert_close(v_cached, v_live, rtol=1e-4, atol=1e-5)
    assert v_cached.std() > 0


def test_a_cache_of_another_pooling_or_vla_is_refused(vla, prefix_cache):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/toy_prefix", root=prefix_cache)
    with pytest.raises(ValueError, match="mean pooling.*--reward_model.vla_pooling=mean"):
        critic_on(meta, vla["pi05"], vla_pooling="per_camera")
    with pytest.raises(ValueError, match="Stale latent cache"):
        critic_on(meta, vla["pi0"])
    with pytest.raises(ValueError, match="holds latents of the frozen vla_prefix encoder"):
        WCMRewardModel(WCMConfig(vision_encoder="cnn", device="cpu", text_encoder=None), dataset_meta=meta)


@pytest.mark.parametrize("policy_type", ["pi05", SMOLVLA])
def test_streaming_equals_full_windows(vla, labelled_meta, policy_type):
    critic = critic_on(labelled_meta, vla[policy_type]).eval()
    k = critic.config.n_obs_steps
    episode = frames(2, 6, seed=2)
    stream = StreamingCritic(critic, num_envs=2)
    streamed = [
        stream.step({CAMERA: episode[CAMERA][:, t], "observation.state": episode["observation.state"][:, t]}, episode["task"])
        for t in range(6)
    ]
    for t in range(k - 1, 6):
        window = {**episode, CAMERA: episode[CAMERA][:, t - k + 1 : t + 1], "observation.state": episode["observation.state"][:, t - k + 1 : t + 1]}
        torch.testing.assert_close(streamed[t], critic.compute_reward(window), rtol=1e-4, atol=1e-5)


@pytest.mark.slow
def test_lerobot_train_on_the_prefix_cache(vla, prefix_cache, tmp_path):
    """lerobot-train (through the tiny-π launcher) trains a critic over the cached prefix; the
    checkpoint loads with load_critic and reads images through the live prefix."""
    import subprocess

    from lerobot_wcm.critic.loading import load_critic

    out = tmp_path / "train"
    cmd = [
        sys.executable, str(TESTS / "tiny_models.py"), "lerobot-train", "--reward_model.type=wcm",
        "--dataset.repo_id=local/toy_prefix", f"--dataset.root={prefix_cache}", "--reward_model.device=cpu",
        "--reward_model.vision_encoder=vla_prefix", f"--reward_model.vla_path={vla['pi05']}",
        "--reward_model.dim_model=32", "--reward_model.n_heads=2", "--reward_model.sigreg_num_directions=64",
        f"--output_dir={out}", "--steps=20", "--batch_size=8", "--num_workers=0", "--log_freq=10",
        "--save_freq=20", "--seed=0",
    ]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "step:20" in proc.stderr
    critic, pre = load_critic(out)
    assert critic.config.latent_features == {"vla_prefix": "observation.latents.vla_prefix"}
    v = critic.compute_reward(pre(frames(2, critic.config.n_obs_steps, seed=3)))
    assert v.shape == (2,) and torch.isfinite(v).all()
