"""Input checks shared by all modules: clear errors that name the argument."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .errors import NonFiniteError, ShapeError


def as_tensor(value, name: str, *, dtype: torch.dtype | None = None,
              device: torch.device | str | None = None) -> torch.Tensor:
    """Convert ``value`` to a floating tensor; raise ``TypeError`` naming ``name`` if impossible."""
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:
            t = torch.as_tensor(value)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(f"{name}: expected a tensor or array-like of numbers, "
                            f"got {type(value).__name__}") from exc
    if not (t.is_floating_point() or t.dtype in (torch.int8, torch.int16, torch.int32,
                                                   torch.int64, torch.uint8, torch.bool)):
        raise TypeError(f"{name}: expected a real-valued tensor, got dtype {t.dtype}")
    if not t.is_floating_point():
        t = t.to(torch.get_default_dtype())
    if dtype is not None or device is not None:
        t = t.to(dtype=dtype or t.dtype, device=device or t.device)
    return t


def check_finite(t: torch.Tensor, name: str) -> torch.Tensor:
    """Raise :class:`NonFiniteError` if ``t`` holds NaN or Inf."""
    if not bool(torch.isfinite(t).all()):
        n_bad = int((~torch.isfinite(t)).sum())
        raise NonFiniteError(f"{name}: contains {n_bad} NaN/Inf value(s); inputs must be finite")
    return t


def check_ndim(t: torch.Tensor, name: str, allowed: Sequence[int], meaning: str = "") -> None:
    """Raise :class:`ShapeError` unless ``t.ndim`` is one of ``allowed``."""
    if t.ndim not in allowed:
        exp = " or ".join(str(a) for a in allowed)
        extra = f" ({meaning})" if meaning else ""
        raise ShapeError(f"{name}: expected {exp} dimensions{extra}, got shape {tuple(t.shape)}")


def check_last_dim(t: torch.Tensor, name: str, size: int, meaning: str = "") -> None:
    """Raise :class:`ShapeError` unless the last dimension of ``t`` is ``size``."""
    if t.ndim == 0 or t.shape[-1] != size:
        extra = f" ({meaning})" if meaning else ""
        raise ShapeError(f"{name}: expected last dimension {size}{extra}, "
                         f"got shape {tuple(t.shape)}")


def check_positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0 (or >= 0)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}") from exc
    ok = v >= 0 if allow_zero else v > 0
    if not ok or v != v or v in (float("inf"), float("-inf")):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite number {bound}, got {value!r}")
    return v


def check_int(value, name: str, *, minimum: int = 1) -> int:
    """Raise ``TypeError``/``ValueError`` unless ``value`` is an int >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value
