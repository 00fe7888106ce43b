"""The batch engine: the one integration path of the package.

Every public function (`simulate`, `peaks`, and what is built on them) integrates its scenarios
here, as ONE diffrax solve of an ensemble state of shape `(state_size, N)`: the N lanes
(scenarios) lie along the trailing axis and advance with a shared step size, so each step is a
handful of vectorised array operations over all lanes instead of N separate solver loops
(vmapping `diffeqsolve` runs every lane's while-loop in lock-step with masked updates, which is
what makes the naive batched solve slow). The model's own `vector_field` is mapped over the
lanes; there is no second copy of the model.

Default solver: `LinearImplicitARK` (`jaxcrash._engine.imex`), Kennedy and Carpenter's
ARK4(3)6L[2]SA with each lane's Jacobian of the dynamic state implicit and the remainder
explicit, under a PID step-size controller whose error norm is the worst lane's RMS over the
dynamic state (the decision and its measurements: `docs/decisions/`, `benchmarks/RESULTS.md`).
Large batches are cut into ensembles of bounded size (bounded memory), run one after another;
with several local devices each device integrates one ensemble at a time (`shard_map`), with
its own step sizes.

Failures never raise inside the solve: each lane gets a status code
(`jaxcrash._model.outputs.STATUS_MESSAGES`) and the caller decides.

This module holds the settings and cuts a batch into ensembles across the devices; the solve of
one ensemble is in `jaxcrash._engine.ensemble`, and the model's functions mapped over the lanes in
`jaxcrash._engine.lanes`. `jaxcrash._engine.ensemble` imports diffrax (with optimistix and
lineax, a large share of an import's time), so it is imported only when an ensemble's solve is
traced: a call whose compiled program is stored (`jaxcrash._engine.program_store`) never needs it.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, PartitionSpec

from jaxcrash._engine import lanes as _lanes
from jaxcrash._engine.lanes import SMALL_ENSEMBLE, SMALL_ENSEMBLE_CPU_OPTIONS
from jaxcrash._model.outputs import INTERPOLATIONS
from jaxcrash._engine.program_store import stored_call, stored_stages

if TYPE_CHECKING:
    import diffrax as dfx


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
      deceleration peak in the fast transient right after impact (M2's) is located less
      accurately than the state; smaller multiples are more accurate for more steps (the
      measured trade-off: `benchmarks/RESULTS.md`, `docs/decisions/`). Lanes of a larger
      ensemble share smaller steps and are more accurate. It applies to peak solves
      (`peaks`, `peaks_and_crash_metrics`); `simulate` (which steps onto every output time)
      and `crash_metrics` run without it (see `chunk_trajectory`).
    - `peak_interpolation`: the cubic a peak is located on inside a step, in peak solves:
      `"hermite"` (default: end values and exact end slopes) or `"dense"` (end values and two
      inner values on the solver's dense output; see `jaxcrash._engine.tracking`). The dense cubic
      needs no deceleration control: with `deceleration_tolerance=None` it reaches the
      default's worst error with fewer steps, each costing two more model evaluations
      (errors and throughput: `benchmarks/RESULTS.md`). For forward runs only: without the
      deceleration control its reverse-mode derivatives of deceleration peaks are far less
      accurate.
    - `adjoint`: how reverse-mode gradients are taken, a diffrax adjoint. None (default): the
      engine's `jaxcrash.StoredStepsAdjoint()` (`jaxcrash._engine.adjoint`). For peak solves of
      ensembles of 1,024 lanes or more, its forward pass stores the accepted steps and its
      backward pass goes back over them one step at a time, cheaper there than diffrax's
      recursive checkpointing (`diffrax.RecursiveCheckpointAdjoint()`; the measured costs:
      `benchmarks/GRADIENTS.md`). Smaller ensembles, where the recursive checkpointing is
      faster, and the solves the
      adjoint does not cover (saved histories, other solvers) go to the recursive
      checkpointing. Such a differentiated solve has room for at least 1,024 steps (a single
      scenario: `max_steps`); beyond that its lanes are flagged as having hit the step limit.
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
    adjoint: dfx.AbstractAdjoint | None = None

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


DEFAULT_SETTINGS = SolverSettings()


# ---- one chunk --------------------------------------------------------------------------------


def chunk_peaks(model, speed, voltage, t_end, settings, preenergised):
    """One chunk of N lanes: (tracked maxima (Q, N), final states (state, N), status (N,),
    stats)."""
    from jaxcrash._engine.ensemble import tracked_solve  # see the module doc

    return tracked_solve(model, speed, voltage, t_end, settings, preenergised, None)[1:]


def chunk_trajectory(model, speed, voltage, ts, settings, preenergised):
    """One chunk of N lanes: (states (T, state, N) at times `ts`, status (N,), stats). The
    steps are made to land on every time of `ts`, so no interpolation is involved.

    The deceleration error control is off here (it serves the located peaks of `chunk_peaks`):
    with it, reverse-mode gradients of saved histories disagree with forward mode and finite
    differences, because the checkpointed backward pass's recomputation of the forward steps
    does not follow the same steps. Without it they agree to the tolerance
    `tests/test_sensitivity.py` asserts."""
    from jaxcrash._engine.ensemble import trajectory_solve  # see the module doc

    return trajectory_solve(model, speed, voltage, ts, settings, preenergised)


def chunk_metric_rows(model, speed, voltage, ts, settings, preenergised):
    """One chunk of N lanes for the crash metrics: (rows (T, 4, N) at times `ts`, status (N,),
    stats); the rows are those of `jaxcrash._engine.lanes.metric_rows` (body displacement,
    velocity and acceleration, occupant acceleration), read from the solver's dense output
    inside its steps, which do not land on `ts`. Without the deceleration error control, as
    `chunk_trajectory` (so that reverse-mode gradients hold)."""
    from jaxcrash._engine.ensemble import metric_rows_solve  # see the module doc

    return metric_rows_solve(model, speed, voltage, ts, settings, preenergised)


def chunk_peaks_and_metric_rows(model, speed, voltage, ts, settings, preenergised):
    """One chunk of N lanes in ONE solve, for the peaks and crash metrics of the same crashes:
    (rows (T, 4, N) at times `ts` as in `chunk_metric_rows`, tracked maxima (Q, N), final
    states (state, N), status (N,), stats). The steps, and so the peaks, are exactly those of
    `chunk_peaks` (the rows are read from the dense output), with the deceleration error
    control of `settings`: not meant for reverse-mode gradients of the rows (see
    `chunk_trajectory`)."""
    from jaxcrash._engine.ensemble import tracked_solve  # see the module doc

    return tracked_solve(model, speed, voltage, ts[-1], settings, preenergised, ts)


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
    return _lanes.compile_options(devices) if size <= SMALL_ENSEMBLE and not traced else None


def _chunk_runner(size: int, devices, traced: bool):
    """The runner of ensembles of `size` lanes on `devices`. Outside a trace, a call on one
    device goes through the program store (`jaxcrash._engine.program_store`), so that a later
    process does not trace it again."""
    options = _ensemble_compile_options(size, devices, traced)
    jitted = _run_small_chunk if options else _run_chunk
    if traced or len(devices) != 1:
        return jitted
    return functools.partial(_run_stored, jitted, options)


def _run_stored(jitted, options, chunk_fn, devices, lane_inputs, shared):
    args = (chunk_fn, devices, lane_inputs, shared)
    if not isinstance(chunk_fn, StagedChunk):
        return stored_call(_chunk_on_devices, devices[0], args, options, fallback=jitted)
    stages = [
        (_chunk_on_devices, (chunk_fn.solve, devices, lane_inputs, shared)),
        (_finish_chunk, (chunk_fn.finish, lane_inputs, shared)),
    ]
    finish = _run_small_finish if options else _run_finish

    def unstored():  # the same two programs (so the same results to the last bit)
        solved = jitted(chunk_fn.solve, devices, lane_inputs, shared)
        return finish(chunk_fn.finish, lane_inputs, shared, solved)

    return stored_stages(stages, devices[0], options, unstored)


def _finish_chunk(finish, lane_inputs, shared, solved):
    """The second stage of a `StagedChunk` on one device (`_run_stored`)."""
    with _checks_without_callbacks():
        return finish(lane_inputs, shared, solved)


_run_finish = eqx.filter_jit(_finish_chunk)
_run_small_finish = eqx.filter_jit(_finish_chunk, compiler_options=SMALL_ENSEMBLE_CPU_OPTIONS)


class StagedChunk(NamedTuple):
    """A chunk function in two stages: `finish(lane_inputs, shared, solve(lane_inputs,
    shared))`. Outside a trace on one device the stages are two programs, stored apart and
    compiled one after the other (`jaxcrash._engine.program_store.stored_stages`). Two programs'
    results differ from one program's in the last bits, so with the store off the stages are
    the same two programs, and a result does not depend on the cache. Inside a trace, or
    across devices, they are one program, as any chunk function."""

    solve: Callable
    finish: Callable


def _apply(chunk_fn, lane_inputs, shared):
    """`chunk_fn(lane_inputs, shared)`, also of a `StagedChunk`."""
    if isinstance(chunk_fn, StagedChunk):
        return chunk_fn.finish(lane_inputs, shared, chunk_fn.solve(lane_inputs, shared))
    return chunk_fn(lane_inputs, shared)


def _run_chunk_traced(chunk_fn, devices, lane_inputs, shared):
    if len(devices) == 1:
        return _apply(chunk_fn, lane_inputs, shared)
    shared_arrays, shared_static = eqx.partition(shared, eqx.is_array)
    lane_arrays, lane_static = eqx.partition(lane_inputs, eqx.is_array)

    def local(lane_arrays, shared_arrays):
        return _apply(
            chunk_fn,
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
    order of the lanes: NumPy arrays on the host outside a trace, traced arrays inside one.

    Every array leaf of `lane_inputs` has the lane axis first; `shared` holds what all lanes
    share. The last ensemble is padded with copies of its last lane (a copy changes neither
    the step sizes nor the results), so every ensemble has the same shape and compiles once.
    With several local devices, each device integrates one ensemble at a time, and a last
    group with fewer ensembles than devices repeats its last ensemble on the others, so that
    every group runs the same program; a traced call (inside `jax.jit`, `jax.grad`, ...) uses
    one device.

    With automatic ensembles (`settings.chunk_size` None) and more than one of them, the lanes
    are first sorted by `sort_keys` ((lanes,) arrays, the last one first): lanes of one
    ensemble share their steps, and similar lanes need their small steps at the same times
    (fewer steps in all).

    Memory: outside a trace, each ensemble's outputs are written straight into their places
    in preallocated host arrays, so a batch holds its outputs once, not as a list of pieces,
    their concatenation and its reordering."""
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
    return results


def _ensemble_outputs(chunk_fn, lane_inputs, shared, lanes: int, size: int, devices, traced):
    """Yield (lane indices, rows to keep, outputs) of every group of ensembles of `size`
    lanes, one ensemble per device: row `keep[i]` of the outputs is lane `indices[i]` (the
    other rows are padding; `keep` None: every row is kept). `traced`: called inside a trace
    (see `_chunk_runner`)."""
    starts = list(range(0, lanes, size))
    for first in range(0, len(starts), len(devices)):
        group = starts[first : first + len(devices)]
        # A last group short of ensembles repeats its last one on the idle devices: the
        # group's program is then the one already compiled for every device, where fewer
        # devices would compile another, which costs more than one ensemble's run on a core
        # that would otherwise wait.
        padded = group + group[-1:] * (len(devices) - len(group))
        index = np.concatenate(
            [np.minimum(np.arange(a, a + size), min(a + size, lanes) - 1) for a in padded]
        )
        whole = len(index) == lanes and np.array_equal(index, np.arange(lanes))
        chunk = (
            lane_inputs
            if whole  # no gather: every operation outside the solve is compiled on its own
            else jax.tree.map(lambda x: x[index] if eqx.is_array(x) else x, lane_inputs)  # noqa: B023
        )
        run = _chunk_runner(size, devices, traced)
        out = run(chunk_fn, devices, chunk, shared)
        keep = np.concatenate(
            [np.arange(k * size, k * size + min(size, lanes - a)) for k, a in enumerate(group)]
        )
        yield index[keep], None if whole else keep, out
