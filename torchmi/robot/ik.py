"""Batched inverse kinematics of a serial arm: damped least squares with a null-space posture.

One iteration for all targets at once (Nakamura 1991; Chiaverini 1997; Buss 2004):

    dq = J^T (J J^T + lambda^2 I)^-1 e  +  (I - J^+ J) k (q_rest - q),      q <- clip(q + dq)

``e`` stacks the flange position error ``p - x(q)`` (3 rows) and, when an approach axis ``a`` is
given, the rotation that turns the flange z axis onto ``a`` expressed on the flange's x and y axes
(2 rows, so ``J`` keeps full row rank). The first term is the damped (Levenberg-Marquardt) task
step, stable through singularities; the second moves the redundant joints towards the posture
``q_rest`` without disturbing the task. Its projector uses the exact pseudo-inverse, so a fixed
point satisfies ``e = 0`` *and* ``(I - J^+ J)(q_rest - q) = 0``: the solution closest to the
posture (the KKT point of ``min |q - q_rest|^2 s.t. x(q) = p``), independent of the damping.
``clip`` keeps every iterate inside the joint limits.

The iterations are plain tensor ops, so the solution is differentiable w.r.t. ``p``, ``axis`` and
the posture by backpropagation through them (gradients of the computed iterate, exact; for a
converged solve they approach the implicit-function derivative).
"""

from __future__ import annotations

import torch

from .._validation import as_tensor, check_int, check_last_dim, check_positive
from ..errors import ShapeError, UnreachableError
from ._checks import finite
from .rnea import (
    Elimination,
    FrameBuffers,
    Frames,
    _cross,
    _cross_into,
    _cross_views,
    _mm,
    _sum_of_products,
    chain_frames,
)


def _axis_error(rot: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """Rotation vector that turns the flange z axis onto ``a``, on the flange x/y axes, batch-last:
    ``rot (3, 3, B)`` (columns: the flange axes), ``a (3, B)`` -> ``(2, B)``.

    ``r = angle * (z x a) / |z x a|`` with ``angle = atan2(|z x a|, z . a)``; ``r`` is
    perpendicular to ``z``, so its x/y components carry all of it.
    """
    z = rot[:, 2]
    s = _cross(z, a)
    sn = (s * s).sum(0).sqrt()
    angle = torch.atan2(sn, (z * a).sum(0))
    tiny = torch.finfo(a.dtype).eps
    scale = torch.where(sn > tiny, angle / sn.clamp_min(tiny), torch.ones_like(sn))
    return (rot[:, :2] * (s * scale)[:, None]).sum(0)


def _flange(arm, q: torch.Tensor) -> tuple[Frames, torch.Tensor]:
    """Frames of ``q (n, B)`` and the flange orientation ``(3, 3, B)``."""
    chain = arm.chain_constants(q)
    frames = chain_frames(q, chain)
    return frames, _mm(frames.rot[:, :, -1], chain.end_rot)


def _uniform_start(low: torch.Tensor, high: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Uniform joint angles in the limits (in ``[-pi, pi]`` where a joint has none)."""
    lo = torch.where(torch.isfinite(low), low, -torch.pi)
    hi = torch.where(torch.isfinite(high), high, torch.pi)
    return lo + (hi - lo) * u


def _solve(arm, target, a, rest, q, low, high, gain, lam, step, n_iter, tracked, start=None):
    """:func:`dls_ik`'s iterations, batch-last: ``target, a (3, B)``, ``rest, q (n, B)``,
    ``low, high (n, 1)`` -> ``q (n, B)``, error ``(B,)`` and ``start``, what a later solve from
    that ``q`` takes to skip its first kinematics (a path solved sample after sample,
    :meth:`SerialArm.follow`, starts each sample where the last one ended).

    A solve that gradients track runs :func:`_solve_tracked` (plain tensor ops, batched LU); any
    other runs the same iterations in preallocated buffers (:class:`_Iterations`), ~2.5x faster
    at a batch of 1,000 and equal to rounding."""
    if tracked:
        known = start[1] if start is not None and isinstance(start[1], tuple) and \
            torch.equal(start[0], q) else None
        return _solve_tracked(arm, target, a, rest, q, low, high, gain, lam, step, n_iter, known)
    m = 3 if a is None else 5
    work = start[1] if start is not None and isinstance(start[1], _Iterations) else None
    if work is None or not work.fits(m, q):
        work, known = _Iterations(arm, m, q), False
    else:
        known = torch.equal(start[0], q)
    q, error = work.solve(target, a, rest, q, low, high, gain, lam, step, n_iter, known)
    return q, error, (q, work)


def _solve_tracked(arm, target, a, rest, q, low, high, gain, lam, step, n_iter, known=None):
    """The iterations as plain tensor ops (differentiable): :func:`_solve` with ``known`` the
    kinematics of ``q`` if the caller has them. The kinematics are the closed form of
    :mod:`torchmi.robot.rnea` (the URDF's numbers, the flange Jacobian ``[z_i x (p - o_i);
    z_i]``), a few fused ops per iteration for the whole batch; both damped solves go to one
    batched LU."""
    like = {"dtype": q.dtype, "device": q.device}
    m = 3 if a is None else 5
    eye_m = torch.eye(m, **like)
    damp = torch.stack((lam * lam * eye_m, _pinv_damping(q.dtype) * eye_m))[:, None]
    for _ in range(n_iter):
        frames, rot = _flange(arm, q) if known is None else known
        known = None
        err = target - frames.flange
        jt = _cross(frames.z, frames.flange[:, None] - frames.o)             # (3, n, B)
        if a is not None:
            err = torch.cat((err, _axis_error(rot, a)))
            jt = torch.cat((jt, (rot[:, :2, None] * frames.z[:, None]).sum(0)))
        rq = rest - q
        jjt = (jt[:, None] * jt[None]).sum(2).permute(2, 0, 1)              # (B, m, m)
        rhs = torch.stack((err.t(), (jt * rq).sum(1).t()))                  # (2, B, m)
        x = torch.linalg.solve(jjt + damp, rhs).permute(0, 2, 1)            # (2, m, B)
        jtx = (x[:, :, None] * jt).sum(1)                                   # (2, n, B)
        dq = jtx[0] + gain * (rq - jtx[1])   # task step + posture step in J's null space
        big = dq.abs().amax(0)
        dq = dq * (step / big.clamp_min(step))
        q = torch.minimum(torch.maximum(q + dq, low), high)
    frames, rot = _flange(arm, q)
    with torch.no_grad():
        error = ((target - frames.flange) ** 2).sum(0).sqrt()
        if a is not None:
            error = torch.maximum(error, (_axis_error(rot, a) ** 2).sum(0).sqrt())
    return q, error, (q, (frames, rot))


def _pinv_damping(dtype: torch.dtype) -> float:
    """The ``epsilon`` of the null-space projector's ``J^T (J J^T + epsilon I)^-1 J``: the exact
    pseudo-inverse's, kept off a singular ``J J^T`` by a few hundred ulps."""
    return 1e3 * torch.finfo(dtype).eps


def _converged(dtype: torch.dtype) -> float:
    """Largest joint step (rad) at which an untracked solve stops: task and posture steps ~ 0."""
    return max(1e-8, 1e2 * torch.finfo(dtype).eps)


class _Iterations:
    """:func:`_solve_tracked`'s iterations for one batch, in preallocated buffers (no autograd).

    At a batch of ~1,000 an op of the plain iteration costs mostly its dispatch, the allocation
    of its result and the views it slices, and the batched LU of the 2B small systems costs
    ~0.4 us per system in LAPACK's per-matrix calls. Here every buffer and view is made once
    (the kinematics in :class:`~torchmi.robot.rnea.FrameBuffers`) and an iteration is ~90
    in-place ops; the two damped systems ``(J J^T + c I) x = r`` (symmetric positive definite)
    are solved together by Gaussian elimination over the batch axis
    (:class:`~torchmi.robot.rnea.Elimination`). The same equations as :func:`_solve_tracked`,
    reordered where that saves ops: ``dq = J^T (x_0 - k x_1) + k (q_rest - q)`` and the axis
    error from the flange axes' dot products with ``a`` (:meth:`_errors`); the results agree to
    rounding.
    """

    def __init__(self, arm, m: int, q: torch.Tensor) -> None:
        n, batch = q.shape
        like = {"dtype": q.dtype, "device": q.device}
        chain = arm.chain_constants(q)
        self.m, self.shape, self.like = m, (n, batch), like
        self.kinematics = FrameBuffers(chain, batch)
        f = self.kinematics.frames

        def empty(*shape):
            return torch.empty(*shape, batch, **like)

        self.q, self.rq, self.dq, self.abs = empty(n), empty(n), empty(n), empty(n)
        self.big, self.sn, self.angle, self.low_sn = empty(), empty(), empty(), empty()
        self.rot = empty(3, 3)                                # the flange axes (columns)
        self.axes, self.a = empty(3), empty(3)                # x.a, y.a, z.a; the axis a
        self.lever, self.jac = empty(3, n), empty(m, n)
        self.prod, self.w = empty(m, n), empty(m)
        self.system = empty(m, m + 1, 2)                      # [J J^T + c_s I | r_s], s = 0, 1
        self.eye = torch.eye(m, **like)[..., None]
        self.tiny = torch.finfo(q.dtype).eps
        self.done = _converged(q.dtype)
        wn, end = f.rot[:, :, -1], chain.end_rot
        self._flange_rot = [(wn[:, c, None], end[None, c]) for c in range(3)]
        z, lever, jac, rot = f.z, self.lever, self.jac, self.rot
        self._cross = _cross_views(jac[:3], z, lever)          # J_v = z x (p - o_i)
        # angular rows x.z_i, y.z_i: sum_c rot[c, :2] z_i[c]
        self._angular = [(rot[c, :2, None], z[c, None]) for c in range(3)]
        sys_ = self.system
        # the last column holds the right-hand sides (task error, J (q_rest - q)) and, after
        # the elimination, the solutions x_0, x_1
        self.err, self.rhs1 = sys_[:, m, 0], sys_[:, m, 1]
        self.x0, self.x1 = sys_[:, m, 0], sys_[:, m, 1]
        self.jjt = sys_[:, :m, 0]
        # J J^T = sum_i J[:, i] J[:, i]^T into the first system's matrix
        self._jjt = [(jac[:, None, i], jac[None, :, i]) for i in range(n)]
        self._axes = [(rot[c], self.a[c, None]) for c in range(3)]
        err, axes = self.err, self.axes
        self._err_views = (err[:3], *((err[3], err[4]) if m == 5 else (None, None)), err[3:],
                           axes[0], axes[1], axes[2])
        self._dq = [(jac[r], self.w[r]) for r in range(m)]
        self._elimination = Elimination(sys_.view(m, m + 1, 2 * batch))

    def fits(self, m: int, q: torch.Tensor) -> bool:
        return (self.m == m and tuple(q.shape) == self.shape and q.dtype == self.like["dtype"]
                and q.device == self.like["device"])

    def _kinematics(self) -> None:
        """Frames of :attr:`q`, the flange axes and the lever ``p - o_i``."""
        f = self.kinematics(self.q)
        _sum_of_products(self.rot, self._flange_rot)
        torch.sub(f.flange[:, None], f.o, out=self.lever)

    def _errors(self, target: torch.Tensor, a: torch.Tensor | None) -> None:
        """Task error into the first system's right-hand side: ``p - x(q)`` and, with an axis,
        :func:`_axis_error` as ``(angle / |z x a|) (-y.a, x.a)`` (``x.(z x a) = -y.a``,
        ``y.(z x a) = x.a`` for the right-handed flange axes ``x, y, z``; ``|z x a|`` is
        ``hypot(x.a, y.a)``)."""
        pos, ex, ey, _, xa, ya, za = self._err_views
        torch.sub(target, self.kinematics.frames.flange, out=pos)
        if a is None:
            return
        sn, angle = self.sn, self.angle
        _sum_of_products(self.axes, self._axes)
        torch.hypot(xa, ya, out=sn)
        torch.atan2(sn, za, out=angle)
        torch.clamp_min(sn, self.tiny, out=self.low_sn)
        angle.div_(self.low_sn).masked_fill_(sn <= self.tiny, 1.0)
        torch.mul(ya, angle, out=ex).neg_()
        torch.mul(xa, angle, out=ey)

    def _jacobian(self) -> None:
        _cross_into(self._cross)
        if self.m == 5:
            _sum_of_products(self.jac[3:], self._angular)

    def solve(self, target, a, rest, q, low, high, gain, lam, step, n_iter, known):
        """:func:`_solve_tracked` from ``q (n, B)``; ``known``: the buffers hold ``q``'s
        kinematics already. Returns a copy of the final ``q`` and its error ``(B,)``."""
        m, jac, sys_ = self.m, self.jac, self.system
        if not known:
            self.q.copy_(q)
            self._kinematics()
        if a is not None:
            self.a.copy_(a)
        damp0, damp1 = self.eye * (lam * lam), self.eye * _pinv_damping(q.dtype)
        for _ in range(n_iter):
            self._errors(target, a)
            self._jacobian()
            torch.sub(rest, self.q, out=self.rq)
            _sum_of_products(self.jjt, self._jjt)
            torch.add(self.jjt, damp1, out=sys_[:, :m, 1])      # J J^T + eps I
            self.jjt.add_(damp0)                                # J J^T + lambda^2 I
            torch.mul(jac, self.rq, out=self.prod)
            torch.sum(self.prod, 1, out=self.rhs1)
            self._elimination.solve()                  # both systems at once
            # dq = J^T x_0 + k (rq - J^T x_1) = J^T (x_0 - k x_1) + k rq
            torch.add(self.x0, self.x1, alpha=-gain, out=self.w)
            dq = torch.mul(self.rq, gain, out=self.dq)
            for jr, wr in self._dq:
                dq.addcmul_(jr, wr)
            torch.amax(torch.abs(dq, out=self.abs), 0, out=self.big)
            stop = bool(self.big.amax() < self.done)
            dq.mul_(self.big.clamp_min_(step).reciprocal_().mul_(step))
            self.q.add_(dq).clamp_(low, high)
            self._kinematics()
            if stop:
                break                                   # converged: task and posture steps ~ 0
        self._errors(target, a)
        pos, _, _, ang = self._err_views[:4]
        error = (pos ** 2).sum(0).sqrt()
        if a is not None:
            error = torch.maximum(error, (ang ** 2).sum(0).sqrt())
        return self.q.clone(), error


def dls_ik(arm, p: torch.Tensor, axis: torch.Tensor | None = None, q0: torch.Tensor | None = None,
           posture: torch.Tensor | None = None, posture_gain: float = 0.1,
           damping: float = 0.01, n_iter: int = 200, max_step: float = 0.5,
           tol: float = 1e-4, restarts: int = 0, generator: torch.Generator | None = None,
           return_error: bool = False):
    """Batched damped-least-squares IK of a :class:`~torchmi.SerialArm` (module docstring).

    Args:
        arm: the serial arm (``arm.chain``, ``arm.joint_limits``, ``arm.home``).
        p: ``(..., 3)`` flange target positions (world, metres).
        axis: ``None`` or ``(..., 3)`` directions for the flange z axis (normalised here),
            broadcast against ``p``.
        q0: ``(..., n)`` or ``(n,)`` initial joint angles (default: the posture).
        posture: ``(..., n)`` or ``(n,)`` rest posture ``q_rest`` of the null-space term
            (default ``arm.home``).
        posture_gain: ``k`` in ``[0, 1]``: fraction of the posture error removed per iteration.
        damping: ``lambda`` > 0 of the damped task step.
        n_iter: iterations (at most; a solve that no gradient tracks stops once converged).
        max_step: largest joint change per iteration (radians); bigger steps are scaled down.
        tol: largest accepted position error (m) (axis error: radians) of the result.
        restarts: rounds of re-solving the targets still missed from uniform random joint
            angles (drawn with ``generator``); each keeps the better of old and new solution.
        generator: random source of the restarts.
        return_error: return ``(q, error)`` with the per-target error ``(...,)`` (max of position
            and axis error) instead of raising :class:`~torchmi.errors.UnreachableError`.

    Returns:
        ``q (..., n)`` within ``arm.joint_limits``.
    """
    q, error, _ = _dls_ik(arm, p, axis, q0, posture, posture_gain, damping, n_iter, max_step,
                          tol, restarts, generator)
    if return_error:
        return q, error
    bad = error > tol
    if bool(bad.any()):
        raise UnreachableError(
            f"p: {int(bad.sum())} of {bad.numel()} target(s) not reached within tol={tol} "
            f"(largest error {float(error.max()):.3g}); out of the workspace or the joint "
            f"limits (return_error=True returns the errors instead)")
    return q


def _dls_ik(arm, p, axis=None, q0=None, posture=None, posture_gain=0.1, damping=0.01, n_iter=200,
            max_step=0.5, tol=1e-4, restarts=0, generator=None, start=None):
    """:func:`dls_ik` returning ``(q, error, start)``: ``start`` (or None after restarts) is
    what :func:`_solve` takes to begin a solve from the returned ``q`` without recomputing its
    kinematics."""
    n = arm.n_joints
    p = as_tensor(p, "p")
    check_last_dim(p, "p", 3, "flange position (x, y, z)")
    finite(p, "p")
    gain = check_positive(posture_gain, "posture_gain", allow_zero=True)
    if gain > 1:
        raise ValueError(f"posture_gain: expected a number in [0, 1], got {posture_gain!r}")
    lam = check_positive(damping, "damping")
    step = check_positive(max_step, "max_step")
    tol = check_positive(tol, "tol")
    check_int(n_iter, "n_iter")
    check_int(restarts, "restarts", minimum=0)
    like = {"dtype": p.dtype, "device": p.device}
    batch = p.shape[:-1]
    parts = [p]
    if axis is not None:
        axis = as_tensor(axis, "axis", **like)
        check_last_dim(axis, "axis", 3, "flange z-axis direction")
        finite(axis, "axis")
        norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
        if bool((norm == 0).any()):
            raise ValueError("axis: expected non-zero direction vectors")
        axis = axis / norm
        parts.append(axis)
    rest = arm.home.to(**like) if posture is None else as_tensor(posture, "posture", **like)
    check_last_dim(rest, "posture", n, "one angle per joint")
    finite(rest, "posture")
    parts.append(rest)
    if q0 is not None:
        q0 = as_tensor(q0, "q0", **like)
        check_last_dim(q0, "q0", n, "one angle per joint")
        finite(q0, "q0")
        parts.append(q0)
    try:
        batch = torch.broadcast_shapes(*(t.shape[:-1] for t in parts))
    except RuntimeError as exc:
        raise ShapeError(f"p/axis/posture/q0: batch shapes {[tuple(t.shape) for t in parts]} "
                         f"do not broadcast") from exc

    def flat(t: torch.Tensor) -> torch.Tensor:
        return t.expand(*batch, t.shape[-1]).reshape(-1, t.shape[-1])

    target, rest_f = flat(p), flat(rest)
    a = flat(axis) if axis is not None else None
    q = flat(q0) if q0 is not None else rest_f
    lim = arm.joint_limits.to(**like)
    low, high = lim[:, 0], lim[:, 1]
    q = torch.minimum(torch.maximum(q, low), high)
    if q.shape[0] == 0:                           # no targets: nothing to solve
        return q.reshape(*batch, n), q.new_zeros(batch), None
    tracked = torch.is_grad_enabled() and any(
        t is not None and t.requires_grad for t in (p, axis, rest, q0))

    def solve(target, a, rest, q, start=None):   # batch-first in and out
        def last(x):                              # batch-last, contiguous (fast slabs)
            return None if x is None else x.t().contiguous()

        q, error, start = _solve(arm, last(target), last(a), last(rest), last(q), low[:, None],
                                 high[:, None], gain, lam, step, n_iter, tracked, start)
        return q.t(), error, start

    q, error, start = solve(target, a, rest_f, q, start)
    for _ in range(restarts):
        bad = (error > tol).nonzero()[:, 0]
        if bad.numel() == 0:
            break
        u = torch.rand(bad.numel(), n, generator=generator, dtype=p.dtype, device=p.device)
        q_b, e_b, _ = solve(target[bad], None if a is None else a[bad], rest_f[bad],
                            _uniform_start(low, high, u))
        start = None                              # q changed where a restart did better
        better = e_b < error[bad]
        q = q.index_put((bad,), torch.where(better[:, None], q_b, q[bad]))
        error = error.index_put((bad,), torch.where(better, e_b, error[bad]))
    return q.reshape(*batch, n), error.reshape(batch), start
