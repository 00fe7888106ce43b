"""The batch engine: the one integration path of the package.

Every public function (`simulate`, `peaks`, and what is built on them) integrates its scenarios
here, as ONE diffrax solve of an ensemble state of shape `(state_size, N)`: the N lanes
(scenarios) lie along the trailing axis and advance with a shared step size, so each step is a
handful of vectorised array operations over all lanes instead of N separate solver loops
(vmapping `diffeqsolve` runs every lane's while-loop in lock-step with masked updates, which is
what makes the naive batched solve slow). The model's own `vector_field` is mapped over the
lanes; there is no second copy of the model.

Default solver: `LinearImplicitARK` (`jaxcrash._imex`), Kennedy and Carpenter's ARK4(3)6L[2]SA
with each lane's Jacobian of the dynamic state implicit and the remainder explicit, under a PID
step-size controller whose error norm is the worst lane's RMS over the dynamic state (see
`benchmarks/README.md` and `benchmarks/RESULTS.md` for the measurements behind the choice).
Large batches are cut into ensembles of bounded size (bounded memory), run one after another;
with several local devices each device integrates one ensemble at a time (`shard_map`), with
its own step sizes.

Failures never raise inside the solve: each lane gets a status code
(`jaxcrash._metrics.STATUS_MESSAGES`) and the caller decides.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from diffrax._root_finder import use_stepsize_tol  # private in diffrax 0.7; pinned <0.8
from jax.sharding import Mesh, PartitionSpec

from ._imex import LinearImplicitARK, SparsityPattern
from ._metrics import (
    STATUS_MAX_STEPS,
    STATUS_NON_FINITE,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    observables,
    total_energy,
)
from ._program_store import stored_call
from ._tracking import INTERPOLATIONS, PeakTracking, TrackedMaxima, tracked_result

SMALL_ENSEMBLE = 64  # lanes up to which an ensemble is compiled for a short compile

# XLA options of the small ensembles' compilations on the CPU: XLA's older loop emitters and no
# LLVM optimisation halve the compile of a one-lane solve (7.8 s -> 3.8 s cold, the bulk of a
# cold `jaxcrash simulate`), for a run time within 15 % at up to 64 lanes
# (`benchmarks/README.md`). Large ensembles keep XLA's defaults: they run about 8 % faster.
SMALL_ENSEMBLE_CPU_OPTIONS = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 0,
}


def _compile_options(devices) -> dict | None:
    """XLA options of a small compilation on `devices`: `SMALL_ENSEMBLE_CPU_OPTIONS` on the
    CPU, None (XLA's defaults) elsewhere."""
    return SMALL_ENSEMBLE_CPU_OPTIONS if all(d.platform == "cpu" for d in devices) else None


class SolverSettings(eqx.Module):
    """How crashes are integrated.

    - `solver`: a diffrax solver, or None (default) for the engine's `LinearImplicitARK`
      (method `method`). Any diffrax solver works on the ensemble state; the default is the one
      built for this model's structure.
    - `method`: the additive Runge-Kutta pair of the default solver: `"kencarp4"` (default),
      `"kencarp3"` or `"kencarp5"`.
    - `rtol`, `atol`: tolerances of the PID step-size controller (atol in SI units of each
      state). The error norm is the largest RMS over the lanes' dynamic states (positions,
      velocities, MR internals); the energy accumulators are integrated with the same steps.
    - `pcoeff`, `icoeff`: PID coefficients of the controller.
    - `dt0`: first step [s].
    - `max_steps`: step limit of one solve; lanes of a chunk that hits it are flagged.
    - `chunk_size`: lanes per ensemble solve (the lanes of one ensemble share step sizes, so a
      lane's result depends, at the level of the tolerances, on its companions). None
      (default): the batch is spread evenly over the local devices in ensembles of at most
      4,096 lanes, similar lanes (by voltage, then speed) together (fastest). An explicit
      size fixes the ensembles, so results do not depend on the number of devices. Larger
      batches run ensemble after ensemble: memory stays bounded.
    - `deceleration_tolerance`: the decelerations (the velocities' rates) are also held to this
      multiple of `rtol`/`atol` (default 10); None: only the state is. Without it a
      deceleration peak in the fast transient right after impact (M2's, at about 0.3 ms) can
      be off by a few 1e-4 in the base model. Single scenarios at rtol 1e-6, worst peak error
      against scipy Radau at rtol 1e-11 (both models, 20-100 km/h, 0 and 2.5 V): 1 gives
      about 1e-5 for twice the steps of 10; 10 gives 6e-5; 30 gives 9e-5
      (`benchmarks/README.md`); on a finer grid (the base model every 5 km/h, the proposed
      model every 10 km/h at 0 to 2.5 V in steps of 0.625 V) 10 gives 8.2e-5. Lanes of a
      larger ensemble share smaller steps and are more accurate. It applies to peak solves
      (`peaks`, `peaks_and_crash_metrics`); history solves (`simulate`, `crash_metrics`) step
      onto every output time and run without it (see `chunk_trajectory`).
    - `peak_interpolation`: the cubic a peak is located on inside a step, in peak solves:
      `"hermite"` (default: end values and exact end slopes) or `"dense"` (end values and two
      inner values on the solver's dense output; see `jaxcrash._tracking`). The dense cubic
      needs no deceleration control: with `deceleration_tolerance=None` its worst error on
      the finer grid above is the default's (8.0e-5 against 8.2e-5) with about 25 % fewer
      steps; its batch error is about twice the default's (4.4e-5 against 2.3e-5), and a
      20,000-scenario batch runs 1.25-1.4x faster (`benchmarks/RESULTS.md`). Each step costs
      more (two more model evaluations). For forward runs only: without the deceleration
      control its reverse-mode derivatives of deceleration peaks are far less accurate (M4's
      with respect to M4's mass at 56 km/h, 2.5 V: 3.8e-2 relative error against 5.5e-4 for
      the default; `benchmarks/README.md`).
    - `adjoint`: how gradients are taken (default: diffrax's recursive checkpointing).
    """

    solver: dfx.AbstractSolver | None = None
    method: str = eqx.field(static=True, default="kencarp4")
    rtol: float = eqx.field(static=True, default=1e-6)
    atol: float = eqx.field(static=True, default=1e-8)
    pcoeff: float = eqx.field(static=True, default=0.0)
    icoeff: float = eqx.field(static=True, default=1.0)
    dt0: float = eqx.field(static=True, default=1e-5)
    max_steps: int = eqx.field(static=True, default=20_000)
    chunk_size: int | None = eqx.field(static=True, default=None)
    deceleration_tolerance: float | None = eqx.field(static=True, default=10.0)
    peak_interpolation: str = eqx.field(static=True, default="hermite")
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint()

    def __check_init__(self):
        if self.chunk_size is not None and not (
            isinstance(self.chunk_size, int) and self.chunk_size >= 1
        ):
            raise ValueError(f"chunk_size {self.chunk_size!r} is invalid: must be an integer >= 1")
        if self.peak_interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"peak_interpolation {self.peak_interpolation!r} is invalid: allowed are "
                f"{', '.join(map(repr, INTERPOLATIONS))}"
            )
        for name in ("rtol", "atol", "dt0", "deceleration_tolerance"):
            value = getattr(self, name)
            if value is None and name == "deceleration_tolerance":
                continue
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} {value!r} is invalid: must be finite and > 0")

    def controller(self, n_dynamic: int, step_ts=None, jump_ts=None) -> dfx.PIDController:
        def norm(scaled_error):
            return jnp.sqrt(jnp.max(jnp.mean(scaled_error[:n_dynamic] ** 2, axis=0)))

        return dfx.PIDController(
            rtol=self.rtol,
            atol=self.atol,
            pcoeff=self.pcoeff,
            icoeff=self.icoeff,
            norm=norm,
            step_ts=step_ts,
            jump_ts=jump_ts,
        )

    def resolved_solver(self, model, lanes: int) -> dfx.AbstractSolver:
        """The solver for an ensemble of `lanes` lanes of `model`. A user-chosen implicit
        diffrax solver gets its Newton tolerances set to the controller's (diffrax does that
        itself only for an unwrapped solver, and the engine wraps it in `PeakTracking`)."""
        if self.solver is not None:
            solver = self.solver
            if isinstance(solver, dfx.AbstractImplicitSolver):
                finder = solver.root_finder
                tols = {"rtol": self.rtol, "atol": self.atol, "norm": optx.rms_norm}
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
        small = lanes <= SMALL_ENSEMBLE
        return LinearImplicitARK(
            jacobian_pattern(type(model), type(getattr(model, "control", None))),
            method=self.method,
            unroll_stages=not small,
            dense_factor=small,
            rate_tolerance=None if self.deceleration_tolerance is None else (self.rtol, self.atol),
            rate_factor=self.deceleration_tolerance or 1.0,
            rate_rows=(4, 5, 6, 7),  # the velocities: their rates are the decelerations
        )


DEFAULT_SETTINGS = SolverSettings()


# ---- lanes ------------------------------------------------------------------------------------


def _model_axes(model):
    """vmap axes of the model's leaves: 0 for per-lane (N,) parameters, None for shared ones."""
    return jax.tree.map(lambda leaf: 0 if eqx.is_array(leaf) and leaf.ndim == 1 else None, model)


def over_lanes(fn):
    """`fn(model, y, voltage)` of one lane, applied to an ensemble `y` (state, N), `voltage` (N,)
    (outputs get the lane axis last)."""

    def mapped(model, y, voltage):
        return jax.vmap(fn, in_axes=(_model_axes(model), 1, 0), out_axes=-1)(model, y, voltage)

    return mapped


# The model's per-lane functions, each traced once per signature. A step evaluates them many
# times (stages, Jacobian-vector products, observables at several points) and diffrax traces the
# step twice; inline, every evaluation re-traces some hundred jnp operations. As nested `jit`s
# each later call reuses the first trace, and XLA inlines the calls, so the compiled program
# computes the same: this only shortens tracing, a large part of a one-scenario call's start-up.
@eqx.filter_jit
def _lane_vector_field(model, t, y, voltage):
    return model.vector_field(t, y, voltage)


@eqx.filter_jit
def _lane_observables(model, y, voltage):
    return jnp.unstack(observables(model, y, voltage))


@eqx.filter_jit
def _lane_energy(model, y):
    return total_energy(model, y)


def _vector_field(t, y, args):
    model, voltage = args
    return over_lanes(lambda m, yy, v: _lane_vector_field(m, t, yy, v))(model, y, voltage)


def _observe(t, y, args):
    model, voltage = args
    # Rows stacked outside the lane map: (Q, N) in row-major order without a transpose.
    rows = over_lanes(lambda m, yy, v: _lane_observables(m, yy, v))(model, y, voltage)
    return jnp.stack(rows)


def _energy(t, y, args):
    model, voltage = args
    return over_lanes(lambda m, yy, v: _lane_energy(m, yy))(model, y, voltage)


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
        return jax.vmap(jax.jacfwd(lambda yy: _lane_vector_field(m, t, yy, v)))(states)

    # Compiled explicitly and called on concrete arrays: it runs now, even while a solve is
    # being traced, as one executable (traced under `ensure_compile_time_eval`, each of its
    # operations on constants would be compiled and run on its own).
    options = _compile_options(jax.devices()[:1])
    compiled = jax.jit(jacobians, compiler_options=options).lower(arrays, states).compile()
    jacs = np.asarray(compiled(arrays, states))[:, :n, :n]
    constant = [j for j in range(n) if np.all(jacs[:, :, j] == jacs[0, :, j])]
    return SparsityPattern.of(jacs[0], constant)


# ---- one chunk --------------------------------------------------------------------------------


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
        dfx.ODETerm(_vector_field),
        solver,
        t0=0.0,
        t1=t_end,
        dt0=settings.dt0,
        y0=y0,
        args=(model, voltage),
        saveat=saveat,
        stepsize_controller=settings.controller(model.n_dynamic, step_ts, model.jump_times),
        max_steps=settings.max_steps,
        adjoint=settings.adjoint,
        throw=False,
    )


def _stats(solution: dfx.Solution, lanes: int) -> dict:
    return {
        key: jnp.broadcast_to(solution.stats[key], (lanes,))
        for key in ("num_steps", "num_accepted_steps", "num_rejected_steps")
    }


def _tracked_solve(model, speed, voltage, t_end, settings, preenergised, ts):
    """The tracked ensemble solve of `chunk_peaks` (`ts` None: only the end is saved) and
    `chunk_history_and_peaks` (the steps land on the times `ts`, which are saved): (saved
    states, tracked maxima (Q, N), final states (state, N), status (N,), stats)."""
    lanes = speed.shape[0]
    inner = settings.resolved_solver(model, lanes)
    solver = PeakTracking(
        inner, observe=_observe, invariant=_energy, interpolation=settings.peak_interpolation
    )
    saveat = dfx.SaveAt(t1=ts is None, ts=ts, solver_state=True)
    solution = _diffeqsolve(
        model, speed, voltage, t_end, settings, saveat, solver, preenergised, ts
    )
    tracked: TrackedMaxima = tracked_result(solution)
    y_end = solution.ys[-1]
    alive = _lane_alive(solver, solution.solver_state, lanes)
    status = _status(solution, alive, solution.ys, tracked.value)
    return solution.ys, tracked, y_end, status, _stats(solution, lanes)


def chunk_peaks(model, speed, voltage, t_end, settings, preenergised):
    """One chunk of N lanes: (tracked maxima (Q, N), final states (state, N), status (N,),
    stats)."""
    return _tracked_solve(model, speed, voltage, t_end, settings, preenergised, None)[1:]


def chunk_trajectory(model, speed, voltage, ts, settings, preenergised):
    """One chunk of N lanes: (states (T, state, N) at times `ts`, status (N,), stats). The
    steps are made to land on every time of `ts`, so no interpolation is involved.

    The deceleration error control is off here (it serves the located peaks of `chunk_peaks`):
    with it, reverse-mode gradients of saved histories were off by up to 0.3 % against
    forward mode and finite differences (x3 at 0.1 s against vehicle.c, 601 saved times),
    while storing every step for the backward pass made them exact: the checkpointed
    backward pass's recomputation of the forward steps does not follow the same steps. Without
    it they agree to 1e-7 (`tests/test_sensitivity.py`)."""
    lanes = speed.shape[0]
    solver = dataclasses.replace(settings, deceleration_tolerance=None).resolved_solver(
        model, lanes
    )
    saveat = dfx.SaveAt(ts=ts, solver_state=True)
    solution = _diffeqsolve(
        model, speed, voltage, ts[-1], settings, saveat, solver, preenergised, ts
    )
    alive = _lane_alive(solver, solution.solver_state, lanes)
    return solution.ys, _status(solution, alive, solution.ys), _stats(solution, lanes)


def chunk_history_and_peaks(model, speed, voltage, ts, settings, preenergised):
    """One chunk of N lanes in ONE solve, for a report of the same crashes' histories and
    peaks: (states (T, state, N) at times `ts`, tracked maxima (Q, N), final states
    (state, N), status (N,), stats). The steps land on every time of `ts` and the peaks are
    located inside them as in `chunk_peaks`, with the deceleration error control of
    `settings` (so not meant for reverse-mode gradients of the histories, see
    `chunk_trajectory`): one compilation where `chunk_peaks` and `chunk_trajectory` take
    two."""
    return _tracked_solve(model, speed, voltage, ts[-1], settings, preenergised, ts)


# ---- chunks and devices -----------------------------------------------------------------------


def is_lane_leaf(leaf) -> bool:
    """A per-lane leaf: an array with a leading lane axis."""
    return eqx.is_array(leaf) and leaf.ndim >= 1


@contextlib.contextmanager
def _checks_without_callbacks():
    """Trace with Equinox's runtime checks giving NaN instead of raising through a host
    callback: an executable with a host callback cannot be stored in JAX's persistent
    compilation cache, and the engine reports every failure through the lanes' status codes
    (a NaN from a failed check is flagged as a non-finite lane). Private to equinox (its
    `EQX_ON_ERROR` setting, read when a check is traced); a user's explicit setting other than
    the default "raise" is kept."""
    from equinox import _errors

    previous = getattr(_errors, "EQX_ON_ERROR", None)
    if previous == "raise":
        _errors.EQX_ON_ERROR = "nan"
    try:
        yield
    finally:
        if previous is not None:
            _errors.EQX_ON_ERROR = previous


def _chunk_on_devices(chunk_fn, devices, lane_inputs, shared):
    """One chunk through `chunk_fn(lane_inputs, shared)`, split across `devices` when there are
    several: every device integrates its share of the lanes as its own ensemble, with its own
    step sizes and no communication."""
    with _checks_without_callbacks():
        return _run_chunk_traced(chunk_fn, devices, lane_inputs, shared)


_run_chunk = eqx.filter_jit(_chunk_on_devices)
_run_small_chunk = eqx.filter_jit(_chunk_on_devices, compiler_options=SMALL_ENSEMBLE_CPU_OPTIONS)


def _ensemble_compile_options(size: int, devices, traced: bool) -> dict | None:
    """XLA options of an ensemble of `size` lanes on `devices`: the quick ones of small
    untraced ensembles on the CPU, else None (XLA's defaults; inside a trace the solve is
    compiled with the caller's computation, under its options)."""
    return _compile_options(devices) if size <= SMALL_ENSEMBLE and not traced else None


def _chunk_runner(size: int, devices, traced: bool):
    """The runner of ensembles of `size` lanes on `devices`. Outside a trace, a call on one
    device goes through the program store (`jaxcrash._program_store`), so that a later
    process does not trace it again."""
    options = _ensemble_compile_options(size, devices, traced)
    jitted = _run_small_chunk if options else _run_chunk
    if traced or len(devices) != 1:
        return jitted
    return functools.partial(_run_stored, jitted, options)


def _run_stored(jitted, options, chunk_fn, devices, lane_inputs, shared):
    args = (chunk_fn, devices, lane_inputs, shared)
    return stored_call(_chunk_on_devices, devices[0], args, options, fallback=jitted)


def _run_chunk_traced(chunk_fn, devices, lane_inputs, shared):
    if len(devices) == 1:
        return chunk_fn(lane_inputs, shared)
    shared_arrays, shared_static = eqx.partition(shared, eqx.is_array)
    lane_arrays, lane_static = eqx.partition(lane_inputs, eqx.is_array)

    def local(lane_arrays, shared_arrays):
        return chunk_fn(
            eqx.combine(lane_arrays, lane_static),
            eqx.combine(shared_arrays, shared_static),
        )

    mesh = Mesh(np.asarray(devices), ("lanes",))
    specs = (
        jax.tree.map(lambda _: PartitionSpec("lanes"), lane_arrays),
        jax.tree.map(lambda _: PartitionSpec(), shared_arrays),
    )
    return jax.shard_map(
        local,
        mesh=mesh,
        in_specs=specs,
        out_specs=PartitionSpec("lanes"),
        check_vma=False,
    )(lane_arrays, shared_arrays)


MAX_AUTO_CHUNK = 4096


def chunk_layout(lanes: int, chunk_size: int | None, n_devices: int) -> tuple[int, int]:
    """(lanes per ensemble, devices used). An explicit `chunk_size` fixes the ensembles
    (lanes [k c, (k + 1) c) always share one solve, whatever the number of devices); None
    spreads the batch evenly over the devices in equal ensembles of at most `MAX_AUTO_CHUNK`
    (20,000 lanes on 2 devices: 6 ensembles of 3,334, three per device)."""
    if chunk_size is None:  # equal ensembles, a whole number of them per device
        rounds = -(-lanes // (n_devices * MAX_AUTO_CHUNK))
        chunk_size = -(-lanes // (n_devices * rounds))
    size = min(chunk_size, lanes)
    n_chunks = -(-lanes // size)
    return size, min(n_devices, n_chunks)


def _similarity_order(keys, lanes: int) -> np.ndarray | None:
    """Lane order that puts similar lanes into the same ensemble: sorted by the last key, then
    the one before, ... (None where a key is not concrete, e.g. traced for a gradient)."""
    if not keys or any(isinstance(k, jax.core.Tracer) for k in keys):
        return None
    return np.lexsort([np.broadcast_to(np.asarray(k), (lanes,)) for k in keys])


def run_in_chunks(
    chunk_fn, lane_inputs, shared, lanes: int, settings: SolverSettings, sort_keys=()
):
    """Evaluate `chunk_fn(lane_inputs, shared)` over `lanes` lanes in ensembles of
    `chunk_layout(...)` lanes and return its outputs (lane axis first on every leaf), in the
    order of the lanes.

    Every array leaf of `lane_inputs` has the lane axis first; `shared` holds what all lanes
    share. The last ensemble is padded with copies of its last lane (a copy changes neither
    the step sizes nor the results), so every ensemble has the same shape and compiles once.
    With several local devices, each device integrates one ensemble at a time; a traced call
    (inside `jax.jit`, `jax.grad`, ...) uses one device.

    With automatic ensembles (`settings.chunk_size` None) and more than one of them, the lanes
    are first sorted by `sort_keys` ((lanes,) arrays, the last one first): lanes of one
    ensemble share their steps, and similar lanes need their small steps at the same times
    (sorted by voltage, 20,000 random scenarios took 14 % fewer steps).

    Memory: outside a trace, each ensemble's outputs are written straight into their places
    in preallocated host arrays, so a batch holds its outputs once, not as a list of pieces,
    their concatenation and its reordering (1,000,000 lanes, 224 MB of outputs: peak RSS 1.4 GB
    instead of 2.4 GB)."""
    devices = tuple(jax.local_devices())
    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((lane_inputs, shared)))
    if traced:
        # One device. The reverse-mode rule of diffrax's checkpointed loop fails inside
        # `shard_map` (equinox compares the loop's example arguments with their sharding,
        # which `shard_map` changes).
        devices = devices[:1]
    size, n_used = chunk_layout(lanes, settings.chunk_size, len(devices))
    order = _similarity_order(sort_keys, lanes) if settings.chunk_size is None else None
    if order is not None and size < lanes:
        lane_inputs = jax.tree.map(lambda x: x[order] if is_lane_leaf(x) else x, lane_inputs)
    else:
        order = None
    pieces = _ensemble_outputs(chunk_fn, lane_inputs, shared, lanes, size, devices[:n_used], traced)
    if traced:
        outputs = [
            out if keep is None else jax.tree.map(lambda leaf: leaf[keep], out)  # noqa: B023
            for _, keep, out in pieces
        ]
        out = (
            outputs[0]
            if len(outputs) == 1
            else jax.tree.map(lambda *leaves: jnp.concatenate(leaves), *outputs)
        )
        return out if order is None else jax.tree.map(lambda leaf: leaf[np.argsort(order)], out)
    results = None

    def write(lanes_done, keep, out):
        nonlocal results
        out = jax.tree.map(np.asarray, out)
        if results is None:
            results = jax.tree.map(
                lambda leaf: np.empty((lanes,) + leaf.shape[1:], leaf.dtype), out
            )
        where = lanes_done if order is None else order[lanes_done]
        for target, leaf in zip(jax.tree.leaves(results), jax.tree.leaves(out), strict=True):
            target[where] = leaf if keep is None else leaf[keep]

    pending = None
    for piece in pieces:  # the next group is dispatched before the last one is waited for
        if pending is not None:
            write(*pending)
        pending = piece
    write(*pending)
    return jax.tree.map(jnp.asarray, results)


def _ensemble_outputs(chunk_fn, lane_inputs, shared, lanes: int, size: int, devices, traced):
    """Yield (lane indices, rows to keep, outputs) of every group of ensembles of `size`
    lanes, one ensemble per device: row `keep[i]` of the outputs is lane `indices[i]` (the
    other rows are padding; `keep` None: every row is kept). `traced`: called inside a trace
    (see `_chunk_runner`)."""
    starts = list(range(0, lanes, size))
    for first in range(0, len(starts), len(devices)):
        group = starts[first : first + len(devices)]
        index = np.concatenate(
            [np.minimum(np.arange(a, a + size), min(a + size, lanes) - 1) for a in group]
        )
        whole = len(index) == lanes and np.array_equal(index, np.arange(lanes))
        chunk = (
            lane_inputs
            if whole  # no gather: every operation outside the solve is compiled on its own
            else jax.tree.map(lambda x: x[index] if eqx.is_array(x) else x, lane_inputs)  # noqa: B023
        )
        run = _chunk_runner(size, devices, traced)
        out = run(chunk_fn, devices[: len(group)], chunk, shared)
        keep = np.concatenate(
            [np.arange(k * size, k * size + min(size, lanes - a)) for k, a in enumerate(group)]
        )
        yield index[keep], None if whole else keep, out
