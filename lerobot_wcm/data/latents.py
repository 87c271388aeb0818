"""`lerobot-wcm cache-latents`: run a frozen encoder once over a dataset and write its latents.

    lerobot-wcm cache-latents --dataset.repo_id=user/data_returns [--dataset.root=PATH] \
        --vision_pretrained_name=facebook/dinov2-small --output_dir=PATH [--output_repo_id=...] \
        [--image_features='[observation.images.top]'] [--keep_images=false] [--batch_size=64]
    lerobot-wcm cache-latents --dataset.repo_id=user/data_returns --vla_path=user/pi05_finetuned \
        [--vla_revision=REV] [--vla_pooling=mean|per_camera] --output_dir=PATH

The copy holds float32 latent columns and, by default, no image columns, so that training never
decodes an image. A vision tower gives one column `observation.latents.<camera>` per camera (its
pooled features); a VLA prefix gives `observation.latents.vla_prefix` (mean pooling over the
prefix, which reads all cameras, the instruction and the state) or one column per camera
(per_camera). The critic's learned projection is applied at training time. `meta/wcm_latents.json`
records the encoder's kind, name and fingerprint (a hash of its weights and preprocessing). A
critic trained on the copy with the same frozen encoder (`--reward_model.vision_encoder=hf
--reward_model.vision_pretrained_name=<tower> --reward_model.freeze_vision_encoder=true`, or
`--reward_model.vision_encoder=vla_prefix --reward_model.vla_path=<VLA>`) reads the latents
instead of the images; any other encoder is refused, so a stale cache can never be trained on
silently. The trained critic keeps the encoder, so at inference it reads camera images like any
other critic.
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

def latent_key(token: str) -> str:
    """`observation.images.top` -> `observation.latents.top`, `vla_prefix` ->
    `observation.latents.vla_prefix`. The `observation.` prefix is what makes LeRobot window the
    column with the critic's observation delta indices."""
    return LATENTS_PREFIX + token.removeprefix(IMAGES_PREFIX)


@dataclass
class CacheLatentsConfig(HubFlags):
    dataset: DatasetSource
    # Where the copy is written (must not exist).
    output_dir: Path
    # The frozen encoder, one of: a vision tower (Hub id or local path; the critic's
    # vision_pretrained_name) or a π0 / π0.5 / SmolVLA checkpoint whose prefix is encoded (the critic's vla_path).
    vision_pretrained_name: str | None = None
    vla_path: str | None = None
    vla_revision: str | None = None
    vla_pooling: str = "mean"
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
            f"Cameras {not_rgb} ([C, H, W]) are not RGB; a pretrained encoder reads 3 channels. "
            "Leave them out with --image_features."
        )

    device = torch.device(cfg.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    encoder, record = _frozen_encoder(cfg, cameras)
    encoder = encoder.to(device).eval()
    dataset = LeRobotDataset(cfg.dataset.repo_id, root=meta.root, revision=cfg.dataset.revision)
    index = np.asarray(dataset.hf_dataset.with_format("numpy")["index"]).reshape(-1)
    if not np.array_equal(index, np.arange(len(index))):
        # modify_features slices new columns in row order; `index` is where each frame goes.
        raise ValueError(f"Dataset at {meta.root} has non-contiguous frame indices; re-save it with LeRobot first.")
    columns = record["latent_features"]
    latents = {col: np.empty((len(index), encoder.feature_dim), dtype=np.float32) for col in columns.values()}
    state = "observation.state" if "observation.state" in meta.features else None
    loader = torch.utils.data.DataLoader(dataset, batch_size=cfg.batch_size, num_workers=cfg.num_workers)
    with torch.inference_mode():
        for batch in tqdm(loader, desc="Encoding frames", unit="batch"):
            rows = batch["index"].numpy().reshape(-1)
            if record["kind"] == "hf":
                for c in cameras:
                    latents[columns[c]][rows] = encoder(batch[c].to(device)).float().cpu().numpy()
            else:  # the prefix reads every camera, the instruction and the state of a frame at once
                frames = {k: batch[k] for k in [*cameras, *([state] if state else [])]}
                tokens = encoder(frames, list(batch["task"])).float().cpu().numpy()  # [N, n_tok, F]
                for i, col in enumerate(columns.values()):
                    latents[col][rows] = tokens[:, i]
    if not all(np.isfinite(v).all() for v in latents.values()):
        raise FloatingPointError(f"Encoder {record['encoder']} produced NaN/inf features.")

    add = {col: (latents[col], {"dtype": "float32", "shape": [encoder.feature_dim], "names": None}) for col in latents}
    record |= {
        "fingerprint": encoder.fingerprint(),
        "feature_dim": encoder.feature_dim,
        "source_dataset": cfg.dataset.repo_id,
        # The cameras as the critic sees them at inference ([C, H, W]).
        "cameras": {c: {"shape": _chw(meta.features[c])} for c in cameras},
    }
    repo_id = cfg.output_repo_id or f"{cfg.dataset.repo_id}_latents"
    remove = None if cfg.keep_images else cameras
    write_modified_copy(dataset, cfg.output_dir, repo_id, add=add, remove=remove, records={LATENTS_META_FILE: record})
    logger.info("Cached %d frames x %d latent column(s) -> %s", len(index), len(latents), cfg.output_dir)
    out = Path(cfg.output_dir).resolve()
    publish(cfg, out, repo_id)
    return out


def _frozen_encoder(cfg: CacheLatentsConfig, cameras: list[str]) -> tuple[Any, dict]:
    """The frozen encoder named by the flags, and the start of its record (kind, name, columns)."""
    if (cfg.vision_pretrained_name is None) == (cfg.vla_path is None):
        raise ValueError("Name exactly one frozen encoder: --vision_pretrained_name=<vision tower> or --vla_path=<π0 / π0.5 / SmolVLA>.")
    if cfg.vla_path is not None:
        from lerobot_wcm.critic.vla_prefix import VLAPrefix

        prefix = VLAPrefix(cfg.vla_path, cfg.vla_revision, cameras, cfg.vla_pooling, freeze=True)
        record = {"kind": "vla_prefix", "encoder": cfg.vla_path, "revision": cfg.vla_revision, "pooling": cfg.vla_pooling}
        return prefix, record | {"latent_features": {t: latent_key(t) for t in prefix.tokens}}
    from lerobot_wcm.critic.encoders import HFVisionTower

    try:
        tower = HFVisionTower(cfg.vision_pretrained_name, freeze=True)
    except OSError as e:
        raise OSError(
            f"Cannot load the vision tower {cfg.vision_pretrained_name!r}: it is neither a local folder "
            "with a Hugging Face checkpoint nor reachable on the Hub (offline, gated or misspelt). "
            f"Fix --vision_pretrained_name. ({e})"
        ) from e
    return tower, {"kind": "hf", "encoder": cfg.vision_pretrained_name, "latent_features": {c: latent_key(c) for c in cameras}}


def _chw(feature: dict) -> list[int]:
    h, w, c = feature["shape"]  # LeRobot stores images as [H, W, C]
    return [c, h, w]


def cache_flags(record: dict) -> str:
    """The critic flags that read a cache made with this record's encoder."""
    if record.get("kind", "hf") == "vla_prefix":
        return (
            f"--reward_model.vision_encoder=vla_prefix --reward_model.vla_path={record['encoder']} "
            f"--reward_model.vla_pooling={record['pooling']}"
            + (f" --reward_model.vla_revision={record['revision']}" if record.get("revision") else "")
        )
    return (
        f"--reward_model.vision_encoder=hf --reward_model.vision_pretrained_name={record['encoder']} "
        "--reward_model.freeze_vision_encoder=true"
    )


def apply_latent_cache(config: Any, dataset_meta: Any) -> None:
    """Point a fresh critic's config at the latent columns of a cache dataset (no-op otherwise).

    The latent columns leave `input_features` (they must not be normalised as state), and the
    cameras come back as the visual features the critic reads at inference.
    """
    from lerobot.configs import FeatureType, PolicyFeature

    record = read_latent_meta(dataset_meta.root)
    if record is None:
        return
    kind = record.get("kind", "hf")
    pooling = record.get("pooling")
    if (
        config.vision_encoder != kind
        or not config.freeze_vision_encoder
        or (kind == "vla_prefix" and config.vla_pooling != pooling)
    ):
        raise ValueError(
            f"Dataset at {dataset_meta.root} holds latents of the frozen {kind} encoder {record['encoder']!r}"
            f"{f' ({pooling} pooling)' if pooling else ''}, not images. Train with {cache_flags(record)}, "
            "or train on the image dataset."
        )
    cameras = record["cameras"]
    # Records written before the VLA prefix name each camera's column under the camera.
    columns = record.get("latent_features") or {c: info["latent_key"] for c, info in cameras.items()}
    wanted = config.image_features if config.image_features is not None else list(cameras)
    missing = [c for c in wanted if c not in cameras]
    if missing:
        raise ValueError(f"Cameras {missing} have no latents in this cache (it has {list(cameras)}).")
    if kind == "vla_prefix" and pooling == "mean":
        if sorted(wanted) != sorted(cameras):
            raise ValueError(
                f"This cache's prefix features read the cameras {list(cameras)} together; a critic on it reads "
                f"all of them, not {wanted}. Drop --reward_model.image_features or cache the cameras it names."
            )
        config.latent_features = dict(columns)
    else:
        config.latent_features = {c: columns[c] for c in wanted}
    for col in columns.values():
        config.input_features.pop(col, None)
    for c, info in cameras.items():
        config.input_features[c] = PolicyFeature(type=FeatureType.VISUAL, shape=tuple(info["shape"]))


def check_latent_cache(encoder: Any, dataset_meta: Any) -> None:
    """Refuse a cache made by another encoder than the critic's (compared by fingerprint)."""
    record = read_latent_meta(dataset_meta.root)
    if record is None:
        return
    fingerprint = encoder.fingerprint()
    if fingerprint != record["fingerprint"]:
        raise ValueError(
            f"Stale latent cache at {dataset_meta.root}: it was made by {record['encoder']!r} (fingerprint "
            f"{record['fingerprint'][:12]}), but the critic's encoder has fingerprint {fingerprint[:12]}. "
            "Re-run `lerobot-wcm cache-latents` with the critic's encoder, or train on the image dataset."
        )


def main(argv: list[str] | None = None) -> None:
    import draccus

    cfg = draccus.parse(CacheLatentsConfig, args=argv)
    path = cache_latents(cfg)
    print(f"Latent cache written to {path}")
