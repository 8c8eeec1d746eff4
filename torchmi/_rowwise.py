"""Batch-invariant products and ``atan2``: a row's result does not depend on the rows around it.

Two CPU kernels give a row of a batch other bits than the same row alone or in a smaller
batch: BLAS picks its GEMM kernel by the matrix sizes (MKL on an AMD EPYC: a row of an
``(M, K) @ (K, N)`` product rounds differently for ``M = 1``, 2, 4...), and ATen computes a
binary transcendental op such as ``atan2`` with SLEEF on whole chunks of vector registers and
with the scalar libm function on the last ``numel % chunk`` elements, so which elements take
which path depends on the batch size. A distributed run that splits a batch of episodes across
processes (:class:`torchmi.training.lightning.ShardedCatchingTask`) equals the one-process run
bit for bit only if the episode path uses neither: it calls these instead.

``matmul`` contracts by an elementwise product and a sum over ``K`` (not the innermost
dimension), whose order is per output element and fixed; ``atan2`` pads the flattened
operands to whole chunks, so that every element takes SLEEF's path. Both cost a few
microseconds more than the plain op per call; use them on the small matrices of an episode.
"""

from __future__ import annotations

import torch

# elements per chunk: a multiple of ATen's unrolled vector loop on any CPU (2 AVX-512 registers
# of 16 floats = 32; of 8 doubles = 16)
_CHUNK = 64


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a (..., K) @ b (..., K, N) -> (..., N)`` (``b`` broadcasts), each output element
    ``sum_k a_k b_kn`` summed in the order ``k = 0, 1, ...`` whatever the batch."""
    return (a[..., :, None] * b).sum(-2)


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
           ) -> torch.Tensor:
    """``nn.functional.linear`` batch-invariantly: ``x (..., I)``, ``weight (O, I)``,
    ``bias (O,)`` -> ``x W^T + b (..., O)``."""
    out = matmul(x, weight.T)
    return out if bias is None else out + bias


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``torch.atan2(y, x)`` (broadcast shape) with every element computed by the same kernel
    path, whatever the number of elements."""
    y, x = torch.broadcast_tensors(y, x)
    n, pad = y.numel(), -y.numel() % _CHUNK
    ones = y.new_ones(pad)
    out = torch.atan2(torch.cat([y.reshape(-1), ones]), torch.cat([x.reshape(-1), ones]))
    return out[:n].view(y.shape)
