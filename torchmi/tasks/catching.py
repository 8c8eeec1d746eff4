"""The ball-catching task (seed §4.2.2, §5.4): observe a throw, predict, plan, execute, reward.

Geometry (DESIGN.md): balls fly in 3-D (world frame, z up); the planar arm works in the vertical
plane ``y = 0`` with its base at the origin, and its 2-D coordinates are (world x, world z). A ball
is caught where its flight crosses that plane, at the crossing time.

One episode, batched over ``n`` throws:

1. ``world.throw(n)`` (physical world, recorded throws or :class:`torchmi.Imagination`);
2. the robot sees the samples with ``t <= observe_time`` and predicts where and when the flight
   crosses the plane: with what it learned, a fitted :class:`torchmi.WorldModel` (the documented
   way; :class:`torchmi.MentalTraining` perceives through its world model), or a
   :class:`torchmi.BallRegression` fitted afresh to each flight (the seed's free quadratic by
   default, or ``BallRegression(gravity=...)`` with a known acceleration);
3. the MoMP plans a movement from the arm's rest position to the predicted catch point, lasting
   until the predicted catch time (stimulus = predicted catch point);
4. with ``preselect=True`` every primitive is first rolled out "in the mind" through the arm's
   kinematics; those that collide or leave the reachable set are discarded and the shortest
   remaining one is executed (seed §5.4.2, Fig. 5.15);
5. the movement is converted to joint space with the arm's IK; with a ``body`` (e.g.
   :class:`torchmi.ArmDynamics`) that joint reference is executed by the body's servo and
   dynamics, and everything after uses the *executed* joint trajectory; it is checked for
   collisions;
6. reward :func:`catch_reward` ``exp(-d^2 / (2 sigma^2))`` with ``d`` the distance between the
   end effector and the ball at the true crossing time; 0 on a collision or an unreachable plan.
   Arriving late is a miss by construction: at the crossing time a late arm is still on its way.

Throws whose true flight never crosses the reachable part of the plane (after the observation
window) are reported in ``info.catchable`` and get reward 0; they are not the policy's failures,
so success rates and learning use only the catchable ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .. import _rowwise as rowwise
from .._validation import (
    as_tensor,
    check_choice,
    check_finite,
    check_generator,
    check_int,
    check_positive,
    check_real,
    check_seconds,
)
from ..dmp import FinalVelocityDMP
from ..momp import MoMP
from ..momp.gradient import GradientLearner
from ..robot import Obstacle, PlanarArm, collides, path_length
from ..robot.collision import links_collide
from ..robot.dynamics import check_body
from ..world import BallRegression, BallTrajectories, WorldModel, catch_point
from .episode import LEARNERS, catch_reward, check_execution, practice_gradient


@dataclass
class CatchInfo:
    """What happened in a batch of ``n`` catching episodes (all tensors have ``n`` rows).

    Attributes:
        balls: the thrown balls.
        catchable: ``(n,)`` the true flight crosses the reachable annulus after the observation.
        stimulus: ``(n, 2)`` the MoMP's stimulus (the predicted catch point, arm coordinates).
        predicted_point, predicted_time: ``(n, 2)``, ``(n,)`` the prediction.
        true_point, true_time: ``(n, 2)``, ``(n,)`` the true crossing (zeros/inf if none).
        hand: ``(n, 2)`` end-effector position at the true crossing time.
        distance: ``(n,)`` hand-to-ball distance at the crossing time (inf if not catchable).
        collided: ``(n,)`` the executed movement hits an obstacle.
        unreachable: ``(n,)`` the prediction or the movement leaves the reachable set.
        success: ``(n,)`` catchable and reward above the task's ``success_threshold``.
        tau: ``(n,)`` the planned movement durations (predicted catch time minus observe time).
        eps: ``(n, P)`` the exploration used (None without exploration).
        shares: ``(n, K)`` each primitive's share of the executed movement (the gate, or one-hot
            of the pre-selected primitive).
        chosen: ``(n,)`` the pre-selected primitive (-1: none was free, the gated movement ran;
            None without pre-selection).
        variation: ``(n,)`` which goal the pre-selected movement aims at (0: the predicted catch
            point; ``v > 0``: goal variation ``v``), None without pre-selection.
        movement: ``(n, T, 2)`` the executed task-space movement at normalised times
            ``s_k = k * phase_step`` (world time ``observe_time + s_k * tau``);
            ``q``: ``(n, T, n_joints)`` the executed joint trajectory.
        q_ref: ``(n, T, n_joints)`` the joint reference sent to the body (the same tensor as
            ``q`` without a body).
        predicted_ok: ``(n,)`` a crossing was predicted in the reachable annulus (where not,
            the plan aims at the rest position and scores 0 whatever the policy does).
        planned: ``(n, T, 2)`` the planned task-space movement (before IK and the body).
        hand_velocity: ``(n, 2)`` the executed hand velocity (m/s) at the true crossing time
            (central differences of ``movement``).
        ball_velocity: ``(n, 2)`` the ball's true velocity in the arm's plane (world x, z) at
            the crossing (zeros if it never crosses); ``hand_velocity - ball_velocity`` is
            the in-plane impact velocity of the catch.
        goal_velocity: ``(n, 2)`` the hand velocity the plan prescribed at the predicted
            crossing (with ``velocity_match``; None otherwise).
        orientation: ``(n, T, 4)`` the planned hand orientation (unit quaternions ``(w, x, y,
            z)``) of a 3-D task with :class:`~torchmi.CartesianDMP` primitives; None otherwise.
    """

    balls: BallTrajectories
    catchable: Tensor
    stimulus: Tensor
    predicted_point: Tensor
    predicted_time: Tensor
    true_point: Tensor
    true_time: Tensor
    hand: Tensor
    distance: Tensor
    collided: Tensor
    unreachable: Tensor
    success: Tensor
    tau: Tensor
    eps: Tensor | None
    shares: Tensor
    chosen: Tensor | None
    variation: Tensor | None
    movement: Tensor
    q: Tensor
    q_ref: Tensor
    predicted_ok: Tensor | None = None
    planned: Tensor | None = None
    hand_velocity: Tensor | None = None
    ball_velocity: Tensor | None = None
    goal_velocity: Tensor | None = None
    orientation: Tensor | None = None

    def success_rate(self) -> float:
        """Share of the catchable throws that were caught (NaN if none was catchable)."""
        n = int(self.catchable.sum())
        return int(self.success[self.catchable].sum()) / n if n else float("nan")


def _check_policy(policy) -> None:
    # a MoMP, or a wrapper that plans and explores like one (ShardedCatchingTask's preset noise)
    if not isinstance(policy, MoMP) and not all(
            callable(getattr(policy, m, None)) for m in ("plan", "explore", "gate", "update")):
        raise TypeError(f"policy: expected a tm.MoMP (e.g. tm.catching_momp()), got "
                        f"{type(policy).__name__}")


class CatchingTask:
    """Catch balls thrown by ``world`` with a planar arm and a MoMP.

    Args:
        arm: the planar arm (base at the origin of the plane ``y = 0``).
        world: anything with ``throw(n, generator=) -> BallTrajectories``.
        obstacles: obstacles in the arm's plane (a scene is a few tensors).
        observe_time: seconds of flight the robot sees before it moves.
        predictor: how the robot perceives the throw: a fitted :class:`WorldModel` (its
            release state, and spin, estimated from the observed samples, then flown through
            the learned dynamics; 1,000 predictions from 0.25 s of flight: 0.12 CPU s on one
            thread of a loaded machine, ``benchmarks/bench_perception_ab.py``), a
            :class:`BallRegression` (a template: a fresh
            ``BallRegression(**predictor.config())`` is fitted to each batch, e.g.
            ``BallRegression(gravity=9.81)``, only the release state under known gravity), or
            ``"regression"`` (the seed's free per-axis quadratic, §5.1.1; the default).
        rest: ``(2,)`` the end effector's start position, arm coordinates.
        reward_sigma: distance scale of the reward, metres (roughly the hand's radius).
        success_threshold: a catch counts as a success when the reward exceeds it
            (0.5 means ``d < 1.18 sigma``).
        control_dt: time step of the catch-point prediction grid, seconds.
        phase_step: sampling step of planned movements in normalised time (1 = the duration).
        plan_span: how far (in durations) movements are sampled; the hand holds its last
            sample after that.
        min_duration: shortest movement the arm can make, seconds (earlier predicted catches
            are planned with this duration, and so arrive late).
        preselect: imagined pre-selection of a free, short primitive before execution.
        goal_variations: with ``preselect``, this many alternative goals on a circle of radius
            ``variation_radius`` (m) around the predicted catch point are imagined too (seed Fig.
            5.15); one is used only when no primitive reaches the exact goal freely.
        link_radius: thickness of the links for the collision check.
        elbow: IK branch used to execute the movement.
        coupling: optional coupling term ``C(s, y, yd)`` added to every primitive's planned
            movement (e.g. ``tm.ObstacleAvoidance(obstacles)``); the plan runs in the
            movement's normalised time ``s``, so its accelerations are per ``s^2``.
        velocity_match: a soft catch (Kober et al. 2010; Muelling et al. 2013): the hand
            passes the predicted catch point with this fraction of the ball's predicted
            in-plane velocity there (0: arrive at rest, 1: move with the ball). Needs a MoMP
            of :class:`torchmi.FinalVelocityDMP` primitives (``tm.catching_momp(
            final_velocity=True)``); None (default): the primitives' own final velocity.
        brake_time: with ``velocity_match``, after the predicted catch the hand brakes from
            the catch velocity ``v`` exponentially with this time constant (seconds),
            ``y = y_c + v b (1 - exp(-(t - t_c) / b))``, instead of following the moving goal
            out of the workspace.
        body: what executes the joint reference: anything with ``simulate(q_ref, dt) ->
            (q, qd)`` (:class:`torchmi.ArmDynamics`), or None: the world's ``body`` if it has
            one (:class:`torchmi.MujocoWorld`), else pure kinematics (the hand follows the plan
            exactly, on time).
    """

    def __init__(self, arm: PlanarArm, world, obstacles: Obstacle | Sequence[Obstacle] = (),
                 observe_time: float = 0.25,
                 predictor: str | WorldModel | BallRegression = "regression",
                 rest: Sequence[float] = (1.2, 0.3), reward_sigma: float = 0.05,
                 success_threshold: float = 0.5, control_dt: float = 0.01,
                 phase_step: float = 0.02, plan_span: float = 2.0,
                 min_duration: float = 0.1, preselect: bool = False, goal_variations: int = 0,
                 variation_radius: float = 0.03, link_radius: float = 0.0,
                 elbow: str = "down", coupling=None, body=None,
                 velocity_match: float | None = None, brake_time: float = 0.1):
        if not isinstance(arm, PlanarArm):
            raise TypeError(f"arm: expected a tm.PlanarArm, got {type(arm).__name__} {arm!r}")
        if not callable(getattr(world, "throw", None)):
            raise TypeError(f"world: expected an object with throw(n, generator=), got "
                            f"{type(world).__name__}")
        if not (isinstance(predictor, (WorldModel, BallRegression)) or predictor == "regression"):
            raise ValueError(f"predictor: expected 'regression', a tm.BallRegression or a "
                             f"tm.WorldModel, got {predictor!r}")
        self.arm = arm
        self.world = world
        if not isinstance(obstacles, Obstacle | Sequence) or isinstance(obstacles, str):
            raise TypeError(f"obstacles: expected a tm.Circle/tm.Box or a sequence of them, got "
                            f"{type(obstacles).__name__} {obstacles!r}")
        self.obstacles = [obstacles] if isinstance(obstacles, Obstacle) else list(obstacles)
        for i, o in enumerate(self.obstacles):
            if not isinstance(o, Obstacle):
                raise TypeError(f"obstacles[{i}]: expected a tm.Circle or tm.Box, got "
                                f"{type(o).__name__}")
        self.observe_time = check_positive(observe_time, "observe_time")
        duration, dt = getattr(world, "duration", None), getattr(world, "dt", None)
        if isinstance(duration, float) and self.observe_time >= duration:
            raise ValueError(f"observe_time: {observe_time} s is not shorter than the world's "
                             f"flights ({duration} s): nothing would be left to catch")
        if isinstance(dt, float) and int(self.observe_time / dt + 1e-9) + 1 < 3:
            raise ValueError(f"observe_time: {observe_time} s shows only "
                             f"{int(self.observe_time / dt + 1e-9) + 1} sample(s) of the world's "
                             f"{dt} s clock; predicting a flight needs at least 3")
        self.predictor = predictor
        self.rest = check_finite(as_tensor(rest, "rest", dtype=torch.get_default_dtype()),
                                 "rest")
        if self.rest.shape != (2,) or not bool(arm.reachable(self.rest)):
            raise ValueError(f"rest: expected a reachable 2-D point, got {rest!r}")
        self.reward_sigma = check_positive(reward_sigma, "reward_sigma")
        reach = float(arm.reach[1])
        for value, what in ((self.reward_sigma, "reward_sigma"),
                            (variation_radius, "variation_radius"), (link_radius, "link_radius")):
            if check_positive(value, what, allow_zero=True) > reach:
                raise ValueError(f"{what}: {value!r} m is longer than the arm's reach "
                                 f"{reach:g} m; lengths are in metres (centimetres?)")
        self.success_threshold = check_real(success_threshold, "success_threshold", low=0.0,
                                            high=1.0)
        self.control_dt = check_seconds(control_dt, "control_dt", 1.0)
        self.phase_step = check_positive(phase_step, "phase_step")
        self.plan_span = check_positive(plan_span, "plan_span")
        self.min_duration = check_positive(min_duration, "min_duration")
        self.preselect = bool(preselect)
        self.goal_variations = check_int(goal_variations, "goal_variations", minimum=0)
        self.variation_radius = check_positive(variation_radius, "variation_radius")
        self.link_radius = check_positive(link_radius, "link_radius", allow_zero=True)
        self.elbow = check_choice(elbow, "elbow", ("down", "up"))
        if coupling is not None and not callable(coupling):
            raise TypeError(f"coupling: expected a callable C(t, y, yd), got "
                            f"{type(coupling).__name__}")
        self.coupling = coupling
        self.velocity_match = None if velocity_match is None else check_positive(
            velocity_match, "velocity_match", allow_zero=True)
        self.brake_time = check_seconds(brake_time, "brake_time", 10.0)
        self.body = getattr(world, "body", None) if body is None else body
        if self.body is not None:
            check_body(self.body)

    # ----------------------------------------------------------------------- perception
    def predict_catch(self, balls: BallTrajectories) -> tuple[Tensor, Tensor, Tensor]:
        """Predicted crossing of the arm's plane from the observed part of each flight.

        Returns:
            ``point (n, 2)`` in arm coordinates, ``time (n,)`` and ``ok (n,)`` (the predicted
            crossing exists, lies in the reachable annulus and after the observation).
        """
        return self._predict(balls)[:3]

    def _predict(self, balls: BallTrajectories) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`predict_catch` plus the predicted ball velocity there ``(n, 2)`` (m/s, arm
        coordinates; zeros where none is predicted)."""
        if not isinstance(balls, BallTrajectories):
            raise TypeError(f"balls: expected tm.BallTrajectories, got {type(balls).__name__}")
        times = balls.times                                             # (n, T)
        seen = balls.mask & (times <= self.observe_time + 1e-9)
        T_obs = int(seen.any(0).nonzero().max()) + 1 if bool(seen.any()) else 1
        t_obs, p_obs, m_obs = times[:, :T_obs], balls.pos[:, :T_obs], seen[:, :T_obs]
        horizon = float(balls.end_times.max()) + 0.5
        t_q = torch.arange(self.observe_time, horizon, self.control_dt / 2,
                           dtype=balls.pos.dtype, device=balls.pos.device)
        # a throw seen fewer than 3 times (missing frames, a sparse clock) cannot be predicted:
        # it is planned as "no crossing predicted" instead of extrapolating a degenerate fit
        seen_ok = m_obs.sum(-1) >= 3
        if not bool(seen_ok.any()):
            raise ValueError(f"observe_time: no throw has 3 observed samples within the first "
                             f"{self.observe_time} s (at most {int(m_obs.sum(-1).max())}); "
                             f"observe longer")
        keep = seen_ok.nonzero()[:, 0]
        t_obs, p_obs, m_obs = t_obs[keep], p_obs[keep], m_obs[keep]
        if isinstance(self.predictor, WorldModel):  # flies each ball only up to the plane
            cp = self.predictor.catch_point(t_obs, p_obs, t_q, mask=m_obs, **self._plane())
        else:
            reg = BallRegression() if isinstance(self.predictor, str) else \
                BallRegression(**{**self.predictor.config(), "batch_shape": ()})
            cp = catch_point(t_q, reg.to(balls.pos).fit(t_obs, p_obs, m_obs).predict(t_q),
                             **self._plane())
        n = len(balls)
        point = cp.point.new_zeros(n, 3).index_copy(0, keep, cp.point)
        time = cp.time.new_full((n,), math.inf).index_copy(0, keep, cp.time)
        velocity = cp.velocity.new_zeros(n, 3).index_copy(0, keep, cp.velocity)
        ok = seen_ok.clone()
        ok[keep] = cp.reachable
        return point[..., [0, 2]], time, ok, velocity[..., [0, 2]]

    def true_catch(self, balls: BallTrajectories) -> tuple[Tensor, Tensor, Tensor]:
        """True crossing of every flight: ``point (n, 2)``, ``time (n,)``, ``catchable (n,)``."""
        return self._true(balls)[:3]

    def _true(self, balls: BallTrajectories) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """:meth:`true_catch` plus the ball's velocity at the crossing ``(n, 2)`` (m/s)."""
        after = balls.mask & (balls.times >= self.observe_time)
        cp = catch_point(balls.times, balls.pos, after, **self._plane())
        catchable = cp.reachable & (cp.time >= self.observe_time + self.min_duration)
        return cp.point[..., [0, 2]], cp.time, catchable, cp.velocity[..., [0, 2]]

    def _plane(self) -> dict:
        """The arm's plane ``y = 0`` through its base, and its reachable annulus."""
        bx, bz = (float(v) for v in self.arm.base)
        r_min, r_max = self.arm.reach
        return {"base": (bx, 0.0, bz), "r_min": r_min, "r_max": r_max}

    # ------------------------------------------------------------------------- episodes
    def run(self, policy: MoMP, n: int, generator: torch.Generator | None = None,
            explore: bool = False, balls: BallTrajectories | None = None
            ) -> tuple[Tensor, CatchInfo]:
        """Run ``n`` catching episodes at once.

        Args:
            policy: the mixture of movement primitives.
            n: number of throws.
            generator: randomness of the throws and of the exploration.
            explore: add the policy's Gaussian exploration (for PoWER).
            balls: optional throws to use instead of ``world.throw(n)`` (e.g. a fixed
                evaluation set); ``n`` must then equal ``len(balls)``.

        Returns:
            ``rewards (n,)`` in [0, 1] and a :class:`CatchInfo`.
        """
        check_int(n, "n")
        _check_policy(policy)
        check_generator(generator)
        if balls is None:
            balls = self.world.throw(n, generator=generator)
            if not isinstance(balls, BallTrajectories) or len(balls) != n:
                got = len(balls) if isinstance(balls, BallTrajectories) else type(balls).__name__
                raise ValueError(f"world: throw({n}) returned {got} throws, not {n} "
                                 f"tm.BallTrajectories (a replay world with too few throws?)")
        elif not isinstance(balls, BallTrajectories):
            raise TypeError(f"balls: expected tm.BallTrajectories, got {type(balls).__name__}")
        elif len(balls) != n:
            raise ValueError(f"balls: expected {n} throws (n), got {len(balls)}")
        ref = policy.stimuli
        balls = balls.to(dtype=ref.dtype, device=ref.device)
        with torch.no_grad():
            return self._episodes(policy, balls, generator, explore)

    def _episodes(self, policy: MoMP, balls: BallTrajectories, generator, explore: bool
                  ) -> tuple[Tensor, CatchInfo]:
        n = len(balls)
        ref = policy.stimuli
        with torch.no_grad():  # perception is not the policy's: no gradient into the predictor
            p_pred, t_pred, pred_ok, v_pred = self._predict(balls)
            p_true, t_true, catchable, v_true = self._true(balls)
        t0 = self.observe_time
        # Where no crossing is predicted, aim at the rest position (the plan is then unreachable
        # by definition and scores 0); durations are at least min_duration.
        rest = self.rest.to(ref)
        goal = torch.where(pred_ok[:, None], p_pred, rest.expand(n, 2))
        tau = torch.where(pred_ok, t_pred - t0, torch.full_like(t_pred, self.min_duration))
        tau = tau.clamp_min(self.min_duration)
        t_end = torch.where(catchable, t_true, torch.zeros_like(t_true))
        eps = policy.explore(goal, generator=generator) if explore else None
        # Plan in the movement's normalised time s = (t - t0) / tau on one shared grid: a DMP
        # started at rest satisfies y(t; tau) = y(t / tau; 1) exactly, so all n durations share
        # one set of basis responses. Past s = plan_span the primitive has converged.
        n_steps = int(round(self.plan_span / self.phase_step)) + 1
        one = torch.ones((), dtype=tau.dtype, device=tau.device)
        offsets = self._goal_offsets().to(ref)                           # (V, 2), V = 1 + var.
        V = offsets.shape[0]
        goals = goal[:, None, :] + offsets                               # (n, V, 2)
        v_goal = gd = None
        if self.velocity_match is not None:
            if not isinstance(getattr(policy, "primitives", None), FinalVelocityDMP):
                raise TypeError("velocity_match: needs a MoMP of tm.FinalVelocityDMP primitives "
                                "(tm.catching_momp(final_velocity=True))")
            v_goal = self.velocity_match * torch.where(pred_ok[:, None], v_pred,
                                                       torch.zeros_like(v_pred))
            gd = (v_goal * tau[:, None])[:, None, :].expand(n, V, 2)     # per unit of s
        plan = policy.plan(goal[:, None, :].expand(n, V, 2), rest, goals, one, n_steps=n_steps,
                           dt=self.phase_step, eps=None if eps is None else eps[:, None, :],
                           coupling=self.coupling,
                           **({} if gd is None else {"goal_velocity": gd}))
        movement, shares = plan.movement.y[:, 0], plan.gate[:, 0]       # the exact goal
        candidates = plan.primitives.y
        if gd is not None:
            movement = self._brake(movement, gd[:, 0], tau)
            candidates = self._brake(candidates, gd[:, :, None], tau[:, None, None])
        chosen = variation = None
        if self.preselect:
            cand = candidates.flatten(1, 2)                              # (n, V*K, T, 2)
            movement, shares, chosen, variation = self._preselect(cand, movement, shares, V)
        unreachable = ~pred_ok | ~self.arm.reachable(movement).all(-1)
        planned = movement
        q_ref = q = self.arm.follow(self._into_reach(movement), elbow=self.elbow)
        if self.body is not None:
            q = check_execution(self.body.simulate(q_ref, self.phase_step * tau)[0])
            movement = self.arm.fk(q)
        collided = collides(self.arm, q, self.obstacles, link_radius=self.link_radius) \
            if self.obstacles else torch.zeros(n, dtype=torch.bool, device=ref.device)
        s_catch = ((t_end - t0) / tau).clamp(0, self.plan_span)
        hand = _sample_at(movement, s_catch / self.phase_step)
        # executed velocity: central differences on the plan grid (one-sided at its ends)
        vel = torch.gradient(movement, spacing=self.phase_step, dim=-2)[0] / tau[:, None, None]
        hand_velocity = _sample_at(vel, s_catch / self.phase_step)
        reward, distance = catch_reward(hand, p_true, catchable & ~collided & ~unreachable,
                                        self.reward_sigma, catchable)
        info = CatchInfo(balls=balls, catchable=catchable, stimulus=goal, predicted_point=p_pred,
                         predicted_time=t_pred, true_point=p_true, true_time=t_true, hand=hand,
                         distance=distance, collided=collided, unreachable=unreachable,
                         success=catchable & (reward > self.success_threshold), tau=tau, eps=eps,
                         shares=shares, chosen=chosen, variation=variation, movement=movement,
                         q=q, q_ref=q_ref, predicted_ok=pred_ok, planned=planned,
                         hand_velocity=hand_velocity, ball_velocity=v_true,
                         goal_velocity=v_goal)
        return reward, info

    def _brake(self, y: Tensor, gd: Tensor, tau: Tensor) -> Tensor:
        """After the predicted catch (``s = 1``) brake from the catch velocity instead of
        following the moving goal: ``y(s) = y(1) + gd b (1 - exp(-(s - 1) / b))`` with
        ``b = brake_time / tau`` (normalised time; ``gd`` (..., 2) per unit of ``s``, the
        velocity a final-velocity plan has at ``s = 1``, so velocity stays continuous).

        ``y`` (..., T, 2) on the grid ``s_k = k * phase_step``; samples with ``s <= 1`` keep.
        """
        k1 = int(math.floor(1.0 / self.phase_step + 1e-9))  # last sample at or before s = 1
        if k1 >= y.shape[-2] - 1:  # the plan ends by s = 1: nothing after the catch
            return y
        s = torch.arange(y.shape[-2], dtype=y.dtype, device=y.device) * self.phase_step
        b = (self.brake_time / tau)[..., None, None]
        after = (s - k1 * self.phase_step).clamp_min(0.0)[:, None]     # (T, 1)
        braked = y[..., k1:k1 + 1, :] + gd[..., None, :] * b * (1.0 - torch.exp(-after / b))
        return torch.where((s > k1 * self.phase_step)[:, None], braked, y)

    def practice(self, policy: MoMP, n_trials: int, batch_size: int = 10,
                 generator: torch.Generator | None = None, weight: float = 1.0,
                 learner: str = "power", gradient: GradientLearner | None = None
                 ) -> list[dict]:
        """Learn by trial and error: ``n_trials`` episodes, a policy update per batch.

        ``learner="power"``: each batch of ``batch_size`` throws is run with exploration, and the
        catchable ones update the policy (:meth:`MoMP.update`, credit by the executed shares).
        ``weight`` scales the trials' returns in PoWER and the responsibility update (e.g. for
        imagined trials). ``"gradient"``: an ascent step of ``gradient`` (a
        :class:`GradientLearner`; default: a fresh one, pass it to keep its settings and Adam
        state) on the batch's differentiable return instead; ``"hybrid"``: PoWER, then that
        step on the same throws (:func:`torchmi.tasks.episode.practice_gradient`).

        Returns:
            one dict per batch: ``trials`` (run), ``catchable``, ``reward`` (mean over the
            catchable ones), ``success`` (their success rate), ``rewards`` (the catchable trials'
            rewards, a tensor), ``balls`` (the batch's throws) and the executions: ``q_ref``
            and ``q`` ``(n, T, n_joints)`` (joint reference and executed joints) and ``dt``
            ``(n,)`` (their sample intervals).
        """
        _check_policy(policy)
        check_int(n_trials, "n_trials")
        check_int(batch_size, "batch_size")
        check_positive(weight, "weight", allow_zero=True)
        if learner not in LEARNERS:
            raise ValueError(f"learner: expected one of {LEARNERS}, got {learner!r}")
        if learner != "power":
            return practice_gradient(self, policy, n_trials, batch_size, generator, weight,
                                     learner == "hybrid", gradient)
        stats = []
        for start in range(0, n_trials, batch_size):  # sequential by nature: learn, then act
            n = min(batch_size, n_trials - start)
            # batch-invariant episodes: a distributed practice (ShardedCatchingTask) that runs
            # each rank's block of the batch gives the same bits as this
            with rowwise.batch_invariant():
                reward, info = self.run(policy, n, generator=generator, explore=True)
            c = info.catchable
            if bool(c.any()) and weight > 0:
                policy.update(info.stimulus[c], info.eps[c], reward[c], shares=info.shares[c],
                              weight=torch.full_like(reward[c], weight))
            stats.append({"trials": n, "catchable": int(c.sum()),
                          "reward": float(reward[c].mean()) if bool(c.any()) else float("nan"),
                          "success": info.success_rate(), "rewards": reward[c],
                          "balls": info.balls, "q_ref": info.q_ref, "q": info.q,
                          "dt": self.phase_step * info.tau})
        return stats

    def _into_reach(self, y: Tensor) -> Tensor:
        """Points projected radially into the reachable annulus (so IK of a bad plan is defined)."""
        base = self.arm.base.to(y)
        d = y - base
        r = d.norm(dim=-1, keepdim=True)
        r_min, r_max = self.arm.reach
        margin = 1e-6 * max(r_max, 1.0)
        r_new = r.clamp(r_min + margin, r_max - margin)
        unit = torch.where(r > 0, d / r.clamp_min(1e-12), torch.ones_like(d) / 2 ** 0.5)
        return base + unit * r_new

    def _goal_offsets(self) -> Tensor:
        """``(1 + goal_variations, 2)``: 0, then points on a circle of ``variation_radius``."""
        v = self.goal_variations if self.preselect else 0
        angle = torch.arange(v, dtype=self.rest.dtype) * (2 * math.pi / max(v, 1))
        ring = self.variation_radius * torch.stack([angle.cos(), angle.sin()], -1)
        return torch.cat([torch.zeros(1, 2, dtype=self.rest.dtype), ring])

    def _collides_planned(self, paths: Tensor) -> Tensor:
        """Would the arm, following the planned paths ``(m, T, 2)`` (projected into reach),
        hit an obstacle? bool ``(m,)``."""
        if not self.obstacles:
            return torch.zeros(paths.shape[0], dtype=torch.bool, device=paths.device)
        inside = self._into_reach(paths)
        if self.arm.n_joints == 2 and self.arm.joint_limits is None:
            # the links' end points straight from the targets (no angles): the positions of
            # FK(follow(.)) at a fraction of the cost
            return links_collide(self.arm.elbow_points(inside, self.elbow), self.obstacles,
                                 self.link_radius)
        # joint limits: follow() unwraps and checks them
        return collides(self.arm, self.arm.follow(inside, elbow=self.elbow), self.obstacles,
                        link_radius=self.link_radius)

    def _preselect(self, candidates: Tensor, gated: Tensor, gate: Tensor, n_goals: int
                   ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Shortest free candidate per throw (seed §5.4.2); the gated movement if none is free.

        ``candidates (n, V*K, T, 2)`` are the primitives' own movements to each of the ``V``
        goals (the predicted point first), rolled out in the mind. A goal variation is chosen
        only when no primitive reaches the exact goal freely.

        Returns:
            movement ``(n, T, 2)``, shares ``(n, K)``, chosen primitive and goal ``(n,)``
            (-1 and 0 where nothing was free).
        """
        n, C = candidates.shape[:2]
        K = C // n_goals
        with torch.no_grad():  # a discrete choice: no gradient flows through the screening
            goal_index = torch.arange(C, device=candidates.device) // K
            reach = self.arm.reachable(candidates).all(-1)               # (n, C)
            # lexicographic: the exact goal before any variation, then the shortest path
            cost = path_length(candidates) + goal_index.to(candidates) * 1e6
            cost = torch.where(reach, cost, torch.full_like(cost, float("inf")))
            order = cost.argsort(dim=-1, stable=True)    # ties: the lower index, as argmin
            n_reach = reach.sum(-1)
            best = torch.zeros(n, dtype=torch.long, device=candidates.device)
            any_free = torch.zeros(n, dtype=torch.bool, device=candidates.device)
            # Check collisions lazily in order of cost: the first free reachable candidate of
            # a throw is its cheapest free one, so a later rank is checked only for the throws
            # still without one that have a reachable candidate left (a loop over ranks,
            # batched over throws; most throws stop at the first rank).
            for rank in range(C):
                todo = (~any_free & (n_reach > rank)).nonzero()[:, 0]
                if todo.numel() == 0:
                    break
                index = order[todo, rank]
                free = ~self._collides_planned(candidates[todo, index])
                best[todo[free]] = index[free]
                any_free[todo[free]] = True
        pick = candidates[torch.arange(n, device=best.device), best]
        movement = torch.where(any_free[:, None, None], pick, gated)
        onehot = torch.nn.functional.one_hot(best % K, K).to(gate)
        shares = torch.where(any_free[:, None], onehot, gate)
        chosen = torch.where(any_free, best % K, torch.full_like(best, -1))
        variation = torch.where(any_free, best // K, torch.zeros_like(best))
        return movement, shares, chosen, variation


def _sample_at(y: Tensor, index: Tensor) -> Tensor:
    """Linear interpolation of ``y (n, T, D)`` at fractional step ``index (n,)`` (clamped)."""
    T = y.shape[-2]
    index = index.clamp(0, T - 1)
    lo = index.floor().long().clamp(max=T - 2)
    frac = (index - lo.to(index))[:, None]
    rows = torch.arange(y.shape[0], device=y.device)
    return y[rows, lo] * (1 - frac) + y[rows, lo + 1] * frac
