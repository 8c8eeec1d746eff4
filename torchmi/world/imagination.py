"""Imagined throws: the captured release-state distribution flown through a world model."""

from __future__ import annotations

import math

import torch
from torch import nn

from .._validation import check_int, check_positive
from ..errors import FitError
from .model import WorldModel
from .trajectories import BallTrajectories


class Imagination(nn.Module):
    """The mental world (seed §4.2.2, §5.1.2): ``throw(n)`` like :meth:`BallPhysics.throw`.

    On construction with ``captured`` throws, the release state (position, velocity at each
    throw's first sample, and the latent spin for the spinning graybox: ``world_model.state_dim``
    numbers) is estimated through ``world_model`` and a Gaussian mixture with ``n_components``
    components is fitted to them by EM (one component = a Gaussian), so the spin distribution and
    its correlation with the release are captured too. Sampling widens every covariance by
    ``widen^2`` ("specific noise" that makes imagined throws vary more than the captured ones) and
    flies the states through the world model.

    Args:
        world_model: a fitted :class:`WorldModel` (or its ``config()`` dict, for loading).
        captured: observed throws to capture the distribution from (None: empty buffers, for
            ``load_state_dict``).
        n_components: mixture size; None picks 1 below 20 throws, else ``min(3, n // 10)``.
        widen: std multiplier of the sampled release states (1 = the captured distribution).
        duration: imagined flight duration in seconds.
        dt: sample spacing of imagined flights; default: the captured throws' own (median
            spacing of their clock, the physical world's time grid), else the model's ``dt``.
        reg: covariance regularisation added to the diagonal (m^2, (m/s)^2).
        noise_std: capture noise (m, per axis) added to imagined observed positions, so that
            imagined perception is as noisy as the real one (0: noise-free).

    Buffers: ``weights (K,)``, ``means (K, D)``, ``covs (K, D, D)``, ``captured`` (bool), with
    ``D = world_model.state_dim``.
    """

    def __init__(self, world_model: WorldModel | dict, captured: BallTrajectories | None = None,
                 n_components: int | None = None, widen: float = 1.0, duration: float = 1.0,
                 dt: float | None = None, reg: float = 1e-8, noise_std: float = 0.0) -> None:
        super().__init__()
        self.world_model = world_model if isinstance(world_model, WorldModel) else \
            WorldModel(**world_model)
        if n_components is None:
            n = 0 if captured is None else len(captured)
            n_components = 1 if n < 20 else min(3, n // 10)
        K = check_int(n_components, "n_components")
        self.widen = check_positive(widen, "widen", allow_zero=True)
        self.duration = check_positive(duration, "duration")
        if dt is None and captured is not None:
            dt = _spacing(captured)
        self.dt = self.world_model.dt if dt is None else check_positive(dt, "dt")
        self.reg = check_positive(reg, "reg", allow_zero=True)
        self.noise_std = check_positive(noise_std, "noise_std", allow_zero=True)
        ref = self.world_model.in_mean
        self.register_buffer("weights", torch.full((K,), 1.0 / K, dtype=ref.dtype))
        D = self.world_model.state_dim
        self.register_buffer("means", torch.zeros(K, D, dtype=ref.dtype))
        self.register_buffer("covs", torch.eye(D, dtype=ref.dtype).repeat(K, 1, 1))
        self.register_buffer("captured", torch.tensor(False))
        if captured is not None:
            self.capture(captured)

    def config(self) -> dict:
        """JSON-serialisable constructor kwargs (the world model as its own config dict)."""
        return {"world_model": self.world_model.config(), "n_components": len(self.weights),
                "widen": self.widen, "duration": self.duration, "dt": self.dt, "reg": self.reg,
                "noise_std": self.noise_std}

    @torch.no_grad()
    def release_states(self, throws: BallTrajectories) -> torch.Tensor:
        """State (position, velocity, latent spin) at each throw's first observed sample,
        ``(n, world_model.state_dim)``."""
        return self.world_model.estimate_state(throws.times, throws.pos, throws.mask)[0]

    @torch.no_grad()
    def capture(self, captured: BallTrajectories, n_iter: int = 50) -> Imagination:
        """Fit the release-state mixture to ``captured`` throws by EM (Gaussian if K = 1)."""
        x = self.release_states(captured).to(self.means)
        if not bool(torch.isfinite(x).all()):
            raise FitError("captured: the world model gives non-finite release states for "
                           f"{int((~torch.isfinite(x)).any(-1).sum())} of {len(x)} throws "
                           "(is it fitted, and did its fit converge?)")
        n, K = x.shape[0], len(self.weights)
        if n < K:
            raise ValueError(f"captured: need at least n_components={K} throws, got {n}")
        # init: split along the first principal direction into K equal sections
        xc = x - x.mean(0)
        proj = xc @ torch.linalg.svd(xc, full_matrices=False).Vh[0]
        rank = torch.empty(n, dtype=torch.long, device=x.device)
        rank[proj.argsort()] = torch.arange(n, device=x.device)
        resp = nn.functional.one_hot(rank * K // n, K).to(x.dtype)
        for _ in range(n_iter if K > 1 else 1):
            nk = resp.sum(0) + 1e-12
            means = resp.T @ x / nk[:, None]
            d = x[None] - means[:, None]
            covs = torch.einsum("kn,kni,knj->kij", resp.T, d, d) / nk[:, None, None]
            # jitter relative to each coordinate's own variance: the release and spin columns
            # differ by orders of magnitude, and few throws leave the 9-d covariance singular
            covs = covs + torch.diag_embed(self.reg + 1e-5 * covs.diagonal(dim1=-2, dim2=-1))
            weights = nk / n
            if K > 1:
                logp = torch.distributions.MultivariateNormal(means, covs).log_prob(x[:, None])
                resp = torch.softmax(logp + weights.log(), -1)
        self.weights.copy_(weights)
        self.means.copy_(means)
        self.covs.copy_(covs)
        self.captured.fill_(True)
        return self

    def sample_release(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` release states ``(n, D)`` from the widened mixture."""
        check_int(n, "n")
        if not bool(self.captured):
            raise RuntimeError("Imagination: nothing captured yet; pass captured throws to the "
                               "constructor or call capture(throws) first")
        gdev = generator.device if generator is not None else self.means.device
        k = torch.multinomial(self.weights.to(gdev), n, replacement=True, generator=generator)
        z = torch.randn(n, self.means.shape[-1], generator=generator, dtype=self.means.dtype,
                        device=gdev)
        k, z = k.to(self.means.device), z.to(self.means.device)
        L = torch.linalg.cholesky(self.covs)
        return self.means[k] + self.widen * (L[k] @ z[..., None])[..., 0]

    @torch.no_grad()
    def throw(self, n: int, generator: torch.Generator | None = None) -> BallTrajectories:
        """``n`` imagined flights: ``t (T,)``, ``pos, vel (n, T, 3)`` through the world model
        (and ``spin (n, 3)``, each flight's Magnus vector, for the spinning graybox)."""
        n_steps = int(math.floor(self.duration / self.dt + 1e-9)) + 1
        release = self.sample_release(n, generator)
        states = self.world_model.rollout_states(release, n_steps, self.dt)
        t = torch.arange(n_steps, dtype=states.dtype, device=states.device) * self.dt
        pos = states[..., :3]
        if self.noise_std > 0:  # imagined perception as noisy as the real capture
            gdev = generator.device if generator is not None else pos.device
            noise = torch.randn(pos.shape, generator=generator, dtype=pos.dtype, device=gdev)
            pos = pos + self.noise_std * noise.to(pos.device)
        spin = self.world_model.magnus_vector(release) if self.world_model.spin else None
        return BallTrajectories(t, pos, vel=states[..., 3:], spin=spin)


def _spacing(throws: BallTrajectories) -> float | None:
    """Median spacing of consecutive observed samples (the recording's clock), or None."""
    both = throws.mask[:, 1:] & throws.mask[:, :-1]
    dt = throws.times.diff(dim=-1)[both]
    dt = dt[dt > 0]
    return float(dt.median()) if dt.numel() else None
