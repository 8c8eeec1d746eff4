"""torchmi.training: training runs (LightningModules, DataModules) and checkpoints.

Importing this package does not import Lightning: the LightningModules and DataModules are
loaded on first attribute access (``torchmi.training.MoERun``), so ``import torchmi`` stays
light. ``__all__`` lists only the Lightning-free names.
"""

from __future__ import annotations

import importlib
from typing import Any

from .mental import CycleRecord, MentalHistory, MentalTraining, concat_throws
from .skills import Skill, SkillDatabase, describe_robot, describe_task
from .transfer import TaskFrame, map_momp, map_primitives, transfer_skill

__all__ = ["CycleRecord", "MentalHistory", "MentalTraining", "Skill", "SkillDatabase",
           "TaskFrame", "concat_throws", "describe_robot", "describe_task", "map_momp",
           "map_primitives", "transfer_skill"]

# name -> submodule that defines it; importing the submodule imports Lightning
_LAZY = {
    "MoERun": "lightning",
    "DMPRun": "lightning",
    "PrimitiveRun": "lightning",
    "WorldModelRun": "lightning",
    "MentalTrainingRun": "lightning",
    "SerialMentalTrainingRun": "lightning_serial",
    "AtomicCheckpointIO": "lightning",
    "SineData": "data",
    "NpyData": "data",
    "DemoData": "data",
    "DemoSetData": "data",
    "SimulatedThrowsData": "data",
    "RecordedThrowsData": "data",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
