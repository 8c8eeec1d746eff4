"""Initial hard assignments of points to experts (turned into parameters by one M-step).

All initialisers return integer labels (N,) in ``0..K-1`` and draw randomness only from the
optional ``generator``.
"""

from __future__ import annotations

import torch

INIT_METHODS = ("sections", "kmeans", "random")


def section_labels(x: torch.Tensor, k: int) -> torch.Tensor:
    """The seed's naive initialisation (§5.2.1): split the input range into ``k`` equal sections.

    ``x`` (N, D). A multi-dimensional input is projected on its first principal direction
    first. Each section then gets its own line through one M-step (weighted least squares on
    its points), which is what the seed's slope/intercept construction (5.1–5.2) approximates.
    """
    centred = x - x.mean(0)
    if x.shape[1] == 1:
        s = centred[:, 0]
    else:
        _, vecs = torch.linalg.eigh(centred.T @ centred)
        s = centred @ vecs[:, -1]
    lo, hi = s.min(), s.max()
    width = (hi - lo).clamp_min(torch.finfo(s.dtype).tiny)
    return ((s - lo) / width * k).floor().clamp(0, k - 1).long()


def _sq_dist(z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances (N, M) between rows of ``z`` (N, d) and ``c`` (M, d)."""
    d2 = z.square().sum(1, keepdim=True) - 2.0 * z @ c.T + c.square().sum(1)
    return d2.clamp_min(0.0)


def kmeans_pp_centres(z: torch.Tensor, k: int,
                      generator: torch.Generator | None = None) -> torch.Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) in O(N K) memory: centres (k, d).

    Only the distance of every point to its nearest chosen centre (N,) is kept, instead of a
    pairwise distance matrix. Seeding is sequential by definition (each centre depends on the
    previous ones), hence the loop over the k centres.
    """
    n = z.shape[0]
    first = torch.randint(n, (1,), generator=generator, device=z.device)
    centres = [z[first[0]]]
    d2 = _sq_dist(z, centres[0][None])[:, 0]
    for _ in range(1, k):
        weights = d2 if bool(d2.sum() > 0) else torch.ones_like(d2)
        idx = torch.multinomial(weights, 1, generator=generator)[0]
        centres.append(z[idx])
        d2 = torch.minimum(d2, _sq_dist(z, z[idx][None])[:, 0])
    return torch.stack(centres)


def lloyd_labels(z: torch.Tensor, centres: torch.Tensor, n_iter: int = 20) -> torch.Tensor:
    """Lloyd iterations from ``centres`` (k, d) on ``z`` (N, d); returns labels (N,).

    A cluster that empties keeps its previous centre.
    """
    k = centres.shape[0]
    labels = _sq_dist(z, centres).argmin(1)
    for _ in range(n_iter):
        counts = torch.bincount(labels, minlength=k).to(z.dtype)
        sums = torch.zeros_like(centres).index_add_(0, labels, z)
        centres = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1.0)[:, None], centres)
        new = _sq_dist(z, centres).argmin(1)
        if torch.equal(new, labels):
            break
        labels = new
    return labels


def kmeans_labels(z: torch.Tensor, k: int, generator: torch.Generator | None = None,
                  n_iter: int = 20) -> torch.Tensor:
    """k-means (k-means++ seeding, then Lloyd) labels (N,) of ``z`` (N, d)."""
    return lloyd_labels(z, kmeans_pp_centres(z, k, generator), n_iter)


def random_labels(z: torch.Tensor, k: int,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """Nearest of ``k`` distinct data points drawn at random: labels (N,) of ``z`` (N, d)."""
    idx = torch.randperm(z.shape[0], generator=generator, device=z.device)[:k]
    return _sq_dist(z, z[idx]).argmin(1)
