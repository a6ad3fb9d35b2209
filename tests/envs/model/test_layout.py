"""Packing a run into the kernel's rows: the per-configuration rows kept between runs, the rail's noise stream."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from envs.model import layout
from envs.model.effects import NOMINAL
from envs.model.layout import FX, P_M, P_MUDEF, P_PMAX, P_V0, pack_vehicle
from envs.model.params import ModelConfig
from envs.model.params import preset as vehicle_preset
from envs.model.rail import N_FOURIER, Contamination


def _forget() -> None:
    layout._CONFIG_ROWS.clear()
    layout._LAST_ROWS[0] = None


def _pack(cfg, v0=100.0, mode="R", mu=0.1):
    return pack_vehicle(cfg, v0, mode, 0.0, Contamination(mu_min=mu, mu_max=0.3, noise_std=0.05, seed=9))


def test_rows_kept_for_a_configuration_equal_rows_packed_anew():
    coach = ModelConfig()
    heavy = ModelConfig(vehicle=replace(coach.vehicle, m=70_000.0), effects=NOMINAL | {"pad_friction"})
    trailer = ModelConfig(vehicle=vehicle_preset("emu_trailer"), effects=frozenset({"sensor"}))
    fresh = {}
    for name, cfg in (("coach", coach), ("heavy", heavy), ("trailer", trailer)):
        _forget()
        fresh[name] = _pack(cfg)
    # alternately, with equal but distinct parameter objects too: each configuration gets its own rows
    for _ in range(3):
        for name, cfg in (("coach", coach), ("heavy", heavy), ("trailer", replace(trailer)), ("coach", ModelConfig())):
            got = _pack(cfg)
            for a, b in zip(got, fresh[name]):
                assert np.array_equal(a, b), name
    P = _pack(heavy)[0]
    assert P[P_M] == 70_000.0 and P[FX["pad_friction"]] == 1.0 and P[FX["sensor"]] == 0.0
    # the run's own fields come from the run, not from an earlier run of the same configuration
    P2 = _pack(heavy, v0=50.0, mode="P", mu=0.2)[0]
    assert P2[P_V0] == pytest.approx(50.0 / 3.6) and P2[P_PMAX] == heavy.vehicle.p_max_P and P2[P_MUDEF] == 0.2
    # what is returned is the caller's own: writing it changes no later packing
    P2[:] = -1.0
    assert np.array_equal(_pack(heavy)[0], fresh["heavy"][0])


def test_a_changed_effect_parameter_packs_anew():
    cfg = ModelConfig(effects=NOMINAL | {"sensor"})
    base = _pack(cfg)[0]
    other = cfg.with_effect_params({"sensor": replace(cfg.params_of("sensor"), noise_kmh=0.9)})
    changed = _pack(other)[0]
    assert not np.array_equal(base, changed)
    _forget()
    assert np.array_equal(_pack(other)[0], changed)


@pytest.mark.parametrize("seed", [0, 7, 2**31 - 1, 2**32 + 5])
def test_the_rail_noise_is_numpys_stream_of_its_seed(seed):
    """Wavenumbers ~ N(0, 1 / corr), phases ~ U(0, 2 pi), from the generator of entropy [0x5A11, seed]."""
    c = Contamination(noise_std=0.1, noise_corr_m=7.0, seed=seed)
    rng = np.random.default_rng(np.random.SeedSequence([0x5A11, seed]))
    k = rng.normal(0.0, 1.0 / 7.0, N_FOURIER)
    phi = rng.uniform(0.0, 2.0 * np.pi, N_FOURIER)
    assert np.array_equal(c.fourier(), np.stack([k, phi], axis=1))
