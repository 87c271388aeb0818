"""Read the official OpenVLA-OFT Hub layout and load it, verified, into the native modules.

The layout (e.g. moojink/openvla-7b-oft-finetuned-libero-spatial):
  config.json                          the HF OpenVLA config (text_config, timm_model_ids, image_sizes, ...)
  model-0000k-of-0000n.safetensors     the VLA, with model.safetensors.index.json (or one model.safetensors)
  action_head--<step>_checkpoint.pt    the L1 head, a plain tensor dict (keys may start with "module.")
  proprio_projector--<step>_checkpoint.pt
  dataset_statistics.json              {unnorm_key: {"action": {q01, q99, mask, ...}, "proprio": {...}}}
  tokenizer files
The .pt files are read with torch.load(weights_only=True) only: never arbitrary pickles.
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path
from typing import Any

import torch
from torch import nn

from lerobot_wcm.policies.openvla_oft.configuration_openvla_oft import OpenVLAOFTConfig

logger = logging.getLogger(__name__)

VLA_INDEX = "model.safetensors.index.json"
VLA_SINGLE = "model.safetensors"
STATS_FILE = "dataset_statistics.json"
HEAD_FILES = {"action_head": "action_head", "proprio_projector": "proprio_projector"}
# Patterns a checkpoint may hold that are not parameters of the native modules, with the reason.
IGNORED_KEYS = (re.compile(r"\.rotary_emb\.inv_freq$"),)  # recomputed buffers in older transformers
ALLOW_PATTERNS = ["*.json", "*.safetensors", "*.pt", "tokenizer*", "*.model"]
# HF LlamaConfig defaults of the transformers the official checkpoints were saved with: their
# config.json stores only the fields that differ (text_config is mostly vocab and pad ids).
LLAMA_DEFAULTS = {
    "hidden_size": 4096,
    "intermediate_size": 11008,
    "num_hidden_layers": 32,
    "num_attention_heads": 32,
    "rms_norm_eps": 1e-6,
    "max_position_embeddings": 2048,
    "rope_theta": 10000.0,
}


def resolve_checkpoint(repo_or_path: str, revision: str | None = None) -> Path:
    """A local folder as is; otherwise the Hub snapshot (huggingface_hub's cache: offline once cached)."""
    if Path(repo_or_path).expanduser().is_dir():
        return Path(repo_or_path).expanduser()
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(repo_or_path, revision=revision, allow_patterns=ALLOW_PATTERNS))


def _stats_file(repo_or_path: str, revision: str | None) -> Path:
    if Path(repo_or_path).expanduser().is_dir():
        return Path(repo_or_path).expanduser() / STATS_FILE
    from huggingface_hub import hf_hub_download

    return Path(hf_hub_download(repo_or_path, STATS_FILE, revision=revision))


def load_norm_stats(
    repo_or_path: str, unnorm_key: str, revision: str | None = None
) -> dict[str, dict[str, torch.Tensor]]:
    """The `unnorm_key` entry of dataset_statistics.json as LeRobot q01/q99 stats for state and action.

    Dimensions whose `mask` is false (the gripper) are left as they are by OFT: q01=-1, q99=1 makes
    LeRobot's quantile normalisation the identity there.
    """
    from lerobot.utils.constants import ACTION, OBS_STATE

    path = _stats_file(repo_or_path, revision)
    if not path.is_file():
        raise FileNotFoundError(f"{repo_or_path} has no {STATS_FILE}")
    all_stats = json.loads(path.read_text())
    if unnorm_key not in all_stats:
        raise ValueError(
            f"unnorm_key {unnorm_key!r} is not in {STATS_FILE}; choose one of {sorted(all_stats)}"
        )
    entry, out = all_stats[unnorm_key], {}
    for src, dst in (("action", ACTION), ("proprio", OBS_STATE)):
        if src not in entry:
            continue
        q01, q99 = (torch.tensor(entry[src][k], dtype=torch.float32) for k in ("q01", "q99"))
        mask = torch.tensor(entry[src].get("mask", [True] * len(q01)), dtype=torch.bool)
        out[dst] = {"q01": torch.where(mask, q01, -1.0), "q99": torch.where(mask, q99, 1.0)}
    return out


def apply_official_config(config: OpenVLAOFTConfig, root: Path) -> None:
    """Copy the architecture fields of the checkpoint's config.json into `config` (in place)."""
    path = root / "config.json"
    if not path.is_file():
        raise FileNotFoundError(f"{root} has no config.json: not an OpenVLA checkpoint")
    hf = json.loads(path.read_text())
    if hf.get("use_fused_vision_backbone") is False:
        raise ValueError(f"{root}: only the fused DINOv2 + SigLIP backbone of OpenVLA-OFT is supported")
    text = {**LLAMA_DEFAULTS, **hf.get("text_config", {})}
    config.llm_hidden_size = text["hidden_size"]
    config.llm_intermediate_size = text["intermediate_size"]
    config.llm_num_layers = text["num_hidden_layers"]
    config.llm_num_heads = text["num_attention_heads"]
    config.llm_num_kv_heads = text.get("num_key_value_heads") or text["num_attention_heads"]
    config.llm_rms_norm_eps = text["rms_norm_eps"]
    config.llm_max_position_embeddings = text["max_position_embeddings"]
    config.llm_rope_theta = text.get("rope_theta", 10000.0)
    if "vocab_size" in text:
        config.llm_vocab_size = text["vocab_size"]
        config.action_vocab_end = text["vocab_size"] - hf.get("pad_to_multiple_of", 0)
    config.pad_token_id = hf.get("pad_token_id", text.get("pad_token_id", config.pad_token_id))
    config.n_action_bins = hf.get("n_action_bins", config.n_action_bins)
    if "timm_model_ids" in hf:
        config.timm_model_ids = list(hf["timm_model_ids"])
    if "image_sizes" in hf:
        config.image_size = int(hf["image_sizes"][0])


def _load_vla_tensors(root: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if (root / VLA_INDEX).is_file():
        shards = sorted(set(json.loads((root / VLA_INDEX).read_text())["weight_map"].values()))
    elif (root / VLA_SINGLE).is_file():
        shards = [VLA_SINGLE]
    else:
        raise FileNotFoundError(f"{root} has neither {VLA_INDEX} nor {VLA_SINGLE}")
    missing = [s for s in shards if not (root / s).is_file()]
    if missing:
        raise FileNotFoundError(f"{root}: shards named in {VLA_INDEX} are missing: {missing}")
    tensors: dict[str, torch.Tensor] = {}
    for shard in shards:
        tensors.update(load_file(root / shard))
    return tensors


def find_head_file(root: Path, name: str) -> Path:
    """`<name>--<step>_checkpoint.pt`; with several steps, the latest."""
    found = sorted(root.glob(f"{name}--*_checkpoint.pt"))
    if not found:
        raise FileNotFoundError(f"{root} has no {name}--<step>_checkpoint.pt (the checkpoint's {name})")

    def step(p: Path) -> int:
        m = re.fullmatch(rf"{re.escape(name)}--(\d+)_checkpoint\.pt", p.name)
        return int(m.group(1)) if m else -1

    best = max(found, key=step)
    if len(found) > 1:
        logger.info("%s: %d %s files, using %s", root, len(found), name, best.name)
    return best


def _load_head(path: Path) -> dict[str, torch.Tensor]:
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"{path} is not a plain tensor dict")
    return {k.removeprefix("module."): v for k, v in state.items()}


def map_vla_key(key: str) -> str:
    """Official VLA key -> native key: identical but for timm's LayerScale, renamed in the official code."""
    return re.sub(r"\.(ls[12])\.scale_factor$", r".\1.gamma", key)


def official_state_dict(root: Path, config: OpenVLAOFTConfig) -> dict[str, torch.Tensor]:
    """Every tensor of the checkpoint under its native key (heads prefixed by their module)."""
    state = {
        map_vla_key(k): v
        for k, v in _load_vla_tensors(root).items()
        if not any(p.search(k) for p in IGNORED_KEYS)
    }
    heads = []
    if config.action_head == "l1":
        heads.append("action_head")
    if config.proprio_dim is not None:
        heads.append("proprio_projector")
    for name in heads:
        for k, v in _load_head(find_head_file(root, name)).items():
            state[f"{name}.{k}"] = v
    return state


def _listing(keys: list[str], limit: int = 12) -> str:
    more = f" ... and {len(keys) - limit} more" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def load_verified(
    module: nn.Module, state: dict[str, torch.Tensor], source: str, new_prefixes: tuple[str, ...] = ()
) -> None:
    """Load `state` into `module` only if every tensor is used and every parameter filled, shapes matching.

    Parameters under `new_prefixes` are layers the checkpoint does not have (FiLM added to it): they
    keep their initialisation, and a checkpoint tensor under them is still used.
    """
    own = module.state_dict()
    unused = sorted(set(state) - set(own))
    unfilled = sorted(k for k in set(own) - set(state) if not k.startswith(new_prefixes))
    shapes = sorted(
        f"{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}"
        for k in set(state) & set(own)
        if state[k].shape != own[k].shape
    )
    problems = []
    if unused:
        problems.append(f"{len(unused)} checkpoint tensor(s) match no parameter: {_listing(unused)}")
    if unfilled:
        problems.append(f"{len(unfilled)} parameter(s) missing from the checkpoint: {_listing(unfilled)}")
    if shapes:
        problems.append(f"{len(shapes)} shape mismatch(es) (checkpoint vs model): {_listing(shapes)}")
    if problems:
        raise ValueError(f"Cannot load the OpenVLA-OFT checkpoint {source}:\n  " + "\n  ".join(problems))
    module.load_state_dict({**own, **{k: v.to(own[k].dtype) for k, v in state.items()}}, strict=True)


def load_official(module: nn.Module, config: OpenVLAOFTConfig, root: Path) -> dict[str, Any]:
    """Fill `module` (an OpenVLAOFTModel) from the official layout at `root`; returns what was read."""
    if list(root.glob("vision_backbone--*_checkpoint.pt")):
        # OFT+ checkpoints keep their FiLMed, LoRA-wrapped towers in this file; its layout is not ported.
        raise ValueError(
            f"{root} is a FiLM (OFT+) checkpoint (it has vision_backbone--<step>_checkpoint.pt): "
            "not supported; the LIBERO checkpoints (no FiLM) are"
        )
    state = official_state_dict(root, config)
    load_verified(module, state, str(root), ("vision_backbone.film.",) if config.use_film else ())
    return {"tensors": len(state)}
