"""Learned ball dynamics (the imagery simulator): gray-box physics or an ensemble of MLPs."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import torch
from torch import nn

from .._validation import (
    as_tensor,
    check_choice,
    check_finite,
    check_generator,
    check_int,
    check_last_dim,
    check_mask,
    check_ndim,
    check_positive,
    check_seconds,
)
from ..errors import NotFittedError, ShapeError
from ..history import FitHistory
from ._integrate import hermite, rk4
from .regression import BallRegression, _times_like
from .trajectories import BallTrajectories

_KINDS = ("graybox", "ensemble", "ballistic")


class WorldModel(nn.Module):
    """Ball dynamics ``p'' = a_theta(p, v)`` learned from observed positions.

    Kinds:
        ``"graybox"``: ``a = g_theta - k_theta |v| v + r_theta(p, v)`` with a learnable gravity
        vector, a learnable drag ``k >= 0`` and a small MLP residual ``r`` (zero at init).
        ``"ensemble"``: ``n_members`` probabilistic MLPs over normalised ``(p, v)``, each giving a
        mean acceleration and a (process-noise) variance (Chua et al. 2018, PETS); the members'
        spread is the epistemic uncertainty. ``rollout`` flies the members' mean acceleration.
        ``"ballistic"``: fixed ``g`` (``gravity``, along -z) and ``drag``; nothing is learned
        (the drag-free physics baseline).

    Every kind is integrated with RK4 at step ``dt`` and trained by gradient descent (L-BFGS)
    through differentiable multi-step rollouts of whole flights (single shooting from learnable
    per-throw initial states).

    Args:
        kind: ``"graybox"``, ``"ensemble"`` or ``"ballistic"``.
        dt: integration step in seconds (samples in between are Hermite-interpolated).
        hidden: width of the MLP layers (residual or ensemble members).
        n_members: ensemble size (``"ensemble"`` only).
        gravity: initial (graybox) or fixed (ballistic) gravity magnitude along -z, m/s^2.
        drag: initial (graybox) or fixed (ballistic) drag coefficient in 1/m.
        residual_scale: output scale of the graybox residual in m/s^2.
        seed: seed of the MLPs' initial weights (graybox residual, ensemble members).
    """

    #: longest flight (seconds) that predict/rollout integrate: a ball flight lasts seconds, so a
    #: longer horizon is a unit mistake (milliseconds) and would otherwise run for minutes
    MAX_HORIZON = 60.0

    def __init__(self, kind: str = "graybox", dt: float = 0.05, hidden: int = 32,
                 n_members: int = 5, gravity: float = 9.81, drag: float = 0.01,
                 residual_scale: float = 0.5, seed: int = 0) -> None:
        super().__init__()
        self.seed = check_int(seed, "seed", minimum=0)
        self.kind = check_choice(kind, "kind", _KINDS)
        self.dt = check_seconds(dt, "dt", 1.0)
        self.hidden = check_int(hidden, "hidden")
        self.n_members = check_int(n_members, "n_members") if kind == "ensemble" else 1
        check_int(n_members, "n_members")
        self.gravity0 = check_positive(gravity, "gravity", allow_zero=True)
        self.drag0 = check_positive(drag, "drag", allow_zero=True)
        self.residual_scale = check_positive(residual_scale, "residual_scale", allow_zero=True)
        g = torch.tensor([0.0, 0.0, -self.gravity0])
        # input/output normalisation statistics (set by fit, saved in the state dict)
        self.register_buffer("in_mean", torch.zeros(6))
        self.register_buffer("in_std", torch.ones(6))
        self.register_buffer("fitted", torch.tensor(kind == "ballistic"))
        if kind == "ballistic":
            self.register_buffer("gravity", g)
            self.register_buffer("drag", torch.tensor(self.drag0))
        elif kind == "graybox":
            self.gravity = nn.Parameter(g)
            # softplus^-1(drag) keeps k >= 0 during training
            raw = math.log(math.expm1(self.drag0)) if self.drag0 > 0 else -20.0
            self.raw_drag = nn.Parameter(torch.tensor(raw))
            # nn.Linear initialises from torch's global generator: draw it from `seed` on a forked
            # RNG state, so that a model is reproducible and the caller's RNG is left untouched
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(self.seed)
                self.residual = nn.Sequential(nn.Linear(6, hidden), nn.Tanh(),
                                              nn.Linear(hidden, 3))
            nn.init.zeros_(self.residual[2].weight)
            nn.init.zeros_(self.residual[2].bias)
        else:
            E, H = self.n_members, hidden
            gen = torch.Generator().manual_seed(self.seed)

            def init(fan_in: int, *shape: int) -> nn.Parameter:
                return nn.Parameter(torch.randn(E, *shape, generator=gen) / math.sqrt(fan_in))

            self.w1, self.b1 = init(6, 6, H), nn.Parameter(torch.zeros(E, 1, H))
            self.w2, self.b2 = init(H, H, H), nn.Parameter(torch.zeros(E, 1, H))
            self.w3, self.b3 = init(H, H, 6), nn.Parameter(torch.zeros(E, 1, 6))
            with torch.no_grad():
                self.w3.mul_(0.1)
                self.b3[..., 3:] = -4.0  # small initial process noise (normalised units)
            self.register_buffer("acc_mean", g.clone())
            self.register_buffer("acc_std", torch.ones(3))
        self.history = FitHistory(method="lbfgs")

    def config(self) -> dict:
        """JSON-serialisable constructor kwargs (``WorldModel(**wm.config())`` + state dict)."""
        return {"kind": self.kind, "dt": self.dt, "hidden": self.hidden,
                "n_members": self.n_members, "gravity": self.gravity0, "drag": self.drag0,
                "residual_scale": self.residual_scale, "seed": self.seed}

    # ------------------------------------------------------------------ dynamics
    def _heads(self) -> tuple[torch.Tensor, ...]:
        """Ensemble weights with the input/output normalisation folded in (once per rollout)."""
        w1 = self.w1 / self.in_std[:, None]
        b1 = self.b1 - ((self.in_mean / self.in_std) @ self.w1)[:, None]
        scale = torch.cat([self.acc_std, torch.ones_like(self.acc_std)])
        shift = torch.cat([self.acc_mean, torch.zeros_like(self.acc_mean)])
        return w1, b1, self.w2, self.b2, self.w3 * scale, self.b3 * scale + shift

    def _members(self, x: torch.Tensor, heads: tuple | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Ensemble heads: states ``x (E, ..., 6)`` -> mean and variance of ``a``, ``(E, ..., 3)``.

        ``mean = acc_mean + acc_std * o_mu``, ``var = acc_std^2 exp(o_var)`` of the MLP outputs
        ``o`` on normalised ``(p, v)``; ``heads`` (from :meth:`_heads`) skips the folding.
        """
        w1, b1, w2, b2, w3, b3 = self._heads() if heads is None else heads
        shape = x.shape
        x = x.reshape(self.n_members, -1, 6)
        h = nn.functional.silu(torch.baddbmm(b1, x, w1))
        h = nn.functional.silu(torch.baddbmm(b2, h, w2))
        out = torch.baddbmm(b3, h, w3).reshape(*shape[:-1], 6)
        return out[..., :3], self.acc_std**2 * torch.exp(out[..., 3:].clamp(-20.0, 5.0))

    def _deriv_fn(self, members: bool = False) -> Callable[[torch.Tensor], torch.Tensor]:
        """State derivative ``x = (p, v) (..., 6) -> (v, a(p, v))`` with the parameter transforms
        computed once (the RK4 loop calls it 4 times per step).

        Graybox (the ``"graybox"`` equation of the class docstring): the input normalisation is
        folded into the residual's first layer and ``residual_scale`` into its last.
        """
        if self.kind == "ensemble":
            heads = self._heads()
            E = self.n_members

            def accel(x: torch.Tensor) -> torch.Tensor:
                if members:
                    return self._members(x, heads)[0]
                return self._members(x.expand(E, *x.shape), heads)[0].mean(0)
        elif self.kind == "ballistic":
            g, drag = self.gravity, self.drag

            def accel(x: torch.Tensor) -> torch.Tensor:
                v = x[..., 3:]
                return g - drag * v.norm(dim=-1, keepdim=True) * v
        else:
            drag = nn.functional.softplus(self.raw_drag)
            lin1, lin2 = self.residual[0], self.residual[2]
            w1 = lin1.weight / self.in_std
            b1 = lin1.bias - w1 @ self.in_mean
            w2 = self.residual_scale * lin2.weight
            b2 = self.residual_scale * lin2.bias + self.gravity

            def accel(x: torch.Tensor) -> torch.Tensor:
                v = x[..., 3:]
                h = torch.tanh(nn.functional.linear(x, w1, b1))
                return nn.functional.linear(h, w2, b2) - drag * v.norm(dim=-1, keepdim=True) * v

        return lambda x: torch.cat([x[..., 3:], accel(x)], -1)

    def acceleration(self, p: torch.Tensor, v: torch.Tensor, members: bool = False
                     ) -> torch.Tensor:
        """Model acceleration for ``p, v (..., 3)`` -> ``(..., 3)``.

        With ``members=True`` (ensemble) the inputs carry a leading member dim ``(E, ..., 3)``
        and member ``e`` is applied to slice ``e``; otherwise the ensemble mean is returned.
        """
        p = check_finite(as_tensor(p, "p"), "p")
        v = check_finite(as_tensor(v, "v", dtype=p.dtype, device=p.device), "v")
        check_last_dim(p, "p", 3, "x, y, z")
        check_last_dim(v, "v", 3, "x, y, z")
        if p.shape != v.shape:
            raise ShapeError(f"v: expected the shape of p {tuple(p.shape)}, got {tuple(v.shape)}")
        return self._deriv_fn(members)(torch.cat([p, v], -1))[..., 3:]

    def rollout_states(self, state0, n_steps: int, dt: float | None = None,
                       members: bool = False) -> torch.Tensor:
        """RK4 flights ``(..., 6)`` -> ``(..., T, 6)``; ``members=True``: ``(E, ..., T, 6)``."""
        state0 = check_finite(as_tensor(state0, "state0"), "state0")
        check_last_dim(state0, "state0", 6, "position, velocity")
        check_int(n_steps, "n_steps")
        dt = self.dt if dt is None else check_positive(dt, "dt")
        if (n_steps - 1) * dt > self.MAX_HORIZON:
            raise ValueError(f"n_steps: {n_steps} steps of {dt:g} s fly "
                             f"{(n_steps - 1) * dt:.4g} s; "
                             f"a WorldModel flies balls for at most MAX_HORIZON = "
                             f"{self.MAX_HORIZON:g} s")
        members = members and self.kind == "ensemble"
        if members:
            state0 = state0.expand(self.n_members, *state0.shape)
        return rk4(self._deriv_fn(members), state0, n_steps, dt)

    def rollout(self, state0, n_steps: int, dt: float | None = None) -> torch.Tensor:
        """Positions of flights from ``state0 (..., 6)``: ``(..., T, 3)`` at ``t_k = k dt``."""
        return self.rollout_states(state0, n_steps, dt)[..., :3]

    def spread(self, state0, n_steps: int, dt: float | None = None) -> torch.Tensor:
        """Epistemic uncertainty: RMS over axes of the members' position std, ``(..., T)``.

        Zero for the single-model kinds.
        """
        if self.kind != "ensemble":
            state0 = check_finite(as_tensor(state0, "state0"), "state0")
            check_last_dim(state0, "state0", 6, "position, velocity")
            return state0.new_zeros(*state0.shape[:-1], check_int(n_steps, "n_steps"))
        pos = self.rollout_states(state0, n_steps, dt, members=True)[..., :3]
        return pos.std(0).pow(2).mean(-1).sqrt()

    # ------------------------------------------------------------------ fitting
    def _steps_for(self, horizon: torch.Tensor) -> int:
        return int(math.ceil(float(horizon.max()) / self.dt - 1e-9)) + 2

    @staticmethod
    def _initial_guess(tr: torch.Tensor, pos: torch.Tensor, mask: torch.Tensor,
                       degrees: tuple[int, int, int]) -> torch.Tensor:
        reg = BallRegression(degrees=degrees).to(pos).fit(tr, pos, mask)
        zero = tr.new_zeros(*tr.shape[:-1], 1)
        return torch.cat([reg.predict(zero), reg.velocity(zero)], -1)[..., 0, :]

    def fit(self, trajectories: BallTrajectories, n_iter: int = 30, lr: float = 1.0,
            generator: torch.Generator | None = None, n_physics: int = 20) -> WorldModel:
        """Train on observed flights through differentiable multi-step rollouts.

        The loss is the masked mean squared position error of RK4 rollouts of every whole flight
        from a learnable initial state (initialised by a quadratic fit); the ensemble minimises
        the Gaussian negative log-likelihood with the members' propagated process variance
        plus a learned capture-noise variance, each member on its own bootstrap resample.

        Args:
            trajectories: observed throws (any clocks, masks for missing/padded samples).
            n_iter: most L-BFGS iterations. lr: L-BFGS step size (strong-Wolfe line search).
            generator: randomness of the ensemble's bootstrap resampling.
            n_physics: graybox only: L-BFGS iterations on gravity and drag alone before the
                ``n_iter`` iterations on all parameters (0: all from the start).

        Returns:
            self; the per-iteration record is in ``self.history`` (:class:`FitHistory`: loss,
            position RMSE, seconds).
        """
        if not isinstance(trajectories, BallTrajectories):
            raise TypeError(f"trajectories: expected tm.BallTrajectories, "
                            f"got {type(trajectories).__name__}")
        check_int(n_iter, "n_iter", minimum=0)
        check_int(n_physics, "n_physics", minimum=0)
        check_positive(lr, "lr")
        check_generator(generator)
        ref = next(iter(self.buffers()))
        data = trajectories.to(dtype=ref.dtype, device=ref.device)
        mask, pos = data.mask, data.pos
        tr = data.times - data.start_times[:, None]
        w = mask.to(pos.dtype)
        self.history = hist = FitHistory(method="lbfgs")
        start = time.perf_counter()
        with torch.no_grad():
            s0 = self._initial_guess(tr, pos, mask, (2, 2, 2))
            obs = pos[mask]
            quad = BallRegression((2, 2, 2)).to(pos).fit(tr, pos, mask)
            vel = quad.velocity(tr)[mask]
            self.in_mean.copy_(torch.cat([obs.mean(0), vel.mean(0)]))
            self.in_std.copy_(torch.cat([obs.std(0), vel.std(0)]).clamp_min(1e-3)
                              if obs.shape[0] > 1 else torch.ones(6))
            if self.kind == "ensemble":
                acc = 2 * quad.coef[..., 2] / quad.t_scale[:, None] ** 2
                self.acc_mean.copy_(acc.mean(0))
                self.acc_std.copy_((acc.std(0) if acc.shape[0] > 1 else torch.ones(3))
                                   .clamp_min(0.5))
        self.fitted.fill_(True)
        if self.kind == "ballistic" or n_iter == 0:
            hist.events.append(f"{self.kind}: nothing to learn" if self.kind == "ballistic"
                               else "n_iter=0: normalisation only")
            return self
        E = self.n_members
        n_steps = self._steps_for(tr.amax(-1))
        if self.kind == "ensemble":
            s0 = s0.expand(E, *s0.shape).clone()
            # bootstrap: each member sees its own resample of the throws (as weights)
            idx = torch.randint(len(data), (E, len(data)), generator=generator,
                                device=generator.device if generator is not None else None)
            boot = torch.zeros(E, len(data), dtype=pos.dtype).scatter_add_(
                1, idx.cpu(), torch.ones(E, len(data), dtype=pos.dtype)).to(pos.device)
            log_obs_var = torch.full((E, 1, 1, 1), math.log(1e-4), dtype=pos.dtype,
                                     device=pos.device, requires_grad=True)
            extra = [log_obs_var]
        else:
            extra = []
        if self.kind == "ensemble":
            s0 = s0.clone().requires_grad_(True)
            extra.append(s0)
        else:
            # variable projection: the initial states are eliminated by Gauss-Newton inside the
            # objective, f(theta) = min_s L(theta, s), whose gradient is dL/dtheta at s*(theta)
            # (envelope theorem); L-BFGS then sees only the few, well-scaled physics parameters
            s0 = self._gauss_newton(s0, tr, pos, w, 3)
        n_obs = w.sum()

        def closure() -> torch.Tensor:
            nonlocal s0
            opt.zero_grad()
            if self.kind == "ensemble":
                states = rk4(self._deriv_fn(True), s0, n_steps, self.dt)
                pred = hermite(states, self.dt, tr.expand(E, *tr.shape))
                var = self._process_var(states, tr) + log_obs_var.exp()
                err2 = (pred - pos) ** 2
                nll = 0.5 * (err2 / var + var.log()).sum(-1)
                wm = w * boot[..., None]
                loss = (nll * wm).sum() / wm.sum()
                rmse = ((err2.sum(-1) * w).sum() / (E * n_obs)).sqrt()
            else:
                s0 = self._gauss_newton(s0, tr, pos, w, 1)
                states = rk4(self._deriv_fn(), s0, n_steps, self.dt)
                err2 = ((hermite(states, self.dt, tr) - pos) ** 2).sum(-1)
                loss = (err2 * w).sum() / n_obs
                rmse = loss.sqrt()
            loss.backward()
            value = float(loss.detach())
            hist.record(loss=value, rmse=float(rmse.detach()),
                        seconds=time.perf_counter() - start)
            if math.isfinite(value) and value < best["loss"]:
                best.update(loss=value, rmse=float(rmse.detach()), state=_snapshot(),
                            s0=s0.detach().clone())
            return loss

        def _snapshot() -> list[torch.Tensor]:
            return [p.detach().clone() for p in [*self.parameters(), *extra]]

        # L-BFGS can step into a region where the rollout overflows; then the best iterate so
        # far is restored (and reported) instead of leaving NaN parameters behind.
        best = {"loss": math.inf, "rmse": math.nan, "state": _snapshot(),
                "s0": s0.detach().clone()}

        # graybox: physics first (gravity, drag: a few well-determined parameters), then the
        # residual joins; trained jointly from the start it absorbs gravity and drag badly
        stages = [[self.gravity, self.raw_drag], list(self.parameters())] \
            if self.kind == "graybox" and n_physics > 0 else [list(self.parameters())]
        for params, its in zip(stages, [n_physics, n_iter][-len(stages):], strict=True):
            opt = torch.optim.LBFGS([*params, *extra], lr=lr, max_iter=its, history_size=20,
                                    line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                                    tolerance_change=1e-14)
            opt.step(closure)
            params_ok = all(bool(torch.isfinite(p).all()) for p in [*self.parameters(), *extra])
            if not (params_ok and math.isfinite(hist.final("loss"))):
                with torch.no_grad():
                    for p, v in zip([*self.parameters(), *extra], best["state"], strict=True):
                        p.copy_(v)
                if self.kind != "ensemble":  # the ensemble's s0 is restored with `extra`
                    s0 = best["s0"].clone()
                hist.events.append(f"iteration {hist.n_iter}: the fit diverged (non-finite "
                                   f"loss); restored the best iterate, loss {best['loss']:.4g}")
                hist.record(loss=best["loss"], rmse=best["rmse"],
                            seconds=time.perf_counter() - start)
                break
        hist.converged = hist.n_iter < n_iter + (n_physics if len(stages) == 2 else 0)
        return self

    def _process_var(self, states: torch.Tensor, tr: torch.Tensor) -> torch.Tensor:
        """Position variance from independent per-step acceleration noise (members' heads).

        ``Var p_j = dt^4 sum_{i<j} s_i (j - i)^2 = dt^4 (j^2 S0 - 2 j S1 + S2)`` with cumulative
        sums ``S_m = sum_{i<j} i^m s_i``; read at the step below each query time.
        """
        var_a = self._members(states)[1]  # (E, n, S, 3)
        S = var_a.shape[-2]
        i = torch.arange(S, dtype=var_a.dtype, device=var_a.device)[:, None]
        c = [torch.cumsum(var_a * i**m, -2) - var_a * i**m for m in range(3)]
        var = self.dt**4 * (i**2 * c[0] - 2 * i * c[1] + c[2]).clamp_min(0)
        k = (tr / self.dt).floor().long().clamp(0, S - 1)
        return var.gather(-2, k.expand(var.shape[0], *k.shape)[..., None].expand(
            var.shape[0], *k.shape, 3))

    # ------------------------------------------------------------------ state estimation
    @torch.no_grad()
    def _gauss_newton(self, s: torch.Tensor, tr: torch.Tensor, pos: torch.Tensor,
                      w: torch.Tensor, n_iter: int) -> torch.Tensor:
        """``n_iter`` Gauss-Newton steps on ``min_s sum_k w_k |rollout(s)(tr_k) - p_k|^2``.

        ``s (B, 6)``, ``tr, w (B, T)``, ``pos (B, T, 3)``. The Jacobian comes from central
        differences of one batched RK4 rollout of the 13 perturbed states (the residual itself
        is exact, so the fixed point is too); steps ~ eps^(1/3) balance truncation and rounding.
        """
        if n_iter == 0:
            return s
        n_steps = self._steps_for(tr.amax(-1))
        deriv = self._deriv_fn()
        eye = torch.eye(6, dtype=s.dtype, device=s.device)
        tr13 = tr.expand(13, *tr.shape)
        for _ in range(n_iter):
            step = torch.finfo(s.dtype).eps ** (1 / 3) * (1 + s.abs())           # (B, 6)
            delta = torch.cat([eye, -eye])[:, None] * step                      # (12, B, 6)
            states = rk4(deriv, torch.cat([s[None], s + delta]), n_steps, self.dt)
            out = hermite(states, self.dt, tr13)                                # (13, B, T, 3)
            r = (pos - out[0]) * w[..., None]                                   # (B, T, 3)
            jac = (out[1:7] - out[7:]) / (2 * step.T[:, :, None, None])         # (6, B, T, 3)
            J = (jac * w[..., None]).permute(1, 2, 3, 0).reshape(len(s), -1, 6)
            JtJ = J.transpose(-1, -2) @ J
            damp = 1e-9 * JtJ.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] + 1e-12
            s = s + torch.linalg.solve(JtJ + damp * eye, J.transpose(-1, -2)
                                       @ r.reshape(len(s), -1, 1))[..., 0]
        return s

    def estimate_state(self, t_obs, p_obs, mask=None, n_iter: int = 3
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial state of each throw from its observed samples (seed §5.1: observe, then fit).

        A quadratic/linear regression gives the first guess; ``n_iter`` Gauss-Newton steps then
        solve the nonlinear least squares ``min_s sum_k |rollout(s)(t_k - t_0) - p_k|^2``
        through the model (:meth:`_gauss_newton`: finite-difference Jacobian, exact residual).

        Args:
            t_obs: ``(T,)`` or ``(..., T)`` observation times. p_obs: ``(..., T, 3)``.
            mask: optional ``(..., T)`` valid observations.

        Returns:
            ``(state (..., 6), t0 (...,))``: position and velocity at the first valid time ``t0``.
        """
        if not bool(self.fitted):
            raise NotFittedError("WorldModel: call fit(trajectories) before estimate_state/"
                                 "predict (an unfitted model would return plausible numbers)")
        check_int(n_iter, "n_iter", minimum=0)
        p_obs = check_finite(as_tensor(p_obs, "p_obs"), "p_obs")
        check_last_dim(p_obs, "p_obs", 3, "x, y, z")
        check_ndim(p_obs, "p_obs", range(2, 64), "(..., T, 3)")
        ref = next(iter(self.buffers()))
        p_obs = p_obs.to(ref)
        t_obs = check_finite(as_tensor(t_obs, "t_obs").to(ref), "t_obs")
        t_obs = _times_like(t_obs, p_obs, "t_obs")
        batch = p_obs.shape[:-2]
        T = p_obs.shape[-2]
        t_obs, p_obs = t_obs.reshape(-1, T), p_obs.reshape(-1, T, 3)
        m = torch.ones_like(t_obs, dtype=torch.bool) if mask is None else \
            check_mask(mask, (*batch, T)).to(p_obs.device).reshape(-1, T)
        if bool((m.sum(-1) < 2).any()):
            raise ValueError("mask: every throw needs at least 2 observed samples of p_obs to "
                             f"estimate its state, got {int(m.sum(-1).min())}")
        t0 = torch.where(m, t_obs, torch.full_like(t_obs, float("inf"))).amin(-1)
        tr = torch.where(m, t_obs - t0[:, None], torch.zeros_like(t_obs))
        w = m.to(p_obs.dtype)
        deg = (1, 1, 2) if int(m.sum(-1).min()) >= 3 else (1, 1, 1)
        with torch.no_grad():
            s = self._initial_guess(tr, p_obs, m, deg)
            s = self._gauss_newton(s, tr, p_obs, w, n_iter)
        return s.reshape(*batch, 6), t0.reshape(batch)

    def predict(self, t_obs, p_obs, t_query, mask=None, return_std: bool = False):
        """Estimate each throw's state from ``(t_obs, p_obs)``, then fly it to ``t_query``.

        Args:
            t_obs: ``(T,)`` or ``(..., T)``; p_obs: ``(..., T, 3)``; mask: ``(..., T)`` or None.
            t_query: ``(Tq,)`` or ``(..., Tq)`` on the same clock as ``t_obs`` (times before a
                throw's first observation are clamped to it).
            return_std: also return the ensemble's epistemic position spread ``(..., Tq)``.

        Returns:
            ``(..., Tq, 3)`` predicted positions (and the spread if asked).
        """
        state, t0 = self.estimate_state(t_obs, p_obs, mask)
        tq = as_tensor(t_query, "t_query").to(state)
        check_finite(tq, "t_query")
        check_ndim(tq, "t_query", range(1, 64), "(Tq,) or (..., Tq)")
        try:
            tq = (tq.expand(*t0.shape, tq.shape[-1]) - t0[..., None]).clamp_min(0)
        except RuntimeError:
            raise ShapeError(f"t_query: expected (Tq,) or {(*t0.shape, 'Tq')} to match the "
                             f"throws of p_obs, got {tuple(tq.shape)}") from None
        horizon = float(tq.max()) if tq.numel() else 0.0
        if horizon > self.MAX_HORIZON:
            raise ValueError(f"t_query: reaches {horizon:.4g} s after the first observation; a "
                             f"WorldModel flies balls for at most MAX_HORIZON = "
                             f"{self.MAX_HORIZON:g} s (are the times in seconds?)")
        n_steps = self._steps_for(tq.amax(-1) if tq.numel() else tq.new_zeros(1))
        with torch.no_grad():
            states = self.rollout_states(state, n_steps)
            pred = hermite(states, self.dt, tq)
            if not return_std:
                return pred
            if self.kind != "ensemble":
                return pred, pred.new_zeros(pred.shape[:-1])
            mem = self.rollout_states(state, n_steps, members=True)
            pm = hermite(mem, self.dt, tq.expand(self.n_members, *tq.shape))
            return pred, pm.std(0).pow(2).mean(-1).sqrt()
