"""Policy gradients through a differentiable return: Adam ascent on a MoMP's parameters.

PoWER (:mod:`torchmi.momp.power`) treats an episode as a black box and needs exploration. When
the return ``J(theta)`` of a batch of episodes is a differentiable function of the primitives'
parameters (the imagined episode: a DMP rollout, IK, the arm or its body model, FK and a smooth
reward; :func:`torchmi.tasks.episode.smooth_episode`), it can be climbed directly, as analytic
policy gradients through a learned model do (PILCO, Deisenroth & Rasmussen 2011; Dreamer,
Hafner et al. 2020). No exploration noise is needed.

Every parameter is optimised in units of its natural scale, the MoMP's initial exploration
standard deviation (``weight_std`` for the forcing weights, ``offset_std`` for the goal offsets,
``orientation_std`` for Cartesian primitives' orientation goal offsets, ``timing_std`` for the
log duration factors): with ``u = theta / unit``, Adam's step of about
``lr`` per coordinate in ``u`` is a step of ``lr * unit`` in ``theta``, so one ``lr`` suits all
blocks, and ``max_grad_norm`` clips the gradient in these units.

``optimizer="lbfgs"`` replaces Adam by L-BFGS (Nocedal 1980; ``torch.optim.LBFGS`` with a
strong-Wolfe line search) on the same unit-scaled coordinates ``u``: per batch a fresh L-BFGS
runs ``steps`` iterations on that batch's return (its curvature pairs belong to that batch's
throws, so they are not carried to the next), ``lr`` is its initial step length in units, and
the line search, not clipping, bounds the step (``max_grad_norm`` applies to Adam only).

PoWER's update is the reward-weighted mean of its stored absolute parameters, so it would undo a
gradient step at its next update (in ``"hybrid"`` practice, and when physical PoWER trials follow
imagined gradient trials in :class:`~torchmi.MentalTraining`). Every step therefore moves the
MoMP's PoWER memory along with the parameters (:meth:`PoWERMemory.shift`): stored rollouts keep
their exploration relative to the current policy.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

from .._validation import check_choice, check_int, check_positive
from .mixture import MoMP


class GradientLearner:
    """Adam (or L-BFGS) ascent on a differentiable return of a :class:`MoMP`.

    Args:
        momp: the mixture whose forcing weights, goal offsets (if ``learn_offsets``),
            orientation goal offsets (if ``learn_orientation_offsets``) and duration factors
            (if ``learn_timing``) are learned.
        lr: Adam step size in units of each parameter's scale (see the module docstring).
        max_grad_norm: clip the gradient's norm (in those units) to this; None: no clipping.
        steps: ascent steps per batch of episodes (each recomputes the return).
        betas: Adam's moment decay rates.
        optimizer: ``"adam"`` or ``"lbfgs"`` (see the module docstring).
        collision_weight: weight of :func:`torchmi.collision_penalty` (summed metres of
            violation) in the smooth return; it replaces the hard 0 of a collision.
        collision_margin: clearance (m) below which the collision penalty starts.
        reach_weight: weight of the reachability penalty (summed squared metres outside the
            reachable annulus); it replaces the hard 0 of an unreachable plan.
    """

    def __init__(self, momp: MoMP, lr: float = 0.05, max_grad_norm: float | None = 10.0,
                 steps: int = 1, betas: tuple[float, float] = (0.9, 0.999),
                 collision_weight: float = 1.0, collision_margin: float = 0.02,
                 reach_weight: float = 10.0, optimizer: str = "adam"):
        if not isinstance(momp, MoMP):
            raise TypeError(f"momp: expected a tm.MoMP, got {type(momp).__name__}")
        self.momp = momp
        self.lr = check_positive(lr, "lr")
        self.max_grad_norm = None if max_grad_norm is None else check_positive(
            max_grad_norm, "max_grad_norm")
        self.steps = check_int(steps, "steps")
        self.collision_weight = check_positive(collision_weight, "collision_weight",
                                               allow_zero=True)
        self.collision_margin = check_positive(collision_margin, "collision_margin",
                                               allow_zero=True)
        self.reach_weight = check_positive(reach_weight, "reach_weight", allow_zero=True)
        groups = [(w, momp.weight_std) for w in momp.weight_tensors()]
        if momp.learn_offsets:
            groups.append((momp.goal_offset, momp.offset_std))
        if momp.orientation_offset is not None:
            groups.append((momp.orientation_offset, momp.orientation_std))
        if momp.log_duration is not None:
            groups.append((momp.log_duration, momp.timing_std))
        # a zero exploration scale (e.g. offset_std=0) still needs a unit: fall back to 1
        self.groups = [(p, unit if unit > 0 else 1.0) for p, unit in groups]
        self.method = check_choice(optimizer, "optimizer", ("adam", "lbfgs"))
        self.optimizer = torch.optim.Adam(
            [{"params": [p], "lr": self.lr * unit} for p, unit in self.groups], betas=betas) \
            if self.method == "adam" else None
        self.n_steps = 0

    @property
    def parameters(self) -> list[Tensor]:
        """The learned tensors (weights, then offsets and log durations where learned)."""
        return [p for p, _ in self.groups]

    def step(self, objective: Callable[[], Tensor]) -> dict:
        """``steps`` Adam steps maximising ``objective()`` (a scalar tensor, recomputed per step).

        The MoMP's PoWER memory is shifted by the change of ``theta`` (see the module
        docstring).

        Returns:
            ``objective`` (its value before the first step) and ``grad_norm`` (the first step's
            gradient norm in parameter units, before clipping).
        """
        theta0 = self.momp.theta().detach().clone()
        first = self._adam(objective) if self.method == "adam" else self._lbfgs(objective)
        # the PoWER memory follows the step, or PoWER's next update would undo it
        self.momp.power.shift(self.momp.theta().detach() - theta0)
        return first

    def _adam(self, objective: Callable[[], Tensor]) -> dict:
        first: dict = {}
        for _ in range(self.steps):
            self.optimizer.zero_grad(set_to_none=True)
            with torch.enable_grad():
                value = _scalar(objective())
                (-value).backward()
            norm = self._clip()
            if not torch.isfinite(norm):
                raise FloatingPointError("GradientLearner: the return's gradient is not finite")
            self.optimizer.step()
            self.n_steps += 1
            if not first:
                first = {"objective": float(value.detach()), "grad_norm": float(norm)}
        return first

    def _lbfgs(self, objective: Callable[[], Tensor]) -> dict:
        """``steps`` L-BFGS iterations on ``-objective`` in the unit-scaled coordinates
        ``u = theta / unit`` (one flat leaf; the closure writes ``u * unit`` into the MoMP)."""
        units = torch.cat([torch.full((p.numel(),), unit, dtype=p.dtype, device=p.device)
                           for p, unit in self.groups])
        u = (torch.cat([p.detach().flatten() for p in self.parameters]) / units
             ).requires_grad_(True)
        opt = torch.optim.LBFGS([u], lr=self.lr, max_iter=self.steps,
                                line_search_fn="strong_wolfe")
        first: dict = {}

        def closure() -> Tensor:
            self._write(u.detach() * units)
            for p in self.parameters:
                p.grad = None
            with torch.enable_grad():
                value = _scalar(objective())
                (-value).backward()
            grad = torch.cat([torch.zeros_like(p).flatten() if p.grad is None
                              else p.grad.flatten() for p in self.parameters]) * units
            if not bool(torch.isfinite(grad).all()):
                raise FloatingPointError("GradientLearner: the return's gradient is not finite")
            u.grad = grad
            if not first:
                first.update(objective=float(value.detach()), grad_norm=float(grad.norm()))
            return -value.detach()

        opt.step(closure)
        self._write(u.detach() * units)        # where L-BFGS ended (not the last trial point)
        self.n_steps += int(opt.state[u].get("n_iter", 0))
        return first

    @torch.no_grad()
    def _write(self, flat: Tensor) -> None:
        """Copy a flat parameter vector into the learned tensors."""
        for p, chunk in zip(self.parameters, flat.split([p.numel() for p in self.parameters]),
                            strict=True):
            p.copy_(chunk.view_as(p))

    @torch.no_grad()
    def _clip(self) -> Tensor:
        """Norm of the gradient in parameter units; scaled down to ``max_grad_norm``."""
        sq = [(p.grad * unit).square().sum() for p, unit in self.groups if p.grad is not None]
        norm = torch.stack(sq).sum().sqrt() if sq else torch.zeros(())
        if self.max_grad_norm is not None and norm > self.max_grad_norm:
            for p, _ in self.groups:
                if p.grad is not None:
                    p.grad.mul_(self.max_grad_norm / norm)
        return norm


def _scalar(value: Tensor) -> Tensor:
    if not isinstance(value, Tensor) or value.ndim != 0:
        raise ValueError(f"objective: expected a scalar tensor, got "
                         f"{tuple(value.shape) if isinstance(value, Tensor) else value!r}")
    return value


__all__ = ["GradientLearner"]
