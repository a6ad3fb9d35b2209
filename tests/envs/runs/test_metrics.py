"""Run metrics on hand-built traces with answers worked out by hand (envs.runs.metrics)."""

import math

import numpy as np
import pytest

from envs.runs.metrics import (
    AS_LABELS,
    as_bands,
    braking_time,
    crossing_time,
    gm,
    hold_weights,
    lock_events,
    lock_summary,
    slide_pct,
    stopping_distance,
)

KMH = 1 / 3.6


def test_slide_pct():
    """Slide is |v - v_i| / v in %."""
    v = np.array([20.0, 10.0])
    va = np.array([[20.0, 15.0], [0.0, 10.5]])
    np.testing.assert_allclose(slide_pct(v, va), [[0.0, 25.0], [100.0, 5.0]])


def test_crossing_time_interpolates_and_defaults():
    """The 15 km/h crossing is interpolated; never reached gives the run's end."""
    t = np.array([0.0, 1.0, 2.0])
    v = np.array([30.0, 20.0, 10.0])
    assert crossing_time(t, v, 15.0) == pytest.approx(1.5)
    assert crossing_time(t, v, 5.0) == 2.0  # never reached: the whole run
    assert crossing_time(t, v, 40.0) == 0.0  # already below at the first sample


def test_hold_weights_cut_at_window_end():
    """Each sample holds until the next; the window end cuts the last interval."""
    t = np.array([0.0, 0.5, 2.0, 3.0])
    np.testing.assert_allclose(hold_weights(t, 0.0, 2.4), [0.5, 1.5, 0.4, 0.0])


def test_as_table_hand_built():
    """AS(n) on an unevenly sampled trace against a table worked out by hand."""
    # uneven sampling; speed crosses 15 km/h between t=4 (60 km/h) and t=5 (10 km/h): at t = 4 + 45/50 = 4.9 s
    t = np.array([0.0, 0.5, 2.0, 3.0, 4.0, 5.0, 6.0])
    v = np.array([100.0, 90.0, 80.0, 70.0, 60.0, 10.0, 0.0]) * KMH
    slide1 = np.array([0.0, 7.0, 15.0, 45.0, 3.0, 100.0, 0.0])  # [%] axle 1
    slide2 = np.array([2.0, 2.0, 25.0, 35.0, 12.0, 0.0, 0.0])  # [%] axle 2
    va = np.stack([v * (1 - slide1 / 100), v * (1 - slide2 / 100)], axis=1)
    # weights (hold to the next sample, cut at 4.9 s): 0.5, 1.5, 1.0, 1.0, 0.9, 0, 0 -> T = 4.9 s
    T = 4.9
    want1 = np.array([0.5 + 0.9, 1.5, 1.0, 0.0, 0.0, 1.0]) / T * 100  # 0-5, 5-10, 10-20, 20-30, 30-40, >=40
    want2 = np.array([0.5 + 1.5, 0.0, 0.9, 1.0, 1.0, 0.0]) / T * 100
    got = as_bands(t, v, va)
    assert got.shape == (2, len(AS_LABELS))
    np.testing.assert_allclose(got, [want1, want2], atol=1e-9)
    np.testing.assert_allclose(got.sum(axis=1), 100.0)


def test_as_ignores_samples_before_onset():
    """Samples before brake onset do not count in AS(n)."""
    t = np.array([-1.0, 0.0, 1.0, 2.0])
    v = np.array([50.0, 50.0, 40.0, 30.0])
    va = np.array([[0.0], [50.0], [40.0], [30.0]])  # a 100 % slide before onset does not count
    assert as_bands(t, v, va, v_end=0.0)[0].tolist() == [100.0, 0, 0, 0, 0, 0]


def test_gm_hand_built():
    """GM: time above 10 % slide until 60 km/h, per axle and mean."""
    # 60 km/h crossed half-way between t=3 (70) and t=4 (50): window 3.5 s
    t = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    v = np.array([100.0, 90.0, 80.0, 70.0, 50.0]) * KMH
    s1 = np.array([0.0, 12.0, 5.0, 20.0, 50.0])  # > 10 % during samples 1 (1 s) and 3 (0.5 s)
    va = np.stack([v * (1 - s1 / 100), v], axis=1)
    res = gm(t, v, va)
    np.testing.assert_allclose(res.per_axle, [1.5 / 3.5 * 100, 0.0])
    assert res.mean == pytest.approx(1.5 / 3.5 * 50)


def test_gm_empty_window_below_60():
    """A braking from below 60 km/h has no GM."""
    t = np.array([0.0, 1.0])
    v = np.array([50.0, 40.0]) * KMH
    res = gm(t, v, v[:, None])
    assert math.isnan(res.mean) and np.isnan(res.per_axle).all()


def test_lock_event_split_at_30():
    """A lock that starts above and ends below 30 km/h is one event with both parts."""
    t = np.arange(9.0)
    v = np.array([60, 50, 40, 35, 30, 25, 20, 10, 5]) * KMH
    ax = np.array([60, 50, 1, 0, 0, 1.9, 15, 10, 5]) * KMH  # locked at samples 2..5
    free = v.copy()
    ev = lock_events(t, v, np.stack([ax, free], axis=1))
    assert len(ev) == 1
    e = ev[0]
    assert (e.axle, e.t_start, e.t_end) == (0, 2.0, 6.0)
    # samples 2, 3 at 40 and 35 km/h (> 30) hold 1 s each; samples 4, 5 at 30 and 25 km/h do not
    assert e.above_30_s == pytest.approx(2.0) and e.below_30_s == pytest.approx(2.0)
    assert e.above_30 and e.duration_s == pytest.approx(4.0)
    summ = lock_summary(ev, 2)
    assert summ["events_above_30"] == 1
    assert summ["lock_time_above_30_s"] == [2.0, 0.0] and summ["lock_time_below_30_s"] == [2.0, 0.0]


def test_lock_event_below_30_only_and_at_end():
    """Locks below 30 km/h, one of them at the last samples."""
    t = np.arange(5.0)
    v = np.array([29, 20, 10, 5, 1]) * KMH
    ax = np.array([29, 1, 15, 1, 0]) * KMH
    ev = lock_events(t, v, ax[:, None])
    assert [(e.t_start, e.t_end, e.above_30_s, e.below_30_s) for e in ev] == [
        (1.0, 2.0, 0.0, 1.0),
        (3.0, 4.0, 0.0, 1.0),
    ]
    assert not any(e.above_30 for e in ev)


def test_stopping_distance_from_v_and_x():
    """Stopping distance from the position and from integrating the speed."""
    t = np.linspace(0.0, 12.0, 121)
    v = np.maximum(20.0 - 2.0 * t, 0.0)  # [m/s] stops at t = 10 s after 100 m
    x = np.where(t < 10.0, 20.0 * t - t**2, 100.0)
    # the first sample below 0.5 km/h is t = 10 s (v = 0): trapezoids are exact on a linear v
    assert stopping_distance(t, v) == pytest.approx(100.0, abs=1e-9)
    assert stopping_distance(t, v, x) == pytest.approx(100.0, abs=1e-9)
    assert braking_time(t, v) == pytest.approx(10.0)
    # a run that never stops: distance at the last sample
    assert stopping_distance(t[:51], v[:51]) == pytest.approx(20.0 * 5 - 25.0)
