"""The critic's trunk: h at the last position of each K-window of language-conditioned frame latents.

Three trunks, chosen by `config.trunk` and built by `make_trunk`:

- "transformer": a causal transformer trained from scratch, with learned positions.
- "frame_stack": the K latents side by side through an MLP (the paper's frame-stack baseline).
- "hf_lm": a pretrained decoder LM (e.g. Gemma-3 270M) loaded with transformers' `AutoModel`: the
  frame latents, projected to the LM's width, are its `inputs_embeds`, with causal attention over
  the frames; the last position's output is projected back to dim_model.

All of them see the same window semantics: frames before an episode start are padding; positions
are counted from the first frame that exists; a frame attends to itself and to the earlier frames
that exist, never to padding.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_wcm.critic.configuration_wcm import WCMConfig

# The attention projections LoRA adapts (Llama, Gemma, Qwen, Mistral and most decoders name them so).
LORA_TARGETS = ("q_proj", "k_proj", "v_proj", "o_proj")
LORA_INSTALL = "pip install 'lerobot_policy_wcm[lora]'"


def frame_positions(valid: Tensor) -> Tensor:
    """Position of each frame of a window [N, K], counted from its first valid frame (padding: 0)."""
    return (valid.long().cumsum(1) - 1).clamp(min=0)


def allowed_attention(valid: Tensor) -> Tensor:
    """[N, K(query), K(key)] bool: causal attention over the frames that exist.

    A padded query still sees itself, so that no row is fully masked (a fully masked softmax row
    is NaN); its output is never used in a loss or a value.
    """
    k = valid.shape[1]
    causal = torch.ones(k, k, dtype=torch.bool, device=valid.device).tril()
    eye = torch.eye(k, dtype=torch.bool, device=valid.device)
    return causal & (valid[:, None, :] | eye)


class HFLMTrunk(nn.Module):
    """A pretrained causal LM over the K frames of a window: [N, K, dim] latents -> [N, dim].

    The LM is loaded in float32 (a checkpoint's own dtype, often bfloat16, would not match the
    critic's float32 latents and would make chunked and per-window values differ by rounding).
    Its token embeddings are dropped: frames arrive as `inputs_embeds`, so the table is never read,
    and for Gemma-3 270M (262k tokens x 640) it is 60% of the weights, which would otherwise sit
    in memory and in every checkpoint.

    `freeze`: the LM's weights are not trained and it stays in eval mode (the projections are
    trained). `lora_rank > 0`: the LM is frozen likewise and LoRA adapters (peft) on its attention
    projections are trained.
    """

    def __init__(
        self, name_or_path: str, dim: int, freeze: bool = False, lora_rank: int = 0, lora_alpha: float | None = None
    ):
        super().__init__()
        from transformers import AutoModel

        model = AutoModel.from_pretrained(name_or_path, dtype=torch.float32)
        # A multimodal checkpoint (Gemma-3 4B, PaliGemma, ...) maps to a wrapper: keep its text decoder.
        lm = model.get_decoder() if hasattr(model, "get_decoder") else model
        attn = getattr(lm.config, "_attn_implementation", None)
        if attn not in ("sdpa", "eager"):
            raise ValueError(
                f"trunk_pretrained_name={name_or_path!r} loaded with attention {attn!r}; the hf_lm trunk passes its "
                "own 4D additive mask, which only the 'sdpa' and 'eager' attention implementations take."
            )
        embeddings = lm.get_input_embeddings() if hasattr(lm, "get_input_embeddings") else None
        for name, child in list(lm.named_children()):
            if embeddings is not None and child is embeddings:
                setattr(lm, name, None)
        self.lm = lm
        self.hidden_size = int(lm.config.hidden_size)
        # A projection in and out even when hidden_size == dim: the LM expects inputs on the scale
        # of its own embeddings (Gemma multiplies them by sqrt(hidden)) and ends in its own norm,
        # so a learned map on each side is what adapts the critic's latent space to the LM's (and
        # a frozen LM can only be adapted there). It also keeps one state-dict layout for all sizes.
        self.proj_in = nn.Linear(dim, self.hidden_size)
        self.proj_out = nn.Linear(self.hidden_size, dim)
        self.frozen = freeze or lora_rank > 0
        if self.frozen:
            self.lm.requires_grad_(False)
        if lora_rank > 0:
            add_lora(self.lm, lora_rank, 2.0 * lora_rank if lora_alpha is None else lora_alpha)
        if self.frozen:
            self.lm.eval()

    def train(self, mode: bool = True) -> HFLMTrunk:
        super().train(mode)
        if self.frozen:
            self.lm.eval()
        return self

    def forward(self, x: Tensor, valid: Tensor) -> Tensor:
        """h [N, dim] at the last position of windows x [N, K, dim] with validity valid [N, K]."""
        # Padding becomes zeros before the LM: its keys are masked, but a NaN or inf in a padded
        # latent would still reach the output (a zero attention weight times NaN is NaN).
        x = torch.where(valid[..., None], x, torch.zeros((), dtype=x.dtype, device=x.device))
        embeds = self.proj_in(x)
        allowed = allowed_attention(valid)[:, None]  # [N, 1, K(query), K(key)]
        mask = torch.zeros(allowed.shape, dtype=embeds.dtype, device=x.device)
        mask = mask.masked_fill(~allowed, torch.finfo(embeds.dtype).min)
        # A 4D mask is used as it is by transformers' mask builders (full and sliding-window
        # layers alike; K frames fit in any sliding window), so padding is masked and the
        # attention over frames is causal whatever the LM's own default.
        positions = frame_positions(valid)
        out = self.lm(inputs_embeds=embeds, attention_mask=mask, position_ids=positions, use_cache=False)
        return self.proj_out(out.last_hidden_state[:, -1])


def add_lora(lm: nn.Module, rank: int, alpha: float) -> None:
    """LoRA adapters (peft) on the LM's attention projections; only the adapters are trainable."""
    try:
        from peft import LoraConfig, inject_adapter_in_model
    except ImportError as e:
        raise ImportError(f"trunk_lora_rank > 0 needs peft: {LORA_INSTALL}") from e
    names = sorted({n.rsplit(".", 1)[-1] for n, m in lm.named_modules() if isinstance(m, nn.Linear)} & set(LORA_TARGETS))
    if not names:
        raise ValueError(
            f"The LM has no attention projections named {LORA_TARGETS} for LoRA; "
            "use --reward_model.trunk_lora_rank=0 (trained or frozen LM) with this model."
        )
    inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=names), lm)
    for name, p in lm.named_parameters():
        p.requires_grad_("lora_" in name)


def make_trunk(config: WCMConfig) -> tuple[nn.Embedding | None, nn.Module, nn.LayerNorm]:
    """(pos_embedding, trunk, trunk_norm) for config.trunk.

    The modules and their order of construction (hence the random initial weights a seed gives)
    are those of the transformer and frame-stack trunks before this module existed, so their
    checkpoints (`model.pos_embedding.*`, `model.trunk.*`, `model.trunk_norm.*`) load as they are.
    """
    dim = config.dim_model
    if config.trunk == "hf_lm":
        trunk = HFLMTrunk(
            config.trunk_pretrained_name, dim, config.freeze_trunk, config.trunk_lora_rank, config.trunk_lora_alpha
        )
        return None, trunk, nn.LayerNorm(dim)
    pos_embedding = nn.Embedding(config.n_obs_steps, dim)
    nn.init.normal_(pos_embedding.weight, std=0.02)
    # Built for frame_stack too (unused there), as it always was: the same draws from the seed.
    layer = nn.TransformerEncoderLayer(
        dim, config.n_heads, config.dim_feedforward, config.dropout, batch_first=True, norm_first=True
    )
    if config.trunk == "transformer":
        trunk: nn.Module = nn.TransformerEncoder(layer, config.n_layers, enable_nested_tensor=False)
    else:  # frame_stack: the K latents side by side (missing frames zeroed) through an MLP
        k = config.n_obs_steps
        trunk = nn.Sequential(nn.Linear(k * dim, 2 * dim), nn.GELU(), nn.Linear(2 * dim, dim))
    return pos_embedding, trunk, nn.LayerNorm(dim)
