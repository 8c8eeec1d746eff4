"""The differentiable catching episode: the smooth return that gradient practice climbs.

One episode definition serves both uses. :meth:`CatchingTask.run` evaluates it without autograd
and scores the *hard* reward (what success is measured by); :func:`smooth_episode` evaluates the
same episode (same throws, same batching, same code path: prediction, plan, pre-selection, IK,
the body or the kinematic arm, the hand at the true crossing time) with autograd from the MoMP's
parameters, and replaces the hard zeros by penalties:

    r_hard   = catch_reward(d) * [no collision] * [plan reachable]
    r_smooth = catch_reward(d) - w_c * collision_penalty(q) - w_r * reach_violation(y)

with the one reward :func:`catch_reward` ``exp(-d^2 / (2 sigma^2))`` of the hand-to-ball distance
``d``. The return is the mean of ``r_smooth`` over the throws the policy can influence (catchable,
with a predicted crossing); it is differentiable w.r.t. the DMP weights, the goal offsets and the
duration factors (``MoMP(learn_timing=True)``), through a body model's ``simulate`` too.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ..errors import NonFiniteError
from ..momp import GradientLearner, MoMP
from ..robot import collision_penalty
from ..world import BallTrajectories

if TYPE_CHECKING:
    from .catching import CatchInfo, CatchingTask

#: learners of :meth:`CatchingTask.practice`
LEARNERS = ("power", "gradient", "hybrid")


def catch_reward(hand: Tensor, ball: Tensor, valid: Tensor, sigma: float,
                 catchable: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """The catching reward: one definition for the hard (success) and the smooth (gradient)
    episode, and for every task (planar and 3-D).

    ``r = exp(-d^2 / (2 sigma^2))`` with ``d = |hand - ball|`` (``hand``, ``ball`` ``(n, D)``
    at the crossing time), and ``r = 0`` where ``valid`` (``(n,)``: catchable, free,
    reachable) is False. Differentiable w.r.t. ``hand`` where valid (no NaN gradient from the
    invalid rows: they are selected away before the square).

    Returns:
        ``reward (n,)`` and ``distance (n,)`` (``inf`` where ``catchable`` is False; default
        ``valid``).
    """
    catchable = valid if catchable is None else catchable
    d = (hand - ball).norm(dim=-1)
    r = torch.exp(-0.5 * (torch.where(valid, d, torch.zeros_like(d)) / sigma).square())
    reward = torch.where(valid, r, torch.zeros_like(r))
    return reward, torch.where(catchable, d, torch.full_like(d, float("inf")))


def check_execution(q: Tensor) -> Tensor:
    """The executed joints ``q (n, T, n_joints)`` of a body's ``simulate``, checked: an
    explicit integration that diverged (NaN/Inf joints) raises :class:`NonFiniteError` naming
    the episodes, instead of turning into a silent miss."""
    bad = ~torch.isfinite(q).flatten(1).all(1)
    if bool(bad.any()):
        raise NonFiniteError(
            f"body: the execution of {int(bad.sum())} of {len(q)} episode(s) diverged (NaN/Inf "
            f"joints, first episode {int(bad.nonzero()[0, 0])}): the servo loop is unstable for "
            f"these references; lower the servo's control_dt or give the joints armature")
    return q


def reach_violation(arm, y: Tensor) -> Tensor:
    """Summed squared distance outside the reachable annulus ``r_min <= |y - base| <= r_max``.

    ``y (..., T, 2)`` -> ``(...,)``:
    ``sum_t relu(|y_t - b| - r_max)^2 + relu(r_min - |y_t - b|)^2``,
    zero iff the whole path is reachable (without joint limits).
    """
    r = (y - arm.base.to(y)).norm(dim=-1)
    r_min, r_max = arm.reach
    return (torch.relu(r - r_max).square() + torch.relu(r_min - r).square()).sum(-1)


@dataclass
class SmoothEpisode:
    """A batch of ``n`` episodes evaluated with autograd.

    Attributes:
        objective: scalar, the mean smooth reward over the ``valid`` throws (0 if none).
        smooth: ``(n,)`` the smooth rewards (0 where not valid).
        hard: ``(n,)`` the hard rewards of the same episodes (:meth:`CatchingTask.run`'s).
        valid: ``(n,)`` catchable throws with a predicted crossing (those the policy can affect).
        info: the episode's :class:`CatchInfo` (tensors carry the autograd graph).
    """

    objective: Tensor
    smooth: Tensor
    hard: Tensor
    valid: Tensor
    info: CatchInfo


def smooth_episode(task: CatchingTask, policy: MoMP, balls: BallTrajectories,
                   collision_weight: float = 1.0, collision_margin: float = 0.02,
                   reach_weight: float = 10.0) -> SmoothEpisode:
    """The catching episodes of ``balls`` with autograd, and their smooth return.

    Args:
        task: the catching task (its arm, obstacles, body, predictor and settings).
        policy: the MoMP; gradients flow to its parameters.
        balls: ``n`` throws (e.g. ``Imagination.throw(n)``).
        collision_weight, collision_margin: the collision penalty ``w_c * sum relu(margin -
            clearance)`` (:func:`torchmi.collision_penalty`, over steps, links, obstacles).
        reach_weight: ``w_r`` of :func:`reach_violation` of the executed plan.

    Returns:
        :class:`SmoothEpisode`; ``objective.backward()`` fills the policy's gradients.
    """
    ref = policy.stimuli
    balls = balls.to(dtype=ref.dtype, device=ref.device)
    with torch.enable_grad():
        hard, info = task._episodes(policy, balls, None, False)
        valid = info.catchable & info.predicted_ok
        smooth, _ = catch_reward(info.hand, info.true_point, valid, task.reward_sigma)
        if reach_weight > 0:
            smooth = smooth - reach_weight * reach_violation(task.arm, info.planned)
        if task.obstacles and collision_weight > 0:
            smooth = smooth - collision_weight * collision_penalty(
                task.arm, info.q, task.obstacles, task.link_radius, margin=collision_margin)
        smooth = torch.where(valid, smooth, torch.zeros_like(smooth))
        objective = smooth.sum() / valid.sum().clamp_min(1)
    return SmoothEpisode(objective=objective, smooth=smooth, hard=hard.detach(), valid=valid,
                         info=info)


def practice_gradient(task: CatchingTask, policy: MoMP, n_trials: int, batch_size: int,
                      generator: torch.Generator | None, weight: float, hybrid: bool = False,
                      learner: GradientLearner | None = None) -> list[dict]:
    """:meth:`CatchingTask.practice` with ``learner="gradient"`` or ``"hybrid"``.

    Per batch of ``batch_size`` throws: gradient practice runs the episodes without exploration
    and takes ``learner``'s ascent step(s) on their smooth return (a fresh
    :class:`GradientLearner` if None); ``hybrid`` runs them explored, updates by PoWER as
    ``"power"`` does, then takes the ascent step on the same throws. Both update the
    responsibilities (eqs. 2.58-2.60) from the batch's hard rewards. ``weight``
    scales the return (Adam is invariant to it; 0 turns learning off).

    Returns:
        the per-batch statistics of :meth:`CatchingTask.practice` (of the episodes as run,
        before the batch's update).
    """
    if learner is None:
        learner = GradientLearner(policy)
    elif not isinstance(learner, GradientLearner) or learner.momp is not policy:
        raise ValueError(f"gradient: expected a tm.GradientLearner of policy, got {learner!r}")
    penalties = {"collision_weight": learner.collision_weight,
                 "collision_margin": learner.collision_margin,
                 "reach_weight": learner.reach_weight}
    stats = []
    for start in range(0, n_trials, batch_size):  # sequential by nature: learn, then act
        n = min(batch_size, n_trials - start)
        balls = task.world.throw(n, generator=generator)
        if hybrid:
            reward, info = task.run(policy, n, generator=generator, explore=True, balls=balls)
            first = None
        else:  # the episodes as run are the first step's graph: no second forward pass
            first = smooth_episode(task, policy, balls, **penalties)
            reward, info = first.hard, first.info
        c = info.catchable
        if bool(c.any()) and weight > 0:
            if hybrid:
                policy.update(info.stimulus[c], info.eps[c], reward[c], shares=info.shares[c],
                              weight=torch.full_like(reward[c], weight))
            learner.step(_objective(task, policy, balls, penalties, weight, first))
            if not hybrid:
                policy.update_responsibilities(info.stimulus[c].detach(), reward[c],
                                               torch.full_like(reward[c], weight))
        stats.append({"trials": n, "catchable": int(c.sum()),
                      "reward": float(reward[c].mean()) if bool(c.any()) else float("nan"),
                      "success": info.success_rate(), "rewards": reward[c],
                      "balls": info.balls, "q_ref": info.q_ref.detach(), "q": info.q.detach(),
                      "dt": task.phase_step * info.tau})
    return stats


def _objective(task, policy, balls, penalties: dict, weight: float,
               first: SmoothEpisode | None):
    """The learner's closure: ``weight`` times the smooth return of ``balls``; the first call
    reuses the already computed episode ``first`` (if any)."""
    graphs = [first] if first is not None else []

    def objective() -> Tensor:
        ep = graphs.pop() if graphs else smooth_episode(task, policy, balls, **penalties)
        return weight * ep.objective

    return objective
