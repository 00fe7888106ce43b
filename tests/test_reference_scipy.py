"""jaxcrash peaks against the independent scipy oracle (`reference.solve_reference`).

Tolerances:

- every peak value (displacements, decelerations, stage forces, the paper's MR energy, the MR
  net work): relative error < 1e-4, the error taken relative to max(|reference|, floor), with
  floors far below the typical magnitude (1e-6 m, 1e-3 m/s^2, 1 N, 1 J). The floor only matters
  for the MR net work `mr_work_J`, which is a small difference of large energies (a few J to a
  few hundred J, against an MR energy of 1e4-1e5 J); a 1 J floor keeps a near-zero value from
  turning a negligible absolute error into a large relative one.
- peak times: |dt| < 1e-4 s, checked only where the peak is well-defined: not on the boundary
  of [0, t_end] (M1's deceleration peak is at t = 0), and where shifting the time by 1e-4 s
  lowers the observable by more than 1e-8 relative (the reference's `sharpness`); on a flatter
  peak a value error at the solver's tolerance level moves the argmax by more than 1e-4 s
  without the peak value being wrong.

Cases are batched: each group below is one batched `jc.peaks` call (speed, voltage and, for the
parameter groups, model parameters with a leading (N,) axis), plus a few scalar calls, so that
both the batch and the single-scenario path are compared.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

import jaxcrash as jc
import reference as R

VALUE_RTOL = 1e-4
TIME_TOL_S = 1e-4
SHARPNESS_MIN = 1e-8
FLOOR = {
    "displacement_m": 1e-6,
    "deceleration_ms2": 1e-3,
    "force_N": 1.0,
    "mr_energy_paper_J": 1.0,
    "mr_work_J": 1.0,
}

PARAM_SET_A = {"absorber.c3": 30000.0, "vehicle.M4": 95.0}
PARAM_SET_B = {"mr.c1b": 5e6}
PARAM_SET_C = {"vehicle.c1b": 1.5e6}

# group name -> (model, [(speed km/h, voltage V, params), ...], preenergised, batched)
GROUPS = {
    "base-speeds": ("base", [(s, 0.0, {}) for s in (20, 35, 56, 85, 100)], False, True),
    "base-params": ("base", [(56, 0.0, PARAM_SET_C), (85, 0.0, {"vehicle.M4": 95.0})], False, True),
    "base-scalar-params": ("base", [(100, 0.0, PARAM_SET_C)], False, False),
    "proposed-2.5V-speeds": (
        "proposed",
        [(s, 2.5, {}) for s in (20, 35, 56, 85, 100)],
        False,
        True,
    ),
    "proposed-voltages": (
        "proposed",
        [(56, 0.0, {}), (56, 1.0, {}), (20, 0.0, {}), (100, 1.0, {})],
        False,
        True,
    ),
    "proposed-params": (
        "proposed",
        [(56, 2.5, PARAM_SET_A), (35, 1.0, PARAM_SET_B), (85, 0.0, PARAM_SET_C)],
        False,
        True,
    ),
    "proposed-scalar-params": ("proposed", [(85, 2.5, PARAM_SET_A)], False, False),
    "proposed-preenergised": ("proposed", [(56, 1.0, {})], True, False),
}

CASES = [(g, i) for g, (_, lanes, _, _) in GROUPS.items() for i in range(len(lanes))]


def _batched_model(model_name, lanes):
    """A model whose changed parameters carry a leading (N,) axis (defaults elsewhere)."""
    model = jc.BaseModel() if model_name == "base" else jc.ProposedModel()
    keys = sorted({k for _, _, p in lanes for k in p})
    if not keys:
        return model
    defaults = {}
    for key in keys:
        group, _, name = key.partition(".")
        defaults[key] = {
            "vehicle": R.DEFAULT_VEHICLE,
            "mr": R.DEFAULT_MR,
            "absorber": R.DEFAULT_ABSORBER,
        }[group][name]
    changes = {k: np.array([p.get(k, defaults[k]) for _, _, p in lanes]) for k in keys}
    return model.with_params(changes)


@functools.lru_cache(maxsize=None)
def jax_group(group):
    """Per-lane `to_dict()` results of the group's jaxcrash call(s)."""
    model_name, lanes, pre, batched = GROUPS[group]
    if batched:
        model = _batched_model(model_name, lanes)
        speeds = np.array([R.kmh(s) for s, _, _ in lanes])
        volts = np.array([v for _, v, _ in lanes])
        p = jc.peaks(model, speeds, volts, t_end=0.3, preenergised=pre)
        assert p.batch_shape == (len(lanes),)
        d = p.to_dict()
        out = []
        for i in range(len(lanes)):
            lane = {
                k: (d[k][i] if not isinstance(d[k], dict) else {n: x[i] for n, x in d[k].items()})
                for k in d
            }
            out.append(lane)
        return out
    out = []
    for s, v, params in lanes:
        model = jc.BaseModel() if model_name == "base" else jc.ProposedModel()
        if params:
            model = model.with_params(params)
        out.append(jc.peaks(model, R.kmh(s), v, t_end=0.3, preenergised=pre).to_dict())
    return out


def _rel(a, b, floor):
    return abs(a - b) / max(abs(b), floor)


def compare_peaks(got, ref, case, model_name):
    """Compare one lane; record the errors; return a list of failure messages."""
    failures = []

    def value(quantity, label, a, b):
        err = _rel(a, b, FLOOR[quantity])
        R.record_error(f"{model_name}: {label} (rel)", err, case)
        if not np.isfinite(a) or err >= VALUE_RTOL:
            failures.append(f"{label}: jaxcrash {a!r} vs reference {b!r} (rel err {err:.3e})")

    def time(label, a, b, sharp):
        if sharp <= SHARPNESS_MIN:
            return  # boundary or flat peak: time not well-defined at 1e-4 s
        err = abs(a - b)
        R.record_error(f"{model_name}: {label} (abs s)", err, case)
        if not np.isfinite(a) or err >= TIME_TOL_S:
            failures.append(
                f"{label}: jaxcrash t={a!r} vs reference t={b!r} (|dt| {err:.3e} s, "
                f"sharpness {sharp:.2e})"
            )

    for i in range(4):
        value("displacement_m", f"displacement x{i + 1}", got["displacement_m"][i],
              ref["displacement_m"][i])
        time(f"displacement time x{i + 1}", got["displacement_time_s"][i],
             ref["displacement_time_s"][i], ref["sharpness"]["displacement"][i])
        value("deceleration_ms2", f"deceleration M{i + 1}", got["deceleration_ms2"][i],
              ref["deceleration_ms2"][i])
        time(f"deceleration time M{i + 1}", got["deceleration_time_s"][i],
             ref["deceleration_time_s"][i], ref["sharpness"]["deceleration"][i])
    assert set(got["force_N"]) == set(ref["force_N"]), (got["force_N"].keys(), ref["force_N"])
    for name in ref["force_N"]:
        value("force_N", f"force {name}", got["force_N"][name], ref["force_N"][name])
        time(f"force time {name}", got["force_time_s"][name], ref["force_time_s"][name],
             ref["sharpness"]["force"][name])
    if model_name == "proposed":
        value("mr_energy_paper_J", "mr_energy_paper_J", got["mr_energy_paper_J"],
              ref["mr_energy_paper_J"])
        value("mr_work_J", "mr_work_J", got["mr_work_J"], ref["mr_work_J"])
    else:
        assert "mr_energy_paper_J" not in got and "mr_work_J" not in got
    return failures


@pytest.mark.parametrize("group,lane", CASES, ids=[f"{g}-{i}" for g, i in CASES])
def test_peaks_match_reference(group, lane):
    model_name, lanes, pre, _ = GROUPS[group]
    speed_kmh, voltage, params = lanes[lane]
    got = jax_group(group)[lane]
    assert got["status"] == 0
    ref = R.solve_reference(
        model_name, R.kmh(speed_kmh), voltage, t_end=0.3, params=params, preenergised=pre
    )
    case = f"{group}: {speed_kmh} km/h, {voltage} V, {params or 'defaults'}" + (
        ", preenergised" if pre else ""
    )
    failures = compare_peaks(got, ref, case, model_name)
    assert not failures, f"{case}:\n  " + "\n  ".join(failures)


def test_preenergised_differs_from_cold_start():
    """The preenergised comparison is not vacuous: u(0) = V changes the MR peaks."""
    cold = R.solve_reference("proposed", R.kmh(56), 1.0, preenergised=False)
    hot = R.solve_reference("proposed", R.kmh(56), 1.0, preenergised=True)
    assert abs(hot["force_N"]["mr"] / cold["force_N"]["mr"] - 1.0) > 1e-3
    got = jax_group("proposed-preenergised")[0]
    assert abs(got["force_N"]["mr"] - hot["force_N"]["mr"]) < abs(
        got["force_N"]["mr"] - cold["force_N"]["mr"]
    )


# The hardest single scenarios of the dense peak cubic on a fine grid (base model every 5 km/h,
# proposed model every 10 km/h at 0-2.5 V), and two ordinary ones.
DENSE_CASES = [
    ("base", 20, 0.0),
    ("base", 40, 0.0),
    ("base", 100, 0.0),
    ("proposed", 20, 2.5),
    ("proposed", 40, 2.5),
    ("proposed", 56, 0.0),
]


@pytest.mark.parametrize("model_name,speed_kmh,voltage", DENSE_CASES)
def test_dense_peak_interpolation_matches_reference(model_name, speed_kmh, voltage):
    """Peaks on the dense output's cubic, without the deceleration control, of a scenario
    alone (its own, largest steps), against the reference: every peak within 1e-4."""
    settings = jc.SolverSettings(peak_interpolation="dense", deceleration_tolerance=None)
    model = jc.BaseModel() if model_name == "base" else jc.ProposedModel()
    got = jc.peaks(model, R.kmh(speed_kmh), voltage, settings=settings).to_dict()
    ref = R.solve_reference(model_name, R.kmh(speed_kmh), voltage, t_end=0.3)
    case = f"dense cubic: {model_name}, {speed_kmh} km/h, {voltage} V"
    failures = compare_peaks(got, ref, case, model_name)
    assert not failures, f"{case}:\n  " + "\n  ".join(failures)
