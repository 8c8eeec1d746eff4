"""Input checks shared by all modules: clear errors that name the argument."""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence

import torch

from .errors import NonFiniteError, ShapeError


def as_tensor(value, name: str, *, dtype: torch.dtype | None = None,
              device: torch.device | str | None = None) -> torch.Tensor:
    """Convert ``value`` to a floating tensor; raise ``TypeError`` naming ``name`` if impossible."""
    if isinstance(value, torch.Tensor):
        t = value
    else:
        try:  # straight into a float dtype: a Python float must not round through float32
            t = torch.as_tensor(value, dtype=dtype if dtype is not None and dtype.is_floating_point
                                else None)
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


def _number(value, name: str) -> float:
    """``value`` as a float: a Python/numpy real or a one-element tensor; never a string/bool."""
    if isinstance(value, str | bool) or value is None:
        raise TypeError(f"{name}: expected a number, got {type(value).__name__} {value!r}")
    if isinstance(value, torch.Tensor) and (value.numel() != 1 or value.is_complex()):
        raise TypeError(f"{name}: expected a number, got a tensor of shape {tuple(value.shape)}")
    try:
        return float(value)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}") from exc


def check_positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Raise ``ValueError`` unless ``value`` is a finite number > 0 (or >= 0).

    A one-element tensor or numpy scalar counts as its number; a string does not."""
    v = _number(value, name)
    ok = v >= 0 if allow_zero else v > 0
    if not ok or not math.isfinite(v):
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name}: expected a finite number {bound}, got {value!r}")
    return v


def check_seconds(value: float, name: str, most: float) -> float:
    """A duration in seconds: finite, > 0 and at most ``most`` (a larger value is taken for a
    unit mistake, e.g. milliseconds, and refused instead of simulated for minutes)."""
    v = check_positive(value, name)
    if v > most:
        raise ValueError(f"{name}: {value!r} s is longer than the {most:g} s this allows; "
                         f"times are in seconds (milliseconds?)")
    return v


def check_real(value: float, name: str, *, low: float = -math.inf, high: float = math.inf
               ) -> float:
    """Raise unless ``value`` is a finite number in ``[low, high]``; returns it as a float."""
    v = _number(value, name)
    if not math.isfinite(v) or not low <= v <= high:
        rng = "" if (low, high) == (-math.inf, math.inf) else f" in [{low:g}, {high:g}]"
        raise ValueError(f"{name}: expected a finite number{rng}, got {value!r}")
    return v


def check_generator(generator, name: str = "generator") -> torch.Generator | None:
    """Raise ``TypeError`` unless ``generator`` is ``None`` or a ``torch.Generator``."""
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"{name}: expected a torch.Generator or None (e.g. "
                        f"torch.Generator().manual_seed(0)), got {type(generator).__name__} "
                        f"{generator!r}")
    return generator


def check_choice(value, name: str, options: Sequence[str]) -> str:
    """Raise ``ValueError`` unless ``value`` is one of the strings ``options``."""
    if not isinstance(value, str) or value not in options:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, options))}, "
                         f"got {value!r}")
    return value


def check_int(value, name: str, *, minimum: int = 1) -> int:
    """Raise ``TypeError``/``ValueError`` unless ``value`` is an int >= ``minimum``.

    numpy integers and one-element integer tensors count as their int; floats and bools do
    not."""
    if isinstance(value, bool) or (isinstance(value, torch.Tensor) and
                                   (value.numel() != 1 or value.is_floating_point())):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}")
    try:
        value = operator.index(value.reshape(()) if isinstance(value, torch.Tensor) else value)
    except TypeError:
        raise TypeError(f"{name}: expected an int, got {type(value).__name__} {value!r}") from None
    if value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value}")
    return value


def check_shape(value, name: str) -> tuple[int, ...]:
    """A batch shape: a sequence of ints >= 0 (a single int counts as ``(int,)``)."""
    if isinstance(value, int | torch.Size) and not isinstance(value, bool):
        value = (value,) if isinstance(value, int) else value
    if isinstance(value, str) or not hasattr(value, "__iter__"):
        raise TypeError(f"{name}: expected a sequence of ints, got {type(value).__name__} "
                        f"{value!r}")
    return tuple(check_int(v, name, minimum=0) for v in value)


def check_mask(mask, shape: Sequence[int], name: str = "mask") -> torch.Tensor:
    """``mask`` as a bool tensor broadcast to ``shape``; raises naming ``name`` otherwise."""
    try:
        m = torch.as_tensor(mask)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"{name}: expected a bool tensor of shape {tuple(shape)}, got "
                        f"{type(mask).__name__}") from exc
    if m.is_complex() or (m.dtype != torch.bool and not bool(((m == 0) | (m == 1)).all())):
        raise TypeError(f"{name}: expected bools (or 0/1), got dtype {m.dtype}")
    try:
        return m.bool().expand(tuple(shape))
    except RuntimeError:
        raise ShapeError(f"{name}: expected shape {tuple(shape)}, got {tuple(m.shape)}") from None
