"""Benchmark torchmi.world: imagined throws/s per world model; end-point error vs observed fraction;
CPU time of fit / predict / capture; perception speed (1,000 catch-point predictions from 0.25 s
of flight through the world model, beside the regression); the seed's regression curves
(Settings A, B, C, §5.1.1).

Run: ``python benchmarks/bench_world.py`` (one thread, CPU time beside wall time, best of 3).
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import time  # noqa: E402

import torch  # noqa: E402

import torchmi as tm  # noqa: E402


def best_of(fn, repeats=3):
    best = (float("inf"), float("inf"))
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best = min(best, (time.process_time() - c, time.perf_counter() - w))
    return best


def regression_table(real: tm.BallTrajectories) -> None:
    """The seed's Figs. 5.2-5.4 as a table: errors against the number of visible points."""
    out = tm.regression_curves(real.to(torch.float64), generator=torch.Generator().manual_seed(0))
    print("\n| visible points k | throws | A last | A RMSE | B last | B RMSE | C last | C RMSE |")
    print("|---|---|---|---|---|---|---|---|")
    for j, k in enumerate(out["k"].tolist()):
        cells = [f"{out[key][s, j] * 100:.3g} cm" for s in range(3)
                 for key in ("last_error", "rmse")]
        print(f"| {k} | {int(out['count'][j])} | " + " | ".join(cells) + " |")


def speed_table(train: tm.BallTrajectories) -> None:
    """CPU seconds of the calls the mental-training loop makes every cycle (best of 3)."""
    g = torch.Generator().manual_seed(1)
    sim = tm.BallPhysics(drag=0.05, noise_std=0.002)
    sim_train, sim_test = sim.throw(50, generator=g), sim.throw(100, generator=g)
    wm = tm.WorldModel(kind="graybox").fit(train)
    obs = sim_test.head(0.3)
    mind = tm.Imagination(wm, train, dt=0.01)
    rows = [
        (f"WorldModel('graybox').fit({len(train)} real arcs)", lambda: tm.WorldModel().fit(train)),
        ("WorldModel('graybox').fit(50 simulated throws)", lambda: tm.WorldModel().fit(sim_train)),
        ("wm.predict(100 throws, first 30 %)",
         lambda: wm.predict(obs.times, obs.pos, sim_test.end_times[:, None], mask=obs.mask)),
        (f"Imagination(wm, {len(train)} arcs) (capture)", lambda: tm.Imagination(wm, train)),
        ("mind.throw(500), 1-s flights at 100 Hz", lambda: mind.throw(500, generator=g)),
    ]
    print("\n| call | CPU s | wall s |")
    print("|---|---|---|")
    for name, fn in rows:
        cpu, wall = best_of(fn)
        print(f"| {name} | {cpu:.3f} | {wall:.3f} |")


def perception_speed() -> None:
    """CPU time of 1,000 catch-point predictions from the first 0.25 s of flight (issue 12:
    <= 0.1 s on one thread), the world model beside the seed's regression (best of 5)."""
    g = torch.Generator().manual_seed(3)
    sim = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002)
    train, test = sim.throw(40, generator=g), sim.throw(1000, generator=g)
    wm = tm.WorldModel().fit(train)
    arm = tm.default_arm()
    obs = test.head(26)                                    # t = 0 .. 0.25 s at 100 Hz
    t_q = torch.arange(0.25, 2.0, 0.005)
    rows = [("regression (seed): CatchingTask.predict_catch",
             tm.CatchingTask(arm, sim).predict_catch),
            ("BallRegression(gravity=9.81): predict_catch",
             tm.CatchingTask(arm, sim, predictor=tm.BallRegression(gravity=9.81)).predict_catch),
            ("WorldModel('graybox'): CatchingTask.predict_catch",
             tm.CatchingTask(arm, sim, predictor=wm).predict_catch),
            ("WorldModel('graybox'): wm.predict on the 5-ms grid", None)]
    print("\n| 1,000 throws, 0.25 s observed | CPU s | wall s | vs regression (CPU) |")
    print("|---|---|---|---|")
    base = None
    for name, fn in rows:
        call = (lambda fn=fn: fn(test)) if fn is not None else \
            (lambda: wm.predict(obs.times, obs.pos, t_q, mask=obs.mask))
        cpu, wall = best_of(call, repeats=5)
        base = cpu if base is None else base
        print(f"| {name} | {cpu:.3f} | {wall:.3f} | {cpu / base:.1f}x |")


def main() -> None:
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    real = tm.jugglebot_throws()
    train, test = real.split(0.5, generator=g)
    models = {
        "ballistic g=9.81": tm.WorldModel(kind="ballistic", drag=0.0),
        "graybox, no spin (before issue 12)": tm.WorldModel(kind="graybox", spin=False).fit(train),
        "graybox": tm.WorldModel(kind="graybox").fit(train),
        "ensemble": tm.WorldModel(kind="ensemble", hidden=16, n_members=4).fit(train, n_iter=15),
    }
    print("| model | imagined throws/s (CPU) | wall s / 1000 "
          "| err@20% | err@40% | err@60% | err@80% |")
    print("|---|---|---|---|---|---|---|")
    for name, wm in models.items():
        mind = tm.Imagination(wm, train, dt=0.01, duration=1.0)
        cpu, wall = best_of(lambda mind=mind: mind.throw(1000, generator=g))
        errs = []
        for frac in (0.2, 0.4, 0.6, 0.8):
            obs = test.head(frac)
            pred = wm.predict(obs.times, obs.pos, test.end_times[:, None], mask=obs.mask)[:, 0]
            errs.append(float((pred - test.end_points).norm(dim=-1).mean()))
        print(f"| {name} | {1000 / cpu:,.0f} | {wall:.3f} | "
              + " | ".join(f"{e * 100:.1f} cm" for e in errs) + " |")
    speed_table(train)
    perception_speed()
    regression_table(real)


if __name__ == "__main__":
    main()
