"""Check what feeds a critic against what it was trained on (`config.input_features`).

Every path into a critic (`WCMRewardModel.compute_reward` and training through `_prepare`,
`StreamingCritic.step`, `episode_values` for `eval-critic` and `label-advantages`) sends each
observation tensor through `check_frames`, so that a wrong image size, channel count, state size
or pixel scale is a clear error naming the feature, never a raw shape error deep in the encoder
or, worse, a silently wrong value. `check_frames` is also the one place where uint8 images
become floats in [0, 1]. `check_dataset_features` does the same comparison on a dataset's
metadata before any frame is read.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

if TYPE_CHECKING:
    from lerobot_wcm.critic.configuration_wcm import WCMConfig

# A float image may exceed [0, 1] by this much (rounding); 0..255 floats or mean/std-normalised
# images exceed it by far more.
RANGE_EPS = 1e-3


def _images_are_normalised(config: WCMConfig) -> bool:
    """True when the critic's preprocessor normalises images (they then leave [0, 1] on purpose)."""
    mode = config.normalization_mapping.get("VISUAL")
    return mode is not None and str(getattr(mode, "value", mode)).upper() != "IDENTITY"


def _mismatch(key: str, expected: tuple[int, ...], given: tuple[int, ...], kind: str) -> str:
    """The message for a frame whose shape is not the feature's, with the fix for its kind."""
    head = f"{key}: the critic expects frames of shape {list(expected)}, got {list(given)}."
    if kind == "dataset":
        fix = (
            "Use a dataset recorded like the critic's training data (the critic's `input_features`), "
            "or train a critic on this one."
        )
    elif kind == "image":
        c, h, w = expected
        if tuple(given[-3:]) == (h, w, c):
            fix = "The frames look channel-last [H, W, C]; permute them to [C, H, W]."
        elif len(given) >= 3 and given[-3] != c:
            fix = f"It was trained on {c}-channel images [C, H, W]; give it {c}-channel frames."
        else:
            fix = (
                f"Resize the frames to {h}x{w} (H x W), the size of the dataset it was trained on; "
                "`image_size` resizes only inside the encoder, the input must match `input_features`."
            )
    elif kind == "latent":
        fix = (
            "These cached latents come from another tower: re-run `lerobot-wcm cache-latents` "
            "with the critic's encoder."
        )
    else:  # a vector: observation.state or observation.environment_state
        what = "environment-state" if key == "observation.environment_state" else "state"
        fix = (
            f"Give it the {what} vector of the dataset it was trained on (see the critic's `input_features`)."
        )
    return f"{head} {fix}"


def check_frames(config: WCMConfig, key: str, x: Tensor, shape: Sequence[int] | None = None) -> Tensor:
    """One observation tensor [..., *frame shape] as the critic reads it, or a clear error.

    The trailing dims must equal the feature's shape in `config.input_features` ([C, H, W] for
    a camera, [n] for the state or environment state); `shape` overrides it for a column the
    features do not list (a cached-latent column: the tower's feature_dim). Images may be uint8
    (0..255, divided by 255 here) or float in [0, 1]; any other scale is refused.
    """
    from lerobot.configs import FeatureType

    feature = config.input_features.get(key)
    is_image = shape is None and feature is not None and feature.type is FeatureType.VISUAL
    if shape is None:
        if feature is None:
            known = sorted(config.input_features)
            raise KeyError(f"{key} is not one of the critic's input features: {known}.")
        shape = feature.shape
    expected = tuple(int(s) for s in shape)
    given = tuple(x.shape)
    if len(given) < len(expected) or given[len(given) - len(expected) :] != expected:
        kind = "image" if is_image else ("latent" if key not in config.input_features else "state")
        raise ValueError(_mismatch(key, expected, given, kind))
    if not is_image:
        return x if x.is_floating_point() else x.float()
    if x.dtype == torch.uint8:
        return x.float() / 255.0
    if not x.is_floating_point():
        raise ValueError(f"{key}: images must be uint8 (0..255) or float in [0, 1], got {x.dtype}.")
    if x.numel() and not _images_are_normalised(config):
        # One pass over the frames; this catches 0..255 floats and mean/std-normalised images.
        lo, hi = (v.item() for v in torch.aminmax(x.detach()))
        if hi > 1.0 + RANGE_EPS or lo < -RANGE_EPS:
            raise ValueError(
                f"{key}: float images must be in [0, 1], got values in [{lo:.4g}, {hi:.4g}]. "
                "Divide 0..255 images by 255 (or pass them as uint8); do not normalise them."
            )
    return x


def check_dataset_features(config: WCMConfig, features: dict[str, dict[str, Any]]) -> None:
    """Refuse a dataset whose features (LeRobot `meta.features`) differ from the critic's inputs.

    The dataset's features go through the conversion that gave the critic its `input_features`
    at training (`dataset_to_policy_features`: images [H, W, C] -> [C, H, W]), so equal shapes
    mean the frames will pass `check_frames`.
    """
    from lerobot.configs import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    keys = [k for k in config.observation_keys if k in features]
    given = dataset_to_policy_features({k: features[k] for k in keys})
    for key in keys:
        expected = config.input_features[key]
        if expected.type is FeatureType.VISUAL and given[key].type is not FeatureType.VISUAL:
            raise ValueError(
                f"{key}: the critic reads it as a camera, but the dataset stores it as "
                f"{features[key].get('dtype')!r} (not an image or video feature)."
            )
        shapes = tuple(expected.shape), tuple(given[key].shape)
        if shapes[0] != shapes[1]:
            raw, names = tuple(features[key]["shape"]), features[key].get("names")
            stored = f" (Its meta.features shape is {list(raw)}, names {names}.)" if raw != shapes[1] else ""
            message = _mismatch(key, *shapes, "dataset")
            raise ValueError(f"The dataset does not fit the critic. {message}{stored}")
