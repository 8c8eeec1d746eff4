"""Benchmark torchmi.world: imagined throws/s per world model; end-point error vs observed fraction.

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


def main() -> None:
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    real = tm.jugglebot_throws()
    train, test = real.split(0.5, generator=g)
    models = {
        "ballistic g=9.81": tm.WorldModel(kind="ballistic", drag=0.0),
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


if __name__ == "__main__":
    main()
