"""Benchmark the 7-DoF iiwa: batched FK, IK, dynamics and execution, beside their peers.

Peers, in one process: pytorch-kinematics (FK; its own IK, ``PseudoInverseIK``) and MuJoCo
4.0.1 (``mj_kinematics`` / ``mj_inverse`` / ``mj_forward`` over the batch, one C call per state;
the batched ``mujoco.rollout`` of the same servo-driven arm for execution).
Run: ``python benchmarks/bench_serial.py``. One thread; CPU time (``time.process_time``) is the
figure to trust on a shared machine; each measurement is the best of several repeats.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytorch_kinematics as pk  # noqa: E402
import torch  # noqa: E402
from bench_robot import best  # noqa: E402  (run as a script from the repo root)

import torchmi as tm  # noqa: E402

N = 1000
F64 = torch.float64


def main() -> None:
    import mujoco

    torch.set_num_threads(1)
    arm = tm.SerialArm.iiwa()
    body = tm.SerialDynamics(arm)                    # URDF inertials, as MuJoCo's MJCF
    model = mujoco.MjModel.from_xml_path(str(tm.robot_path("kuka_iiwa.xml")))
    data = mujoco.MjData(model)
    g = torch.Generator().manual_seed(0)
    lo, hi = arm.joint_limits.unbind(-1)
    q = lo + (hi - lo) * (0.1 + 0.8 * torch.rand(N, 7, generator=g, dtype=F64))
    qd = 2 * torch.rand(N, 7, generator=g, dtype=F64) - 1
    qdd = 2 * torch.rand(N, 7, generator=g, dtype=F64) - 1
    tau = body.inverse_dynamics(q, qd, qdd)
    qn, qdn, qddn, taun = (x.numpy() for x in (q, qd, qdd, tau))
    rows = []

    def mj_loop(fn):
        def run():
            for i in range(N):
                data.qpos[:], data.qvel[:] = qn[i], qdn[i]
                fn(i)
        return run

    def mj_inv(i):
        data.qacc[:] = qddn[i]
        mujoco.mj_inverse(model, data)

    def mj_fwd(i):
        data.qfrc_applied[:] = taun[i]
        mujoco.mj_forward(model, data)

    chain = pk.build_serial_chain_from_urdf(arm.urdf, arm.end_link).to(dtype=F64)
    rows.append(("FK flange pose", "pytorch-kinematics", best(lambda: arm.pose(q)),
                 best(lambda: chain.forward_kinematics(q).get_matrix())))
    rows.append(("FK flange pose", "MuJoCo mj_kinematics", best(lambda: arm.pose(q)),
                 best(mj_loop(lambda i: mujoco.mj_kinematics(model, data)))))
    rows.append(("inverse dynamics (RNEA)", "MuJoCo mj_inverse", best(
        lambda: body.inverse_dynamics(q, qd, qdd)), best(mj_loop(mj_inv))))
    rows.append(("forward dynamics", "MuJoCo mj_forward", best(
        lambda: body.forward_dynamics(q, qd, tau)), best(mj_loop(mj_fwd))))

    # IK: position + approach axis (torchmi) vs full pose (pytorch-kinematics), same targets
    near = arm.home + 0.6 * (2 * torch.rand(N, 7, generator=g, dtype=F64) - 1)
    pose = arm.pose(near)
    p, axis = pose[:, :3, 3], pose[:, :3, 2]
    solved = {}

    def ours_ik():
        solved["ours"] = arm.ik(p, axis=axis, return_error=True)[1]

    lim = arm.joint_limits.t().contiguous()
    ik = pk.PseudoInverseIK(chain, max_iterations=50, num_retries=1, joint_limits=lim,
                            retry_configs=arm.home[None], lr=1.0)
    target = pk.Transform3d(matrix=pose)

    def pk_ik():
        solved["pk"] = ik.solve(target)

    rows.append(("IK 5-D (ours) / 6-D (pk)", "pytorch-kinematics", best(ours_ik, 1),
                 best(pk_ik, 1)))
    ours_ok = float((solved["ours"] < 1e-6).double().mean())
    pk_ok = float(solved["pk"].converged_any.double().mean())

    # execution: 1 s of a smooth joint move (5 ms servo) for the batch, torch body vs MuJoCo
    world = tm.SerialMujocoWorld(arm=arm)
    servo_body = tm.SerialDynamics.iiwa(arm)
    t = torch.linspace(0.0, 1.0, 51, dtype=F64)[:, None]
    q_ref = arm.home + (near[:, None] - arm.home) * 0.5 * (1 - torch.cos(torch.pi * t)) / 2
    rows.append(("simulate 1 s, 5 ms servo", "MuJoCo rollout", best(
        lambda: servo_body.simulate(q_ref, 0.02), 1), best(
        lambda: world.body.simulate(q_ref, 0.02), 1)))

    # the 3-D imagined episode: imagined flights (gray-box world model), prediction, MoMP plan,
    # warm-started IK path, execution through the 7-DoF torch body; no peer, the target is 2 s
    phys = tm.BallPhysics(release=tm.iiwa_release(), dtype=F64)
    captured = phys.throw(50, generator=g)
    mind = tm.Imagination(tm.WorldModel(kind="graybox").fit(captured), captured, duration=1.5)
    task = tm.SerialCatchingTask(arm, mind, body=servo_body)
    momp = tm.serial_catching_momp(task, captured)
    imagined = mind.throw(N, generator=g)
    rows.append(("1000 imagined 3-D catches", "target 2 s", best(
        lambda: task.run(momp, N, balls=imagined), 1), (2.0, 2.0)))
    # the same episodes with the self-model simulating in float32 (imagery's option)
    single = tm.SerialCatchingTask(arm, mind, body=servo_body, body_dtype=torch.float32)
    rows.append(("... float32 body sim", "target 2 s", best(
        lambda: single.run(momp, N, balls=imagined), 1), (2.0, 2.0)))
    kin = tm.SerialCatchingTask(arm, mind)
    rows.append(("... kinematic execution", "target 2 s", best(
        lambda: kin.run(momp, N, balls=imagined), 1), (2.0, 2.0)))

    print(f"torch {torch.__version__}, mujoco {mujoco.__version__}, 1 thread, batch {N}, "
          f"float64")
    head = ("| task                      | peer                 | torchmi cpu ms | peer cpu ms | "
            "cpu ratio | torchmi wall ms | peer wall ms |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for task, peer, (oc, ow), (pc, pw) in rows:
        print(f"| {task:<25} | {peer:<20} | {oc * 1e3:>14.2f} | {pc * 1e3:>11.2f} | "
              f"{pc / oc:>8.2f}x | {ow * 1e3:>15.2f} | {pw * 1e3:>12.2f} |")
    print(f"IK targets reached: torchmi (position 1e-6 m + axis 1e-6 rad) {ours_ok:.3f}, "
          f"pytorch-kinematics (its default 1e-3 m / 1e-2 rad, full pose) {pk_ok:.3f}")


if __name__ == "__main__":
    main()
