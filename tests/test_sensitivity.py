"""Local sensitivities: AD gradients of hard peaks and crash metrics against central finite
differences of the simulator, elasticities, and the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash.cli import main
from jaxcrash.studies.metrics import metric_function
from jaxcrash.studies.sensitivity.run import sensitivity

KMH = 1.0 / 3.6
TIGHT = jc.SolverSettings(rtol=1e-9, atol=1e-11)  # finite differences need a smooth simulator


@pytest.mark.parametrize(
    "metric,params",
    [
        ("deceleration_ms2_M4", ("absorber.c3", "vehicle.M4", "mr.c1b")),
        ("force_N_spring", ("absorber.k2", "vehicle.c")),
        ("mr_energy_paper_J", ("mr.c1b", "vehicle.M2")),
        ("max_crush_m", ("vehicle.c", "vehicle.M3")),
        ("olc_ms2", ("vehicle.k",)),
        ("occupant_clip3ms_ms2", ("vehicle.c",)),
    ],
)
def test_gradient_matches_central_differences(metric, params):
    model, speed, voltage = jc.ProposedModel(), 56 * KMH, 2.5
    result = sensitivity(model, speed, voltage, metric, settings=TIGHT)
    f = metric_function(metric, model)
    for name in params:
        value = float(model.params()[name])
        h = 1e-5 * value
        plus = float(f(model.with_params({name: value + h}), speed, voltage, TIGHT))
        minus = float(f(model.with_params({name: value - h}), speed, voltage, TIGHT))
        fd = (plus - minus) / (2 * h)
        ad = result["gradient"][name]
        bound = 2e-4 * abs(fd) + 1e-6 * abs(result["value"]) / value
        assert abs(ad - fd) <= bound, (metric, name, ad, fd)
        assert result["elasticity"][name] == pytest.approx(ad * value / result["value"], rel=1e-12)


def test_refined_crush_equals_the_located_peak():
    """max_crush_m is located between the saved samples: it equals the body's (M3) located
    peak displacement of `peaks`, not the largest sample."""
    model, speed = jc.ProposedModel(), 56 * KMH
    crush = float(jc.crash_metrics(model, speed, 2.5, settings=TIGHT).max_crush_m)
    located = float(jc.peaks(model, speed, 2.5, settings=TIGHT).displacement_m[2])
    assert crush == pytest.approx(located, abs=1e-9)


def test_batched_crash_metric_gradients_are_per_lane():
    """Reverse mode through a batch of crash metrics gives every lane its own gradient (once
    lost in some lanes: XLA recomputed the max candidates with another rounding, see
    `_crash_metrics._max_by_index`); checked against central differences of the batch."""
    import jax
    import jax.numpy as jnp

    model, speeds = jc.ProposedModel(), jnp.array([14.0, 15.0, 16.0, 17.0])
    masses = jnp.array([70.0, 80.0, 90.0, 100.0])

    def crush(m4):
        return jc.crash_metrics(model.with_params({"vehicle.M4": m4}), speeds, 2.5).max_crush_m

    grads = jax.grad(lambda m4: jnp.sum(crush(m4)))(masses)
    fd = (np.asarray(crush(masses + 1e-3)) - np.asarray(crush(masses - 1e-3))) / 2e-3
    np.testing.assert_allclose(np.asarray(grads), fd, rtol=2e-3)


def test_elasticities_sorted_and_every_parameter_present():
    model = jc.ProposedModel()
    result = sensitivity(model, 35 * KMH, 2.5, "displacement_m_M4")
    names = [k for k, v in model.params().items() if not isinstance(v, float)]
    assert set(result["gradient"]) == set(names)
    magnitudes = [abs(v) for v in result["elasticity"].values()]
    assert magnitudes == sorted(magnitudes, reverse=True)


def test_cli_json_and_bad_metric(tmp_path, capsys):
    png = tmp_path / "tornado.png"
    assert (
        main(
            [
                "sensitivity",
                "--model",
                "base",
                "--speed-kmh",
                "56",
                "--metric",
                "deceleration_ms2_M4",
                "--json",
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    out = json.loads(capsys.readouterr().out)
    assert list(out) == ["metric", "value", "gradient", "elasticity"]
    direct = jc.peaks(jc.BaseModel(), 56 * KMH)
    assert out["value"] == pytest.approx(float(direct.deceleration_ms2[3]), rel=1e-12)
    assert png.stat().st_size > 10_000
    assert main(["sensitivity", "--speed-kmh", "56", "--metric", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "metric 'nope' is not a metric" in err
    assert np.isfinite(out["elasticity"]["vehicle.c"])


@pytest.mark.parametrize("model", [jc.BaseModel(), jc.ProposedModel()], ids=lambda m: m.name)
def test_reverse_mode_stacks_the_state_cotangents_instead_of_padding_them(model):
    # The reverse pass of the right-hand side, the observables and the energy, as the engine
    # evaluates them over lanes. Reading a state entry by indexing transposes into a padding
    # of the whole (state, lanes) array: one per entry read, which made gradients cost many
    # times the forward pass (docs/decisions/0008-state-rows.md). Read through jnp.unstack, the
    # cotangents are stacked once. One padding remains: the accelerations' slice of the
    # right-hand side.
    import re

    import jax
    import jax.numpy as jnp

    from jaxcrash._engine import lanes as _lanes

    lanes = 3
    y = jnp.ones((model.state_size, lanes))
    args = (model, jnp.ones(lanes))

    def total(y):
        return sum(
            jnp.sum(f(0.0, y, args)) for f in (_lanes.vector_field, _lanes.observe, _lanes.energy)
        )

    text = str(jax.make_jaxpr(jax.grad(total))(y))
    assert len(re.findall(r"\bpad\[", text)) <= 1
    assert "unstack" in text
