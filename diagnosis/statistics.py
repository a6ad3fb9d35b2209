"""The diagnosis' statistics: held-out folds stratified by test, and a bootstrap ratio over runs.

:func:`folds` deals the runs to cross-validation folds so that every fold's
training runs span the campaign's tests; :func:`boot_ratio` gives a summed
ratio and its 90 % interval, resampling the runs within their strata.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def folds(keys: Sequence, k: int, seed: int) -> np.ndarray:
    """Fold index of each run, grouped by run and stratified by test (leave-one-out when ``n <= k``).

    ``keys[i]`` orders the runs by their test (stated condition, speed); runs in that order are dealt
    to the folds in turn (random ties, random fold labels), so that the training runs of every fold
    span the campaign's tests: two runs of the same test land in different folds where they can, and
    a held-out run is never scored on a model fitted without any run of its kind (extrapolation is
    not validation).
    """
    n = len(keys)
    k = min(k, n)
    rng = np.random.default_rng(seed)
    tie = rng.permutation(n)
    order = sorted(range(n), key=lambda i: (keys[i], tie[i]))
    labels = rng.permutation(k)
    start = int(rng.integers(k))
    f = np.zeros(n, dtype=int)
    for pos, i in enumerate(order):
        f[i] = labels[(start + pos) % k]
    return f


def boot_ratio(num: np.ndarray, den: np.ndarray, B: int, seed: int, strata=None) -> tuple[float, list]:
    """``sum(num) / sum(den)`` and its bootstrap 90 % interval over runs.

    ``strata`` (an integer per run): resample the runs within each stratum, keeping its size (a
    campaign is a designed test programme: its mix of dry and wet runs is not random).
    """
    rng = np.random.default_rng(seed)
    n = len(num)
    if strata is None:
        idx = rng.integers(0, n, (B, n))
    else:
        strata = np.asarray(strata)
        idx = np.empty((B, n), dtype=int)
        for s in np.unique(strata):
            mem = np.flatnonzero(strata == s)
            idx[:, mem] = mem[rng.integers(0, len(mem), (B, len(mem)))]
    dn = den[idx].sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(dn > 0, num[idx].sum(axis=1) / dn, np.nan)
    point = float(num.sum() / den.sum()) if den.sum() > 0 else float("nan")
    lo, hi = np.nanpercentile(r, [5, 95]) if np.isfinite(r).any() else (np.nan, np.nan)
    return point, [float(lo), float(hi)]
