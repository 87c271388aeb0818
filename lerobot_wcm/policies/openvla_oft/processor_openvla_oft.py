"""`openvla_oft` processors: the OFT prompt, dual image normalisation, and BOUNDS_Q99 (un)normalisation.

Pre:  batch dim -> prompt + tokens -> per-camera 6-channel images (DINOv2 then SigLIP normalised,
      center crop when configured) -> device -> state/action quantile normalisation -> state clip.
Post: action un-normalisation -> cpu.
With `--policy.unnorm_key`, the (un)normalisation statistics are the checkpoint's
`dataset_statistics.json` entry; otherwise the training dataset's q01/q99.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F  # noqa: N812
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, TransitionKey
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE

from lerobot_wcm.policies.openvla_oft.checkpoint import load_norm_stats
from lerobot_wcm.policies.openvla_oft.configuration_openvla_oft import OpenVLAOFTConfig
from lerobot_wcm.policies.openvla_oft.vision import TOWER_NORMS

PROMPT = "In: What action should the robot take to {task}?\nOut:"


def oft_prompt(task: str) -> str:
    """The official prompt (the task lower-cased, as the official eval scripts pass it)."""
    return PROMPT.format(task=task.strip().lower())


@dataclass
class OFTPromptTokenizerStep(ObservationProcessorStep):
    """Formats the task into the OFT prompt and tokenizes it, right-padded to max_length.

    The official models saw each prompt end with Llama-2's "▁" token (29871); it is appended when the
    tokenizer did not produce it, as the official predict_action does.
    """

    tokenizer_name: str = ""
    max_length: int = 64
    empty_token_id: int | None = 29871
    task_key: str = "task"
    revision: str | None = None
    _tokenizer: Any = field(default=None, init=False, repr=False)

    def __post_init__(self):
        from transformers import AutoTokenizer

        self._tokenizer = AutoTokenizer.from_pretrained(self.tokenizer_name, revision=self.revision)

    def _tasks(self, batch_size: int) -> list[str]:
        data = self.transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        task = data.get(self.task_key)
        if task is None:
            raise ValueError(
                f"openvla_oft needs the task string (complementary data {self.task_key!r}) for its prompt"
            )
        tasks = [task] if isinstance(task, str) else list(task)
        return tasks * batch_size if len(tasks) == 1 else tasks

    def observation(self, observation: dict) -> dict:
        batch = next(v.shape[0] for v in observation.values() if isinstance(v, torch.Tensor))
        rows = []
        for task in self._tasks(batch):
            ids = self._tokenizer(oft_prompt(task), add_special_tokens=True)["input_ids"]
            if self.empty_token_id is not None and ids[-1] != self.empty_token_id:
                ids.append(self.empty_token_id)
            if len(ids) > self.max_length:
                raise ValueError(
                    f"The prompt for {task!r} is {len(ids)} tokens, "
                    f"over tokenizer_max_length={self.max_length}"
                )
            rows.append(ids)
        pad = self._tokenizer.pad_token_id or 0
        tokens = torch.full((len(rows), self.max_length), pad, dtype=torch.long)
        mask = torch.zeros((len(rows), self.max_length), dtype=torch.bool)
        for i, ids in enumerate(rows):
            tokens[i, : len(ids)], mask[i, : len(ids)] = torch.tensor(ids), True
        return {**observation, OBS_LANGUAGE_TOKENS: tokens, OBS_LANGUAGE_ATTENTION_MASK: mask}

    def get_config(self) -> dict[str, Any]:
        return {
            "tokenizer_name": self.tokenizer_name,
            "max_length": self.max_length,
            "empty_token_id": self.empty_token_id,
            "task_key": self.task_key,
            "revision": self.revision,
        }

    def transform_features(self, features: dict) -> dict:
        obs = features[PipelineFeatureType.OBSERVATION]
        obs.setdefault(OBS_LANGUAGE_TOKENS, PolicyFeature(FeatureType.LANGUAGE, (self.max_length,)))
        obs.setdefault(OBS_LANGUAGE_ATTENTION_MASK, PolicyFeature(FeatureType.LANGUAGE, (self.max_length,)))
        return features


def center_crop(images: torch.Tensor, scale: float) -> torch.Tensor:
    """Keep the central `scale` of the area and resize back, as OFT's crop-trained models expect."""
    size = images.shape[-1]
    side = round(size * scale**0.5)
    top = (size - side) // 2
    crop = images[..., top : top + side, top : top + side]
    return F.interpolate(crop, size=(size, size), mode="bilinear", align_corners=False, antialias=True)


@dataclass
class OFTImageStep(ObservationProcessorStep):
    """Each camera (B, 3, S, S) in [0, 1] -> (B, 6, S, S): DINOv2-normalised then SigLIP-normalised."""

    camera_keys: list[str] = field(default_factory=list)
    image_size: int = 224
    center_crop_scale: float | None = None
    resize: bool = False

    def observation(self, observation: dict) -> dict:
        given = sorted(k for k in observation if k.startswith("observation.image"))
        if sorted(self.camera_keys) != given:
            raise ValueError(
                f"openvla_oft was configured for {len(self.camera_keys)} camera(s) {self.camera_keys}, "
                f"but the observation has {len(given)}: {given}"
            )
        out = dict(observation)
        for key in self.camera_keys:
            img = observation[key]
            if img.ndim != 4 or img.shape[1] != 3:
                raise ValueError(f"{key}: expected (B, 3, H, W) images, got shape {tuple(img.shape)}")
            if tuple(img.shape[-2:]) != (self.image_size, self.image_size):
                if not self.resize:
                    raise ValueError(
                        f"{key} is {tuple(img.shape[-2:])} but the model takes "
                        f"{self.image_size}x{self.image_size} "
                        "images; resize them or pass --policy.resize_images=true"
                    )
                img = F.interpolate(img.float(), size=(self.image_size,) * 2, mode="bilinear", antialias=True)
            img = img.float()
            if self.center_crop_scale is not None:
                img = center_crop(img, self.center_crop_scale)
            towers = [
                (img - img.new_tensor(m).view(1, 3, 1, 1)) / img.new_tensor(s).view(1, 3, 1, 1)
                for m, s in TOWER_NORMS
            ]
            out[key] = torch.cat(towers, dim=1)
        return out

    def get_config(self) -> dict[str, Any]:
        return {
            "camera_keys": list(self.camera_keys),
            "image_size": self.image_size,
            "center_crop_scale": self.center_crop_scale,
            "resize": self.resize,
        }

    def transform_features(self, features: dict) -> dict:
        return features


@dataclass
class OFTStateClipStep(ObservationProcessorStep):
    """Clip the normalised proprio to [-1, 1], as the official normalize_proprio does."""

    def observation(self, observation: dict) -> dict:
        if OBS_STATE in observation:
            observation = {**observation, OBS_STATE: observation[OBS_STATE].clamp(-1.0, 1.0)}
        return observation

    def transform_features(self, features: dict) -> dict:
        return features


def _check_stats(config: OpenVLAOFTConfig, stats: dict[str, dict[str, torch.Tensor]]) -> None:
    for key, dim in ((ACTION, config.action_dim), (OBS_STATE, config.proprio_dim)):
        if dim is not None and key in stats and stats[key]["q01"].numel() != dim:
            raise ValueError(
                f"The statistics for {key} are {stats[key]['q01'].numel()}-d "
                f"but the policy's {key} is {dim}-d"
                + (f" (unnorm_key={config.unnorm_key!r})" if config.unnorm_key else "")
            )


def make_openvla_oft_pre_post_processors(
    config: OpenVLAOFTConfig, dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None
) -> tuple[Any, Any]:
    if config.unnorm_key is not None:
        if not config.oft_checkpoint:
            raise ValueError(
                "--policy.unnorm_key selects statistics of --policy.oft_checkpoint, which is not set"
            )
        stats = load_norm_stats(config.oft_checkpoint, config.unnorm_key, config.oft_revision)
    else:
        stats = dataset_stats
    if stats is not None:
        _check_stats(config, stats)
    steps = make_default_policy_processor_steps(config, stats)
    tokenizer = config.tokenizer_name or config.oft_checkpoint
    if not tokenizer:
        raise ValueError(
            "openvla_oft needs --policy.tokenizer_name (or --policy.oft_checkpoint, whose tokenizer it uses)"
        )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        OFTPromptTokenizerStep(
            tokenizer_name=tokenizer,
            max_length=config.tokenizer_max_length,
            empty_token_id=config.empty_token_id,
            # The checkpoint's own tokenizer comes from the same revision as its weights.
            revision=config.oft_revision if tokenizer == config.oft_checkpoint else None,
        ),
        OFTImageStep(
            camera_keys=config.camera_keys,
            image_size=config.image_size,
            center_crop_scale=config.center_crop_scale,
            resize=config.resize_images,
        ),
        steps.to_device,
        steps.normalize,
        OFTStateClipStep(),
    ]
    return make_policy_processor_pipelines(
        input_steps=input_steps, output_steps=[steps.unnormalize, steps.to_cpu]
    )
