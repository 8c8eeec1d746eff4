"""Benchmark torchmi's ProMP, ProDMP and CartesianDMP against mp_pytorch and movement_primitives.

Run: ``python benchmarks/bench_primitives.py [--quick]``. One process, one thread; CPU time
(``time.process_time``, best of a few calls after a warm-up) is the figure to trust on a shared
machine, wall time is printed beside it. Everything in float64 except mp_pytorch (float32, its
default; its float64 path is not supported by every generator).

(a) ProMP: 50 demos of a 2-D movement, T = 200 (and 200 demos, T = 1000), 10 basis functions
    per dimension; fit (per-demo
    ridge regression, ML mean, unbiased covariance), condition on a via-point (t = 0.6 s, std
    0.01), draw 1,000 trajectories. movement_primitives uses the same basis (checked): mean and
    covariance of the fit and of the conditioned distribution are compared entry by entry.
    mp_pytorch has no conditioning; there the Gaussian update is written out in torch (the code a
    user would write).
(b) ProDMP: 1,000 rollouts (positions and velocities; torchmi also returns accelerations) of
    1,000 weight vectors, T = 500, 10 basis functions, 2-D, both in float32; the peak memory
    of the call, result included (``extra_memory_mb``); torchmi's accuracy (float64) against a
    DOP853 integration (rtol 1e-12) of the same ODE.
(c) Cartesian DMP: imitate one pose demo (T = 1001, dt = 1 ms, 50 basis functions), reproduction
    error (position RMSE, orientation RMSE in rad), and 1,000 rollouts to 1,000 goal poses
    (movement_primitives has no batch: a loop, timed on a subset and scaled).
(d) Coupling terms in the catching task's obstacle scene: success rate and path length of the
    executed hand path without help, with the imagined pre-selection, and with the obstacle
    avoidance couplings (hand: potential field / steering angle; links: ArmObstacleAvoidance),
    on held-out throws (seeds 11, 12; the arm coupling's gain was chosen on seed 21).
(e) Soft catching: a MoMP of FinalVelocityDMPs whose hand passes the predicted catch point with
    a fraction ``velocity_match`` of the predicted in-plane ball velocity, against the ordinary
    catching MoMP: success and in-plane hand-ball relative speed at the true crossing, on the
    held-out throws of (d), untrained and after PoWER practice (throws of seed 5).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# one thread for every library, numpy's BLAS too (movement_primitives): extra BLAS threads
# spin on a loaded machine and their CPU time would count against the peer
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import ctypes  # noqa: E402
import math  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bench_robot import best  # noqa: E402  (run as a script from the repo root)

import torchmi as tm  # noqa: E402
from torchmi.dmp import quaternion as Q  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore")
F64 = torch.float64


def _status_kb(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


def extra_memory_mb(fn: Callable[[], object]) -> float:
    """Peak resident memory (MB) one call of ``fn`` adds, its result included, in this process.

    Free heap memory is first returned to the system (``malloc_trim``) and the kernel's peak
    RSS is reset to the current RSS (``/proc/self/clear_refs``, Linux), so the peak after the
    call minus the RSS before it is what the call needed: a 12 MB tensor measures 11.4 MiB,
    an empty call 0. (A forked child's ``ru_maxrss`` growth, used before, mixed the parent's
    earlier peak and free heap into the figure: the same 12 MB tensor measured 4.9 MB.)
    """
    ctypes.CDLL(None).malloc_trim(0)
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    before = _status_kb("VmRSS:")
    out = fn()
    after = _status_kb("VmHWM:")
    del out
    return (after - before) / 1024.0


def row(name: str, cpu: float, wall: float, ref: float | None = None, extra: str = "") -> None:
    ratio = "" if ref is None else f"{ref / cpu:10.1f}x"
    print(f"  {name:34s} cpu {cpu * 1e3:10.2f} ms  wall {wall * 1e3:10.2f} ms {ratio} {extra}")


# ------------------------------------------------------------------------------- (a) ProMP
N_BASIS_PROMP, T_VIA = 10, 0.6


def promp_demos(n_demos: int = 50, n_t: int = 200) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    t = np.linspace(0, 1, n_t)
    a, b = rng.normal(size=(n_demos, 1)), rng.normal(size=(n_demos, 1))
    y = np.stack([np.sin(2 * t) * (1 + 0.2 * a) + 0.1 * b,
                  t * (1 + 0.3 * b) - 0.2 * a * t**2], -1)
    return t, y + 0.01 * rng.normal(size=y.shape)


def bench_promp(repeat: int, n_demos: int, n_t: int) -> None:
    print(f"(a) ProMP: fit {n_demos} demos + condition on a via-point + 1,000 samples "
          f"(T = {n_t}, 2-D)")
    t, y = promp_demos(n_demos, n_t)
    dt = float(t[1] - t[0])
    y_via, std = np.array([0.6, 0.5]), 0.01
    g = torch.Generator().manual_seed(0)
    yt = torch.as_tensor(y)

    def ours():
        p = tm.ProMP(2, N_BASIS_PROMP).double().imitate(yt, dt, regularization=1e-12)
        c = p.condition(T_VIA, torch.as_tensor(y_via), std=std)
        return p, c, c.sample(1000, generator=g)

    from movement_primitives.promp import ProMP as MPProMP

    def movement_primitives():
        mp = MPProMP(n_dims=2, n_weights_per_dim=N_BASIS_PROMP)
        w = np.stack([mp.weights(t.copy(), y[m], lmbda=1e-12) for m in range(n_demos)])
        mp.from_weight_distribution(w.mean(0), np.cov(w, rowvar=False))
        c = mp.condition_position(y_via, y_cov=std**2 * np.eye(2), t=T_VIA, t_max=1.0)
        return mp, c, c.sample_trajectories(t.copy(), 1000, np.random.RandomState(0))

    from mp_pytorch.mp import MPFactory
    dc = 1.0 / (N_BASIS_PROMP - 1)
    width = -1.0 / (8.0 * N_BASIS_PROMP**2 * math.log(0.7))  # movement_primitives' basis
    args = dict(num_basis=N_BASIS_PROMP, basis_bandwidth_factor=dc**2 / width,
                num_basis_outside=0)

    def mp_pytorch():
        mp = MPFactory.init_mp(mp_type="promp", mp_args=args, num_dof=2, tau=1.0, dtype=F64)
        times = torch.as_tensor(t).expand(n_demos, -1)
        w = mp.learn_mp_params_from_trajs(times, yt, reg=1e-12)["params"]
        mean, cov = w.mean(0), torch.cov(w.T)
        # conditioning written out (mp_pytorch has none): H = e_d kron phi(t_via)
        phi = mp.basis_gn.basis(torch.tensor([T_VIA], dtype=F64))[0]
        h = torch.kron(torch.eye(2, dtype=F64), phi[None])
        s = h @ cov @ h.T + std**2 * torch.eye(2, dtype=F64)
        k = torch.linalg.solve(s, h @ cov).T
        mean_c = mean + k @ (torch.as_tensor(y_via) - h @ mean)
        cov_c = cov - k @ h @ cov
        low = torch.linalg.cholesky(cov_c + 1e-10 * torch.eye(cov_c.shape[0], dtype=F64))
        smp = mp.sample_trajectories(times=torch.as_tensor(t), params=mean_c, params_L=low,
                                     num_smp=1000)
        return (mean, cov), (mean_c, cov_c), smp

    p, c, _ = ours()
    mp, mc, _ = movement_primitives()
    (pm, pc), (pmc, pcc), _ = mp_pytorch()
    d_fit = max(np.abs(p.weight_mean.numpy() - mp.weight_mean).max(),
                np.abs(p.weight_cov.numpy() - mp.weight_cov).max())
    d_cond = max(np.abs(c.weight_mean.numpy() - mc.weight_mean).max(),
                 np.abs(c.weight_cov.numpy() - mc.weight_cov).max())
    basis_mp = mp._rbfs_1d_sequence(t.copy()).T
    basis_pt = MPFactory.init_mp(mp_type="promp", mp_args=args, num_dof=2, tau=1.0,
                                 dtype=F64).basis_gn.basis(torch.as_tensor(t)).numpy()
    d_basis_pt = np.abs(basis_pt - basis_mp).max()
    d_fit_pt = max((p.weight_mean - pm).abs().max().item(), (p.weight_cov - pc).abs().max().item())
    d_cond_pt = max((c.weight_mean - pmc).abs().max().item(),
                    (c.weight_cov - pcc).abs().max().item())
    print(f"  same basis as movement_primitives: max |mean - mean'|, |cov - cov'| of the fit "
          f"{d_fit:.1e}, of the conditioned ProMP {d_cond:.1e}")
    print(f"  mp_pytorch basis (bandwidth matched) differs by {d_basis_pt:.1e}; fit "
          f"{d_fit_pt:.1e}, conditioned {d_cond_pt:.1e}")
    cpu, wall = best(ours, repeat)
    row("torchmi ProMP", cpu, wall)
    for name, fn in (("movement_primitives ProMP", movement_primitives),
                     ("mp_pytorch ProMP", mp_pytorch)):
        c2, w2 = best(fn, repeat)
        print(f"  {name:34s} cpu {c2 * 1e3:10.2f} ms  wall {w2 * 1e3:10.2f} ms "
              f"{c2 / cpu:10.1f}x slower")


# ------------------------------------------------------------------------------ (b) ProDMP
N_ROLL, T_ROLL, DT_ROLL, N_BASIS_PRODMP = 1000, 500, 0.002, 10


def bench_prodmp(repeat: int) -> None:
    print("(b) ProDMP: 1,000 rollouts (positions + velocities), T = 500, 10 basis, 2-D")
    g = torch.Generator().manual_seed(1)
    p = tm.ProDMP(2, N_BASIS_PRODMP).double()
    a = torch.randn(2 * (N_BASIS_PRODMP + 1), 2 * (N_BASIS_PRODMP + 1), dtype=F64, generator=g)
    p.set_distribution(torch.randn(2 * (N_BASIS_PRODMP + 1), dtype=F64, generator=g),
                       0.1 * a @ a.T)
    theta = p.sample_weights(N_ROLL, generator=g)
    t = torch.arange(T_ROLL, dtype=F64) * DT_ROLL
    tau = float(t[-1])
    y0 = torch.tensor([0.3, -0.2], dtype=F64)

    p32, theta32, t32, y032 = p.float(), theta.float(), t.float(), y0.float()

    def ours():
        with torch.no_grad():
            return p32.rollout(theta32, t=t32, tau=tau, y0=y032)

    from mp_pytorch.mp import MPFactory
    args = dict(num_basis=N_BASIS_PRODMP, basis_bandwidth_factor=2, num_basis_outside=0,
                alpha=25, alpha_phase=2, dt=DT_ROLL, weights_scale=1, goal_scale=1)
    mp = MPFactory.init_mp(mp_type="prodmp", mp_args=args, num_dof=2, tau=tau)
    params = theta.float()
    times = t.float().expand(N_ROLL, -1)

    def theirs():
        with torch.no_grad():
            mp.update_inputs(times=times, params=params, init_time=torch.zeros(N_ROLL),
                             init_pos=y0.float().expand(N_ROLL, 2),
                             init_vel=torch.zeros(N_ROLL, 2))
            return mp.get_trajs(get_pos=True, get_vel=True)

    cpu, wall = best(ours, repeat)
    c2, w2 = best(theirs, repeat)
    m1, m2 = extra_memory_mb(ours), extra_memory_mb(theirs)
    row("torchmi ProDMP (float32, + ydd)", cpu, wall, extra=f"extra RSS {m1:7.1f} MB")
    print(f"  {'mp_pytorch ProDMP (float32)':34s} cpu {c2 * 1e3:10.2f} ms  wall "
          f"{w2 * 1e3:10.2f} ms {c2 / cpu:10.1f}x slower extra RSS {m2:7.1f} MB")
    # accuracy of one rollout against DOP853
    from scipy.integrate import solve_ivp
    w = theta[0].view(2, -1).numpy()
    ax, az, bz = p.phase.alpha_x, p.alpha_z, p.beta_z
    centres, widths = p.basis.centres.numpy(), p.basis.widths.numpy()

    def rhs(tt, x):
        phase = np.exp(-ax * tt / tau)
        psi = np.exp(-widths * (phase - centres) ** 2)
        f = az * bz * phase * (w[:, :-1] @ (psi / psi.sum()))
        return np.concatenate([x[2:], (az * (bz * (w[:, -1] - x[:2]) - tau * x[2:]) + f)
                               / tau**2])

    sol = solve_ivp(rhs, (0, tau), np.concatenate([y0.numpy(), np.zeros(2)]), t_eval=t.numpy(),
                    rtol=1e-12, atol=1e-13, method="DOP853")
    p = p.double()
    with torch.no_grad():
        y64 = p.rollout(theta[:1], t=t, tau=tau, y0=y0).y[0].numpy()
    err = np.abs(y64 - sol.y[:2].T).max() / np.abs(sol.y[:2]).max()
    print(f"  torchmi ProDMP positions vs DOP853 (rtol 1e-12): max relative error {err:.1e}")


# ------------------------------------------------------------------------- (c) Cartesian DMP
T_CART, DT_CART, N_BASIS_CART = 1001, 0.001, 50


def pose_demo() -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0, 1, T_CART)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    pos = np.stack([s, 0.3 * np.sin(np.pi * s), s**2], -1)
    ang = np.stack([0.4 * np.sin(np.pi * s), 1.2 * s, 0.3 * s**2], -1)  # changing axis
    q = Q.exp(torch.as_tensor(0.5 * ang)).numpy()
    return t, np.concatenate([pos, q], -1)


def orientation_rmse(q: np.ndarray, ref: np.ndarray) -> float:
    err = Q.rotation_error(torch.as_tensor(ref), torch.as_tensor(q)).norm(dim=-1)
    return float(err.pow(2).mean().sqrt())


def bench_cartesian(n_loop: int, repeat: int) -> None:
    print("(c) Cartesian DMP: imitate a pose demo (T = 1001, 50 basis) and 1,000 rollouts")
    from movement_primitives.dmp import CartesianDMP as MPCartesian
    t, y = pose_demo()
    rng = np.random.default_rng(2)
    qg = rng.normal(size=(N_ROLL, 4))
    qg /= np.linalg.norm(qg, axis=-1, keepdims=True)
    goals = np.concatenate([y[-1, :3] + rng.uniform(-0.5, 0.5, size=(N_ROLL, 3)), qg], -1)

    ours = tm.CartesianDMP(N_BASIS_CART).double()
    yt = torch.as_tensor(y)
    fit_cpu, fit_wall = best(lambda: ours.imitate(yt, DT_CART), repeat)
    with torch.no_grad():
        rep = ours.rollout()
    e_pos = float(np.sqrt(((rep.y.numpy() - y[:, :3]) ** 2).mean()))
    e_rot = orientation_rmse(rep.q.numpy(), y[:, 3:])

    mp = MPCartesian(execution_time=1.0, dt=DT_CART, n_weights_per_dim=N_BASIS_CART,
                     int_dt=DT_CART)
    mfit_cpu, mfit_wall = best(lambda: mp.imitate(t, y), repeat)
    _, yr = mp.open_loop()
    m_pos = float(np.sqrt(((yr[:, :3] - y[:, :3]) ** 2).mean()))
    m_rot = orientation_rmse(yr[:, 3:], y[:, 3:])
    print(f"  reproduction error   torchmi: position {e_pos:.2e} m, orientation {e_rot:.2e} rad"
          f" | movement_primitives: position {m_pos:.2e} m, orientation {m_rot:.2e} rad")
    row("torchmi imitate", fit_cpu, fit_wall)
    print(f"  {'movement_primitives imitate':34s} cpu {mfit_cpu * 1e3:10.2f} ms  wall "
          f"{mfit_wall * 1e3:10.2f} ms {mfit_cpu / fit_cpu:10.1f}x slower")

    gt = torch.as_tensor(goals)

    def batched():
        with torch.no_grad():
            traj = ours.rollout(goal=gt)
            return traj.y, traj.q  # the poses (velocities are computed on access)

    def looped():
        for k in range(n_loop):
            mp.configure(goal_y=goals[k])
            mp.open_loop()

    cpu, wall = best(batched, repeat)
    c2, w2 = best(looped, 1)
    scale = N_ROLL / n_loop
    row("torchmi 1,000 rollouts (batched)", cpu, wall)
    print(f"  {'movement_primitives (loop, scaled)':34s} cpu {c2 * scale * 1e3:10.2f} ms  wall "
          f"{w2 * scale * 1e3:10.2f} ms {c2 * scale / cpu:10.1f}x slower "
          f"(timed on {n_loop} rollouts)")
    with torch.no_grad():
        q = ours.rollout(goal=gt, n_steps=3 * (T_CART - 1) + 1).q
    err = Q.rotation_error(torch.as_tensor(qg), q[:, -1]).norm(dim=-1).max()
    print(f"  torchmi: max | |q| - 1 | = {float((q.norm(dim=-1) - 1).abs().max()):.1e}, "
          f"orientation error to 1,000 random goals at 3 tau {float(err):.1e} rad")


# ------------------------------------------------------------------------ (d) coupling terms
def bench_coupling(n_eval: int) -> None:
    print(f"(d) obstacle scene, {n_eval} held-out throws, untrained catching MoMP")
    from torchmi.robot import path_length
    world = tm.BallPhysics()
    arm, obstacles, momp = tm.default_arm(), tm.obstacle_scene(), tm.catching_momp()
    rows = [("no help", {}), ("imagined pre-selection", {"preselect": True})]
    for kind in ("potential", "steering"):
        avoid = tm.ObstacleAvoidance(obstacles, kind=kind)
        rows.append((f"{kind} coupling", {"coupling": avoid}))
        rows.append((f"{kind} coupling + pre-selection", {"coupling": avoid, "preselect": True}))
    # the links' repulsion through the IK (gain tuned on throws of seed 21, not used here)
    arm_avoid = tm.ArmObstacleAvoidance(arm, obstacles)
    rows.append(("arm-link coupling", {"coupling": arm_avoid}))
    rows.append(("arm-link coupling + pre-selection", {"coupling": arm_avoid, "preselect": True}))
    for seed in (11, 12):
        balls = world.throw(n_eval, generator=torch.Generator().manual_seed(seed))
        print(f"  throws seed {seed}")
        for name, kw in rows:
            task = tm.CatchingTask(arm, world, obstacles=obstacles, **kw)
            c = time.process_time()
            _, info = task.run(momp, n_eval, balls=balls)
            cpu = time.process_time() - c
            ok = info.catchable
            lengths = path_length(info.movement)[ok]
            print(f"    {name:34s} success {info.success_rate():.3f}  collided "
                  f"{float(info.collided[ok].double().mean()):.3f}  mean path "
                  f"{float(lengths.mean()):.3f} m  cpu {cpu:5.1f} s")


# --------------------------------------------------------- (e) final velocity in the task
def bench_final_velocity(n_eval: int, n_practice: int) -> None:
    print(f"(e) soft catch: final-velocity MoMP vs the ordinary MoMP, {n_eval} held-out throws "
          f"per seed, untrained and after {n_practice} PoWER trials")
    world, arm = tm.BallPhysics(), tm.default_arm()
    evals = [world.throw(n_eval, generator=torch.Generator().manual_seed(s)) for s in (11, 12)]
    rows = [("ordinary MoMP (feature-scaled DMPs)", {}, {}),
            ("FinalVelocityDMP MoMP, velocity_match 0", {"final_velocity": True},
             {"velocity_match": 0.0})]
    rows += [(f"FinalVelocityDMP MoMP, velocity_match {f:g}", {"final_velocity": True},
              {"velocity_match": f}) for f in (0.25, 0.5, 0.75, 1.0)]
    for name, momp_kw, task_kw in rows:
        task = tm.CatchingTask(arm, world, **task_kw)
        momp = tm.catching_momp(**momp_kw)
        cells = []
        for stage in ("untrained", "practised"):
            if stage == "practised":
                task.practice(momp, n_practice, generator=torch.Generator().manual_seed(5))
            succ, rel = [], []
            for balls in evals:
                _, info = task.run(momp, n_eval, balls=balls)
                ok = info.catchable
                succ.append(info.success_rate())
                rel.append(float((info.hand_velocity - info.ball_velocity)[ok].norm(dim=-1)
                                 .mean()))
            cells.append(f"success {np.mean(succ):.3f} rel. speed {np.mean(rel):4.2f} m/s")
        print(f"  {name:42s} untrained: {cells[0]} | practised: {cells[1]}")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer repeats and throws")
    args = parser.parse_args()
    repeat = 1 if args.quick else 3
    # the small ProMP call takes milliseconds: a scheduler tick on a shared machine is a large
    # part of one call, so its best is taken over more calls (for every library alike)
    small = 3 if args.quick else 20
    print(f"torch {torch.__version__}, 1 thread; times: best of {repeat} after a warm-up "
          f"(the small ProMP: best of {small})\n")
    bench_promp(small, 50, 200)
    bench_promp(repeat, 200, 1000)
    bench_prodmp(repeat)
    bench_cartesian(5 if args.quick else 20, repeat)
    bench_coupling(100 if args.quick else 500)
    bench_final_velocity(100 if args.quick else 500, 100 if args.quick else 300)


if __name__ == "__main__":
    main()
