"""Joint tracking control of an arm: a servo drive with latency, and the closed loop around it.

The pieces are kept apart so that any rigid-body model can reuse them (:class:`ArmDynamics` for
the planar arm; a serial-chain model only needs the two methods of :class:`RigidBody`):

* :class:`JointServo`: what a joint drive does with a stream of set-points: the command reaches
  the drive ``delay`` seconds late, its speed is limited (set-point slew rate), and a PD law with
  gravity compensation turns it into a saturated torque,

      tau = clip(K_p (r - q) + K_d (r' - q') + g(q), -tau_max, tau_max);

* :func:`track`: the closed loop, integrating ``M(q) q'' = tau - h(q, q')`` with semi-implicit
  Euler steps (the servo runs at every step, so at least at ``1 / control_dt``; each
  trajectory of a batch on its own steps, so its result does not depend on the batch).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_finite, check_int, check_positive
from ..errors import ShapeError
from ..history import FitHistory


class RigidBody(Protocol):
    """What :func:`track` needs of a rigid-body model of an ``n``-joint arm."""

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """Joint accelerations ``(..., n)`` under joint torques ``tau (..., n)``."""

    def gravity_torque(self, q: Tensor) -> Tensor:
        """Joint torques ``(..., n)`` that hold the arm still against gravity at ``q``."""


def register_positive(module: nn.Module, name: str, value, n: int, learn: bool,
                      allow_zero: bool = False, dtype: torch.dtype | None = None) -> None:
    """Register ``log_<name>`` (``(n,)``) so that ``exp`` of it is positive by construction.

    A learnable quantity is an ``nn.Parameter``, a fixed one a buffer. ``allow_zero`` admits 0
    (stored as ``-inf`` when fixed; a learnable 0 starts at ``1e-6``, where ``exp`` can move).
    """
    if not isinstance(value, Tensor) and dtype is not None:
        value = [float(v) for v in value] if isinstance(value, Sequence) else float(value)
        value = torch.tensor(value, dtype=dtype)  # no float32 detour for float64 modules
    t = as_tensor(value, name, dtype=dtype).detach().clone()
    if t.ndim == 0:
        t = t.expand(n).clone()
    if t.shape != (n,):
        raise ShapeError(f"{name}: expected a number or {n} numbers (one per joint), "
                         f"got shape {tuple(t.shape)}")
    check_finite(t, name)
    if bool((t < 0).any()) or (not allow_zero and bool((t == 0).any())):
        raise ValueError(f"{name}: expected values {'>= 0' if allow_zero else '> 0'}, "
                         f"got {t.tolist()}")
    if learn:
        module.register_parameter(f"log_{name}", nn.Parameter(t.clamp_min(1e-6).log()))
    else:
        module.register_buffer(f"log_{name}", t.log())


def _positive(module: nn.Module, name: str) -> Tensor:
    return getattr(module, f"log_{name}").exp()


class JointServo(nn.Module):
    """A joint position drive: delayed, speed-limited set-points and saturated PD + gravity.

    At time ``t`` the drive sees the reference ``q_ref`` as it was at ``t - delay`` (linear
    interpolation between the reference samples; the first sample before that), moves its
    set-point ``r`` towards it at no more than ``velocity_limit`` (rad/s) and applies
    ``tau = clip(K_p (r - q) + K_d (r' - q') + g(q), +-torque_limit)`` with ``g`` the gravity
    torque of the arm model it drives and ``r'`` the set-point's own rate. All quantities are
    per joint (a number broadcasts).

    Args:
        n_joints: number of joints.
        kp, kd: PD gains (N m/rad, N m s/rad), > 0.
        delay: actuation latency in seconds, >= 0 (differentiable: fractional delays interpolate).
        torque_limit: largest joint torque (N m), > 0.
        velocity_limit: largest set-point speed (rad/s), > 0.
        control_dt: longest servo/integration step (s); each sample interval of a reference is
            split into the same number of steps (per trajectory: :meth:`substeps`), so the
            servo runs at least at ``1/control_dt``.
        dtype: of the stored quantities (default: torch's default dtype).
        learn: names of the quantities to register as learnable ``nn.Parameter``s
            (``"gains"``, ``"delay"``); the others are buffers.

    The defaults (two joints; per-joint pairs apply to shoulder and elbow) are a stiff but
    torque- and speed-limited drive with 10 ms latency: slow movements track within about a
    centimetre, the fast catches of an untrained :func:`catching_momp` lag by several
    (README, "The body").
    """

    def __init__(self, n_joints: int, kp: float | Sequence[float] = (1200.0, 600.0),
                 kd: float | Sequence[float] = (100.0, 50.0), delay: float = 0.01,
                 torque_limit: float | Sequence[float] = (300.0, 150.0),
                 velocity_limit: float | Sequence[float] = 12.0, control_dt: float = 0.005,
                 learn: Sequence[str] = (), dtype: torch.dtype | None = None) -> None:
        super().__init__()
        unknown = set(learn) - {"gains", "delay"}
        if unknown:
            raise ValueError(f"learn: unknown servo quantities {sorted(unknown)}; "
                             "expected 'gains' and/or 'delay'")
        self.n_joints = int(n_joints)
        kw = {"n": n_joints, "dtype": dtype}
        register_positive(self, "kp", kp, learn="gains" in learn, **kw)
        register_positive(self, "kd", kd, learn="gains" in learn, **kw)
        register_positive(self, "delay", [check_positive(delay, "delay", allow_zero=True)],
                          n=1, learn="delay" in learn, allow_zero=True, dtype=dtype)
        register_positive(self, "torque_limit", torque_limit, learn=False, **kw)
        register_positive(self, "velocity_limit", velocity_limit, learn=False, **kw)
        self.control_dt = check_positive(control_dt, "control_dt")

    kp = property(lambda self: _positive(self, "kp"), doc="``(n,)`` proportional gains.")
    kd = property(lambda self: _positive(self, "kd"), doc="``(n,)`` derivative gains.")
    delay = property(lambda self: _positive(self, "delay")[0], doc="Latency (s), a 0-d tensor.")
    torque_limit = property(lambda self: _positive(self, "torque_limit"), doc="``(n,)`` N m.")
    velocity_limit = property(lambda self: _positive(self, "velocity_limit"), doc="``(n,)``.")

    def config(self) -> dict:
        """Constructor kwargs as plain numbers (current values)."""
        return {"n_joints": self.n_joints, "kp": self.kp.tolist(), "kd": self.kd.tolist(),
                "delay": float(self.delay.detach()), "torque_limit": self.torque_limit.tolist(),
                "velocity_limit": self.velocity_limit.tolist(), "control_dt": self.control_dt}

    def substeps(self, dt: Tensor) -> Tensor:
        """Integration steps per reference sample, per trajectory: ``m = max(1, ceil(dt /
        control_dt))`` (a long tensor of ``dt``'s shape), so a trajectory's discretisation is
        its own, whatever the batch it runs in."""
        # in float64, as math.ceil(float(dt) / control_dt) (a float32 dt is exact in float64)
        dt = check_intervals(torch.as_tensor(dt).detach(), dtype=torch.float64)
        return torch.ceil(dt / self.control_dt - 1e-9).clamp_min(1).long()

    def delayed(self, q_ref: Tensor, dt: Tensor, m: Tensor) -> Tensor:
        """The reference as the drive receives it, on each trajectory's fine grid of ``m`` steps
        per sample.

        ``q_ref (..., T, n)``; ``dt`` and ``m`` (:meth:`substeps`) broadcastable to
        ``q_ref.shape[:-2]`` -> ``(..., S, n)`` with ``S = (T - 1) max(m) + 1`` and a
        trajectory's fine step ``j`` at time ``j dt / m``: ``q_ref((j dt / m - delay) / dt)``,
        linearly interpolated, clamped to the first/last sample (so a trajectory with fewer
        substeps than the batch's most holds its last sample after its own ``(T - 1) m``-th
        step).
        """
        T = q_ref.shape[-2]
        m = torch.as_tensor(m, device=q_ref.device)
        S = (T - 1) * int(m.max()) + 1
        steps = torch.arange(S, dtype=q_ref.dtype, device=q_ref.device) / m[..., None].to(q_ref)
        u = (steps - (self.delay.to(q_ref) / dt)[..., None]).clamp(0, T - 1)      # (..., S)
        lo = u.detach().floor().clamp(max=T - 2).long() if T > 1 else torch.zeros_like(u).long()
        frac = (u - lo.to(u))[..., None]
        batch = torch.broadcast_shapes(q_ref.shape[:-2], u.shape[:-1])
        q_ref = q_ref.expand(*batch, *q_ref.shape[-2:])
        lo = lo.expand(*batch, lo.shape[-1])
        idx = lo[..., None].expand(*lo.shape, q_ref.shape[-1])
        a = q_ref.gather(-2, idx)
        if T == 1:
            return a
        b = q_ref.gather(-2, idx + 1)
        return a + frac.expand_as(a) * (b - a)

    def slew(self, r_prev: Tensor, target: Tensor, h: Tensor) -> Tensor:
        """Next set-point: ``r_prev`` moved towards ``target`` by at most ``velocity_limit h``."""
        step = self.velocity_limit.to(target) * h[..., None]
        return r_prev + torch.maximum(torch.minimum(target - r_prev, step), -step)

    def torque(self, q: Tensor, qd: Tensor, r: Tensor, rd: Tensor, gravity: Tensor) -> Tensor:
        """``clip(K_p (r - q) + K_d (r' - q') + g, +-tau_max)``, all ``(..., n)``."""
        lim = self.torque_limit.to(q)
        tau = self.kp.to(q) * (r - q) + self.kd.to(q) * (rd - qd) + gravity
        return torch.maximum(torch.minimum(tau, lim), -lim)


def check_intervals(dt, **like) -> Tensor:
    """``dt`` (a float or a tensor) as a tensor (``like``: its dtype/device) of sample
    intervals, each finite and > 0."""
    dt = as_tensor(dt, "dt", **like)
    check_finite(dt, "dt")
    if bool((dt <= 0).any()):
        raise ValueError(f"dt: expected sample intervals > 0, got min {float(dt.min())}")
    return dt


def check_reference(q_ref, dt, n_joints: int) -> tuple[Tensor, Tensor, torch.Size]:
    """Validate a joint reference ``q_ref (..., T, n_joints)`` and its sample interval ``dt``
    (a float or broadcastable to ``q_ref.shape[:-2]``, > 0).

    Returns ``q_ref``, ``dt`` as tensors and the broadcast batch shape."""
    q_ref = as_tensor(q_ref, "q_ref")
    if q_ref.ndim < 2 or q_ref.shape[-1] != n_joints:
        raise ShapeError(f"q_ref: expected shape (..., T, {n_joints}) (one angle per "
                         f"joint), got {tuple(q_ref.shape)}")
    if q_ref.numel() == 0:
        raise ValueError(f"q_ref: expected at least one trajectory of at least one sample, got "
                         f"shape {tuple(q_ref.shape)}")
    check_finite(q_ref, "q_ref")
    dt = check_intervals(dt, dtype=q_ref.dtype, device=q_ref.device)
    try:
        batch = torch.broadcast_shapes(q_ref.shape[:-2], dt.shape)
    except RuntimeError as exc:
        raise ShapeError(f"dt: expected a float or a shape broadcastable to q_ref's batch "
                         f"{tuple(q_ref.shape[:-2])}, got {tuple(dt.shape)}") from exc
    return q_ref, dt, batch


def sample_steps(m: Tensor, n_samples: int) -> tuple[list[bool], Tensor]:
    """Where the reference samples lie on a batch's fine grid, trajectory ``i``'s sample ``k``
    at fine step ``k m_i`` (:meth:`JointServo.delayed`).

    ``m (...)`` per-trajectory substeps -> ``record``, ``S = (T - 1) max(m) + 1`` Python bools
    (fine step ``j`` is some trajectory's sample: a loop over time records its state there), and
    ``index (..., T)``: trajectory ``i``'s sample ``k`` is the ``index[i, k]``-th recorded state.
    With one ``m`` for the whole batch, every ``m``-th step is recorded and ``index`` is
    ``0, 1, ..., T - 1``.
    """
    fine = torch.arange(n_samples, device=m.device) * m[..., None]           # (..., T)
    steps = fine.unique()                                                    # sorted
    record = torch.zeros((n_samples - 1) * int(m.max()) + 1, dtype=torch.bool, device=m.device)
    record[steps] = True
    return record.tolist(), torch.searchsorted(steps, fine)


def initial_state(x, name: str, default: Tensor, like: Tensor) -> Tensor:
    """The start ``q0`` / ``qd0`` of an execution: ``x`` (None: ``default``, ``(..., n)``) as a
    finite tensor in ``like``'s dtype and device, broadcast to ``default``'s shape."""
    if x is not None:
        x = as_tensor(x, name, dtype=like.dtype, device=like.device).expand(default.shape)
    return check_finite(default if x is None else x, name)


def track(body: RigidBody, servo: JointServo, q_ref: Tensor, dt: float | Tensor,
          q0: Tensor | None = None, qd0: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Execute a joint reference with ``servo`` on ``body`` (closed loop, batched).

    Semi-implicit Euler on each trajectory's fine grid of :meth:`JointServo.delayed` (``m``
    steps per sample of :meth:`JointServo.substeps`, step ``h = dt / m``)::

        r_j = slew(r_{j-1}, q_ref(t_j - delay)),  tau_j = servo.torque(q_j, q'_j, r_j, r'_j, g(q_j))
        q'_{j+1} = q'_j + h M(q_j)^{-1} (tau_j - h(q_j, q'_j)),   q_{j+1} = q_j + h q'_{j+1}

    A trajectory's result is its own, whatever the batch: all run for the batch's most fine
    steps, each sampled at its own every ``m``-th.

    Args:
        body: the rigid-body model (:class:`RigidBody`).
        servo: the drive.
        q_ref: ``(..., T, n)`` joint reference sampled every ``dt``.
        dt: sample interval, a float or a tensor broadcastable to ``q_ref.shape[:-2]``
            (per-trajectory intervals).
        q0, qd0: ``(..., n)`` initial state (default: the first reference sample, at rest).

    Returns:
        executed ``q, qd`` of shape ``(..., T, n)`` at the reference's sample times;
        differentiable w.r.t. ``q_ref``, ``dt`` and every parameter of ``body`` and ``servo``.
    """
    q_ref, dt, batch = check_reference(q_ref, dt, servo.n_joints)
    dt = dt.expand(batch)
    m = servo.substeps(dt)
    h = dt / m
    target = servo.delayed(q_ref, dt, m)                          # (..., S, n)
    record, index = sample_steps(m, q_ref.shape[-2])
    n = q_ref.shape[-1]
    q = initial_state(q0, "q0", target[..., 0, :], q_ref)
    qd = initial_state(qd0, "qd0", torch.zeros_like(q), q_ref)
    r = target[..., 0, :]
    qs, qds = [q], [qd]
    hv = h[..., None]
    for j in range(target.shape[-2] - 1):  # time integration: sequential by nature
        r_new = servo.slew(r, target[..., j, :], h)
        tau = servo.torque(q, qd, r_new, (r_new - r) / hv, body.gravity_torque(q))
        r = r_new
        qd = qd + hv * body.forward_dynamics(q, qd, tau)
        q = q + hv * qd
        if record[j + 1]:
            qs.append(q)
            qds.append(qd)
    index = index[..., None].expand(*batch, index.shape[-1], n)   # each trajectory's samples
    return torch.stack(qs, -2).gather(-2, index), torch.stack(qds, -2).gather(-2, index)


def fit_execution(body: nn.Module, q_ref: Tensor, q: Tensor, dt: float | Tensor,
                  n_iter: int = 20, lr: float = 1.0) -> FitHistory:
    """Fit a body model's learnable parameters to observed executions (the self-model's
    capture): :meth:`ArmDynamics.fit` and :meth:`SerialDynamics.fit`.

    Minimises the mean squared joint error ``mean |body.simulate(q_ref, dt, q0=q[:, 0]) - q|^2``
    by L-BFGS (strong Wolfe line search); a step that makes the loss non-finite restores the
    best iterate. Returns the :class:`FitHistory` (also ``body.history``).
    """
    check_int(n_iter, "n_iter", minimum=0)
    q_ref, q = as_tensor(q_ref, "q_ref"), as_tensor(q, "q")
    if q.shape != q_ref.shape:
        raise ValueError(f"q: expected the shape of q_ref {tuple(q_ref.shape)}, "
                         f"got {tuple(q.shape)}")
    params = [p for p in body.parameters() if p.requires_grad]
    hist = FitHistory(method="lbfgs")
    body.history = hist
    if not params or n_iter == 0:
        return hist
    start = time.perf_counter()
    best = {"loss": math.inf, "state": [p.detach().clone() for p in params]}

    def closure():
        opt.zero_grad()
        with torch.enable_grad():
            loss = (body.simulate(q_ref, dt, q0=q[..., 0, :])[0] - q).square().mean()
            if torch.isfinite(loss):
                loss.backward()
        value = float(loss.detach())
        hist.record(loss=value, rmse=math.sqrt(value) if value >= 0 else math.nan,
                    seconds=time.perf_counter() - start)
        if value < best["loss"]:
            best["loss"], best["state"] = value, [p.detach().clone() for p in params]
        return loss

    opt = torch.optim.LBFGS(params, lr=lr, max_iter=n_iter, history_size=20,
                            line_search_fn="strong_wolfe")
    opt.step(closure)
    with torch.no_grad():  # the best iterate (L-BFGS may end on a worse trial point)
        for p, v in zip(params, best["state"], strict=True):
            p.copy_(v)
    hist.record(loss=best["loss"], rmse=math.sqrt(best["loss"]),
                seconds=time.perf_counter() - start)
    return hist
