"""`lerobot-wcm cache-latents`: run a frozen vision tower once over a dataset and write its latents.

    lerobot-wcm cache-latents --dataset.repo_id=user/data_returns [--dataset.root=PATH] \
        --vision_pretrained_name=facebook/dinov2-small --output_dir=PATH [--output_repo_id=...] \
        [--image_features='[observation.images.top]'] [--keep_images=false] [--batch_size=64]

The copy holds one float32 column `observation.latents.<camera>` per camera (the tower's pooled
features; the critic's learned projection is applied at training time) and, by default, no image
columns, so that training never decodes an image. `meta/wcm_latents.json` records the tower's
name and fingerprint (a hash of its weights and preprocessing). A critic trained on the copy with
`--reward_model.vision_encoder=hf --reward_model.vision_pretrained_name=<same tower>
--reward_model.freeze_vision_encoder=true` reads the latents instead of the images; any other
encoder is refused, so a stale cache can never be trained on silently. The trained critic keeps
the tower, so at inference it reads camera images like any other critic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_wcm.constants import IMAGES_PREFIX, LATENTS_META_FILE, LATENTS_PREFIX
from lerobot_wcm.data.dataset_io import DatasetSource, check_output_dir, read_record, write_modified_copy
from lerobot_wcm.data.hub import HubFlags, publish

logger = logging.getLogger(__name__)

def latent_key(camera_key: str) -> str:
    """`observation.images.top` -> `observation.latents.top`. The `observation.` prefix is what
    makes LeRobot window the column with the critic's observation delta indices."""
    return LATENTS_PREFIX + camera_key.removeprefix(IMAGES_PREFIX)


@dataclass
class CacheLatentsConfig(HubFlags):
    dataset: DatasetSource
    # Hub id or local path of the frozen vision tower (the critic's vision_pretrained_name).
    vision_pretrained_name: str
    # Where the copy is written (must not exist).
    output_dir: Path
    # repo_id of the copy; defaults to "<repo_id>_latents".
    output_repo_id: str | None = None
    # Cameras to encode; None means every camera of the dataset.
    image_features: list[str] | None = None
    # Keep the image columns next to the latents (a bigger copy that can still train image critics).
    keep_images: bool = False
    batch_size: int = 64
    num_workers: int = 0
    # "cpu", "cuda", "mps"; None picks cuda when available.
    device: str | None = None


def read_latent_meta(root: str | Path) -> dict | None:
    return read_record(root, LATENTS_META_FILE)


def cache_latents(cfg: CacheLatentsConfig) -> Path:
    """Encode every frame of every camera once and write the copy; return its path."""
    import torch
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from lerobot_wcm.critic.encoders import HFVisionTower

    meta = LeRobotDatasetMetadata(cfg.dataset.repo_id, root=cfg.dataset.root, revision=cfg.dataset.revision)
    check_output_dir(cfg.output_dir, [meta.root])
    if read_latent_meta(meta.root) is not None:
        raise ValueError(f"Dataset at {meta.root} is already a latent cache; cache the original image dataset.")
    cameras = list(cfg.image_features) if cfg.image_features is not None else list(meta.camera_keys)
    unknown = [c for c in cameras if c not in meta.camera_keys]
    if unknown or not cameras:
        raise ValueError(
            f"Cameras {unknown or cameras} are not image/video features of the dataset; it has "
            f"{meta.camera_keys}. Fix --image_features."
        )
    if meta.total_frames == 0:
        raise ValueError(f"Dataset at {meta.root} has no frames; there is nothing to encode.")
    not_rgb = {c: _chw(meta.features[c]) for c in cameras if _chw(meta.features[c])[0] != 3}
    if not_rgb:
        raise ValueError(
            f"Cameras {not_rgb} ([C, H, W]) are not RGB; a pretrained vision tower reads 3 channels. "
            "Leave them out with --image_features."
        )

    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        tower = HFVisionTower(cfg.vision_pretrained_name, freeze=True).to(device).eval()
    except OSError as e:
        raise OSError(
            f"Cannot load the vision tower {cfg.vision_pretrained_name!r}: it is neither a local folder "
            "with a Hugging Face checkpoint nor reachable on the Hub (offline, gated or misspelt). "
            f"Fix --vision_pretrained_name. ({e})"
        ) from e
    dataset = LeRobotDataset(cfg.dataset.repo_id, root=meta.root, revision=cfg.dataset.revision)
    index = np.asarray(dataset.hf_dataset.with_format("numpy")["index"]).reshape(-1)
    if not np.array_equal(index, np.arange(len(index))):
        # modify_features slices new columns in row order; `index` is where each frame goes.
        raise ValueError(f"Dataset at {meta.root} has non-contiguous frame indices; re-save it with LeRobot first.")
    latents = {c: np.empty((len(index), tower.feature_dim), dtype=np.float32) for c in cameras}
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, num_workers=cfg.num_workers)
    with torch.inference_mode():
        for batch in tqdm(loader, desc="Encoding frames", unit="batch"):
            rows = batch["index"].numpy().reshape(-1)
            for c in cameras:
                latents[c][rows] = tower(batch[c].to(device)).float().cpu().numpy()
    if not all(np.isfinite(v).all() for v in latents.values()):
        raise FloatingPointError(f"Tower {cfg.vision_pretrained_name} produced NaN/inf features.")

    add = {
        latent_key(c): (latents[c], {"dtype": "float32", "shape": [tower.feature_dim], "names": None}) for c in cameras
    }
    record = {
        "encoder": cfg.vision_pretrained_name,
        "fingerprint": tower.fingerprint(),
        "feature_dim": tower.feature_dim,
        "source_dataset": cfg.dataset.repo_id,
        # The cameras as the critic sees them at inference ([C, H, W]), and their latent columns.
        "cameras": {c: {"latent_key": latent_key(c), "shape": _chw(meta.features[c])} for c in cameras},
    }
    repo_id = cfg.output_repo_id or f"{cfg.dataset.repo_id}_latents"
    remove = None if cfg.keep_images else cameras
    write_modified_copy(dataset, cfg.output_dir, repo_id, add=add, remove=remove, records={LATENTS_META_FILE: record})
    logger.info("Cached %d frames x %d camera(s) -> %s", len(index), len(cameras), cfg.output_dir)
    out = Path(cfg.output_dir).resolve()
    publish(cfg, out, repo_id)
    return out


def _chw(feature: dict) -> list[int]:
    h, w, c = feature["shape"]  # LeRobot stores images as [H, W, C]
    return [c, h, w]


def apply_latent_cache(config: Any, dataset_meta: Any) -> None:
    """Point a fresh critic's config at the latent columns of a cache dataset (no-op otherwise).

    The latent columns leave `input_features` (they must not be normalised as state), and the
    cameras come back as the visual features the critic reads at inference.
    """
    from lerobot.configs import FeatureType, PolicyFeature

    record = read_latent_meta(dataset_meta.root)
    if record is None:
        return
    if config.vision_encoder != "hf" or not config.freeze_vision_encoder:
        raise ValueError(
            f"Dataset at {dataset_meta.root} holds latents of the frozen tower {record['encoder']!r}, not images. "
            f"Train with --reward_model.vision_encoder=hf --reward_model.vision_pretrained_name={record['encoder']} "
            "--reward_model.freeze_vision_encoder=true, or train on the image dataset."
        )
    cameras = record["cameras"]
    wanted = config.image_features if config.image_features is not None else list(cameras)
    missing = [c for c in wanted if c not in cameras]
    if missing:
        raise ValueError(f"Cameras {missing} have no latents in this cache (it has {list(cameras)}).")
    config.latent_features = {c: cameras[c]["latent_key"] for c in wanted}
    for c, info in cameras.items():
        config.input_features.pop(info["latent_key"], None)
        config.input_features[c] = PolicyFeature(type=FeatureType.VISUAL, shape=tuple(info["shape"]))


def check_latent_cache(tower: Any, dataset_meta: Any) -> None:
    """Refuse a cache made by another tower than the critic's (compared by fingerprint)."""
    record = read_latent_meta(dataset_meta.root)
    if record is None:
        return
    fingerprint = tower.fingerprint()
    if fingerprint != record["fingerprint"]:
        raise ValueError(
            f"Stale latent cache at {dataset_meta.root}: it was made by {record['encoder']!r} (fingerprint "
            f"{record['fingerprint'][:12]}), but the critic's tower has fingerprint {fingerprint[:12]}. "
            "Re-run `lerobot-wcm cache-latents` with the critic's vision_pretrained_name, or train on the image dataset."
        )


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(CacheLatentsConfig, args=argv)
    path = cache_latents(cfg)
    print(f"Latent cache written to {path}")
