"""Publishing a tool's dataset on the Hub: the files and card that reach HfApi (no network), and a
failed upload that leaves the local copy intact and can be retried with `push-dataset`."""

from __future__ import annotations

import fnmatch
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import dir_digest


class FakeHub:
    """HfApi at its boundary: records what would be uploaded, and can fail like a network error."""

    def __init__(self, monkeypatch, fail: bool = False):
        from huggingface_hub import HfApi, repocard

        self.fail, self.repos, self.files, self.cards = fail, [], {}, {}
        monkeypatch.setattr(HfApi, "create_repo", self.create_repo)
        monkeypatch.setattr(HfApi, "upload_folder", self.upload_folder)
        monkeypatch.setattr(HfApi, "create_tag", lambda *a, **k: None)
        monkeypatch.setattr(HfApi, "delete_tag", lambda *a, **k: None)
        # The card goes through repocard's own upload_file and is validated online first.
        monkeypatch.setattr(repocard, "upload_file", self.upload_card)
        monkeypatch.setattr(repocard.RepoCard, "validate", lambda *a, **k: None)

    def create_repo(self, repo_id, repo_type=None, private=None, exist_ok=False, **_):
        if self.fail:
            from huggingface_hub.errors import LocalTokenNotFoundError

            raise LocalTokenNotFoundError("Token is required (write-access action) but no token found.")
        self.repos.append((repo_id, repo_type, private))

    def upload_folder(self, repo_id, folder_path, repo_type=None, ignore_patterns=(), allow_patterns=None, **_):
        root = Path(folder_path)
        for path in sorted(p for p in root.rglob("*") if p.is_file()):
            rel = path.relative_to(root).as_posix()
            if any(rel.startswith(pat) or fnmatch.fnmatch(rel, pat) for pat in ignore_patterns or ()):
                continue
            self.files[(repo_id, repo_type, rel)] = path.read_bytes()

    def upload_card(self, path_or_fileobj, path_in_repo, repo_id, repo_type=None, **_):
        self.cards[(repo_id, repo_type, path_in_repo)] = Path(path_or_fileobj).read_text()


def _front_matter(card: str) -> dict:
    _, yaml_text, _ = card.split("---", 2)
    return yaml.safe_load(yaml_text)


def test_push_uploads_exactly_the_dataset_and_its_card(advantages, monkeypatch):
    from lerobot_wcm.data.hub import push_dataset

    hub = FakeHub(monkeypatch)
    before = dir_digest(advantages)
    url = push_dataset(advantages, "me/toy_adv", private=True, tags=["toy"])
    assert url == "https://huggingface.co/datasets/me/toy_adv"
    assert hub.repos == [("me/toy_adv", "dataset", True)]
    local = {p.relative_to(advantages).as_posix() for p in advantages.rglob("*") if p.is_file()}
    assert {rel for (_, _, rel) in hub.files} == local
    assert {(r, t) for (r, t, _) in hub.files} == {("me/toy_adv", "dataset")}
    assert list(hub.cards) == [("me/toy_adv", "dataset", "README.md")]
    assert dir_digest(advantages) == before  # the local copy is only read

    card = hub.cards[("me/toy_adv", "dataset", "README.md")]
    meta = _front_matter(card)
    assert {"lerobot", "wcm", "robotics", "toy"} <= set(meta["tags"])
    assert meta["task_categories"] == ["robotics"]
    # What was added, with its settings: both labelling steps of the chain are described.
    for column in ("`return`", "`reward`", "`episode_success`", "`value`", "`advantage`", "`advantage_positive`"):
        assert column in card, column
    assert "A copy of [`local/toy`]" in card  # the base dataset the returns were labelled from
    assert "5-step advantage" in card and "reach the red target" in card
    assert "C_fail" in card and "γ = 1.0" in card


def test_card_names_the_command_that_made_each_step(advantages):
    from lerobot_wcm.data.dataset_io import read_record
    from lerobot_wcm.data.hub import dataset_description

    text = dataset_description(advantages, "me/toy_adv")
    for rel in ("meta/wcm_returns.json", "meta/wcm_advantages.json"):
        command = read_record(advantages, rel)["command"]
        assert command and command in text


def test_a_failed_push_keeps_the_dataset_and_says_how_to_retry(labelled_dataset, tmp_path, monkeypatch):
    from lerobot_wcm.cli import main

    local = tmp_path / "toy_returns"
    shutil.copytree(labelled_dataset, local)
    before = dir_digest(local)
    FakeHub(monkeypatch, fail=True)
    retry = rf"LocalTokenNotFoundError.*unchanged.*\n  lerobot-wcm push-dataset --root={local} --repo_id=me/toy$"
    with pytest.raises(RuntimeError, match=retry):
        main(["push-dataset", f"--root={local}", "--repo_id=me/toy"])
    assert dir_digest(local) == before

    hub = FakeHub(monkeypatch)
    main(["push-dataset", f"--root={local}", "--repo_id=me/toy"])
    assert ("me/toy", "dataset", "README.md") in hub.cards
    assert ("me/toy", "dataset", "meta/wcm_returns.json") in hub.files


def test_push_refuses_a_folder_that_is_not_a_dataset(tmp_path):
    from lerobot_wcm.data.hub import push_dataset

    with pytest.raises(FileNotFoundError, match="not a LeRobotDataset"):
        push_dataset(tmp_path, "me/x")


def test_every_dataset_tool_takes_the_push_flags():
    from lerobot_wcm.data.advantages import LabelAdvantagesConfig
    from lerobot_wcm.data.datagen.metaworld import MetaWorldGenConfig
    from lerobot_wcm.data.datagen.toy import ToyGenConfig
    from lerobot_wcm.data.hub import HubFlags
    from lerobot_wcm.data.label_returns import LabelReturnsConfig
    from lerobot_wcm.data.latents import CacheLatentsConfig
    from lerobot_wcm.rl.rollouts import CollectRolloutsConfig

    for cls in (LabelReturnsConfig, LabelAdvantagesConfig, CacheLatentsConfig, ToyGenConfig, MetaWorldGenConfig, CollectRolloutsConfig):
        assert issubclass(cls, HubFlags), cls


def test_a_tool_publishes_its_output_once_complete_and_a_failure_keeps_it(toy_dataset, tmp_path, monkeypatch):
    from lerobot_wcm.cli import main

    flags = [f"--dataset.root={toy_dataset}", "--dataset.repo_id=local/toy", "--push_to_hub=true", "--tags=[toy]"]
    hub = FakeHub(monkeypatch)
    main(["label-returns", *flags, f"--output_dir={tmp_path / 'a'}", "--output_repo_id=me/toy_returns"])
    assert hub.repos == [("me/toy_returns", "dataset", None)]
    assert ("me/toy_returns", "dataset", "meta/wcm_returns.json") in hub.files
    card = hub.cards[("me/toy_returns", "dataset", "README.md")]
    assert "toy" in _front_matter(card)["tags"] and "### Returns (`label-returns`)" in card

    FakeHub(monkeypatch, fail=True)
    with pytest.raises(RuntimeError, match="lerobot-wcm push-dataset"):
        main(["label-returns", *flags, f"--output_dir={tmp_path / 'b'}", "--output_repo_id=me/toy_returns"])
    assert (tmp_path / "b" / "meta" / "wcm_returns.json").is_file()  # written completely, before the push
    assert dir_digest(tmp_path / "b").keys() == dir_digest(tmp_path / "a").keys()
