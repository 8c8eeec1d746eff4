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

__all__ = ["AtomicCheckpointIO", "DMPRun", "MoERun"]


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
        return torch.optim.SGD(self.model.parameters(), lr=0.0)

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
