"""The single env's ``info``: the row's values copied in the step's numba call, made a dict on first read.

A step of ``wsp/Coach-v0`` copies what its ``info`` reports (the true speed,
position and time, and per axle slide, creep angle, adhesion, pressure,
wheel speed and watchdog, then the reward parts) into one fresh float array,
the *snapshot*, inside the numba call that also computes the reward and the
observation (:func:`write_snapshot`).  :class:`StepInfo` is a ``dict`` that
holds that snapshot and builds its values from it the first time anything
reads them: building ten values (six of them numpy arrays) cost about 3 us a
step, more than the rest of the env's own work, and most steps' ``info`` is
never read (SB3 asks each step only whether ``"episode"`` is in it).  The
values are those of the step the snapshot was taken at, whenever they are
read, and nothing in them aliases the plant (docs/env.md, "Performance").
"""

from __future__ import annotations

import numpy as np
from numba import njit

from envs.model import jit_cache  # before any @njit: the cache's stamp covers every source
from envs.model.layout import AX_RT, OA_MU, OA_PSI, OA_SLIDE, OA_WDON, P_DT, SA_OM, SA_P, SV_DONE, SV_STEP, SV_V, SV_X
from envs.rl.reward import PARTS

#: The keys of a single env's ``info``, in order; ``privileged_info=False`` keeps :data:`LEAN_KEYS`.
INFO_KEYS = ("v", "x", "t", "slide", "psi", "mu", "pressure", "wheel_speed", "watchdog", "rewards")
LEAN_KEYS = ("t", "watchdog", "rewards")
_AXLE_KEYS = ("slide", "psi", "mu", "pressure", "wheel_speed", "watchdog")  # per axle, in the snapshot's order


def snapshot_size(n_axles: int) -> int:
    """Floats in a snapshot: ``v``, ``x``, ``t``, six values per axle, the reward parts."""
    return 3 + len(_AXLE_KEYS) * n_axles + len(PARTS)


@njit(**jit_cache.INLINED)
def row_values(k, P, SV):
    """Vehicle ``k``'s ``v`` [m/s], ``x`` [m] and ``t`` [s] (the cycle count times ``dt``): one copy for both envs."""
    return SV[k, SV_V], SV[k, SV_X], SV[k, SV_STEP] * P[k, P_DT]


@njit(**jit_cache.INLINED)
def axle_values(k, i, SA, OA, AX):
    """Axle ``i``'s ``slide``, ``psi``, ``mu``, ``pressure`` [Pa], ``wheel_speed`` [m/s] (omega times the rolling
    radius) and ``watchdog`` flag (0.0 or 1.0), in :data:`_AXLE_KEYS`' order: one copy for both envs."""
    return (
        OA[OA_SLIDE, k, i],
        OA[OA_PSI, k, i],
        OA[OA_MU, k, i],
        SA[SA_P, k, i],
        SA[SA_OM, k, i] * AX[k, i, AX_RT],
        OA[OA_WDON, k, i],
    )


@njit(**jit_cache.CALLED)
def write_snapshot(P, SV, SA, OA, AX, parts, k, out):
    """Copy vehicle ``k``'s ``info`` values into ``out`` (:func:`snapshot_size` floats); return whether its run is over.

    ``t`` [s] is the cycle count times ``dt`` and the wheel speed [m/s] is
    ``omega`` times the rolling radius: the products :attr:`envs.model.plant.Plant.t`
    and :attr:`~envs.model.plant.Plant.wheel_speed` form.
    """
    nax = SA.shape[2]
    out[0], out[1], out[2] = row_values(k, P, SV)
    b = 3
    for i in range(nax):
        vals = axle_values(k, i, SA, OA, AX)
        for j in range(6):
            out[b + j * nax + i] = vals[j]
    b += 6 * nax
    for j in range(parts.shape[1]):
        out[b + j] = parts[k, j]
    return SV[k, SV_DONE] > 0.0


#: The per-axle float values of the vector env's ``info``, in the order of :func:`write_info`'s ``A``.
BATCH_AXLE_KEYS = ("slide", "psi", "mu", "pressure", "wheel_speed")


@njit(**jit_cache.INLINED)
def info_row(k, P, SV, SA, OA, AX, parts, G, A, Wd, R):
    """Vehicle ``k``'s ``info`` values into the vector env's arrays (the same numbers as :func:`write_snapshot`).

    ``G`` ``(3, n)``: ``v``, ``x``, ``t``; ``A`` ``(5, n, n_axles)``: :data:`BATCH_AXLE_KEYS`;
    ``Wd`` ``(n, n_axles)`` bool: ``watchdog``; ``R`` ``(n_parts, n)``: the reward parts.
    """
    G[0, k], G[1, k], G[2, k] = row_values(k, P, SV)
    for i in range(SA.shape[2]):
        slide, psi, mu, p, ws, wd = axle_values(k, i, SA, OA, AX)
        A[0, k, i], A[1, k, i], A[2, k, i], A[3, k, i], A[4, k, i] = slide, psi, mu, p, ws
        Wd[k, i] = wd > 0.0
    for j in range(parts.shape[1]):
        R[j, k] = parts[k, j]


@njit(**jit_cache.CALLED)
def write_info(P, SV, SA, OA, AX, parts, rows, G, A, Wd, R):
    """:func:`info_row` of every vehicle ``k`` in the index array ``rows``."""
    for k in rows:
        info_row(k, P, SV, SA, OA, AX, parts, G, A, Wd, R)


def info_arrays(n: int, n_axles: int, n_parts: int) -> tuple:
    """Fresh ``(G, A, Wd, R)`` for :func:`write_info` (uninitialised: every row gets written)."""
    return (
        np.empty((3, n)),
        np.empty((len(BATCH_AXLE_KEYS), n, n_axles)),
        np.empty((n, n_axles), dtype=np.bool_),
        np.empty((n_parts, n)),
    )


def batch_info(G: np.ndarray, A: np.ndarray, Wd: np.ndarray, R: np.ndarray) -> dict:
    """The vector env's ``info`` of :func:`write_info`'s arrays: each value a view of its own part, every key masked.

    The views do not overlap and the arrays are fresh each step, so a value is the caller's own.
    """
    n = G.shape[1]
    rewards = {}
    for j, name in enumerate(PARTS):
        rewards[name] = R[j]
        rewards["_" + name] = np.ones(n, dtype=np.bool_)
    info = {"v": G[0], "x": G[1], "t": G[2]}
    for j, name in enumerate(BATCH_AXLE_KEYS):
        info[name] = A[j]
    info["watchdog"] = Wd
    info["rewards"] = rewards
    for key in INFO_KEYS:
        info["_" + key] = np.ones(n, dtype=np.bool_)
    return info


def snapshot_values(snap: np.ndarray, keys: tuple[str, ...]) -> dict:
    """The ``info`` values of ``keys`` from a snapshot: floats, per-axle arrays (``watchdog`` bool), ``rewards``."""
    nax = (snap.shape[0] - 3 - len(PARTS)) // len(_AXLE_KEYS)
    v, x, t = snap[:3].tolist()
    out = {"v": v, "x": x, "t": t}
    for j, name in enumerate(_AXLE_KEYS):
        out[name] = snap[3 + j * nax : 3 + (j + 1) * nax].copy()
    out["watchdog"] = out["watchdog"].astype(np.bool_)  # the kernel's flag is 0.0 or 1.0
    out["rewards"] = dict(zip(PARTS, snap[3 + len(_AXLE_KEYS) * nax :].tolist()))
    return {key: out[key] for key in keys}


class StepInfo(dict):
    """A single env's ``info``: a ``dict`` whose values are built from the step's snapshot on first read.

    Its keys are known from the start: ``in``, ``len`` and ``get`` or ``[]``
    of another key (SB3's ``info.get("episode")``) answer without building
    the values.  Everything else (reading a value, iterating, comparing,
    copying, pickling, ``json.dumps``, writing a key) builds them once, after
    which it is a plain dict of them.  A copy or a pickle is a plain ``dict``.
    :class:`LeanStepInfo` holds :data:`LEAN_KEYS` (``privileged_info=False``).

    >>> import numpy as np
    >>> info = step_info(StepInfo, np.arange(3.0 + 6 * 2 + 6))
    >>> len(info), "episode" in info, info.get("episode"), info["t"], info["wheel_speed"]
    (10, False, None, 2.0, array([11., 12.]))
    >>> type(info.copy()) is dict, info == info.copy()
    (True, True)
    """

    __slots__ = ("_snap",)
    KEYS = INFO_KEYS

    def __init__(self, *args, **kwargs):
        raise TypeError("a StepInfo is made by step_info(cls, snapshot)")

    def _fill(self) -> None:
        snap = self._snap
        if snap is not None:
            self._snap = None
            dict.update(self, snapshot_values(snap, self.KEYS))

    def __getitem__(self, key):
        if self._snap is not None:
            if key not in self.KEYS:
                raise KeyError(key)
            self._fill()
        return dict.__getitem__(self, key)

    def get(self, key, default=None):
        """``info.get(key, default)``; a key ``info`` does not hold builds nothing."""
        if self._snap is not None:
            if key not in self.KEYS:
                return default
            self._fill()
        return dict.get(self, key, default)

    def __contains__(self, key):
        return key in self.KEYS if self._snap is not None else dict.__contains__(self, key)

    def __len__(self):
        return len(self.KEYS) if self._snap is not None else dict.__len__(self)

    def __eq__(self, other):
        self._fill()
        if isinstance(other, StepInfo):
            other._fill()
        return dict.__eq__(self, other)

    def __ne__(self, other):
        eq = self.__eq__(other)
        return eq if eq is NotImplemented else not eq

    def __reduce_ex__(self, protocol):
        self._fill()
        return dict, (dict.copy(self),)

    def __reduce__(self):
        return self.__reduce_ex__(2)


class LeanStepInfo(StepInfo):
    """:class:`StepInfo` of ``privileged_info=False``: ``t``, ``watchdog`` and ``rewards``."""

    __slots__ = ()
    KEYS = LEAN_KEYS


_new, _set = dict.__new__, dict.__setitem__


def step_info(cls: type[StepInfo], snap: np.ndarray) -> StepInfo:
    """A :class:`StepInfo` (or :class:`LeanStepInfo`) of a snapshot (:func:`snapshot_size` floats)."""
    info = _new(cls)  # without a call of __init__: a Python frame costs as much as the rest
    info._snap = snap
    # The first key is in the storage from the start (its value comes with the others): C code that reads a
    # dict's storage rather than its methods sees a non-empty dict (json's encoder prints an empty one as {}
    # without calling items()).
    _set(info, cls.KEYS[0], None)
    return info


def _built_first(name: str):
    """``dict``'s method ``name``, called once the values are built."""
    method = getattr(dict, name)

    def built(self, *args, **kwargs):
        if self._snap is not None:
            self._fill()
        return method(self, *args, **kwargs)

    built.__name__ = built.__qualname__ = name
    built.__doc__ = method.__doc__
    return built


# Every other method of dict that reads or writes the values.  ``__iter__`` matters beyond Python's own
# iteration: with it overridden, ``dict(info)``, ``{**info}`` and ``f(**info)`` go through ``keys()`` and
# ``[]`` instead of reading the dict's storage in C.  json's C encoder reads the storage's size first, then
# calls ``items()``: the first key, there from the start, makes it call ``items()``.
for _name in (
    "__iter__",
    "__reversed__",
    "__repr__",
    "__or__",
    "__ror__",
    "__ior__",
    "__setitem__",
    "__delitem__",
    "__sizeof__",
    "keys",
    "values",
    "items",
    "copy",
    "pop",
    "popitem",
    "setdefault",
    "update",
    "clear",
):
    setattr(StepInfo, _name, _built_first(_name))
del _name

__all__ = [
    "BATCH_AXLE_KEYS",
    "INFO_KEYS",
    "LEAN_KEYS",
    "LeanStepInfo",
    "StepInfo",
    "batch_info",
    "info_arrays",
    "info_row",
    "snapshot_size",
    "snapshot_values",
    "step_info",
    "write_info",
    "write_snapshot",
]
