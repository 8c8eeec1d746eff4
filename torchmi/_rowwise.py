"""Batch-invariant products and ``atan2``: a row's result does not depend on the rows around it.

Two CPU kernels give a row of a batch other bits than the same row alone or in a smaller
batch: BLAS picks its GEMM kernel by the matrix sizes (MKL on an AMD EPYC: a row of an
``(M, K) @ (K, N)`` product rounds otherwise for ``M`` of 1-3 than for 4 or more, and in
float64 also between other ``M``), and ATen computes a
binary transcendental op such as ``atan2`` with SLEEF on whole chunks of vector registers and
with the scalar libm function on the last ``numel % chunk`` elements, so which elements take
which path depends on the batch size. A distributed run that splits a batch of episodes across
processes (:class:`torchmi.training.lightning.ShardedCatchingTask`) equals the one-process run
bit for bit only if the episode path uses neither: it calls these instead.

``matmul``, ``linear`` and ``addmm`` contract by an elementwise product and a sum over ``K``,
whose order depends on ``K`` and the product's layout only (so the product is made contiguous
with the batch leading: a batch-last or strided product can turn the sum into another kind of
reduction for one or a few rows); ``atan2`` pads the flattened operands to whole chunks,
so that every element takes SLEEF's path. They cost a few microseconds more than the plain op
per call (and a temporary of the product's size): the cheap ones (MoMP exploration, two-link
IK) are always used, the world model's perception (most of an episode's products) uses them
only within :func:`batch_invariant`, which :meth:`torchmi.CatchingTask.practice` enters (the
only episodes a distributed run splits).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

import torch

_MODE = threading.local()

# elements per chunk: a multiple of ATen's unrolled vector loop on any CPU (2 AVX-512 registers
# of 16 floats = 32; of 8 doubles = 16)
_CHUNK = 64


def matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a (..., M, K) @ b (..., K, N) -> (..., M, N)`` (batch dimensions broadcast, as
    ``torch.matmul``), each output element ``sum_k a_mk b_kn`` summed in the order
    ``k = 0, 1, ...`` whatever the batch."""
    # canonical layout, as in linear
    return (a[..., :, :, None] * b[..., None, :, :]).contiguous().sum(-2)


def mm(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` (``a (..., M, K)``, ``b (..., K, N)``): :func:`matmul` within
    :func:`batch_invariant`, BLAS otherwise."""
    return matmul(a, b) if active() else a @ b


def linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None = None
           ) -> torch.Tensor:
    """``nn.functional.linear`` batch-invariantly: ``x (..., I)``, ``weight (O, I)``,
    ``bias (O,)`` -> ``x W^T + b (..., O)`` (summed along ``I``, the innermost dimension: the
    faster form for few outputs; many outputs: :func:`matmul` with a contiguous ``W^T``)."""
    # the product in the canonical layout: TensorIterator orders it by its operands' strides
    # (for one row it can put I outermost), and its sum must stay an inner reduction
    out = (x[..., None, :] * weight).contiguous().sum(-1)
    return out if bias is None else out + bias


def addmm(bias: torch.Tensor, a: torch.Tensor, b: torch.Tensor,
          out: torch.Tensor | None = None) -> torch.Tensor:
    """``torch.addmm(bias, a (R, K), b (K, N))`` -> ``bias + a b (R, N)``, the batch along
    ``N`` (the batch-last layout of the world model's no-grad flights); within
    :func:`batch_invariant` each output element is summed in an order fixed by ``K`` alone,
    whatever ``N`` (through :func:`linear`, batch-first; BLAS otherwise)."""
    if not active():
        return torch.addmm(bias, a, b, out=out)
    return torch.add(bias, mm_columns(a, b), out=out)


def mm_columns(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a (R, K) @ b (K, N) -> (R, N)``, the batch along ``N`` (batch-last slabs), each output
    element summed in an order fixed by ``K`` alone, whatever ``N`` (always; :func:`addmm`'s
    product within :func:`batch_invariant`)."""
    # the batch as the product's leading dimension, the sum over the innermost: a batch-last
    # sum over K would become an inner (other-order) reduction when N is 1 or small
    return linear(b.T.contiguous(), a).T


@contextlib.contextmanager
def batch_invariant() -> Iterator[None]:
    """Within: :func:`active` is true (this thread), and the world model's flights and state
    estimates compute with this module's batch-invariant products."""
    before = active()
    _MODE.on = True
    try:
        yield
    finally:
        _MODE.on = before


def active() -> bool:
    """Whether this thread is within :func:`batch_invariant`."""
    return getattr(_MODE, "on", False)


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``torch.atan2(y, x)`` (broadcast shape) with every element computed by the same kernel
    path, whatever the number of elements."""
    y, x = torch.broadcast_tensors(y, x)
    n, pad = y.numel(), -y.numel() % _CHUNK
    ones = y.new_ones(pad)
    out = torch.atan2(torch.cat([y.reshape(-1), ones]), torch.cat([x.reshape(-1), ones]))
    return out[:n].view(y.shape)
