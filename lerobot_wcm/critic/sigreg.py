"""SIGReg (LeJEPA): push a batch of latents toward an isotropic Gaussian.

Project the latents on M random unit directions, compare the empirical characteristic function
of each projection with exp(-t^2/2) on a grid t in [0, t_max], and integrate the squared error
weighted by exp(-t^2/2). The integrand is even, so the integral over R is twice the one over
t >= 0 (the factor 2 sits in the trapezoid weights). Multiplying by the sample count N makes the
statistic's scale independent of the batch size under the null.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class SIGReg(nn.Module):
    def __init__(self, num_directions: int = 1024, num_knots: int = 17, t_max: float = 3.0):
        super().__init__()
        self.num_directions = num_directions
        t = torch.linspace(0.0, t_max, num_knots)
        dt = t_max / (num_knots - 1)
        trapezoid = torch.full((num_knots,), 2.0 * dt)
        trapezoid[[0, -1]] = dt
        gaussian_cf = torch.exp(-t.square() / 2.0)
        self.register_buffer("t", t, persistent=False)
        self.register_buffer("gaussian_cf", gaussian_cf, persistent=False)
        self.register_buffer("weights", trapezoid * gaussian_cf, persistent=False)

    def forward(self, x: Tensor, mask: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:
        """SIGReg statistic averaged over directions and over the leading (time) dimension.

        Args:
            x: latents [T, N, D] (or [N, D]); the statistic is computed over the N samples of
               each time position.
            mask: optional [T, N] (or [N]) bool, True for samples that exist (not padding).
            generator: draws the directions; pass one seeded identically on every rank so that all
               ranks use the same directions.
        """
        if x.dim() == 2:
            x = x.unsqueeze(0)
            mask = None if mask is None else mask.unsqueeze(0)
        dim = x.shape[-1]
        directions = torch.randn(dim, self.num_directions, device=x.device, generator=generator)
        directions = directions / directions.norm(dim=0, keepdim=True)
        proj = (x.float() @ directions).unsqueeze(-1) * self.t  # [T, N, M, knots]
        if mask is None:
            weight = torch.full(x.shape[:2], 1.0 / x.shape[1], device=x.device)
            counts = torch.full(x.shape[:1], float(x.shape[1]), device=x.device)
        else:
            counts = mask.float().sum(1)
            weight = mask.float() / counts.clamp(min=1.0).unsqueeze(1)
        w = weight[:, :, None, None]
        cos_mean = (proj.cos() * w).sum(1)  # [T, M, knots]
        sin_mean = (proj.sin() * w).sum(1)
        err = (cos_mean - self.gaussian_cf).square() + sin_mean.square()
        statistic = (err @ self.weights) * counts[:, None]  # [T, M]
        valid = counts > 1
        if not valid.any():
            return x.new_zeros(())
        return statistic[valid].mean()
