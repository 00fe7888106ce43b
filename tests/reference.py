"""Independent numpy/scipy reference implementation of the two crash models.

Written from the model equations of the specification only (it does not import jaxcrash and
was not derived from its source), to serve as a test oracle:

- `solve_reference(...)`: scipy `solve_ivp(method="Radau")` at tight tolerances, with the peaks
  located on a fine grid of the dense output and refined by a bounded scalar optimiser.
- `base_exact(...)`: the base model's exact solution, exp(A t) y0, via `scipy.linalg.expm`.

SI units throughout (m, s, kg, N, J, V; speeds in m/s).
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.optimize import minimize_scalar

DEFAULT_VEHICLE = {
    "M1": 350.0,
    "M2": 220.0,
    "M3": 700.0,
    "M4": 80.0,
    "k": 48344.98,
    "k1b": 1141520.38,
    "k2b": 1011727.51,
    "k3b": 681806.21,
    "c": 20621.11,
    "c1b": 2480317.34,
    "c2b": 8.58,
    "c3b": 178.40,
}

DEFAULT_MR = {
    "c0a": 110000.0,
    "c0b": 114300.0,
    "c1a": 8359200.0,
    "c1b": 7482900.0,
    "alpha_a": 46200.0,
    "alpha_b": 41200.0,
    "k0": 2.0,
    "k1": 9.7,
    "gamma": 164.0,
    "beta": 164.0,
    "A": 1107.2,
    "n": 2.0,
    "eta": 100.0,
}

DEFAULT_ABSORBER = {
    "k2": 50000.0,
    "k3": 50000.0,
    "c3": 75000.0,
}

BASE_STAGES = ("bumper",)
PROPOSED_STAGES = ("bumper", "mr", "spring", "piston")

# Fine grid used to bracket every maximum before refinement.
_GRID_POINTS = 30001


def kmh(speed_kmh: float) -> float:
    """km/h -> m/s."""
    return speed_kmh / 3.6


# ---------------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------------


def _params_key(params) -> tuple:
    if params is None:
        return ()
    return tuple(sorted((str(k), float(v)) for k, v in dict(params).items()))


def resolve_params(params=None):
    """(vehicle, mr, absorber) dicts with the overrides `{"group.name": value}` applied."""
    groups = {
        "vehicle": dict(DEFAULT_VEHICLE),
        "mr": dict(DEFAULT_MR),
        "absorber": dict(DEFAULT_ABSORBER),
    }
    for key, value in dict(params or {}).items():
        group, _, name = key.partition(".")
        if group not in groups or name not in groups[group]:
            raise KeyError(f"unknown parameter {key!r}")
        groups[group][name] = float(value)
    return groups["vehicle"], groups["mr"], groups["absorber"]


# ---------------------------------------------------------------------------------------------
# Base model: linear, y' = A y
# ---------------------------------------------------------------------------------------------


def base_matrix(params=None) -> np.ndarray:
    """8x8 first-order system matrix of the base model (state [x1..x4, v1..v4])."""
    veh, _, _ = resolve_params(params)
    M = np.array([veh["M1"], veh["M2"], veh["M3"], veh["M4"]])
    k, k1b, k2b, k3b = veh["k"], veh["k1b"], veh["k2b"], veh["k3b"]
    c, c1b, c2b, c3b = veh["c"], veh["c1b"], veh["c2b"], veh["c3b"]
    # M a = -(C v + K x)
    K = np.array(
        [
            [k + k1b, -k1b, 0.0, 0.0],
            [-k1b, k1b + k2b, -k2b, 0.0],
            [0.0, -k2b, k2b + k3b, -k3b],
            [0.0, 0.0, -k3b, k3b],
        ]
    )
    C = np.array(
        [
            [c + c1b, -c1b, 0.0, 0.0],
            [-c1b, c1b + c2b, -c2b, 0.0],
            [0.0, -c2b, c2b + c3b, -c3b],
            [0.0, 0.0, -c3b, c3b],
        ]
    )
    A = np.zeros((8, 8))
    A[:4, 4:] = np.eye(4)
    A[4:, :4] = -K / M[:, None]
    A[4:, 4:] = -C / M[:, None]
    return A


def base_exact(speed_ms, t, params=None) -> np.ndarray:
    """Exact base-model states exp(A t) y0 at the times `t`: shape (len(t), 8) (or (8,))."""
    A = base_matrix(params)
    y0 = np.concatenate([np.zeros(4), np.full(4, float(speed_ms))])
    t_arr = np.atleast_1d(np.asarray(t, dtype=float)).ravel()
    out = np.empty((t_arr.size, 8))
    for start in range(0, t_arr.size, 4096):  # batched expm, in chunks to bound memory
        chunk = t_arr[start : start + 4096]
        out[start : start + chunk.size] = expm(A[None] * chunk[:, None, None]) @ y0
    return out[0] if np.ndim(t) == 0 else out


def base_exact_peaks(speed_ms, t_end=0.3, params=None) -> dict:
    """Displacement and deceleration peaks of the exact base-model solution.

    Maxima are bracketed on a fine grid of the exact solution and refined with a bounded scalar
    optimiser that evaluates exp(A t) y0 directly. Same keys as `solve_reference` (no forces).
    """
    A = base_matrix(params)
    grid = np.linspace(0.0, float(t_end), 6001)
    states = base_exact(speed_ms, grid, params).T
    acc = (A @ states)[4:8]

    def state(s):
        return base_exact(speed_ms, float(s), params)

    out = {"displacement_m": [], "displacement_time_s": [], "deceleration_ms2": [],
           "deceleration_time_s": [], "sharpness": {"displacement": [], "deceleration": []}}
    for i in range(4):
        v, t, s = _refine_max(lambda s, i=i: state(s)[i], grid, states[i])
        out["displacement_m"].append(v)
        out["displacement_time_s"].append(t)
        out["sharpness"]["displacement"].append(s)
        v, t, s = _refine_max(lambda s, i=i: -(A @ state(s))[4 + i], grid, -acc[i])
        out["deceleration_ms2"].append(v)
        out["deceleration_time_s"].append(t)
        out["sharpness"]["deceleration"].append(s)
    return out


def base_observables(states: np.ndarray, params=None) -> dict:
    """Observables of base-model states (8, m): x (4, m), decel (4, m), bumper force (m)."""
    A = base_matrix(params)
    veh, _, _ = resolve_params(params)
    acc = (A @ states)[4:8]
    bumper = 0.5 * (veh["c"] * states[4] + veh["k"] * states[0])
    return {"x": states[:4], "decel": -acc, "force": {"bumper": bumper}}


# ---------------------------------------------------------------------------------------------
# Proposed model
# ---------------------------------------------------------------------------------------------


def _proposed_parts(y, V, veh, mr, ab):
    """Everything the proposed model needs from a state (13,) or (13, m)."""
    x1, x2, x3, x4, v1, v2, v3, v4, yy, z, u = (y[i] for i in range(11))
    alpha = mr["alpha_a"] + mr["alpha_b"] * u
    c0 = mr["c0a"] + mr["c0b"] * u
    c1 = mr["c1a"] + mr["c1b"] * u
    s = c0 + c1
    g = alpha * z + c0 * (v2 - v1) + mr["k0"] * (x2 - yy)
    ydot = v1 + g / s  # = [alpha z + c0 v2 + c1 v1 + k0 (x2 - y)] / (c0 + c1)
    fd = c1 / s * g  # = c1 (ydot - v1), without cancellation
    w = v2 - ydot
    n = mr["n"]
    az = np.abs(z)
    zdot = -mr["gamma"] * z * np.abs(w) * az ** (n - 1.0) - mr["beta"] * w * az**n + mr["A"] * w
    udot = -mr["eta"] * (u - V)
    f_mr = fd + mr["k1"] * (x2 - x1)

    k, k1b, k2b, k3b = veh["k"], veh["k1b"], veh["k2b"], veh["k3b"]
    c, c1b, c2b, c3b = veh["c"], veh["c1b"], veh["c2b"], veh["c3b"]
    k1, k2, k3, c3 = mr["k1"], ab["k2"], ab["k3"], ab["c3"]
    K1 = 2.0 * k1 + k1b
    K2 = 2.0 * k2 + k2b
    K3 = 2.0 * k3 + k3b
    C3 = 2.0 * c3 + c3b
    a1 = -(c * v1 - 2.0 * fd + c1b * (v1 - v2) + K1 * (x1 - x2) + k * x1) / veh["M1"]
    a2 = -(2.0 * fd + c1b * (v2 - v1) + c2b * (v2 - v3) + K1 * (x2 - x1) + K2 * (x2 - x3)) / veh[
        "M2"
    ]
    a3 = -(C3 * (v3 - v4) + c2b * (v3 - v2) + K2 * (x3 - x2) + K3 * (x3 - x4)) / veh["M3"]
    a4 = -(C3 * (v4 - v3) + K3 * (x4 - x3)) / veh["M4"]
    forces = {
        "bumper": 0.5 * (c * v1 + k * x1),
        "mr": f_mr,
        "spring": k2 * (x3 - x2),
        "piston": c3 * (v4 - v3) + k3 * (x4 - x3),
    }
    return {
        "acc": (a1, a2, a3, a4),
        "ydot": ydot,
        "zdot": zdot,
        "udot": udot,
        "forces": forces,
        "energy_rate": f_mr * v2,  # paper's MR energy: integral of F_MR dx2
        "work_rate": f_mr * (v2 - v1),  # net work on one MR absorber
    }


def _proposed_rhs(t, y, V, veh, mr, ab):
    p = _proposed_parts(y, V, veh, mr, ab)
    a1, a2, a3, a4 = p["acc"]
    return np.array(
        [
            y[4],
            y[5],
            y[6],
            y[7],
            a1,
            a2,
            a3,
            a4,
            p["ydot"],
            p["zdot"],
            p["udot"],
            p["energy_rate"],
            p["work_rate"],
        ]
    )


def _fd_jacobian(fun, t, y, f0=None):
    """Central finite-difference Jacobian (13x13)."""
    n = y.size
    J = np.empty((n, n))
    for j in range(n):
        h = 1e-7 * max(1.0, abs(y[j]))
        yp = y.copy()
        ym = y.copy()
        yp[j] += h
        ym[j] -= h
        J[:, j] = (fun(t, yp) - fun(t, ym)) / (2.0 * h)
    return J


# ---------------------------------------------------------------------------------------------
# Peak location
# ---------------------------------------------------------------------------------------------


def _refine_max(f_scalar, grid_t, grid_f):
    """Max of f over [grid_t[0], grid_t[-1]]: grid argmax refined by bounded Brent.

    Returns (value, time, sharpness) where sharpness = smallest relative drop of f at
    +-1e-4 s from the maximum (inf-safe; 0 where the maximum is on the boundary).
    """
    i = int(np.argmax(grid_f))
    best_t, best_f = float(grid_t[i]), float(grid_f[i])
    lo = float(grid_t[max(i - 1, 0)])
    hi = float(grid_t[min(i + 1, len(grid_t) - 1)])
    if hi > lo:
        res = minimize_scalar(
            lambda s: -f_scalar(s),
            bounds=(lo, hi),
            method="bounded",
            options={"xatol": 1e-12, "maxiter": 500},
        )
        if -res.fun > best_f:
            best_t, best_f = float(res.x), float(-res.fun)
    t0, t1 = float(grid_t[0]), float(grid_t[-1])
    on_boundary = best_t - t0 < 2e-4 or t1 - best_t < 2e-4
    if on_boundary:
        sharp = 0.0
    else:
        scale = max(abs(best_f), 1e-300)
        drops = [best_f - f_scalar(best_t - 1e-4), best_f - f_scalar(best_t + 1e-4)]
        sharp = min(drops) / scale
    return best_f, best_t, sharp


# ---------------------------------------------------------------------------------------------
# Reference solve
# ---------------------------------------------------------------------------------------------


def solve_reference(
    model: str,
    speed_ms: float,
    voltage: float = 0.0,
    t_end: float = 0.3,
    params=None,
    preenergised: bool = False,
    rtol: float = 1e-11,
    atol: float = 1e-12,
) -> dict:
    """Peak metrics of one crash from a tight Radau solve (see the module doc).

    Returns a dict with `displacement_m`, `displacement_time_s`, `deceleration_ms2`,
    `deceleration_time_s` (lists of 4), `force_N`, `force_time_s` (dicts by stage) and, for the
    proposed model, `mr_energy_paper_J`, `mr_energy_paper_time_s` and `mr_work_J`. `sharpness`
    holds, for every peak, the relative drop of the observable 1e-4 s either side of its maximum
    (0 on the boundary) - a peak time is only well-defined where this is clearly positive.
    """
    return _solve_cached(
        str(model),
        float(speed_ms),
        float(voltage),
        float(t_end),
        _params_key(params),
        bool(preenergised),
        float(rtol),
        float(atol),
    )


@functools.lru_cache(maxsize=256)
def _solve_cached(model, speed_ms, voltage, t_end, params_key, preenergised, rtol, atol):
    params = dict(params_key)
    veh, mr, ab = resolve_params(params)
    if model == "base":
        A = base_matrix(params)
        y0 = np.concatenate([np.zeros(4), np.full(4, speed_ms)])
        sol = solve_ivp(
            lambda t, y: A @ y,
            (0.0, t_end),
            y0,
            method="Radau",
            jac=lambda t, y: A,
            rtol=rtol,
            atol=atol,
            dense_output=True,
        )

        def obs(states):
            return base_observables(states, params)

        stages = BASE_STAGES
    elif model == "proposed":
        u0 = voltage if preenergised else 0.0
        y0 = np.concatenate([np.zeros(4), np.full(4, speed_ms), [0.0, 0.0, u0, 0.0, 0.0]])

        def rhs(t, y):
            return _proposed_rhs(t, y, voltage, veh, mr, ab)

        sol = solve_ivp(
            rhs,
            (0.0, t_end),
            y0,
            method="Radau",
            jac=lambda t, y: _fd_jacobian(rhs, t, y),
            rtol=rtol,
            atol=atol,
            dense_output=True,
        )

        def obs(states):
            p = _proposed_parts(states, voltage, veh, mr, ab)
            return {
                "x": states[:4],
                "decel": -np.array(p["acc"]),
                "force": p["forces"],
                "energy": states[11],
            }

        stages = PROPOSED_STAGES
    else:
        raise ValueError(f"unknown model {model!r}")
    if not sol.success:
        raise RuntimeError(f"reference solve failed: {sol.message}")

    grid = np.linspace(0.0, t_end, _GRID_POINTS)
    # the solver's own step points are candidates too
    grid = np.unique(np.concatenate([grid, sol.t]))
    G = obs(sol.sol(grid))

    def scalar(getter):
        return lambda s: float(getter(obs(sol.sol(np.array([s]))))[0])

    out = {
        "displacement_m": [],
        "displacement_time_s": [],
        "deceleration_ms2": [],
        "deceleration_time_s": [],
        "force_N": {},
        "force_time_s": {},
        "sharpness": {"displacement": [], "deceleration": [], "force": {}},
        "n_steps": int(sol.t.size - 1),
    }
    for i in range(4):
        v, t, s = _refine_max(scalar(lambda o, i=i: o["x"][i]), grid, G["x"][i])
        out["displacement_m"].append(v)
        out["displacement_time_s"].append(t)
        out["sharpness"]["displacement"].append(s)
        v, t, s = _refine_max(scalar(lambda o, i=i: o["decel"][i]), grid, G["decel"][i])
        out["deceleration_ms2"].append(v)
        out["deceleration_time_s"].append(t)
        out["sharpness"]["deceleration"].append(s)
    for name in stages:
        plus = _refine_max(scalar(lambda o, n=name: o["force"][n]), grid, G["force"][name])
        minus = _refine_max(scalar(lambda o, n=name: -o["force"][n]), grid, -G["force"][name])
        v, t, s = max(plus, minus, key=lambda r: r[0])
        out["force_N"][name] = v
        out["force_time_s"][name] = t
        out["sharpness"]["force"][name] = s
    if model == "proposed":
        v, t, s = _refine_max(scalar(lambda o: o["energy"]), grid, G["energy"])
        out["mr_energy_paper_J"] = v
        out["mr_energy_paper_time_s"] = t
        out["sharpness"]["mr_energy_paper"] = s
        out["mr_work_J"] = float(sol.y[12, -1])
        out["final_state"] = sol.y[:, -1].copy()
    return out


def reference_trajectory(model, speed_ms, voltage, ts, params=None, preenergised=False):
    """States of a tight Radau solve at the times `ts` ((len(ts), n_state)); for self-checks."""
    veh, mr, ab = resolve_params(params)
    ts = np.asarray(ts, dtype=float)
    if model == "base":
        A = base_matrix(params)
        y0 = np.concatenate([np.zeros(4), np.full(4, float(speed_ms))])
        sol = solve_ivp(
            lambda t, y: A @ y,
            (0.0, ts[-1]),
            y0,
            method="Radau",
            jac=lambda t, y: A,
            rtol=1e-11,
            atol=1e-12,
            dense_output=True,
        )
    else:
        u0 = voltage if preenergised else 0.0
        y0 = np.concatenate([np.zeros(4), np.full(4, float(speed_ms)), [0.0, 0.0, u0, 0.0, 0.0]])

        def rhs(t, y):
            return _proposed_rhs(t, y, voltage, veh, mr, ab)

        sol = solve_ivp(
            rhs,
            (0.0, ts[-1]),
            y0,
            method="Radau",
            jac=lambda t, y: _fd_jacobian(rhs, t, y),
            rtol=1e-11,
            atol=1e-12,
            dense_output=True,
        )
    return sol.sol(ts).T


# ---------------------------------------------------------------------------------------------
# Error registry (the tests record the worst errors; conftest prints them in the summary)
# ---------------------------------------------------------------------------------------------

_WORST_ERRORS: dict = {}


def record_error(quantity: str, error: float, case: str) -> None:
    """Remember the largest `error` seen for `quantity` (and in which case)."""
    error = float(error)
    if quantity not in _WORST_ERRORS or error > _WORST_ERRORS[quantity][0]:
        _WORST_ERRORS[quantity] = (error, case)


def worst_error_lines() -> list:
    return [f"{q:<42s} {e:10.3e}   ({c})" for q, (e, c) in sorted(_WORST_ERRORS.items())]
