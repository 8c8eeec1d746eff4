"""Discrete dynamic movement primitives (Ijspeert et al. 2013; Hoffmann et al. 2009)."""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import torch

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from ._primitive import LinearPrimitive, end_rates, hermite, resample_uniform
from .basis import GaussianBasis
from .phase import make_phase
from .trajectory import Trajectory

FORMULATIONS = ("auto", "ijspeert", "hoffmann")
#: weight of the resting tail's residuals in the forcing-target fits (see ``DMP.imitate(rest=)``)
REST_WEIGHT = 10.0
#: the same for ``method="positions"``, whose tail residuals are positions like the demo's
POSITIONS_REST_WEIGHT = 1.0
#: ``formulation="auto"``: a dimension whose ``|g - y0|`` is at most this fraction of the demo's
#: extent along it (max - min) gets Hoffmann's forcing, the others Ijspeert's (see ``DMP``)
AUTO_RATIO = 0.25


def similarity(u: torch.Tensor, v: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """The rotation-and-scaling ``S`` with ``S u = v``: (..., D), (..., D) -> (..., D, D).

    ``S = (|v| / |u|) R`` with ``R = I - (a + b)(a + b)^T / (1 + a.b) + 2 b a^T`` for the unit
    vectors ``a = u/|u|``, ``b = v/|v|``: the rotation in the plane of ``a`` and ``b`` (a
    reflection when they are opposite). In one dimension ``S = v / u``. Applied to a demonstration
    around its start, ``S`` maps it onto a new start-goal pair without distorting its shape.
    """
    u = check_finite(as_tensor(u, "u"), "u")
    v = check_finite(as_tensor(v, "v", dtype=u.dtype, device=u.device), "v")
    if u.ndim == 0 or v.ndim == 0 or u.shape[-1] != v.shape[-1]:
        raise ShapeError(f"v: expected the same last dimension as u {tuple(u.shape)}, got "
                         f"{tuple(v.shape)}")
    eps = check_positive(eps, "eps")
    if u.shape[-1] == 1:
        return (v / _nonzero(u, eps))[..., None]
    nu = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    nv = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    a = u / nu.clamp_min(eps)
    b = v / nv.clamp_min(eps)
    ab = a + b
    cos = (a * b).sum(-1)[..., None, None]
    eye = torch.eye(u.shape[-1], dtype=u.dtype, device=u.device)
    rot = (eye - ab[..., :, None] * ab[..., None, :] / (1.0 + cos).clamp_min(eps)
           + 2.0 * b[..., :, None] * a[..., None, :])
    return (nv / nu.clamp_min(eps))[..., None] * rot


def _ragged(demo, lengths, t, dt, n_dims: int, ref: torch.Tensor):
    """Demos of different lengths or with their own time stamps on one uniform clock.

    Returns ``None`` for demos that already share one clock (one tensor, or a list of equal
    shapes, with ``dt`` or one (T,) time vector): ``imitate``'s ordinary path. Otherwise
    ``(y, n, tau, dt, goal)``: the demos (B, K, D) sampled at ``t_k = k dt`` from their own
    starts and padded with their goals past ``n`` (B,) samples, their durations ``tau`` (B,),
    the shared ``dt`` and goals (B, D). With time stamps, ``dt`` is the finest demo's mean
    step, ``tau_b = t_end - t_0`` and demo ``b`` is interpolated (:func:`hermite`) at
    ``t_0 + k dt`` for ``k dt <= tau_b``; with ``dt``, ``tau_b = (T_b - 1) dt``.
    """
    kw = {"dtype": ref.dtype, "device": ref.device}
    if isinstance(demo, list | tuple):
        if not demo:
            raise ShapeError("demo: expected at least one demonstration, got an empty list")
        if lengths is not None:
            raise TypeError("lengths: only with a padded (B, T, D) demo tensor; a list of "
                            "demos gives each its own length")
        ys = [as_tensor(d, f"demo[{i}]", **kw) for i, d in enumerate(demo)]
        for i, d in enumerate(ys):
            if d.ndim != 2 or d.shape[-1] != n_dims:
                raise ShapeError(f"demo[{i}]: expected shape (T_i, {n_dims}) (n_dims={n_dims}), "
                                 f"got {tuple(d.shape)}")
        n_list = [d.shape[0] for d in ys]
        if t is None and len(set(n_list)) == 1:
            return None  # one clock: stacked by the ordinary path
        if isinstance(t, list | tuple):
            if len(t) != len(ys):
                raise ShapeError(f"t: expected one time vector per demo ({len(ys)}), got {len(t)}")
            ts = [as_tensor(v, f"t[{i}]", **kw) for i, v in enumerate(t)]
            for i, (v, m) in enumerate(zip(ts, n_list, strict=True)):
                if v.shape != (m,):
                    raise ShapeError(f"t[{i}]: expected demo[{i}]'s sample times, shape ({m},), "
                                     f"got {tuple(v.shape)}")
        elif t is not None:
            ts = as_tensor(t, "t", **kw)
            if len(set(n_list)) > 1 or ts.shape not in ((n_list[0],), (len(ys), n_list[0])):
                raise ShapeError(f"t: with a list of demos, expected a list of their time "
                                 f"vectors (T_i,) or one tensor (T,) / (B, T) for equal lengths, "
                                 f"got {tuple(ts.shape)}")
            ts = list(ts.expand(len(ys), n_list[0]))
        big = max(n_list)
        y = torch.stack([torch.cat([d, d[-1:].expand(big - len(d), n_dims)]) for d in ys])
        n = torch.tensor(n_list, device=ref.device)
        if t is not None:
            # past its end a demo's times only need to keep increasing (never interpolated)
            t = torch.stack([torch.cat([v, v[-1] + torch.arange(1, big - len(v) + 1, **kw)])
                             for v in ts])
        valid = torch.arange(big, device=ref.device) < n[:, None]
    else:
        y = as_tensor(demo, "demo", **kw)
        if y.ndim < 2 or y.shape[-1] != n_dims:
            raise ShapeError(f"demo: expected shape (T, {n_dims}) or (*batch, T, {n_dims}) "
                             f"(n_dims={n_dims}), got {tuple(y.shape)}")
        big = y.shape[-2]
        if lengths is None:
            n = torch.full(y.shape[:-2], big, device=ref.device)
        else:
            n = torch.as_tensor(lengths, device=ref.device)
            if n.is_floating_point() or n.is_complex() or n.dtype == torch.bool:
                raise TypeError(f"lengths: expected integer sample counts, got dtype {n.dtype}")
            if tuple(n.shape) != tuple(y.shape[:-2]):
                raise ShapeError(f"lengths: expected one sample count per demo, shape "
                                 f"{tuple(y.shape[:-2])}, got {tuple(n.shape)}")
            if bool((n > big).any()):
                raise ShapeError(f"lengths: expected at most the demo's {big} samples, got "
                                 f"max {int(n.max())}")
        if t is not None:
            t = as_tensor(t, "t", **kw)
            if t.shape not in ((big,), tuple(y.shape[:-1])):
                raise ShapeError(f"t: expected the demos' sample times, shape ({big},) or "
                                 f"{tuple(y.shape[:-1])}, got {tuple(t.shape)}")
        if y.ndim == 2 or (bool((n == big).all()) and (t is None or t.ndim == 1)):
            if lengths is not None and not bool((n == big).all()):
                raise ShapeError("lengths: a single (T, D) demo has one length; slice it")
            return None
        valid = torch.arange(big, device=ref.device) < n[..., None]
        if t is not None:
            t = t.expand(*y.shape[:-1])
            # padding is ignored: continue each demo's times past its end
            past = (torch.arange(big, device=ref.device) - (n[..., None] - 1)).clamp_min(0)
            t = torch.where(valid, t, t.gather(-1, (n - 1).clamp_min(0)[..., None]) + past)
    name = "demo" if not isinstance(demo, list | tuple) else "demo (a list)"
    if bool((n < 3).any()):
        raise ShapeError(f"{'lengths' if lengths is not None else name}: every demo needs at "
                         f"least 3 samples, got {int(n.min())}")
    check_finite(y[valid], name)
    last = (n - 1)[..., None, None].expand(*n.shape, 1, n_dims)
    goal = y.gather(-2, last)[..., 0, :]
    y = torch.where(valid[..., None], y, goal[..., None, :])  # padding (e.g. NaN) -> the goal
    if t is None:
        dt = check_positive(dt, "dt")
        return y, n, (n - 1).to(ref.dtype) * dt, dt, goal
    check_finite(t[valid], "t")
    if not bool(((t.diff(dim=-1) > 0) | ~valid[..., 1:]).all()):
        raise ValueError("t: expected strictly increasing sample times within each demo")
    t0, t_end = t[..., 0], t.gather(-1, (n - 1)[..., None])[..., 0]
    tau = t_end - t0
    dt = float((tau / (n - 1)).min())
    # samples with k dt <= tau (up to rounding: a stamp at t_end lands on the grid)
    m = torch.floor(tau / dt * (1 + 1e-12) + 1e-9).long() + 1
    k = torch.arange(int(m.max()), **kw)
    y = hermite(y, t, n, t0[..., None] + k * dt)
    y = torch.where((k < m[..., None])[..., None], y, goal[..., None, :])
    return y, m, tau, dt, goal


#: ``imitate`` warns about a demo reproduced worse than this fraction of its own extent (its
#: largest range over the dimensions), ...
OUTLIER_EXTENT = 1e-2
#: ... or worse than this many times the batch's median RMSE and ``OUTLIER_FLOOR`` of its extent
#: (below that an outlier of the batch is still a close reproduction)
OUTLIER_FACTOR = 10.0
OUTLIER_FLOOR = 5e-3
#: a sample farther than this fraction of the extent from its neighbours' mean is a jump
JUMP_EXTENT = 0.1


def _report_outliers(want: torch.Tensor, demo_rows: torch.Tensor, sq: torch.Tensor,
                     rmse: torch.Tensor, n_basis: int) -> None:
    """Warn, naming the demos and the reason, where the positions fit reproduces a demo worse
    than ``OUTLIER_EXTENT`` of its extent, or than ``OUTLIER_FACTOR`` x the batch's median RMSE
    (batches of 3 or more) and ``OUTLIER_FLOOR`` of its extent. ``want`` (*batch, T, D) holds
    the demos, ``demo_rows`` (*batch, T) (or (T,)) marks their samples, ``sq`` (*batch, T, D)
    the squared residuals.

    The reason is read at the worst sample: a sample that jumps away from both neighbours by
    more than ``JUMP_EXTENT`` of the extent is a glitch in the recording (a tracking dropout), which
    a smooth primitive does not follow; otherwise the demo has detail finer than the kernels.
    """
    rows = demo_rows.expand(want.shape[:-1])
    hi = torch.where(rows[..., None], want, -torch.inf).amax(-2)
    lo = torch.where(rows[..., None], want, torch.inf).amin(-2)
    extent = (hi - lo).amax(-1).flatten()
    flat = rmse.detach().flatten().to(extent.dtype)
    extent = extent.clamp_min(torch.finfo(extent.dtype).tiny)
    bad = flat > OUTLIER_EXTENT * extent
    median = flat.median()
    if flat.numel() >= 3:
        bad |= (flat > OUTLIER_FACTOR * median) & (flat > OUTLIER_FLOOR * extent)
    if not bool(bad.any()):
        return
    y = want.flatten(0, -3) if want.ndim > 2 else want[None]
    worst = sq.flatten(0, -3).amax(-1) if sq.ndim > 2 else sq.amax(-1)[None]
    k = worst.argmax(-1)  # (B,) the worst sample of every demo
    inner = (k > 0) & (k < rows.reshape(-1, rows.shape[-1]).sum(-1) - 1)
    b = torch.arange(len(k))
    kk = k.clamp(1, y.shape[-2] - 2)
    jump = (y[b, kk] - 0.5 * (y[b, kk - 1] + y[b, kk + 1])).abs().amax(-1)
    glitch = inner & (jump > JUMP_EXTENT * extent)
    index = torch.nonzero(bad)[:, 0].tolist()
    lines = []
    for i in index[:8]:  # the message only: the fit above is one batched solve
        why = (f"sample {int(k[i])} jumps {float(jump[i]):.3g} away from both neighbours (a "
               f"glitch in the recording?), which a smooth primitive does not follow: remove or "
               f"interpolate it" if glitch[i] else
               f"its worst error is at sample {int(k[i])}: detail finer than {n_basis} kernels "
               f"resolve (more basis functions, or a shorter demo)")
        lines.append(f"demo {i}: RMSE {float(flat[i]):.3g} ({float(flat[i] / median):.1f}x the "
                     f"median, {100 * float(flat[i] / extent[i]):.1f} % of its extent); {why}")
    more = f" (and {len(index) - 8} more)" if len(index) > 8 else ""
    warnings.warn("imitate: some demos are not reproduced closely" + more + ":\n  "
                  + "\n  ".join(lines) + "\n(dmp.fit_rmse holds every demo's RMSE)",
                  RuntimeWarning, stacklevel=4)


def _nonzero(x: torch.Tensor, eps: float) -> torch.Tensor:
    """``x`` with entries of magnitude below ``eps`` moved to ``+-eps`` (sign kept, 0 -> +eps)."""
    sign = torch.where(x < 0, -torch.ones_like(x), torch.ones_like(x))
    return torch.where(x.abs() < eps, sign * eps, x)


class DMP(LinearPrimitive):
    """Discrete dynamic movement primitive as an ``nn.Module``.

    Transformation system (seed eqs. 2.6-2.7, standard signs)
    ``tau dz = alpha_z (beta_z (g - y) - z) + F``, ``tau dy = z``, with the phase ``x`` of
    :class:`ExponentialPhase` (eq. 2.54) or :class:`SchaalPhase` (eq. 2.2), the normalised Gaussian
    basis ``phi(x)`` of :class:`GaussianBasis` and the weights ``w`` (``self.weights``,
    ``(*batch_shape, D, N)``). The forcing term ``F`` depends on the formulation:

    * ``"ijspeert"`` (Ijspeert et al. 2013): ``F = gate(x) (g - y0) * (phi(x) . w)``.
    * ``"hoffmann"`` (Hoffmann et al. 2009): ``F = K gate(x) (phi(x) . w - (g - y0))`` with
      ``K = alpha_z beta_z``; it keeps its shape when ``g ~ y0`` or when the goal moves to the
      other side of the start.
    * ``"auto"`` (the default): chosen per primitive and dimension at :meth:`imitate`: Hoffmann's
      form where the demo's ``|g - y0|`` is at most ``AUTO_RATIO`` (1/4) of its extent along
      that dimension (a motion that ends near where it started: Ijspeert's ``(g - y0)`` factor
      would vanish, or blow the shape up for a goal moved a little), Ijspeert's elsewhere. The
      choice is the boolean buffer ``hoffmann_dims`` ``(*batch_shape, D)``, saved with the
      state, so rollouts and ``tm.load`` use the formulation the weights were fitted for. Before
      any imitation it is Ijspeert's everywhere.

    With several formulations across dimensions the forcing is, per dimension ``d``,
    ``F_d = gate(x) (c_d phi(x) . w_d - m_d K (g_d - y0_d))`` with ``m_d = 1`` (Hoffmann) or
    0 (Ijspeert) and ``c_d = K`` or ``g_d - y0_d``.

    ``feature_scaling=True`` is the seed's feature scaling (section 5.3.1): the learned part of
    the forcing is mapped by :func:`similarity` from the demonstrated start-goal vector onto the
    new one, so a rollout to any goal is the demonstration rotated and scaled uniformly (exactly,
    for a start at rest) instead of stretched per dimension, which distorts the shape and blows
    up for goals far from the demonstrated one (seed Fig. 5.8-5.9).

    Batch semantics: ``batch_shape=(K,)`` holds K primitives (weights ``(K, D, N)``); they share
    one clock (``tau``, ``dt``) and each has its own demonstrated start and goal
    (``demo_y0``/``demo_goal``, ``(K, D)``). ``imitate`` of a ``(K, T, D)`` demo fills primitive k
    from demo k; a DMP made with ``batch_shape=()`` adopts the batch shape of the first batched
    demo it imitates. ``rollout`` broadcasts ``y0``/``yd0``/``goal`` ``(..., K, D)`` and
    ``tau`` ``(..., K)`` against the batch shape: e.g. goals ``(B, K, D)`` give ``(B, K, T, D)``.

    The demo's duration, sampling step, start, goal and sample count are buffers, so
    ``DMP(**m.config())`` plus ``load_state_dict`` reproduces ``m`` exactly.
    """

    def __init__(self, n_dims: int, n_basis: int, alpha_z: float = 25.0,
                 beta_z: float | None = None, alpha_x: float | None = None,
                 phase: str = "exponential", formulation: str = "auto",
                 feature_scaling: bool = False, batch_shape: Sequence[int] = (),
                 overlap: float = 0.5) -> None:
        check_int(n_basis, "n_basis")
        if formulation not in FORMULATIONS:
            raise ValueError(f"formulation: expected one of {FORMULATIONS}, got {formulation!r}")
        if not isinstance(feature_scaling, bool):
            raise TypeError(f"feature_scaling: expected a bool, got {feature_scaling!r}")
        super().__init__(n_dims, n_basis, alpha_z, beta_z, batch_shape, overlap)
        self.phase = make_phase(phase, alpha_x)
        self.basis = GaussianBasis(n_basis, self.phase, overlap)
        self.formulation = formulation
        self.feature_scaling = feature_scaling
        self._allocate_dims()

    def _allocate(self, batch_shape: tuple[int, ...]) -> None:
        super()._allocate(batch_shape)
        if hasattr(self, "formulation"):  # not yet during LinearPrimitive.__init__
            self._allocate_dims()

    def _allocate_dims(self) -> None:
        """The per-dimension formulation ``hoffmann_dims`` (*batch_shape, D): fixed by the
        constructor for ``"ijspeert"``/``"hoffmann"`` (not saved), learned at ``imitate`` and
        saved with the state for ``"auto"``."""
        dims = torch.full((*self.batch_shape, self.n_dims), self.formulation == "hoffmann",
                          dtype=torch.bool, device=self.weights.device)
        self.register_buffer("hoffmann_dims", dims, persistent=self.formulation == "auto")
        self.register_buffer("demo_yd0", torch.zeros_like(self.demo_y0))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # checkpoints written before the demo's initial velocity was kept: a demo from rest
        key = prefix + "demo_yd0"
        if key not in state_dict and prefix + "demo_y0" in state_dict:
            state_dict[key] = torch.zeros_like(state_dict[prefix + "demo_y0"])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def config(self) -> dict:
        """Constructor arguments (JSON-serialisable); see :meth:`LinearPrimitive.config`."""
        return {**super().config(), "alpha_x": self.phase.alpha_x, "phase": self.phase.name,
                "formulation": self.formulation, "feature_scaling": self.feature_scaling}

    def _forcing(self, s: torch.Tensor) -> torch.Tensor:
        gate = self.phase.gate(s)[..., None]
        return torch.cat([self.basis(self.phase.value(s)) * gate, gate], dim=-1)

    def _learned_factor(self, y0: torch.Tensor, goal: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """The matrix ``A`` (..., D, D) in front of ``phi . w`` and the weight-free part ``b``
        (..., D) of the forcing, ``F = gate (A (phi . w) + b)``.

        Without feature scaling ``A = diag(c)``, ``b = -K m (g - y0)`` (``c``, ``m`` as in the
        class docstring); with it, the learned part is mapped by ``S = similarity(g_demo -
        y0_demo, g - y0)``: ``A = S diag(c_demo)``, ``b = -K S (m (g_demo - y0_demo))``.
        """
        amp = goal - y0
        k = self.alpha_z * self.beta_z
        hof = self.hoffmann_dims
        if self.feature_scaling:
            demo_amp = self.demo_goal - self.demo_y0
            sim = similarity(demo_amp, amp)
            c = torch.where(hof, k, demo_amp)
            b = -k * (sim @ torch.where(hof, demo_amp, 0.0)[..., None])[..., 0]
            return sim * c[..., None, :], b
        eye = torch.eye(self.n_dims, dtype=amp.dtype, device=amp.device)
        c = torch.where(hof, k, amp)
        return c[..., :, None] * eye, -k * torch.where(hof, amp, 0.0)

    def _coefficients(self, y0, yd0, goal, tau):
        a, b = self._learned_factor(y0, goal)
        return self._stack_coefficients(goal, y0, yd0, tau, a, b)

    def imitate(self, demo, dt: float | None = None, method: str = "positions", *, t=None,
                lengths=None, yd=None, ydd=None,
                regularization: float | None = None, n_iter: int = 500,
                lr: float = 0.02, rest: float = 0.25) -> DMP:
        """Learn the weights from demonstrations (learning from demonstration, seed section 2.2.1).

        Args:
            demo: (T, D) or (*batch_shape, T, D) positions sampled every ``dt`` seconds from
                rest or not; its first/last samples become the start ``y0`` and goal ``g``, and
                ``tau = (T - 1) dt``. Demos of different lengths: a list of (T_b, D) tensors,
                or a padded (B, T, D) tensor with ``lengths``; each primitive keeps its own
                duration ``tau_b`` (the buffer ``tau`` is then (B,), ``n_samples`` too) and
                ``rollout()`` reproduces demo b in ``y[b, :n_samples[b]]``.
            dt: sampling step in seconds (> 0), for uniformly sampled demos; or
            t: their sample times in seconds instead (irregular or jittered time stamps):
                (T,) for every demo, (B, T) one per demo, or a list of (T_b,) for a list of
                demos. With one (T,) vector the demo is resampled to T uniform samples on
                ``[t_0, t_{T-1}]`` by :func:`resample_uniform` (cubic Hermite) and fitted as
                with ``dt = (t_{T-1} - t_0) / (T - 1)``. With one per demo, ``dt`` is the
                finest demo's mean step, ``tau_b = t_end - t_0`` of demo b, and each demo is
                interpolated at ``t_0 + k dt`` (:func:`hermite`). ``rollout()`` samples that
                uniform clock.
            lengths: (B,) sample counts of a padded (B, T, D) demo (each >= 3); the samples
                past them are ignored (padding may be anything, NaN included).
            method: ``"positions"`` (the default: least squares on the exact rollout's
                positions, i.e. on the reproduction error itself; see :meth:`_fit_positions`),
                ``"lstsq"`` (global least squares on the forcing target of eq. 2.8),
                ``"lwr"`` (locally weighted regression, eqs. 2.9-2.10), ``"ridge"`` (least
                squares with ``regularization`` times the mean diagonal of ``X^T X``, default
                1e-6) or ``"gradient"`` (Adam on the rollout's squared error, ``n_iter`` steps of
                size ``lr`` in units of each weight's scale; its :class:`FitHistory` is left in
                ``self.history``). Demos of different lengths or time stamps: ``"positions"``.
            yd, ydd: optional velocities/accelerations of the demo (same shape); central
                differences otherwise.
            rest: in a dimension that ends at rest (``tau |yd(T)|`` below 1 % of its extent),
                the closed-form fits also see a tail of ``rest * tau`` after the demo's end
                where the goal is held at rest (forcing 0; for ``"positions"``, ``y = g``),
                residuals weighted by ``REST_WEIGHT`` (``POSITIONS_REST_WEIGHT``). The last
                kernels are barely excited by the decayed gate and their weights are otherwise
                ill-determined; pinning the tail lets the primitive settle on its goal
                (rest-to-rest demo, 50 kernels, ``"positions"``: goal error at ``1.5 tau``
                3e-5 per unit of ``g - y0`` instead of 4e-3 with ``rest=0``). A dimension that
                ends in motion (a recording stopped mid-stroke) gets no tail: any assumed
                continuation of its noisy end would be fitted at the expense of the demo
                itself. ``rest=0`` fits the demo alone.

        Returns ``self``. All demos are fitted in one batched solve (no loop over demos or
        basis functions). With ``"ijspeert"`` a dimension whose goal equals its start cannot be
        scaled; its amplitude is regularised to 1e-6 of the demo's range and a warning is issued.
        """
        positions = method == "positions"
        if (dt is None) == (t is None):
            raise TypeError("imitate: pass exactly one of dt (uniform sampling step) and t "
                            "(the demo's sample times)")
        if dt is not None:
            dt = check_positive(dt, "dt")
        ragged = _ragged(demo, lengths, t, dt, self.n_dims, self.weights)
        if ragged is not None:
            if not positions:
                raise ValueError(f"method: demos of different lengths or with their own time "
                                 f"stamps are fitted by method='positions' only, got {method!r}")
            if yd is not None or ydd is not None:
                raise TypeError("imitate: yd/ydd cannot be given with demos of different "
                                "lengths or time stamps (they are differentiated on one clock)")
            self._check_fit_options(regularization, n_iter, lr)
            return self._imitate_ragged(*ragged, check_positive(rest, "rest", allow_zero=True))
        if t is not None:
            if yd is not None or ydd is not None:
                raise TypeError("imitate: yd/ydd cannot be given with t (the demo is resampled)")
            ref = self.weights
            demo = as_tensor(demo, "demo", dtype=ref.dtype, device=ref.device)
            check_finite(demo, "demo")
            demo, dt = resample_uniform(demo, t)
        y, yd, ydd, dt = self._check_demo(demo, dt, "lstsq" if positions else method, yd, ydd,
                                          periodic=False)
        self._check_fit_options(regularization, n_iter, lr)
        rest = check_positive(rest, "rest", allow_zero=True)
        n_t = y.shape[-2]
        tau = (n_t - 1) * dt
        y0, goal = y[..., 0, :], y[..., -1, :]
        with torch.no_grad():
            self._store_demo(y0, goal, tau, dt, n_t)
            n_rest = int(round(rest * (n_t - 1)))
            s = torch.arange(n_t + n_rest, dtype=y.dtype, device=y.device) / (n_t - 1)
            x, gate = self.phase.value(s), self.phase.gate(s)
            # forcing target, eq. 2.8 (z = tau * yd)
            f_target = tau ** 2 * ydd - self.alpha_z * (self.beta_z * (goal[..., None, :] - y)
                                                        - tau * yd)
            span = y.amax(-2) - y.amin(-2)
            moving = self._start_and_end(yd[..., 0, :], yd[..., -1, :], span, tau)
            # tail: F = 0 (the goal held at rest) where the demo ends at rest, none (weight 0)
            # where it ends in motion
            f_target = torch.cat([f_target, f_target.new_zeros(*f_target.shape[:-2], n_rest,
                                                               self.n_dims)], dim=-2)
            amp = goal - y0
            scale = self._amplitude_scale(amp, span)
            hof = self.hoffmann_dims
            k = self.alpha_z * self.beta_z
            rhs = f_target + torch.where(hof, k * amp, 0.0)[..., None, :] * gate[:, None]
            row_weight = torch.ones_like(s)
            row_weight[n_t:] = POSITIONS_REST_WEIGHT if positions else REST_WEIGHT
            if bool(moving.any()):  # per demo and dimension: no tail where it ends in motion
                tail = torch.arange(len(s), device=s.device)[:, None] >= n_t
                row_weight = torch.where(tail & moving[..., None, :], 0.0, row_weight[:, None])
            if positions:
                want = torch.cat([y, goal[..., None, :].expand(*goal.shape[:-1], n_rest,
                                                               self.n_dims)], dim=-2)
                self.weights.copy_(self._fit_positions(want, goal, amp, scale, row_weight, n_t))
                self.history = None
                return self
        self._fit(method, self.basis(x) * gate[:, None], self.basis.unnormalised(x), gate, rhs,
                  scale, regularization, row_weight, y, yd[..., 0, :], n_iter, lr)
        return self

    def _imitate_ragged(self, y: torch.Tensor, n: torch.Tensor, tau: torch.Tensor, dt: float,
                        goal: torch.Tensor, rest: float) -> DMP:
        """``imitate`` of demos with their own durations (see :func:`_ragged`): y (B, K, D)
        padded with the goals past n (B,) samples, tau (B,). The same fit as one demo alone,
        row by row: the demo's samples, then ``round(rest (n - 1))`` tail rows ``y = g``
        (weight 0 where that demo ends in motion), then rows of weight 0 up to the longest."""
        with torch.no_grad():
            self._adopt_batch(tuple(y.shape[:-2]))
            y0 = y[..., 0, :]
            self._store_demo(y0, goal, tau, dt, n)
            span = y.amax(-2) - y.amin(-2)  # the padding repeats the goal, a demo sample
            moving = self._start_and_end(*end_rates(y, n, dt), span, tau[..., None])
            amp = goal - y0
            scale = self._amplitude_scale(amp, span)
            n_rest = torch.round(rest * (n - 1)).long()
            rows = int((n + n_rest).max())
            want = torch.cat([y, goal[..., None, :].expand(*goal.shape[:-1], rows - y.shape[-2],
                                                           self.n_dims)], dim=-2)
            k = torch.arange(rows, device=y.device)
            demo_rows, tail = k < n[..., None], k < (n + n_rest)[..., None]
            row_weight = torch.where(demo_rows, 1.0, torch.where(tail, POSITIONS_REST_WEIGHT,
                                                                 0.0)).to(y.dtype)[..., None]
            row_weight = torch.where(~demo_rows[..., None] & moving[..., None, :], 0.0,
                                     row_weight.expand(*row_weight.shape[:-1], self.n_dims))
            self.weights.copy_(self._fit_positions(want, goal, amp, scale, row_weight, n))
            self.history = None
        return self

    def _start_and_end(self, yd_first: torch.Tensor, yd_last: torch.Tensor, span: torch.Tensor,
                       tau) -> torch.Tensor:
        """Keep the demo's initial velocity where it started in motion (``tau |yd(0)|`` above
        1 % of its extent ``span``; reproduced from it) in ``demo_yd0``; return where it ends in
        motion (no resting tail there), (*batch, D)."""
        started = (tau * yd_first).abs() > 1e-2 * span
        self.demo_yd0.copy_(torch.where(started, yd_first, 0.0))
        return (tau * yd_last).abs() > 1e-2 * span

    def _amplitude_scale(self, amp: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
        """Choose the formulation per dimension (``"auto"``) and return the factor (*batch, D)
        in front of ``phi . w`` for the demo's ``amp = g - y0``: ``K`` (Hoffmann) or ``g - y0``
        (Ijspeert), regularised to ``+-1e-6`` of the extent ``span`` where it vanishes."""
        if self.formulation == "auto":
            self.hoffmann_dims.copy_(amp.abs() <= AUTO_RATIO * span)
        hof = self.hoffmann_dims
        eps = 1e-6 * span.clamp_min(1.0)
        if bool(((amp.abs() < eps) & ~hof).any()):
            warnings.warn("imitate: goal == start in some dimension; the 'ijspeert' "
                          "forcing term scales with (g - y0), so its amplitude was "
                          "regularised and that dimension is not reproduced (use "
                          "formulation='auto' or 'hoffmann' for such demos)",
                          RuntimeWarning, stacklevel=3)
        k = self.alpha_z * self.beta_z
        return torch.where(hof, k, torch.where(amp.abs() < eps,
                                               torch.where(amp < 0, -eps, eps), amp))

    def _fit_positions(self, want, goal, amp, scale, row_weight, n_demo) -> torch.Tensor:
        """Least squares on the rollout's positions (the default ``imitate`` method).

        The exact rollout from the demo's start, initial velocity and goal is linear in the
        weights: ``y(t) = g + Phi_ee(t) e0 + Phi_ez(t) z0 + b G_n(t) + c (G(t) . w)`` with the
        position responses ``G`` (T, N) of the gated kernels and ``G_n`` of the gate alone
        (:mod:`._response`), so the weights that minimise the squared reproduction error solve
        one linear least-squares problem (as ProDMP's do, Li et al. 2023). ``want``
        (*batch, T, D) holds the demo followed by its resting tail ``y = g``, sampled every
        ``dt``; ``row_weight`` (T,) or (*batch, T, D) weights the rows; the first ``n_demo`` (an
        int, or (*batch,)) rows are the demo's. With one ``tau`` per primitive the responses ``G``
        are per primitive, (*batch, T, N). The fit's own reproduction RMSE over the demo is left
        in ``self.fit_rmse`` (*batch,) and checked by :func:`_report_outliers`.
        """
        n_t, n = want.shape[-2], self.n_basis
        # the late kernels' responses are tiny: solve in float64 where the device has it
        work = (torch.float64 if want.device.type != "mps" and want.dtype != torch.float64
                else want.dtype)
        want, goal, amp, scale = (v.to(work) for v in (want, goal, amp, scale))
        tau = self.tau.to(work)
        phi, ge, _, _ = self._grid(tau, n_t, float(self.dt))
        k = self.alpha_z * self.beta_z
        e0 = (self.demo_y0.to(work) - goal)[..., None, :]
        z0 = (tau[..., None] * self.demo_yd0.to(work))[..., None, :]
        b = (-k * torch.where(self.hoffmann_dims, amp, 0.0))[..., None, :]
        free = phi[..., 0, 0, None] * e0 + phi[..., 0, 1, None] * z0 + ge[..., n:n + 1] * b
        design = ge[..., :n]
        gate = torch.ones(n_t, dtype=work, device=want.device)  # unused by "lstsq"
        w = self._solve(design, design, gate, want - goal[..., None, :] - free, scale,
                        "lstsq", None, row_weight.to(work))
        fit = goal[..., None, :] + free + design @ (w * scale[..., None]).transpose(-1, -2)
        demo_rows = torch.arange(n_t, device=want.device) < torch.as_tensor(n_demo)[..., None]
        sq = torch.where(demo_rows[..., None], (fit - want) ** 2, 0.0)
        self.fit_rmse = (sq.sum((-1, -2)) / (demo_rows.sum(-1) * self.n_dims)).sqrt().to(
            self.weights.dtype)
        _report_outliers(want, demo_rows, sq, self.fit_rmse, self.n_basis)
        return w.to(self.weights.dtype)

    def rollout(self, y0=None, yd0=None, goal=None, tau=None, n_steps: int | None = None,
                dt: float | None = None, coupling=None) -> Trajectory:
        """Integrate the primitive exactly (no time stepping; see :mod:`torchmi.dmp._response`).

        Args:
            y0: (..., D) start; default the demo's start ``demo_y0``.
            yd0: (..., D) initial velocity in units/s; default ``demo_yd0 * (demo tau / tau)``:
                the demo's initial velocity where it started in motion (``tau |yd(0)|`` above
                1 % of its extent along that dimension), 0 where it started at rest.
            goal: (..., D) goal; default the demo's goal ``demo_goal``.
            tau: duration in seconds, a number or (...,) tensor; default the demo's.
            n_steps: number of samples, ``t_k = k dt``; default ``round(max(tau) / dt) + 1``.
            dt: sampling step in seconds; default the demo's.
            coupling: optional coupling term ``C(t, y, yd) -> (..., D)``, an acceleration added
                to the transformation system (e.g. :class:`torchmi.ObstacleAvoidance`); the
                rollout is then integrated numerically (:func:`torchmi.dmp.coupling.integrate`).

        All of ``y0``, ``yd0``, ``goal``, ``tau`` broadcast against each other and against
        ``batch_shape``; the result is a :class:`Trajectory` with ``y``, ``yd``, ``ydd`` of shape
        ``(*broadcast, T, D)``, differentiable w.r.t. the weights, ``y0``, ``yd0``, ``goal`` and
        ``tau``.
        """
        if yd0 is None:
            scale = 1.0 if tau is None else self.tau / self._as_tau(tau)
            yd0 = self.demo_yd0 * torch.as_tensor(scale)[..., None]
        if coupling is not None:
            from .coupling import coupled_rollout
            return coupled_rollout(self, y0, yd0, goal, tau, n_steps, dt, coupling)
        return self._rollout(y0, yd0, goal, tau, n_steps, dt)


__all__ = ["DMP", "similarity"]
