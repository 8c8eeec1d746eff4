"""The seed's ball-regression experiments (§5.1.1, Figs. 5.2-5.4) as one batched function."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .._validation import check_generator, check_int, check_positive
from .regression import BallRegression
from .trajectories import BallTrajectories

SETTINGS = ("A", "B", "C")


def _first_k(mask: torch.Tensor, k: int) -> torch.Tensor:
    """The first ``k`` observed samples of every throw, ``(n, T)`` bool."""
    return mask & (torch.cumsum(mask.to(torch.int32), -1) <= k)


def _acceleration(throws: BallTrajectories, degrees: Sequence[int]) -> torch.Tensor:
    """Per-throw constant acceleration ``2 c_2 / t_scale^2`` of the degree-2 axes, ``(n, 3)``."""
    reg = BallRegression(degrees=degrees).to(throws.pos).fit(throws.times, throws.pos,
                                                              throws.mask)
    acc = 2 * reg.coef[..., 2] / reg.t_scale[:, None] ** 2
    quad = torch.tensor([d == 2 for d in degrees], device=acc.device)
    return torch.where(quad, acc, torch.zeros_like(acc))


def regression_curves(throws: BallTrajectories, ks: Sequence[int] | torch.Tensor | None = None,
                      *, noise_std: float = 0.02, degrees: Sequence[int] = (1, 1, 2),
                      captured: BallTrajectories | None = None,
                      generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """Last-point error and RMSE of :class:`BallRegression` against the number of visible points.

    The seed's experiments of §5.1.1, batched over throws (one fit per ``k`` for all throws):

    * **Setting A** (Fig. 5.2, capture noise only): each throw's own polynomial (``degrees``) is
      fitted to its first ``k`` observed samples and extrapolated over the whole flight.
    * **Setting B** (Fig. 5.3): as A, but the fitted samples get extra i.i.d. Gaussian noise of
      std ``noise_std`` (the seed's "noise = 0.02", in metres); errors are measured against the
      recorded flight without the extra noise.
    * **Setting C** (Fig. 5.4, the same learned model on other throws): the model learned from
      whole captured flights, i.e. the mean constant acceleration of the degree-2 axes, is kept
      fixed and only each throw's release position and velocity are fitted to its first ``k``
      samples (a linear least-squares fit of ``p - a (t - t_0)^2 / 2``). Without ``captured``
      the model for throw ``i`` is learned from all other throws (leave-one-out).

    Errors at one ``k`` count only throws with more than ``k`` observed samples (so that the last
    point is not visible); the others are NaN in the per-throw tensors and left out of the means.

    Args:
        throws: the flights to evaluate (any clocks; ``mask`` marks observed samples).
        ks: numbers of visible points ``(K,)``, each ``>= max(degrees) + 1``; default
            ``3, 5, 10, 15, 20, 30, 40, 60, 80, 100`` (up to the longest throw).
        noise_std: std of the extra noise of Setting B in metres.
        degrees: polynomial degree of x, y, z, each 1 or 2 (default: the ballistic ``(1, 1, 2)``).
        captured: throws to learn Setting C's model from (default: leave-one-out on ``throws``).
        generator: randomness of Setting B's noise.

    Returns:
        dict of tensors (rows of the ``(3, ...)`` tensors are Settings A, B, C):

        * ``"k"`` ``(K,)``: visible points; ``"count"`` ``(K,)``: throws evaluated at each ``k``.
        * ``"last_error"`` ``(3, K)``: mean Euclidean error of the predicted last observed point.
        * ``"last_error_axis"`` ``(3, K, 3)``: mean absolute last-point error per axis x, y, z.
        * ``"rmse"`` ``(3, K)``: mean over throws of the RMS position error over every observed
          sample of the flight (visible and hidden).
        * ``"last_error_per_throw"``, ``"rmse_per_throw"`` ``(3, n, K)``: the same per throw
          (NaN where a throw has ``<= k`` samples).
    """
    if not isinstance(throws, BallTrajectories):
        raise TypeError(f"throws: expected tm.BallTrajectories, got {type(throws).__name__}")
    if isinstance(degrees, str) or not hasattr(degrees, "__len__"):
        raise TypeError(f"degrees: expected 3 ints, each 1 or 2, got {degrees!r}")
    degrees = [check_int(d, "degrees", minimum=0) for d in degrees]
    if len(degrees) != 3 or not all(d in (1, 2) for d in degrees):
        raise ValueError(f"degrees: expected 3 degrees, each 1 or 2, got {degrees!r}")
    noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
    if captured is not None and not isinstance(captured, BallTrajectories):
        raise TypeError(f"captured: expected tm.BallTrajectories or None, got "
                        f"{type(captured).__name__}")
    pos, mask, t = throws.pos, throws.mask, throws.times
    n = len(throws)
    lengths = throws.lengths
    if ks is None:
        ks = [k for k in (3, 5, 10, 15, 20, 30, 40, 60, 80, 100) if k < int(lengths.max())]
    check_generator(generator)
    if isinstance(ks, str):
        raise TypeError(f"ks: expected a sequence of ints, got {ks!r}")
    try:
        ks_t = torch.as_tensor(ks)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"ks: expected a sequence of ints, got {type(ks).__name__}") from exc
    if ks_t.is_floating_point() or ks_t.is_complex() or ks_t.dtype == torch.bool:
        raise TypeError(f"ks: expected ints, got {ks!r}")
    ks = ks_t.to(torch.long).reshape(-1).cpu()
    if ks.numel() == 0 or int(ks.min()) < max(degrees) + 1:
        raise ValueError(f"ks: expected visible-point counts >= {max(degrees) + 1} "
                         f"(max degree + 1), got {ks.tolist()}")
    if int(ks.max()) >= int(lengths.max()):
        raise ValueError(f"ks: {int(ks.max())} visible points leave nothing to predict: the "
                         f"longest throw has {int(lengths.max())} samples")
    if n < 2 and captured is None:
        raise ValueError(f"throws: Setting C's leave-one-out model needs at least 2 throws, "
                         f"got {n}; pass captured=")

    # Setting C's model: the acceleration learned from whole captured flights
    if captured is None:
        acc = _acceleration(throws, degrees)
        acc = (acc.sum(0) - acc) / (n - 1)                       # leave-one-out, (n, 3)
    else:
        acc = _acceleration(captured.to(pos), degrees).mean(0).expand(n, 3)
    t0 = throws.start_times
    tau = (t - t0[:, None]).clamp_min(0)
    known = 0.5 * acc[:, None, :] * tau[..., None] ** 2         # (n, T, 3)
    noise = torch.randn(pos.shape, generator=generator, dtype=pos.dtype,
                        device=generator.device if generator is not None else pos.device)
    noisy = pos + noise_std * noise.to(pos.device)
    inputs = (pos, noisy, pos - known)
    offsets = (0.0, 0.0, known)
    fits = (degrees, degrees, (1, 1, 1))

    last = throws._last_index()
    w = mask.to(pos.dtype)
    last_err = pos.new_full((3, n, len(ks)), float("nan"))
    last_axis = pos.new_full((3, n, len(ks), 3), float("nan"))
    rmse = pos.new_full((3, n, len(ks)), float("nan"))
    for j, k in enumerate(ks.tolist()):
        vis = _first_k(mask, k)
        valid = lengths > k
        for s in range(3):
            reg = BallRegression(degrees=fits[s]).to(pos).fit(t, inputs[s], vis)
            err = reg.predict(t) + offsets[s] - pos                 # (n, T, 3)
            e_last = err.gather(1, last[:, None, None].expand(n, 1, 3))[:, 0]
            r = ((err**2).sum(-1) * w).sum(-1) / w.sum(-1).clamp_min(1)
            nan = torch.full_like(r, float("nan"))
            last_err[s, :, j] = torch.where(valid, e_last.norm(dim=-1), nan)
            last_axis[s, :, j] = torch.where(valid[:, None], e_last.abs(), nan[:, None])
            rmse[s, :, j] = torch.where(valid, r.sqrt(), nan)
    return {"k": ks, "count": (lengths[:, None].cpu() > ks).sum(0),
            "last_error": last_err.nanmean(1), "last_error_axis": last_axis.nanmean(1),
            "rmse": rmse.nanmean(1), "last_error_per_throw": last_err,
            "rmse_per_throw": rmse}
