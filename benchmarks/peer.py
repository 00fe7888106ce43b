"""The compiled CPU peer of the batch engine: what a performance-minded user writes instead.

    bash benchmarks/install_peer.sh           # once: numba (`peer` extra) and numbalsoda's LSODA
    python benchmarks/peer.py                 # writes benchmarks/RESULTS-peer.md
    python benchmarks/peer.py --quick         # small sizes, a smoke run: prints, writes nothing

The peer: the proposed model's right-hand side as a numba `cfunc` (the equations of
`tests/reference.py`, the parameters of `jaxcrash.ProposedModel().params()`), integrated by
compiled LSODA (`numbalsoda.lsoda`) on a dense output grid, 2 us apart up to 2 ms (M2's
deceleration peaks near 0.3 ms) and 0.05 ms apart from there to t_end = 0.3 s, the scenarios
spread over the cores with `numba.njit(parallel=True)` and `prange`. Its peaks (displacement
and deceleration of the four masses, the four stage forces, the MR force among them) are the
largest values on that grid; its crash metrics come from the grid's 601 times 0.5 ms apart
(all on the dense grid), with the definitions of `docs/model.md` on the grid that
`jaxcrash.crash_metrics` uses by default, so that the peer and the engine compute the same
quantities. Its rtol is swept (atol = rtol x 1e-2, as the suite's other rows).

Measured in the same run, on the same scenarios (the suite's: speeds uniform 20-100 km/h,
voltages uniform 0-2.5 V, `engine.py`'s seeding): `jaxcrash.peaks` and
`jaxcrash.peaks_and_crash_metrics` with the default settings and with
`SolverSettings(deceleration_tolerance=1)`, and scipy `solve_ivp(LSODA)` called from Python one
scenario at a time (the first-time user's row, as in `engine.py`). Accuracy: the worst relative
peak error over the first scenarios against scipy Radau at rtol 1e-11 (`tests/reference.py`,
loaded from its file), and the worst relative crash-metric error against the same metrics of
Radau histories at rtol 1e-11. Throughputs exclude compilation (numba's and XLA's): every
method runs once before it is timed; the methods are then timed in turn, round after round, and
the best round is reported.

`engine.py` can add these rows to its own table with `peer_rows` (its scenarios, its reference
peak vectors) and `matched_ratios`.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import platform
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from datetime import datetime, timezone
from multiprocessing import get_context
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

KMH = 1 / 3.6
G = 9.80665  # standard gravity [m/s^2], the 12 g of the ASI
STAGES = ("bumper", "mr", "spring", "piston")
METRICS = (
    "max_crush_m",
    "time_to_stop_s",
    "rebound_velocity_ms",
    "occupant_clip3ms_ms2",
    "olc_ms2",
    "asi",
)
T_END = 0.3
RTOLS = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9)
METRICS_POINTS = 601  # the default grid of `jaxcrash.crash_metrics` (`n_points`)
ENGINE_SETTINGS = (
    ("default settings", {}),
    ("deceleration_tolerance=1", {"deceleration_tolerance": 1.0}),
)
MXSTEP = 100_000  # LSODA's step limit per output interval

# The parameter vector of the cfunc, in this order; the applied voltage follows it.
PARAMETERS = (
    "vehicle.M1", "vehicle.M2", "vehicle.M3", "vehicle.M4",
    "vehicle.k", "vehicle.k1b", "vehicle.k2b", "vehicle.k3b",
    "vehicle.c", "vehicle.c1b", "vehicle.c2b", "vehicle.c3b",
    "mr.c0a", "mr.c0b", "mr.c1a", "mr.c1b", "mr.alpha_a", "mr.alpha_b", "mr.k0", "mr.k1",
    "mr.gamma", "mr.beta", "mr.A", "mr.n", "mr.eta",
    "absorber.k2", "absorber.k3", "absorber.c3",
)  # fmt: skip
(
    M1, M2, M3, M4, K, K1B, K2B, K3B, C, C1B, C2B, C3B,
    C0A, C0B, C1A, C1B_MR, ALPHA_A, ALPHA_B, K0, K1, GAMMA, BETA, A_BW, N_BW, ETA,
    K2, K3, C3,
) = range(len(PARAMETERS))  # fmt: skip
VOLTAGE = len(PARAMETERS)


def scenarios(n, seed=0):
    """The suite's scenarios (as `engine.py` draws them): speeds [m/s], voltages [V]; two
    streams, so that the first n are the same whatever n is."""
    speeds = np.random.default_rng([seed, 0]).uniform(20, 100, n) * KMH
    return speeds, np.random.default_rng([seed, 1]).uniform(0, 2.5, n)


def dense_grid():
    """(output times [s], indices of the 601 metric times in them): 2 us apart to 2 ms, then
    0.05 ms apart to t_end, built from integers so that the metric times are exact."""
    fine = np.arange(1001) * 2e-6
    coarse = 0.002 + np.arange(1, 5961) * 5e-5
    t = np.concatenate([fine, coarse])
    m = np.arange(METRICS_POINTS)  # t = m x 0.5 ms
    index = np.where(m <= 4, m * 250, 1000 + (m - 4) * 10)
    assert np.allclose(t[index], np.linspace(0.0, T_END, METRICS_POINTS), rtol=0, atol=1e-15)
    return t, index


def model_parameters() -> np.ndarray:
    """The proposed model's default parameters, in the order of `PARAMETERS`."""
    import jaxcrash as jc

    params = jc.ProposedModel().params()
    if float(params["mr.x0"]) != 0.0:  # the reference's equations have no spring offset
        raise ValueError("the peer's equations assume mr.x0 = 0")
    return np.array([float(params[name]) for name in PARAMETERS])


# ---- the numba peer -------------------------------------------------------------------------


def build_peer():
    """Compile nothing yet: define the cfunc and the parallel batch solver. Returns
    (`solve_batch`, the cfunc's address, `crash_metrics_1d`)."""
    import numba as nb
    from numbalsoda import lsoda, lsoda_sig

    @nb.njit(inline="always")
    def parts(y, p):
        """Rates and observables of the proposed model at state y (11): the equations of
        tests/reference.py `_proposed_parts`; p: parameters then the voltage."""
        x1, x2, x3, x4, v1, v2, v3, v4, yy, z, u = (
            y[0], y[1], y[2], y[3], y[4], y[5], y[6], y[7], y[8], y[9], y[10]
        )  # fmt: skip
        alpha = p[ALPHA_A] + p[ALPHA_B] * u
        c0 = p[C0A] + p[C0B] * u
        c1 = p[C1A] + p[C1B_MR] * u
        s = c0 + c1
        g = alpha * z + c0 * (v2 - v1) + p[K0] * (x2 - yy)
        ydot = v1 + g / s
        fd = c1 / s * g
        w = v2 - ydot
        n = p[N_BW]
        az = abs(z)
        zdot = -p[GAMMA] * z * abs(w) * az ** (n - 1.0) - p[BETA] * w * az**n + p[A_BW] * w
        udot = -p[ETA] * (u - p[VOLTAGE])
        f_mr = fd + p[K1] * (x2 - x1)
        k1 = p[K1]
        K1_ = 2.0 * k1 + p[K1B]
        K2_ = 2.0 * p[K2] + p[K2B]
        K3_ = 2.0 * p[K3] + p[K3B]
        C3_ = 2.0 * p[C3] + p[C3B]
        a1 = -(p[C] * v1 - 2.0 * fd + p[C1B] * (v1 - v2) + K1_ * (x1 - x2) + p[K] * x1) / p[M1]
        a2 = -(
            2.0 * fd + p[C1B] * (v2 - v1) + p[C2B] * (v2 - v3) + K1_ * (x2 - x1)
            + K2_ * (x2 - x3)
        ) / p[M2]  # fmt: skip
        a3 = -(C3_ * (v3 - v4) + p[C2B] * (v3 - v2) + K2_ * (x3 - x2) + K3_ * (x3 - x4)) / p[M3]
        a4 = -(C3_ * (v4 - v3) + K3_ * (x4 - x3)) / p[M4]
        bumper = 0.5 * (p[C] * v1 + p[K] * x1)
        spring = p[K2] * (x3 - x2)
        piston = p[C3] * (v4 - v3) + p[K3] * (x4 - x3)
        return a1, a2, a3, a4, ydot, zdot, udot, bumper, f_mr, spring, piston

    @nb.cfunc(lsoda_sig)
    def rhs(t, y, dy, p):
        a1, a2, a3, a4, ydot, zdot, udot, _, _, _, _ = parts(y, p)
        dy[0] = y[4]
        dy[1] = y[5]
        dy[2] = y[6]
        dy[3] = y[7]
        dy[4] = a1
        dy[5] = a2
        dy[6] = a3
        dy[7] = a4
        dy[8] = ydot
        dy[9] = zdot
        dy[10] = udot

    @nb.njit
    def hermite_max(t0, t1, f0, f1, d0, d1):
        """Largest value of the cubic Hermite interpolant on [t0, t1] at its ends and its
        critical points inside (jaxcrash's `refined_max`, docs/model.md)."""
        h = t1 - t0
        m0, m1 = h * d0, h * d1
        A = 6 * (f0 - f1) + 3 * (m0 + m1)
        B = 6 * (f1 - f0) - 4 * m0 - 2 * m1
        Cc = m0
        size = 1e-12 * (abs(B) + abs(Cc))
        best = max(f0, f1)
        roots = np.empty(3)
        k = 0
        if abs(A) <= size:
            if abs(B) > size:
                roots[k] = -Cc / B
                k += 1
        else:
            disc = B * B - 4 * A * Cc
            if disc > 0:
                root = math.sqrt(disc)
                q = -0.5 * (B + (root if B >= 0 else -root))
                roots[k] = q / A
                k += 1
                if abs(q) > size:
                    roots[k] = Cc / q
                    k += 1
        for j in range(k):
            s = min(max(roots[j], 0.0), 1.0)
            s2, s3 = s * s, s * s * s
            value = (
                (2 * s3 - 3 * s2 + 1) * f0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * f1
                + (s3 - s2) * m1
            )  # fmt: skip
            best = max(best, value)
        return best

    @nb.njit
    def refined_max(t, f, d):
        n = f.size
        k = int(np.argmax(f))
        best = f[k]
        for lo in (max(k - 1, 0), min(k, n - 2)):
            best = max(best, hermite_max(t[lo], t[lo + 1], f[lo], f[lo + 1], d[lo], d[lo + 1]))
        return best

    @nb.njit
    def first_crossing(t, f):
        """First time f changes sign from < 0 to >= 0, linear between samples; NaN if never."""
        for i in range(f.size):
            if f[i] >= 0:
                if i == 0:
                    return t[0]
                f0, f1 = f[i - 1], f[i]
                weight = -f0 / (f1 - f0) if f1 > f0 else 0.0
                return t[i - 1] + weight * (t[i] - t[i - 1])
        return np.nan

    @nb.njit
    def interpolate(t, f, at):
        index = 0
        for i in range(t.size):
            if t[i] <= at:
                index += 1
        index = min(max(index, 1), t.size - 1)
        t0, t1, f0, f1 = t[index - 1], t[index], f[index - 1], f[index]
        return f0 + (at - t0) / (t1 - t0) * (f1 - f0)

    @nb.njit
    def crash_metrics_1d(t, x, v, a, a_occupant, out):
        """The six crash metrics (`METRICS`, docs/model.md) into `out` from histories on a
        uniform grid from impact: t [s], the body's (M3) x [m], v [m/s], a [m/s^2] and the
        occupant's (M4) acceleration [m/s^2]."""
        n = t.size
        dt = (t[n - 1] - t[0]) / (n - 1)
        out[0] = refined_max(t, x, v)
        out[1] = first_crossing(t, -v)
        out[2] = max(refined_max(t, -v, -a), 0.0)
        k = round(0.003 / dt)  # the 3 ms clip: windows starting anywhere on the
        clip = -np.inf  # piecewise-linear interpolant of the samples
        for i in range(n - k - 1):
            inside = np.inf
            for j in range(i + 1, i + k + 1):
                inside = min(inside, -a_occupant[j])
            start, start_next = -a_occupant[i], -a_occupant[i + 1]
            end, end_next = -a_occupant[i + k], -a_occupant[i + k + 1]
            best = max(min(start, end), min(start_next, end_next))
            gap, gap_next = start - end, start_next - end_next
            if gap * gap_next < 0:  # the window's two ends cross inside the interval
                best = max(best, start + gap / (gap - gap_next) * (start_next - start))
            clip = max(clip, min(best, inside))
        out[3] = clip
        v0 = v[0]
        t1 = first_crossing(t, v0 * t - x - 0.065)  # 65 mm free flight
        gap = np.full(n, -1.0)
        for i in range(n):
            if t[i] > t1:
                gap[i] = v0 * t[i] - 0.5 * (v0 - v[i]) * (t[i] - t1) - x[i] - 0.300
        t2 = first_crossing(t, gap)  # then 235 mm to the vehicle's velocity
        out[4] = (v0 - interpolate(t, v, t2)) / (t2 - t1)
        k = round(0.050 / dt)  # the ASI's 50 ms window
        integral = np.zeros(n)
        for i in range(1, n):
            integral[i] = integral[i - 1] + 0.5 * (a[i] + a[i - 1]) * (t[1] - t[0])
        asi = 0.0
        for i in range(n - k):
            asi = max(asi, abs((integral[i + k] - integral[i]) / (k * (t[1] - t[0]))))
        out[5] = asi / (12.0 * G)

    @nb.njit(parallel=True)
    def solve_batch(funcptr, speeds, volts, params, t_eval, sub, rtol, atol, with_metrics):
        """Peaks (n, 12: displacements, decelerations, |stage forces|), crash metrics (n, 6;
        NaN unless `with_metrics`) and success flags (n) of n scenarios, over prange."""
        n = speeds.size
        peaks = np.full((n, 12), np.nan)
        metrics = np.full((n, 6), np.nan)
        ok = np.zeros(n, np.bool_)
        for i in nb.prange(n):
            p = np.empty(params.size + 1)
            p[: params.size] = params
            p[params.size] = volts[i]
            y0 = np.zeros(11)
            y0[4:8] = speeds[i]
            usol, success = lsoda(funcptr, y0, t_eval, p, rtol, atol, MXSTEP)
            if not success:
                continue
            ok[i] = True
            row = np.full(12, -np.inf)
            for j in range(t_eval.size):
                y = usol[j]
                a1, a2, a3, a4, _, _, _, f1, f2, f3, f4 = parts(y, p)
                for m in range(4):
                    row[m] = max(row[m], y[m])
                row[4] = max(row[4], -a1)
                row[5] = max(row[5], -a2)
                row[6] = max(row[6], -a3)
                row[7] = max(row[7], -a4)
                row[8] = max(row[8], abs(f1))
                row[9] = max(row[9], abs(f2))
                row[10] = max(row[10], abs(f3))
                row[11] = max(row[11], abs(f4))
            peaks[i] = row
            if with_metrics:
                m = sub.size
                t, x, v, a, a_occ = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
                for j in range(m):
                    y = usol[sub[j]]
                    _, _, a3, a4, _, _, _, _, _, _, _ = parts(y, p)
                    t[j], x[j], v[j], a[j], a_occ[j] = t_eval[sub[j]], y[2], y[6], a3, a4
                out = np.empty(6)
                crash_metrics_1d(t, x, v, a, a_occ, out)
                metrics[i] = out
        return peaks, metrics, ok

    return solve_batch, rhs.address, crash_metrics_1d


class Peer:
    """The compiled peer, compiled on first use (`solve` compiles on its first call)."""

    def __init__(self):
        self.batch, self.address, self.metrics_1d = build_peer()
        self.params = model_parameters()
        self.t_eval, self.sub = dense_grid()

    def solve(self, speeds, volts, rtol, with_metrics=False):
        """(peaks (n, 12), metrics (n, 6), ok (n)) of the scenarios, atol = rtol x 1e-2."""
        return self.batch(
            self.address,
            np.ascontiguousarray(speeds, dtype=np.float64),
            np.ascontiguousarray(volts, dtype=np.float64),
            self.params,
            self.t_eval,
            self.sub.astype(np.int64),
            float(rtol),
            float(rtol) * 1e-2,
            bool(with_metrics),
        )


# ---- references and errors -----------------------------------------------------------------


def load_reference():
    """`tests/reference.py` (the independent scipy implementation), loaded from its file."""
    path = ROOT / "tests" / "reference.py"
    spec = importlib.util.spec_from_file_location("crash_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def peak_vector(p: dict) -> np.ndarray:
    return np.concatenate(
        [p["displacement_m"], p["deceleration_ms2"], [p["force_N"][s] for s in STAGES]]
    )


def reference_one(scenario):
    """Reference peak vector (12) and crash-metric histories' metrics (6) of one scenario."""
    speed, volt = scenario
    R = load_reference()
    peaks = peak_vector(R.solve_reference("proposed", speed, volt, T_END))
    t = np.linspace(0.0, T_END, METRICS_POINTS)
    states = R.reference_trajectory("proposed", speed, volt, t).T
    veh, mr, ab = R.resolve_params(None)
    acc = R._proposed_parts(states, volt, veh, mr, ab)["acc"]
    return peaks, (t, states[2], states[6], np.asarray(acc[2]), np.asarray(acc[3]))


def references(speeds, volts, workers=2):
    """Reference peak vectors (k, 12) and the histories for their metrics, in `workers`
    processes (not timed)."""
    context = get_context("spawn")
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        done = list(pool.map(reference_one, zip(speeds, volts, strict=True)))
    return np.array([d[0] for d in done]), [d[1] for d in done]


def reference_metrics(peer, histories) -> np.ndarray:
    """The six crash metrics (k, 6), in the order of `METRICS`, of the reference histories
    that `references` returns, with the peer's implementation of their definitions."""
    out = np.empty((len(histories), len(METRICS)))
    for i, h in enumerate(histories):
        peer.metrics_1d(*h, out[i])
    return out


def worst_error(values, refs) -> float:
    """Largest relative error |value - ref| / |ref| over every entry (inf for a NaN)."""
    values, refs = np.asarray(values), np.asarray(refs)
    err = np.abs(values - refs) / np.abs(refs)
    return float(np.max(np.where(np.isnan(err), np.inf, err)))


def worst_metric_error(values, refs) -> float:
    """As `worst_error`, where a metric undefined (NaN) in both counts as no error."""
    values, refs = np.asarray(values), np.asarray(refs)
    both = np.isnan(values) & np.isnan(refs)
    err = np.abs(values - refs) / np.abs(refs)
    return float(np.max(np.where(both, 0.0, np.where(np.isnan(err), np.inf, err))))


# ---- the methods ---------------------------------------------------------------------------


def engine_call(kind, settings):
    """A call of the engine on (speeds, volts) returning (peak vectors (n, 12), metrics (n, 6)
    or None, failed lanes), blocked until done."""
    import jax

    import jaxcrash as jc

    model = jc.ProposedModel()
    solver_settings = jc.SolverSettings(**settings)

    def vectors(p):
        forces = np.stack([np.asarray(p.force_N[s]) for s in STAGES], axis=-1)
        return np.concatenate(
            [np.asarray(p.displacement_m), np.asarray(p.deceleration_ms2), forces], axis=-1
        )

    def call(speeds, volts):
        if kind == "peaks":
            p = jax.block_until_ready(jc.peaks(model, speeds, volts, settings=solver_settings))
            return vectors(p), None, int(np.sum(np.asarray(p.status) != 0))
        p, m = jax.block_until_ready(
            jc.peaks_and_crash_metrics(model, speeds, volts, settings=solver_settings)
        )
        metrics = np.stack([np.asarray(getattr(m, k)) for k in METRICS], axis=-1)
        return vectors(p), metrics, int(np.sum(np.asarray(p.status) != 0))

    return call


def engine_variants():
    """The engine's variants: `jaxcrash.peaks` and `jaxcrash.peaks_and_crash_metrics`, default
    settings and deceleration_tolerance=1. Each: (row fields, call) as `measure` takes them."""
    return [
        (
            {"method": f"jaxcrash.{kind} ({label})", "metrics": kind != "peaks"},
            engine_call(kind, settings),
        )
        for kind in ("peaks", "peaks_and_crash_metrics")
        for label, settings in ENGINE_SETTINGS
    ]


def peer_variants(peer, rtols=RTOLS, metrics=True):
    """The peer's variants: for each rtol, peaks alone and (`metrics`) peaks and crash metrics.
    Each: (row fields, call) as `measure` takes them (numba compiles on the first call, for
    every rtol at once: warmed on a few scenarios)."""

    def call(rtol, with_metrics):
        def solve(speeds, volts):
            peaks, values, ok = peer.solve(speeds, volts, rtol, with_metrics)
            return peaks, values if with_metrics else None, int(np.sum(~ok))

        return solve

    kinds = (False, True) if metrics else (False,)
    return [
        ({"method": peer_label(r, m), "rtol": r, "metrics": m, "warm": 4}, call(r, m))
        for m in kinds
        for r in rtols
    ]


def peer_label(rtol, with_metrics):
    what = "peaks and crash metrics" if with_metrics else "peaks"
    return f"peer: numba cfunc + numbalsoda LSODA, prange, rtol {rtol:g}: {what}"


def measure(variants, speeds, volts, ref_peaks, ref_metrics=None, rounds=3):
    """Each variant (row fields, call(speeds, volts) -> (peak vectors (n, 12), metrics (n, 6)
    or None, failed lanes)) called once to compile, on all the scenarios or on the first
    `fields["warm"]`, then timed `rounds` rounds in turn (a
    slow phase of the machine then falls on every variant). Returns the rows: the fields
    with `n`, `seconds` (the best round), `rate` [scenarios/s], `peak_error` (worst relative
    peak error of the first len(ref_peaks) scenarios against `ref_peaks`, (k, 12) in the
    order of `peak_vector`), `metric_error` (against `ref_metrics`, (k, 6) in the order of
    `METRICS`; None without metrics) and `failed` (lanes that failed)."""
    for fields, call in variants:  # compiles (XLA: on the ensemble shapes of the timed calls)
        warm = fields.get("warm")
        call(speeds[:warm], volts[:warm])
    best = [math.inf] * len(variants)
    results = [None] * len(variants)
    for _ in range(rounds):
        for i, (_, call) in enumerate(variants):
            t0 = time.perf_counter()
            results[i] = call(speeds, volts)
            best[i] = min(best[i], time.perf_counter() - t0)
    k = len(ref_peaks)
    rows = []
    for (fields, _), seconds, (peaks, metrics, failed) in zip(variants, best, results, strict=True):
        metric_error = None
        if metrics is not None and ref_metrics is not None:
            metric_error = worst_metric_error(metrics[:k], ref_metrics)
        rows.append(
            {
                **fields,
                "n": len(speeds),
                "seconds": seconds,
                "rate": len(speeds) / seconds,
                "peak_error": worst_error(peaks[:k], ref_peaks),
                "metric_error": metric_error,
                "failed": failed,
            }
        )
    return rows


def peer_rows(speeds, volts, ref_peaks, ref_metrics=None, *, rtols=RTOLS, rounds=3, peer=None):
    """The peer's rows on the scenarios (speeds [m/s], volts [V]) as `measure` gives them:
    for each rtol in `rtols`, peaks alone and (where `ref_metrics` is given) peaks and crash
    metrics. `engine.py` can call this with its scenarios and its reference peak vectors
    (`ref_peaks` (k, 12) of the first k scenarios, in the order of `peak_vector`) and add
    the rows to its table; `matched_ratios` pairs them with its engine rows. `peer`: a `Peer`
    made before (else a new one). Raises ImportError where the peer is not installed (numba,
    numbalsoda: `benchmarks/install_peer.sh`); this module imports them only here."""
    peer = peer or Peer()
    variants = peer_variants(peer, rtols, metrics=ref_metrics is not None)
    return measure(variants, speeds, volts, ref_peaks, ref_metrics, rounds)


def matched_ratios(engine_rows, peer_rows_):
    """For each engine row, the fastest peer row of the same kind (peaks alone, or peaks and
    crash metrics) whose worst peak error is at most the engine's and with no failed lane:
    (engine row, peer row or None where no rtol swept reaches it, engine rate / peer rate or
    None). The crash-metric errors are compared in the report, not matched."""
    out = []
    for e in engine_rows:
        fits = [
            p
            for p in peer_rows_
            if p["metrics"] == e["metrics"] and p["failed"] == 0
            and p["peak_error"] <= e["peak_error"]
        ]  # fmt: skip
        best = max(fits, key=lambda p: p["rate"], default=None)
        out.append((e, best, e["rate"] / best["rate"] if best else None))
    return out


# ---- the machine -----------------------------------------------------------------------------


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except (OSError, ValueError):
        pass
    return None


def load() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "unknown"


def busy_seconds() -> float | None:
    """CPU seconds the whole machine has been busy since boot (all cores, /proc/stat)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
        user, nice, system, _idle, _iowait, irq, softirq, steal = (int(f) for f in fields[:8])
    except (OSError, ValueError, IndexError):
        return None
    return (user + nice + system + irq + softirq + steal) / os.sysconf("SC_CLK_TCK")


def own_seconds() -> float:
    """CPU seconds of this process (all its threads)."""
    t = os.times()
    return t.user + t.system


def versions() -> str:
    from importlib.metadata import version

    import diffrax
    import jax
    import numba
    import scipy

    return (
        f"Python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
        f"numbalsoda {version('numbalsoda')}, scipy {scipy.__version__}, jax {jax.__version__}, "
        f"diffrax {diffrax.__version__}, jaxcrash {version('jaxcrash')}, float64"
    )


def compiler() -> str:
    try:
        done = subprocess.run(["g++", "--version"], capture_output=True, text=True, check=True)
        return done.stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError, IndexError):
        return "unknown"


# ---- the report ------------------------------------------------------------------------------


def fmt_error(e) -> str:
    return "" if e is None else f"{e:.1e}"


def report(args, n, n_ref, n_lsoda, rows, matched, peers, loads, started, seconds) -> list[str]:
    import jax
    import numba

    mem = memory_gib()
    lines = [
        "# The compiled CPU peer: numba + compiled LSODA against the engine",
        "",
        "Generated by `python benchmarks/peer.py` (install the peer first: "
        "`bash benchmarks/install_peer.sh`); regenerate the whole file, never patch it.",
        "",
        f"Machine: {cpu_model()}, {os.cpu_count()} cores"
        + (f", {mem:.0f} GiB memory" if mem else "")
        + f"; numba threads {numba.config.NUMBA_NUM_THREADS}, "
        f"jax devices {jax.local_device_count()}.",
        f"Versions: {versions()}; numbalsoda's LSODA built by `benchmarks/install_peer.sh` "
        f"(C++ compiler: {compiler()}).",
        f"Date: {started:%Y-%m-%d %H:%M} UTC; run time {seconds / 60:.1f} min. "
        f"Load average (1, 5, 15 min) at the start: {loads['start']}; at the end of the "
        f"timing (this run's own work included): {loads['end']}. {loads['others']}",
        "",
        (
            f"{n:,} scenarios (proposed model, 0.3 s crash, speeds uniform 20-100 km/h, voltages "
            f"uniform 0-2.5 V, seed {args.seed}, as `engine.py` draws them); every method "
            f"solves all of them (scipy LSODA: the first {n_lsoda:,}), {args.rounds} rounds "
            "in turn, best round reported, compilation excluded. Worst peak error: relative, "
            "over the displacements, decelerations and stage forces (MR force included) of "
            f"the first {n_ref} scenarios, against scipy Radau at rtol 1e-11 "
            "(`tests/reference.py`). Worst crash-metric error: relative, over the six metrics "
            "of docs/model.md of the same scenarios, against the same metrics of Radau "
            "histories at rtol 1e-11 on the same 601-point grid (a metric undefined in both "
            "counts as no error)."
        ),
        "",
        (
            "The peer: the right-hand side as a numba `cfunc`, numbalsoda's compiled LSODA "
            "(atol = rtol x 1e-2) on a dense output grid (2 us apart to 2 ms, then 0.05 ms to "
            "0.3 s: 6,961 times), scenarios over the cores with `numba.prange`; peaks are the "
            "largest grid values, the metrics come from the grid's 601 times 0.5 ms apart "
            "with the project's definitions (those of `jaxcrash.crash_metrics`, on the grid it "
            "uses by default). The engine: `jaxcrash.peaks` and "
            "`jaxcrash.peaks_and_crash_metrics`, default settings otherwise."
        ),
        "",
        "| method | scenarios | scenarios / s | worst peak error | worst crash-metric error |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in rows:
        failed = f" ({r['failed']} failed)" if r.get("failed") else ""
        lines.append(
            f"| {r['method']}{failed} | {r['n']:,} | {r['rate']:,.0f} "
            f"| {fmt_error(r['peak_error'])} | {fmt_error(r.get('metric_error'))} |"
        )
    lines += [
        "",
        "## At matched accuracy",
        "",
        (
            "For each engine row, the fastest peer row of the same kind (peaks alone, or peaks "
            "and crash metrics) whose worst peak error is equal or better; the ratio is the "
            "engine's throughput over that peer row's. The crash-metric errors of both are "
            "shown beside (not matched)."
        ),
        "",
        "| engine | worst peak error | metric error | peer at equal or better peak error "
        "| its peak error | its metric error | engine / peer |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for e, p, ratio in matched:
        head = f"| {e['method']} | {e['peak_error']:.1e} | {fmt_error(e['metric_error'])} "
        if p is None:
            lines.append(head + "| none of the rtols swept | | | |")
        else:
            lines.append(
                head + f"| rtol {p['rtol']:g} ({p['rate']:,.0f} / s) | {p['peak_error']:.1e} "
                f"| {fmt_error(p['metric_error'])} | {ratio:.2f}x |"
            )
    lead = {}
    for e, _, ratio in matched:
        if ratio is not None and "(default settings)" in e["method"]:
            lead["peaks and crash metrics" if e["metrics"] else "peaks"] = ratio
    first_time = rows[0]["rate"]
    default = next(
        (r for r in rows[1:] if r["method"] == "jaxcrash.peaks (default settings)"), None
    )
    if lead:
        lines += [
            "",
            (
                "The engine's lead at matched peak accuracy, default settings: "
                + ", ".join(f"{kind} {ratio:.2f}x" for kind, ratio in lead.items())
                + " (the goal: 10x, "
                + ("met" if min(lead.values()) >= 10 else "not met")
                + ")"
                + (
                    f"; against scipy LSODA from Python, peaks {default['rate'] / first_time:.0f}x "
                    "(the goal: 300x)."
                    if default
                    else "."
                )
            ),
        ]
    tight = sorted((p for p in peers if not p["metrics"]), key=lambda p: p["rtol"])[:2]
    if len(tight) == 2 and tight[0]["peak_error"] > 0.9 * tight[1]["peak_error"]:
        lines += [
            "",
            (
                f"The peer's worst peak error stops falling between rtol {tight[1]['rtol']:g} "
                f"({tight[1]['peak_error']:.1e}) and {tight[0]['rtol']:g} "
                f"({tight[0]['peak_error']:.1e}): there the largest value on the output grid, "
                "not the solver, sets it (a peak between two grid times is missed by the "
                "grid's sampling)."
            ),
        ]
    lines.append("")
    return lines


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="small sizes; writes nothing")
    parser.add_argument("-n", type=int, default=None, help="scenarios (default 8,192)")
    parser.add_argument("--references", type=int, default=None, help="reference scenarios (40)")
    parser.add_argument("--lsoda", type=int, default=None, help="scipy LSODA scenarios (200)")
    parser.add_argument("--rounds", type=int, default=None, help="timing rounds (3)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    quick = args.quick
    n = args.n or (400 if quick else 8_192)
    n_ref = args.references or (4 if quick else 40)
    n_lsoda = args.lsoda or (8 if quick else 200)
    args.rounds = args.rounds or (1 if quick else 3)
    rtols = (1e-6, 1e-8) if quick else RTOLS

    started = datetime.now(timezone.utc)
    loads = {"start": load()}
    t_start = time.perf_counter()
    speeds, volts = scenarios(n, args.seed)
    ref_peaks, histories = references(speeds[:n_ref], volts[:n_ref])
    peer = Peer()
    ref_metrics = reference_metrics(peer, histories)

    from engine import scipy_run  # the suite's first-time-user row, the same call

    lsoda_s, lsoda_v = scipy_run("LSODA", speeds[:n_lsoda], volts[:n_lsoda])
    k = min(n_ref, n_lsoda)
    rows = [
        {
            "method": "scipy solve_ivp(LSODA) rtol 1e-6 from Python, one at a time "
            "(the first-time user)",
            "metrics": False,
            "n": n_lsoda,
            "rate": n_lsoda / lsoda_s,
            "peak_error": worst_error(lsoda_v[:k], ref_peaks[:k]),
            "metric_error": None,
            "failed": 0,
        }
    ]
    busy, own = busy_seconds(), own_seconds()
    t_timing = time.perf_counter()
    engines = engine_variants()
    peers = peer_variants(peer, rtols)
    measured = measure(engines + peers, speeds, volts, ref_peaks, ref_metrics, args.rounds)
    engines, peers = measured[: len(engines)], measured[len(engines) :]
    loads["end"] = load()
    loads["others"] = ""
    if busy is not None:
        wall = time.perf_counter() - t_timing
        others = (busy_seconds() - busy) - (own_seconds() - own)
        loads["others"] = (
            f"Other processes used {max(others, 0.0) / wall:.2f} of the {os.cpu_count()} cores "
            f"on average while the methods compiled and were timed ({wall:.0f} s)."
        )
    rows += measured
    matched = matched_ratios(engines, peers)
    lines = report(
        args,
        n,
        n_ref,
        n_lsoda,
        rows,
        matched,
        peers,
        loads,
        started,
        time.perf_counter() - t_start,
    )
    text = "\n".join(lines)
    print(text)
    if not quick:
        (HERE / "RESULTS-peer.md").write_text(text)


if __name__ == "__main__":
    main()
