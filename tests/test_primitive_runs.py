"""Lightning runs of the ProMP family and the Cartesian DMP from the shipped configs."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml

import torchmi as tm
from torchmi.cli import TorchmiCLI

ROOT = Path(__file__).resolve().parents[1]


def config(tmp_path: Path, file: str, name: str, **model) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / file).read_text())
    cfg["name"] = name
    cfg["trainer"].update(default_root_dir=str(tmp_path), accelerator="cpu",
                          enable_progress_bar=False, enable_model_summary=False)
    cfg["model"]["init_args"].update(model)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("cls, method", [("ProMP", "ridge"), ("ProMP", "em"),
                                         ("ProDMP", "ridge")])
def test_promp_family_run_and_checkpoint(tmp_path, cls, method):
    cfg = config(tmp_path, "promp_demos.yaml", f"{cls}_{method}", method=method)
    extra = [] if cls == "ProMP" else ["--model.init_args.model.class_path",
                                       f"torchmi.dmp.{cls}"]
    cli = TorchmiCLI(["fit", "--config", str(cfg), *extra])
    assert cli.trainer.global_step == 1
    rmse = float(cli.trainer.callback_metrics["train/rmse"])
    assert rmse < 0.03  # the mean of 20 demos, 15 basis functions
    model = tm.load(tmp_path / "checkpoints" / f"{cls}_{method}" / "last.ckpt")
    assert type(model).__name__ == cls
    assert torch.allclose(model.mean(), cli.model.model.mean(), atol=1e-6)


def test_cartesian_run_and_checkpoint(tmp_path):
    cli = TorchmiCLI(["fit", "--config", str(config(tmp_path, "cartesian_imitation.yaml",
                                                     "cart"))])
    assert float(cli.trainer.callback_metrics["train/rmse"]) < 5e-3
    assert float(cli.trainer.callback_metrics["train/rot_rmse"]) < 5e-3
    model = tm.load(tmp_path / "checkpoints" / "cart" / "last.ckpt")
    assert isinstance(model, tm.CartesianDMP)
    assert torch.allclose(model.rollout().q, cli.model.model.rollout().q, atol=1e-6)
