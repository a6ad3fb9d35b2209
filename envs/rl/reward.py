"""The env's reward: named parts whose keys are also their weights (HighwayEnv style).

Each ECU cycle every part is minus its weight times a raw cost of that cycle;
the reward is their sum, and ``info["rewards"]`` holds the weighted parts:

============  =============================================================  ==========================
part          raw cost of the cycle                                          unit of the raw cost
============  =============================================================  ==========================
distance      distance run / ``D_ref``, ``D_ref = v0^2 / (2 * 1 m/s^2)``     1 (0 in a drag test)
slide         over-slide, per axle whose largest slide speed ``dv`` in the   axle-seconds
              cycle exceeded the wheel-protection limit ``dv_lim``:
              ``T_c * min(dv / dv_lim - 1, 1)`` (time, by the depth of the
              excursion) plus ``E_slip * (1 - dv_lim / dv) / 100 kJ`` (the
              slip work owed to the excess; 100 kJ = one second of 100 kW)
air           air drawn / ``A_ref``, ``A_ref = n V_c p_max / p_atm``, the   1
              air of one plain fill of every cylinder (model.md §11)
lock          time locked (circumferential speed < 2 km/h) with the          axle-seconds
              vehicle above 30 km/h, summed over axles (suite.md §3)
switch        level changes that cut a multi-slot pattern short (the new    changes
              level restarts its pattern, model.md §4)
============  =============================================================  ==========================

So an episode's distance part sums to ``-w * s / D_ref`` (the stopping
distance in units of a 1 m/s^2 stop from v0) and its air part to ``-w`` times
the relative air consumption of suite.md §3.

The **wheel-protection limit** (our choice; docs/env.md): an axle over-slides
while its slide speed ``v - omega r`` exceeds

    dv_lim(v) = clip(s_lim * v, dv_floor, dv_cap),  s_lim = 0.25, dv_floor = 10 km/h, dv_cap = 30 km/h

``dv_cap`` is the 30 km/h wheel/vehicle speed difference above which treads
are damaged (Barna §2); ``s_lim`` makes the limit relative below 120 km/h;
the floor keeps the last metres of a stop, where slide is noisy and its energy
small, from dominating (the suite allows locks below 30 km/h).  The cost grows
from zero at the limit, so a controller whose slide only touches the limit
pays little, one that lives beyond it pays a lot.

Default weights (docs/env.md has the measurements that chose them):
``distance 1`` sets the scale.  ``lock 0.5`` per axle-second: one second of
one locked axle above 30 km/h costs half a 1 m/s^2 stop, so stops bought with
locks (they are short: locked wheels clean the rail) never pay.  ``slide
0.1`` per axle-second: beyond the adhesion peak, slide cleans the rail and
shortens the stop, and the physics rewards sliding further and further; with
0.1 the return-maximising privileged regulator sits at 0.8 of the limit (its
over-slide 0.4 % of the braking time) and regulating beyond the limit loses
fast, while with no slide part the most slide wins.  ``air 0.01`` per plain
fill: a tie-breaker (ten extra fills weigh 10 % of a 1 m/s^2 stop), enough
that venting on dry rail costs more than nothing.  ``switch 0.0005`` per cut
pattern: small, but a policy that changes level every cycle (turning P1, P2,
U1, U2 into plain fill or vent) sees it.

>>> cfg = RewardConfig()
>>> cfg.weight_vector().tolist()
[1.0, 0.1, 0.01, 0.5, 0.0005]
>>> RewardConfig.from_weights({"air": 0.0}).weights["air"]
0.0
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numba import njit

from envs.model import jit_cache  # before any @njit: the cache's stamp covers every source
from envs.model.layout import (
    OA_AIR,
    OA_DVMAX,
    OA_ESLIDE,
    OA_TLOCK30,
    OV_DX,
    SA_LEVEL,
    SA_PHASE,
    SV_V,
)
from envs.model.params import KMH, P_ATM

#: Reward parts, in the order of :meth:`RewardConfig.weight_vector` and of the parts arrays.
PARTS: tuple[str, ...] = ("distance", "slide", "air", "lock", "switch")
DEFAULT_WEIGHTS: dict[str, float] = {"distance": 1.0, "slide": 0.1, "air": 0.01, "lock": 0.5, "switch": 0.0005}
A_REF = 1.0  # [m/s^2] deceleration of the reference stop that normalises distance
E_REF = 100e3  # [J] slip work that counts as one over-slide second


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the reward parts and the wheel-protection limit of the slide part."""

    weights: dict = field(default_factory=lambda: dict(DEFAULT_WEIGHTS))
    s_lim: float = 0.25  # [-] relative slide limit
    dv_floor_kmh: float = 10.0  # [km/h] lowest slide-speed limit
    dv_cap_kmh: float = 30.0  # [km/h] highest slide-speed limit (Barna §2)

    @classmethod
    def from_weights(cls, weights: dict | None = None, **limits) -> "RewardConfig":
        """Return the defaults overridden by ``weights`` (a subset of :data:`PARTS`) and the limit fields."""
        w = dict(DEFAULT_WEIGHTS)
        for k, val in (weights or {}).items():
            if k not in DEFAULT_WEIGHTS:
                raise ValueError(f"reward weight {k!r}: expected some of {list(PARTS)}")
            if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
                raise ValueError(f"reward weight {k}={val!r}: expected a number >= 0")
            val = float(val)
            if not np.isfinite(val) or val < 0.0:
                # each part is a cost; a negative weight would pay the agent for slides, locks or air
                raise ValueError(f"reward weight {k}={val}: expected a finite number >= 0 (each part is a cost)")
            w[k] = val
        cfg = replace(cls(), weights=w, **limits)
        if not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v)
            for v in (cfg.s_lim, cfg.dv_floor_kmh, cfg.dv_cap_kmh)
        ) or not (0 < cfg.s_lim and 0 <= cfg.dv_floor_kmh <= cfg.dv_cap_kmh):
            raise ValueError(
                f"slide limit s_lim={cfg.s_lim}, dv_floor_kmh={cfg.dv_floor_kmh}, "
                f"dv_cap_kmh={cfg.dv_cap_kmh}: need s_lim > 0 and 0 <= floor <= cap"
            )
        return cfg

    def weight_vector(self) -> np.ndarray:
        """Return the weights as a float64 array in :data:`PARTS` order."""
        return np.array([self.weights[k] for k in PARTS], dtype=np.float64)

    def limits(self) -> np.ndarray:
        """Return ``[s_lim, dv_floor, dv_cap]`` with the speeds in m/s."""
        return np.array([self.s_lim, self.dv_floor_kmh * KMH, self.dv_cap_kmh * KMH])


def distance_ref(v0_kmh: float, kind: str = "stop") -> float:
    """Return ``D_ref = v0^2 / (2 A_REF)`` [m]; infinite for a drag test (its distance is fixed)."""
    if kind == "drag":
        return float("inf")
    v0 = v0_kmh * KMH
    return v0 * v0 / (2.0 * A_REF)


def air_ref(n_axles: int, V_c: float, p_max: float) -> float:
    """Return the air [NL] of one plain fill of every cylinder to ``p_max`` (model.md §11)."""
    return n_axles * V_c * p_max / P_ATM


@njit(**jit_cache.INLINED)
def compute_reward(SV, SA, OA, OV, prev, rows, dref, aref, w, lim, T_c, parts, reward):
    """Write the weighted parts ``parts[k]`` and ``reward[k]`` of every vehicle (zero where not ``rows[k]``).

    ``prev[0]``/``prev[1]`` hold the level and phase before the cycle; they are
    updated to the current ones.
    """
    for k in range(SA.shape[1]):
        if rows[k]:
            reward_row(k, SV, SA, OA, OV, prev, dref, aref, w, lim, T_c, parts, reward)
        else:
            for j in range(parts.shape[1]):
                parts[k, j] = 0.0
            reward[k] = 0.0


@njit(**jit_cache.INLINED)
def reward_row(k, SV, SA, OA, OV, prev, dref, aref, w, lim, T_c, parts, reward):
    """The parts and reward of vehicle ``k`` (:func:`compute_reward`'s row; the vector env's step calls it too)."""
    nax = SA.shape[2]
    s_lim, dv_floor, dv_cap = lim[0], lim[1], lim[2]
    dv_lim = min(max(s_lim * SV[k, SV_V], dv_floor), dv_cap)
    r_slide = 0.0
    r_air = 0.0
    r_lock = 0.0
    r_switch = 0.0
    for i in range(nax):
        dv = OA[OA_DVMAX, k, i]
        if dv > dv_lim:  # depth of the excursion: time and slip work beyond the limit
            r_slide += T_c * min((dv - dv_lim) / dv_lim, 1.0) + OA[OA_ESLIDE, k, i] * (1.0 - dv_lim / dv) / E_REF
        r_air += OA[OA_AIR, k, i]
        r_lock += OA[OA_TLOCK30, k, i]
        lv = SA[SA_LEVEL, k, i]
        if lv != prev[0, k, i] and prev[1, k, i] != 0.0:
            r_switch += 1.0
        prev[0, k, i] = lv
        prev[1, k, i] = SA[SA_PHASE, k, i]
    parts[k, 0] = -w[0] * (OV[k, OV_DX] / dref[k])
    parts[k, 1] = -w[1] * r_slide
    parts[k, 2] = -w[2] * (r_air / aref[k])
    parts[k, 3] = -w[3] * r_lock
    parts[k, 4] = -w[4] * r_switch
    reward[k] = parts[k, 0] + parts[k, 1] + parts[k, 2] + parts[k, 3] + parts[k, 4]
