"""Model card, the upload at the huggingface_hub boundary, and loading by Hub repo id (offline cache).

HfApi is mocked at its boundary; each upload keeps exactly the files the real one would send, and
the critic is loaded back from a Hub cache entry holding those files only.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import torch
import yaml
from test_model import TASKS, make_batch, make_critic
from test_train import _batches

# Stats that are far from identity, so a normaliser that lost them would show.
STATS = {
    "observation.state": {"mean": torch.tensor([0.5, -1.0, 2.0, 0.0]), "std": torch.tensor([2.0, 0.5, 1.0, 4.0])},
    "action": {"mean": torch.tensor([0.1, -0.2]), "std": torch.tensor([0.3, 3.0])},
}


def make_pushable_critic(**kw: Any):
    """The test critic built as lerobot-train builds one: with its dataset's stats."""
    from lerobot_wcm.critic.modeling_wcm import WCMRewardModel

    config = make_critic(**kw).config
    torch.manual_seed(0)
    return WCMRewardModel(config, dataset_stats=STATS).eval()


@dataclass
class FakeHub:
    created: list[str] = field(default_factory=list)
    uploads: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    folders: list[Path] = field(default_factory=list)  # one copy per upload_folder call

    @property
    def files(self) -> set[str]:
        """Names in the last upload."""
        return {p.relative_to(self.folders[-1]).as_posix() for p in self.folders[-1].rglob("*") if p.is_file()}


@pytest.fixture
def hub(tmp_path, monkeypatch) -> FakeHub:
    """HfApi.create_repo/upload_folder mocked; each upload keeps exactly the files it would send."""
    from huggingface_hub import HfApi
    from huggingface_hub.utils import filter_repo_objects

    rec = FakeHub()

    def create_repo(self, repo_id, **kw):
        rec.created.append(repo_id)
        return SimpleNamespace(repo_id=repo_id)

    def upload_folder(self, *, repo_id, folder_path, allow_patterns=None, ignore_patterns=None, **kw):
        # Copy out now (the folder is a TemporaryDirectory), filtered as the real upload filters.
        src, dst = Path(folder_path), tmp_path / f"upload_{len(rec.folders)}"
        names = [p.relative_to(src).as_posix() for p in src.rglob("*") if p.is_file()]
        for name in filter_repo_objects(names, allow_patterns=allow_patterns, ignore_patterns=ignore_patterns):
            (dst / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src / name, dst / name)
        rec.folders.append(dst)
        rec.uploads.append((repo_id, {**kw, "allow_patterns": allow_patterns}))
        return SimpleNamespace(repo_url=SimpleNamespace(url=f"https://huggingface.co/{repo_id}"))

    monkeypatch.setattr(HfApi, "create_repo", create_repo)
    monkeypatch.setattr(HfApi, "upload_folder", upload_folder)
    return rec


def serve_offline(files: Path, tmp_path: Path, repo_id: str, monkeypatch) -> None:
    """Make repo_id resolve, offline, to a Hub cache entry holding exactly `files`."""
    import huggingface_hub.constants as hf_constants

    commit = "0" * 40
    repo_dir = tmp_path / "hub" / f"models--{repo_id.replace('/', '--')}"
    shutil.copytree(files, repo_dir / "snapshots" / commit)
    (repo_dir / "refs").mkdir(parents=True)
    (repo_dir / "refs" / "main").write_text(commit)
    monkeypatch.setattr(hf_constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr(hf_constants, "HF_HUB_OFFLINE", True)


def assert_has_processor_files(files: set[str], folder: Path) -> None:
    """Both processor configs and every state file the preprocessor config names."""
    assert {"policy_preprocessor.json", "policy_postprocessor.json"} <= files
    steps = json.loads((folder / "policy_preprocessor.json").read_text())["steps"]
    state_files = {s["state_file"] for s in steps if "state_file" in s}
    assert state_files and state_files <= files  # the normaliser's stats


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
    assert wcm["value_head"] == "mse" and "| Value head | MSE on the normalised return |" in card.text
    categorical = render_model_card(make_critic(value_head="categorical", value_bins=51).config)
    assert "| Value head | categorical, 51 bins over [-1, 1]" in categorical.text


def test_push_critic_uploads_what_load_critic_needs(trained, labelled_dataset, hub, tmp_path, monkeypatch):
    from lerobot_wcm.critic.hub import push_critic
    from lerobot_wcm.critic.loading import load_critic

    critic, pre = load_critic(trained)  # a lerobot-train checkpoint: real stats and features
    url = push_critic(critic, "me/wcm")
    assert url == "https://huggingface.co/me/wcm" and hub.created == ["me/wcm"]
    assert_has_processor_files(hub.files, hub.folders[-1])
    serve_offline(hub.folders[-1], tmp_path, "me/wcm", monkeypatch)
    loaded, loaded_pre = load_critic("me/wcm")
    raw = _batches(critic, labelled_dataset, n=1)[0]
    a, b = pre(dict(raw)), loaded_pre(dict(raw))
    for key in ("observation.state", "action"):
        assert torch.equal(a[key], b[key])
    assert not torch.allclose(b["observation.state"], raw["observation.state"])  # it did normalise
    assert torch.equal(loaded.compute_reward(b), critic.compute_reward(a))
    # The loaded critic keeps its processors, so it can be pushed on again.
    assert loaded.preprocessor is loaded_pre and loaded.postprocessor is not None


def test_push_to_hub_carries_the_processors(hub, tmp_path, monkeypatch):
    from lerobot_wcm.critic.loading import load_critic

    critic = make_pushable_critic(repo_id="me/wcm", dataset_repo_id="me/toy_returns")
    critic.push_to_hub("me/wcm")  # HubMixin: save_pretrained + upload_folder, no allow_patterns
    assert {"model.safetensors", "config.json", "README.md"} <= hub.files
    assert_has_processor_files(hub.files, hub.folders[-1])
    assert 'load_critic("me/wcm")' in (hub.folders[-1] / "README.md").read_text()
    serve_offline(hub.folders[-1], tmp_path, "me/wcm", monkeypatch)
    loaded, loaded_pre = load_critic("me/wcm")
    raw = make_batch(critic)
    a, b = critic.preprocessor(dict(raw)), loaded_pre(dict(raw))
    for key in ("observation.state", "action"):
        assert torch.equal(a[key], b[key])
        expected = (raw[key] - STATS[key]["mean"]) / STATS[key]["std"]
        assert torch.allclose(b[key], expected, atol=1e-5), key
    assert torch.equal(loaded.compute_reward(b), critic.compute_reward(a))


def test_push_model_to_hub_uploads_weights_config_processors_and_card(hub):
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    critic = make_pushable_critic(repo_id="me/wcm", push_to_hub=True, dataset_repo_id="me/toy_returns")
    cfg = TrainPipelineConfig(dataset=DatasetConfig(repo_id="me/toy_returns"), reward_model=critic.config)
    # The exact call lerobot-train 0.6.1 makes at the end of training.
    critic.push_model_to_hub(cfg, state_dict=None, dataset_meta=None)
    assert hub.created == ["me/wcm"] and [r for r, _ in hub.uploads] == ["me/wcm"]
    assert {"model.safetensors", "config.json", "README.md", "train_config.json"} <= hub.files
    assert_has_processor_files(hub.files, hub.folders[-1])
    assert "*.safetensors" in hub.uploads[-1][1]["allow_patterns"]
    assert not any(re.search(r"\.(bin|pt|pth|pkl)$", n) for n in hub.files)
    assert "me/toy_returns" in (hub.folders[-1] / "README.md").read_text()


def test_a_critic_without_processors_refuses_to_push(hub):
    from lerobot_wcm.critic.hub import push_critic

    critic = make_critic(repo_id="me/wcm")  # built in Python without dataset stats
    assert critic.preprocessor is None
    pushes = (
        lambda: push_critic(critic, "me/wcm"),
        lambda: critic.push_to_hub("me/wcm"),  # HubMixin
        lambda: critic.push_model_to_hub(None),  # lerobot-train's call
    )
    for push in pushes:
        with pytest.raises(ValueError, match=r"no pre/post-processors.*dataset_stats=meta\.stats"):
            push()
    assert hub.created == [] and hub.uploads == []  # refused before any repo was created


def test_push_without_repo_id_is_a_clear_error():
    critic = make_critic()
    with pytest.raises(ValueError, match="repo_id"):
        critic.push_model_to_hub(None)


def test_loading_an_absent_repo_offline_names_it(tmp_path, monkeypatch):
    from huggingface_hub.errors import LocalEntryNotFoundError

    from lerobot_wcm.critic.loading import load_critic

    (tmp_path / "empty").mkdir()
    serve_offline(tmp_path / "empty", tmp_path, "me/other", monkeypatch)
    # huggingface_hub's own LocalEntryNotFoundError names neither the repo nor what was tried.
    with pytest.raises(FileNotFoundError, match=r"'me/absent' is neither a local critic folder.*HF_HUB_OFFLINE") as exc:
        load_critic("me/absent")
    assert isinstance(exc.value.__cause__, LocalEntryNotFoundError)


def test_a_repo_pushed_without_processors_is_a_clear_error(tmp_path, monkeypatch):
    from lerobot_wcm.critic.loading import load_critic

    # What push_critic uploaded before processors were: weights, config and card only.
    make_critic().save_pretrained(tmp_path / "old_upload")
    serve_offline(tmp_path / "old_upload", tmp_path, "me/old", monkeypatch)
    with pytest.raises(FileNotFoundError, match=r"'me/old' holds a WCM critic but not its processors.*push_critic"):
        load_critic("me/old")
