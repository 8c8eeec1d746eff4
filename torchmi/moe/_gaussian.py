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


def raw_from_moments(second: torch.Tensor, cov_type: str, reg: float) -> torch.Tensor:
    """Unconstrained parameter from weighted second moments, regularised by ``reg`` on the diagonal.

    ``second`` is (K, d, d) for ``"full"``, (K, d) per-dimension variances for ``"diag"`` and
    ``"spherical"`` (the latter averages them, as scikit-learn does).
    """
    if cov_type == "full":
        eye = torch.eye(second.shape[-1], dtype=second.dtype, device=second.device)
        chol, info = torch.linalg.cholesky_ex(second + reg * eye)
        if bool((info > 0).any()):  # only reachable with reg_covar = 0 and a rank-deficient set
            scale = second.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1.0)[:, None, None]
            chol = torch.linalg.cholesky(second + 1e-10 * scale * eye
                                         + torch.finfo(second.dtype).eps * eye)
        return torch.tril(chol, -1) + torch.diag_embed(chol.diagonal(dim1=-2, dim2=-1).log())
    var = second if cov_type == "diag" else second.mean(-1)
    return 0.5 * (var + reg).clamp_min(torch.finfo(var.dtype).tiny).log()


def weighted_moments(resp: torch.Tensor, diff: torch.Tensor, nk: torch.Tensor,
                     cov_type: str) -> torch.Tensor:
    """Responsibility-weighted second moments of ``diff`` (N, K, d): (K, d, d) or (K, d)."""
    if cov_type == "full":
        return torch.einsum("nk,nkd,nke->kde", resp, diff, diff) / nk[:, None, None]
    return torch.einsum("nk,nkd->kd", resp, diff.square()) / nk[:, None]


def whitener(chol: torch.Tensor) -> torch.Tensor:
    """Inverse Cholesky factors ``L^-1`` (K, d, d): ``|L^-1 (v - m)|^2`` is Mahalanobis."""
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    return torch.linalg.solve_triangular(chol, eye, upper=False)


def log_normal_const(log_diag: torch.Tensor) -> torch.Tensor:
    """``-log det L - d/2 log(2 pi)`` per component (K,): the Gaussian's log normaliser."""
    return -log_diag.sum(-1) - 0.5 * log_diag.shape[-1] * math.log(2.0 * math.pi)
