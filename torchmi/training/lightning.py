"""LightningModules wrapping torchmi's models as training runs, and atomic checkpoint writes.

Each run holds the trained model as ``self.model``; its checkpoints carry the ``"torchmi"``
record of :func:`torchmi.io.model_record` so that ``tm.load(ckpt)`` returns the bare model.
Closed-form fits (EM, least squares) run through manual optimisation and step a no-op optimiser
after each fit step, so that Lightning counts them: ``global_step``, ``max_steps`` and ``{step}``
in checkpoint names behave as for gradient runs. Gradient variants use Lightning's ordinary
(automatic) optimiser path. Both variants of a model log the same metric names.

Nothing here moves tensors between devices by hand: batches arrive on the module's device and
generators are created there, so trainer settings (accelerator, devices, strategy, precision)
move a run without code changes.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any, Literal

import lightning as L
import torch
from lightning.fabric.utilities.cloud_io import get_filesystem
from lightning.pytorch.plugins.io import TorchCheckpointIO
from torch import nn

from ..dmp import DMP
from ..io import atomic_save, model_record
from ..moe import MixtureOfExperts
from ..momp import MoMP
from ..tasks import CatchingTask, catching_momp, default_arm, obstacle_scene
from ..world import BallPhysics, BallTrajectories, WorldModel
from .data import _loader, batch_throws
from .mental import CycleRecord, MentalTraining, concat_throws

__all__ = ["AtomicCheckpointIO", "DMPRun", "MentalTrainingRun", "MoERun", "WorldModelRun"]


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint writer that never leaves a truncated checkpoint behind.

    Lightning's own writer stages the file with ``tempfile.mkstemp()`` in the system temp
    directory and then ``shutil.move``s it, which degrades to a non-atomic copy across file
    systems and never fsyncs. Local paths here go through :func:`torchmi.io.atomic_save`
    (temporary file in the checkpoint's directory, fsync, ``os.replace``); remote URLs keep
    Lightning's writer.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike,
                        storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("AtomicCheckpointIO.save_checkpoint: storage_options are not "
                            f"supported, got {storage_options!r}")
        if get_filesystem(path).protocol not in ("file", ("file", "local")):
            super().save_checkpoint(checkpoint, path)
            return
        atomic_save(checkpoint, Path(path))


class _Run(L.LightningModule):
    """Common parts: the wrapped model, its checkpoint record, and the step counter of fits."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def _save_model_hparams(self) -> None:
        """Record the model as a class path and its ``config()`` among the hyper-parameters
        (the module object itself is not saved as a hyper-parameter: checkpoints are data)."""
        cls = type(self.model)
        self.hparams["model"] = {"class_path": f"{cls.__module__}.{cls.__qualname__}",
                                 "init_args": self.model.config()}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["torchmi"] = model_record(self.model, prefix="model.")

    def _count_step(self) -> None:
        """Step the no-op optimiser so that Lightning counts a manual (closed-form) step."""
        self.optimizers().step()

    def _noop_optimizer(self) -> torch.optim.Optimizer:
        # lr=0 and no gradients: step() changes nothing, but Lightning counts it in global_step
        # (a model without parameters, e.g. the ballistic world model, gets a stand-in one)
        params = list(self.model.parameters()) or [nn.Parameter(torch.zeros(0))]
        return torch.optim.SGD(params, lr=0.0)

    def _generator(self, seed: int, device: torch.device) -> torch.Generator:
        return torch.Generator(device=device).manual_seed(seed)


class MoERun(_Run):
    """A :class:`~torchmi.MixtureOfExperts` trained by EM or by gradient descent.

    One training batch (the whole data set, ``(x, t)`` or ``(x, t, t_true)``) per step:
    ``method="em"`` runs one EM iteration per step (manual optimisation,
    :meth:`~torchmi.MixtureOfExperts.em_step`); ``method="gradient"`` one ``optimizer`` step on
    the negative log-likelihood of the same objective. Both log, per step,
    ``train/loglik`` (mean objective: joint ``log p(x, t)`` for the Gaussian gate, else
    ``log p(t|x)``), ``train/cond_loglik`` (mean ``log p(t|x)``) and ``train/rmse`` (eq. 5.3,
    against ``t_true`` when the batch carries it) after the update, and the same under ``val/``
    and ``test/``.

    Args:
        model: the mixture to train.
        method: ``"em"`` or ``"gradient"``.
        init: initialiser run on the first batch (``"sections"``, ``"kmeans"``, ``"random"``;
            see :meth:`~torchmi.MixtureOfExperts.initialize`) or None to keep the parameters.
        seed: seed of the initialiser's generator.
        optimizer: ``"adam"`` or ``"lbfgs"`` (gradient method). lr: its learning rate.
        reg_covar: covariance regularisation of the EM M-step.
    """

    def __init__(self, model: MixtureOfExperts, method: Literal["em", "gradient"] = "em",
                 init: Literal["sections", "kmeans", "random"] | None = "sections", seed: int = 0,
                 optimizer: Literal["adam", "lbfgs"] = "adam", lr: float = 1e-2,
                 reg_covar: float = 1e-6) -> None:
        super().__init__(model)
        if method not in ("em", "gradient"):
            raise ValueError(f"method: expected 'em' or 'gradient', got {method!r}")
        self.save_hyperparameters(ignore=["model"])
        self._save_model_hparams()
        self.method, self.init, self.seed = method, init, seed
        self.optimizer_name, self.lr, self.reg_covar = optimizer, lr, reg_covar
        self.automatic_optimization = method == "gradient"
        self._needs_init = init is not None

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._needs_init = False  # resuming: the checkpoint holds the fitted parameters

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Conditional mean (N, out_dim) of ``t`` given ``x`` (N, in_dim)."""
        return self.model.predict(x)

    def _objective(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        if self.model.gate_type == "gaussian":
            return self.model.joint_log_prob(x, t).mean()
        return self.model.log_prob(x, t).mean()

    @torch.no_grad()
    def _log_metrics(self, stage: str, batch) -> None:
        x, t = batch[0], batch[1]
        t_true = batch[2] if len(batch) > 2 else t
        metrics = {
            "loglik": self._objective(x, t),
            "cond_loglik": self.model.log_prob(x, t).mean(),
            "rmse": (self.model.predict(x) - t_true).square().mean().sqrt(),
        }
        on_step = stage == "train"
        self.log_dict({f"{stage}/{k}": v for k, v in metrics.items()}, on_step=on_step,
                      on_epoch=not on_step, prog_bar=True, batch_size=x.shape[0])

    def training_step(self, batch, batch_idx: int) -> torch.Tensor | None:
        x, t = batch[0], batch[1]
        if self._needs_init:
            self.model.initialize(x, t, self.init, self._generator(self.seed, x.device),
                                  self.reg_covar)
            self._needs_init = False
        if self.method == "em":
            loss = -torch.tensor(self.model.em_step(x, t, reg_covar=self.reg_covar))
            self._count_step()
        else:
            loss = -self._objective(x, t)
        # train/loss: the negative objective at the parameters before this step's update
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=False, batch_size=x.shape[0])
        if self.method == "em":
            self._log_metrics("train", batch)
            return None
        return loss

    def on_train_batch_end(self, outputs, batch, batch_idx: int) -> None:
        if self.method == "gradient":
            self._log_metrics("train", batch)

    def validation_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("val", batch)

    def test_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("test", batch)

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self.model.predict(batch[0])

    def configure_optimizers(self) -> torch.optim.Optimizer:
        if self.method == "em":
            return self._noop_optimizer()
        params = [p for p in self.model.parameters() if p.requires_grad]
        if self.optimizer_name == "lbfgs":
            return torch.optim.LBFGS(params, lr=self.lr, max_iter=1, history_size=20,
                                     line_search_fn="strong_wolfe")
        return torch.optim.Adam(params, lr=self.lr)


class DMPRun(_Run):
    """A :class:`~torchmi.DMP` imitating a demonstration, in closed form or by gradient descent.

    Batches are ``{"y": demo (T, D) or (B, T, D), "dt": ()}`` (:class:`DemoData`).
    ``method`` ``"lstsq"``, ``"lwr"`` or ``"ridge"``: one closed-form
    :meth:`~torchmi.DMP.imitate` per step (manual optimisation); ``"gradient"``: the start,
    goal and duration are taken from the demo, the weights start at zero and Lightning's
    optimiser (Adam, ``lr``) minimises the rollout's mean squared error against the demo.
    Both log ``train/loss`` (that mean squared error) and ``train/rmse`` (its root), and the same
    under ``val/`` and ``test/``.
    """

    def __init__(self, model: DMP, method: Literal["lstsq", "lwr", "ridge", "gradient"] = "lstsq",
                 lr: float = 1.0) -> None:
        super().__init__(model)
        self.save_hyperparameters(ignore=["model"])
        self._save_model_hparams()
        self.method, self.lr = method, lr
        self.automatic_optimization = method == "gradient"
        self._needs_init = method == "gradient"

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._needs_init = False

    def forward(self) -> torch.Tensor:
        """The reproduced trajectory (..., T, D) from the demo's start to its goal."""
        return self.model.rollout().y

    def _mse(self, batch) -> torch.Tensor:
        y = self.model.rollout(n_steps=batch["y"].shape[-2], dt=float(batch["dt"])).y
        return (y - batch["y"]).square().mean()

    @torch.no_grad()
    def _log_metrics(self, stage: str, batch, mse: torch.Tensor | None = None) -> None:
        mse = self._mse(batch) if mse is None else mse.detach()
        on_step = stage == "train"
        self.log_dict({f"{stage}/loss": mse, f"{stage}/rmse": mse.sqrt()}, on_step=on_step,
                      on_epoch=not on_step, prog_bar=True, batch_size=1)

    def training_step(self, batch, batch_idx: int) -> torch.Tensor | None:
        dt = float(batch["dt"])
        if self.method != "gradient":
            self.model.imitate(batch["y"], dt, self.method)
            self._count_step()
            self._log_metrics("train", batch)
            return None
        if self._needs_init:  # demo start, goal, duration; weights from zero
            self.model.imitate(batch["y"], dt, "lstsq")
            with torch.no_grad():
                self.model.weights.zero_()
            self._needs_init = False
        mse = self._mse(batch)
        self._log_metrics("train", batch, mse)
        return mse

    def validation_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("val", batch)

    def test_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("test", batch)

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self.model.rollout().y

    def configure_optimizers(self) -> torch.optim.Optimizer:
        if self.method != "gradient":
            return self._noop_optimizer()
        return torch.optim.Adam(self.model.parameters(), lr=self.lr)


class WorldModelRun(_Run):
    """A :class:`~torchmi.WorldModel` fitted to observed throws.

    Batches are throws as dicts ``{"t", "pos", "mask"}`` (:class:`SimulatedThrowsData`,
    :class:`RecordedThrowsData`). Each training step is one :meth:`~torchmi.WorldModel.fit` call
    of ``n_iter`` L-BFGS iterations (manual optimisation; the per-throw initial states are
    internal to the fit), warm-started from the previous step's parameters. Logged per step:
    ``train/loss`` and ``train/fit_rmse`` (the fit's last mean squared / root-mean-square
    position error of rollouts of whole flights, m^2 / m); for every stage (``train``, ``val``,
    ``test``) the prediction quality on that split: the model sees the first ``observed``
    fraction of each flight (:meth:`~torchmi.BallTrajectories.head`), estimates its state and
    flies it (:meth:`~torchmi.WorldModel.predict`); ``{stage}/endpoint_error`` is the mean
    distance (m) between the predicted and the observed last point, ``{stage}/rmse`` the
    position RMSE (m) over the unseen samples.

    Args:
        model: the world model to train.
        n_iter: L-BFGS iterations per step. lr: L-BFGS step size.
        n_physics: graybox only: iterations on gravity and drag alone before each step's fit.
        observed: observed fraction of each flight for the prediction metrics, in (0, 1).
        seed: seed of the ensemble's bootstrap resampling (step ``k`` uses ``seed + k``).
    """

    def __init__(self, model: WorldModel, n_iter: int = 30, lr: float = 1.0, n_physics: int = 20,
                 observed: float = 0.4, seed: int = 0) -> None:
        super().__init__(model)
        if not 0.0 < observed < 1.0:
            raise ValueError(f"observed: expected a fraction in (0, 1), got {observed!r}")
        self.save_hyperparameters(ignore=["model"])
        self._save_model_hparams()
        self.n_iter, self.lr, self.n_physics = n_iter, lr, n_physics
        self.observed, self.seed = observed, seed
        self.automatic_optimization = False

    def forward(self, t_obs: torch.Tensor, p_obs: torch.Tensor, t_query: torch.Tensor
                ) -> torch.Tensor:
        """Predicted positions ``(..., Tq, 3)`` (:meth:`~torchmi.WorldModel.predict`)."""
        return self.model.predict(t_obs, p_obs, t_query)

    def predict_flights(self, balls: BallTrajectories) -> torch.Tensor:
        """Positions ``(n, T, 3)`` at every sample time of ``balls``, predicted from the first
        ``observed`` fraction of each flight."""
        seen = balls.head(self.observed)
        return self.model.predict(seen.times, seen.pos, balls.times, mask=seen.mask)

    @torch.no_grad()
    def prediction_errors(self, balls: BallTrajectories) -> dict[str, torch.Tensor]:
        """``endpoint_error`` and ``rmse`` (m) of :meth:`predict_flights` against ``balls``."""
        pred = self.predict_flights(balls)
        last = balls.mask.cumsum(-1).argmax(-1)          # index of each throw's last sample
        end = pred.gather(1, last[:, None, None].expand(-1, 1, 3))[:, 0]
        cut = balls.start_times + self.observed * (balls.end_times - balls.start_times)
        unseen = balls.mask & (balls.times > cut[:, None])
        err2 = (pred - balls.pos).square().sum(-1)
        return {"endpoint_error": (end - balls.end_points).norm(dim=-1).mean(),
                "rmse": (err2[unseen].mean()).sqrt()}

    def _log_metrics(self, stage: str, balls: BallTrajectories, extra: dict | None = None
                     ) -> None:
        metrics = {**(extra or {}), **self.prediction_errors(balls)}
        on_step = stage == "train"
        self.log_dict({f"{stage}/{k}": v for k, v in metrics.items()}, on_step=on_step,
                      on_epoch=not on_step, prog_bar=True, batch_size=len(balls))

    def training_step(self, batch, batch_idx: int) -> None:
        balls = batch_throws(batch)
        generator = self._generator(self.seed + self.global_step, balls.pos.device)
        self.model.fit(balls, n_iter=self.n_iter, lr=self.lr, generator=generator,
                       n_physics=self.n_physics)
        self._count_step()
        hist = self.model.history
        extra = {k: torch.tensor(hist.final(c)) for k, c in (("loss", "loss"),
                                                             ("fit_rmse", "rmse"))
                 if hist.final(c) == hist.final(c)}  # the ballistic kind records nothing
        self._log_metrics("train", balls, extra)

    def validation_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("val", batch_throws(batch))

    def test_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("test", batch_throws(batch))

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self.predict_flights(batch_throws(batch))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return self._noop_optimizer()


_CYCLE_METRICS = ("physical_throws", "imagined_throws", "chi", "eval_success", "physical_reward",
                  "imagined_reward", "world_model_error", "gap", "diverged")
# MentalTraining's progress between cycles (set by its reset()), saved for resuming
_COUNTERS = ("cycle", "physical_throws", "imagined_throws", "current_chi", "last_imagined",
             "last_imagined_se", "model_perceives")


class MentalTrainingRun(_Run):
    """The catching task trained by :class:`~torchmi.MentalTraining`: one cycle per epoch.

    Each epoch is one :meth:`~torchmi.MentalTraining.step_cycle` (``eta`` physical throws,
    capture, ``chi`` imagined throws, held-out evaluation), counted as one step (manual
    optimisation). Training stops after ``cycles`` cycles (or the trainer's own limits).
    ``self.model`` is the :class:`~torchmi.MoMP`, so ``tm.load(ckpt)`` returns the trained MoMP;
    the world model is ``self.world_model`` (in the checkpoint's ``state_dict`` under
    ``world_model.``). Checkpoints also hold what resuming needs: the stored flights, the cycle
    counters, the run's generator state and the records so far.

    Logged per cycle (``train/``): the :class:`~torchmi.CycleRecord` fields ``physical_throws``,
    ``imagined_throws`` (cumulative), ``chi``, ``eval_success`` (catch success on the fixed
    held-out physical throws), ``physical_reward``, ``imagined_reward``, ``world_model_error``,
    ``gap``, ``diverged`` (NaN where a cycle has no value). ``val/eval_success`` is the same
    held-out success; ``test/eval_success`` is measured on a second held-out set.

    Args:
        eta, chi, cycles, imagined_reward_weight, batch_size, n_eval, eval_seed,
        divergence_threshold, adapt_ratio, fit_iter, widen: as in
            :class:`~torchmi.MentalTraining`.
        world_model: kind of the learned :class:`~torchmi.WorldModel` (``"graybox"``,
            ``"ensemble"``, ``"ballistic"``).
        obstacles: put :func:`~torchmi.obstacle_scene` in the arm's way.
        preselect: imagined pre-selection of a free, short primitive (:class:`CatchingTask`).
        physics: keyword arguments of the physical world :class:`~torchmi.BallPhysics`.
        momp: keyword arguments of :func:`~torchmi.catching_momp` (``n_basis``,
            ``bandwidth``, ``weight_std``...).
        seed: seed of the run's generator (throws, exploration) and of the world model's
            initialisation.
        perception: ``"world_model"`` or ``"regression"`` (:class:`~torchmi.MentalTraining`).
    """

    def __init__(self, eta: int = 10, chi: int = 30, cycles: int = 4,
                 imagined_reward_weight: float = 1.0, batch_size: int = 10, n_eval: int = 300,
                 eval_seed: int = 12345, divergence_threshold: float = 0.25,
                 adapt_ratio: bool = True, world_model: str = "graybox", fit_iter: int = 30,
                 widen: float = 1.0, obstacles: bool = False, preselect: bool = False,
                 physics: dict | None = None, momp: dict | None = None, seed: int = 0,
                 perception: str = "world_model") -> None:
        momp_module: MoMP = catching_momp(**(momp or {}))
        super().__init__(momp_module)
        self.save_hyperparameters()
        self.world_model = WorldModel(kind=world_model, seed=seed)
        task = CatchingTask(default_arm(), BallPhysics(**(physics or {})),
                            obstacles=obstacle_scene() if obstacles else (), preselect=preselect)
        self.mental = MentalTraining(
            task, momp_module, world_model=self.world_model, eta=eta, chi=chi, cycles=cycles,
            imagined_reward_weight=imagined_reward_weight, batch_size=batch_size, n_eval=n_eval,
            eval_seed=eval_seed, divergence_threshold=divergence_threshold,
            adapt_ratio=adapt_ratio, fit_iter=fit_iter, widen=widen, perception=perception)
        self.cycles, self.seed = cycles, seed
        self.records: list[CycleRecord] = []
        self.automatic_optimization = False
        self._run_generator: torch.Generator | None = None
        self._generator_state: torch.Tensor | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """The MoMP's gate ``(..., K)`` for stimuli (catch points) ``x (..., 2)``."""
        return self.model.gate(x)

    def _run_gen(self) -> torch.Generator:
        if self._run_generator is None:
            self._run_generator = self._generator(self.seed, self.model.stimuli.device)
            if self._generator_state is not None:
                self._run_generator.set_state(self._generator_state)
        return self._run_generator

    def train_dataloader(self):
        return _loader(torch.zeros(()))  # one step per epoch: the cycle draws its own throws

    def val_dataloader(self):
        return _loader(torch.zeros(()))

    test_dataloader = val_dataloader

    def training_step(self, batch, batch_idx: int) -> None:
        record = self.mental.step_cycle(self._run_gen())
        self.records.append(record)
        self._count_step()
        values = {k: float(getattr(record, k)) for k in _CYCLE_METRICS}
        self.log_dict({f"train/{k}": v for k, v in values.items()}, on_step=True, on_epoch=False,
                      batch_size=1)
        self.log("train/success", values["eval_success"], prog_bar=True, on_step=True,
                 on_epoch=False, batch_size=1)
        if self.mental.cycle >= self.cycles:
            self.trainer.should_stop = True

    def validation_step(self, batch, batch_idx: int) -> None:
        self.log("val/eval_success", self.mental.evaluate(), prog_bar=True, batch_size=1)

    def test_step(self, batch, batch_idx: int) -> None:
        task, n = self.mental.task, self.mental.n_eval
        g = torch.Generator(device=self.model.stimuli.device).manual_seed(
            self.mental.eval_seed + 1)
        _, info = task.run(self.model, n, balls=task.world.throw(n, generator=g))
        self.log("test/eval_success", info.success_rate(), batch_size=1)

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return self._noop_optimizer()

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        super().on_save_checkpoint(checkpoint)
        mt = self.mental
        state: dict[str, Any] = {k: getattr(mt, k) for k in _COUNTERS}
        state["records"] = [vars(r).copy() for r in self.records]
        state["generator"] = self._run_gen().get_state()
        if mt.flights:
            flights = concat_throws(mt.flights)
            state["flights"] = {"t": flights.t, "pos": flights.pos, "mask": flights.mask,
                                "vel": flights.vel}
        checkpoint["torchmi_mental"] = state

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        state = checkpoint.get("torchmi_mental")
        if state is None:
            return
        mt = self.mental
        for k in _COUNTERS:
            setattr(mt, k, state[k])
        self.records = [CycleRecord(**r) for r in state["records"]]
        self._run_generator, self._generator_state = None, state["generator"]
        f = state.get("flights")
        mt.flights = [] if f is None else [BallTrajectories(f["t"], f["pos"], mask=f["mask"],
                                                            vel=f["vel"])]

    def summary(self) -> str:
        """The run's cycles as a table: physical and imagined throws, held-out catch success."""
        lines = ["cycle | physical throws | imagined throws | held-out success | "
                 "physical reward | imagined reward | world-model error (m)"]
        for r in self.records:
            cells = [f"{r.cycle:5d}", f"{r.physical_throws:15d}", f"{r.imagined_throws:15d}",
                     f"{r.eval_success:16.3f}", _fmt(r.physical_reward, 15),
                     _fmt(r.imagined_reward, 15), _fmt(r.world_model_error, 21)]
            lines.append(" | ".join(cells))
        return "\n".join(lines)


def _fmt(value: float, width: int) -> str:
    return f"{'-':>{width}}" if math.isnan(value) else f"{value:{width}.4f}"
