"""``TorchmiCLI``: the ``LightningCLI`` behind ``torchmi fit|validate|test|predict``.

Kept apart from :mod:`torchmi.cli` so that ``torchmi``, ``torchmi --help`` and ``torchmi catch
--help`` answer without importing Lightning; :mod:`torchmi.cli` imports this module only when a
run starts (``from torchmi.cli import TorchmiCLI`` still works).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.plugins.io import CheckpointIO

from .cli import build, checkpoint_spec, default_loggers, quiet_lightning
from .training import lightning as _runs  # noqa: F401 - registers the LightningModules for --model
from .training.data import (  # noqa: F401
    DemoData,
    DemoSetData,
    RecordedThrowsData,
    SimulatedThrowsData,
    SineData,
)
from .training.lightning import AtomicCheckpointIO


class TorchmiCLI(LightningCLI):
    """LightningCLI with torchmi's defaults: seeded, deterministic, named runs, atomic checkpoints.

    Configs name their LightningModule and DataModule by ``class_path`` (e.g.
    ``torchmi.training.MoERun`` and ``torchmi.training.SineData``).
    """

    def __init__(self, args: Sequence[str] | None = None, run: bool = True) -> None:
        quiet_lightning()  # also when used from Python, not only through `torchmi`
        super().__init__(
            model_class=None,
            datamodule_class=None,
            args=None if args is None else list(args),
            run=run,
            seed_everything_default=0,
            # the model summary of these few-parameter models is noise ("Total FLOPs: 0")
            trainer_defaults={"deterministic": True, "log_every_n_steps": 1,
                              "enable_model_summary": False},
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument("--name", type=str | None, default=None,
                            help="run name: checkpoints go to ROOT/checkpoints/NAME/, logs to "
                                 "ROOT/logs/NAME/ (default: the config file's stem)")

    def _parse_ckpt_path(self) -> None:
        # Lightning would replace the model's config with the hyperparameters stored in the
        # checkpoint, so `--ckpt_path last.ckpt --model.init_args.cycles 8` would silently resume
        # with the old cycle count. In torchmi the given config decides what the run is; the
        # checkpoint supplies only its state (weights, counters, generator, stored data).
        return

    def _run_name(self) -> str:
        name = self._get(self.config, "name")
        if name:
            return str(name)
        configs = self._get(self.config, "config") or []
        if configs:
            return Path(str(configs[-1])).stem
        return type(self.model).__name__.lower()

    def instantiate_trainer(self, **kwargs: Any) -> L.Trainer:
        trainer_cfg = self._get(self.config_init, "trainer", default={})
        root = Path(trainer_cfg.get("default_root_dir") or ".")
        name = self._run_name()
        if trainer_cfg.get("logger") in (None, True):
            kwargs["logger"] = default_loggers(root / "logs", name)
        callbacks = list(trainer_cfg.get("callbacks") or [])
        if not any(isinstance(c, ModelCheckpoint) for c in callbacks) and \
                trainer_cfg.get("enable_checkpointing", True) is not False:
            callbacks.append(build(checkpoint_spec(root, name)))  # see CHECKPOINT_KWARGS
        kwargs["callbacks"] = callbacks
        plugins = trainer_cfg.get("plugins") or []
        plugins = list(plugins) if isinstance(plugins, list | tuple) else [plugins]
        if not any(isinstance(p, CheckpointIO) for p in plugins):
            plugins.append(AtomicCheckpointIO())
        kwargs["plugins"] = plugins
        return super().instantiate_trainer(**kwargs)
