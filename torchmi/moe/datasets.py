"""Small synthetic data sets of the mixture-of-experts experiments (tests, CLI, benchmarks)."""

from __future__ import annotations

import math

import torch


def sine_data(n: int = 300, noise: float = 0.05, generator: torch.Generator | None = None,
              dtype: torch.dtype | None = None
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The seed's experiment (§5.2.2): ``t = sin(x) + noise``, ``x ~ U(0, 2 pi)``.

    Returns ``x`` (n, 1), noisy ``t`` (n, 1) and the noise-free ``sin(x)`` (n, 1). Three linear
    experts fit it: sin rises, falls and rises again on [0, 2 pi].
    """
    x = 2.0 * math.pi * torch.rand(n, 1, generator=generator, dtype=dtype)
    clean = torch.sin(x)
    return x, clean + noise * torch.randn(n, 1, generator=generator, dtype=dtype), clean


def wave2d_data(n: int = 100_000, noise: float = 0.1, generator: torch.Generator | None = None,
                dtype: torch.dtype | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The 2-D benchmark: ``x ~ U(0, 2 pi)^2``, ``t = [sin x1 + 0.5 cos x2, sin x1 cos x2] + e``.

    Returns ``x`` (n, 2), noisy ``t`` (n, 2) and the noise-free targets (n, 2).
    """
    x = 2.0 * math.pi * torch.rand(n, 2, generator=generator, dtype=dtype)
    s1, c2 = torch.sin(x[:, 0]), torch.cos(x[:, 1])
    clean = torch.stack([s1 + 0.5 * c2, s1 * c2], 1)
    return x, clean + noise * torch.randn(n, 2, generator=generator, dtype=dtype), clean
