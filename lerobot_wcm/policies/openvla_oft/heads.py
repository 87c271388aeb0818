"""OpenVLA-OFT's proprio projector, L1 MLPResNet action head, and the action-token bins."""

from __future__ import annotations

import torch
from torch import nn


class ProprioProjector(nn.Module):
    """proprio -> llm_dim -> llm_dim (one token placed after the image patches)."""

    def __init__(self, proprio_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))


class _ResBlock(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LayerNorm -> Linear -> ReLU -> pre-norm residual blocks -> LayerNorm -> Linear."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList(_ResBlock(hidden_dim) for _ in range(num_blocks))
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1ActionHead(nn.Module):
    """Decodes the whole chunk in one pass: each chunk step sees its action_dim tokens' hidden states."""

    def __init__(self, llm_dim: int, hidden_dim: int, action_dim: int, chunk_size: int, num_blocks: int = 2):
        super().__init__()
        self.chunk_size = chunk_size
        self.model = MLPResNet(num_blocks, llm_dim * action_dim, hidden_dim, action_dim)

    def forward(self, action_hidden: torch.Tensor) -> torch.Tensor:
        """(B, chunk * action_dim, D) -> (B, chunk, action_dim), in [-1, 1] action units."""
        return self.model(action_hidden.reshape(action_hidden.shape[0], self.chunk_size, -1))


class ActionBins:
    """OpenVLA's discretisation: 256 uniform bins on [-1, 1], the bin tokens being the vocabulary's last.

    Bin slot k (0..n-1) is token `vocab_end - n + k`; OpenVLA counts d = vocab_end - token (1..n) and
    decodes bin_centers[clip(d - 1, 0, n - 2)], so here slot k decodes to centers[clip(n - 1 - k, 0, n - 2)].
    """

    def __init__(self, n_bins: int, vocab_end: int):
        self.n_bins, self.vocab_end = n_bins, vocab_end
        self.edges = torch.linspace(-1.0, 1.0, n_bins)
        self.centers = (self.edges[:-1] + self.edges[1:]) / 2

    @property
    def token_begin(self) -> int:
        return self.vocab_end - self.n_bins

    def decode(self, slots: torch.Tensor) -> torch.Tensor:
        idx = (self.n_bins - 1 - slots).clamp(0, self.n_bins - 2)
        return self.centers.to(slots.device)[idx]

    def encode(self, actions: torch.Tensor) -> torch.Tensor:
        """Normalised actions -> bin slots, as OpenVLA's np.digitize(clip(a, -1, 1), edges) does."""
        d = torch.bucketize(actions.clamp(-1.0, 1.0).contiguous(), self.edges.to(actions.device), right=True)
        return (self.n_bins - d.clamp(1, self.n_bins)).long()
