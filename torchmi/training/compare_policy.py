"""PoWER against gradient practice (and their hybrid) on the catching skill, in imagination.

:func:`compare_policy` answers the design question "gradient or EM?" at the level of the skill.
For every seed, a world model is fitted to ``n_physical`` physical flights and imagination is
captured from them (:class:`~torchmi.Imagination`); every learner then starts from the same MoMP
and practises the same number of imagined trials in the same batches, in the open and in the
obstacle scene. Held-out catch success on fixed *physical* throws is measured every
``eval_every`` batches (evaluation does not train), against imagined trials and wall time.

The arm executes through its body by default (``body=True``): physical trials through the
world's arm (:class:`~torchmi.ArmDynamics`, or MuJoCo's with ``world="mujoco"``), imagined ones
through :class:`~torchmi.ArmDynamics` with the true parameters.

The same learners also run inside the mental-training loop (:class:`~torchmi.MentalTraining`,
physical trials by PoWER, imagined ones by the learner): how many physical throws each needs to
reach the held-out success that physical-only PoWER practice has after
``mental["cycles"] * mental["eta"]`` throws.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence

import torch

from .._validation import check_int
from ..history import FitHistory
from ..momp import GradientLearner
from ..robot import ArmDynamics, PlanarArm
from ..tasks import CatchingTask, catching_momp, default_arm, obstacle_scene
from ..tasks.episode import LEARNERS
from ..world import BallPhysics, Imagination, WorldModel
from .compare import Comparison, MethodRun
from .mental import MentalTraining

SCENES = ("open", "obstacle")


def scene_task(arm: PlanarArm, world, scene: str, body=None) -> CatchingTask:
    """The catching task of a scene: ``"open"``, or ``"obstacle"`` (:func:`obstacle_scene`,
    with the imagined pre-selection of a free primitive); ``body`` executes the joint reference
    (None: the world's body if it has one, else kinematics)."""
    if scene not in SCENES:
        raise ValueError(f"scenes: expected entries of {SCENES}, got {scene!r}")
    obstacle = scene == "obstacle"
    return CatchingTask(arm, world, obstacles=obstacle_scene() if obstacle else [],
                        preselect=obstacle, body=body)


def _physical_world(world: str, arm: PlanarArm, dtype: torch.dtype):
    """The physical world: ``"torch"`` (:class:`BallPhysics`) or ``"mujoco"`` (ball and arm
    in :class:`torchmi.MujocoWorld`, the ``mujoco`` extra)."""
    if world == "torch":
        return BallPhysics(dtype=dtype)
    if world == "mujoco":
        from ..engines import MujocoWorld

        return MujocoWorld(arm, dtype=dtype)
    raise ValueError(f"world: expected 'torch' or 'mujoco', got {world!r}")


def _first_reaching(hist: FitHistory, target: float) -> tuple[float, float]:
    """First (trials, seconds) where the held-out success reaches ``target``; NaN if never."""
    for s, n, sec in zip(hist.success, hist.trials, hist.seconds, strict=True):
        if s >= target - 1e-12:
            return n, sec
    return math.nan, math.nan


def compare_policy(methods: Sequence[str] = LEARNERS, scenes: Sequence[str] = SCENES,
                   seeds: Sequence[int] = (0, 1, 2), n_physical: int = 20, imagined: int = 300,
                   batch_size: int = 10, eval_every: int = 3, n_eval: int = 300,
                   fit_iter: int = 20, learn_timing: bool = True,
                   gradient: Mapping | None = None, mental: Mapping | None = None,
                   body: bool = True, world: str = "torch",
                   dtype: torch.dtype = torch.float32) -> Comparison:
    """PoWER vs gradient vs hybrid practice of one MoMP in the same imagination.

    Args:
        methods: learners of :meth:`CatchingTask.practice` (``"power"``, ``"gradient"``,
            ``"hybrid"``).
        scenes: ``"open"`` and/or ``"obstacle"``.
        seeds: each seed draws the physical flights, the world model's initialisation, the
            held-out throws (seed + 10000) and the imagined throws.
        n_physical: physical flights the world model and the throw distribution are fitted to.
        imagined: imagined trials per learner; batch_size: trials per update.
        eval_every: batches between two held-out evaluations.
        n_eval: held-out physical throws.
        fit_iter: L-BFGS iterations of the world-model fit.
        learn_timing: learn the primitives' duration factors (gradient and hybrid; PoWER leaves
            them, so for PoWER the MoMP is the one without timing).
        gradient: arguments of :class:`GradientLearner` (``lr``, ``max_grad_norm``, ``steps``,
            penalty weights).
        mental: arguments of the mental-training comparison (``eta``, ``chi``, ``cycles``) or
            None to skip it.
        body: the arm executes its joint reference through its dynamics (physical trials
            through the world's arm, imagined ones through :class:`~torchmi.ArmDynamics` with
            the true parameters: the self-model's fit is :class:`MentalTraining`'s business,
            not this comparison's); False: a kinematic arm. ``world="mujoco"`` always has one.
        world: ``"torch"`` (:class:`BallPhysics`, :class:`~torchmi.ArmDynamics`) or
            ``"mujoco"`` (ball and arm in MuJoCo, :class:`torchmi.MujocoWorld`).

    Returns:
        :class:`Comparison` (task ``"policy"``), one method label ``"LEARNER (SCENE)"``; its
        histories hold ``success`` against ``trials`` and ``seconds`` (CPU time of practice,
        without the evaluations: on a shared machine wall time is noise); metrics: the final
        ``success``, its ``gain`` over the untrained MoMP, ``seconds`` and ``cpu_seconds`` of
        practice, ``to_power_trials``/``to_power_seconds`` (first point that reaches PoWER's
        final success at the same seed and scene), and with ``mental``: ``mental_success``
        (after the last cycle) and ``physical_to_match`` (physical throws to reach physical-only
        PoWER's final success; NaN if never).
    """
    for m in methods:
        if m not in LEARNERS:
            raise ValueError(f"methods: expected entries of {LEARNERS}, got {m!r}")
    for name, value in (("n_physical", n_physical), ("imagined", imagined),
                        ("batch_size", batch_size), ("eval_every", eval_every),
                        ("n_eval", n_eval)):
        check_int(value, name)
    gradient = dict(gradient or {})
    arm = default_arm().to(dtype)
    if world == "mujoco" and not body:
        raise ValueError("body: the MuJoCo world's arm is always a body; got body=False")
    physics = _physical_world(world, arm, dtype)
    # the torch world's arm and the robot's imagined body: the true dynamics (or none)
    model_body = ArmDynamics(arm).to(dtype) if body else None
    real_body = model_body if world == "torch" else None   # None: MuJoCo's arm
    runs: list[MethodRun] = []
    for seed in seeds:
        g = torch.Generator().manual_seed(int(seed))
        flights = physics.throw(n_physical, generator=g)
        wm = WorldModel("graybox", seed=int(seed)).to(dtype).fit(flights, n_iter=fit_iter,
                                                                 generator=g)
        for p in wm.parameters():
            p.requires_grad_(False)
        duration = float(flights.end_times.max() - flights.start_times.min())
        mind = Imagination(wm, flights, duration=duration, dt=physics.dt)
        held_out = physics.throw(n_eval, generator=torch.Generator().manual_seed(seed + 10_000))
        for scene in scenes:
            base = catching_momp(learn_timing=learn_timing).to(dtype)
            imagine = scene_task(arm, mind, scene, model_body)
            real = scene_task(arm, physics, scene, real_body)
            start = real.run(base, n_eval, balls=held_out)[1].success_rate()
            target_mental = None if mental is None else _physical_only(real, base, mental,
                                                                       n_eval, fit_iter, seed)
            block = []
            for method in methods:
                momp = copy.deepcopy(base)
                learner = GradientLearner(momp, **gradient) if method != "power" else None
                hist = FitHistory(method=method)
                hist.record(success=start, trials=0, seconds=0.0)
                gen = torch.Generator().manual_seed(int(seed) + 1)
                wall = cpu = 0.0
                n_batches = math.ceil(imagined / batch_size)
                for b in range(n_batches):
                    n = min(batch_size, imagined - b * batch_size)
                    w0, c0 = time.perf_counter(), time.process_time()
                    imagine.practice(momp, n, batch_size, gen, learner=method, gradient=learner)
                    wall += time.perf_counter() - w0
                    cpu += time.process_time() - c0
                    if (b + 1) % eval_every == 0 or b == n_batches - 1:
                        success = real.run(momp, n_eval, balls=held_out)[1].success_rate()
                        hist.record(success=success, trials=min(imagined, (b + 1) * batch_size),
                                    seconds=cpu)
                metrics = {"success": hist.success[-1], "gain": hist.success[-1] - start,
                           "seconds": wall, "cpu_seconds": cpu}
                if mental is not None:
                    metrics.update(_mental(real, base, method, gradient, mental, n_eval,
                                           fit_iter, int(seed), target_mental))
                block.append(MethodRun(f"{method} ({scene})", int(seed), hist, metrics))
            power = [r for r in block if r.method.startswith("power")]
            target = power[0].history.success[-1] if power else math.nan
            for r in block:
                r.metrics["to_power_trials"], r.metrics["to_power_seconds"] = \
                    _first_reaching(r.history, target)
            runs.extend(block)
    order = [f"{m} ({s})" for s in scenes for m in methods]
    runs.sort(key=lambda r: order.index(r.method))
    return Comparison("policy", runs, "success", True,
                      f"{imagined} imagined trials (batches of {batch_size}) after "
                      f"{n_physical} physical flights; held-out success on {n_eval} "
                      f"physical throws ({world} world, "
                      f"{'body' if body else 'kinematic arm'})",
                      time_label="CPU time of practice (s, 1 thread)")


def _loop_settings(mental: Mapping, n_eval: int, fit_iter: int, seed: int) -> dict:
    return {"eta": int(mental.get("eta", 10)), "cycles": int(mental.get("cycles", 5)),
            "n_eval": n_eval, "fit_iter": fit_iter, "eval_seed": seed + 20_000}


def _physical_only(real: CatchingTask, base, mental: Mapping, n_eval: int, fit_iter: int,
                   seed: int) -> float:
    """Held-out success of physical-only PoWER practice after ``cycles * eta`` throws (with a
    world model too: the loop perceives through it, so both perceive alike)."""
    mt = MentalTraining(real, copy.deepcopy(base),
                        world_model=WorldModel("graybox", seed=seed).to(base.stimuli.dtype),
                        chi=0, **_loop_settings(mental, n_eval, fit_iter, seed))
    return mt.run(seed=seed).final_success


def _mental(real: CatchingTask, base, method: str, gradient: dict, mental: Mapping,
            n_eval: int, fit_iter: int, seed: int, target: float) -> dict[str, float]:
    """The mental-training loop with ``method`` for the imagined trials (physical: PoWER):
    its final success and the physical throws it needs to reach ``target``."""
    mt = MentalTraining(real, copy.deepcopy(base),
                        world_model=WorldModel("graybox", seed=seed).to(base.stimuli.dtype),
                        chi=int(mental.get("chi", 90)), learner=method,
                        gradient=None if method == "power" else gradient,
                        **_loop_settings(mental, n_eval, fit_iter, seed))
    hist = mt.run(seed=seed)
    reach = [c.physical_throws for c in hist.cycles if c.eval_success >= target - 1e-12]
    return {"mental_success": hist.final_success, "physical_only_success": target,
            "physical_to_match": float(reach[0]) if reach else math.nan}


__all__ = ["SCENES", "compare_policy", "scene_task"]
