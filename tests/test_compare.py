"""torchmi compare: the comparison engine and the subcommand's outputs."""

from __future__ import annotations

import csv
import math
from collections import defaultdict

import numpy as np
import pytest
import torch
from PIL import Image

from torchmi.cli import main
from torchmi.training.compare import (
    ballistic_lstsq,
    compare_dmp,
    compare_world,
    run_comparison,
)

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_valid_png(path) -> None:
    """A PNG by signature that PIL decodes into a real picture (not one flat colour)."""
    assert path.read_bytes()[:8] == PNG_SIGNATURE
    with Image.open(path) as img:
        img.verify()
    with Image.open(path) as img:
        pixels = np.asarray(img.convert("RGB"), dtype=float)
    assert pixels.shape[0] > 100 and pixels.shape[1] > 100
    assert pixels.std() > 5.0
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20


@pytest.fixture(scope="module")
def tiny_outputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert main(["compare", "--config", "compare_moe_tiny", "--out", str(out)]) == 0
    return out


def test_compare_writes_table_csv_png(tiny_outputs):
    table = (tiny_outputs / "table.md").read_text()
    for method in ("em (gaussian)", "adam (gaussian)", "lbfgs (gaussian)", "gem (softmax)"):
        assert f"| {method} |" in table
    assert "held-out log p(t|x)" in table and "iters to 99%" in table
    with open(tiny_outputs / "table.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 6
    for row in rows:
        for key in ("train_loglik", "heldout_loglik", "heldout_rmse", "seconds"):
            assert math.isfinite(float(row[key]))
    assert_valid_png(tiny_outputs / "curves.png")


def test_history_csv_em_never_decreases(tiny_outputs):
    curves = defaultdict(list)
    with open(tiny_outputs / "history.csv") as fh:
        for row in csv.DictReader(fh):
            curves[row["method"], row["seed"]].append(
                (int(row["iteration"]), float(row["loglik"]), float(row["seconds"])))
    em = {k: v for k, v in curves.items() if k[0] in ("em (gaussian)", "gem (softmax)")}
    assert len(em) == 4  # two gates x two seeds
    for values in em.values():
        assert [i for i, _, _ in values] == list(range(16))  # iteration 0 = the shared start
        ll = np.array([v for _, v, _ in values])
        assert (np.diff(ll) >= -1e-10).all()
        assert (np.diff([s for _, _, s in values]) >= 0).all()
    # every method starts from the same initialisation
    for seed in ("0", "1"):
        starts = {k[0]: v[0][1] for k, v in curves.items()
                  if k[1] == seed and "gaussian" in k[0]}
        assert len(starts) == 3
        assert max(starts.values()) - min(starts.values()) < 1e-12


def test_ballistic_lstsq_recovers_gravity():
    """Noise-free ballistic flights: the closed form returns the true g, p0, v0, and agrees with
    a dense least-squares solve of the same stacked system."""
    gen = torch.Generator().manual_seed(3)
    n, T = 5, 30
    g = torch.tensor([0.1, -0.2, -9.7], dtype=torch.float64)
    p0 = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    v0 = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    tr = torch.rand(n, T, generator=gen, dtype=torch.float64).sort(-1).values
    pos = p0[:, None] + v0[:, None] * tr[..., None] + 0.5 * g * tr[..., None] ** 2
    w = torch.ones(n, T, dtype=torch.float64)
    w[0, 20:] = 0.0  # a shorter throw (padding)
    pos = pos + 5.0 * (1 - w)[..., None]  # garbage in the padding must be ignored
    g_hat, p_hat, v_hat = ballistic_lstsq(tr, pos, w)
    torch.testing.assert_close(g_hat, g)
    torch.testing.assert_close(p_hat, p0)
    torch.testing.assert_close(v_hat, v0)
    noisy = pos + 0.01 * torch.randn(pos.shape, generator=gen, dtype=torch.float64)
    g_hat = ballistic_lstsq(tr, noisy, w)[0]
    rows, rhs = [], []
    for i in range(n):  # dense reference: unknowns [g_d, a_1..a_n, b_1..b_n] per axis
        for k in range(T):
            if w[i, k] > 0:
                r = torch.zeros(1 + 2 * n, dtype=torch.float64)
                r[0], r[1 + i], r[1 + n + i] = 0.5 * tr[i, k] ** 2, 1.0, tr[i, k]
                rows.append(r)
                rhs.append(noisy[i, k])
    dense = torch.linalg.lstsq(torch.stack(rows), torch.stack(rhs)).solution
    torch.testing.assert_close(g_hat, dense[0])


def test_world_closed_form_is_a_lower_bound():
    comp = compare_world(seeds=(0,), n_iter_adam=30, n_iter_lbfgs=5)
    by = {r.method: r for r in comp.runs}
    best = by["lstsq"].metrics["train_rmse"]
    assert by["adam"].metrics["train_rmse"] >= best - 1e-9
    assert by["lbfgs"].metrics["train_rmse"] >= best - 1e-9
    assert 9.0 < by["lstsq"].metrics["gravity"] < 10.5  # recorded throws: earth's gravity
    assert by["lstsq"].metrics["to99_iter"] == 1.0


def test_dmp_comparison_metrics():
    comp = compare_dmp(methods=("lwr", "lstsq", "gradient"), seeds=(0,), n_iter=20, T=200)
    by = {r.method: r for r in comp.runs}
    assert by["lstsq"].metrics["rmse"] < by["gradient"].metrics["rmse"]
    hist = by["gradient"].history
    assert hist.n_iter == 21 and hist.rmse[0] > hist.rmse[-1]
    rows = comp.table()
    assert [r["method"] for r in rows] == ["lwr", "lstsq", "gradient"]


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="task"):
        run_comparison({"task": "nope"})
    with pytest.raises(ValueError, match="data.name"):
        run_comparison({"task": "moe", "data": {"name": "nope"}})
    with pytest.raises(ValueError, match="config for task"):
        run_comparison({"task": "dmp", "n_basiss": 3})


def test_compare_policy_same_start_same_budget(tmp_path):
    assert main(["compare", "--config", "compare_policy_tiny", "--out", str(tmp_path)]) == 0
    table = (tmp_path / "table.md").read_text()
    for label in ("power (open)", "gradient (open)", "hybrid (obstacle)"):
        assert f"| {label} |" in table
    with open(tmp_path / "history.csv") as fh:
        rows = list(csv.DictReader(fh))
    start = defaultdict(set)
    for row in rows:
        if row["iteration"] == "0":     # every learner starts from the same MoMP
            start[row["method"].split(" ")[1]].add(row["success"])
    assert all(len(v) == 1 for v in start.values()) and len(start) == 2
    last = {row["method"]: float(row["trials"]) for row in rows}
    assert set(last.values()) == {20.0}                       # the same imagined budget
    assert_valid_png(tmp_path / "curves.png")
    with pytest.raises(ValueError, match="methods"):
        run_comparison({"task": "policy", "methods": ["sgd"]})
    with pytest.raises(ValueError, match="world"):
        run_comparison({"task": "policy", "world": "bullet"})
    with pytest.raises(ValueError, match="body"):
        run_comparison({"task": "policy", "world": "mujoco", "body": False})
