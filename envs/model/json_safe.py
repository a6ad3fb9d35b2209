"""JSON-safe copies of results: the one rule for what a results file may hold (no NaN or inf leaves the model).

>>> import numpy as np
>>> json_safe({"a": float("nan"), 1: [np.float32(2.5), np.int64(3), np.bool_(True)]})
{'a': None, '1': [2.5, 3, True]}
"""

from __future__ import annotations

import math

import numpy as np


def json_safe(x):
    """A copy with non-finite floats as ``None``, numpy scalars as plain Python values and keys as strings."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x
