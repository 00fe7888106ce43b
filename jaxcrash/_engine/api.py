"""Public entry points: `simulate` (time histories) and `peaks` (peak metrics).

Both take one scenario or a batch: `speed`, `voltage` and any model parameter may be a scalar or
an array with a leading `(N,)` axis; the batch goes through the batch engine
(`jaxcrash._engine.solve`) as ensemble solves of up to `settings.chunk_size` lanes.
Speeds are in m/s, voltages in V, times in s.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._model.crash_metrics import (
    ASI_WINDOW_S,
    CLIP_WINDOW_S,
    CrashMetrics,
    check_metrics_t_end,
    crash_metrics_from_rows,
    window_samples,
)
from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY, check_count
from jaxcrash._engine.inputs import check_t_end, prepare
from jaxcrash._engine.lanes import model_axes
from jaxcrash._model.outputs import (
    STATUS_MESSAGES,
    STATUS_OK,
    Peaks,
    mask_failed,
    peaks_from_tracking,
)
from jaxcrash._model.models import AbstractCrashModel
from jaxcrash._engine.solve import (
    DEFAULT_SETTINGS,
    SolverSettings,
    StagedChunk,
    chunk_metric_rows,
    chunk_peaks,
    chunk_peaks_and_metric_rows,
    chunk_trajectory,
    is_lane_leaf,
    run_in_chunks,
)
from jaxcrash._model.trajectory import Trajectory, trajectory_from_states


class SimulationError(RuntimeError):
    """A solve failed (step limit, solver failure or non-finite state)."""


def _peaks_chunk(lane_inputs, shared):
    (lane_model, speed, voltage), (shared_model, t_end, settings, preenergised) = (
        lane_inputs,
        shared,
    )
    model = eqx.combine(lane_model, shared_model)
    tracked, y_end, status, stats = chunk_peaks(
        model, speed, voltage, t_end, settings, preenergised
    )
    assemble = jax.vmap(peaks_from_tracking, in_axes=(model_axes(model), -1, -1, 0))
    return assemble(model, tracked, y_end, status), stats


def _trajectory_chunk(lane_inputs, shared):
    (lane_model, speed, voltage), (shared_model, ts, settings, preenergised) = (
        lane_inputs,
        shared,
    )
    model = eqx.combine(lane_model, shared_model)
    states, status, stats = chunk_trajectory(model, speed, voltage, ts, settings, preenergised)

    def lane(model, states, voltage, status):
        traj = trajectory_from_states(model, ts, states, voltage, status)
        return mask_failed(traj, status)

    assemble = jax.vmap(lane, in_axes=(model_axes(model), -1, 0, 0))
    return assemble(model, states, voltage, status), stats


def _lane_crash_metrics(ts, rows, windows) -> CrashMetrics:
    """Crash metrics of one lane from its metric rows (T, 4) at the grid times `ts`
    (`jaxcrash._engine.lanes.metric_rows`)."""
    return crash_metrics_from_rows(ts, *jnp.unstack(rows, axis=-1), windows)


def _grid_inputs(lane_inputs, shared):
    """(model, speed, voltage, grid times, window sizes, settings, preenergised) of a chunk
    of a crash-metrics solve."""
    (lane_model, speed, voltage), (shared_model, (ts, windows), settings, preenergised) = (
        lane_inputs,
        shared,
    )
    model = eqx.combine(lane_model, shared_model)
    return model, speed, voltage, ts, windows, settings, preenergised


def _crash_solve(lane_inputs, shared):
    model, speed, voltage, ts, _, settings, preenergised = _grid_inputs(lane_inputs, shared)
    return chunk_metric_rows(model, speed, voltage, ts, settings, preenergised)


def _crash_metrics_of(lane_inputs, shared, solved):
    _, _, _, ts, windows, _, _ = _grid_inputs(lane_inputs, shared)
    rows, status, stats = solved

    def lane(rows, status):
        return mask_failed(_lane_crash_metrics(ts, rows, windows), status), status

    return jax.vmap(lane, in_axes=(-1, 0))(rows, status), stats


def _crash_and_peaks_solve(lane_inputs, shared):
    model, speed, voltage, ts, _, settings, preenergised = _grid_inputs(lane_inputs, shared)
    return chunk_peaks_and_metric_rows(model, speed, voltage, ts, settings, preenergised)


def _crash_and_peaks_of(lane_inputs, shared, solved):
    model, _, _, ts, windows, _, _ = _grid_inputs(lane_inputs, shared)
    rows, tracked, y_end, status, stats = solved

    def lane(model, rows, tracked, y_end, status):
        metrics = _lane_crash_metrics(ts, rows, windows)
        return peaks_from_tracking(model, tracked, y_end, status), mask_failed(metrics, status)

    assemble = jax.vmap(lane, in_axes=(model_axes(model), -1, -1, -1, 0))
    return assemble(model, rows, tracked, y_end, status), stats


# The solve and the metrics compile at once (see `StagedChunk`).
_crash_chunk = StagedChunk(_crash_solve, _crash_metrics_of)
_crash_and_peaks_chunk = StagedChunk(_crash_and_peaks_solve, _crash_and_peaks_of)


def _run(chunk_fn, model, speed, voltage, extra, settings, preenergised, shape):
    """Run a batch (or one scenario as a batch of one) through the engine."""
    lanes = shape[0] if shape else 1
    speed, voltage = jnp.reshape(speed, (lanes,)), jnp.reshape(voltage, (lanes,))
    lane_model, shared_model = eqx.partition(model, is_lane_leaf)
    lane_inputs = (lane_model, speed, voltage)
    shared = (shared_model, extra, settings, preenergised)
    result = run_in_chunks(chunk_fn, lane_inputs, shared, lanes, settings, (speed, voltage))
    if not shape:
        result = jax.tree.map(lambda leaf: leaf[0], result)
    # Host results onto the device without an operation to compile (`jnp.asarray` of a NumPy
    # array compiles one per dtype, as indexing a device array does per shape).
    traced = any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(result))
    return result if traced else jax.device_put(result)


def _check_n_points(n_points) -> None:
    if not isinstance(n_points, (int, np.integer)) or isinstance(n_points, bool):
        raise ValueError(f"n_points {n_points!r} is invalid: must be an integer >= 2")
    check_count("n_points", int(n_points), MAX_POINTS, MAX_POINTS_WHY, minimum=2)


def _check_times(times) -> np.ndarray:
    times = np.asarray(times, dtype=float)
    if times.ndim != 1 or times.size < 2:
        raise ValueError(f"times of shape {times.shape} are invalid: need a 1-D array of >= 2")
    check_count("the number of times", times.size, MAX_POINTS, MAX_POINTS_WHY, minimum=2)
    if not np.all(np.isfinite(times)) or times[0] < 0 or np.any(np.diff(times) <= 0):
        raise ValueError("times are invalid: need finite, strictly increasing values from >= 0 s")
    return times


def _report_failures(status, raise_on_failure):
    if isinstance(status, jax.core.Tracer):
        return
    status = np.asarray(status)
    failed = status != STATUS_OK
    if not failed.any():
        return
    first = int(status[failed].flat[0])
    reason = STATUS_MESSAGES.get(first, f"status {first}")
    if raise_on_failure is None:
        raise_on_failure = status.ndim == 0
    if raise_on_failure:
        where = "" if status.ndim == 0 else f" in {int(failed.sum())} of {status.size} lanes"
        raise SimulationError(f"simulation failed{where}: {reason}")
    warnings.warn(
        f"{int(failed.sum())} of {status.size} lanes failed (first: {reason}); their results are "
        "NaN and flagged in .status",
        RuntimeWarning,
        stacklevel=3,
    )


def peaks(
    model: AbstractCrashModel,
    speed,
    voltage=0.0,
    *,
    t_end=0.3,
    preenergised: bool = False,
    settings: SolverSettings = DEFAULT_SETTINGS,
    raise_on_failure: bool | None = None,
    return_stats: bool = False,
) -> Peaks:
    """Peak metrics of a crash into a rigid barrier.

    **Arguments:**

    - `model`: `BaseModel()` or `ProposedModel()`, possibly with batched parameters.
    - `speed`: impact speed [m/s], scalar or (N,).
    - `voltage`: applied MR voltage [V], scalar or (N,), within the model's valid range
      (ignored by the base model).
    - `t_end`: simulated duration [s] (default 0.3).
    - `preenergised`: start the coil at the applied voltage (u(0) = V) instead of u(0) = 0.
    - `settings`: solver and tolerances (default: see `SolverSettings`).
    - `raise_on_failure`: raise `SimulationError` if a lane fails. Default: raise for a single
      scenario; for a batch, warn, set the failed lanes to NaN and flag them in `.status`.
    - `return_stats`: also return the solver statistics (steps taken per lane).

    **Returns:** a `Peaks` module (fields with the batch shape as leading axes); with
    `return_stats`, the tuple `(peaks, stats)`.

    Maxima are located inside each solver step (cubic Hermite interpolation with exact time
    derivatives), not picked from saved points. Invalid inputs raise `ValueError`.
    """
    model, speed, voltage, t_end, shape = prepare(model, speed, voltage, t_end)
    result, stats = _run(_peaks_chunk, model, speed, voltage, t_end, settings, preenergised, shape)
    _report_failures(result.status, raise_on_failure)
    return (result, stats) if return_stats else result


def simulate(
    model: AbstractCrashModel,
    speed,
    voltage=0.0,
    *,
    t_end=0.3,
    n_points: int = 601,
    times=None,
    preenergised: bool = False,
    settings: SolverSettings = DEFAULT_SETTINGS,
    raise_on_failure: bool | None = None,
    return_stats: bool = False,
) -> Trajectory:
    """Time histories of a crash on `n_points` equally spaced times over [0, t_end].

    Arguments as for `peaks`; `n_points` (2-10,000, `jaxcrash._bounds.MAX_POINTS`) sets the
    output grid (the solver's steps land on every output time, so no interpolation is
    involved). `times`: explicit output times [s]
    instead (1-D, strictly increasing, from >= 0; the solve then ends at the last one and
    `t_end` is ignored), e.g. a measured pulse's sample times. Returns a `Trajectory`:
    displacements, velocities and accelerations of the four masses, the MR internal variables,
    the stage forces, the cumulative energy of every element and the energy-balance residual.
    """
    if times is None:
        _check_n_points(n_points)
    else:
        times = _check_times(times)
        t_end = float(times[-1])
    model, speed, voltage, t_end, shape = prepare(model, speed, voltage, t_end)
    ts = jnp.linspace(0.0, t_end, int(n_points)) if times is None else jnp.asarray(times)
    result, stats = _run(
        _trajectory_chunk, model, speed, voltage, ts, settings, preenergised, shape
    )
    _report_failures(result.status, raise_on_failure)
    return (result, stats) if return_stats else result


CRASH_METRICS_POINTS = 601  # 0.5 ms over the default 0.3 s
CRASH_METRICS_CHUNK = 512  # lanes per ensemble: each holds its whole history in memory


def _metrics_inputs(model, speed, voltage, t_end, n_points, settings):
    """Validated inputs of a crash-metrics solve: (model, speed, voltage, (grid times, window
    sizes in grid intervals), settings, batch shape); ensembles of at most
    `CRASH_METRICS_CHUNK` lanes unless `settings.chunk_size` says otherwise."""
    _check_n_points(n_points)
    if not isinstance(t_end, jax.core.Tracer):  # the range the windows below need
        check_metrics_t_end(check_t_end(t_end), int(n_points))
    windows = tuple(  # from the Python t_end: under jit, prepare's t_end is traced
        window_samples(check_t_end(t_end), int(n_points), w) for w in (CLIP_WINDOW_S, ASI_WINDOW_S)
    )
    model, speed, voltage, t_end, shape = prepare(model, speed, voltage, t_end)
    if settings.chunk_size is None:
        lanes = shape[0] if shape else 1
        if lanes > CRASH_METRICS_CHUNK:
            settings = dataclasses.replace(settings, chunk_size=CRASH_METRICS_CHUNK)
    ts = jnp.linspace(0.0, t_end, int(n_points))
    return model, speed, voltage, (ts, windows), settings, shape


def crash_metrics(
    model: AbstractCrashModel,
    speed,
    voltage=0.0,
    *,
    t_end=0.3,
    n_points: int = CRASH_METRICS_POINTS,
    preenergised: bool = False,
    settings: SolverSettings = DEFAULT_SETTINGS,
    raise_on_failure: bool | None = None,
) -> CrashMetrics:
    """Crash-engineering metrics: maximum dynamic crush, time to stop and rebound velocity of
    the vehicle body (M3), the occupant's (M4) 3 ms clip deceleration, and the Occupant Load
    Criterion and Acceleration Severity Index of the body pulse (definitions and sources in
    `docs/model.md`).

    Arguments as for `peaks`; the metrics come from the solution on `n_points` equally spaced
    times over [0, t_end] (default 0.5 ms apart: fine enough for the 3 ms clip and the 50 ms
    ASI window; every metric within 1e-4 of its value on a 0.05 ms grid,
    `docs/decisions/0016-metrics-from-dense-output.md`), read from the solver's dense output
    inside its steps: the steps do not land on the grid. Without the deceleration error
    control (so that reverse-mode gradients hold, see `jaxcrash._engine.solve.chunk_trajectory`).
    Batches run in ensembles of at most 512 lanes unless `settings.chunk_size` says otherwise
    (each ensemble holds the metrics' histories in memory).
    Returns a `CrashMetrics` module (fields with the batch shape as leading axes).

    **Raises** `ValueError` (before any solve) for invalid inputs, among them a `t_end`
    outside `jaxcrash._model.crash_metrics.t_end_range(n_points)` (0.05 s <= t_end < 3.6 s on the
    default 601 points). A lane that succeeded keeps NaN in a metric that is undefined for
    it (`time_to_stop_s`: no stop before t_end; `olc_ms2`: no complete free flight and
    restraint before t_end; `jaxcrash._model.crash_metrics.UNDEFINED_REASONS`).
    """
    model, speed, voltage, grid, settings, shape = _metrics_inputs(
        model, speed, voltage, t_end, n_points, settings
    )
    (metrics, status), _ = _run(
        _crash_chunk, model, speed, voltage, grid, settings, preenergised, shape
    )
    _report_failures(status, raise_on_failure)
    return metrics


def peaks_and_crash_metrics(
    model: AbstractCrashModel,
    speed,
    voltage=0.0,
    *,
    t_end=0.3,
    n_points: int = CRASH_METRICS_POINTS,
    preenergised: bool = False,
    settings: SolverSettings = DEFAULT_SETTINGS,
    raise_on_failure: bool | None = None,
) -> tuple[Peaks, CrashMetrics]:
    """`peaks(...)` and `crash_metrics(...)` of the same crashes from ONE solve (one
    compilation instead of two: what `jaxcrash simulate` prints). Arguments as for
    `crash_metrics`.

    The solve makes the steps of `peaks`, so its peaks are those of `peaks`; the metrics'
    histories are read from the dense output inside those steps, which costs a model
    evaluation at every grid time but no extra step (throughput against `peaks`:
    `benchmarks/MONTECARLO.md`). The deceleration error
    control of `settings` applies, as in `peaks`, so the metrics differ from those of
    `crash_metrics` (which runs without it) to the solver's accuracy; for reverse-mode
    gradients use `peaks` and `crash_metrics` (see `jaxcrash._engine.solve.chunk_trajectory`).
    """
    model, speed, voltage, grid, settings, shape = _metrics_inputs(
        model, speed, voltage, t_end, n_points, settings
    )
    (result, metrics), _ = _run(
        _crash_and_peaks_chunk, model, speed, voltage, grid, settings, preenergised, shape
    )
    _report_failures(result.status, raise_on_failure)
    return result, metrics
