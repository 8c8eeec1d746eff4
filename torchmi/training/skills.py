"""Skill records and a skill database (thesis future work 3: model databases).

A *skill* is what a robot learned for a task, stored with a description of the robot and the task
it was learned on, so that it can be found again, reused on the same robot or mapped onto another
(:mod:`torchmi.training.transfer`):

* the policy: the :class:`MoMP` in task space (primitives, gate over the stimulus, goal offsets,
  responsibilities, exploration state and PoWER memory);
* the world model (:class:`WorldModel`) it perceived and imagined with, if any;
* the body model (the learned self-model, :class:`ArmDynamics` or :class:`SerialDynamics`), if any;
* ``robot``: name, kind (``"planar"`` | ``"serial"``), degrees of freedom, the arm's own config,
  and the task space: its dimension, its embedding in the world (``origin + axes @ p``: the planar
  arm's plane ``y = 0`` has axes world x and world z), the workspace centre, reach and rest;
* ``task``: the task's name and settings (observe time, phase step, reward scale ...);
* ``info``: free JSON (how it was learned, what it achieved, where it was transferred from).

:class:`Skill` is an ``nn.Module`` with ``config()``, so ``tm.save(skill, path)`` and
``tm.load(path)`` store and rebuild it like any torchmi module (one file, data only, written
atomically). :class:`SkillDatabase` is a directory of such files, listed and queried by robot and
task from their records without rebuilding the modules.
"""

from __future__ import annotations

import copy
import os
import re
from pathlib import Path

import torch
from torch import nn

from ..errors import CheckpointError
from ..io import checkpoint_record, load, save
from ..momp import MoMP
from ..robot import ArmDynamics, PlanarArm, SerialArm, SerialDynamics
from ..tasks import CatchingTask, SerialCatchingTask
from ..world import WorldModel

__all__ = ["Skill", "SkillDatabase", "describe_robot", "describe_task"]

_BODIES = {"ArmDynamics": ArmDynamics, "SerialDynamics": SerialDynamics}
_ARMS = {"PlanarArm": PlanarArm, "SerialArm": SerialArm}
_NAME = re.compile(r"^[A-Za-z0-9_.+-]+$")


def _check_task(task) -> None:
    if not isinstance(task, CatchingTask):
        raise TypeError(f"task: expected a tm.CatchingTask or tm.SerialCatchingTask, got "
                        f"{type(task).__name__}")


def describe_robot(task: CatchingTask) -> dict:
    """The robot of ``task`` as plain data: name, kind, DoF, arm config and task space.

    The task space is ``dim``-dimensional; a point ``p`` of it is the world point
    ``origin + axes @ p`` (``axes`` ``(3, dim)``). ``centre`` (world) and ``reach``
    ``(r_min, r_max)`` give the workspace the task catches in (the planar arm's annulus around
    its base; the serial arm's dexterous shell around its shoulder, above ``z_min``), ``rest`` the
    hand's start in task-space coordinates.
    """
    _check_task(task)
    arm = task.arm
    if isinstance(task, SerialCatchingTask):
        found = re.search(r"<robot[^>]*\bname\s*=\s*\"([^\"]+)\"", arm.urdf)
        return {"name": found.group(1) if found else "serial-arm", "kind": "serial",
                "dof": arm.n_joints, "arm": {"class": "SerialArm", "config": arm.config()},
                "task_space": {"dim": 3, "origin": [0.0, 0.0, 0.0],
                               "axes": torch.eye(3).tolist(),
                               "centre": task.shoulder.tolist(),
                               "reach": [task.r_min, task.r_max], "z_min": task.z_min,
                               "rest": task.rest.tolist()}}
    lengths = arm.link_lengths.detach().tolist()
    bx, bz = (float(v) for v in arm.base)
    return {"name": f"planar-{len(lengths)}link-" + "-".join(f"{v:g}" for v in lengths),
            "kind": "planar", "dof": arm.n_joints,
            "arm": {"class": "PlanarArm", "config": arm.config()},
            "task_space": {"dim": 2, "origin": [0.0, 0.0, 0.0],
                           "axes": [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]],   # (world x, world z)
                           "centre": [bx, 0.0, bz], "reach": list(arm.reach),
                           "rest": task.rest.tolist()}}


def describe_task(task: CatchingTask) -> dict:
    """The task's name, class and the settings a policy's meaning depends on (plain data)."""
    _check_task(task)
    return {"name": "catching", "class": type(task).__name__,
            "stimulus": ("interception point (world, m)" if isinstance(task, SerialCatchingTask)
                         else "catch point in the arm's plane (world x, world z; m)"),
            "observe_time": task.observe_time, "phase_step": task.phase_step,
            "plan_span": task.plan_span, "min_duration": task.min_duration,
            "reward_sigma": task.reward_sigma, "success_threshold": task.success_threshold}


def _arm(robot: dict):
    spec = robot.get("arm") if isinstance(robot, dict) else None
    if not isinstance(spec, dict) or spec.get("class") not in _ARMS:
        raise ValueError(f"robot: expected an 'arm' entry {{'class': one of {sorted(_ARMS)}, "
                         f"'config': ...}}, got {spec!r}")
    return _ARMS[spec["class"]](**spec["config"])


class Skill(nn.Module):
    """A learned skill: task-space MoMP, world model and body model, with robot and task.

    Args:
        momp: the policy (a :class:`MoMP`, or its ``config()`` when rebuilt by ``tm.load``).
        robot: :func:`describe_robot` of the task it was learned on.
        task: :func:`describe_task` of that task.
        world_model: the learned :class:`WorldModel` (or its config), or None.
        body: the learned body model (:class:`ArmDynamics` / :class:`SerialDynamics`, or
            ``{"class": ..., "config": ...}``), or None. It is rebuilt on ``robot``'s arm.
        name: a label (the database uses its own file names).
        info: JSON-serialisable notes (budgets, success, provenance).

    All modules are kept in the MoMP's floating dtype, so ``tm.load`` restores them bit for bit.
    """

    def __init__(self, momp: MoMP | dict, robot: dict, task: dict,
                 world_model: WorldModel | dict | None = None,
                 body: nn.Module | dict | None = None, name: str = "skill",
                 info: dict | None = None) -> None:
        super().__init__()
        if isinstance(momp, dict):
            momp = MoMP(**momp)
        if not isinstance(momp, MoMP):
            raise TypeError(f"momp: expected a tm.MoMP, got {type(momp).__name__}")
        for arg, value in (("robot", robot), ("task", task)):
            if not isinstance(value, dict):
                raise TypeError(f"{arg}: expected a dict (tm.training.skills.describe_{arg}), "
                                f"got {type(value).__name__}")
        space = robot.get("task_space", {})
        if robot.get("kind") not in ("planar", "serial") or space.get("dim") != momp.n_dims:
            raise ValueError(f"robot: expected kind 'planar' or 'serial' and a task space of the "
                             f"MoMP's dimension {momp.n_dims}, got kind {robot.get('kind')!r}, "
                             f"dim {space.get('dim')!r}")
        dtype = momp.stimuli.dtype
        if isinstance(world_model, dict):
            world_model = WorldModel(**world_model)
        if world_model is not None and not isinstance(world_model, WorldModel):
            raise TypeError(f"world_model: expected a tm.WorldModel or None, got "
                            f"{type(world_model).__name__}")
        if isinstance(body, dict):
            if body.get("class") not in _BODIES:
                raise ValueError(f"body: expected {{'class': one of {sorted(_BODIES)}, 'config': "
                                 f"...}}, got {body!r}")
            body = _BODIES[body["class"]](_arm(robot), **body["config"])
        if body is not None and not isinstance(body, tuple(_BODIES.values())):
            raise TypeError(f"body: expected a tm.ArmDynamics, tm.SerialDynamics or None, got "
                            f"{type(body).__name__}")
        self.momp = momp
        # one dtype for the whole record: tm.load casts a checkpoint with one floating dtype
        self.world_model = None if world_model is None else world_model.to(dtype)
        self.body = None if body is None else body.to(dtype)
        self.robot, self.task = copy.deepcopy(robot), copy.deepcopy(task)
        self.name = str(name)
        self.info = copy.deepcopy(info) if info is not None else {}

    @classmethod
    def from_task(cls, task: CatchingTask, momp: MoMP, world_model: WorldModel | None = None,
                  body: nn.Module | None = None, name: str = "skill",
                  info: dict | None = None) -> Skill:
        """The skill ``momp`` (and models) learned on ``task``, described from the task."""
        return cls(momp, describe_robot(task), describe_task(task), world_model, body, name,
                   info)

    def config(self) -> dict:
        """JSON-serialisable constructor arguments (``tm.save`` / ``tm.load``)."""
        body = None if self.body is None else {"class": type(self.body).__name__,
                                               "config": self.body.config()}
        return {"momp": self.momp.config(), "robot": self.robot, "task": self.task,
                "world_model": None if self.world_model is None else self.world_model.config(),
                "body": body, "name": self.name, "info": self.info}

    def summary(self) -> dict:
        """What a database listing shows: name, robot, task, dimension, primitives, info."""
        return _summary(self.config())

    def check_task(self, task: CatchingTask) -> None:
        """Raise a ``ValueError`` naming ``task`` if this skill cannot drive ``task`` as it is.

        It can when the task is the same kind of task in a task space of the same kind and
        dimension (any planar arm in the plane ``y = 0``; any serial arm in world coordinates).
        A skill for another robot kind must be mapped first (:func:`torchmi.transfer_skill`).
        """
        _check_task(task)
        other = describe_robot(task)
        mine = self.robot
        if other["kind"] != mine["kind"] or other["task_space"]["dim"] != mine["task_space"]["dim"]:
            raise ValueError(
                f"task: this skill was learned on {mine['name']} ({mine['kind']}, "
                f"{mine['dof']} DoF, {mine['task_space']['dim']}-D task space); the task's robot "
                f"is {other['name']} ({other['kind']}, {other['dof']} DoF, "
                f"{other['task_space']['dim']}-D task space). Map it first: "
                f"tm.transfer_skill(skill, task)")
        if describe_task(task)["name"] != self.task.get("name"):
            raise ValueError(f"task: this skill is for the task {self.task.get('name')!r}, not "
                             f"{describe_task(task)['name']!r}")

    def policy(self, task: CatchingTask | None = None) -> MoMP:
        """A fresh copy of the MoMP to practise with (checked against ``task`` if given)."""
        if task is not None:
            self.check_task(task)
        return copy.deepcopy(self.momp)


def _summary(config: dict, path: Path | None = None) -> dict:
    robot, task, momp = config["robot"], config["task"], config["momp"]
    out = {"name": config.get("name", ""), "robot": robot.get("name"), "kind": robot.get("kind"),
           "dof": robot.get("dof"), "dim": robot.get("task_space", {}).get("dim"),
           "task": task.get("name"), "n_primitives": len(momp["stimuli"]),
           "world_model": config.get("world_model") is not None,
           "body": None if config.get("body") is None else config["body"]["class"],
           "info": config.get("info", {})}
    if path is not None:
        out["path"] = str(path)
    return out


class SkillDatabase:
    """A directory of skill records (``NAME.ckpt`` files written by ``tm.save``).

    ``root`` is resolved to an absolute path when the database is opened, so it keeps working
    after the process changes directory. Listing reads only the records (robot, task, info), not
    the modules.

    Args:
        root: the directory (created on the first :meth:`add`).
    """

    def __init__(self, root: str | os.PathLike) -> None:
        if not isinstance(root, str | os.PathLike):
            raise TypeError(f"root: expected a directory path, got {type(root).__name__}")
        self.root = Path(root).expanduser().resolve()
        if self.root.exists() and not self.root.is_dir():
            raise ValueError(f"root: {str(self.root)!r} exists and is not a directory")

    def _path(self, name: str) -> Path:
        if not isinstance(name, str) or not _NAME.match(name):
            raise ValueError(f"name: expected a file-name-safe label (letters, digits, _ . + -), "
                             f"got {name!r}")
        return self.root / f"{name}.ckpt"

    def add(self, skill: Skill, name: str | None = None, overwrite: bool = False) -> Path:
        """Store ``skill`` as ``root/NAME.ckpt`` (``name`` defaults to ``skill.name``)."""
        if not isinstance(skill, Skill):
            raise TypeError(f"skill: expected a tm.Skill, got {type(skill).__name__}")
        path = self._path(skill.name if name is None else name)
        if path.exists() and not overwrite:
            raise FileExistsError(f"name: {path.stem!r} is already in the database at "
                                  f"{str(self.root)!r} (overwrite=True replaces it)")
        return save(skill, path)

    def names(self) -> list[str]:
        """The stored records' names, sorted."""
        return sorted(p.stem for p in self.root.glob("*.ckpt")) if self.root.is_dir() else []

    def list(self, robot: str | None = None, kind: str | None = None, task: str | None = None,
             dim: int | None = None) -> list[dict]:
        """Summaries (:meth:`Skill.summary` plus ``path``) of the records matching every given
        filter: robot name, robot kind (``"planar"``/``"serial"``), task name, task-space
        dimension. Files that are not skill records are skipped."""
        out = []
        for name in self.names():
            path = self._path(name)
            try:
                record = checkpoint_record(path)
            except CheckpointError:
                continue
            if record["class"] != "Skill":
                continue
            s = _summary(record["config"], path)
            if ((robot is None or s["robot"] == robot) and (kind is None or s["kind"] == kind)
                    and (task is None or s["task"] == task) and (dim is None or s["dim"] == dim)):
                out.append({**s, "name": name})
        return out

    def load(self, name: str) -> Skill:
        """Rebuild the skill stored under ``name``."""
        path = self._path(name)
        if not path.is_file():
            raise KeyError(f"name: no skill {name!r} in {str(self.root)!r} (stored: "
                           f"{', '.join(self.names()) or 'none'})")
        skill = load(path)
        if not isinstance(skill, Skill):
            raise CheckpointError(f"name: {str(path)!r} holds a {type(skill).__name__}, not a "
                                  f"tm.Skill")
        return skill

    def find(self, task: CatchingTask) -> list[dict]:
        """Records usable on ``task`` as they are: same task, same robot kind and dimension
        (the robot's own skills first). Others need :func:`torchmi.transfer_skill`."""
        me = describe_robot(task)
        found = self.list(kind=me["kind"], task=describe_task(task)["name"],
                          dim=me["task_space"]["dim"])
        return sorted(found, key=lambda s: s["robot"] != me["name"])

    def __len__(self) -> int:
        return len(self.list())

    def __repr__(self) -> str:
        return f"SkillDatabase({str(self.root)!r}, {len(self.names())} files)"

