"""Running maxima of observables, located inside every accepted solver step.

`PeakTracking` wraps any diffrax solver. After each accepted step [t0, t1] it fits a cubic
through the observables over the step and keeps the largest value found so far and when it
occurred. The cubic is, by `interpolation`:

- `"hermite"` (default): the Hermite cubic through the observables and their exact time
  derivatives at both ends (a Jacobian-vector product along the vector field);
- `"dense"`: the cubic through the observables at t0, t0 + h/3, t0 + 2h/3 and t1, the inner
  two evaluated on the solver's dense output. No derivatives: in a stiff problem the exact
  end slopes carry the state's small off-manifold error multiplied by the stiff eigenvalues,
  which the dense output's values do not.

Because diffrax keeps a solver's state only across accepted steps, the maxima describe the
accepted trajectory; memory is O(1) per lane, whatever the number of steps, so thousands of
lanes can be tracked at once. The largest drift of an invariant (for the crash models: total
energy) is tracked alongside.

Read the result from `diffeqsolve(..., saveat=SaveAt(t1=True, solver_state=True))` with
`tracked_result(solution)`.
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp

from jaxcrash._model.outputs import INTERPOLATIONS, TrackedMaxima


def _cubic(h, p0, d0, p1, d1):
    """Coefficients of the Hermite cubic p(s) = p0 + s hd0 + s^2 c2 + s^3 c3, s in [0, 1]."""
    hd0, hd1 = h * d0, h * d1
    c2 = 3.0 * (p1 - p0) - 2.0 * hd0 - hd1
    c3 = 2.0 * (p0 - p1) + hd0 + hd1
    return hd0, c2, c3


def hermite_location(h, p0, d0, p1, d1):
    """Where in [0, 1] (as a fraction of the step h) the Hermite cubic is largest: an end, or
    its local maximum where that lies inside (the other critical point is a minimum).
    Elementwise; not meant to be differentiated (see `hermite_maximum`)."""
    hd0, c2, c3 = _cubic(h, p0, d0, p1, d1)
    # p'(s) = a s^2 + b s + c; the local maximum is its root where p'' = 2 a s + b < 0:
    # s = (-b - r) / (2 a) = 2 c / (r - b), r = sqrt(disc), taking whichever form has no
    # cancellation. One square root and one division, each used once, so that XLA fuses the
    # whole location into one loop over the elements.
    a, b, c = 3.0 * c3, 2.0 * c2, hd0
    disc = b * b - 4.0 * a * c
    w = jnp.sqrt(jnp.where(disc > 0, disc, 0.0)) + jnp.abs(b)  # r + |b|
    negative_b = b < 0
    num = jnp.where(negative_b, 2.0 * c, -w)
    den = jnp.where(negative_b, w, 2.0 * a)
    s = num / jnp.where(den != 0, den, 1.0)
    inside = (disc >= 0) & (den != 0) & (s > 0) & (s < 1)
    s = jnp.where(inside, s, 0.0)
    candidate = p0 + s * (hd0 + s * (c2 + s * c3))
    s_best = jnp.where(p1 > p0, 1.0, 0.0)
    return jnp.where(inside & (candidate > jnp.maximum(p0, p1)), s, s_best)


def end_slopes_of_four_point_cubic(h, p0, p_third, p_two_thirds, p1):
    """Slopes at both ends of the cubic through p0, p_third, p_two_thirds, p1 at t0, t0 + h/3,
    t0 + 2h/3, t0 + h (the Hermite cubic with these slopes is that cubic)."""
    d0 = (-11.0 * p0 + 18.0 * p_third - 9.0 * p_two_thirds + 2.0 * p1) / (2.0 * h)
    d1 = (-2.0 * p0 + 9.0 * p_third - 18.0 * p_two_thirds + 11.0 * p1) / (2.0 * h)
    return d0, d1


def hermite_maximum(t0, t1, p0, d0, p1, d1, locate=hermite_location):
    """Maximum over [t0, t1] of the cubic Hermite interpolant of values p and slopes d.

    Elementwise over the trailing arrays. Returns (value, time). `locate(h, p0, d0, p1, d1)`
    finds where the maximum is (default `hermite_location`; the tracker passes a row-by-row
    version of it).

    Derivatives are exact and cheap: the location is found without differentiating; the
    value's derivative at an interior maximum needs none (p'(s) = 0 there), and the time's is
    the implicit-function derivative of the root, ds = -dp'(s) / p''(s).
    """
    h = t1 - t0
    s = jax.lax.stop_gradient(locate(*jax.lax.stop_gradient((h, p0, d0, p1, d1))))
    hd0, c2, c3 = _cubic(h, p0, d0, p1, d1)
    value = p0 + s * (hd0 + s * (c2 + s * c3))
    slope = hd0 + s * (2.0 * c2 + 3.0 * c3 * s)  # p'(s): zero at an interior maximum
    curvature = jax.lax.stop_gradient(2.0 * c2 + 6.0 * c3 * s)
    interior = (s > 0) & (s < 1) & (curvature < 0)
    shift = (slope - jax.lax.stop_gradient(slope)) / jnp.where(interior, curvature, 1.0)
    return value, t0 + h * (s - jnp.where(interior, shift, 0.0))


ROW_BY_ROW_SIZE = 16_384  # observables x lanes from which maxima are located row by row


class PeakTracking(dfx.AbstractAdaptiveSolver, dfx.AbstractWrappedSolver):
    """Wrap `solver` so that the maxima of `observe(t, y, args)` (a 1-D array) over the accepted
    trajectory, and the largest drift of `invariant(t, y, args)` (a scalar), are tracked.

    **Arguments:**

    - `solver`: the diffrax solver that makes the steps.
    - `observe`: function `(t, y, args) -> array (Q,)`, smooth in `y`.
    - `invariant`: function `(t, y, args) -> scalar`, expected constant along the solution.
    - `interpolation`: `"hermite"` (default) or `"dense"`, the cubic fitted in each step (see
      the module doc).
    """

    solver: dfx.AbstractSolver
    observe: Callable = eqx.field(static=True)
    invariant: Callable = eqx.field(static=True)
    interpolation: str = eqx.field(static=True, default="hermite")

    def __check_init__(self):
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"interpolation {self.interpolation!r} is invalid: allowed are "
                f"{', '.join(map(repr, INTERPOLATIONS))}"
            )

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # pyright: ignore
        return self.solver.interpolation_cls

    @property
    def term_compatible_contr_kwargs(self):
        return self.solver.term_compatible_contr_kwargs

    @property
    def root_finder(self):
        """The wrapped implicit solver's root finder (diffrax reads it; set its tolerances
        explicitly before wrapping, see `jaxcrash.SolverSettings`)."""
        return self.solver.root_finder

    def order(self, terms):
        return self.solver.order(terms)

    def strong_order(self, terms):
        return self.solver.strong_order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def _observe_with_rate(self, terms, t, y, args, rate_of_y=None):
        if rate_of_y is None:
            rate_of_y = self.solver.func(terms, t, y, args)
        return jax.jvp(lambda yy: self.observe(t, yy, args), (y,), (rate_of_y,))

    def _dense_state(self, t0, t1, dense_info, fraction: float):
        """The state at t0 + fraction (t1 - t0) on the wrapped solver's dense output."""
        interpolation = self.solver.interpolation_cls(t0=t0, t1=t1, **dense_info)
        at_fraction = getattr(interpolation, "at_fraction", None)  # fixed weights, if offered
        if at_fraction is not None:
            return at_fraction(fraction)
        return interpolation.evaluate(t0 + fraction * (t1 - t0))

    def init(self, terms, t0, t1, y0, args):
        inner = self.solver.init(terms, t0, t1, y0, args)
        q0, dq0 = self._observe_with_rate(terms, t0, y0, args)
        start = self.invariant(t0, y0, args)
        tracked = TrackedMaxima(
            previous=q0,
            previous_rate=dq0,
            value=q0,
            time=jnp.full_like(q0, t0),
            invariant_start=start,
            invariant_drift=jnp.zeros_like(start),
        )
        return inner, tracked

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        inner, tracked = solver_state
        y1, y_error, dense_info, inner, result = self.solver.step(
            terms, t0, t1, y0, args, inner, made_jump
        )
        if self.interpolation == "dense":
            q1 = self.observe(t1, y1, args)
            inner_q = [
                self.observe(t0 + s * (t1 - t0), self._dense_state(t0, t1, dense_info, s), args)
                for s in (1.0 / 3.0, 2.0 / 3.0)
            ]
            d0, dq1 = end_slopes_of_four_point_cubic(t1 - t0, tracked.previous, *inner_q, q1)
        else:
            rate = getattr(self.solver, "end_rate", None)
            q1, dq1 = self._observe_with_rate(terms, t1, y1, args, rate and rate(inner))
            d0 = tracked.previous_rate
        # Materialise the observables once: otherwise XLA may fuse their evaluation into each
        # of the many uses in the Hermite maximum and recompute it there.
        q1, dq1, d0 = jax.lax.optimization_barrier((q1, dq1, d0))

        # Large ensembles are located row by row: each row's intermediates then stay in cache
        # (over all rows at once, the location is memory-bound on the materialised (Q, N)
        # intermediates). Small ones at once: a loop over the rows costs more in its
        # iterations' overhead than it saves.
        def locate(h, p0, d0, p1, d1):
            if p0.size < ROW_BY_ROW_SIZE:
                return hermite_location(h, p0, d0, p1, d1)
            return jax.lax.map(lambda rows: hermite_location(h, *rows), (p0, d0, p1, d1))

        value, time = hermite_maximum(t0, t1, tracked.previous, d0, q1, dq1, locate=locate)
        better = value > tracked.value
        drift = jnp.abs(self.invariant(t1, y1, args) - tracked.invariant_start)
        tracked = TrackedMaxima(
            previous=q1,
            previous_rate=dq1,
            value=jnp.where(better, value, tracked.value),
            time=jnp.where(better, time, tracked.time),
            invariant_start=tracked.invariant_start,
            invariant_drift=jnp.maximum(tracked.invariant_drift, drift),
        )
        return y1, y_error, dense_info, (inner, tracked), result

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)


def tracked_result(solution: dfx.Solution) -> TrackedMaxima:
    """The `TrackedMaxima` of a solve made with `PeakTracking` and `SaveAt(solver_state=True)`."""
    _, tracked = solution.solver_state
    return tracked
