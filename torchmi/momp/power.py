"""PoWER: Policy learning by Weighting Exploration with the Returns (Kober & Peters 2009).

The update of one policy's parameter vector ``theta`` from rollouts ``j`` with explored
parameters ``theta_j = theta_old + eps_j`` and returns ``r_j >= 0`` (seed eq. 2.57, corrected as in
DESIGN.md) is the reward-weighted average of the exploration over the best rollouts::

    theta <- theta + sum_j (theta_j - theta) k_j r_j / sum_j k_j r_j

where ``k_j`` is the policy's share of rollout ``j`` (for a mixture of primitives: the gate's weight
of the primitive in trial ``j``; 1 for a single policy). The exploration variance is adapted the
same way (Kober & Peters 2009, Alg. 4):
``sigma^2 <- sum_j (theta_j - theta)^2 k_j r_j / sum_j k_j r_j``.

``PoWERMemory`` keeps the last ``memory`` rollouts of ``K`` policies at once in fixed-size buffers
(so it round-trips through ``state_dict``), and updates all policies in one batched call.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from .._validation import as_tensor, check_finite, check_int


class PoWERMemory(nn.Module):
    """A ring buffer of explored parameters, policy shares and returns, with the PoWER update.

    Args:
        n_policies: ``K``, the number of policies updated together.
        n_params: ``P``, the length of each policy's parameter vector.
        memory: how many past rollouts are kept (oldest dropped first).
        n_best: how many of the kept rollouts, ranked per policy by ``k_j r_j``, enter an update
            (importance sampling of the best rollouts, Kober & Peters 2009).
    """

    def __init__(self, n_policies: int, n_params: int, memory: int = 100, n_best: int = 20):
        super().__init__()
        self.n_policies = check_int(n_policies, "n_policies")
        self.n_params = check_int(n_params, "n_params")
        self.memory = check_int(memory, "memory")
        self.n_best = check_int(n_best, "n_best")
        self.register_buffer("theta", torch.zeros(memory, n_policies, n_params))
        self.register_buffer("share", torch.zeros(memory, n_policies))
        self.register_buffer("reward", torch.zeros(memory))
        self.register_buffer("count", torch.zeros((), dtype=torch.long))

    def config(self) -> dict:
        """Constructor arguments (for ``tm.save`` / ``tm.load``)."""
        return {"n_policies": self.n_policies, "n_params": self.n_params,
                "memory": self.memory, "n_best": self.n_best}

    @property
    def size(self) -> int:
        """Number of rollouts currently stored."""
        return int(min(int(self.count), self.memory))

    def add(self, theta: Tensor, share: Tensor, reward: Tensor) -> None:
        """Store rollouts.

        Args:
            theta: ``(J, K, P)`` explored (absolute) parameters of each policy in each rollout.
            share: ``(J, K)`` each policy's share ``k_j`` of rollout ``j`` (>= 0).
            reward: ``(J,)`` importance-weighted returns ``r_j >= 0``.
        """
        theta = as_tensor(theta, "theta")
        share = as_tensor(share, "share", dtype=theta.dtype, device=theta.device)
        reward = as_tensor(reward, "reward", dtype=theta.dtype, device=theta.device)
        J = theta.shape[0] if theta.ndim else 0
        if theta.ndim != 3 or theta.shape[1:] != (self.n_policies, self.n_params):
            raise ValueError(f"theta: expected shape (J, {self.n_policies}, {self.n_params}), "
                             f"got {tuple(theta.shape)}")
        if share.shape != (J, self.n_policies) or reward.shape != (J,):
            raise ValueError(f"share/reward: expected shapes ({J}, {self.n_policies}) and ({J},), "
                             f"got {tuple(share.shape)} and {tuple(reward.shape)}")
        check_finite(theta, "theta")
        check_finite(share, "share")
        check_finite(reward, "reward")
        if bool((reward < 0).any()):
            raise ValueError("reward: PoWER needs non-negative returns, got a negative value")
        if J == 0:
            return
        # Ring-buffer slots for the J new rollouts; only the last `memory` of them survive.
        theta, share, reward = theta[-self.memory:], share[-self.memory:], reward[-self.memory:]
        first = int(self.count) + J - theta.shape[0]
        slots = (first + torch.arange(theta.shape[0], device=self.reward.device)) % self.memory
        self.theta[slots] = theta.to(self.theta)
        self.share[slots] = share.to(self.share)
        self.reward[slots] = reward.to(self.reward)
        self.count += J

    @torch.no_grad()
    def shift(self, delta: Tensor) -> None:
        """Move every stored rollout by ``delta (K, P)``: ``theta_j <- theta_j + delta``.

        The update above is the reward-weighted mean of the stored *absolute* parameters, so it
        does not depend on the current ``theta``: a change of the policy made outside PoWER (a
        gradient step) would be undone by the next update. Shifting the memory with the policy
        keeps every rollout's exploration ``theta_j - theta`` and makes the next update
        ``update(theta + delta) = update(theta) + delta`` (translation equivariance).
        """
        delta = check_finite(as_tensor(delta, "delta", dtype=self.theta.dtype,
                                       device=self.theta.device), "delta")
        if delta.shape != (self.n_policies, self.n_params):
            raise ValueError(f"delta: expected shape ({self.n_policies}, {self.n_params}), got "
                             f"{tuple(delta.shape)}")
        self.theta[:self.size] += delta

    @torch.no_grad()
    def update(self, theta: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """One PoWER step for all ``K`` policies (eq. 2.57, corrected).

        Args:
            theta: ``(K, P)`` the current parameters.

        Returns:
            ``theta_new (K, P)``; ``var (K, P)``, the reward-weighted mean squared exploration
            ``sum_j (theta_j - theta)^2 k_j r_j / sum_j k_j r_j`` (Kober & Peters 2009's variance
            adaptation); and ``ok (K,)``, False for a policy whose weighted return over the kept
            rollouts is zero (it keeps its parameters, and its ``var`` is 0).
        """
        n = self.size
        K, P = self.n_policies, self.n_params
        if n == 0:
            return theta.clone(), torch.zeros_like(theta), torch.zeros(K, dtype=torch.bool,
                                                                       device=theta.device)
        weight = self.share[:n] * self.reward[:n, None]               # (M, K)
        # Per policy, only the n_best rollouts with the largest k_j r_j enter the average.
        top = weight.topk(min(self.n_best, n), dim=0).indices         # (B, K)
        w = weight.gather(0, top)                                     # (B, K)
        eps = self.theta[:n].gather(0, top[..., None].expand(-1, -1, P)) - theta
        denom = w.sum(0)                                              # (K,)
        ok = denom > torch.finfo(w.dtype).tiny
        w = w / torch.where(ok, denom, torch.ones_like(denom))
        step = (eps * w[..., None]).sum(0)
        var = (eps.square() * w[..., None]).sum(0)
        return theta + step, var, ok
