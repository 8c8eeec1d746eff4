"""Benchmark torchmi.robot: planar FK (+ backward) and the whole-arm collision check.

Peers, in one process: pytorch-kinematics' FK of the same chain (``arm.chain``, built from the
arm's URDF) and a plain vectorised numpy implementation of the same collision check.
Run: ``python benchmarks/bench_robot.py``. CPU time (``time.process_time``) is the figure to
trust on a shared machine; each measurement is the best of several repeats.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torchmi as tm  # noqa: E402

N_CONFIGS = 100_000
REPEATS = 7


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


# ----------------------------------------------------------------------------- numpy reference
def np_point_segment(c, a, b):
    ab = b - a
    t = np.clip(((c - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(c - (a + t[..., None] * ab), axis=-1)


def np_box_sdf(u, half):
    e = np.abs(u) - half
    return np.linalg.norm(np.maximum(e, 0.0), axis=-1) + np.minimum(e.max(-1), 0.0)


def np_box_segment(a, b, low, high):
    """Same exact min-sdf-along-segment as tm.Box.segment_distance, in numpy."""
    centre, half = (low + high) / 2, (high - low) / 2
    ua, ub = a[..., None, :] - centre, b[..., None, :] - centre
    h4 = np.concatenate((half, half), -1)
    fa = np.concatenate((ua, -ua), -1) - h4
    slope = np.concatenate((ub, -ub), -1) - h4 - fa
    i, j = [0, 0, 0, 1, 1, 2], [1, 2, 3, 2, 3, 3]
    den = slope[..., i] - slope[..., j]
    num = fa[..., j] - fa[..., i]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(den != 0, num / np.where(den != 0, den, 1.0), 0.0)
    t = np.concatenate((np.clip(t, 0, 1), np.zeros_like(t[..., :1]), np.ones_like(t[..., :1])), -1)
    inner = (fa[..., None, :] + t[..., None] * slope[..., None, :]).max(-1).min(-1)
    corners = half[:, None, :] * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=a.dtype)
    gap = np.minimum(np_box_sdf(ua, half), np_box_sdf(ub, half))
    gap = np.minimum(gap, np_point_segment(corners, ua[..., None, :], ub[..., None, :]).min(-1))
    return np.where(inner > 0, gap, inner)


def np_links(lengths, q):
    phi = np.cumsum(q, -1)
    steps = lengths[..., None] * np.stack((np.cos(phi), np.sin(phi)), -1)
    pos = np.cumsum(np.concatenate((np.zeros_like(steps[..., :1, :]), steps), -2), -2)
    return pos[..., :-1, :], pos[..., 1:, :]


def np_collides(lengths, q, centres, radii, low, high, link_radius=0.0):
    """Plain numpy: signed distances of every link to every obstacle, then ``<= 0``."""
    a, b = np_links(lengths, q)
    d_circ = np_point_segment(centres, a[..., None, :], b[..., None, :]) - radii
    d_box = np_box_segment(a, b, low, high)
    gap = np.concatenate((d_circ, d_box), -1) - link_radius
    return (gap <= 0).reshape(*gap.shape[:-3], -1).any(-1)


def np_collides_sat(lengths, q, centres, radii, low, high):
    """numpy port of torchmi's boolean path (squared distances, separating axes), thin links."""
    a, b = np_links(lengths, q)
    ax, az, bx, bz = a[..., 0:1], a[..., 1:2], b[..., 0:1], b[..., 1:2]
    abx, abz = bx - ax, bz - az
    acx, acz = centres[:, 0] - ax, centres[:, 1] - az
    t = np.clip((acx * abx + acz * abz) / np.maximum(abx * abx + abz * abz, 1e-300), 0, 1)
    dx, dz = acx - t * abx, acz - t * abz
    hit_c = (dx * dx + dz * dz <= radii * radii).reshape(*q.shape[:-2], -1).any(-1)
    c, h = (low + high) / 2, (high - low) / 2
    mx, mz = (ax + bx) / 2 - c[:, 0], (az + bz) / 2 - c[:, 1]
    adx, adz = np.abs(abx), np.abs(abz)
    hit_b = ((np.abs(mx) <= h[:, 0] + adx / 2) & (np.abs(mz) <= h[:, 1] + adz / 2)
             & (np.abs(abx * mz - abz * mx) <= adz * h[:, 0] + adx * h[:, 1]))
    return hit_c | hit_b.reshape(*q.shape[:-2], -1).any(-1)


# ---------------------------------------------------------------------------------- benchmarks
def bench_fk(dtype: torch.dtype) -> list[tuple[str, float, float]]:
    arm = tm.PlanarArm(torch.tensor([1.0, 0.8], dtype=dtype))
    chain = arm.chain
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(N_CONFIGS, 2, generator=g, dtype=dtype) * 2 - 1) * math.pi
    assert torch.allclose(chain.forward_kinematics(q).get_matrix()[:, [0, 2], 3], arm.fk(q),
                          atol=1e-5)

    def ours_fk():
        with torch.no_grad():
            arm.fk(q)

    def pk_fk():
        with torch.no_grad():
            chain.forward_kinematics(q).get_matrix()

    def ours_bwd():
        qg = q.clone().requires_grad_(True)
        arm.fk(qg).sum().backward()

    def pk_bwd():
        qg = q.clone().requires_grad_(True)
        chain.forward_kinematics(qg).get_matrix()[:, :3, 3].sum().backward()

    peer = "pytorch-kinematics"
    return [("FK", peer, *best(ours_fk), *best(pk_fk)),
            ("FK + backward", peer, *best(ours_bwd), *best(pk_bwd))]


def bench_collision(dtype: torch.dtype) -> list[tuple[str, float, float]]:
    arm = tm.PlanarArm(torch.tensor([1.0, 0.8], dtype=dtype))
    g = torch.Generator().manual_seed(1)
    # 10,000 trajectories of 10 steps in a small joint range, so that some collide and some don't
    q = torch.rand(10_000, N_CONFIGS // 10_000, 2, generator=g, dtype=dtype) * 0.4
    q = q + torch.rand(10_000, 1, 2, generator=g, dtype=dtype) * 2 * math.pi
    centres = torch.rand(5, 2, generator=g, dtype=dtype) * 3 - 1.5
    radii = torch.rand(5, generator=g, dtype=dtype) * 0.05 + 0.02
    low = torch.rand(5, 2, generator=g, dtype=dtype) * 3 - 1.5
    high = low + torch.rand(5, 2, generator=g, dtype=dtype) * 0.1 + 0.02
    scene = [tm.Circle(centres, radii), tm.Box(low, high)]
    args = [x.numpy() for x in (arm.link_lengths, q, centres, radii, low, high)]
    ours = tm.collides(arm, q, scene)
    assert np.array_equal(ours.numpy(), np_collides(*args)), "numpy reference disagrees"
    assert np.array_equal(ours.numpy(), np_collides_sat(*args)), "numpy SAT port disagrees"
    print(f"collision ({dtype}): {int(ours.sum())} of {ours.numel()} trajectories collide")

    def ours_fn():
        with torch.no_grad():
            tm.collides(arm, q, scene)

    mine = best(ours_fn, 5)
    return [("collides, 10 obstacles", "numpy (distances)", *mine,
             *best(lambda: np_collides(*args), 5)),
            ("collides, 10 obstacles", "numpy (same SAT)", *mine,
             *best(lambda: np_collides_sat(*args), 5))]


def main() -> None:
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, numpy {np.__version__}, 1 thread, "
          f"{N_CONFIGS:,} configurations of a 2-link arm, best of {REPEATS}")
    rows = []
    for dtype in (torch.float32, torch.float64):
        name = str(dtype).replace("torch.", "")
        rows += [(f"{r[0]} [{name}]", *r[1:]) for r in bench_fk(dtype) + bench_collision(dtype)]
    head = (f"| {'task':<32} | {'peer':<18} | {'torchmi cpu ms':>14} | {'peer cpu ms':>11} | "
            f"{'cpu ratio':>9} | {'torchmi wall ms':>15} | {'peer wall ms':>12} |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    for task, peer, oc, ow, pc, pw in rows:
        print(f"| {task:<32} | {peer:<18} | {oc * 1e3:>14.2f} | {pc * 1e3:>11.2f} | "
              f"{pc / oc:>8.1f}x | {ow * 1e3:>15.2f} | {pw * 1e3:>12.2f} |")


if __name__ == "__main__":
    main()
