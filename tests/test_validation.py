"""The shared argument checks of torchmi/_validation.py."""

import torch

from torchmi._validation import as_tensor


def test_python_floats_reach_float64_unrounded():
    # a float64 module given a Python float must hold that float, not its float32 rounding
    x = 0.1777777777
    assert float(as_tensor(x, "x", dtype=torch.float64)) == x
    assert float(as_tensor([x, 1], "x", dtype=torch.float64)[0]) == x
    assert as_tensor(x, "x").dtype == torch.get_default_dtype()
