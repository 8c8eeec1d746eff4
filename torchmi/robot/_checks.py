"""A cheap finiteness check for the kinematics and collision hot paths."""

from __future__ import annotations

import torch

from .._validation import check_finite


def finite(t: torch.Tensor, name: str) -> torch.Tensor:
    """:func:`check_finite` at the cost of one sum: a NaN/Inf anywhere makes the sum non-finite
    (so does overflow, which then passes the full check)."""
    if not bool(torch.isfinite(t.sum())):
        check_finite(t, name)
    return t
