"""Silent wrong results and data loss: dtype through checkpoints, NaN weights, horizons,
re-runs and last.ckpt, the shipped moe_sine.ckpt against its README command, CLI streams."""

from __future__ import annotations

import time

import pytest
import torch
import yaml

import torchmi as tm
from torchmi import cli
from torchmi.errors import CheckpointError, NotFittedError
from torchmi.moe.datasets import sine_data


def _moe64() -> tuple[tm.MixtureOfExperts, torch.Tensor]:
    x, t, _ = sine_data(80, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    m = tm.MixtureOfExperts(1, 1, 3).double()
    m.fit_em(x, t, n_iter=5, generator=torch.Generator().manual_seed(0))
    return m, x


def test_float64_survives_save_and_load(tmp_path):
    m, x = _moe64()
    back = tm.load(tm.save(m, tmp_path / "m.ckpt"))
    assert {p.dtype for p in back.state_dict().values() if p.is_floating_point()} == \
        {torch.float64}
    assert torch.equal(back.predict(x), m.predict(x))                 # bit for bit


def test_float64_rebuild_from_config_as_documented():
    m, x = _moe64()
    rebuilt = type(m)(**m.config()).to(torch.float64)
    rebuilt.load_state_dict(m.state_dict())
    assert torch.equal(rebuilt.predict(x), m.predict(x))


def test_checkpoint_with_nan_weights_is_refused(tmp_path):
    m, _ = _moe64()
    with torch.no_grad():
        m.expert_weight[0].fill_(float("nan"))
    path = tm.save(m, tmp_path / "nan.ckpt")
    with pytest.raises(CheckpointError, match="NaN/Inf in expert_weight"):
        tm.load(path)


def test_far_query_horizon_is_refused_quickly():
    wm = tm.load("world_recorded")
    obs = tm.BallPhysics().throw(2, generator=torch.Generator().manual_seed(0)).head(0.3)
    start = time.process_time()
    for t_query in (torch.tensor([1e6]), torch.linspace(0, 1000, 11)):   # seconds / ms
        with pytest.raises(ValueError, match="t_query: .*MAX_HORIZON"):
            wm.predict(obs.times, obs.pos, t_query, mask=obs.mask)
    assert time.process_time() - start < 5.0
    pred = wm.predict(obs.times, obs.pos, torch.linspace(0, 1.5, 16), mask=obs.mask)
    assert pred.shape == (2, 16, 3) and bool(torch.isfinite(pred).all())


def test_unfitted_models_refuse_to_predict():
    obs = tm.BallPhysics().throw(2, generator=torch.Generator().manual_seed(0)).head(0.3)
    with pytest.raises(NotFittedError, match="fit"):
        tm.WorldModel().predict(obs.times, obs.pos, torch.linspace(0, 1, 5), mask=obs.mask)
    with pytest.raises(NotFittedError, match="fit"):
        tm.BallRegression().predict(torch.linspace(0, 1, 5))


def test_two_sample_regression_is_refused_not_extrapolated():
    t = torch.tensor([[1.0, 1.1]])
    pos = torch.tensor([[[0.0, 0.0, 1.0], [0.1, 0.0, 1.1]]])
    with pytest.raises(ValueError, match="mask: throw 0 has 2 observed sample"):
        tm.BallRegression().fit(t, pos)


def test_interleaved_throw_rows_are_a_format_error(tmp_path):
    path = tmp_path / "throws.csv"
    path.write_text("throw,t,x,y,z\n0,0.0,0,0,1\n0,0.2,0,0,1.1\n0,0.1,0,0,1.05\n")
    with pytest.raises(tm.errors.DataFormatError,
                       match="throws.csv:4: t: times of throw 0 must increase"):
        tm.load_throws(path)


def _fit_moe(root, steps: int) -> None:
    assert cli.main(["fit", "--config", "moe_sine_em", "--trainer.default_root_dir", str(root),
                     "--trainer.enable_progress_bar", "false",
                     "--trainer.max_steps", str(steps)]) == 0


def test_rerun_leaves_last_ckpt_the_newest_run_and_keeps_epoch_files(tmp_path):
    _fit_moe(tmp_path, 30)
    folder = tmp_path / "checkpoints" / "moe_sine_em"
    first = sorted(p.name for p in folder.iterdir())
    assert first == ["epoch=0-step=10.ckpt", "epoch=1-step=20.ckpt", "epoch=2-step=30.ckpt",
                     "last.ckpt"]                                  # every epoch end is kept
    _fit_moe(tmp_path, 20)
    assert not list(folder.glob("last-v*.ckpt"))
    last = torch.load(folder / "last.ckpt", weights_only=True)
    assert last["global_step"] == 20                               # the newest run's
    same = torch.load(folder / "epoch=1-step=20.ckpt", weights_only=True)
    assert torch.equal(last["state_dict"]["model.expert_weight"],
                       same["state_dict"]["model.expert_weight"])


def test_shipped_moe_sine_is_reproduced_by_its_readme_command(tmp_path):
    """README: ``torchmi fit --config configs/moe_sine_em.yaml``, then ``tm.save(tm.load(
    "checkpoints/moe_sine_em/last.ckpt"), ...)`` made ``torchmi/checkpoints/moe_sine.ckpt``."""
    _fit_moe(tmp_path, 50)
    fresh = tm.load(tmp_path / "checkpoints" / "moe_sine_em" / "last.ckpt")
    shipped = tm.load("moe_sine")
    for (name, a), b in zip(fresh.state_dict().items(), shipped.state_dict().values(),
                            strict=True):
        # identical to 1e-6 on the CPU that made it; on another CPU (an AMD EPYC) 50 float32
        # EM iterations summed in another order land up to 1.5e-4 relative away
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4, msg=f"moe_sine.ckpt: {name} "
                                   f"differs from a fresh run of the README command")


def test_catch_bogus_option_reports_catch_usage(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["catch", "--bogus"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "usage: torchmi catch" in err and "--bogus" in err


def test_experiment_help_states_defaults_and_output_folder(capsys):
    with pytest.raises(SystemExit):
        cli.main(["experiment", "--help"])
    out = capsys.readouterr().out
    assert "default: 1000 for 'catching'" in out and "./experiments/" in out


def test_print_config_shows_the_logger_and_callbacks_used_and_runs_back(tmp_path, monkeypatch,
                                                                       capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli.main(["fit", "--config", "moe_sine_em", "--print_config"])
    assert exc.value.code in (0, None)
    text = capsys.readouterr().out
    cfg = yaml.safe_load(text)
    assert cfg["trainer"]["logger"][0]["class_path"].endswith("CSVLogger")
    (ckpt,) = cfg["trainer"]["callbacks"]
    assert ckpt["class_path"].endswith("ModelCheckpoint")
    assert ckpt["init_args"]["dirpath"] == "checkpoints/moe_sine_em"
    (tmp_path / "printed.yaml").write_text(text)
    assert cli.main(["fit", "--config", "printed.yaml", "--trainer.max_steps", "10",
                     "--trainer.enable_progress_bar", "false"]) == 0
    out = capsys.readouterr().out
    assert "checkpoints/moe_sine_em/last.ckpt" in out                # the summary on stdout
    assert (tmp_path / "checkpoints" / "moe_sine_em" / "epoch=0-step=10.ckpt").is_file()
    assert (tmp_path / "logs" / "moe_sine_em" / "version_0" / "metrics.csv").is_file()


def test_release_covariance_of_fewer_throws_than_dimensions_is_factorised():
    """5 captured throws give a rank-4 covariance of the 6-D release state; in float32 the
    plain Cholesky factorisation fails (seen in `torchmi catch` with eta=5): jitter is added only
    then, and a factor that works is returned unchanged."""
    from torchmi.world.imagination import _cholesky

    x = torch.randn(5, 6, generator=torch.Generator().manual_seed(0)) * torch.tensor(
        [0.3, 0.3, 0.2, 2.0, 3.0, 2.0])
    xc = x - x.mean(0)
    singular = (xc.T @ xc / 5)[None]                                    # rank 4
    assert int(torch.linalg.cholesky_ex(singular)[1]) != 0
    L = _cholesky(singular)
    assert bool(torch.isfinite(L).all())
    torch.testing.assert_close(L @ L.mT, singular, atol=1e-4, rtol=1e-3)
    fine = singular + torch.eye(6)
    assert torch.equal(_cholesky(fine), torch.linalg.cholesky(fine))
