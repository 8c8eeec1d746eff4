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

from .. import _rowwise as rowwise
from .._distributed import Collective, world_group
from ..dmp import DMP
from ..io import atomic_save, model_record
from ..moe import MixtureOfExperts
from ..momp import MoMP
from ..tasks import CatchingTask, catching_momp
from ..world import BallTrajectories, WorldModel
from .data import _loader, batch_throws
from .experiments import catching_setting
from .mental import CycleRecord, MentalTraining, concat_throws

__all__ = ["AtomicCheckpointIO", "DMPRun", "MentalTrainingRun", "MoERun", "ShardedCatchingTask",
           "WorldModelRun"]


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

    Under DDP (``--trainer.strategy ddp --trainer.devices R``) each rank's batch is its shard
    of the data (:class:`SineData`, :class:`NpyData`): an EM step sums the E-step statistics
    over the ranks (``process_group`` of :meth:`~torchmi.MixtureOfExperts.fit_em`), a gradient
    step's loss is scaled so that DDP's averaged gradient is the full-batch one, the
    initialiser runs on the union of the shards, and the logged metrics are those of the union.
    Every rank ends with the same model, equal to the single-process run's up to round-off.

    Args:
        model: the mixture to train.
        method: ``"em"`` or ``"gradient"``.
        init: initialiser run on the first batch (``"sections"``, ``"kmeans"``, ``"random"``;
            see :meth:`~torchmi.MixtureOfExperts.initialize`) or None to keep the parameters.
        seed: seed of the initialiser's generator.
        optimizer: ``"adam"`` or ``"lbfgs"`` (gradient method). lr: its learning rate.
        reg_covar: covariance regularisation of the EM M-step.
        chunked: EM on streamed chunks (:class:`NpyData`): each batch of an epoch adds its
            E-step statistics, the epoch's last batch sums them over the ranks and takes the
            M-step, so one epoch is one exact EM iteration and one step (Gaussian gate; see
            :meth:`~torchmi.MixtureOfExperts.fit_em_stream`). The initialiser runs on the first
            chunk (of every rank).
    """

    def __init__(self, model: MixtureOfExperts, method: Literal["em", "gradient"] = "em",
                 init: Literal["sections", "kmeans", "random"] | None = "sections", seed: int = 0,
                 optimizer: Literal["adam", "lbfgs"] = "adam", lr: float = 1e-2,
                 reg_covar: float = 1e-6, chunked: bool = False) -> None:
        super().__init__(model)
        if method not in ("em", "gradient"):
            raise ValueError(f"method: expected 'em' or 'gradient', got {method!r}")
        self.save_hyperparameters(ignore=["model"])
        self._save_model_hparams()
        self.method, self.init, self.seed = method, init, seed
        self.optimizer_name, self.lr, self.reg_covar = optimizer, lr, reg_covar
        if chunked and (method != "em" or model.gate_type != "gaussian"):
            raise ValueError("chunked: streamed EM needs method='em' and a Gaussian gate, got "
                             f"method={method!r}, gate={model.gate_type!r}")
        self.automatic_optimization = method == "gradient"
        self.chunked = chunked
        self._needs_init = init is not None
        self._pass: list[torch.Tensor] | None = None   # chunked EM: statistics of this epoch

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self._needs_init = False  # resuming: the checkpoint holds the fitted parameters

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Conditional mean (N, out_dim) of ``t`` given ``x`` (N, in_dim)."""
        return self.model.predict(x)

    def _objective(self, x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """The objective per point (N,): joint for the Gaussian gate, else conditional."""
        if self.model.gate_type == "gaussian":
            return self.model.joint_log_prob(x, t)
        return self.model.log_prob(x, t)

    @torch.no_grad()
    def _log_metrics(self, stage: str, batch) -> None:
        x, t = batch[0], batch[1]
        t_true = batch[2] if len(batch) > 2 else t
        sums = torch.stack([self._objective(x, t).sum(), self.model.log_prob(x, t).sum(),
                            (self.model.predict(x) - t_true).square().sum(),
                            x.new_tensor(float(x.shape[0]))])
        total = Collective(world_group()).sum1(sums)   # the union of the ranks' shards
        n = total[3]
        metrics = {"loglik": total[0] / n, "cond_loglik": total[1] / n,
                   "rmse": (total[2] / (n * t.shape[1])).sqrt()}
        on_step = stage == "train"
        self.log_dict({f"{stage}/{k}": v for k, v in metrics.items()}, on_step=on_step,
                      on_epoch=not on_step, prog_bar=True, batch_size=x.shape[0])

    def training_step(self, batch, batch_idx: int) -> torch.Tensor | None:
        x, t = batch[0], batch[1]
        group = world_group()
        if self._needs_init:
            self.model.initialize(x, t, self.init, self._generator(self.seed, x.device),
                                  self.reg_covar, process_group=group)
            self._needs_init = False
        if self.chunked:
            self._chunk_step(x, t, batch_idx, group)
            return None
        if self.method == "em":
            loss = -torch.tensor(self.model.em_step(x, t, reg_covar=self.reg_covar,
                                                    process_group=group))
            self._count_step()
            step_loss = None
        else:
            comm = Collective(group)
            ll = self._objective(x, t)
            total, n = comm.sum1(torch.stack([ll.sum().detach(), ll.new_tensor(x.shape[0])]))
            loss = -total / n
            # DDP averages the ranks' gradients: this rank's share of the union's mean, times R
            step_loss = -ll.sum() * (comm.world_size / n)
        # train/loss: the negative objective at the parameters before this step's update
        self.log("train/loss", loss.detach(), on_step=True, on_epoch=False, batch_size=x.shape[0])
        if self.method == "em":
            self._log_metrics("train", batch)
        return step_loss

    @torch.no_grad()
    def _chunk_step(self, x: torch.Tensor, t: torch.Tensor, batch_idx: int, group) -> None:
        """Chunked EM: add this chunk's E-step statistics; after the epoch's last chunk, sum
        them over the ranks and take the M-step (one exact EM iteration per epoch)."""
        packed, sums = self.model._chunk_stats(x, t)[:2]
        if batch_idx == 0 or self._pass is None:
            self._pass = [packed, sums]
        else:
            self._pass[0].add_(packed)
            self._pass[1].add_(sums)
        if batch_idx + 1 < self.trainer.num_training_batches:
            return
        comm = Collective(group)
        packed, sums = comm.sum(*self._pass)
        self._pass = None
        self.model._m_step(packed, x, None, self.reg_covar, self.model.fixed_variance is not None,
                           0, comm)
        self._count_step()
        n = sums[3]
        # the pass's metrics are those of the parameters before this epoch's M-step
        self.log_dict({"train/loss": -sums[0] / n, "train/loglik": sums[0] / n,
                       "train/cond_loglik": sums[1] / n,
                       "train/rmse": (sums[2] / (n * t.shape[1])).sqrt()},
                      on_step=True, on_epoch=False, prog_bar=True, batch_size=x.shape[0])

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


class PrimitiveRun(_Run):
    """Closed-form imitation of a :class:`~torchmi.ProMP`, :class:`~torchmi.ProDMP`,
    :class:`~torchmi.CartesianDMP` or :class:`~torchmi.FinalVelocityDMP` (one step).

    Batches are ``{"y": demos, "dt": ()}`` (:class:`DemoSetData`); ``method`` is passed to the
    model's ``imitate`` (e.g. ``"ridge"`` / ``"em"`` for the ProMP family; None: its default).
    Logs ``train/rmse`` (and ``val/``, ``test/``): the RMSE of the reproduction against the
    demonstrations (for the ProMP family their mean against the demos' mean; for the Cartesian
    DMP the positions) and, for the Cartesian DMP, ``rot_rmse`` (rad).
    """

    def __init__(self, model: nn.Module, method: str | None = None) -> None:
        super().__init__(model)
        self.save_hyperparameters(ignore=["model"])
        self._save_model_hparams()
        self.method = method
        self.automatic_optimization = False

    def forward(self) -> torch.Tensor:
        """The reproduced (mean) trajectory (..., T, D)."""
        from ..dmp.promp import WeightDistribution

        if isinstance(self.model, WeightDistribution):
            return self.model.mean()
        return self.model.rollout().y

    @torch.no_grad()
    def _log_metrics(self, stage: str, batch) -> None:
        from ..dmp import CartesianDMP, quaternion
        from ..dmp.promp import WeightDistribution

        y = batch["y"]
        out = {}
        if isinstance(self.model, WeightDistribution):
            mean = self.model.mean(torch.arange(y.shape[-2], dtype=y.dtype, device=y.device)
                                   * float(batch["dt"]))
            out["rmse"] = (mean - y.mean(0)).square().mean().sqrt()
        elif isinstance(self.model, CartesianDMP):
            traj = self.model.rollout(n_steps=y.shape[-2])
            out["rmse"] = (traj.y - y[..., :3]).square().mean().sqrt()
            err = quaternion.rotation_error(y[..., 3:], traj.q).norm(dim=-1)
            out["rot_rmse"] = err.square().mean().sqrt()
        else:
            rep = self.model.rollout(n_steps=y.shape[-2]).y
            out["rmse"] = (rep - y).square().mean().sqrt()
        on_step = stage == "train"
        self.log_dict({f"{stage}/{k}": v for k, v in out.items()}, on_step=on_step,
                      on_epoch=not on_step, prog_bar=True, batch_size=1)

    def training_step(self, batch, batch_idx: int) -> None:
        kwargs = {} if self.method is None else {"method": self.method}
        self.model.imitate(batch["y"], float(batch["dt"]), **kwargs)
        self._count_step()
        self._log_metrics("train", batch)

    def validation_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("val", batch)

    def test_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("test", batch)

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self.forward()

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return self._noop_optimizer()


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
        if not bool(self.model.fitted):  # Lightning's sanity check runs before the first fit
            return
        self._log_metrics("val", batch_throws(batch))

    def test_step(self, batch, batch_idx: int) -> None:
        self._log_metrics("test", batch_throws(batch))

    def predict_step(self, batch, batch_idx: int) -> torch.Tensor:
        return self.predict_flights(batch_throws(batch))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return self._noop_optimizer()


class _PresetExploration:
    """A MoMP whose exploration uses given standard-normal draws (rows of a whole batch's)."""

    def __init__(self, policy: MoMP, noise: torch.Tensor) -> None:
        self._policy, self._noise = policy, noise

    def __getattr__(self, name: str):
        return getattr(self._policy, name)

    def explore(self, x, generator=None) -> torch.Tensor:
        return self._policy.explore(x, noise=self._noise)


class ShardedCatchingTask(CatchingTask):
    """A :class:`~torchmi.CatchingTask` whose practice splits each batch across DDP ranks.

    Under ``torch.distributed`` (more than one process), every rank draws a batch's throws and
    exploration noise from the same generator, in the order one process would, runs the
    episodes (planning, execution, reward) of its own block of trials only, and the ranks
    gather every trial's reward, stimulus, exploration and shares (one all-gather per batch),
    so all ranks take the same PoWER update: the run equals the single-process one for the same
    seed. In one process it is :class:`~torchmi.CatchingTask` itself. (The throws themselves,
    physical or imagined, are drawn on every rank: only the episodes are split.)
    """

    def practice(self, policy: MoMP, n_trials: int, batch_size: int = 10,
                 generator: torch.Generator | None = None, weight: float = 1.0,
                 learner: str = "power", gradient=None) -> list[dict]:
        comm = Collective(world_group())
        if not comm.active or learner != "power":
            # the gradient learners run whole on every rank (same throws, same steps): the
            # ranks stay identical, but their imagined episodes are not split
            return super().practice(policy, n_trials, batch_size, generator, weight, learner,
                                    gradient)
        ref = policy.stimuli
        k, p = policy.n_primitives, policy.n_params
        stats = []
        for start in range(0, n_trials, batch_size):  # sequential by nature: learn, then act
            n = min(batch_size, n_trials - start)
            with rowwise.batch_invariant():  # as CatchingTask.practice draws them (in run)
                balls = self.world.throw(n, generator=generator)
            noise = torch.randn((n, p), generator=generator, dtype=ref.dtype, device=ref.device)
            rows = slice(comm.rank * n // comm.world_size, (comm.rank + 1) * n // comm.world_size)
            mine, runs = ref.new_zeros(0, 5 + k + p), None
            if rows.stop > rows.start:
                with rowwise.batch_invariant():  # the block rounds as in the whole batch
                    reward, info = self.run(_PresetExploration(policy, noise[rows]),
                                            rows.stop - rows.start, balls=balls[rows],
                                            explore=True)
                mine = torch.cat([reward[:, None], info.catchable[:, None].to(ref),
                                  info.success[:, None].to(ref), info.stimulus, info.shares,
                                  info.eps], 1)
                # the executions feed the self-model: every rank gathers all of them
                runs = torch.cat([info.q_ref.flatten(1), info.q.flatten(1),
                                  (self.phase_step * info.tau)[:, None]], 1)
            trials = comm.cat(mine)                                   # (n, 5 + K + P)
            reward, c, success = trials[:, 0], trials[:, 1] > 0, trials[:, 2] > 0
            stimulus, shares, eps = trials[:, 3:5], trials[:, 5:5 + k], trials[:, 5 + k:]
            if bool(c.any()) and weight > 0:
                policy.update(stimulus[c], eps[c], reward[c], shares=shares[c],
                              weight=torch.full_like(reward[c], weight))
            n_c = int(c.sum())
            batch = {"trials": n, "catchable": n_c,
                     "reward": float(reward[c].mean()) if n_c else float("nan"),
                     "success": int(success[c].sum()) / n_c if n_c else float("nan"),
                     "rewards": reward[c], "balls": balls}
            if self.body is not None:
                n_steps = int(round(self.plan_span / self.phase_step)) + 1
                width = n_steps * self.arm.n_joints
                runs = comm.cat(ref.new_zeros(0, 2 * width + 1) if runs is None else runs)
                batch.update(q_ref=runs[:, :width].reshape(n, n_steps, -1),
                             q=runs[:, width:2 * width].reshape(n, n_steps, -1),
                             dt=runs[:, -1])
            stats.append(batch)
        return stats


_CYCLE_METRICS = ("physical_throws", "imagined_throws", "chi", "eval_success", "physical_reward",
                  "imagined_reward", "world_model_error", "gap", "diverged", "body_model_error")
# MentalTraining's progress between cycles (set by its reset()), saved for resuming
_COUNTERS = ("cycle", "physical_throws", "imagined_throws", "current_chi", "last_imagined",
             "last_imagined_se", "model_perceives")


class MentalTrainingRun(_Run):
    """The catching task trained by :class:`~torchmi.MentalTraining`: one cycle per epoch.

    Each epoch is one :meth:`~torchmi.MentalTraining.step_cycle` (``eta`` physical throws,
    capture, ``chi`` imagined throws, held-out evaluation), counted as one step (manual
    optimisation). Under DDP every rank runs the cycle and each batch of trials (physical and
    imagined) is split across the ranks (:class:`ShardedCatchingTask`), so all ranks hold the
    same MoMP, equal to the single-process run for the same seed. Training stops after
    ``cycles`` cycles (or the trainer's own limits).
    ``self.model`` is the :class:`~torchmi.MoMP`, so ``tm.load(ckpt)`` returns the trained MoMP;
    the world model is ``self.world_model`` (in the checkpoint's ``state_dict`` under
    ``world_model.``). Checkpoints also hold what resuming needs: the stored flights, the cycle
    counters, the run's generator state and the records so far.

    Logged per cycle (``train/``): the :class:`~torchmi.CycleRecord` fields ``physical_throws``,
    ``imagined_throws`` (cumulative), ``chi``, ``eval_success`` (catch success on the fixed
    held-out physical throws), ``physical_reward``, ``imagined_reward``, ``world_model_error``,
    ``gap``, ``diverged``, ``body_model_error`` (NaN where a cycle has no value).
    ``val/eval_success`` is the same held-out success; ``test/eval_success`` is measured on a
    second held-out set.

    Args:
        eta, chi, cycles, imagined_reward_weight, batch_size, n_eval, eval_seed,
        divergence_threshold, adapt_ratio, fit_iter, widen: as in
            :class:`~torchmi.MentalTraining`.
        world_model: kind of the learned :class:`~torchmi.WorldModel` (``"graybox"``,
            ``"ensemble"``, ``"ballistic"``).
        obstacles: put :func:`~torchmi.obstacle_scene` in the arm's way.
        preselect: imagined pre-selection of a free, short primitive (:class:`CatchingTask`).
        physics: keyword arguments of the physical world (:class:`~torchmi.BallPhysics`, or
            :class:`~torchmi.MujocoWorld` with ``world="mujoco"``).
        world: the physical world: ``"torch"`` (torchmi's ball simulator) or ``"mujoco"`` (ball
            and arm in MuJoCo, the ``mujoco`` extra; the arm then always has a body).
        body: execute through the arm's dynamics (:class:`~torchmi.ArmDynamics`, default
            parameters) instead of pure kinematics.
        body_model, body_fit_iter: as in :class:`~torchmi.MentalTraining` (the fitted self-model
            is ``self.body_model``, saved under ``body_model.`` in the ``state_dict``).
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
                 perception: str = "world_model",
                 world: Literal["torch", "mujoco"] = "torch", body: bool = False,
                 body_model: Literal["learned", "truth"] | None = "learned",
                 body_fit_iter: int = 5) -> None:
        momp_module: MoMP = catching_momp(**(momp or {}))
        super().__init__(momp_module)
        self.save_hyperparameters()
        self.world_model = WorldModel(kind=world_model, seed=seed)
        task = catching_setting(world, body, physics, obstacles=obstacles, preselect=preselect,
                                task_class=ShardedCatchingTask)
        self.mental = MentalTraining(
            task, momp_module, world_model=self.world_model, eta=eta, chi=chi, cycles=cycles,
            imagined_reward_weight=imagined_reward_weight, batch_size=batch_size, n_eval=n_eval,
            eval_seed=eval_seed, divergence_threshold=divergence_threshold,
            adapt_ratio=adapt_ratio, fit_iter=fit_iter, widen=widen, perception=perception,
            body_model=body_model,
            body_fit_iter=body_fit_iter)
        fitted = self.mental.body_model
        if isinstance(fitted, nn.Module) and fitted is not task.body:
            self.body_model = fitted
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

    def on_fit_start(self) -> None:
        # One epoch per cycle: an open-ended ``max_epochs: -1`` becomes the cycle count, so that
        # the progress bar reads "Epoch c/cycles-1" rather than "c/-2".
        loop = self.trainer.fit_loop
        if loop.max_epochs is None or loop.max_epochs < 0:
            loop.max_epochs = self.cycles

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
        if mt.executions:
            state["executions"] = [torch.cat([e[i] for e in mt.executions]) for i in range(3)]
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
        e = state.get("executions")
        mt.executions = [] if e is None else [tuple(e)]

    def summary(self) -> str:
        """The run's cycles as a table: physical and imagined throws, held-out catch success."""
        lines = ["cycle | physical throws | imagined throws | held-out success | "
                 "physical reward | imagined reward | world-model error (m) | "
                 "body-model error (rad)"]
        for r in self.records:
            cells = [f"{r.cycle:5d}", f"{r.physical_throws:15d}", f"{r.imagined_throws:15d}",
                     f"{r.eval_success:16.3f}", _fmt(r.physical_reward, 15),
                     _fmt(r.imagined_reward, 15), _fmt(r.world_model_error, 21),
                     _fmt(r.body_model_error, 22)]
            lines.append(" | ".join(cells))
        return "\n".join(lines)


def _fmt(value: float, width: int) -> str:
    return f"{'-':>{width}}" if math.isnan(value) else f"{value:{width}.4f}"
