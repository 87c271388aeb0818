"""The OpenVLA-OFT network: towers -> projector -> [BOS, patches, proprio, prompt, actions, stop] -> Llama.

Attention is bidirectional over the whole sequence, as in the official (forked) code: stock Llama is
causal, so the forward passes its own 4-D mask (padding keys only), which transformers uses as given.
The action hidden states are read one position early (from the last prompt token on), exactly as the
official predict_action slices them; the token head's logits come from the same positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM

from lerobot_wcm.policies.openvla_oft.configuration_openvla_oft import OpenVLAOFTConfig
from lerobot_wcm.policies.openvla_oft.heads import L1ActionHead, ProprioProjector
from lerobot_wcm.policies.openvla_oft.vision import FusedProjector, FusedVisionBackbone


def llama_config(cfg: OpenVLAOFTConfig) -> LlamaConfig:
    return LlamaConfig(
        hidden_size=cfg.llm_hidden_size,
        intermediate_size=cfg.llm_intermediate_size,
        num_hidden_layers=cfg.llm_num_layers,
        num_attention_heads=cfg.llm_num_heads,
        num_key_value_heads=cfg.llm_num_kv_heads,
        vocab_size=cfg.llm_vocab_size,
        rms_norm_eps=cfg.llm_rms_norm_eps,
        max_position_embeddings=cfg.llm_max_position_embeddings,
        rope_theta=cfg.llm_rope_theta,
        pad_token_id=cfg.pad_token_id,
        tie_word_embeddings=False,
        attn_implementation="sdpa",
    )


@dataclass
class Encoded:
    hidden: torch.Tensor  # (B, L, D) last hidden states (after the final norm)
    action_hidden: torch.Tensor  # (B, chunk * action_dim, D)
    value_feature: torch.Tensor  # (B, D): the hidden state just before the first action token


class OpenVLAOFTModel(nn.Module):
    """The submodule names are the official checkpoint's, so its keys map one to one."""

    def __init__(self, cfg: OpenVLAOFTConfig):
        super().__init__()
        self.cfg = cfg
        self.vision_backbone = FusedVisionBackbone(
            cfg.timm_model_ids,
            cfg.image_size,
            cfg.timm_overrides,
            cfg.llm_hidden_size if cfg.use_film else None,
        )
        self.projector = FusedProjector(self.vision_backbone.embed_dim, cfg.llm_hidden_size)
        self.language_model = LlamaForCausalLM(llama_config(cfg))
        if cfg.proprio_dim is not None:
            self.proprio_projector = ProprioProjector(cfg.proprio_dim, cfg.llm_hidden_size)
        if cfg.action_head == "l1":
            self.action_head = L1ActionHead(
                cfg.llm_hidden_size,
                cfg.head_hidden_dim or cfg.llm_hidden_size,
                cfg.action_dim,
                cfg.chunk_size,
                cfg.head_num_blocks,
            )
        self.num_action_tokens = cfg.chunk_size * cfg.action_dim

    @property
    def llama(self) -> LlamaForCausalLM:
        return self.language_model

    def text_sequence(self, tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Prompt + action slots + stop, right-padded: (ids, attention mask, action mask, prompt lengths)."""
        bsz, width = tokens.shape
        n = self.num_action_tokens
        lengths = mask.long().sum(1, keepdim=True)  # (B, 1), BOS included
        pos = torch.arange(width + n + 1, device=tokens.device).unsqueeze(0)
        padded = torch.nn.functional.pad(tokens, (0, n + 1), value=self.cfg.pad_token_id)
        is_prompt = pos < lengths
        is_action = (pos >= lengths) & (pos < lengths + n)
        is_stop = pos == lengths + n
        ids = torch.where(is_prompt, padded, torch.full_like(padded, self.cfg.pad_token_id))
        ids = torch.where(is_stop, torch.full_like(ids, self.cfg.stop_token_id), ids)
        return ids, is_prompt | is_action | is_stop, is_action, lengths.squeeze(1)

    def patches(
        self, pixels: torch.Tensor, proprio: torch.Tensor | None, language: torch.Tensor | None = None
    ) -> torch.Tensor:
        dtype = self.projector.fc1.weight.dtype
        language = language.to(dtype) if language is not None else None
        out = self.projector(self.vision_backbone(pixels.to(dtype), language))
        if proprio is not None:
            out = torch.cat([out, self.proprio_projector(proprio.to(dtype)).unsqueeze(1)], dim=1)
        return out

    def encode(
        self,
        pixels: torch.Tensor,
        tokens: torch.Tensor,
        token_mask: torch.Tensor,
        proprio: torch.Tensor | None,
    ) -> Encoded:
        ids, text_mask, is_action, lengths = self.text_sequence(tokens, token_mask)
        llama = self.llama
        # Action slots carry no input: their embeddings are zeroed, as in the official code.
        embeds = llama.get_input_embeddings()(ids) * (~is_action).unsqueeze(-1)
        language = None
        if self.vision_backbone.film is not None:
            # FiLM's condition: the mean embedding of the non-action text (prompt and stop), as in OFT+.
            lang_mask = (text_mask & ~is_action).unsqueeze(-1).to(embeds.dtype)
            language = (embeds * lang_mask).sum(1) / lang_mask.sum(1).clamp_min(1)
        patches = self.patches(pixels, proprio, language).to(embeds.dtype)
        n_patches = patches.shape[1]
        seq = torch.cat([embeds[:, :1], patches, embeds[:, 1:]], dim=1)
        keep = torch.cat([text_mask[:, :1], text_mask.new_ones(patches.shape[:2]), text_mask[:, 1:]], dim=1)
        # Bidirectional: every query sees every non-padding key (an additive 4-D mask is taken as is).
        attn = torch.zeros(keep.shape[0], 1, keep.shape[1], keep.shape[1], dtype=seq.dtype, device=seq.device)
        attn = attn.masked_fill(~keep[:, None, None, :], torch.finfo(seq.dtype).min)
        position_ids = torch.arange(seq.shape[1], device=seq.device).unsqueeze(0).expand(seq.shape[0], -1)
        hidden = llama.model(
            inputs_embeds=seq, attention_mask=attn, position_ids=position_ids
        ).last_hidden_state
        # Text token i sits at n_patches + i; the slice starts at the last prompt token (index len - 1).
        start = n_patches + lengths - 1
        index = start.unsqueeze(1) + torch.arange(self.num_action_tokens, device=seq.device).unsqueeze(0)
        action_hidden = hidden.gather(1, index.unsqueeze(-1).expand(-1, -1, hidden.shape[-1]))
        return Encoded(hidden, action_hidden, action_hidden[:, 0])

    def bin_logits(self, action_hidden: torch.Tensor, begin: int, end: int) -> torch.Tensor:
        """lm_head logits restricted to the action-bin tokens [begin, end): (B, N, n_bins)."""
        head = self.llama.lm_head
        bias = head.bias[begin:end] if head.bias is not None else None
        return nn.functional.linear(action_hidden, head.weight[begin:end], bias)
