"""What an exported policy reads: the env's ``ecu`` observation block, and the raw ECU signals it is made of.

Two layouts, both for a vehicle of ``n`` axles (``i`` = axle, leading first):

- the **block** (``6 n + 3`` float32): one cycle of the env's ``ecu``
  observation, scaled and clipped as :func:`envs.rl.observation.write_obs` writes
  it (table in :mod:`envs.rl.observation`).  The env's observation is ``H`` such
  blocks, newest first; the ONNX file takes all ``H`` (it holds no state), the
  C code takes one and keeps the history itself;
- the **raw** signals (``4 n + 3`` float64, SI units): what the ECU measures
  each cycle, from which the C code (:func:`agents.export.c.c_sources`,
  ``wsp_policy_ecu_block``) and the FMU compute the block exactly as
  ``write_obs`` does.

>>> [e["name"] for e in raw_entries(2)]
['v_meas[0]', 'v_meas[1]', 'acc[0]', 'acc[1]', 'level[0]', 'level[1]', 'phase[0]', 'phase[1]', 'v_ref', 'demand', 't']
>>> b = block_entries(2, v_scale=40.0)
>>> len(b), b[6]["name"], b[6]["unit"], b[6]["scale"]
(15, 'sigma_kmh[0]', 'km/h', 30.0)
"""

from __future__ import annotations

import numpy as np

from envs.rl.observation import ACC_SCALE, SIGMA_SCALE_KMH, T_SCALE, V_EPS, bounds

# per-axle features of a block: name, what it is, unit of the quantity, scale (None: the preset's V_s)
_AXLE = (
    ("v_meas", "measured axle speed / V_s", "m/s", None),
    ("acc", "axle acceleration over the cycle / 10", "m/s2", ACC_SCALE),
    ("slide_ref", f"(v_ref - v_i) / max(v_ref, {V_EPS})", "1", 1.0),
    ("sigma_kmh", "v_ref - v_i in km/h / 30", "km/h", SIGMA_SCALE_KMH),
    ("level", "last commanded level (-3..3) / 3", "1", 3.0),
    ("phase", "pattern phase (0..2) / 2", "1", 2.0),
)
_GLOBAL = (
    ("v_ref", "ECU reference speed / V_s", "m/s", None),
    ("demand", "brake demand p_in / p_max", "1", 1.0),
    ("t", "time since brake onset / 100", "s", T_SCALE),
)
# raw ECU signals, in the order of the C code's and the FMU's inputs
_RAW_AXLE = (
    ("v_meas", "measured circumferential axle speed", "m/s"),
    ("acc", "circumferential axle acceleration over the cycle", "m/s2"),
    ("level", "level commanded last cycle, -3..3", "1"),
    ("phase", "pattern phase of the axle, 0..2", "1"),
)
_RAW_GLOBAL = (
    ("v_ref", "ECU reference speed", "m/s"),
    ("demand", "brake demand p_in / p_max", "1"),
    ("t", "time since brake onset", "s"),
)


def block_entries(n_axles: int, v_scale: float) -> list[dict]:
    """One dict per entry of a block: ``name``, ``definition``, ``unit``, ``scale``, ``low``, ``high``.

    The entry's value is ``clip(quantity / scale, low, high)`` (``level`` and
    ``phase`` are not clipped; their bounds hold anyway).
    """
    lo, hi = bounds(n_axles, 1, False)
    out = []
    for name, what, unit, scale in _AXLE:
        for i in range(n_axles):
            out.append(
                {
                    "name": f"{name}[{i}]",
                    "definition": what,
                    "unit": unit,
                    "scale": float(v_scale if scale is None else scale),
                }
            )
    for name, what, unit, scale in _GLOBAL:
        out.append(
            {"name": name, "definition": what, "unit": unit, "scale": float(v_scale if scale is None else scale)}
        )
    for e, a, b in zip(out, lo, hi):
        e["low"], e["high"] = float(a), float(b)
    return out


def obs_entries(n_axles: int, history: int, v_scale: float) -> list[dict]:
    """The entries of the env's observation: ``history`` blocks, newest first (``name@-j``: ``j`` cycles ago)."""
    one = block_entries(n_axles, v_scale)
    out = []
    for j in range(history):
        for e in one:
            out.append({**e, "name": e["name"] + ("" if j == 0 else f"@-{j}")})
    return out


def raw_entries(n_axles: int) -> list[dict]:
    """One dict per raw ECU signal: ``name``, ``definition``, ``unit`` (SI), in input order."""
    out = [
        {"name": f"{name}[{i}]", "definition": what, "unit": unit}
        for name, what, unit in _RAW_AXLE
        for i in range(n_axles)
    ]
    out += [{"name": name, "definition": what, "unit": unit} for name, what, unit in _RAW_GLOBAL]
    return out


def raw_of(obs) -> np.ndarray:
    """The raw signals ``(n, 4 n_axles + 3)`` float64 of an :class:`envs.model.ecu.EcuObs`, in input order."""
    n = obs.n
    cols = [
        obs.v_meas,
        obs.acc,
        obs.level,
        obs.phase,
        np.reshape(obs.v_ref, (n, 1)),
        np.reshape(obs.demand, (n, 1)),
        np.reshape(obs.t, (n, 1)),
    ]
    return np.ascontiguousarray(np.concatenate([np.asarray(c, dtype=np.float64).reshape(n, -1) for c in cols], axis=1))


def margins(net_out: np.ndarray, head: str) -> np.ndarray:
    """How far each axle's decision is from flipping ``(n, n_axles)``, in the network's output units.

    ``argmax``: the best logit minus the second best; ``squash``: the distance
    of ``u`` to the nearest edge of its level's bin (edges at ``-1 + (k + 1/2) / 3``).
    Rounding differences between implementations (float32 sums in another
    order: about 1e-7 of the values) can flip a level only where this is
    about as small.
    """
    y = np.asarray(net_out, dtype=np.float64)
    if head == "argmax":
        z = np.sort(y.reshape(len(y), -1, 7), axis=2)
        return z[:, :, -1] - z[:, :, -2]
    e = (y + 1.0) * 3.0
    edge = np.abs(e - (np.floor(e) + 0.5)) / 3.0
    return np.where((e <= 0.5) | (e >= 5.5), np.maximum(edge, np.abs(np.clip(e, 0.5, 5.5) - e) / 3.0), edge)


__all__ = ["block_entries", "margins", "obs_entries", "raw_entries", "raw_of"]
