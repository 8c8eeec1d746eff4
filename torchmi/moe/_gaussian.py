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


def block_sq_sum(z: torch.Tensor, k: int) -> torch.Tensor:
    """Squared norms of the ``k`` consecutive blocks of ``z`` (..., k*d) -> (..., k).

    A matrix product with a block indicator: much faster than a reduction over a tiny last dim.
    """
    d = z.shape[-1] // k
    ind = torch.eye(k, dtype=z.dtype, device=z.device).repeat_interleave(d, 0)
    return z.square() @ ind


def stacked(w: torch.Tensor) -> torch.Tensor:
    """(K, a, b) -> (b, K*a), so that ``v @ stacked(w)`` is ``w_k v`` for all k at once."""
    return w.permute(2, 0, 1).reshape(w.shape[2], -1)


def whitener(chol: torch.Tensor) -> torch.Tensor:
    """Inverse Cholesky factors ``L^-1`` (K, d, d): ``|L^-1 (v - m)|^2`` is Mahalanobis."""
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    return torch.linalg.solve_triangular(chol, eye, upper=False)


def log_normal_const(log_diag: torch.Tensor) -> torch.Tensor:
    """``-log det L - d/2 log(2 pi)`` per component (K,): the Gaussian's log normaliser."""
    return -log_diag.sum(-1) - 0.5 * log_diag.shape[-1] * math.log(2.0 * math.pi)
