"""Initial hard assignments of points to experts (turned into parameters by one M-step).

All initialisers return integer labels (N,) in ``0..K-1`` and draw randomness only from the
optional ``generator``. Given a :class:`~torchmi._distributed.Collective` ``comm``, ``x``/``z`` is
this rank's shard and the labels are those of the union of the shards (in rank order): every
rank draws the same random numbers, and the statistics the choices depend on are summed over the
ranks, so the result is the single-process one on the concatenated data.
"""

from __future__ import annotations

import torch

from .._distributed import Collective

INIT_METHODS = ("sections", "kmeans", "random")


def section_labels(x: torch.Tensor, k: int, comm: Collective | None = None) -> torch.Tensor:
    """The seed's naive initialisation (§5.2.1): split the input range into ``k`` equal sections.

    ``x`` (N, D). A multi-dimensional input is projected on its first principal direction
    first. Each section then gets its own line through one M-step (weighted least squares on
    its points), which is what the seed's slope/intercept construction (5.1–5.2) approximates.
    """
    comm = comm or Collective()
    n, total = comm.sum(x.new_tensor(float(x.shape[0])), x.sum(0))
    centred = x - total / n
    if x.shape[1] == 1:
        s = centred[:, 0]
    else:
        _, vecs = torch.linalg.eigh(comm.sum1(centred.T @ centred))
        s = centred @ vecs[:, -1]
    lo, hi = comm.min(s.min()), comm.max(s.max())
    width = (hi - lo).clamp_min(torch.finfo(s.dtype).tiny)
    return ((s - lo) / width * k).floor().clamp(0, k - 1).long()


def _sq_dist(z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances (N, M) between rows of ``z`` (N, d) and ``c`` (M, d)."""
    d2 = z.square().sum(1, keepdim=True) - 2.0 * z @ c.T + c.square().sum(1)
    return d2.clamp_min(0.0)


def _rows(z: torch.Tensor, index: torch.Tensor, comm: Collective) -> torch.Tensor:
    """Rows (m, d) of the union of the shards at global indices ``index`` (m,): each rank fills
    the rows it holds, zeros elsewhere, and a sum over the ranks assembles them."""
    sizes = comm.sizes(z.shape[0], z.device)
    offset = int(sizes[:comm.rank].sum())
    local = index - offset
    mine = (local >= 0) & (local < z.shape[0])
    out = z.new_zeros(index.shape[0], z.shape[1])
    out[mine] = z[local[mine]]
    return comm.sum1(out)


def kmeans_pp_centres(z: torch.Tensor, k: int, generator: torch.Generator | None = None,
                      comm: Collective | None = None) -> torch.Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) in O(N K) memory: centres (k, d).

    Only the distance of every point to its nearest chosen centre (N,) is kept, instead of a
    pairwise distance matrix. Each next centre is drawn with probability ``d2_i / sum d2`` by
    inverting the cumulative sum at one uniform number (which shards split exactly: the rank
    totals locate the shard, its own cumulative sum the point). Seeding is sequential by
    definition (each centre depends on the previous ones), hence the loop over the k centres.
    """
    comm = comm or Collective()
    n = int(comm.sizes(z.shape[0], z.device).sum())
    first = torch.randint(n, (1,), generator=generator, device=z.device)
    centres = [_rows(z, first, comm)[0]]
    d2 = _sq_dist(z, centres[0][None])[:, 0]
    for _ in range(1, k):
        u = torch.rand((), generator=generator, dtype=z.dtype, device=z.device)
        mine = z.new_zeros(comm.world_size)
        mine[comm.rank] = d2.sum()
        totals = comm.sum1(mine)                                 # (world_size,) per-rank mass
        weights = d2
        if not bool(totals.sum() > 0):  # every point sits on a centre: draw uniformly
            weights, totals = torch.ones_like(d2), comm.sizes(z.shape[0], z.device).to(z.dtype)
        target = u * totals.sum()
        upto = totals.cumsum(0)
        owner = int(torch.searchsorted(upto, target, right=True).clamp_max(comm.world_size - 1))
        row = z.new_zeros(z.shape[1])
        if owner == comm.rank:
            local = target - (upto[owner] - totals[owner])
            idx = torch.searchsorted(weights.cumsum(0), local, right=True).clamp_max(
                z.shape[0] - 1)
            row = z[idx]
        centres.append(comm.sum1(row))
        d2 = torch.minimum(d2, _sq_dist(z, centres[-1][None])[:, 0])
    return torch.stack(centres)


def lloyd_labels(z: torch.Tensor, centres: torch.Tensor, n_iter: int = 20,
                 comm: Collective | None = None) -> torch.Tensor:
    """Lloyd iterations from ``centres`` (k, d) on ``z`` (N, d); returns labels (N,).

    A cluster that empties keeps its previous centre.
    """
    comm = comm or Collective()
    k = centres.shape[0]
    labels = _sq_dist(z, centres).argmin(1)
    for _ in range(n_iter):
        counts = torch.bincount(labels, minlength=k).to(z.dtype)
        sums = torch.zeros_like(centres).index_add_(0, labels, z)
        counts, sums = comm.sum(counts, sums)
        centres = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1.0)[:, None], centres)
        new = _sq_dist(z, centres).argmin(1)
        if not bool(comm.sum1((new != labels).sum().to(z.dtype)) > 0):
            break
        labels = new
    return labels


def kmeans_labels(z: torch.Tensor, k: int, generator: torch.Generator | None = None,
                  n_iter: int = 20, comm: Collective | None = None) -> torch.Tensor:
    """k-means (k-means++ seeding, then Lloyd) labels (N,) of ``z`` (N, d)."""
    return lloyd_labels(z, kmeans_pp_centres(z, k, generator, comm), n_iter, comm)


def random_labels(z: torch.Tensor, k: int, generator: torch.Generator | None = None,
                  comm: Collective | None = None) -> torch.Tensor:
    """Nearest of ``k`` distinct data points drawn at random: labels (N,) of ``z`` (N, d)."""
    comm = comm or Collective()
    n = int(comm.sizes(z.shape[0], z.device).sum())
    idx = torch.randperm(n, generator=generator, device=z.device)[:k]
    return _sq_dist(z, _rows(z, idx, comm)).argmin(1)
