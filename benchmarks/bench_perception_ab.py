"""Perception speed, old vs new in one process (issue 12): ``CatchingTask(predictor=wm)
.predict_catch`` on 1,000 throws from 0.25 s of flight (drag 0.05, spin std 0.1 1/s, 2 mm noise,
gray box fitted on 40 flights), this checkout against the ``torchmi`` of a git revision.

Run: ``python benchmarks/bench_perception_ab.py [REV]`` (default ``b2fcbad``, main before the
fast path; one thread, process CPU time, best of 3 per round, rounds alternate). The revision's
package is extracted with ``git archive`` into a temporary folder and imported as
``torchmi_base``; both predict from the same state dict and the same throws.
"""

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

import torchmi as tm  # noqa: E402


def base_package(rev: str) -> Path:
    out = Path(tempfile.mkdtemp(prefix="torchmi_base_"))
    root = Path(__file__).resolve().parents[1]
    tar = subprocess.run(["git", "-C", str(root), "archive", rev, "torchmi"], check=True,
                         capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(out)], input=tar, check=True)
    (out / "torchmi").rename(out / "torchmi_base")
    return out


def best(fn, repeats=3) -> float:
    out = float("inf")
    for _ in range(repeats):
        c = time.process_time()
        fn()
        out = min(out, time.process_time() - c)
    return out


def main(rev: str = "b2fcbad", rounds: int = 4) -> None:
    torch.set_num_threads(1)
    sys.path.insert(0, str(base_package(rev)))
    import torchmi_base as tb

    g = torch.Generator().manual_seed(3)
    sim = tm.BallPhysics(drag=0.05, spin_std=0.1, noise_std=0.002)
    train, test = sim.throw(40, generator=g), sim.throw(1000, generator=g)
    wm = tm.WorldModel().fit(train)
    old_wm = tb.WorldModel()
    old_wm.load_state_dict(wm.state_dict())
    new = tm.CatchingTask(tm.default_arm(), sim, predictor=wm)
    old = tb.CatchingTask(tb.default_arm(), tb.BallPhysics(drag=0.05, spin_std=0.1,
                                                           noise_std=0.002), predictor=old_wm)
    old_test = tb.BallTrajectories(test.t, test.pos, mask=test.mask, vel=test.vel,
                                   spin=test.spin)
    p_old, p_new = old.predict_catch(old_test), new.predict_catch(test)
    ok = p_new[2]
    diff = (p_old[0] - p_new[0])[ok].norm(dim=-1)
    print(f"flags equal: {bool((p_old[2] == p_new[2]).all())}; catch points differ by median "
          f"{float(diff.median()):.2e} m, max {float(diff.max()):.2e} m")
    t_old, t_new = [], []
    for _ in range(rounds):
        t_old.append(best(lambda: old.predict_catch(old_test)))
        t_new.append(best(lambda: new.predict_catch(test)))
    print(f"predict_catch CPU s, {rev}: " + " ".join(f"{x:.3f}" for x in t_old))
    print("predict_catch CPU s, this checkout: " + " ".join(f"{x:.3f}" for x in t_new))
    print(f"speed-up (best of each): {min(t_old) / min(t_new):.2f}x")


if __name__ == "__main__":
    main(*sys.argv[1:2])
