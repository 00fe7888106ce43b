"""Peak bumper force against the paper's Table 6.

At impact every mass moves at V0 and nothing is compressed, so the bumper force of one absorber
system, (c v1 + k x1)/2, is c V0 / 2 at t = 0 and only decreases afterwards: the peak is
c V0 / 2, reached at t = 0, in both models (the MR absorber does not change it).
Table 6: 100.24 / 128.88 / 186.16 / 243.44 kN at 35 / 45 / 65 / 85 km/h.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference as R

import jaxcrash as jc

TABLE6_KMH = (35.0, 45.0, 65.0, 85.0)
TABLE6_KN = (100.24, 128.88, 186.16, 243.44)
C = R.DEFAULT_VEHICLE["c"]


def test_table6_formula_itself():
    """The closed form c V0 / 2 reproduces the printed table (guards the test's own numbers)."""
    for s, kn in zip(TABLE6_KMH, TABLE6_KN):
        assert round(C * R.kmh(s) / 2.0 / 1e3, 2) == pytest.approx(kn, abs=1e-9)


@pytest.mark.parametrize(
    "model,voltage",
    [(jc.ProposedModel(), 2.5), (jc.BaseModel(), 0.0)],
    ids=["proposed-2.5V", "base"],
)
def test_peak_bumper_force_table6(model, voltage):
    speeds = np.array([R.kmh(s) for s in TABLE6_KMH])
    p = jc.peaks(model, speeds, voltage, t_end=0.3)
    assert np.all(np.asarray(p.status) == 0)
    force = np.asarray(p.force_N["bumper"])
    for lane, (s, kn) in enumerate(zip(TABLE6_KMH, TABLE6_KN)):
        expected = C * R.kmh(s) / 2.0
        R.record_error("published: bumper force vs c V0/2 (rel)",
                       abs(force[lane] / expected - 1.0), f"{type(model).__name__} {s:g} km/h")
        assert force[lane] == pytest.approx(expected, rel=1e-12)
        assert round(force[lane] / 1e3, 2) == pytest.approx(kn, abs=1e-9)
    # the peak is at t = 0: M1's deceleration peak (driven by the same bumper) is at t = 0 and
    # the reference bumper force peak is at t = 0
    assert np.all(np.asarray(p.deceleration_time_s)[:, 0] == 0.0)
    model_name = "proposed" if isinstance(model, jc.ProposedModel) else "base"
    ref = R.solve_reference(model_name, R.kmh(TABLE6_KMH[0]), voltage)
    assert ref["force_time_s"]["bumper"] == 0.0
    assert ref["force_N"]["bumper"] == pytest.approx(C * R.kmh(TABLE6_KMH[0]) / 2.0, rel=1e-12)


def test_peak_bumper_force_at_t0_in_trajectory():
    """In the time history the bumper force starts at c V0 / 2 and never exceeds it."""
    v0 = R.kmh(65.0)
    tr = jc.simulate(jc.ProposedModel(), v0, 2.5, t_end=0.3, n_points=601)
    f = np.asarray(tr.force_N["bumper"])
    assert f[0] == pytest.approx(C * v0 / 2.0, rel=1e-12)
    assert np.max(np.abs(f)) == pytest.approx(f[0], rel=1e-12)
