"""Mental training: physical and imagined practice in cycles (seed §4.2.1-4.2.2, Fig. 4.4-4.6).

One cycle::

    eta physical throws ──► capture: fit the world model and the throw distribution to every
      (task in the            flight observed so far (tm.WorldModel.fit, tm.Imagination)
       physical world)                          │
            ▲                                   ▼
            └── validate ◄── chi imagined throws (the same task, world = tm.Imagination; only
                              the MoMP learns, the world model is frozen and checked unchanged)

With a body (``task.body``, e.g. :class:`torchmi.ArmDynamics` or the MuJoCo arm), every
physical trial also stores its (joint reference, executed joints) pair; capture then fits the
robot's model of its own body (``body_model``, by default :func:`torchmi.nominal_body` with
learnable masses, inertias, friction and latency) to them, and imagined trials execute through
that self-model, frozen and checked unchanged like the world model.
Physical and imagined trials update the MoMP with PoWER in the same way (``learner="power"``);
an imagined trial's return is weighted by ``imagined_reward_weight``. With ``learner="gradient"``
or ``"hybrid"`` imagined trials climb the differentiable imagined return instead
(:mod:`torchmi.momp.gradient`, :func:`torchmi.tasks.episode.smooth_episode`), while physical
trials keep PoWER (``physical_learner``): PoWER needs only the real reward, no model of the arm's
body, so physical practice stays a model-free check of what was learned in the mind.
Validation compares the mean reward of the previous cycle's imagined trials with this cycle's
physical trials (which show what the mental practice did in the real world): a gap above
``divergence_threshold`` is logged and, with ``adapt_ratio``, the number of imagined throws per
cycle is halved (back toward physical practice). Catch success on a fixed held-out set of
physical throws is measured after every cycle (evaluation does not train).

This module is plain torch: no Lightning (the Lightning run wraps it in ``training.lightning``).
"""

from __future__ import annotations

import copy
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch

from .._validation import check_generator, check_int, check_positive
from ..momp import GradientLearner, MoMP
from ..robot import ArmDynamics, SerialDynamics
from ..robot.dynamics import check_body, nominal_body
from ..tasks import CatchingTask
from ..tasks.episode import LEARNERS
from ..world import BallTrajectories, Imagination, WorldModel

log = logging.getLogger(__name__)


@dataclass
class CycleRecord:
    """What one cycle did (counts are cumulative over the run)."""

    cycle: int
    physical_throws: int
    imagined_throws: int
    chi: int
    world_model_error: float
    physical_reward: float
    imagined_reward: float
    eval_success: float
    gap: float
    diverged: bool
    body_model_error: float = float("nan")


@dataclass
class MentalHistory:
    """Per-cycle records of a :class:`MentalTraining` run."""

    cycles: list[CycleRecord] = field(default_factory=list)

    def column(self, name: str) -> list:
        """One field over the cycles, e.g. ``hist.column("eval_success")``."""
        return [getattr(c, name) for c in self.cycles]

    def rows(self) -> list[dict]:
        """The records as dicts (for CSV/JSON)."""
        return [asdict(c) for c in self.cycles]

    @property
    def final_success(self) -> float:
        """Held-out catch success after the last cycle."""
        return self.cycles[-1].eval_success if self.cycles else float("nan")


def concat_throws(batches: Sequence[BallTrajectories]) -> BallTrajectories:
    """Stack batches of throws into one, padding shorter clocks with masked samples."""
    if isinstance(batches, BallTrajectories | str) or not isinstance(batches, Sequence) or \
            not batches or not all(isinstance(b, BallTrajectories) for b in batches):
        raise TypeError(f"batches: expected a non-empty sequence of tm.BallTrajectories, got "
                        f"{batches!r}")
    if len(batches) == 1:
        return batches[0]
    T = max(b.pos.shape[1] for b in batches)

    def pad(x: torch.Tensor, value) -> torch.Tensor:
        extra = T - x.shape[1]
        if extra == 0:
            return x
        fill = x.new_full((x.shape[0], extra, *x.shape[2:]), value)
        return torch.cat([x, fill], dim=1)

    same_clock = all(b.t.ndim == 1 and b.t.shape[0] == T for b in batches) and all(
        torch.equal(b.t, batches[0].t) for b in batches)
    if same_clock:
        t = batches[0].t
    else:
        t = torch.cat([pad(b.times, 0.0) for b in batches])
    pos = torch.cat([pad(b.pos, 0.0) for b in batches])
    mask = torch.cat([pad(b.mask, False) for b in batches])
    vel = None
    if all(b.vel is not None for b in batches):
        vel = torch.cat([pad(b.vel, 0.0) for b in batches])
    spin = None
    if all(b.spin is not None for b in batches):
        spin = torch.cat([b.spin for b in batches])
    return BallTrajectories(t, pos, mask=mask, vel=vel, spin=spin)


def _state_fingerprint(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


class MentalTraining:
    """Cycles of physical practice, capture and imagined practice (seed Fig. 4.4).

    Args:
        task: the catching task in the physical world (its ``world`` is the physical world).
        momp: the mixture of movement primitives to train (updated in place).
        world_model: the learned world model (a :class:`WorldModel`, fitted anew to all flights
            at every capture), a kind name for a fresh ``WorldModel(kind)``, or None with
            ``imagined_world`` given.
        eta: physical throws per cycle.
        chi: imagined throws per cycle (0: physical practice only).
        cycles: number of cycles.
        imagined_reward_weight: weight of an imagined trial's return in PoWER and in the
            responsibility update (1: imagined trials count like physical ones).
        batch_size: trials per PoWER update (physical and imagined).
        n_eval: size of the fixed held-out set of physical throws.
        eval_seed: seed of the held-out set (independent of the training randomness).
        divergence_threshold: largest tolerated gap between imagined and physical mean reward.
        adapt_ratio: halve ``chi`` after a detected divergence.
        imagined_world: optional world to imagine in instead of ``Imagination(world_model)``,
            e.g. the physics itself (a perfect world model) for experiments.
        fit_iter: L-BFGS iterations of each world-model fit.
        widen: std multiplier of the captured release distribution for imagined throws.
        imagined_noise: capture noise (m per axis) of imagined observations: 0 (the default)
            imagines noise-free observations; None estimates the real capture noise from the world
            model's fit residual (``rmse / sqrt(3)``). Measured: noise-free imagination learns
            faster (``torchmi experiment ratio --imagined-noise estimate``).
        body_model: the body imagined trials execute through, when the physical task has a body:
            ``"learned"`` (default: a fresh :func:`torchmi.nominal_body`, an ArmDynamics or
            for a SerialArm a SerialDynamics, fitted at every capture), ``"truth"`` (the
            physical task's body model itself), an :class:`torchmi.ArmDynamics` or
            :class:`torchmi.SerialDynamics` (fitted at capture if it has learnable parameters,
            else used as it is, e.g. a mis-specified model), or None (imagine kinematically).
            Ignored without a physical body (imagination is then kinematic, like the task).
        body_fit_iter: L-BFGS iterations of each body-model fit.
        body_fit_trials: the body model is fitted to the most recent this many executions.
        body_fit_samples: ... over their first this many samples (the catch happens near
            normalised time 1, sample ``1 / phase_step``; later samples only settle).
        perception: how the robot predicts the catch point. ``"world_model"`` (default): once
            the world model has been fitted by a capture, physical *and* imagined trials and the
            held-out evaluation perceive through it (``CatchingTask(predictor=world_model)``);
            before the first capture they use the task's own predictor. With perception through
            the model a capture (world-model fit) happens every cycle, also with ``chi = 0``, so
            physical-only practice perceives as well as mixed practice. ``"regression"``: the
            task's own predictor throughout (the seed's per-flight quadratic fit by default).
        learner: how imagined trials update the MoMP: ``"power"``, ``"gradient"`` or
            ``"hybrid"`` (see :meth:`CatchingTask.practice`).
        physical_learner: the same for physical trials (default ``"power"``).
        gradient: the :class:`GradientLearner` of ``"gradient"``/``"hybrid"`` (or a dict of its
            arguments: ``lr``, ``max_grad_norm``, ``steps``, penalty weights); one learner
            serves every phase, so its Adam state persists over the cycles.
    """

    def __init__(self, task: CatchingTask, momp: MoMP,
                 world_model: WorldModel | str | None = "graybox", eta: int = 10,
                 chi: int = 30, cycles: int = 5, imagined_reward_weight: float = 1.0,
                 batch_size: int = 10, n_eval: int = 300, eval_seed: int = 12345,
                 divergence_threshold: float = 0.25, adapt_ratio: bool = True,
                 imagined_world=None, fit_iter: int = 30, widen: float = 1.0,
                 imagined_noise: float | None = 0.0, perception: str = "world_model",
                 body_model: ArmDynamics | SerialDynamics | str | None = "learned",
                 body_fit_iter: int = 5,
                 body_fit_trials: int = 20, body_fit_samples: int = 61,
                 learner: str = "power", physical_learner: str = "power",
                 gradient: GradientLearner | dict | None = None):
        if not isinstance(task, CatchingTask):
            raise TypeError(f"task: expected a tm.CatchingTask, got {type(task).__name__}")
        if not isinstance(momp, MoMP):
            raise TypeError(f"momp: expected a tm.MoMP, got {type(momp).__name__}")
        if isinstance(world_model, str):
            try:
                world_model = WorldModel(kind=world_model)
            except ValueError as exc:
                raise ValueError(f"world_model: {exc}") from None
        elif world_model is not None and not isinstance(world_model, WorldModel):
            raise TypeError(f"world_model: expected a tm.WorldModel, a kind name or None, got "
                            f"{type(world_model).__name__} {world_model!r}")
        if world_model is None and imagined_world is None and chi > 0:
            raise ValueError("world_model: needed for imagined practice (chi > 0) unless "
                             "imagined_world is given")
        if imagined_world is not None and not hasattr(imagined_world, "throw"):
            raise TypeError("imagined_world: expected an object with throw(n, generator=)")
        self.task, self.momp, self.world_model = task, momp, world_model
        self.eta = check_int(eta, "eta")
        self.chi = check_int(chi, "chi", minimum=0)
        self.cycles = check_int(cycles, "cycles")
        self.imagined_reward_weight = check_positive(imagined_reward_weight,
                                                     "imagined_reward_weight", allow_zero=True)
        self.batch_size = check_int(batch_size, "batch_size")
        self.n_eval = check_int(n_eval, "n_eval")
        self.eval_seed = check_int(eval_seed, "eval_seed", minimum=0)
        self.divergence_threshold = check_positive(divergence_threshold, "divergence_threshold")
        self.adapt_ratio = bool(adapt_ratio)
        self.imagined_world = imagined_world
        self.fit_iter = check_int(fit_iter, "fit_iter", minimum=0)
        self.widen = check_positive(widen, "widen", allow_zero=True)
        self.imagined_noise = None if imagined_noise is None else check_positive(
            imagined_noise, "imagined_noise", allow_zero=True)
        for name, value in (("learner", learner), ("physical_learner", physical_learner)):
            if value not in LEARNERS:
                raise ValueError(f"{name}: expected one of {LEARNERS}, got {value!r}")
        self.learner, self.physical_learner = learner, physical_learner
        if isinstance(gradient, dict):
            gradient = GradientLearner(momp, **gradient)
        if gradient is not None and (not isinstance(gradient, GradientLearner)
                                     or gradient.momp is not momp):
            raise ValueError(f"gradient: expected a tm.GradientLearner of momp or a dict of its "
                             f"arguments, got {gradient!r}")
        if gradient is None and {learner, physical_learner} != {"power"}:
            gradient = GradientLearner(momp)
        self.gradient = gradient
        if perception not in ("world_model", "regression"):
            raise ValueError(f"perception: expected 'world_model' or 'regression', "
                             f"got {perception!r}")
        self.perception = perception
        # True once a capture has fitted the world model the robot then perceives with
        self.model_perceives = False
        self.body_fit_iter = check_int(body_fit_iter, "body_fit_iter", minimum=0)
        self.body_fit_trials = check_int(body_fit_trials, "body_fit_trials")
        self.body_fit_samples = check_int(body_fit_samples, "body_fit_samples", minimum=2)
        self.body_model = self._body_model(body_model)
        ref = momp.stimuli
        g = torch.Generator(device=ref.device).manual_seed(self.eval_seed)
        self.eval_balls = task.world.throw(self.n_eval, generator=g)
        self.flights: list[BallTrajectories] = []
        # (joint reference, executed joints, sample intervals) of every physical trial
        self.executions: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
        self.reset()

    def _body_model(self, body_model):
        if self.task.body is None or body_model is None:
            return None
        if body_model == "learned":   # a tm.ArmDynamics or, for a SerialArm, a SerialDynamics
            return nominal_body(self.task.arm).to(self.momp.stimuli)
        if body_model == "truth":
            return self.task.body
        if isinstance(body_model, str):
            raise ValueError(f"body_model: expected 'learned', 'truth', a body model or None, "
                             f"got {body_model!r}")
        check_body(body_model)
        return body_model

    # ------------------------------------------------------------------------ phases
    def _practice(self, task: CatchingTask, n: int, generator: torch.Generator,
                  weight: float, store: bool) -> tuple[float, float]:
        """``n`` trials in batches, an update after each (via :meth:`CatchingTask.practice`,
        with ``physical_learner`` when storing the flights, ``learner`` in imagination).

        Returns:
            the mean reward of the catchable trials and its standard error (NaN if none).
        """
        learner = self.physical_learner if store else self.learner
        batches = task.practice(self.momp, n, self.batch_size, generator, weight, learner,
                                self.gradient)
        if store:
            self.flights.extend(b["balls"] for b in batches)
            if task.body is not None:  # (a distributed practice may not return executions)
                self.executions.extend((b["q_ref"], b["q"], b["dt"]) for b in batches
                                       if "q_ref" in b)
        rewards = [b["rewards"] for b in batches if b["catchable"]]
        if not rewards:
            return float("nan"), float("nan")
        r = torch.cat(rewards)
        se = float(r.std() / math.sqrt(r.numel())) if r.numel() > 1 else float("inf")
        return float(r.mean()), se

    def capture(self, generator: torch.Generator) -> tuple[object, float]:
        """Fit the world model and the throw distribution to all flights so far.

        Returns:
            the imagined world and the world model's fit error (position RMSE in metres of its
            rollouts over the stored flights; NaN when imagining in a given world).
        """
        if self.imagined_world is not None:
            return self.imagined_world, float("nan")
        flights = concat_throws(self.flights)
        wm = self.world_model
        for p in wm.parameters():
            p.requires_grad_(True)
        wm.fit(flights, n_iter=self.fit_iter, generator=generator)
        self.model_perceives = self.perception == "world_model"
        rmse = wm.history.final("rmse")
        physics = self.task.world
        dt = getattr(physics, "dt", None)
        duration = float(flights.end_times.max() - flights.start_times.min())
        noise = rmse / math.sqrt(3) if self.imagined_noise is None else self.imagined_noise
        noise = noise if math.isfinite(noise) else 0.0
        mind = Imagination(wm, flights, widen=self.widen, duration=duration, dt=dt,
                           noise_std=noise)
        return mind, float(rmse)

    def capture_body(self) -> float:
        """Fit the learnable body model to the most recent ``body_fit_trials`` executions.

        Returns:
            the fitted model's RMSE over them (executed joints, rad; NaN when nothing is
            fitted: no body, a fixed body model, or no execution yet).
        """
        body = self.body_model
        if body is None or not self.executions or not isinstance(body, torch.nn.Module):
            return float("nan")
        params = [p for p in body.parameters()]
        if not params or body is self.task.body:
            return float("nan")
        for p in params:
            p.requires_grad_(True)
        q_ref = torch.cat([e[0] for e in self.executions])[-self.body_fit_trials:]
        q = torch.cat([e[1] for e in self.executions])[-self.body_fit_trials:]
        dt = torch.cat([e[2] for e in self.executions])[-self.body_fit_trials:]
        T = self.body_fit_samples
        body.fit(q_ref[:, :T], q[:, :T], dt, n_iter=self.body_fit_iter)
        return body.history.final("rmse") if body.history.n_iter else float("nan")

    def evaluate(self) -> float:
        """Catch success on the fixed held-out physical throws (no exploration, no learning)."""
        _, info = self.perceiving(self.task).run(self.momp, self.n_eval, balls=self.eval_balls)
        return info.success_rate()

    def perceiving(self, task: CatchingTask) -> CatchingTask:
        """``task`` as the robot now perceives it: predicting catch points with the fitted world
        model (``perception="world_model"``, after the first capture), else unchanged."""
        if not self.model_perceives:
            return task
        task = copy.copy(task)
        task.predictor = self.world_model
        return task

    # -------------------------------------------------------------------------- run
    def reset(self) -> None:
        """Restart the cycle counters (``cycle``, ``physical_throws``, ``imagined_throws``,
        ``current_chi``, ``last_imagined``); the stored flights are kept."""
        self.cycle = 0
        self.physical_throws = self.imagined_throws = 0
        self.current_chi = self.chi
        self.last_imagined = float("nan")
        self.last_imagined_se = float("nan")

    def step_cycle(self, generator: torch.Generator) -> CycleRecord:
        """One cycle: ``eta`` physical trials, validation against the previous cycle's imagined
        reward, capture and ``current_chi`` imagined trials, then held-out evaluation.

        Advances the counters set by :meth:`reset`; randomness only from ``generator``.
        """
        cycle = self.cycle
        r_phys, se_phys = self._practice(self.perceiving(self.task), self.eta, generator, 1.0,
                                         store=True) if self.eta else (float("nan"), float("nan"))
        self.physical_throws += self.eta
        last_imagined = self.last_imagined
        gap = abs(last_imagined - r_phys) if not math.isnan(last_imagined) else float("nan")
        # A divergence must exceed the threshold and the two means' sampling noise (2 SE):
        # ten physical trials alone give a mean reward with an SE of about 0.1.
        noise = 2.0 * math.hypot(se_phys, self.last_imagined_se) if not math.isnan(gap) \
            else float("nan")
        diverged = not math.isnan(gap) and gap > max(self.divergence_threshold, noise)
        if diverged:
            log.warning("cycle %d: imagined reward %.3f vs physical %.3f (gap %.3f > %.3f)%s",
                        cycle, last_imagined, r_phys, gap, self.divergence_threshold,
                        "; halving imagined practice" if self.adapt_ratio else "")
            if self.adapt_ratio:
                self.current_chi //= 2
        chi = self.current_chi
        r_imag, wm_err, body_err = float("nan"), float("nan"), float("nan")
        perceive = (self.perception == "world_model" and self.world_model is not None
                    and self.imagined_world is None and bool(self.flights))
        if chi > 0 or perceive:
            if not self.flights and self.imagined_world is None:
                raise ValueError("eta: imagined practice needs physical flights to capture; "
                                 "got eta=0 and no imagined_world")
            mind, wm_err = self.capture(generator)
        if chi > 0:
            body_err = self.capture_body()  # the self-model serves imagery only
            r_imag, self.last_imagined_se = self._imagine(mind, chi, generator)
            self.imagined_throws += chi
            self.last_imagined = r_imag
        record = CycleRecord(
            cycle=cycle, physical_throws=self.physical_throws,
            imagined_throws=self.imagined_throws, chi=chi, world_model_error=wm_err,
            physical_reward=r_phys, imagined_reward=r_imag, eval_success=self.evaluate(),
            gap=gap, diverged=diverged, body_model_error=body_err)
        self.cycle += 1
        log.info("cycle %d: %s", cycle, record)
        return record

    def run(self, generator: torch.Generator | None = None, seed: int = 0) -> MentalHistory:
        """Run all cycles (:meth:`reset`, then :meth:`step_cycle` ``cycles`` times); randomness
        from ``generator`` (default: seeded with ``seed``).

        The MoMP, the world model and the stored flights are trained in place and are not reset:
        a second ``run`` continues from where the first ended. For a repeatable experiment build
        a fresh ``MentalTraining`` (with a fresh MoMP and world model) per run.

        Returns:
            :class:`MentalHistory`, one :class:`CycleRecord` per cycle.
        """
        check_generator(generator)
        seed = check_int(seed, "seed", minimum=0)
        if generator is None:
            generator = torch.Generator(device=self.momp.stimuli.device).manual_seed(seed)
        self.reset()
        return MentalHistory([self.step_cycle(generator) for _ in range(self.cycles)])

    def _imagine(self, mind, chi: int, generator: torch.Generator) -> tuple[float, float]:
        """``chi`` imagined trials with the world model and the body model frozen (checked
        bit-identical): the balls come from ``mind``, the arm executes through the body model.

        Returns the imagined trials' mean reward and its standard error."""
        frozen = {"world model": mind if isinstance(mind, Imagination) else None,
                  "body model": self.body_model
                  if isinstance(self.body_model, torch.nn.Module) else None}
        before = {}
        for name, module in frozen.items():
            if module is not None:
                for p in module.parameters():
                    p.requires_grad_(False)
                before[name] = _state_fingerprint(module)
        task = copy.copy(self.perceiving(self.task))
        task.world = mind
        task.body = self.body_model
        reward = self._practice(task, chi, generator, self.imagined_reward_weight, store=False)
        for name, state in before.items():
            after = frozen[name].state_dict()
            changed = [k for k, v in state.items() if not torch.equal(v, after[k])]
            if changed:
                raise RuntimeError(f"mental training changed the {name}: {changed}")
        return reward
