"""Parity bounds shared by `parity.py` and `check_golden.py` (no torch
import, so `check_golden` stays weight-free), and the relative error they
bound. They are the numbers in models/README.md, "Parity tolerances";
change them there and here together.
"""

import numpy as np


def rel_err(a, b):
    """max |a − b| / max(1, max |b|): the error the fp32 tolerances bound."""
    return float(np.abs(a - b).max() / max(1.0, float(np.abs(b).max())))


# int8 / dyn8 vs fp32: the mean cosine over the real rows of the
# L2-normalised descriptors (`desc_c` of each backbone, `desc_f` of each fine
# graph), averaged over the held-out pairs, must be >= this, per graph.
# `parity --int8-min-cos` overrides it (smoke tests only); `check_golden`
# applies it to the int8 fine descriptors against the golden PyTorch outputs.
INT8_DESC_COS_MIN = 0.95
