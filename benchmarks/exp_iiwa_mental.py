"""The iiwa learns to catch in MuJoCo, with and without mental training (3-D task, 7-DoF body).

For each seed: a fresh :func:`serial_catching_momp` (stimuli from 10 observed, unpractised
throws), then either

* ``physical``: ``cycles x eta`` physical throws practised in MuJoCo (:class:`SerialMujocoWorld`);
* ``mental``: the same physical throws, and after each cycle's ``eta`` physical ones ``chi``
  imagined throws: a gray-box :class:`WorldModel` fitted to all physical flights so far flies
  balls sampled from the captured release distribution (:class:`Imagination`), and the catch is
  executed by the torch body :meth:`SerialDynamics.iiwa` (the self-model; here its nominal
  parameters, which are the MuJoCo arm's -- learning them is not part of this script).

Held-out physical success (100 MuJoCo throws per seed, never practised on) before and after.
Run: ``python benchmarks/exp_iiwa_mental.py [--seeds 0 1 2] [--eta 20] [--chi 60] [--cycles 3]
[--conditions physical mental] [--figure docs/figures/iiwa_imagined_catches.png]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import torchmi as tm


def figure(path: str, task, mind, momp, generator: torch.Generator) -> None:
    """Six imagined catches after practice: imagined flights, planned hand paths, and the arm
    (its joint positions) at the interception time, in 3-D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    imagined = tm.SerialCatchingTask(task.arm, mind, body=task.body)
    reward, info = imagined.run(momp, 6, generator=generator)
    k = int(round(1.0 / imagined.phase_step))
    joints = task.arm.joint_positions(info.q[:, k])
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    for i in range(6):
        t_end = float(info.true_time[i])
        keep = info.balls.times[i] <= t_end
        b = info.balls.pos[i][keep]
        line, = ax.plot(b[:, 0], b[:, 1], b[:, 2], ":", lw=1)
        c = line.get_color()
        ax.plot(*info.movement[i, : k + 1].T, "-", color=c, lw=1.5)
        ax.plot(*joints[i].T, "o-", color=c, lw=2, ms=3)
        ax.scatter(*info.hand[i], color=c, marker="x" if reward[i] < 0.5 else "o", s=40)
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)",
           title=f"iiwa: 6 imagined catches (reward {reward.mean():.2f}); dotted: imagined "
                 "flights,\nline: planned hand path, dots: arm at the interception")
    ax.set(xlim=(-0.5, 1.0), ylim=(-0.5, 3.0), zlim=(0.0, 1.8))
    ax.set_box_aspect((1.5, 3.5, 1.8))                  # metres equal on all axes
    ax.view_init(elev=18, azim=-35)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def run(seed: int, eta: int, chi: int, cycles: int, mental: bool,
        figure_path: str | None = None) -> tuple[float, float, float]:
    world = tm.SerialMujocoWorld(dtype=torch.float64)
    arm = world.arm
    task = tm.SerialCatchingTask(arm, world)
    g = torch.Generator().manual_seed(seed)
    held = world.throw(100, generator=torch.Generator().manual_seed(10_000 + seed))
    momp = tm.serial_catching_momp(task, world.throw(10, generator=g))
    before = task.run(momp, 100, balls=held)[1].success_rate()
    body = tm.SerialDynamics.iiwa(arm)
    flights = []
    cpu = time.process_time()
    for _ in range(cycles):                    # the loop: act, capture, imagine, repeat
        stats = task.practice(momp, eta, batch_size=10, generator=g)
        flights += [s["balls"] for s in stats]
        if mental:
            balls = tm.BallTrajectories(torch.cat([b.t.expand(len(b), -1) for b in flights]),
                                        torch.cat([b.pos for b in flights]))
            model = tm.WorldModel(kind="graybox").fit(balls)
            mind = tm.Imagination(model, balls, duration=1.5)
            tm.SerialCatchingTask(arm, mind, body=body).practice(momp, chi, batch_size=10,
                                                                 generator=g)
    cpu = time.process_time() - cpu
    after = task.run(momp, 100, balls=held)[1].success_rate()
    if figure_path is not None and mental:
        task.body = body
        figure(figure_path, task, mind, momp, torch.Generator().manual_seed(seed))
    return before, after, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--eta", type=int, default=20)
    ap.add_argument("--chi", type=int, default=60)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--conditions", nargs="+", default=["physical", "mental"],
                    choices=["physical", "mental"])
    ap.add_argument("--figure", default=None,
                    help="PNG path: imagined catches after mental training (first seed)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for mental in [c == "mental" for c in args.conditions]:
        rows = [run(s, args.eta, args.chi, args.cycles, mental,
                    args.figure if s == args.seeds[0] else None) for s in args.seeds]
        after = [r[1] for r in rows]
        name = "mental" if mental else "physical"
        print(f"{name:>8}: {args.cycles * args.eta} physical"
              f"{f' + {args.cycles * args.chi} imagined' if mental else ''} throws; held-out "
              f"success before {[round(r[0], 2) for r in rows]} -> after "
              f"{[round(a, 2) for a in after]} (mean {statistics.mean(after):.2f}, sd "
              f"{statistics.pstdev(after):.2f}); cpu s {[round(r[2], 1) for r in rows]}")


if __name__ == "__main__":
    main()
