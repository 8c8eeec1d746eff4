"""The ``torchmi`` command.

``torchmi fit|validate|test|predict --config configs/NAME.yaml`` are Lightning's subcommands
(:class:`TorchmiCLI`, a ``LightningCLI``): ``--print_config``, ``--ckpt_path`` to resume and
every Trainer setting (accelerator, devices, strategy, precision, ...) work as Lightning users
expect. Runs write checkpoints to ``ROOT/checkpoints/NAME/`` and CSV (and TensorBoard, when
installed) logs to ``ROOT/logs/NAME/``, where ``ROOT`` is ``trainer.default_root_dir`` (default:
the working directory) and ``NAME`` is ``--name`` (default: the config file's stem).

Other subcommands (``torchmi catch``, ...) are plain functions registered with
:func:`subcommand`; each receives the remaining command-line arguments and returns an exit code.
"""

from __future__ import annotations

import argparse
import logging
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI
from lightning.pytorch.loggers import CSVLogger, Logger
from lightning.pytorch.plugins.io import CheckpointIO

from .training import lightning as _runs  # noqa: F401 - registers the LightningModules for --model
from .training.data import DemoData, RecordedThrowsData, SimulatedThrowsData, SineData  # noqa: F401
from .training.lightning import AtomicCheckpointIO

CONFIGS = Path(__file__).resolve().parent / "configs"
LIGHTNING_SUBCOMMANDS = ("fit", "validate", "test", "predict")

_Command = Callable[[list[str]], int]
_EXTRA: dict[str, tuple[_Command, str]] = {}


def subcommand(name: str, help: str) -> Callable[[_Command], _Command]:
    """Register ``fn(argv: list[str]) -> int`` as ``torchmi NAME``."""
    def register(fn: _Command) -> _Command:
        if name in _EXTRA or name in LIGHTNING_SUBCOMMANDS:
            raise ValueError(f"subcommand: {name!r} is already registered")
        _EXTRA[name] = (fn, help)
        return fn
    return register


class _DropTips(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return "Tip:" not in record.getMessage()


def quiet_lightning() -> None:
    """Silence Lightning's advertising tips and the warnings that do not apply to torchmi runs."""
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        logging.getLogger(name).addFilter(_DropTips())
    # torchmi's datasets are small in-memory tensors: worker processes would only add overhead
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")
    warnings.filterwarnings("ignore", message=r".*is smaller than the logging interval.*")
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    # the one-item iterable datasets serve every rank every step (on purpose, see training.data)
    warnings.filterwarnings("ignore", message=r".*`IterableDataset` has `__len__` defined.*")
    # MoERun logs metrics already summed over the ranks' shards
    warnings.filterwarnings("ignore", message=r".*sync_dist=True.*")


def default_loggers(save_dir: Path, name: str) -> list[Logger]:
    """CSV logs under ``save_dir/NAME/version_k/``, plus TensorBoard when it is installed."""
    loggers: list[Logger] = [CSVLogger(save_dir, name=name)]
    try:
        from lightning.pytorch.loggers import TensorBoardLogger

        loggers.append(TensorBoardLogger(save_dir, name=name, default_hp_metric=False))
    except ModuleNotFoundError:
        pass
    return loggers


class TorchmiCLI(LightningCLI):
    """LightningCLI with torchmi's defaults: seeded, deterministic, named runs, atomic checkpoints.

    Configs name their LightningModule and DataModule by ``class_path`` (e.g.
    ``torchmi.training.MoERun`` and ``torchmi.training.SineData``).
    """

    def __init__(self, args: Sequence[str] | None = None, run: bool = True) -> None:
        super().__init__(
            model_class=None,
            datamodule_class=None,
            args=None if args is None else list(args),
            run=run,
            seed_everything_default=0,
            trainer_defaults={"deterministic": True, "log_every_n_steps": 1},
            save_config_kwargs={"overwrite": True},
            auto_configure_optimizers=False,
        )

    def add_arguments_to_parser(self, parser: LightningArgumentParser) -> None:
        parser.add_argument("--name", type=str | None, default=None,
                            help="run name: checkpoints go to ROOT/checkpoints/NAME/, logs to "
                                 "ROOT/logs/NAME/ (default: the config file's stem)")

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
            callbacks.append(ModelCheckpoint(dirpath=root / "checkpoints" / name,
                                             filename="{epoch}-{step}", save_last=True,
                                             save_on_train_epoch_end=True))
        kwargs["callbacks"] = callbacks
        plugins = trainer_cfg.get("plugins") or []
        plugins = list(plugins) if isinstance(plugins, list | tuple) else [plugins]
        if not any(isinstance(p, CheckpointIO) for p in plugins):
            plugins.append(AtomicCheckpointIO())
        kwargs["plugins"] = plugins
        return super().instantiate_trainer(**kwargs)


def config_path(name: str, folder: Path = CONFIGS, command: str = "torchmi") -> Path:
    """A shipped config of ``folder`` by name (``"catch_mental"``) or a path to any YAML file."""
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.exists():
        return path
    shipped = folder / f"{path.stem}.yaml"
    if shipped.exists():
        return shipped
    names = ", ".join(sorted(p.stem for p in folder.glob("*.yaml")))
    raise SystemExit(f"{command}: no config {name!r} (shipped configs: {names})")


def _usage() -> str:
    lines = ["usage: torchmi SUBCOMMAND [options]", "", "Lightning runs (see torchmi fit --help):"]
    lines += [f"  {c:<10} {c} a model from a config (--config configs/NAME.yaml)"
              for c in LIGHTNING_SUBCOMMANDS]
    lines += ["", "Other subcommands:"]
    lines += [f"  {n:<10} {h}" for n, (_, h) in sorted(_EXTRA.items())]
    lines += ["", f"Shipped configs ({CONFIGS}):"]
    lines += [f"  {p.stem}" for p in sorted(CONFIGS.glob("*.yaml"))]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``torchmi`` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    quiet_lightning()
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] in _EXTRA:
        return _EXTRA[argv[0]][0](argv[1:])
    if argv[0] not in LIGHTNING_SUBCOMMANDS and not argv[0].startswith("-"):
        print(f"torchmi: unknown subcommand {argv[0]!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    TorchmiCLI(shipped_config_args(argv))
    return 0


def shipped_config_args(argv: list[str]) -> list[str]:
    """``--config NAME`` of a shipped config (``--config catch_mental``) as its path, so that
    shipped configs run from any directory; existing files are left alone."""
    out = list(argv)
    for i, arg in enumerate(out):
        if arg.startswith("--config="):
            value, prefix = arg.split("=", 1)[1], "--config="
        elif arg == "--config" and i + 1 < len(out):
            continue
        elif i > 0 and out[i - 1] == "--config":
            value, prefix = arg, ""
        else:
            continue
        if not Path(value).exists() and (CONFIGS / f"{Path(value).stem}.yaml").exists() \
                and Path(value).suffix in ("", ".yaml", ".yml"):
            out[i] = prefix + str(CONFIGS / f"{Path(value).stem}.yaml")
    return out


@subcommand("catch", "the main job: mental training of a catching arm (configs/catch_mental)")
def catch(argv: list[str]) -> int:
    """``torchmi catch [--config NAME] [fit options]``: fit the catching run of a shipped (or
    given) config and print its cycles and where the checkpoint went."""
    parser = argparse.ArgumentParser(prog="torchmi catch", description=catch.__doc__)
    parser.add_argument("--config", default="catch_mental",
                        help="shipped config name or YAML path (default: catch_mental)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch intra-op threads (default 1: the catching run's tensors are "
                             "small, and extra threads only contend)")
    args, rest = parser.parse_known_args(argv)
    torch.set_num_threads(args.threads)
    run = TorchmiCLI(["fit", "--config", str(config_path(args.config)), *rest])
    print(final_report(run.trainer, run.model))
    return 0


def final_report(trainer: L.Trainer, model: L.LightningModule | None = None) -> str:
    """What a run did: its own summary when it has one (the mental-training cycles), else its
    last logged metrics; then where the last checkpoint went."""
    lines = [f"torchmi: finished after {trainer.current_epoch} epochs, "
             f"{trainer.global_step} steps"]
    summary = getattr(model, "summary", None)
    if callable(summary):
        lines.append(summary())
    else:
        lines += [f"  {k} = {float(v):.6g}" for k, v in sorted(trainer.callback_metrics.items())]
    ckpt = getattr(trainer.checkpoint_callback, "last_model_path", "") or \
        getattr(trainer.checkpoint_callback, "best_model_path", "")
    if ckpt:
        lines.append(f"checkpoint: {ckpt}  (tm.load({str(ckpt)!r}) returns the trained model)")
    return "\n".join(lines)


# registers compare, plot and experiment
from . import commands_analysis, commands_experiment  # noqa: E402, F401

if __name__ == "__main__":
    raise SystemExit(main())
