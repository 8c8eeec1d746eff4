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

The joint-space inertia ``M`` comes from composite rigid bodies (:func:`mass_matrix`), equal to
``sum_k m_k Jv_k^T Jv_k + Jw_k^T J_k Jw_k`` over the links' COM Jacobians (Spong et al., *Robot
Modeling and Control*, eq. 7.59). Only the forward kinematics loops over the links; everything
else is batched tensor algebra (cumulative sums over the link axis).

Joints chained by ``fixed`` URDF joints are merged: their transforms fold into the next joint's
origin and the inertials of fixed-attached links into the moving link that carries them.
Only revolute (and continuous) joints move; the chain must not contain prismatic joints.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..errors import ShapeError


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
    (about the COM, link frame), ``damping (n,)`` and ``friction (n,)`` (URDF ``<dynamics>``).
    The root link's own inertial is dropped (the base is fixed).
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
    return out


def _mv(a: Tensor, x: Tensor) -> Tensor:
    """Batched matrix times vector ``(..., 3, 3) @ (..., 3)``."""
    return (a @ x[..., None])[..., 0]


def _rodrigues(axis: Tensor, q: Tensor) -> Tensor:
    """``Rot(a, q) = I + sin q [a]x + (1 - cos q) [a]x^2``: axis ``(n, 3)``, ``q (..., n)`` ->
    ``(..., n, 3, 3)``."""
    ax, ay, az = axis.unbind(-1)
    zero = torch.zeros_like(ax)
    k = torch.stack((zero, -az, ay, az, zero, -ax, -ay, ax, zero), -1).reshape(-1, 3, 3)
    s, c = torch.sin(q)[..., None, None], torch.cos(q)[..., None, None]
    return torch.eye(3, dtype=q.dtype, device=q.device) + s * k + (1 - c) * (k @ k)


class ChainState(NamedTuple):
    """World-frame kinematics of every link: ``z, o, r`` ``(..., n, 3)`` (joint axes, joint
    origins, COMs) and ``inertia`` ``(..., n, 3, 3)`` (world inertia about each COM)."""

    z: Tensor
    o: Tensor
    r: Tensor
    inertia: Tensor


def chain_state(q: Tensor, origin_rot: Tensor, origin_pos: Tensor, axis: Tensor, com: Tensor,
                inertia: Tensor) -> ChainState:
    """Forward kinematics of all link frames, ``q (..., n)`` -> :class:`ChainState`."""
    n = axis.shape[0]
    if q.shape[-1] != n:
        raise ShapeError(f"q: expected last dimension {n} (one value per joint), got "
                         f"{tuple(q.shape)}")
    local = origin_rot @ _rodrigues(axis, q)             # (..., n, 3, 3) in frame i-1
    rots, origins = [], []
    rot = None
    o = q.new_zeros((*q.shape[:-1], 3))
    for i in range(n):                                      # the chain: sequential by nature
        if rot is None:
            o = o + origin_pos[0]
            rot = local[..., 0, :, :]
        else:
            o = o + _mv(rot, origin_pos[i])
            rot = rot @ local[..., i, :, :]
        rots.append(rot)
        origins.append(o)
    w = torch.stack(rots, -3)                               # (..., n, 3, 3)
    o = torch.stack(origins, -2)
    z = _mv(w, axis)
    r = o + _mv(w, com)
    return ChainState(z, o, r, w @ inertia @ w.transpose(-1, -2))


def _shift(x: Tensor) -> Tensor:
    """``x_{i-1}`` along the link axis ``-2`` (zero before the first link)."""
    return torch.cat((torch.zeros_like(x[..., :1, :]), x[..., :-1, :]), -2)


def _rcumsum(x: Tensor) -> Tensor:
    """``sum_{k >= i} x_k`` along the link axis ``-2``."""
    return x.flip(-2).cumsum(-2).flip(-2)


def rnea(q: Tensor, qd: Tensor, qdd: Tensor, origin_rot: Tensor, origin_pos: Tensor,
         axis: Tensor, mass: Tensor, com: Tensor, inertia: Tensor, gravity: Tensor,
         state: ChainState | None = None) -> Tensor:
    """Joint torques of the rigid chain (module docstring), no friction: ``tau = M q'' + c + g``.

    Args:
        q, qd, qdd: ``(..., n)`` joint positions, velocities, accelerations (broadcast).
        origin_rot ``(n, 3, 3)``, origin_pos ``(n, 3)``, axis ``(n, 3)``, mass ``(n,)``,
        com ``(n, 3)``, inertia ``(n, 3, 3)``: the chain (:func:`chain_inertials`).
        gravity: ``(3,)`` (or broadcastable ``(..., 3)``) gravitational acceleration in the
            base frame, e.g. ``(0, 0, -9.81)``.
        state: :func:`chain_state` of ``q`` if already computed.

    Returns:
        ``tau (..., n)``; differentiable w.r.t. every argument.
    """
    q, qd, qdd = torch.broadcast_tensors(q, qd, qdd)
    if state is None:
        state = chain_state(q, origin_rot, origin_pos, axis, com, inertia)
    z, o, r, inertia_w = state
    cross = torch.linalg.cross
    zqd = z * qd[..., None]
    w = zqd.cumsum(-2)
    w_prev = _shift(w)
    dw = (z * qdd[..., None] + cross(w_prev, zqd)).cumsum(-2)
    d = o - _shift(o)
    dw_prev = _shift(dw)
    dv = (cross(dw_prev, d) + cross(w_prev, cross(w_prev, d))).cumsum(-2)
    lever = r - o
    acc = dv + cross(dw, lever) + cross(w, cross(w, lever)) - gravity[..., None, :]
    force = mass[:, None] * acc
    moment = _mv(inertia_w, dw) + cross(w, _mv(inertia_w, w))
    total_f = _rcumsum(force)
    total_n = _rcumsum(moment + cross(r, force)) - cross(o, total_f)
    return (z * total_n).sum(-1)


def mass_matrix(state: ChainState, mass: Tensor) -> Tensor:
    """Joint-space inertia by composite rigid bodies, ``(..., n, n)``.

    A unit acceleration of joint ``j`` (at rest, no gravity) turns the composite ``C_j`` of links
    ``k >= j`` about the axis ``z_j`` through ``o_j``: angular velocity ``z_j`` and world-origin
    velocity ``u_j = -z_j x o_j``. Its momentum rates are ``h_j = Ibar_j z_j + m_j r_j x u_j``
    (about the world origin; ``Ibar_j = sum_{k>=j} J_k + m_k [r_k]x^T [r_k]x``) and
    ``p_j = m_j z_j x (r_j - o_j)`` (``m_j, r_j``: the composite's mass and COM), and
    ``M_ij = z_i . (h_j - o_i x p_j)`` for ``i <= j`` (Walker & Orin 1982), symmetric.
    """
    z, o, r, inertia_w = state
    m = mass[:, None]
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    outer = (r * r).sum(-1)[..., None, None] * eye - r[..., :, None] * r[..., None, :]
    ibar = (inertia_w + m[..., None] * outer).flip(-3).cumsum(-3).flip(-3)
    m_c = _rcumsum(m.expand(*r.shape[:-1], 1))
    mr_c = _rcumsum(m * r)                                  # m_j r_j
    cross = torch.linalg.cross
    u = -cross(z, o)
    h = _mv(ibar, z) + cross(mr_c, u)
    p = cross(z, mr_c - m_c * o)
    a = z @ h.transpose(-1, -2) + u @ p.transpose(-1, -2)   # z_i . h_j - (z_i x o_i) . p_j
    upper = a.triu()
    return upper + upper.triu(1).transpose(-1, -2)
