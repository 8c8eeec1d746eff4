"""Rigid-body dynamics of a serial URDF chain: recursive Newton-Euler from the URDF inertials.

Link ``i`` (the child of joint ``i``) has frame ``i`` at its joint; joint ``i`` turns about the
unit axis ``a_i`` (frame ``i`` coordinates), and frame ``i`` sits at ``p_i`` with orientation
``R0_i Rot(a_i, q_i)`` in frame ``i - 1`` (``p_i``, ``R0_i``: the URDF joint origin). Link ``i`` has
mass ``m_i``, centre of mass ``c_i`` and inertia ``I_i`` about it (frame ``i``).

The recursions of Newton-Euler (Luh, Walker & Paul 1980) are written in world coordinates, where
each becomes a cumulative sum over the links (``W_i``, ``o_i``: frame ``i``'s world orientation and
origin from forward kinematics; ``z_i = W_i a_i``, ``r_i = o_i + W_i c_i`` the world COM,
``J_i = W_i I_i W_i^T``; ``g`` gravity)::

    w_i  = sum_{j<=i} z_j qd_j
    dw_i = sum_{j<=i} (z_j qdd_j + w_{j-1} x z_j qd_j)
    dv_i = sum_{j<=i} (dw_{j-1} x d_j + w_{j-1} x (w_{j-1} x d_j)),   d_j = o_j - o_{j-1}
    F_k  = m_k (dv_k + dw_k x (r_k - o_k) + w_k x (w_k x (r_k - o_k)) - g)
    N_k  = J_k dw_k + w_k x J_k w_k
    tau_i = z_i . sum_{k>=i} (N_k + (r_k - o_i) x F_k)                       (the moment at o_i)

The joint-space inertia ``M`` comes from composite rigid bodies (:func:`mass_matrix_terms`),
equal to ``sum_k m_k Jv_k^T Jv_k + Jw_k^T J_k Jw_k`` over the links' COM Jacobians (Spong et
al., *Robot Modeling and Control*, eq. 7.59), and the gravity torque in closed form from the
composites' mass moments, ``g_i = z_i . (sum_{k>=i} m_k (r_k - o_i)) x -g``. Only the forward
kinematics loops over the links; everything else is batched tensor algebra (cumulative sums
over the link axis), batch-last (see below).

Joints chained by ``fixed`` URDF joints are merged: their transforms fold into the next joint's
origin and the inertials of fixed-attached links into the moving link that carries them.
Only revolute (and continuous) joints move; the chain must not contain prismatic joints.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor


def _rpy(rpy) -> Tensor:
    """URDF ``rpy`` (fixed-axis roll, pitch, yaw): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y),
                              math.sin(y))
    return torch.tensor([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                         [-sp, cp * sr, cp * cr]], dtype=torch.float64)


def _origin(origin) -> tuple[Tensor, Tensor]:
    if origin is None:
        return torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    xyz = origin.xyz if origin.xyz is not None else (0.0, 0.0, 0.0)
    rpy = origin.rpy if origin.rpy is not None else (0.0, 0.0, 0.0)
    return _rpy(rpy), torch.tensor([float(v) for v in xyz], dtype=torch.float64)


def _inertial(link) -> tuple[float, Tensor, Tensor]:
    """Mass, COM and inertia about the COM in the link frame (zeros for a massless link)."""
    zero3 = torch.zeros(3, dtype=torch.float64)
    if link.inertial is None:
        return 0.0, zero3, torch.zeros(3, 3, dtype=torch.float64)
    rot, com = _origin(link.inertial.origin)
    i = link.inertial.inertia
    local = torch.tensor([[i.ixx, i.ixy, i.ixz], [i.ixy, i.iyy, i.iyz], [i.ixz, i.iyz, i.izz]],
                         dtype=torch.float64)
    return float(link.inertial.mass or 0.0), com, rot @ local @ rot.T


def _merge(m1, c1, i1, m2, c2, i2) -> tuple[float, Tensor, Tensor]:
    """Two rigid bodies in one frame as one (parallel-axis theorem)."""
    m = m1 + m2
    if m == 0:
        return 0.0, c1, i1 + i2
    c = (m1 * c1 + m2 * c2) / m

    def shift(mass, com, inertia):
        d = com - c
        return inertia + mass * ((d @ d) * torch.eye(3, dtype=torch.float64) - torch.outer(d, d))

    return m, c, shift(m1, c1, i1) + shift(m2, c2, i2)


def chain_inertials(urdf: str, end_link: str, root_link: str | None = None) -> dict[str, Tensor]:
    """The dynamic description of the serial chain from ``root_link`` to ``end_link``.

    Returns float64 tensors: ``origin_rot (n, 3, 3)``, ``origin_pos (n, 3)`` (joint origins, fixed
    joints folded in), ``axis (n, 3)`` (unit), ``mass (n,)``, ``com (n, 3)``, ``inertia (n, 3, 3)``
    (about the COM, link frame), ``damping (n,)`` and ``friction (n,)`` (URDF ``<dynamics>``),
    ``end_rot (3, 3)`` and ``end_pos (3,)`` (the fixed transform from the last joint's frame to
    ``end_link``). The root link's own inertial is dropped (the base is fixed).
    """
    from pytorch_kinematics.urdf_parser_py.urdf import URDF

    robot = URDF.from_xml_string(urdf.encode() if isinstance(urdf, str) else urdf)
    parent_of = {j.child: j for j in robot.joints}
    if end_link not in robot.link_map:
        raise ValueError(f"end_link: {end_link!r} is not a link of this URDF")
    path = []
    link = end_link
    while link in parent_of and link != root_link:
        joint = parent_of[link]
        path.append(joint)
        link = joint.parent
    path.reverse()
    rows: dict[str, list] = {k: [] for k in ("origin_rot", "origin_pos", "axis", "mass", "com",
                                             "inertia", "damping", "friction")}
    pending_rot = torch.eye(3, dtype=torch.float64)      # fixed transforms since the last joint
    pending_pos = torch.zeros(3, dtype=torch.float64)
    for joint in path:
        rot, pos = _origin(joint.origin)
        child = robot.link_map[joint.child]
        if joint.type == "fixed":
            if not rows["mass"]:                          # still on the fixed base: fold only
                pending_pos = pending_pos + pending_rot @ pos
                pending_rot = pending_rot @ rot
                continue
            # a link rigidly attached to the last moving link: pose in that link's frame
            pending_pos = pending_pos + pending_rot @ pos
            pending_rot = pending_rot @ rot
            m, c, inertia = _inertial(child)
            c = pending_pos + pending_rot @ c
            inertia = pending_rot @ inertia @ pending_rot.T
            rows["mass"][-1], rows["com"][-1], rows["inertia"][-1] = _merge(
                rows["mass"][-1], rows["com"][-1], rows["inertia"][-1], m, c, inertia)
            continue
        if joint.type not in ("revolute", "continuous"):
            raise ValueError(f"urdf: joint {joint.name!r} is {joint.type!r}; the dynamics handle "
                             f"revolute, continuous and fixed joints")
        rows["origin_pos"].append(pending_pos + pending_rot @ pos)
        rows["origin_rot"].append(pending_rot @ rot)
        pending_rot = torch.eye(3, dtype=torch.float64)
        pending_pos = torch.zeros(3, dtype=torch.float64)
        axis = torch.tensor([float(v) for v in (joint.axis or (1.0, 0.0, 0.0))],
                            dtype=torch.float64)
        rows["axis"].append(axis / axis.norm())
        m, c, inertia = _inertial(child)
        rows["mass"].append(m)
        rows["com"].append(c)
        rows["inertia"].append(inertia)
        dyn = joint.dynamics
        rows["damping"].append(float(dyn.damping or 0.0) if dyn is not None else 0.0)
        rows["friction"].append(float(dyn.friction or 0.0) if dyn is not None else 0.0)
    if not rows["mass"]:
        raise ValueError(f"end_link: no moving joint between the root and {end_link!r}")
    out = {k: torch.stack(v) if isinstance(v[0], Tensor) else torch.tensor(v, dtype=torch.float64)
           for k, v in rows.items()}
    out["end_rot"], out["end_pos"] = pending_rot, pending_pos
    return out


# ------------------------------------------------------------------------------------------------
# The recursions, batch-last: a vector field over the links is ``(3, n, B)`` (component, link,
# batch), a matrix field ``(3, 3, n, B)``. Every step of a simulation runs a few hundred of these
# small tensor ops on a batch of ~1000 arms; at that size an op costs its dispatch, so the layout
# is chosen for few, fused ops (a cross product is 7 flat ops, a 3x3 product 2) rather than the
# slow small-matrix kernels of a batch-first layout (``bmm``/``linalg.cross`` over trailing 3s).


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """``a x b`` over the component axis 0: ``(a_{k+1} b_{k+2} - a_{k+2} b_{k+1})_k``."""
    return a.roll(-1, 0) * b.roll(-2, 0) - a.roll(-2, 0) * b.roll(-1, 0)


def _mv(m: Tensor, v: Tensor) -> Tensor:
    """``m v`` for ``m (3, 3, ...)``, ``v (3, ...)``."""
    return (m * v[None]).sum(1)


def _mm(a: Tensor, b: Tensor) -> Tensor:
    """``a b`` for ``(3, 3, ...)`` matrices."""
    return (a[:, :, None] * b[None]).sum(1)


def _shift(x: Tensor) -> Tensor:
    """``x_{i-1}`` along the link axis 1 of ``(3, n, B)`` (zero before the first link)."""
    return torch.nn.functional.pad(x[:, :-1], (0, 0, 1, 0))


def _rcumsum(x: Tensor, dim: int) -> Tensor:
    """``sum_{k >= i} x_k`` along the link axis ``dim``."""
    return x.flip(dim).cumsum(dim).flip(dim)


class Chain(NamedTuple):
    """Constants of a chain for :func:`chain_frames`, batch-last, in one dtype/device.

    ``rot0, rotk, rotk2 (3, 3, n, 1)``: ``R0_i + R0_i [a_i]x^2``, ``R0_i [a_i]x``,
    ``R0_i [a_i]x^2`` (the joint's local rotation is ``R0_i Rot(a_i, q_i) = R0_i + sin q_i
    R0_i [a_i]x + (1 - cos q_i) R0_i [a_i]x^2``, Rodrigues); ``points (3, k, n, 1)``: per
    link, in its own frame, the axis ``a_i``, the next joint's origin ``p_{i+1}`` (the end link's
    for the last) and optionally the COM ``c_i``; ``base (3, 1, 1)``: the first joint's origin
    ``p_0``; ``end_rot (3, 3, 1)``.
    """

    rot0: Tensor
    rotk: Tensor
    rotk2: Tensor
    points: Tensor
    base: Tensor
    end_rot: Tensor


def chain_constants(origin_rot: Tensor, origin_pos: Tensor, axis: Tensor, end_rot: Tensor,
                    end_pos: Tensor, com: Tensor | None = None) -> Chain:
    """:class:`Chain` from :func:`chain_inertials`' tensors (differentiable w.r.t. ``com``)."""
    ax, ay, az = axis.unbind(-1)
    zero = torch.zeros_like(ax)
    k = torch.stack((zero, -az, ay, az, zero, -ax, -ay, ax, zero), -1).reshape(-1, 3, 3)
    rk = origin_rot @ k

    def lay(m):                                   # (n, 3, 3) -> (3, 3, n, 1)
        return m.permute(1, 2, 0)[..., None]

    nxt = torch.cat((origin_pos[1:], end_pos[None]), 0)
    cols = [axis, nxt] + ([] if com is None else [com])
    points = torch.stack(cols, 0).permute(2, 0, 1)[..., None]             # (3, k, n, 1)
    return Chain(lay(origin_rot + rk @ k), lay(rk), lay(rk @ k), points,
                 origin_pos[0][:, None, None], end_rot[..., None])


class Frames(NamedTuple):
    """World-frame kinematics of every link of a batch, batch-last (:func:`chain_frames`):
    ``rot (3, 3, n, B)`` (link orientations ``W_i``), ``o, z, d, lever (3, n, B)`` (joint origins,
    joint axes, ``d_i = o_i - o_{i-1}``, and ``r_i - o_i``, the COM lever, when the chain has
    COMs, else None), ``flange (3, B)`` (the end link's origin)."""

    rot: Tensor
    o: Tensor
    z: Tensor
    d: Tensor
    lever: Tensor | None
    flange: Tensor


def chain_frames(q: Tensor, chain: Chain) -> Frames:
    """Forward kinematics of all link frames, ``q (n, B)`` -> :class:`Frames`.

    ``W_i = W_{i-1} R0_i Rot(a_i, q_i)``; the points of :class:`Chain` are rotated by their
    link's ``W_i`` for all links at once, and ``o_i = p_0 + sum_{j<i} W_j p_{j+1}``.
    """
    q = q.contiguous()      # batch innermost: every op below then runs on contiguous slabs
    # R0 Rot(a, q) = (R0 + R0 [a]x^2) + sin q R0 [a]x - cos q R0 [a]x^2     (3, 3, n, B)
    local = torch.addcmul(torch.addcmul(chain.rot0, q.sin(), chain.rotk), q.cos(), chain.rotk2,
                          value=-1)
    rots = [local[:, :, 0]]
    for i in range(1, q.shape[0]):                          # the chain: sequential by nature
        rots.append(_mm(rots[-1], local[:, :, i]))
    rot = torch.stack(rots, 2)
    # y = W P (3, k, n, B) as three products of W's columns (no (3, 3, k, n, B) temporary)
    points = chain.points
    y = torch.addcmul(torch.addcmul(rot[:, 0, None] * points[0], rot[:, 1, None], points[1]),
                      rot[:, 2, None], points[2])
    z, step = y[:, 0], y[:, 1]
    d = torch.cat((chain.base.expand(3, 1, q.shape[1]), step[:, :-1]), 1)
    o = d.cumsum(1)
    lever = y[:, 2] if y.shape[1] > 2 else None
    return Frames(rot, o, z, d, lever, o[:, -1] + step[:, -1])


class FrameBuffers:
    """:func:`chain_frames` for a fixed batch, into preallocated buffers (no autograd).

    For loops that evaluate the kinematics of a ``(n, B)`` batch again and again (an IK's
    iterations, a simulation's steps): at ``B ~ 1000`` an op of :func:`chain_frames` costs mostly
    its dispatch, the allocation of its result and the views it slices, so here every buffer and
    every view is made once and each call is ~30 in-place ops (``out=``, ``addcmul_``) with the
    same arithmetic (``W_i`` as three column-times-row products, ``o`` one cumulative sum).
    ``frames`` (a :class:`Frames` of views) holds the kinematics of the last ``q`` given and is
    overwritten by the next call; nothing here records gradients (callers use
    :func:`chain_frames` when one is needed).

    Layout: ``y (3, k, n + 1, B)``: the link points of :class:`Chain` rotated by ``W_i`` in
    ``[:, :, 1:]``, the base ``p_0`` in ``[:, 1, 0]``, so ``y[:, 1]`` is ``(p_0, d_1, ...)`` and its
    cumulative sum over the links is ``(o_0, ..., o_{n-1}, flange)``.
    """

    def __init__(self, chain: Chain, batch: int) -> None:
        n, k = chain.rot0.shape[2], chain.points.shape[1]
        like = {"dtype": chain.rot0.dtype, "device": chain.rot0.device}
        self.chain, self.batch = chain, batch
        self.sin = torch.empty(n, batch, **like)
        self.cos = torch.empty(n, batch, **like)
        self.local = torch.empty(3, 3, n, batch, **like)
        self.rot = torch.empty(3, 3, n, batch, **like)
        self.y = torch.zeros(3, k, n + 1, batch, **like)
        self.y[:, 1, 0] = chain.base[:, 0]
        self.origins = torch.empty(3, n + 1, batch, **like)
        rot, local, y = self.rot, self.local, self.y
        # W_i = sum_c W_{i-1}[:, c] (x) local_i[c, :]: (column (3, 1, B), row (1, 3, B)) pairs
        self._products = [(rot[:, :, i], [(rot[:, c, None, i - 1], local[None, c, :, i])
                                          for c in range(3)]) for i in range(1, n)]
        pts = chain.points
        self._points = (y[:, :, 1:], [(rot[:, c, None], pts[c]) for c in range(3)])
        o = self.origins
        self.frames = Frames(rot, o[:, :n], y[:, 0, 1:], y[:, 1, :n],
                             y[:, 2, 1:] if k > 2 else None, o[:, n])

    def __call__(self, q: Tensor) -> Frames:
        """Kinematics of ``q (n, B)`` (``B`` the buffers' batch) into :attr:`frames`."""
        c = self.chain
        torch.sin(q, out=self.sin)
        torch.cos(q, out=self.cos)
        torch.addcmul(c.rot0, self.sin, c.rotk, out=self.local)
        self.local.addcmul_(self.cos, c.rotk2, value=-1)
        self.rot[:, :, 0] = self.local[:, :, 0]
        for out, terms in (*self._products, self._points):
            _sum_of_products(out, terms)
        torch.cumsum(self.y[:, 1], 1, out=self.origins)
        return self.frames


def _sum_of_products(out: Tensor, terms: list) -> Tensor:
    """``out = sum_j a_j * b_j`` in place, in the order given (``terms``: ``(a_j, b_j)`` pairs
    of views that broadcast to ``out``)."""
    (a, b), *rest = terms
    torch.mul(a, b, out=out)
    for a, b in rest:
        out.addcmul_(a, b)
    return out


class Elimination:
    """Gaussian elimination of a batch of ``m x m`` systems held batch-last in one buffer.

    ``system (m, m + 1, N)``: the augmented ``[A | b]`` of ``N`` systems (``A`` symmetric
    positive definite, where elimination without pivoting is stable: Golub & Van Loan, *Matrix
    Computations*, 4th ed., sec. 4.2). :meth:`solve` overwrites it, the multipliers in ``A``'s
    sub-diagonal and ``x = A^-1 b`` in the last column (:attr:`x`). The views of every step are
    made once: ~4m in-place ops over the whole batch, against LAPACK's one call per system
    (~0.4 us each, most of a batched ``linalg.solve`` of 5x5 or 7x7 systems at ``N ~ 1000``).
    No autograd (callers with gradients use ``linalg.solve``).
    """

    def __init__(self, system: Tensor) -> None:
        m = system.shape[0]
        self.system, self.x = system, system[:, m]
        self._forward = [(system[k + 1:, k], system[k, k], system[k + 1:, k + 1:],
                          system[k + 1:, k, None], system[k, None, k + 1:]) for k in range(m - 1)]
        x = self.x
        self._back = [(x[k], system[k, k], x[:k], system[:k, k]) for k in range(m - 1, -1, -1)]

    def solve(self) -> Tensor:
        """Forward elimination, then back substitution into :attr:`x` ``(m, N)``."""
        for mult, pivot, block, col, row in self._forward:
            mult.div_(pivot)
            block.addcmul_(col, row, value=-1)
        for xk, pivot, above, col in self._back:
            xk.div_(pivot)
            if above.shape[0]:
                above.addcmul_(col, xk, value=-1)
        return self.x


def world_inertia(rot: Tensor, inertia: Tensor) -> Tensor:
    """``J_i = W_i I_i W_i^T``: ``rot (3, 3, n, B)``, ``inertia (3, 3, n, 1)`` (link frames).

    Both products as sums over columns (``A = W I = sum_c W_:c I_c:``, ``J = sum_b A_:b
    W_:b^T``): three fused multiply-adds each instead of a ``(3, 3, 3, n, B)`` temporary."""
    a = torch.addcmul(torch.addcmul(rot[:, 0, None] * inertia[0], rot[:, 1, None], inertia[1]),
                      rot[:, 2, None], inertia[2])
    return torch.addcmul(torch.addcmul(a[:, 0, None] * rot[None, :, 0], a[:, 1, None],
                                       rot[None, :, 1]), a[:, 2, None], rot[None, :, 2])


def composite(frames: Frames, mass: Tensor) -> tuple[Tensor, Tensor]:
    """Mass moments of the composite bodies ``C_i`` of links ``k >= i``: ``m_i r_i`` and
    ``m_i (r_i - o_i)`` ``(3, n, B)`` (``m_i r_i = sum_{k>=i} m_k r_k``); ``mass (n, 1)``."""
    mr = _rcumsum(mass * (frames.o + frames.lever), 1)
    return mr, mr - _rcumsum(mass, 0) * frames.o


def gravity_torque(frames: Frames, moment: Tensor, gravity: Tensor) -> Tensor:
    """``g_i = z_i . (m_i (r_i - o_i) x -g)``, the composite's weight about joint ``i``:
    ``moment`` the second output of :func:`composite`, ``gravity (3, 1, 1)`` -> ``(n, B)``."""
    return (frames.z * _cross(moment, -gravity)).sum(0)


def _dot(a: Tensor, b: Tensor) -> Tensor:
    """``a . b`` over the component axis 0."""
    return (a * b).sum(0)


def _double_cross(w: Tensor, ww: Tensor, x: Tensor) -> Tensor:
    """``w x (w x x) = w (w . x) - x |w|^2`` (``ww = |w|^2``): 4 ops where two crosses take 12."""
    return torch.addcmul(w * _dot(w, x), x, ww, value=-1)


def rnea_terms(frames: Frames, inertia_w: Tensor, mass: Tensor, qd: Tensor,
               qdd: Tensor | None = None, gravity: Tensor | None = None,
               u: Tensor | None = None) -> Tensor:
    """Recursive Newton-Euler (module docstring) on :class:`Frames`: ``qd, qdd (n, B)``,
    ``mass (n, 1)``, ``inertia_w`` from :func:`world_inertia`, ``gravity (3, 1, 1)`` (None: the
    velocity terms only) -> ``tau (n, B)``; ``qdd=None`` is ``q'' = 0`` (the bias ``c (+ g)``).
    ``u = o x z`` (:func:`axis_moments`) if the caller has it.

    Rewritten for fewer ops (the same sums): ``w_{i-1} x z_i qd_i = w_i x z_i qd_i``,
    ``w x (w x x) = w (w . x) - x |w|^2``, and ``z_i . (o_i x F) = -u_i . F``, so
    ``tau_i = z_i . sum_{k>=i} (N_k + r_k x F_k) + u_i . sum_{k>=i} F_k``.
    """
    z, o, d, lever = frames.z, frames.o, frames.d, frames.lever
    zqd = z * qd
    w = zqd.cumsum(1)
    w_prev = w - zqd
    dw_rel = _cross(w, zqd)
    if qdd is not None:
        dw_rel = torch.addcmul(dw_rel, z, qdd)
    dw = dw_rel.cumsum(1)
    dw_prev = dw - dw_rel
    dv = (_cross(dw_prev, d) + _double_cross(w_prev, _dot(w_prev, w_prev), d)).cumsum(1)
    acc = dv + _cross(dw, lever) + _double_cross(w, _dot(w, w), lever)
    if gravity is not None:
        acc = acc - gravity
    force = mass * acc
    moment = _mv(inertia_w, dw) + _cross(w, _mv(inertia_w, w))
    if u is None:
        u = axis_moments(frames)
    total_n = _rcumsum(moment + _cross(o + lever, force), 1)
    return torch.addcmul(z * total_n, u, _rcumsum(force, 1)).sum(0)


def axis_moments(frames: Frames) -> Tensor:
    """``u_i = o_i x z_i`` ``(3, n, B)``: the linear part of joint ``i``'s motion axis about the
    world origin (shared by :func:`rnea_terms` and :func:`mass_matrix_terms`)."""
    return _cross(frames.o, frames.z)


def mass_matrix_terms(frames: Frames, inertia_w: Tensor, mass: Tensor, mr: Tensor,
                      moment: Tensor, u: Tensor | None = None) -> Tensor:
    """Joint-space inertia by composite rigid bodies, ``(n, n, B)`` (``mr, moment`` from
    :func:`composite`, ``u`` from :func:`axis_moments`).

    A unit acceleration of joint ``j`` (at rest, no gravity) turns the composite ``C_j`` of links
    ``k >= j`` about the axis ``z_j`` through ``o_j``: angular velocity ``z_j`` and world-origin
    velocity ``u_j = -z_j x o_j``. Its momentum rates are ``h_j = Ibar_j z_j + m_j r_j x u_j``
    (about the world origin; ``Ibar_j = sum_{k>=j} J_k + m_k [r_k]x^T [r_k]x``) and
    ``p_j = m_j z_j x (r_j - o_j)`` (``m_j, r_j``: the composite's mass and COM), and
    ``M_ij = z_i . (h_j - o_i x p_j)`` for ``i <= j`` (Walker & Orin 1982), symmetric.
    """
    z, o = frames.z, frames.o
    r = o + frames.lever
    # Ibar_j z = (sum_{k>=j} J_k - m_k r_k r_k^T) z + (sum_{k>=j} m_k |r_k|^2) z
    mrk = mass * r
    ibar = _rcumsum(inertia_w - mrk[:, None] * r[None], 2)
    u = axis_moments(frames) if u is None else u
    p = _cross(z, moment)
    h = torch.addcmul(_mv(ibar, z) + _cross(mr, u), z, _rcumsum(_dot(mrk, r), 0))
    a = z[0, :, None] * h[0, None]                          # a_ij = z_i . h_j + u_i . p_j
    for x, y in ((z[1], h[1]), (z[2], h[2]), (u[0], p[0]), (u[1], p[1]), (u[2], p[2])):
        a = torch.addcmul(a, x[:, None], y[None])           # (n, n, B)
    n = z.shape[1]
    upper = torch.ones(n, n, dtype=torch.bool, device=z.device).triu()[..., None]
    return torch.where(upper, a, a.transpose(0, 1))


def _cross_views(out: Tensor, a: Tensor, b: Tensor) -> list:
    """Views for ``out = a x b`` component by component (``(3, ...)`` fields): the rows
    ``(out_k, a_{k+1}, b_{k+2}, a_{k+2}, b_{k+1})`` of :func:`_cross`' difference."""
    return [(out[k], a[(k + 1) % 3], b[(k + 2) % 3], a[(k + 2) % 3], b[(k + 1) % 3])
            for k in range(3)]


def _cross_into(views: list) -> None:
    """``out_k = a_{k+1} b_{k+2} - a_{k+2} b_{k+1}`` in place (views from :func:`_cross_views`:
    two ops a component on ``(n, B)`` slabs against :func:`_cross`' four rolls and three ops;
    the same products and difference)."""
    for out, a1, b2, a2, b1 in views:
        torch.mul(a1, b2, out=out)
        out.addcmul_(a2, b1, value=-1)


def _dot_views(out: Tensor, a: Tensor, b: Tensor) -> tuple:
    """:func:`_sum_of_products` terms of ``out = a . b = sum_c a_c b_c`` (:func:`_dot` without
    its ``(3, ...)`` product and reduction)."""
    return out, [(a[c], b[c]) for c in range(3)]


def _mv_views(out: Tensor, m: Tensor, v: Tensor) -> tuple:
    """:func:`_sum_of_products` terms of ``out = m v = sum_c m_:c v_c`` (:func:`_mv`)."""
    return out, [(m[:, c], v[c]) for c in range(3)]


class DynamicsBuffers:
    """The terms of :func:`rnea_terms` and :func:`mass_matrix_terms` for a fixed batch, in
    preallocated buffers (no autograd): a simulation's per-step ``g(q)``, bias ``c(q, q')`` and
    ``M(q)``.

    The same equations in the same order as the plain functions (:func:`world_inertia`,
    :func:`composite`, :func:`gravity_torque` as ``(K^T z) . m_i (r_i - o_i)`` with ``K`` the
    constant ``[-g]x^T``, :func:`axis_moments`, :func:`rnea_terms` with ``q'' = 0`` and no
    gravity, :func:`mass_matrix_terms`), so rounding-level equal, but every
    buffer and view is made once and each op writes in place (``out=``, ``addcmul_``): at
    ``B ~ 1000`` a plain op's dispatch, result allocation and sliced views cost about as much
    as its arithmetic. Cross products, dot and matrix-vector products go component by
    component over ``(n, B)`` slabs (two or three fused ops instead of rolls, a ``(3, 3, n, B)``
    temporary and a reduction); reverse cumulative sums over the links are ``n - 1`` in-place
    adds of link slabs, the quantities summed together stacked in one link-major buffer; the
    composite masses ``sum_{k>=i} m_k`` are constant and summed once.

    ``chain`` with link COMs (:func:`chain_constants` ``com=``); ``inertia (3, 3, n, 1)``
    about the COMs (link frames), ``mass (n, 1)``, ``gravity (3, 1, 1)``. :meth:`__call__`
    computes a configuration's shared terms: :attr:`frames` (a :class:`FrameBuffers`' views),
    :attr:`inertia_w` ``(3, 3, n, B)``, :attr:`mr`, :attr:`moment` (:func:`composite`),
    :attr:`u` ``(3, n, B)`` and :attr:`gravity` ``(n, B)``; :meth:`bias` and
    :meth:`mass_matrix` build on them. Every result is a view that the next call overwrites.
    """

    def __init__(self, chain: Chain, inertia: Tensor, mass: Tensor, gravity: Tensor,
                 batch: int) -> None:
        if chain.points.shape[1] < 3:
            raise ValueError("chain: the dynamics need the links' COMs "
                             "(chain_constants(..., com=...))")
        n = chain.rot0.shape[2]
        like = {"dtype": chain.rot0.dtype, "device": chain.rot0.device}

        def field(*lead):
            return torch.empty(*lead, n, batch, **like)

        self.kinematics = FrameBuffers(chain, batch)
        self.frames = f = self.kinematics.frames
        rot, o, z, d, lever = f.rot, f.o, f.z, f.d, f.lever
        self._mass, self._composite_mass = mass, _rcumsum(mass, 0)
        # --- shared terms. J = W I W^T as two sums of column-times-row products
        a, self.inertia_w = field(3, 3), field(3, 3)
        self._inertia = [(a, [(rot[:, c, None], inertia[c]) for c in range(3)]),
                         (self.inertia_w, [(a[:, b, None], rot[None, :, b]) for b in range(3)])]
        self._r = field(3)                                                  # r_k = o_k + lever
        # link-major (n, 13, B): m_k r_k, J_k - m_k r_k r_k^T, m_k |r_k|^2 -> sums over k >= i
        links = torch.empty(n, 13, batch, **like)
        per = links.permute(1, 0, 2)                                        # (13, n, B)
        self.mr, self._ibar, self._rr = per[:3], per[3:12].unflatten(0, (3, 3)), per[12]
        self._link_sums = [(links[i], links[i + 1]) for i in range(n - 2, -1, -1)]
        self._rr_terms = _dot_views(self._rr, self.mr, self._r)   # before the sums: m_k r_k
        self._mr_rows, self._r_rows = self.mr[:, None], self._r[None]
        self.moment, self.u, self.gravity = field(3), field(3), field()
        # g(q) = z . (moment x -g) = (K^T z) . moment, K = [-g]x^T (moment x -g = K moment):
        # three products for K^T z and a dot's three (the cross alone would take six)
        v = (-gravity).reshape(3).tolist()
        k = gravity.new_tensor([[0.0, v[2], -v[1]], [-v[2], 0.0, v[0]], [v[1], -v[0], 0.0]])
        self._kz = field(3)
        self._weight = [(self._kz, [(k[c, :, None, None], z[c]) for c in range(3)]),
                        _dot_views(self.gravity, self._kz, self.moment)]
        self._u = _cross_views(self.u, o, z)
        # --- the bias: Newton-Euler's velocity terms, rnea_terms' names
        self._zqd, self._w, self._w_prev, self._dw_rel, self._dw, self._dw_prev = (
            field(3) for _ in range(6))
        self._c3, self._dc, self._acc, self._jw, self._jdw = (field(3) for _ in range(5))
        self._ww, self._wx = field(), field()
        forces = torch.empty(n, 6, batch, **like)                # N + r x F and F, link-major
        per = forces.permute(1, 0, 2)
        self._total_n, self._force = per[:3], per[3:]
        self._force_sums = [(forces[i], forces[i + 1]) for i in range(n - 2, -1, -1)]
        self._bias = field()
        w, dw, dw_prev, w_prev, c3 = self._w, self._dw, self._dw_prev, self._w_prev, self._c3
        self._crosses = {"dw_rel": _cross_views(self._dw_rel, w, self._zqd),
                         "dv": _cross_views(c3, dw_prev, d),
                         "acc": _cross_views(c3, dw, lever),
                         "gyro": _cross_views(c3, w, self._jw),
                         "lever": _cross_views(c3, self._r, self._force),
                         "h": _cross_views(c3, self.mr, self.u)}
        self._dots = {"w_prev": (_dot_views(self._ww, w_prev, w_prev),
                                 _dot_views(self._wx, w_prev, d)),
                      "w": (_dot_views(self._ww, w, w), _dot_views(self._wx, w, lever))}
        self._moments = (_mv_views(self._jw, self.inertia_w, w),
                         _mv_views(self._jdw, self.inertia_w, dw))
        self._tau = (self._bias, [(z[c], self._total_n[c]) for c in range(3)]
                     + [(self.u[c], self._force[c]) for c in range(3)])
        # --- the mass matrix: h = Ibar z + mr x u + z sum m|r|^2, p = z x moment, a_ij
        self._h, self._p = field(3), field(3)
        self._ibar_z = _mv_views(self._h, self._ibar, z)
        self._p_cross = _cross_views(self._p, z, self.moment)
        self._a = field(n)
        h, p, u = self._h, self._p, self.u
        self._rows = (self._a, [(x[:, None], y[None]) for x, y in (
            (z[0], h[0]), (z[1], h[1]), (z[2], h[2]), (u[0], p[0]), (u[1], p[1]), (u[2], p[2]))])
        self._upper = torch.ones(n, n, dtype=torch.bool, device=like["device"]).triu()[..., None]
        self._lower = self._a.transpose(0, 1)

    def __call__(self, q: Tensor) -> DynamicsBuffers:
        """The shared terms of ``q (n, B)`` (see the class); returns ``self``."""
        f = self.kinematics(q)
        for out, terms in self._inertia:
            _sum_of_products(out, terms)
        torch.add(f.o, f.lever, out=self._r)
        torch.mul(self._mass, self._r, out=self.mr)
        _sum_of_products(*self._rr_terms)
        torch.addcmul(self.inertia_w, self._mr_rows, self._r_rows, value=-1, out=self._ibar)
        for acc, nxt in self._link_sums:
            acc.add_(nxt)
        torch.addcmul(self.mr, self._composite_mass, f.o, value=-1, out=self.moment)
        for out, terms in self._weight:
            _sum_of_products(out, terms)
        _cross_into(self._u)
        return self

    def _double_cross(self, w: Tensor, dots: tuple, x: Tensor, out: Tensor) -> Tensor:
        """:func:`_double_cross` ``w (w . x) - x |w|^2`` into ``out`` (``dots``: the views of
        ``|w|^2`` and ``w . x``)."""
        for dot in dots:
            _sum_of_products(*dot)
        torch.mul(w, self._wx, out=out)
        return out.addcmul_(x, self._ww, value=-1)

    def bias(self, qd: Tensor) -> Tensor:
        """Newton-Euler's velocity terms ``c(q, q') (n, B)`` (:func:`rnea_terms` with
        ``q'' = 0``, no gravity) at the last :meth:`__call__`'s configuration."""
        f, x = self.frames, self._crosses
        zqd, w, dw_rel, dw, c3, dc, acc = (self._zqd, self._w, self._dw_rel, self._dw, self._c3,
                                           self._dc, self._acc)
        torch.mul(f.z, qd, out=zqd)
        torch.cumsum(zqd, 1, out=w)
        torch.sub(w, zqd, out=self._w_prev)
        _cross_into(x["dw_rel"])
        torch.cumsum(dw_rel, 1, out=dw)
        torch.sub(dw, dw_rel, out=self._dw_prev)
        # dv = cumsum(dw_prev x d + w_prev x (w_prev x d))
        _cross_into(x["dv"])
        self._double_cross(self._w_prev, self._dots["w_prev"], f.d, dc).add_(c3)
        torch.cumsum(dc, 1, out=acc)
        # acc = dv + dw x lever + w x (w x lever); F = m acc
        _cross_into(x["acc"])
        acc.add_(c3).add_(self._double_cross(w, self._dots["w"], f.lever, dc))
        torch.mul(self._mass, acc, out=self._force)
        # N + r x F = J dw + w x J w + r x F
        for out, terms in self._moments:
            _sum_of_products(out, terms)
        _cross_into(x["gyro"])
        torch.add(self._jdw, c3, out=self._total_n)
        _cross_into(x["lever"])
        self._total_n.add_(c3)
        for acc_i, nxt in self._force_sums:
            acc_i.add_(nxt)
        return _sum_of_products(*self._tau)

    def mass_matrix(self, out: Tensor) -> Tensor:
        """``M(q)`` at the last :meth:`__call__`'s configuration into ``out (n, n, B)``
        (:func:`mass_matrix_terms`: ``a_ij = z_i . h_j + u_i . p_j``, mirrored below the
        diagonal); returns ``out``."""
        _sum_of_products(*self._ibar_z)
        _cross_into(self._crosses["h"])
        self._h.add_(self._c3).addcmul_(self.frames.z, self._rr)
        _cross_into(self._p_cross)
        _sum_of_products(*self._rows)
        return torch.where(self._upper, self._a, self._lower, out=out)
