"""Layout of shipped files: ``configs/`` and ``checkpoints/`` at the top of the repository are
the package's own folders, so that a source checkout (an editable install imports the package
from it) and a wheel (package data) both find them, and ``tm.load("NAME")`` works anywhere."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import torchmi

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(torchmi.__file__).resolve().parent
LOAD_ANYWHERE = ("import torchmi as tm, pathlib; "
                 "print(pathlib.Path(tm.__file__).resolve().parent); "
                 "print(type(tm.load('moe_sine')).__name__, "
                 "type(tm.load('checkpoints/catch_mental.ckpt')).__name__)")


def test_top_level_folders_are_the_package_data():
    for name in ("configs", "checkpoints"):
        assert (ROOT / name).resolve() == PACKAGE / name
    shipped = sorted(p.name for p in (ROOT / "checkpoints").glob("*.ckpt"))
    assert shipped == ["catch_mental.ckpt", "moe_sine.ckpt", "world_recorded.ckpt"]


def run_in(folder: Path, pythonpath: Path) -> list[str]:
    out = subprocess.run([sys.executable, "-c", LOAD_ANYWHERE], cwd=folder, check=True,
                         capture_output=True, text=True, env={"PYTHONPATH": str(pythonpath),
                                                              "PATH": "/usr/bin:/bin"})
    return out.stdout.split("\n")


def test_load_by_name_from_any_directory_source_checkout(tmp_path):
    # an editable install imports the package from the source tree, as PYTHONPATH does here
    lines = run_in(tmp_path, ROOT)
    assert Path(lines[0]) == PACKAGE and lines[1] == "MixtureOfExperts MoMP"


def test_wheel_ships_configs_and_checkpoints_and_loads_them(tmp_path):
    pytest.importorskip("setuptools")
    source = tmp_path / "source"   # a copy: building writes build/ and egg-info next to it
    shutil.copytree(ROOT / "torchmi", source / "torchmi",
                    ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                            "--no-build-isolation", "-q", "-w", str(tmp_path / "dist"),
                            str(source)], capture_output=True, text=True)
    if build.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {build.stderr[-300:]}")
    wheel = next((tmp_path / "dist").glob("torchmi-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for shipped in ("torchmi/checkpoints/moe_sine.ckpt", "torchmi/checkpoints/catch_mental.ckpt",
                    "torchmi/configs/moe_sine_em.yaml"):
        assert shipped in names
    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)        # installing a wheel is unpacking it
    lines = run_in(tmp_path, site)
    assert Path(lines[0]) == site / "torchmi" and lines[1] == "MixtureOfExperts MoMP"


def test_import_torchmi_leaves_heavy_optional_modules_unloaded():
    # pytorch-kinematics (and through it mujoco and matplotlib.pyplot) cost about half of
    # `import torchmi`; they load when a chain is first built, not at import
    heavy = ("pytorch_kinematics", "mujoco", "matplotlib.pyplot", "lightning")
    code = ("import sys, torchmi\n"
            f"print([m for m in {heavy!r} if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True).stdout.strip()
    assert out == "[]", out
