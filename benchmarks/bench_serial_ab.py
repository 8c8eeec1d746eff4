"""The 1,000 imagined 3-D iiwa catches of ``bench_serial.py``, this checkout against the
``torchmi`` of a git revision, in one process (issue 20): same throws, same MoMP, rounds
alternating (the machine is shared), process CPU time of one thread.

Run: ``python benchmarks/bench_serial_ab.py [REV] [float32]`` (default ``main``; ``float32``
times this checkout with ``SerialCatchingTask(body_dtype=torch.float32)``). Prints whether the
two give the same catches (success flags, rewards, executed and reference joints), then per
round the episode, its IK path (``SerialArm.follow``) and its servo simulation
(``SerialDynamics.simulate``), each re-run on the inputs the episode gave them.
"""

import os
import sys
import time

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402
from bench_perception_ab import base_package  # noqa: E402  (run from the repo root)

import torchmi as tm  # noqa: E402

N, F64 = 1000, torch.float64


def setup(pkg, **task_kwargs):
    """The benchmark's episode in package ``pkg``, and the inputs its follow/simulate got."""
    g = torch.Generator().manual_seed(0)
    arm = pkg.SerialArm.iiwa()
    body = pkg.SerialDynamics.iiwa(arm)
    captured = pkg.BallPhysics(release=pkg.iiwa_release(), dtype=F64).throw(50, generator=g)
    mind = pkg.Imagination(pkg.WorldModel(kind="graybox").fit(captured), captured,
                           duration=1.5)
    task = pkg.SerialCatchingTask(arm, mind, body=body, **task_kwargs)
    momp = pkg.serial_catching_momp(task, captured)
    balls = mind.throw(N, generator=g)
    calls = {}
    follow, simulate = arm.follow, body.simulate

    def spy(name, fn):
        def wrapped(*args, **kwargs):
            calls[name] = (fn, args, kwargs)
            return fn(*args, **kwargs)
        return wrapped

    arm.follow, body.simulate = spy("follow", follow), spy("simulate", simulate)
    result = task.run(momp, N, balls=balls)
    del arm.follow, body.simulate
    return (lambda: task.run(momp, N, balls=balls)), calls, result


def cpu(fn) -> float:
    c = time.process_time()
    fn()
    return time.process_time() - c


def main(rev: str = "main", single: bool = False, rounds: int = 5) -> None:
    torch.set_num_threads(1)
    sys.path.insert(0, str(base_package(rev)))
    import torchmi_base as tb

    old = setup(tb)
    new = setup(tm, **({"body_dtype": torch.float32} if single else {}))
    (r0, i0), (r1, i1) = old[2], new[2]
    print(f"success equal on {float((i0.success == i1.success).double().mean()):.4f} of {N} "
          f"({int(i1.success.sum())} catches); rewards within "
          f"{float((r0 - r1).abs().max()):.2e}, executed joints within "
          f"{float((i0.q - i1.q).abs().max()):.2e} rad, references within "
          f"{float((i0.q_ref - i1.q_ref).abs().max()):.2e} rad")
    times = {}
    with torch.no_grad():
        for _ in range(rounds):
            for label, (run, calls, _) in ((rev, old), ("this checkout", new)):
                parts = [("episode", run)] + [
                    (name, lambda c=calls[name]: c[0](*c[1], **c[2]))
                    for name in ("follow", "simulate")]
                for part, fn in parts:
                    times.setdefault((label, part), []).append(cpu(fn))
    for (label, part), ts in times.items():
        print(f"{label:>14} {part:>8}: best {min(ts):.3f} s, median "
              f"{sorted(ts)[len(ts) // 2]:.3f} s  ({' '.join(f'{t:.3f}' for t in ts)})")


if __name__ == "__main__":
    main(*(sys.argv[1:2] or ["main"]), single="float32" in sys.argv[2:])
