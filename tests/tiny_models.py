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
