"""The axle-shared policy: equivariant to the axles' order, independent of their number, loadable from data."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from agents.axle_shared import AxleSharedPolicy, permute_axles, split, tie_statistics, tile_statistics
from agents.distill import EcuObserver, Student, agreement, collect, fit, training_runs
from agents.distill import actor_logits as logits
from agents.transfer import transfer
from envs.model.ecu import Controller
from envs.rl.observation import names, obs_size


def _policy(n: int, H: int, seed: int = 0, hidden=(32, 32)) -> AxleSharedPolicy:
    torch.manual_seed(seed)
    osp = spaces.Box(-10, 10, (obs_size(n, H),), dtype=np.float32)
    return AxleSharedPolicy(osp, spaces.MultiDiscrete([7] * n), lambda _: 1e-3, hidden=list(hidden))


def test_split_takes_each_axles_own_entries_by_name():
    """The per-axle slice of axle i holds exactly the observation entries named for axle i."""
    n, H = 3, 2
    nm = names(n, H)
    x = torch.arange(len(nm), dtype=torch.float32)[None, :]
    per, veh = split(x, n, H)
    for i in range(n):
        got = [nm[int(j)] for j in per[0, i]]
        assert len(got) == 6 * H and all(f"[{i}]" in g for g in got), got
    assert all("[" not in nm[int(j)] for j in veh[0]) and len({nm[int(j)] for j in veh[0]}) == 3 * H
    assert set(per.flatten().tolist()) | set(veh.flatten().tolist()) == set(range(len(nm)))


@pytest.mark.parametrize("perm", [[1, 0, 3, 2], [3, 2, 1, 0], [2, 3, 0, 1]])
def test_actor_is_equivariant_and_critic_invariant_to_axle_order(perm):
    """Permuting the axles of the observation permutes the logits the same way and leaves the value."""
    n, H = 4, 2
    pol = _policy(n, H)
    x = torch.randn(16, obs_size(n, H))
    xp = permute_axles(x, perm, n, H)
    with torch.no_grad():
        assert torch.allclose(logits(pol, xp), logits(pol, x)[:, perm], atol=1e-6)
        assert torch.allclose(pol.predict_values(xp), pol.predict_values(x), atol=1e-6)
        # and it is not trivially constant across axles
        assert logits(pol, x).std(dim=1).mean() > 1e-3


def test_the_same_weights_run_on_two_and_six_axles():
    """One state dict fits the policy of every axle count; a vehicle whose axles repeat a 2-axle
    vehicle's views gets, on each copy, the 2-axle vehicle's logits (pooling sees the same set)."""
    src = _policy(2, 2, seed=3)
    x2 = torch.randn(5, obs_size(2, 2))
    per2, veh2 = split(x2, 2, 2)
    with torch.no_grad():
        l2 = logits(src, x2)
    for n in (4, 6):
        dst = _policy(n, 2, seed=4)
        dst.load_state_dict(src.state_dict(), strict=True)
        xn = _assemble(torch.cat([per2] * (n // 2), dim=1), veh2, n, 2)
        with torch.no_grad():
            ln = logits(dst, xn)
        for k in range(n // 2):
            assert torch.allclose(ln[:, 2 * k : 2 * k + 2], l2, atol=1e-6)


def _assemble(per: torch.Tensor, veh: torch.Tensor, n: int, H: int) -> torch.Tensor:
    """Inverse of :func:`split`."""
    B = per.shape[0]
    p = per.reshape(B, n, H, 6).permute(0, 2, 3, 1).reshape(B, H, 6 * n)
    return torch.cat([p, veh.reshape(B, H, 3)], dim=-1).reshape(B, -1)


def test_tied_statistics_pool_the_axles_and_tile_to_other_axle_counts():
    """Tied means are the axles' mean per feature, the variance the pooled one; tiling keeps them per feature."""
    n, H = 4, 2
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, obs_size(n, H))) * rng.uniform(0.5, 2, obs_size(n, H)) + rng.normal(size=obs_size(n, H))
    m, v = tie_statistics(x.mean(0), x.var(0), n, H)
    per = x[:, :n]  # feature 0 (speed) of block 0 on every axle
    assert np.allclose(m[:n], per.mean()) and np.allclose(v[:n], per.var())
    assert np.allclose(m[6 * n : 6 * n + 3], x.mean(0)[6 * n : 6 * n + 3])  # vehicle features stay their own
    m2, v2 = tile_statistics(m, v, n, 2, H)
    assert m2.shape == (obs_size(2, H),)
    assert np.allclose(m2[:2], m[0]) and np.allclose(m2[2 * 6 : 2 * 6 + 3], m[6 * n : 6 * n + 3])
    m4, v4 = tile_statistics(m, v, n, n, H)
    assert np.array_equal(m4, m) and np.array_equal(v4, v)


class SlideRule(Controller):
    """An axle-local teacher an ECU-only student can learn exactly: release hard above 2 km/h of slide."""

    name = "slide_rule"

    def act(self, obs):
        return np.where(obs.sigma_kmh > 2.0, -3, 3).astype(np.int64)


def test_student_learned_on_four_axles_keeps_an_axle_local_rule_on_two_and_six():
    """Trained on the coach's states, the axle-shared student reproduces the teacher on held-out
    states of vehicles with two and six axles, through tied and tiled normalisation."""
    torch.set_num_threads(1)
    obs4 = EcuObserver(4, history=1)
    x, y, _ = collect(*training_runs(21, 12, hard_share=0.25), SlideRule(), obs4)
    pol = _policy(4, 1, seed=1)
    student = Student(pol, x.mean(axis=0), x.var(axis=0))
    opt = torch.optim.Adam(pol.parameters(), lr=3e-3)
    fit(pol, student, x, y, epochs=30, batch_size=512, optimizer=opt, rng=np.random.default_rng(0))
    for n, preset in ((4, "coach"), (2, "coach_2ax"), (6, "coach_6ax")):
        obs_n = EcuObserver(n, history=1, preset=preset)
        hx, hy, _ = collect(*training_runs(22, 6, hard_share=0.5, preset=preset), SlideRule(), obs_n)
        dst = _policy(n, 1, seed=2)
        dst.load_state_dict(pol.state_dict())
        m, v = tile_statistics(student.mean, student.var, 4, n, 1)
        s_n = Student(dst, m, v)
        assert agreement(s_n, hx, hy) > 0.97, (preset, agreement(s_n, hx, hy))


@pytest.fixture(scope="module")
def distilled(tmp_path_factory):
    """A tiny distilled axle-shared run folder (one round of a few runs)."""
    from agents.distill import DistillConfig, distill

    out = tmp_path_factory.mktemp("axle_shared")
    return distill(
        DistillConfig(rounds=0, runs_per_round=4, epochs=1, holdout_runs=2, policy="axle_shared"),
        seed=3,
        out=out,
        log=lambda *_: None,
    )


def test_distilled_axle_shared_run_loads_from_data_and_transfers(distilled):
    """The run folder loads without unpickling; transfer gives controllers of two and six axles that
    brake a run to its end, and on the coach itself the same levels as the loaded policy."""
    from agents.policy import load_policy
    from baselines import score as sc
    from envs.model.plant import Plant
    from envs.rl.conditions import draw_runs

    pol = load_policy(distilled)
    assert isinstance(pol.policy, AxleSharedPolicy)
    for preset in ("coach", "coach_2ax", "coach_6ax"):
        ctrl = transfer(distilled, preset)
        pairs = draw_runs(5, 3, preset)
        tot = sc.rollout(Plant.build([r for r, _ in pairs], [c for _, c in pairs]), ctrl)
        assert np.isfinite(tot.stop_m).all()
    pairs = draw_runs(6, 2, "coach")
    runs, cfgs = [r for r, _ in pairs], [c for _, c in pairs]
    a = sc.rollout(Plant.build(runs, cfgs), load_policy(distilled))
    b = sc.rollout(Plant.build(runs, cfgs), transfer(distilled, "coach"))
    assert np.array_equal(a.stop_m, b.stop_m)


def test_transfer_refuses_an_mlp_policy(tmp_path):
    """Only an axle-shared policy runs on another axle count; an MLP run folder is refused by name."""
    from agents.distill import DistillConfig, distill

    mlp = distill(
        DistillConfig(rounds=0, runs_per_round=2, epochs=1, holdout_runs=1, policy="mlp"),
        seed=4,
        out=tmp_path,
        log=lambda *_: None,
    )
    with pytest.raises(ValueError, match=r"model\.zip: not an axle-shared policy \(ActorCriticPolicy\)"):
        transfer(mlp, "coach_2ax")
