"""Test-session settings: one intra-op thread (the suite's tensors are small; on a shared 2-core
machine extra threads only contend), and a headless matplotlib backend."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")

import torch  # noqa: E402

torch.set_num_threads(1)
