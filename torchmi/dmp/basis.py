"""Normalised basis functions of the forcing term."""

from __future__ import annotations

import math

import torch

from .._validation import check_int, check_positive
from .phase import ExponentialPhase, SchaalPhase


def _check_overlap(overlap: float) -> float:
    overlap = check_positive(overlap, "overlap")
    if overlap >= 1.0:
        raise ValueError(f"overlap: expected a number in (0, 1), got {overlap!r}")
    return overlap


class GaussianBasis:
    """Gaussian kernels ``psi_i(x) = exp(-h_i (x - c_i)^2)`` in phase (seed eq. 2.4, Ijspeert 2013).

    The centres are the phase at equally spaced *times*, ``c_i = x(i / (N - 1))``, so the kernels
    cover the movement evenly in time although the exponential phase decays. Widths follow the
    spacing: ``psi_i`` has the value ``overlap`` at its neighbouring centre,
    ``h_i = -ln(overlap) / (c_{i+1} - c_i)^2`` (the last kernel takes its left neighbour's spacing).
    """

    def __init__(self, n_basis: int, phase: ExponentialPhase | SchaalPhase,
                 overlap: float = 0.5) -> None:
        self.n_basis = check_int(n_basis, "n_basis")
        overlap = _check_overlap(overlap)
        if not callable(getattr(phase, "value", None)):
            raise TypeError(f"phase: expected a phase system (ExponentialPhase or SchaalPhase), "
                            f"got {type(phase).__name__} {phase!r}")
        s = torch.linspace(0.0, 1.0, n_basis, dtype=torch.float64)
        centres = phase.value(s)
        if n_basis == 1:
            widths = torch.ones(1, dtype=torch.float64)
        else:
            spacing = (centres[1:] - centres[:-1]).abs()
            widths = -math.log(overlap) / torch.cat([spacing, spacing[-1:]]) ** 2
        self.centres, self.widths = centres, widths

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised activations ``psi_i(x) / sum_j psi_j(x)``: ``x`` (...) -> (..., N)."""
        c = self.centres.to(x)
        h = self.widths.to(x)
        logits = -h * (x[..., None] - c) ** 2
        return torch.softmax(logits, dim=-1)

    def unnormalised(self, x: torch.Tensor) -> torch.Tensor:
        """Raw kernel values ``psi_i(x)`` (the LWR weights of eq. 2.10): ``x`` (...) -> (..., N)."""
        return torch.exp(-self.widths.to(x) * (x[..., None] - self.centres.to(x)) ** 2)


class VonMisesBasis:
    """Periodic kernels ``psi_i(theta) = exp(h (cos(theta - c_i) - 1))`` (Ijspeert et al. 2013).

    Centres ``c_i = 2 pi i / N`` are equally spaced over one period of the angle ``theta``; the
    common width gives ``psi_i`` the value ``overlap`` at its neighbours' centres.
    """

    def __init__(self, n_basis: int, overlap: float = 0.5) -> None:
        self.n_basis = check_int(n_basis, "n_basis")
        overlap = _check_overlap(overlap)
        self.centres = 2.0 * math.pi * torch.arange(n_basis, dtype=torch.float64) / n_basis
        spacing = 1.0 - math.cos(2.0 * math.pi / n_basis) if n_basis > 1 else 2.0
        self.width = -math.log(overlap) / spacing

    def __call__(self, theta: torch.Tensor) -> torch.Tensor:
        """Normalised activations: ``theta`` (...) in radians -> (..., N)."""
        return torch.softmax(self.width * torch.cos(theta[..., None] - self.centres.to(theta)),
                             dim=-1)

    def unnormalised(self, theta: torch.Tensor) -> torch.Tensor:
        """Raw kernel values ``psi_i(theta)``: (...) -> (..., N)."""
        return torch.exp(self.width * (torch.cos(theta[..., None] - self.centres.to(theta)) - 1.0))
