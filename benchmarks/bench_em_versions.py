"""EM speed of this checkout against another checkout of torchmi, in one process.

    git worktree add /tmp/torchmi_base COMMIT        # the version to compare against
    python benchmarks/bench_em_versions.py /tmp/torchmi_base [--iters 20] [--rounds 6]

bench_moe's (b) setting (the 2-D wave, N = ``--n`` points, K = 16, float64, one torch thread,
the same k-means++ start): both versions run ``fit_em`` ``--rounds`` times, alternating which
goes first, so that both see the same load. Printed: CPU seconds per iteration (best and
median), their ratio, and how far the two fits differ (parameters, log-likelihood histories).
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import time
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import torch  # noqa: E402

import torchmi as tm  # noqa: E402
from torchmi.moe.datasets import wave2d_data  # noqa: E402


def load_other(root: Path):
    """``root/torchmi`` imported as the package ``torchmi_other`` (its own modules)."""
    spec = importlib.util.spec_from_file_location(
        "torchmi_other", root / "torchmi" / "__init__.py",
        submodule_search_locations=[str(root / "torchmi")])
    module = importlib.util.module_from_spec(spec)
    sys.modules["torchmi_other"] = module
    spec.loader.exec_module(module)
    return module


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("baseline", type=Path, help="a checkout of torchmi to compare against")
    parser.add_argument("--n", type=int, default=100_000)
    parser.add_argument("--k", type=int, default=16)
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=6)
    args = parser.parse_args()
    torch.set_num_threads(1)
    libs = {"baseline": load_other(args.baseline.resolve()), "this": tm}
    x, t, _ = wave2d_data(args.n, generator=torch.Generator().manual_seed(0),
                          dtype=torch.float64)
    start = tm.MixtureOfExperts(2, 2, args.k).double()
    start.initialize(x, t, "kmeans", generator=torch.Generator().manual_seed(0))
    state = {k: v.clone() for k, v in start.state_dict().items()}
    seconds: dict[str, list[float]] = {name: [] for name in libs}
    fits = {}
    for r in range(args.rounds):
        for name in (("baseline", "this") if r % 2 == 0 else ("this", "baseline")):
            m = libs[name].MixtureOfExperts(2, 2, args.k).double()
            m.load_state_dict(state)
            c0 = time.process_time()
            hist = m.fit_em(x, t, n_iter=args.iters, tol=0, init=None)
            seconds[name].append((time.process_time() - c0) / args.iters)
            fits[name] = (m, hist)
    print(f"fit_em, N = {args.n:,}, K = {args.k}, {args.iters} iterations x {args.rounds} "
          f"rounds, CPU s/iter (one thread); this: {tm.__file__}, baseline: {args.baseline}")
    best = {name: min(v) for name, v in seconds.items()}
    median = {name: sorted(v)[len(v) // 2] for name, v in seconds.items()}
    for name, v in seconds.items():
        print(f"  {name:<9} best {best[name]:.4f}  median {median[name]:.4f}  "
              f"all {' '.join(f'{s:.4f}' for s in v)}")
    print(f"  baseline / this: {best['baseline'] / best['this']:.2f}x (best), "
          f"{median['baseline'] / median['this']:.2f}x (median)")
    (mb, hb), (mt, ht) = fits["baseline"], fits["this"]
    rel = max(float((a - b).abs().max() / a.abs().max())
              for a, b in zip(mb.state_dict().values(), mt.state_dict().values(), strict=True))
    print(f"  largest relative parameter difference {rel:.1e}; log-likelihood histories differ "
          f"by at most {max(abs(a - b) for a, b in zip(hb.loglik, ht.loglik, strict=True)):.1e}")


if __name__ == "__main__":
    main()
