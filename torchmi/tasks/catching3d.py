"""Ball catching in 3-D with any serial arm (a :class:`SerialArm`, e.g. the 7-DoF iiwa).

Where the planar task catches the ball where its flight crosses the arm's plane, here the hand (a
cup at the flange, its opening along the flange z axis) may intercept the ball anywhere along the
predicted 3-D flight. One episode, batched over ``n`` throws:

1. ``world.throw(n)`` (MuJoCo, the ground-truth simulator, recorded throws or the imagination);
2. the robot sees the samples with ``t <= observe_time``, predicts the flight
   (:class:`BallRegression` or a fitted :class:`WorldModel`) and chooses the interception: the
   earliest predicted point at least ``min_duration`` after the observation that lies in the
   dexterous workspace (a shell ``r_min <= |p - shoulder| <= r_max`` above ``z_min``);
   the hand's axis there faces the incoming ball, ``a = -v / |v|``;
3. the MoMP plans the hand's path from its rest pose to the interception point, lasting until
   the interception time (stimulus = the interception point). With 3-D position DMPs
   (:func:`serial_catching_momp`) the cup axis turns from its rest direction to ``a`` on the
   way (normalised linear blend in the phase); with :class:`CartesianDMP` primitives
   (``serial_catching_momp(orientation=True)``) the primitives plan the flange orientation
   too, from the rest orientation to the goal :meth:`SerialCatchingTask.catch_orientation`
   (the minimal rotation of the rest pose that points the cup axis along ``a``), and the cup
   axis is the planned quaternion's (``R(q) e_z``);
4. the path becomes a joint reference by warm-started DLS IK (:meth:`SerialArm.follow`: limits,
   null-space posture; position and cup axis, the roll about the cup axis left to the
   posture) and is executed by the body: ``world.body`` (MuJoCo) when the world has
   one, else the task's ``body`` (e.g. a learned :class:`SerialDynamics` self-model in imagined
   trials), else kinematically;
5. reward ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance between the executed hand and the
   ball at the interception time (with ``facing_sigma``, times ``exp(-theta^2 / (2
   facing_sigma^2))`` for the cup's angle ``theta`` to the ball's true incoming direction); 0
   on a collision (whole-arm capsules against 3-D obstacles) or
   an unreachable plan. Throws whose true flight never enters the dexterous workspace after
   ``observe_time + min_duration`` are not catchable (reported, reward 0, not learned from).

:class:`SerialCatchingTask` is a :class:`CatchingTask`: ``run`` and ``practice`` are the planar
task's, so :class:`MentalTraining` drives it unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .._validation import as_tensor, check_finite, check_positive
from ..dmp import quaternion as quat
from ..errors import ShapeError
from ..momp import MoMP
from ..robot import Obstacle, SerialArm, collides
from ..world import BallRegression, BallTrajectories, WorldModel
from .catching import CatchInfo, CatchingTask
from .episode import catch_reward, check_execution


def first_inside(t: Tensor, pos: Tensor, valid: Tensor, centre: Tensor, r_min: float,
                 r_max: float, z_min: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Earliest sample of each flight inside the shell ``r_min <= |p - centre| <= r_max``,
    ``z >= z_min``.

    Args:
        t: ``(T,)`` or ``(n, T)`` sample times; pos ``(n, T, 3)``; valid ``(n, T)`` usable
            samples (e.g. after the earliest reachable time).

    Returns:
        ``point (n, 3)``, ``time (n,)``, ``velocity (n, 3)`` (central differences) and
        ``ok (n,)`` (such a sample exists; the others get the last sample).
    """
    d = (pos - centre).norm(dim=-1)
    inside = valid & (d >= r_min) & (d <= r_max) & (pos[..., 2] >= z_min)
    ok = inside.any(-1)
    T = pos.shape[-2]
    idx = torch.where(ok, inside.to(torch.int8).argmax(-1), torch.full_like(ok, T - 1,
                                                                        dtype=torch.long))
    rows = torch.arange(pos.shape[0], device=pos.device)
    times = t.expand(pos.shape[:-1])
    lo, hi = (idx - 1).clamp(min=0), (idx + 1).clamp(max=T - 1)
    vel = (pos[rows, hi] - pos[rows, lo]) / (times[rows, hi] - times[rows, lo]).clamp_min(
        1e-9)[:, None]
    return pos[rows, idx], times[rows, idx], vel, ok


def _floating_dtype(dtype, name: str) -> torch.dtype | None:
    """``None``, a floating ``torch.dtype`` or its name (``"float32"``) -> the dtype."""
    if isinstance(dtype, str):
        dtype = getattr(torch, dtype, dtype)
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise TypeError(f"{name}: expected None or a floating torch.dtype (e.g. torch.float32, "
                        f"'float32'), got {dtype!r}")
    return dtype


def _true_at(balls: BallTrajectories, time: Tensor) -> Tensor:
    """The flights' positions at ``time (n,)`` (linear interpolation): ``(n, 3)``."""
    times = balls.times
    T = times.shape[-1]
    after = (times <= time[:, None]).sum(-1).clamp(1, T - 1)
    rows = torch.arange(len(balls), device=time.device)
    t0, t1 = times[rows, after - 1], times[rows, after]
    frac = ((time - t0) / (t1 - t0).clamp_min(1e-12)).clamp(0, 1)[:, None]
    return balls.pos[rows, after - 1] * (1 - frac) + balls.pos[rows, after] * frac


class SerialCatchingTask(CatchingTask):
    """Catch balls in 3-D with a :class:`SerialArm` and a MoMP of 3-D position primitives.

    Args:
        arm: the serial arm (its flange carries the cup).
        world: anything with ``throw(n, generator=)``; its ``body`` (if any) executes.
        body: executes the joint references when the world has no ``body`` (a
            :class:`SerialDynamics`, e.g. the learned self-model); None: kinematic execution.
        obstacles: 3-D obstacles (:class:`Sphere`, :class:`Cuboid`) for the whole-arm check.
        observe_time, predictor, reward_sigma, success_threshold, control_dt, phase_step,
            plan_span, min_duration: as in :class:`CatchingTask`.
        rest: ``(n,)`` rest posture (default ``arm.home``); the hand starts at its flange.
        shoulder, r_min, r_max, z_min: the dexterous workspace (default: the second joint's
            origin at ``arm.home``, 0.35-0.8 m, above 0.15 m).
        link_radius: capsule radius of the links for the collision check.
        ik_error: largest accepted IK error along the path (m), else the plan is unreachable.
        facing_sigma: None (default): the reward is the hand-to-ball distance's alone. A
            number (rad): the cup must also face the ball, the reward is multiplied by
            ``exp(-theta^2 / (2 facing_sigma^2))`` with ``theta`` :meth:`facing_error` at the
            interception (a cup turned away does not catch).
        body_dtype: the floating dtype (or its name, ``"float32"``) the task's ``body``
            simulates in; None (default): the plan's (float64). ``torch.float32`` is for imagery
            through a self-model (mental rehearsal needs no float64): the 7-DoF servo simulation
            runs ~1.3x faster, the executed joints stay within ~1e-5 rad of float64's and the
            benchmark's 1,000 imagined catches succeed and fail alike (README, 7-DoF
            benchmark). The planning, IK and reward stay in the plan's dtype; a world's own
            body (MuJoCo) is not affected.
    """

    def __init__(self, arm: SerialArm, world, body=None,
                 obstacles: Obstacle | Sequence[Obstacle] = (), observe_time: float = 0.25,
                 predictor: str | WorldModel = "regression", rest: Tensor | None = None,
                 shoulder: Sequence[float] | None = None, r_min: float = 0.35,
                 r_max: float = 0.8, z_min: float = 0.15, reward_sigma: float = 0.05,
                 success_threshold: float = 0.5, control_dt: float = 0.01,
                 phase_step: float = 0.04, plan_span: float = 1.2, min_duration: float = 0.3,
                 link_radius: float = 0.06, ik_error: float = 1e-3,
                 facing_sigma: float | None = None,
                 body_dtype: torch.dtype | str | None = None) -> None:
        if not isinstance(arm, SerialArm):
            raise TypeError(f"arm: expected a tm.SerialArm, got {type(arm).__name__}")
        if not hasattr(world, "throw"):
            raise TypeError(f"world: expected an object with throw(n, generator=), got "
                            f"{type(world).__name__}")
        if not (predictor == "regression" or isinstance(predictor, WorldModel)):
            raise ValueError(f"predictor: expected 'regression' or a WorldModel, got {predictor!r}")
        self.arm, self.world, self.body = arm, world, body
        self.obstacles = [obstacles] if isinstance(obstacles, Obstacle) else list(obstacles)
        self.observe_time = check_positive(observe_time, "observe_time")
        self.predictor = predictor
        self.rest_q = (arm.home if rest is None else torch.as_tensor(rest)).double()
        with torch.no_grad():
            pose = arm.pose(self.rest_q)
            self.rest = pose[:3, 3]                        # the hand's start (MoMP y0)
            self.rest_axis = pose[:3, 2]
            self.rest_quat = quat.from_matrix(pose[:3, :3])   # its orientation (Cartesian y0)
            sh = (arm.joint_positions(self.rest_q)[2] if shoulder is None
                  else torch.as_tensor(shoulder, dtype=torch.float64))
        self.shoulder = sh
        self.r_min, self.r_max = check_positive(r_min, "r_min"), check_positive(r_max, "r_max")
        if self.r_max <= self.r_min:
            raise ValueError(f"r_max: expected > r_min = {r_min}, got {r_max}")
        self.z_min = float(z_min)
        self.reward_sigma = check_positive(reward_sigma, "reward_sigma")
        self.success_threshold = float(success_threshold)
        self.control_dt = check_positive(control_dt, "control_dt")
        self.phase_step = check_positive(phase_step, "phase_step")
        self.plan_span = check_positive(plan_span, "plan_span")
        self.min_duration = check_positive(min_duration, "min_duration")
        self.link_radius = check_positive(link_radius, "link_radius", allow_zero=True)
        self.ik_error = check_positive(ik_error, "ik_error")
        self.facing_sigma = None if facing_sigma is None else check_positive(facing_sigma,
                                                                             "facing_sigma")
        self.body_dtype = _floating_dtype(body_dtype, "body_dtype")
        self.preselect = False

    # ----------------------------------------------------------------------- perception
    def _workspace(self, like: Tensor) -> dict:
        return {"centre": self.shoulder.to(like), "r_min": self.r_min, "r_max": self.r_max,
                "z_min": self.z_min}

    def predict_catch(self, balls: BallTrajectories
                      ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Predicted interception from the observed part of each flight.

        Returns:
            ``point (n, 3)``, ``time (n,)``, ``axis (n, 3)`` (unit, facing the incoming ball)
            and ``ok (n,)`` (the predicted flight enters the workspace in time).
        """
        times = balls.times
        seen = balls.mask & (times <= self.observe_time + 1e-9)
        T_obs = int(seen.any(0).nonzero().max()) + 1 if bool(seen.any()) else 1
        t_obs, p_obs, m_obs = times[:, :T_obs], balls.pos[:, :T_obs], seen[:, :T_obs]
        horizon = float(balls.end_times.max())
        t_q = torch.arange(self.observe_time, horizon, self.control_dt, dtype=balls.pos.dtype,
                           device=balls.pos.device)
        if self.predictor == "regression":
            pred = BallRegression().to(balls.pos).fit(t_obs, p_obs, m_obs).predict(t_q)
        else:
            pred = self.predictor.predict(t_obs, p_obs, t_q, mask=m_obs)
        valid = (t_q >= self.observe_time + self.min_duration).expand(pred.shape[:-1])
        point, time, vel, ok = first_inside(t_q, pred, valid, **self._workspace(pred))
        axis = -vel / vel.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return point, time, axis, ok

    def catch_orientation(self, axis: Tensor) -> Tensor:
        """The flange orientation that points the cup along ``axis`` (..., 3) (unit):
        ``between(rest_axis, axis) * q_rest`` (..., 4), the rest orientation turned by the
        minimal rotation taking the rest cup axis onto ``axis``; so the free roll about the cup
        axis is chosen consistently (no turn about it) and ``R(q) e_z = axis``."""
        rest_q = self.rest_quat.to(axis)
        return quat.multiply(quat.between(self.rest_axis.to(axis), axis), rest_q)

    def facing_error(self, balls: BallTrajectories, time: Tensor, q: Tensor) -> Tensor:
        """Angle (rad) between the cup axis of the arm at ``q (n, n_joints)`` and the direction
        the ball truly comes from at ``time (n,)``, ``-v / |v|`` with ``v`` the central difference
        of the true flight over ``+-control_dt``: ``(n,)``."""
        h = self.control_dt
        v = (_true_at(balls, time + h) - _true_at(balls, time - h)) / (2 * h)
        come = -v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        cup = self.arm.pose(q)[..., :3, 2]
        return torch.acos((cup * come).sum(-1).clamp(-1.0, 1.0))

    def true_catch(self, balls: BallTrajectories) -> tuple[Tensor, Tensor, Tensor]:
        """First true sample inside the workspace in time: ``point (n, 3)``, ``time (n,)``,
        ``catchable (n,)``."""
        valid = balls.mask & (balls.times >= self.observe_time + self.min_duration)
        point, time, _, ok = first_inside(balls.times, balls.pos, valid,
                                          **self._workspace(balls.pos))
        return point, time, ok

    # ------------------------------------------------------------------------- episodes
    def _execute(self, q_ref: Tensor, dt: Tensor) -> Tensor:
        """The executed joints ``(n, T, n_joints)`` of the references ``q_ref`` sampled every
        ``dt (n,)``: the world's body, else the task's (in :attr:`body_dtype`), else
        kinematic (``q = q_ref``)."""
        body = getattr(self.world, "body", None)
        dtype = q_ref.dtype
        if body is None:
            body, dtype = self.body, self.body_dtype or q_ref.dtype
        if body is None:
            return q_ref
        low = q_ref.to(dtype)                          # (a no-op in the plan's dtype)
        q = body.simulate(low, dt.to(dtype), q0=low[:, 0])[0]
        return check_execution(q).to(q_ref.dtype)

    def _episodes(self, policy: MoMP, balls: BallTrajectories, generator, explore: bool
                  ) -> tuple[Tensor, CatchInfo]:
        n = len(balls)
        ref = policy.stimuli
        point, t_pred, axis, pred_ok = self.predict_catch(balls)
        _, _, catchable = self.true_catch(balls)
        t0 = self.observe_time
        rest = self.rest.to(ref)
        goal = torch.where(pred_ok[:, None], point, rest.expand(n, 3))
        tau = torch.where(pred_ok, t_pred - t0, torch.full_like(t_pred, self.min_duration))
        tau = tau.clamp_min(self.min_duration)
        eps = policy.explore(goal, generator=generator) if explore else None
        # one shared normalised-time grid s = (t - t0) / tau (DMPs from rest: y(t; tau) =
        # y(t / tau; 1)); the interception is at s = 1
        n_steps = int(round(self.plan_span / self.phase_step)) + 1
        one = torch.ones((), dtype=tau.dtype, device=tau.device)
        if getattr(policy, "cartesian", False):
            # poses: the planned orientation gives the cup axis (a bad prediction plans rest)
            rest_q = self.rest_quat.to(ref)
            q_goal = torch.where(pred_ok[:, None], self.catch_orientation(axis),
                                 rest_q.expand(n, 4))
            plan = policy.plan(goal, torch.cat([rest, rest_q]), torch.cat([goal, q_goal], -1),
                               one, n_steps=n_steps, dt=self.phase_step, eps=eps)
            z = torch.zeros(3, dtype=ref.dtype, device=ref.device)
            z[2] = 1.0
            orientation = plan.movement.q                                  # (n, T, 4)
            cup = quat.rotate(orientation, z)                              # (n, T, 3)
        else:
            plan = policy.plan(goal, rest, goal, one, n_steps=n_steps, dt=self.phase_step,
                               eps=eps)
            s = (torch.arange(n_steps, dtype=ref.dtype, device=ref.device) * self.phase_step)
            blend = s.clamp(max=1.0)[:, None]
            cup = (1 - blend) * self.rest_axis.to(ref) + blend * axis[:, None, :]
            cup = cup / cup.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            orientation = None
        movement, shares = plan.movement.y, plan.gate                    # (n, T, 3), (n, K)
        q_ref, err = self.arm.follow(movement, axis=cup, q0=self.rest_q.to(ref))
        unreachable = ~pred_ok | (err.amax(-1) > self.ik_error)
        q = self._execute(q_ref, self.phase_step * tau)
        collided = collides(self.arm, q, self.obstacles, link_radius=self.link_radius) \
            if self.obstacles else torch.zeros(n, dtype=torch.bool, device=ref.device)
        k_catch = int(round(1.0 / self.phase_step))
        hand = self.arm.fk(q[:, k_catch])
        ball = _true_at(balls, t0 + tau)
        reward, distance = catch_reward(hand, ball, catchable & ~collided & ~unreachable,
                                        self.reward_sigma, catchable)
        if self.facing_sigma is not None:
            angle = self.facing_error(balls, t0 + tau, q[:, k_catch])
            reward = reward * torch.exp(-0.5 * (angle / self.facing_sigma) ** 2)
        info = CatchInfo(balls=balls, catchable=catchable, stimulus=goal, predicted_point=point,
                         predicted_time=t_pred, true_point=ball, true_time=t0 + tau, hand=hand,
                         distance=distance, collided=collided, unreachable=unreachable,
                         success=catchable & (reward > self.success_threshold), tau=tau, eps=eps,
                         shares=shares, chosen=None, variation=None, movement=movement, q=q,
                         q_ref=q_ref, orientation=orientation)
        return reward, info


def serial_catching_momp(task: SerialCatchingTask, balls: BallTrajectories | None,
                         n_primitives: int = 4, n_basis: int = 10, bandwidth: float = 0.25,
                         weight_std: float | None = None, offset_std: float = 0.02,
                         orientation: bool = False, demos: Tensor | None = None,
                         formulation: str = "auto", **momp_kwargs) -> MoMP:
    """A MoMP of ``n_primitives`` task-space primitives for ``task``, before any practice.

    Each primitive imitates a minimum-jerk straight reach ``s(u) = 10u^3 - 15u^4 + 6u^5`` from
    the hand's rest position to one stimulus; the stimuli are the predicted interception points
    of the first catchable throws of ``balls`` (e.g. a few demonstration throws), so the gate
    covers where balls will be caught.

    ``orientation=False``: 3-D position DMPs (``formulation="auto"``: Ijspeert's form for these
    reaches; the cup axis is blended by the task), ``weight_std`` default 20 (0.05 with
    ``formulation="hoffmann"``, the Cartesian primitives' position form: see below).
    ``orientation=True``: :class:`CartesianDMP` primitives (position + unit quaternion); the
    demonstrated orientation turns with the same profile from the rest orientation ``q_r`` to
    the throw's catch orientation ``q_g = task.catch_orientation(a)`` (cup facing the predicted
    ball), ``q(u) = exp(s(u) r / 2) q_r`` with ``r = 2 log(q_g q_r^*)`` (the geodesic), and the
    MoMP learns orientation goal offsets by default (``learn_orientation_offsets=True``,
    ``orientation_std`` 0.1 rad; override through ``momp_kwargs``). Their weights are in
    Hoffmann's form (metres and radians, forcing ``K phi.w``), so ``weight_std`` defaults to
    0.05: the forcing noise ``K 0.05 = 7.8`` that 20 Ijspeert units give a 0.4 m reach
    (``20 x 0.4 = 8``; ``K = alpha_z beta_z = 156``).

    ``demos``: recorded hand paths instead of the minimum-jerk reaches, one per primitive,
    ``(K, T, 7)`` poses ``[x, y, z, qw, qx, qy, qz]`` (``orientation=True``) or ``(K, T, 3)``
    positions, sampled uniformly in normalised time from the start (``s = 0``) to the
    interception (``s = 1``); the stimuli are their final positions and ``balls`` is not used
    (may be None).
    """
    if demos is None:
        if balls is None:
            raise ValueError("balls: required (demonstration throws) when no demos are given")
        point, _, axis, ok = task.predict_catch(balls)
        stimuli = point[ok][:n_primitives]
        if stimuli.shape[0] == 0:
            raise ValueError("balls: no throw's predicted flight enters the task's workspace")
        T = 101
        s = torch.linspace(0.0, 1.0, T, dtype=stimuli.dtype)[:, None]
        mj = 10 * s**3 - 15 * s**4 + 6 * s**5
        rest = task.rest.to(stimuli)
        path = rest + mj * (stimuli[:, None, :] - rest)                 # (K, T, 3)
        if orientation:
            rest_q = task.rest_quat.to(stimuli)
            turn = quat.rotation_error(task.catch_orientation(axis[ok][:n_primitives]), rest_q)
            q = quat.multiply(quat.exp(0.5 * mj * turn[:, None, :]), rest_q)  # (K, T, 4)
            path = torch.cat([path, q], -1)
    else:
        width = 7 if orientation else 3
        path = check_finite(as_tensor(demos, "demos", dtype=torch.float64), "demos")
        if path.ndim != 3 or path.shape[-1] != width or path.shape[1] < 3:
            raise ShapeError(f"demos: expected hand paths (K, T >= 3, {width}) "
                             f"({'poses' if orientation else 'positions'}), got shape "
                             f"{tuple(path.shape)}")
        stimuli = path[:, -1, :3]
    K, T = path.shape[:2]
    if orientation:
        from ..dmp import CartesianDMP

        prims = CartesianDMP(n_basis, batch_shape=(K,)).to(stimuli.dtype)
        prims.imitate(path, dt=1.0 / (T - 1))
        momp_kwargs = {"learn_orientation_offsets": True, **momp_kwargs}
        weight_std = 0.05 if weight_std is None else weight_std
    else:
        from ..dmp import DMP

        prims = DMP(3, n_basis, batch_shape=(K,), formulation=formulation).to(stimuli.dtype)
        prims.imitate(path, dt=1.0 / (T - 1))
        if weight_std is None:
            weight_std = 0.05 if formulation == "hoffmann" else 20.0
    momp = MoMP(prims, stimuli, bandwidth, weight_std=weight_std, offset_std=offset_std,
                **momp_kwargs)
    # one dtype for the whole module (PoWER memory included), so tm.load restores it exactly;
    # the position-only MoMP keeps its float32 PoWER memory (unchanged results)
    return momp.to(stimuli.dtype) if orientation else momp
