"""Ready-made pieces of the catching experiment: the arm, its primitives and an obstacle scene."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from .._validation import (
    as_tensor,
    check_finite,
    check_int,
    check_last_dim,
    check_ndim,
    check_positive,
)
from ..dmp import DMP, FinalVelocityDMP
from ..dmp.examples import REACHING_NAMES, reaching_demos
from ..momp import MoMP
from ..robot import Circle, PlanarArm

#: End-effector rest position of the default scene (arm coordinates: world x, world z).
REST = (1.2, 0.3)


def default_arm() -> PlanarArm:
    """The seed's planar 2-link arm (§5.4.3) with links 1.0 m and 0.8 m (reach 0.2-1.8 m)."""
    return PlanarArm((1.0, 0.8))


def obstacle_scene() -> list[Circle]:
    """One round obstacle (centre (0.6, 0.9), radius 0.1 m) between the rest pose and the upper
    part of the workspace: it blocks the straight path to many catch points, and often the links,
    so choosing among the primitives matters (seed §5.4.1)."""
    return [Circle(torch.tensor([[0.6, 0.9]]), torch.tensor([0.1]))]


def catch_stimuli(radius: float = 1.05, angles_deg: Sequence[float] = (40.0, 90.0, 140.0)
                  ) -> torch.Tensor:
    """Catch points ``(G, 2)`` on an arc around the arm base, where primitives are demonstrated."""
    a = torch.deg2rad(torch.tensor([float(v) for v in angles_deg]))
    return torch.stack([radius * torch.cos(a), radius * torch.sin(a)], dim=-1)


def catching_momp(rest: Sequence[float] = REST, stimuli: torch.Tensor | None = None,
                  n_basis: int = 20, bandwidth: float = 0.4, bump: float = 0.3,
                  wave_amplitude: float = 0.1, n_waves: int = 2, weight_std: float | None = None,
                  offset_std: float = 0.03, final_velocity: bool = False,
                  **momp_kwargs) -> MoMP:
    """A MoMP of the three demonstration shapes (sine, parabolic, linear; seed Fig. 5.14) imitated
    towards each of ``G`` catch points: ``K = 3 G`` primitives in one batched DMP.

    The DMPs use the seed's feature scaling (shape-preserving generalisation, §5.3.1), so each
    shape rotates and scales towards whatever catch point it is sent to. The stimulus of each
    primitive is the catch point it was demonstrated for.

    Args:
        rest: start of every demonstration (the arm's rest position).
        stimuli: ``(G, 2)`` demonstration goals; default :func:`catch_stimuli`.
        n_basis: basis functions per DMP.
        bandwidth: the gate's kernel width (m).
        bump, wave_amplitude, n_waves: shape of the parabolic and sine demonstrations.
        weight_std, offset_std: initial PoWER exploration of weights and goal offsets
            (``weight_std`` default 5 for the feature-scaled DMPs, 0.04 for final-velocity
            ones: Hoffmann's weights are in other units; both then perturb the planned paths
            by ~2 mm through the weights, and by ``offset_std`` through the goals).
        final_velocity: :class:`torchmi.FinalVelocityDMP` primitives (Hoffmann's form, no
            feature scaling: each shape is imitated towards each catch point) that can pass
            the catch point with a prescribed velocity (``CatchingTask(velocity_match=...)``).
        **momp_kwargs: passed on to :class:`MoMP` (``kappa``, ``xi``, ``memory`` ...).
    """
    goals = catch_stimuli() if stimuli is None else check_finite(as_tensor(stimuli, "stimuli"),
                                                                 "stimuli")
    check_ndim(goals, "stimuli", (2,), "(G, 2) catch points")
    check_last_dim(goals, "stimuli", 2, "arm-plane catch points (world x, world z)")
    rest = check_finite(as_tensor(rest, "rest"), "rest")
    check_ndim(rest, "rest", (1,), "(2,) arm-plane point")
    check_last_dim(rest, "rest", 2, "arm-plane point (world x, world z)")
    check_positive(bandwidth, "bandwidth")
    check_int(n_basis, "n_basis")
    shape = {"T": 201, "duration": 1.0, "bump": bump, "wave_amplitude": wave_amplitude,
             "n_waves": n_waves}
    if final_velocity:
        # no feature scaling: every shape demonstrated towards every catch point
        demos = [reaching_demos(start=tuple(rest.tolist()), goal=tuple(g.tolist()), **shape)
                 for g in goals]  # G demonstration sets
        t, y = demos[0][0], torch.cat([d for _, d in demos])           # (G * 3, T, 2)
        dmp = FinalVelocityDMP(2, n_basis, batch_shape=(y.shape[0],))
    else:
        # With feature scaling a primitive rolled out to any goal is its demonstration rotated
        # and scaled, so one demonstration per shape serves every stimulus: imitate it per copy.
        t, demo = reaching_demos(start=tuple(rest.tolist()), goal=tuple(goals.mean(0).tolist()),
                                 **shape)
        y = demo.repeat(len(goals), 1, 1)                               # (G * 3, T, 2)
        dmp = DMP(2, n_basis, feature_scaling=True, batch_shape=(y.shape[0],))
    dmp.imitate(y, dt=float(t[1] - t[0]), method="lstsq")  # the fit the catching results used
    if weight_std is None:
        weight_std = 0.04 if final_velocity else 5.0
    stim = goals.repeat_interleave(len(REACHING_NAMES), dim=0).to(y)
    return MoMP(dmp, stim, bandwidth, weight_std=weight_std, offset_std=offset_std,
                **momp_kwargs)


def primitive_names(momp: MoMP) -> list[str]:
    """Human-readable names (shape @ stimulus angle) of a :func:`catching_momp`'s primitives."""
    out = []
    for k, s in enumerate(momp.stimuli.tolist()):
        angle = math.degrees(math.atan2(s[1], s[0]))
        out.append(f"{REACHING_NAMES[k % len(REACHING_NAMES)]}@{angle:.0f}deg")
    return out
