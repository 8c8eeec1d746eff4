"""The seed's figures, regenerated from torchmi's own models, as PNG files.

Every target is a function ``fig_NAME(path, ...) -> Path`` that builds its models, draws one
figure and writes it to ``path`` (``torchmi plot NAME`` calls it; :data:`TARGETS` lists them).
:func:`plot_comparison` draws a :class:`~torchmi.training.compare.Comparison`.

Matplotlib is imported lazily, only here: importing ``torchmi`` never loads it. Without a display
(no ``DISPLAY``/``WAYLAND_DISPLAY`` on Linux, and no ``MPLBACKEND`` chosen) the Agg backend is
used, so every target works on a headless machine.
"""

from __future__ import annotations

import csv
import math
import os
import statistics
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from .training.compare import Comparison

DPI = 110


def pyplot() -> Any:
    """``matplotlib.pyplot``, on the Agg backend when there is no display."""
    import matplotlib

    headless = sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    if headless and "MPLBACKEND" not in os.environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    pyplot().close(fig)
    return path


# ---------------------------------------------------------------------------- comparisons
def plot_comparison(comp: Comparison, path: str | Path) -> Path:
    """The comparison's curve (log-likelihood or error) against iteration and wall time.

    Left: the mean over seeds per iteration (per trial where the histories count ``trials``)
    with the min-max band; right: every seed's run against cumulative wall-clock seconds. Errors
    are drawn on a log scale.
    """
    plt = pyplot()
    fig, (ax_it, ax_t) = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    lows = []
    for i, method in enumerate(comp.methods):
        color = colors[i % len(colors)]
        runs = [r for r in comp.runs if r.method == method]
        curves = [getattr(r.history, comp.curve) for r in runs]
        n = min(len(c) for c in curves)
        stack = torch.tensor([c[:n] for c in curves], dtype=torch.float64)
        trials = runs[0].history.trials
        it = torch.tensor(trials[:n]) if trials else torch.arange(n)
        marker = "o" if n <= 3 else None
        ax_it.plot(it, stack.mean(0), color=color, marker=marker, label=method)
        if len(runs) > 1:
            ax_it.fill_between(it, stack.amin(0), stack.amax(0), color=color, alpha=0.2)
        for k, r in enumerate(runs):
            ax_t.plot(r.history.seconds, getattr(r.history, comp.curve), color=color,
                      marker=marker, lw=1, alpha=0.8, label=method if k == 0 else None)
        lows.append(float(stack[:, min(1, n - 1)].min()))
    label = {"loglik": "mean log-likelihood (objective)", "rmse": "RMSE",
             "success": "held-out success"}.get(comp.curve, comp.curve)
    first = "trials" if comp.runs[0].history.trials else "iteration"
    for ax, xlabel in ((ax_it, first), (ax_t, comp.time_label)):
        ax.set_xlabel(xlabel)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        if first == "iteration":  # fits: iterations and seconds span decades
            ax.set_xscale("symlog", linthresh=1.0 if ax is ax_it else 1e-3)
        if comp.higher_is_better:
            top = max(max(getattr(r.history, comp.curve)) for r in comp.runs)
            bottom = min(lows)
            ax.set_ylim(bottom - 0.05 * (top - bottom), top + 0.05 * (top - bottom))
        else:
            ax.set_yscale("log")
    ax_it.legend(fontsize="small")
    fig.suptitle(f"{comp.task}: {comp.title}  (seeds: {len({r.seed for r in comp.runs})})")
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig. 5.6
def fig_moe_em(path: str | Path, n_iter: int = 40, snapshots: tuple[int, ...] = (0, 1, 3, 10),
               seed: int = 0) -> Path:
    """Fig. 5.6: three linear experts adapting to the seed's sine over EM iterations.

    Panels a-d: the data, each expert's line ``A_j [1, x]`` (solid where its gate is largest)
    after the iterations in ``snapshots`` (0: the "sections" initialisation), e: the final
    conditional mean with a 2-sigma band, f: the gate ``g_j(x)``, g-h: log-likelihood and RMSE
    (against ``sin x``) per iteration for three initialisations. Noise variance fixed at 0.34 as
    in the seed.
    """
    from .moe import MixtureOfExperts
    from .moe.datasets import sine_data

    plt = pyplot()
    gen = torch.Generator().manual_seed(seed)
    x, t, clean = sine_data(300, 0.1, generator=gen, dtype=torch.float64)
    grid = torch.linspace(0, 2 * math.pi, 300, dtype=torch.float64)[:, None]
    fig, axes = plt.subplots(2, 4, figsize=(16, 7))
    model = MixtureOfExperts(1, 1, 3, fixed_variance=0.34).double()
    model.initialize(x, t, "sections")
    panels = iter(axes[0])
    for it in range(max(snapshots) + 1):
        if it in snapshots:
            ax = next(panels)
            _draw_experts(ax, model, x, t, grid)
            ax.set_title(f"{'abcd'[snapshots.index(it)]}) after {it} EM iteration(s)"
                         if it else "a) initialisation (sections)")
        model.fit_em(x, t, n_iter=1, init=None, tol=0.0)
    model.fit_em(x, t, n_iter=n_iter, init=None, tol=0.0)
    with torch.no_grad():
        mean, var = model.predict(grid, return_var=True)
        gate = model.gate(grid)
    ax = axes[1, 0]
    ax.scatter(x[:, 0], t[:, 0], s=4, color="0.6")
    ax.plot(grid[:, 0], mean[:, 0], color="C3", label="E[t|x]")
    sd = var[:, 0].sqrt()
    ax.fill_between(grid[:, 0], mean[:, 0] - 2 * sd, mean[:, 0] + 2 * sd, color="C3", alpha=0.2)
    ax.set_title("e) conditional mixture")
    ax.legend(loc="lower left")
    ax = axes[1, 1]
    for j in range(3):
        ax.plot(grid[:, 0], gate[:, j], label=f"expert {j + 1}")
    ax.set_title("f) gate g_j(x)")
    ax.legend()
    for init in ("sections", "kmeans", "random"):
        m = MixtureOfExperts(1, 1, 3, fixed_variance=0.34).double()
        hist = m.fit_em(x, t, n_iter=n_iter, init=init, tol=0.0,
                        generator=torch.Generator().manual_seed(seed), t_true=clean)
        axes[1, 2].plot(range(1, hist.n_iter + 1), hist.cond_loglik, label=init)
        axes[1, 3].plot(range(1, hist.n_iter + 1), hist.rmse, label=init)
    axes[1, 2].set_title("g) log-likelihood log p(t|x) per point")
    axes[1, 3].set_title("h) RMSE to sin(x)")
    for ax in (*axes[0], axes[1, 0]):
        ax.set_xlabel("x")
        ax.set_ylabel("t")
    axes[1, 1].set_xlabel("x")
    axes[1, 1].set_ylabel("gate g_j(x)")
    axes[1, 2].set_ylabel("mean log p(t|x)")
    axes[1, 3].set_ylabel("RMSE against sin(x)")
    axes[1, 3].set_yscale("log")
    for ax in axes[1, 2:]:
        ax.set_xlabel("EM iteration")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 5.6: mixture of 3 linear experts fitted to sin(x) by EM")
    fig.tight_layout()
    return _save(fig, path)


def _draw_experts(ax: Any, model: Any, x: torch.Tensor, t: torch.Tensor,
                  grid: torch.Tensor) -> None:
    with torch.no_grad():
        lines = model.features(grid) @ model.expert_weight[:, 0, :].T       # (G, K)
        winner = model.gate(grid).argmax(-1)
    ax.scatter(x[:, 0], t[:, 0], s=4, color="0.6")
    for j in range(lines.shape[1]):
        color = f"C{j}"
        ax.plot(grid[:, 0], lines[:, j], color=color, lw=0.8, ls="--")
        own = torch.where(winner == j, lines[:, j], torch.full_like(lines[:, j], math.nan))
        ax.plot(grid[:, 0], own, color=color, lw=2.5)
    ax.set_ylim(-2, 2)


# ---------------------------------------------------------------------------- Fig. 5.7, 5.10-5.13
def fig_dmp_imitation(path: str | Path, T: int = 400) -> Path:
    """Figs. 5.7 and 5.10-5.13: a DMP imitating a demonstration and the effect of its parameters.

    a) the demonstrated 2-D path and its reproduction (50 basis functions, least squares);
    b) the same per dimension over time, with the rollout continued to 1.5 tau; c) the basis
    functions (Fig. 5.11); d-f) rollouts to a moved goal after imitating with different
    ``alpha_z`` (Fig. 5.10), numbers of basis functions (Fig. 5.12) and ``beta_z`` (Fig. 5.13).
    """
    from .dmp import DMP
    from .dmp.examples import nonrest_demo

    plt = pyplot()
    t, y = nonrest_demo(T, dtype=torch.float64)
    dt = float(t[1] - t[0])
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    base = DMP(2, 50).double().imitate(y, dt)
    with torch.no_grad():
        rep = base.rollout(n_steps=int(1.5 * (T - 1)) + 1)
    ax = axes[0, 0]
    ax.plot(y[:, 0], y[:, 1], color="C2", lw=4, alpha=0.5, label="demonstration")
    ax.plot(rep.y[:T, 0], rep.y[:T, 1], color="C1", label="DMP reproduction")
    ax.set_title("a) imitation of a demonstration (Fig. 5.7)")
    ax.legend()
    ax = axes[0, 1]
    for d in range(2):
        ax.plot(t, y[:, d], color="C2", lw=4, alpha=0.5, label="demonstration" if d == 0 else None)
        ax.plot(rep.t, rep.y[:, d], color="C1", label="DMP (to 1.5 tau)" if d == 0 else None)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("y_d (y1 and y2)")
    ax.set_title("b) per dimension over time")
    ax.legend()
    ax = axes[0, 2]
    few = DMP(1, 10).double().imitate(y[:, :1], dt)
    with torch.no_grad():
        psi = few.basis(few.phase.value(t / t[-1]))
    ax.plot(t, psi)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("psi_i (normalised)")
    ax.set_title("c) normalised basis functions (10 of them, Fig. 5.11)")
    new_goal = y[-1] + torch.tensor([0.6, -0.6], dtype=y.dtype)
    sweeps = (("alpha_z", "d) alpha_z (Fig. 5.10)", (8.8, 12.0, 25.0, 60.0), {}),
              ("n_basis", "e) number of basis functions (Fig. 5.12)", (4, 8, 15, 50), {}),
              ("beta_z", "f) beta_z at alpha_z = 25 (Fig. 5.13)", (1.0, 6.25, 15.0, 40.0), {}))
    for ax, (name, title, values, extra) in zip(axes[1], sweeps, strict=True):
        ax.plot(y[:, 0], y[:, 1], color="C2", lw=4, alpha=0.5, label="demonstration")
        for v, color in zip(values, ("C0", "C1", "C3", "C4"), strict=True):  # C2: the demo
            kwargs = {"n_basis": 30, **extra, name: v}
            d = DMP(2, **kwargs).double().imitate(y, dt)
            with torch.no_grad():
                r = d.rollout(goal=new_goal, n_steps=int(1.5 * (T - 1)) + 1)
            ax.plot(r.y[:, 0], r.y[:, 1], color=color, label=f"{name} = {v:g}")
        ax.plot(*new_goal.tolist(), "k*", ms=12)
        ax.set_title(title + ", new goal *")
        ax.legend(fontsize=8)
    for ax in (axes[0, 0], *axes[1]):
        ax.set_xlabel("y1")
        ax.set_ylabel("y2")
        ax.set_aspect("equal", adjustable="datalim")
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig. 5.8-5.9
def fig_dmp_scaling(path: str | Path) -> Path:
    """Figs. 5.8-5.9: shape-preserving feature scaling versus the plain DMP for moved goals.

    A sine-like demonstration from (0, 0) to (1, 0.2) is imitated by ``DMP(feature_scaling=
    False)`` and ``DMP(feature_scaling=True)``; both are rolled out to a near goal (left) and to
    far goals (right). The plain DMP stretches the forcing per dimension, so the shape distorts
    (and is amplified without bound as ``g - y0`` grows in a dimension where the demo barely
    moved); feature scaling rotates and scales the whole demonstration.
    """
    from .dmp import DMP
    from .dmp.examples import reaching_demos

    plt = pyplot()
    t, demos = reaching_demos(start=(0.0, 0.0), goal=(1.0, 0.2), T=300, wave_amplitude=0.2,
                              n_waves=2, dtype=torch.float64)
    demo = demos[0]
    dt = float(t[1] - t[0])
    plain = DMP(2, 40).double().imitate(demo, dt)
    scaled = DMP(2, 40, feature_scaling=True).double().imitate(demo, dt)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    cases = ((axes[0], "Fig. 5.8: near goal", [(1.2, 0.6)]),
             (axes[1], "Fig. 5.9: far goals", [(3.0, 2.5), (-1.5, 3.0)]))
    for ax, title, goals in cases:
        ax.plot(demo[:, 0], demo[:, 1], color="C2", lw=4, alpha=0.5, label="demonstration")
        for k, g in enumerate(goals):
            goal = torch.tensor(g, dtype=torch.float64)
            with torch.no_grad():
                a = plain.rollout(goal=goal).y
                b = scaled.rollout(goal=goal).y
            ax.plot(a[:, 0], a[:, 1], color="C1", label="DMP" if k == 0 else None)
            ax.plot(b[:, 0], b[:, 1], color="C0", label="DMP + feature scaling" if k == 0
                    else None)
            ax.plot(*g, "k*", ms=12)
        ax.set_title(title)
        ax.set_xlabel("y1")
        ax.set_ylabel("y2")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend()
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig. 5.2-5.4
def fig_ball_regression(path: str | Path, throw: int = 0, ks: tuple[int, ...] = (5, 15, 40),
                        seed: int = 0) -> Path:
    """Figs. 5.2-5.4: per-axis ball regression on a recorded throw, and error vs visible points.

    Top: x(t), y(t), z(t) of one JuggleBot throw with the ballistic regression (x, y linear,
    z quadratic) fitted to its first ``k`` samples, for each ``k`` in ``ks``. Bottom: the error
    of the predicted last point and the flight RMSE against the number of visible points, for
    the seed's settings A (capture noise), B (extra noise 0.02 m) and C (one learned model
    predicting other throws), from :func:`torchmi.world.regression_curves`.
    """
    from .world import BallRegression, jugglebot_throws
    from .world.experiments import regression_curves

    plt = pyplot()
    throws = jugglebot_throws(dtype=torch.float64)
    one = throws[throw:throw + 1]
    n_obs = int(one.lengths[0])
    tt, pp = one.times[0, :n_obs], one.pos[0, :n_obs]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for d, name in enumerate("xyz"):
        ax = axes[0, d]
        ax.plot(tt, pp[:, d], "k.", ms=3, label="recorded")
        for k in ks:
            reg = BallRegression().double().fit(tt[:k], pp[:k])
            with torch.no_grad():
                ax.plot(tt, reg.predict(tt)[:, d], label=f"fit on first {k}")
            ax.axvline(float(tt[k - 1]), color="0.8", lw=0.8)
        ax.set_title(f"{name}(t), throw {throw}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{name} (m)")
        ax.legend(fontsize=8)
    curves = regression_curves(throws, generator=torch.Generator().manual_seed(seed))
    k = curves["k"]
    labels = ("A: capture noise (Fig. 5.2)", "B: + noise 0.02 (Fig. 5.3)",
              "C: learned model, other throws (Fig. 5.4)")
    for s, label in enumerate(labels):
        axes[1, 0].plot(k, curves["last_error"][s], marker="o", label=label)
        axes[1, 1].plot(k, curves["rmse"][s], marker="o", label=label)
    for d, name in enumerate("xyz"):
        axes[1, 2].plot(k, curves["last_error_axis"][0, :, d], marker="o", label=f"A, {name}")
    for ax, title in zip(axes[1], ("error of the predicted last point (m)", "flight RMSE (m)",
                                   "last-point error per axis (m)"), strict=True):
        ax.set_xlabel("visible points")
        ax.set_ylabel(title)
        ax.set_title(title)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig. 5.5
def fig_imagination(path: str | Path, n: int = 30, kind: str = "graybox", n_iter: int = 15,
                    seed: int = 0) -> Path:
    """Fig. 5.5: imagined throws from the dynamics and throw distribution captured on real ones.

    A :class:`~torchmi.WorldModel` (``kind``, ``n_iter`` L-BFGS iterations) is fitted to the
    JuggleBot throws, :class:`~torchmi.Imagination` captures their release states, and ``n``
    imagined flights are drawn; side (x-z) and top (x-y) views, recorded vs imagined.
    """
    from .world import Imagination, WorldModel, jugglebot_throws

    plt = pyplot()
    real = jugglebot_throws(dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    wm = WorldModel(kind=kind).double().fit(real, n_iter=n_iter, generator=gen)
    mind = Imagination(wm, real)
    imagined = mind.throw(n, generator=gen)
    # draw imagined flights down to the lowest recorded height, where the recordings end
    floor = float(real.pos[real.mask][:, 2].min())
    imagined.mask &= imagined.pos[..., 2] >= floor
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    for ax, (a, b), title in ((axes[0], (0, 2), "side view"), (axes[1], (0, 1), "top view")):
        for balls, color, label in ((real, "0.6", "recorded"), (imagined, "C0", "imagined")):
            pos = balls.pos.masked_fill(~balls.mask[..., None], math.nan)
            for i in range(len(balls)):
                ax.plot(pos[i, :, a], pos[i, :, b], color=color, lw=0.8,
                        label=label if i == 0 else None)
        ax.set_xlabel("xyz"[a] + " (m)")
        ax.set_ylabel("xyz"[b] + " (m)")
        ax.set_title(f"{title}: {len(real)} recorded, {n} imagined ({kind} world model)")
        ax.legend()
        ax.set_aspect("equal", adjustable="datalim")
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig. 5.14-5.15
def fig_arm_obstacle(path: str | Path, n_goals: int = 7) -> Path:
    """Figs. 5.14-5.15: the arm, an obstacle and the movements it imagines before moving.

    Left (Fig. 5.14): the catching MoMP (:func:`torchmi.catching_momp`) plans every primitive
    from the rest position to one catch point; each candidate is drawn green if the whole arm
    stays clear of the obstacle (:func:`torchmi.collides`) and red otherwise, with its path
    length, and the arm at its rest and final poses (``arm.joint_positions``). Right (Fig.
    5.15): two primitives imagined towards ``n_goals`` catch points on an arc.
    """
    from .robot import collides, path_length
    from .tasks import catching_momp, default_arm, obstacle_scene
    from .tasks.scene import REST, primitive_names

    plt = pyplot()
    arm, momp, obstacles = default_arm(), catching_momp(), obstacle_scene()
    ref = momp.stimuli
    rest = torch.tensor(REST, dtype=ref.dtype)
    goal = torch.tensor([0.2, 1.1], dtype=ref.dtype)   # the linear path is blocked here
    one = torch.ones((), dtype=ref.dtype)
    with torch.no_grad():
        # 1.5 tau on the unit-duration clock: the primitives settle on their goals
        plan = momp.plan(goal, rest, goal, one, n_steps=151, dt=0.01)
        cand = plan.primitives.y                                       # (K, T, 2)
        q = arm.follow(cand, elbow="down")
        hit = collides(arm, q, obstacles)
        length = path_length(cand)
    names = primitive_names(momp)
    fig, axes = plt.subplots(1, 2, figsize=(14, 6.5))
    for ax in axes:
        _draw_scene(ax, arm, obstacles, rest)
    ax = axes[0]
    # the primitives demonstrated for the stimulus nearest to the catch point
    nearest = (ref - goal).norm(dim=-1).argmin()
    order = [k for k in range(len(names)) if bool((ref[k] == ref[nearest]).all())]
    for i, k in enumerate(order):  # one colour per primitive (C0: the arm); dashed: collides
        ax.plot(cand[k, :, 0], cand[k, :, 1], color=f"C{i + 1}", lw=2,
                ls="--" if bool(hit[k]) else "-",
                label=f"{names[k].split('@')[0]}: length {float(length[k]):.2f}"
                      f"{', collides' if bool(hit[k]) else ''}")
    free = [k for k in order if not bool(hit[k])]
    if free:
        best = min(free, key=lambda k: float(length[k]))
        _draw_arm(ax, arm, q[best, -1], "C0", "arm at the catch (shortest free)")
    ax.plot(*goal.tolist(), "k*", ms=14, label="catch point")
    ax.set_title("Fig. 5.14: candidate primitives imagined for one catch point")
    ax.legend(fontsize=8, loc="lower left")
    ax = axes[1]
    angles = torch.linspace(math.radians(30), math.radians(150), n_goals, dtype=ref.dtype)
    goals = 1.3 * torch.stack([angles.cos(), angles.sin()], -1)        # (G, 2)
    with torch.no_grad():
        each = momp.rollouts(rest.expand(n_goals, 2), goals, one.expand(n_goals),
                             n_steps=151, dt=0.01).y                     # (G, K, T, 2)
    for k, color in ((order[0], "C1"), (order[-1], "C0")):
        for g in range(n_goals):
            ax.plot(each[g, k, :, 0], each[g, k, :, 1], color=color, lw=1.2,
                    label=names[k].split("@")[0] if g == 0 else None)
    ax.plot(goals[:, 0], goals[:, 1], "k*", ms=10, label="goal points")
    ax.set_title(f"Fig. 5.15: {n_goals} imagined trajectories for 2 primitives")
    ax.legend(fontsize=8, loc="lower left")
    return _save(fig, path)


def _draw_arm(ax: Any, arm: Any, q: torch.Tensor, color: str, label: str) -> None:
    joints = arm.joint_positions(q)                                      # (n_links + 1, 2)
    ax.plot(joints[:, 0], joints[:, 1], "-o", color=color, lw=4, ms=6, label=label)


def _draw_scene(ax: Any, arm: Any, obstacles: list, rest: torch.Tensor) -> None:
    plt = pyplot()
    reach = float(sum(arm.link_lengths))
    ax.add_patch(plt.Circle((0, 0), reach, fill=False, ls=":", color="0.6"))
    for ob in obstacles:
        for c, r in zip(ob.center.reshape(-1, 2).tolist(), ob.radius.reshape(-1).tolist(),
                        strict=True):
            ax.add_patch(plt.Circle(c, r, color="0.3", alpha=0.8))
    with torch.no_grad():
        _draw_arm(ax, arm, arm.ik(rest, elbow="down"), "0.5", "arm at rest")
    ax.set_aspect("equal")
    ax.set_xlim(-reach - 0.1, reach + 0.1)
    ax.set_ylim(-0.6, reach + 0.1)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.grid(alpha=0.3)


# ---------------------------------------------------------------------------- ratio curves
RATIO_COLUMNS = ("imagery_share", "physical_budget", "seed", "success")


def read_ratio_csv(path: str | Path) -> dict[float, dict[float, list[float]]]:
    """``imagery_share -> physical_budget -> [success per seed]`` from a ratio-experiment CSV
    with the columns :data:`RATIO_COLUMNS` (extra columns are ignored)."""
    out: dict[float, dict[float, list[float]]] = {}
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in RATIO_COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise ValueError(f"csv: {path} lacks the column(s) {missing}; expected "
                             f"{RATIO_COLUMNS}, got {reader.fieldnames}")
        for row in reader:
            share, budget = float(row["imagery_share"]), float(row["physical_budget"])
            out.setdefault(share, {}).setdefault(budget, []).append(float(row["success"]))
    if not out:
        raise ValueError(f"csv: {path} has no rows")
    return out


def fig_ratio(path: str | Path, csv_path: str | Path) -> Path:
    """The mental-training ratio curves: catch success on held-out physical throws against the
    physical budget, one line per imagery share, mean ± standard deviation over seeds (from
    ``torchmi experiment ratio``'s CSV)."""
    plt = pyplot()
    data = read_ratio_csv(csv_path)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for share in sorted(data):
        budgets = sorted(data[share])
        mean = [statistics.fmean(data[share][b]) for b in budgets]
        sd = [statistics.pstdev(data[share][b]) for b in budgets]
        line, = ax.plot(budgets, mean, marker="o", label=f"imagery share {share:g}")
        ax.fill_between(budgets, [m - s for m, s in zip(mean, sd, strict=True)],
                        [m + s for m, s in zip(mean, sd, strict=True)],
                        color=line.get_color(), alpha=0.2)
    ax.set_xlabel("physical throws (budget)")
    ax.set_ylabel("catch success on held-out physical throws")
    n_seeds = max(len(v) for d in data.values() for v in d.values())
    ax.set_title(f"mental-training ratio curves (mean ± sd over {n_seeds} seeds)")
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


#: ``torchmi plot NAME`` targets: name -> (function, help). ``ratio`` also needs ``csv_path``.
TARGETS: dict[str, tuple[Callable[..., Path], str]] = {
    "moe_em": (fig_moe_em, "Fig. 5.6: experts adapting over EM iterations, loglik and RMSE"),
    "dmp_imitation": (fig_dmp_imitation, "Fig. 5.7, 5.10-5.13: imitation; alpha_z, basis, beta"),
    "dmp_scaling": (fig_dmp_scaling, "Fig. 5.8-5.9: feature scaling to near and far goals"),
    "ball_regression": (fig_ball_regression, "Fig. 5.2-5.4: ball regression, error vs points"),
    "imagination": (fig_imagination, "Fig. 5.5: imagined throws from captured dynamics"),
    "arm_obstacle": (fig_arm_obstacle, "Fig. 5.14-5.15: arm, obstacle, imagined candidates"),
    "ratio": (fig_ratio, "mental-training ratio curves from `torchmi experiment ratio` CSV"),
}

__all__ = ["TARGETS", "fig_arm_obstacle", "fig_ball_regression", "fig_dmp_imitation",
           "fig_dmp_scaling", "fig_imagination", "fig_moe_em", "fig_ratio", "plot_comparison",
           "pyplot", "read_ratio_csv"]
