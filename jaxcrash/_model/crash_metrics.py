"""Crash-engineering metrics from time histories on a uniform grid.

The paper reports peaks only; crash engineers judge a pulse by these (definitions below, with
their sources). All functions take arrays with the time axis last and any leading batch axes,
and are pure `jax.numpy` (differentiable almost everywhere, no Python loops over lanes).

Which mass is which: in the 4-DOF Dodge Neon model (Marzbanrad and Pahlavani 2011, the paper's
base model) M1 is the bumper and front structure, M2 the engine and engine room, M3 the body of
the vehicle (700 kg, the largest mass, where the passenger compartment and the sill/B-pillar
accelerometers of a crash test sit) and M4 the occupant. The **vehicle body is M3**: its
displacement is the crush of the front structure against the rigid barrier, its velocity and
acceleration are the vehicle pulse that OLC and ASI are defined on. The **occupant is M4**.

- `max_crush_m`: maximum dynamic crush, the largest displacement of the body toward the barrier
  (the barrier is rigid and every mass starts at 0, so this is the front-end deformation).
- `time_to_stop_s`: first time the body's velocity reaches zero (undefined, NaN, if it does not
  stop before t_end).
- `rebound_velocity_ms`: largest speed of the body away from the barrier after the stop
  (>= 0 m/s; 0 if it does not rebound).
- `occupant_clip3ms_ms2`: 3 ms clip of the occupant's deceleration (FMVSS 208 / ECE R94
  practice): the highest level the deceleration stays at or above continuously for 3 ms,
  max over t of min over [t, t + 3 ms].
- `olc_ms2`: Occupant Load Criterion (Kuebler et al. 2009; Euro NCAP, Full Width and MPDB
  protocols) from the body pulse: a virtual occupant flies freely for 65 mm relative to the
  vehicle, then decelerates at a constant rate so that it comes to the vehicle's velocity
  after a further 235 mm; that constant deceleration is the OLC [m/s^2]. It is undefined
  (NaN) where the 65 mm free flight or the 300 mm in all are not reached before t_end (at
  low impact speeds the virtual occupant, flying at the impact speed, does not get 300 mm
  ahead of the body in the simulated time). For a constant deceleration pulse a it is
  a * 300 / 235.
- `asi`: Acceleration Severity Index (EN 1317-1), longitudinal component only: the largest
  50 ms moving average of the body's acceleration divided by 12 g (the lateral and vertical
  terms are zero in a 1-D model).

Undefined is not failed: a lane whose solve succeeded (status 0) keeps NaN in `time_to_stop_s`
and `olc_ms2` where they are undefined, with the reasons in `UNDEFINED_REASONS`; strict JSON
outputs write them as `null` (`jaxcrash._output.formats`), and the CLI's table says "undefined" with
the reason.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxcrash._units import G

BODY, OCCUPANT = 2, 3  # indices of M3 and M4
OLC_FREE_FLIGHT_M = 0.065
OLC_RESTRAINT_M = 0.235
ASI_WINDOW_S = 0.050
ASI_LIMIT_X = 12.0 * G
CLIP_WINDOW_S = 0.003


UNDEFINED_REASONS = {
    "time_to_stop_s": "the body does not stop before t_end",
    "olc_ms2": "no complete free flight (65 mm) and restraint (235 mm) before t_end",
}


def t_end_range(n_points: int) -> tuple[float, float]:
    """(lowest, highest) simulated duration [s], lowest <= t_end < highest, for which the crash
    metrics' grid of `n_points` equally spaced times holds the 50 ms ASI window (t_end >= 50
    ms) and resolves the 3 ms clip (spacing below 6 ms, i.e. t_end < 6 ms x (n_points - 1)):
    0.05-3.6 s on the default 601 points."""
    return ASI_WINDOW_S, 2 * CLIP_WINDOW_S * (n_points - 1)


def check_metrics_t_end(t_end: float, n_points: int, name: str = "t_end") -> float:
    """`t_end` [s] as a float; `ValueError` naming `name` and the range of `t_end_range` where
    it is outside it (or not a finite number)."""
    lo, hi = t_end_range(n_points)
    if isinstance(t_end, bool) or not isinstance(t_end, (int, float)):
        raise ValueError(f"{name} {t_end!r} is invalid: must be a number of seconds")
    if not (math.isfinite(t_end) and lo <= t_end < hi):
        raise ValueError(
            f"{name} {t_end!r} s is invalid: must satisfy {lo:g} s <= t_end < {hi:g} s "
            f"(the crash metrics' grid of {n_points} points must hold the 50 ms ASI window "
            "and resolve the 3 ms clip)"
        )
    return float(t_end)


def _spacing(t: jax.Array) -> jax.Array:
    return t[..., 1] - t[..., 0]


def window_samples(t_end: float, n_points: int, window: float) -> int:
    """Grid intervals spanned by `window` seconds on `n_points` equally spaced times over
    [0, t_end]; ValueError where the grid cannot resolve it."""
    dt = float(t_end) / (n_points - 1)
    k = round(window / dt)
    if k < 1 or k >= n_points:
        raise ValueError(
            f"the time grid (spacing {dt:g} s over {n_points} points) cannot resolve a "
            f"{window:g} s window: use more points"
        )
    return k


def _concrete_window(t, window: float) -> int:
    flat = t.reshape(-1, t.shape[-1])[0]
    return window_samples(float(flat[-1] - flat[0]), t.shape[-1], window)


def clip_deceleration(t, deceleration, window: float = CLIP_WINDOW_S, k=None) -> jax.Array:
    """Highest level the deceleration stays at or above for `window` seconds [m/s^2]:
    max over t of min of `deceleration` over [t, t + window], of the piecewise-linear
    interpolant of the samples on a uniform grid (`k`, the window in grid intervals, where t
    is traced).

    The window's start runs continuously, not only over the samples: inside a grid interval
    both ends of the window move linearly, the samples strictly inside stay, and the best
    start is an end of the interval or where the two ends' values cross. Its error is second
    order in the spacing, where starts on the samples only are first order (on the default
    0.5 ms grid: 4e-4 relative against a 0.05 ms grid, against below 1e-4 for this one;
    `docs/decisions/0016-metrics-from-dense-output.md`)."""
    k = _concrete_window(t, window) if k is None else k
    d = deceleration
    n = d.shape[-1] - k - 1  # grid intervals a window's start can lie in
    start, start_next = d[..., :n], d[..., 1 : n + 1]
    end, end_next = d[..., k : k + n], d[..., k + 1 : k + 1 + n]
    inside = start_next
    for i in range(2, k + 1):  # k is a few tens; each slice is a whole-batch operation
        inside = jnp.minimum(inside, d[..., i : i + n])
    gap, gap_next = start - end, start_next - end_next  # start minus end, both interval ends
    crossing = gap * gap_next < 0
    fraction = jnp.where(crossing, gap / jnp.where(crossing, gap - gap_next, 1.0), 0.0)
    ends = jnp.maximum(jnp.minimum(start, end), jnp.minimum(start_next, end_next))
    best = jnp.where(crossing, jnp.maximum(ends, start + fraction * (start_next - start)), ends)
    return _max_by_index(jnp.minimum(best, inside))


def _take(a, index):
    return jnp.take_along_axis(a, index, -1)[..., 0]


def _max_by_index(values) -> jax.Array:
    """The largest entry along the last axis, its gradient going to that entry by index. (The
    gradient of a max reduction goes to the entries equal to the result; under jit XLA may
    recompute the entries with another rounding, so that none is equal and the gradient is
    lost: seen in batched gradients.)"""
    return _take(values, jnp.argmax(values, axis=-1)[..., None])


def _cumulative_trapezoid(t, f):
    dt = _spacing(t)[..., None]
    steps = 0.5 * (f[..., 1:] + f[..., :-1]) * dt
    return jnp.concatenate([jnp.zeros_like(f[..., :1]), jnp.cumsum(steps, axis=-1)], axis=-1)


def asi_longitudinal(t, acceleration, window: float = ASI_WINDOW_S, k=None) -> jax.Array:
    """EN 1317 Acceleration Severity Index from the longitudinal acceleration only:
    max over t of |mean of a over [t, t + window]| / 12 g (dimensionless; `k` as for
    `clip_deceleration`)."""
    k = _concrete_window(t, window) if k is None else k
    integral = _cumulative_trapezoid(t, acceleration)
    mean = (integral[..., k:] - integral[..., :-k]) / (k * _spacing(t)[..., None])
    return _max_by_index(jnp.abs(mean)) / ASI_LIMIT_X


def _first_crossing(t, f):
    """First time where f (increasing through 0) changes sign from < 0 to >= 0, by linear
    interpolation between samples; NaN where it never does. Also returns the index after it."""
    above = f >= 0
    index = jnp.argmax(above, axis=-1)
    found = jnp.any(above, axis=-1)
    before = jnp.maximum(index - 1, 0)
    f0 = jnp.take_along_axis(f, before[..., None], -1)[..., 0]
    f1 = jnp.take_along_axis(f, index[..., None], -1)[..., 0]
    t0 = jnp.take_along_axis(t, before[..., None], -1)[..., 0]
    t1 = jnp.take_along_axis(t, index[..., None], -1)[..., 0]
    weight = jnp.where(f1 > f0, -f0 / jnp.where(f1 > f0, f1 - f0, 1.0), 0.0)
    crossing = jnp.where(index == 0, t1, t0 + weight * (t1 - t0))
    return jnp.where(found, crossing, jnp.nan)


def time_to_stop(t, velocity) -> jax.Array:
    """First time [s] the velocity (time axis last) reaches zero; NaN if it does not."""
    return _first_crossing(jnp.broadcast_to(t, velocity.shape), -velocity)


def occupant_load_criterion(t, velocity, displacement) -> jax.Array:
    """OLC [m/s^2] of a vehicle pulse given the vehicle's velocity [m/s] and displacement [m]
    on a uniform grid starting at impact (definition in the module doc)."""
    t = jnp.broadcast_to(t, velocity.shape)
    v0 = velocity[..., :1]
    free_gap = v0 * t - displacement  # occupant flying freely, relative to the vehicle
    t1 = _first_crossing(t, free_gap - OLC_FREE_FLIGHT_M)[..., None]
    # Restrained phase from t1: constant deceleration that brings the occupant to the vehicle's
    # velocity at t2; its relative displacement at t2 is then
    #   v0 t2 - (v0 - v(t2)) (t2 - t1) / 2 - x(t2), to reach 65 + 235 mm.
    after = t > t1
    gap = v0 * t - 0.5 * (v0 - velocity) * (t - t1) - displacement
    total = OLC_FREE_FLIGHT_M + OLC_RESTRAINT_M
    t2 = _first_crossing(t, jnp.where(after, gap - total, -1.0))
    v2 = _interpolate(t, velocity, t2)
    return (v0[..., 0] - v2) / (t2 - t1[..., 0])


@jax.jit  # traced once per signature (every metric calls it twice)
def _hermite_interval_candidates(t0, t1, f0, f1, d0, d1):
    """The values of the cubic Hermite interpolant of f on [t0, t1] (values f0, f1 and
    derivatives d0, d1 at the ends) at the ends and at its critical points inside: its
    maximum over the interval is the largest of them."""
    h = t1 - t0
    m0, m1 = h * d0, h * d1  # derivatives with respect to s = (t - t0) / h

    def p(s):
        s2, s3 = s * s, s * s * s
        return (
            (2 * s3 - 3 * s2 + 1) * f0
            + (s3 - 2 * s2 + s) * m0
            + (-2 * s3 + 3 * s2) * f1
            + (s3 - s2) * m1
        )

    # p'(s) = A s^2 + B s + C. Every division below is by a number that is not negligible
    # against |B| + |C|: a tiny divisor (a denormal flushed to zero under jit, say) would give an
    # infinite partial derivative, and its product with the zero cotangent of an unselected
    # candidate a NaN gradient.
    A = 6 * (f0 - f1) + 3 * (m0 + m1)
    B = 6 * (f1 - f0) - 4 * m0 - 2 * m1
    C = m0
    size = 1e-12 * (jnp.abs(B) + jnp.abs(C))
    linear = jnp.abs(A) <= size
    a_safe = jnp.where(linear, 1.0, A)
    disc = B * B - 4 * a_safe * C
    real = ~linear & (disc > 0)
    root = jnp.where(real, jnp.sqrt(jnp.where(real, disc, 1.0)), 0.0)
    q = -0.5 * (B + jnp.where(B >= 0, root, -root))
    q_ok = real & (jnp.abs(q) > size)
    q_safe = jnp.where(q_ok, q, 1.0)
    b_ok = linear & (jnp.abs(B) > size)
    b_safe = jnp.where(b_ok, B, 1.0)
    candidates = [jnp.zeros_like(f0), jnp.ones_like(f0)]
    for s, ok in ((q / a_safe, real), (C / q_safe, q_ok), (-C / b_safe, b_ok)):
        candidates.append(jnp.where(ok, jnp.clip(s, 0.0, 1.0), 0.0))
    return [p(s) for s in candidates]


def refined_max(t, f, derivative) -> jax.Array:
    """max over t of f (time axis last) located between the samples: the largest maximum of
    the cubic Hermite interpolant (values and exact time derivatives at the samples) on the
    two intervals beside the largest sample. Its error is O(dt^4) in the value and, unlike the
    largest sample, its gradient with respect to parameters is that of the true maximum to
    O(dt^3) (the largest sample's is off by O(dt): d f / d p is taken at the wrong time)."""
    t = jnp.broadcast_to(t, f.shape)
    n = f.shape[-1]
    k = jnp.argmax(f, axis=-1)[..., None]
    candidates = [_take(f, k)]
    for lo in (jnp.maximum(k - 1, 0), jnp.minimum(k, n - 2)):
        hi = lo + 1
        candidates += _hermite_interval_candidates(
            _take(t, lo),
            _take(t, hi),
            _take(f, lo),
            _take(f, hi),
            _take(derivative, lo),
            _take(derivative, hi),
        )
    return _max_by_index(jnp.stack(candidates, axis=-1))


def _interpolate(t, f, at):
    """f at times `at` (one per lane) by linear interpolation on each lane's grid."""
    index = jnp.clip(jnp.sum(t <= at[..., None], axis=-1), 1, t.shape[-1] - 1)
    t0 = jnp.take_along_axis(t, (index - 1)[..., None], -1)[..., 0]
    t1 = jnp.take_along_axis(t, index[..., None], -1)[..., 0]
    f0 = jnp.take_along_axis(f, (index - 1)[..., None], -1)[..., 0]
    f1 = jnp.take_along_axis(f, index[..., None], -1)[..., 0]
    return f0 + (at - t0) / (t1 - t0) * (f1 - f0)


class CrashMetrics(eqx.Module):
    """Crash-engineering metrics of one crash, or of a batch (leading batch axis on every
    field). Definitions, sources and the choice of M3 as the vehicle body: module
    `jaxcrash._model.crash_metrics`.

    - `max_crush_m` [m], `time_to_stop_s` [s], `rebound_velocity_ms` [m/s] of the body (M3);
    - `occupant_clip3ms_ms2` [m/s^2]: 3 ms clip of the occupant's (M4) deceleration;
    - `olc_ms2` [m/s^2]: Occupant Load Criterion of the body pulse;
    - `asi` [-]: Acceleration Severity Index (longitudinal) of the body pulse.
    """

    max_crush_m: jax.Array
    time_to_stop_s: jax.Array
    rebound_velocity_ms: jax.Array
    occupant_clip3ms_ms2: jax.Array
    olc_ms2: jax.Array
    asi: jax.Array

    def to_dict(self) -> dict[str, float]:
        """One scenario's metrics as plain floats (SI units; the names are the JSON keys)."""
        if jnp.ndim(self.asi):
            raise ValueError("to_dict() needs a single scenario; index the batch first")
        return {name: float(getattr(self, name)) for name in CRASH_METRIC_NAMES}


CRASH_METRIC_NAMES = tuple(CrashMetrics.__dataclass_fields__)
CRASH_METRIC_UNITS = {
    "max_crush_m": "m",
    "time_to_stop_s": "s",
    "rebound_velocity_ms": "m/s",
    "occupant_clip3ms_ms2": "m/s^2",
    "olc_ms2": "m/s^2",
    "asi": "-",
}


def crash_metrics_from_histories(t, x, v, a, windows=None) -> CrashMetrics:
    """Metrics from time histories on a uniform grid starting at impact: `t` (..., T) [s];
    `x`, `v`, `a` (..., T, 4): displacement [m], velocity [m/s] and acceleration [m/s^2] of
    M1..M4 (a `Trajectory`'s fields). `windows`: the 3 ms and 50 ms windows in grid intervals
    (`window_samples`), needed where t is traced."""
    return crash_metrics_from_rows(
        t, x[..., BODY], v[..., BODY], a[..., BODY], a[..., OCCUPANT], windows
    )


def crash_metrics_from_rows(t, x_body, v_body, a_body, a_occupant, windows=None) -> CrashMetrics:
    """Metrics from the histories they need, on a uniform grid starting at impact: `t`
    (..., T) [s]; the body's (M3) displacement `x_body` [m], velocity `v_body` [m/s] and
    acceleration `a_body` [m/s^2], and the occupant's (M4) acceleration `a_occupant`
    [m/s^2], each (..., T). `windows` as for `crash_metrics_from_histories`."""
    k_clip, k_asi = (None, None) if windows is None else windows
    t = jnp.broadcast_to(t, x_body.shape)
    rebound = jnp.maximum(refined_max(t, -v_body, -a_body), 0.0)
    return CrashMetrics(
        max_crush_m=refined_max(t, x_body, v_body),
        time_to_stop_s=time_to_stop(t, v_body),
        rebound_velocity_ms=rebound,
        occupant_clip3ms_ms2=clip_deceleration(t, -a_occupant, k=k_clip),
        olc_ms2=occupant_load_criterion(t, v_body, x_body),
        asi=asi_longitudinal(t, a_body, k=k_asi),
    )
