"""Gated mixture of linear experts (Jacobs et al. 1991; Xu, Jordan & Hinton 1994), seed §2.3.

The model is the conditional density (seed eq. 2.21)

    p(t | x) = sum_j g_j(x) N(t | A_j phi(x), Sigma_j),

with features ``phi(x) = [1, x, x^2, ..., x^degree]`` (elementwise powers) and either

- the Gaussian gate (eqs. 2.13/2.33): ``g_j(x) = a_j N(x|mu_j, S_j) / sum_i a_i N(x|mu_i, S_i)``;
  the model is then also a density on the joint, ``p(x, t) = sum_j a_j N(x|mu_j,S_j) N(t|...)``,
  which exact EM maximises (Xu, Jordan & Hinton 1994);
- the softmax gate (eq. 2.20): ``g(x) = softmax(V [1, x])``, fitted by generalised EM.
"""

from __future__ import annotations

import math
import time
import warnings
from typing import NamedTuple

import torch
from torch import nn

from .._distributed import Collective
from .._validation import (
    as_tensor,
    check_finite,
    check_generator,
    check_int,
    check_last_dim,
    check_ndim,
    check_positive,
)
from ..errors import FitError, ShapeError
from ..history import FitHistory
from . import _gaussian as G
from .init import INIT_METHODS, kmeans_labels, random_labels, section_labels

GATES = ("gaussian", "softmax")


class _Terms(NamedTuple):
    """Per-component log terms of a batch: everything the E-step and the metrics need."""

    log_gate: torch.Tensor        # (..., K) log g_j(x)
    log_px: torch.Tensor | None   # (...,) log p(x) of the Gaussian gate, None for softmax
    log_expert: torch.Tensor      # (..., K) log N(t | A_j phi(x), Sigma_j)
    phi: torch.Tensor             # (..., F) expert features
    weight: torch.Tensor          # (K, O, F) expert weights A_j

    def cond(self) -> torch.Tensor:
        """log p(t | x) (...,) by log-sum-exp (eq. 2.21)."""
        return torch.logsumexp(self.log_gate + self.log_expert, -1)

    def joint(self) -> torch.Tensor:
        """log p(x, t) (...,) for the Gaussian gate."""
        return self.cond() + self.log_px

    def posterior(self) -> torch.Tensor:
        """Responsibilities (..., K) (eq. 2.29)."""
        return torch.softmax(self.log_gate + self.log_expert, -1)

    def mean(self) -> torch.Tensor:
        """Conditional mean (..., O): gate-weighted expert means (eq. 2.12)."""
        return mixture_mean(self.log_gate.exp(), self.weight, self.phi)


def mixture_mean(gate: torch.Tensor, weight: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """``sum_j g_j A_j phi`` (..., O) from gate (..., K), weights (K, O, F), features (..., F).

    As ``(sum_j g_j A_j) phi``: one (K, O*F) product instead of K expert means per point.
    """
    k, o, f = weight.shape
    return ((gate @ weight.reshape(k, o * f)).unflatten(-1, (o, f)) @ phi[..., None])[..., 0]


class _EMData:
    """What every E-step of one fit reuses, component-major (K on dim 0, N contiguous).

    The E-step's log-densities are quadratic forms in the joint features ``u = [phi(x), t]``
    (P = F + O), so they are linear in the products ``u'_a u'_b`` (a <= b) of the centred
    features ``u' = u - u_bar`` (``u_bar`` the shard's mean, 0 in the constant feature, so
    ``u'_0 = 1``): ``outer_t`` (Q, N), Q = P(P+1)/2, holds these products once per fit, the
    pairs in the order ``a, b`` (:meth:`order`): first ``u'_0 u'_f = phi'_f`` (f < F), then
    the pairs within ``x`` (so that the Gaussian gate's quadratic form is in the first
    ``F + D(D+1)/2`` rows), then the others. One E-step block is then two GEMMs
    (:meth:`MixtureOfExperts._e_step`); the same products, weighted by the responsibilities,
    are the M-step's moments.
    Centring keeps the expanded quadratic forms as accurate as the whitened residuals they
    replace: its terms are of the size of the data's spread, not of its offset.

    ``outer_sum`` (Q,): ``sum_n u_n u_n^T`` (raw, upper triangle in ``triu_indices`` order), for
    re-initialising a collapsed component; ``resp`` (K, N) and ``ll``, ``cond`` (N,): the
    last E-step's responsibilities and per-point log-likelihoods; ``tables`` (2, K, block): a
    preallocated buffer for a block's gate and joint log-terms (refilling it costs no page
    faults).

    The E-step runs block by block (:attr:`BLOCK` points): a pass of one elementwise op over
    the whole (K, N) table streams it through memory (12.8 MB at N = 100k, K = 16, float64),
    while a block's tables stay in the cache through the ops the E-step makes on them.
    """

    BLOCK = 8192

    def __init__(self, model: MixtureOfExperts, x: torch.Tensor, t: torch.Tensor,
                 block: int | None = None) -> None:
        u = torch.cat([model.features(x), t], 1)
        n, k = x.shape[0], model.n_experts
        self.a, self.b = self.order(model.in_dim, model.n_features, u.shape[1], u.device)
        self.pair_scale = torch.where(self.a == self.b, -1.0, -2.0).to(u.dtype)
        self.center = u.mean(0)
        self.center[0] = 0.0
        ut = (u - self.center).T.contiguous()
        self.outer_t = u.new_empty(self.a.shape[0], n)               # (Q, N)
        for row, (i, j) in enumerate(zip(self.a.tolist(), self.b.tolist(), strict=True)):
            torch.mul(ut[i], ut[j], out=self.outer_t[row])   # pairs of features: no temporaries
        self.outer_sum = self.raw_moments(self.outer_t.sum(1)[None])[0]
        self.block = max(1, min(n, self.BLOCK if block is None else block))
        self.tables = u.new_empty(2, k, self.block)
        self.resp = u.new_empty(k, n)
        self.ll, self.cond = u.new_empty(n), u.new_empty(n)

    @staticmethod
    def order(d: int, f: int, p: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """The pairs ``a <= b`` of the P joint features (Q each): ``(0, f)`` for f < F (pair
        f), then those within ``x`` (``1 <= a <= b <= D``), then the rest, each group in
        ``triu_indices`` order."""
        a, b = torch.triu_indices(p, p, device=device)
        group = torch.where((a == 0) & (b < f), 0, torch.where((a >= 1) & (b <= d), 1, 2))
        keep = torch.argsort(group, stable=True)
        return a[keep], b[keep]

    def raw_moments(self, packed: torch.Tensor) -> torch.Tensor:
        """Moments of the raw features from those of the centred ones, both (K, Q) (input in
        :meth:`order`, output in ``triu_indices`` order): with ``m = sum r u'`` (the pairs
        ``(0, a)``) and ``n = sum r``, ``sum r u u^T = sum r u' u'^T + m u_bar^T + u_bar m^T
        + n u_bar u_bar^T``."""
        p = self.center.shape[0]
        sym = packed.new_empty(packed.shape[0], p, p)
        sym[:, self.a, self.b] = packed
        sym[:, self.b, self.a] = packed
        first, c = sym[:, :, 0], self.center
        sym += (first[:, :, None] * c + c[:, None] * first[:, None, :]
                + sym[:, :1, :1] * (c[:, None] * c))
        ta, tb = torch.triu_indices(p, p, device=packed.device)
        return sym[:, ta, tb]


def joint_outer(u: torch.Tensor) -> torch.Tensor:
    """Upper triangle ``u_a u_b, a <= b`` (N, P(P+1)/2) of the joint features ``u`` (N, P)."""
    a, b = torch.triu_indices(u.shape[1], u.shape[1], device=u.device)
    return u[:, a] * u[:, b]


class MixtureOfExperts(nn.Module):
    """Mixture of linear experts with a Gaussian or softmax gate.

    Args:
        in_dim: input dimension D of ``x``.
        out_dim: output dimension O of ``t``.
        n_experts: number of experts K.
        gate: ``"gaussian"`` (Xu–Jordan–Hinton gate, eq. 2.33) or ``"softmax"`` (eq. 2.20).
        gate_covariance: ``"full"``, ``"diag"`` or ``"spherical"`` covariance of the Gaussian gate.
        expert_covariance: ``"full"``, ``"diag"`` or ``"spherical"`` noise of each expert.
        degree: polynomial degree of the expert features (1: linear experts ``[1, x]``).
        fixed_variance: if given, every expert's noise is ``fixed_variance * I`` and is never
            fitted (the seed's Fig. 5.6 uses 0.34); stored as a buffer.

    Parameters (unconstrained, see ``_gaussian``): ``gate_logits`` (K,), ``gate_means`` (K, D),
    ``gate_scale`` (Gaussian gate) or ``gate_weight`` (K, D+1) (softmax gate);
    ``expert_weight`` (K, O, F) with F = 1 + D * degree and ``expert_scale``.
    """

    def __init__(self, in_dim: int, out_dim: int, n_experts: int, gate: str = "gaussian",
                 gate_covariance: str = "full", expert_covariance: str = "full",
                 degree: int = 1, fixed_variance: float | None = None) -> None:
        super().__init__()
        self.in_dim = check_int(in_dim, "in_dim")
        self.out_dim = check_int(out_dim, "out_dim")
        self.n_experts = check_int(n_experts, "n_experts")
        self.degree = check_int(degree, "degree")
        for name, value, allowed in (("gate", gate, GATES),
                                     ("gate_covariance", gate_covariance, G.COV_TYPES),
                                     ("expert_covariance", expert_covariance, G.COV_TYPES)):
            if value not in allowed:
                raise ValueError(f"{name}: expected one of {allowed}, got {value!r}")
        self.gate_type = gate
        self.gate_covariance = gate_covariance
        self.expert_covariance = expert_covariance
        self.fixed_variance = (None if fixed_variance is None
                               else check_positive(fixed_variance, "fixed_variance"))
        k, d, o = self.n_experts, self.in_dim, self.out_dim
        if gate == "gaussian":
            self.gate_logits = nn.Parameter(torch.zeros(k))
            self.gate_means = nn.Parameter(torch.zeros(k, d))
            self.gate_scale = nn.Parameter(torch.zeros(G.raw_shape(gate_covariance, k, d)))
        else:
            self.gate_weight = nn.Parameter(torch.zeros(k, d + 1))
        self.expert_weight = nn.Parameter(torch.zeros(k, o, self.n_features))
        scale = torch.zeros(G.raw_shape(expert_covariance, k, o))
        if self.fixed_variance is None:
            self.expert_scale = nn.Parameter(scale)
        else:
            self.register_buffer("expert_scale", scale)
            self._set_noise_variance(self.fixed_variance)

    # ------------------------------------------------------------------ configuration
    @property
    def n_features(self) -> int:
        """Number F of expert features ``[1, x, ..., x^degree]``."""
        return 1 + self.in_dim * self.degree

    def config(self) -> dict:
        """JSON-serialisable constructor arguments (``type(m)(**m.config())`` rebuilds ``m``)."""
        return {"in_dim": self.in_dim, "out_dim": self.out_dim, "n_experts": self.n_experts,
                "gate": self.gate_type, "gate_covariance": self.gate_covariance,
                "expert_covariance": self.expert_covariance, "degree": self.degree,
                "fixed_variance": self.fixed_variance}

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.config().items())

    def _set_noise_variance(self, variance: float) -> None:
        """Write ``variance * I`` into every expert's noise (any covariance type)."""
        with torch.no_grad():
            self.expert_scale.zero_()
            log_std = 0.5 * math.log(variance)
            if self.expert_covariance == "full":
                self.expert_scale.diagonal(dim1=-2, dim2=-1).fill_(log_std)
            else:
                self.expert_scale.fill_(log_std)

    # ------------------------------------------------------------------ input checks
    def _ref(self) -> torch.Tensor:
        return self.expert_weight

    def _check_x(self, x, name: str = "x") -> torch.Tensor:
        ref = self._ref()
        x = check_finite(as_tensor(x, name, dtype=ref.dtype, device=ref.device), name)
        check_ndim(x, name, range(1, 64), "(..., in_dim)")
        check_last_dim(x, name, self.in_dim, "in_dim")
        return x

    def _check_xt(self, x, t) -> tuple[torch.Tensor, torch.Tensor]:
        x = self._check_x(x)
        ref = self._ref()
        t = check_finite(as_tensor(t, "t", dtype=ref.dtype, device=ref.device), "t")
        check_ndim(t, "t", range(1, 64), "(..., out_dim)")
        check_last_dim(t, "t", self.out_dim, "out_dim")
        if x.shape[:-1] != t.shape[:-1]:
            raise ShapeError(f"x and t: leading shapes must match, got x {tuple(x.shape)} "
                             f"and t {tuple(t.shape)}")
        return x, t

    def _check_fit_data(self, x, t, t_true, comm: Collective | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Checked fit data; with a distributed ``comm``, every rank checks its own shard (a
        failure on any rank raises :class:`~torchmi.errors.RankError` on all of them) and the
        union must hold ``n_experts`` points."""
        comm = comm or Collective()
        x, t, t_true = comm.checked(lambda: self._check_shard(x, t, t_true, comm.active),
                                    "checking the fit data (x, t)")
        n = int(comm.sizes(x.shape[0], x.device).sum()) if comm.active else x.shape[0]
        if n < self.n_experts:
            raise ValueError(f"x: need at least n_experts={self.n_experts} points to fit, "
                             f"got N={n}")
        return x, t, t_true

    def _check_shard(self, x, t, t_true, sharded: bool
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x, t = self._check_xt(x, t)
        check_ndim(x, "x", (2,), "(N, in_dim) for fitting")
        if sharded and x.shape[0] == 0:
            raise ValueError("x: this rank's shard is empty (N=0); give every rank data")
        if t_true is None:
            return x, t, t
        t_true = check_finite(as_tensor(t_true, "t_true", dtype=t.dtype, device=t.device),
                              "t_true")
        if t_true.shape != t.shape:
            raise ShapeError(f"t_true: expected shape {tuple(t.shape)} (as t), "
                             f"got {tuple(t_true.shape)}")
        return x, t, t_true

    # ------------------------------------------------------------------ model pieces
    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Expert features ``phi(x) = [1, x, x^2, ..., x^degree]``: (..., D) -> (..., F)."""
        powers = [x.pow(p) for p in range(1, self.degree + 1)]
        return torch.cat([torch.ones_like(x[..., :1]), *powers], -1)

    def _gate_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The gate as a matrix on the features: ``w`` (R*K, F) and ``const`` (K,).

        Gaussian gate (R = D): row ``r*K + j`` of ``w @ phi(x)`` is component r of the whitened
        input ``z_j = L_j^-1 (x - mu_j) / sqrt(2)`` (``phi = [1, x, ...]``, ``S_j = L_j L_j^T``),
        so that ``log a_j N(x | mu_j, S_j) = const_j - |z_j|^2`` (eq. 2.33).
        Softmax gate (R = 1): ``w @ phi(x)`` are the logits ``V [1, x]`` (eq. 2.20), const 0.
        """
        k, d, f = self.n_experts, self.in_dim, self.n_features
        if self.gate_type == "softmax":
            w = torch.cat([self.gate_weight, self.gate_weight.new_zeros(k, f - 1 - d)], 1)
            return w, w.new_zeros(k)
        chol, log_diag = G.scale_tril(self.gate_scale, self.gate_covariance, d)
        inv = math.sqrt(0.5) * G.whitener(chol)                   # (K, D, D)
        w = torch.cat([-(inv @ self.gate_means[..., None]), inv, inv.new_zeros(k, d, f - 1 - d)],
                      2)
        return G.rows(w), torch.log_softmax(self.gate_logits, 0) + G.log_normal_const(log_diag)

    def _expert_rows(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The experts as a matrix on ``u = [phi(x), t]``: ``w`` (O*K, F+O), ``const`` (K,).

        Row ``r*K + j`` of ``w @ u`` is component r of ``z_j = L_j^-1 (t - A_j phi(x)) / sqrt(2)``
        (``Sigma_j = L_j L_j^T``): no (N, K, O) residual is formed, and
        ``log N(t | A_j phi(x), Sigma_j) = const_j - |z_j|^2``.
        """
        chol, log_diag = G.scale_tril(self.expert_scale, self.expert_covariance, self.out_dim)
        inv = math.sqrt(0.5) * G.whitener(chol)                   # (K, O, O)
        return G.rows(torch.cat([-(inv @ self.expert_weight), inv], 2)), G.log_normal_const(
            log_diag)

    def _log_gate(self, phi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """log g_j(x) (..., K) and, for the Gaussian gate, log p(x) (...,), from phi(x) (..., F)."""
        w, const = self._gate_rows()
        z = phi @ w.T
        if self.gate_type == "softmax":
            return torch.log_softmax(z, -1), None
        log_joint = const - G.block_sq_sum(z, self.in_dim)   # log a_j N(x | mu_j, S_j)
        log_px = torch.logsumexp(log_joint, -1)
        return log_joint - log_px[..., None], log_px

    def _terms(self, x: torch.Tensor, t: torch.Tensor) -> _Terms:
        """All log terms of a batch (differentiable; the EM loop uses :meth:`_e_step`)."""
        phi = self.features(x)
        log_gate, log_px = self._log_gate(phi)
        w, const = self._expert_rows()
        z = torch.cat([phi, t], -1) @ w.T
        log_expert = const - G.block_sq_sum(z, self.out_dim)
        return _Terms(log_gate, log_px, log_expert, phi, self.expert_weight)

    # ------------------------------------------------------------------ public queries
    def gate(self, x) -> torch.Tensor:
        """Gate probabilities ``g_j(x)`` (eq. 2.13/2.33 or 2.20): (..., D) -> (..., K)."""
        return self._log_gate(self.features(self._check_x(x)))[0].exp()

    def log_prob(self, x, t) -> torch.Tensor:
        """Conditional log-density ``log p(t | x)`` (eq. 2.21) by log-sum-exp: (...,)."""
        return self._terms(*self._check_xt(x, t)).cond()

    def joint_log_prob(self, x, t) -> torch.Tensor:
        """Joint log-density ``log p(x, t)`` (...,), the objective of EM; Gaussian gate only."""
        if self.gate_type != "gaussian":
            raise ValueError("joint_log_prob: needs gate='gaussian' (a softmax gate models "
                             f"only p(t | x)), got gate={self.gate_type!r}")
        return self._terms(*self._check_xt(x, t)).joint()

    def responsibilities(self, x, t) -> torch.Tensor:
        """Posterior ``P(j | x, t)`` (eq. 2.29): (..., K)."""
        return self._terms(*self._check_xt(x, t)).posterior()

    def predict(self, x, return_var: bool = False
                ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Conditional mean ``E[t | x] = sum_j g_j(x) A_j phi(x)`` (eq. 2.12): (..., O).

        With ``return_var=True`` also the per-output conditional variance (..., O) by the law
        of total variance, ``sum_j g_j (diag Sigma_j + m_j^2) - E[t|x]^2``.
        """
        phi = self.features(self._check_x(x))
        g = self._log_gate(phi)[0].exp()
        means = torch.einsum("kof,...f->...ko", self.expert_weight, phi)
        mean = torch.einsum("...k,...ko->...o", g, means)
        if not return_var:
            return mean
        chol, _ = G.scale_tril(self.expert_scale, self.expert_covariance, self.out_dim)
        noise_var = chol.square().sum(-1)                         # diag(L L^T), (K, O)
        second = torch.einsum("...k,...ko->...o", g, noise_var + means.square())
        return mean, (second - mean.square()).clamp_min(0.0)

    def sample(self, x, generator: torch.Generator | None = None) -> torch.Tensor:
        """One draw ``t ~ p(t | x)`` per input (ancestral: expert from the gate, then its noise).

        ``x`` (..., D) -> (..., O).
        """
        check_generator(generator)
        phi = self.features(self._check_x(x))
        g = self._log_gate(phi)[0].exp()
        flat = g.reshape(-1, self.n_experts)
        j = torch.multinomial(flat, 1, generator=generator)[:, 0].reshape(g.shape[:-1])
        weight = self.expert_weight[j]                            # (..., O, F)
        mean = (weight @ phi[..., None])[..., 0]
        chol, _ = G.scale_tril(self.expert_scale, self.expert_covariance, self.out_dim)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + (chol[j] @ eps[..., None])[..., 0]

    # ------------------------------------------------------------------ EM
    def _moments(self, packed: torch.Tensor) -> torch.Tensor:
        """Symmetric moments (K, P, P) from their upper triangles (K, P(P+1)/2)."""
        p = self.n_features + self.out_dim
        a, b = torch.triu_indices(p, p, device=packed.device)
        moments = packed.new_empty(packed.shape[0], p, p)
        moments[:, a, b] = packed
        moments[:, b, a] = packed
        return moments

    def _m_step(self, packed: torch.Tensor, x: torch.Tensor, resp: torch.Tensor,
                reg_covar: float, hold_noise: bool, newton_steps: int,
                comm: Collective | None = None) -> torch.Tensor:
        """Maximise the expected complete-data log-likelihood (eq. 2.30) given the E-step.

        ``packed`` (K, P(P+1)/2): the sufficient statistics ``M_j = sum_n resp_jn u_n u_n^T`` of
        the joint features ``u = [phi(x), t]`` (upper triangles; ``resp @ joint_outer(u)``,
        summed over the ranks of a distributed fit). Every statistic is a block of ``M_j``:
        ``N_j = M_j[0, 0]``, ``sum l phi phi^T``, ``sum l phi t^T``, ``sum l t t^T`` and, as
        ``phi = [1, x, ...]``, ``sum l x`` and ``sum l x x^T``. Only the softmax gate's Newton
        steps need the points ``x`` (N, D) and responsibilities ``resp`` (K, N) themselves.
        Returns ``N_j`` (K,).
        """
        fit = self._closed_form(packed, reg_covar, hold_noise)
        self.expert_weight.copy_(fit["expert_weight"])
        if not hold_noise:
            self.expert_scale.copy_(fit["expert_scale"])
        if self.gate_type == "gaussian":  # eqs. 2.36–2.38, weighted moments in general
            self.gate_logits.copy_(fit["gate_logits"])
            self.gate_means.copy_(fit["gate_means"])
            self.gate_scale.copy_(fit["gate_scale"])
        else:
            self._softmax_gate_newton(x, resp.T, newton_steps, comm or Collective())
        return fit["count"]

    def _closed_form(self, packed: torch.Tensor, reg_covar: float, hold_noise: bool
                     ) -> dict[str, torch.Tensor]:
        """The closed-form part of the M-step from the moments ``packed`` (K, P(P+1)/2) (see
        :meth:`_m_step`): ``count`` N_j (K,), ``expert_weight`` (eq. 2.46), ``expert_scale``
        (eq. 2.51; unless ``hold_noise``) and, for the Gaussian gate, ``gate_logits``,
        ``gate_means``, ``gate_scale`` (eqs. 2.36–2.38), as raw parameters."""
        d, f = self.in_dim, self.n_features
        dtype, device = packed.dtype, packed.device
        moments = self._moments(packed)
        count = moments[:, 0, 0]
        nk = count + 10 * torch.finfo(dtype).eps
        gram, cross, tt = moments[:, :f, :f], moments[:, :f, f:], moments[:, f:, f:]
        xs, xx = moments[:, 0, 1:1 + d], moments[:, 1:1 + d, 1:1 + d]
        # experts: weighted least squares A_j = (sum l t phi^T)(sum l phi phi^T)^-1 (eq. 2.46)
        eye_f = torch.eye(f, dtype=dtype, device=device)
        ridge = 1e-10 * gram.diagonal(dim1=-2, dim2=-1).mean(-1) + torch.finfo(dtype).eps
        weight, info = torch.linalg.solve_ex(gram + ridge[:, None, None] * eye_f, cross)
        if bool((info != 0).any()):
            raise FitError("x: the experts' weighted least squares is singular (constant or "
                           "collinear input columns?); drop redundant columns of x")
        weight = weight.transpose(1, 2)
        out = {"count": count, "expert_weight": weight}
        if not hold_noise:  # eq. 2.51: sum l (t - A phi)(t - A phi)^T / N_j, expanded
            ab = weight @ cross
            resid = tt - ab - ab.transpose(1, 2) + weight @ gram @ weight.transpose(1, 2)
            out["expert_scale"] = G.raw_from_cov(resid / nk[:, None, None],
                                                 self.expert_covariance, reg_covar)
        if self.gate_type == "gaussian":
            mu = xs / nk[:, None]
            cov = xx / nk[:, None, None] - mu[:, :, None] * mu[:, None, :]
            out.update(gate_logits=(nk / nk.sum()).log(), gate_means=mu,
                       gate_scale=G.raw_from_cov(cov, self.gate_covariance, reg_covar))
        return out

    def _softmax_gate_newton(self, x: torch.Tensor, resp: torch.Tensor, n_steps: int,
                             comm: Collective) -> None:
        """Generalised-EM M-step of the softmax gate: damped Newton (IRLS) with backtracking.

        Maximises ``Q(V) = sum_n sum_j resp_nj log softmax(V psi_n)_j`` (the first term of eq.
        2.30, psi = [1, x]); a step is taken only if Q does not decrease, so EM stays monotone.
        ``x`` (N, D), ``resp`` (N, K): this rank's points; Q, its gradient and its Hessian are
        sums over points, hence summed over the ranks (one all-reduce per Newton step and per
        backtracking trial).
        """
        n, k = resp.shape
        psi = torch.cat([torch.ones_like(x[:, :1]), x], 1)
        fg = psi.shape[1]
        pp = (psi[:, :, None] * psi[:, None, :]).reshape(n, fg * fg)
        eye_k = torch.eye(k, dtype=x.dtype, device=x.device)
        weight = self.gate_weight.detach().clone()

        def q_value(v: torch.Tensor) -> torch.Tensor:
            return comm.sum1((resp * torch.log_softmax(psi @ v.T, -1)).sum())

        q_old = q_value(weight)
        for _ in range(n_steps):  # Newton iterations on the gate, not a loop over data
            g = torch.softmax(psi @ weight.T, -1)
            grad = (resp - g).T @ psi                                             # (K, Fg)
            h_diag = (g.T @ pp).reshape(k, fg, fg)
            h_cross = ((g[:, :, None] * g[:, None, :]).reshape(n, k * k).T @ pp)
            grad, h_diag, h_cross = comm.sum(grad, h_diag, h_cross)
            hess = (eye_k[:, None, :, None] * h_diag[:, :, None, :]
                    - h_cross.reshape(k, k, fg, fg).permute(0, 2, 1, 3)).reshape(k * fg, k * fg)
            # softmax logits are shift-invariant: damping makes the Hessian invertible
            damp = 1e-8 * hess.diagonal().mean() + torch.finfo(x.dtype).eps
            eye_h = torch.eye(k * fg, dtype=x.dtype, device=x.device)
            step = torch.linalg.solve(hess + damp * eye_h, grad.reshape(-1)).reshape(k, fg)
            alpha, accepted = 1.0, False
            for _ in range(30):
                q_new = q_value(weight + alpha * step)
                if bool(q_new >= q_old):
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                break
            weight = weight + alpha * step
            gain = float(q_new - q_old)
            q_old = q_new
            if gain <= 1e-12 * abs(float(q_old)):
                break
        self.gate_weight.copy_(weight)

    def _reinit_collapsed(self, x: torch.Tensor, outer_sum: torch.Tensor, nk: torch.Tensor,
                          point_ll: torch.Tensor, min_count: float, reg_covar: float,
                          hold_noise: bool, comm: Collective | None = None) -> list[int]:
        """Re-initialise components whose responsibility mass ``nk`` (K,) fell below ``min_count``.

        A collapsed component is moved onto the worst-explained points (lowest ``point_ll``,
        (N,)) with the global data covariance and the global least-squares expert (the M-step
        of all points with weight 1: ``outer_sum`` (P(P+1)/2,), this rank's ``sum_n u_n u_n^T``
        (upper triangle), summed over the ranks), and a prior of 1/K; the others are
        renormalised. Returns the collapsed indices.
        """
        comm = comm or Collective()
        bad = torch.nonzero(nk < min_count).flatten()
        if bad.numel() == 0:
            return []
        fit = self._closed_form(comm.sum1(outer_sum)[None], reg_covar, hold_noise)
        self.expert_weight[bad] = fit["expert_weight"][0]
        if not hold_noise:
            self.expert_scale[bad] = fit["expert_scale"][0]
        # the worst-explained points of the union: each rank's worst, then the worst of those
        m = min(bad.numel(), point_ll.shape[0])
        low = torch.topk(point_ll, m, largest=False)
        values, points = comm.cat(low.values), comm.cat(x[low.indices])
        worst = points[torch.topk(values, bad.numel(), largest=False).indices]
        if self.gate_type == "gaussian":
            self.gate_scale[bad] = fit["gate_scale"][0]
            self.gate_means[bad] = worst
            log_prior = torch.log_softmax(self.gate_logits, 0)
            log_prior[bad] = -math.log(self.n_experts)
            self.gate_logits.copy_(torch.log_softmax(log_prior, 0))
        else:
            keep = torch.ones(self.n_experts, dtype=torch.bool, device=x.device)
            keep[bad] = False
            self.gate_weight[bad] = self.gate_weight[keep].mean(0) if bool(keep.any()) else 0.0
        return bad.tolist()

    @torch.no_grad()
    def initialize(self, x, t, method: str = "kmeans", generator: torch.Generator | None = None,
                   reg_covar: float = 1e-6, newton_steps: int = 10,
                   process_group=None) -> list[str]:
        """Set the parameters from a hard partition of the data, by one M-step.

        Args:
            x: inputs (N, D); t: targets (N, O).
            method: ``"sections"`` (seed §5.2.1, along the first principal direction of x),
                ``"kmeans"`` (k-means++ seeding then Lloyd, on the joint ``[x, t]``, O(N K)
                memory) or ``"random"`` (nearest of K random data points in ``[x, t]``).
            generator: source of randomness for ``"kmeans"`` and ``"random"`` (seeded alike on
                every rank of a distributed fit).
            process_group: a ``torch.distributed`` group: ``x``, ``t`` are this rank's shard and
                the partition is that of the union of the shards (see :meth:`fit_em`).

        Returns the events (empty partitions re-initialised), also recorded by ``fit_em``.
        For the softmax gate the hard labels are smoothed (0.9 one-hot + 0.1 uniform) so the
        initial gate weights stay finite.
        """
        comm = Collective(process_group)
        x, t, _ = self._check_fit_data(x, t, None, comm)
        return self._initialize(x, t, method, generator, reg_covar, newton_steps, comm)

    @torch.no_grad()
    def _initialize(self, x: torch.Tensor, t: torch.Tensor, method: str,
                    generator: torch.Generator | None, reg_covar: float, newton_steps: int,
                    comm: Collective) -> list[str]:
        if method not in INIT_METHODS:
            raise ValueError(f"method (init= of fit_em/fit_gradient): expected one of "
                             f"{INIT_METHODS} (or init=None to continue), got {method!r}")
        check_generator(generator)
        reg_covar = check_positive(reg_covar, "reg_covar", allow_zero=True)
        check_int(newton_steps, "newton_steps", minimum=0)
        k = self.n_experts
        if method == "sections":
            labels = section_labels(x, k, comm)
        elif method == "kmeans":
            labels = kmeans_labels(torch.cat([x, t], 1), k, generator, comm=comm)
        else:
            labels = random_labels(torch.cat([x, t], 1), k, generator, comm)
        resp = torch.nn.functional.one_hot(labels, k).to(x.dtype).T       # (K, N)
        if self.gate_type == "softmax":
            resp = 0.9 * resp + 0.1 / k
        hold = self.fixed_variance is not None
        outer = joint_outer(torch.cat([self.features(x), t], 1))
        nk = self._m_step(comm.sum1(resp @ outer), x, resp, reg_covar, hold, newton_steps, comm)
        point_ll = self._terms(x, t).cond()
        bad = self._reinit_collapsed(x, outer.sum(0), nk, point_ll, self._min_count(),
                                     reg_covar, hold, comm)
        return [f"init: empty component(s) {bad} re-initialised"] if bad else []

    def _min_count(self) -> float:
        # fewer effective points than expert features leave the least squares underdetermined
        return float(self.n_features)

    def _objective(self, terms: _Terms, objective: str) -> tuple[torch.Tensor, torch.Tensor]:
        cond = terms.cond()
        return (terms.joint() if objective == "joint" else cond), cond

    def _quadratic_rows(self, data: _EMData
                        ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                   tuple[torch.Tensor, torch.Tensor] | None]:
        """The E-step's log-densities as coefficients on ``data.outer_t``'s centred products.

        With the whitened rows of :meth:`_gate_rows` / :meth:`_expert_rows` moved to the
        centred features (``w u = w u' + w u_bar``: ``w u_bar`` joins the constant column),
        ``log a_j N(x | mu_j, S_j) = const_j - u'^T W_j^T W_j u'`` (``W_j`` the rows of
        component j), the same for each expert, and the softmax gate's logits are linear in
        ``u'_0 u'_a = u'_a``. Returns ``gate`` (K, Qg), the coefficients of ``log g~_j``
        on the first Qg products (Gaussian: ``phi'`` and the pairs within ``x``; softmax:
        ``phi'``),
        ``joint`` (K, Q), those of ``s_j = log g~_j + log N(t | A_j phi, Sigma_j)``, ``mix``
        (O*F, K), the experts' weights on the centred features (``A'_j phi' = A_j phi``), for
        the conditional mean, and for the Gaussian gate the shifts ``(max_j const_j`` of the
        gate, that of ``s)``, taken out of the constant columns so that both tables are
        ``<= 0`` (:func:`~torchmi.moe._gaussian.bounded_exp_`; the E-step adds them back to
        the log-sums); None for the softmax gate, whose logits have no bound.
        """
        k, o, f = self.expert_weight.shape
        d = self.in_dim
        center = data.center

        def quadratic(w: torch.Tensor, const: torch.Tensor, rows: int, q: int) -> torch.Tensor:
            # w (rows*K, p) in G.rows layout: coefficients of const_j - |W_j u'|^2 on the
            # first q pairs (all within the first p features): -(W_j^T W_j)_ab, twice for a < b
            p = w.shape[1]
            w = w.clone()
            w[:, 0] += w @ center[:p]
            wv = w.view(rows, k, p)
            coef = (wv[:, :, data.a[:q]] * wv[:, :, data.b[:q]]).sum(0).mul_(
                data.pair_scale[:q])
            coef[:, 0] += const
            return coef

        w_gate, c_gate = self._gate_rows()
        w_expert, c_expert = self._expert_rows()
        shifts = None
        if self.gate_type == "gaussian":
            shifts = c_gate.max(), (c_gate + c_expert).max()
            gate = quadratic(w_gate, c_gate - shifts[0], d, f + d * (d + 1) // 2)
            c_expert = c_expert - (shifts[1] - shifts[0])
        else:
            gate = w_gate + 0.0                                     # linear: pairs (0, f)
            gate[:, 0] += w_gate @ center[:f]
        joint = quadratic(w_expert, c_expert, o, data.a.shape[0])
        joint[:, :gate.shape[1]] += gate
        weight = self.expert_weight.clone()
        weight[:, :, 0] += weight @ center[:f]
        return gate, joint, weight.reshape(k, o * f).T, shifts

    def _e_step(self, data: _EMData, t_true: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """E-step (eq. 2.29) in place in ``data``'s buffers, components on dim 0, and its
        sufficient statistics, block by block (:class:`_EMData`).

        With ``s_j = log g~_j(x) + log N(t | A_j phi(x), Sigma_j)``, ``g~_j`` the unnormalised gate
        (``a_j N(x | mu_j, S_j)``, or ``exp`` of the softmax logit), both quadratic forms in the
        centred joint features, a block's ``log g~`` and ``s`` are two GEMMs on the products
        ``data.outer_t`` (:meth:`_quadratic_rows`), up to a constant shift; one in-place
        softmax over j gives ``log sum_j exp s_j`` and the responsibilities; an exp of the gate
        gives ``log sum_j g~_j`` and the gate up to its column sum, which is divided out of the
        conditional mean (O values per point) only. ``log p(t|x)`` is the difference.

        Returns this process's moments ``resp @ joint_outer(u)`` (K, P(P+1)/2), sums
        [objective, ``log p(t|x)``, squared error of the conditional mean against ``t_true``
        (N, O), count] (4,), the objective per point (N,) (``log p(x, t)`` for the Gaussian
        gate, ``log p(t|x)`` for softmax) and the responsibilities (K, N) (``data.ll`` and
        ``data.resp``, valid until the next E-step).
        """
        k, o, f = self.expert_weight.shape
        gate_coef, joint_coef, mix, shifts = self._quadratic_rows(data)
        q_gate = gate_coef.shape[1]
        target = t_true.T.contiguous()                                # (O, N)
        gaussian = self.gate_type == "gaussian"
        n = data.resp.shape[1]
        packed_t = data.outer_t.new_zeros(data.outer_t.shape[0], k)
        sq_err = data.outer_t.new_zeros(())
        for a in range(0, n, data.block):  # blocks of points (cache), not a loop per point
            b = min(a + data.block, n)
            outer, tables = data.outer_t[:, a:b], data.tables[:, :, :b - a]   # (Q, m), (2, K, m)
            bounded = shifts is not None
            while True:
                torch.mm(gate_coef, outer[:q_gate], out=tables[0])    # log g~ (shifted)
                torch.mm(joint_coef, outer, out=tables[1])            # s (shifted)
                got = G.bounded_exp_(tables) if bounded else G.shifted_exp_(tables)
                if got is not None:
                    break
                bounded = False  # a point far from every component: shift by column maxima
            (gate_sum, resp_sum), (log_norm, log_sum) = got           # tables[0]: g * gate_sum
            resp = torch.mul(tables[1], resp_sum.reciprocal_(), out=data.resp[:, a:b])
            torch.sub(log_sum, log_norm, out=data.cond[a:b])
            data.ll[a:b] = log_sum if gaussian else data.cond[a:b]
            # eq. 2.12 as (sum_j g_j A'_j) phi': (O*F, K) x (K, m), then O dot products of
            # length F with phi' = [1, x', ...] (the first F rows of outer_t)
            mean = (mix @ tables[0]).view(o, f, -1).mul_(outer[:f]).sum(1)
            sq_err += mean.div_(gate_sum).sub_(target[:, a:b]).square_().sum()
            packed_t.addmm_(outer, resp.T)
        if shifts is not None:   # the constants taken out of the tables
            data.cond.add_(shifts[1] - shifts[0])
            data.ll.add_(shifts[1])
        sums = torch.stack([data.ll.sum(), data.cond.sum(), sq_err, sq_err.new_tensor(float(n))])
        return data.raw_moments(packed_t.T), sums, data.ll, data.resp

    def _e_stats(self, data: _EMData, t_true: torch.Tensor, comm: Collective
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, list[float]]:
        """E-step and its sufficient statistics, summed over the ranks in one all-reduce.

        Returns the moments ``resp @ outer`` (K, P(P+1)/2), this rank's objective per point
        (N,) and responsibilities (K, N), and the means over the union of the shards of the
        objective, of ``log p(t|x)`` and the RMSE (eq. 5.3) against ``t_true`` (N, O).
        """
        packed, sums, ll, resp = self._e_step(data, t_true)
        packed, sums = comm.sum(packed, sums)
        n = float(sums[3])
        metrics = [float(sums[0]) / n, float(sums[1]) / n,
                   math.sqrt(float(sums[2]) / (n * t_true.shape[1]))]
        return packed, ll, resp, metrics

    def _broadcast_parameters(self, comm: Collective) -> None:
        """Rank 0's parameters and buffers on every rank (a fit that starts from the current
        parameters must start from the same ones everywhere)."""
        for tensor in [*self.parameters(), *self.buffers()]:
            comm.broadcast_(tensor.data)

    @torch.no_grad()
    def em_step(self, x, t, reg_covar: float = 1e-6, newton_steps: int = 10,
                process_group=None) -> float:
        """One EM iteration (E-step eq. 2.29, then the M-step of ``fit_em``).

        ``x`` (N, D), ``t`` (N, O); with ``process_group``, this rank's shard (see
        :meth:`fit_em`; every rank takes the same M-step). Returns the mean objective
        log-likelihood per point at the parameters *before* the update (joint for the Gaussian
        gate, conditional for softmax), over the union of the shards. A collapsed component is
        re-initialised with a ``RuntimeWarning``.
        """
        comm = Collective(process_group)
        x, t, _ = self._check_fit_data(x, t, None, comm)
        reg_covar = check_positive(reg_covar, "reg_covar", allow_zero=True)
        check_int(newton_steps, "newton_steps", minimum=0)
        data = _EMData(self, x, t)
        packed, ll, resp, metrics = self._e_stats(data, t, comm)
        hold = self.fixed_variance is not None
        nk = self._m_step(packed, x, resp, reg_covar, hold, newton_steps, comm)
        bad = self._reinit_collapsed(x, data.outer_sum, nk, ll, self._min_count(), reg_covar, hold,
                                     comm)
        if bad:
            warnings.warn(f"em_step: component(s) {bad} collapsed, re-initialised", RuntimeWarning)
        return metrics[0]

    @torch.no_grad()
    def fit_em(self, x, t, n_iter: int = 100, tol: float = 1e-6, init: str | None = "kmeans",
               generator: torch.Generator | None = None, reg_covar: float = 1e-6,
               fixed_variance: float | None = None, newton_steps: int = 10,
               t_true=None, process_group=None) -> FitHistory:
        """Fit by expectation–maximisation (Xu, Jordan & Hinton 1994; seed §2.3).

        E-step: responsibilities (eq. 2.29). M-step: Gaussian gate in closed form (weighted
        priors, means, covariances; eqs. 2.36–2.38 for the spherical case), experts by weighted
        least squares (eq. 2.46) and weighted residual covariances (eq. 2.51); the softmax gate
        by ``newton_steps`` damped Newton/IRLS steps with backtracking (generalised EM). Every
        iteration is guaranteed not to decrease the objective, except where a collapsed
        component is re-initialised (recorded in ``events``).

        Distributed: with ``process_group`` (an initialised ``torch.distributed`` group, e.g.
        ``torch.distributed.group.WORLD``), call it on every rank with that rank's shard of the
        data; the fit is that of the union of the shards (in rank order). Each iteration sums
        the E-step's sufficient statistics (the moments ``sum_n resp_jn u_n u_n^T`` of the joint
        features, the log-likelihood and squared-error sums) over the ranks in one all-reduce,
        and every rank takes the same M-step (the softmax gate's Newton steps all-reduce their
        gradient and Hessian). The initialisers are computed on the union as well (global
        moments, and random draws made alike on every rank from the same ``generator`` seed), so
        the parameters equal the single-process fit of the concatenated data up to round-off.
        A shard that fails its checks (wrong shape, NaN) raises
        :class:`~torchmi.errors.RankError` on every rank, naming the failed rank.

        Args:
            x: inputs (N, D), N >= n_experts. t: targets (N, O).
            n_iter: maximum number of iterations.
            tol: stop when the mean log-likelihood changes by less than ``tol`` (0: run all).
            init: ``"sections"``, ``"kmeans"``, ``"random"`` (see :meth:`initialize`) or None to
                start from the current parameters.
            generator: randomness of the initialiser.
            reg_covar: added to the diagonal of every fitted covariance.
            fixed_variance: hold every expert's noise at ``fixed_variance * I`` during this fit
                (as the seed's Fig. 5.6); the module's own ``fixed_variance`` always holds it.
            newton_steps: Newton steps per M-step of the softmax gate.
            t_true: values (N, O) the RMSE (eq. 5.3) is measured against (default ``t``), e.g.
                the noise-free function.
            process_group: see above; None (default) fits in this process alone.

        Returns:
            :class:`~torchmi.FitHistory` (``method="em"``): ``loglik`` the mean objective
            (joint ``log p(x, t)`` for the Gaussian gate, ``log p(t|x)`` for softmax) after each
            iteration, ``cond_loglik``, ``rmse``, cumulative ``seconds``, ``events``.
        """
        start = time.perf_counter()
        comm = Collective(process_group)
        x, t, t_true = self._check_fit_data(x, t, t_true, comm)
        n_iter = check_int(n_iter, "n_iter")
        tol = check_positive(tol, "tol", allow_zero=True)
        reg_covar = check_positive(reg_covar, "reg_covar", allow_zero=True)
        check_int(newton_steps, "newton_steps", minimum=0)
        hist = FitHistory(method="em")
        if init is not None:
            hist.events += self._initialize(x, t, init, generator, reg_covar, newton_steps, comm)
        else:
            self._broadcast_parameters(comm)
        if fixed_variance is not None:  # after init: the experts' least squares ignore the noise
            self._set_noise_variance(check_positive(fixed_variance, "fixed_variance"))
        hold = self.fixed_variance is not None or fixed_variance is not None
        min_count = self._min_count()
        data = _EMData(self, x, t)
        packed, ll, resp, (prev, _, _) = self._e_stats(data, t_true, comm)
        for it in range(1, n_iter + 1):
            nk = self._m_step(packed, x, resp, reg_covar, hold, newton_steps, comm)
            bad = self._reinit_collapsed(x, data.outer_sum, nk, ll, min_count, reg_covar, hold,
                                         comm)
            if bad:
                hist.events.append(f"iter {it}: component(s) {bad} collapsed "
                                   f"(responsibility mass < {min_count:g}), re-initialised")
            packed, ll, resp, (cur, cond, rmse) = self._e_stats(data, t_true, comm)
            hist.record(loglik=cur, cond_loglik=cond, rmse=rmse,
                        seconds=time.perf_counter() - start)
            if abs(cur - prev) < tol and not bad:
                hist.converged = True
                break
            prev = cur
        return hist

    @torch.no_grad()
    def fit_em_stream(self, chunks, n_iter: int = 100, tol: float = 1e-6,
                      init: str | None = "kmeans", generator: torch.Generator | None = None,
                      reg_covar: float = 1e-6, method: str = "exact", alpha: float = 0.6,
                      process_group=None) -> FitHistory:
        """EM over data that does not fit in memory, one chunk at a time (Gaussian gate).

        ``chunks``: a re-iterable of ``(x (n, D), t (n, O))`` pairs, e.g.
        :class:`~torchmi.moe.NpyChunks` (memory-mapped ``.npy`` files) or a list of tensors.

        - ``method="exact"``: batch EM. Each iteration is one pass that sums the E-step's
          sufficient statistics ``sum_n resp_jn u_n u_n^T`` over the chunks (and the ranks), then
          one M-step: the same iterates as :meth:`fit_em` on the concatenated chunks, with one
          chunk of working memory.
        - ``method="stepwise"``: stepwise (online) EM (Cappé & Moulines 2009; mini-batch form
          of Liang & Klein 2009): after each chunk ``c`` (the k-th, from 0), the running
          per-point statistics ``s <- (1 - g_k) s + g_k s_c`` with ``g_k = (k + 1)^-alpha``,
          ``0.5 < alpha <= 1``, then an M-step from ``s``. ``n_iter`` counts passes; one pass
          already gives a fit (its held-out log-likelihood against the exact fit is in the
          README's scale-out section).

        The Gaussian gate only: its joint model has finite sufficient statistics (the softmax
        gate's Newton M-step needs every point's responsibilities; fit it with :meth:`fit_em`).
        ``init`` runs on the first chunk (of every rank: their union); None keeps the current
        parameters. ``process_group``: as in :meth:`fit_em`, each rank streams its own chunks
        (:class:`~torchmi.moe.NpyChunks` gives every rank the same number of chunks).

        Returns:
            :class:`~torchmi.FitHistory` (``method="em"`` or ``"stepwise_em"``): per iteration
            (pass) the mean joint log-likelihood, ``cond_loglik`` and ``rmse`` (exact: after
            the update, as :meth:`fit_em`; stepwise: averaged over the pass's chunks, each before
            its update), cumulative ``seconds``, ``events``.
        """
        start = time.perf_counter()
        if self.gate_type != "gaussian":
            raise ValueError("gate: fit_em_stream needs gate='gaussian' (the softmax gate's "
                             "M-step needs every point's responsibilities; use fit_em)")
        if method not in ("exact", "stepwise"):
            raise ValueError(f"method: expected 'exact' or 'stepwise', got {method!r}")
        if not 0.5 < float(alpha) <= 1.0:
            raise ValueError(f"alpha: expected 0.5 < alpha <= 1 (Cappé & Moulines 2009), "
                             f"got {alpha!r}")
        comm = Collective(process_group)
        n_iter = check_int(n_iter, "n_iter")
        tol = check_positive(tol, "tol", allow_zero=True)
        reg_covar = check_positive(reg_covar, "reg_covar", allow_zero=True)
        hist = FitHistory(method="em" if method == "exact" else "stepwise_em")
        if init is not None:
            x0, t0 = comm.checked(lambda: next(iter(chunks)), "reading the first chunk")
            x0, t0, _ = self._check_fit_data(x0, t0, None, comm)
            hist.events += self._initialize(x0, t0, init, generator, reg_covar, 0, comm)
        else:
            self._broadcast_parameters(comm)
        hold = self.fixed_variance is not None
        if method == "stepwise":
            return self._stepwise_em(chunks, n_iter, alpha, reg_covar, hold, comm, hist, start)
        packed, sums, worst, outer_sum = self._stream_pass(chunks, comm)
        prev = float(sums[0] / sums[3])
        for it in range(1, n_iter + 1):
            nk = self._m_step(packed, worst[1], None, reg_covar, hold, 0, comm)
            bad = self._reinit_collapsed(worst[1], outer_sum, nk, worst[0],
                                         self._min_count(), reg_covar, hold, comm)
            if bad:
                hist.events.append(f"iter {it}: component(s) {bad} collapsed, re-initialised")
            packed, sums, worst, outer_sum = self._stream_pass(chunks, comm)
            cur, n = float(sums[0] / sums[3]), float(sums[3])
            hist.record(loglik=cur, cond_loglik=float(sums[1]) / n,
                        rmse=math.sqrt(float(sums[2]) / (n * self.out_dim)),
                        seconds=time.perf_counter() - start)
            if abs(cur - prev) < tol and not bad:
                hist.converged = True
                break
            prev = cur
        return hist

    def _chunk_stats(self, x, t) -> tuple[torch.Tensor, torch.Tensor, _EMData, torch.Tensor,
                                          torch.Tensor]:
        """E-step of one chunk: moments (K, P(P+1)/2), sums [objective, log p(t|x), squared
        error, count] (4,), the chunk's buffers, objective per point and the checked x."""
        x, t, _ = self._check_shard(x, t, None, True)
        data = _EMData(self, x, t)
        packed, sums, ll, _ = self._e_step(data, t)
        return packed, sums, data, ll, x

    def _stream_pass(self, chunks, comm: Collective):
        """One pass of exact streamed EM: the E-step statistics summed over the chunks, then
        over the ranks (one all-reduce), the K worst-explained points seen (for re-initialising
        a collapsed component) and this rank's ``sum_n u_n u_n^T``."""
        def local_pass():
            packed = sums = outer_sum = worst_ll = worst_x = None
            for x, t in chunks:
                p, s, data, ll, x = self._chunk_stats(x, t)
                packed = p if packed is None else packed.add_(p)
                sums = s if sums is None else sums.add_(s)
                o = data.outer_sum
                outer_sum = o if outer_sum is None else outer_sum.add_(o)
                low = torch.topk(ll, min(self.n_experts, ll.shape[0]), largest=False)
                cand_ll = low.values if worst_ll is None else torch.cat([worst_ll, low.values])
                cand_x = x[low.indices] if worst_x is None else torch.cat([worst_x,
                                                                            x[low.indices]])
                keep = torch.topk(cand_ll, min(self.n_experts, cand_ll.shape[0]), largest=False)
                worst_ll, worst_x = keep.values, cand_x[keep.indices]
            if packed is None:
                raise ValueError("chunks: yielded no (x, t) chunk")
            return packed, sums, (worst_ll, worst_x), outer_sum

        # a chunk that fails (unreadable, NaN) on one rank stops every rank, naming it
        packed, sums, worst, outer_sum = comm.checked(local_pass, "streaming the chunks")
        packed, sums = comm.sum(packed, sums)
        return packed, sums, worst, outer_sum

    def _next_chunk_stats(self, it, comm: Collective
                          ) -> tuple[torch.Tensor, torch.Tensor, int]:
        """The next chunk's E-step statistics summed over the ranks (one mini-batch), and how
        many ranks still had a chunk; a chunk that fails on any rank stops every rank."""
        def local():
            item = next(it, None)
            return None if item is None else self._chunk_stats(*item)[:2]

        got = comm.checked(local, "streaming the chunks")
        ref = self.expert_weight
        q = (self.n_features + self.out_dim) * (self.n_features + self.out_dim + 1) // 2
        p, s = got if got is not None else (ref.new_zeros(self.n_experts, q), ref.new_zeros(4))
        p, s, live = comm.sum(p, s, ref.new_tensor([float(got is not None)]))
        return p, s, int(live)

    def _stepwise_em(self, chunks, n_passes: int, alpha: float, reg_covar: float, hold: bool,
                     comm: Collective, hist: FitHistory, start: float) -> FitHistory:
        """Stepwise EM (see :meth:`fit_em_stream`): an M-step after every chunk."""
        running, k = None, 0
        for _ in range(n_passes):
            total, it = None, iter(chunks)
            while True:
                p, s, live = self._next_chunk_stats(it, comm)
                if live == 0:
                    break
                if live != comm.world_size:
                    raise ValueError("chunks: the ranks yielded different numbers of chunks "
                                     "(NpyChunks gives every rank the same number)")
                gain = (k + 1.0) ** -alpha
                stats = p / s[3]                       # per-point statistics of the mini-batch
                running = stats if running is None else running.mul_(1 - gain).add_(gain * stats)
                self._m_step(running, None, None, reg_covar, hold, 0, comm)
                total = s if total is None else total + s
                k += 1
            if total is None:
                raise ValueError("chunks: yielded no (x, t) chunk")
            n = float(total[3])
            hist.record(loglik=float(total[0]) / n, cond_loglik=float(total[1]) / n,
                        rmse=math.sqrt(float(total[2]) / (n * self.out_dim)),
                        seconds=time.perf_counter() - start)
        return hist

    # ------------------------------------------------------------------ gradient descent
    def fit_gradient(self, x, t, n_iter: int = 500, lr: float | None = None,
                     optimizer: str = "adam", objective: str | None = None,
                     init: str | None = None, generator: torch.Generator | None = None,
                     t_true=None, process_group=None) -> FitHistory:
        """Maximise the log-likelihood with ``torch.optim`` through the unconstrained parameters.

        Priors enter through a log-softmax, covariances through Cholesky factors with
        log-parameterised diagonals, so every step stays a valid model.

        Args:
            x: inputs (N, D); t: targets (N, O).
            n_iter: optimiser steps (for L-BFGS: iterations, each with a strong-Wolfe search).
            lr: learning rate (default 1e-2 for Adam, 1 for L-BFGS).
            optimizer: ``"adam"`` or ``"lbfgs"``.
            objective: ``"joint"`` (mean ``log p(x, t)``, what EM maximises; Gaussian gate only,
                its default) or ``"conditional"`` (mean ``log p(t | x)``; default for softmax).
            init: as in :meth:`fit_em`; None (default) starts from the current parameters.
            generator: randomness of the initialiser.
            t_true: values the RMSE (eq. 5.3) is measured against (default ``t``).
            process_group: a ``torch.distributed`` group: ``x``, ``t`` are this rank's shard;
                each evaluation sums the gradient of ``sum_n ll_n / N`` (N: the union's size)
                over the ranks in one all-reduce, so every rank takes the full-batch step of the
                union (as :meth:`fit_em`).

        Returns:
            :class:`~torchmi.FitHistory` (``method`` = the optimiser): ``loglik`` the objective,
            ``cond_loglik``, ``rmse``, ``loss`` (negative objective) after each step, cumulative
            ``seconds``.
        """
        start = time.perf_counter()
        comm = Collective(process_group)
        x, t, t_true = self._check_fit_data(x, t, t_true, comm)
        n_iter = check_int(n_iter, "n_iter")
        if optimizer not in ("adam", "lbfgs"):
            raise ValueError(f"optimizer: expected 'adam' or 'lbfgs', got {optimizer!r}")
        objective = objective or ("joint" if self.gate_type == "gaussian" else "conditional")
        if objective not in ("joint", "conditional"):
            raise ValueError(f"objective: expected 'joint' or 'conditional', got {objective!r}")
        if objective == "joint" and self.gate_type != "gaussian":
            raise ValueError("objective: 'joint' needs gate='gaussian'; use 'conditional'")
        lr = check_positive(lr if lr is not None else (1e-2 if optimizer == "adam" else 1.0),
                            "lr")
        hist = FitHistory(method=optimizer)
        if init is not None:
            hist.events += self._initialize(x, t, init, generator, 1e-6, 10, comm)
        else:
            self._broadcast_parameters(comm)
        n = float(comm.sizes(x.shape[0], x.device).sum())
        params = [p for p in self.parameters() if p.requires_grad]
        opt = (torch.optim.Adam(params, lr=lr) if optimizer == "adam" else
               torch.optim.LBFGS(params, lr=lr, max_iter=1, max_eval=25, history_size=20,
                                 line_search_fn="strong_wolfe"))
        pending: list[float] = []   # metrics of the parameters the next closure call sees

        def sums(terms: _Terms) -> tuple[torch.Tensor, torch.Tensor]:
            """The objective (N,) and the sums of objective, log p(t|x), squared error."""
            ll, cond = self._objective(terms, objective)
            sse = (terms.mean() - t_true).square().sum()
            return ll, torch.stack([ll.sum(), cond.sum(), sse]).detach()

        def metrics(total: torch.Tensor) -> list[float]:
            return [float(total[0]) / n, float(total[1]) / n,
                    math.sqrt(float(total[2]) / (n * t_true.shape[1]))]

        def closure() -> torch.Tensor:
            opt.zero_grad()
            ll, local = sums(self._terms(x, t))
            (-ll.sum() / n).backward()
            *grads, total = comm.sum(*[p.grad for p in params], local)
            for p, g in zip(params, grads, strict=True):
                p.grad.copy_(g)
            if not pending:  # the first evaluation of a step sees the previous step's result
                pending.extend(metrics(total))
            return -total[0] / n

        step_seconds: list[float] = []
        for _ in range(n_iter):
            pending.clear()
            opt.step(closure)
            if step_seconds:
                self._record_gradient(hist, pending, step_seconds[-1])
            step_seconds.append(time.perf_counter() - start)
        with torch.no_grad():
            self._record_gradient(hist, metrics(comm.sum1(sums(self._terms(x, t))[1])),
                                  step_seconds[-1])
        return hist

    @staticmethod
    def _record_gradient(hist: FitHistory, metrics: list[float], seconds: float) -> None:
        ll, cond, rmse = metrics
        hist.record(loglik=ll, cond_loglik=cond, rmse=rmse, loss=-ll, seconds=seconds)
