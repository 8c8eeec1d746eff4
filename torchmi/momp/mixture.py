"""Mixture of movement primitives (Muelling, Kober & Peters 2010; seed §2.4).

``K`` DMPs, held as ONE batched :class:`torchmi.DMP` with ``batch_shape=(K,)``, each with the
stimulus ``x_i`` it was demonstrated for and a responsibility ``gamma_i``. For a new stimulus
``x`` (e.g. the predicted catch point) the executed movement is the gated combination

    pi(x) = sum_i pi_i gamma_i k(x - x_i) / sum_j gamma_j k(x - x_j)              (seed eq. 2.56)

with a Gaussian kernel ``k(d) = exp(-sum_s d_s^2 / (2 h_s^2))`` (bandwidth ``h``). Every primitive
is rolled out to the same target (the stimulus' goal plus the primitive's learned goal offset),
so the combination is a weighted average of K trajectories that all start where the arm is.

Learning is PoWER (:mod:`torchmi.momp.power`) on each primitive's parameters
``theta_i = [w_i (D*N), delta_i (D)]`` (forcing weights and goal offset), each primitive's update
weighted by its gate share of each trial, and the responsibility update of eqs. 2.58-2.60.
Cartesian primitives (:class:`torchmi.CartesianDMP`) have ``theta_i = [w_pos, w_orient,
delta_i]`` and, with ``learn_orientation_offsets``, a rotation-vector goal offset ``rho_i`` (3)
appended: primitive ``i`` turns to ``exp(rho_i / 2) q_goal`` (in the chart of the common
``q_goal``, so the gate still mixes one log error and the gated orientation stays unit).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn
from torch.func import functional_call

from .. import _rowwise as rowwise
from .._validation import (
    as_tensor,
    check_finite,
    check_generator,
    check_last_dim,
    check_positive,
)
from ..dmp import DMP, CartesianDMP, FinalVelocityDMP, PoseTrajectory, Trajectory
from ..errors import ShapeError
from ..history import FitHistory
from ..moe import MixtureOfExperts
from ..moe._gaussian import raw_from_cov
from .power import PoWERMemory

#: primitive classes a MoMP config may name (``"type"``; default ``"DMP"``)
_PRIMITIVE_TYPES = {"DMP": DMP, "FinalVelocityDMP": FinalVelocityDMP,
                    "CartesianDMP": CartesianDMP}


@dataclass
class MoMPPlan:
    """A batch of planned movements.

    Attributes:
        movement: the executed (gated) trajectory, ``y`` of shape ``(..., T, D)``.
        primitives: every primitive's own trajectory, ``y`` of shape ``(..., K, T, D)``.
        gate: ``(..., K)`` the gate of eq. 2.56 at the stimuli.
    """

    movement: Trajectory
    primitives: Trajectory
    gate: Tensor


class _Rollout(nn.Module):
    def __init__(self, dmp: DMP):
        super().__init__()
        self.dmp = dmp

    def forward(self, **kwargs) -> Trajectory:
        return self.dmp.rollout(**kwargs)


class MoMP(nn.Module):
    """A mixture of K movement primitives with a kernel gate, PoWER and responsibilities.

    Args:
        primitives: a batched :class:`torchmi.DMP` with ``batch_shape=(K,)`` (one imitated demo per
            primitive), or its ``config()`` dict (used by ``tm.load``).
        stimuli: ``(K, S)`` the stimulus each primitive was demonstrated for.
        bandwidth: kernel width ``h``, a number or ``(S,)`` per stimulus dimension.
        kappa: responsibility learning rate ``kappa`` (eq. 2.58).
        xi: exploration/exploitation trade-off ``xi`` (eq. 2.58).
        weight_std: initial exploration standard deviation of the forcing weights.
        offset_std: initial exploration standard deviation of the goal offsets (task units, m).
        learn_offsets: whether PoWER explores and adapts the goal offsets ``delta_i``.
        adapt_exploration: adapt the exploration scale by PoWER's reward-weighted variance.
        min_std_fraction: the adapted scale never falls below this fraction of the initial one.
        memory: rollouts kept by PoWER; n_best: how many of them enter each update.
        learn_timing: give every primitive a learnable duration factor ``exp(log_duration_i)``
            (``self.log_duration``, ``(K,)``, initially 0): primitive ``i`` runs in
            ``tau * exp(log_duration_i)`` (learned by the gradient learner; PoWER leaves it).
        timing_std: the scale of ``log_duration`` (its unit in the gradient learner).
        learn_orientation_offsets: Cartesian primitives only: give every primitive a learned
            orientation goal offset ``rho_i`` (``self.orientation_offset``, ``(K, 3)`` rotation
            vectors, initially 0; primitive ``i``'s goal orientation is ``exp(rho_i / 2) q``
            for the given goal ``q``), explored and updated by PoWER (the last 3 entries of
            ``theta_i``) and learned by the gradient learner.
        orientation_std: initial exploration standard deviation of ``rho`` (rad).
    """

    def __init__(self, primitives: DMP | dict, stimuli, bandwidth: float | Sequence[float],
                 kappa: float = 1.0, xi: float = 1.0, weight_std: float = 20.0,
                 offset_std: float = 0.03, learn_offsets: bool = True,
                 adapt_exploration: bool = True, min_std_fraction: float = 0.1,
                 memory: int = 200, n_best: int = 20,
                 gate_model: MixtureOfExperts | dict | None = None,
                 learn_timing: bool = False, timing_std: float = 0.05,
                 learn_orientation_offsets: bool = False, orientation_std: float = 0.1):
        super().__init__()
        if isinstance(primitives, dict):
            cfg = dict(primitives)
            kind = cfg.pop("type", "DMP")
            if kind not in _PRIMITIVE_TYPES:
                raise ValueError(f"primitives: unknown type {kind!r} in the config; expected one "
                                 f"of {sorted(_PRIMITIVE_TYPES)}")
            primitives = _PRIMITIVE_TYPES[kind](**cfg)
        if not isinstance(primitives, DMP | CartesianDMP):
            raise TypeError(f"primitives: expected a torchmi.DMP or torchmi.CartesianDMP "
                            f"(batch_shape=(K,)) or its config dict, got "
                            f"{type(primitives).__name__}")
        if len(primitives.batch_shape) != 1:
            raise ShapeError(f"primitives: expected a DMP with batch_shape=(K,), got batch_shape "
                             f"{tuple(primitives.batch_shape)}")
        self.primitives = primitives
        # functional_call needs a forward(); this wrapper's forward is the DMP's rollout.
        object.__setattr__(self, "_rollout", _Rollout(primitives))
        # Cartesian primitives: the weights of position and orientation (6 rows), goal offsets
        # of the position only (the orientation goal is the one given), poses (7) in and out
        self.cartesian = isinstance(primitives, CartesianDMP)
        K = primitives.batch_shape[0]
        D = 3 if self.cartesian else primitives.n_dims
        self.weight_rows = 6 if self.cartesian else D
        ref = self.weight_tensors()[0]
        x = as_tensor(stimuli, "stimuli", dtype=ref.dtype, device=ref.device)
        check_finite(x, "stimuli")
        if x.ndim != 2 or x.shape[0] != K:
            raise ShapeError(f"stimuli: expected shape ({K}, S), one stimulus per primitive, got "
                             f"{tuple(x.shape)}")
        h = as_tensor(bandwidth, "bandwidth", dtype=ref.dtype, device=ref.device)
        h = h.expand(x.shape[1]).clone() if h.ndim == 0 else h
        if h.shape != (x.shape[1],) or not bool((h > 0).all()):
            raise ValueError(f"bandwidth: expected a positive number or shape ({x.shape[1]},), "
                             f"got {bandwidth!r}")
        self.n_primitives, self.n_dims, self.stimulus_dim = K, D, x.shape[1]
        self.kappa = check_positive(kappa, "kappa")
        self.xi = check_positive(xi, "xi", allow_zero=True)
        self.weight_std = check_positive(weight_std, "weight_std", allow_zero=True)
        self.offset_std = check_positive(offset_std, "offset_std", allow_zero=True)
        self.learn_offsets = bool(learn_offsets)
        self.adapt_exploration = bool(adapt_exploration)
        self.min_std_fraction = check_positive(min_std_fraction, "min_std_fraction",
                                               allow_zero=True)
        if self.min_std_fraction > 1:
            raise ValueError(f"min_std_fraction: expected a fraction in [0, 1], got "
                             f"{min_std_fraction!r}")
        self.register_buffer("stimuli", x.clone())
        self.register_buffer("bandwidth", h)
        self.goal_offset = nn.Parameter(torch.zeros(K, D, dtype=ref.dtype, device=ref.device))
        self.learn_orientation_offsets = bool(learn_orientation_offsets)
        if self.learn_orientation_offsets and not self.cartesian:
            raise ValueError(f"learn_orientation_offsets: needs tm.CartesianDMP primitives, got "
                             f"{type(primitives).__name__}")
        self.orientation_std = check_positive(orientation_std, "orientation_std",
                                              allow_zero=True)
        # registered only when learned, so that checkpoints without it load unchanged
        self.orientation_offset = nn.Parameter(torch.zeros(K, 3, dtype=ref.dtype,
                                                           device=ref.device)) \
            if self.learn_orientation_offsets else None
        self.learn_timing = bool(learn_timing)
        self.timing_std = check_positive(timing_std, "timing_std")
        # registered only when learned, so that checkpoints without timing load unchanged
        self.log_duration = nn.Parameter(torch.zeros(K, dtype=ref.dtype, device=ref.device)) \
            if self.learn_timing else None
        # eqs. 2.59/2.60 accumulated over every trial seen; gamma follows from them (eq. 2.58).
        self.register_buffer("resp_n", torch.zeros(K, dtype=ref.dtype, device=ref.device))
        self.register_buffer("resp_s", torch.zeros(K, dtype=ref.dtype, device=ref.device))
        self.register_buffer("gamma", torch.ones(K, dtype=ref.dtype, device=ref.device))
        scales = [self.weight_std, self.offset_std] + (
            [self.orientation_std] if self.learn_orientation_offsets else [])
        self.register_buffer("std", torch.tensor(scales, dtype=ref.dtype,
                                                 device=ref.device).repeat(K, 1))
        self.power = PoWERMemory(K, self.n_params, memory=memory, n_best=n_best)
        if isinstance(gate_model, dict):
            gate_model = MixtureOfExperts(**gate_model)
        if gate_model is not None:
            self._check_gate_model(gate_model)
            gate_model = gate_model.to(ref)
        self.gate_model = gate_model

    def config(self) -> dict:
        """JSON-serialisable constructor arguments (``tm.save`` / ``tm.load``)."""
        prim = self.primitives.config()
        if type(self.primitives) is not DMP:  # e.g. a FinalVelocityDMP
            prim = {**prim, "type": type(self.primitives).__name__}
        return {"primitives": prim, "stimuli": self.stimuli.tolist(),
                "bandwidth": self.bandwidth.tolist(), "kappa": self.kappa, "xi": self.xi,
                "weight_std": self.weight_std, "offset_std": self.offset_std,
                "learn_offsets": self.learn_offsets, "adapt_exploration": self.adapt_exploration,
                "min_std_fraction": self.min_std_fraction, "memory": self.power.memory,
                "n_best": self.power.n_best, "learn_timing": self.learn_timing,
                "timing_std": self.timing_std,
                "learn_orientation_offsets": self.learn_orientation_offsets,
                "orientation_std": self.orientation_std,
                "gate_model": None if self.gate_model is None else self.gate_model.config()}

    # --------------------------------------------------------------------- parameters
    def weight_tensors(self) -> list[Tensor]:
        """The primitives' forcing weights, each ``(K, rows, N)``: a DMP's ``weights``; a
        Cartesian DMP's position then orientation weights."""
        if isinstance(self.primitives, CartesianDMP):
            return [self.primitives.position.weights, self.primitives.orientation.weights]
        return [self.primitives.weights]

    def _weight_names(self) -> list[str]:
        return (["dmp.position.weights", "dmp.orientation.weights"] if self.cartesian
                else ["dmp.weights"])

    @property
    def n_params(self) -> int:
        """``P = R*N + D (+ 3)``: forcing weights (``R`` rows: D, or 6 for Cartesian primitives),
        goal offset (D; the position's for Cartesian primitives) and, with
        ``learn_orientation_offsets``, the orientation goal offset (3) of one primitive."""
        return self.weight_rows * self.primitives.n_basis + self.n_dims + (
            3 if self.learn_orientation_offsets else 0)

    def _offsets(self) -> list[Tensor]:
        """The goal offsets in ``theta``'s order: position, then orientation if learned."""
        return [self.goal_offset] + ([self.orientation_offset]
                                     if self.orientation_offset is not None else [])

    def theta(self) -> Tensor:
        """``(K, P)`` every primitive's parameter vector ``[w_i.flatten(), delta_i (, rho_i)]``."""
        K = self.n_primitives
        return torch.cat([w.reshape(K, -1) for w in self.weight_tensors()] + self._offsets(),
                         dim=-1)

    @torch.no_grad()
    def set_theta(self, theta: Tensor) -> None:
        """Write ``(K, P)`` parameter vectors back into the weights and goal offsets."""
        ref = self.goal_offset
        theta = check_finite(as_tensor(theta, "theta", dtype=ref.dtype, device=ref.device),
                             "theta")
        if theta.shape != (self.n_primitives, self.n_params):
            raise ShapeError(f"theta: expected shape ({self.n_primitives}, {self.n_params}), got "
                             f"{tuple(theta.shape)}")
        start = 0
        for w in self.weight_tensors() + self._offsets():
            size = w[0].numel()
            w.copy_(theta[:, start:start + size].reshape(w.shape))
            start += size

    def _std_vector(self) -> Tensor:
        """``(K, P)`` exploration standard deviation of every parameter."""
        DN = self.weight_rows * self.primitives.n_basis
        off = self.std[:, 1:2] if self.learn_offsets else torch.zeros_like(self.std[:, 1:2])
        blocks = [self.std[:, :1].expand(-1, DN), off.expand(-1, self.n_dims)]
        if self.learn_orientation_offsets:
            blocks.append(self.std[:, 2:3].expand(-1, 3))
        return torch.cat(blocks, dim=-1)

    def explore(self, x, generator: torch.Generator | None = None,
                noise: Tensor | None = None) -> Tensor:
        """Gaussian exploration of the executed movement for stimuli ``x (J, S)``: ``(J, P)``.

        One ``eps_j ~ N(0, diag(sigma_j^2))`` per trial, added to every primitive (so the gated
        movement of eq. 2.56 is explored by exactly ``eps_j``, as in Muelling et al. 2010); the
        scale ``sigma_j = sum_i g_i(x_j) sigma_i`` mixes the primitives' adapted scales.
        ``noise``: standard-normal draws ``(J, P)`` to scale instead of drawing them (a
        distributed run draws a whole batch's on every rank and keeps its own trials' rows).
        """
        check_generator(generator)
        std = rowwise.matmul(self.gate(x), self._std_vector())         # (J, P)
        if noise is None:
            noise = torch.randn(std.shape, generator=generator, dtype=std.dtype,
                                device=std.device)
        return noise * std

    # --------------------------------------------------------------------------- gate
    def _check_stimulus(self, x) -> Tensor:
        ref = self.stimuli
        x = as_tensor(x, "x", dtype=ref.dtype, device=ref.device)
        check_finite(x, "x")
        check_last_dim(x, "x", self.stimulus_dim, "stimulus dimension")
        return x

    def log_kernel(self, x) -> Tensor:
        """``log k(x - x_i)``, ``(..., S) -> (..., K)``: ``-sum_s (x_s - x_is)^2 / (2 h_s^2)``."""
        x = self._check_stimulus(x)
        d = (x[..., None, :] - self.stimuli) / self.bandwidth
        return -0.5 * d.square().sum(-1)

    def gate(self, x) -> Tensor:
        """The gate of eq. 2.56, ``(..., S) -> (..., K)``: ``gamma_i k_i / sum_j gamma_j k_j``.

        Computed in log space, so stimuli far from every ``x_i`` still get a proper gate (the
        nearest primitive) instead of 0/0.
        """
        if self.gate_model is not None:
            g = self.gate_model.gate(self._check_stimulus(x))
            log_k = g.clamp_min(torch.finfo(g.dtype).tiny).log()
        else:
            log_k = self.log_kernel(x)
        return torch.softmax(log_k + self.gamma.log(), dim=-1)

    def _check_gate_model(self, moe: MixtureOfExperts) -> None:
        if not isinstance(moe, MixtureOfExperts) or moe.gate_type != "gaussian" or \
                moe.n_experts != self.n_primitives or moe.in_dim != self.stimulus_dim:
            raise ValueError(f"gate_model: expected a tm.MixtureOfExperts with gate='gaussian', "
                             f"n_experts={self.n_primitives} and in_dim={self.stimulus_dim}, got "
                             f"{moe!r}")

    def fit_gate(self, x, t, n_iter: int = 50, gate_covariance: str = "full",
                 reg_covar: float = 1e-4, tol: float = 1e-8) -> FitHistory:
        """Fit the gate as the Gaussian gate of a :class:`torchmi.MixtureOfExperts` by EM.

        The kernel gate of eq. 2.56 is a Gaussian gate (Xu, Jordan & Hinton 1994; seed eq. 2.33)
        with priors ``a_i ~ 1``, means ``x_i`` and covariances ``h^2 I``. This fits such a gate,
        with learned priors, means and (full/diag/spherical) covariances, together with linear
        experts ``t ~ A_i [1, x]``, by EM on trial data, starting from the kernel gate, so that
        component ``i`` stays primitive ``i``'s. ``t`` is any outcome that differs between the
        primitives' regions, e.g. the catch correction that worked (true minus predicted catch
        point). Afterwards :meth:`gate` is ``gamma_i g_i(x) / sum_j gamma_j g_j(x)`` with the
        fitted gate ``g`` (``self.gate_model``; the experts are kept there too).

        Args:
            x: ``(J, S)`` stimuli; t: ``(J, T)`` outcomes.
            n_iter, tol, reg_covar: passed to :meth:`MixtureOfExperts.fit_em`.
            gate_covariance: ``"full"``, ``"diag"`` or ``"spherical"``.

        Returns:
            the EM :class:`torchmi.FitHistory` (joint log-likelihood never decreases).
        """
        x = self._check_stimulus(x)
        ref = self.stimuli
        t = as_tensor(t, "t", dtype=ref.dtype, device=ref.device)
        check_finite(t, "t")
        if t.ndim != 2 or t.shape[0] != x.shape[0]:
            raise ShapeError(f"t: expected shape ({x.shape[0]}, T), one outcome per stimulus, "
                             f"got {tuple(t.shape)}")
        K, S = self.n_primitives, self.stimulus_dim
        moe = MixtureOfExperts(S, t.shape[1], K, gate="gaussian",
                               gate_covariance=gate_covariance).to(ref)
        with torch.no_grad():  # start from the kernel gate: a_i = 1/K, mu_i = x_i, S_i = h^2 I
            moe.gate_means.copy_(self.stimuli)
            cov = torch.diag_embed(self.bandwidth.square()).expand(K, S, S)
            moe.gate_scale.copy_(raw_from_cov(cov, gate_covariance, 0.0))
        hist = moe.fit_em(x, t, n_iter=n_iter, tol=tol, init=None, reg_covar=reg_covar)
        self.gate_model = moe
        return hist

    # ------------------------------------------------------------------------ rollout
    def rollouts(self, y0, goal, tau, n_steps: int | None = None, dt: float | None = None,
                 eps: Tensor | None = None, coupling=None, goal_velocity=None) -> Trajectory:
        """Every primitive rolled out from ``y0`` to ``goal + delta_i`` in time ``tau``
        (``tau * exp(log_duration_i)`` with ``learn_timing``).

        Args:
            y0: ``(..., D)`` start (e.g. the arm's current end-effector position).
            goal: ``(..., D)`` target (e.g. the predicted catch point).
            tau: ``(...)`` movement durations in seconds.
            eps: optional ``(..., P)`` exploration (from :meth:`explore`) added to every
                primitive's parameters.
            coupling: optional coupling term ``C(t, y, yd)`` (e.g. obstacle avoidance) for every
                primitive's rollout (see :meth:`torchmi.DMP.rollout`).
            goal_velocity: optional ``(..., D)`` velocity every primitive passes its goal with
                at ``tau`` (units per second of the rollout's clock); only for
                :class:`torchmi.FinalVelocityDMP` primitives (default: their demos').

        Returns:
            :class:`Trajectory` with ``y``, ``yd``, ``ydd`` of shape ``(..., K, T, D)``.
        """
        DN = self.weight_rows * self.primitives.n_basis
        theta = self.theta()
        if eps is not None:
            if eps.ndim == 0 or eps.shape[-1] != self.n_params:
                raise ShapeError(f"eps: expected shape (..., {self.n_params}), got "
                                 f"{tuple(eps.shape)}")
            theta = theta + eps[..., None, :]
        weights = theta[..., :DN].reshape(*theta.shape[:-1], self.weight_rows, -1)
        ref = theta
        y0 = check_finite(as_tensor(y0, "y0", dtype=ref.dtype, device=ref.device), "y0")
        goal = check_finite(as_tensor(goal, "goal", dtype=ref.dtype, device=ref.device), "goal")
        width = 7 if self.cartesian else self.n_dims
        meaning = "poses [x, y, z, qw, qx, qy, qz]" if self.cartesian else "the primitives' n_dims"
        check_last_dim(y0, "y0", width, meaning)
        check_last_dim(goal, "goal", width, meaning)
        tau = as_tensor(tau, "tau", dtype=ref.dtype, device=ref.device)
        goals = goal[..., None, :self.n_dims] + theta[..., DN:DN + self.n_dims]
        extra = {}
        if self.cartesian:  # the offset moves the goal position; the orientation goal is kept
            rot = goal[..., None, 3:]
            shape = torch.broadcast_shapes(goals.shape[:-1], rot.shape[:-1])
            goals = torch.cat([goals.expand(*shape, 3), rot.expand(*shape, 4)], -1)
            if self.learn_orientation_offsets:   # ... and turned by exp(rho_i / 2), same chart
                extra["orientation_offset"] = theta[..., DN + 3:]
        tau = tau[..., None]
        if self.log_duration is not None:
            tau = tau * self.log_duration.exp()                          # (..., K)
        if coupling is not None and isinstance(self.primitives, FinalVelocityDMP):
            raise TypeError("coupling: tm.FinalVelocityDMP primitives take no coupling term")
        if goal_velocity is not None:
            if not isinstance(self.primitives, FinalVelocityDMP):
                raise TypeError(f"goal_velocity: needs tm.FinalVelocityDMP primitives, this "
                                f"MoMP has {type(self.primitives).__name__}")
            gd = check_finite(as_tensor(goal_velocity, "goal_velocity", dtype=ref.dtype,
                                        device=ref.device), "goal_velocity")
            check_last_dim(gd, "goal_velocity", self.n_dims, "the primitives' n_dims")
            extra["goal_velocity"] = gd[..., None, :]
        return self._rollout_with(weights, y0[..., None, :], goals, tau, n_steps, dt, coupling,
                                  **extra)

    def _rollout_with(self, weights: Tensor, y0: Tensor, goal: Tensor, tau: Tensor,
                      n_steps: int | None, dt: float | None, coupling=None,
                      **extra) -> Trajectory:
        """``primitives.rollout`` with the weights replaced by ``weights (..., K, D, N)``
        (``extra``: further rollout arguments, e.g. a final-velocity primitive's
        ``goal_velocity``)."""
        kwargs = {"y0": y0, "goal": goal, "tau": tau, "n_steps": n_steps, "dt": dt, **extra}
        if coupling is not None:
            kwargs["coupling"] = coupling
        names = self._weight_names()
        parts = weights.split([weights.shape[-2] // len(names)] * len(names), dim=-2)
        return functional_call(self._rollout, dict(zip(names, parts, strict=True)),
                               kwargs=kwargs)

    def plan(self, x, y0, goal, tau, n_steps: int | None = None, dt: float | None = None,
             eps: Tensor | None = None, coupling=None, goal_velocity=None) -> MoMPPlan:
        """Gated movement for stimuli ``x`` (eq. 2.56).

        Args:
            x: ``(..., S)`` stimuli; y0, goal ``(..., D)``; tau ``(...)``; eps ``(..., P)``;
            coupling: optional coupling term for every primitive (:meth:`rollouts`);
            goal_velocity: ``(..., D)`` final velocity of every primitive (final-velocity
                primitives only, :meth:`rollouts`): the gated movement passes its goal with it.

        Returns:
            :class:`MoMPPlan` with the executed movement ``(..., T, D)``, the K primitives'
            trajectories ``(..., K, T, D)`` and the gate ``(..., K)``.
        """
        g = self.gate(x)
        each = self.rollouts(y0, goal, tau, n_steps=n_steps, dt=dt, eps=eps, coupling=coupling,
                             goal_velocity=goal_velocity)
        w = g[..., :, None, None]

        def mix(v: Tensor) -> Tensor:
            return (w * v).sum(-3)

        if isinstance(each, PoseTrajectory):
            # every primitive's orientation is its log error xi to the same goal orientation:
            # mixed in that tangent space, the gated orientation stays a unit quaternion
            movement = PoseTrajectory(t=each.t, y=mix(each.y), yd=mix(each.yd),
                                      ydd=mix(each.ydd), xi=mix(each.xi), xid=mix(each.xid),
                                      xidd=mix(each.xidd), goal_q=each.goal_q[..., 0, :])
        else:
            movement = Trajectory(t=each.t, y=mix(each.y), yd=mix(each.yd), ydd=mix(each.ydd))
        return MoMPPlan(movement=movement, primitives=each, gate=g)

    # ----------------------------------------------------------------------- learning
    @torch.no_grad()
    def update_responsibilities(self, x, rewards, weight=None) -> Tensor:
        """Responsibility update, eqs. 2.58-2.60, accumulated over all trials seen so far.

        ``n_i += sum_t g_i(x_t)``, ``s_i += sum_t g_i(x_t) r_t`` with the gate ``g`` under the
        current ``gamma``, then ``gamma_i = exp(kappa (s_i - n_i) / (xi n_i + 1))``.

        Args:
            x: ``(J, S)`` stimuli of J trials; rewards: ``(J,)`` in [0, 1];
            weight: optional ``(J,)`` trial weights (e.g. a lower weight for imagined trials).

        Returns:
            the new ``gamma`` ``(K,)``.
        """
        r = self._check_rewards(rewards, "rewards")
        g = self.gate(x)
        if g.shape[:-1] != r.shape:
            raise ShapeError(f"x and rewards: expected x (J, S) with rewards (J,), got x "
                             f"{tuple(g.shape[:-1])} and rewards {tuple(r.shape)}")
        if weight is not None:
            g = g * self._check_weight(weight, r)[..., None]
        self.resp_n += g.sum(0)
        self.resp_s += (g * r[..., None]).sum(0)
        self.gamma.copy_(torch.exp(self.kappa * (self.resp_s - self.resp_n)
                                   / (self.xi * self.resp_n + 1.0)))
        return self.gamma.clone()

    @torch.no_grad()
    def update(self, x, eps: Tensor, rewards, shares: Tensor | None = None,
               weight=None, responsibilities: bool = True) -> dict:
        """One learning step from J trials: PoWER on the parameters and the responsibilities.

        Args:
            x: ``(J, S)`` the trials' stimuli.
            eps: ``(J, P)`` the exploration each trial used (from :meth:`explore`).
            rewards: ``(J,)`` in [0, 1].
            shares: ``(J, K)`` each primitive's share of each trial; default: the gate at ``x``
                (pass a one-hot when a pre-selection executed a single primitive).
            weight: optional ``(J,)`` trial weights (real vs imagined trials).
            responsibilities: also run :meth:`update_responsibilities`.

        Returns:
            a dict of statistics: mean reward, mean exploration scale of weights and offsets.
        """
        r = self._check_rewards(rewards, "rewards")
        x = self._check_stimulus(x)
        if x.shape[:-1] != r.shape:
            raise ShapeError(f"rewards: expected one reward per trial of x {tuple(x.shape)}, got "
                             f"shape {tuple(r.shape)}")
        eps = check_finite(as_tensor(eps, "eps", dtype=r.dtype, device=r.device), "eps")
        if shares is None:
            shares = self.gate(x)
        w = r if weight is None else r * self._check_weight(weight, r)
        theta = self.theta()
        if eps.shape != (r.shape[0], self.n_params):
            raise ShapeError(f"eps: expected shape ({r.shape[0]}, {self.n_params}), got "
                             f"{tuple(eps.shape)}")
        self.power.add(theta + eps[:, None, :], shares, w)
        new_theta, var, ok = self.power.update(theta)
        self.set_theta(new_theta)
        if self.adapt_exploration:
            DN = self.weight_rows * self.primitives.n_basis
            D = self.n_dims
            init = torch.tensor([self.weight_std, self.offset_std] + (
                [self.orientation_std] if self.learn_orientation_offsets else []),
                dtype=var.dtype, device=var.device)
            # One scale per block: the weight block's variance averaged over its D*N entries.
            blocks = [var[:, :DN].mean(-1), var[:, DN:DN + D].mean(-1)]
            if self.learn_orientation_offsets:
                blocks.append(var[:, DN + D:].mean(-1))
            block = torch.stack(blocks, dim=-1).sqrt()
            block = torch.maximum(block, self.min_std_fraction * init)
            block = torch.minimum(block, init)
            self.std.copy_(torch.where(ok[:, None], block, self.std))
        if responsibilities:
            self.update_responsibilities(x, r, weight)
        out = {"reward": float(r.mean()), "weight_std": float(self.std[:, 0].mean()),
               "offset_std": float(self.std[:, 1].mean())}
        if self.learn_orientation_offsets:
            out["orientation_std"] = float(self.std[:, 2].mean())
        return out

    # ------------------------------------------------------------------------ checks
    def _check_rewards(self, rewards, name: str) -> Tensor:
        r = as_tensor(rewards, name, dtype=self.stimuli.dtype, device=self.stimuli.device)
        check_finite(r, name)
        if r.ndim != 1:
            raise ShapeError(f"{name}: expected shape (J,), got {tuple(r.shape)}")
        if bool(((r < 0) | (r > 1)).any()):
            raise ValueError(f"{name}: expected rewards in [0, 1] (eq. 2.58), got range "
                             f"[{float(r.min()):.3g}, {float(r.max()):.3g}]")
        return r

    def _check_weight(self, weight, r: Tensor) -> Tensor:
        w = as_tensor(weight, "weight", dtype=r.dtype, device=r.device)
        w = w.expand_as(r) if w.ndim == 0 else w
        check_finite(w, "weight")
        if w.shape != r.shape or bool((w < 0).any()):
            raise ValueError(f"weight: expected non-negative trial weights of shape "
                             f"{tuple(r.shape)}, got {tuple(w.shape)}")
        return w

