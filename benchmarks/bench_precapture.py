"""Pre-capture perception (issue 12): the seed's free quadratic, the known-gravity regression
(``tm.BallRegression(gravity=9.81)``) and a candidate, known gravity with a per-throw quadratic
drag coefficient fitted and bounded, over the family drag 0-0.12 1/m, capture noise 1-3 mm,
0.25 s of flight seen (no spin; 400 throws per cell, the default arm's plane and catchable
throws; medians, 90th percentiles and maxima of the catch-point error in cm).

The candidate (only here, not in the library): ``p = p0 + v0 t + g t^2 / 2 - k D(t)`` with
``D = int int |v| v`` along the current flight, linear least squares in ``(p0, v0, k)``, ``k``
clamped to ``[0, 0.3]`` and ``(p0, v0)`` refitted with it, twice; predicted by RK4 of
``g - k |v| v``.

Run: ``python benchmarks/bench_precapture.py`` (one thread, ~1 min).
"""

import torch

import torchmi as tm


def drag_fit(t: torch.Tensor, pos: torch.Tensor, g: float = 9.81, k_max: float = 0.3,
             rounds: int = 2) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Known gravity and a bounded drag coefficient per throw: ``t (T,)``, ``pos (B, T, 3)`` ->
    ``p0, v0 (B, 3)``, ``k (B,)``."""
    B, T = pos.shape[:2]
    gv = pos.new_tensor([0.0, 0.0, -g])
    reg = tm.BallRegression(gravity=g).fit(t, pos)
    zero = pos.new_zeros(B, 1)
    p0, v0, k = reg.predict(zero)[:, 0], reg.velocity(zero)[:, 0], pos.new_zeros(B)
    fine = torch.linspace(0, float(t.max()), 201, dtype=pos.dtype)
    h = float(fine[1] - fine[0])
    idx = (t / h).round().long().clamp(0, 200)
    y = (pos - 0.5 * gv * t[:, None] ** 2).reshape(B, 3 * T, 1)
    A = pos.new_zeros(B, T, 3, 7)
    for c in range(3):
        A[:, :, c, c], A[:, :, c, 3 + c] = 1.0, t
    for _ in range(rounds):
        v, vs = v0, [v0]
        for _ in range(200):  # the current flight's velocity (explicit Euler on a fine grid)
            v = v + h * (gv - k[:, None] * v.norm(dim=-1, keepdim=True) * v)
            vs.append(v)
        f = torch.stack(vs, 1)
        f = f.norm(dim=-1, keepdim=True) * f
        i1 = torch.cumsum(0.5 * h * (f[:, 1:] + f[:, :-1]), 1)
        i1 = torch.cat([torch.zeros_like(f[:, :1]), i1], 1)
        i2 = torch.cat([torch.zeros_like(f[:, :1]),
                        torch.cumsum(0.5 * h * (i1[:, 1:] + i1[:, :-1]), 1)], 1)
        D = i2[:, idx].reshape(B, 3 * T, 1)
        A[..., 6] = -D.view(B, T, 3)
        M = A.reshape(B, 3 * T, 7)
        k = torch.linalg.lstsq(M, y).solution[:, 6, 0].clamp(0.0, k_max)
        sol = torch.linalg.lstsq(M[..., :6], y + k[:, None, None] * D).solution[..., 0]
        p0, v0 = sol[:, :3], sol[:, 3:]
    return p0, v0, k


def fly(p0, v0, k, t_q, g: float = 9.81) -> torch.Tensor:
    """RK4 of ``g - k |v| v`` from ``(p0, v0)`` on the uniform grid ``t_q`` -> ``(B, Tq, 3)``."""
    gv = p0.new_tensor([0.0, 0.0, -g])
    dt = float(t_q[1] - t_q[0])

    def f(x):
        v = x[:, 3:]
        return torch.cat([v, gv - k[:, None] * v.norm(dim=-1, keepdim=True) * v], -1)

    x, out = torch.cat([p0, v0], -1), []
    for _ in range(len(t_q)):
        out.append(x)
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + f(x + dt * k3))
    return torch.stack(out, 1)[..., :3]


def main() -> None:
    torch.set_num_threads(1)
    arm = tm.default_arm()
    t_q = torch.arange(0.0, 2.0, 0.005, dtype=torch.float64)
    print("| drag (1/m) | noise (mm) | free quadratic (seed) | known g | known g + bounded drag |")
    print("|---|---|---|---|---|")
    for drag in (0.0, 0.02, 0.05, 0.08, 0.12):
        for noise in (0.001, 0.002, 0.003):
            physics = tm.BallPhysics(drag=drag, noise_std=noise, dtype=torch.float64)
            balls = physics.throw(400, generator=torch.Generator().manual_seed(11))
            task = tm.CatchingTask(arm, physics)
            p_true, _, catchable = task.true_catch(balls)
            obs = balls.head(26)
            t = obs.times[0]
            cells = []
            for pred in (tm.BallRegression().fit(t, obs.pos).predict(t_q),
                         tm.BallRegression(gravity=9.81).fit(t, obs.pos).predict(t_q),
                         fly(*drag_fit(t, obs.pos), t_q)):
                cp = tm.catch_point(t_q, pred, **task._plane())
                err = (cp.point[:, [0, 2]] - p_true).norm(dim=-1)
                err = torch.where(cp.crossed, err, torch.full_like(err, float("inf")))[catchable]
                med, p90, top = (float(x) * 100 for x in (err.median(), err.quantile(0.9),
                                                          err.max()))
                cells.append(f"{med:.2f} / {p90:.1f} / {top:.1f}")
            print(f"| {drag:g} | {noise * 1000:g} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
