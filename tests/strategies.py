"""Hypothesis strategies shared by the property-based tests."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st


def float32_choices(*values: float) -> st.SearchStrategy[float]:
    """``sampled_from(values)`` for float32 arrays, each value rounded to float32 first.

    Recent hypothesis versions refuse array elements that float32 cannot represent exactly (e.g. 0.1)
    instead of rounding them silently; this passes the values the arrays would hold anyway.
    """
    return st.sampled_from([float(np.float32(v)) for v in values])
