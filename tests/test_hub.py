"""Model card, the upload at the huggingface_hub boundary, and loading by Hub repo id (offline cache)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from test_model import TASKS, make_batch, make_critic


def test_card_has_metadata_and_a_usage_snippet():
    from lerobot_wcm.critic.hub import render_model_card

    critic = make_critic(lambda_pred=0.3, eta_sigreg=0.09, n_obs_steps=5)
    card = render_model_card(critic.config, dataset_repo_id="me/toy_returns", repo_id="me/wcm")
    # CPU demo critics have no Hub dataset; the card still renders.
    assert "library_name: lerobot" in str(render_model_card(critic.config))
    meta = yaml.safe_load(str(card).split("---")[1])
    assert meta["library_name"] == "lerobot" and meta["datasets"] == ["me/toy_returns"]
    assert {"wcm", "lerobot", "reward-model", "robotics"} <= set(meta["tags"])
    wcm = meta["wcm"]
    assert (wcm["n_obs_steps"], wcm["lambda_pred"], wcm["eta_sigreg"]) == (5, 0.3, 0.09)
    assert wcm["encoder"] == "cnn (from scratch)"
    assert wcm["return_definition"]["gamma"] == 1.0 and set(wcm["return_definition"]["c_fail"]) == set(TASKS)
    assert 'load_critic("me/wcm")' in card.text
    assert "| reach the red target | 10 | -20 | 0 |" in card.text


def _snapshot(critic, tmp_path: Path, repo_id: str) -> Path:
    """Lay out a Hub cache entry for repo_id exactly as huggingface_hub does after a download."""
    from lerobot_wcm.critic.processor_wcm import make_wcm_pre_post_processors

    commit = "0" * 40
    repo_dir = tmp_path / "hub" / f"models--{repo_id.replace('/', '--')}"
    snap = repo_dir / "snapshots" / commit
    critic.save_pretrained(snap)
    pre, _ = make_wcm_pre_post_processors(critic.config, dataset_stats=None)
    pre.save_pretrained(snap)
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(commit)
    return tmp_path / "hub"


def test_load_by_repo_id_goes_through_the_hub_download_path(tmp_path, monkeypatch):
    import huggingface_hub.constants as hf_constants

    from lerobot_wcm.critic.loading import load_critic

    critic = make_critic()
    cache = _snapshot(critic, tmp_path, "me/wcm")
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", True)
    loaded, pre = load_critic("me/wcm")
    batch = make_batch(critic)
    assert torch.equal(loaded.compute_reward(batch), critic.compute_reward(batch))
    with pytest.raises(Exception):  # noqa: B017  (a repo that is not in the cache cannot load offline)
        load_critic("me/absent")


def test_push_uploads_safetensors_config_and_card(tmp_path, monkeypatch):
    from huggingface_hub import HfApi
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    uploaded: dict[str, Path] = {}
    calls = {}

    def create_repo(self, repo_id, **kw):
        calls["create_repo"] = (repo_id, kw)
        return type("R", (), {"repo_id": repo_id})()

    def upload_folder(self, repo_id, folder_path, **kw):
        calls["upload_folder"] = (repo_id, kw)
        dst = tmp_path / "uploaded"
        shutil.copytree(folder_path, dst)
        uploaded.update({p.name: p for p in dst.iterdir()})
        return type("C", (), {"repo_url": type("U", (), {"url": f"https://huggingface.co/{repo_id}"})()})()

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    critic = make_critic(repo_id="me/wcm", push_to_hub=True, dataset_repo_id="me/toy_returns")
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="me/toy_returns"), reward_model=critic.config)
    # The exact call lerobot-train 0.6.1 makes at the end of training.
    critic.push_model_to_hub(cfg, state_dict=None, dataset_meta=None)
    assert calls["create_repo"][0] == "me/wcm" and calls["upload_folder"][0] == "me/wcm"
    assert {"model.safetensors", "config.json", "README.md", "train_config.json"} <= set(uploaded)
    assert "*.safetensors" in calls["upload_folder"][1]["allow_patterns"]
    assert not any(re.search(r"\.(bin|pt|pth|pkl)$", n) for n in uploaded)
    assert "me/toy_returns" in uploaded["README.md"].read_text()
    # The generic HubMixin.push_to_hub path carries the same card.
    shutil.rmtree(tmp_path / "uploaded")
    uploaded.clear()
    critic.push_to_hub("me/wcm")
    assert {"model.safetensors", "config.json", "README.md"} <= set(uploaded)
    assert 'load_critic("me/wcm")' in uploaded["README.md"].read_text()


def test_push_without_repo_id_is_a_clear_error():
    critic = make_critic()
    with pytest.raises(ValueError, match="repo_id"):
        critic.push_model_to_hub(None)
