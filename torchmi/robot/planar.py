"""Planar serial arm in the vertical x-z plane: closed-form kinematics and inverse kinematics.

The arm's 2-D coordinates are (world x, world z) (DESIGN.md, Conventions); joint angles are
measured counter-clockwise in that plane, i.e. a rotation about the world -y axis.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import nn

from .. import _rowwise as rowwise
from .._validation import as_tensor, check_finite, check_int, check_last_dim, check_positive
from ..errors import ShapeError, UnreachableError
from ._checks import finite

if TYPE_CHECKING:
    import pytorch_kinematics as pk

_ELBOWS = ("down", "up")


def _check_elbow(elbow: str) -> None:
    if elbow not in _ELBOWS:
        raise ValueError(f"elbow: expected 'down' or 'up', got {elbow!r}")


def _wrap_into(q: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
    """The angle equivalent to ``q`` (mod 2*pi) in ``[low, low + 2*pi)``."""
    return low + torch.remainder(q - low, 2 * math.pi)


def planar_urdf(link_lengths: Sequence[float], joint_limits: Sequence[Sequence[float]] | None,
                base: Sequence[float]) -> str:
    """URDF text of a planar arm: revolute joints about world -y, links along the local x axis.

    Frames: ``base`` (world), ``link_1`` .. ``link_n`` (one per joint) and ``end_effector``.
    """
    n = len(link_lengths)
    parts = ['<robot name="planar_arm">', '  <link name="base"/>']
    parts += [f'  <link name="link_{i + 1}"/>' for i in range(n)]
    parts.append('  <link name="end_effector"/>')
    for i in range(n):
        parent = "base" if i == 0 else f"link_{i}"
        xyz = f"{base[0]!r} 0 {base[1]!r}" if i == 0 else f"{link_lengths[i - 1]!r} 0 0"
        kind = "continuous" if joint_limits is None else "revolute"
        limit = ("" if joint_limits is None else
                 f'<limit lower="{joint_limits[i][0]!r}" upper="{joint_limits[i][1]!r}" '
                 'effort="1" velocity="1"/>')
        parts.append(f'  <joint name="joint_{i + 1}" type="{kind}"><parent link="{parent}"/>'
                     f'<child link="link_{i + 1}"/><origin xyz="{xyz}" rpy="0 0 0"/>'
                     f'<axis xyz="0 -1 0"/>{limit}</joint>')
    parts.append(f'  <joint name="tip" type="fixed"><parent link="link_{n}"/>'
                 f'<child link="end_effector"/><origin xyz="{link_lengths[-1]!r} 0 0" '
                 'rpy="0 0 0"/></joint>')
    parts.append("</robot>")
    return "\n".join(parts)


def _features(q: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Rows ``cos phi_i``, ``sin phi_i`` and ones: ``(N, n)`` -> ``(2n + 1, N)``.

    ``phi = tri @ q^T`` with the lower-triangular ones ``tri`` (``phi_i = q_1 + ... + q_i``).
    Component-major rows keep every elementwise op contiguous; the GEMMs absorb the transposes.
    """
    phi = torch.mm(tri, q.t())
    return torch.cat((torch.cos(phi), torch.sin(phi), torch.ones_like(phi[:1])))


class _PlanarFK(torch.autograd.Function):
    """End effector ``features^T @ weights`` (eqs. 5.9-5.10) with a hand-written backward.

    ``weights`` ``(2n + 1, 2)`` stacks ``[l, 0]`` (cos rows), ``[0, l]`` (sin rows) and the base,
    so FK is one GEMM and the gradient w.r.t. lengths and base is the weight gradient
    ``features @ g``. The backward is built from differentiable ops on the saved inputs (the
    features are recomputed from ``q`` when a graph is being built), so double backward works.
    """

    @staticmethod
    def forward(ctx, q: torch.Tensor, tri: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
        features = _features(q, tri)
        ctx.save_for_backward(q, tri, weights, features)
        return torch.mm(features.t(), weights)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> tuple[torch.Tensor | None, None, torch.Tensor | None]:
        q, tri, weights, features = ctx.saved_tensors
        if torch.is_grad_enabled():
            features = _features(q, tri)
        n = q.shape[-1]
        grad_q = grad_weights = None
        if ctx.needs_input_grad[0]:
            # d/dphi_i of l_i (cos, sin) is l_i (-sin, cos); phi = tri @ q^T
            grad_cs = torch.mm(weights[:2 * n], grad.t())
            grad_phi = features[:n] * grad_cs[n:] - features[n:2 * n] * grad_cs[:n]
            grad_q = torch.mm(grad_phi.t(), tri)
        if ctx.needs_input_grad[2]:
            grad_weights = torch.mm(features, grad)
        return grad_q, None, grad_weights


class PlanarArm(nn.Module):
    """Planar arm with ``n`` revolute joints and closed-form kinematics (seed eqs. 5.9-5.15).

    Args:
        link_lengths: ``(n,)`` positive link lengths in metres, ``n >= 1``.
        joint_limits: ``None`` (unlimited) or ``(n, 2)`` pairs ``(lower, upper)`` in radians with
            ``upper - lower < 2*pi`` per joint (wider means unlimited).
        base: ``(2,)`` base position in the arm plane (world x, world z).
        learn_lengths: register the link lengths as an ``nn.Parameter`` so that FK is
            differentiable w.r.t. them (body-model calibration); otherwise they are a buffer.

    Joint angles are relative: ``phi_i = q_1 + ... + q_i`` is link ``i``'s absolute angle.
    Computations follow the dtype/device of ``q``.
    """

    def __init__(self, link_lengths: Sequence[float] | torch.Tensor = (1.0, 0.8),
                 joint_limits: Sequence[Sequence[float]] | torch.Tensor | None = None,
                 base: Sequence[float] | torch.Tensor = (0.0, 0.0),
                 learn_lengths: bool = False) -> None:
        super().__init__()
        lengths = as_tensor(link_lengths, "link_lengths").detach().clone()
        if lengths.ndim != 1 or lengths.numel() == 0:
            raise ShapeError(f"link_lengths: expected a non-empty 1-D sequence, "
                             f"got shape {tuple(lengths.shape)}")
        check_finite(lengths, "link_lengths")
        if bool((lengths <= 0).any()):
            raise ValueError(f"link_lengths: expected lengths > 0, got {lengths.tolist()}")
        n = lengths.numel()
        base_t = as_tensor(base, "base", dtype=lengths.dtype).detach().clone()
        if base_t.shape != (2,):
            raise ShapeError(f"base: expected shape (2,) (world x, world z), "
                             f"got {tuple(base_t.shape)}")
        check_finite(base_t, "base")
        if joint_limits is not None:
            lim = as_tensor(joint_limits, "joint_limits", dtype=lengths.dtype).detach().clone()
            if lim.shape != (n, 2):
                raise ShapeError(f"joint_limits: expected shape ({n}, 2) (lower, upper per "
                                 f"joint), got {tuple(lim.shape)}")
            check_finite(lim, "joint_limits")
            if bool((lim[:, 1] < lim[:, 0]).any()):
                raise ValueError(f"joint_limits: expected lower <= upper, got {lim.tolist()}")
        else:
            lim = None
        self.learn_lengths = bool(learn_lengths)
        if self.learn_lengths:
            self.link_lengths = nn.Parameter(lengths)
        else:
            self.register_buffer("link_lengths", lengths)
        self.register_buffer("base", base_t)
        self.register_buffer("joint_limits", lim)
        self._chain_cache: tuple[tuple, pk.SerialChain] | None = None

    @property
    def n_joints(self) -> int:
        return self.link_lengths.numel()

    @property
    def reach(self) -> tuple[float, float]:
        """``(r_min, r_max)``: the reachable annulus around the base without joint limits."""
        lengths = self.link_lengths.detach()
        total = float(lengths.sum())
        return max(0.0, 2 * float(lengths.max()) - total), total

    def config(self) -> dict:
        """JSON-serialisable constructor kwargs (the link lengths as currently held)."""
        lim = self.joint_limits
        return {"link_lengths": self.link_lengths.detach().tolist(),
                "joint_limits": None if lim is None else lim.tolist(),
                "base": self.base.tolist(), "learn_lengths": self.learn_lengths}

    # ----------------------------------------------------------------------------- kinematics
    def _joints(self, q: torch.Tensor, name: str = "q") -> torch.Tensor:
        q = as_tensor(q, name)
        check_last_dim(q, name, self.n_joints, "one angle per joint")
        return finite(q, name)

    def _params(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.link_lengths.to(dtype=like.dtype, device=like.device),
                self.base.to(dtype=like.dtype, device=like.device))

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Base, every joint and the end effector: ``(..., n)`` -> ``(..., n + 1, 2)``.

        ``p_k = base + sum_{i<=k} l_i (cos phi_i, sin phi_i)``, the n-link form of eqs. 5.9-5.10.
        """
        q = self._joints(q)
        lengths, base = self._params(q)
        phi = torch.cumsum(q, dim=-1)
        steps = lengths[..., None] * torch.stack((torch.cos(phi), torch.sin(phi)), dim=-1)
        zero = torch.zeros_like(steps[..., :1, :])
        return base + torch.cumsum(torch.cat((zero, steps), dim=-2), dim=-2)

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """End-effector position (seed eqs. 5.9-5.10): ``(..., n)`` -> ``(..., 2)``.

        Differentiable (twice) w.r.t. ``q`` and the link lengths, through :class:`_PlanarFK`.
        """
        q = self._joints(q)
        lengths, base = self._params(q)
        n = self.n_joints
        zero = torch.zeros_like(lengths)
        weights = torch.cat((torch.stack((lengths, zero), -1), torch.stack((zero, lengths), -1),
                             base[None]))
        flat = q.reshape(-1, n)
        tri = torch.tril(flat.new_ones(n, n))
        return _PlanarFK.apply(flat, tri, weights).reshape(*q.shape[:-1], 2)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """``d fk / d q``: ``(..., n)`` -> ``(..., 2, n)``.

        Column ``j`` is ``sum_{i>=j} l_i (-sin phi_i, cos phi_i)`` (derivative of eqs. 5.9-5.10).
        """
        q = self._joints(q)
        lengths, _ = self._params(q)
        phi = torch.cumsum(q, dim=-1)
        cols = torch.stack((-lengths * torch.sin(phi), lengths * torch.cos(phi)), dim=-2)
        return cols.flip(-1).cumsum(-1).flip(-1)

    def urdf(self) -> str:
        """The same arm as URDF text (see :func:`planar_urdf`)."""
        lim = self.joint_limits
        return planar_urdf(self.link_lengths.detach().tolist(),
                           None if lim is None else lim.tolist(), self.base.tolist())

    @property
    def chain(self) -> pk.SerialChain:
        """The same arm as a pytorch-kinematics serial chain (end frame ``"end_effector"``).

        Built from :meth:`urdf` in the module's dtype/device; its FK returns world (x, y=0, z).
        Rebuilt whenever the link lengths, base or dtype change.
        """
        key = (tuple(self.link_lengths.detach().tolist()), tuple(self.base.tolist()),
               self.link_lengths.dtype, self.link_lengths.device)
        if self._chain_cache is None or self._chain_cache[0] != key:
            import pytorch_kinematics as pk  # imported on use: it costs ~40 % of `import torchmi`

            chain = pk.build_serial_chain_from_urdf(self.urdf(), "end_effector")
            chain = chain.to(dtype=self.link_lengths.dtype, device=self.link_lengths.device)
            self._chain_cache = (key, chain)
        return self._chain_cache[1]

    # ------------------------------------------------------------------------------ workspace
    def _relative_targets(self, p: torch.Tensor, name: str) -> tuple[torch.Tensor, torch.Tensor]:
        p = as_tensor(p, name)
        check_last_dim(p, name, 2, "(world x, world z)")
        check_finite(p, name)
        _, base = self._params(p)
        d = p - base
        return d, torch.linalg.vector_norm(d, dim=-1)

    def _radius_tol(self, dtype: torch.dtype) -> float:
        return 100 * torch.finfo(dtype).eps * self.reach[1]

    def _two_link_branches(self, d: torch.Tensor, elbow: str) -> torch.Tensor:
        """Seed eqs. 5.11-5.15 (corrected, DESIGN.md): ``(..., 2)`` relative targets -> q."""
        l1, l2 = self._params(d)[0].unbind(-1)
        r2 = (d * d).sum(-1)
        c = ((r2 - l1 * l1 - l2 * l2) / (2 * l1 * l2)).clamp(-1.0, 1.0)
        # the floor keeps the gradient finite where the arm is fully stretched or folded
        s = torch.sqrt((1 - c * c).clamp_min(torch.finfo(d.dtype).eps ** 2))
        # batch-invariant atan2: a target's angles do not depend on the batch around it
        theta2 = rowwise.atan2(s if elbow == "down" else -s, c)
        gamma = rowwise.atan2(l2 * torch.sin(theta2), l1 + l2 * torch.cos(theta2))
        theta1 = rowwise.atan2(d[..., 1], d[..., 0]) - gamma
        theta1 = torch.remainder(theta1 + math.pi, 2 * math.pi) - math.pi
        return torch.stack((theta1, theta2), dim=-1)

    def elbow_points(self, p: torch.Tensor, elbow: str = "down") -> torch.Tensor:
        """Base, elbow and hand of the closed-form IK of a two-link arm, without angles:
        ``(..., 2)`` reachable targets -> ``(..., 3, 2)``, equal to
        ``joint_positions(ik(p, elbow))`` (joint limits aside).

        With ``d = p - base``, ``r = |d|``, ``u = d / r`` and ``c = cos theta_2`` (eq. 5.14),
        the elbow is ``base + l1 (cos gamma u + sin gamma u_perp)``, ``cos gamma = (l1 + l2 c)
        / r``, ``sin gamma = l2 s / r``, ``s = +-sqrt(1 - c^2)`` (``+`` for ``"down"``),
        ``u_perp = (u_z, -u_x)``: the rotation by ``-gamma`` of eq. 5.15 without atan2/cos/sin,
        for screening many candidate paths (``CatchingTask``'s pre-selection).
        """
        if self.n_joints != 2:
            raise ValueError(f"elbow_points: closed form for two links, the arm has "
                             f"{self.n_joints}")
        _check_elbow(elbow)
        d, r = self._relative_targets(p, "p")
        lengths, base = self._params(d)
        l1, l2 = lengths.unbind(-1)
        c = (((r * r) - l1 * l1 - l2 * l2) / (2 * l1 * l2)).clamp(-1.0, 1.0)
        s = torch.sqrt((1 - c * c).clamp_min(0.0))
        r_safe = r.clamp_min(torch.finfo(d.dtype).tiny)
        cos_g, sin_g = (l1 + l2 * c) / r_safe, (s if elbow == "down" else -s) * l2 / r_safe
        ux, uz = d[..., 0] / r_safe, d[..., 1] / r_safe
        e = torch.stack((cos_g * ux + sin_g * uz, cos_g * uz - sin_g * ux), dim=-1) * l1
        return torch.stack((base.expand_as(d), base + e, base + d), dim=-2)

    def _limit_violation(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Wrap ``q`` into the joint limits where possible; return it and the violation (rad).

        The violation of a joint is its angular distance to the limit interval (0 inside).
        """
        if self.joint_limits is None:
            return q, torch.zeros_like(q)
        lim = self.joint_limits.to(dtype=q.dtype, device=q.device)
        low, high = lim[:, 0], lim[:, 1]
        w = _wrap_into(q, low)
        over = (w - high).clamp_min(0)
        viol = torch.minimum(over, low + 2 * math.pi - w)
        return torch.where(over > 0, q, w), viol

    def reachable(self, p: torch.Tensor, elbow: str | None = None) -> torch.Tensor:
        """Mask of targets the end effector can reach: ``(..., 2)`` -> bool ``(...,)``.

        Without joint limits: ``r_min <= |p - base| <= r_max``. With joint limits and two
        links, the closed-form solution of ``elbow`` (either branch when ``None``) must also
        lie within the limits; with more links the limits are checked by :meth:`ik`.
        """
        if elbow is not None:
            _check_elbow(elbow)
        d, r = self._relative_targets(p, "p")
        r_min, r_max = self.reach
        tol = self._radius_tol(d.dtype)
        ok = (r >= r_min - tol) & (r <= r_max + tol)
        if self.joint_limits is None or self.n_joints != 2:
            return ok
        within = torch.zeros_like(ok)
        for branch in (_ELBOWS if elbow is None else (elbow,)):
            _, viol = self._limit_violation(self._two_link_branches(d, branch))
            within = within | (viol.amax(-1) <= tol)
        return ok & within

    def _raise_out_of_reach(self, r: torch.Tensor, name: str) -> None:
        r_min, r_max = self.reach
        tol = self._radius_tol(r.dtype)
        beyond = (r - r_max).clamp_min(0)
        inside = (r_min - r).clamp_min(0)
        bad = (beyond > tol) | (inside > tol)
        if bool(bad.any()):
            far = float(beyond.max())
            near = float(inside.max())
            how = (f"the farthest lies {far:.6g} m beyond the reach {r_max:.6g} m" if far > tol
                   else f"the closest lies {near:.6g} m inside the inner radius {r_min:.6g} m")
            raise UnreachableError(f"{name}: {int(bad.sum())} of {r.numel()} target(s) out of "
                                   f"reach; {how} (check with arm.reachable(p) first)")

    # ------------------------------------------------------------------------------------- IK
    def ik(self, p: torch.Tensor, elbow: str = "down", q0: torch.Tensor | None = None,
           n_iter: int = 200, damping: float = 1e-3, tol: float | None = None) -> torch.Tensor:
        """Joint angles that put the end effector at ``p``: ``(..., 2)`` -> ``(..., n)``.

        Two links: closed form (seed eqs. 5.11-5.15, corrected in DESIGN.md), differentiable
        w.r.t. ``p``; ``elbow="down"`` gives ``theta_2 >= 0``, ``"up"`` gives ``theta_2 <= 0``.
        More links: batched damped least squares (Wampler 1986),
        ``dq = J^T (J J^T + damping^2 I)^-1 (p - fk(q))``, from ``q0`` or from a pose bent
        towards ``elbow`` and turned towards ``p``; joints are clamped to their limits after
        every step; the result is detached. ``n_iter``, ``damping`` and ``tol`` (position
        residual, default ``100 eps r_max``) apply to this solver only.

        Raises:
            UnreachableError: a target is outside the workspace (the message says how far), or
                only reachable outside the joint limits, or (more links) not reached within
                ``tol`` after ``n_iter`` steps.
        """
        _check_elbow(elbow)
        # checked for every arm, although the closed forms (1-2 links) do not use them
        check_int(n_iter, "n_iter")
        damping = check_positive(damping, "damping", allow_zero=True)
        tol = None if tol is None else check_positive(tol, "tol")
        d, r = self._relative_targets(p, "p")
        if q0 is not None:
            q0 = self._joints(q0, "q0").to(d.dtype)
            try:
                q0 = q0.expand(*d.shape[:-1], self.n_joints)
            except RuntimeError:
                raise ShapeError(f"q0: expected shape {(*d.shape[:-1], self.n_joints)} or one "
                                 f"that broadcasts to it, got {tuple(q0.shape)}") from None
        self._raise_out_of_reach(r, "p")
        if self.n_joints == 1:
            return self._limited(torch.atan2(d[..., 1], d[..., 0])[..., None], "p")
        if self.n_joints == 2:
            return self._limited(self._two_link_branches(d, elbow), "p", elbow)
        if q0 is None:
            q0 = self._initial_pose(d, elbow)
        return self._dls(d + self._params(d)[1], q0, n_iter, damping, tol)

    def _limited(self, q: torch.Tensor, name: str, elbow: str | None = None) -> torch.Tensor:
        q, viol = self._limit_violation(q)
        worst = float(viol.max()) if viol.numel() else 0.0
        if worst > self._radius_tol(q.dtype):
            branch = f" with elbow={elbow!r}" if elbow else ""
            joint = int(viol.reshape(-1, self.n_joints).amax(0).argmax()) + 1
            raise UnreachableError(
                f"{name}: {int((viol.amax(-1) > 0).sum())} target(s) reachable{branch} only "
                f"outside the joint limits; joint {joint} misses its limits "
                f"{self.joint_limits[joint - 1].tolist()} by up to {worst:.6g} rad")
        return q

    def _initial_pose(self, d: torch.Tensor, elbow: str) -> torch.Tensor:
        bend = 0.5 if elbow == "down" else -0.5
        q = torch.full((*d.shape[:-1], self.n_joints), bend, dtype=d.dtype, device=d.device)
        q[..., 0] = 0.0
        tip = self.fk(q) - self._params(d)[1]
        q[..., 0] = torch.atan2(d[..., 1], d[..., 0]) - torch.atan2(tip[..., 1], tip[..., 0])
        return q

    @torch.no_grad()
    def _dls(self, p: torch.Tensor, q: torch.Tensor, n_iter: int, damping: float,
             tol: float | None) -> torch.Tensor:
        tol = self._radius_tol(p.dtype) if tol is None else float(tol)
        eye = torch.eye(2, dtype=p.dtype, device=p.device)
        lim = (None if self.joint_limits is None
               else self.joint_limits.to(dtype=p.dtype, device=p.device))
        q = q.detach().clone()
        if lim is not None:
            q = q.clamp(lim[:, 0], lim[:, 1])
        for _ in range(n_iter):
            err = p - self.fk(q)
            if float(torch.linalg.vector_norm(err, dim=-1).max()) <= tol:
                return q
            jac = self.jacobian(q)
            step = torch.linalg.solve(jac @ jac.mT + damping ** 2 * eye, err[..., None])
            q = q + (jac.mT @ step)[..., 0]
            if lim is not None:
                q = q.clamp(lim[:, 0], lim[:, 1])
        res = torch.linalg.vector_norm(p - self.fk(q), dim=-1)
        if float(res.max()) > tol:
            why = "within the joint limits " if lim is not None else ""
            raise UnreachableError(f"p: {int((res > tol).sum())} target(s) not reached {why}"
                                   f"after {n_iter} damped-least-squares steps; largest "
                                   f"residual {float(res.max()):.6g} m > tol {tol:.3g} m")
        return q

    def follow(self, traj: torch.Tensor, elbow: str = "down",
               q0: torch.Tensor | None = None) -> torch.Tensor:
        """Joint trajectory tracing a task-space trajectory: ``(..., T, 2)`` -> ``(..., T, n)``.

        Every step keeps one elbow branch, and angles are unwrapped along time, so the joint
        trajectory is continuous (no elbow flips, no 2*pi jumps). Two links: the closed-form
        branch ``elbow`` at every step, shifted by whole turns so that it starts nearest ``q0``
        (``(..., n)``, optional) or, with joint limits, fits them; a trajectory that leaves the
        limits raises. More links: damped least squares warm-started from the previous step.
        """
        traj = as_tensor(traj, "traj")
        if traj.ndim < 2:
            raise ShapeError(f"traj: expected shape (..., T, 2), got {tuple(traj.shape)}")
        check_last_dim(traj, "traj", 2, "(world x, world z)")
        check_finite(traj, "traj")
        _check_elbow(elbow)
        d, r = self._relative_targets(traj, "traj")
        self._raise_out_of_reach(r, "traj")
        if self.n_joints > 2:
            q = self.ik(traj[..., 0, :], elbow, q0)
            steps = [q]
            for t in range(1, traj.shape[-2]):
                steps.append(self.ik(traj[..., t, :], elbow, steps[-1]))
            return torch.stack(steps, dim=-2)
        if self.n_joints == 1:
            q = torch.atan2(d[..., 1], d[..., 0])[..., None]
        else:
            q = self._two_link_branches(d, elbow)
        jumps = torch.diff(q, dim=-2)
        jumps = torch.remainder(jumps + math.pi, 2 * math.pi) - math.pi
        q = torch.cat((q[..., :1, :], q[..., :1, :] + torch.cumsum(jumps, dim=-2)), dim=-2)
        if q0 is not None:
            q0 = self._joints(q0, "q0").to(q.dtype)
            turns = torch.round((q0 - q[..., 0, :]) / (2 * math.pi))
            q = q + 2 * math.pi * turns[..., None, :]
        elif self.joint_limits is not None:
            low = self.joint_limits[:, 0].to(dtype=q.dtype, device=q.device)
            turns = torch.ceil((low - q.amin(-2)) / (2 * math.pi) - 1e-12)
            q = q + 2 * math.pi * turns[..., None, :]
        if self.joint_limits is not None:
            lim = self.joint_limits.to(dtype=q.dtype, device=q.device)
            viol = torch.maximum((lim[:, 0] - q).clamp_min(0), (q - lim[:, 1]).clamp_min(0))
            worst = float(viol.max())
            if worst > self._radius_tol(q.dtype):
                joint = int(viol.reshape(-1, self.n_joints).amax(0).argmax()) + 1
                raise UnreachableError(
                    f"traj: followed with elbow={elbow!r}, joint {joint} leaves its limits "
                    f"{self.joint_limits[joint - 1].tolist()} by up to {worst:.6g} rad")
        return q
