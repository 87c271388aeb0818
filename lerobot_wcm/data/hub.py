"""Publish a dataset that a lerobot-wcm tool wrote, with a card that says what the tool added.

    lerobot-wcm push-dataset --root=PATH --repo_id=user/name [--private=true] [--tags='[a,b]']

Every dataset tool (`make-dataset`, `label-returns`, `label-advantages`, `cache-latents`,
`collect-rollouts`) takes the same `--push_to_hub=true [--private=true] [--tags=...]` flags
(`HubFlags`) and publishes its output with `push_dataset` once the local copy is complete. The
upload is LeRobot's own `LeRobotDataset.push_to_hub`; its card carries, as the description, the
WCM part rendered from `hub_cards/wcm_dataset.md` and the dataset's `meta/wcm_*.json` records: the
source dataset, the columns added and their meaning, the return definition, the advantage settings
and critic, the latent tower's fingerprint, and the command that made each step.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from lerobot_wcm.constants import (
    ADVANTAGES_META_FILE,
    ALL_EPISODE_KINDS,
    GENERATION_META_FILE,
    LATENTS_META_FILE,
    RETURNS_META_FILE,
    ROLLOUTS_META_FILE,
)
from lerobot_wcm.data.dataset_io import read_record

logger = logging.getLogger(__name__)

CARD_TEMPLATE = "wcm_dataset.md"
# Record name in the card template -> its file. An advantages copy also holds its source's
# returns record (write_modified_copy carries the records along), so a card describes the chain.
RECORDS = {
    "generation": GENERATION_META_FILE,
    "rollouts": ROLLOUTS_META_FILE,
    "returns": RETURNS_META_FILE,
    "advantages": ADVANTAGES_META_FILE,
    "latents": LATENTS_META_FILE,
}
WHAT = {
    "generation": "generated episodes of several kinds",
    "rollouts": "a policy's rollouts",
    "returns": "per-frame returns",
    "advantages": "a critic's values and advantages",
    "latents": "a frozen vision tower's latents",
}
BASE_TAGS = ("lerobot", "wcm", "robotics")


@dataclass(kw_only=True)
class HubFlags:
    """The flags with which a dataset tool publishes its output (keyword-only, so every tool's
    config can inherit them after its own required fields)."""

    # Publish the new copy under its repo_id once it is complete (LeRobotDataset.push_to_hub).
    push_to_hub: bool = False
    # Create the repo as private (None: the Hub's default for its owner).
    private: bool | None = None
    # Extra tags for the card, next to lerobot, wcm and robotics.
    tags: list[str] | None = None


def read_records(root: str | Path) -> dict[str, dict]:
    """The dataset's lerobot-wcm records that exist, by name (see RECORDS)."""
    records = {name: read_record(root, path) for name, path in RECORDS.items()}
    return {name: record for name, record in records.items() if record is not None}


def _base_dataset(records: dict[str, dict]) -> str | None:
    """The dataset this copy was made from: the source named by its earliest labelling step."""
    for name in ("returns", "latents", "advantages"):
        if name in records and records[name].get("source_dataset"):
            return records[name]["source_dataset"]
    merged = records.get("rollouts", {}).get("merged_with")
    return merged.get("repo_id") if merged else None


def dataset_description(root: str | Path, repo_id: str) -> str:
    """The WCM part of the dataset card (markdown), from the dataset's records."""
    import jinja2

    records = read_records(root)
    if "returns" in records:
        records["returns"] = {**records["returns"], "tasks": sorted(records["returns"]["definition"]["raw_min"])}
    critic = records.get("advantages", {}).get("critic")
    template = files("lerobot_wcm.hub_cards").joinpath(CARD_TEMPLATE).read_text(encoding="utf-8")
    return jinja2.Template(template, trim_blocks=True, lstrip_blocks=True).render(
        repo_id=repo_id,
        base_dataset=_base_dataset(records),
        what=", ".join(WHAT[name] for name in RECORDS if name in records) or "a LeRobotDataset",
        episode_kinds=list(ALL_EPISODE_KINDS),
        # A Hub id, not a local folder: the card can link to it.
        critic_is_hub=bool(critic) and not os.path.exists(critic) and critic.count("/") == 1,
        **records,
    ).strip()


def push_dataset(root: str | Path, repo_id: str, private: bool | None = None, tags: list[str] | None = None) -> str:
    """Publish the local dataset at `root` as `repo_id`, with its card; return the repo URL.

    The local copy is only read. A failed upload (no token, no network) raises an error that
    says how to retry with `lerobot-wcm push-dataset`.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).expanduser().resolve()
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"{root} is not a LeRobotDataset (no meta/info.json); pass the output folder of a tool.")
    dataset = LeRobotDataset(repo_id, root=root)
    retry = f"lerobot-wcm push-dataset --root={root} --repo_id={repo_id}"
    try:
        dataset.push_to_hub(
            tags=sorted({*BASE_TAGS, *(tags or [])}),
            private=private,
            dataset_description=dataset_description(root, repo_id),
        )
    except Exception as e:
        raise RuntimeError(
            f"Publishing {root} as {repo_id} on the Hub failed: {type(e).__name__}: {e}. The local dataset is "
            f"complete and unchanged; once you are logged in (`hf auth login`) and online, retry with:\n  {retry}"
        ) from e
    url = f"https://huggingface.co/datasets/{repo_id}"
    logger.info("Dataset published: %s", url)
    return url


def publish(flags: HubFlags, root: str | Path, repo_id: str) -> str | None:
    """`push_dataset` when the tool was asked to (`--push_to_hub=true`); the URL, or None."""
    return push_dataset(root, repo_id, flags.private, flags.tags) if flags.push_to_hub else None


@dataclass
class PushDatasetConfig:
    # The local dataset, as a tool wrote it (its --output_dir).
    root: Path
    # The Hub repo to publish it as.
    repo_id: str
    private: bool | None = None
    tags: list[str] | None = None


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(PushDatasetConfig, args=argv)
    print(f"Published: {push_dataset(cfg.root, cfg.repo_id, cfg.private, cfg.tags)}")
