"""Any serial URDF arm in 3-D via pytorch-kinematics, with PlanarArm's fk/jacobian interface."""

from __future__ import annotations

import os
from pathlib import Path
from xml.etree import ElementTree

import pytorch_kinematics as pk
import torch
from torch import nn

from .._validation import as_tensor, check_finite, check_last_dim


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
    """A serial kinematic chain from URDF text, ending at link ``end_link``.

    Positions are 3-D world coordinates (metres). The chain follows the dtype/device of the
    joint angles it is given (pytorch-kinematics builds its joint origins in float32, so
    float64 FK carries the URDF numbers to about 1e-7 relative).

    Args:
        urdf: URDF XML text.
        end_link: name of the end-effector link.
    """

    def __init__(self, urdf: str, end_link: str) -> None:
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

    def config(self) -> dict:
        return {"urdf": self.urdf, "end_link": self.end_link}

    @property
    def n_joints(self) -> int:
        return self.chain.n_joints

    def _flat(self, q: torch.Tensor) -> torch.Tensor:
        q = as_tensor(q, "q")
        check_last_dim(q, "q", self.n_joints, "one value per joint")
        check_finite(q, "q")
        if self.chain.dtype != q.dtype or str(self.chain.device) != str(q.device):
            self.chain = self.chain.to(dtype=q.dtype, device=q.device)
        return q.reshape(-1, self.n_joints)

    def fk(self, q: torch.Tensor) -> torch.Tensor:
        """End-link position: ``(..., n)`` -> ``(..., 3)``. Differentiable w.r.t. ``q``."""
        flat = self._flat(q)
        pos = self.chain.forward_kinematics(flat).get_matrix()[:, :3, 3]
        return pos.reshape(*q.shape[:-1], 3)

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """Positions of the root, every joint frame and the end link: ``(..., n + 2, 3)``
        (``n + 1`` when the end link is itself a joint frame)."""
        flat = self._flat(q)
        frames = self.chain.forward_kinematics(flat, end_only=False)
        pos = torch.stack([frames[n].get_matrix()[:, :3, 3] for n in self.frame_names], dim=-2)
        return pos.reshape(*q.shape[:-1], len(self.frame_names), 3)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Positional geometric Jacobian of the end link: ``(..., n)`` -> ``(..., 3, n)``."""
        flat = self._flat(q)
        jac = self.chain.jacobian(flat)[:, :3, :]
        return jac.reshape(*q.shape[:-1], 3, self.n_joints)
