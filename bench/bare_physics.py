"""The bare physics of a braked vehicle: the speed reference the kernel is measured against.

Issue 2 quotes a prototype of "the bare physics" (1.0 M env-steps/s with
polynomial ``exp``/``atan``).  This module is such a prototype, written the
way the kernel is written (flat lane scratch, one vectorised loop over the
lanes of a block of vehicles, blocks in parallel threads), so that
``bench/bench_kernel.py`` can print the kernel's rate as a share of it *in
the same run*: on a shared machine whose speed drifts, the ratio is the
stable figure, and the reference tells what the machine can do at all.

Per physics step ``dt`` it does the least a plant of model.md must do:

- brake demand ``p_in`` by its exact recursion (Barna, eq. 1), the
  cylinder filling towards the mid-step ``p_in`` by the exact exponential
  (model.md §3; valve always in F, i.e. no WSP);
- clamping force on the apply ray (model.md §5, no hysteresis) and the
  brake torque with the nominal pad friction (Barna, eq. 7);
- the kernel's own :func:`envs.model.kernel.polach` (polynomial ``exp`` and
  ``atan``, its slope for the linearisation) at a constant ``mu``;
- the semi-implicit wheel (model.md §6) and the vehicle's explicit step with
  running resistance (model.md §8).

Left out, by design: level patterns, valves and the watchdog, the rail field
and adhesion recovery, speed sensors, the energy, air and lock bookkeeping,
every effect of §9.  Those are what the kernel adds; ``tests/test_bench.py``
checks that this reference brakes like the kernel's base model on dry rail
(where none of them acts), so that it is not a cheaper fake.

    python bench/bare_physics.py [--sizes 64,4096] [--cycles 20]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
from numba import njit, prange

from envs.model.kernel import _JIT, polach
from envs.model.layout import (
    AX_Q,
    AX_RT,
    P_AK,
    P_APOL,
    P_C0,
    P_C1,
    P_C2,
    P_CEPS,
    P_DT,
    P_ETA,
    P_FF,
    P_IP,
    P_J,
    P_M,
    P_MUP,
    P_NC,
    P_ND,
    P_PMAX,
    P_RB,
    P_TAU_IN,
    P_TF,
    P_V0,
    P_VEPS,
    STOP_SPEED,
)
from envs.model.params import ModelConfig
from envs.model.plant import Plant, RunSpec

BLOCK = 64  # vehicles per block
NAX = 4  # axles per vehicle (the coach)
LS = BLOCK * NAX  # stride of a lane field
(B_P, B_OM, B_V, B_IVV, B_DV, B_F, B_Q, B_R, B_JDT, B_R2, B_KB, B_AF, B_AK, B_FF, B_NAPP, B_CEPS, B_A, B_PIN) = (
    f * LS for f in range(18)
)
NB = 18
# per-vehicle state and constants S[k, ...]
S_X, S_V, S_PIN, S_DV, S_T = range(5)
NS = 5


@njit(inline="always", **_JIT)
def _lanes(nl, dt, mu, W):
    """One physics step of every lane: cylinder, clamp, adhesion, wheel."""
    for e in range(nl):
        p_in = W[B_PIN + e]
        p = p_in + (W[B_P + e] - p_in) * W[B_AF + e]
        W[B_P + e] = p
        Mb = max(0.0, p * W[B_AK + e] - W[B_FF + e]) * W[B_NAPP + e] * W[B_KB + e]
        Q, r = W[B_Q + e], W[B_R + e]
        om = W[B_OM + e]
        w = W[B_V + e] - om * r
        psi, dF = polach(w, W[B_IVV + e], mu, Q, W[B_CEPS + e], W[B_A + e])
        F0 = psi * Q
        kk = max(dF, 0.0)
        dv = W[B_DV + e]
        om_new = max(om + (r * (F0 + kk * dv) - Mb) / (W[B_JDT + e] + kk * W[B_R2 + e]), 0.0)
        W[B_OM + e] = om_new
        W[B_F + e] = F0 + kk * (dv - r * (om_new - om))


@njit(inline="always", **_JIT)
def _block(b, bs, P, AX, S, OM, PC, mu, nc):
    """``nc`` physics steps of the vehicles ``b * bs ..`` (state in ``S``, ``OM``, ``PC``)."""
    N = S.shape[0]
    k0 = b * bs
    nb = min(bs, N - k0)
    nl = NAX * nb
    dt = P[0, P_DT]
    W = np.empty(NB * LS)
    for i in range(NAX):
        for j in range(nb):
            k, e = k0 + j, i * nb + j
            r = AX[k, i, AX_RT]
            W[B_P + e], W[B_OM + e], W[B_Q + e], W[B_R + e] = PC[k, i], OM[k, i], AX[k, i, AX_Q], r
            W[B_JDT + e], W[B_R2 + e] = P[k, P_J] / dt, r * r
            W[B_KB + e] = P[k, P_ND] * P[k, P_RB] * P[k, P_MUP]
            W[B_AF + e] = math.exp(-dt / P[k, P_TF])
            W[B_AK + e], W[B_FF + e], W[B_NAPP + e] = P[k, P_AK], P[k, P_FF], P[k, P_ETA] * P[k, P_IP]
            W[B_CEPS + e], W[B_A + e] = P[k, P_CEPS], P[k, P_APOL]
    # per-vehicle values in flat scratch (contiguous: the loops over the block vectorise)
    V = np.empty(BLOCK)
    X, PIN, DV, T = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    PMAX, AIN, AINH = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    VEPS, IM, C0, C1, C2 = np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK), np.empty(BLOCK)
    for j in range(nb):
        k = k0 + j
        V[j], X[j], PIN[j], DV[j], T[j] = S[k, S_V], S[k, S_X], S[k, S_PIN], S[k, S_DV], S[k, S_T]
        PMAX[j], AIN[j] = P[k, P_PMAX], math.exp(-dt / P[k, P_TAU_IN])
        AINH[j], VEPS[j], IM[j] = math.exp(-0.5 * dt / P[k, P_TAU_IN]), P[k, P_VEPS], 1.0 / P[k, P_M]
        C0[j], C1[j], C2[j] = P[k, P_C0], P[k, P_C1], P[k, P_C2]
    for st in range(nc):
        for i in range(NAX):  # demand at mid-step, speeds into the lanes
            for j in range(nb):
                e = i * nb + j
                W[B_PIN + e] = PMAX[j] - (PMAX[j] - PIN[j]) * AINH[j]
                W[B_V + e], W[B_IVV + e], W[B_DV + e] = V[j], 1.0 / max(V[j], VEPS[j]), DV[j]
        _lanes(nl, dt, mu, W)
        for j in range(nb):
            v = V[j]
            F = W[B_F + j] + W[B_F + nb + j] + W[B_F + 2 * nb + j] + W[B_F + 3 * nb + j]
            F += C0[j] + C1[j] * v + C2[j] * v * v
            v_new = max(v - dt * F * IM[j], 0.0)
            X[j] += 0.5 * (v + v_new) * dt
            T[j] += dt if v >= STOP_SPEED else 0.0  # the kernel's end of a stop
            DV[j] = v_new - v
            V[j] = v_new
            PIN[j] = PMAX[j] - (PMAX[j] - PIN[j]) * AIN[j]
    for j in range(nb):
        k = k0 + j
        S[k, S_V], S[k, S_X], S[k, S_PIN], S[k, S_DV], S[k, S_T] = V[j], X[j], PIN[j], DV[j], T[j]
    for i in range(NAX):
        for j in range(nb):
            k, e = k0 + j, i * nb + j
            PC[k, i], OM[k, i] = W[B_P + e], W[B_OM + e]


@njit(parallel=True, **_JIT)
def step(P, AX, S, OM, PC, mu, nc):
    """``nc`` physics steps of every vehicle, blocks in parallel threads."""
    for b in prange((S.shape[0] + BLOCK - 1) // BLOCK):
        _block(b, BLOCK, P, AX, S, OM, PC, mu, nc)


@njit(**_JIT)
def step_serial(P, AX, S, OM, PC, mu, nc):
    """:func:`step` in the calling thread (one block or fewer: no thread wake-up), as the plant does.

    A single vehicle runs as a block of one, as in the kernel: LLVM then
    knows the lane loop is one vector long instead of leaving it to the
    scalar remainder of a longer vector loop.
    """
    if S.shape[0] == 1:
        _block(0, 1, P, AX, S, OM, PC, mu, nc)
        return
    for b in range((S.shape[0] + BLOCK - 1) // BLOCK):
        _block(b, BLOCK, P, AX, S, OM, PC, mu, nc)


class BarePhysics:
    """N copies of one run's vehicle, braked with no WSP on rail of constant ``mu``."""

    def __init__(self, run: RunSpec, n: int, mu: float, config: ModelConfig | None = None):
        plant = Plant.build([run], config)
        if plant.n_axles != NAX:
            raise ValueError(f"bare physics: {plant.n_axles} axles, expected {NAX}")
        self.P = np.ascontiguousarray(np.repeat(plant.P, n, axis=0))
        self.AX = np.ascontiguousarray(np.repeat(plant.AX, n, axis=0))
        self.mu, self.nc = float(mu), int(self.P[0, P_NC])
        self.reset()

    def reset(self) -> None:
        """Brake onset: speed ``v0``, wheels rolling, cylinders and demand empty."""
        n = self.P.shape[0]
        self.S = np.zeros((n, NS))
        self.S[:, S_V] = self.P[:, P_V0]
        self.OM = self.S[:, S_V, None] / self.AX[:, :, AX_RT]
        self.PC = np.zeros((n, NAX))

    def cycle(self) -> None:
        """One ECU cycle (``T_c``) of every vehicle."""
        run = step_serial if self.S.shape[0] <= BLOCK else step
        run(self.P, self.AX, self.S, self.OM, self.PC, self.mu, self.nc)

    def stop(self, max_cycles: int = 2000) -> tuple[float, float]:
        """Run vehicle 0 to standstill: ``(stopping distance [m], braking time [s])``."""
        for _ in range(max_cycles):
            self.cycle()
            if self.S[0, S_V] < STOP_SPEED:
                break
        return float(self.S[0, S_X]), float(self.S[0, S_T])


def rate(n: int, cycles: int) -> float:
    """Env-steps per second of the bare physics for ``n`` vehicles (coach, 160 km/h, mu 0.1), best of 3."""
    bare = BarePhysics(RunSpec(v0_kmh=160.0, condition="low"), n, mu=0.1)
    bare.cycle()  # compile / warm
    best = 0.0
    for _ in range(3):
        bare.reset()
        t0 = time.perf_counter()
        for _ in range(cycles):
            bare.cycle()
        best = max(best, n * cycles / (time.perf_counter() - t0))
        assert bare.S[:, S_V].min() > 1.0, "benchmark runs must not end inside the timed window"
    return best


def main() -> None:
    """Print the reference's figures."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=20)
    ap.add_argument("--sizes", default="64,4096")
    a = ap.parse_args()
    for n in (int(s) for s in a.sizes.split(",")):
        r = rate(n, a.cycles)
        print(f"bare physics N={n:5d}: {r / 1e6:7.3f} M env-steps/s  ({1e6 / r:8.3f} us per env-step)")


if __name__ == "__main__":
    main()
