"""Language conditioning: frames cross-attend to the instruction's tokens.

With a CLIP text encoder (frozen) the keys are all of the instruction's token features after a
learned adapter, not one pooled token: attention over a single key is only a constant bias. The
encoder is frozen, so its features are cached per instruction string and each distinct task is
encoded once. Without a text encoder, a learned embedding per task string is added to the frames
(the single-key case, stated plainly).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from lerobot_wcm.critic.configuration_wcm import WCMConfig


class TextConditioner(nn.Module):
    def __init__(self, config: WCMConfig):
        super().__init__()
        dim = config.dim_model
        self.max_length = config.text_max_length
        self.uses_text_encoder = config.text_encoder is not None
        if self.uses_text_encoder:
            from transformers import AutoTokenizer, CLIPTextModel

            self.tokenizer = AutoTokenizer.from_pretrained(config.text_encoder)
            self.text_model = CLIPTextModel.from_pretrained(config.text_encoder).requires_grad_(False).eval()
            width = self.text_model.config.hidden_size
            self.adapter = nn.Sequential(nn.Linear(width, dim), nn.GELU(), nn.Linear(dim, dim), nn.LayerNorm(dim))
            self.xattn = nn.MultiheadAttention(dim, config.n_heads, batch_first=True)
            self.norm = nn.LayerNorm(dim)
            self._cache: dict[str, tuple[Tensor, Tensor]] = {}
        else:
            if not config.tasks:
                raise ValueError(
                    "text_encoder is None, so WCM uses one learned embedding per task, but the config lists "
                    "no tasks. Create the critic from a dataset (lerobot-train fills config.tasks) or set "
                    "--reward_model.text_encoder to a CLIP checkpoint."
                )
            self.task_to_row = {t: i for i, t in enumerate(config.tasks)}
            self.task_embedding = nn.Embedding(len(config.tasks), dim)
            nn.init.normal_(self.task_embedding.weight, std=0.02)

    def train(self, mode: bool = True) -> TextConditioner:
        super().train(mode)
        if self.uses_text_encoder:
            self.text_model.eval()
        return self

    @torch.no_grad()
    def _text_features(self, tasks: list[str], device: torch.device) -> tuple[Tensor, Tensor]:
        """Frozen CLIP token features [B, L, width] and a key padding mask [B, L] (True = pad)."""
        new = sorted({t for t in tasks if t not in self._cache})
        if new:
            tok = self.tokenizer(new, padding="max_length", truncation=True, max_length=self.max_length, return_tensors="pt")
            tok = {k: v.to(device) for k, v in tok.items()}
            hidden = self.text_model(**tok).last_hidden_state
            for i, t in enumerate(new):
                self._cache[t] = (hidden[i], tok["attention_mask"][i] == 0)
        feats, pads = zip(*(self._cache[t] for t in tasks), strict=True)
        return torch.stack(feats).to(device), torch.stack(pads).to(device)

    def task_rows(self, tasks: list[str], device: torch.device) -> Tensor:
        unknown = sorted({t for t in tasks if t not in self.task_to_row})
        if unknown:
            raise KeyError(
                f"Tasks {unknown} were not seen in training; this critic knows {sorted(self.task_to_row)}. "
                "A per-task-embedding critic cannot value new instructions: use a CLIP text encoder."
            )
        return torch.tensor([self.task_to_row[t] for t in tasks], device=device)

    def forward(self, frames: Tensor, tasks: list[str]) -> Tensor:
        """Condition frame latents [B, T, D] on one instruction per sample."""
        if not self.uses_text_encoder:
            return frames + self.task_embedding(self.task_rows(tasks, frames.device)).unsqueeze(1)
        feats, pad = self._text_features(tasks, frames.device)
        keys = self.adapter(feats.to(frames.dtype))
        attended = self.xattn(frames, keys, keys, key_padding_mask=pad, need_weights=False)[0]
        return self.norm(frames + attended)
