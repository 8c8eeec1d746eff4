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
import contextlib
import importlib
import importlib.util
import io
import logging
import sys
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
import yaml

if TYPE_CHECKING:  # Lightning is imported only when a run starts (fast --help)
    import lightning as L
    from lightning.pytorch.loggers import Logger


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
    # torchmi always passes the command line to LightningCLI as `args` (it parses its own
    # subcommand first), and a re-run overwrites its checkpoints by name (see TorchmiCLI)
    warnings.filterwarnings("ignore", message=r".*args.* parameter is intended to run from "
                                              r"within Python.*")
    warnings.filterwarnings("ignore", message=r".*Checkpoint directory .* exists and is not "
                                              r"empty.*")


#: the checkpoint callback torchmi adds when a config names none: every epoch end is kept
#: (save_top_k=-1), and a re-run overwrites the files of the same names instead of writing
#: last-v1.ckpt beside the previous run's last.ckpt, so last.ckpt is always the newest run's
CHECKPOINT_KWARGS = {"filename": "{epoch}-{step}", "save_last": True, "save_top_k": -1,
                     "save_on_train_epoch_end": True, "enable_version_counter": False}


def logger_specs(save_dir: Path, name: str) -> list[dict]:
    """``class_path``/``init_args`` of the default loggers: CSV logs under
    ``save_dir/NAME/version_k/``, plus TensorBoard when it is installed."""
    specs = [{"class_path": "lightning.pytorch.loggers.CSVLogger",
              "init_args": {"save_dir": str(save_dir), "name": name}}]
    if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX"):
        specs.append({"class_path": "lightning.pytorch.loggers.TensorBoardLogger",
                      "init_args": {"save_dir": str(save_dir), "name": name,
                                    "default_hp_metric": False}})
    return specs


def checkpoint_spec(root: Path, name: str) -> dict:
    """``class_path``/``init_args`` of the default checkpoint callback, in
    ``ROOT/checkpoints/NAME``."""
    return {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
            "init_args": {"dirpath": str(root / "checkpoints" / name), **CHECKPOINT_KWARGS}}


def build(spec: dict) -> Any:
    """Instantiate a ``{"class_path": ..., "init_args": {...}}`` spec."""
    module, cls = spec["class_path"].rsplit(".", 1)
    return getattr(importlib.import_module(module), cls)(**spec["init_args"])


def default_loggers(save_dir: Path, name: str) -> list[Logger]:
    """The default loggers of :func:`logger_specs`, instantiated."""
    return [build(spec) for spec in logger_specs(save_dir, name)]


def _print_config(argv: list[str]) -> int:
    """``--print_config`` with the logger and checkpoint callback a run would add filled in, so
    the printed config is what runs (and, passed back with ``--config``, runs the same)."""
    from ._lightning_cli import TorchmiCLI

    buffer, code = io.StringIO(), 0
    with contextlib.redirect_stdout(buffer):
        try:
            TorchmiCLI(shipped_config_args(argv))
        except SystemExit as exc:
            code = exc.code
    text = buffer.getvalue()
    try:
        cfg = yaml.safe_load(text)
    except yaml.YAMLError:
        cfg = None
    trainer = cfg.get("trainer") if isinstance(cfg, dict) else None
    if isinstance(trainer, dict):
        configs = [a.split("=", 1)[1] if a.startswith("--config=") else argv[i + 1]
                   for i, a in enumerate(argv)
                   if a.startswith("--config=") or (a == "--config" and i + 1 < len(argv))]
        name = cfg.get("name") or (Path(configs[-1]).stem if configs else "run")
        root = Path(trainer.get("default_root_dir") or ".")
        if trainer.get("logger") in (None, True):
            trainer["logger"] = logger_specs(root / "logs", name)
        callbacks = list(trainer.get("callbacks") or [])
        if trainer.get("enable_checkpointing", True) is not False and not any(
                isinstance(c, dict) and str(c.get("class_path", "")).endswith("ModelCheckpoint")
                for c in callbacks):
            trainer["callbacks"] = [*callbacks, checkpoint_spec(root, name)]
        text = yaml.safe_dump(cfg, sort_keys=False)
    print(text, end="")
    raise SystemExit(code)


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
    if any(a == "--print_config" or a.startswith("--print_config=") for a in argv):
        return _print_config(argv)
    from ._lightning_cli import TorchmiCLI

    if argv[0] != "fit":
        TorchmiCLI(shipped_config_args(argv))
        return 0
    with contextlib.redirect_stdout(sys.stderr):  # progress on stderr, the summary on stdout
        run = TorchmiCLI(shipped_config_args(argv))
    print(final_report(run.trainer, run.model))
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
    parser.epilog = "Any other option is an option of `torchmi fit` (see torchmi fit --help)."
    args, rest = parser.parse_known_args(argv)
    torch.set_num_threads(args.threads)
    from ._lightning_cli import TorchmiCLI

    try:  # progress (bars, Lightning's messages) on stderr; the results below on stdout
        with contextlib.redirect_stdout(sys.stderr):
            run = TorchmiCLI(["fit", "--config", str(config_path(args.config)), *rest])
    except SystemExit as exc:
        if exc.code not in (0, None):
            print(parser.format_usage().rstrip() + "\n" + parser.epilog, file=sys.stderr)
        raise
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
    if ckpt and Path(ckpt).is_absolute() and Path(ckpt).is_relative_to(Path.cwd()):
        ckpt = str(Path(ckpt).relative_to(Path.cwd()))  # as the README prints it
    if ckpt:
        lines.append(f"checkpoint: {ckpt}  (tm.load({str(ckpt)!r}) returns the trained model)")
    return "\n".join(lines)


def __getattr__(name: str) -> Any:
    if name == "TorchmiCLI":  # lazily: importing it imports Lightning
        from ._lightning_cli import TorchmiCLI

        return TorchmiCLI
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


# registers compare, plot and experiment
from . import commands_analysis, commands_experiment  # noqa: E402, F401

if __name__ == "__main__":
    # as ``python -m torchmi.cli``: the subcommands registered themselves in the imported
    # ``torchmi.cli``, not in this ``__main__`` copy of it
    from torchmi.cli import main as _main

    raise SystemExit(_main())
