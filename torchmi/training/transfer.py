"""Transfer of a task-space skill between robots: planar 2-link arm <-> 3-D serial arm.

The two catching tasks share the world (balls fly in world coordinates, z up) but not the task
space: the planar arm plans in its plane ``y = 0`` (2-D points: world x, world z), the serial arm
in 3-D world coordinates. A :class:`TaskFrame` is the explicit affine map between them,

    p3 = origin + s A p2         (embed, 2-D -> 3-D)        p2 = A^T (p3 - origin) / s   (project)

with ``A`` ``(3, 2)`` orthonormal columns (the plane's axes in the world) and ``s`` a scale. The
default (:meth:`TaskFrame.between`) keeps the plane's world axes (world x, world z: the vertical
plane both robots' throws are aimed at), puts the planar arm's base on the serial arm's
shoulder (the centres of their workspaces) and scales by the ratio of their outer reaches.

**What transfers** (:func:`map_momp`), for every primitive of the MoMP:

* the *primitive shapes*: a DMP is linear in its start, goal and weights, so the DMP of the
  mapped demonstration is a weight map. For feature-scaled primitives (the planar catching
  MoMP's, :func:`torchmi.catching_momp`) the map is exact for any frame: the forcing becomes
  ``F' = L F`` with Hoffmann's form in the new space (see :func:`map_primitives`), and the
  shape keeps rotating and scaling towards any new goal (for goals off the plane too). For
  unscaled primitives (the iiwa's :func:`torchmi.serial_catching_momp`) each dimension is an
  independent DMP, so the map is exact when the frame is axis-aligned (a selection of
  coordinates with signs and one scale): the projection onto the x-z plane is.
  Planned path on the new robot = ``L`` (planned path on the old one) + ``b`` exactly, for
  start, goal and stimulus that are mapped points (tested).
* the *goal offsets* ``delta_i`` (mapped as displacements, ``L delta_i``);
* the *gate over ball features*: the stimuli (catch points) are mapped points and the (isotropic)
  kernel bandwidth scales by ``s``, so the gate of a mapped stimulus is the old gate;
  the *responsibilities* ``gamma`` (and their counts) are kept;
* the *timing*: both tasks plan in the movement's normalised time (interception at ``s = 1``
  of the predicted duration), and learned duration factors (``learn_timing``) are kept;
* the exploration scales (weights: the same forcing perturbation in the new units, times ``s``;
  offsets: times ``s``);
* the world model (ball flight is robot-independent and both tasks share the world frame).

**What does not**: the PoWER memory (rollouts in the other robot's parameters, rewarded on the
other robot; the mapped MoMP starts with an empty one), the body model (the other robot's
dynamics), the throw distribution (each robot's thrower aims at its own workspace; it is
captured again from the new robot's flights), a fitted MoE gate (``MoMP.fit_gate``: refused),
and the iiwa's cup orientation (derived from the ball by the task, not learned). The
off-plane direction of an embedded skill is unexplored by the planar arm: the shapes rotate
into it, nothing was learned about it.

:func:`transfer_experiment` measures what a transferred start buys: held-out success against
physical throws on the target robot from the transferred skill and from the target's own
untrained MoMP, with and without imagery (``torchmi experiment transfer``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

from .._validation import as_tensor, check_choice, check_finite, check_positive
from ..dmp import DMP
from ..errors import ShapeError
from ..momp import MoMP
from ..tasks import CatchingTask, SerialCatchingTask
from .skills import Skill, describe_robot, describe_task

__all__ = ["TaskFrame", "map_momp", "map_primitives", "transfer_skill"]

_TOL = 1e-9


@dataclass(frozen=True)
class TaskFrame:
    """The embedding ``p3 = origin + scale * axes @ p2`` of a planar task space in 3-D.

    Attributes:
        origin: ``(3,)`` world point of the plane coordinates' origin.
        axes: ``(3, 2)`` orthonormal columns, the plane's axes in the world.
        scale: ``s > 0``, metres of the 3-D space per metre of the plane.
    """

    origin: Tensor
    axes: Tensor
    scale: float

    def __post_init__(self) -> None:
        origin = check_finite(as_tensor(self.origin, "origin", dtype=torch.float64), "origin")
        axes = check_finite(as_tensor(self.axes, "axes", dtype=torch.float64), "axes")
        if origin.shape != (3,):
            raise ShapeError(f"origin: expected shape (3,), got {tuple(origin.shape)}")
        if axes.shape != (3, 2):
            raise ShapeError(f"axes: expected shape (3, 2) (the plane's two axes in the world), "
                             f"got {tuple(axes.shape)}")
        if not torch.allclose(axes.T @ axes, torch.eye(2, dtype=axes.dtype), atol=1e-9):
            raise ValueError(f"axes: expected orthonormal columns, got {axes.tolist()}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "scale", check_positive(self.scale, "scale"))

    @classmethod
    def between(cls, planar: CatchingTask | dict, serial: CatchingTask | dict,
                scale: float | None = None, axes: Tensor | None = None) -> TaskFrame:
        """The default frame between a planar and a serial robot (tasks or robot descriptions,
        :func:`describe_robot`): the plane keeps its world axes (or ``axes``), the planar
        workspace centre (arm base) lands on the serial one (shoulder), and ``scale`` defaults to
        the ratio of the outer reaches ``r_max(serial) / r_max(planar)``."""
        p, q = (describe_robot(x) if isinstance(x, CatchingTask) else x
                for x in (planar, serial))
        for arg, desc, kind in (("planar", p, "planar"), ("serial", q, "serial")):
            if not isinstance(desc, dict) or desc.get("kind") != kind:
                raise ValueError(f"{arg}: expected a {kind} robot's task or description, got "
                                 f"{desc.get('name') if isinstance(desc, dict) else desc!r}")
        ps, qs = p["task_space"], q["task_space"]
        A = torch.tensor(ps["axes"], dtype=torch.float64) if axes is None else \
            as_tensor(axes, "axes", dtype=torch.float64)
        s = qs["reach"][1] / ps["reach"][1] if scale is None else check_positive(scale, "scale")
        # the planar centre in its own plane coordinates, then onto the serial centre
        plane_origin = torch.tensor(ps["origin"], dtype=torch.float64)
        plane_axes = torch.tensor(ps["axes"], dtype=torch.float64)
        centre2 = plane_axes.T @ (torch.tensor(ps["centre"], dtype=torch.float64) - plane_origin)
        origin = torch.tensor(qs["centre"], dtype=torch.float64) - s * (A @ centre2)
        return cls(origin, A, s)

    def linear(self, direction: str) -> tuple[Tensor, Tensor]:
        """``(L, b)`` of the map ``y -> L y + b``: ``"embed"`` ``L (3, 2)``, ``"project"``
        ``L (2, 3)``."""
        check_choice(direction, "direction", ("embed", "project"))
        if direction == "embed":
            return self.scale * self.axes, self.origin
        return self.axes.T / self.scale, -(self.axes.T @ self.origin) / self.scale

    def embed(self, p: Tensor) -> Tensor:
        """Plane points ``(..., 2)`` -> world points ``(..., 3)``."""
        L, b = self.linear("embed")
        p = as_tensor(p, "p")
        return p @ L.T.to(p) + b.to(p)

    def project(self, p: Tensor) -> Tensor:
        """World points ``(..., 3)`` -> plane coordinates ``(..., 2)`` (orthogonal projection)."""
        L, b = self.linear("project")
        p = as_tensor(p, "p")
        return p @ L.T.to(p) + b.to(p)

    def to_dict(self) -> dict:
        """Plain data (for a skill's ``info``)."""
        return {"origin": self.origin.tolist(), "axes": self.axes.tolist(), "scale": self.scale}


def _selection(L: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
    """For ``L`` a signed, scaled coordinate selection (at most one non-zero per row and per
    column, all of one magnitude): ``(source index (D',), gain (D',), has a source (D',))``."""
    nz = L.abs() > _TOL
    if bool((nz.sum(0) > 1).any()) or bool((nz.sum(1) > 1).any()):
        return None
    mags = L.abs()[nz]
    if mags.numel() and float(mags.max() - mags.min()) > _TOL * float(mags.max()):
        return None
    src = L.abs().argmax(-1)
    gain = L.gather(1, src[:, None])[:, 0]
    return src, gain, nz.any(-1)


def map_primitives(dmp: DMP, L: Tensor, b: Tensor) -> DMP:
    """The batch of DMPs whose rollouts are ``L y(t) + b`` for mapped starts and goals.

    A DMP ``tau dz = alpha_z (beta_z (g - y) - z) + F``, ``tau dy = z`` is linear, so
    ``y' = L y + b`` (starts, goals, demo start/goal mapped alike; velocities by ``L``) solves
    the DMP with forcing ``F' = L F``. With feature scaling ``F = gate S (diag(c) phi.w
    - K m*(g_d - y0_d))`` (``S``: the similarity from the demo's start-goal vector ``a`` to the new
    one, ``c_d = K`` or ``a_d`` and ``m_d = 1`` or 0 for Hoffmann's or Ijspeert's form): when
    ``L`` is a scaled isometry on the vectors involved, ``S' L = L S``, so Hoffmann's form with
    feature scaling in the new space, ``F' = K S' (phi.w' - L a)``, gives ``F' = L F`` for

        w' = L diag(c) w / K + L((1 - m) * a) 1^T            (the basis sums to 1).

    Without feature scaling each dimension is an independent DMP: ``L`` must select coordinates
    (gain ``+-s``); Ijspeert's weights carry over, Hoffmann's scale by the gain, and new
    dimensions (an embedding's normal) get Hoffmann's form with zero weights (a smooth reach).

    Args:
        dmp: a :class:`DMP` with ``batch_shape=(K,)`` (imitated).
        L: ``(D', D)``; b: ``(D',)``.

    Raises:
        TypeError: not a plain :class:`DMP` (e.g. a FinalVelocityDMP).
        ValueError: the map is not exact for these primitives (see above), naming ``L``.
    """
    if type(dmp) is not DMP:
        raise TypeError(f"dmp: expected a tm.DMP (feature-scaled or not), got "
                        f"{type(dmp).__name__}")
    ref = dmp.weights
    L, b = L.to(ref), b.to(ref)
    D_out, D = L.shape
    if D != dmp.n_dims or b.shape != (D_out,):
        raise ShapeError(f"L: expected shape (D', {dmp.n_dims}) with b (D',), got L "
                         f"{tuple(L.shape)}, b {tuple(b.shape)}")
    k = dmp.alpha_z * dmp.beta_z
    hof = dmp.hoffmann_dims
    amp = dmp.demo_goal - dmp.demo_y0                                   # (K, D)
    w = dmp.weights.detach()                                            # (K, D, N)
    kwargs = {"n_dims": D_out, "n_basis": dmp.n_basis, "alpha_z": dmp.alpha_z,
              "beta_z": dmp.beta_z, "alpha_x": dmp.phase.alpha_x, "phase": dmp.phase.name,
              "batch_shape": list(dmp.batch_shape), "overlap": dmp.overlap}
    if dmp.feature_scaling:
        sv = torch.linalg.svdvals(L)
        rank = int((sv > _TOL * sv.max()).sum())
        s = sv[:rank]
        in_rows = torch.linalg.pinv(L) @ L                               # projector, (D, D)
        off = (amp - amp @ in_rows.T).norm(dim=-1) > 1e-6 * amp.norm(dim=-1).clamp_min(1e-12)
        if float(s.max() - s.min()) > 1e-9 * float(s.max()) or bool(off.any()):
            raise ValueError(f"L: a feature-scaled primitive maps exactly only by a scaled "
                             f"isometry of the plane its demonstrations span; got singular "
                             f"values {sv.tolist()} with "
                             f"{int(off.sum())} demonstration(s) off that plane")
        c = torch.where(hof, torch.full_like(amp, k), amp)
        w_new = (L @ (c[..., None] * w)) / k + (L @ torch.where(hof, 0.0, amp)[..., None])
        out = DMP(formulation="hoffmann", feature_scaling=True, **kwargs).to(ref)
    else:
        sel = _selection(L)
        if sel is None:
            raise ValueError(f"L: primitives without feature scaling map exactly only by an "
                             f"axis-aligned frame (each task-space axis onto one axis); got "
                             f"{L.tolist()}. Use feature-scaled primitives "
                             f"(DMP(feature_scaling=True)) for a rotated frame")
        src, gain, has = sel
        w_src, hof_src = w[..., src, :], hof[..., src]                   # (K, D', N), (K, D')
        w_new = torch.where(hof_src[..., None], gain[:, None] * w_src, w_src)
        w_new = torch.where(has[:, None], w_new, 0.0)
        out = DMP(formulation="auto", feature_scaling=False, **kwargs).to(ref)
        out.hoffmann_dims.copy_(torch.where(has, hof_src, True))
    with torch.no_grad():
        out.weights.copy_(w_new)
        out.demo_y0.copy_(dmp.demo_y0 @ L.T + b)
        out.demo_goal.copy_(dmp.demo_goal @ L.T + b)
        out.demo_yd0.copy_(dmp.demo_yd0 @ L.T)
        out.tau.copy_(dmp.tau)
        out.dt.copy_(dmp.dt)
        out.n_samples.copy_(dmp.n_samples)
    return out


def map_momp(momp: MoMP, frame: TaskFrame, direction: str) -> MoMP:
    """The MoMP ``momp`` mapped through ``frame``: ``"embed"`` (2-D -> 3-D) or ``"project"``.

    Primitives by :func:`map_primitives`; stimuli as points; the isotropic bandwidth, goal
    offsets and offset exploration scale by ``s`` (``1/s`` projecting); the weight exploration by
    the same forcing perturbation in the new weights' units; responsibilities and timing kept;
    the PoWER memory starts empty (see the module docstring). Cartesian primitives (position +
    orientation, ``serial_catching_momp(orientation=True)``) are projected by their position
    part; the orientation (weights, orientation goal offsets, their scale) has no image in the
    plane and is dropped.

    Raises:
        ValueError: a fitted MoE gate, an anisotropic bandwidth, stimuli that are not task-space
            points, or a map that is not exact for the primitives (naming the argument).
    """
    if not isinstance(momp, MoMP):
        raise TypeError(f"momp: expected a tm.MoMP, got {type(momp).__name__}")
    if not isinstance(frame, TaskFrame):
        raise TypeError(f"frame: expected a tm.TaskFrame, got {type(frame).__name__}")
    L, b = frame.linear(direction)
    if momp.n_dims != L.shape[1] or momp.stimulus_dim != momp.n_dims:
        raise ValueError(f"momp: expected {L.shape[1]}-D primitives with {L.shape[1]}-D "
                         f"stimuli (task-space points) to {direction}, got {momp.n_dims}-D "
                         f"primitives and {momp.stimulus_dim}-D stimuli")
    if momp.gate_model is not None:
        raise ValueError("momp: a fitted MoE gate (MoMP.fit_gate) is not transferred; transfer "
                         "the kernel gate (fit the gate again on the new robot)")
    h = momp.bandwidth
    if float(h.max() - h.min()) > 1e-12 * float(h.max()):
        raise ValueError(f"momp: an anisotropic bandwidth {h.tolist()} has no exact image "
                         f"under a rotating frame; expected one bandwidth for all dimensions")
    ref = momp.stimuli
    L, b = L.to(ref), b.to(ref)
    gain = frame.scale if direction == "embed" else 1.0 / frame.scale
    # Cartesian primitives (the iiwa's with orientation) project by their position part: the
    # plane has no orientation to carry the cup's (its weights, offsets, scale are dropped)
    old = momp.primitives.position if momp.cartesian else momp.primitives
    prim = map_primitives(old, L, b)
    # weight exploration: the same forcing perturbation in the new weights' units. Per old
    # dimension one unit of weight noise moves the new weights by gain * c_d / K (feature
    # scaling, see map_primitives; c_d = K or the demo's amplitude), else by the gain (Hoffmann)
    # or 1 (Ijspeert: its weights carry over).
    k = old.alpha_z * old.beta_z
    if old.feature_scaling:
        c = torch.where(old.hoffmann_dims, torch.full_like(old.demo_y0, k),
                        old.demo_goal - old.demo_y0).abs()
        per_dim = gain * c / k
    else:
        per_dim = torch.where(old.hoffmann_dims, gain, 1.0).to(ref)
    factor = per_dim.square().mean(-1).sqrt()                            # (K,)
    out = MoMP(prim, momp.stimuli @ L.T + b, (h[0] * gain).expand(L.shape[0]),
               kappa=momp.kappa, xi=momp.xi,
               weight_std=momp.weight_std * float(factor.mean()),
               offset_std=momp.offset_std * gain, learn_offsets=momp.learn_offsets,
               adapt_exploration=momp.adapt_exploration,
               min_std_fraction=momp.min_std_fraction, memory=momp.power.memory,
               n_best=momp.power.n_best, learn_timing=momp.learn_timing,
               timing_std=momp.timing_std).to(ref)
    with torch.no_grad():
        out.goal_offset.copy_(momp.goal_offset @ L.T)
        if momp.log_duration is not None:
            out.log_duration.copy_(momp.log_duration)
        out.gamma.copy_(momp.gamma)
        out.resp_n.copy_(momp.resp_n)
        out.resp_s.copy_(momp.resp_s)
        out.std.copy_(torch.stack([momp.std[:, 0] * factor, momp.std[:, 1] * gain], -1))
    return out


def transfer_skill(skill: Skill, task: CatchingTask, frame: TaskFrame | None = None,
                   name: str | None = None) -> Skill:
    """``skill`` (learned on one robot) mapped onto ``task``'s robot, as a new :class:`Skill`.

    Planar -> serial embeds the plane (:meth:`TaskFrame.between` by default), serial -> planar
    projects onto it. The world model is kept (the ball's flight does not depend on the robot);
    the body model is not (it is the other robot's). ``info["transferred_from"]`` records the
    source and the frame.

    Raises:
        ValueError: the skill is already for this kind of robot and task space (use
            ``skill.policy(task)``), or its task is another task.
    """
    if not isinstance(skill, Skill):
        raise TypeError(f"skill: expected a tm.Skill, got {type(skill).__name__}")
    if not isinstance(task, CatchingTask):
        raise TypeError(f"task: expected a tm.CatchingTask or tm.SerialCatchingTask, got "
                        f"{type(task).__name__}")
    target = describe_robot(task)
    source = skill.robot
    if source["kind"] == target["kind"]:
        raise ValueError(f"task: the skill already is for a {source['kind']} robot "
                         f"({source['name']}); use skill.policy(task) on {target['name']}")
    if skill.task.get("name") != describe_task(task)["name"]:
        raise ValueError(f"task: the skill is for the task {skill.task.get('name')!r}, not "
                         f"{describe_task(task)['name']!r}")
    embed = source["kind"] == "planar"
    if frame is None:
        frame = TaskFrame.between(source, target) if embed else TaskFrame.between(target,
                                                                                  source)
    momp = map_momp(skill.momp, frame, "embed" if embed else "project")
    info = {"transferred_from": {"name": skill.name, "robot": source["name"],
                                 "info": skill.info},
            "frame": frame.to_dict(), "direction": "embed" if embed else "project"}
    world_model = None if skill.world_model is None else copy.deepcopy(skill.world_model)
    return Skill(momp, target, describe_task(task), world_model, None,
                 name or f"{skill.name}-to-{target['name']}", info)


# ------------------------------------------------------------------------------ experiment
def _learning_curve(task: CatchingTask, momp: MoMP, eta: int, chi: int, cycles: int,
                    n_eval: int, eval_seed: int, seed: int, body_model) -> tuple[list, object]:
    """Held-out success before practice and after each cycle of :class:`MentalTraining`."""
    from .mental import MentalTraining

    run = MentalTraining(task, momp, world_model="graybox", eta=eta, chi=chi, cycles=cycles,
                         n_eval=n_eval, eval_seed=eval_seed, body_model=body_model)
    before = run.evaluate()
    hist = run.run(seed=seed)
    return [before, *hist.column("eval_success")], run


def throws_to_level(curve: Sequence[float], eta: int, level: float) -> int | None:
    """Physical throws after which held-out success first reaches ``level`` (``curve[i]``:
    after ``i * eta`` throws); None if it never does."""
    for i, value in enumerate(curve):
        if value >= level:
            return i * eta
    return None


def transfer_experiment(seeds: Sequence[int] = (0, 1, 2), eta: int = 10, chi: int = 30,
                        cycles: int = 4, source_cycles: int = 4, n_eval: int = 100,
                        level: float = 0.7, reverse_level: float = 0.6, world: str = "mujoco",
                        directions: Sequence[str] = ("forward", "reverse"),
                        starts: Sequence[str] = ("scratch", "transfer"),
                        database: str | Path | None = None,
                        progress: Callable[[str], None] | None = None) -> list[dict]:
    """What a skill transferred from the other robot buys, in physical throws.

    Per seed:

    1. *source*: the planar 2-link arm (with its body, :class:`ArmDynamics`) learns to catch by
       the planar mental training (``source_cycles`` cycles of ``eta`` physical and ``chi``
       imagined throws, :func:`torchmi.catching_momp`); the skill (MoMP, world model, learned
       body model) is stored in a :class:`SkillDatabase` and read back from it;
    2. *target*: the iiwa (:class:`SerialCatchingTask`; physical world MuJoCo, or the torch
       ball physics with the torch body for ``world="torch"``) practises ``cycles`` cycles of
       ``eta`` physical throws from (a) its own untrained MoMP
       (:func:`torchmi.serial_catching_momp`) or (b) the transferred skill
       (:func:`transfer_skill`), each without (``chi = 0``) and with ``chi`` imagined throws
       per cycle (a fresh gray-box world model, the torch body as self-model); (c) as (b),
       perceiving through the source skill's world model until the iiwa's first capture (so
       also before any practice), instead of the per-flight regression (``starts`` picks
       among ``"scratch"``, ``"transfer"``, ``"transfer+wm"``; (a) always runs when
       ``"reverse"`` needs its skill);
    3. ``"reverse"`` in ``directions``: the iiwa's skill from (a) with imagery (stored in the
       database by step 2, or read from ``database`` when ``"forward"`` is not run) is
       projected onto the plane, and the planar arm practises from it vs from its own untrained
       MoMP, likewise.

    Held-out physical success (``n_eval`` throws, never practised on) is measured before
    practice and after every cycle. ``throws`` is the first physical budget at which it reaches
    ``level`` (``reverse_level`` for the planar target), None if never within the budget.

    Returns:
        one row per (direction, start, imagery, seed): ``curve`` (success after 0, eta, ...
        physical throws), ``throws``, ``final``, and the CPU seconds of the run.
    """
    import tempfile
    import time

    from ..engines import SerialMujocoWorld
    from ..engines.mujoco_serial import iiwa_release
    from ..robot import SerialArm, SerialDynamics
    from ..tasks import catching_momp, serial_catching_momp
    from ..world import BallPhysics
    from .experiments import catching_setting
    from .skills import SkillDatabase

    check_choice(world, "world", ("mujoco", "torch"))
    if isinstance(starts, str) or not set(starts) <= {"scratch", "transfer", "transfer+wm"}:
        raise ValueError(f"starts: expected some of 'scratch', 'transfer', 'transfer+wm', got "
                         f"{starts!r}")
    if "reverse" in directions and "forward" in directions and "scratch" not in starts:
        starts = ("scratch", *starts)
    if isinstance(directions, str) or not directions or \
            not set(directions) <= {"forward", "reverse"}:
        raise ValueError(f"directions: expected 'forward' and/or 'reverse', got {directions!r}")
    say = progress or (lambda line: None)
    db = SkillDatabase(database if database is not None else tempfile.mkdtemp(prefix="skills-"))
    rows: list[dict] = []

    def iiwa_task() -> SerialCatchingTask:
        if world == "mujoco":
            physical = SerialMujocoWorld(dtype=torch.float64)
            arm = physical.arm
        else:
            arm = SerialArm.iiwa()
            physical = BallPhysics(release=iiwa_release(), dtype=torch.float64)
        # the torch body executes physically without MuJoCo, and imagines in both cases
        return SerialCatchingTask(arm, physical, body=SerialDynamics.iiwa(arm))

    def record(direction, start, imagery, seed, curve, lvl, cpu) -> None:
        rows.append({"direction": direction, "start": start, "imagery": imagery, "seed": seed,
                     "curve": [round(c, 4) for c in curve], "throws": throws_to_level(
                         curve, eta, lvl), "final": curve[-1], "level": lvl, "cpu_s": cpu})
        say(f"{direction} {start:>8} imagery={imagery!s:5} seed {seed}: success "
            f"{[round(c, 2) for c in curve]} ({cpu:.0f} cpu s)")

    def forward(seed: int, eval_seed: int) -> None:
        # 1. the planar source skill, through the database
        cpu = time.process_time()
        planar = catching_setting("torch", body=True)
        source_momp = catching_momp().to(torch.float64)
        curve, run = _learning_curve(planar, source_momp, eta, chi, source_cycles, n_eval,
                                     eval_seed, seed, "learned")
        db.add(Skill.from_task(planar, source_momp, run.world_model, run.body_model,
                               name=f"planar-seed{seed}",
                               info={"physical_throws": eta * source_cycles,
                                     "imagined_throws": chi * source_cycles,
                                     "eval_success": curve[-1]}), overwrite=True)
        record("planar source", "scratch", True, seed, curve, reverse_level,
               time.process_time() - cpu)
        # 2. the iiwa from scratch or from the transferred skill, without and with imagery
        source = db.load(f"planar-seed{seed}")
        for start in starts:
            for imagery in (False, True):
                cpu = time.process_time()
                task = iiwa_task()
                if start == "scratch":
                    g = torch.Generator().manual_seed(seed)
                    momp = serial_catching_momp(task, task.world.throw(10, generator=g))
                else:
                    skill = transfer_skill(source, task)
                    momp = skill.policy(task).to(torch.float64)
                    if start == "transfer+wm":  # perceive through the source's world model
                        task.predictor = skill.world_model  # until the first capture
                curve, run = _learning_curve(task, momp, eta, chi if imagery else 0, cycles,
                                             n_eval, eval_seed, seed, "truth")
                record("planar->iiwa", start, imagery, seed, curve, level,
                       time.process_time() - cpu)
                if start == "scratch" and imagery:
                    db.add(Skill.from_task(task, momp, run.world_model, None,
                                           name=f"iiwa-seed{seed}",
                                           info={"physical_throws": eta * cycles,
                                                 "imagined_throws": chi * cycles,
                                                 "eval_success": curve[-1]}), overwrite=True)

    def reverse(seed: int, eval_seed: int) -> None:
        # 3. the reverse: the iiwa's skill projected onto the planar arm's plane
        source = db.load(f"iiwa-seed{seed}")
        for start in ("scratch", "transfer"):
            for imagery in (False, True):
                cpu = time.process_time()
                task = catching_setting("torch", body=True)
                momp = (catching_momp().to(torch.float64) if start == "scratch" else
                        transfer_skill(source, task).policy(task))
                curve, _ = _learning_curve(task, momp, eta, chi if imagery else 0, cycles,
                                           n_eval, eval_seed, seed, "learned")
                record("iiwa->planar", start, imagery, seed, curve, reverse_level,
                       time.process_time() - cpu)

    for seed in seeds:
        eval_seed = 10_000 + seed
        if "forward" in directions:
            forward(seed, eval_seed)
        if "reverse" in directions:
            reverse(seed, eval_seed)
    return rows


def summarise_transfer(rows: Sequence[dict]) -> list[dict]:
    """Per (direction, start, imagery): mean and sd over seeds of the success after each budget,
    the throws to the level per seed, and the mean of those that reached it."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault((r["direction"], r["start"], r["imagery"]), []).append(r)
    out = []
    for (direction, start, imagery), rs in groups.items():
        curves = torch.tensor([r["curve"] for r in rs], dtype=torch.float64)
        sd = curves.std(0, unbiased=False) if len(rs) > 1 else torch.zeros(curves.shape[1])
        throws = [r["throws"] for r in rs]
        reached = [t for t in throws if t is not None]
        out.append({"direction": direction, "start": start, "imagery": imagery,
                    "seeds": [r["seed"] for r in rs], "mean": curves.mean(0).tolist(),
                    "sd": sd.tolist(), "throws": throws, "level": rs[0]["level"],
                    "throws_mean": sum(reached) / len(reached) if reached else math.nan,
                    "reached": f"{len(reached)}/{len(rs)}"})
    return out
