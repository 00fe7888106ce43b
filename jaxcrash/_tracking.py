"""Running maxima of observables, located inside every accepted solver step.

`PeakTracking` wraps any diffrax solver. After each accepted step [t0, t1] it fits the cubic
Hermite polynomial through the observables and their exact time derivatives at both ends (the
derivatives come from a Jacobian-vector product along the vector field) and keeps the largest
value found so far and when it occurred. Because diffrax keeps a solver's state only across
accepted steps, the maxima describe the accepted trajectory; memory is O(1) per lane, whatever
the number of steps, so thousands of lanes can be tracked at once. The largest drift of an
invariant (for the crash models: total energy) is tracked alongside.

Read the result from `diffeqsolve(..., saveat=SaveAt(t1=True, solver_state=True))` with
`tracked_result(solution)`.
"""

from __future__ import annotations

from collections.abc import Callable

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp


class TrackedMaxima(eqx.Module):
    """State of the running maxima.

    - `previous`, `previous_rate`: observables q and dq/dt at the end of the last accepted step.
    - `value`, `time`: largest q over [t0, t] and when it occurred [s].
    - `invariant_start`: the invariant at t0; `invariant_drift`: largest |I(t) - I(t0)|.
    """

    previous: jax.Array
    previous_rate: jax.Array
    value: jax.Array
    time: jax.Array
    invariant_start: jax.Array
    invariant_drift: jax.Array


def hermite_maximum(t0, t1, p0, d0, p1, d1):
    """Maximum over [t0, t1] of the cubic Hermite interpolant of values p and slopes d.

    Elementwise over the trailing arrays. Returns (value, time). Candidates are both ends and
    the cubic's local maximum where it lies inside the interval (the other critical point is a
    minimum); gradients are finite everywhere.
    """
    h = t1 - t0
    hd0, hd1 = h * d0, h * d1
    # p(s) = p0 + s hd0 + s^2 c2 + s^3 c3 on s in [0, 1]; p'(s) = a s^2 + b s + c.
    c2 = 3.0 * (p1 - p0) - 2.0 * hd0 - hd1
    c3 = 2.0 * (p0 - p1) + hd0 + hd1

    def at(s):
        return p0 + s * (hd0 + s * (c2 + s * c3))

    # The local maximum is the root of p' where p'' = 2 a s + b = -sqrt(disc) < 0:
    # s = (-b - r) / (2 a) = 2 c / (r - b), r = sqrt(disc), taking whichever form has no
    # cancellation. One square root and one division, each used once: XLA then fuses the
    # whole location into one loop over the elements (this step is memory-bound otherwise).
    a, b, c = 3.0 * c3, 2.0 * c2, hd0
    disc = b * b - 4.0 * a * c
    w = jnp.sqrt(jnp.where(disc > 0, disc, 0.0)) + jnp.abs(b)  # r + |b|
    negative_b = b < 0
    num = jnp.where(negative_b, 2.0 * c, -w)
    den = jnp.where(negative_b, w, 2.0 * a)
    s = num / jnp.where(den != 0, den, 1.0)
    inside = (disc >= 0) & (den != 0) & (s > 0) & (s < 1)
    s = jnp.where(inside, s, 0.0)
    candidate = at(s)
    s_best = jnp.where(p1 > p0, 1.0, 0.0)
    s_best = jnp.where(inside & (candidate > jnp.maximum(p0, p1)), s, s_best)
    s_best = jax.lax.optimization_barrier(s_best)
    return at(s_best), t0 + h * s_best


class PeakTracking(dfx.AbstractAdaptiveSolver, dfx.AbstractWrappedSolver):
    """Wrap `solver` so that the maxima of `observe(t, y, args)` (a 1-D array) over the accepted
    trajectory, and the largest drift of `invariant(t, y, args)` (a scalar), are tracked.

    **Arguments:**

    - `solver`: the diffrax solver that makes the steps.
    - `observe`: function `(t, y, args) -> array (Q,)`, smooth in `y`.
    - `invariant`: function `(t, y, args) -> scalar`, expected constant along the solution.
    """

    solver: dfx.AbstractSolver
    observe: Callable = eqx.field(static=True)
    invariant: Callable = eqx.field(static=True)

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
        rate = getattr(self.solver, "end_rate", None)
        q1, dq1 = self._observe_with_rate(terms, t1, y1, args, rate and rate(inner))
        # Materialise the observables once: otherwise XLA may fuse their evaluation into each
        # of the many uses in the Hermite maximum and recompute it there.
        q1, dq1 = jax.lax.optimization_barrier((q1, dq1))

        # Row by row: each row's intermediates then stay in cache (over all rows at once, the
        # location is memory-bound on the materialised (Q, N) intermediates).
        def update(rows):
            p0, d0, p1, d1, old_value, old_time = rows
            value, time = hermite_maximum(t0, t1, p0, d0, p1, d1)
            better = value > old_value
            return jnp.where(better, value, old_value), jnp.where(better, time, old_time)

        value, time = jax.lax.map(
            update,
            (tracked.previous, tracked.previous_rate, q1, dq1, tracked.value, tracked.time),
        )
        drift = jnp.abs(self.invariant(t1, y1, args) - tracked.invariant_start)
        tracked = TrackedMaxima(
            previous=q1,
            previous_rate=dq1,
            value=value,
            time=time,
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
