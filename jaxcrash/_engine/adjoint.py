"""A diffrax adjoint for the engine's peak solves: the reverse pass runs over the stored
accepted steps.

`StoredStepsAdjoint` is a `diffrax.AbstractAdjoint`: `diffrax.diffeqsolve` calls its `loop`.
When the solve is differentiated in reverse mode, the forward pass stores the state after every
accepted step (diffrax's own `SubSaveAt(steps=True)` buffer, 8 bytes per state row per step
and lane) and the backward pass walks those steps from the last to the first: it
differentiates one step of the solver at a time (`jax.vjp` of `PeakTracking.step` around
`LinearImplicitARK.step`, from the stored state at its start) and carries the state's
cotangent back to the start. Against diffrax's recursive checkpointing
(`diffrax.RecursiveCheckpointAdjoint`) this

- never goes back over a rejected step (about one loop iteration in six), nor over the
  step-size controller;
- keeps 20 rows per lane and step instead of the loop's whole carry (124 rows) per
  checkpoint, and needs no sorting of checkpoints afterwards;
- holds the step's start values (the rate, the observables and their rates) as inputs of
  the differentiated step, recomputed without derivatives, so that each boundary's model
  evaluation is differentiated once.

The gradient is that of the same discrete steps (its measured cost and accuracy:
`benchmarks/GRADIENTS.md`).

**Where a peak occurred.** The maxima are running maxima over the steps; a peak's cotangent
belongs to the step in which the forward pass found it, the step k with t_k-1 < t* <= t_k
for its time t* (a peak at t0 belongs to the start). Where t* lies on a step's end, either
neighbour gives the same value and derivative.

**What it covers.** Solves of `PeakTracking(LinearImplicitARK(...))` with Hermite peak
location, `SaveAt(t1=True, solver_state=True)`, no events and no jump or step times in the
controller: `jaxcrash.peaks` and every public function built on it, for ensembles of at least
`STORED_FROM_LANES` (1,024) lanes. Every other solve (saved histories, a user-chosen solver,
the dense peak cubic, a voltage schedule's kinks, and smaller ensembles, where diffrax's
reverse pass measured faster) is handed to `diffrax.RecursiveCheckpointAdjoint`, so the
choice is always safe.

**Step limit.** A differentiated solve stops once its room for stored steps is full
(`StoredStepsAdjoint.max_stored_steps`: by default the solve's own `max_steps` for a single
scenario, 1,024 steps for large ensembles), and its lanes are then flagged as having hit the
step limit (`STATUS_MAX_STEPS`). An undifferentiated solve stores nothing and keeps the
solve's `max_steps`.
"""

from __future__ import annotations

import functools

import diffrax as dfx
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
from diffrax._integrate import SaveState  # private in diffrax 0.7; pinned <0.8
from diffrax._saveat import save_y  # private in diffrax 0.7; pinned <0.8

from jaxcrash._engine.imex import LinearImplicitARK
from jaxcrash._model.outputs import TrackedMaxima
from jaxcrash._engine.tracking import PeakTracking

_inner_loop = functools.partial(jax.named_call(eqxi.while_loop, name="inner-loop"), kind="lax")
_outer_loop = functools.partial(jax.named_call(eqxi.while_loop, name="outer-loop"), kind="lax")

STORED_FROM_LANES = 1_024  # ensembles from which this adjoint is faster than diffrax's
RECOMPUTE_FROM_LANES = 2_048  # ensembles from which the backward pass recomputes the model
STORE_BYTES = 32 * 2**20  # default room for stored steps: this many bytes per solve, ...
MIN_STORED_STEPS = 1_024  # ... but at least this many steps


def _covered(terms, solver, stepsize_controller, event, saveat, passed_states) -> bool:
    """Whether `StoredStepsAdjoint` can take this solve (see the module doc)."""
    subs = saveat.subs
    return (
        isinstance(getattr(terms, "term", None), dfx.ODETerm)  # diffrax wraps the user's term
        and isinstance(solver, PeakTracking)
        and solver.interpolation == "hermite"
        and isinstance(solver.solver, LinearImplicitARK)
        and event is None
        and not any(passed_states)
        and not saveat.dense
        and isinstance(subs, dfx.SubSaveAt)
        and subs.t1
        and not subs.t0
        and subs.ts is None
        and not subs.steps
        and subs.fn is save_y
        and getattr(stepsize_controller, "jump_ts", None) is None
        and getattr(stepsize_controller, "step_ts", None) is None
    )


def _solve(y0__args__terms, *, adjoint, init_state, saveat, max_steps, store: bool, **kwargs):
    """diffrax's loop from `init_state` with the differentiable inputs put back in. With
    `store`, also returns the stored accepted steps: (end times (S,), states (S, ...), count)."""
    y0, args, terms = y0__args__terms
    state = eqx.tree_at(lambda s: s.y, init_state, y0)
    if store:
        size = min(max_steps, adjoint.room(y0))
        steps = SaveState(
            saveat_ts_index=0,
            ts=jnp.full(size, jnp.inf, dtype=jnp.result_type(state.tprev)),
            ys=jnp.full((size,) + y0.shape, jnp.inf, dtype=y0.dtype),
            save_index=0,
        )
        saveat = dfx.SaveAt(
            subs=[saveat.subs, dfx.SubSaveAt(steps=True)],
            solver_state=saveat.solver_state,
            controller_state=saveat.controller_state,
        )
        state = eqx.tree_at(lambda s: s.save_state, state, [state.save_state, steps])
        max_steps = size
    final_state, aux = adjoint._loop(
        args=args,
        terms=terms,
        saveat=saveat,
        init_state=state,
        max_steps=max_steps,
        inner_while_loop=_inner_loop,
        outer_while_loop=_outer_loop,
        **kwargs,
    )
    if not store:
        return (final_state, aux), None
    user, steps = final_state.save_state
    final_state = eqx.tree_at(lambda s: s.save_state, final_state, user)
    return (final_state, aux), (steps.ts, steps.ys, final_state.num_accepted_steps)


@eqx.filter_custom_vjp
def _stored_steps_loop(y0__args__terms, **kwargs):
    return _solve(y0__args__terms, store=False, **kwargs)[0]


@_stored_steps_loop.def_fwd
def _stored_steps_loop_fwd(perturbed, y0__args__terms, **kwargs):
    del perturbed
    out, stored = _solve(y0__args__terms, store=True, **kwargs)
    return out, (out[0], stored)


def _or_zeros(cotangent, like):
    return jnp.zeros_like(like) if cotangent is None else cotangent


@_stored_steps_loop.def_bwd
def _stored_steps_loop_bwd(
    residuals, grad_out, perturbed, y0__args__terms, *, adjoint, solver, t0, **kwargs
):
    final_state, (ts, ys, n_accepted) = residuals
    grad_final = grad_out[0]
    y0, args, terms = y0__args__terms
    # Differentiate with respect to the perturbed arrays only.
    diff = eqx.filter((args, terms), perturbed[1:])
    fixed = eqx.filter((args, terms), perturbed[1:], inverse=True)
    (_, alive, constant), tracked = final_state.solver_state
    g_inner, g_tracked = grad_final.solver_state
    g_f_end = None if g_inner is None else g_inner[0]
    g_y = _or_zeros(grad_final.y, y0)
    if grad_final.save_state.ys is not None:
        g_y = g_y + grad_final.save_state.ys[-1]
    tracker: PeakTracking = solver
    ark: LinearImplicitARK = solver.solver
    recompute = (
        y0.shape[-1] >= RECOMPUTE_FROM_LANES
        if adjoint.recompute_model is None
        else adjoint.recompute_model
    )

    def model_terms(diff_):
        args_, terms_ = eqx.combine(diff_, fixed)
        if recompute:  # store only the model's inputs, recompute the rest in the backward pass
            terms_ = eqx.tree_at(
                lambda t: t.term.vector_field, terms_, jax.checkpoint(terms_.term.vector_field)
            )
        return args_, terms_

    def start_of_step(y_a, t_a, diff_):
        """The rate, the observables and their rates at a step's start."""
        args_, terms_ = model_terms(diff_)
        f_a = ark.func(terms_, t_a, y_a, args_)
        q_a, dq_a = tracker._observe_with_rate(terms_, t_a, y_a, args_, f_a)
        return f_a, q_a, dq_a

    def step(y_a, f_a, q_a, dq_a, t_a, t_b, diff_):
        """One accepted step: its end state, the same three quantities at its end, and the
        step's own maxima of the observables and their times."""
        args_, terms_ = model_terms(diff_)
        start = TrackedMaxima(
            previous=q_a,
            previous_rate=dq_a,
            value=jnp.full_like(q_a, -jnp.inf),
            time=jnp.zeros_like(q_a),
            invariant_start=tracked.invariant_start,
            invariant_drift=jnp.zeros_like(tracked.invariant_drift),
        )
        state_a = ((f_a, alive, constant), start)
        y_b, _, _, ((f_b, _, _), end), _ = tracker.step(
            terms_, t_a, t_b, y_a, args_, state_a, False
        )
        return y_b, f_b, end.previous, end.previous_rate, end.value, end.time

    g_value = _or_zeros(g_tracked.value, tracked.value)
    g_time = _or_zeros(g_tracked.time, tracked.time)

    # A differentiated invariant (start value, largest drift) gives cotangents on the stored
    # states themselves, which then enter the backward pass at their steps.
    g_ys = None
    g_y0, g_diff = jnp.zeros_like(y0), jtu.tree_map(jnp.zeros_like, diff)
    if g_tracked.invariant_drift is not None or g_tracked.invariant_start is not None:
        g_ys, g_y0, g_diff = _invariant_cotangents(
            tracker, t0, ts, ys, n_accepted, y0, diff, fixed, g_tracked
        )

    def backward_step(carry):
        k, g_y_b, g_f_b, g_q_b, g_dq_b, g_diff = carry
        if g_ys is not None:
            g_y_b = g_y_b + g_ys[k]
        first = k == 0
        t_a = jnp.where(first, t0, ts[jnp.maximum(k - 1, 0)])
        t_b = ts[k]
        y_a = jnp.where(first, y0, ys[jnp.maximum(k - 1, 0)])
        f_a, q_a, dq_a = start_of_step(y_a, t_a, jax.lax.stop_gradient(diff))
        _, step_vjp = jax.vjp(
            lambda y, f, q, dq, d: step(y, f, q, dq, t_a, t_b, d), y_a, f_a, q_a, dq_a, diff
        )
        found_here = (tracked.time > t_a) & (tracked.time <= t_b)
        g_y_a, g_f_a, g_q_a, g_dq_a, g_step = step_vjp(
            (
                g_y_b,
                g_f_b,
                g_q_b,
                g_dq_b,
                jnp.where(found_here, g_value, 0.0),
                jnp.where(found_here, g_time, 0.0),
            )
        )
        return k - 1, g_y_a, g_f_a, g_q_a, g_dq_a, jtu.tree_map(jnp.add, g_diff, g_step)

    start = (
        n_accepted - 1,
        g_y,
        _or_zeros(g_f_end, y0),
        _or_zeros(g_tracked.previous, tracked.previous),
        _or_zeros(g_tracked.previous_rate, tracked.previous_rate),
        g_diff,
    )
    _, g_y_start, g_f0, g_q0, g_dq0, g_diff = jax.lax.while_loop(
        lambda carry: carry[0] >= 0, backward_step, start
    )

    # The start: its rate and observables, and a peak found at t0 itself.
    g_start_peak = jnp.where(tracked.time <= t0, g_value, 0.0)
    _, start_vjp = jax.vjp(lambda y, d: start_of_step(y, t0, d), y0, diff)
    g_y0_start, g_diff_start = start_vjp((g_f0, g_q0 + g_start_peak, g_dq0))
    g_args, g_terms = jtu.tree_map(jnp.add, g_diff, g_diff_start)
    return g_y0 + g_y_start + g_y0_start, g_args, g_terms


def _invariant_cotangents(tracker, t0, ts, ys, n_accepted, y0, diff, fixed, g_tracked):
    """Cotangents of the invariant's start value and largest drift (their forward values are
    a function of the stored states): for y0, for every stored state, and for the inputs."""

    def invariant_terms(ys_, y0_, diff_):
        args_, _ = eqx.combine(diff_, fixed)
        start = tracker.invariant(t0, y0_, args_)
        stored = jnp.arange(ts.shape[0]) < n_accepted
        # The buffer's unused rows hold inf: evaluate y0 there instead (no NaN cotangents).
        ys_ = jnp.where(stored.reshape((-1,) + (1,) * y0_.ndim), ys_, y0_)
        along = jax.vmap(lambda t, y: tracker.invariant(t, y, args_))(
            jnp.where(stored, ts, t0), ys_
        )
        drift = jnp.abs(along - start) * stored.reshape((-1,) + (1,) * start.ndim)
        return jnp.max(drift, axis=0), start

    _, vjp = jax.vjp(invariant_terms, ys, y0, diff)
    g_drift = g_tracked.invariant_drift
    g_start = g_tracked.invariant_start
    like = jnp.zeros_like(tracker.invariant(t0, y0, eqx.combine(diff, fixed)[0]))
    return vjp((_or_zeros(g_drift, like), _or_zeros(g_start, like)))


class StoredStepsAdjoint(dfx.AbstractAdjoint):
    """Reverse-mode derivatives of the engine's peak solves through the stored accepted steps
    (see the module doc); other solves go to `diffrax.RecursiveCheckpointAdjoint`.

    **Arguments:**

    - `max_stored_steps`: room for this many steps (accepted and rejected) per differentiated
      solve; a differentiated solve stops there and its lanes are flagged as having hit the
      step limit. None (default): as many as `STORE_BYTES` (32 MiB) holds, at least
      `MIN_STORED_STEPS` (1,024), at most the solve's `max_steps`. A stored step takes 8 bytes
      per state row and lane (160 bytes per lane for the crash models), so one scenario gets
      the solve's whole `max_steps` and an ensemble of 512 lanes 1,024 steps. The room is
      also paid for in time (the buffer is filled before the solve), so it is kept small for
      large ensembles; tight tolerances need more steps than the default room.
    - `from_lanes`: ensembles of fewer lanes are handed to the recursive checkpointing, which
      is the faster of the two there. None (default): `STORED_FROM_LANES` (1,024); 1 takes
      every covered solve.
    - `recompute_model`: in the backward pass, keep only the inputs of each model evaluation
      and evaluate it again where its derivative is formed (less memory traffic, more
      arithmetic). None (default): from `RECOMPUTE_FROM_LANES` lanes per ensemble on, where
      that is faster.
    """

    max_stored_steps: int | None = eqx.field(static=True, default=None)
    from_lanes: int | None = eqx.field(static=True, default=None)
    recompute_model: bool | None = eqx.field(static=True, default=None)

    def room(self, y0) -> int:
        """Steps stored for a solve of initial state `y0` (before the solve's `max_steps`)."""
        if self.max_stored_steps is not None:
            return self.max_stored_steps
        return max(MIN_STORED_STEPS, STORE_BYTES // (y0.size * y0.dtype.itemsize))

    def __check_init__(self):
        for name in ("max_stored_steps", "from_lanes"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} {value!r} is invalid: must be an integer >= 1")

    def loop(
        self,
        *,
        args,
        terms,
        solver,
        stepsize_controller,
        event,
        saveat,
        init_state,
        max_steps,
        throw,
        passed_solver_state,
        passed_controller_state,
        **kwargs,
    ):
        lanes = init_state.y.shape[-1] if jnp.ndim(init_state.y) else 1
        from_lanes = STORED_FROM_LANES if self.from_lanes is None else self.from_lanes
        if (
            lanes < from_lanes
            or max_steps is None
            or not _covered(
                terms,
                solver,
                stepsize_controller,
                event,
                saveat,
                (passed_solver_state, passed_controller_state),
            )
        ):
            return dfx.RecursiveCheckpointAdjoint().loop(
                args=args,
                terms=terms,
                solver=solver,
                stepsize_controller=stepsize_controller,
                event=event,
                saveat=saveat,
                init_state=init_state,
                max_steps=max_steps,
                throw=throw,
                passed_solver_state=passed_solver_state,
                passed_controller_state=passed_controller_state,
                **kwargs,
            )
        # The differentiable inputs are y0, args and terms: the solver's initial state is a
        # function of them, which the backward pass differentiates itself.
        y0 = init_state.y
        init_state = jtu.tree_map(
            lambda x: jax.lax.stop_gradient(x) if eqx.is_inexact_array(x) else x, init_state
        )
        return _stored_steps_loop(
            (y0, args, terms),
            adjoint=self,
            init_state=init_state,
            saveat=saveat,
            max_steps=max_steps,
            solver=solver,
            stepsize_controller=stepsize_controller,
            event=event,
            **kwargs,
        )
