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


def _tiny_gemma_config(module):
    def get_gemma_config(variant: str):
        return module.GemmaConfig(**TINY_GEMMA[variant])

    return get_gemma_config


def _tiny_paligemma(stock):
    def build(config):
        vision = config.vision_config
        vision.hidden_size, vision.intermediate_size = 32, 64
        vision.num_hidden_layers, vision.num_attention_heads, vision.patch_size = 1, 2, 8
        vision.projection_dim = config.text_config.hidden_size  # the projector feeds the VLM width
        return stock(config=config)

    return build


def patch_tiny_pi() -> list:
    """Shrink every π0 / π0.5 built afterwards to a few M parameters (most in the 257k-token
    embeddings); returns the started patchers so that a caller can stop them."""
    import importlib
    from unittest import mock

    patchers = []
    for name in PI_MODELING_MODULES:
        module = importlib.import_module(name)
        patchers += [
            mock.patch.object(module, "get_gemma_config", _tiny_gemma_config(module)),
            mock.patch.object(
                module,
                "PaliGemmaForConditionalGenerationWithPiGemma",
                _tiny_paligemma(module.PaliGemmaForConditionalGenerationWithPiGemma),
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
