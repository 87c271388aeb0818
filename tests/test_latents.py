"""`cache-latents`: the round trip, training on the cache, and refusing a stale cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import dir_digest


@pytest.fixture(scope="module")
def cache(labelled_dataset, tiny_vit, tmp_path_factory) -> Path:
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.latents import CacheLatentsConfig, cache_latents

    before = dir_digest(labelled_dataset)
    out = tmp_path_factory.mktemp("latents") / "toy_latents"
    cfg = CacheLatentsConfig(
        dataset=DatasetSource("local/toy_returns", str(labelled_dataset)),
        vision_pretrained_name=str(tiny_vit),
        output_dir=out,
        output_repo_id="local/toy_latents",
        batch_size=17,  # not a divisor of the frame count: the last batch is partial
    )
    path = cache_latents(cfg)
    assert dir_digest(labelled_dataset) == before  # the input is untouched
    return path


def _meta(root: Path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata("local/cache", root=root)


def _critic(tower: Path, meta, **kw):
    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    torch.manual_seed(0)
    cfg = WCMConfig(
        vision_encoder="hf", vision_pretrained_name=str(tower), freeze_vision_encoder=True, text_encoder=None,
        dim_model=32, n_heads=2, sigreg_num_directions=64, device="cpu", **kw,
    )
    return WCMRewardModel(cfg, dataset_meta=meta)


def _batch(root: Path, meta, critic, pre=None) -> dict:
    """Preprocessed training windows of frames 0, 5, 40 and the third-to-last (episode starts and ends)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

    ds = LeRobotDataset("local/x", root=root, delta_timestamps=resolve_delta_timestamps(critic.config, meta))
    if pre is None:
        pre, _ = make_wcm_pre_post_processors(critic.config, dataset_stats=meta.stats)
    items = [ds[i] for i in (0, 5, 40, len(ds) - 3)]
    return pre(torch.utils.data.default_collate(items))


def test_cache_holds_the_towers_features_and_no_images(cache, labelled_dataset, tiny_vit):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_wcm.constants import RETURNS_META_FILE
    from lerobot_wcm.critic.encoders import HFVisionTower
    from lerobot_wcm.data.latents import read_latent_meta

    meta = _meta(cache)
    assert "observation.latents.top" in meta.features and "observation.images.top" not in meta.features
    assert (cache / RETURNS_META_FILE).read_text() == (labelled_dataset / RETURNS_META_FILE).read_text()
    tower = HFVisionTower(str(tiny_vit), freeze=True)
    record = read_latent_meta(cache)
    assert record["fingerprint"] == tower.fingerprint() and record["feature_dim"] == tower.feature_dim == 32
    assert record["cameras"]["observation.images.top"]["shape"] == [3, 32, 32]

    images = LeRobotDataset("local/toy_returns", root=labelled_dataset)
    latents = LeRobotDataset("local/cache", root=cache)
    assert len(images) == len(latents)
    rows = [0, 1, len(images) // 2, len(images) - 1]
    with torch.inference_mode():
        expected = tower(torch.stack([images[i]["observation.images.top"] for i in rows]))
    got = torch.stack([latents[i]["observation.latents.top"] for i in rows])
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-5)
    for i in rows:  # every other column is copied as it was
        assert torch.equal(latents[i]["return"], images[i]["return"])
        assert torch.equal(latents[i]["observation.state"], images[i]["observation.state"])


def test_critic_on_latents_equals_critic_on_images(cache, labelled_dataset, tiny_vit):
    """Same weights, same frames: the cached path gives the values and losses of the image path."""
    cached = _critic(tiny_vit, _meta(cache))
    assert cached.config.latent_features == {"observation.images.top": "observation.latents.top"}
    assert cached.config.camera_keys == ["observation.images.top"]  # inference still reads images
    image_meta = _meta(labelled_dataset)
    reference = _critic(tiny_vit, image_meta)
    reference.load_state_dict(cached.state_dict())

    b_cached, b_images = _batch(cache, _meta(cache), cached), _batch(labelled_dataset, image_meta, reference)
    assert "observation.images.top" not in b_cached
    cached.eval(), reference.eval()
    loss_c, logs_c = cached.forward(b_cached)
    loss_i, logs_i = reference.forward(b_images)
    torch.testing.assert_close(loss_c, loss_i, rtol=1e-4, atol=1e-5)
    assert logs_c.keys() == logs_i.keys()
    torch.testing.assert_close(cached.compute_reward(b_cached), reference.compute_reward(b_images), rtol=1e-4, atol=1e-5)
    # The critic trained on latents still reads raw camera frames (its tower is in its weights).
    torch.testing.assert_close(cached.compute_reward(b_images), cached.compute_reward(b_cached), rtol=1e-4, atol=1e-5)


def test_cache_from_another_tower_is_refused(cache, tmp_path):
    from tiny_models import save_tiny_vit

    other = save_tiny_vit(tmp_path / "other_vit", seed=1)
    with pytest.raises(ValueError, match="Stale latent cache"):
        _critic(other, _meta(cache))


def test_cache_needs_a_frozen_hf_critic(cache):
    from lerobot_wcm.critic.configuration_wcm import WCMConfig
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    with pytest.raises(ValueError, match="vision_pretrained_name="):
        WCMRewardModel(WCMConfig(text_encoder=None, device="cpu"), dataset_meta=_meta(cache))


def test_bad_cache_requests(cache, labelled_dataset, tiny_vit, tmp_path):
    from lerobot_wcm.data.dataset_io import DatasetSource
    from lerobot_wcm.data.latents import CacheLatentsConfig, cache_latents

    def run(root, **kw):
        cfg = CacheLatentsConfig(DatasetSource("local/x", str(root)), tmp_path / f"out{len(kw)}", str(tiny_vit), **kw)
        return cache_latents(cfg)

    with pytest.raises(ValueError, match="already a latent cache"):
        run(cache)
    with pytest.raises(ValueError, match="Fix --image_features"):
        run(labelled_dataset, image_features=["observation.images.wrist"])
    with pytest.raises(FileExistsError):
        cache_latents(CacheLatentsConfig(DatasetSource("local/x", str(labelled_dataset)), cache, str(tiny_vit)))
    missing = tmp_path / "no_such_tower"
    cfg = CacheLatentsConfig(DatasetSource("local/x", str(labelled_dataset)), tmp_path / "out_missing", str(missing))
    with pytest.raises(OSError, match="Cannot load the vision tower.*no_such_tower.*Fix --vision_pretrained_name"):
        cache_latents(cfg)
    assert not (tmp_path / "out_missing").exists()


def test_cached_latents_of_another_size_name_the_column(cache, tiny_vit):
    critic = _critic(tiny_vit, _meta(cache)).eval()
    batch = {"observation.latents.top": torch.rand(2, 3, 16), "observation.state": torch.zeros(2, 3, 2), "task": "reach the red target"}
    with pytest.raises(ValueError, match=r"observation\.latents\.top: .*\[32\], got \[2, 3, 16\].*cache-latents"):
        critic.compute_reward(batch)


def test_lerobot_train_on_the_cache(cache, labelled_dataset, tiny_vit, tmp_path):
    from conftest import lerobot_train

    from lerobot_wcm.data.latents import read_latent_meta

    out = tmp_path / "train"
    flags = ["--reward_model.vision_encoder=hf", f"--reward_model.vision_pretrained_name={tiny_vit}",
             "--reward_model.freeze_vision_encoder=true", "--reward_model.dim_model=32", "--reward_model.n_heads=2",
             "--batch_size=8"]
    lerobot_train("local/toy_latents", cache, out, 4, *flags)
    from lerobot_wcm.critic.loading import load_critic

    critic, pre = load_critic(out / "checkpoints" / "last" / "pretrained_model")
    assert critic.config.latent_features == {"observation.images.top": "observation.latents.top"}
    # The checkpoint carries the very tower that made the cache, so at inference the trained critic
    # reads camera frames and gives the values it gives on their cached latents.
    assert critic.model.obs_encoder.encoder.backbone.fingerprint() == read_latent_meta(cache)["fingerprint"]
    b_cached = _batch(cache, _meta(cache), critic, pre)
    b_images = _batch(labelled_dataset, _meta(labelled_dataset), critic, pre)
    assert "observation.images.top" not in b_cached and "observation.latents.top" not in b_images
    v_cached, v_images = critic.compute_reward(b_cached), critic.compute_reward(b_images)
    assert np.isfinite(v_images.numpy()).all() and not torch.allclose(v_images, v_images[0])  # not a constant critic
    torch.testing.assert_close(v_images, v_cached, rtol=1e-4, atol=1e-5)
