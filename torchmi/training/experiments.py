"""The experiment that answers the thesis' question: what does imagery buy in physical trials?

``ratio_experiment`` sweeps the share of imagined trials (0 = physical practice only) and records
catch success on held-out physical throws after every cycle, so one run per (share, seed) gives
the whole curve of success against the number of physical throws. ``misspecified_experiment``
shows the failure mode the seed names as future work: a wrong world model (no drag, gravity 10%
off) makes heavy imagery hurt, and the validation step notices; with a body, a wrong body model
(masses 50 % off, no latency) too.

Every experiment runs in a *setting* (:func:`catching_setting`): the physical world
(``"torch"``: :class:`BallPhysics`; ``"mujoco"``: :class:`torchmi.MujocoWorld`) and whether the
arm has a body (``body=True``: :class:`torchmi.ArmDynamics` executes the joint reference;
``False``: the seed's pure kinematics; MuJoCo always has a body).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from ..robot import ArmDynamics
from ..tasks import CatchingTask, catching_momp, default_arm, obstacle_scene
from ..world import BallPhysics, BallRegression, WorldModel
from .mental import MentalTraining


def catching_setting(world: str = "torch", body: bool = True, physics: dict | None = None,
                     obstacles: bool = False, task_class: type = CatchingTask,
                     **task_kwargs) -> CatchingTask:
    """The catching task in a physical world: ``world`` ``"torch"`` (:class:`BallPhysics` with
    ``physics`` kwargs) or ``"mujoco"`` (:class:`torchmi.MujocoWorld`, ball and arm in
    MuJoCo); ``body``: execute through :class:`torchmi.ArmDynamics` (its defaults) rather than
    pure kinematics (MuJoCo's arm is always a body). ``task_kwargs`` go to ``task_class``
    (a :class:`CatchingTask` subclass)."""
    arm = default_arm()
    scene = obstacle_scene() if obstacles else ()
    if world == "mujoco":
        from ..engines import MujocoWorld

        return task_class(arm, MujocoWorld(arm, **(physics or {})), obstacles=scene,
                          **task_kwargs)
    if world != "torch":
        raise ValueError(f"world: expected 'torch' or 'mujoco', got {world!r}")
    return task_class(arm, BallPhysics(**(physics or {})), obstacles=scene,
                      body=ArmDynamics(arm) if body else None, **task_kwargs)


def wrong_body(arm, scale: float = 1.5) -> ArmDynamics:
    """A mis-specified, fixed body model: link masses (and inertias) ``scale`` times the true
    ones and no latency; it is not fitted (no learnable parameters)."""
    truth = ArmDynamics(arm)
    return ArmDynamics(arm, masses=(truth.masses * scale).tolist(),
                       inertias=(truth.inertias * scale).tolist(),
                       servo={"delay": 0.0})

RATIO_COLUMNS = ("imagery_share", "physical_budget", "seed", "success", "imagined_throws",
                 "diverged")


def chi_for_share(eta: int, share: float) -> int:
    """Imagined throws per cycle so that ``chi / (eta + chi) = share``."""
    if not 0.0 <= share < 1.0:
        raise ValueError(f"share: expected a fraction in [0, 1), got {share!r}")
    return int(round(eta * share / (1.0 - share)))


def ratio_experiment(shares: Sequence[float] = (0.0, 0.5, 0.75, 0.9, 0.95),
                     max_budget: int = 40, eta: int = 10, seeds: Sequence[int] = (0, 1, 2),
                     world_model: str = "graybox", obstacles: bool = False,
                     n_eval: int = 300, fit_iter: int = 30, imagined_reward_weight: float = 1.0,
                     imagined_noise: float | None = 0.0, world: str = "torch",
                     body: bool = True,
                     progress: Callable[[str], None] | None = None) -> list[dict]:
    """Catch success on held-out physical throws against physical throws, per imagery share.

    For every share ``s`` and seed, one :class:`MentalTraining` run of ``max_budget // eta``
    cycles with ``eta`` physical and ``chi = eta s / (1 - s)`` imagined throws per cycle; the
    held-out success after cycle ``c`` is the point at ``physical_budget = eta (c + 1)``. The
    world model is learned from the physical flights (``world_model`` kind), the body model
    from the executions; the physical world is the setting ``world``/``body``
    (:func:`catching_setting`, defaults: drag, capture noise, default dynamics).

    Returns:
        rows with the keys of :data:`RATIO_COLUMNS`.
    """
    rows = []
    for share in shares:
        for seed in seeds:
            mt = _mental_run(share, max_budget, eta,
                             lambda seed: WorldModel(kind=world_model, seed=seed),
                             obstacles, n_eval, fit_iter, imagined_reward_weight, seed,
                             imagined_noise=imagined_noise, world=world, body=body)
            hist = mt.run(seed=seed)
            for rec in hist.cycles:
                rows.append({"imagery_share": share, "physical_budget": rec.physical_throws,
                             "seed": seed, "success": rec.eval_success,
                             "imagined_throws": rec.imagined_throws, "diverged": rec.diverged})
            if progress is not None:
                progress(f"share {share:.2f} seed {seed}: success {hist.final_success:.3f} "
                         f"after {max_budget} physical throws")
    return rows


def _mental_run(share, max_budget, eta, make_world_model, obstacles, n_eval, fit_iter,
                imagined_reward_weight, seed, adapt_ratio=True,
                imagined_noise: float | None = 0.0, world: str = "torch", body: bool = True,
                body_model="learned") -> MentalTraining:
    task = catching_setting(world, body, obstacles=obstacles)
    wm = make_world_model(seed)
    if callable(body_model):
        body_model = body_model(task.arm)
    return MentalTraining(task, catching_momp(), world_model=wm, eta=eta,
                          chi=chi_for_share(eta, share), cycles=max(1, max_budget // eta),
                          imagined_reward_weight=imagined_reward_weight, n_eval=n_eval,
                          fit_iter=fit_iter, adapt_ratio=adapt_ratio,
                          imagined_noise=imagined_noise, body_model=body_model)


def summarise(rows: Sequence[dict]) -> list[dict]:
    """Mean and standard deviation of success over seeds, per (share, budget)."""
    groups: dict[tuple[float, int], list[float]] = {}
    for r in rows:
        groups.setdefault((float(r["imagery_share"]), int(r["physical_budget"])),
                          []).append(float(r["success"]))
    out = []
    for (share, budget), vals in sorted(groups.items()):
        mean = sum(vals) / len(vals)
        std = math.sqrt(sum((v - mean) ** 2 for v in vals) / max(len(vals) - 1, 1))
        out.append({"imagery_share": share, "physical_budget": budget, "mean": mean,
                    "std": std, "n": len(vals)})
    return out


def budget_to_match(summary: Sequence[dict], share: float, target: float) -> int | None:
    """Fewest physical throws at which ``share`` reaches mean success ``target`` (None: never)."""
    hits = [s["physical_budget"] for s in summary
            if s["imagery_share"] == share and s["mean"] >= target]
    return min(hits) if hits else None


def format_table(summary: Sequence[dict]) -> str:
    """Markdown table: one row per imagery share, one column per physical budget."""
    shares = sorted({s["imagery_share"] for s in summary})
    budgets = sorted({s["physical_budget"] for s in summary})
    cell = {(s["imagery_share"], s["physical_budget"]): s for s in summary}
    lines = ["| imagined share | " + " | ".join(f"{b} physical" for b in budgets) + " |",
             "|---|" + "---|" * len(budgets)]
    for sh in shares:
        vals = [cell.get((sh, b)) for b in budgets]
        lines.append(f"| {sh:.0%} | " + " | ".join(
            f"{v['mean']:.3f} ± {v['std']:.3f}" if v else "" for v in vals) + " |")
    return "\n".join(lines)


def write_csv(rows: Sequence[dict], path: str | Path, columns: Sequence[str] = RATIO_COLUMNS
              ) -> None:
    """Write experiment rows as CSV."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(columns))
        writer.writeheader()
        for r in rows:
            writer.writerow({k: r[k] for k in columns})


def misspecified_experiment(share: float = 0.9, max_budget: int = 40, eta: int = 10,
                            seeds: Sequence[int] = (0, 1, 2), n_eval: int = 300,
                            world: str = "torch", body: bool = True,
                            models: Sequence[str] | None = None,
                            adapt: Sequence[bool] = (False, True),
                            progress: Callable[[str], None] | None = None) -> list[dict]:
    """Heavy imagery in a wrong world or body model: learned vs mis-specified, validation on/off.

    Two mis-specified world models, fixed ballistic physics in which nothing can learn: no drag
    and gravity 10% too strong (``WorldModel(kind="ballistic", gravity=1.1 * 9.81, drag=0)``:
    the parabola then predicts imagined balls perfectly, so imagery teaches nothing about the
    real drag), and three times the real drag (``drag=0.06``: imagery teaches a wrong
    correction). With a body, also a mis-specified body model (:func:`wrong_body`: masses 50 %
    too heavy, no latency; the world model learned) and, for reference, the body without
    imagery of its lag (the learned world model, imagined arm = the true body).

    ``models`` selects some of ``"learned"``, ``"no-drag"``, ``"drag-x3"``, ``"wrong-body"``
    (default: all that apply); ``adapt``: the validation's ratio adaptation off and/or on (the
    validation detects a divergence either way; on, it also cuts the imagined share).

    Returns:
        one row per (model, adapt_ratio, seed): final held-out success, the cycles whose
        validation detected a divergence, and the imagined throws actually practised.
    """
    rows = []
    learned = lambda seed: WorldModel(kind="graybox", seed=seed)  # noqa: E731
    table = {"learned": ("learned graybox", learned, "learned"),
             "no-drag": ("wrong: g +10%, no drag",
                         lambda seed: WorldModel(kind="ballistic", gravity=1.1 * 9.81, drag=0.0),
                         "learned"),
             "drag-x3": ("wrong: drag x3",
                         lambda seed: WorldModel(kind="ballistic", gravity=9.81, drag=0.06),
                         "learned")}
    if body or world == "mujoco":
        table["wrong-body"] = ("wrong body: masses +50%, no delay", learned, wrong_body)
    unknown = set(models or ()) - set(table)
    if unknown:
        raise ValueError(f"models: unknown {sorted(unknown)}; expected some of {list(table)}")
    for key in (table if models is None else models):
        label, make, body_model = table[key]
        for adapt_ratio in adapt:
            for seed in seeds:
                mt = _mental_run(share, max_budget, eta, make, False, n_eval, 30, 1.0, seed,
                                 adapt_ratio=adapt_ratio, world=world, body=body,
                                 body_model=body_model)
                hist = mt.run(seed=seed)
                if progress is not None:
                    progress(f"{label}, adapt_ratio={adapt_ratio}, seed {seed}: success "
                             f"{hist.final_success:.3f}")
                rows.append({"model": label, "adapt_ratio": adapt_ratio, "seed": seed,
                             "success": hist.final_success,
                             "detected": [c.cycle for c in hist.cycles if c.diverged],
                             "imagined_throws": hist.cycles[-1].imagined_throws})
    return rows


def catching_table(n_eval: int = 1000, n_trials: int = 100, seeds: Sequence[int] = (0, 1, 2),
                   eval_seed: int = 2024, world: str = "torch", body: bool = True,
                   perception: str = "regression", n_flights: int = 40,
                   progress: Callable[[str], None] | None = None) -> list[dict]:
    """Catch success on ``n_eval`` held-out simulated throws (issue: MoMP and catching).

    For the open workspace and the obstacle scene, with imagined pre-selection off and on (and,
    in the obstacle scene, pre-selection with 8 goal variations 3 cm around the catch point): an
    untrained :func:`catching_momp`, and the same MoMP after ``n_trials`` physical PoWER trials
    (mean over ``seeds``), in the setting ``world``/``body`` (:func:`catching_setting`).
    Success: reward above the task's threshold 0.5, i.e. the hand within
    ``1.18 * reward_sigma`` = 5.9 cm of the ball at the crossing time. ``perception``:
    ``"regression"`` (the seed's per-flight quadratic) or ``"world_model"`` (a gray-box
    :class:`WorldModel` fitted on ``n_flights`` physical flights predicts the catch points).

    Returns:
        rows ``{"scene", "preselect", "goal_variations", "policy", "success", "std"}``.
    """
    base = catching_setting(world, body)
    held_out = base.world.throw(n_eval, generator=torch.Generator().manual_seed(eval_seed))
    if perception not in ("regression", "world_model"):
        raise ValueError(f"perception: expected 'regression' or 'world_model', got {perception!r}")
    predictor = "regression" if perception == "regression" else WorldModel(seed=0).fit(
        base.world.throw(n_flights, generator=torch.Generator().manual_seed(eval_seed + 1)))
    rows = []
    settings = [("open", False, 0), ("open", True, 0), ("obstacle", False, 0),
                ("obstacle", True, 0), ("obstacle", True, 8)]
    for scene, pre, variations in settings:
        task = CatchingTask(base.arm, base.world, preselect=pre, goal_variations=variations,
                            obstacles=obstacle_scene() if scene == "obstacle" else (),
                            body=base.body, predictor=predictor)
        untrained = task.run(catching_momp(), n_eval, balls=held_out)[1].success_rate()
        rows.append({"scene": scene, "preselect": pre, "goal_variations": variations,
                     "policy": "untrained", "success": untrained, "std": 0.0})
        trained = []
        for seed in seeds:
            momp = catching_momp()
            task.practice(momp, n_trials, generator=torch.Generator().manual_seed(seed))
            trained.append(task.run(momp, n_eval, balls=held_out)[1].success_rate())
        mean = sum(trained) / len(trained)
        if progress is not None:
            progress(f"{scene}, preselect={pre}, goal_variations={variations}: untrained "
                     f"{untrained:.3f}, trained {mean:.3f}")
        std = math.sqrt(sum((v - mean) ** 2 for v in trained) / max(len(trained) - 1, 1))
        rows.append({"scene": scene, "preselect": pre, "goal_variations": variations,
                     "policy": f"after {n_trials} physical trials", "success": mean,
                     "std": std})
    return rows


def _quantiles(x: torch.Tensor, levels=(0.1, 0.25, 0.5, 0.75, 0.9)) -> dict[str, float]:
    values = x.quantile(torch.tensor(levels, dtype=x.dtype)).tolist()
    return {f"q{round(100 * q)}": v for q, v in zip(levels, values, strict=True)}


def body_experiment(n: int = 1000, n_fit: int = 20, fit_iter: int = 20, eval_seed: int = 2024,
                    seed: int = 0) -> dict:
    """What the body changes, and how well the robot learns it (issue #13), in numbers.

    * ``lag``: the untrained :func:`catching_momp` on ``n`` default throws: distance (m) at the
      catch time between the hand executed by the default :class:`~torchmi.ArmDynamics` and the
      planned hand (quantiles, share >= 3 cm), and catch success kinematic vs with the body;
    * ``slow``: the same joint references three times slower: executed vs planned hand at the
      end of the movement (normalised time 1);
    * ``self_model``: :func:`~torchmi.nominal_body` fitted (``fit_iter`` L-BFGS iterations) to
      ``n_fit`` explored executions, then the executed hand on 200 held-out explored executions
      predicted before/after (median over every sample up to normalised time 1.2, and at the
      catch time), and its parameters against the truth (the identifiable inertia combinations
      ``D11, D12, D22`` of the mass matrix, friction, latency);
    * ``mujoco`` (when the extra is installed): torch dynamics vs MuJoCo on the ``n`` task
      references, hand distance over the whole movement (quantiles of the per-movement max).
    """
    from ..robot.dynamics import nominal_body
    from ..tasks.catching import _sample_at

    arm = default_arm()
    truth = ArmDynamics(arm)
    kin = CatchingTask(arm, BallPhysics())
    task = CatchingTask(arm, kin.world, body=truth)
    balls = kin.world.throw(n, generator=torch.Generator().manual_seed(eval_seed))
    momp = catching_momp()
    _, plan = kin.run(momp, n, balls=balls)
    _, done = task.run(momp, n, balls=balls)
    c = plan.catchable
    miss = (done.hand - plan.hand).norm(dim=-1)[c]
    out = {"lag": {"n_catchable": int(c.sum()),
                   "miss_quantiles_m": _quantiles(miss),
                   "share_miss_ge_3cm": float((miss >= 0.03).float().mean()),
                   "success_kinematic": plan.success_rate(),
                   "success_body": done.success_rate()}}
    dt = task.phase_step * plan.tau
    with torch.no_grad():
        q_slow, _ = truth.simulate(plan.q_ref, 3 * dt)
    end = int(round(1 / task.phase_step))
    slow = (arm.fk(q_slow[:, end]) - arm.fk(plan.q_ref[:, end])).norm(dim=-1)[c]
    out["slow"] = {"end_error_quantiles_m": _quantiles(slow)}
    g = torch.Generator().manual_seed(seed)
    _, seen = task.run(momp, n_fit, generator=g, explore=True)
    _, held = task.run(momp, 200, generator=g, explore=True)
    model = nominal_body(arm)
    T = int(round(1.2 / task.phase_step)) + 1

    def errors() -> tuple[float, float]:
        with torch.no_grad():
            q, _ = model.simulate(held.q_ref, task.phase_step * held.tau)
        whole = (arm.fk(q) - arm.fk(held.q)).norm(dim=-1)[:, :T].median()
        s = ((held.true_time - task.observe_time) / held.tau).clamp(0, task.plan_span)
        at = (_sample_at(arm.fk(q), s / task.phase_step) - held.hand).norm(dim=-1)
        return float(whole), float(at[held.catchable].median())

    before = errors()
    model.fit(seen.q_ref[:, :T], seen.q[:, :T], task.phase_step * seen.tau, n_iter=fit_iter)
    after = errors()

    def params(b: ArmDynamics) -> dict:
        d, _ = b._coefficients(torch.zeros((), dtype=torch.float64))
        d = d.detach()
        return {"D11": float(d[0, 0]), "D12": float(d[0, 1]), "D22": float(d[1, 1]),
                "viscous": b.viscous.detach().tolist(), "coulomb": b.coulomb.detach().tolist(),
                "delay": float(b.servo.delay.detach())}

    out["self_model"] = {"executions": n_fit, "median_hand_error_m_before": before[0],
                         "median_hand_error_m_after": after[0],
                         "median_catch_error_m_before": before[1],
                         "median_catch_error_m_after": after[1],
                         "truth": params(truth), "guess": params(nominal_body(arm)),
                         "fitted": params(model)}
    try:
        from ..engines import MujocoWorld

        mj = MujocoWorld(arm, dynamics=truth)
    except ImportError:
        return out
    q_mj, _ = mj.body.simulate(plan.q_ref, dt)
    with torch.no_grad():
        q_t, _ = truth.simulate(plan.q_ref, dt)
    gap = (arm.fk(q_mj) - arm.fk(q_t)).norm(dim=-1).amax(-1)
    out["mujoco"] = {"max_hand_gap_quantiles_m": _quantiles(gap)}
    return out


PERCEPTION_SETTINGS = ((0.02, 0.0, 0.001), (0.0, 0.0, 0.001), (0.12, 0.0, 0.003),
                       (0.05, 0.05, 0.002), (0.02, 0.1, 0.003), (0.12, 0.1, 0.003))
PERCEPTION_COLUMNS = ("drag", "spin_std", "noise_std", "magnus_p90", "flights", "seed",
                      "predictor", "median_error", "success", "end_error_30", "spin_corr")


def true_world_model(physics: BallPhysics) -> WorldModel:
    """The gray box holding ``physics``'s own parameters (gravity, drag, spin distribution,
    capture noise) and no residual: the best perception the model family allows."""
    wm = WorldModel(drag=physics.drag).to(physics.gravity.dtype)
    with torch.no_grad():
        wm.gravity.copy_(physics.gravity)
        wm.magnus.fill_(max(physics.spin_std, 1e-3))
        wm.spin_mean.copy_(physics.spin)
        wm.noise_var.fill_(max(physics.noise_std, 1e-4) ** 2)
    wm.fitted.fill_(True)
    return wm


def perception_table(settings: Sequence[tuple[float, float, float]] = PERCEPTION_SETTINGS,
                     flights: Sequence[int] = (10, 40), seeds: Sequence[int] = (0, 1),
                     n_eval: int = 400, progress: Callable[[str], None] | None = None
                     ) -> list[dict]:
    """How well the robot perceives across a family of physics (issue 12).

    For every ``(drag, spin_std, noise_std)`` of ``settings`` (per-throw Magnus spin
    ``spin_std`` 1/s per axis), seed and number of physical ``flights`` the world model is
    fitted on: the median catch-point error from the first 0.25 s of flight on ``n_eval``
    held-out throws, and the catch success of an untrained :func:`catching_momp` in the open
    scene with the imagined pre-selection on, for the seed's regression, the known-gravity
    regression, the fitted ``WorldModel("graybox")`` and the true model
    (:func:`true_world_model`). For the gray box and the true model also the median end-point
    error from 30 % of each flight and, with spin, the correlation of the estimated with the
    true Magnus vectors (components perpendicular to the release velocity, the ones that act).

    Returns:
        rows with the keys of :data:`PERCEPTION_COLUMNS` (NaN where a number does not apply).
    """
    rows = []
    arm = default_arm()
    for drag, spin_std, noise in settings:
        physics = BallPhysics(drag=drag, spin_std=spin_std, noise_std=noise)
        for seed in seeds:
            test = physics.throw(n_eval, generator=torch.Generator().manual_seed(1000 + seed))
            vel = test.vel
            magnus = torch.linalg.cross(test.spin[:, None].expand_as(vel), vel).norm(dim=-1)
            p90 = float(magnus.amax(-1).quantile(0.9))
            models = [("regression", "regression"),
                      ("regression, known g", BallRegression(gravity=9.81)),
                      ("true model", true_world_model(physics))]
            for n in flights:
                train = physics.throw(n, generator=torch.Generator().manual_seed(seed))
                models.append((f"graybox ({n} flights)", WorldModel(seed=seed).fit(train)))
            for name, predictor in models:
                task = CatchingTask(arm, physics, predictor=predictor, preselect=True)
                p_pred = task.predict_catch(test)[0]
                p_true, _, catchable = task.true_catch(test)
                err = (p_pred - p_true).norm(dim=-1)[catchable]
                success = task.run(catching_momp(), n_eval, balls=test)[1].success_rate()
                end, corr = _spin_recovery(predictor, test) if isinstance(
                    predictor, WorldModel) else (math.nan, math.nan)
                n_fl = int(name.split("(")[1].split()[0]) if "flights" in name else 0
                rows.append({"drag": drag, "spin_std": spin_std, "noise_std": noise,
                             "magnus_p90": p90, "flights": n_fl, "seed": seed,
                             "predictor": name.split(" (")[0], "median_error": float(
                                 err.median()), "success": success, "end_error_30": end,
                             "spin_corr": corr})
            if progress is not None:
                progress(f"drag {drag} spin {spin_std} noise {noise} seed {seed}: done")
    return rows


def _spin_recovery(wm: WorldModel, test) -> tuple[float, float]:
    """Median end-point error from 30 % of each flight; spin correlation (NaN without spin)."""
    obs = test.head(0.3)
    pred = wm.predict(obs.times, obs.pos, test.end_times[:, None], mask=obs.mask)[:, 0]
    end = float((pred - test.end_points).norm(dim=-1).median())
    if not bool(test.spin.any()):
        return end, math.nan
    state, _ = wm.estimate_state(obs.times, obs.pos, obs.mask)
    u = test.vel[:, 0] / test.vel[:, 0].norm(dim=-1, keepdim=True)

    def perp(x):
        return x - (x * u).sum(-1, keepdim=True) * u
    est, true = perp(wm.magnus_vector(state)).flatten(), perp(test.spin).flatten()
    return end, float(torch.corrcoef(torch.stack([est, true]))[0, 1])


def summarise_perception(rows: Sequence[dict]) -> list[dict]:
    """Mean (and spread over seeds) per (physics, predictor, flights)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["drag"], r["spin_std"], r["noise_std"], r["predictor"], r["flights"])
        groups.setdefault(key, []).append(r)
    out = []
    def stat(rs: list[dict], name: str) -> tuple[float, float, float]:
        vals = [r[name] for r in rs]
        return min(vals), max(vals), sum(vals) / len(vals)

    for key, rs in groups.items():
        out.append({"drag": key[0], "spin_std": key[1], "noise_std": key[2], "predictor": key[3],
                    "flights": key[4], "magnus_p90": stat(rs, "magnus_p90")[2],
                    "median_error": stat(rs, "median_error"), "success": stat(rs, "success"),
                    "end_error_30": stat(rs, "end_error_30"),
                    "spin_corr": stat(rs, "spin_corr")})
    return out


def perception_bound(settings: Sequence[tuple[float, float, float]] = PERCEPTION_SETTINGS,
                     windows: Sequence[float] = (0.25,), n_eval: int = 100, seed: int = 0,
                     graybox_flights: int = 0, n_draws: int = 64) -> list[dict]:
    """How well any perception could do: the Cramér-Rao bound on the catch point (issue 12).

    For every ``(drag, spin_std, noise_std)`` of ``settings`` and observation window (seconds
    of flight seen), on the ``n_eval`` held-out throws of :func:`perception_table` (seed
    ``seed``): the bound :meth:`WorldModel.catch_bound` of the true model, linearised at each
    throw's true release state and spin (re-drawn from the same generator stream as
    :meth:`BallPhysics.throw`), as the median of ``|e|`` over ``n_draws`` draws per throw of
    ``e ~ N(0, C_i)`` restricted to the catch plane, beside the measured median catch-point
    error of the true model (and, with ``graybox_flights``, of the gray box fitted on that
    many flights), both through :class:`CatchingTask` with that ``observe_time``; catchable
    throws only.

    Returns:
        rows: ``drag, spin_std, noise_std, window, magnus_p90, bound_median, bound_rms,
        true_median, graybox_median`` (metres; NaN where not measured).
    """
    rows = []
    arm = default_arm()
    for drag, spin_std, noise in settings:
        physics = BallPhysics(drag=drag, spin_std=spin_std, noise_std=noise, dtype=torch.float64)
        gen = torch.Generator().manual_seed(1000 + seed)
        test = physics.throw(n_eval, generator=gen)
        gen = torch.Generator().manual_seed(1000 + seed)  # the same stream: the true states
        state0 = physics.release.sample(n_eval, physics.gravity, generator=gen)
        z = torch.randn(n_eval, 3, generator=gen, dtype=state0.dtype) if spin_std > 0 else \
            torch.zeros(n_eval, 3, dtype=state0.dtype)
        truth = true_world_model(physics)
        magnus = torch.linalg.cross(test.spin[:, None].expand_as(test.vel), test.vel).norm(dim=-1)
        p90 = float(magnus.amax(-1).quantile(0.9))
        models = [("true", truth)]
        if graybox_flights:
            train = physics.throw(graybox_flights, generator=torch.Generator().manual_seed(seed))
            models.append(("graybox", WorldModel(seed=seed).double().fit(train)))
        for window in windows:
            t_obs = test.t[test.t <= window + 1e-9]
            task = CatchingTask(arm, physics, observe_time=window)
            _, _, catchable = task.true_catch(test)
            plane = task._plane()
            _, _, cov = truth.catch_bound(torch.cat([state0, z], -1), t_obs, noise,
                                          base=plane["base"])
            cov = cov[catchable][:, [0, 2]][:, :, [0, 2]]                   # in the plane
            chol = torch.linalg.cholesky(cov + 1e-18 * torch.eye(2, dtype=cov.dtype))
            draws = chol @ torch.randn(len(cov), 2, n_draws, dtype=cov.dtype,
                                       generator=torch.Generator().manual_seed(seed))
            row = {"drag": drag, "spin_std": spin_std, "noise_std": noise, "window": window,
                   "magnus_p90": p90, "bound_median": float(draws.norm(dim=1).median()),
                   "bound_rms": float(cov.diagonal(dim1=-2, dim2=-1).sum(-1).mean().sqrt()),
                   "true_median": math.nan, "graybox_median": math.nan}
            p_true = task.true_catch(test)[0]
            for name, wm in models:
                perceive = CatchingTask(arm, physics, predictor=wm, observe_time=window)
                err = (perceive.predict_catch(test)[0] - p_true).norm(dim=-1)[catchable]
                row[f"{name}_median"] = float(err.median())
            rows.append(row)
    return rows
