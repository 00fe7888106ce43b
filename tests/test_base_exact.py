"""The base model is linear: compare jaxcrash with its exact solution exp(A t) y0.

- `jc.simulate` at its saved times: x relative to max |x|, v relative to V0, tolerance 1e-6.
  The accelerations are checked too, relative to max |a|, but only to 1e-4: a = A y multiplies
  the small error of the velocity difference v1 - v2 by c1b / M2 ~ 1.1e4 1/s (the stiff bumper
  coupling), so the engine at its default rtol 1e-6 gives a ~ 1e-5 relative error there.
- `jc.peaks` displacement (and deceleration) peaks against a fine-grid + bounded-refine maximum
  of the exact solution (`reference.base_exact_peaks`): values to the project's requirement,
  1e-4 relative (the engine's default tolerances give up to ~4e-5 for the occupant's
  deceleration of a small batch), times to 1e-4 s.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference as R

import jaxcrash as jc

SPEEDS_KMH = (20.0, 56.0, 100.0)
STATE_TOL = 1e-6
ACC_TOL = 1e-4
PEAK_RTOL = 1e-4
TIME_TOL_S = 1e-4


@pytest.fixture(scope="module")
def batched_trajectory():
    speeds = np.array([R.kmh(s) for s in SPEEDS_KMH])
    return jc.simulate(jc.BaseModel(), speeds, 0.0, t_end=0.3, n_points=601)


@pytest.mark.parametrize("lane", range(len(SPEEDS_KMH)), ids=[f"{s:g}kmh" for s in SPEEDS_KMH])
def test_simulate_matches_matrix_exponential(batched_trajectory, lane):
    tr = batched_trajectory
    v0 = R.kmh(SPEEDS_KMH[lane])
    assert int(np.asarray(tr.status)[lane]) == 0
    t = np.asarray(tr.t)[lane]
    np.testing.assert_allclose(t, np.linspace(0.0, 0.3, 601), rtol=0, atol=1e-15)
    exact = R.base_exact(v0, t)
    x, v, a = (np.asarray(f)[lane] for f in (tr.x, tr.v, tr.a))
    a_exact = (R.base_matrix() @ exact.T).T[:, 4:8]
    x_err = np.max(np.abs(x - exact[:, :4])) / np.max(np.abs(exact[:, :4]))
    v_err = np.max(np.abs(v - exact[:, 4:])) / v0
    a_err = np.max(np.abs(a - a_exact)) / np.max(np.abs(a_exact))
    case = f"base simulate {SPEEDS_KMH[lane]:g} km/h"
    R.record_error("base exact: simulate x (rel to max|x|)", x_err, case)
    R.record_error("base exact: simulate v (rel to V0)", v_err, case)
    R.record_error("base exact: simulate a (rel to max|a|)", a_err, case)
    assert x_err < STATE_TOL, x_err
    assert v_err < STATE_TOL, v_err
    assert a_err < ACC_TOL, a_err


def test_simulate_scalar_with_changed_params():
    params = {"vehicle.c1b": 1.5e6, "vehicle.M4": 95.0}
    v0 = R.kmh(85.0)
    tr = jc.simulate(jc.BaseModel().with_params(params), v0, 0.0, t_end=0.3, n_points=301)
    t = np.asarray(tr.t)
    exact = R.base_exact(v0, t, params)
    x_err = np.max(np.abs(np.asarray(tr.x) - exact[:, :4])) / np.max(np.abs(exact[:, :4]))
    v_err = np.max(np.abs(np.asarray(tr.v) - exact[:, 4:])) / v0
    case = f"base simulate 85 km/h {params}"
    R.record_error("base exact: simulate x (rel to max|x|)", x_err, case)
    R.record_error("base exact: simulate v (rel to V0)", v_err, case)
    assert x_err < STATE_TOL, x_err
    assert v_err < STATE_TOL, v_err


def test_peaks_match_exact_maximum():
    speeds = np.array([R.kmh(s) for s in SPEEDS_KMH])
    p = jc.peaks(jc.BaseModel(), speeds, 0.0, t_end=0.3)
    disp, disp_t = np.asarray(p.displacement_m), np.asarray(p.displacement_time_s)
    dec, dec_t = np.asarray(p.deceleration_ms2), np.asarray(p.deceleration_time_s)
    failures = []
    for lane, s in enumerate(SPEEDS_KMH):
        ex = R.base_exact_peaks(R.kmh(s), t_end=0.3)
        case = f"base peaks {s:g} km/h"
        for i in range(4):
            for label, got, want, got_t, want_t, sharp in (
                ("displacement", disp[lane, i], ex["displacement_m"][i], disp_t[lane, i],
                 ex["displacement_time_s"][i], ex["sharpness"]["displacement"][i]),
                ("deceleration", dec[lane, i], ex["deceleration_ms2"][i], dec_t[lane, i],
                 ex["deceleration_time_s"][i], ex["sharpness"]["deceleration"][i]),
            ):
                err = abs(got - want) / abs(want)
                R.record_error(f"base exact: peak {label} (rel)", err, case)
                if not err < PEAK_RTOL:
                    failures.append(f"{case} {label} M{i + 1}: {got!r} vs exact {want!r}")
                if sharp > 1e-8:  # not on the boundary and not flat
                    dt = abs(got_t - want_t)
                    R.record_error(f"base exact: peak {label} time (abs s)", dt, case)
                    if not dt < TIME_TOL_S:
                        failures.append(
                            f"{case} {label} time M{i + 1}: {got_t!r} vs exact {want_t!r}"
                        )
        # M1's deceleration peak is at t = 0 (the bumper damper acts at full speed at once)
        assert dec_t[lane, 0] == 0.0
        assert dec[lane, 0] == pytest.approx(R.DEFAULT_VEHICLE["c"] * R.kmh(s) / 350.0,
                                             rel=1e-12)
    assert not failures, "\n".join(failures)
