"""The fitting step of `jaxcrash calibrate`: the residuals of a `CalibrationConfig`, their
minimisation and the uncertainty of the fitted values (`fit` returns a `CalibrationResult`).

The fit minimises loss = 0.5 * sum(r_i^2) over the residuals r_i = (model_i - target_i) /
sigma_i of every target value (peak targets and every sample of every history column) with
optax (`jaxcrash.studies.fitting.minimise`: L-BFGS with a zoom line search, or Adam), each fitted
parameter bounded and, by default, in log space (`jaxcrash.studies.fitting.Bounded`). The loss is
in units of sigma^2: 0.5 * chi^2.

Weighting: a target without `sigma` gets 1 % of |value|, a history column without one 1 % of
the column's RMS (relative weighting: residuals in percent). Uncertainty: J = dr/dz at the
optimum; the covariance of z is s^2 (J^T J)^-1 with s^2 = 1 when every target and history
column has an explicit sigma (measurement standard deviations: the reduced chi^2 is then a
goodness-of-fit check), else s^2 = 2 loss / (m - n) (m residuals, n parameters: the scatter of
the residuals estimates the unknown scale of the weights). It is mapped to the physical values
with d value / d z (delta method): std, relative std [%] and the correlation matrix. The
condition number of J^T J in relative units (columns scaled to d r / d ln value) above 1e10
flags parameters the targets cannot tell apart; a parameter ending at a bound gets a warning
(its delta-method std is then meaningless).

Cost: with a few parameters, forward mode is cheap. The model values and their Jacobian with
respect to the fitted values come from one compiled function (`jax.jacfwd` through the solver,
diffrax `ForwardMode`), whose shape depends only on the targets' layout and the number of
fitted parameters (not on which), so fits of the same targets share it. The optimiser sees the
loss as a JAX function with a custom VJP (gradient J^T r) evaluated on the host through
`jax.pure_callback`: optax traces the objective twice (its L-BFGS step and its line search),
and the solver is compiled once rather than in each. `gradient = "reverse"` takes d loss / dz
by reverse mode instead (the settings' adjoint, `SolverSettings.adjoint`), for comparison.
"""

from __future__ import annotations

import dataclasses
import math
import statistics
import time

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._engine.api import SimulationError, peaks, simulate
from jaxcrash._engine.solve import SolverSettings
from jaxcrash._units import KMH
from jaxcrash.studies.calibrate.config import PER_MASS_METRICS, CalibrationConfig
from jaxcrash.studies.fitting import minimise
from jaxcrash.studies.metrics import metric_unit

ILL_CONDITIONED = 1e10  # condition number of J^T J (relative units) that triggers a warning
AT_BOUND = 1e-3  # a fitted value within this fraction of its (log) range of a bound: warned
COST_REPEATS = 5  # fewest timed evaluations of the loss and of loss + gradient (best of)

# ---- model values and their Jacobian (compiled) --------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Layout:
    """What the compiled model-value function computes (static, hashable): which parameter
    leaves exist, which metric of which lane each peak target reads, and which columns of which
    lane of which time grid each history reads."""

    names: tuple[str, ...]  # every array parameter of the model, the order of `fixed`
    targets: tuple[tuple[str, int], ...]  # (metric, lane of the peaks batch)
    grids: tuple[tuple[float, ...], ...]  # sample times [s] of each time grid
    histories: tuple[tuple[int, int, tuple[str, ...]], ...]  # (grid, lane, columns)
    t_end: float
    preenergised: bool
    settings: SolverSettings


def _peak_value(p, metric: str):
    """The (N,) values of a metric in a batched `Peaks`."""
    for field in PER_MASS_METRICS:
        if metric.startswith(field + "_M"):
            return getattr(p, field)[:, int(metric[-1]) - 1]
    for field in ("force_N", "force_time_s"):
        if metric.startswith(field + "_"):
            return getattr(p, field)[metric[len(field) + 1 :]]
    return getattr(p, metric)


def _history_value(tr, column: str):
    """The (N, T) values of a time-history column in a batched `Trajectory`."""
    quantity = {"x": tr.x, "v": tr.v, "a": tr.a}
    if column[0] in quantity and column[1].isdigit():
        return quantity[column[0]][..., int(column[1]) - 1]
    if column.startswith("mr_"):
        return getattr(tr, column.split("_")[1])
    if column.startswith("force_"):
        return tr.force_N[column[len("force_") : -len("_N")]]
    if column == "energy_residual_J":
        return tr.energy_residual_J
    return tr.energy_J[column[len("energy_") : -len("_J")]]


def _model_values(p_fit, inputs: dict, layout: _Layout):
    """Every target's model value, flattened in residual order (peak targets, then each
    history's (T, C) samples row by row), with the fitted parameters at `p_fit` (physical)."""
    full = inputs["fixed"].at[inputs["index"]].set(p_fit)
    model = inputs["model"].with_params({n: full[i] for i, n in enumerate(layout.names)})
    options = {"preenergised": layout.preenergised, "settings": layout.settings}
    parts = []
    if layout.targets:
        p = peaks(
            model, *inputs["peak_lanes"], t_end=layout.t_end, raise_on_failure=False, **options
        )
        parts.append(jnp.stack([_peak_value(p, metric)[lane] for metric, lane in layout.targets]))
    trajectories = [
        simulate(model, *lanes, times=np.asarray(ts), raise_on_failure=False, **options)
        for ts, lanes in zip(layout.grids, inputs["grid_lanes"])
    ]
    for grid, lane, columns in layout.histories:
        tr = trajectories[grid]
        parts.append(jnp.stack([_history_value(tr, c)[lane] for c in columns], axis=-1).ravel())
    return jnp.concatenate(parts)


@eqx.filter_jit
def _values(p_fit, inputs, layout):
    return _model_values(p_fit, inputs, layout)


@eqx.filter_jit
def _values_and_jacobian(p_fit, inputs, layout):
    """(values (m,), d values / d p_fit (m, n)) by forward-mode AD."""

    def both(p):
        values = _model_values(p, inputs, layout)
        return values, values

    jacobian, values = jax.jacfwd(both, has_aux=True)(p_fit)
    return values, jacobian


@eqx.filter_jit
def _loss_and_gradient_reverse(p_fit, target, sigma, inputs, layout):
    """(0.5 sum r^2, d/d p_fit) by reverse-mode AD (the settings' adjoint)."""

    def loss(p):
        r = (_model_values(p, inputs, layout) - target) / sigma
        return 0.5 * jnp.sum(r**2)

    return jax.value_and_grad(loss)(p_fit)


class Problem:
    """The residuals of a config as functions of the unconstrained fitted variables z."""

    def __init__(self, config: CalibrationConfig):
        self.config = config
        model = config.model
        params = model.params()
        names = tuple(k for k, v in params.items() if eqx.is_array(v))
        self.parameters = config.fit
        self.bounded = [p.bounded for p in config.fit]
        dtype = jnp.result_type(float)
        index = np.array([names.index(p.name) for p in config.fit])

        def lanes(scenarios):
            unique = list(dict.fromkeys(scenarios))
            speeds = jnp.asarray([s * KMH for s, _ in unique], dtype)
            volts = jnp.asarray([v for _, v in unique], dtype)
            return unique, (speeds, volts)

        peak_unique, peak_lanes = lanes([(t.speed_kmh, t.voltage) for t in config.targets])
        targets = tuple(
            (t.metric, peak_unique.index((t.speed_kmh, t.voltage))) for t in config.targets
        )
        grids: dict[tuple, list] = {}
        for h in config.histories:
            grids.setdefault(tuple(float(x) for x in h.times), []).append((h.speed_kmh, h.voltage))
        grid_keys = list(grids)
        grid_unique, grid_lanes = [], []
        for key in grid_keys:
            unique, arrays = lanes(grids[key])
            grid_unique.append(unique)
            grid_lanes.append(arrays)
        histories = []
        for h in config.histories:
            g = grid_keys.index(tuple(float(x) for x in h.times))
            histories.append((g, grid_unique[g].index((h.speed_kmh, h.voltage)), h.columns))
        common = {
            "names": names,
            "targets": targets,
            "grids": tuple(grid_keys),
            "histories": tuple(histories),
            "t_end": config.t_end,
            "preenergised": config.preenergised,
        }
        forward = dataclasses.replace(config.settings, adjoint=dfx.ForwardMode())
        self.layout = _Layout(**common, settings=forward)
        self.reverse_layout = _Layout(**common, settings=config.settings)
        self.inputs = {
            "model": model,
            "fixed": jnp.asarray([float(params[n]) for n in names], dtype),
            "index": jnp.asarray(index),
            "peak_lanes": peak_lanes,
            "grid_lanes": tuple(grid_lanes),
        }
        # target values and sigmas in residual order
        target = [t.value for t in config.targets]
        sigma = [t.sigma for t in config.targets]
        self.slices = []  # per history: (start, T, C)
        start = len(target)
        for h in config.histories:
            self.slices.append((start, *h.data.shape))
            target += list(h.data.ravel())
            sigma += list(np.broadcast_to(h.sigma, h.data.shape).ravel())
            start += h.data.size
        self.target = np.asarray(target, dtype=float)
        self.sigma = np.asarray(sigma, dtype=float)

    @property
    def m(self) -> int:
        return self.target.size

    @property
    def n(self) -> int:
        return len(self.bounded)

    def _transform(self, z):
        """(physical values, d value / d z) at z: each `Bounded.to_physical` and its derivative,
        compiled once (the optimiser's every evaluation needs them)."""
        if not hasattr(self, "_transform_jit"):
            bounded = self.bounded

            def physical(zz):
                return jnp.stack([b.to_physical(zz[i]) for i, b in enumerate(bounded)])

            # every value depends on its own z only: one JVP with unit tangents is the diagonal
            self._transform_jit = jax.jit(lambda zz: jax.jvp(physical, (zz,), (jnp.ones_like(zz),)))
        p, dp = self._transform_jit(jnp.asarray(z, dtype=float))
        return np.asarray(p), np.asarray(dp)

    def physical(self, z) -> np.ndarray:
        """The fitted parameters' physical values [SI] at z."""
        return self._transform(z)[0]

    def dphysical_dz(self, z) -> np.ndarray:
        """d value / d z of every fitted parameter at z."""
        return self._transform(z)[1]

    def z_of(self, values) -> np.ndarray:
        return np.array([b.to_unconstrained(float(v)) for b, v in zip(self.bounded, values)])

    def values(self, p) -> np.ndarray:
        """Model values (m,) at the physical parameters p (primal only)."""
        return np.asarray(_values(jnp.asarray(p, dtype=float), self.inputs, self.layout))

    def values_and_jacobian(self, p) -> tuple[np.ndarray, np.ndarray]:
        """(model values (m,), d values / d p (m, n)) at the physical parameters p."""
        v, j = _values_and_jacobian(jnp.asarray(p, dtype=float), self.inputs, self.layout)
        return np.asarray(v), np.asarray(j)

    def residuals_and_jacobian(self, z) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(values (m,), r (m,), dr/dz (m, n)) at z."""
        values, jp = self.values_and_jacobian(self.physical(z))
        r = (values - self.target) / self.sigma
        return values, r, jp / self.sigma[:, None] * self.dphysical_dz(z)[None, :]


class Objective:
    """loss(z) = 0.5 sum r^2 as a JAX-traceable function for `minimise`: a custom VJP whose
    value and gradient are computed on the host (`jax.pure_callback`) by the compiled
    functions of `Problem` ("forward": J^T r with J by forward mode; "reverse": reverse mode).
    Counts its evaluations."""

    def __init__(self, problem: Problem, gradient: str = "forward"):
        self.problem, self.gradient = problem, gradient
        self.evaluations = 0

    def value_and_grad(self, z) -> tuple[float, np.ndarray]:
        z = np.asarray(z, dtype=float)
        self.evaluations += 1
        pr = self.problem
        if self.gradient == "forward":
            _, r, jz = pr.residuals_and_jacobian(z)
            return 0.5 * float(r @ r), jz.T @ r
        value, gp = _loss_and_gradient_reverse(
            jnp.asarray(pr.physical(z)),
            jnp.asarray(pr.target),
            jnp.asarray(pr.sigma),
            pr.inputs,
            pr.reverse_layout,
        )
        return float(value), np.asarray(gp) * pr.dphysical_dz(z)

    def loss(self):
        n, dtype = self.problem.n, jnp.result_type(float)
        shapes = (jax.ShapeDtypeStruct((), dtype), jax.ShapeDtypeStruct((n,), dtype))

        def host(z):
            # JAX runs a callback with its device as the default device, which is part of the
            # jit cache key: reset it, so that the calls reuse the functions compiled outside
            with jax.default_device(None):
                value, grad = self.value_and_grad(z)
            return np.asarray(value, dtype=dtype), np.asarray(grad, dtype=dtype)

        def evaluate(z):
            return jax.pure_callback(host, shapes, z)

        @jax.custom_vjp
        def loss(z):
            return evaluate(z)[0]

        def forward(z):
            value, grad = evaluate(z)
            return value, grad

        def backward(grad, cotangent):
            return (cotangent * grad,)

        loss.defvjp(forward, backward)
        return loss


# ---- uncertainty ----------------------------------------------------------------------------


def gauss_newton_uncertainty(jz, r, z, problem: Problem, sigma_given: bool) -> dict:
    """Covariance of the fitted values from the Gauss-Newton Hessian J^T J at the optimum
    (module doc): `std` and `relative_std_pct` per parameter, `correlation`, `covariance`
    (physical units), `s2`, `dof`, `reduced_chi2`, `condition_number` (of J^T J with columns
    in d r / d ln value) and `warnings`."""
    m, n = jz.shape
    dof = m - n
    chi2 = float(r @ r)
    reduced = chi2 / dof if dof > 0 else float("nan")
    warnings = []
    if sigma_given:
        s2 = 1.0
    else:
        s2 = reduced
        if dof <= 0:
            warnings.append(
                f"{m} residuals for {n} parameters: no degrees of freedom left to estimate the "
                "scale of relative weights; give sigmas for standard deviations"
            )
    values = problem.physical(z)
    dp = np.array([b.dphysical_dz(zi) for b, zi in zip(problem.bounded, z)])  # delta method
    scale = np.array(
        [abs(v) if (b.log or v != 0) else (b.high - b.low) for b, v in zip(problem.bounded, values)]
    )
    jrel = jz / dp[None, :] * scale[None, :]
    with np.errstate(all="ignore"):
        condition = float(np.linalg.cond(jrel.T @ jrel))
    if not np.isfinite(condition) or condition > ILL_CONDITIONED:
        warnings.append(
            f"J^T J is ill-conditioned (condition number {condition:.3g} > {ILL_CONDITIONED:g}): "
            "the targets do not determine every parameter (see the correlations)"
        )
    hessian = jz.T @ jz
    try:
        if not np.isfinite(condition) or condition > 1e15:
            raise np.linalg.LinAlgError
        cov_z = s2 * np.linalg.inv(hessian)
    except np.linalg.LinAlgError:
        cov_z = np.full((n, n), np.inf)
    cov = cov_z * np.outer(dp, dp)
    std = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(all="ignore"):
        correlation = cov / np.outer(std, std)
        relative = 100.0 * std / np.abs(values)
    for b, zi in zip(problem.bounded, z):
        s = 1.0 / (1.0 + math.exp(-float(zi)))
        if s < AT_BOUND or s > 1 - AT_BOUND:
            side = "lower" if s < 0.5 else "upper"
            warnings.append(
                f"{b.name} ended at its {side} bound: the fit wants it outside "
                f"[{b.low:g}, {b.high:g}] and its std is not meaningful"
            )
    return {
        "std": std,
        "relative_std_pct": relative,
        "correlation": correlation,
        "covariance": cov,
        "s2": s2,
        "dof": dof,
        "chi2": chi2,
        "reduced_chi2": reduced,
        "condition_number": condition,
        "warnings": warnings,
    }


# ---- the fit --------------------------------------------------------------------------------


@dataclasses.dataclass
class CalibrationResult:
    """Everything a calibration found (see `to_json`)."""

    config: CalibrationConfig
    problem: Problem
    initial: np.ndarray  # physical values at the start
    fitted: np.ndarray  # physical values at the end
    z: np.ndarray
    minimise: object  # jaxcrash.studies.fitting.MinimiseResult
    evaluations: int  # objective (value + gradient) evaluations
    values_initial: np.ndarray  # model values (m,) at the start
    values_fitted: np.ndarray
    residuals_initial: np.ndarray  # (model - target) / sigma
    residuals_fitted: np.ndarray
    jacobian: np.ndarray  # dr/dz at the end (m, n)
    uncertainty: dict
    cost: dict | None
    wall_s: float
    warnings: list[str]

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.config.fit]

    @property
    def rms_deviation_pct(self) -> float:
        """RMS over the peak targets of 100 (model - target) / |target| at the end (nan if
        none)."""
        t = np.array([x.value for x in self.config.targets])
        if t.size == 0:
            return float("nan")
        v = self.values_fitted[: t.size]
        return float(np.sqrt(np.mean((100.0 * (v - t) / np.abs(t)) ** 2)))

    def to_json(self) -> dict:
        cfg, u = self.config, self.uncertainty
        params = {}
        for k, p in enumerate(cfg.fit):
            b = p.bounded
            params[p.name] = {
                "unit": p.unit,
                "low": b.low,
                "high": b.high,
                "log": b.log,
                "initial": float(self.initial[k]),
                "fitted": float(self.fitted[k]),
                "ratio_to_initial": float(self.fitted[k] / self.initial[k]),
                "std": _finite_or_none(u["std"][k]),
                "relative_std_pct": _finite_or_none(u["relative_std_pct"][k]),
            }
        targets = []
        for i, t in enumerate(cfg.targets):
            targets.append(
                {
                    "speed_kmh": t.speed_kmh,
                    "voltage": t.voltage,
                    "metric": t.metric,
                    "unit": metric_unit(t.metric),
                    "value": t.value,
                    "sigma": t.sigma,
                    "sigma_given": t.sigma_given,
                    "model_initial": float(self.values_initial[i]),
                    "model_fitted": float(self.values_fitted[i]),
                    "residual_initial": float(self.residuals_initial[i]),
                    "residual_fitted": float(self.residuals_fitted[i]),
                    "deviation_fitted_pct": float(
                        100.0 * (self.values_fitted[i] - t.value) / abs(t.value)
                    )
                    if t.value
                    else None,
                }
            )
        histories = []
        for h, (start, rows, cols) in zip(cfg.histories, self.problem.slices):
            block = slice(start, start + rows * cols)
            r0 = self.residuals_initial[block].reshape(rows, cols)
            r1 = self.residuals_fitted[block].reshape(rows, cols)
            histories.append(
                {
                    "csv": str(h.csv),
                    "speed_kmh": h.speed_kmh,
                    "voltage": h.voltage,
                    "points": rows,
                    "columns": {
                        c: {
                            "sigma": float(h.sigma[j]),
                            "sigma_given": h.sigma_given,
                            "rms_target": float(np.sqrt(np.mean(h.data[:, j] ** 2))),
                            "rms_residual_initial": float(np.sqrt(np.mean(r0[:, j] ** 2))),
                            "rms_residual_fitted": float(np.sqrt(np.mean(r1[:, j] ** 2))),
                        }
                        for j, c in enumerate(h.columns)
                    },
                }
            )
        mr = self.minimise
        return {
            "model": cfg.model_name,
            "config": cfg.source,
            "parameters": params,
            "correlation": {
                "names": self.names,
                "matrix": [[_finite_or_none(x) for x in row] for row in u["correlation"]],
            },
            "loss_definition": "0.5 * sum(((model - target) / sigma)^2)",
            "loss_initial": mr.loss_history[0],
            "loss_final": float(0.5 * self.residuals_fitted @ self.residuals_fitted),
            "loss_history": mr.loss_history,
            "steps": mr.steps,
            "converged": mr.converged,
            "grad_norm": mr.grad_norm,
            "method": cfg.method,
            "gradient": cfg.gradient,
            "objective_evaluations": self.evaluations,
            "optimizer_wall_s": mr.wall_s,
            "wall_s": self.wall_s,
            "residuals": self.problem.m,
            "dof": u["dof"],
            "sigma_mode": "given (s^2 = 1)"
            if cfg.sigma_given
            else "relative (s^2 = 2 loss / (m - n))",
            "s2": _finite_or_none(u["s2"]),
            "reduced_chi2": _finite_or_none(u["reduced_chi2"]),
            "condition_number": _finite_or_none(u["condition_number"]),
            "rms_target_deviation_pct": _finite_or_none(self.rms_deviation_pct),
            "cost": self.cost,
            "targets": targets,
            "histories": histories,
            "warnings": self.warnings,
        }


def _finite_or_none(x):
    x = float(x)
    return x if math.isfinite(x) else None


def measure_cost(problem: Problem, objective: Objective, z, repeats: int = COST_REPEATS) -> dict:
    """Seconds of one loss evaluation and of one loss + gradient evaluation (as the optimiser
    calls them, host path included), each the best of at least `repeats` calls (more for
    millisecond evaluations, about 0.5 s of calls) after compilation, and their ratio."""

    def loss_only():  # the same host path as the optimiser's loss + gradient evaluations
        r = (problem.values(problem.physical(z)) - problem.target) / problem.sigma
        return 0.5 * float(r @ r)

    def timed(fn):
        fn()  # compiles (or reuses) and warms up
        start = time.perf_counter()
        fn()
        times = [time.perf_counter() - start]
        # at least `repeats`, and about 0.5 s of calls for millisecond evaluations
        for _ in range(max(repeats, min(100, int(0.5 / max(times[0], 1e-6)))) - 1):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return times

    count = objective.evaluations
    loss_times = timed(loss_only)
    grad_times = timed(lambda: objective.value_and_grad(z))
    loss_s, loss_median = min(loss_times), statistics.median(loss_times)
    grad_s, grad_median = min(grad_times), statistics.median(grad_times)
    objective.evaluations = count  # timing calls are not part of the fit
    return {
        "loss_s": loss_s,
        "loss_and_gradient_s": grad_s,
        "ratio": grad_s / loss_s,
        "loss_median_s": loss_median,
        "loss_and_gradient_median_s": grad_median,
        "gradient": objective.gradient,
        "repeats": len(grad_times),
        "statistic": "best of repeats after compilation",
    }


def fit(config: CalibrationConfig, *, cost: bool = True, progress=None) -> CalibrationResult:
    """Fit `config.fit` to the config's targets; `cost`: also time one loss and one loss +
    gradient evaluation (compiles the loss alone once more). `progress(message)` is told what
    happens. Raises `jaxcrash.SimulationError` if the model cannot be evaluated at the start or
    the loss becomes non-finite."""
    say = progress or (lambda message: None)
    start = time.perf_counter()
    problem = Problem(config)
    initial = np.array([p.initial for p in config.fit])
    z0 = problem.z_of(initial)
    say(
        f"compiling the model values and their Jacobian ({problem.m} residuals, "
        f"{problem.n} parameters)"
    )
    values0, r0, _ = problem.residuals_and_jacobian(z0)
    if not np.all(np.isfinite(values0)):
        bad = int(np.flatnonzero(~np.isfinite(values0))[0])
        raise SimulationError(
            f"the model cannot be evaluated at the initial parameters (residual {bad} is not "
            "finite: a solve failed); change the initial values or the bounds"
        )
    objective = Objective(problem, config.gradient)
    if config.gradient == "reverse":
        say("compiling the reverse-mode gradient")
        objective.value_and_grad(z0)

    def callback(step, z, loss):
        if step % 10 == 0:
            say(f"step {step}: loss {loss:.6g}")

    say(f"minimising with {config.method} (up to {config.max_steps} steps)")
    try:
        result = minimise(
            objective.loss(),
            z0,
            method=config.method,
            max_steps=config.max_steps,
            gtol=config.gtol,
            ftol=config.ftol,
            learning_rate=config.learning_rate,
            callback=callback,
        )
    except SimulationError as error:
        raise SimulationError(f"calibration failed: {error}") from None
    z = np.asarray(result.z, dtype=float)
    values1, r1, jz = problem.residuals_and_jacobian(z)
    uncertainty = gauss_newton_uncertainty(jz, r1, z, problem, config.sigma_given)
    warnings = list(uncertainty["warnings"])
    if not result.converged:
        warnings.insert(
            0,
            f"not converged in {result.steps} steps (max |gradient| {result.grad_norm:.3g}): "
            "raise optimizer.max_steps",
        )
    timing = None
    if cost:
        say("timing one loss and one loss + gradient evaluation")
        timing = measure_cost(problem, objective, z)
    return CalibrationResult(
        config=config,
        problem=problem,
        initial=initial,
        fitted=problem.physical(z),
        z=z,
        minimise=result,
        evaluations=objective.evaluations,
        values_initial=values0,
        values_fitted=values1,
        residuals_initial=r0,
        residuals_fitted=r1,
        jacobian=jz,
        uncertainty=uncertainty,
        cost=timing,
        wall_s=time.perf_counter() - start,
        warnings=warnings,
    )
