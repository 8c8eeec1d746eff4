"""The servo loop of a two-link :class:`ArmDynamics` in one fused step, with its adjoint by hand.

:func:`~torchmi.robot.control.track` is the generic closed loop: every fine step calls the
servo and the body through their public methods (about 70 small tensor ops) and records each
op for autograd. For the two-link rigid body without a residual, whose parameters are held
fixed (an imagined episode, ``task.run``), this module runs the *same* semi-implicit Euler
recursion in closed form on batch-last ``(2, B)`` slabs, and differentiates it by an explicit
backward loop over time (the adjoint of each step), as one :class:`torch.autograd.Function`:
about 35 ops per step forward and 35 backward, none recorded. At a batch of 1,000 every op
costs its dispatch, not its arithmetic, so the count of ops is the cost.

One fine step (``h = dt / m``; absolute angles ``phi = S q``, ``psi = S q'``, ``S`` the
lower-triangular ones; ``D``, ``w`` of :class:`ArmDynamics`' docstring; the three angles
``a = (phi_1, phi_2, q_2)`` have their cosines and sines taken at once)::

    d    = clip(T_j - r, -v h, v h)                     set-point slew, r' = r + d
    G    = g w o cos(phi)                               absolute gravity terms, g(q) = S^T G
    tau  = clip(K_p (r' - q) + K_d (d / h - q') + S^T G, -tau_max, tau_max)
    u    = tau - b q' - f_c tanh(q' / v_c)
    beta = S^-T u - D_12 sin(q_2) (-psi_2^2, psi_1^2) - G
    phi'' = M^-1 beta,   M = [[D_11, k], [k, D_22]],  k = D_12 cos(q_2)   (2 x 2 adjugate)
    q'_new = q' + h S^-1 phi'',   q_new = q + h q'_new

Its adjoint (``X^a`` = d loss / d X), run backwards from the last sample that has a gradient
(nothing after it can change the loss): ``V = V' + h Q'`` for ``q'_new``,
``A = S^-T h V`` for ``phi''``, ``B = M^-1 A`` for ``beta``, ``k^a = -(B_1 phi''_2 +
B_2 phi''_1)`` (``M^a = -B phi''^T``), ``U = S^-1 B`` for ``u``, ``T^a = [|tau| <
tau_max] U``, and the angles' ``a^a = cos(a) o sin(a)^a - sin(a) o cos(a)^a`` collect
gravity, ``k`` and the centrifugal ``sin q_2`` (:func:`_backward_step`). Tested against
autograd through :func:`~torchmi.robot.control.track` (``tests/test_dynamics.py``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .. import _rowwise as rowwise
from .control import JointServo, check_reference, initial_state, sample_steps


@dataclass
class _Constants:
    """Per-rollout constants of the fused step, shaped to broadcast against ``(2, B)`` slabs
    (all tensors of the rollout's dtype: a Python number would be wrapped into a tensor by
    every op that uses it, which costs as much as the op). Matrices act on the joints (rows)."""

    kp: Tensor          # (2, 1) proportional gains K_p
    kd: Tensor          # (2, 1) derivative gains K_d
    kdh: Tensor         # (2, B) K_d / h
    lim: Tensor         # (2, 1) torque limits, and their negatives
    nlim: Tensor
    step: Tensor        # (2, B) slew limits v h, and their negatives
    nstep: Tensor
    b: Tensor           # (2, 1) viscous friction
    fc: Tensor          # (2, 1) Coulomb friction
    inv_vc: Tensor      # (1, 1) 1 / v_c
    fric: Tensor        # (2, 1) b + f_c / v_c and -f_c / v_c: d friction / d q' = fric +
    nfric: Tensor       #        nfric tanh^2
    d11d22: Tensor      # (1, 1) D_11 D_22
    dsw: Tensor         # (2, 1) (D_22, D_11): the adjugate's diagonal
    h: Tensor           # (1, B) fine step
    angles: Tensor      # (3, 2) q -> (phi_1, phi_2, q_2)
    angles_t: Tensor    # (2, 3) its transpose
    gravity: Tensor     # (2, 3) cos(a) -> g(q) = S^T G, and its transpose
    gravity_t: Tensor
    absolute: Tensor    # (2, 3) cos(a) -> G, and minus its transpose
    absolute_t: Tensor
    coupling: Tensor    # (1, 3) cos(a) -> k, and minus its transpose
    coupling_t: Tensor
    sin_t: Tensor       # (3, 1) minus the unit vector of q_2: sin(a)^a from -sin(q_2)^a
    st: Tensor          # (2, 2) S^T, S^-T, S^-1
    sit: Tensor
    si: Tensor
    s: Tensor           # (2, 2) S
    rot: Tensor         # (2, 2) D_12 [[0, -1], [1, 0]]: the centrifugal terms' pattern
    rot_a: Tensor       # (2, 2) -2 rot^T: its adjoint through psi^2
    ones: Tensor        # (1, 2): a sum over the joints as a product
    # the products (R, K) @ (K, B) whose rows add three terms or a scaled one (c x + y): BLAS
    # orders (and fuses) those sums by the batch size, so within rowwise.batch_invariant()
    # (chosen once per rollout, so that its adjoint uses the same) they sum in a fixed order.
    # The other products stay torch.mm: each row of theirs is one term c x or +-x +- y, one
    # rounding in any order, with or without a fused multiply-add
    mm: Callable = torch.mm
    addmm: Callable = torch.addmm


def constants(body, like: Tensor, dt) -> _Constants | None:
    """The fused step's parameters of ``body`` (an :class:`ArmDynamics`) in ``like``'s
    dtype/device, with a unit step size (:func:`track_two_link` sets it); None where the fused
    step does not apply: not two links, a residual, or (with autograd on) a parameter or ``dt``
    that needs a gradient, which the fused adjoint does not compute."""
    if body.n_joints != 2 or body.residual is not None:
        return None
    servo = body.servo
    d, w = body._coefficients(like)
    col = {"kp": servo.kp, "kd": servo.kd, "lim": servo.torque_limit, "b": body.viscous,
           "fc": body.coulomb, "step": servo.velocity_limit}
    col = {k: v.to(like)[:, None] for k, v in col.items()}
    if torch.is_grad_enabled() and any(t.requires_grad for t in (d, w, *col.values())) or (
            isinstance(dt, Tensor) and dt.requires_grad):
        return None

    def mat(rows) -> Tensor:
        return torch.tensor(rows, dtype=like.dtype, device=like.device)

    gw = body.gravity * w.to(like)
    zero = gw.new_zeros(())
    s, si = mat([[1.0, 0.0], [1.0, 1.0]]), mat([[1.0, 0.0], [-1.0, 1.0]])
    angles = mat([[1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    absolute = torch.stack((torch.stack((gw[0], zero, zero)), torch.stack((zero, gw[1], zero))))
    gravity = s.mT @ absolute
    coupling = torch.stack((zero, zero, d[0, 1]))[None]
    rot = d[0, 1] * mat([[0.0, -1.0], [1.0, 0.0]])
    inv_vc = like.new_full((1, 1), 1.0 / body.coulomb_velocity)
    return _Constants(kdh=col["kd"], nlim=-col["lim"], nstep=-col["step"], inv_vc=inv_vc,
                      fric=col["b"] + col["fc"] * inv_vc, nfric=-col["fc"] * inv_vc,
                      d11d22=(d[0, 0] * d[1, 1]).reshape(1, 1),
                      dsw=torch.stack((d[1, 1], d[0, 0]))[:, None], h=like.new_ones(1, 1),
                      angles=angles, angles_t=angles.mT, gravity=gravity,
                      gravity_t=gravity.mT.contiguous(), absolute=absolute,
                      absolute_t=-absolute.mT, coupling=coupling, coupling_t=-coupling.mT,
                      sin_t=mat([[0.0], [0.0], [-1.0]]), st=s.mT, sit=si.mT, si=si, s=s,
                      rot=rot, rot_a=-2.0 * rot.mT, ones=s[1:], **col)


def track_two_link(servo: JointServo, c: _Constants, q_ref: Tensor, dt, q0: Tensor | None = None,
                   qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """:func:`~torchmi.robot.control.track` of a two-link rigid body with fixed parameters
    ``c`` (:func:`constants`): the same recursion, fused, with the hand-derived adjoint.

    Differentiable w.r.t. ``q_ref`` (and the servo's ``delay``, through
    :meth:`JointServo.delayed`), ``q0`` and ``qd0``; ``dt`` and the constants are not.
    Shapes as in :func:`track`: ``q_ref (..., T, 2)`` -> ``q, qd (..., T, 2)``.
    """
    q_ref, dt, batch = check_reference(q_ref, dt, 2)
    dt = dt.expand(batch)
    m = servo.substeps(dt)
    target = servo.delayed(q_ref, dt, m)                                   # (..., S, 2)
    n_samples = q_ref.shape[-2]
    q = initial_state(q0, "q0", target[..., 0, :], q_ref)
    qd = initial_state(qd0, "qd0", torch.zeros_like(q), q_ref)
    h = (dt / m).reshape(1, -1)                                           # (1, B)
    c = replace(c, h=h, kdh=c.kdh / h, step=c.step * h, nstep=c.nstep * h)
    if rowwise.active():
        c = replace(c, mm=rowwise.mm_columns, addmm=_addmm_invariant)
    # batch-last, time-first: every step reads one contiguous (2, B) slab
    slabs = target.reshape(-1, target.shape[-2], 2).permute(1, 2, 0).contiguous()
    q, qd = q.reshape(-1, 2).mT, qd.reshape(-1, 2).mT
    record, index = sample_steps(m.reshape(-1), n_samples)                # (B, T)
    if torch.is_grad_enabled() and (slabs.requires_grad or q.requires_grad or qd.requires_grad):
        qs, qds = _Rollout.apply(slabs, q, qd, c, record)                  # (R, 2, B)
    else:
        qs, qds = _rollout(slabs, q, qd, c, record, None)
    index = index.mT[:, None, :].expand(-1, 2, -1)                        # (T, 2, B)
    shape = (*batch, n_samples, 2)
    return tuple(x.gather(0, index).permute(2, 0, 1).reshape(shape) for x in (qs, qds))


def _addmm_invariant(bias: Tensor, a: Tensor, b: Tensor, beta: float = 1) -> Tensor:
    """``torch.addmm(bias, a, b, beta=beta)`` (``beta`` +-1: exact) with the batch-invariant
    product :func:`torchmi._rowwise.mm_columns`."""
    return torch.add(rowwise.mm_columns(a, b), bias, alpha=beta)


class _Rollout(torch.autograd.Function):
    """``(target (S, 2, B), q0 (2, B), qd0 (2, B))`` -> ``q, qd (R, 2, B)`` at the ``R`` fine
    steps where ``record`` (:func:`~torchmi.robot.control.sample_steps`) is true."""

    @staticmethod
    def forward(ctx, target: Tensor, q: Tensor, qd: Tensor, c: _Constants, record: list[bool]):
        ctx.c, ctx.tape = c, []
        ctx.steps = [j for j, keep in enumerate(record) if keep]   # the recorded fine steps
        return _rollout(target, q, qd, c, record, ctx.tape)

    @staticmethod
    @once_differentiable  # the adjoint's own ops are not recorded: no second derivatives
    def backward(ctx, grad_q: Tensor, grad_qd: Tensor):
        c, steps, tape = ctx.c, ctx.steps, ctx.tape
        # the adjoint is zero after the last recorded state with a gradient (e.g. the catch):
        # start there
        live = ((grad_q != 0) | (grad_qd != 0)).flatten(1).any(1).nonzero()
        last = int(live.max()) if live.numel() else 0
        qa, va = grad_q[last].clone(), grad_qd[last].clone()
        ra = torch.zeros_like(qa)
        grad_target = [torch.zeros_like(qa)] * (len(tape) + 1)
        k = last - 1                                # the next recorded state back in time
        for j in range(steps[last] - 1, -1, -1):
            qa, va, ra, grad_target[j] = _backward_step(tape[j], qa, va, ra, c)
            if k >= 0 and steps[k] == j:
                qa += grad_q[k]
                va += grad_qd[k]
                k -= 1
        grad_target[0] = grad_target[0] + ra        # r_0 = T_0
        return torch.stack(grad_target), qa, va, None, None


def _rollout(target: Tensor, q: Tensor, qd: Tensor, c: _Constants, record: list[bool],
             tape: list | None) -> tuple[Tensor, Tensor]:
    """The fused recursion: ``q, qd (R, 2, B)`` at the fine steps ``record`` marks; fills
    ``tape``."""
    r = target[0]
    qs, qds = [q], [qd]
    for j in range(target.shape[0] - 1):  # time integration: sequential by nature
        q, qd, r = _step(target[j], q, qd, r, c, tape)
        if record[j + 1]:
            qs.append(q)
            qds.append(qd)
    return torch.stack(qs), torch.stack(qds)


def _step(target: Tensor, q: Tensor, qd: Tensor, r: Tensor, c: _Constants, tape: list | None):
    """One fine step (module docstring) on ``(2, B)`` slabs; appends what the adjoint needs."""
    e = target - r
    d = torch.minimum(e, c.step)
    torch.maximum(d, c.nstep, out=d)
    r = r + d
    a = torch.mm(c.angles, q)
    cos_a, sin_a = a.cos(), a.sin()                              # (3, B)
    sin2 = sin_a[2:]
    tau = c.addmm(torch.addcmul(c.kdh * d, c.kp, r - q).addcmul_(c.kd, qd, value=-1),
                  c.gravity, cos_a)                              # + g(q)
    tau_c = torch.minimum(tau, c.lim)
    torch.maximum(tau_c, c.nlim, out=tau_c)
    th = torch.tanh(qd * c.inv_vc)
    u = torch.addcmul(tau_c, c.b, qd, value=-1).addcmul_(c.fc, th, value=-1)
    psi = torch.mm(c.s, qd)
    cent = torch.mm(c.rot, psi * psi)                            # D_12 (-psi_2^2, psi_1^2)
    beta = c.addmm(torch.mm(c.absolute, cos_a), c.sit, u, beta=-1).addcmul_(cent, sin2,
                                                                         value=-1)
    k = torch.mm(c.coupling, cos_a)                              # (1, B)
    inv = torch.addcmul(c.d11d22, k, k, value=-1).reciprocal_()
    phidd = torch.addcmul(c.dsw * beta, beta.flip(0), k, value=-1).mul_(inv)
    qd = torch.addcmul(qd, torch.mm(c.si, phidd), c.h)
    q_new = torch.addcmul(q, qd, c.h)
    if tape is not None:  # the clips' derivatives as 0/1 floats (a bool mask would be promoted
        #                   at every use)
        tape.append((torch.eq(d, e, out=torch.empty_like(d)),
                     torch.eq(tau_c, tau, out=torch.empty_like(tau)),
                     cos_a, sin_a, sin2, psi, cent, th, k, inv, phidd))
    return q_new, qd, r


def _backward_step(saved, qa: Tensor, va: Tensor, ra: Tensor, c: _Constants):
    """Adjoint of :func:`_step`: from the adjoints ``qa, va, ra`` of the step's new
    ``q, q', r`` to those of its old ones, and of its target sample."""
    slew, free, cos_a, sin_a, sin2, psi, cent, th, k, inv, phidd = saved
    vt = torch.addcmul(va, qa, c.h)                        # q_new = q + h q'_new
    a = torch.mm(c.sit, vt * c.h)                          # q'_new = q' + h S^-1 phi''
    beta_a = torch.addcmul(c.dsw * a, a.flip(0), k, value=-1).mul_(inv)   # M^-1 (symmetric)
    k_na = torch.mm(c.ones, beta_a * phidd.flip(0))        # -k^a      (M^a = -B phi''^T)
    sin2_na = torch.mm(c.ones, beta_a * cent)              # -sin(q_2)^a
    psi_a = torch.mm(c.rot_a, beta_a * sin2).mul_(psi)     # through psi^2
    u_a = torch.mm(c.si, beta_a)                           # beta = S^-T u - ...
    tau_a = u_a * free
    cos_a_a = c.addmm(c.addmm(c.mm(c.gravity_t, tau_a), c.absolute_t, beta_a),
                      c.coupling_t, k_na)                  # g(q) in tau, -G in beta, k
    angle_a = (cos_a * torch.mm(c.sin_t, sin2_na)).addcmul_(sin_a, cos_a_a, value=-1)
    qa = c.addmm(torch.addcmul(qa, c.kp, tau_a, value=-1), c.angles_t, angle_a)
    va = torch.addcmul(vt, c.kd, tau_a, value=-1).addcmul_(
        torch.addcmul(c.fric, c.nfric, th * th), u_a, value=-1)       # friction
    va = c.addmm(va, c.st, psi_a)
    r_a = torch.addcmul(ra, c.kp, tau_a)                   # adjoint of r' = r + d
    target_a = torch.addcmul(r_a, c.kdh, tau_a).mul_(slew)
    return qa, va, r_a - target_a, target_a
