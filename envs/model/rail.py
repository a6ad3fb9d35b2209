"""Rail contamination descriptions and the suite's adhesion conditions (model.md §7, suite.md §1).

A :class:`Contamination` describes ``mu_min(x)`` along the rail (rail
coordinate ``x`` [m] from the leading axle's position at brake onset) and the
clean-rail friction ``mu_max``.  The kernel evaluates the profile from this
description whenever an axle enters a new rail cell, so no full-length field is
ever stored: the energy field lives in a short ring buffer per vehicle
(:data:`envs.model.layout.RING`).

Smooth noise is a random-Fourier-feature Gaussian process: ``K`` cosines with
wavenumbers drawn from ``N(0, 1/L^2)`` and uniform phases give a stationary
field of unit variance and covariance ``exp(-d^2 / (2 L^2))`` (Rahimi & Recht
2007), evaluated exactly at any ``x``.  ``mu_min`` is multiplied by
``1 + std * noise(x)``; the result is kept in ``[MU_FLOOR, mu_max_eff]`` where
``mu_max_eff = max(mu_max, mu_min(x))`` (a clean rail is never worse than the
contaminated one, so a noisy dry rail is not biased downwards).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

MAX_SEGMENTS = 8  # segments per description the kernel holds
N_FOURIER = 16  # cosines of the smooth noise
MU_FLOOR = 0.005  # [-] lowest friction the profile may give (keeps Polach finite)


@dataclass(frozen=True)
class Contamination:
    """A contamination profile: ``mu_min(x)`` and ``mu_max`` (model.md §7)."""

    mu_min: float = 0.30  # [-] default contaminated-rail friction
    mu_max: float = 0.30  # [-] clean-rail friction, HIL-WSP rig eq. 5
    segments: tuple[tuple[float, float, float], ...] = ()  # (start_m, end_m, mu_min) [m, m, -]
    noise_std: float = 0.0  # [-] relative std of the smooth noise on mu_min
    noise_corr_m: float = 10.0  # [m] correlation length of the noise
    seed: int = 0  # seed of the noise

    def validate(self, where: str = "contamination") -> None:
        """Raise ``ValueError`` naming the first bad field."""
        for k in ("mu_min", "mu_max"):
            val = getattr(self, k)
            if not (math.isfinite(val) and MU_FLOOR <= val <= 1.0):
                raise ValueError(f"{where}: {k}={val} must lie in [{MU_FLOOR}, 1]")
        if len(self.segments) > MAX_SEGMENTS:
            raise ValueError(f"{where}: {len(self.segments)} segments, at most {MAX_SEGMENTS}")
        for j, seg in enumerate(self.segments):
            if len(seg) != 3:
                raise ValueError(f"{where}: segments[{j}]={seg!r} must be (start_m, end_m, mu_min)")
            s0, s1, mu = (float(v) for v in seg)
            if not (math.isfinite(s0) and math.isfinite(s1) and s1 > s0):
                raise ValueError(f"{where}: segments[{j}] start {s0} must be below end {s1}")
            if not (math.isfinite(mu) and MU_FLOOR <= mu <= 1.0):
                raise ValueError(f"{where}: segments[{j}] mu_min={mu} must lie in [{MU_FLOOR}, 1]")
        if not (math.isfinite(self.noise_std) and 0.0 <= self.noise_std < 1.0):
            raise ValueError(f"{where}: noise_std={self.noise_std} must lie in [0, 1)")
        if not (math.isfinite(self.noise_corr_m) and self.noise_corr_m > 0):
            raise ValueError(f"{where}: noise_corr_m={self.noise_corr_m} must be positive")

    def fourier(self) -> np.ndarray:
        """``(N_FOURIER, 2)`` wavenumbers [rad/m] and phases [rad] of the noise."""
        # The entropy [0x5A11, seed]; as a uint32 array where the seed fits one word: the same stream as the
        # list, without the list's slow coercion (the vector env draws a rail at every episode's start).
        seed = int(self.seed)
        entropy = np.array([0x5A11, seed], dtype=np.uint32) if 0 <= seed < 2**32 else [0x5A11, seed]
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence(entropy)))
        out = np.empty((N_FOURIER, 2))
        out[:, 0] = rng.normal(0.0, 1.0 / self.noise_corr_m, N_FOURIER)  # wavenumbers [rad/m]
        out[:, 1] = rng.uniform(0.0, 2.0 * math.pi, N_FOURIER)  # phases [rad]
        return out

    @property
    def noise_amp(self) -> float:
        """Amplitude of each cosine, ``std * sqrt(2 / K)``."""
        return self.noise_std * math.sqrt(2.0 / N_FOURIER)

    def mu_min_at(self, x: np.ndarray | float) -> np.ndarray:
        """``mu_min`` at rail positions ``x`` [m]: the reference the kernel must match."""
        x = np.asarray(x, dtype=float)
        mu = np.full_like(x, self.mu_min)
        for s0, s1, m in self.segments:  # later segments win where they overlap
            mu = np.where((x >= s0) & (x < s1), m, mu)
        if self.noise_std > 0:
            kp = self.fourier()
            noise = np.cos(np.multiply.outer(x, kp[:, 0]) + kp[:, 1]).sum(axis=-1)
            mu = mu * (1.0 + self.noise_amp * noise)
        return np.clip(mu, MU_FLOOR, np.maximum(self.mu_max, mu))

    def with_noise(self, std: float, corr_m: float, seed: int) -> "Contamination":
        """A copy with smooth noise of relative ``std`` and correlation ``corr_m``."""
        return replace(self, noise_std=std, noise_corr_m=corr_m, seed=seed)


_LOW = dict(mu_min=0.08, mu_max=0.20)

#: suite.md §1, the named adhesion conditions.
CONDITIONS: dict[str, Contamination] = {
    "dry": Contamination(mu_min=0.30, mu_max=0.30),
    "low": Contamination(**_LOW),
    "very_low": Contamination(mu_min=0.03, mu_max=0.15),
    "soap_patch": Contamination(**_LOW, segments=((200.0, 220.0, 0.03),)),
    "sudden": Contamination(mu_min=0.30, mu_max=0.30, segments=((300.0, 400.0, 0.03),)),
}


def condition(name: str) -> Contamination:
    """The named condition of suite.md §1; an unknown name raises ``ValueError``."""
    try:
        return CONDITIONS[name]
    except KeyError:
        raise ValueError(f"unknown adhesion condition {name!r}; expected one of {sorted(CONDITIONS)}") from None


def contamination_from_dict(d: dict, where: str = "contamination") -> Contamination:
    """Build a description from a plain dict (JSON/YAML), checked."""
    allowed = {"mu_min", "mu_max", "segments", "noise_std", "noise_corr_m", "seed"}
    bad = sorted(set(d) - allowed)
    if bad:
        raise ValueError(f"{where}: unknown key(s) {bad}; expected some of {sorted(allowed)}")
    kw = dict(d)
    if "segments" in kw:
        kw["segments"] = tuple(tuple(float(v) for v in s) for s in kw["segments"])
    c = Contamination(**kw)
    c.validate(where)
    return c
