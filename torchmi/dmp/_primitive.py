"""Shared machinery of the discrete and rhythmic primitives: state, demo checks, fits, rollouts."""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_int, check_positive, check_real
from ..errors import ShapeError
from ..history import FitHistory
from ._response import oversampling, responses
from .trajectory import Trajectory

METHODS = ("lstsq", "lwr", "ridge", "gradient")


def _batch_shape(batch_shape: Sequence[int]) -> tuple[int, ...]:
    try:
        shape = tuple(batch_shape)
    except TypeError as exc:
        raise TypeError(f"batch_shape: expected a sequence of ints, got {batch_shape!r}") from exc
    for size in shape:
        check_int(size, "batch_shape entries")
    return shape


class LinearPrimitive(nn.Module):
    """Base of :class:`DMP` and :class:`RhythmicDMP`: a transformation system (seed eqs. 2.6-2.7)

    ``tau dz = alpha_z (beta_z (g - y) - z) + F``, ``tau dy = z`` whose forcing ``F`` is linear in
    the weights. Subclasses define the forcing functions (``_forcing``), the coefficients that
    turn them into ``F`` for a given start/goal (``_coefficients``) and the demo's targets.

    Batch semantics: ``weights`` has shape ``(*batch_shape, D, N)``: one primitive per batch index
    (e.g. the K primitives of a mixture, ``batch_shape=(K,)``). The demo-derived buffers
    ``demo_y0`` and ``demo_goal`` have shape ``(*batch_shape, D)``; ``tau``, ``dt`` and
    ``n_samples`` are shared by the batch (one demonstration clock).
    """

    def __init__(self, n_dims: int, n_basis: int, alpha_z: float = 25.0,
                 beta_z: float | None = None, batch_shape: Sequence[int] = (),
                 overlap: float = 0.5) -> None:
        super().__init__()
        self.n_dims = check_int(n_dims, "n_dims")
        self.n_basis = check_int(n_basis, "n_basis")
        self.alpha_z = check_positive(alpha_z, "alpha_z")
        self.beta_z = self.alpha_z / 4.0 if beta_z is None else check_positive(beta_z, "beta_z")
        self.overlap = check_real(overlap, "overlap")
        if not 0.0 < self.overlap < 1.0:
            raise ValueError(f"overlap: expected a number in (0, 1), got {overlap!r}")
        self.batch_shape = _batch_shape(batch_shape)
        self.history: FitHistory | None = None
        self._allocate(self.batch_shape)

    # ----------------------------------------------------------------------------- state
    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        """(Re-)create the weights and the per-primitive buffers for ``batch_shape``."""
        dtype = self.weights.dtype if "weights" in self._parameters else None
        device = self.weights.device if "weights" in self._parameters else None
        kw = {"dtype": dtype, "device": device}
        self.batch_shape = batch_shape
        self.weights = nn.Parameter(torch.zeros(*batch_shape, self.n_dims, self.n_basis, **kw))
        self.register_buffer("demo_y0", torch.zeros(*batch_shape, self.n_dims, **kw))
        self.register_buffer("demo_goal", torch.ones(*batch_shape, self.n_dims, **kw))
        self.register_buffer("tau", torch.ones((), **kw))
        self.register_buffer("dt", torch.full((), 0.01, **kw))
        self.register_buffer("n_samples", torch.tensor(101, device=device))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # demos of different durations leave one tau and sample count per primitive
        # (*batch_shape,) instead of the shared scalar: adopt the checkpoint's shape
        for name in ("tau", "n_samples"):
            value = state_dict.get(prefix + name)
            if (value is not None and value.shape != getattr(self, name).shape
                    and tuple(value.shape) in ((), self.batch_shape)):
                old = getattr(self, name)
                setattr(self, name, old.new_empty(value.shape))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def config(self) -> dict:
        """JSON-serialisable constructor arguments: ``type(m)(**m.config())`` rebuilds ``m``."""
        return {"n_dims": self.n_dims, "n_basis": self.n_basis, "alpha_z": self.alpha_z,
                "beta_z": self.beta_z, "batch_shape": list(self.batch_shape),
                "overlap": self.overlap}

    # ------------------------------------------------------------------------ demo input
    def _check_demo(self, demo, dt: float, method: str, yd, ydd, periodic: bool
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
        """Validated demo (*batch, T, D) with velocities and accelerations (central differences)."""
        if method not in METHODS:
            raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
        ref = self.weights
        if isinstance(demo, list | tuple) and demo and all(
                hasattr(d, "shape") for d in demo):
            lengths = sorted({tuple(d.shape) for d in demo})
            if len(lengths) > 1:
                raise ShapeError(f"demo: a list of demos of different shapes {lengths}: the "
                                 f"primitives of one batch share one clock (tau, dt), so "
                                 f"resample the demos to one length first, or imitate each "
                                 f"with its own primitive")
            demo = torch.stack([as_tensor(d, "demo", dtype=ref.dtype, device=ref.device)
                                for d in demo])
        y = as_tensor(demo, "demo", dtype=ref.dtype, device=ref.device)
        if y.ndim < 2:
            raise ShapeError(f"demo: expected shape (T, D) or (*batch, T, D), got {tuple(y.shape)}")
        check_finite(y, "demo")
        if y.shape[-1] != self.n_dims:
            raise ShapeError(f"demo: expected last dimension n_dims={self.n_dims}, "
                             f"got shape {tuple(y.shape)}")
        if y.shape[-2] < 3:
            raise ShapeError(f"demo: expected at least 3 samples along time (dim -2), "
                             f"got shape {tuple(y.shape)}")
        dt = check_positive(dt, "dt")
        self._adopt_batch(tuple(y.shape[:-2]))
        yd = (_derivative(y, dt, periodic) if yd is None
              else self._check_like(yd, "yd", y))
        ydd = (_derivative(yd, dt, periodic) if ydd is None
               else self._check_like(ydd, "ydd", y))
        return y, yd, ydd, dt

    def _adopt_batch(self, batch: tuple[int, ...]) -> None:
        """A DMP made with ``batch_shape=()`` takes the batch shape of its first batched demo."""
        if batch != self.batch_shape:
            if self.batch_shape:
                raise ShapeError(f"demo: batch shape {batch} does not match the primitives' "
                                 f"batch_shape {self.batch_shape}")
            self._allocate(batch)

    @staticmethod
    def _check_fit_options(regularization, n_iter, lr) -> None:
        """Checked for every method (not only the one that uses them), so typos surface early."""
        if regularization is not None:
            check_positive(regularization, "regularization", allow_zero=True)
        check_int(n_iter, "n_iter")
        check_positive(lr, "lr")

    def _check_like(self, value, name: str, like: torch.Tensor) -> torch.Tensor:
        d = as_tensor(value, name, dtype=like.dtype, device=like.device)
        check_finite(d, name)
        if d.shape != like.shape:
            raise ShapeError(f"{name}: expected the demo's shape {tuple(like.shape)}, "
                             f"got {tuple(d.shape)}")
        return d

    def _store_demo(self, y0: torch.Tensor, goal: torch.Tensor, tau, dt: float,
                    n_samples) -> None:
        """Keep the demo's start, goal and clock; ``tau`` and ``n_samples`` are numbers (one
        clock for the batch) or (*batch_shape,) tensors (demos of different durations)."""
        self.demo_y0.copy_(y0)
        self.demo_goal.copy_(goal)
        if isinstance(tau, torch.Tensor):
            self.tau = tau.to(self.tau).clone()
            self.n_samples = n_samples.to(self.n_samples).clone()
        else:
            self.tau = self.tau.new_tensor(tau)
            self.n_samples = self.n_samples.new_tensor(n_samples)
        self.dt.fill_(dt)

    # ------------------------------------------------------------------------- fitting
    def _solve(self, design: torch.Tensor, kernels: torch.Tensor, gate: torch.Tensor,
               target: torch.Tensor, scale: torch.Tensor, method: str,
               regularization: float | None, row_weight: torch.Tensor | None = None
               ) -> torch.Tensor:
        """Closed-form weights (*batch, D, N) with ``target ~ scale * (design @ w)``.

        ``design`` (T, N) is gate x normalised basis, ``kernels`` (T, N) the raw kernels, ``gate``
        (T,), ``target`` (*batch, T, D) and ``scale`` (*batch, D) (the factor ``a`` in front of
        the learned term); ``row_weight`` optionally weights the samples' residuals: (T,) for
        every demo and dimension, or (*batch, T, D) per demo and dimension (then each column is
        its own weighted problem, solved in one batched call; ``design`` and ``kernels`` may
        then be (*batch, T, N), one per primitive, for demos of different durations).
        ``lwr`` is seed eq. 2.10 with ``s = gate * a``; ``lstsq`` the global least-squares fit;
        ``ridge`` adds ``regularization * mean(diag(X^T X))`` to ``X^T X``.
        """
        n_t = target.shape[-2]
        rhs = target.movedim(-2, 0).reshape(n_t, -1)  # (T, B*D): all demos/dims at once
        if row_weight is not None and row_weight.ndim > 1:
            # one weighted design per column: (C, T, N) with C = B*D
            cw = row_weight.expand_as(target).movedim(-2, 0).reshape(n_t, -1).T[..., None]
            if design.ndim > 2:  # (*batch, T, N) -> (C, T, N), column c = (batch, dimension)
                design, kernels = (m[..., None, :, :].expand(
                    *target.shape[:-2], self.n_dims, *m.shape[-2:]).reshape(cw.shape[0], n_t, -1)
                    for m in (design, kernels))
            design, kernels, rhs = design * cw, kernels * cw, (rhs.T[..., None] * cw)
            gate = gate * torch.ones_like(cw[..., 0])
        elif row_weight is not None:
            design, rhs = design * row_weight[:, None], rhs * row_weight[:, None]
            kernels = kernels * row_weight[:, None]
        if method == "lstsq":
            # LAPACK's default gelsy gives run-to-run different last bits on CPU; gelsd (SVD)
            # is reproducible. CUDA has only gels.
            driver = "gelsd" if design.device.type == "cpu" else None
            sol = torch.linalg.lstsq(design, rhs, driver=driver).solution
        elif method == "ridge":
            lam = 1e-6 if regularization is None else check_positive(
                regularization, "regularization", allow_zero=True)
            dt_ = design.transpose(-1, -2)
            gram = dt_ @ design
            eye = torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
            gram = gram + lam * gram.diagonal(dim1=-2, dim2=-1).mean(-1)[..., None, None] * eye
            sol = torch.linalg.solve(gram, dt_ @ rhs)
        else:  # "lwr"
            num = (kernels * gate[..., None]).transpose(-1, -2) @ rhs
            den = (kernels * gate[..., None] ** 2).sum(-2)[..., None]
            sol = num / den.clamp_min(torch.finfo(den.dtype).tiny)
        if design.ndim == 3:  # per-column solutions (C, N, 1) -> (N, C)
            sol = sol[..., 0].T
        w = sol.reshape(self.n_basis, *target.shape[:-2], self.n_dims).movedim(0, -1)
        return w / scale[..., None]

    def _fit(self, method: str, design: torch.Tensor, kernels: torch.Tensor,
             gate: torch.Tensor, target: torch.Tensor, scale: torch.Tensor,
             regularization: float | None, row_weight: torch.Tensor | None, y: torch.Tensor,
             yd0: torch.Tensor, n_iter: int, lr: float) -> None:
        """Set the weights by ``method``: a closed-form solve (:meth:`_solve`), or Adam on the
        rollout error (:meth:`_fit_gradient`) with its history left in ``self.history``."""
        with torch.no_grad():
            solver = "lstsq" if method == "gradient" else method
            w = self._solve(design, kernels, gate, target, scale, solver, regularization,
                            row_weight)
            self.weights.copy_(w)
        self.history = self._fit_gradient(y, yd0, w, n_iter, lr) if method == "gradient" else None

    def _fit_gradient(self, y: torch.Tensor, yd0: torch.Tensor, closed_form: torch.Tensor,
                      n_iter: int, lr: float) -> FitHistory:
        """Adam on the rollout's mean squared error to the demo ``y`` (*batch, T, D), sampled at
        ``t_k = k * self.dt`` (the demo and, for a DMP, its resting tail).

        Starts from zero weights; each weight is optimised in units of ``|closed_form|``'s RMS per
        primitive and dimension (the closed-form solution only sets the scale, Adam is
        scale-sensitive), so that one ``lr`` suits any demo.
        """
        n_iter = check_int(n_iter, "n_iter")
        lr = check_positive(lr, "lr")
        hist = FitHistory(method="adam")
        n_t = y.shape[-2]
        dt = float(self.dt)
        with torch.no_grad():
            grid = self._grid(self.tau, n_t, dt)
            unit = closed_form.pow(2).mean(-1, keepdim=True).sqrt().clamp_min(1e-12)
            coef = self._coefficients(self.demo_y0, yd0, self.demo_goal, self.tau)
        theta = torch.zeros_like(self.weights, requires_grad=True)
        opt = torch.optim.Adam([theta], lr=lr)
        start = time.perf_counter()
        with torch.enable_grad():
            for _ in range(n_iter):
                opt.zero_grad()
                pos = self._combine(grid, theta * unit, coef, self.tau)[..., 0, :, :]
                loss = (pos - y).pow(2).mean()
                loss.backward()
                opt.step()
                hist.record(loss=loss.item(), rmse=math.sqrt(loss.item()),
                            seconds=time.perf_counter() - start)
        with torch.no_grad():
            self.weights.copy_(theta * unit)
        return hist

    # ------------------------------------------------------------------------- rollout
    def _forcing(self, s: torch.Tensor) -> torch.Tensor:
        """Forcing functions at normalised times ``s`` (..., M) -> (..., M, N + 1):
        the N gated normalised basis functions and the gate alone."""
        raise NotImplementedError

    def _coefficients(self, y0: torch.Tensor, yd0: torch.Tensor, goal: torch.Tensor,
                      tau: torch.Tensor) -> torch.Tensor:
        """Coefficients (..., 4 + D, D) of the response functions for given start/goal/tau."""
        raise NotImplementedError

    def _stack_coefficients(self, goal: torch.Tensor, y0: torch.Tensor, yd0: torch.Tensor,
                            tau: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """Stack ``[g, e0, z0, A^T, b]`` into (..., 4 + D, D) for ``F = gate (A (phi w) + b)``.

        ``a`` (..., D, D) is the matrix in front of the learned term, ``b`` (..., D) the
        weight-free part of the forcing.
        """
        e0 = y0 - goal
        z0 = tau[..., None] * yd0
        vecs = torch.broadcast_tensors(goal, e0, z0, b, a[..., 0])
        shape = vecs[0].shape[:-1]
        a = a.expand(*shape, self.n_dims, self.n_dims)
        return torch.cat([vecs[0][..., None, :], vecs[1][..., None, :], vecs[2][..., None, :],
                          a.transpose(-1, -2), vecs[3][..., None, :]], dim=-2)

    def _grid(self, tau: torch.Tensor, n_steps: int, dt: float
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Response functions on the grid ``t_k = k dt`` (see :func:`._response.responses`)."""
        if tau.ndim == 0 or bool((tau == tau.flatten()[0]).all()):
            r = oversampling(dt / float(tau.detach().min()), self.n_basis)
            n_fine = r * (n_steps - 1) + 1
            t_fine = torch.arange(n_fine, dtype=tau.dtype, device=tau.device) * (dt / r)
        else:  # per duration: the quadrature each primitive would get alone
            r = oversampling(dt / tau.detach(), self.n_basis)
            n_fine = int(r.max()) * (n_steps - 1) + 1
            t_fine = (torch.arange(n_fine, dtype=tau.dtype, device=tau.device)
                      * (dt / r.to(tau.dtype))[..., None])
        s_fine = t_fine / tau[..., None]
        return responses(self.alpha_z, self.beta_z, s_fine, r, self._forcing)

    def _combine(self, grid: tuple[torch.Tensor, ...], weights: torch.Tensor,
                 coef: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        """Positions, velocities, accelerations (..., 3, T, D) from the grid's responses.

        ``e = Phi_ee e0 + Phi_ez z0 + sum_j (A P_e + b G_e)``, ``z`` likewise, ``y = g + e``,
        ``yd = z / tau`` and ``ydd = (-alpha_z beta_z e - alpha_z z + F) / tau^2`` (eq. 2.6).
        """
        phi, ge, gz, u = grid
        n = self.n_basis
        wt = weights.transpose(-1, -2)  # (..., N, D)
        pe, pz, pu = ge[..., :n] @ wt, gz[..., :n] @ wt, u[..., :n] @ wt
        zero = torch.zeros_like(phi[..., 0, :1])
        e_cols = [zero, phi[..., 0, 0:1], phi[..., 0, 1:2], pe, ge[..., n:]]
        z_cols = [zero, phi[..., 1, 0:1], phi[..., 1, 1:2], pz, gz[..., n:]]
        f_cols = [zero, zero, zero, pu, u[..., n:]]
        e_rows, z_rows, f_rows = (torch.cat(_bcat(cols), dim=-1)
                                  for cols in (e_cols, z_cols, f_cols))
        goal_col = torch.zeros_like(e_rows[..., :1, :])
        goal_col[..., 0] = 1.0
        inv_tau = 1.0 / tau[..., None, None]
        basis = torch.stack([e_rows + goal_col, z_rows * inv_tau,
                             (f_rows - self.alpha_z * (self.beta_z * e_rows + z_rows))
                             * inv_tau ** 2], dim=-3)
        if basis.ndim == 3:
            # one grid for the whole batch: a single GEMM writes (..., 3, T, D) contiguously
            n_c, d = coef.shape[-2:]
            eye = torch.eye(d, dtype=basis.dtype, device=basis.device)
            big = torch.einsum("ktc,de->cdkte", basis, eye).reshape(n_c * d, -1)
            out = coef.reshape(-1, n_c * d) @ big
            return out.reshape(*coef.shape[:-2], *basis.shape[:2], d)
        return torch.einsum("...ktc,...cd->...ktd", basis, coef)

    def _as_vec(self, value, name: str, default: torch.Tensor) -> torch.Tensor:
        """``value`` as a finite (..., D) tensor on the weights' dtype/device, or ``default``."""
        if value is None:
            return default
        ref = self.weights
        v = as_tensor(value, name, dtype=ref.dtype, device=ref.device)
        check_finite(v, name)
        if v.ndim == 0 or v.shape[-1] != self.n_dims:
            raise ShapeError(f"{name}: expected shape (..., {self.n_dims}) "
                             f"(n_dims={self.n_dims}), got {tuple(v.shape)}")
        return v

    def _as_tau(self, tau) -> torch.Tensor:
        """``tau`` as a tensor of positive durations (...,), or the demo's."""
        if tau is None:
            return self.tau
        tau = as_tensor(tau, "tau", dtype=self.weights.dtype, device=self.weights.device)
        check_finite(tau, "tau")
        if not bool((tau > 0).all()):
            raise ValueError(f"tau: expected durations > 0, got min {float(tau.min())}")
        return tau

    def forward(self, *args, **kwargs) -> Trajectory:
        """Calling the module runs ``rollout`` (for ``torch.func.functional_call``, hooks)."""
        return self.rollout(*args, **kwargs)

    def _rollout(self, y0, yd0, goal, tau, n_steps, dt, **extra) -> Trajectory:
        ref = self.weights
        y0 = self._as_vec(y0, "y0", self.demo_y0)
        yd0 = self._as_vec(yd0, "yd0", torch.zeros_like(self.demo_y0))
        goal = self._as_vec(goal, "goal", self.demo_goal)
        extra = {k: self._as_vec(v, k, None) for k, v in extra.items()}
        tau = self._as_tau(tau)
        dt = float(self.dt) if dt is None else check_positive(dt, "dt")
        if n_steps is None:
            n_steps = int(round(float(tau.detach().max()) / dt)) + 1
        n_steps = check_int(n_steps, "n_steps", minimum=2)
        try:
            coef = self._coefficients(y0, yd0, goal, tau, **extra)
        except RuntimeError as exc:
            raise ShapeError(f"rollout: y0 {tuple(y0.shape)}, yd0 {tuple(yd0.shape)}, goal "
                             f"{tuple(goal.shape)} and tau {tuple(tau.shape)} do not broadcast "
                             f"with the primitives' batch_shape {self.batch_shape}") from exc
        grid = self._grid(tau, n_steps, dt)
        try:
            out = self._combine(grid, self.weights, coef, tau)
        except RuntimeError as exc:
            raise ShapeError(f"rollout: batch shapes do not broadcast: weights "
                             f"{tuple(self.weights.shape)}, tau {tuple(tau.shape)}, coefficients "
                             f"{tuple(coef.shape)}") from exc
        t = torch.arange(n_steps, dtype=ref.dtype, device=ref.device) * dt
        return Trajectory(t=t, y=out[..., 0, :, :], yd=out[..., 1, :, :], ydd=out[..., 2, :, :])


def _bcat(cols: list[torch.Tensor]) -> list[torch.Tensor]:
    shape = torch.broadcast_shapes(*(c.shape[:-1] for c in cols))
    return [c.expand(*shape, c.shape[-1]) for c in cols]


def _derivative(y: torch.Tensor, dt: float, periodic: bool) -> torch.Tensor:
    """Central differences along time (dim -2), wrapped if periodic.

    At the ends: the second-order one-sided difference, unless it disagrees with the first-order
    one by more than a tenth of the signal's largest interior rate of change. That happens where
    a recording starts or stops with a kink (a pen landing on a tablet), and the second-order
    formula then extrapolates the kink into a start velocity the demo never had.
    """
    if periodic:
        return (torch.roll(y, -1, dims=-2) - torch.roll(y, 1, dims=-2)) / (2.0 * dt)
    second = torch.gradient(y, spacing=dt, dim=-2, edge_order=2)[0]
    if y.shape[-2] < 4:
        return second
    first = torch.gradient(y, spacing=dt, dim=-2, edge_order=1)[0]
    scale = second[..., 1:-1, :].abs().amax(-2, keepdim=True)
    kink = (second - first).abs() > KINK * scale
    return torch.where(kink, first, second)


#: an end's second-order difference is replaced by the first-order one where the two differ by
#: more than this fraction of the largest interior rate of change (see :func:`_derivative`)
KINK = 0.1


def end_rates(y: torch.Tensor, n: torch.Tensor, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_derivative` at the first and the last sample of demos of different lengths:
    y (*batch, T, D) with demo ``b`` in its first ``n[b]`` (>= 3) samples -> two (*batch, D)."""
    last = (n - 1)[..., None, None].expand(*n.shape, 1, y.shape[-1])
    ya, yb, yc = (y.gather(-2, last - back)[..., 0, :] for back in (2, 1, 0))
    second = ((-3 * y[..., 0, :] + 4 * y[..., 1, :] - y[..., 2, :]) / (2 * dt),
              (3 * yc - 4 * yb + ya) / (2 * dt))
    first = ((y[..., 1, :] - y[..., 0, :]) / dt, (yc - yb) / dt)
    central = (y[..., 2:, :] - y[..., :-2, :]) / (2 * dt)  # at samples 1 .. T-2
    inside = torch.arange(1, y.shape[-2] - 1, device=y.device) < (n - 1)[..., None]
    scale = torch.where(inside[..., None], central.abs(), 0.0).amax(-2)
    short = (n < 4)[..., None]  # as _derivative: no kink test with fewer than 4 samples
    return tuple(torch.where(short | ((s - f).abs() <= KINK * scale), s, f)
                 for s, f in zip(second, first, strict=True))


def resample_uniform(y: torch.Tensor, t) -> tuple[torch.Tensor, float]:
    """A demo sampled at increasing times ``t`` (T,) resampled to T uniform samples on
    ``[t_0, t_{T-1}]``: (*batch, T, D) -> ((*batch, T, D), dt).

    Piecewise cubic Hermite interpolation (:func:`hermite`), so that jittered or irregular time
    stamps do not turn into spurious accelerations when the demo is differentiated.
    """
    t = as_tensor(t, "t", dtype=y.dtype, device=y.device)
    check_finite(t, "t")
    if t.ndim != 1 or t.shape[0] != y.shape[-2]:
        raise ShapeError(f"t: expected the demo's sample times, shape ({y.shape[-2]},), got "
                         f"{tuple(t.shape)}")
    _check_increasing(t, "t")
    dt = float(t[-1] - t[0]) / (t.shape[0] - 1)
    grid = t[0] + torch.arange(t.shape[0], dtype=t.dtype, device=t.device) * dt
    n = torch.tensor(t.shape[0], device=t.device)
    return hermite(y, t.expand(*y.shape[:-1]), n, grid.expand(*y.shape[:-1])), dt


def _check_increasing(t: torch.Tensor, name: str) -> None:
    if not bool((t.diff(dim=-1) > 0).all()):
        raise ValueError(f"{name}: expected strictly increasing sample times")


def hermite(y: torch.Tensor, t: torch.Tensor, n: torch.Tensor, query: torch.Tensor
            ) -> torch.Tensor:
    """Piecewise cubic Hermite interpolation of demos sampled at their own times.

    Args:
        y: (*batch, T, D) samples; demo ``b`` uses its first ``n[b]`` (>= 3) samples.
        t: (*batch, T) their strictly increasing times (past ``n[b]``: anything increasing).
        n: (*batch,) or () sample counts.
        query: (*batch, K) times to interpolate at, clamped to each demo's ``[t_0, t_{n-1}]``.

    The slopes are the three-point derivative of the non-uniform grid (the derivative of the
    parabola through each sample and its neighbours; one-sided at each demo's own ends), so the
    interpolant is exact for quadratics and third-order accurate. Returns (*batch, K, D).
    """
    n = n.expand(t.shape[:-1])
    h = t.diff(dim=-1)[..., None]  # (*batch, T - 1, 1)
    h0, h1 = h[..., :-1, :], h[..., 1:, :]
    y0, y1, y2 = y[..., :-2, :], y[..., 1:-1, :], y[..., 2:, :]
    inner = (h0**2 * y2 - h1**2 * y0 + (h1**2 - h0**2) * y1) / (h0 * h1 * (h0 + h1))
    first = (-(2 * h0[..., :1, :] + h1[..., :1, :]) / (h0[..., :1, :] * (h0 + h1)[..., :1, :])
             * y0[..., :1, :] + (h0 + h1)[..., :1, :] / (h0 * h1)[..., :1, :] * y1[..., :1, :]
             - h0[..., :1, :] / (h1 * (h0 + h1))[..., :1, :] * y2[..., :1, :])
    # each demo's last sample: the mirror image of the first-sample formula on n-3, n-2, n-1
    last = (n - 1)[..., None, None].expand(*n.shape, 1, y.shape[-1])

    def at(v: torch.Tensor, back: int) -> torch.Tensor:
        return v.gather(-2, (last[..., :1] - back).expand(*v.shape[:-2], 1, v.shape[-1]))

    ya, yb, yc = at(y, 2), at(y, 1), at(y, 0)
    ha, hb = at(h, 2), at(h, 1)  # t_{n-2} - t_{n-3}, t_{n-1} - t_{n-2}
    end = (hb / (ha * (ha + hb)) * ya - (ha + hb) / (ha * hb) * yb
           + (2 * hb + ha) / (hb * (ha + hb)) * yc)
    slope = torch.cat([first, inner, torch.zeros_like(first)], dim=-2)
    slope = slope.scatter(-2, last, end)
    t0 = t[..., :1]
    t_end = t.gather(-1, (n - 1)[..., None])
    query = torch.minimum(torch.maximum(query, t0), t_end)
    k = torch.searchsorted(t.contiguous(), query.contiguous(), right=True) - 1
    k = torch.minimum(k.clamp_min(0), (n - 2)[..., None])
    hk = h[..., 0].gather(-1, k)[..., None]
    u = ((query - t.gather(-1, k))[..., None] / hk).clamp(0.0, 1.0)
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    ki = k[..., None].expand(*k.shape, y.shape[-1])
    return (h00 * y.gather(-2, ki) + h10 * hk * slope.gather(-2, ki)
            + h01 * y.gather(-2, ki + 1) + h11 * hk * slope.gather(-2, ki + 1))
