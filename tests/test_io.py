"""tm.save / tm.load: round trip, atomic writes, and refusal of bad or unsafe files."""

from __future__ import annotations

import os
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from torch import nn

import torchmi
import torchmi as tm
from torchmi.errors import CheckpointError
from torchmi.io import atomic_save, model_record, shipped_checkpoints


class Affine(nn.Module):
    """A saveable module standing in for a torchmi class (config + fitted buffer)."""

    def __init__(self, in_dim: int, out_dim: int, scale: float = 1.0) -> None:
        super().__init__()
        self.in_dim, self.out_dim, self.scale = in_dim, out_dim, scale
        self.lin = nn.Linear(in_dim, out_dim, dtype=torch.float64)
        self.register_buffer("offset", torch.zeros(out_dim, dtype=torch.float64))

    def config(self) -> dict:
        return {"in_dim": self.in_dim, "out_dim": self.out_dim, "scale": self.scale}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * self.lin(x) + self.offset


Affine.__module__ = "torchmi.testing"


@pytest.fixture
def affine(monkeypatch) -> Affine:
    monkeypatch.setattr(torchmi, "Affine", Affine, raising=False)
    torch.manual_seed(0)
    m = Affine(3, 2, scale=0.5)
    m.offset.copy_(torch.tensor([1.0, -2.0], dtype=torch.float64))
    return m


class Boom:
    """A pickle payload that would run a shell command when unpickled."""

    def __reduce__(self):
        return (os.system, ("touch pwned_by_pickle",))


def test_save_load_round_trip_bit_for_bit(affine, tmp_path):
    path = tm.save(affine, tmp_path / "sub" / "m.ckpt")
    assert path.is_file()
    loaded = tm.load(path)
    assert type(loaded) is Affine and loaded.config() == affine.config()
    x = torch.randn(5, 3, dtype=torch.float64)
    assert torch.equal(loaded(x), affine(x))
    assert not list(path.parent.glob("*.tmp")), "temporary file left behind"


def test_file_is_plain_data(affine, tmp_path):
    path = tm.save(affine, tmp_path / "m.ckpt")
    raw = torch.load(path, weights_only=True)
    assert raw["torchmi"]["class"] == "Affine"
    assert raw["torchmi"]["config"] == {"in_dim": 3, "out_dim": 2, "scale": 0.5}
    assert raw["torchmi"]["format"] == torchmi.io.FORMAT_VERSION
    assert raw["torchmi"]["version"] == torchmi.__version__ and raw["torchmi"]["prefix"] == ""
    # a record without "prefix" (the default: the state_dict holds the module's entries) loads
    del raw["torchmi"]["prefix"]
    torch.save(raw, path)
    assert isinstance(tm.load(path), Affine)
    assert set(raw["state_dict"]) == {"lin.weight", "lin.bias", "offset"}


def test_lightning_style_checkpoint_with_prefix(affine, tmp_path):
    state = {f"model.{k}": v for k, v in affine.state_dict().items()}
    state["other.weight"] = torch.ones(1)
    ckpt = {"torchmi": model_record(affine, prefix="model."), "state_dict": state,
            "pytorch-lightning_version": "2.6.6", "epoch": 3, "global_step": 7}
    atomic_save(ckpt, tmp_path / "last.ckpt")
    loaded = tm.load(tmp_path / "last.ckpt")
    x = torch.randn(4, 3, dtype=torch.float64)
    assert torch.equal(loaded(x), affine(x))


def test_overwrite_is_atomic_on_failure(affine, tmp_path, monkeypatch):
    path = tm.save(affine, tmp_path / "m.ckpt")
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("disk died mid-rename")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError, match="disk died"):
        tm.save(affine, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["m.ckpt"]


def test_atomic_save_stages_in_target_directory_and_fsyncs_before_rename(tmp_path, monkeypatch):
    # The temporary file must live next to the target (os.replace is atomic only within one
    # file system) and its data must reach the disk before the rename publishes it.
    events: list[tuple] = []
    real_mkstemp, real_fsync, real_replace = tempfile.mkstemp, os.fsync, os.replace

    def mkstemp(*args, **kwargs):
        fd, name = real_mkstemp(*args, **kwargs)
        events.append(("mkstemp", fd, Path(name)))
        return fd, name

    def fsync(fd):
        events.append(("fsync", fd, os.fstat(fd).st_size))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", Path(src), Path(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    target = tmp_path / "deep" / "er" / "m.ckpt"  # missing parents are created
    atomic_save({"w": torch.arange(10.0)}, target)  # smaller than a write buffer
    kinds = [e[0] for e in events]
    assert kinds[:3] == ["mkstemp", "fsync", "replace"], events
    _, tmp_fd, tmp_name = events[0]
    assert tmp_name.parent == target.parent
    _, synced_fd, synced_size = events[1]
    assert synced_fd == tmp_fd and synced_size == target.stat().st_size > 0  # all data flushed
    assert events[2][1:] == (tmp_name, target)
    assert kinds[3:] == ["fsync"]  # the directory entry of the rename
    assert torch.equal(torch.load(target, weights_only=True)["w"], torch.arange(10.0))


_KILLED_WRITER = """
import os, sys, time, torch
from torchmi.io import atomic_save
real_fsync = os.fsync
def fsync(fd):
    real_fsync(fd)
    open(sys.argv[2], "w").close()      # tell the parent: data written, rename not yet done
    time.sleep(60)
os.fsync = fsync
atomic_save({"new": torch.zeros(200_000)}, sys.argv[1])
"""


def test_process_killed_mid_write_leaves_old_file_intact(affine, tmp_path):
    path = tm.save(affine, tmp_path / "m.ckpt")
    before = path.read_bytes()
    ready = tmp_path / "ready"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path), str(ready)],
                            cwd=Path(__file__).resolve().parents[1],
                            env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    try:
        deadline = time.monotonic() + 300  # generous: a loaded machine (or a mutation run)
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists(), "the writer never reached the point between fsync and rename"
        proc.kill()
    finally:
        proc.kill()
        proc.wait()
    assert path.read_bytes() == before
    torch.testing.assert_close(tm.load(path)(torch.ones(1, 3, dtype=torch.float64)),
                               affine(torch.ones(1, 3, dtype=torch.float64)))
    # what the killed process left is its complete temporary file, never a truncated target
    leftovers = [p for p in tmp_path.iterdir() if p.name not in ("m.ckpt", "ready")]
    assert len(leftovers) == 1 and leftovers[0].name.startswith(".m.ckpt.")
    assert leftovers[0].name.endswith(".tmp")
    assert torch.load(leftovers[0], weights_only=True)["new"].shape == (200_000,)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint file"):
        tm.load(tmp_path / "nope.ckpt")


def test_truncated_file(affine, tmp_path):
    path = tm.save(affine, tmp_path / "m.ckpt")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="'.*m.ckpt' is not a readable .*truncated or "
                                              "corrupt"):
        tm.load(path)


def test_random_file(tmp_path):
    path = tmp_path / "random.ckpt"
    path.write_bytes(torch.randint(0, 256, (4096,), generator=torch.Generator().manual_seed(1),
                                   dtype=torch.uint8).numpy().tobytes())
    with pytest.raises(CheckpointError, match="not a"):
        tm.load(path)


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
@pytest.mark.parametrize("writer, message", [
    ("torch.save", "refusing to load .* posix.system"),
    ("pickle-2", "refusing to load .* posix.system"),
    ("pickle-4", "not a torch checkpoint"),  # opcodes the safe unpickler does not even parse
])
def test_malicious_pickle_refused_and_not_run(tmp_path, monkeypatch, writer, message):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "evil.ckpt"
    if writer == "torch.save":
        torch.save({"torchmi": Boom(), "state_dict": {}}, path)
    else:
        path.write_bytes(pickle.dumps({"state_dict": Boom()}, protocol=int(writer[-1])))
    with pytest.raises(CheckpointError, match=message) as info:
        tm.load(path)
    assert "evil.ckpt" in str(info.value)
    assert not (tmp_path / "pwned_by_pickle").exists()


def test_foreign_checkpoints(tmp_path):
    torch.save({"state_dict": {"w": torch.ones(2)}, "pytorch-lightning_version": "2.6"},
               tmp_path / "pl.ckpt")
    with pytest.raises(CheckpointError, match="pl.ckpt' is a Lightning checkpoint not written "
                                              "by a torchmi LightningModule"):
        tm.load(tmp_path / "pl.ckpt")
    torch.save(torch.ones(3), tmp_path / "tensor.pt")
    with pytest.raises(CheckpointError, match="tensor.pt' holds a Tensor, not a torchmi "
                                              "checkpoint dict"):
        tm.load(tmp_path / "tensor.pt")
    torch.save(nn.Linear(2, 2).state_dict(), tmp_path / "sd.pt")
    with pytest.raises(CheckpointError, match="not a torchmi checkpoint"):
        tm.load(tmp_path / "sd.pt")


def test_class_outside_allow_list_refused(affine, tmp_path):
    path = tm.save(affine, tmp_path / "m.ckpt")
    raw = torch.load(path, weights_only=True)
    for name in ("Module", "system", "__class__", "errors"):
        raw["torchmi"]["class"] = name
        torch.save(raw, path)
        with pytest.raises(CheckpointError, match="not a saveable torchmi class"):
            tm.load(path)


def test_newer_format_and_mismatched_state(affine, tmp_path):
    path = tm.save(affine, tmp_path / "m.ckpt")
    raw = torch.load(path, weights_only=True)
    raw["torchmi"]["format"] = torchmi.io.FORMAT_VERSION + 1
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="upgrade torchmi"):
        tm.load(path)
    raw["torchmi"]["format"] = torchmi.io.FORMAT_VERSION
    raw["torchmi"]["config"]["in_dim"] = 4
    torch.save(raw, path)
    with pytest.raises(CheckpointError, match="does not rebuild"):
        tm.load(path)


def test_save_rejects_non_torchmi_and_bad_config(affine, tmp_path, monkeypatch):
    with pytest.raises(TypeError, match="saveable torchmi class"):
        tm.save(nn.Linear(2, 2), tmp_path / "lin.ckpt")
    monkeypatch.setattr(Affine, "config", lambda self: {"in_dim": torch.ones(1)})
    with pytest.raises(TypeError, match="JSON-serialisable"):
        tm.save(affine, tmp_path / "bad.ckpt")
    assert not list(tmp_path.iterdir())


def test_shipped_checkpoints_load(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no local files of these names
    shipped = shipped_checkpoints()
    for name, path in shipped.items():
        module = tm.load(path)
        assert isinstance(module, nn.Module), name
        for alias in (f"checkpoints/{name}.ckpt", name, f"{name}.ckpt"):
            assert type(tm.load(alias)) is type(module), alias
    with pytest.raises(CheckpointError, match="no checkpoint file at 'checkpoints/nope.ckpt'"):
        tm.load("checkpoints/nope.ckpt")
    with pytest.raises(TypeError, match="path: expected a file path .*got int 3"):
        tm.load(3)


def test_import_torchmi_does_not_import_lightning():
    code = ("import sys, torchmi, torchmi.io, torchmi.training; "
            "bad = [m for m in sys.modules "
            "       if m.split('.')[0] in ('lightning', 'pytorch_lightning')]; "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parents[1])
    assert proc.returncode == 0, proc.stderr
