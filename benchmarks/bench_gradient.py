"""Benchmark gradient practice: one imagined gradient step on a batch of 1,000 episodes.

The step is the differentiable episode (:func:`torchmi.smooth_episode`: prediction, plan,
pre-selection, IK, the kinematic arm (``--body``: tm.ArmDynamics), the hand at the crossing,
the smooth reward with the collision and reach penalties), its backward pass and Adam's
update. Beside it, in the same process and on the same imagined throws: one PoWER batch (the
explored episodes without autograd plus :meth:`MoMP.update`), the episodes alone without
autograd (``CatchingTask.run``), and the imagined throws themselves (``Imagination.throw``,
not part of either step). Run: ``python benchmarks/bench_gradient.py [--body]``. One thread;
CPU time (``time.process_time``) is the figure to trust on a shared machine; each measurement
is the best of several repeats.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402

import torch  # noqa: E402
from bench_robot import best  # noqa: E402  (run as a script from the repo root)

import torchmi as tm  # noqa: E402

N = 1000


def bench_scene(scene: str, mind, balls, g: torch.Generator, repeats: int, body: bool = False):
    """(cpu, wall) of the gradient step, the PoWER batch and the plain episodes of a scene."""
    obstacles = tm.obstacle_scene() if scene == "obstacle" else []
    arm = tm.default_arm()
    task = tm.CatchingTask(arm, mind, obstacles=obstacles, preselect=scene == "obstacle",
                           body=tm.ArmDynamics(arm) if body else None)
    momp = tm.catching_momp(learn_timing=True)
    learner = tm.GradientLearner(momp)

    def grad_step():
        learner.step(lambda: tm.smooth_episode(task, momp, balls).objective)

    def power_batch():
        reward, info = task.run(momp, N, generator=g, explore=True, balls=balls)
        c = info.catchable
        momp.update(info.stimulus[c], info.eps[c], reward[c], shares=info.shares[c])

    return (best(grad_step, repeats), best(power_batch, repeats),
            best(lambda: task.run(momp, N, balls=balls), repeats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--body", action="store_true",
                        help="execute through tm.ArmDynamics (default: the kinematic arm)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(0)
    physics = tm.BallPhysics()
    flights = physics.throw(30, generator=g)
    wm = tm.WorldModel("graybox").fit(flights, n_iter=10, generator=g)
    mind = tm.Imagination(wm, flights)
    balls = mind.throw(N, generator=g)
    print(f"one step on {N} imagined episodes ({'body' if args.body else 'kinematic arm'}, "
          f"1 thread, best of {args.repeats}; cpu / wall s)")
    print(f"{'scene':<10}{'gradient step':>16}{'PoWER batch':>16}{'run (no grad)':>16}"
          f"{'grad/PoWER':>12}")
    for scene in ("open", "obstacle"):
        grad, power, run = bench_scene(scene, mind, balls, g, args.repeats, args.body)
        print(f"{scene:<10}{grad[0]:>8.3f} /{grad[1]:>6.3f}{power[0]:>8.3f} /{power[1]:>6.3f}"
              f"{run[0]:>8.3f} /{run[1]:>6.3f}{grad[0] / power[0]:>11.2f}x")
    throw = best(lambda: mind.throw(N, generator=g), args.repeats)
    print(f"imagined throws themselves: {throw[0]:.3f} / {throw[1]:.3f} s")


if __name__ == "__main__":
    main()
