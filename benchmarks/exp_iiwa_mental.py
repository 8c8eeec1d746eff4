"""The iiwa learns to catch in MuJoCo, with and without mental training (3-D task, 7-DoF body).

For each seed: a fresh :func:`serial_catching_momp` (stimuli from 10 observed, unpractised
throws) trained by :class:`MentalTraining` for ``cycles`` cycles of ``eta`` physical throws in
MuJoCo (:class:`SerialMujocoWorld`, whose arm executes every physical catch), in one of

* ``physical``: ``chi = 0`` (physical practice only; the world model is still fitted at every
  capture, so both conditions perceive through it);
* ``mental``: after each cycle's ``eta`` physical throws ``chi`` imagined ones (``chi = 3 eta``:
  75 % of the practice imagined): a gray-box :class:`WorldModel` fitted to all physical flights
  so far flies balls drawn from the captured release distribution (:class:`Imagination`), and
  the catch is executed by the robot's learned self-model: ``body_model="learned"``, the
  nominal guess :func:`tm.nominal_body` (URDF inertials with masses 20 % light, light friction,
  half the drives' armature, 20 ms latency) fitted at every capture to the MuJoCo executions.

Held-out physical success (100 MuJoCo throws per seed, never practised on) before and after,
and the self-model's joint RMSE on the last 20 MuJoCo executions: the nominal guess vs the
fitted model; on the held-out throws also the share of unreachable plans and the angle between
the executed cup axis and the predicted facing axis at the interception.

``--orientation``: the MoMP's primitives are Cartesian DMPs (position + unit quaternion,
``serial_catching_momp(orientation=True)``: the cup orientation is planned by the primitives,
orientation goal offsets learned by PoWER) instead of 3-D position DMPs with the cup axis
blended by the task. ``--world torch``: the physical world is torchmi's ball physics with the
iiwa's release distribution, executed by the torch body ``SerialDynamics.iiwa`` (no MuJoCo).
``--hoffmann``: position DMPs in Hoffmann's form (``weight_std`` 0.05), the Cartesian
primitives' position part, with the cup axis blended by the task (a control for
``--orientation``). ``--facing-sigma S``: the cup must face the ball,
``SerialCatchingTask(facing_sigma=S)`` (rad).

Run: ``python benchmarks/exp_iiwa_mental.py [--seeds 0 1 2] [--eta 20] [--chi 60] [--cycles 3]
[--conditions physical mental] [--orientation | --hoffmann] [--world mujoco|torch]
[--facing-sigma S]
[--figure docs/figures/iiwa_imagined_catches.png]``.
"""
from __future__ import annotations

import argparse
import math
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


def held_out(mental) -> dict:
    """Unreachable share and the cup's facing error (degrees: executed cup axis vs the predicted
    facing axis at the interception, over the reachable catchable throws) on the held-out
    throws."""
    task = mental.perceiving(mental.task)
    with torch.no_grad():
        _, info = task.run(mental.momp, mental.n_eval, balls=mental.eval_balls)
        _, _, axis, _ = task.predict_catch(info.balls)
        k = int(round(1.0 / task.phase_step))
        cup = task.arm.pose(info.q[:, k])[:, :3, 2]
    keep = info.catchable & ~info.unreachable
    angle = torch.acos((cup * axis).sum(-1).clamp(-1.0, 1.0)).rad2deg()[keep]
    return {"unreachable": float(info.unreachable[info.catchable].double().mean()),
            "facing_deg": float(angle.mean()) if angle.numel() else float("nan")}


def run(seed: int, eta: int, chi: int, cycles: int, n_eval: int, fit_iter: int,
        body_fit_iter: int, figure_path: str | None = None, orientation: bool = False,
        world_kind: str = "mujoco", facing_sigma: float | None = None,
        formulation: str = "auto") -> dict:
    if world_kind == "mujoco":
        world = tm.SerialMujocoWorld(dtype=torch.float64)
        arm = world.arm
    else:
        world = tm.BallPhysics(release=tm.iiwa_release(), dtype=torch.float64)
        arm = tm.SerialArm.iiwa()
    # the torch body marks the task as embodied (executions are stored for the self-model);
    # physical trials are executed by MuJoCo's arm (world.body), in the torch world by it
    task = tm.SerialCatchingTask(arm, world, body=tm.SerialDynamics.iiwa(arm),
                                 facing_sigma=facing_sigma)
    g = torch.Generator().manual_seed(seed)
    momp = tm.serial_catching_momp(task, world.throw(10, generator=g), orientation=orientation,
                                   formulation=formulation)
    mental = tm.MentalTraining(
        task, momp, world_model=tm.WorldModel(kind="graybox", seed=seed), eta=eta, chi=chi,
        cycles=cycles, n_eval=n_eval, eval_seed=10_000 + seed, fit_iter=fit_iter,
        body_model="learned" if chi else None, body_fit_iter=body_fit_iter)
    before = mental.evaluate()
    stats_before = held_out(mental)
    cpu = time.process_time()
    hist = mental.run(generator=g)
    cpu = time.process_time() - cpu
    out = {"before": before, "after": hist.cycles[-1].eval_success, "cpu": cpu,
           "curve": [c.eval_success for c in hist.cycles],
           "held_out": (stats_before, held_out(mental))}
    body = mental.body_model
    if chi:   # the self-model on the last 20 executions: the nominal guess vs the fitted one
        q_ref, q, dt = (torch.cat([e[k] for e in mental.executions])[-20:] for k in range(3))

        def rmse(model) -> float:
            with torch.no_grad():
                return math.sqrt(float((model.simulate(q_ref, dt, q0=q[:, 0])[0] - q)
                                       .square().mean()))

        out["body_rmse"] = (rmse(tm.nominal_body(arm)), rmse(body))
        out["delay"] = float(body.servo.delay.detach())
    if figure_path is not None and chi:
        mind, _ = mental.capture(g)
        task.body = body
        figure(figure_path, task, mind, momp, torch.Generator().manual_seed(seed))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--eta", type=int, default=20)
    ap.add_argument("--chi", type=int, default=60)
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--n-eval", type=int, default=100)
    ap.add_argument("--fit-iter", type=int, default=10, help="world-model L-BFGS iterations")
    ap.add_argument("--body-fit-iter", type=int, default=5, help="self-model L-BFGS iterations")
    ap.add_argument("--conditions", nargs="+", default=["physical", "mental"],
                    choices=["physical", "mental"])
    ap.add_argument("--orientation", action="store_true",
                    help="Cartesian DMP primitives (position + orientation)")
    ap.add_argument("--hoffmann", action="store_true",
                    help="position DMPs in Hoffmann's form (control for --orientation)")
    ap.add_argument("--world", default="mujoco", choices=["mujoco", "torch"])
    ap.add_argument("--facing-sigma", type=float, default=None,
                    help="rad: the reward also needs the cup to face the ball")
    ap.add_argument("--figure", default=None,
                    help="PNG path: imagined catches after mental training (first seed)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    for name in args.conditions:
        chi = args.chi if name == "mental" else 0
        rows = []
        for s in args.seeds:
            r = run(s, args.eta, chi, args.cycles, args.n_eval, args.fit_iter,
                    args.body_fit_iter, args.figure if s == args.seeds[0] else None,
                    args.orientation, args.world, args.facing_sigma,
                    "hoffmann" if args.hoffmann else "auto")
            rows.append(r)
            extra = (f", self-model rmse {r['body_rmse'][0]:.4f} -> {r['body_rmse'][1]:.4f} rad,"
                     f" delay {r['delay'] * 1e3:.1f} ms" if "body_rmse" in r else "")
            h0, h1 = r["held_out"]
            print(f"  {name} seed {s}: success {r['before']:.2f} -> {r['curve']}{extra}; "
                  f"unreachable {h0['unreachable']:.2f} -> {h1['unreachable']:.2f}, cup facing "
                  f"error {h0['facing_deg']:.1f} -> {h1['facing_deg']:.1f} deg; "
                  f"cpu {r['cpu']:.0f} s", flush=True)
        after = [r["after"] for r in rows]
        prims = ("Cartesian" if args.orientation else
                 "position (Hoffmann)" if args.hoffmann else "position")
        facing = "" if args.facing_sigma is None else f", facing_sigma {args.facing_sigma}"
        print(f"{name:>8} ({prims} primitives, {args.world}{facing}): "
              f"{args.cycles * args.eta} physical"
              f"{f' + {args.cycles * chi} imagined' if chi else ''} throws; held-out "
              f"success before {[round(r['before'], 2) for r in rows]} -> after "
              f"{[round(a, 2) for a in after]} (mean {statistics.mean(after):.2f}, sd "
              f"{statistics.pstdev(after):.2f})", flush=True)


if __name__ == "__main__":
    main()
