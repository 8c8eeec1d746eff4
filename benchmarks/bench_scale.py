"""Scale-out of EM: 1 vs 2 processes, streamed vs in memory, stepwise EM, and scikit-learn.

    python benchmarks/bench_scale.py [--n 4000000] [--k 16] [--iters 5] [--b-iters 30]

Every configuration runs in a fresh process (one torch thread each) that reads its data from the
same ``.npy`` files, starts from the same parameters (k-means++ on the first 200k points) and
runs ``--iters`` EM iterations of the 2-D -> 2-D wave (float64, K = ``--k``):

1. in memory, 1 process: ``fit_em`` on all N points;
2. in memory, 2 processes (gloo): ``fit_em(..., process_group=WORLD)``, each rank holding N/2;
3. streamed, 1 process: ``fit_em_stream`` over memory-mapped chunks (``--chunk`` rows);
4. stepwise EM, 1 process, one pass: held-out joint log-likelihood against (1)'s.

Printed: wall and CPU seconds per iteration (the 2-process wall time is the slower rank's), the
speed-up, and the peak resident memory of each process (``ru_maxrss``). Then single-process EM
against scikit-learn's GaussianMixture on bench_moe's (b) setting (100k points, K = 16, the same
initialisation). Timing needs a quiet machine: on a shared one the 2-process figure measures the
contention, not the method.
"""

from __future__ import annotations

import argparse
import os
import resource
import socket
import tempfile
import time
import warnings
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.distributed as dist  # noqa: E402
import torch.multiprocessing as mp  # noqa: E402

import torchmi as tm  # noqa: E402
from torchmi.moe.datasets import wave2d_data  # noqa: E402

F64 = torch.float64


def peak_mib() -> float:
    """Peak resident memory of this process (MiB): VmHWM, which, unlike ``ru_maxrss``, does not
    carry over the parent's peak into a spawned child on Linux."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def model_from(folder: Path, k: int) -> tm.MixtureOfExperts:
    m = tm.MixtureOfExperts(2, 2, k).double()
    m.load_state_dict(torch.load(folder / "start.pt", weights_only=True))
    return m


def read_rows(folder: Path, rows: slice) -> tuple[torch.Tensor, torch.Tensor]:
    x = np.load(folder / "x.npy", mmap_mode="r")[rows]
    t = np.load(folder / "t.npy", mmap_mode="r")[rows]
    return torch.from_numpy(np.array(x)), torch.from_numpy(np.array(t))


def _job(rank: int, kind: str, folder: str, k: int, iters: int, chunk: int, world: int,
         port: int, out: str) -> None:
    torch.set_num_threads(1)
    folder = Path(folder)
    group = None
    if world > 1:
        dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                                world_size=world)
        group = dist.group.WORLD
    n = np.load(folder / "x.npy", mmap_mode="r").shape[0]
    m = model_from(folder, k)
    result: dict = {}
    if kind in ("memory", "stepwise"):
        x, t = read_rows(folder, slice(rank * n // world, (rank + 1) * n // world))
    if kind == "memory":
        if group is not None:
            dist.barrier()
        c0, w0 = time.process_time(), time.perf_counter()
        hist = m.fit_em(x, t, n_iter=iters, tol=0, init=None, process_group=group)
        result.update(cpu=time.process_time() - c0, wall=time.perf_counter() - w0,
                      loglik=hist.loglik[-1])
    elif kind == "stream":
        chunks = tm.NpyChunks(folder / "x.npy", folder / "t.npy", chunk_size=chunk, dtype=F64,
                              process_group=group)
        c0, w0 = time.process_time(), time.perf_counter()
        hist = m.fit_em_stream(chunks, n_iter=iters, tol=0, init=None, process_group=group)
        result.update(cpu=time.process_time() - c0, wall=time.perf_counter() - w0,
                      loglik=hist.loglik[-1])
    elif kind == "stepwise":
        chunks = tm.NpyChunks(folder / "x.npy", folder / "t.npy", chunk_size=chunk, dtype=F64)
        c0, w0 = time.process_time(), time.perf_counter()
        m.fit_em_stream(chunks, n_iter=1, init=None, method="stepwise")
        result.update(cpu=time.process_time() - c0, wall=time.perf_counter() - w0)
    if kind in ("memory", "stepwise") and rank == 0:
        xh, th = read_rows(folder / "held", slice(None))
        result["held_out"] = float(m.joint_log_prob(xh, th).detach().mean())
    result["peak_mib"] = peak_mib()
    torch.save(result, f"{out}.{kind}.{world}.{rank}")
    if group is not None:
        dist.destroy_process_group()


def run(kind: str, folder: Path, args, world: int = 1) -> list[dict]:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    out = str(folder / "result")
    mp.spawn(_job, args=(kind, str(folder), args.k, args.iters, args.chunk, world, port, out),
             nprocs=world, join=True)
    return [torch.load(f"{out}.{kind}.{world}.{r}", weights_only=True) for r in range(world)]


def write_data(folder: Path, n: int, k: int) -> None:
    x, t, _ = wave2d_data(n, generator=torch.Generator().manual_seed(0), dtype=F64)
    tm.save_npy_chunks(x, t, folder)
    xh, th, _ = wave2d_data(100_000, generator=torch.Generator().manual_seed(1), dtype=F64)
    tm.save_npy_chunks(xh, th, folder / "held")
    m = tm.MixtureOfExperts(2, 2, k).double()
    m.initialize(x[:200_000], t[:200_000], "kmeans", generator=torch.Generator().manual_seed(0))
    torch.save(m.state_dict(), folder / "start.pt")


def scale(args) -> None:
    with tempfile.TemporaryDirectory(prefix="bench_scale_") as tmp:
        folder = Path(tmp)
        write_data(folder, args.n, args.k)
        one = run("memory", folder, args)[0]
        two = run("memory", folder, args, world=2)
        stream = run("stream", folder, args)[0]
        step = run("stepwise", folder, args)[0]
    it = args.iters
    print(f"EM on {args.n:,} points, K = {args.k}, 2-D -> 2-D, float64, {it} iterations, "
          f"one torch thread per process")
    print(f"{'configuration':<34} {'wall s/iter':>11} {'CPU s/iter':>11} {'speed-up':>9} "
          f"{'peak MiB/process':>17}")
    rows = [("in memory, 1 process", one["wall"], one["cpu"], [one["peak_mib"]]),
            ("in memory, 2 processes (gloo)", max(r["wall"] for r in two),
             max(r["cpu"] for r in two), [r["peak_mib"] for r in two]),
            (f"streamed exact, 1 process ({args.chunk} rows/chunk)", stream["wall"],
             stream["cpu"], [stream["peak_mib"]])]
    for name, wall, cpu, peaks in rows:
        print(f"{name:<34} {wall / it:>11.3f} {cpu / it:>11.3f} "
              f"{one['wall'] / wall:>8.2f}x {' / '.join(f'{p:.0f}' for p in peaks):>17}")
    print(f"2-process fit equals 1-process: final log-likelihood {two[0]['loglik']:.12f} vs "
          f"{one['loglik']:.12f}; streamed {stream['loglik']:.12f}")
    print(f"stepwise EM, one pass ({args.chunk} rows/chunk, {step['wall']:.1f} s wall): held-out "
          f"joint log-likelihood {step['held_out']:.4f} vs exact EM after {it} iterations "
          f"{one['held_out']:.4f} (peak {step['peak_mib']:.0f} MiB)")


def versus_sklearn(args) -> None:
    """bench_moe's (b) rows for torchmi and scikit-learn (the same start: bench_moe's
    ``joint_params`` of the initial mixture)."""
    import sys

    from sklearn.mixture import GaussianMixture

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_moe import joint_params

    torch.set_num_threads(1)   # after bench_moe's imports (pomegranate/numba resets it)
    x, t, _ = wave2d_data(100_000, generator=torch.Generator().manual_seed(0), dtype=F64)
    m = tm.MixtureOfExperts(2, 2, 16).double()
    m.initialize(x, t, "kmeans", generator=torch.Generator().manual_seed(0))
    state = {k: v.clone() for k, v in m.state_dict().items()}
    w0, mean0, cov0 = joint_params(m)
    z = torch.cat([x, t], 1).numpy()
    it, best = args.b_iters, {"torchmi": float("inf"), "scikit-learn": float("inf")}
    for _ in range(3):
        m.load_state_dict(state)
        c0 = time.process_time()
        m.fit_em(x, t, n_iter=it, tol=0, init=None)
        best["torchmi"] = min(best["torchmi"], time.process_time() - c0)
        gm = GaussianMixture(16, covariance_type="full", max_iter=it, tol=0.0, reg_covar=1e-6,
                             weights_init=w0.numpy(), means_init=mean0.numpy(),
                             precisions_init=torch.linalg.inv(cov0).numpy())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            c0 = time.process_time()
            gm.fit(z)
            best["scikit-learn"] = min(best["scikit-learn"], time.process_time() - c0)
    print(f"\nbench_moe (b) setting: 100,000 points, K = 16, {it} EM iterations, best of 3, CPU "
          f"seconds per iteration, one thread (goal for torchmi: <= 0.02)")
    for name, cpu in best.items():
        print(f"  {name:<14} {cpu / it:.4f} s/iter  ({cpu / best['torchmi']:.2f}x torchmi)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--n", type=int, default=4_000_000)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--iters", type=int, default=5)
    parser.add_argument("--chunk", type=int, default=1 << 16)
    parser.add_argument("--b-iters", type=int, default=30)
    parser.add_argument("--skip-sklearn", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    scale(args)
    if not args.skip_sklearn:
        versus_sklearn(args)


if __name__ == "__main__":
    main()
