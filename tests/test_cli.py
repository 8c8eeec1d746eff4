"""The torchmi command: usage, shipped configs (--print_config), extra subcommands."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from torchmi import cli
from torchmi.training import lightning as lightning_runs

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "torchmi" / "configs").glob("*.yaml"))


def test_repo_configs_link_to_the_shipped_configs():
    assert (ROOT / "configs").resolve() == (ROOT / "torchmi" / "configs").resolve()
    assert {p.stem for p in CONFIGS} >= {"moe_sine_em", "moe_sine_gradient", "dmp_imitation",
                                         "world_sim", "world_recorded", "catch_physical",
                                         "catch_mental"}


@pytest.mark.parametrize("config", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_every_shipped_config_prints(config, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["fit", "--config", str(config), "--print_config"])
    assert exit_info.value.code in (0, None)
    printed = yaml.safe_load(capsys.readouterr().out)
    assert printed["model"]["class_path"].startswith("torchmi.training.")
    assert printed["name"] == config.stem
    assert printed["seed_everything"] is not False
    assert printed["trainer"]["deterministic"] is True


def test_usage_lists_lightning_and_extra_subcommands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in ("fit", "validate", "test", "predict", "catch", "moe_sine_em"):
        assert name in out


def test_unknown_subcommand(capsys):
    assert cli.main(["frobnicate"]) == 2
    assert "unknown subcommand 'frobnicate'" in capsys.readouterr().err


def test_registered_subcommand_receives_its_arguments():
    seen = []

    @cli.subcommand("echo_test", "test only")
    def echo(argv: list[str]) -> int:
        seen.append(argv)
        return 7

    try:
        assert cli.main(["echo_test", "--a", "1"]) == 7
        assert seen == [["--a", "1"]]
        with pytest.raises(ValueError, match="already registered"):
            cli.subcommand("echo_test", "again")(echo)
    finally:
        del cli._EXTRA["echo_test"]


def test_shipped_config_names_work_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shipped = str(cli.CONFIGS / "world_sim.yaml")
    assert cli.shipped_config_args(["fit", "--config", "world_sim", "--x", "1"]) == \
        ["fit", "--config", shipped, "--x", "1"]
    assert cli.shipped_config_args(["fit", "--config=configs/world_sim.yaml"]) == \
        ["fit", f"--config={shipped}"]
    (tmp_path / "world_sim.yaml").write_text("name: mine\n")
    assert cli.shipped_config_args(["fit", "--config", "world_sim.yaml"]) == \
        ["fit", "--config", "world_sim.yaml"]                       # a local file wins


def test_config_path_resolves_shipped_names():
    assert cli.config_path("moe_sine_em") == cli.CONFIGS / "moe_sine_em.yaml"
    with pytest.raises(SystemExit, match="no config 'nope'"):
        cli.config_path("nope")


def test_catch_runs_the_main_job_and_reports(tmp_path, capsys, monkeypatch):
    written = []
    real = lightning_runs.atomic_save
    monkeypatch.setattr(lightning_runs, "atomic_save",
                        lambda obj, path: written.append(Path(path)) or real(obj, path))
    assert cli.main(["catch", "--trainer.default_root_dir", str(tmp_path),
                     "--trainer.enable_progress_bar", "false", "--model.init_args.cycles", "2",
                     "--model.init_args.eta", "5", "--model.init_args.chi", "10",
                     "--model.init_args.n_eval", "40", "--model.init_args.fit_iter", "3"]) == 0
    out = capsys.readouterr().out
    last = tmp_path / "checkpoints" / "catch_mental" / "last.ckpt"
    assert last.is_file() and f"checkpoint: {last}" in out
    # the run's checkpoints went through torchmi's atomic writer (AtomicCheckpointIO)
    assert last in written and all(p.parent == last.parent for p in written)
    assert "held-out success" in out and "imagined throws" in out
    table = out[out.index("cycle |"):].splitlines()[1:3]
    assert [int(row.split("|")[1]) for row in table] == [5, 10]       # physical throws
    assert [int(row.split("|")[2]) for row in table] == [10, 20]      # imagined throws


@pytest.mark.parametrize("module", ["torchmi", "torchmi.cli"])
def test_python_dash_m_runs_every_subcommand(module):
    # `python -m` runs cli.py as __main__: its subcommands (experiment, compare, plot) register
    # in the imported torchmi.cli, and must be found there
    import subprocess
    import sys
    out = subprocess.run([sys.executable, "-m", module, "experiment", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage: torchmi experiment" in out.stdout
