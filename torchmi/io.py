"""Saving and loading trained torchmi modules: ``tm.save(module, path)`` and ``tm.load(path)``.

A torchmi checkpoint is plain data, never code: a dict holding

- ``"torchmi"``: ``{"format": FORMAT_VERSION, "class": "MixtureOfExperts", "config": {...},
  "prefix": "", "version": "0.1.0"}`` -- the class name (resolved only against torchmi's own
  saveable classes), the JSON-serialisable constructor kwargs from ``module.config()``, and where
  the module's tensors sit in ``"state_dict"``;
- ``"state_dict"``: the module's tensors.

Lightning checkpoints written by torchmi's LightningModules carry the same ``"torchmi"`` record
(their ``state_dict`` holds the module under ``prefix="model."``), so ``tm.load`` reads both.
Everything is read with ``torch.load(..., weights_only=True)``; files are written atomically
(temporary file in the same directory, ``fsync``, ``os.replace``), so an interrupted save leaves
either the old file or none, never a truncated one.

This module does not import Lightning.
"""

from __future__ import annotations

import io
import json
import os
import pickle
import re
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .errors import CheckpointError

__all__ = ["FORMAT_VERSION", "atomic_save", "checkpoint_record", "load", "model_record", "save",
           "shipped_checkpoints"]

FORMAT_VERSION = 1
_KEY = "torchmi"
_SHIPPED = Path(__file__).resolve().parent / "checkpoints"


def _saveable_classes() -> dict[str, type[nn.Module]]:
    """The allow-list: public torchmi ``nn.Module`` classes that implement ``config()``."""
    import torchmi  # lazily: torchmi imports this module

    out: dict[str, type[nn.Module]] = {}
    for name in dir(torchmi):
        obj = getattr(torchmi, name)
        if (isinstance(obj, type) and issubclass(obj, nn.Module)
                and callable(getattr(obj, "config", None))
                and obj.__module__.startswith("torchmi.")):
            out[name] = obj
    return out


def model_record(module: nn.Module, prefix: str = "") -> dict[str, Any]:
    """The ``"torchmi"`` record describing ``module``: class name, ``config()``, format version.

    ``prefix`` says where the module's entries sit in the checkpoint's ``state_dict`` (``""`` for
    :func:`save`, ``"model."`` inside a Lightning checkpoint). Raises ``TypeError`` if the module
    is not a saveable torchmi class or its config is not JSON-serialisable.
    """
    import torchmi

    name = type(module).__name__
    allowed = _saveable_classes()
    if allowed.get(name) is not type(module):
        raise TypeError(f"module: expected an instance of a saveable torchmi class (one of "
                        f"{sorted(allowed)}), got {type(module).__module__}.{name}")
    config = module.config()
    try:
        json.dumps(config)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"module: {name}.config() must return JSON-serialisable constructor "
                        f"kwargs, got {config!r}") from exc
    return {"format": FORMAT_VERSION, "class": name, "config": config, "prefix": prefix,
            "version": torchmi.__version__}


def atomic_save(obj: Any, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically: temp file in the same directory, fsync, rename.

    A crash at any point leaves ``path`` either as it was or complete; the parent directory is
    created if missing. Returns the path written.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    try:
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make shared checkpoints unreadable
        with os.fdopen(fd, "wb") as fh:
            fh.write(buffer.getbuffer())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:
        return path
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)
    return path


def save(module: nn.Module, path: str | os.PathLike) -> Path:
    """Write ``module`` (a saveable torchmi ``nn.Module``) as a torchmi checkpoint at ``path``.

    The file holds the class name, ``module.config()`` and ``module.state_dict()``; it is written
    atomically and read back by :func:`load`. Returns the path written.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path: expected a file path (str or os.PathLike), got "
                        f"{type(path).__name__} {path!r}")
    record = model_record(module)
    return atomic_save({_KEY: record, "state_dict": module.state_dict()}, path)


def shipped_checkpoints() -> dict[str, Path]:
    """The small trained checkpoints shipped inside the package, by file stem."""
    return {p.stem: p for p in sorted(_SHIPPED.glob("*.ckpt"))}


def _resolve_path(path: str | os.PathLike) -> Path:
    """``path`` itself, or a shipped checkpoint when ``path`` names one (``"moe_sine"``,
    ``"moe_sine.ckpt"`` or ``"checkpoints/moe_sine.ckpt"``) and no such file exists locally."""
    p = Path(path)
    if p.exists() or p.parent not in (Path("."), Path("checkpoints")):
        return p
    stem = p.name[:-5] if p.name.endswith(".ckpt") else p.name
    return shipped_checkpoints().get(stem, p)


def _read(path: Path, map_location: Any, mmap: bool = False) -> Any:
    if not path.is_file():
        shipped = ", ".join(shipped_checkpoints()) or "none"
        raise CheckpointError(f"path: no checkpoint file at {str(path)!r} "
                              f"(shipped checkpoints: {shipped})")
    try:
        return torch.load(path, map_location=map_location, weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as exc:
        unsafe = re.search(r"GLOBAL (\S+)", str(exc))
        if unsafe:
            raise CheckpointError(
                f"path: refusing to load {str(path)!r}: it references the Python object "
                f"{unsafe.group(1)}, not only plain data and tensors (a checkpoint is data, not "
                f"code; torchmi loads with weights_only=True)") from None
        raise CheckpointError(f"path: {str(path)!r} is not a torch checkpoint "
                              f"(unreadable pickle data)") from exc
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt archives
        raise CheckpointError(f"path: {str(path)!r} is not a readable torch checkpoint "
                              f"(truncated or corrupt? {type(exc).__name__}: {exc})") from exc


def _record(ckpt: Any, path: Path) -> Mapping[str, Any]:
    if not isinstance(ckpt, Mapping):
        raise CheckpointError(f"path: {str(path)!r} holds a {type(ckpt).__name__}, not a "
                              f"torchmi checkpoint dict")
    record = ckpt.get(_KEY)
    if record is None:
        kind = ("a Lightning checkpoint not written by a torchmi LightningModule"
                if "pytorch-lightning_version" in ckpt else "not a torchmi checkpoint")
        raise CheckpointError(f"path: {str(path)!r} is {kind} (no {_KEY!r} record; "
                              f"write one with tm.save or a torchmi training run)")
    if not (isinstance(record, Mapping) and isinstance(record.get("class"), str)
            and isinstance(record.get("config"), Mapping) and isinstance(record.get("format"), int)
            and isinstance(ckpt.get("state_dict"), Mapping)):
        raise CheckpointError(f"path: {str(path)!r} has a malformed {_KEY!r} record or "
                              f"state_dict")
    if record["format"] > FORMAT_VERSION:
        raise CheckpointError(f"path: {str(path)!r} has checkpoint format {record['format']}; this "
                              f"torchmi reads formats up to {FORMAT_VERSION} (upgrade torchmi)")
    return record


def checkpoint_record(path: str | os.PathLike) -> dict[str, Any]:
    """The ``"torchmi"`` record of the checkpoint at ``path`` (class name, ``config``, format)
    without rebuilding the module, e.g. to list a directory of skills by what they describe.

    The tensors are memory-mapped, not read. Raises :class:`CheckpointError` like :func:`load`.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path: expected a file path (str or os.PathLike), got "
                        f"{type(path).__name__} {path!r}")
    path = _resolve_path(path)
    return dict(_record(_read(path, "cpu", mmap=True), path))


def load(path: str | os.PathLike, map_location: Any = "cpu") -> nn.Module:
    """Rebuild the trained torchmi module stored at ``path``; no Lightning, no config needed.

    Reads files written by :func:`save` and Lightning ``.ckpt`` files written by torchmi's
    training runs (``torchmi fit``). ``path`` may also name a shipped checkpoint (see
    :func:`shipped_checkpoints`), e.g. ``tm.load("checkpoints/moe_sine.ckpt")``. The module gets
    the floating dtype of the saved tensors (a float64 model comes back float64, bit for bit);
    tensors go to ``map_location`` (default ``"cpu"``, whatever device the model was saved
    from; move it with ``.to(device)`` afterwards).

    Raises:
        CheckpointError: the file is missing, truncated, not a torch checkpoint, foreign (no
            torchmi record), written by a newer format, names a class outside torchmi's saveable
            classes, holds pickled code, holds NaN/Inf weights, or does not match the class's
            parameters.
    """
    if not isinstance(path, str | os.PathLike):
        raise TypeError(f"path: expected a file path (str or os.PathLike), got "
                        f"{type(path).__name__} {path!r}")
    path = _resolve_path(path)
    ckpt = _read(path, map_location)
    record = _record(ckpt, path)
    name = record["class"]
    cls = _saveable_classes().get(name)
    if cls is None:
        raise CheckpointError(f"path: {str(path)!r} names class {name!r}, which is not a saveable "
                              f"torchmi class (one of {sorted(_saveable_classes())})")
    prefix = str(record.get("prefix", ""))
    state = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    bad = [k for k, v in state.items() if isinstance(v, torch.Tensor) and v.is_floating_point()
           and not bool(torch.isfinite(v).all())]
    if bad:
        raise CheckpointError(f"path: {str(path)!r} holds NaN/Inf in {', '.join(bad[:5])}"
                              f"{' ...' if len(bad) > 5 else ''} (a diverged or corrupt model)")
    floats = {v.dtype for v in state.values()
              if isinstance(v, torch.Tensor) and v.is_floating_point()}
    try:
        module = cls(**record["config"])
        if len(floats) == 1:  # keep the saved precision (a float64 model stays float64)
            module = module.to(floats.pop())
        module.load_state_dict(state, strict=True)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"path: {str(path)!r} does not rebuild a {name} from its config and "
                              f"state_dict ({type(exc).__name__}: {exc})") from exc
    return module
