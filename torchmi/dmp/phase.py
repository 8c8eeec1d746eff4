"""Phase (canonical) systems of discrete movement primitives, in closed form.

Both systems are written in normalised time ``s = t / tau`` (``s = 1`` at the end of the
demonstration), so one phase serves every temporal scaling ``tau``.
"""

from __future__ import annotations

import math

import torch

from .._validation import check_positive

#: fraction of the gate left at the end of the demonstration when ``alpha_x`` is not given
FINAL_GATE = 0.01


class ExponentialPhase:
    """First-order canonical system ``tau dx = -alpha_x x``, ``x(0) = 1`` (eq. 2.54, sign fixed).

    Closed form ``x(s) = exp(-alpha_x * s)``. The forcing term is gated by ``x`` itself
    (Ijspeert et al. 2013). The default ``alpha_x = ln(1 / 0.01)`` leaves 1 % of the gate at the end
    of the demonstration, so the forcing term has died out where the goal must be reached.
    """

    name = "exponential"

    def __init__(self, alpha_x: float | None = None) -> None:
        self.alpha_x = (math.log(1.0 / FINAL_GATE) if alpha_x is None
                        else check_positive(alpha_x, "alpha_x"))

    def value(self, s: torch.Tensor) -> torch.Tensor:
        """Phase ``x(s)`` at normalised times ``s`` (any shape), decreasing from 1 to 0."""
        return torch.exp(-self.alpha_x * s)

    def gate(self, s: torch.Tensor) -> torch.Tensor:
        """Gating factor of the forcing term at ``s`` (any shape): ``x(s)``, 1 at the start."""
        return self.value(s)


def _schaal_default_omega() -> float:
    # solve omega * exp(1 - omega) = FINAL_GATE for omega > 1 (gate/peak at s = 1) by Newton steps
    omega = 8.0
    for _ in range(50):
        fval = math.log(omega) + 1.0 - omega - math.log(FINAL_GATE)
        omega -= fval / (1.0 / omega - 1.0)
    return omega


class SchaalPhase:
    """Second-order canonical system (seed eq. 2.2; Schaal et al. 2003), critically damped.

    ``tau * dv = alpha_x * (alpha_x / 4 * (1 - p) - v)``, ``tau * dp = v``, ``p(0) = v(0) = 0``.
    With ``omega = alpha_x / 2`` the closed form is ``p(s) = 1 - (1 + omega s) exp(-omega s)`` and
    ``v(s) = omega^2 s exp(-omega s)``. The phase ``p`` rises monotonically from 0 to 1; the forcing
    term is gated by ``v``, normalised by its peak ``omega / e`` so that the gate peaks at 1. The
    default ``alpha_x`` puts the gate at 1 % of its peak at the end of the demonstration.
    """

    name = "schaal"

    def __init__(self, alpha_x: float | None = None) -> None:
        self.alpha_x = (2.0 * _schaal_default_omega() if alpha_x is None
                        else check_positive(alpha_x, "alpha_x"))

    def value(self, s: torch.Tensor) -> torch.Tensor:
        """Phase ``p(s)`` at normalised times ``s`` (any shape), increasing from 0 to 1."""
        omega = 0.5 * self.alpha_x
        return 1.0 - (1.0 + omega * s) * torch.exp(-omega * s)

    def gate(self, s: torch.Tensor) -> torch.Tensor:
        """Gate ``v(s) / max v = e * omega * s * exp(-omega s)`` at ``s`` (any shape)."""
        omega = 0.5 * self.alpha_x
        return math.e * omega * s * torch.exp(-omega * s)


PHASES = {"exponential": ExponentialPhase, "schaal": SchaalPhase}


def make_phase(phase: str, alpha_x: float | None) -> ExponentialPhase | SchaalPhase:
    """The phase system named ``phase`` (``"exponential"`` or ``"schaal"``)."""
    if phase not in PHASES:
        raise ValueError(f"phase: expected one of {sorted(PHASES)}, got {phase!r}")
    return PHASES[phase](alpha_x)
