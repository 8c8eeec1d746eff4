"""Benchmark the catching episode with a body (issue #13: 1,000 episodes <= 1 s CPU, one thread).

Side by side in one process: 1,000 default catching episodes (untrained MoMP, fixed throws) with
pure kinematics (``body=None``), through ``tm.ArmDynamics``, and -- if the ``mujoco`` extra is
installed -- through ``tm.MujocoWorld`` (ball flights and arm both in MuJoCo). Also the body's
``simulate`` alone and with a backward pass.
Run: ``python benchmarks/bench_body.py``. CPU time (``time.process_time``, one thread) is the
figure to trust on a shared machine; each measurement is the best of several repeats.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

import torchmi as tm  # noqa: E402

N = 1000
REPEATS = 5


def best(fn, repeats: int = REPEATS) -> tuple[float, float]:
    """Best (cpu seconds, wall seconds) of ``repeats`` calls after one warm-up call."""
    fn()
    cpu, wall = math.inf, math.inf
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        fn()
        cpu = min(cpu, time.process_time() - c0)
        wall = min(wall, time.perf_counter() - w0)
    return cpu, wall


def main() -> None:
    torch.set_num_threads(1)
    arm = tm.default_arm()
    world = tm.BallPhysics()
    balls = world.throw(N, generator=torch.Generator().manual_seed(0))
    momp = tm.catching_momp()
    kin = tm.CatchingTask(arm, world)
    body = tm.ArmDynamics(arm)
    dyn = tm.CatchingTask(arm, world, body=body)
    rows = [("episodes, kinematic (body=None)", best(lambda: kin.run(momp, N, balls=balls))),
            ("episodes, ArmDynamics", best(lambda: dyn.run(momp, N, balls=balls)))]
    _, info = kin.run(momp, N, balls=balls)
    dt = kin.phase_step * info.tau
    with torch.no_grad():
        rows.append(("ArmDynamics.simulate alone", best(lambda: body.simulate(info.q_ref, dt))))
    q_ref = info.q_ref.clone().requires_grad_(True)
    rows.append(("ArmDynamics.simulate + backward",
                 best(lambda: body.simulate(q_ref, dt)[0].sum().backward(), repeats=3)))
    try:
        mj = tm.MujocoWorld(arm)
    except (ImportError, AttributeError) as exc:
        print(f"(MuJoCo rows skipped: {exc})")
    else:
        mj_task = tm.CatchingTask(arm, mj)
        rows.append(("MujocoWorld.throw", best(lambda: mj.throw(N, generator=torch.Generator()
                                                                  .manual_seed(0)))))
        mj_balls = mj.throw(N, generator=torch.Generator().manual_seed(0))
        rows.append(("episodes, MujocoWorld (arm in MuJoCo)",
                     best(lambda: mj_task.run(momp, N, balls=mj_balls))))
        rows.append(("physical episodes, MujocoWorld (throw + arm)",
                     best(lambda: mj_task.run(momp, N, generator=torch.Generator()
                                              .manual_seed(1)))))
    base = rows[0][1][0]
    print(f"{N} catching episodes, one thread (best of {REPEATS})")
    print(f"{'':48s} {'CPU s':>8s} {'wall s':>8s} {'episodes/CPU s':>15s} {'x kinematic':>12s}")
    for name, (cpu, wall) in rows:
        print(f"{name:48s} {cpu:8.3f} {wall:8.3f} {N / cpu:15.0f} {cpu / base:12.2f}")


if __name__ == "__main__":
    main()
