"""Batched Gaussian pieces shared by the gate and the experts.

A covariance is stored unconstrained as ``raw`` so that gradient fits need no projection:

- ``"full"``: ``raw`` (K, d, d); ``L = tril(raw, -1) + diag(exp(diag(raw)))`` is the Cholesky
  factor of the covariance (positive diagonal by construction; the upper triangle is unused);
- ``"diag"``: ``raw`` (K, d) is the log standard deviation per dimension;
- ``"spherical"``: ``raw`` (K,) is one log standard deviation per component.
"""

from __future__ import annotations

import math

import torch

COV_TYPES = ("full", "diag", "spherical")


def raw_shape(cov_type: str, k: int, d: int) -> tuple[int, ...]:
    """Shape of the unconstrained covariance parameter of ``k`` components in ``d`` dimensions."""
    return {"full": (k, d, d), "diag": (k, d), "spherical": (k,)}[cov_type]


def scale_tril(raw: torch.Tensor, cov_type: str, d: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Cholesky factors ``L`` (K, d, d) and their log diagonals (K, d) from ``raw``."""
    if cov_type == "full":
        log_diag = raw.diagonal(dim1=-2, dim2=-1)
        return torch.tril(raw, -1) + torch.diag_embed(log_diag.exp()), log_diag
    log_diag = raw if cov_type == "diag" else raw[:, None].expand(-1, d)
    return torch.diag_embed(log_diag.exp()), log_diag


def raw_from_cov(cov: torch.Tensor, cov_type: str, reg: float) -> torch.Tensor:
    """Unconstrained parameter from covariances (K, d, d), ``reg`` added to the diagonal.

    ``"diag"`` keeps the diagonal, ``"spherical"`` its mean (the maximum-likelihood restricted
    covariances, as scikit-learn's).
    """
    var = cov.diagonal(dim1=-2, dim2=-1)
    tiny = torch.finfo(cov.dtype).tiny
    if cov_type == "diag":
        return 0.5 * (var + reg).clamp_min(tiny).log()
    if cov_type == "spherical":
        return 0.5 * (var.mean(-1) + reg).clamp_min(tiny).log()
    eye = torch.eye(cov.shape[-1], dtype=cov.dtype, device=cov.device)
    chol, info = torch.linalg.cholesky_ex(cov + reg * eye)
    if bool((info > 0).any()):  # rank-deficient set with reg_covar = 0, or round-off
        jitter = 1e-10 * var.abs().mean(-1).clamp_min(1.0) + torch.finfo(cov.dtype).eps
        chol = torch.linalg.cholesky(cov + (reg + jitter[:, None, None]) * eye)
    return torch.tril(chol, -1) + torch.diag_embed(chol.diagonal(dim1=-2, dim2=-1).log())


def rows(w: torch.Tensor) -> torch.Tensor:
    """(K, a, b) -> (a*K, b) with row ``r*K + j`` = ``w[j, r]``.

    ``rows(w) @ v`` stacks ``w_j v`` for all j, row r of every component in one contiguous
    block of K rows, so that sums over r are sums of whole blocks.
    """
    return w.transpose(0, 1).reshape(-1, w.shape[2])


def block_sq_sum(z: torch.Tensor, a: int) -> torch.Tensor:
    """``sum_r z[..., r*K + j]^2`` (..., K) from ``z`` (..., a*K) laid out as by :func:`rows`."""
    return z.square().unflatten(-1, (a, -1)).sum(-2)


def shifted_exp_(s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """In place: ``s`` (..., K, N) becomes ``exp(s - max_j s)``; returns its column sums
    (..., N) and ``logsumexp(s, -2)`` (..., N). Dividing by the sums gives ``softmax(s, -2)``.

    Log-ratios to the column maximum are floored 8 above the log of the smallest normal number
    (-700.4 in float64: exp = 3e-305): near and below it ``exp`` goes through subnormals, 15-250x
    slower, and any sum that also holds the column maximum (1) ignores such terms anyway.
    """
    floor = math.log(torch.finfo(s.dtype).tiny) + 8.0
    top = s.amax(-2, keepdim=True)
    s.sub_(top).clamp_min_(floor).exp_()
    total = s.sum(-2)
    return total, total.log().add_(top.squeeze(-2))


def bounded_exp_(s: torch.Tensor, margin: float = 60.0
                 ) -> tuple[torch.Tensor, torch.Tensor] | None:
    """In place: ``s`` (..., K, N), log-terms minus an upper bound of them (so ``s <= 0``),
    becomes ``exp(s)``; returns its column sums (..., N) and their logs, as
    :func:`shifted_exp_` but without its pass for the column maxima and its subtraction.

    The same floor as :func:`shifted_exp_` keeps ``exp`` out of the subnormals; it costs
    nothing as long as every column's largest term is ``margin`` above it (the floored terms
    then change the sum by less than ``K exp(-margin)`` relative). A column below that (a
    point far from every component) returns None: shift by the column maxima instead.
    """
    floor = math.log(torch.finfo(s.dtype).tiny) + 8.0
    s.clamp_min_(floor).exp_()
    total = s.sum(-2)
    if float(total.amin()) < s.shape[-2] * math.exp(floor + margin):
        return None
    return total, total.log()


def whitener(chol: torch.Tensor) -> torch.Tensor:
    """Inverse Cholesky factors ``L^-1`` (K, d, d): ``|L^-1 (v - m)|^2`` is Mahalanobis."""
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    return torch.linalg.solve_triangular(chol, eye, upper=False)


def log_normal_const(log_diag: torch.Tensor) -> torch.Tensor:
    """``-log det L - d/2 log(2 pi)`` per component (K,): the Gaussian's log normaliser."""
    return -log_diag.sum(-1) - 0.5 * log_diag.shape[-1] * math.log(2.0 * math.pi)
