"""The 3-D catching run: the KUKA iiwa learns to catch in MuJoCo by mental training.

:class:`SerialMentalTrainingRun` is :class:`~torchmi.training.lightning.MentalTrainingRun` (one
cycle per epoch, the same logged metrics, checkpoints and resuming) on a
:class:`~torchmi.SerialCatchingTask`: the physical world is :class:`~torchmi.SerialMujocoWorld`,
imagined trials are executed by the robot's learned self-model (a
:class:`~torchmi.SerialDynamics` fitted to the MuJoCo executions; with ``body_model="truth"``
:meth:`~torchmi.SerialDynamics.iiwa`), and the MoMP is :func:`~torchmi.serial_catching_momp`
over the predicted interceptions of a few observed demonstration throws. ``torchmi catch
--config catch_iiwa`` runs it.
"""

from __future__ import annotations

from typing import Literal

import torch

from ..engines import SerialMujocoWorld
from ..robot import SerialDynamics
from ..tasks import SerialCatchingTask, serial_catching_momp
from ..world import WorldModel
from .lightning import MentalTrainingRun, _Run
from .mental import CycleRecord, MentalTraining


class SerialMentalTrainingRun(MentalTrainingRun):
    """Mental training of the iiwa's 3-D catch, one cycle per epoch.

    Args:
        eta, chi, cycles, imagined_reward_weight, batch_size, n_eval, eval_seed,
        divergence_threshold, adapt_ratio, world_model, fit_iter, widen, seed: as in
            :class:`MentalTrainingRun`.
        demo_throws: observed throws whose predicted interceptions are the primitives' stimuli.
        world: keyword arguments of :class:`~torchmi.SerialMujocoWorld`.
        momp: keyword arguments of :func:`~torchmi.serial_catching_momp`.
        task: keyword arguments of :class:`~torchmi.SerialCatchingTask`.
        body_model, body_fit_iter: as in :class:`~torchmi.MentalTraining`: ``"learned"`` (the
            nominal :func:`~torchmi.nominal_body` guess fitted to the MuJoCo executions at every
            capture, ``self.body_model``, saved under ``body_model.``) or ``"truth"`` (the
            torch body with the MuJoCo arm's own parameters, :meth:`SerialDynamics.iiwa`).
    """

    def __init__(self, eta: int = 20, chi: int = 60, cycles: int = 3,
                 imagined_reward_weight: float = 1.0, batch_size: int = 10, n_eval: int = 100,
                 eval_seed: int = 12345, divergence_threshold: float = 0.25,
                 adapt_ratio: bool = True, world_model: str = "graybox", fit_iter: int = 30,
                 widen: float = 1.0, demo_throws: int = 10, world: dict | None = None,
                 momp: dict | None = None, task: dict | None = None, seed: int = 0,
                 body_model: Literal["learned", "truth"] = "learned",
                 body_fit_iter: int = 5) -> None:
        physical = SerialMujocoWorld(dtype=torch.float64, **(world or {}))
        arm = physical.arm
        catch = SerialCatchingTask(arm, physical, body=SerialDynamics.iiwa(arm), **(task or {}))
        demo = physical.throw(demo_throws, generator=torch.Generator().manual_seed(seed + 1))
        momp_module = serial_catching_momp(catch, demo, **(momp or {}))
        _Run.__init__(self, momp_module)       # the planar run's __init__ builds a planar task
        self.save_hyperparameters()
        self.world_model = WorldModel(kind=world_model, seed=seed)
        self.mental = MentalTraining(
            catch, momp_module, world_model=self.world_model, eta=eta, chi=chi, cycles=cycles,
            imagined_reward_weight=imagined_reward_weight, batch_size=batch_size, n_eval=n_eval,
            eval_seed=eval_seed, divergence_threshold=divergence_threshold,
            adapt_ratio=adapt_ratio, fit_iter=fit_iter, widen=widen, body_model=body_model,
            body_fit_iter=body_fit_iter)
        fitted = self.mental.body_model
        if fitted is not catch.body:          # the learned self-model: saved in the state_dict
            self.body_model = fitted
        self.cycles, self.seed = cycles, seed
        self.records: list[CycleRecord] = []
        self.automatic_optimization = False
        self._run_generator: torch.Generator | None = None
        self._generator_state: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The MoMP's gate ``(..., K)`` for stimuli (interception points) ``x (..., 3)``."""
        return self.model.gate(x)
