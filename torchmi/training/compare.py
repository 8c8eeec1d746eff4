"""Closed-form / EM training against gradient descent: same model, same start, same data.

Three comparisons, each over several seeds (a seed draws the data and the shared start):

* :func:`compare_moe`: a :class:`~torchmi.MixtureOfExperts` fitted by EM (Xu, Jordan & Hinton
  1994; generalised EM with a Newton M-step for the softmax gate), by Adam and by L-BFGS, all
  from one initialisation (``MixtureOfExperts.initialize``) and maximising the same objective.
* :func:`compare_dmp`: DMP imitation by locally weighted regression (eq. 2.10), global least
  squares on the forcing target (eq. 2.8) and Adam on the rollout error.
* :func:`compare_world`: the drag-free ballistic model ``p_i(t) = p0_i + v0_i t + g t^2 / 2``
  (per-throw release state, one shared gravity vector) on recorded throws, solved exactly by
  linear least squares or by Adam / L-BFGS from the same naive start.

A :class:`Comparison` holds every run's per-iteration :class:`~torchmi.FitHistory` (with the
shared starting point as iteration 0) and its final metrics; :meth:`Comparison.table` aggregates
them over seeds (mean and standard deviation), :meth:`Comparison.history_rows` is the long-format
CSV of the histories. ``torchmi compare --config configs/compare/compare_*.yaml`` drives this
module.
"""

from __future__ import annotations

import copy
import csv
import math
import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from ..dmp import DMP
from ..dmp.examples import minimum_jerk
from ..history import FitHistory
from ..moe import MixtureOfExperts
from ..moe.datasets import sine_data
from ..world import BallTrajectories, jugglebot_throws, load_throws

#: fraction of the way from the shared start to the best final value that counts as "reached"
REACH = 0.99
TASKS = ("moe", "dmp", "world", "policy")
MOE_DATA = ("sine", "multimodal")


@dataclass
class MethodRun:
    """One fit of one method on one seed.

    Attributes:
        method: label of the method (``"em"``, ``"gem"``, ``"adam"``, ``"lbfgs"``, ``"lwr"`` ...).
        seed: the seed that drew the data and the shared start.
        history: per-iteration record; entry 0 is the shared start (``seconds = 0``).
        metrics: final numbers of the run (the table's columns), e.g. ``"heldout_loglik"``.
    """

    method: str
    seed: int
    history: FitHistory
    metrics: dict[str, float] = field(default_factory=dict)


@dataclass
class Comparison:
    """All runs of one comparison.

    Attributes:
        task: ``"moe"``, ``"dmp"`` or ``"world"``.
        runs: every (method, seed) run.
        curve: the history column that is plotted and that "reaching 99 %" is measured on.
        higher_is_better: whether larger values of ``curve`` are better (log-likelihood) or
            smaller (error).
        title: a short description of the data, for tables and figures.
        time_label: what the histories' ``seconds`` measure (for the figure).
    """

    task: str
    runs: list[MethodRun]
    curve: str
    higher_is_better: bool
    title: str = ""
    time_label: str = "wall time (s)"

    @property
    def methods(self) -> list[str]:
        """Method labels in the order they were run."""
        return list(dict.fromkeys(r.method for r in self.runs))

    def table(self) -> list[dict[str, str | float]]:
        """One row per method: every metric's mean and standard deviation over the seeds.

        Keys: ``"method"``, ``"seeds"`` and for each metric ``M`` the entries ``M`` (mean over
        the seeds where it is finite) and ``M_std``; ``M_reached`` counts the seeds where a
        "to 99 %" metric is finite (a run that never got there has NaN).
        """
        rows: list[dict[str, str | float]] = []
        for method in self.methods:
            runs = [r for r in self.runs if r.method == method]
            row: dict[str, str | float] = {"method": method, "seeds": float(len(runs))}
            for key in runs[0].metrics:
                values = [r.metrics[key] for r in runs if math.isfinite(r.metrics[key])]
                row[key] = statistics.fmean(values) if values else math.nan
                row[f"{key}_std"] = statistics.pstdev(values) if len(values) > 1 else 0.0
                if key.startswith(("to99", "to_", "physical_to")):
                    row[f"{key}_reached"] = float(len(values))
            rows.append(row)
        return rows

    def history_rows(self) -> list[dict[str, str | float]]:
        """Long-format per-iteration rows: ``method, seed, iteration`` and the history columns."""
        rows: list[dict[str, str | float]] = []
        for run in self.runs:
            cols = run.history.columns()
            for i in range(run.history.n_iter):
                row: dict[str, str | float] = {"method": run.method, "seed": float(run.seed),
                                               "iteration": float(i)}
                row.update({k: v[i] for k, v in cols.items()})
                rows.append(row)
        return rows

    def write_csv(self, path: str | Path) -> Path:
        """Write :meth:`history_rows` as CSV (columns: the union over runs, blanks elsewhere)."""
        rows = self.history_rows()
        names = list(dict.fromkeys(k for row in rows for k in row))
        path = Path(path)
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=names, restval="")
            writer.writeheader()
            for row in rows:
                writer.writerow({k: (int(v) if k in ("seed", "iteration") else v)
                                 for k, v in row.items()})
        return path

    def markdown(self) -> str:
        """The :meth:`table` as a Markdown table, ``mean ± std`` over seeds."""
        rows = self.table()
        metrics = [k for k in rows[0] if k not in ("method", "seeds")
                   and not k.endswith(("_std", "_reached"))]
        head = ["method", "seeds", *(METRIC_LABELS.get(k, k) for k in metrics)]
        lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for row in rows:
            cells = [str(row["method"]), str(int(row["seeds"]))]
            for k in metrics:
                cell = _fmt(float(row[k]), float(row[f"{k}_std"]))
                reached = row.get(f"{k}_reached")
                if reached is not None and reached < row["seeds"]:
                    cell += f" ({int(reached)}/{int(row['seeds'])})"
                cells.append(cell)
            lines.append("| " + " | ".join(cells) + " |")
        return "\n".join(lines)


METRIC_LABELS = {
    "train_loglik": "train log p(t|x)",
    "heldout_loglik": "held-out log p(t|x)",
    "to99_iter": "iters to 99%",
    "to99_seconds": "s to 99%",
    "heldout_rmse": "held-out RMSE",
    "seconds": "total s",
    "iterations": "iters",
    "rmse": "reproduction RMSE",
    "goal_error": "goal error",
    "train_rmse": "train RMSE (m)",
    "gravity": "|g| (m/s²)",
    "success": "held-out success",
    "gain": "gain over untrained",
    "cpu_seconds": "CPU s",
    "to_power_trials": "imagined trials to PoWER's final",
    "to_power_seconds": "s to PoWER's final",
    "mental_success": "mental loop: final success",
    "physical_only_success": "physical-only success",
    "physical_to_match": "physical throws to match",
}


def _fmt(mean: float, std: float) -> str:
    if not math.isfinite(mean):
        return "never"
    digits = 4 if abs(mean) >= 1e-3 or mean == 0 else 3
    fmt = f"{{:.{digits}g}}"
    return fmt.format(mean) + (" ± " + fmt.format(std) if std > 0 else "")


def _reach(history: FitHistory, column: str, best: float, higher: bool) -> tuple[float, float]:
    """First (iteration, seconds) where ``column`` covers :data:`REACH` of the way from its
    iteration-0 value to ``best``; NaN, NaN if it never does."""
    values = getattr(history, column)
    start = values[0]
    target = start + REACH * (best - start)
    for i, v in enumerate(values):
        if (v >= target) if higher else (v <= target):
            return float(i), history.seconds[i]
    return math.nan, math.nan


def _add_reach(comp: Comparison, column: str) -> None:
    """Fill every run's ``to99_iter``/``to99_seconds``, with "best" taken per seed over methods."""
    pick = max if comp.higher_is_better else min
    for seed in {r.seed for r in comp.runs}:
        runs = [r for r in comp.runs if r.seed == seed]
        best = pick(pick(getattr(r.history, column)) for r in runs)
        for r in runs:
            it, sec = _reach(r.history, column, best, comp.higher_is_better)
            r.metrics["to99_iter"], r.metrics["to99_seconds"] = it, sec


def _with_start(hist: FitHistory, start: Mapping[str, float]) -> FitHistory:
    """``hist`` with the shared starting point prepended as iteration 0."""
    out = FitHistory(method=hist.method, converged=hist.converged, events=list(hist.events))
    for col, values in hist.columns().items():
        getattr(out, col).extend([start.get(col, math.nan), *values]
                                 if col != "seconds" else [0.0, *values])
    return out


# ---------------------------------------------------------------------------- mixture of experts
def moe_data(name: str, n: int, noise: float, generator: torch.Generator,
             dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Data of :func:`compare_moe`: ``x (n, 1)``, noisy ``t (n, 1)`` and the RMSE reference.

    * ``"sine"``: the seed's experiment (§5.2.2), ``t = sin x + noise``, reference ``sin x``.
    * ``"multimodal"``: Bishop's inverse problem (1994, mixture density networks): draw
      ``u ~ U(0, 1)`` and set ``x = u + 0.3 sin(2 pi u) + noise``, ``t = u``; ``p(t | x)`` has up
      to three modes for ``x`` in about (0.35, 0.65), so a single expert per input cannot fit it.
      The reference is ``t`` itself (the conditional mean is not a function one can write down).
    """
    if name == "sine":
        return sine_data(n, noise, generator=generator, dtype=dtype)
    if name == "multimodal":
        u = torch.rand(n, 1, generator=generator, dtype=dtype)
        x = u + 0.3 * torch.sin(2 * math.pi * u) + noise * torch.randn(
            n, 1, generator=generator, dtype=dtype)
        return x, u, u
    raise ValueError(f"data.name: expected one of {MOE_DATA}, got {name!r}")


def _moe_point(model: MixtureOfExperts, x: torch.Tensor, t: torch.Tensor,
               ref: torch.Tensor) -> dict[str, float]:
    with torch.no_grad():
        cond = model.log_prob(x, t).mean()
        obj = model.joint_log_prob(x, t).mean() if model.gate_type == "gaussian" else cond
        rmse = (model.predict(x) - ref).square().mean().sqrt()
    return {"loglik": float(obj), "cond_loglik": float(cond), "rmse": float(rmse)}


def compare_moe(data: str = "sine", n_train: int = 300, n_test: int = 1000, noise: float = 0.05,
                n_experts: int = 3, gates: Sequence[str] = ("gaussian",),
                seeds: Sequence[int] = (0, 1, 2), init: str = "kmeans",
                em: Mapping | None = None, adam: Mapping | None = None,
                lbfgs: Mapping | None = None, dtype: torch.dtype = torch.float64,
                model: Mapping | None = None) -> Comparison:
    """EM (or generalised EM) vs Adam vs L-BFGS on one mixture of experts.

    For every seed: draw train and held-out data (:func:`moe_data`), initialise one model with
    ``init`` and copy it for every method, so all fits start at the same parameters. Each method
    maximises the same objective, the mean joint ``log p(x, t)`` for the Gaussian gate (what EM
    maximises) and the mean ``log p(t | x)`` for the softmax gate.

    Args:
        data, n_train, n_test, noise: the data set (:func:`moe_data`).
        n_experts: number of linear experts K.
        gates: one comparison block per gate; methods are labelled ``"em"`` (Gaussian gate) or
            ``"gem"`` (softmax gate, Newton M-step), ``"adam"``, ``"lbfgs"``, suffixed with the
            gate when several are compared.
        seeds: seeds of the data and the initialiser.
        init: initialiser of :meth:`MixtureOfExperts.initialize`.
        em, adam, lbfgs: keyword arguments of ``fit_em`` / ``fit_gradient`` (e.g. ``n_iter``,
            ``lr``, ``tol``); None leaves the method out.
        model: further :class:`MixtureOfExperts` constructor arguments.

    Returns:
        :class:`Comparison` with, per run, ``train_loglik`` / ``heldout_loglik`` (mean
        ``log p(t | x)``), ``heldout_rmse`` of the conditional mean against the reference,
        ``to99_iter`` / ``to99_seconds`` (on the objective, against the best of all methods at
        that seed), total ``seconds`` and ``iterations``.
    """
    specs = {"em": em, "adam": adam, "lbfgs": lbfgs}
    runs: list[MethodRun] = []
    for gate in gates:
        for seed in seeds:
            gen = torch.Generator().manual_seed(int(seed))
            x, t, ref = moe_data(data, n_train, noise, gen, dtype)
            xs, ts, refs = moe_data(data, n_test, noise, gen, dtype)
            base = MixtureOfExperts(1, 1, n_experts, gate=gate, **dict(model or {})).to(dtype)
            base.initialize(x, t, init, generator=gen)
            start = _moe_point(base, x, t, ref)
            for method, spec in specs.items():
                if spec is None:
                    continue
                m = copy.deepcopy(base)
                kwargs = dict(spec)
                if method == "em":
                    hist = m.fit_em(x, t, init=None, t_true=ref, **{"tol": 0.0, **kwargs})
                    label = "em" if gate == "gaussian" else "gem"
                else:
                    hist = m.fit_gradient(x, t, optimizer=method, init=None, t_true=ref, **kwargs)
                    label = method
                if len(gates) > 1:
                    label += f" ({gate})"
                hist = _with_start(hist, start)
                with torch.no_grad():
                    metrics = {"train_loglik": float(m.log_prob(x, t).mean()),
                               "heldout_loglik": float(m.log_prob(xs, ts).mean()),
                               "heldout_rmse": float((m.predict(xs) - refs).square().mean()
                                                     .sqrt())}
                metrics.update(seconds=hist.seconds[-1], iterations=float(hist.n_iter - 1))
                runs.append(MethodRun(label, int(seed), hist, metrics))
    comp = Comparison("moe", runs, "loglik", True,
                      f"{data}: {n_train} train / {n_test} held-out points, K={n_experts}")
    for gate in gates:  # "best" is per gate: the objectives of different gates differ
        sub = Comparison("moe", [r for r in runs if _gate_of(r.method, gates) == gate],
                         "loglik", True)
        _add_reach(sub, "loglik")
    return comp


def _gate_of(label: str, gates: Sequence[str]) -> str:
    if len(gates) == 1:
        return gates[0]
    return label.split("(")[-1].rstrip(")")


# ---------------------------------------------------------------------------- DMP imitation
def random_demo(generator: torch.Generator, T: int = 500, n_dims: int = 2, n_waves: int = 3,
                amplitude: float = 0.3, dtype: torch.dtype = torch.float64
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """A random rest-to-rest demonstration ``(t (T,), y (T, n_dims))`` on [0, 1] s.

    A minimum-jerk reach from 0 to a random goal in ``[0.5, 1.5]^D`` plus a random sum of
    ``n_waves`` sine waves in the minimum-jerk phase, ``sum_k a_k sin(k pi s)`` (zero at both
    ends), so every seed gives a different but smooth curve.
    """
    t = torch.linspace(0.0, 1.0, T, dtype=dtype)
    s = minimum_jerk(t)[:, None]
    goal = 0.5 + torch.rand(n_dims, generator=generator, dtype=dtype)
    a = amplitude * torch.randn(n_waves, n_dims, generator=generator, dtype=dtype)
    k = torch.arange(1, n_waves + 1, dtype=dtype)
    waves = torch.sin(math.pi * s * k) @ a                                   # (T, D)
    return t, s * goal + waves


def compare_dmp(methods: Sequence[str] = ("lwr", "lstsq", "gradient"), n_basis: int = 30,
                T: int = 500, seeds: Sequence[int] = (0, 1, 2), n_iter: int = 500,
                lr: float = 0.02, dtype: torch.dtype = torch.float64,
                dmp: Mapping | None = None) -> Comparison:
    """DMP imitation by LWR (eq. 2.10) vs least squares (eq. 2.8) vs gradient descent.

    Every seed draws a demonstration (:func:`random_demo`); every method imitates it with the
    same DMP settings (``dmp``: further :class:`~torchmi.DMP` arguments). The curve is the
    reproduction RMSE of the rollout against the demonstration (closed forms: one iteration).

    Returns:
        :class:`Comparison` with ``rmse`` (reproduction), ``goal_error`` (distance of the end of
        a rollout of 1.5 tau from the goal), ``seconds``, ``iterations``, ``to99_*``.
    """
    runs: list[MethodRun] = []
    for seed in seeds:
        gen = torch.Generator().manual_seed(int(seed))
        t, y = random_demo(gen, T=T, dtype=dtype)
        dt = float(t[1] - t[0])
        zero = DMP(y.shape[-1], n_basis, **dict(dmp or {})).to(dtype)
        zero.imitate(y, dt, method="lstsq")
        with torch.no_grad():
            zero.weights.zero_()   # the gradient fit's start; closed forms need none
            start_rmse = float((zero.rollout(n_steps=T).y - y).square().mean().sqrt())
        for method in methods:
            d = DMP(y.shape[-1], n_basis, **dict(dmp or {})).to(dtype)
            tic = time.perf_counter()
            d.imitate(y, dt, method=method, n_iter=n_iter, lr=lr)
            seconds = time.perf_counter() - tic
            with torch.no_grad():
                rmse = float((d.rollout(n_steps=T).y - y).square().mean().sqrt())
                settle = d.rollout(n_steps=int(1.5 * (T - 1)) + 1).y[-1]
                goal_error = float((settle - y[-1]).norm())
            if d.history is not None:
                # the fit records the error *before* each step: entry k is the error after k
                # steps, reached at the end of step k (seconds[k - 1])
                hist = FitHistory(method=method)
                hist.record(rmse=start_rmse, seconds=0.0)
                for r, s in zip(d.history.rmse[1:], d.history.seconds[:-1], strict=True):
                    hist.record(rmse=r, seconds=s)
                hist.record(rmse=rmse, seconds=seconds)
            else:
                hist = FitHistory(method=method)
                hist.record(rmse=start_rmse, seconds=0.0)
                hist.record(rmse=rmse, seconds=seconds)
            metrics = {"rmse": rmse, "goal_error": goal_error, "seconds": seconds,
                       "iterations": float(hist.n_iter - 1)}
            runs.append(MethodRun(method, int(seed), hist, metrics))
    comp = Comparison("dmp", runs, "rmse", False,
                      f"random rest-to-rest demos, T={T}, {n_basis} basis functions")
    _add_reach(comp, "rmse")
    return comp


# ---------------------------------------------------------------------------- world model
def _throw_arrays(throws: BallTrajectories, dtype: torch.dtype
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Times since release ``(n, T)``, positions ``(n, T, 3)``, float mask ``(n, T)``."""
    data = throws.to(dtype=dtype)
    return data.times - data.start_times[:, None], data.pos, data.mask.to(dtype)


def ballistic_lstsq(tr: torch.Tensor, pos: torch.Tensor, w: torch.Tensor,
                    gravity: torch.Tensor | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact least squares of ``p_i(t) = p0_i + v0_i t + g t^2 / 2`` over all throws.

    Args:
        tr: times since release ``(n, T)``; pos ``(n, T, 3)``; w: sample weights/mask ``(n, T)``.
        gravity: a fixed ``g (3,)``; None fits it (shared by all throws).

    Returns ``g (3,)``, ``p0 (n, 3)``, ``v0 (n, 3)``. Each axis separates; the per-throw
    ``(p0, v0)`` are eliminated by projecting onto the orthogonal complement of ``[1, t]``
    per throw (Frisch–Waugh–Lovell), so ``g_d = sum_i q_i . r_id / sum_i q_i . q_i`` with ``q_i``,
    ``r_id`` the projected ``t^2 / 2`` and ``p_d``.
    """
    V = torch.stack([torch.ones_like(tr), tr], -1) * w[..., None].sqrt()     # (n, T, 2)
    half = 0.5 * tr.square() * w.sqrt()                                       # (n, T)
    pw = pos * w[..., None].sqrt()
    gram = V.transpose(-1, -2) @ V + 1e-12 * torch.eye(2, dtype=tr.dtype)

    def residual(b: torch.Tensor) -> torch.Tensor:  # (n, T, m) minus its projection on V
        return b - V @ torch.linalg.solve(gram, V.transpose(-1, -2) @ b)

    if gravity is None:
        q = residual(half[..., None])                                         # (n, T, 1)
        r = residual(pw)                                                      # (n, T, 3)
        gravity = (q * r).sum((0, 1)) / q.square().sum()
    coef = torch.linalg.solve(gram, V.transpose(-1, -2) @ (pw - half[..., None] * gravity))
    return gravity, coef[:, 0], coef[:, 1]


def _ballistic_sse(tr, pos, w, g, p0, v0) -> torch.Tensor:
    pred = p0[:, None] + v0[:, None] * tr[..., None] + 0.5 * g * tr[..., None].square()
    return ((pred - pos).square().sum(-1) * w).sum()


def _heldout_rmse(tr, pos, w, g: torch.Tensor, visible: float) -> float:
    """Prediction error of gravity ``g`` on held-out throws: release state fitted to the first
    ``visible`` fraction of each flight, RMSE over the rest (the catching use, seed §5.1)."""
    n_vis = (w.sum(-1, keepdim=True) * visible).ceil()
    seen = w * (torch.cumsum(w, -1) <= n_vis)
    _, p0, v0 = ballistic_lstsq(tr, pos, seen, g)
    rest = w - seen
    return float((_ballistic_sse(tr, pos, rest, g, p0, v0) / rest.sum()).sqrt())


def compare_world(path: str | None = None, methods: Sequence[str] = ("lstsq", "adam", "lbfgs"),
                  seeds: Sequence[int] = (0, 1, 2), train_fraction: float = 0.5,
                  visible: float = 0.4, n_iter_adam: int = 2000, lr_adam: float = 0.05,
                  n_iter_lbfgs: int = 50, dtype: torch.dtype = torch.float64) -> Comparison:
    """Ballistic world model on recorded throws: exact least squares vs Adam vs L-BFGS.

    For every seed the throws (``path`` for :func:`~torchmi.load_throws`, default the shipped
    JuggleBot recordings) are split into train and held-out halves. The model has one gravity
    vector and per-throw release states; the gradient fits start from ``g = (0, 0, -9.81)``,
    ``p0`` the first sample and ``v0`` the first finite difference of each throw.

    The curve is the train position RMSE. Metrics: ``train_rmse``, ``heldout_rmse`` (release
    state from the first ``visible`` fraction of each held-out flight, error on the rest, with
    the fitted gravity), ``gravity`` magnitude, ``seconds``, ``iterations``, ``to99_*``.
    """
    throws = jugglebot_throws() if path is None else load_throws(path)
    runs: list[MethodRun] = []
    for seed in seeds:
        gen = torch.Generator().manual_seed(int(seed))
        train, test = throws.split(train_fraction, generator=gen)
        tr, pos, w = _throw_arrays(train, dtype)
        trs, poss, ws = _throw_arrays(test, dtype)
        n_obs = w.sum()
        g0 = torch.tensor([0.0, 0.0, -9.81], dtype=dtype)
        p00 = pos[:, 0]
        v00 = (pos[:, 1] - pos[:, 0]) / (tr[:, 1] - tr[:, 0])[:, None]
        start_rmse = float((_ballistic_sse(tr, pos, w, g0, p00, v00) / n_obs).sqrt())
        for method in methods:
            hist = FitHistory(method=method)
            hist.record(rmse=start_rmse, loss=start_rmse ** 2, seconds=0.0)
            tic = time.perf_counter()
            if method == "lstsq":
                with torch.no_grad():
                    g, p0, v0 = ballistic_lstsq(tr, pos, w)
                rmse = float((_ballistic_sse(tr, pos, w, g, p0, v0) / n_obs).sqrt())
                hist.record(rmse=rmse, loss=rmse ** 2, seconds=time.perf_counter() - tic)
            elif method in ("adam", "lbfgs"):
                g, p0, v0 = _fit_ballistic_gradient(method, tr, pos, w, (g0, p00, v00), hist, tic,
                                                    n_iter_adam if method == "adam"
                                                    else n_iter_lbfgs, lr_adam)
            else:
                raise ValueError(f"methods: expected 'lstsq', 'adam' or 'lbfgs', got {method!r}")
            metrics = {"train_rmse": hist.rmse[-1],
                       "heldout_rmse": _heldout_rmse(trs, poss, ws, g, visible),
                       "gravity": float(g.norm()), "seconds": hist.seconds[-1],
                       "iterations": float(hist.n_iter - 1)}
            runs.append(MethodRun(method, int(seed), hist, metrics))
    comp = Comparison("world", runs, "rmse", False,
                      f"ballistic model, {len(throws)} recorded throws, "
                      f"{train_fraction:.0%} for training")
    _add_reach(comp, "rmse")
    return comp


def _fit_ballistic_gradient(method: str, tr, pos, w, start, hist: FitHistory, tic: float,
                            n_iter: int, lr: float) -> tuple[torch.Tensor, ...]:
    """Adam (step ``lr`` m, m/s, m/s^2) or L-BFGS (strong Wolfe) on the mean squared error."""
    params = [v.clone().requires_grad_(True) for v in start]
    n_obs = w.sum()
    if method == "adam":
        opt: torch.optim.Optimizer = torch.optim.Adam(params, lr=lr)
    else:
        opt = torch.optim.LBFGS(params, lr=1.0, max_iter=1, history_size=20,
                                line_search_fn="strong_wolfe")

    def closure() -> torch.Tensor:
        opt.zero_grad()
        loss = _ballistic_sse(tr, pos, w, *params) / n_obs
        loss.backward()
        return loss

    with torch.enable_grad():
        for _ in range(n_iter):
            opt.step(closure)
            with torch.no_grad():
                loss = float(_ballistic_sse(tr, pos, w, *params) / n_obs)
            hist.record(rmse=math.sqrt(loss), loss=loss, seconds=time.perf_counter() - tic)
    return tuple(p.detach() for p in params)


# ---------------------------------------------------------------------------- configs
_DTYPES = {"float32": torch.float32, "float64": torch.float64}


def run_comparison(config: Mapping) -> Comparison:
    """Run the comparison a ``configs/compare/compare_*.yaml`` describes.

    ``config`` keys: ``task`` (``"moe"``, ``"dmp"`` or ``"world"``), ``dtype`` (``"float64"``
    default) and the keyword arguments of :func:`compare_moe` / :func:`compare_dmp` /
    :func:`compare_world` (``seeds``, ``data``, methods ...); ``data`` of the MoE comparison is
    a mapping with ``name``, ``n_train``, ``n_test``, ``noise``.
    """
    cfg = dict(config)
    task = cfg.pop("task", None)
    from .compare_policy import compare_policy  # imports the tasks; the others do not need them

    runners: dict[str, Callable[..., Comparison]] = {"moe": compare_moe, "dmp": compare_dmp,
                                                     "world": compare_world,
                                                     "policy": compare_policy}
    if task not in runners:
        raise ValueError(f"task: expected one of {TASKS}, got {task!r}")
    dtype = cfg.pop("dtype", "float64")
    if dtype not in _DTYPES:
        raise ValueError(f"dtype: expected one of {tuple(_DTYPES)}, got {dtype!r}")
    cfg["dtype"] = _DTYPES[dtype]
    if task == "moe" and isinstance(cfg.get("data"), Mapping):
        data = dict(cfg.pop("data"))
        cfg["data"] = data.pop("name", "sine")
        cfg.update(data)
    try:
        return runners[task](**cfg)
    except TypeError as exc:
        raise ValueError(f"config for task {task!r}: {exc}") from None


__all__ = ["Comparison", "MethodRun", "ballistic_lstsq", "compare_dmp", "compare_moe",
           "compare_world", "moe_data", "random_demo", "run_comparison"]
