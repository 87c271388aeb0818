"""`openvla_oft` policy: OpenVLA-OFT with its L1 chunk head (AWR) or a discrete token head (PPO).

Build it from an official checkpoint with `--policy.type=openvla_oft --policy.oft_checkpoint=<hub id>`
(read and verified by checkpoint.py); afterwards it saves and loads in LeRobot's format
(`--policy.path`).
"""

from __future__ import annotations

import contextlib
import logging
from collections import deque
from collections.abc import Iterator
from contextvars import ContextVar

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor

from lerobot_wcm.policies.openvla_oft import checkpoint
from lerobot_wcm.policies.openvla_oft.backbone import Encoded, OpenVLAOFTModel
from lerobot_wcm.policies.openvla_oft.configuration_openvla_oft import OpenVLAOFTConfig
from lerobot_wcm.policies.openvla_oft.heads import ActionBins

logger = logging.getLogger(__name__)

# Set while from_pretrained builds the policy: its saved weights replace the official ones, so the
# official checkpoint is not read a second time.
_LOADING_SAVED: ContextVar[bool] = ContextVar("openvla_oft_loading_saved", default=False)
LORA_TARGETS = r"^(vision_backbone|projector|language_model)\..*\.(qkv|proj|fc1|fc2|fc3|q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$"  # noqa: E501


@contextlib.contextmanager
def _loading_saved() -> Iterator[None]:
    token = _LOADING_SAVED.set(True)
    try:
        yield
    finally:
        _LOADING_SAVED.reset(token)


def _cast_keeping_rope(model: torch.nn.Module, dtype: torch.dtype) -> None:
    """Cast to `dtype` but keep Llama's rotary frequencies in float32: rounded to bfloat16 they shift the
    angles of far positions by radians (the official model, built in bfloat16, keeps them in float32)."""
    rope = {n: b.clone() for n, b in model.named_buffers() if n.endswith("inv_freq")}
    model.to(dtype)
    for name, buf in rope.items():
        owner, _, attr = name.rpartition(".")
        model.get_submodule(owner)._buffers[attr] = buf


class OpenVLAOFTPolicy(PreTrainedPolicy):
    config_class = OpenVLAOFTConfig
    name = "openvla_oft"

    def __init__(self, config: OpenVLAOFTConfig, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        root = None
        if config.oft_checkpoint and not _LOADING_SAVED.get():
            root = checkpoint.resolve_checkpoint(config.oft_checkpoint, config.oft_revision)
            checkpoint.apply_official_config(config, root)
        self.model = OpenVLAOFTModel(config)
        if root is not None:
            info = checkpoint.load_official(self.model, config, root)
            logger.info(
                "Loaded %d tensors of the OpenVLA-OFT checkpoint %s", info["tensors"], config.oft_checkpoint
            )
        if config.lora_rank > 0:
            self._add_lora()
        _cast_keeping_rope(self.model, getattr(torch, config.dtype))
        self.bins = ActionBins(config.n_action_bins, config.action_vocab_end or config.llm_vocab_size)
        self.reset()

    @classmethod
    def from_pretrained(cls, *args, **kwargs):
        with _loading_saved():
            return super().from_pretrained(*args, **kwargs)

    def _add_lora(self) -> None:
        """LoRA on every linear layer of the towers, projector and LLM; the heads (and FiLM) train fully."""
        from peft import LoraConfig, inject_adapter_in_model

        cfg = self.config
        lora = LoraConfig(
            r=cfg.lora_rank,
            lora_alpha=cfg.lora_alpha or min(cfg.lora_rank, 16),
            lora_dropout=cfg.lora_dropout,
            target_modules=LORA_TARGETS,
            init_lora_weights="gaussian",
        )
        inject_adapter_in_model(lora, self.model)
        for name, p in self.model.named_parameters():
            if name.split(".")[0] in ("vision_backbone", "projector", "language_model"):
                p.requires_grad_("lora_" in name or name.startswith("vision_backbone.film."))  # FiLM is new

    def get_optim_params(self) -> list[torch.nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def reset(self) -> None:
        self._queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)

    # --- inputs -------------------------------------------------------------------------------

    def _inputs(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        cfg = self.config
        given = sorted(k for k in batch if k.startswith("observation.image") and isinstance(batch[k], Tensor))
        if sorted(cfg.camera_keys) != given:
            raise ValueError(
                f"openvla_oft takes {len(cfg.camera_keys)} camera(s) {cfg.camera_keys}; the batch has {given}"
            )
        size = cfg.image_size
        for key in cfg.camera_keys:
            if tuple(batch[key].shape[1:]) != (6, size, size):
                raise ValueError(
                    f"{key} has shape {tuple(batch[key].shape)}; the model takes (B, 6, {size}, {size}) "
                    "images (the openvla_oft preprocessor's dual normalisation makes the 6 channels)"
                )
        if OBS_LANGUAGE_TOKENS not in batch:
            raise ValueError("No prompt tokens in the batch: run the openvla_oft preprocessor first")
        proprio = None
        if cfg.proprio_dim is not None:
            proprio = batch.get(OBS_STATE)
            if proprio is None or proprio.shape[-1] != cfg.proprio_dim:
                got = None if proprio is None else proprio.shape[-1]
                raise ValueError(
                    f"{OBS_STATE} is {got}-d but the policy's proprio projector takes {cfg.proprio_dim}-d"
                )
        pixels = torch.cat([batch[k] for k in cfg.camera_keys], dim=1)
        return pixels, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK].bool(), proprio

    def encode(self, batch: dict[str, Tensor]) -> Encoded:
        return self.model.encode(*self._inputs(batch))

    # --- token head -----------------------------------------------------------------------------

    def token_logits(
        self, batch: dict[str, Tensor], encoded: Encoded | None = None
    ) -> tuple[Tensor, Encoded]:
        """Logits over the action bins, (B, chunk, action_dim, n_bins), and the encoding they came from."""
        enc = encoded or self.encode(batch)
        logits = self.model.bin_logits(enc.action_hidden, self.bins.token_begin, self.bins.vocab_end)
        return logits.float().reshape(
            logits.shape[0], self.config.chunk_size, self.config.action_dim, -1
        ), enc

    def token_logprob(self, logits: Tensor, slots: Tensor, temperature: float | None = None) -> Tensor:
        """Per-token log-prob of bin slots under softmax(logits / temperature): (B, chunk, action_dim)."""
        t = temperature or self.config.sampling_temperature
        return torch.log_softmax(logits / t, dim=-1).gather(-1, slots.unsqueeze(-1)).squeeze(-1)

    def sample_tokens(
        self,
        batch: dict[str, Tensor],
        temperature: float | None = None,
        generator: torch.Generator | None = None,
    ) -> dict[str, Tensor]:
        """Parallel sampling of every action token: slots, per-token log-probs, the logits, actions in [-1, 1]
        and the value feature."""
        t = temperature or self.config.sampling_temperature
        logits, enc = self.token_logits(batch)
        probs = torch.softmax(logits / t, dim=-1)
        slots = torch.multinomial(probs.reshape(-1, probs.shape[-1]), 1, generator=generator).reshape(
            logits.shape[:-1]
        )
        return {
            "slots": slots,
            "logprob": self.token_logprob(logits, slots, t),
            "logits": logits,
            "action": self.bins.decode(slots),
            "value_feature": enc.value_feature.float(),
        }

    def ppo_adapter(self, **kwargs):
        """The on-policy trainer's adapter (`make_adapter` asks for it): the token head's TokenAdapter."""
        from lerobot_wcm.rl.onpolicy.token_policy import TokenAdapter

        return TokenAdapter(self, **kwargs)

    # --- LeRobot API ----------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, chunk, action_dim) normalised actions: the L1 head's, or the argmax bins' centers."""
        if self.config.action_head == "tokens":
            logits, _ = self.token_logits(batch)
            return self.bins.decode(logits.argmax(-1))
        return self.model.action_head(self.encode(batch).action_hidden).float()

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._queue.extend(chunk.transpose(0, 1))
        return self._queue.popleft()

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """L1 (l1 head) or bin cross-entropy (token head) per sample over its unpadded chunk steps."""
        if reduction not in ("mean", "none"):
            raise ValueError(f"reduction must be 'mean' or 'none', got {reduction!r}")
        target = batch[ACTION]
        if target.ndim != 3 or tuple(target.shape[1:]) != (self.config.chunk_size, self.config.action_dim):
            raise ValueError(
                f"{ACTION} has shape {tuple(target.shape)}; expected (B, {self.config.chunk_size}, "
                f"{self.config.action_dim})"
            )
        pad = batch.get("action_is_pad")
        valid = torch.ones(target.shape[:2], dtype=torch.bool, device=target.device) if pad is None else ~pad
        if self.config.action_head == "tokens":
            logits, _ = self.token_logits(batch)
            per_elem = (
                -torch.log_softmax(logits, dim=-1)
                .gather(-1, self.bins.encode(target).unsqueeze(-1))
                .squeeze(-1)
            )
            name = "token_ce"
        else:
            pred = self.model.action_head(self.encode(batch).action_hidden).float()
            per_elem, name = (pred - target).abs(), "l1_loss"
        w = valid.unsqueeze(-1).to(per_elem.dtype)
        per_sample = (per_elem * w).sum((1, 2)) / (w.sum((1, 2)) * per_elem.shape[-1]).clamp_min(1)
        info = {name: per_sample.mean().item()}
        return (per_sample if reduction == "none" else per_sample.mean()), info
