"""Crash-engineering metrics against hand-computed pulses, and against the peak metrics."""

from __future__ import annotations

import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._model.crash_metrics import (
    CRASH_METRIC_NAMES,
    asi_longitudinal,
    clip_deceleration,
    crash_metrics_from_histories,
    occupant_load_criterion,
    window_samples,
)
from jaxcrash._units import G

KMH = 1.0 / 3.6
T = np.linspace(0.0, 0.3, 3001)  # 0.1 ms


def constant_pulse(a0=200.0, v0=30.0):
    """Vehicle braked at a constant a0 [m/s^2] from v0 [m/s] until it stops, then at rest."""
    moving = T < v0 / a0
    v = np.where(moving, v0 - a0 * T, 0.0)
    x = np.where(moving, v0 * T - 0.5 * a0 * T**2, v0**2 / (2 * a0))
    a = np.where(moving, -a0, 0.0)
    return x, v, a


def as_masses(*series):
    return [np.stack([s] * 4, axis=-1) for s in series]


def test_constant_deceleration_pulse_has_known_metrics():
    a0, v0 = 200.0, 30.0
    x, v, a = constant_pulse(a0, v0)
    m = crash_metrics_from_histories(T, *as_masses(x, v, a))
    # free flight 65 mm, then 235 mm at the OLC: for a constant pulse OLC = a0 * 300 / 235
    # (the occupant is restrained before the vehicle stops: t2 = 0.6 / sqrt(0.13 a0) < v0 / a0)
    assert 0.6 / np.sqrt(0.13 * a0) < v0 / a0
    assert float(m.olc_ms2) == pytest.approx(a0 * 0.300 / 0.235, rel=1e-5)
    assert float(m.asi) == pytest.approx(a0 / (12 * G), rel=1e-9)  # pulse longer than 50 ms
    assert float(m.occupant_clip3ms_ms2) == pytest.approx(a0, rel=1e-12)
    assert float(m.time_to_stop_s) == pytest.approx(v0 / a0, abs=1e-9)
    assert float(m.max_crush_m) == pytest.approx(v0**2 / (2 * a0), rel=1e-12)
    assert float(m.rebound_velocity_ms) == 0.0


def test_triangular_pulse_clip_and_short_pulse_asi():
    peak, width = 400.0, 0.020  # symmetric triangle: 0 -> 400 m/s^2 -> 0 over 20 ms
    tri = np.clip(peak * (1 - np.abs(T - 0.05) / (width / 2)), 0.0, None)
    # the level held continuously for 3 ms is where the triangle is 3 ms wide
    assert float(clip_deceleration(T, tri)) == pytest.approx(peak * (1 - 0.003 / width), rel=1e-9)
    box = np.where((T >= 0.05) & (T < 0.07), -150.0, 0.0)  # 20 ms of 150 m/s^2
    # the best 50 ms window holds all of it: mean 150 * 20 / 50 (trapezoid edges: 1e-3)
    assert float(asi_longitudinal(T, box)) == pytest.approx(150.0 * 0.4 / (12 * G), rel=1e-2)


@pytest.mark.parametrize("centre", [0.05, 0.05013, 0.05025, 0.05041])
def test_clip_of_a_triangle_is_exact_between_coarse_samples(centre):
    """On the default 0.5 ms grid the window's start runs between the samples: a triangle's
    clip is exact wherever its apex lies (starts on the samples only were off by up to
    slope x half the spacing: 0.5 % here)."""
    t = np.linspace(0.0, 0.3, 601)
    peak, width = 400.0, 0.020
    tri = np.clip(peak * (1 - np.abs(t - centre) / (width / 2)), 0.0, None)
    exact = peak * (1 - 0.003 / width)
    assert float(clip_deceleration(t, tri)) == pytest.approx(exact, rel=1e-12)
    plateau = np.where((t > 0.0501) & (t < 0.0602), 300.0, 0.0)  # 10 ms on the interpolant
    assert float(clip_deceleration(t, plateau)) == pytest.approx(300.0, rel=1e-12)


def test_rebound_and_time_to_stop_of_an_oscillation():
    w, v0 = 2 * np.pi / 0.2, 10.0  # undamped: v = v0 cos(w t), stops at a quarter period
    v = v0 * np.cos(w * T)
    x, a = v0 / w * np.sin(w * T), -v0 * w * np.sin(w * T)
    m = crash_metrics_from_histories(T, *as_masses(x, v, a))
    assert float(m.time_to_stop_s) == pytest.approx(0.05, abs=1e-8)
    assert float(m.rebound_velocity_ms) == pytest.approx(v0, rel=1e-9)
    assert float(m.max_crush_m) == pytest.approx(v0 / w, rel=1e-6)


def test_olc_is_nan_when_300_mm_are_not_reached():
    x, v, _ = constant_pulse(a0=2000.0, v0=5.0)  # stops after 6 mm of crush
    short = T <= 0.04
    olc = occupant_load_criterion(T[short], v[short], x[short])
    assert np.isnan(float(olc))


def test_metrics_are_batched():
    pulses = [constant_pulse(a0, 30.0) for a0 in (150.0, 200.0, 250.0)]
    stacked = [np.stack(arrays) for arrays in zip(*[as_masses(*p) for p in pulses])]
    batch = crash_metrics_from_histories(T, *stacked)
    for k, p in enumerate(pulses):
        one = crash_metrics_from_histories(T, *as_masses(*p))
        for name in CRASH_METRIC_NAMES:
            assert float(getattr(batch, name)[k]) == pytest.approx(
                float(getattr(one, name)), rel=1e-12
            )


def test_coarse_grid_is_rejected():
    with pytest.raises(ValueError, match="cannot resolve a 0.003 s window"):
        window_samples(0.3, 11, 0.003)
    with pytest.raises(ValueError, match="n_points"):
        jc.crash_metrics(jc.BaseModel(), 10.0, n_points=1)


def test_simulated_metrics_agree_with_the_peaks():
    """jc.crash_metrics on real crashes: the crush is M3's peak displacement, the occupant's
    3 ms clip lies below its peak deceleration, and a batch equals its lanes."""
    speeds = np.array([35.0, 65.0]) * KMH
    model = jc.ProposedModel()
    metrics = jc.crash_metrics(model, speeds, 2.5)
    p = jc.peaks(model, speeds, 2.5)
    np.testing.assert_allclose(metrics.max_crush_m, p.displacement_m[:, 2], rtol=1e-5)
    assert np.all(np.asarray(metrics.occupant_clip3ms_ms2) < np.asarray(p.deceleration_ms2[:, 3]))
    assert np.all(
        np.asarray(metrics.occupant_clip3ms_ms2) > 0.9 * np.asarray(p.deceleration_ms2[:, 3])
    )
    assert np.all(
        np.asarray(metrics.time_to_stop_s) <= np.asarray(p.displacement_time_s[:, 2]) + 1e-4
    )
    one = jc.crash_metrics(model, speeds[1], 2.5)
    d = one.to_dict()
    assert list(d) == list(CRASH_METRIC_NAMES)
    for name, value in d.items():
        assert value == pytest.approx(float(getattr(metrics, name)[1]), rel=1e-4, abs=1e-9)


@pytest.mark.parametrize("model", [jc.BaseModel(), jc.ProposedModel()], ids=lambda m: m.name)
def test_peaks_and_metrics_from_one_solve_agree_with_their_own_solves(model):
    """`jc.peaks_and_crash_metrics` (what `jaxcrash simulate` and `jaxcrash montecarlo` use)
    makes the steps of `jc.peaks`, so it gives its peaks; its metrics, read from the dense
    output of those steps, agree with those of `jc.crash_metrics` (a solve without the
    deceleration control) to the solver's accuracy."""
    speeds, volts = np.array([25.0, 80.0]) * KMH, np.array([2.5, 0.4])
    p, metrics = jc.peaks_and_crash_metrics(model, speeds, volts)
    p_alone = jc.peaks(model, speeds, volts)
    metrics_alone = jc.crash_metrics(model, speeds, volts)
    for field in ("displacement_m", "deceleration_ms2", "mr_energy_paper_J", "mr_work_J"):
        if getattr(p_alone, field) is not None:
            np.testing.assert_allclose(getattr(p, field), getattr(p_alone, field), rtol=1e-9)
    for stage, force in p_alone.force_N.items():
        np.testing.assert_allclose(p.force_N[stage], force, rtol=1e-9)
    np.testing.assert_allclose(p.deceleration_time_s, p_alone.deceleration_time_s, atol=1e-9)
    np.testing.assert_array_equal(p.status, 0)
    for name in CRASH_METRIC_NAMES:
        np.testing.assert_allclose(
            getattr(metrics, name), getattr(metrics_alone, name), rtol=1e-4, atol=1e-9
        )
    lone_p, lone_metrics = jc.peaks_and_crash_metrics(model, speeds[1], volts[1])
    np.testing.assert_allclose(lone_p.deceleration_ms2, p.deceleration_ms2[1], rtol=1e-4)
    assert lone_metrics.asi == pytest.approx(float(metrics.asi[1]), rel=1e-4)


def test_metrics_from_the_dense_output_agree_with_a_fine_grid():
    """The metrics on the default 0.5 ms grid, read from the dense output of the solver's own
    steps, are within 1e-4 of the same definitions on histories 0.05 ms apart that the steps
    land on, at tight tolerances (the grid's accuracy bound, docs/model.md)."""
    model = jc.ProposedModel()
    speeds, volts = np.array([20.0, 45.0, 100.0]) * KMH, np.array([2.5, 0.0, 1.2])
    tight = jc.SolverSettings(rtol=1e-9, atol=1e-11)
    fine = jc.simulate(model, speeds, volts, n_points=6001, settings=tight)
    windows = tuple(window_samples(0.3, 6001, w) for w in (0.003, 0.05))
    reference = crash_metrics_from_histories(fine.t, fine.x, fine.v, fine.a, windows)
    _, metrics = jc.peaks_and_crash_metrics(model, speeds, volts)
    for name in CRASH_METRIC_NAMES:
        np.testing.assert_allclose(
            getattr(metrics, name),
            getattr(reference, name),
            rtol=1e-4,
            atol=1e-9,
            err_msg=name,
        )
