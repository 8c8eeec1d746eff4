"""The Cramér-Rao bound on perception (issue 12): how close can any estimate of the catch point
from the first part of a flight come, beside the true model and the fitted gray box.

Run: ``python benchmarks/bench_perception_bound.py`` (one thread; ~1-2 min on a loaded 2-core
machine). Cells are medians over the 100 held-out throws of ``torchmi experiment perception``
(seed 0, catchable throws) in cm; the bound's median is that of ``|e|``, ``e ~ N(0, C_i)`` in the
catch plane, ``C_i`` the linearised Bayesian Cramér-Rao covariance of throw ``i``
(``WorldModel.catch_bound``).
"""

import torch

from torchmi.training.experiments import PERCEPTION_SETTINGS, perception_bound


def table(rows, graybox: bool) -> None:
    head = "| drag (1/m) | spin std (1/s) | Magnus p90 (m/s^2) | noise (mm) | window (s) | bound " \
           "(median / RMS) | true model |" + (" graybox, 40 flights |" if graybox else "")
    print("\n" + head)
    print("|" + "---|" * (head.count("|") - 1))
    for r in rows:
        cells = [f"{r['drag']:g}", f"{r['spin_std']:g}", f"{r['magnus_p90']:.1f}",
                 f"{r['noise_std'] * 1000:g}", f"{r['window']:g}",
                 f"{r['bound_median'] * 100:.2f} / {r['bound_rms'] * 100:.2f} cm",
                 f"{r['true_median'] * 100:.2f} cm"]
        if graybox:
            cells.append(f"{r['graybox_median'] * 100:.2f} cm")
        print("| " + " | ".join(cells) + " |")


def main() -> None:
    torch.set_num_threads(1)
    table(perception_bound(PERCEPTION_SETTINGS, graybox_flights=40), graybox=True)
    spins = [(0.05, s, 0.002) for s in (0.0, 0.01, 0.02, 0.03, 0.05, 0.1)]
    table(perception_bound(spins), graybox=False)
    table(perception_bound([(0.05, 0.1, 0.002), (0.05, 0.05, 0.002)],
                           windows=(0.25, 0.35, 0.45, 0.55)), graybox=False)


if __name__ == "__main__":
    main()
