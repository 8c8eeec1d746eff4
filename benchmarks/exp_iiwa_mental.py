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
[--conditions physical mental]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

import torchmi as tm


def run(seed: int, eta: int, chi: int, cycles: int, mental: bool) -> tuple[float, float, float]:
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
    return before, after, cpu


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--eta", type=int, default=20)
    ap.add_argument("--chi", type=int, default=60)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--conditions", nargs="+", default=["physical", "mental"],
                    choices=["physical", "mental"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    for mental in [c == "mental" for c in args.conditions]:
        rows = [run(s, args.eta, args.chi, args.cycles, mental) for s in args.seeds]
        after = [r[1] for r in rows]
        name = "mental" if mental else "physical"
        print(f"{name:>8}: {args.cycles * args.eta} physical"
              f"{f' + {args.cycles * args.chi} imagined' if mental else ''} throws; held-out "
              f"success before {[round(r[0], 2) for r in rows]} -> after "
              f"{[round(a, 2) for a in after]} (mean {statistics.mean(after):.2f}, sd "
              f"{statistics.pstdev(after):.2f}); cpu s {[round(r[2], 1) for r in rows]}")


if __name__ == "__main__":
    main()
