"""Training runs through the torchmi command (in process): checkpoints, tm.load, resume, metrics."""

from __future__ import annotations

import csv
import os
import re
from pathlib import Path

import pytest
import torch
import yaml

import torchmi as tm
from torchmi.cli import TorchmiCLI
from torchmi.training import lightning as lightning_runs
from torchmi.training.lightning import AtomicCheckpointIO

ROOT = Path(__file__).resolve().parents[1]


def moe_config(tmp_path: Path, name: str, method: str, steps: int,
               steps_per_epoch: int = 1) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / f"moe_sine_{method}.yaml").read_text())
    cfg["name"] = name
    cfg["trainer"].update(max_steps=steps, default_root_dir=str(tmp_path), accelerator="cpu",
                          enable_progress_bar=False, enable_model_summary=False,
                          check_val_every_n_epoch=2)
    cfg["data"]["init_args"].update(n=60, steps_per_epoch=steps_per_epoch)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def fit(config: Path, *extra: str) -> TorchmiCLI:
    return TorchmiCLI(["fit", "--config", str(config), *extra])


def metrics(tmp_path: Path, name: str, version: int = 0) -> list[dict[str, str]]:
    with open(tmp_path / "logs" / name / f"version_{version}" / "metrics.csv") as fh:
        return list(csv.DictReader(fh))


def test_fit_writes_checkpoint_named_by_step_and_load_is_bit_for_bit(tmp_path):
    cli = fit(moe_config(tmp_path, "em", "em", steps=6, steps_per_epoch=3))
    ckpt_dir = tmp_path / "checkpoints" / "em"
    names = sorted(p.name for p in ckpt_dir.glob("*.ckpt"))
    # EM steps are counted: global_step and {step} follow the EM iterations, max_steps stops it
    # every epoch end keeps its checkpoint (the README's promise), plus last.ckpt
    assert names == ["epoch=0-step=3.ckpt", "epoch=1-step=6.ckpt", "last.ckpt"], names
    assert cli.trainer.global_step == 6
    assert not list(ckpt_dir.glob("*.tmp"))
    model = tm.load(ckpt_dir / "last.ckpt")
    assert type(model) is tm.MixtureOfExperts
    x = torch.linspace(0, 6, 50).unsqueeze(-1)
    trained = cli.model.model
    assert torch.equal(model.predict(x), trained.predict(x))
    assert torch.equal(model.log_prob(x, torch.sin(x)), trained.log_prob(x, torch.sin(x)))
    hp = torch.load(ckpt_dir / "last.ckpt", weights_only=True)["hyper_parameters"]
    assert hp["method"] == "em" and hp["model"]["init_args"]["n_experts"] == 3


def test_resume_continues_from_saved_step_and_matches_uninterrupted_run(tmp_path):
    full = fit(moe_config(tmp_path, "full", "em", steps=6, steps_per_epoch=3)).model.model
    fit(moe_config(tmp_path, "part", "em", steps=3, steps_per_epoch=3))
    ckpt = tmp_path / "checkpoints" / "part" / "last.ckpt"
    resumed = fit(moe_config(tmp_path, "part", "em", steps=6, steps_per_epoch=3),
                  "--ckpt_path", str(ckpt))
    assert resumed.trainer.global_step == 6 and resumed.trainer.current_epoch == 2
    steps = [int(r["step"]) for r in metrics(tmp_path, "part", version=1) if r["train/loglik"]]
    assert steps[0] == 3 and steps[-1] == 5  # continued, not restarted
    x = torch.linspace(0, 6, 50).unsqueeze(-1)
    assert torch.equal(resumed.model.model.predict(x), full.predict(x))


def test_em_and_gradient_runs_log_the_same_metrics(tmp_path):
    fit(moe_config(tmp_path, "em", "em", steps=4, steps_per_epoch=2))
    fit(moe_config(tmp_path, "grad", "gradient", steps=4, steps_per_epoch=2))
    em_rows, grad_rows = metrics(tmp_path, "em"), metrics(tmp_path, "grad")
    em_cols, grad_cols = set(em_rows[0]), set(grad_rows[0])
    assert em_cols == grad_cols
    assert {"train/loss", "train/loglik", "train/cond_loglik", "train/rmse",
            "val/loglik", "val/cond_loglik", "val/rmse"} <= em_cols
    em_ll = [float(r["train/loglik"]) for r in em_rows if r["train/loglik"]]
    assert len(em_ll) == 4
    assert all(b >= a - 1e-9 * abs(a) for a, b in zip(em_ll[:-1], em_ll[1:], strict=True))
    assert tm.load(tmp_path / "checkpoints" / "grad" / "last.ckpt").config() == \
        tm.load(tmp_path / "checkpoints" / "em" / "last.ckpt").config()


def test_gradient_run_improves_its_objective(tmp_path):
    fit(moe_config(tmp_path, "grad", "gradient", steps=200, steps_per_epoch=100))
    loss = [float(r["train/loss"]) for r in metrics(tmp_path, "grad") if r["train/loss"]]
    assert len(loss) == 200 and loss[-1] < loss[0]


def test_validate_and_test_subcommands_from_checkpoint(tmp_path):
    config = moe_config(tmp_path, "em", "em", steps=3)
    fit(config)
    ckpt = str(tmp_path / "checkpoints" / "em" / "last.ckpt")
    for sub in ("validate", "test"):
        cli = TorchmiCLI([sub, "--config", str(config), "--ckpt_path", ckpt])
        assert cli.trainer.callback_metrics, sub


def test_atomic_checkpoint_io_keeps_old_file_on_failure(tmp_path, monkeypatch):
    io = AtomicCheckpointIO()
    path = tmp_path / "last.ckpt"
    io.save_checkpoint({"state_dict": {"w": torch.ones(3)}}, path)
    before = path.read_bytes()

    def crash(*args, **kwargs):
        raise OSError("killed while renaming")

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(OSError):
        io.save_checkpoint({"state_dict": {"w": torch.zeros(3)}}, path)
    assert path.read_bytes() == before and [p.name for p in tmp_path.iterdir()] == ["last.ckpt"]


def test_fit_installs_the_atomic_checkpoint_writer(tmp_path, monkeypatch):
    written = []
    real = lightning_runs.atomic_save
    monkeypatch.setattr(lightning_runs, "atomic_save",
                        lambda obj, path: written.append(Path(path)) or real(obj, path))
    cli = fit(moe_config(tmp_path, "em", "em", steps=2, steps_per_epoch=2))
    assert isinstance(cli.trainer.strategy.checkpoint_io, AtomicCheckpointIO)
    ckpt_dir = tmp_path / "checkpoints" / "em"
    assert set(ckpt_dir.glob("*.ckpt")) <= set(written) and ckpt_dir / "last.ckpt" in written
    # a writer the user configures is kept (no second one is stacked on it)
    cli = TorchmiCLI(["--config", str(moe_config(tmp_path, "own", "em", steps=1)),
                      "--trainer.plugins", "lightning.pytorch.plugins.io.TorchCheckpointIO"],
                     run=False)
    assert type(cli.trainer.strategy.checkpoint_io).__name__ == "TorchCheckpointIO"


def test_training_code_is_device_agnostic():
    sources = [ROOT / "torchmi" / "cli.py", *(ROOT / "torchmi" / "training").glob("*.py")]
    for src in sources:
        text = src.read_text()
        assert not re.search(r"\.(cpu|cuda)\(", text), f"{src.name} moves tensors by hand"


def dmp_config(tmp_path: Path, name: str, method: str, steps: int) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "dmp_imitation.yaml").read_text())
    cfg["name"] = name
    cfg["trainer"].update(max_steps=steps, default_root_dir=str(tmp_path), accelerator="cpu",
                          enable_progress_bar=False, enable_model_summary=False)
    cfg["model"]["init_args"].update(method=method)
    cfg["model"]["init_args"]["model"]["init_args"]["n_basis"] = 10
    cfg["data"]["init_args"]["n_steps"] = 101
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def test_dmp_runs_closed_form_and_gradient(tmp_path):
    closed = fit(dmp_config(tmp_path, "lstsq", "lstsq", steps=1))
    grad = fit(dmp_config(tmp_path, "grad", "gradient", steps=5))
    assert closed.trainer.global_step == 1 and grad.trainer.global_step == 5
    assert set(metrics(tmp_path, "lstsq")[0]) == set(metrics(tmp_path, "grad")[0])
    model = tm.load(tmp_path / "checkpoints" / "lstsq" / "last.ckpt")
    assert type(model) is tm.DMP
    assert torch.equal(model.rollout().y, closed.model.model.rollout().y)
    rmse = float(closed.trainer.callback_metrics["train/rmse"])
    grad_rmse = [float(r["train/rmse"]) for r in metrics(tmp_path, "grad") if r["train/rmse"]]
    assert rmse < 0.1 and grad_rmse[-1] < grad_rmse[0]


def world_config(tmp_path: Path, name: str, steps: int, kind: str = "graybox") -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "world_sim.yaml").read_text())
    cfg["name"] = name
    cfg["trainer"].update(max_steps=steps, default_root_dir=str(tmp_path), accelerator="cpu",
                          enable_progress_bar=False, enable_model_summary=False)
    cfg["model"]["init_args"].update(n_iter=3, n_physics=2)
    cfg["model"]["init_args"]["model"]["init_args"].update(kind=kind, hidden=8)
    cfg["data"]["init_args"].update(n_train=8, n_val=4)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def _flights(n: int = 4, seed: int = 7):
    balls = tm.BallPhysics().throw(n, generator=torch.Generator().manual_seed(seed))
    seen = balls.head(0.4)
    return seen, balls.times


def test_world_model_run_checkpoint_load_and_resume(tmp_path):
    full = fit(world_config(tmp_path, "full", steps=2))
    ckpt_dir = tmp_path / "checkpoints" / "full"
    assert sorted(p.name for p in ckpt_dir.glob("*.ckpt")) == \
        ["epoch=0-step=1.ckpt", "epoch=1-step=2.ckpt", "last.ckpt"]
    model = tm.load(ckpt_dir / "last.ckpt")
    assert type(model) is tm.WorldModel and bool(model.fitted)
    seen, t_query = _flights()
    pred = model.predict(seen.times, seen.pos, t_query, mask=seen.mask)
    assert torch.equal(pred, full.model.model.predict(seen.times, seen.pos, t_query,
                                                      mask=seen.mask))
    rows = metrics(tmp_path, "full")
    assert {"train/loss", "train/fit_rmse", "train/endpoint_error", "train/rmse",
            "val/endpoint_error", "val/rmse"} <= set(rows[0])
    # the logged validation error is the loaded model's error on the held-out throws
    from torchmi.training.data import SimulatedThrowsData, batch_throws
    from torchmi.training.lightning import WorldModelRun

    val = batch_throws(next(iter(SimulatedThrowsData(n_train=8, n_val=4).val_dataloader())))
    err = WorldModelRun(model).prediction_errors(val)
    val_err = [float(r["val/endpoint_error"]) for r in rows if r["val/endpoint_error"]]
    assert val_err[-1] == pytest.approx(float(err["endpoint_error"]), rel=1e-6)
    fit(world_config(tmp_path, "part", steps=1))
    resumed = fit(world_config(tmp_path, "part", steps=2), "--ckpt_path",
                  str(tmp_path / "checkpoints" / "part" / "last.ckpt"))
    assert resumed.trainer.global_step == 2 and resumed.trainer.current_epoch == 2
    for a, b in zip(resumed.model.model.state_dict().values(),
                    full.model.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_world_model_run_without_parameters_counts_steps(tmp_path):
    cli = fit(world_config(tmp_path, "ballistic", steps=2, kind="ballistic"))
    assert cli.trainer.global_step == 2
    assert type(tm.load(tmp_path / "checkpoints" / "ballistic" / "last.ckpt")) is tm.WorldModel


MENTAL = {"eta": 5, "chi": 10, "n_eval": 40, "fit_iter": 3, "batch_size": 5}


def mental_config(tmp_path: Path, name: str, cycles: int, **overrides) -> Path:
    cfg = yaml.safe_load((ROOT / "configs" / "catch_mental.yaml").read_text())
    cfg["name"] = name
    cfg["trainer"].update(default_root_dir=str(tmp_path), accelerator="cpu",
                          enable_progress_bar=False, enable_model_summary=False)
    cfg["model"]["init_args"].update(MENTAL, cycles=cycles, **overrides)
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def plain_mental_training(cycles: int) -> tm.MentalTraining:
    """The same run as mental_config, built by hand without Lightning."""
    from torchmi.training.experiments import catching_setting

    wm = tm.WorldModel(kind="graybox", seed=0)
    task = catching_setting("torch", body=True)             # catch_mental: the arm has a body
    return tm.MentalTraining(task, tm.catching_momp(), world_model=wm, cycles=cycles,
                             body_fit_iter=3, **MENTAL)              # as in catch_mental.yaml


def test_mental_run_is_mental_training_a_cycle_per_epoch(tmp_path):
    config = mental_config(tmp_path, "mental", cycles=2)
    cli = fit(config)
    ckpt_dir = tmp_path / "checkpoints" / "mental"
    assert sorted(p.name for p in ckpt_dir.glob("*.ckpt")) == \
        ["epoch=0-step=1.ckpt", "epoch=1-step=2.ckpt", "last.ckpt"]
    assert cli.trainer.global_step == 2 and cli.trainer.current_epoch == 2
    plain = plain_mental_training(cycles=2)
    hist = plain.run(seed=0)
    assert repr(hist.rows()) == repr([vars(r) for r in cli.model.records])  # bit for bit
    rows = [r for r in metrics(tmp_path, "mental") if r["train/eval_success"]]
    assert [float(r["train/eval_success"]) for r in rows] == \
        pytest.approx(hist.column("eval_success"))
    assert [float(r["train/imagined_throws"]) for r in rows] == hist.column("imagined_throws")
    momp = tm.load(ckpt_dir / "last.ckpt")
    assert type(momp) is tm.MoMP
    for a, b in zip(momp.state_dict().values(), plain.momp.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    x = torch.tensor([[0.3, 1.0], [-0.5, 0.9]])
    assert torch.equal(momp.gate(x), cli.model.model.gate(x))
    raw = torch.load(ckpt_dir / "last.ckpt", weights_only=True)
    assert any(k.startswith("world_model.") for k in raw["state_dict"])
    assert any(k.startswith("body_model.") for k in raw["state_dict"])   # the fitted self-model
    assert raw["torchmi_mental"]["executions"][0].shape == (10, 101, 2)
    assert raw["hyper_parameters"]["chi"] == 10
    # validate from the checkpoint: the restored MoMP on the same held-out throws
    val = TorchmiCLI(["validate", "--config", str(config), "--ckpt_path",
                      str(ckpt_dir / "last.ckpt")]).trainer.callback_metrics["val/eval_success"]
    assert float(val) == pytest.approx(hist.final_success)
    test = TorchmiCLI(["test", "--config", str(config), "--ckpt_path",
                       str(ckpt_dir / "last.ckpt")]).trainer.callback_metrics["test/eval_success"]
    assert 0.0 < float(test) <= 1.0


def test_mental_run_resumes_where_it_stopped(tmp_path):
    fit(mental_config(tmp_path, "part", cycles=1))
    # two more cycles, not one: the config's cycle count wins over the checkpoint's
    resumed = fit(mental_config(tmp_path, "part", cycles=3), "--ckpt_path",
                  str(tmp_path / "checkpoints" / "part" / "last.ckpt"))
    assert resumed.model.cycles == 3 and resumed.trainer.global_step == 3
    assert [r.cycle for r in resumed.model.records] == [0, 1, 2]
    plain = plain_mental_training(cycles=3)
    assert repr(plain.run(seed=0).rows()) == repr([vars(r) for r in resumed.model.records])
    for a, b in zip(resumed.model.model.state_dict().values(), plain.momp.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)


def test_physical_only_run_logs_no_imagery(tmp_path):
    cfg = yaml.safe_load((ROOT / "configs" / "catch_physical.yaml").read_text())
    assert cfg["model"]["init_args"]["chi"] == 0
    cli = fit(mental_config(tmp_path, "physical", cycles=1, chi=0))
    rec = cli.model.records[-1]
    assert rec.imagined_throws == 0 and rec.physical_throws == 5
    # catch_mental perceives through the world model, so it is fitted even without imagery;
    # the self-model serves imagery only and is never fitted
    assert rec.world_model_error == rec.world_model_error
    assert rec.body_model_error != rec.body_model_error


def test_shipped_world_model_beats_the_ballistic_fit_on_held_out_arcs():
    from torchmi.training.data import RecordedThrowsData
    from torchmi.training.lightning import WorldModelRun

    data = RecordedThrowsData()                   # the split of configs/world_recorded.yaml
    shipped = WorldModelRun(tm.load("world_recorded")).prediction_errors(data.val)
    ballistic = tm.WorldModel(kind="ballistic", gravity=9.81, drag=0.0).fit(data.train)
    base = WorldModelRun(ballistic).prediction_errors(data.val)
    assert shipped["endpoint_error"] < 0.8 * base["endpoint_error"], (shipped, base)
    assert shipped["rmse"] < base["rmse"]


def test_shipped_momp_catches_better_than_an_untrained_one():
    physics = tm.BallPhysics()
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, physics, body=tm.ArmDynamics(arm))   # catch_mental has a body
    balls = physics.throw(200, generator=torch.Generator().manual_seed(2024))
    trained = task.run(tm.load("catch_mental"), 200, balls=balls)[1].success_rate()
    untrained = task.run(tm.catching_momp(), 200, balls=balls)[1].success_rate()
    assert trained > untrained + 0.03, (trained, untrained)
