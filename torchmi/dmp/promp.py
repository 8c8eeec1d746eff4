"""Probabilistic movement primitives (Paraschos et al. 2013) and their shared Gaussian machinery.

A trajectory is linear in a weight vector ``theta`` plus a weight-free offset,

    y_d(t) = psi(t) . theta_d + o_d(t)       (one row ``psi(t)`` (P,) per dimension d),

and the weights are Gaussian, ``theta = [theta_1; ...; theta_D] ~ N(mu, Sigma)`` with a full
``(D P, D P)`` covariance, so the dimensions are correlated. Everything a ProMP does is then
Gaussian algebra on ``(mu, Sigma)``: the mean ``Psi(t) mu + o(t)``, the covariance
``Psi(t) Sigma Psi(t)^T``, samples, and conditioning on observations ``y* = H theta + o + eps``
(Bishop 2006, eq. 2.116): ``K = Sigma H^T (H Sigma H^T + R)^-1``, ``mu' = mu + K (y* - H mu - o)``,
``Sigma' = Sigma - K H Sigma``.

:class:`WeightDistribution` implements that once; :class:`ProMP` uses normalised Gaussian basis
functions of the phase ``s = t / tau`` (no offset) and :class:`torchmi.ProDMP` the closed-form
responses of a DMP (offset: the response to the initial state).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import FitError, NonFiniteError, ShapeError
from ..history import FitHistory
from .trajectory import Trajectory

#: default ridge factor of the per-demo weight fits, relative to the mean diagonal of ``X^T X``
RIDGE = 1e-9
#: relative tolerance of the consistency check for singular (noise-free) conditioning (float64;
#: at least 1e4 machine epsilons in lower precision)
CONSISTENCY_TOL = 1e-6


def _shape(batch_shape: Sequence[int]) -> tuple[int, ...]:
    shape = tuple(batch_shape)
    for size in shape:
        check_int(size, "batch_shape entries")
    return shape


class WeightDistribution(nn.Module):
    """Gaussian over the weights of a trajectory model that is linear in them (module docstring).

    Subclasses define ``n_params`` (P, weights per dimension) and ``features(t, tau, derivative,
    **start)`` returning the per-dimension rows ``psi`` (..., T, P) and the offset (..., T, D)
    (``None`` for none).

    Buffers: ``weight_mean`` (*batch, D P), ``weight_cov`` (*batch, D P, D P) (dimension-major:
    entry ``d P + p`` is weight p of dimension d), ``noise_var`` (*batch) the observation noise
    ``sigma_y^2`` found by EM (0 after a ridge fit), ``tau`` and ``dt`` of the demonstrations.
    """

    n_params: int

    def __init__(self, n_dims: int, batch_shape: Sequence[int] = ()) -> None:
        super().__init__()
        self.n_dims = check_int(n_dims, "n_dims")
        self.batch_shape = _shape(batch_shape)
        self.history: FitHistory | None = None
        self._allocate(self.batch_shape)

    def _allocate(self, batch_shape: tuple[int, ...], like: torch.Tensor | None = None) -> None:
        kw = {} if like is None else {"dtype": like.dtype, "device": like.device}
        if like is None and "weight_mean" in self._buffers:
            kw = {"dtype": self.weight_mean.dtype, "device": self.weight_mean.device}
        n = self.n_dims * self.n_params
        self.batch_shape = tuple(batch_shape)
        self.register_buffer("weight_mean", torch.zeros(*batch_shape, n, **kw))
        self.register_buffer("weight_cov", torch.eye(n, **kw).expand(*batch_shape, n, n).clone())
        self.register_buffer("noise_var", torch.zeros(batch_shape, **kw))
        self.register_buffer("tau", torch.ones((), **kw))
        self.register_buffer("dt", torch.full((), 0.01, **kw))

    # ------------------------------------------------------------------ the linear model
    def features(self, t: torch.Tensor, tau: torch.Tensor, derivative: int = 0, **start
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows ``psi`` (..., T, P) and offset (..., T, D) of the ``derivative``-th time
        derivative of the trajectory at times ``t`` (T,) seconds."""
        raise NotImplementedError

    def all_features(self, t, tau, **start) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """:meth:`features` of derivatives 0, 1, 2 (subclasses may share work between them)."""
        return [self.features(t, tau, k, **start) for k in range(3)]

    def _tau(self, tau) -> torch.Tensor:
        """The duration as a 0-d tensor: ``tau`` seconds, or the demos' by default."""
        return self.tau if tau is None else check_positive(tau, "tau") * torch.ones_like(self.tau)

    def _times(self, t, tau) -> tuple[torch.Tensor, torch.Tensor]:
        ref = self.weight_mean
        tau = self._tau(tau)
        if t is None:
            n = int(round(float(tau) / float(self.dt))) + 1
            t = torch.arange(n, dtype=ref.dtype, device=ref.device) * self.dt
        else:
            t = as_tensor(t, "t", dtype=ref.dtype, device=ref.device).reshape(-1)
            check_finite(t, "t")
        return t, tau

    def _blocks(self) -> torch.Tensor:
        """``weight_mean`` as (*batch, D, P)."""
        return self.weight_mean.unflatten(-1, (self.n_dims, self.n_params))

    def mean(self, t=None, tau: float | None = None, derivative: int = 0, **start
             ) -> torch.Tensor:
        """Mean trajectory ``E[y^(k)(t)] = Psi(t) mu + o(t)``: (*batch, T, D).

        ``t`` (T,) seconds (default the demos' clock ``k dt`` up to ``tau``); ``tau`` rescales
        the movement in time (phase ``s = t / tau``); ``derivative`` 0/1/2 for positions,
        velocities, accelerations.
        """
        t, tau = self._times(t, tau)
        psi, off = self.features(t, tau, derivative, **start)
        return _offset(apply_rows(psi, self._blocks()), off)

    def cov(self, t=None, tau: float | None = None, derivative: int = 0, **start
            ) -> torch.Tensor:
        """Covariance across dimensions at each time, ``Psi(t) Sigma Psi(t)^T``: (*batch, T, D, D)
        (plus ``noise_var`` on the diagonal for positions)."""
        t, tau = self._times(t, tau)
        psi = self.features(t, tau, derivative, **start)[0]
        blocks = self.weight_cov.unflatten(-1, (self.n_dims, self.n_params)).unflatten(
            -3, (self.n_dims, self.n_params))  # (*batch, D, P, D, P)
        c = torch.einsum("...tp,...dpeq,...tq->...tde", psi, blocks, psi)
        if derivative == 0:
            eye = torch.eye(self.n_dims, dtype=c.dtype, device=c.device)
            c = c + self.noise_var[..., None, None, None] * eye
        return c

    def std(self, t=None, tau: float | None = None, derivative: int = 0, **start
            ) -> torch.Tensor:
        """Standard deviation of each dimension over time: (*batch, T, D)."""
        return self.cov(t, tau, derivative, **start).diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()

    def sample_weights(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` weight vectors ``theta ~ N(mu, Sigma)``: (n, *batch, D P).

        Uses the Cholesky factor of ``Sigma``, or for a singular (rank-deficient) ``Sigma`` its
        square root from the eigendecomposition, so such covariances sample exactly; an
        indefinite ``Sigma`` raises.
        """
        n = check_int(n, "n")
        root = self._sqrt_cov()
        eps = torch.randn(n, *root.shape[:-1], dtype=root.dtype, device=root.device,
                          generator=generator)
        # theta = mu + R eps, as one fused matrix product (mu + eps @ R^T) when unbatched
        if root.ndim == 2:
            return torch.addmm(self.weight_mean, eps, root.T)
        return self.weight_mean + (eps[..., None, :] @ root.transpose(-1, -2))[..., 0, :]

    def sample(self, n: int, t=None, tau: float | None = None,
               generator: torch.Generator | None = None, derivative: int = 0, **start
               ) -> torch.Tensor:
        """``n`` sampled movements ``y^(k)(t)`` (n, *batch, T, D) (no observation noise added);
        ``derivative`` 0/1/2 as :meth:`mean`. For positions, velocities and accelerations of the
        same samples use ``rollout(sample_weights(n))``."""
        theta = self.sample_weights(n, generator).unflatten(-1, (self.n_dims, self.n_params))
        t, tau = self._times(t, tau)
        psi, off = self.features(t, tau, derivative, **start)
        return _offset(apply_rows(psi, theta), off)

    def rollout(self, theta=None, t=None, tau: float | None = None, **start) -> Trajectory:
        """Movements for given weights ``theta`` (..., D P) (default the mean): a
        :class:`Trajectory` with ``y``, ``yd``, ``ydd`` (..., T, D) at ``t`` (default the demos'
        clock); ``start`` as :meth:`features` (a ProDMP's ``y0``, ``yd0``, ``t0``)."""
        ref = self.weight_mean
        theta = ref if theta is None else as_tensor(theta, "theta", dtype=ref.dtype,
                                                    device=ref.device)
        check_finite(theta, "theta")
        if theta.ndim == 0 or theta.shape[-1] != self.n_dims * self.n_params:
            raise ShapeError(f"theta: expected (..., {self.n_dims * self.n_params}), got "
                             f"{tuple(theta.shape)}")
        w = theta.unflatten(-1, (self.n_dims, self.n_params))
        t, tau = self._times(t, tau)
        out = [_offset(apply_rows(psi, w), off) for psi, off in self.all_features(t, tau, **start)]
        return Trajectory(t=t, y=out[0], yd=out[1], ydd=out[2])

    def _sqrt_cov(self) -> torch.Tensor:
        cov = self.weight_cov  # stored symmetric; Cholesky and eigh read one triangle
        chol, info = torch.linalg.cholesky_ex(cov)
        if not bool(info.any()):  # positive definite: the Cholesky factor is a square root
            return chol
        evals, evecs = torch.linalg.eigh(cov)
        scale = evals.abs().amax(-1, keepdim=True).clamp_min(torch.finfo(cov.dtype).tiny)
        if bool((evals < -_psd_tol(cov.dtype) * scale).any()):
            raise FitError(f"weight_cov: not positive semi-definite (smallest eigenvalue "
                           f"{float(evals.min()):.3g}); set a valid covariance with "
                           f"set_distribution")
        return evecs * evals.clamp_min(0.0).sqrt()[..., None, :]

    def set_distribution(self, mean, cov) -> WeightDistribution:
        """Set ``weight_mean`` (*batch, D P) and ``weight_cov`` (*batch, D P, D P), checked:
        finite, matching shapes, symmetric and positive semi-definite. Returns ``self``."""
        ref = self.weight_mean
        n = self.n_dims * self.n_params
        mean = as_tensor(mean, "mean", dtype=ref.dtype, device=ref.device)
        cov = as_tensor(cov, "cov", dtype=ref.dtype, device=ref.device)
        check_finite(mean, "mean")
        check_finite(cov, "cov")
        if mean.ndim == 0 or mean.shape[-1] != n or cov.shape[-2:] != (n, n):
            raise ShapeError(f"mean/cov: expected (..., {n}) and (..., {n}, {n}) (D P = "
                             f"{self.n_dims} x {self.n_params}), got {tuple(mean.shape)} and "
                             f"{tuple(cov.shape)}")
        if not torch.allclose(cov, cov.transpose(-1, -2), rtol=1e-6, atol=1e-12):
            raise ValueError("cov: expected a symmetric matrix")
        evals = torch.linalg.eigvalsh(cov)
        scale = evals.abs().amax(-1, keepdim=True).clamp_min(1e-300)
        if bool((evals < -_psd_tol(cov.dtype) * scale).any()):
            raise ValueError(f"cov: expected a positive semi-definite matrix, smallest eigenvalue "
                             f"{float(evals.min()):.3g}")
        shape = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
        self._allocate(shape, like=ref)
        self.weight_mean.copy_(mean.expand(*shape, n))
        self.weight_cov.copy_(0.5 * (cov + cov.transpose(-1, -2)).expand(*shape, n, n))
        return self

    def config(self) -> dict:
        return {"n_dims": self.n_dims, "batch_shape": list(self.batch_shape)}

    # ------------------------------------------------------------------------ conditioning
    def condition(self, t, y=None, std=0.0, *, cov=None, yd=None, yd_std=0.0, tau=None,
                  **start) -> WeightDistribution:
        """The ProMP conditioned on via-points (positions and/or velocities) at times ``t``.

        Args:
            t: scalar or (K,) times in seconds (phase ``t / tau``).
            y: (..., K, D) desired positions (or (..., D) for a scalar ``t``); NaN entries are
                not observed (e.g. condition only some dimensions). Leading dims batch the
                conditioning: the result has ``batch_shape`` = broadcast(batch, ...).
            std: standard deviation of the position observations, a number or broadcastable to
                ``y``; 0 demands the exact point.
            cov: alternatively a (..., K, D, D) covariance per via-point (cross-dimension).
            yd, yd_std: desired velocities (units/s) and their standard deviation, as ``y``.
            tau: the movement's duration (temporal scaling); default the demos'.

        Returns a new module of the same class (``mu'``, ``Sigma'`` of the module docstring,
        computed in one batched solve). Raises ``ValueError`` if noise-free via-points are
        impossible (outside the support of the distribution, or contradicting each other).
        """
        ref = self.weight_mean
        if isinstance(t, float | int) and not isinstance(t, bool):  # checked in Python
            if not math.isfinite(t):
                raise NonFiniteError(f"t: expected a finite time, got {t!r}")
            scalar_t, t = True, torch.full((1,), float(t), dtype=ref.dtype, device=ref.device)
        else:
            t = as_tensor(t, "t", dtype=ref.dtype, device=ref.device)
            scalar_t = t.ndim == 0
            t = t.reshape(-1)
            check_finite(t, "t")
        tau_t = self._tau(tau)
        rows, targets, noises = [], [], []
        for k, (obs, sd, name, c) in enumerate(((y, std, "y", cov), (yd, yd_std, "yd", None))):
            if obs is None:
                continue
            obs = as_tensor(obs, name, dtype=ref.dtype, device=ref.device)
            if scalar_t:
                obs = obs[..., None, :]
            if obs.ndim < 2 or obs.shape[-2:] != (t.numel(), self.n_dims):
                raise ShapeError(f"{name}: expected (..., K={t.numel()}, D={self.n_dims}) for "
                                 f"{t.numel()} via-point time(s), got {tuple(obs.shape)}")
            # one check for the common case (everything observed); NaN/Inf handled only if there
            every = bool(torch.isfinite(obs).all())
            if not every and bool(torch.isinf(obs).any()):
                raise ValueError(f"{name}: contains Inf (use NaN for unobserved entries)")
            psi, off = self.features(t, tau_t, k, **start)  # (..., K, P), (..., K, D)
            h = _block_rows(psi, self.n_dims)  # (..., K, D, D P)
            obs_c = _plus(obs, off, -1.0)
            if c is not None:
                noise = as_tensor(c, "cov", dtype=ref.dtype, device=ref.device)
                check_finite(noise, "cov")
                if noise.shape[-3:] != (t.numel(), self.n_dims, self.n_dims):
                    raise ShapeError(f"cov: expected (..., K={t.numel()}, D, D), got "
                                     f"{tuple(noise.shape)}")
            else:  # independent observations: a variance per entry (..., K, D)
                sd = _std(sd, "yd_std" if name == "yd" else "std", ref)
                noise, obs_c = _bcast([sd * sd, obs_c], 0)
            if not every:
                # an unobserved entry gets a zero row, zero target and unit noise: no information
                seen = ~torch.isnan(obs)
                obs_c = torch.where(seen, obs_c, torch.zeros_like(obs_c))
                h = torch.where(seen[..., None], h, torch.zeros_like(h))
                if c is not None:
                    both = seen[..., :, None] & seen[..., None, :]
                    noise = noise * both + torch.diag_embed((~seen).to(ref.dtype))
                else:
                    noise = torch.where(seen, noise, torch.ones_like(noise))
            rows.append(h.flatten(-3, -2))
            targets.append(obs_c.flatten(-2))
            noises.append((noise, c is not None))
        if not rows:
            raise ValueError("condition: give y and/or yd")
        h = _cat(rows, 2)  # (..., O, D P)
        r = _cat(targets, 1)  # (..., O)
        if not any(full for _, full in noises):  # independent observations: variances (..., O)
            noise = _cat([n.flatten(-2) for n, _ in noises], 1)
        else:  # block-diagonal (..., O, O) from the per-via-point covariances
            noise = _block_noise([n if full else torch.diag_embed(n) for n, full in noises])
        mean, cov_w = _condition(self.weight_mean, self.weight_cov, h, r, noise)
        return self._like(mean, cov_w, self.noise_var.expand(mean.shape[:-1]))

    def _like(self, mean: torch.Tensor, cov: torch.Tensor, noise_var: torch.Tensor
              ) -> WeightDistribution:
        """A module of this class and configuration holding the distribution ``mean``
        (*batch, D P), ``cov`` (*batch, D P, D P) (taken, not copied) and ``noise_var``, and
        copies of every other buffer (clock, a ProDMP's start state).

        A shallow copy with its own registries rather than a constructor call: building the
        module costs more than conditioning it (a ProMP's whole fit + conditioning + sampling
        takes a few milliseconds)."""
        out = copy.copy(self)
        for key, value in self.__dict__.items():  # nn.Module's registries: buffers, hooks, ...
            if isinstance(value, dict | set):
                out.__dict__[key] = copy.copy(value)
        new = {"weight_mean": mean, "weight_cov": cov, "noise_var": noise_var.clone()}
        out._buffers = {k: new[k] if k in new else b.clone() for k, b in self._buffers.items()}
        out._modules = {k: copy.deepcopy(m) for k, m in self._modules.items()}
        out.batch_shape = tuple(mean.shape[:-1])
        out.history = None
        return out

    # ------------------------------------------------------------------------- fitting
    def _fit_demos(self, demos, dt: float, method: str, regularization: float | None,
                   n_iter: int, tol: float, min_noise: float, start_from_demo: bool = False,
                   yd0=None) -> WeightDistribution:
        """Shared body of ``imitate``: per-demo ridge + ML, or EM with observation noise."""
        if method not in ("ridge", "em"):
            raise ValueError(f"method: expected 'ridge' or 'em', got {method!r}")
        ref = self.weight_mean
        y, complete = _pad_demos(demos, self.n_dims, ref)  # (M, T, D), NaN = missing
        dt = check_positive(dt, "dt")
        if self.batch_shape != ():
            self._allocate((), like=ref)
        n_demo, n_t = y.shape[:2]
        if n_t < 3:
            raise ShapeError("demos: every demonstration needs at least 3 samples")
        if complete:  # every sample observed: one length, one clock (no masks)
            seen = None
            lengths = None if not start_from_demo else torch.full(
                (n_demo,), float(n_t), dtype=ref.dtype, device=ref.device)
            tau = (n_t - 1) * dt
            t_m = torch.arange(n_t, dtype=ref.dtype, device=ref.device)[None] * (tau / (n_t - 1))
        else:
            seen = ~torch.isnan(y)
            idx = torch.arange(n_t, device=y.device)
            last = torch.where(seen.any(-1), idx, -1).amax(-1)  # (M,) last observed sample
            if bool((last < 2).any()):
                raise ShapeError("demos: every demonstration needs at least 3 samples")
            if start_from_demo and not bool(seen[:, :3, :].all()):
                raise ValueError("demos: a ProDMP needs every demo's first three samples (its "
                                 "start state)")
            lengths = (last + 1).to(ref.dtype)
            tau = float((lengths.mean() - 1.0) * dt)
            # each demo on its own clock: sample k of demo m sits at phase k / (L_m - 1)
            t_m = idx.to(ref.dtype)[None, :] / (lengths[:, None] - 1.0) * tau  # (M, T) seconds
        start = {}
        if start_from_demo:  # start velocity on the common clock (second-order difference)
            if yd0 is None:
                yd0 = (-3.0 * y[:, 0] + 4.0 * y[:, 1] - y[:, 2]) / (2.0 * dt)
            else:
                yd0 = as_tensor(yd0, "yd0", dtype=ref.dtype, device=ref.device)
                check_finite(yd0, "yd0")
                if yd0.shape != y[:, 0].shape:
                    raise ShapeError(f"yd0: expected the demos' start shape "
                                     f"{tuple(y[:, 0].shape)}, got {tuple(yd0.shape)}")
            start = {"y0": y[:, 0], "yd0": yd0 * (lengths[:, None] - 1.0) * dt / tau}
        psi, off = self._demo_features(t_m, tau, start)  # (T, P) shared or (M, T, P)
        lam = RIDGE if regularization is None else check_positive(
            regularization, "regularization", allow_zero=True)
        if complete:
            mask, target = None, _plus(y, off, -1.0)
        else:
            mask = seen.to(ref.dtype)
            target = torch.where(seen, _plus(y, off, -1.0), torch.zeros_like(y))
        if psi.ndim == 2 and complete:
            # one clock, nothing missing: one Gram matrix, all demos and dims as right-hand sides
            gram = psi.T @ psi
            rhs = target.transpose(-1, -2) @ psi  # (M, D, P)
            _add_ridge(gram, lam)
            w = torch.linalg.solve(gram, rhs.reshape(-1, self.n_params).T).T
        else:
            psi = psi.expand(n_demo, *psi.shape[-2:])
            mask = torch.ones_like(y) if mask is None else mask
            # per-demo, per-dimension normal equations in one batch: (M, D, P, P), (M, D, P)
            gram = torch.einsum("mtp,mtd,mtq->mdpq", psi, mask, psi)
            rhs = torch.einsum("mtp,mtd->mdp", psi, target)
            _add_ridge(gram, lam)
            w = torch.linalg.solve(gram, rhs[..., None])[..., 0]
        w = w.reshape(n_demo, -1)  # (M, D P)
        mu = w.mean(0)
        dev = w - mu
        sigma = dev.T @ dev / max(n_demo - 1, 1)
        hist = FitHistory(method=method)
        clock = time.perf_counter()
        noise = 0.0
        if method == "em":
            psi = psi.expand(n_demo, *psi.shape[-2:])
            mask = torch.ones_like(y) if mask is None else mask
            mu, sigma, noise = self._em(psi, mask, target, mu, sigma, n_iter, tol, min_noise,
                                        lam, hist, clock)
            noise = float(noise)
        else:
            # keep Sigma usable (fewer demos than weights): a ridge of lam * mean variance
            _add_ridge(sigma, lam)
            hist.record(seconds=time.perf_counter() - clock)
        self.weight_mean.copy_(mu)
        self.weight_cov.copy_(0.5 * (sigma + sigma.T))
        self.noise_var.fill_(noise)
        self.tau.fill_(tau)
        self.dt.fill_(dt)
        self.history = hist
        return self

    def _demo_features(self, t_m: torch.Tensor, tau: float, start: dict
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """Features of every demo on its own clock: rows (T, P) when all demos share one clock,
        else (M, T, P); offsets (M, T, D) or None."""
        tau_t = torch.full((), tau, dtype=t_m.dtype, device=t_m.device)
        if t_m.shape[0] == 1 or bool((t_m == t_m[:1]).all()):  # one clock: the rows once
            return self.features(t_m[0], tau_t, 0, **start)
        return self.features(t_m, tau_t, 0, **start)

    def _em(self, psi, mask, target, mu, sigma, n_iter, tol, min_noise, lam, hist, clock):
        """EM for ``y_m = Psi_m theta_m + eps``, ``theta_m ~ N(mu, Sigma)``, ``eps ~ N(0, s2 I)``
        on the observed entries only (Bishop 2006, section 12.2.2 / Lazaric & Ghavamzadeh 2010).

        E-step: ``P_m = Sigma^-1 + G_m / s2`` (``G_m = Psi_m^T Psi_m`` on the observed entries),
        ``m_m = P_m^-1 (Sigma^-1 mu + Psi_m^T y_m / s2)``. M-step: ``mu = mean m_m``,
        ``Sigma = mean(P_m^-1 + (m_m - mu)(m_m - mu)^T)``, ``s2 = mean over observed entries of
        the expected squared residual``. Records the exact marginal log-likelihood per sample.
        """
        n_iter = check_int(n_iter, "n_iter")
        tol = check_positive(tol, "tol", allow_zero=True)
        dp = sigma.shape[-1]
        eye = torch.eye(dp, dtype=sigma.dtype, device=sigma.device)
        gram = _block_gram(psi, mask)
        rhs = torch.einsum("mtp,mtd->mdp", psi, target).flatten(-2)  # (M, D P)
        n_obs = mask.sum()
        resid0 = (target * mask - torch.einsum("mtp,dp->mtd", psi, mu.unflatten(
            -1, (self.n_dims, self.n_params))) * mask)
        s2 = (resid0.pow(2).sum() / n_obs).clamp_min(min_noise)
        # EM inverts Sigma: keep it well conditioned in the working precision (fewer demos than
        # weights make the ML covariance singular)
        lam = max(lam, math.sqrt(torch.finfo(sigma.dtype).eps))
        sigma = sigma + lam * sigma.diagonal().mean().clamp_min(1e-300) * eye
        prev = -math.inf
        for _ in range(n_iter):
            prec_s = torch.linalg.inv(sigma)
            prec = prec_s + gram / s2  # (M, DP, DP)
            chol, info = torch.linalg.cholesky_ex(0.5 * (prec + prec.transpose(-1, -2)))
            if bool((info != 0).any()):
                raise FitError(f"imitate: EM posterior precision is not positive definite "
                               f"(noise variance {float(s2):.3g}); use method='ridge', a larger "
                               f"regularization, float64 or more demonstrations")
            b = (prec_s @ mu + rhs / s2)[..., None]
            m = torch.cholesky_solve(b, chol)[..., 0]
            s_post = torch.cholesky_inverse(chol)
            # marginal log-likelihood of the observed entries (Woodbury / determinant lemma)
            res = target - torch.einsum("mtp,dp->mtd", psi, mu.unflatten(-1, (self.n_dims,
                                                                              self.n_params)))
            res = res * mask
            bvec = (torch.einsum("mtp,mtd->mdp", psi, res).flatten(-2) / s2)[..., None]
            quad = res.pow(2).sum((-1, -2)) / s2 - (bvec.transpose(-1, -2)
                                                    @ torch.cholesky_solve(bvec, chol))[..., 0, 0]
            logdet = (2.0 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
                      + torch.linalg.slogdet(sigma)[1] + mask.sum((-1, -2)) * s2.log())
            loglik = float(-0.5 * (quad + logdet + mask.sum((-1, -2)) * math.log(2 * math.pi))
                           .sum() / n_obs)
            hist.record(loglik=loglik, seconds=time.perf_counter() - clock)
            # M-step
            mu = m.mean(0)
            dev = m - mu
            sigma = (s_post + dev[:, :, None] * dev[:, None, :]).mean(0)
            sigma = 0.5 * (sigma + sigma.T) + lam * sigma.diagonal().mean() * eye
            fit = torch.einsum("mtp,mdp->mtd", psi, m.unflatten(-1, (self.n_dims, self.n_params)))
            sq = ((target - fit) * mask).pow(2).sum() + (gram * s_post).sum()
            s2 = (sq / n_obs).clamp_min(min_noise)
            if abs(loglik - prev) <= tol * max(1.0, abs(loglik)):
                hist.converged = True
                break
            prev = loglik
        return mu, sigma, s2


def _add_ridge(a: torch.Tensor, lam: float) -> None:
    """``A += lam * mean(diag A) I`` in place (square matrices (..., P, P))."""
    diag = a.diagonal(dim1=-2, dim2=-1)
    diag.add_(lam * diag.mean(-1, keepdim=True).clamp_min(1e-300))


def _psd_tol(dtype: torch.dtype) -> float:
    """Relative size of negative eigenvalues still accepted as round-off: ``sqrt(eps)``
    (1.5e-8 in float64, 3.5e-4 in float32, where a conditioned covariance loses digits)."""
    return math.sqrt(torch.finfo(dtype).eps)


def _plus(y: torch.Tensor, off: torch.Tensor | None, sign: float = 1.0) -> torch.Tensor:
    """``y + sign * off``, where ``off = None`` stands for a zero offset (no copy)."""
    return y if off is None else y + sign * off


def _offset(product: torch.Tensor, off: torch.Tensor | None) -> torch.Tensor:
    """``product + off`` for a freshly computed ``product`` (added in place when the shapes
    allow: one output-sized buffer fewer)."""
    if off is None:
        return product
    if _broadcast_shapes([off.shape, product.shape]) != product.shape:
        return product + off
    return product.add_(off)


def apply_rows(psi: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``y[..., t, d] = psi[..., t, :] . w[..., d, :]``: rows (..., T, P), weights (..., D, P)
    -> (..., T, D); one matrix product when the rows are shared by the batch."""
    if psi.ndim == 2:
        # one GEMM (T, batch*D), returned as a view: (T, P) x (P, many) is the fast layout
        flat = psi @ w.reshape(-1, w.shape[-1]).T
        return flat.view(psi.shape[0], *w.shape[:-1]).movedim(0, -2)
    return torch.einsum("...tp,...dp->...td", psi, w)


def _block_rows(psi: torch.Tensor, n_dims: int) -> torch.Tensor:
    """Observation rows ``e_d kron psi`` (..., K, D, D P) for every time and dimension."""
    eye = torch.eye(n_dims, dtype=psi.dtype, device=psi.device)
    return (eye[:, :, None] * psi[..., None, None, :]).flatten(-2)


def _block_gram(psi: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Block-diagonal ``Psi_m^T Psi_m`` on the observed entries: (M, D P, D P)."""
    g = torch.einsum("mtp,mtd,mtq->mdpq", psi, mask, psi)  # (M, D, P, P)
    n_dims = g.shape[-3]
    eye = torch.eye(n_dims, dtype=g.dtype, device=g.device)
    return torch.einsum("mdpq,de->mdpeq", g, eye).flatten(-2).flatten(-3, -2)


def _bcast(parts: list[torch.Tensor], core: int) -> list[torch.Tensor]:
    """``parts`` expanded to one batch shape (all but their last ``core`` dims)."""
    batch = [p.shape[:p.ndim - core] for p in parts]
    if all(b == batch[0] for b in batch):
        return parts
    shape = _broadcast_shapes(batch)
    return [p.expand(*shape, *p.shape[p.ndim - core:]) for p in parts]


def _broadcast_shapes(shapes: list[tuple[int, ...]]) -> tuple[int, ...]:
    """``torch.broadcast_shapes`` in plain Python (that one costs ~30 us a call, a large part
    of conditioning a small ProMP); raises ``ShapeError`` for incompatible shapes."""
    n = max(len(s) for s in shapes)
    out = [1] * n
    for s in shapes:
        for i, size in enumerate(s, n - len(s)):
            if size != 1:
                if out[i] not in (1, size):
                    raise ShapeError(f"shapes {[tuple(s) for s in shapes]} do not broadcast")
                out[i] = size
    return tuple(out)


def _cat(parts: list[torch.Tensor], core: int) -> torch.Tensor:
    """``parts`` broadcast over their batch dims and joined along dim ``-core``."""
    return parts[0] if len(parts) == 1 else torch.cat(_bcast(parts, core), -core)


def _block_noise(noises: list[torch.Tensor]) -> torch.Tensor:
    """Block-diagonal observation covariance (..., O, O) from per-via-point (..., K, D, D)."""
    blocks = []
    for nz in noises:
        k, d = nz.shape[-3], nz.shape[-1]
        eye_k = torch.eye(k, dtype=nz.dtype, device=nz.device)
        blocks.append(torch.einsum("...kde,kl->...kdle", nz, eye_k).reshape(
            *nz.shape[:-3], k * d, k * d))
    if len(blocks) == 1:
        return blocks[0]
    a, b = _bcast(blocks, 2)
    za = torch.zeros(*a.shape[:-1], b.shape[-1], dtype=a.dtype, device=a.device)
    zb = torch.zeros(*b.shape[:-1], a.shape[-1], dtype=a.dtype, device=a.device)
    return torch.cat([torch.cat([a, za], -1), torch.cat([zb, b], -1)], -2)


def _condition(mu, sigma, h, r, noise):
    """Gaussian conditioning of ``N(mu, Sigma)`` on ``r = H theta - H mu + eps``, eps ~ N(0, R).

    ``r`` is the centred observation ``y* - o``; ``noise`` is ``R`` (..., O, O) or, for
    independent observations, its diagonal (..., O); returns ``(mu', Sigma')``. The innovation
    covariance ``S = H Sigma H^T + R`` gets a jitter ``J = 1e-12 max diag(S) I``, is factorised
    once by Cholesky and ``S^-1 [H Sigma, innov]`` is solved together. A singular ``S``
    (noise-free observations of directions without variance) needs the observations in its
    range: ``|S v - innov| = |J v|`` must be small, else ``ValueError``.
    """
    sh = sigma @ h.transpose(-1, -2)  # (..., DP, O)
    s = h @ sh  # Cholesky and eigh read one triangle: no symmetrisation needed
    if noise.ndim == s.ndim - 1:
        s.diagonal(dim1=-2, dim2=-1).add_(noise)
    else:
        s = s + noise
    scale = s.diagonal(dim1=-2, dim2=-1).amax(-1).clamp_min(1e-300)  # S is PSD: diag >= 0
    jitter = 1e-12 * scale
    s.diagonal(dim1=-2, dim2=-1).add_(jitter[..., None])
    innov = r - (h @ mu[..., None])[..., 0]
    size = torch.linalg.vector_norm(innov, dim=-1) + scale.sqrt()
    tol = max(CONSISTENCY_TOL, 1e4 * torch.finfo(s.dtype).eps)  # float32: 1.2e-3
    chol, info = torch.linalg.cholesky_ex(s)
    rhs = torch.cat(_bcast([sh.transpose(-1, -2), innov[..., None]], 2), -1)
    sol = torch.cholesky_solve(rhs, chol)  # S^-1 [H Sigma, innov]
    gain_t, v = sol[..., :-1], sol[..., -1:]
    # S v - innov = -J v for the jittered solve: its size is the inconsistency; one sync for
    # the factorisation and the check together (NaN fails)
    good = (info == 0) & (jitter * torch.linalg.vector_norm(v[..., 0], dim=-1) <= tol * size)
    if not bool(good.all()):  # indefinite, numerically singular or inconsistent: pseudo-inverse
        pinv = torch.linalg.pinv(s, hermitian=True, rtol=1e-10)
        gain_t = pinv @ sh.transpose(-1, -2)
        v = pinv @ innov[..., None]
        if not bool((torch.linalg.vector_norm((s @ v)[..., 0] - innov, dim=-1)
                     <= tol * size).all()):
            _impossible()
    mean = mu + (sh @ v)[..., 0]
    cov = sigma - sh @ gain_t
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


def _impossible():
    raise ValueError("condition: the via-points are impossible under this distribution "
                     "(noise-free values where the trajectory has no variance, or "
                     "contradicting via-points at the same time); give them a std > 0")


def _std(value, name: str, ref: torch.Tensor) -> torch.Tensor:
    """Observation standard deviations as a tensor like ``ref``: finite and >= 0."""
    if isinstance(value, float | int) and not isinstance(value, bool):  # checked in Python
        sd, low = torch.full((), float(value), dtype=ref.dtype, device=ref.device), value
        ok = 0.0 <= value < math.inf
    else:
        sd = as_tensor(value, name, dtype=ref.dtype, device=ref.device)
        ok = bool(((sd >= 0) & (sd < math.inf)).all())  # one test; NaN fails it too
        low = float(sd.min()) if sd.numel() else 0.0
    if not ok:
        check_finite(sd, name)
        raise ValueError(f"{name}: expected standard deviations >= 0, got min {low}")
    return sd


def _pad_demos(demos, n_dims: int, ref: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """(M, T, D) demos, padded with NaN, from a tensor (NaN = missing) or a list of (T_m, D);
    and whether every sample is observed."""
    if isinstance(demos, list | tuple):
        if not demos:
            raise ValueError("demos: expected at least one demonstration, got an empty list")
        items = [as_tensor(d, f"demos[{i}]", dtype=ref.dtype, device=ref.device)
                 for i, d in enumerate(demos)]
        for i, d in enumerate(items):
            if d.ndim != 2 or d.shape[-1] != n_dims:
                raise ShapeError(f"demos[{i}]: expected (T, {n_dims}), got {tuple(d.shape)}")
        n_t = max(d.shape[0] for d in items)
        y = torch.full((len(items), n_t, n_dims), math.nan, dtype=ref.dtype, device=ref.device)
        for i, d in enumerate(items):  # copying M demos into the padded tensor
            y[i, :d.shape[0]] = d
    else:
        y = as_tensor(demos, "demos", dtype=ref.dtype, device=ref.device)
        if y.ndim == 2:
            y = y[None]
        if y.ndim != 3 or y.shape[-1] != n_dims:
            raise ShapeError(f"demos: expected (M, T, {n_dims}) (NaN = missing) or a list of "
                             f"(T_m, {n_dims}), got {tuple(y.shape)}")
    if y.shape[0] == 0 or y.shape[1] == 0:
        raise ValueError(f"demos: expected at least one demonstration with samples, got shape "
                         f"{tuple(y.shape)}")
    complete = bool(torch.isfinite(y).all())  # one test for the common case
    if not complete and bool(torch.isinf(y).any()):
        raise ValueError("demos: contains Inf (use NaN for missing samples)")
    return y, complete


class ProMP(WeightDistribution):
    """Probabilistic movement primitive (Paraschos et al. 2013) as an ``nn.Module``.

    ``y_d(t) = phi(s) . theta_d`` with the normalised Gaussian basis of the phase ``s = t / tau``
    in [0, 1], ``phi_i(s) = b_i(s) / sum_j b_j(s)``, ``b_i(s) = exp(-(s - c_i)^2 / (2 h))``,
    centres ``c_i = i / (N - 1)`` and ``h = -1 / (8 N^2 ln(overlap))`` (the basis of
    movement_primitives' ProMP), and ``theta ~ N(mu, Sigma)`` over all dimensions jointly.

    Args:
        n_dims: dimensions D.
        n_basis: basis functions per dimension N.
        overlap: basis overlap in (0, 1).
        batch_shape: leading batch of distributions (e.g. after a batched ``condition``).

    Methods: :meth:`imitate`, :meth:`mean`, :meth:`cov`, :meth:`std`, :meth:`sample`,
    :meth:`condition`, :meth:`from_rollouts`; :func:`blend` for co-activation.
    """

    def __init__(self, n_dims: int, n_basis: int = 10, overlap: float = 0.7,
                 batch_shape: Sequence[int] = ()) -> None:
        self.n_basis = self.n_params = check_int(n_basis, "n_basis")
        overlap = check_positive(overlap, "overlap")
        if overlap >= 1.0:
            raise ValueError(f"overlap: expected a number in (0, 1), got {overlap!r}")
        self.overlap = overlap
        self.width = -1.0 / (8.0 * n_basis ** 2 * math.log(overlap))
        super().__init__(n_dims, batch_shape)

    def config(self) -> dict:
        """JSON-serialisable constructor arguments."""
        return {**super().config(), "n_basis": self.n_basis, "overlap": self.overlap}

    def basis(self, s: torch.Tensor, derivative: int = 0) -> torch.Tensor:
        """Normalised basis ``phi(s)`` or its 1st/2nd derivative in ``s``: (...) -> (..., N).

        With ``g_i = -(s - c_i) / h`` and ``gbar = sum_j phi_j g_j``:
        ``phi_i' = phi_i (g_i - gbar)``, ``phi_i'' = phi_i' (g_i - gbar) - phi_i sum_j phi_j' g_j``.
        """
        c = torch.linspace(0.0, 1.0, self.n_basis, dtype=s.dtype, device=s.device)
        if self.n_basis == 1:
            c = torch.zeros(1, dtype=s.dtype, device=s.device)
        diff = s[..., None] - c
        phi = torch.softmax(diff * diff * (-0.5 / self.width), dim=-1)
        if derivative == 0:
            return phi
        g = diff * (-1.0 / self.width)
        centred = g - (phi * g).sum(-1, keepdim=True)
        d1 = phi * centred
        if derivative == 1:
            return d1
        return d1 * centred - phi * (d1 * g).sum(-1, keepdim=True)

    def features(self, t, tau, derivative=0, **start):
        if start:
            raise TypeError(f"ProMP takes no start state, got {sorted(start)}")
        if derivative not in (0, 1, 2):
            raise ValueError(f"derivative: expected 0, 1 or 2, got {derivative!r}")
        phi = self.basis(t / tau, derivative)
        return (phi if derivative == 0 else phi / tau ** derivative), None

    def imitate(self, demos, dt: float, method: str = "ridge", *,
                regularization: float | None = None, n_iter: int = 100, tol: float = 1e-8,
                min_noise: float = 1e-12) -> ProMP:
        """Learn the weight distribution from several demonstrations.

        Args:
            demos: (M, T, D) tensor (NaN marks missing samples: gaps, or the padding of shorter
                demos) or a list of (T_m, D) demos of different lengths. Demo m is mapped to the
                phase ``s = k / (L_m - 1)`` (L_m: its last observed sample + 1), so demos of
                different durations are aligned in phase; ``tau`` becomes their mean duration.
            dt: sampling step in seconds.
            method: ``"ridge"``: per-demo ridge regression (``regularization`` times the mean
                diagonal of ``Phi^T Phi``, default 1e-9), then the maximum-likelihood mean and
                the unbiased covariance of the weights (the same small ridge keeps Sigma
                invertible). ``"em"``: EM with observation noise (see
                :meth:`WeightDistribution._em`), initialised from the ridge fit; ``n_iter``,
                ``tol`` (relative change of the log-likelihood) and ``min_noise``.

        Returns ``self`` (``batch_shape`` becomes ``()``); ``self.history`` holds the fit.
        """
        return self._fit_demos(demos, dt, method, regularization, n_iter, tol, min_noise)

    @classmethod
    def from_rollouts(cls, traj: Trajectory, n_basis: int = 10, method: str = "ridge",
                      **kwargs) -> ProMP:
        """A ProMP fitted to a batch of rollouts (e.g. of a :class:`torchmi.DMP` with explored
        weights or several goals): ``traj.y`` (..., T, D), leading dims flattened into demos."""
        y = traj.y.detach().reshape(-1, *traj.y.shape[-2:])
        dt = float(traj.t[1] - traj.t[0])
        promp = cls(y.shape[-1], n_basis, **kwargs).to(y)
        return promp.imitate(y, dt, method=method)


def blend(promps: Sequence[WeightDistribution], activations, t=None, **start
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Co-activation / blending of trajectory distributions (Paraschos et al. 2013, eq. 9).

    At each time the blended distribution is the product of the primitives' distributions
    raised to their activations ``a_i(t) >= 0``:
    ``Sigma*(t) = (sum_i a_i Sigma_i(t)^-1)^-1``, ``mu*(t) = Sigma* sum_i a_i Sigma_i^-1 mu_i``.

    Args:
        promps: primitives with the same ``n_dims`` (and clock).
        activations: (n_promps, T) or (n_promps,) constant activations.
        t: (T,) times in seconds; default the first primitive's clock.

    Returns ``mean`` (T, D) and ``cov`` (T, D, D).
    """
    if not promps:
        raise ValueError("promps: expected at least one primitive")
    t = promps[0]._times(t, None)[0]
    act = as_tensor(activations, "activations", dtype=t.dtype, device=t.device)
    if act.ndim == 1:
        act = act[:, None].expand(len(promps), t.numel())
    if act.shape != (len(promps), t.numel()):
        raise ShapeError(f"activations: expected ({len(promps)}, {t.numel()}) or "
                         f"({len(promps)},), got {tuple(act.shape)}")
    check_finite(act, "activations")
    if bool((act < 0).any()) or bool((act.sum(0) <= 0).any()):
        raise ValueError("activations: expected >= 0 with a positive sum at every time")
    prec_sum, info_sum = 0.0, 0.0
    for a, p in zip(act, promps, strict=True):  # a handful of primitives
        c = p.cov(t, **start)
        eye = torch.eye(c.shape[-1], dtype=c.dtype, device=c.device)
        c = c + 1e-12 * c.diagonal(dim1=-2, dim2=-1).mean() * eye
        prec = torch.linalg.inv(c)
        prec_sum = prec_sum + a[:, None, None] * prec
        info_sum = info_sum + a[:, None] * (prec @ p.mean(t, **start)[..., None])[..., 0]
    cov = torch.linalg.inv(prec_sum)
    return (cov @ info_sum[..., None])[..., 0], cov


__all__ = ["ProMP", "WeightDistribution", "blend"]
