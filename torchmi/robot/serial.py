"""Any serial URDF arm in 3-D: flange pose, Jacobians, IK, limits.

The chain (``arm.chain``) is pytorch-kinematics' ``SerialChain`` (parsing, frames, limits);
torchmi adds closed-form batched kinematics, the joint, velocity and effort limits as tensors,
batched damped-least-squares IK with a null-space posture term (:mod:`torchmi.robot.ik`) and the
shipped KUKA LBR iiwa (:meth:`SerialArm.iiwa`).
"""

from __future__ import annotations

import math
import os
from importlib import resources
from pathlib import Path
from xml.etree import ElementTree

import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim
from ..errors import ShapeError
from ._checks import finite

IIWA_FLANGE = "lbr_iiwa_link_7"
# elbow and wrist bent (the zero posture is the stretched, singular one), flange ~0.5 m forward
IIWA_HOME = (0.0, 0.6, 0.0, -1.4, 0.0, 1.0, 0.0)


def robot_path(name: str = "kuka_iiwa.urdf") -> Path:
    """Path of a shipped robot description: ``kuka_iiwa.urdf`` or the mesh-free ``kuka_iiwa.xml``
    (MJCF); their BSD/MIT notices are in the files and in ``data/robots/README.md``."""
    path = Path(str(resources.files("torchmi") / "data" / "robots" / name))
    if not path.is_file():
        raise FileNotFoundError(f"name: no shipped robot file {name!r} (have kuka_iiwa.urdf, "
                                f"kuka_iiwa.xml)")
    return path


def _limits(pair: tuple[list, list]) -> torch.Tensor:
    return torch.tensor(pair, dtype=torch.float64).t().contiguous()


def _link_names(urdf: str) -> list[str]:
    """The ``<link name=...>`` of a URDF robot; ``ValueError`` naming ``urdf`` if it is none."""
    try:
        root = ElementTree.fromstring(urdf)
    except ElementTree.ParseError as exc:
        raise ValueError(f"urdf: not well-formed XML ({exc})") from None
    if root.tag != "robot":
        raise ValueError(f"urdf: expected a <robot> document, got <{root.tag}>")
    links = [link.get("name") for link in root.iter("link") if link.get("name")]
    if not links:
        raise ValueError("urdf: the <robot> has no <link name=...> elements")
    return links


class SerialArm(nn.Module):
    """A serial kinematic chain from URDF text, ending at link ``end_link`` (the flange).

    Positions are 3-D world coordinates (metres), in the dtype/device of the joint angles given.
    pytorch-kinematics parses the URDF (``arm.chain``: joints, limits, frames); the flange pose,
    Jacobian and joint positions are the closed-form chain of :mod:`torchmi.robot.rnea` on the
    URDF's numbers in float64 (pytorch-kinematics' own FK rounds the joint origins to float32,
    ~1e-7 m on the iiwa), a few fused tensor ops for a whole batch. Revolute (and fixed) joints.

    Args:
        urdf: URDF XML text.
        end_link: name of the end-effector (flange) link.
        home: ``(n,)`` rest posture: IK's default start and null-space posture (default: the
            middle of each joint's limits, 0 where a joint has none).

    Attributes:
        joint_limits: ``(n, 2)`` lower/upper joint positions (``-inf, inf`` where the URDF has
            none), in the URDF's joint order.
        velocity_limits, effort_limits: ``(n,)`` (``inf`` where the URDF has none).
    """

    def __init__(self, urdf: str, end_link: str,
                 home: torch.Tensor | list | tuple | None = None) -> None:
        super().__init__()
        if not isinstance(urdf, str) or not urdf.lstrip().startswith("<"):
            raise TypeError("urdf: expected URDF XML text (use SerialArm.from_urdf for a path)")
        if not isinstance(end_link, str):
            raise TypeError(f"end_link: expected a link name (str), got {end_link!r}")
        links = _link_names(urdf)
        if end_link not in links:
            raise ValueError(f"end_link: {end_link!r} is not a link of this URDF (its links: "
                             f"{', '.join(links)})")
        try:
            import pytorch_kinematics as pk  # imported on use: it costs ~40 % of `import torchmi`

            chain = pk.build_serial_chain_from_urdf(urdf, end_link)
        except Exception as exc:  # noqa: BLE001 - pytorch-kinematics raises many types
            raise ValueError(f"urdf: pytorch-kinematics cannot build a serial chain to "
                             f"{end_link!r} ({type(exc).__name__}: {exc})") from exc
        self.urdf = urdf
        self.end_link = end_link
        self.chain = chain
        # frames that carry a joint, in chain order, plus the end link
        names = chain.get_frame_names(exclude_fixed=False)
        movable = set(chain.get_joint_parent_frame_names()) | {end_link}
        self.frame_names = [n for n in names if n in movable or n == names[0]]
        self.register_buffer("joint_limits", _limits(chain.get_joint_limits()))
        vel = _limits(chain.get_joint_velocity_limits())[:, 1]
        eff = _limits(chain.get_joint_effort_limits())[:, 1]
        # pytorch-kinematics reports 0 for an absent <limit velocity/effort>: no limit
        self.register_buffer("velocity_limits", torch.where(vel > 0, vel, math.inf))
        self.register_buffer("effort_limits", torch.where(eff > 0, eff, math.inf))
        mid = self.joint_limits.mean(-1)
        if home is None:
            home_t = torch.where(torch.isfinite(mid), mid, 0.0)
        else:
            home_t = as_tensor(home, "home", dtype=torch.float64).detach().clone()
            if home_t.shape != (chain.n_joints,):
                raise ShapeError(f"home: expected shape ({chain.n_joints},), got "
                                 f"{tuple(home_t.shape)}")
            check_finite(home_t, "home")
            lo, hi = self.joint_limits.unbind(-1)
            if bool(((home_t < lo) | (home_t > hi)).any()):
                raise ValueError(f"home: expected a posture within the joint limits, got "
                                 f"{home_t.tolist()}")
        self.register_buffer("home", home_t)
        self._chains: dict = {}

    def chain_constants(self, like: torch.Tensor):
        """The chain's closed-form kinematics (:class:`torchmi.robot.rnea.Chain`, from the URDF's
        numbers) in ``like``'s dtype/device, for batched solvers (:func:`~torchmi.dls_ik`);
        cached per dtype/device. Revolute (and fixed) joints only."""
        key = (like.dtype, like.device)
        if key not in self._chains:
            from .rnea import chain_constants, chain_inertials

            c = chain_inertials(self.urdf, self.end_link)
            kw = {"dtype": like.dtype, "device": like.device}
            self._chains[key] = chain_constants(*(c[k].to(**kw) for k in (
                "origin_rot", "origin_pos", "axis", "end_rot", "end_pos")))
        return self._chains[key]

    @classmethod
    def from_urdf(cls, urdf_or_path: str | os.PathLike, end_link: str) -> SerialArm:
        """Build from URDF text or from the path of a ``.urdf`` file."""
        if isinstance(urdf_or_path, str) and urdf_or_path.lstrip().startswith("<"):
            try:
                return cls(urdf_or_path, end_link)
            except ValueError as exc:
                if str(exc).startswith("end_link"):
                    raise
                raise ValueError(f"urdf_or_path: {exc}") from None
        if not isinstance(urdf_or_path, str | os.PathLike):
            raise TypeError(f"urdf_or_path: expected URDF text or a file path, got "
                            f"{type(urdf_or_path).__name__} {urdf_or_path!r}")
        path = Path(urdf_or_path)
        if not path.is_file():
            raise FileNotFoundError(f"urdf_or_path: {str(path)!r} is neither URDF text nor a file")
        return cls(path.read_text(), end_link)

    @classmethod
    def iiwa(cls) -> SerialArm:
        """The shipped 7-DoF KUKA LBR iiwa (``robot_path("kuka_iiwa.urdf")``), flange
        ``lbr_iiwa_link_7``; base at the world origin, joint 1 about world z."""
        return cls(robot_path("kuka_iiwa.urdf").read_text(), IIWA_FLANGE, home=IIWA_HOME)

    def config(self) -> dict:
        return {"urdf": self.urdf, "end_link": self.end_link, "home": self.home.tolist()}

    @property
    def n_joints(self) -> int:
        return self.chain.n_joints

    def _flat(self, q: torch.Tensor) -> torch.Tensor:
        q = as_tensor(q, "q")
        check_last_dim(q, "q", self.n_joints, "one value per joint")
        finite(q, "q")
        return q.reshape(-1, self.n_joints)

    def _frames(self, q: torch.Tensor):
        """Closed-form kinematics of ``q (..., n)``: :class:`~torchmi.robot.rnea.Frames` of the
        flattened batch (batch-last) and the flange orientation ``(3, 3, B)``."""
        from .rnea import _mm, chain_frames

        flat = self._flat(q)
        chain = self.chain_constants(flat)
        frames = chain_frames(flat.t(), chain)
        return frames, _mm(frames.rot[:, :, -1], chain.end_rot)

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """Flange position: ``(..., n)`` -> ``(..., 3)``. Differentiable w.r.t. ``q``."""
        frames, _ = self._frames(q)
        return frames.flange.t().reshape(*q.shape[:-1], 3)

    def pose(self, q: torch.Tensor) -> torch.Tensor:
        """Flange pose ``T = [[R, p], [0, 1]]`` in the base frame: ``(..., n)`` -> ``(..., 4, 4)``.

        ``R``'s columns are the flange's x, y, z axes in world coordinates.
        """
        frames, rot = self._frames(q)
        top = torch.cat((rot, frames.flange[:, None]), 1).permute(2, 0, 1)       # (B, 3, 4)
        bottom = top.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(top.shape[0], 1, 4)
        return torch.cat((top, bottom), 1).reshape(*q.shape[:-1], 4, 4)

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Positions of the root, every joint frame and the end link: ``(..., n + 2, 3)``
        (``n + 1`` when the end link is itself a joint frame). Consecutive points are the
        links' segments for collision checks."""
        frames, _ = self._frames(q)
        o = frames.o
        parts = [torch.zeros_like(o[:, :1]), o]
        if len(self.frame_names) == self.n_joints + 2:
            parts.append(frames.flange[:, None])
        pos = torch.cat(parts, 1).permute(2, 1, 0)
        return pos.reshape(*q.shape[:-1], len(self.frame_names), 3)

    def jacobian(self, q: torch.Tensor, angular: bool = False) -> torch.Tensor:
        """Geometric Jacobian of the flange in the base frame: ``(..., n)`` -> ``(..., 3, n)``
        (``v = J qd``), or with ``angular=True`` ``(..., 6, n)`` (rows ``v``, then ``omega``):
        column ``i`` is ``[z_i x (p - o_i); z_i]`` (joint axis ``z_i`` through ``o_i``)."""
        from .rnea import _cross

        frames, _ = self._frames(q)
        jac = _cross(frames.z, frames.flange[:, None] - frames.o)
        if angular:
            jac = torch.cat((jac, frames.z))
        rows = jac.shape[0]
        return jac.permute(2, 0, 1).reshape(*q.shape[:-1], rows, self.n_joints)

    def ik(self, p: torch.Tensor, axis: torch.Tensor | None = None, **kwargs) -> torch.Tensor:
        """Joint angles that put the flange at ``p`` ``(..., 3)`` (and its z axis along
        ``axis`` ``(..., 3)`` if given): batched damped least squares within the joint limits,
        redundancy resolved towards a posture. See :func:`torchmi.robot.ik.dls_ik` for the
        keyword arguments; returns ``q (..., n)`` (or ``(q, error)`` with ``return_error``)."""
        from .ik import dls_ik
        return dls_ik(self, p, axis=axis, **kwargs)

    def follow(self, path: torch.Tensor, axis: torch.Tensor | None = None,
               q0: torch.Tensor | None = None, n_iter: int = 10, **kwargs
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Joint trajectory along a flange path: ``path (..., T, 3)`` (and ``axis (..., T, 3)``)
        -> ``q (..., T, n)``, per-sample error ``(..., T)``.

        The first sample is solved in full (:meth:`ik` from ``q0``, default the home posture);
        every later one is warm-started from its predecessor with ``n_iter`` DLS iterations,
        so the joint path stays on one branch and costs a few iterations per sample (time is
        the only loop); each sample's first iteration reuses the kinematics its predecessor
        ended on. ``kwargs`` go to :func:`~torchmi.robot.ik.dls_ik`.
        """
        from .ik import _dls_ik

        path = as_tensor(path, "path")
        if path.ndim < 2:
            raise ShapeError(f"path: expected shape (..., T, 3), got {tuple(path.shape)}")
        qs, errs = [], []
        q_prev, start = q0, None
        for k in range(path.shape[-2]):           # warm start along the path: sequential
            a = None if axis is None else axis[..., k, :]
            q_prev, err, start = _dls_ik(self, path[..., k, :], axis=a, q0=q_prev,
                                         n_iter=200 if k == 0 else n_iter, start=start,
                                         **kwargs)
            qs.append(q_prev)
            errs.append(err)
        return torch.stack(qs, -2), torch.stack(errs, -1)
