"""Learned ball dynamics (the imagery simulator): gray-box physics or an ensemble of MLPs."""

from __future__ import annotations

import contextlib
import functools
import math
import time
from collections.abc import Callable, Iterator, Sequence

import torch
from torch import nn

from .. import _rowwise as rowwise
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
from ..errors import NonFiniteError, NotFittedError, ShapeError
from ..history import FitHistory
from ._integrate import hermite, hermite_matrix, rk4, rk4_into
from .regression import BallRegression, CatchPoint, _plane, _times_like, catch_point
from .trajectories import BallTrajectories

_KINDS = ("graybox", "ensemble", "ballistic")


def _speed(v: torch.Tensor) -> torch.Tensor:
    """``|v|`` of velocities ``(3, N)`` -> ``(N,)`` (``vector_norm`` over the first axis is a
    strided reduction, 15x slower on 1,000 balls)."""
    return (v * v).sum(0).sqrt_()


def _holding_layers(method: Callable) -> Callable:
    """A :class:`WorldModel` method run within :meth:`WorldModel._layers_held`."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with self._layers_held():
            return method(self, *args, **kwargs)
    return run


class WorldModel(nn.Module):
    """Ball dynamics ``p'' = a_theta(p, v)`` learned from observed positions.

    Kinds:
        ``"graybox"``: ``a = g_theta - k_theta |v| v + (s_bar + c_M w) x v + r_theta(p, v)``
        with a learnable gravity vector, a learnable drag ``k >= 0``, a small MLP residual ``r``
        (zero at init) and a Magnus term: every throw carries its own latent spin ``w``
        (estimated with its release state, so the per-throw state is position, velocity and
        spin, ``(..., 9)``), scaled by the learned Magnus coefficient ``c_M`` (1/s) around the
        learned mean Magnus vector ``s_bar``. Only the product ``c_M w`` acts on the ball, so the
        scale is fixed by a prior ``w ~ N(0, I)``: ``c_M`` and ``s_bar`` are the std and mean of
        the throws' Magnus vectors, learned by empirical Bayes (EM on the Laplace posteriors of
        the fitted spins), and the prior shrinks a short observation's spin towards ``s_bar``
        (a spin-free flight estimates ``w ~ 0``). The fit keeps the spin only as far as it
        predicts the captured flights from their beginnings; otherwise it keeps the spin-free
        physics with ``c_M ~ 0`` (see :meth:`fit`). ``spin=False`` drops the term (state
        ``(..., 6)``: the gray box before spin).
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
        spin: graybox only: per-throw latent spin and the Magnus term (default True).
        magnus: graybox with spin: initial Magnus coefficient ``c_M`` in 1/s.
        noise_std: graybox with spin: initial capture noise (m per axis; re-estimated by
            :meth:`fit` from the residual), which weighs the spin prior against the data.
    """

    #: longest flight (seconds) that predict/rollout integrate: a ball flight lasts seconds, so a
    #: longer horizon is a unit mistake (milliseconds) and would otherwise run for minutes
    MAX_HORIZON = 60.0

    def __init__(self, kind: str = "graybox", dt: float = 0.05, hidden: int = 32,
                 n_members: int = 5, gravity: float = 9.81, drag: float = 0.01,
                 residual_scale: float = 0.5, seed: int = 0, spin: bool = True,
                 magnus: float = 0.1, noise_std: float = 0.001) -> None:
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
        if not isinstance(spin, bool):
            raise TypeError(f"spin: expected a bool, got {spin!r}")
        self.spin = spin and kind == "graybox"
        self.magnus0 = check_positive(magnus, "magnus")
        self.noise_std0 = check_positive(noise_std, "noise_std")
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
            if self.spin:  # learned by EM in fit, not by gradient (see the class docstring)
                self.register_buffer("magnus", torch.tensor(self.magnus0))
                self.register_buffer("spin_mean", torch.zeros(3))
                self.register_buffer("noise_var", torch.tensor(self.noise_std0 ** 2))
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
                "residual_scale": self.residual_scale, "seed": self.seed, "spin": self.spin,
                "magnus": self.magnus0, "noise_std": self.noise_std0}

    @property
    def state_dim(self) -> int:
        """Per-throw state size: 9 (position, velocity, latent spin) for the spinning graybox,
        else 6 (position, velocity)."""
        return 9 if self.spin else 6

    def magnus_vector(self, state: torch.Tensor) -> torch.Tensor:
        """Magnus vector ``s = s_bar + c_M w`` (1/s) of states ``(..., state_dim)`` -> ``(..., 3)``.

        The acceleration it adds is ``s x v``; zeros for the kinds without spin.
        """
        if not self.spin:
            return state.new_zeros(*state.shape[:-1], 3)
        return self.spin_mean.to(state) + self.magnus.to(state) * state[..., 6:9]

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

    def _deriv_fn(self, members: bool = False, magnus: torch.Tensor | None = None
                  ) -> Callable[[torch.Tensor], torch.Tensor]:
        """State derivative ``x = (p, v) (..., 6) -> (v, a(p, v))`` with the parameter transforms
        computed once (the RK4 loop calls it 4 times per step).

        Graybox (the ``"graybox"`` equation of the class docstring): the input normalisation is
        folded into the residual's first layer and ``residual_scale`` into its last; with spin,
        ``magnus`` holds each flight's Magnus vector ``s = s_bar + c_M w`` (``(..., 3)``,
        broadcast against ``x[..., :3]``; default ``s_bar``), constant in flight, so RK4 integrates
        only ``(p, v)``.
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
            drag, w1, b1, w2, b2 = self._graybox_terms()

            spin = None
            if self.spin:
                spin = self.spin_mean if magnus is None else magnus

            def accel(x: torch.Tensor) -> torch.Tensor:
                v = x[..., 3:]
                h = torch.tanh(nn.functional.linear(x, w1, b1))
                # fused: the RK4 loop calls this 4 times per step, mostly on small batches
                a = torch.addcmul(nn.functional.linear(h, w2, b2),
                                  drag * torch.linalg.vector_norm(v, dim=-1, keepdim=True), v,
                                  value=-1.0)
                return a if spin is None else a + torch.linalg.cross(spin.expand_as(v), v)

        return lambda x: torch.cat([x[..., 3:], accel(x)], -1)

    def _graybox_terms(self) -> tuple[torch.Tensor, ...]:
        """Graybox ``(k, w1, b1, w2, b2)`` of ``a = w2 tanh(w1 x + b1) + b2 - k |v| v (+ s x v)``:
        the input normalisation folded into the residual's first layer, ``residual_scale`` and
        gravity into its last."""
        lin1, lin2 = self.residual[0], self.residual[2]
        w1 = lin1.weight / self.in_std
        return (nn.functional.softplus(self.raw_drag), w1, lin1.bias - w1 @ self.in_mean,
                self.residual_scale * lin2.weight,
                self.residual_scale * lin2.bias + self.gravity)

    @torch.no_grad()
    def _graybox_columns(self, state: torch.Tensor) -> tuple:
        """No-grad graybox terms in the batch-last layout of :meth:`_flights_fast` and
        :meth:`_flights_tangent`: ``(k, w1, b1, w2, b2, s)`` with ``tanh(z) = 2 sigmoid(2 z) - 1``
        folded into the layers (``w1, b1`` doubled; ``w2`` doubled, ``b2 - w2 1``: one sigmoid
        kernel is half the cost of tanh's on this CPU), ``b1 (H, 1)``, ``b2 (3, 1)`` and the
        Magnus vectors ``s (3, N)`` of the flattened states (None without spin). The layers
        are those held by :meth:`_layers_held` where one is open."""
        layers = self.__dict__.get("_held_layers") or self._graybox_layers()
        spin = self._magnus_of(state)
        spin = None if spin is None else spin.reshape(-1, 3).T.contiguous()
        return (*layers, spin)

    @torch.no_grad()
    def _graybox_layers(self) -> tuple:
        """The state-independent part of :meth:`_graybox_columns`, ``(k, w1, b1, w2, b2)``."""
        drag, w1, b1, w2, b2 = self._graybox_terms()
        return float(drag), 2 * w1, 2 * b1[:, None], 2 * w2, (b2 - w2.sum(1))[:, None]

    @contextlib.contextmanager
    def _layers_held(self) -> Iterator[None]:
        """Within: the graybox's no-grad flights share one computation of its folded layers
        (:meth:`_graybox_layers`, ~20 small kernels) instead of one per flight; a perception
        flies ~10 flights, with the parameters unchanged meanwhile (nested: the outer hold)."""
        if self.kind != "graybox" or self.__dict__.get("_held_layers") is not None:
            yield
            return
        self.__dict__["_held_layers"] = self._graybox_layers()
        try:
            yield
        finally:
            self.__dict__["_held_layers"] = None

    def _flights_fast(self, state: torch.Tensor, n_steps: int, dt: float) -> torch.Tensor:
        """:meth:`_flights` of the graybox without autograd (the same RK4, equal to rounding):
        the balls along the last axis (``(6, N)`` states, so that each term is one kernel over
        all balls and the layers are ``(H, 6) x (6, N)`` products) and the tanh as a sigmoid
        (:meth:`_graybox_columns`). ``state (..., state_dim)`` -> ``(..., T, 6)``."""
        k, w1, b1, w2, b2, spin = self._graybox_columns(state)
        addmm = rowwise.addmm if rowwise.active() else torch.addmm   # the mode, once a flight

        def make(x: torch.Tensor, dx: torch.Tensor) -> Callable[[], None]:
            v, dp, a = x[3:], dx[:3], dx[3:]

            def deriv() -> None:
                dp.copy_(v)
                addmm(b2, w2, addmm(b1, w1, x).sigmoid_(), out=a)
                a.addcmul_(v, _speed(v), value=-k)                  # - k |v| v
                if spin is not None:
                    a.add_(torch.linalg.cross(spin, v, dim=0))
            return deriv

        x0 = state[..., :6].reshape(-1, 6).T.contiguous()
        out = rk4_into(make, x0, n_steps, dt)                       # (T, 6, N)
        return out.permute(2, 0, 1).reshape(*state.shape[:-1], n_steps, 6)

    @torch.no_grad()
    def _flights_tangent(self, state: torch.Tensor, n_free: int, n_steps: int,
                         batch_last: bool = False) -> torch.Tensor:
        """Graybox flights of ``state (B, state_dim)`` with their exact sensitivities to the
        first ``n_free`` state columns: ``(B, 1 + n_free, T, 6)``, row 0 the flight (as
        :meth:`_flights`), row ``1 + j`` its derivative ``d(p, v)(t_k) / d state_j``
        (``batch_last``: as integrated, ``(T, 1 + n_free, 6, B)``).

        Forward-mode sensitivities: RK4 integrates the variational equations ``X' = X F^T``
        beside ``x' = f(x)`` for the extended state ``x = (p, v, w)`` (``w' = 0``),
        ``F = [[0, I, 0], [da/dp, da/dv, da/dw]]`` with
        ``da/d(p, v) = w2 diag(1 - h^2) w1 + [0 | -k (|v| I + v v^T / |v|) + [s]_x]`` and
        ``da/dw = -c_M [v]_x`` (``[u]_x y = u x y``). An explicit RK4 step of the augmented system
        is the exact derivative of the RK4 step, so row ``1 + j`` is the Jacobian of the
        discrete flight itself (to rounding), for the cost of one flight and per-point 3 x 9
        products, where differences fly ``n_free`` more flights. Integrated batch-last, as
        :meth:`_flights_fast` (``(1 + n_free, 6, B)``; the per-ball ``3 x 6`` products are six
        broadcast multiply-adds, where a batched matmul of tiny matrices is slow on CPU), with
        ``1 - h^2 = 4 q (1 - q)`` of the sigmoid ``q``.
        """
        k, w1, b1, w2, b2, spin = self._graybox_columns(state)
        B, D = state.shape[0], n_free
        dtype, device = state.dtype, state.device
        E = torch.zeros(3, 3, 3, dtype=dtype, device=device)  # Levi-Civita: [u]_x = u @ E
        E[0, 2, 1] = E[1, 0, 2] = E[2, 1, 0] = 1.0
        E[0, 1, 2] = E[1, 2, 0] = E[2, 0, 1] = -1.0
        E = E.permute(1, 2, 0)                                # E[i, j, k]: ([u]_x)_jk = E_ijk u_i
        # da/dx = 4 q(1 - q) C + drag and spin terms: C[:, h] = w2[:, h] w1[h, :] of the folded
        # layers (the residual's own weights doubled, w1 with the input normalisation folded in:
        # exactly 4 w2_h w1_h), one (3 cols, H) x (H, B) product per stage
        cols = 9 if D > 6 else 6
        C = torch.zeros(3, cols, w1.shape[0], dtype=dtype, device=device)
        C[:, :6] = w2[:, None, :] * w1.T[None]
        C = C.reshape(3 * cols, -1)
        addmm = rowwise.addmm if rowwise.active() else torch.addmm   # the mode, once a flight
        base = torch.zeros(3, cols, B, dtype=dtype, device=device)
        if spin is not None:                                  # [s]_x, (9, 3) x (3, B)
            base[:, 3:6] = addmm(base.new_zeros(9, 1), E.reshape(3, 9).T, spin).view(3, 3, B)
        base = base.reshape(3 * cols, B)
        spin_rate = None
        if D > 6:
            spin_rate = torch.zeros(3, 3, cols, dtype=dtype, device=device)
            spin_rate[..., 6:] = -self.magnus.to(state) * E
            spin_rate = spin_rate.reshape(3, -1).T.contiguous()      # (3 cols, 3)
        tiny = torch.finfo(dtype).tiny

        def make(y: torch.Tensor, dy: torch.Tensor) -> Callable[[], None]:
            x, v, X_v = y[0], y[0, 3:], y[1:, 3:]                      # (6, B), (3, B), (D, 3, B)
            X_c = [y[1:, c:c + 1] for c in range(6)]                   # (D, 1, B) each
            dp, a, dX_p, dX_v = dy[0, :3], dy[0, 3:], dy[1:, :3], dy[1:, 3:]
            dX_w = dy[7:, 3:] if D > 6 else None
            jac = torch.empty(3, cols, B, dtype=dtype, device=device)
            jac_c = [jac[None, :, c] for c in range(6)]                # (1, 3, B) each
            jac_v, jac_w = jac[:, 3:6], jac[:, 6:].transpose(0, 1)
            jac_diag, jac_flat = jac_v.diagonal(dim1=0, dim2=1), jac.view(3 * cols, B)

            def deriv() -> None:
                q = addmm(b1, w1, x).sigmoid_()                        # (H, B)
                speed = _speed(v)                                      # (B,)
                dp.copy_(v)
                addmm(b2, w2, q, out=a).addcmul_(v, speed, value=-k)
                if spin is not None:
                    a.add_(torch.linalg.cross(spin, v, dim=0))
                addmm(base, C, torch.addcmul(q, q, q, value=-1.0), out=jac_flat)
                if spin_rate is not None:
                    addmm(jac_flat, spin_rate, v, out=jac_flat)
                # d(|v| v)/dv = |v| I + v v^T / |v| (-> 0 as v -> 0)
                jac_v.sub_(v[:, None] * (v / speed.clamp_min(tiny))[None], alpha=k)
                jac_diag.sub_(speed[:, None], alpha=k)
                dX_p.copy_(X_v)
                torch.mul(X_c[0], jac_c[0], out=dX_v)                  # X jac^T, (D, 3, B)
                for c in range(1, 6):
                    dX_v.addcmul_(X_c[c], jac_c[c])
                if dX_w is not None:  # the spin rows' tangent is the unit vector of their column
                    dX_w.add_(jac_w)
            return deriv

        y0 = torch.zeros(1 + D, 6, B, dtype=dtype, device=device)
        y0[0] = state[:, :6].T
        y0[1:] = torch.eye(D, 6, dtype=dtype, device=device)[..., None]
        out = rk4_into(make, y0, n_steps, self.dt)
        return out if batch_last else out.permute(3, 1, 0, 2).contiguous()

    def acceleration(self, p: torch.Tensor, v: torch.Tensor, members: bool = False,
                     w: torch.Tensor | None = None) -> torch.Tensor:
        """Model acceleration for ``p, v (..., 3)`` -> ``(..., 3)``.

        With ``members=True`` (ensemble) the inputs carry a leading member dim ``(E, ..., 3)``
        and member ``e`` is applied to slice ``e``; otherwise the ensemble mean is returned.
        ``w``: the graybox's latent spin ``(..., 3)`` (default 0, i.e. the mean Magnus vector).
        """
        p = check_finite(as_tensor(p, "p"), "p")
        v = check_finite(as_tensor(v, "v", dtype=p.dtype, device=p.device), "v")
        check_last_dim(p, "p", 3, "x, y, z")
        check_last_dim(v, "v", 3, "x, y, z")
        if p.shape != v.shape:
            raise ShapeError(f"v: expected the shape of p {tuple(p.shape)}, got {tuple(v.shape)}")
        if w is not None:
            w = check_finite(as_tensor(w, "w", dtype=p.dtype, device=p.device), "w")
            check_last_dim(w, "w", 3, "x, y, z")
        x = self._full_state(torch.cat([p, v], -1) if w is None else torch.cat([p, v, w], -1))
        return self._deriv_fn(members, self._magnus_of(x))(x[..., :6])[..., 3:]

    def _magnus_of(self, state: torch.Tensor) -> torch.Tensor | None:
        """Magnus vectors of full states for :meth:`_deriv_fn` (None without spin)."""
        return self.magnus_vector(state) if self.spin else None

    def _flights(self, state: torch.Tensor, n_steps: int, dt: float) -> torch.Tensor:
        """RK4 flights of full states ``(..., state_dim)`` -> ``(..., T, 6)`` (mean model)."""
        if self.kind == "graybox" and not torch.is_grad_enabled():
            return self._flights_fast(state, n_steps, dt)
        return rk4(self._deriv_fn(magnus=self._magnus_of(state)), state[..., :6], n_steps, dt)

    def _full_state(self, state: torch.Tensor) -> torch.Tensor:
        """``(..., 6)`` or ``(..., state_dim)`` -> ``(..., state_dim)`` (no spin given: w = 0)."""
        if state.shape[-1] == self.state_dim:
            return state
        if state.shape[-1] != 6:
            raise ValueError(f"state0: expected last dimension 6 (position, velocity) or "
                             f"{self.state_dim}, got {tuple(state.shape)}")
        return torch.cat([state, state.new_zeros(*state.shape[:-1], self.state_dim - 6)], -1)

    def rollout_states(self, state0, n_steps: int, dt: float | None = None,
                       members: bool = False) -> torch.Tensor:
        """RK4 flights ``(..., D)`` -> ``(..., T, 6)`` (position, velocity); ``members=True``:
        ``(E, ..., T, 6)``.

        ``D`` is 6 (position, velocity; a spinning graybox then flies the mean spin ``w = 0``) or
        :attr:`state_dim` (e.g. a state from :meth:`estimate_state`).
        """
        state0 = self._full_state(check_finite(as_tensor(state0, "state0"), "state0"))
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
        if members:
            return rk4(self._deriv_fn(True), state0, n_steps, dt)
        return self._flights(state0, n_steps, dt)

    def rollout(self, state0, n_steps: int, dt: float | None = None) -> torch.Tensor:
        """Positions of flights from ``state0 (..., 6)``: ``(..., T, 3)`` at ``t_k = k dt``."""
        return self.rollout_states(state0, n_steps, dt)[..., :3]

    @torch.no_grad()
    def catch_bound(self, state, t_obs, noise_std: float, horizon: float = 2.0, *,
                    base: Sequence[float] = (0.0, 0.0, 0.0),
                    normal: Sequence[float] = (0.0, 1.0, 0.0)
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Cramér-Rao (Bayesian, linearised) bound on the catch point perceived from a window.

        For throws with state ``state (B, state_dim)`` at ``t = 0``, observed at ``t_obs (T,)``
        with i.i.d. capture noise of std ``noise_std`` per axis, the Fisher information of the
        state is ``F = J^T J / sigma^2 + P`` with ``J (3T x D)`` the sensitivities of the observed
        positions (:meth:`_flights_tangent`, exact for the RK4 flight) and ``P`` the prior
        precision of the latent spin (``w ~ N(0, I)``; zero for the other state columns, whose
        release distribution is not assumed). Any estimator of the catch point that is unbiased
        to first order has error covariance at least ``C = g F^-1 g^T`` (van Trees 1968), with
        ``g`` the crossing's sensitivity: the crossing time ``t*`` moves with the plane distance,
        ``dt*/ds = -n . Phi_p(t*) / n . v(t*)``, so ``g = Phi_p(t*) - v(t*) n . Phi_p(t*) /
        n . v(t*)`` (``Phi_p``: position rows of the tangent, Hermite-interpolated at ``t*``;
        ``v``: the secant over the crossing's 5-ms segment).

        Returns:
            ``(point (B, 3), time (B,), cov (B, 3, 3))``: the model's noise-free crossing (first
            sign change of the distance on a 5-ms grid up to ``horizon``), its time (inf where
            the flight does not cross; ``cov`` is then zero) and the bound's covariance (m^2).
        """
        if self.kind != "graybox":
            raise ValueError(f"kind: catch_bound needs the graybox's exact sensitivities, this "
                             f"model is {self.kind!r}")
        state = self._full_state(check_finite(as_tensor(state, "state"), "state"))
        check_ndim(state, "state", (2,), "(B, state_dim)")
        ref = next(iter(self.buffers()))
        state = state.to(ref)
        t_obs = check_finite(as_tensor(t_obs, "t_obs").to(state), "t_obs")
        check_ndim(t_obs, "t_obs", (1,), "(T,)")
        sigma = check_positive(noise_std, "noise_std")
        horizon = check_seconds(horizon, "horizon", self.MAX_HORIZON)
        base_t, n, _, _ = _plane(base, normal, 0.0, 0.0, state)
        B, D = state.shape
        S = self._steps_for(torch.tensor(max(horizon, float(t_obs.max()))))
        tangent = self._flights_tangent(state, D, S)                      # (B, 1 + D, S, 6)
        M = hermite_matrix(self.dt, S, t_obs)                              # (T, 2S)
        cols = tangent.reshape(B, 1 + D, S, 2, 3).permute(0, 1, 4, 3, 2).reshape(
            B, 1 + D, 3, 2 * S)                                           # per axis: p then v
        J = cols[:, 1:] @ M.T                                               # (B, D, 3, T)
        J = J.reshape(B, D, -1)
        prior = torch.zeros(D, dtype=state.dtype, device=state.device)
        if self.spin:
            prior[6:] = 1.0
        fisher = J @ J.transpose(1, 2) / sigma**2 + torch.diag(prior)
        grid = torch.arange(0.0, horizon, 0.005, dtype=state.dtype, device=state.device)
        cp = catch_point(grid, hermite(tangent[:, 0], self.dt, grid.expand(B, -1)),
                         base=tuple(base_t.tolist()), normal=tuple(n.tolist()), r_min=0.0,
                         r_max=0.0)
        t_star = torch.where(cp.crossed, cp.time, torch.zeros_like(cp.time))[:, None]
        at = hermite(tangent.reshape(B * (1 + D), S, 6), self.dt,
                     t_star.repeat_interleave(1 + D, 0)).view(B, 1 + D, 3)
        vel = cp.velocity                          # the crossing segment's secant, (B, 3)
        phi = at[:, 1:].transpose(1, 2)                                     # (B, 3, D)
        rate = (vel @ n)[:, None, None]
        g = phi - vel[:, :, None] * (n @ phi)[:, None, :] / rate
        cov = g @ torch.linalg.solve(fisher, g.transpose(1, 2))
        cov = torch.where(cp.crossed[:, None, None], cov, torch.zeros_like(cov))
        return cp.point, cp.time, cov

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

    def _initial_guess(self, tr: torch.Tensor, pos: torch.Tensor, mask: torch.Tensor,
                       degrees: tuple[int, int, int]) -> torch.Tensor:
        """Release state ``(B, state_dim)`` from a polynomial fit (spin ``w = 0``).

        The fit's position and velocity at 0 are linear in the positions; where every throw
        shares the clock and mask (perception's common case) the weights are fitted once, to
        the ``T`` unit impulses, and applied as one product ``(B, T, 3) x (T, 3)``.
        """
        zero = tr.new_zeros(*tr.shape[:-1], 1)
        if len(tr) > tr.shape[-1] and bool((tr == tr[:1]).all()) and bool((mask == mask[:1]).all()):
            T = tr.shape[-1]
            impulses = torch.eye(T, dtype=pos.dtype, device=pos.device)[..., None].expand(T, T, 3)
            reg = BallRegression(degrees=degrees).to(pos).fit(tr[:1].expand(T, T), impulses,
                                                             mask[:1].expand(T, T))
            weights = torch.cat([reg.predict(zero[:T]), reg.velocity(zero[:T])], -1)[:, 0]
            # (cat: the same (B, T, 6) as repeat, whose copy costs twice the product)
            state = torch.einsum("btc,tc->bc", torch.cat([pos, pos], -1), weights)
            return self._full_state(state)
        reg = BallRegression(degrees=degrees).to(pos).fit(tr, pos, mask)
        return self._full_state(torch.cat([reg.predict(zero), reg.velocity(zero)], -1)[..., 0, :])

    def fit(self, trajectories: BallTrajectories, n_iter: int = 30, lr: float = 1.0,
            generator: torch.Generator | None = None, n_physics: int = 20,
            spin_rounds: int = 5) -> WorldModel:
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
            spin_rounds: spinning graybox only: EM rounds on the spin prior (``s_bar``, ``c_M``,
                capture noise) before and after the spin stage (:meth:`_update_spin_prior`).

        The spinning graybox runs the all-parameter stage twice from the physics stage's result:
        spin-free (every throw flies ``s_bar = 0``: the gray box without spin), then with each
        throw's latent spin free under its EM-fitted prior; :meth:`_select_spin_scale` keeps
        the variant (and spin scale) that best predicts the captured flights' ends from their
        first 20 % and 40 %, so flights whose deviations are not Magnus-like (the shipped real
        arcs) keep the spin-free physics.

        Returns:
            self; the per-iteration record is in ``self.history`` (:class:`FitHistory`: loss,
            position RMSE, seconds).
        """
        if not isinstance(trajectories, BallTrajectories):
            raise TypeError(f"trajectories: expected tm.BallTrajectories, "
                            f"got {type(trajectories).__name__}")
        check_int(n_iter, "n_iter", minimum=0)
        check_int(n_physics, "n_physics", minimum=0)
        check_int(spin_rounds, "spin_rounds", minimum=0)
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
            # the spin joins in a last stage (spins would otherwise soak up a wrong initial drag
            # or gravity); until then every throw flies the mean spin (the spin-free gray box)
            n_free = 6 if self.spin else None
            s0 = self._gauss_newton(s0, tr, pos, w, 3, n_free=n_free)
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
                s0 = self._gauss_newton(s0, tr, pos, w, 1, n_free=n_free)
                states = self._flights(s0, n_steps, self.dt)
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
        # residual joins; trained jointly from the start it absorbs gravity and drag badly.
        # With spin, the second stage runs twice from the first one's result: spin-free (today's
        # gray box), then with every throw's spin free (its prior fitted by EM around it); the
        # one that predicts the captured flights better is kept (_select_spin_scale).
        held = 6 if self.spin else None
        stages = [(list(self.parameters()), n_iter, held)]
        if self.kind == "graybox" and n_physics > 0:
            stages.insert(0, ([self.gravity, self.raw_drag], n_physics, held))
        if self.spin:
            stages.append((list(self.parameters()), n_iter, None))
        spinless = None
        start_of = (_snapshot(), s0.detach().clone())
        for k, (params, its, n_free) in enumerate(stages):
            if self.spin and n_free is None:
                spinless = _snapshot()
                with torch.no_grad():
                    for p, v in zip([*self.parameters(), *extra], start_of[0], strict=True):
                        p.copy_(v)
                s0 = self._fit_spin_prior(start_of[1].clone(), tr, pos, w, spin_rounds)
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
            if self.spin and n_free is None:  # the spin prior follows the physics it sits in
                s0 = self._fit_spin_prior(s0, tr, pos, w, spin_rounds)
            if self.spin and k == len(stages) - 3:  # after the physics-only stage
                start_of = (_snapshot(), s0.detach().clone())
        hist.converged = hist.n_iter < sum(its for _, its, _ in stages)
        if self.spin and spinless is not None:
            self._select_spin_scale(data, hist, spinless)
        elif self.spin:  # the spin stage never ran: the spin-free physics, no spin
            with torch.no_grad():
                self.magnus.fill_(1e-3)
                self.spin_mean.zero_()
            hist.events.append("spin: not fitted (the fit stopped before the spin stage); c_M ~ 0")
        return self

    @torch.no_grad()
    def _select_spin_scale(self, data: BallTrajectories, hist: FitHistory,
                           spinless: list[torch.Tensor],
                           factors: tuple[float, ...] = (1.0, 0.5, 0.25, 0.1, 0.0),
                           fractions: tuple[float, ...] = (0.2, 0.4)) -> None:
        """Keep the spin only as far as it predicts: the EM scale is right when the throws'
        deviations really are Magnus forces, but real arcs also deviate in other ways (a
        per-recording tilt, the hand's push), which a spin then extrapolates. Each candidate,
        ``factor * c_M`` with the physics fitted with spin, or the spin-free physics of the stage
        before (``spinless``, with ``c_M ~ 0``), predicts the end of every captured flight from
        its first ``fractions`` (state and spin re-estimated under that prior); the one with the
        least mean end-point error is kept (ties: the larger scale) and reported in
        ``hist.events``.
        """
        c_em = float(self.magnus)
        spun = [p.detach().clone() for p in self.parameters()]
        s_bar = self.spin_mean.clone()

        def use(physics: list[torch.Tensor], c: float, mean: torch.Tensor) -> None:
            for p, v in zip(self.parameters(), physics, strict=True):
                p.copy_(v)
            self.magnus.fill_(c)
            self.spin_mean.copy_(mean)

        candidates = [(f"x{f}", spun, max(c_em * f, 1e-3), s_bar) for f in factors]
        candidates.append(("spin-free physics", spinless, 1e-3, torch.zeros_like(s_bar)))
        errors = []
        for _, physics, c, mean in candidates:
            use(physics, c, mean)
            err = 0.0
            for frac in fractions:
                obs = data.head(frac)
                try:
                    pred = self.predict(obs.times, obs.pos, data.end_times[:, None],
                                        mask=obs.mask)
                except NonFiniteError:  # this scale's state estimates diverged: not a candidate
                    err = math.inf
                    break
                err += float((pred[:, 0] - data.end_points).norm(dim=-1).mean()) / len(fractions)
            errors.append(err if math.isfinite(err) else math.inf)
        best = min(range(len(candidates)), key=lambda i: errors[i] + 1e-9 * i)
        use(*candidates[best][1:])
        hist.events.append(f"spin: EM c_M {c_em:.4g} 1/s; kept {candidates[best][0]} (end-point "
                           "errors from the first " + "/".join(f"{x:.0%}" for x in fractions)
                           + " of the captured flights: " + ", ".join(
                               f"{c[0]}: {e:.4g} m" for c, e in zip(candidates, errors,
                                                                   strict=True)) + ")")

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
                      w: torch.Tensor, n_iter: int, return_hessian: bool = False,
                      chord: bool = False, n_free: int | None = None,
                      return_samples: bool = False):
        """``n_iter`` Gauss-Newton steps on the (MAP) state-estimation least squares.

        ``min_s sum_k w_k |rollout(s)(tr_k) - p_k|^2 + sigma^2 |w_spin|^2`` for ``s (B, D)``,
        ``tr, w (B, T)``, ``pos (B, T, 3)``; the second term (spinning graybox only) is the prior
        ``w_spin ~ N(0, I)`` against capture noise of variance ``sigma^2`` (``noise_var``).
        The Jacobian comes from central differences of one batched RK4 rollout of the
        ``2 D + 1`` perturbed states (the residual itself is exact, so the fixed point is too);
        steps ~ eps^(1/3) balance truncation and rounding. ``chord=True`` (perception) evaluates
        the Jacobian once, from ``D + 1`` one-sided differences (steps ~ eps^(1/4): the flight is
        nearly linear in the state, and the small effect of a spin step must stand above
        rounding), and reuses it: each further step costs one rollout; on the graybox the
        Jacobian is the exact one instead (:meth:`_chord`). With a residual left at the optimum
        the chord's fixed point is that of its Jacobian, not the MAP: measured on 0.25-s
        observations (drag 0.05, spin std 0.1 1/s, 2 mm noise, Jacobian at the regression's
        guess), re-linearising to convergence moves the catch points by median 0.7 mm, max 11 mm.

        Returns:
            ``s (B, D)``; with ``return_hessian`` also ``H = J^T W J + P (B, D, D)`` at the input
            (the posterior precision times ``sigma^2``). ``n_free``: estimate only the first
            ``n_free`` columns (6: position and velocity, the spin held). ``return_samples``
            (chord on the graybox): ``(s, samples)`` instead, ``samples (B, S, 6)`` the RK4
            flight of the returned ``s`` at ``k dt`` over the observation window (``S`` samples,
            the last at or just past the last observation), from the last flight and the chord's
            sensitivities (None for the other kinds).
        """
        B, D_all = s.shape
        D = D_all if n_free is None else n_free
        s_all, s = s, s[:, :D]
        if n_iter == 0 and not return_hessian:
            return (s_all, None) if return_samples else s_all
        eye = torch.eye(D, dtype=s.dtype, device=s.device)
        prior = torch.zeros(D, dtype=s.dtype, device=s.device)
        if self.spin:
            prior[6:] = self.noise_var.to(s)
        held = s_all[:, D:]

        def full(x: torch.Tensor) -> torch.Tensor:
            return torch.cat([x, held.expand(*x.shape[:-1], -1)], -1)

        # perception (chord) on the graybox: forward-mode sensitivities instead of differences
        exact = chord and self.kind == "graybox" and n_iter > 0 and not return_hessian
        n_steps = self._steps_for(tr.amax(-1))
        if exact:
            # the samples the observations need and no spare one (an observation up to 1e-6 of
            # a step past the last sample, float rounding of the clock, is read at that sample)
            n_steps = max(2, int(math.ceil(float(tr.max()) / self.dt - 1e-6)) + 1)
            shared = bool((tr == tr[:1]).all())
            M = hermite_matrix(self.dt, n_steps, tr[0] if shared else tr)  # (B?, T, 2S)
            # G = M^T W M (see _chord), once for all throws where they share clock and mask
            same_w = bool((w == w[:1]).all())
            G = (M.transpose(-1, -2) * (w[:1] if same_w else w)[:, None, :]) @ M   # (B?, 2S, 2S)
            G = G[0] if G.shape[0] == 1 else G

            def cols(y: torch.Tensor) -> torch.Tensor:
                """Samples ``(B, R, S, 6)`` -> ``(B, R, 3, 2S)``: per axis, the positions then
                the velocities (the columns of ``M``)."""
                b, R = y.shape[:2]
                return y.reshape(b, R, n_steps, 2, 3).permute(0, 1, 4, 3, 2).reshape(b, R, 3, -1)
        if exact:
            return self._chord(s, held, pos, w, n_iter, n_steps, prior, M, G, cols,
                               return_samples)
        H0 = lu = None
        for it in range(max(n_iter, 1)):
            if it == 0 or not chord:
                eps = torch.finfo(s.dtype).eps
                step = eps ** (1 / 4 if chord else 1 / 3) * (1 + s.abs())           # (B, D)
                delta = (eye if chord else torch.cat([eye, -eye]))[:, None] * step
                states = self._flights(full(torch.cat([s[None], s + delta])), n_steps, self.dt)
                out = hermite(states, self.dt, tr.expand(len(delta) + 1, *tr.shape))
                jac = (out[1:] - out[:1]) / step.T[:, :, None, None] if chord else \
                    (out[1:D + 1] - out[D + 1:]) / (2 * step.T[:, :, None, None])
                J = (jac * w[..., None]).permute(1, 2, 3, 0).reshape(B, -1, D)
                fit = out[0]
                H = J.transpose(-1, -2) @ J + torch.diag(prior)
                H0 = H if H0 is None else H0
                if n_iter == 0:
                    break
                damp = 1e-9 * H.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] + 1e-12
                lu = torch.linalg.lu_factor(H + damp * eye)
            else:
                fit = hermite(self._flights(full(s), n_steps, self.dt), self.dt, tr)
            r = (pos - fit) * w[..., None]                                      # (B, T, 3)
            grad = J.transpose(-1, -2) @ r.reshape(B, -1, 1) - (prior * s)[..., None]
            step_s = s + torch.linalg.lu_solve(*lu, grad)[..., 0]
            # a throw whose step overflowed (a far-off spin under a large c_M) keeps its last
            # finite iterate rather than turning NaN; well-behaved throws are untouched
            s = torch.where(torch.isfinite(step_s).all(-1, keepdim=True), step_s, s)
        if return_samples:
            return full(s), None
        return (full(s), H0) if return_hessian else full(s)

    def _chord(self, s: torch.Tensor, held: torch.Tensor, pos: torch.Tensor, w: torch.Tensor,
               n_iter: int, n_steps: int, prior: torch.Tensor, M: torch.Tensor,
               G: torch.Tensor, cols: Callable, return_samples: bool):
        """The chord steps of :meth:`_gauss_newton` on the graybox (perception's hot path).

        The Jacobian is the exact one of the first flight (:meth:`_flights_tangent`), kept; the
        observations enter only through the Hermite weights ``M (B?, T, 2S)``: with the
        tangent's columns ``Z``, ``J^T J = Z G Z^T``, ``G = M^T W M (B?, 2S, 2S)``, and the
        residual of flight ``f_k`` is that of the first one less its change,
        ``J^T r_k = Z (e_0 - G (f_k - f_0))``, ``e_0 = M^T W r_0`` (the difference keeps float32
        from cancelling two large sums), so nothing of size ``T`` is touched per step. A throw
        whose step moved its window flight by at most ``64 eps`` m has converged to rounding
        and is not flown again (its further steps would be smaller still).

        Returns:
            ``s (B, state_dim)`` (and, with ``return_samples``, the window's flight of it,
            ``(B, S, 6)``: the last flight moved along the sensitivities,
            ``x_k(s) = x_k(s') + Phi_k (s - s')``, off by ~ ``|Phi(s') - Phi(s_0)| |s - s'|``, a
            fraction (the chord's contraction) of a move below ``64 eps``; throws that moved more
            are flown again).
        """
        B, D = s.shape
        tol = 64 * torch.finfo(s.dtype).eps
        s = s.clone()
        raw = self._flights_tangent(torch.cat([s, held], -1), D, n_steps, batch_last=True)
        tangent = raw.permute(3, 1, 0, 2).contiguous()                        # (B, 1+D, S, 6)
        flight, s_flown = tangent[:, 0].clone(), s.clone()
        # Z = cols(tangent[:, 1:]) (B, D, 3, 2S), from the batch-last samples in two copies: the
        # small axes reordered with the balls innermost, then one 2-D transpose (a single
        # permuted copy between the tiny inner axes costs twice as much)
        Z = raw[:, 1:].reshape(n_steps, D, 2, 3, B).permute(1, 3, 2, 0, 4).reshape(-1, B) \
            .T.contiguous().reshape(B, D, 3, -1)
        mm = rowwise.mm   # batch-invariant in practice episodes (a throw's bits alone)
        H = mm(mm(Z, G if G.ndim == 2 else G[:, None]).reshape(B, D, -1),
               Z.reshape(B, D, -1).transpose(1, 2)) + torch.diag(prior)
        Z = Z.reshape(B, D, -1)
        eye = torch.eye(D, dtype=s.dtype, device=s.device)
        damp = 1e-9 * H.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] + 1e-12
        lu, piv = torch.linalg.lu_factor(H + damp * eye)
        f0 = cols(flight[:, None])[:, 0]                                      # (B, 3, 2S)
        e0 = mm((pos.transpose(1, 2) - mm(f0, M.transpose(-1, -2))) * w[:, None], M)
        P = tangent[:, 1:, :, :3].reshape(B, D, -1)            # position sensitivities
        # the throws iterating; None while all do (the common first steps: no gathers of the
        # per-throw terms, which cost as much as the step's own products)
        idx = None

        def take(x: torch.Tensor) -> torch.Tensor:
            return x if idx is None else x[idx]

        for it in range(n_iter):
            if it > 0:
                if idx is not None and idx.numel() == 0:
                    break
                f = self._flights(torch.cat([take(s), take(held)], -1), n_steps, self.dt)
                if idx is None:
                    flight.copy_(f)
                    s_flown.copy_(s)
                else:
                    flight[idx], s_flown[idx] = f, s[idx]
                e = take(e0) - mm(cols(f[:, None])[:, 0] - take(f0),
                                  G if G.ndim == 2 else take(G))             # G symmetric
            else:
                e = e0
            s_i = take(s)
            grad = ((take(Z) * e.reshape(len(s_i), 1, -1)).sum(-1) - prior * s_i)[..., None]
            step = s_i + torch.linalg.lu_solve(take(lu), take(piv), grad)[..., 0]
            # a throw whose step overflowed (a far-off spin under a large c_M) keeps its last
            # finite iterate rather than turning NaN; well-behaved throws are untouched
            step = torch.where(torch.isfinite(step).all(-1, keepdim=True), step, s_i)
            move = (take(P) * (step - s_i)[..., None]).sum(1)            # (b, 3S)
            moving = move.abs().amax(-1) > tol
            if idx is None:
                s = step
                idx = None if bool(moving.all()) else moving.nonzero()[:, 0]
            else:
                s[idx] = step
                idx = idx[moving]
        full = torch.cat([s, held], -1)
        if not return_samples:
            return full
        move = (tangent[:, 1:] * (s - s_flown)[..., None, None]).sum(1)     # (B, S, 6)
        flight = flight + move
        again = (move[..., :3].abs().amax((-1, -2)) > tol).nonzero()[:, 0]
        if again.numel():
            flight[again] = self._flights(full[again], n_steps, self.dt)
        return full, flight

    @torch.no_grad()
    def _update_spin_prior(self, s: torch.Tensor, H: torch.Tensor, sse: torch.Tensor,
                           n_obs: torch.Tensor) -> torch.Tensor:
        """One empirical-Bayes (EM) step for ``s_bar``, ``c_M`` and the capture noise.

        With the Laplace posterior of each throw's Magnus vector ``m_i = s_bar + c_M w_i``
        (mean ``mu_i``, covariance ``C_i = c_M^2 sigma^2 [H_i^-1]_ww``)::

            s_bar <- mean_i mu_i,   c_M^2 <- mean_i (|mu_i - s_bar|^2 + tr C_i) / 3,
            sigma^2 <- sse / (3 n_obs - D B)

        The latent spins are re-expressed in the new scale, so every rollout is unchanged.

        Returns:
            the states ``s (B, D)`` with the re-scaled latent spins.
        """
        c = self.magnus.to(s)
        mu = self.spin_mean.to(s) + c * s[:, 6:9]
        eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
        damp = 1e-9 * H.diagonal(dim1=-2, dim2=-1).mean(-1)[:, None, None] + 1e-12
        cov_w = self.noise_var.to(s) * torch.linalg.inv(H + damp * eye)[:, 6:9, 6:9]
        s_bar = mu.mean(0)
        c_new = (((mu - s_bar) ** 2).sum(-1) + c**2 * cov_w.diagonal(dim1=-2, dim2=-1).sum(-1)
                 ).mean().div(3).sqrt().clamp(1e-3, 10.0)
        dof = (3 * n_obs - s.shape[-1] * s.shape[0]).clamp_min(1)
        self.noise_var.copy_((sse / dof).clamp(1e-12, 1.0))
        self.spin_mean.copy_(s_bar)
        self.magnus.copy_(c_new)
        return torch.cat([s[:, :6], (mu - s_bar) / c_new], -1)

    def _fit_spin_prior(self, s: torch.Tensor, tr: torch.Tensor, pos: torch.Tensor,
                        w: torch.Tensor, rounds: int) -> torch.Tensor:
        """``rounds`` of (Gauss-Newton step on the states, EM step on the spin prior)."""
        n_obs = w.sum()
        for _ in range(rounds):
            s, H = self._gauss_newton(s, tr, pos, w, 1, return_hessian=True)
            with torch.no_grad():
                n_steps = self._steps_for(tr.amax(-1))
                pred = hermite(self._flights(s, n_steps, self.dt), self.dt, tr)
                sse = (((pred - pos) ** 2).sum(-1) * w).sum()
            s = self._update_spin_prior(s, H, sse, n_obs)
        return s

    @_holding_layers
    def estimate_state(self, t_obs, p_obs, mask=None, n_iter: int = 4
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """Initial state of each throw from its observed samples (seed §5.1: observe, then fit).

        A quadratic/linear regression gives the first guess; ``n_iter`` Gauss-Newton steps then
        solve the nonlinear least squares ``min_s sum_k |rollout(s)(t_k - t_0) - p_k|^2``
        through the model (:meth:`_gauss_newton`: chord steps, the exact Jacobian of the first
        flight on the graybox, differences otherwise; exact residual).
        The spinning graybox estimates the latent spin too, as the MAP under its learned prior
        (``+ sigma^2 |w|^2``): a short or noisy observation gives a spin shrunk towards the
        throws' mean, never an extrapolated one.

        Args:
            t_obs: ``(T,)`` or ``(..., T)`` observation times. p_obs: ``(..., T, 3)``.
            mask: optional ``(..., T)`` valid observations.

        Returns:
            ``(state (..., state_dim), t0 (...,))``: position and velocity (and, for the spinning
            graybox, the latent spin ``w``; :meth:`magnus_vector` turns it into 1/s) at the first
            valid time ``t0``.
        """
        state, t0, _ = self._estimate(t_obs, p_obs, mask, n_iter)
        return state, t0

    def _estimate(self, t_obs, p_obs, mask, n_iter: int = 4
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """:meth:`estimate_state` plus the flights of the estimates over the observation window
        at ``k dt`` from ``t0``, ``(prod(...), S, 6)`` (graybox; None for the other kinds), which
        :meth:`catch_point` flies on from instead of flying the window again."""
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
        if p_obs.numel() == 0:
            raise ValueError(f"p_obs: expected at least one throw with samples, got shape "
                             f"{tuple(p_obs.shape)}")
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
            s, samples = self._gauss_newton(s, tr, p_obs, w, n_iter, chord=True,
                                            return_samples=True)
        return s.reshape(*batch, self.state_dim), t0.reshape(batch), samples

    def _query(self, t_obs, p_obs, t_query, mask) -> tuple[torch.Tensor, torch.Tensor,
                                                           torch.Tensor, int, torch.Tensor | None]:
        """Checked :meth:`predict` inputs: state ``(..., D)``, ``t0 (...)``, query times
        relative to ``t0`` ``(..., Tq)`` (clamped to >= 0), the RK4 samples they need, and the
        window's flights (:meth:`_estimate`)."""
        state, t0, window = self._estimate(t_obs, p_obs, mask)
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
        return state, t0, tq, n_steps, window

    @_holding_layers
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
        state, t0, tq, n_steps, _ = self._query(t_obs, p_obs, t_query, mask)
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

    @_holding_layers
    @torch.no_grad()
    def catch_point(self, t_obs, p_obs, t_query, mask=None, *,
                    base: Sequence[float] = (0.0, 0.0, 0.0),
                    normal: Sequence[float] = (0.0, 1.0, 0.0), r_min: float = 0.2,
                    r_max: float = 1.8) -> CatchPoint:
        """Where each predicted flight first crosses a plane: the perception of a catch.

        The same crossing as ``tm.catch_point(t_query, self.predict(t_obs, p_obs, t_query,
        mask), base=, normal=, r_min=, r_max=)`` (the first segment of the ``t_query`` grid
        where the signed distance ``d = (p - base) . n`` changes sign, linearly interpolated;
        equal up to rounding), computed for less:

        * the observation window is not flown again: the state estimate's last flight, moved
          along the chord's sensitivities, is the flight of the estimate there
          (:meth:`_gauss_newton`);
        * each ball flies on in blocks only until it is past its crossing (the first block as
          long as the nearest ball needs to approach the plane at its rate, then 0.1 s);
        * ``d`` is Hermite-interpolated on the grid only near the crossing: an interval
          ``[t_m, t_m+1]`` of the RK4 samples whose interpolant ``d(u)`` is bounded away from 0,
          ``min(d_m, d_m+1) > 4/27 dt (|d'_m| + |d'_m+1|)`` (or ``max < -...``; ``4/27`` bounds
          the Hermite velocity weights), holds no grid crossing, so the first crossing lies in
          the grid points from the first other interval on, which are evaluated over 2
          intervals. A ball whose crossing is not there (it turns back, or grazes the plane)
          is evaluated on the whole grid, as is every ball where the grid has fewer than 2
          points.

        Args:
            t_obs, p_obs, mask: the observed flights, as :meth:`predict`.
            t_query: ``(Tq,)`` or ``(..., Tq)`` increasing grid on the clock of ``t_obs``.
            base, normal, r_min, r_max: the plane and reachable annulus, as
                :func:`~torchmi.catch_point`.

        Returns:
            :class:`~torchmi.world.regression.CatchPoint` batched over the throws ``...``.
        """
        base_t, n, _, _ = _plane(base, normal, r_min, r_max, next(iter(self.buffers())))
        state, t0, tq, n_total, window = self._query(t_obs, p_obs, t_query, mask)
        batch = t0.shape
        times = as_tensor(t_query, "t_query").to(state)
        grid = times.expand(*batch, tq.shape[-1])
        state, tq = state.reshape(-1, state.shape[-1]), tq.reshape(-1, tq.shape[-1])
        grid = grid.reshape(-1, tq.shape[-1])
        if tq.shape[-1] < 2:  # no segment to cross: as catch_point on fewer than 2 samples
            return catch_point(grid, hermite(self._flights(state, n_total, self.dt), self.dt, tq),
                               base=base, normal=normal, r_min=r_min, r_max=r_max)
        if bool((times[..., 1:] <= times[..., :-1]).any()):   # as given, not once per ball
            raise ValueError("t_query: sample times must increase along the last dimension")
        B, Tq, dt = state.shape[0], tq.shape[-1], self.dt
        if window is None:
            window = state[:, None, :6]
        S = max(n_total, window.shape[1])
        flights = state.new_zeros(B, S, 6)                      # the samples flown, per ball
        flights[:, :window.shape[1]] = window
        flown = torch.full((B,), window.shape[1], device=state.device)

        def distance(x: torch.Tensor) -> torch.Tensor:
            """Samples ``(..., 6)`` -> signed distance to the plane and its rate ``(..., 2)``."""
            return torch.stack([x[..., :3] @ n - base_t @ n, x[..., 3:6] @ n], -1)

        W = 2                                                    # intervals evaluated
        first = (tq[:, 0] / dt).floor().clamp(0, S - 2).long()  # the interval of the grid's start

        def near(dist: torch.Tensor, start: torch.Tensor) -> torch.Tensor:
            """First interval from ``start`` whose interpolant may reach 0 (``(b,)``, -1: none)
            for samples' distances ``dist (b, k, 2)``."""
            d, rate = dist[..., 0], dist[..., 1].abs() * dt
            bound = 4 / 27 * (rate[:, :-1] + rate[:, 1:])
            clear = (torch.minimum(d[:, :-1], d[:, 1:]) > bound) | \
                (torch.maximum(d[:, :-1], d[:, 1:]) < -bound)
            if clear.shape[1] == 0:                              # one sample: no interval yet
                return torch.full_like(start, -1)
            idx = torch.arange(clear.shape[1], device=d.device)
            cand = ~clear & (idx >= start[:, None])
            return torch.where(cand.any(-1), cand.to(torch.int8).argmax(-1), -1)

        # fly on, in blocks, each ball until its samples cover W intervals from its first
        # near-zero one (or the grid's end); only the new intervals are examined
        k = window.shape[1]
        dist = state.new_zeros(B, S, 2)                          # (d, d') at the samples
        dist[:, :k] = distance(window)
        c = near(dist[:, :k], first)
        block = max(1, round(0.1 / dt))
        active = ((c < 0) | (c + W > k - 1)).nonzero()[:, 0]
        last, spin = flights[active, k - 1], state[active, 6:]
        while active.numel() and k < S:
            # the block is at least 0.1 s and as long as 90 % of the balls flying towards the
            # plane need to reach it at their present rates, and W intervals past (a guess: a
            # longer block only flies some balls further than needed, the result is the same;
            # a flight's ~12 kernels a stage cost ~100 balls' work, so a block for nearly all
            # in one flight costs less than short blocks, and the quantile keeps a ball that
            # barely approaches the plane from setting the block of all)
            d_k = dist[active, k - 1]
            ahead = d_k[:, 0] / -d_k[:, 1]                       # s to the plane, at this rate
            ahead = float(torch.where(ahead > 0, ahead, math.nan).nanquantile(0.9)) / dt + W
            steps = min(max(block, math.ceil(ahead) if math.isfinite(ahead) else block), S - k)
            new = self._flights(torch.cat([last, spin], -1), steps + 1, dt)[:, 1:]
            flights[active, k:k + steps] = new
            dist[active, k:k + steps] = distance(new)
            c_new = near(dist[active, k - 1:k + steps], first[active] - (k - 1))
            k += steps
            flown[active] = k
            c_a = torch.where((c[active] < 0) & (c_new >= 0), c_new + (k - steps - 1), c[active])
            c[active] = c_a
            keep = (c_a < 0) | (c_a + W > k - 1)
            active, last, spin = active[keep], new[keep, -1], spin[keep]
        # the grid points from the last one at or before t_c to the first at or after t_c+W
        t_c = (c.clamp_min(0) * dt).to(tq)[:, None]
        lo = (torch.searchsorted(tq.contiguous(), t_c, right=True) - 1).clamp(0, Tq - 1)[:, 0]
        hi = torch.searchsorted(tq.contiguous(), t_c + W * dt).clamp(max=Tq - 1)[:, 0]
        # at least one segment: a lone ball whose window is the grid's last point (hi == lo)
        # has none to cross, as in a batch where other balls widen the window
        L = max(int((hi - lo).max()) + 1, 2)
        idx = lo[:, None] + torch.arange(L, device=state.device)
        inside = idx <= hi[:, None]
        idx = idx.clamp(max=Tq - 1)
        t_loc = tq.gather(-1, idx)
        covered = inside & (t_loc <= (flown[:, None] - 1) * dt)
        d = hermite(dist, dt, t_loc, dim=1)[..., 0]              # (B, L)
        d0, d1 = d[:, :-1], d[:, 1:]
        seg = covered[:, 1:] & ((d0 > 0) != (d1 > 0)) | (d0 == 0) & covered[:, :-1] & \
            (idx[:, :-1] < Tq - 1)
        found = seg.any(-1) & (c >= 0)
        j = idx.gather(-1, seg.to(torch.int8).argmax(-1, keepdim=True))          # (B, 1)
        # a ball with an interval near 0 but no crossing found there: the whole grid
        rest = ((c >= 0) & ~found).nonzero()[:, 0]
        if rest.numel():
            k0 = int(flown[rest].min())
            if k0 < S:  # fly them to the grid's end
                last = torch.cat([flights[rest, k0 - 1], state[rest, 6:]], -1)
                flights[rest, k0:] = self._flights(last, S - k0 + 1, dt)[:, 1:]
            d = hermite(distance(flights[rest]), dt, tq[rest], dim=1)[..., 0]
            d0, d1 = d[:, :-1], d[:, 1:]
            seg_r = ((d0 > 0) != (d1 > 0)) | (d0 == 0)
            found[rest] = seg_r.any(-1)
            j[rest] = seg_r.to(torch.int8).argmax(-1, keepdim=True)
        pair = torch.cat([j, j + 1], -1)
        cp = catch_point(grid.gather(-1, pair), hermite(flights, dt, tq.gather(-1, pair)),
                         base=base, normal=normal, r_min=r_min, r_max=r_max)
        crossed = cp.crossed & found
        return CatchPoint(torch.where(crossed[:, None], cp.point, torch.zeros_like(cp.point))
                          .reshape(*batch, 3),
                          torch.where(crossed, cp.time, torch.full_like(cp.time, math.inf))
                          .reshape(batch), crossed.reshape(batch),
                          (cp.reachable & found).reshape(batch),
                          torch.where(crossed[:, None], cp.velocity, torch.zeros_like(cp.velocity))
                          .reshape(*batch, 3))
