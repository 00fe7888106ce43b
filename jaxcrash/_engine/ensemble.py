"""One ensemble solve with diffrax: the solver, its step-size controller, the solve and each
lane's status.

`jaxcrash._engine.solve` cuts a batch into ensembles and calls in here, inside the traced
function of each ensemble; this module (and so diffrax) is imported only then, so
`import jaxcrash` and a call whose compiled program is stored
(`jaxcrash._engine.program_store`) need no diffrax.
"""

from __future__ import annotations

import dataclasses
import functools

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from diffrax._root_finder import use_stepsize_tol  # private in diffrax 0.7; pinned <0.8

from jaxcrash._engine import lanes as _lanes
from jaxcrash._engine.adjoint import StoredStepsAdjoint
from jaxcrash._engine.imex import LinearImplicitARK, SparsityPattern
from jaxcrash._engine.lanes import (
    energy,
    lane_vector_field,
    metric_rows,
    observe,
    over_lanes,
    vector_field,
)
from jaxcrash._model.outputs import (
    STATUS_MAX_STEPS,
    STATUS_NON_FINITE,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    TrackedMaxima,
)
from jaxcrash._engine.tracking import PeakTracking, tracked_result


def controller(settings, n_dynamic: int, step_ts=None, jump_ts=None) -> dfx.PIDController:
    """The PID step-size controller of `settings`; its error norm is the largest RMS over the
    lanes of the first `n_dynamic` rows (the dynamic state)."""

    def norm(scaled_error):
        return jnp.sqrt(jnp.max(jnp.mean(scaled_error[:n_dynamic] ** 2, axis=0)))

    return dfx.PIDController(
        rtol=settings.rtol,
        atol=settings.atol,
        pcoeff=settings.pcoeff,
        icoeff=settings.icoeff,
        norm=norm,
        step_ts=step_ts,
        jump_ts=jump_ts,
    )


def resolved_solver(settings, model, lanes: int) -> dfx.AbstractSolver:
    """The solver for an ensemble of `lanes` lanes of `model`. A user-chosen implicit
    diffrax solver gets its Newton tolerances set to the controller's (diffrax does that
    itself only for an unwrapped solver, and the engine wraps it in `PeakTracking`)."""
    if settings.solver is not None:
        solver = settings.solver
        if isinstance(solver, dfx.AbstractImplicitSolver):
            finder = solver.root_finder
            tols = {"rtol": settings.rtol, "atol": settings.atol, "norm": optx.rms_norm}
            unset = [k for k in tols if getattr(finder, k) is use_stepsize_tol]
            solver = eqx.tree_at(
                lambda s: [getattr(s.root_finder, k) for k in unset],
                solver,
                [tols[k] for k in unset],
            )
        return solver
    # Small ensembles (single scenarios) are dominated by compile time, large ones by run
    # time: loop over the stages and invert the implicit block densely, column by column
    # in a loop, in the former; unroll the stages and use the sparse LU in the latter.
    small = lanes <= _lanes.SMALL_ENSEMBLE
    return LinearImplicitARK(
        jacobian_pattern(type(model), type(getattr(model, "control", None))),
        method=settings.method,
        unroll_stages=not small,
        dense_factor=small,
        by_rows=True,  # `vector_field` takes the state's rows too: a cheaper Jacobian
        rate_tolerance=(
            None if settings.deceleration_tolerance is None else (settings.rtol, settings.atol)
        ),
        rate_factor=settings.deceleration_tolerance or 1.0,
        rate_rows=(4, 5, 6, 7),  # the velocities: their rates are the decelerations
    )


@functools.cache
def jacobian_pattern(model_class, control_class=type(None)) -> SparsityPattern:
    """Structural non-zeros of the model's Jacobian of the dynamic state, and its columns that
    do not depend on the state, from evaluations at random parameters and random states (exact
    zeros there are structural; a column equal at every state, signs included, is constant).
    `control_class`: the kind of voltage control of a semi-active model (it adds the state
    dependences of its law)."""
    rng = np.random.default_rng(0)
    with jax.ensure_compile_time_eval():  # called while a solve is traced: build it concretely
        model = (
            model_class() if control_class is type(None) else model_class(control=control_class())
        )
    n = model.n_dynamic
    voltage = 0.5 * sum(model.voltage_range or (0.0, 1.0))
    arrays, static = eqx.partition(model, eqx.is_array)
    arrays = jax.tree.map(  # on the host: eager JAX operations would each be compiled
        lambda leaf: (
            np.where(np.asarray(leaf) == 0, 1.0, np.asarray(leaf)) * rng.uniform(0.5, 2.0)
            if eqx.is_inexact_array(leaf)
            else np.asarray(leaf)
        ),
        arrays,
    )
    states = rng.normal(size=(8, model.state_size))

    def jacobians(arrays, states):
        m = eqx.combine(arrays, static)
        t, v = jnp.zeros(()), jnp.asarray(voltage, float)  # the solve's signature: one trace
        return jax.vmap(jax.jacfwd(lambda yy: lane_vector_field(m, t, yy, v)))(states)

    # Compiled explicitly and called on concrete arrays: it runs now, even while a solve is
    # being traced, as one executable (traced under `ensure_compile_time_eval`, each of its
    # operations on constants would be compiled and run on its own).
    options = _lanes.compile_options(jax.devices()[:1])
    compiled = jax.jit(jacobians, compiler_options=options).lower(arrays, states).compile()
    jacs = np.asarray(compiled(arrays, states))[:, :n, :n]
    constant = [j for j in range(n) if np.all(jacs[:, :, j] == jacs[0, :, j])]
    return SparsityPattern.of(jacs[0], constant)


def _status(solution: dfx.Solution, alive, *outputs) -> jax.Array:
    """Per-lane status of an ensemble solve (lanes on the last axis of every output)."""
    code = jnp.where(
        solution.result == dfx.RESULTS.successful,
        STATUS_OK,
        jnp.where(
            solution.result == dfx.RESULTS.max_steps_reached,
            STATUS_MAX_STEPS,
            STATUS_SOLVER_FAILED,
        ),
    )
    finite = alive
    for out in jax.tree.leaves(outputs):
        finite = finite & jnp.all(jnp.isfinite(out.reshape(-1, out.shape[-1])), axis=0)
    return jnp.where((code == STATUS_OK) & ~finite, STATUS_NON_FINITE, code)


def _lane_alive(solver, solver_state, lanes):
    """Lanes the default solver froze after a non-finite step are dead; others are alive."""
    if isinstance(solver, PeakTracking):
        solver, solver_state = solver.solver, solver_state[0]
    if isinstance(solver, LinearImplicitARK):
        return solver.lane_alive(solver_state)
    return jnp.ones(lanes, dtype=bool)


def _diffeqsolve(model, speed, voltage, t_end, settings, saveat, solver, preenergised, step_ts):
    initial = over_lanes(lambda m, s, v: m.initial_state(s, v, preenergised))
    y0 = initial(model, speed[None, :], voltage)
    return dfx.diffeqsolve(
        dfx.ODETerm(vector_field),
        solver,
        t0=0.0,
        t1=t_end,
        dt0=settings.dt0,
        y0=y0,
        args=(model, voltage),
        saveat=saveat,
        stepsize_controller=controller(settings, model.n_dynamic, step_ts, model.jump_times),
        max_steps=settings.max_steps,
        adjoint=StoredStepsAdjoint() if settings.adjoint is None else settings.adjoint,
        throw=False,
    )


def _stats(solution: dfx.Solution, lanes: int) -> dict:
    return {
        key: jnp.broadcast_to(solution.stats[key], (lanes,))
        for key in ("num_steps", "num_accepted_steps", "num_rejected_steps")
    }


def _metric_saveat(ts):
    """Save the rows of `metric_rows` at the times `ts` (interpolated on the dense output, the
    steps do not land on them) and the final state."""
    return dfx.SaveAt(
        subs=[dfx.SubSaveAt(ts=ts, fn=metric_rows), dfx.SubSaveAt(t1=True)], solver_state=True
    )


def tracked_solve(model, speed, voltage, t_end, settings, preenergised, ts=None):
    """The tracked ensemble solve of `jaxcrash._engine.solve.chunk_peaks` (`ts` None: only the
    end is saved) and `chunk_peaks_and_metric_rows` (the rows of `metric_rows` are also saved
    at the times `ts`, which end at `t_end`, read from the dense output: the steps are those of
    the peak solve):
    (saved rows (T, 4, N) or None, tracked maxima (Q, N), final states (state, N),
    status (N,), stats)."""
    lanes = speed.shape[0]
    inner = resolved_solver(settings, model, lanes)
    solver = PeakTracking(
        inner, observe=observe, invariant=energy, interpolation=settings.peak_interpolation
    )
    saveat = dfx.SaveAt(t1=True, solver_state=True) if ts is None else _metric_saveat(ts)
    solution = _diffeqsolve(
        model, speed, voltage, t_end, settings, saveat, solver, preenergised, None
    )
    tracked: TrackedMaxima = tracked_result(solution)
    rows, y_end = (None, solution.ys) if ts is None else solution.ys
    y_end = y_end[-1]
    alive = _lane_alive(solver, solution.solver_state, lanes)
    status = _status(solution, alive, y_end, tracked.value, rows)
    return rows, tracked, y_end, status, _stats(solution, lanes)


def metric_rows_solve(model, speed, voltage, ts, settings, preenergised):
    """The untracked ensemble solve of `jaxcrash._engine.solve.chunk_metric_rows`, without the
    deceleration error control (as `trajectory_solve`): (rows of `metric_rows` (T, 4, N) at
    the times `ts`, read from the dense output, status (N,), stats)."""
    lanes = speed.shape[0]
    without_rate_control = dataclasses.replace(settings, deceleration_tolerance=None)
    solver = resolved_solver(without_rate_control, model, lanes)
    solution = _diffeqsolve(
        model,
        speed,
        voltage,
        ts[-1],
        settings,
        _metric_saveat(ts),
        solver,
        preenergised,
        None,
    )
    rows, y_end = solution.ys
    alive = _lane_alive(solver, solution.solver_state, lanes)
    return rows, _status(solution, alive, rows, y_end), _stats(solution, lanes)


def trajectory_solve(model, speed, voltage, ts, settings, preenergised):
    """The untracked ensemble solve of `jaxcrash._engine.solve.chunk_trajectory`, without the
    deceleration error control: (states (T, state, N) at times `ts`, status (N,), stats)."""
    lanes = speed.shape[0]
    without_rate_control = dataclasses.replace(settings, deceleration_tolerance=None)
    solver = resolved_solver(without_rate_control, model, lanes)
    saveat = dfx.SaveAt(ts=ts, solver_state=True)
    solution = _diffeqsolve(
        model, speed, voltage, ts[-1], settings, saveat, solver, preenergised, ts
    )
    alive = _lane_alive(solver, solution.solver_state, lanes)
    return solution.ys, _status(solution, alive, solution.ys), _stats(solution, lanes)
