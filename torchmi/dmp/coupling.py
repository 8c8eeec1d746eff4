"""Coupling terms: additive accelerations in the transformation system, and their integrator.

A coupling term ``C(t, y, yd) -> (..., D)`` (m/s^2) is added to the DMP's acceleration

    ydd = (alpha_z (beta_z (g - y) - tau yd) + F(x)) / tau^2 + C(t, y, yd)

(Ijspeert et al. 2013, section 3.3). It depends on the state, so the closed-form response of
:mod:`torchmi.dmp._response` no longer applies: :func:`integrate` steps the system with the
classical Runge-Kutta scheme on a grid finer than the output grid (the forcing ``F`` is still
evaluated in closed form on that grid). Everything stays batched and differentiable.

Obstacle avoidance (:class:`ObstacleAvoidance`):

* ``"potential"``: the gradient of a repulsive potential of the signed distance ``d`` to the
  surface of a :class:`torchmi.Circle` / :class:`torchmi.Box` (Khatib 1986; Park et al. 2008),
  ``U(d) = gain / 2 (1 / d - 1 / d0)^2`` for ``d < d0``, so ``C = gain (1/d - 1/d0) / d^2 grad d``.
* ``"steering"``: the steering angle of Hoffmann et al. (2009) around the obstacle's centre,
  ``C = gain R(pi/2) yd phi exp(-beta |phi|)`` with ``phi`` the angle between ``yd`` and the
  direction to the obstacle (planar, 2-D).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch

from .._validation import check_int, check_positive
from ..errors import ShapeError
from .trajectory import Trajectory

#: Runge-Kutta sub-steps are at most this fraction of ``tau / max(n_basis, alpha_z)`` long (the
#: basis spacing and the transformation system's time constant, both in normalised time)
STEP_FRACTION = 0.1

Coupling = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


def substeps(dt: float, tau: torch.Tensor, n_basis: int, alpha_z: float) -> int:
    """Number ``r`` of integration sub-steps per output step ``dt`` (seconds)."""
    h_max = STEP_FRACTION * float(tau.detach().min()) / max(n_basis, alpha_z, 1.0)
    return max(1, math.ceil(dt / h_max))


def forcing_on_grid(primitive, weights: torch.Tensor, coef: torch.Tensor, tau: torch.Tensor,
                    t: torch.Tensor) -> torch.Tensor:
    """The forcing ``F`` (..., M, D) of a DMP at times ``t`` (M,) in seconds.

    ``F = A (phi . w) + gate b`` with ``A`` and ``b`` read from the primitive's response
    coefficients ``[g, e0, z0, A^T, b]`` (see ``LinearPrimitive._stack_coefficients``).
    """
    n, d = primitive.n_basis, primitive.n_dims
    u = primitive._forcing(t / tau[..., None])  # (..., M, N + 1)
    learned = u[..., :n] @ weights.transpose(-1, -2)  # (..., M, D)
    a_t, b = coef[..., 3:3 + d, :], coef[..., 3 + d, :]
    return learned @ a_t + u[..., n:] * b[..., None, :]


def coupled_rollout(primitive, y0, yd0, goal, tau, n_steps: int | None, dt: float | None,
                    coupling: Coupling) -> Trajectory:
    """``DMP.rollout(..., coupling=)``: the rollout's defaults and checks, then
    :func:`integrate`."""
    if not callable(coupling):
        raise TypeError(f"coupling: expected a callable C(t, y, yd), got "
                        f"{type(coupling).__name__}")
    y0 = primitive._as_vec(y0, "y0", primitive.demo_y0)
    yd0 = primitive._as_vec(yd0, "yd0", torch.zeros_like(primitive.demo_y0))
    goal = primitive._as_vec(goal, "goal", primitive.demo_goal)
    tau = primitive._as_tau(tau)
    dt = float(primitive.dt) if dt is None else check_positive(dt, "dt")
    if n_steps is None:
        n_steps = int(round(float(tau.detach().max()) / dt)) + 1
    n_steps = check_int(n_steps, "n_steps", minimum=2)
    shape = torch.broadcast_shapes(y0.shape, yd0.shape, goal.shape,
                                   (*tau.shape, y0.shape[-1]),
                                   (*primitive.batch_shape, primitive.n_dims))
    y0, yd0, goal = (v.expand(shape) for v in (y0, yd0, goal))
    return integrate(primitive, y0, yd0, goal, tau.expand(shape[:-1]), n_steps, dt,
                     coupling=coupling)


def integrate(primitive, y0: torch.Tensor, yd0: torch.Tensor, goal: torch.Tensor,
              tau: torch.Tensor, n_steps: int, dt: float, coupling: Coupling | None = None,
              new_goal: torch.Tensor | None = None, switch_time: float | None = None,
              weights: torch.Tensor | None = None) -> Trajectory:
    """Runge-Kutta (RK4) rollout of a DMP's transformation system with a coupling term.

    Args:
        primitive: a :class:`torchmi.DMP` (its forcing and gains are used).
        y0, yd0, goal: (..., D) start, start velocity (units/s) and goal.
        tau: (...,) durations in seconds.
        n_steps, dt: output samples ``t_k = k dt``.
        coupling: ``C(t, y, yd)`` -> (..., D) additional acceleration, or None.
        new_goal, switch_time: the goal jumps to ``new_goal`` (..., D) at ``switch_time`` seconds
            (goal switching; the state stays continuous).
        weights: (..., D, N) forcing weights; default the primitive's.

    Returns a :class:`Trajectory` ``(..., T, D)``; with ``coupling=None`` and no switch it equals
    the closed-form rollout up to the integration error (4th order in the sub-step).
    """
    w = primitive.weights if weights is None else weights
    az, bz = primitive.alpha_z, primitive.beta_z
    r = substeps(dt, tau, primitive.n_basis, primitive.alpha_z)
    h = dt / r
    n_half = 2 * r * (n_steps - 1) + 1
    t_fine = torch.arange(n_half, dtype=y0.dtype, device=y0.device) * (0.5 * h)
    coef = primitive._coefficients(y0, yd0, goal, tau)
    force = forcing_on_grid(primitive, w, coef, tau, t_fine)
    goal_t = goal[..., None, :].expand(*force.shape[:-2], 1, goal.shape[-1])
    if new_goal is not None:
        coef2 = primitive._coefficients(y0, yd0, new_goal, tau)
        force2 = forcing_on_grid(primitive, w, coef2, tau, t_fine)
        after = (t_fine >= switch_time)[:, None]
        force, force2 = torch.broadcast_tensors(force, force2)
        force = torch.where(after, force2, force)
        goal_t = torch.where(after, new_goal[..., None, :], goal[..., None, :])
    tau_ = tau[..., None]

    def deriv(j: int, state: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        y, yd = state
        g = goal_t[..., min(j, goal_t.shape[-2] - 1), :]
        a = (az * (bz * (g - y) - tau_ * yd) + force[..., j, :]) / tau_ ** 2
        if coupling is not None:
            a = a + coupling(t_fine[j], y, yd)
        return yd, a

    state = tuple(torch.broadcast_tensors(y0, yd0, force[..., 0, :])[:2])
    (y, yd), (_, ydd) = rk4(deriv, state, n_steps, r, h)
    t = torch.arange(n_steps, dtype=y0.dtype, device=y0.device) * dt
    return Trajectory(t=t, y=y, yd=yd, ydd=ydd)


def rk4(deriv: Callable, state: tuple[torch.Tensor, ...], n_steps: int, r: int, h: float
        ) -> tuple[tuple[torch.Tensor, ...], tuple[torch.Tensor, ...]]:
    """Classical Runge-Kutta of ``dx/dt = deriv(j, x)``, ``r`` steps of ``h`` per output sample.

    ``deriv(j, x)`` gets the index ``j`` of the half-step grid ``t_j = j h / 2`` (time-varying
    inputs are tabulated there) and a tuple of tensors; returns the states and their derivatives
    at the ``n_steps`` output samples, each stacked along dim -2.
    """
    states, derivs = [state], [deriv(0, state)]
    x = state
    for k in range(n_steps - 1):
        for i in range(r):
            j = 2 * (k * r + i)
            k1 = derivs[-1] if i == 0 else deriv(j, x)
            k2 = deriv(j + 1, tuple(a + 0.5 * h * b for a, b in zip(x, k1, strict=True)))
            k3 = deriv(j + 1, tuple(a + 0.5 * h * b for a, b in zip(x, k2, strict=True)))
            k4 = deriv(j + 2, tuple(a + h * b for a, b in zip(x, k3, strict=True)))
            x = tuple(a + h / 6.0 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
                      for a, b1, b2, b3, b4 in zip(x, k1, k2, k3, k4, strict=True))
        states.append(x)
        derivs.append(deriv(2 * r * (k + 1), x))
    return (tuple(torch.stack(v, -2) for v in zip(*states, strict=True)),
            tuple(torch.stack(v, -2) for v in zip(*derivs, strict=True)))


# --------------------------------------------------------------------------- obstacles
def distance_gradient(obstacle, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance ``d`` (..., K) of points ``p`` (..., 2) to each of an obstacle's ``K``
    shapes (``obstacle.sdf``) and its gradient ``grad d`` (..., K, 2), in closed form.

    Circle: ``grad d = (p - c) / |p - c|``. Box (centre ``m``, half-size ``h``,
    ``q = |p - m| - h``):
    ``sign(p - m) max(q, 0) / |max(q, 0)|`` outside, the normal of the nearest face inside.
    """
    d = obstacle.sdf(p)
    if hasattr(obstacle, "radius"):
        diff = p[..., None, :] - obstacle.center.to(p)
        return d, diff / torch.linalg.vector_norm(diff, dim=-1, keepdim=True).clamp_min(1e-12)
    low, high = obstacle.low.to(p), obstacle.high.to(p)
    rel = p[..., None, :] - 0.5 * (low + high)
    q = rel.abs() - 0.5 * (high - low)
    outside = q.clamp_min(0.0)
    out_norm = torch.linalg.vector_norm(outside, dim=-1, keepdim=True)
    sign = torch.where(rel < 0, -torch.ones_like(rel), torch.ones_like(rel))
    grad_out = sign * outside / out_norm.clamp_min(1e-12)
    grad_in = sign * torch.nn.functional.one_hot(q.argmax(-1), 2).to(p)
    return d, torch.where(out_norm > 0, grad_out, grad_in)


def _centres(obstacle, like: torch.Tensor) -> torch.Tensor:
    """(K, 2) centres of an obstacle's shapes."""
    if hasattr(obstacle, "radius"):
        return obstacle.center.to(like)
    return 0.5 * (obstacle.low + obstacle.high).to(like)


class ObstacleAvoidance:
    """Coupling term that steers a planar DMP around :class:`torchmi.Circle`/:class:`torchmi.Box`.

    Args:
        obstacles: sequence of ``tm.Circle`` / ``tm.Box`` (2-D).
        kind: ``"potential"`` (repulsive potential of the signed distance, differentiable in the
            state and the obstacle) or ``"steering"`` (Hoffmann et al. 2009 steering angle
            around each obstacle's centre).
        gain: strength (``eta`` of the potential, m^3/s^2; ``gamma`` of the steering angle, 1/s).
        distance: ``d0``, the potential's range in metres (no force beyond it).
        beta: the steering angle's decay ``exp(-beta |phi|)``.
        dims: which two coordinates of ``y`` are the obstacles' plane (default the first two).

    Called as ``C(t, y, yd)`` with ``y``, ``yd`` (..., D); returns (..., D).
    """

    KINDS = ("potential", "steering")

    def __init__(self, obstacles: Sequence, kind: str = "potential", gain: float | None = None,
                 distance: float = 0.3, beta: float = 20.0 / math.pi,
                 dims: tuple[int, int] = (0, 1)) -> None:
        if kind not in self.KINDS:
            raise ValueError(f"kind: expected one of {self.KINDS}, got {kind!r}")
        self.obstacles = list(obstacles)
        for ob in self.obstacles:
            if not (hasattr(ob, "radius") or hasattr(ob, "low")):
                raise TypeError(f"obstacles: expected tm.Circle or tm.Box, got {type(ob).__name__}")
        self.kind = kind
        default = 0.05 if kind == "potential" else 1000.0
        self.gain = check_positive(default if gain is None else gain, "gain")
        self.distance = check_positive(distance, "distance")
        self.beta = check_positive(beta, "beta")
        if len(dims) != 2:
            raise ShapeError(f"dims: expected two coordinate indices, got {dims!r}")
        self.dims = (check_int(dims[0], "dims", minimum=0), check_int(dims[1], "dims", minimum=0))

    def __call__(self, t: torch.Tensor, y: torch.Tensor, yd: torch.Tensor) -> torch.Tensor:
        p, v = y[..., list(self.dims)], yd[..., list(self.dims)]
        acc = torch.zeros_like(p)
        for ob in self.obstacles:  # a handful of obstacles, not samples
            acc = acc + (self._potential(ob, p) if self.kind == "potential"
                         else self._steering(ob, p, v))
        out = torch.zeros_like(y)
        return out.index_copy(-1, torch.tensor(self.dims, device=y.device), acc)

    def _potential(self, ob, p: torch.Tensor) -> torch.Tensor:
        d, grad = distance_gradient(ob, p)
        d = d.clamp_min(1e-3)  # inside or on the surface: the strongest push, finite
        mag = torch.where(d < self.distance,
                          self.gain * (1.0 / d - 1.0 / self.distance) / d ** 2,
                          torch.zeros_like(d))
        return (mag[..., None] * grad).sum(-2)

    def _steering(self, ob, p: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        to_ob = _centres(ob, p) - p[..., None, :]  # (..., K, 2)
        v = v[..., None, :]
        speed = torch.linalg.vector_norm(v, dim=-1)
        cross = v[..., 0] * to_ob[..., 1] - v[..., 1] * to_ob[..., 0]
        phi = torch.atan2(cross, (v * to_ob).sum(-1))  # signed angle from v to the obstacle
        # rotate v by -90 deg (away from an obstacle on the left) or +90 deg (on the right)
        rot = torch.stack([v[..., 1], -v[..., 0]], -1) * torch.sign(phi)[..., None]
        gate = (speed > 1e-9).to(p)
        mag = phi.abs() * torch.exp(-self.beta * phi.abs()) * gate
        return self.gain * (rot * mag[..., None]).sum(-2)


class ArmObstacleAvoidance:
    """Coupling term that keeps a planar arm's *links* off obstacles while its hand follows a DMP.

    The hand target ``y`` (the DMP's state, arm-plane coordinates) is mapped to joint angles by
    the arm's inverse kinematics (``elbow`` branch; points outside the reachable annulus are first
    projected radially into it), the links' segment distances ``d_lk`` to every obstacle shape
    are evaluated, and the hand is pushed down the gradient of the repulsive potential
    ``U(y) = sum_{l,k} gain / 2 (1 / d_lk - 1 / d0)^2`` (``d_lk < d0``), ``C = -grad_y U``, by
    automatic differentiation through IK and kinematics (Khatib 1986, with the arm in the loop).

    Args:
        arm: a two-link :class:`torchmi.PlanarArm` (closed-form, differentiable IK).
        obstacles: sequence of ``tm.Circle`` / ``tm.Box``.
        gain, distance: ``eta`` and ``d0`` of the potential.
        elbow: the IK branch the movement is executed with.
        max_accel: the push saturates smoothly at this magnitude (``a tanh(|g| / a) g / |g|``).

    The returned acceleration is detached (the rollout is not differentiated through it).
    """

    def __init__(self, arm, obstacles: Sequence, gain: float = 0.005, distance: float = 0.2,
                 elbow: str = "down", max_accel: float = 20.0) -> None:
        self.arm = arm
        self.max_accel = check_positive(max_accel, "max_accel")
        self.obstacles = list(obstacles)
        self.gain = check_positive(gain, "gain")
        self.distance = check_positive(distance, "distance")
        self.elbow = elbow

    def __call__(self, t: torch.Tensor, y: torch.Tensor, yd: torch.Tensor) -> torch.Tensor:
        with torch.enable_grad():
            p = y.detach().requires_grad_(True)
            base = self.arm.base.to(p)
            d = p - base
            r = torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
            r_min, r_max = self.arm.reach
            margin = 1e-6 * max(r_max, 1.0)
            inside = base + d / r * r.clamp(r_min + margin, r_max - margin)
            joints = self.arm.joint_positions(self.arm.ik(inside, elbow=self.elbow))
            a, b = joints[..., :-1, :], joints[..., 1:, :]
            energy = torch.zeros((), dtype=p.dtype, device=p.device)
            for ob in self.obstacles:  # a handful of obstacles
                dist = ob.segment_distance(a, b).clamp_min(1e-3)  # (..., links, K)
                u = torch.where(dist < self.distance,
                                0.5 * self.gain * (1.0 / dist - 1.0 / self.distance) ** 2,
                                torch.zeros_like(dist))
                energy = energy + u.sum()
            grad = torch.autograd.grad(energy, p)[0]
        # saturate smoothly at max_accel: near contact the potential's gradient is unbounded
        norm = torch.linalg.vector_norm(grad, dim=-1, keepdim=True)
        scale = self.max_accel * torch.tanh(norm / self.max_accel) / norm.clamp_min(1e-12)
        return -grad * scale


__all__ = ["ArmObstacleAvoidance", "Coupling", "ObstacleAvoidance", "coupled_rollout",
           "distance_gradient", "integrate", "rk4"]
