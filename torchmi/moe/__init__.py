"""torchmi.moe: gated mixture of linear experts, fitted by EM or gradient descent (seed §2.3, §5.2).

``torchmi.moe.stream`` reads data larger than memory in chunks (:class:`NpyChunks`, for
:meth:`MixtureOfExperts.fit_em_stream`). ``torchmi.moe.datasets`` holds the synthetic data of
the seed's experiment and the benchmark.
"""

from . import datasets
from .mixture import MixtureOfExperts
from .stream import NpyChunks, save_npy_chunks

__all__ = ["MixtureOfExperts",
           "NpyChunks",
           "save_npy_chunks"]
