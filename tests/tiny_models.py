"""Tiny Hugging Face models saved locally, so the real from_pretrained paths run offline."""

from __future__ import annotations

from pathlib import Path

WORDS = "reach the red blue target open drawer press button push block pick place door close window".split()


def save_tiny_tokenizer(path: Path) -> Path:
    """A word-level tokenizer over a few task words, wrapped as a PreTrainedTokenizerFast."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    vocab = {"[PAD]": 0, "[UNK]": 1, **{w: i + 2 for i, w in enumerate(WORDS)}}
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="[UNK]"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="[PAD]", unk_token="[UNK]")
    fast.save_pretrained(path)
    return path


def save_tiny_clip_text(path: Path) -> Path:
    """A 2-layer, 32-wide CLIP text encoder with the tiny tokenizer, in one folder."""
    import torch
    from transformers import CLIPTextConfig, CLIPTextModel

    torch.manual_seed(0)
    config = CLIPTextConfig(
        vocab_size=len(WORDS) + 2,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
        max_position_embeddings=32,
        pad_token_id=0,
        eos_token_id=1,
        bos_token_id=1,
    )
    CLIPTextModel(config).save_pretrained(path)
    save_tiny_tokenizer(path)
    return path


def save_tiny_vit(path: Path, image_size: int = 32, seed: int = 0) -> Path:
    """A 2-layer, 32-wide ViT vision tower (random weights drawn from `seed`)."""
    import torch
    from transformers import ViTConfig, ViTModel

    torch.manual_seed(seed)
    config = ViTConfig(
        image_size=image_size,
        patch_size=8,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=2,
    )
    ViTModel(config).save_pretrained(path)
    return path


def save_tiny_gemma3_text(path: Path, hidden_size: int = 32, seed: int = 0) -> Path:
    """A 2-layer Gemma-3 text decoder (the base model `AutoModel` loads for gemma-3-270m), random
    weights drawn from `seed`. Its layers are sliding-window and global alike, as in the real one."""
    import torch
    from transformers import Gemma3TextConfig, Gemma3TextModel

    torch.manual_seed(seed)
    config = Gemma3TextConfig(
        vocab_size=len(WORDS) + 2,
        hidden_size=hidden_size,
        intermediate_size=2 * hidden_size,
        num_hidden_layers=2,
        num_attention_heads=2,
        num_key_value_heads=1,
        head_dim=16,
        max_position_embeddings=64,
        sliding_window=4,
        layer_types=["sliding_attention", "full_attention"],
    )
    Gemma3TextModel(config).save_pretrained(path)
    return path


# --- Tiny π0 / π0.5 -------------------------------------------------------------------------
# LeRobot 0.6.1 hard-codes the Gemma sizes (get_gemma_config: 8 heads, width 2048 / 1024) and the
# SigLIP tower and projector width (PaliGemmaWithExpertModel.__init__), so a tiny π model needs
# both patched where they are looked up: in the modeling modules of π0 and π0.5.
PI_MODELING_MODULES = ("lerobot.policies.pi05.modeling_pi05", "lerobot.policies.pi0.modeling_pi0")
TINY_PI_IMAGE_SIZE = 32
# VLM and action expert share depth, heads and head_dim (their attention is joint), and the
# joint attention reshapes to 8 heads (compute_layer_complete), so num_heads must stay 8.
TINY_GEMMA = {
    "gemma_2b": dict(width=64, depth=1, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8),
    "gemma_300m": dict(width=32, depth=1, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8),
}
TINY_SIGLIP = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2, patch_size=8)
# A "small" π for benchmarks/speed.py: a prefix whose cost is not negligible on a CPU (224 px,
# 196 image tokens, 4-layer 192-d SigLIP, 4-layer 256-d Gemma), still far below a real π0.5.
SMALL_GEMMA = {
    "gemma_2b": dict(width=256, depth=4, mlp_dim=1024, num_heads=8, num_kv_heads=1, head_dim=32),
    "gemma_300m": dict(width=128, depth=4, mlp_dim=256, num_heads=8, num_kv_heads=1, head_dim=32),
}
SMALL_SIGLIP = dict(hidden_size=192, intermediate_size=768, num_hidden_layers=4, num_attention_heads=3, patch_size=16)
# Flags that make a π0 / π0.5 config tiny and fast on a CPU (the model sizes come from the patch).
TINY_PI_FLAGS = {
    "image_resolution": [TINY_PI_IMAGE_SIZE, TINY_PI_IMAGE_SIZE],
    "chunk_size": 4,
    "n_action_steps": 4,
    "num_inference_steps": 2,
    "max_state_dim": 8,
    "max_action_dim": 8,
    "tokenizer_max_length": 48,
    "device": "cpu",
}


def _tiny_gemma_config(module, gemma: dict):
    def get_gemma_config(variant: str):
        return module.GemmaConfig(**gemma[variant])

    return get_gemma_config


def _tiny_paligemma(stock, siglip: dict):
    def build(config):
        vision = config.vision_config
        for name, value in siglip.items():
            setattr(vision, name, value)
        vision.projection_dim = config.text_config.hidden_size  # the projector feeds the VLM width
        return stock(config=config)

    return build


def patch_tiny_pi(gemma: dict = TINY_GEMMA, siglip: dict = TINY_SIGLIP) -> list:
    """Shrink every π0 / π0.5 built afterwards to a few M parameters (most in the 257k-token
    embeddings; `SMALL_GEMMA` / `SMALL_SIGLIP` for a bigger one); returns the started patchers so
    that a caller can stop them."""
    import importlib
    from unittest import mock

    patchers = []
    for name in PI_MODELING_MODULES:
        module = importlib.import_module(name)
        patchers += [
            mock.patch.object(module, "get_gemma_config", _tiny_gemma_config(module, gemma)),
            mock.patch.object(
                module,
                "PaliGemmaForConditionalGenerationWithPiGemma",
                _tiny_paligemma(module.PaliGemmaForConditionalGenerationWithPiGemma, siglip),
            ),
        ]
    for p in patchers:
        p.start()
    return patchers


def save_tiny_bpe_tokenizer(path: Path) -> Path:
    """A byte-level BPE (nothing is out of vocabulary) trained on π-style prompts, including the
    RECAP indicators, so "positive" and "negative" get different tokens."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    corpus = [f"Task: {w}, Advantage: positive, Advantage: negative, State: 0 1 2;\nAction: " for w in WORDS]
    corpus += [" ".join(str(i) for i in range(256))]
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=400,
        special_tokens=["<pad>", "<unk>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    tok.train_from_iterator(corpus, trainer)
    PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>").save_pretrained(path)
    return path


def save_tiny_pi_vla(path: Path, policy_type: str, tokenizer: Path, seed: int = 0, **flags) -> Path:
    """A stock tiny π0 / π0.5 checkpoint with its processors, as lerobot-train saves a policy, for
    the toy dataset's features (one 32 px camera, 2-d state and action). Build and load it under
    patch_tiny_pi()."""
    import importlib
    from unittest import mock

    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0 import PI0Config, PI0Policy, make_pi0_pre_post_processors
    from lerobot.policies.pi05 import PI05Config, PI05Policy, make_pi05_pre_post_processors
    from lerobot.processor import TokenizerProcessorStep

    config_cls, policy_cls, make_processors = {
        "pi0": (PI0Config, PI0Policy, make_pi0_pre_post_processors),
        "pi05": (PI05Config, PI05Policy, make_pi05_pre_post_processors),
    }[policy_type]
    features = {
        "observation.images.top": PolicyFeature(FeatureType.VISUAL, (3, TINY_PI_IMAGE_SIZE, TINY_PI_IMAGE_SIZE)),
        "observation.state": PolicyFeature(FeatureType.STATE, (2,)),
    }
    config = config_cls(
        **{**TINY_PI_FLAGS, **flags}, input_features=features, output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))}
    )
    torch.manual_seed(seed)
    policy_cls(config).save_pretrained(path)
    # Stats of the toy data's range: state and action in [-1, 1].
    stats = {
        key: {"mean": torch.zeros(2), "std": torch.ones(2) * 0.5, "min": -torch.ones(2), "max": torch.ones(2),
              "q01": -torch.ones(2), "q99": torch.ones(2)}
        for key in ("observation.state", "action")
    }  # fmt: skip
    # The stock factories name the Hub's PaliGemma tokenizer, which the tests do not have: they get the local one.
    def local_tokenizer(**kw):
        return TokenizerProcessorStep(**{**kw, "tokenizer_name": str(tokenizer)})

    with mock.patch.object(importlib.import_module(make_processors.__module__), "TokenizerProcessorStep", local_tokenizer):
        pre, post = make_processors(config, stats)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path

# --- Tiny SmolVLA ---------------------------------------------------------------------------
# SmolVLA builds its VLM from `vlm_model_name` (AutoConfig and AutoProcessor.from_pretrained), so
# a tiny one is a local SmolVLM folder: a 2-layer Llama text model 64 wide and a 1-layer vision
# tower over 32 px images in 8 px patches (16 patches, pixel-shuffled to 4 image tokens).
SMOLVLM_SPECIAL_TOKENS = {
    "fake_image_token": "<fake_token_around_image>",
    "image_token": "<image>",
    "global_image_token": "<global-img>",
    "end_of_utterance_token": "<end_of_utterance>",
}
# Image special tokens and padding to prefix_length are on, so the tests see every part of the
# prefix: per image <fake><global-img> 4 image tokens <fake>, the language, the state, padding.
TINY_SMOLVLA_FLAGS = {
    "resize_imgs_with_padding": (TINY_PI_IMAGE_SIZE, TINY_PI_IMAGE_SIZE),
    "num_vlm_layers": 2,
    "num_expert_layers": 2,
    "chunk_size": 4,
    "n_action_steps": 4,
    "num_steps": 2,
    "max_state_dim": 8,
    "max_action_dim": 8,
    "tokenizer_max_length": 16,
    "add_image_special_tokens": True,
    "prefix_length": 40,
    "load_vlm_weights": False,
    "device": "cpu",
}


def save_tiny_smolvlm(path: Path) -> Path:
    """A tiny SmolVLM folder (config, processor and a byte-level BPE tokenizer with SmolVLM's
    special tokens) that SmolVLA's AutoConfig / AutoProcessor.from_pretrained load offline. It
    holds no weights: SmolVLA builds the VLM from the config (load_vlm_weights=False) and saves
    them in its own checkpoint. SmolVLMProcessor needs `num2words` (LeRobot's smolvla extra)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor
    from transformers.models.smolvlm.video_processing_smolvlm import SmolVLMVideoProcessor

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=320,
        special_tokens=["<pad>", "<unk>", *SMOLVLM_SPECIAL_TOKENS.values()],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    tok.train_from_iterator([f"{w}\n" for w in WORDS] + [" ".join(WORDS)], trainer)
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>", extra_special_tokens=SMOLVLM_SPECIAL_TOKENS
    )
    size = {"longest_edge": TINY_PI_IMAGE_SIZE}
    image_processor = SmolVLMImageProcessor(size=size, max_image_size=size)
    SmolVLMProcessor(image_processor, tokenizer, SmolVLMVideoProcessor(), image_seq_len=4).save_pretrained(path)
    text = {
        "vocab_size": len(tokenizer), "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 2,
        "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16, "max_position_embeddings": 128,
        "pad_token_id": tokenizer.pad_token_id,
    }  # fmt: skip
    vision = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
              "image_size": TINY_PI_IMAGE_SIZE, "patch_size": 8}  # fmt: skip
    SmolVLMConfig(
        text_config=text, vision_config=vision, scale_factor=2, pad_token_id=tokenizer.pad_token_id,
        image_token_id=tokenizer.convert_tokens_to_ids(SMOLVLM_SPECIAL_TOKENS["image_token"]),
    ).save_pretrained(path)  # fmt: skip
    return path


def save_tiny_smolvla_vla(
    path: Path, vlm: Path, cameras: tuple[str, ...] = ("observation.images.top",), seed: int = 0, **flags
) -> Path:
    """A stock tiny SmolVLA checkpoint on the tiny SmolVLM folder `vlm` (save_tiny_smolvlm), with
    its processors, for the toy dataset's features (32 px cameras, 2-d state and action). `flags`
    override TINY_SMOLVLA_FLAGS. The stock processor factory tokenizes with `vlm_model_name`, the
    local folder, so nothing is patched."""
    import torch
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.smolvla import SmolVLAConfig, SmolVLAPolicy, make_smolvla_pre_post_processors

    features = {c: PolicyFeature(FeatureType.VISUAL, (3, TINY_PI_IMAGE_SIZE, TINY_PI_IMAGE_SIZE)) for c in cameras}
    features["observation.state"] = PolicyFeature(FeatureType.STATE, (2,))
    config = SmolVLAConfig(
        **{**TINY_SMOLVLA_FLAGS, **flags}, vlm_model_name=str(vlm), input_features=features,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (2,))},
    )  # fmt: skip
    torch.manual_seed(seed)
    SmolVLAPolicy(config).save_pretrained(path)
    # Stats of the toy data's range: state and action in [-1, 1].
    stats = {key: {"mean": torch.zeros(2), "std": torch.ones(2) * 0.5} for key in ("observation.state", "action")}
    pre, post = make_smolvla_pre_post_processors(config, stats)
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


# A tiny OpenVLA-OFT: towers 32/48 wide with 8 px patches on 32 px images, a 2-layer 64-wide Llama
# over the tiny BPE tokenizer's 400 tokens (the last 256 are the action bins).
TINY_OFT_TIMM = [
    {"embed_dim": 32, "depth": 3, "num_heads": 2, "patch_size": 8},
    {"embed_dim": 48, "depth": 3, "num_heads": 2, "patch_size": 8},
]
TINY_OFT_TEXT = {
    "model_type": "llama",
    "hidden_size": 64,
    "intermediate_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 4,
    "vocab_size": 400,
    "rms_norm_eps": 1e-6,
    "max_position_embeddings": 512,
    "pad_token_id": 0,
}


def tiny_oft_flags(**extra) -> dict:
    """OpenVLAOFTConfig kwargs a tiny OFT needs that its config.json (official layout) does not hold."""
    return {
        "timm_overrides": [dict(t) for t in TINY_OFT_TIMM],
        "empty_token_id": None,
        "stop_token_id": 1,
        "image_size": 32,
        "device": "cpu",
        **extra,
    }


def tiny_oft_config(
    cameras=("observation.images.top",), state_dim: int | None = 2, action_dim: int = 2, **extra
):
    """An OpenVLAOFTConfig of the tiny architecture for the given features (random weights)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_wcm.policies.openvla_oft.configuration_openvla_oft import OpenVLAOFTConfig

    inputs = {c: PolicyFeature(FeatureType.VISUAL, (3, 32, 32)) for c in cameras}
    if state_dim is not None:
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    t = TINY_OFT_TEXT
    kwargs = {
        "llm_hidden_size": t["hidden_size"],
        "llm_intermediate_size": t["intermediate_size"],
        "llm_num_layers": t["num_hidden_layers"],
        "llm_num_heads": t["num_attention_heads"],
        "llm_num_kv_heads": t["num_key_value_heads"],
        "llm_vocab_size": t["vocab_size"],
        "llm_max_position_embeddings": t["max_position_embeddings"],
        "pad_token_id": 0,
        "action_vocab_end": t["vocab_size"],
        "chunk_size": 4,
        "n_action_steps": 4,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        **tiny_oft_flags(),
        **extra,
    }
    return OpenVLAOFTConfig(
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
        **kwargs,
    )


def save_tiny_oft_checkpoint(path: Path, tokenizer: Path, seed: int = 0, shards: int = 2) -> Path:
    """A random tiny OpenVLA-OFT written in the official Hub layout: config.json, sharded VLA safetensors
    with their index (LayerScale as `scale_factor`), `module.`-prefixed .pt heads, dataset_statistics.json
    and the tokenizer. One camera, 2-d proprio and action, chunk 4 (the toy dataset's features)."""
    import json
    import shutil

    import torch
    from safetensors.torch import save_file

    from lerobot_wcm.policies.openvla_oft.backbone import OpenVLAOFTModel

    torch.manual_seed(seed)
    model = OpenVLAOFTModel(tiny_oft_config())
    path.mkdir(parents=True, exist_ok=True)
    vla, heads = {}, {"action_head": {}, "proprio_projector": {}}
    for key, value in model.state_dict().items():
        head = key.split(".")[0]
        if head in heads:
            heads[head]["module." + key[len(head) + 1 :]] = value.clone()
        else:
            vla[key.replace(".ls1.gamma", ".ls1.scale_factor").replace(".ls2.gamma", ".ls2.scale_factor")] = (
                value.clone()
            )
    keys = sorted(vla)
    names = [f"model-{i + 1:05d}-of-{shards:05d}.safetensors" for i in range(shards)]
    weight_map = {}
    for i, name in enumerate(names):
        part = {k: vla[k].contiguous() for k in keys[i::shards]}
        save_file(part, path / name, metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, name))
    (path / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    for head, state in heads.items():
        torch.save(state, path / f"{head}--150000_checkpoint.pt")
    config = {
        "architectures": ["OpenVLAForActionPrediction"],
        "model_type": "openvla",
        "use_fused_vision_backbone": True,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "image_sizes": [32, 32],
        "text_config": TINY_OFT_TEXT,
        "pad_token_id": 0,
        "pad_to_multiple_of": 0,
        "n_action_bins": 256,
    }
    (path / "config.json").write_text(json.dumps(config))
    stats = {
        "toy_no_noops": {
            "action": {"q01": [-0.5, -2.0], "q99": [0.5, 2.0], "mask": [True, False]},
            "proprio": {"q01": [-1.0, -1.0], "q99": [1.0, 1.0]},
        },
        "other_task": {
            "action": {"q01": [0.0, 0.0], "q99": [1.0, 1.0]},
            "proprio": {"q01": [0.0, 0.0], "q99": [1.0, 1.0]},
        },
    }
    (path / "dataset_statistics.json").write_text(json.dumps(stats))
    for f in Path(tokenizer).iterdir():
        shutil.copy2(f, path / f.name)
    return path

if __name__ == "__main__":
    # `python tests/tiny_models.py lerobot-train ARGS`: LeRobot's own lerobot-train entry point in a
    # fresh process, with the tiny-π patches applied first (they cannot cross a process boundary).
    import sys

    if sys.argv[1:2] != ["lerobot-train"]:
        raise SystemExit("usage: python tests/tiny_models.py lerobot-train ARGS")
    patch_tiny_pi()
    from lerobot.scripts.lerobot_train import main

    sys.argv = sys.argv[1:]
    main()

