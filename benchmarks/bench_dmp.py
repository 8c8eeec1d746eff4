"""Benchmark torchmi.dmp against movement_primitives, pydmps and mp_pytorch (DMP, ProDMP).

Run: ``python benchmarks/bench_dmp.py [--quick]``. One process, one thread; CPU time
(``time.process_time``) is the figure to trust on a shared machine, wall time is printed beside it.
Tasks: (a) imitate one 2-D demo, T = 1000, 50 basis functions; (b) reproduction RMSE on the
rest-to-rest and the non-rest demo, and the goal error at the end of the demo's duration; (c) 1,000
rollouts to 1,000 goals, T = 500, dt = 0.002 (batched where a library can, a loop where it cannot;
looped peers are timed on a subset and scaled), forward+backward where a library has autograd;
(d) extra peak memory (RSS) during (c), measured in a forked child.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import resource  # noqa: E402
import warnings  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from bench_robot import best  # noqa: E402  (run as a script from the repo root)

import torchmi as tm  # noqa: E402
from torchmi.dmp.examples import minimum_jerk_demo, nonrest_demo  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore")

N_BASIS, T_DEMO = 50, 1000
N_ROLL, T_ROLL, DT_ROLL = 1000, 500, 0.002


def extra_memory_mb(fn: Callable[[], object]) -> float:
    """Peak RSS growth (MB) of one call of ``fn`` in a forked child."""
    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(read)
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        fn()
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        os.write(write, str((after - before) / 1024.0).encode())
        os._exit(0)
    os.close(write)
    value = float(os.read(read, 64).decode() or "nan")
    os.waitpid(pid, 0)
    return value


def demo(kind: str) -> tuple[np.ndarray, np.ndarray]:
    t, y = (minimum_jerk_demo if kind == "rest" else nonrest_demo)(T_DEMO, dtype=torch.float64)
    return t.numpy(), y.numpy()


def goals() -> np.ndarray:
    rng = np.random.default_rng(0)
    _, y = demo("rest")
    return y[-1] + rng.uniform(-1.0, 1.0, size=(N_ROLL, 2))


def rmse(a: np.ndarray, b: np.ndarray, frac: float = 1.0) -> float:
    n = int(round(frac * len(b)))
    return float(np.sqrt(np.mean((np.asarray(a)[:n] - b[:n]) ** 2)))


# --------------------------------------------------------------------------- libraries
class Torchmi:
    name = "torchmi"

    def __init__(self) -> None:
        self.dmp = tm.DMP(2, N_BASIS)

    def imitate(self, t, y):
        self.dmp.imitate(torch.as_tensor(y, dtype=torch.float32), dt=float(t[1] - t[0]))

    def reproduce(self, t, y, yd0):
        self.imitate(t, y)
        return self.dmp.rollout(yd0=torch.as_tensor(yd0, dtype=torch.float32)).y.detach().numpy()

    def setup_rollouts(self, g):
        self.imitate(*demo("rest"))
        self.g = torch.as_tensor(g, dtype=torch.float32)

    def rollouts(self):
        return self.dmp.rollout(goal=self.g, tau=1.0, n_steps=T_ROLL, dt=DT_ROLL)

    def rollouts_backward(self):
        g = self.g.clone().requires_grad_()
        traj = self.dmp.rollout(goal=g, tau=1.0, n_steps=T_ROLL, dt=DT_ROLL)
        (traj.y.square().sum() + traj.yd.square().sum()).backward()


class TorchEuler(Torchmi):
    """A plain batched explicit-Euler loop over the same DMP equations (the issue's baseline)."""

    name = "torch Euler loop"
    reproduce = None

    def rollouts(self):
        d, g = self.dmp, self.g
        n = T_ROLL
        s = torch.arange(n) * DT_ROLL
        x = d.phase.value(s)
        f = (d.basis(x) * x[:, None]) @ d.weights.detach().T  # (T, D) learned term
        y = d.demo_y0.expand_as(g).clone()
        z = torch.zeros_like(g)
        amp = g - y
        ys = [y]
        for k in range(n - 1):
            dz = d.alpha_z * (d.beta_z * (g - y) - z) + amp * f[k]
            y, z = y + DT_ROLL * z, z + DT_ROLL * dz
            ys.append(y)
        return torch.stack(ys, -2)


class MovementPrimitives:
    name = "movement_primitives"
    loop_subset = 50

    def _dmp(self, dt):
        from movement_primitives.dmp import DMP
        return DMP(n_dims=2, execution_time=1.0, dt=dt, n_weights_per_dim=N_BASIS)

    def imitate(self, t, y):
        self.dmp = self._dmp(float(t[1] - t[0]))
        self.dmp.imitate(t, y)

    def reproduce(self, t, y, yd0):
        self.imitate(t, y)
        self.dmp.configure(start_y=y[0], start_yd=yd0, goal_y=y[-1])
        return self.dmp.open_loop()[1]

    def setup_rollouts(self, g):
        t, y = demo("rest")
        self.dmp = self._dmp(DT_ROLL)
        self.dmp.imitate(t, y)
        self.y0, self.g = y[0], g

    def rollouts(self):
        out = []
        for g in self.g[: self.loop_subset]:
            self.dmp.configure(start_y=self.y0, goal_y=g)
            out.append(self.dmp.open_loop()[1])
        return out


class PyDMPs:
    name = "pydmps"
    loop_subset = 50

    def _dmp(self, dt):
        from pydmps.dmp_discrete import DMPs_discrete
        return DMPs_discrete(n_dmps=2, n_bfs=N_BASIS, dt=dt, ay=np.full(2, 25.0))

    def imitate(self, t, y):
        self.dmp = self._dmp(float(t[1] - t[0]))
        self.dmp.imitate_path(y_des=y.T)

    def reproduce(self, t, y, yd0):
        self.imitate(t, y)
        self.dmp.reset_state()
        self.dmp.dy = np.array(yd0, dtype=float)
        n = len(t)
        out = [self.dmp.y.copy()]
        for _ in range(n - 1):
            out.append(self.dmp.step()[0].copy())
        return np.array(out)

    def setup_rollouts(self, g):
        t, y = demo("rest")
        self.dmp = self._dmp(DT_ROLL)
        self.dmp.imitate_path(y_des=y.T)
        self.g = g

    def rollouts(self):
        out = []
        for g in self.g[: self.loop_subset]:
            self.dmp.goal = g
            out.append(self.dmp.rollout(timesteps=T_ROLL)[0])
        return out


class MPPyTorch:
    """mp_pytorch's DMP (``kind="dmp"``, no imitation) or ProDMP (``kind="prodmp"``)."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.name = f"mp_pytorch {'ProDMP' if kind == 'prodmp' else 'DMP'}"
        if kind == "dmp":
            self.imitate = self.reproduce = None

    def _mp(self, dt):
        from mp_pytorch.mp import MPFactory
        args = dict(num_basis=N_BASIS, basis_bandwidth_factor=2, num_basis_outside=0, alpha=25,
                    alpha_phase=2, dt=dt, weights_scale=1, goal_scale=1)
        return MPFactory.init_mp(mp_type=self.kind, mp_args=args, num_dof=2, tau=1.0)

    def imitate(self, t, y):
        self.mp = self._mp(float(t[1] - t[0]))
        tt = torch.as_tensor(t, dtype=torch.float32)[None]
        ys = torch.as_tensor(y, dtype=torch.float32)[None]
        self.fit = self.mp.learn_mp_params_from_trajs(tt, ys)
        self.times = tt

    def reproduce(self, t, y, yd0):
        self.imitate(t, y)
        fit = self.fit
        self.mp.update_inputs(times=self.times, params=fit["params"], init_time=fit["init_time"],
                              init_pos=fit["init_pos"], init_vel=fit["init_vel"])
        return self.mp.get_traj_pos()[0].numpy()

    def setup_rollouts(self, g):
        n = len(g)
        t = np.arange(T_ROLL) * DT_ROLL
        self.mp = self._mp(DT_ROLL)
        _, y = demo("rest")
        if self.kind == "prodmp":
            tt = torch.as_tensor(t, dtype=torch.float32)[None]
            ys = torch.as_tensor(y[:: T_DEMO // T_ROLL][:T_ROLL], dtype=torch.float32)[None]
            params = self.mp.learn_mp_params_from_trajs(tt, ys)["params"]
        else:
            params = torch.zeros(1, 2 * (N_BASIS + 1))
        params = params.reshape(1, 2, N_BASIS + 1).repeat(n, 1, 1)
        params[:, :, -1] = torch.as_tensor(g, dtype=torch.float32)
        self.params = params.reshape(n, -1)
        self.times = torch.as_tensor(t, dtype=torch.float32).expand(n, T_ROLL)
        self.init_pos = torch.as_tensor(y[0], dtype=torch.float32).expand(n, 2)

    def _run(self, params):
        n = params.shape[0]
        self.mp.update_inputs(times=self.times, params=params, init_time=torch.zeros(n),
                              init_pos=self.init_pos, init_vel=torch.zeros(n, 2))
        return self.mp.get_trajs(get_pos=True, get_vel=True)

    def rollouts(self):
        return self._run(self.params)

    def rollouts_backward(self):
        p = self.params.clone().requires_grad_()
        out = self._run(p)
        (out["pos"].square().sum() + out["vel"].square().sum()).backward()


# --------------------------------------------------------------------------- main
def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    repeat = 2 if parser.parse_args().quick else 5
    libs = [Torchmi(), MovementPrimitives(), PyDMPs(), MPPyTorch("dmp"), MPPyTorch("prodmp"),
            TorchEuler()]
    rows = []
    g = goals()
    for lib in libs:
        row = {"library": lib.name}
        if getattr(lib, "imitate", None) is not None and not isinstance(lib, TorchEuler):
            row["a_cpu"], row["a_wall"] = best(lambda lib=lib: lib.imitate(*demo("rest")),
                                                  repeat)
        if getattr(lib, "reproduce", None) is not None:
            for kind in ("rest", "nonrest"):
                t, y = demo(kind)
                yd0 = np.gradient(y, t[1] - t[0], axis=0, edge_order=2)[0] if kind == "nonrest" \
                    else np.zeros(2)
                out = np.asarray(lib.reproduce(t, y, yd0))
                row[f"b_{kind}"] = rmse(out, y, 0.9 if kind == "nonrest" else 1.0)
                if kind == "rest":
                    row["b_goal"] = float(np.abs(out[len(y) - 1] - y[-1]).max())
        lib.setup_rollouts(g)
        scale = N_ROLL / getattr(lib, "loop_subset", N_ROLL)
        cpu, wall = best(lib.rollouts, 1 if scale > 1 else repeat)
        row["c_cpu"], row["c_wall"] = cpu * scale, wall * scale
        row["c_note"] = f"loop, {lib.loop_subset} timed x{scale:.0f}" if scale > 1 else "batched"
        if hasattr(lib, "rollouts_backward") and not isinstance(lib, TorchEuler):
            row["c_bwd_cpu"], _ = best(lib.rollouts_backward, repeat)
        if scale == 1:
            row["d_mb"] = extra_memory_mb(lib.rollouts)
        rows.append(row)
        print(f"done: {lib.name}", flush=True)

    out_mb = N_ROLL * T_ROLL * 2 * 4 * 3 / 2 ** 20
    ref = rows[0]

    def fmt(v, unit=""):
        return "n/a" if v is None else (f"{v * 1e3:.1f} ms" if unit == "s" else f"{v:.2e}")

    print(f"\n(a) imitate T={T_DEMO}, N={N_BASIS}; (b) RMSE rest-to-rest / non-rest first 90% "
          f"(demo's initial velocity passed), goal error at t=tau; (c) {N_ROLL} rollouts, "
          f"T={T_ROLL}, dt={DT_ROLL}; (d) extra peak RSS during (c) (output y,yd,ydd = "
          f"{out_mb:.1f} MB)\n")
    head = ("| library | (a) imitate CPU | (b) RMSE rest | (b) RMSE non-rest | (b) goal err | "
            "(c) rollouts CPU (wall) | ratio | (c) fwd+bwd CPU | ratio | (d) extra MB | (c) how |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for r in rows:
        ratio = r["c_cpu"] / ref["c_cpu"]
        bwd = r.get("c_bwd_cpu")
        bwd_ratio = f"{bwd / ref['c_bwd_cpu']:.0f}x" if bwd is not None else ""
        print(f"| {r['library']} | {fmt(r.get('a_cpu'), 's')} | {fmt(r.get('b_rest'))} | "
              f"{fmt(r.get('b_nonrest'))} | {fmt(r.get('b_goal'))} | "
              f"{r['c_cpu'] * 1e3:.1f} ms ({r['c_wall'] * 1e3:.1f}) | {ratio:.1f}x | "
              f"{fmt(bwd, 's')} | {bwd_ratio} | "
              f"{r.get('d_mb', float('nan')):.0f} | {r['c_note']} |")


if __name__ == "__main__":
    main()
