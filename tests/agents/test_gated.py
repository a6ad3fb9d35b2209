"""A controller inside the activation logic: silent where no axle slides, the inner levels where one does."""

from __future__ import annotations

import numpy as np
import pytest

from agents.gated import GatedPolicy, GateParams, load_gate
from baselines.score import rollout
from envs.model.ecu import Controller
from envs.model.plant import Plant, RunSpec


class AlwaysRelease(Controller):
    """The worst inner policy for dry rail: U3 everywhere, always."""

    name = "release"

    def act(self, obs):
        return np.full((obs.n, obs.n_axles), -3, dtype=np.int64)


def test_gate_keeps_a_venting_policy_silent_on_dry_rail_and_lets_it_act_on_low():
    """Dry: never active, so +3 throughout and no vent; low: the axles activate and the inner levels vent."""
    runs = [RunSpec(v0_kmh=160, condition="dry", gradient_permille=20.0), RunSpec(v0_kmh=120, condition="low")]
    tot = rollout(Plant.build(runs), GatedPolicy(AlwaysRelease(), GateParams()))
    assert tot.vent_slots[0].sum() == 0 and tot.wsp_cycles[0].sum() == 0
    assert tot.vent_slots[1].sum() > 0
    raw = rollout(Plant.build(runs[:1]), AlwaysRelease())
    assert raw.vent_slots.sum() > 0  # ungated, the same policy vents on dry rail


def test_gate_constants_load_from_data_and_bad_files_are_named(tmp_path):
    """gate.json holds the constants; a missing field is refused naming the file."""
    assert load_gate(tmp_path) is None
    (tmp_path / "gate.json").write_text('{"params": {"c_on": 1.0, "q_on": 0.01, "a_on": -4.0, "t_release": 2.0}}')
    assert load_gate(tmp_path) == GateParams(1.0, 0.01, -4.0, 2.0)
    (tmp_path / "gate.json").write_text('{"params": {"c_on": 1.0}}')
    with pytest.raises(ValueError, match="gate.json"):
        load_gate(tmp_path)
