"""torchmi plot: every target writes a valid PNG headless; plotting is imported lazily."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest
from test_compare import assert_valid_png

from torchmi.cli import main
from torchmi.plotting import TARGETS, read_ratio_csv


@pytest.fixture(autouse=True)
def headless(monkeypatch):
    monkeypatch.setenv("MPLBACKEND", "Agg")


@pytest.fixture
def ratio_csv(tmp_path):
    path = tmp_path / "ratio.csv"
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["imagery_share", "physical_budget", "seed", "success"])
        for share in (0.0, 0.5, 0.9):
            for budget in (10, 20, 40):
                for seed in range(3):
                    writer.writerow([share, budget, seed,
                                     min(1.0, budget / 50 + share * 0.3 + 0.05 * seed)])
    return path


@pytest.mark.parametrize("target", sorted(TARGETS))
def test_every_target_writes_a_png(target, tmp_path, ratio_csv):
    out = tmp_path / f"{target}.png"
    argv = ["plot", target, "--out", str(out)]
    if target == "ratio":
        argv += ["--csv", str(ratio_csv)]
    assert main(argv) == 0
    assert_valid_png(out)


def test_ratio_csv_grouping_and_errors(ratio_csv, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no experiments/ratio.csv or docs/results/ratio.csv here
    data = read_ratio_csv(ratio_csv)
    assert sorted(data) == [0.0, 0.5, 0.9]
    assert sorted(data[0.5]) == [10.0, 20.0, 40.0] and len(data[0.5][20.0]) == 3
    bad = tmp_path / "bad.csv"
    bad.write_text("share,budget\n0.5,10\n")
    with pytest.raises(ValueError, match="imagery_share"):
        read_ratio_csv(bad)
    with pytest.raises(SystemExit):
        main(["plot", "ratio", "--out", str(tmp_path / "r.png")])  # --csv is required


def test_plotting_is_imported_lazily():
    # (pytorch-kinematics itself imports matplotlib, so only torchmi's own module is checked)
    code = ("import sys, torchmi, torchmi.cli; "
            "assert 'torchmi.plotting' not in sys.modules, 'plotting imported eagerly'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_plot_all_includes_ratio_or_says_why(tmp_path, monkeypatch, capsys, ratio_csv):
    import torchmi.plotting as plotting

    drawn = []
    for name, (_fn, help) in list(plotting.TARGETS.items()):
        def fake(path, *csv, name=name):
            drawn.append((name, csv))
            return path
        monkeypatch.setitem(plotting.TARGETS, name, (fake, help))
    monkeypatch.chdir(tmp_path)
    assert main(["plot", "all", "--out", str(tmp_path / "figs")]) == 0
    assert "skipped ratio" in capsys.readouterr().err and "ratio" not in dict(drawn)
    drawn.clear()
    (tmp_path / "experiments").mkdir()
    (tmp_path / "experiments" / "ratio.csv").write_text(ratio_csv.read_text())
    assert main(["plot", "all", "--out", str(tmp_path / "figs")]) == 0
    assert dict(drawn)["ratio"] == (Path("experiments") / "ratio.csv",)
    assert sorted(dict(drawn)) == sorted(plotting.TARGETS)
