"""Distillation on a tiny case: a student trained on a teacher's labels reproduces its levels on held-out states."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from agents.distill import DistillConfig, EcuObserver, Student, agreement, collect, fit, training_runs
from envs.model.ecu import Controller


class SlideRule(Controller):
    """A stateless teacher that an ECU-only student can learn exactly: release hard above 2 km/h of slide."""

    name = "slide_rule"

    def act(self, obs):
        return np.where(obs.sigma_kmh > 2.0, -3, 3).astype(np.int64)


def _policy(obs_size: int, n_axles: int, seed: int = 0):
    """A fresh SB3 PPO MultiDiscrete policy of the student's shape (no env needed)."""
    from gymnasium import spaces
    from stable_baselines3.common.policies import ActorCriticPolicy

    torch.manual_seed(seed)
    return ActorCriticPolicy(
        spaces.Box(-10, 10, (obs_size,), np.float32),
        spaces.MultiDiscrete([7] * n_axles),
        lambda _: 1e-3,
        net_arch=[32, 32],
    )


@pytest.fixture(scope="module")
def data():
    torch.set_num_threads(1)
    observer = EcuObserver(4, history=1)
    runs, cfgs = training_runs(11, 12, hard_share=0.25)
    x, y, st = collect(runs, cfgs, SlideRule(), observer)
    hx, hy, _ = collect(*training_runs(12, 6, hard_share=0.5), SlideRule(), observer)
    return observer, x, y, hx, hy, st


def test_collect_labels_every_cycle_of_every_running_vehicle(data):
    """Pairs have the observer's size, levels are the teacher's, the runs finish."""
    observer, x, y, _, _, st = data
    assert x.shape == (st["cycles"], observer.size) and y.shape == (st["cycles"], 4)
    assert st["finished"] > 0.5 and set(np.unique(y)) == {-3, 3}
    assert np.isfinite(x).all()


def test_student_trained_on_teacher_labels_reproduces_them_on_held_out_states(data):
    """Cross-entropy on the labels lifts the agreement on held-out runs from chance to near one."""
    observer, x, y, hx, hy, _ = data
    pol = _policy(observer.size, 4)
    student = Student(pol, x.mean(axis=0).astype(np.float64), x.var(axis=0).astype(np.float64))
    before = agreement(student, hx, hy)
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    fit(pol, student, x, y, epochs=30, batch_size=512, optimizer=opt, rng=np.random.default_rng(0))
    after = agreement(student, hx, hy)
    assert before < 0.9 and after > 0.97, (before, after)


def test_dagger_rounds_mix_teacher_and_student_drivers(data):
    """With a student and beta = 0.5 some vehicles are student-driven: their agreement is measured."""
    observer, x, y, _, _, _ = data
    pol = _policy(observer.size, 4, seed=1)
    student = Student(pol, x.mean(axis=0).astype(np.float64), x.var(axis=0).astype(np.float64))
    runs, cfgs = training_runs(13, 8)
    _, _, st = collect(runs, cfgs, SlideRule(), observer, student, beta=0.5, rng=np.random.default_rng(2))
    assert st["student_agreement"] is not None and 0.0 <= st["student_agreement"] <= 1.0
    assert DistillConfig(beta0=0.5).beta(2) == 0.25


def test_going_on_from_a_folder_that_is_not_a_distilled_run_is_refused(tmp_path):
    """--init-from of a folder without distill.yaml names the folder."""
    from agents.distill import _go_on_from

    with pytest.raises(ValueError, match="not a distilled run folder"):
        _go_on_from(tmp_path, "oracle", None, None)


def test_bad_teacher_set_is_one_line_and_status_2(capsys):
    """``--teacher-set`` that is not NAME=NUMBER is refused before anything runs."""
    from agents.distill import main

    assert main(["--teacher-set", "v_cap_kmh=fast", "--out", "/nonexistent"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--teacher-set" in err[0]
