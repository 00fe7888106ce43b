"""Peak location inside solver steps, against exact solutions."""

import diffrax as dfx
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcrash._engine.tracking import (
    PeakTracking,
    end_slopes_of_four_point_cubic,
    hermite_maximum,
    tracked_result,
)


def test_hermite_maximum_is_exact_for_cubics():
    # p(t) = -(t - 0.3)^2 (t + 1) on [0, 1]: a cubic, so its Hermite interpolant is itself.
    p = lambda t: -((t - 0.3) ** 2) * (t + 1)
    dp = lambda t: -2 * (t - 0.3) * (t + 1) - (t - 0.3) ** 2
    value, time = hermite_maximum(0.0, 1.0, p(0.0), dp(0.0), p(1.0), dp(1.0))
    ts = np.linspace(0, 1, 2_000_001)
    assert float(value) == pytest.approx(p(ts).max(), abs=1e-12)
    assert float(time) == pytest.approx(ts[p(ts).argmax()], abs=1e-6)


def test_hermite_maximum_takes_the_larger_end_when_monotone():
    value, time = hermite_maximum(2.0, 3.0, jnp.array([1.0, 5.0]), jnp.array([1.0, -1.0]),
                                  jnp.array([2.0, 4.0]), jnp.array([1.0, -1.0]))
    np.testing.assert_allclose(value, [2.0, 5.0])
    np.testing.assert_allclose(time, [3.0, 2.0])


@pytest.mark.parametrize("interpolation", ["hermite", "dense"])
def test_tracked_peaks_of_an_oscillator_match_the_exact_solution(interpolation):
    # x'' = -w^2 x with x(0) = 0, v(0) = 1: x = sin(w t)/w peaks at t = pi/(2w);
    # the acceleration -w sin(w t) has its maximum w at t = 3 pi/(2w). "dense": the cubic
    # through four values on Tsit5's own dense output (the generic path, no fixed weights).
    w = 7.0
    vf = lambda t, y, args: jnp.stack([y[1], -w**2 * y[0]])
    observe = lambda t, y, args: jnp.stack([y[0], -(w**2) * y[0]])
    energy = lambda t, y, args: 0.5 * y[1] ** 2 + 0.5 * w**2 * y[0] ** 2
    solver = PeakTracking(
        dfx.Tsit5(), observe=observe, invariant=energy, interpolation=interpolation
    )
    sol = dfx.diffeqsolve(
        dfx.ODETerm(vf), solver, 0.0, 1.0, 0.05, jnp.array([0.0, 1.0]),
        saveat=dfx.SaveAt(t1=True, solver_state=True),
        stepsize_controller=dfx.PIDController(rtol=1e-9, atol=1e-12),
    )
    tracked = tracked_result(sol)
    np.testing.assert_allclose(tracked.value, [1 / w, w], rtol=1e-8)
    np.testing.assert_allclose(tracked.time, [np.pi / (2 * w), 3 * np.pi / (2 * w)], atol=1e-6)
    assert float(tracked.invariant_drift) < 1e-8
    # the steps are far coarser than the peak-time accuracy: the maxima are located inside steps
    assert int(sol.stats["num_accepted_steps"]) < 200


def test_four_point_cubic_slopes_reproduce_a_cubic():
    p = lambda t: 2.0 - 3.0 * t + 0.5 * t**2 + 4.0 * t**3
    dp = lambda t: -3.0 + t + 12.0 * t**2
    t0, h = 0.2, 0.3
    d0, d1 = end_slopes_of_four_point_cubic(
        h, p(t0), p(t0 + h / 3), p(t0 + 2 * h / 3), p(t0 + h)
    )
    assert float(d0) == pytest.approx(dp(t0), rel=1e-12)
    assert float(d1) == pytest.approx(dp(t0 + h), rel=1e-12)


def test_unknown_interpolation_is_rejected():
    with pytest.raises(ValueError, match="interpolation 'quintic' is invalid"):
        PeakTracking(dfx.Tsit5(), observe=None, invariant=None, interpolation="quintic")


def test_the_package_exports_the_tracker_on_first_use():
    """`jaxcrash.PeakTracking` is imported when first asked for (it imports diffrax); any
    other unknown name is an AttributeError."""
    import jaxcrash

    assert jaxcrash.PeakTracking is PeakTracking
    with pytest.raises(AttributeError, match="no attribute 'PeakTrackers'"):
        jaxcrash.PeakTrackers  # noqa: B018
