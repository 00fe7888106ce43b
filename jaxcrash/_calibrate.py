"""`jaxcrash calibrate`: fit chosen model parameters to measured peak values and time histories.

The fit minimises loss = 0.5 * sum(r_i^2) over the residuals r_i = (model_i - target_i) /
sigma_i of every target value (peak targets and every sample of every history column) with
optax (`jaxcrash._fitting.minimise`: L-BFGS with a zoom line search, or Adam), each fitted
parameter bounded and, by default, in log space (`jaxcrash._fitting.Bounded`). The loss is
in units of sigma^2: 0.5 * chi^2.

Config (TOML; every problem is one `ConfigError` naming the key, before any simulation):

```toml
model = "proposed"            # "base" | "proposed" (default)
# t_end = 0.3                 # optional: simulated duration for the peak targets [s]
# preenergised = false        # optional: MR coil at the applied voltage from t = 0
[fit."vehicle.M2"]            # one table per fitted parameter, by its group.name
low = 100.0                   # bounds, in the parameter's SI unit; low < high
high = 400.0
initial = 220.0               # optional: the start (default the model's value), strictly inside
log = true                    # optional: fit ln(value) (default; needs low > 0)
[params]                      # optional: fixed overrides, "group.name" = value (SI)
"absorber.k3" = 60000.0
[[targets]]                   # a peak target (repeatable)
speed_kmh = 56                # impact speed [km/h], > 0
voltage = 2.5                 # applied MR voltage [V] (proposed model; default 0)
metric = "displacement_m_M1"  # a peak metric of `jaxcrash sensitivity` (not a crash metric)
value = 0.61                  # the measured value, in the metric's SI unit
sigma = 0.005                 # optional: its standard deviation (same unit)
[[histories]]                 # a time-history target (repeatable)
speed_kmh = 56
voltage = 2.5
csv = "pulse.csv"             # relative to the config file: a t_s column [s] and columns
columns = ["a3_ms2"]          #   named as `Trajectory.columns()`: x1_m, v3_ms, a4_ms2, ...
sigma = 5.0                   # optional: one std for every column, or a list, one per column
[optimizer]                   # optional
method = "lbfgs"              # "lbfgs" (default) | "adam"
max_steps = 100               # default 100
# gtol = 1e-8                 # stop when max |d loss / d z| < gtol
# ftol = 1e-12                # L-BFGS: stop when the loss changes by < ftol (relative)
# learning_rate = 0.05        # Adam's step size
# gradient = "forward"        # "forward" (default) | "reverse": how d loss / d z is computed
[solver]                      # optional: the solver's tolerances (default 1e-6, 1e-8)
rtol = 1e-6
atol = 1e-8
```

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
by reverse mode instead (diffrax's recursive checkpointing), for comparison.

Outputs (`write_outputs`): `fit.json`, `fit.md`, `loss.png` and `history_<i>.png` per history
target (target, initial model and fitted model).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import statistics
import time
from pathlib import Path

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._api import peaks, simulate
from ._crash_metrics import CRASH_METRIC_NAMES
from ._fitting import Bounded, minimise
from ._mc_config import ConfigError, load_toml
from ._sensitivity import metric_names
from ._solve import SolverSettings

KMH = 1.0 / 3.6  # m/s per km/h
RELATIVE_SIGMA = 0.01  # default weighting: 1 % of |value| (targets) or of the RMS (histories)
ILL_CONDITIONED = 1e10  # condition number of J^T J (relative units) that triggers a warning
AT_BOUND = 1e-3  # a fitted value within this fraction of its (log) range of a bound: warned
COST_REPEATS = 5  # fewest timed evaluations of the loss and of loss + gradient (best of)

TOP_LEVEL = (
    "model",
    "t_end",
    "preenergised",
    "fit",
    "params",
    "targets",
    "histories",
    "optimizer",
    "solver",
)
FIT_KEYS = ("low", "high", "initial", "log")
TARGET_KEYS = ("speed_kmh", "voltage", "metric", "value", "sigma")
HISTORY_KEYS = ("speed_kmh", "voltage", "csv", "columns", "sigma")
OPTIMIZER_KEYS = ("method", "max_steps", "gtol", "ftol", "learning_rate", "gradient")
SOLVER_KEYS = ("rtol", "atol")
_PER_MASS = ("displacement_m", "displacement_time_s", "deceleration_ms2", "deceleration_time_s")


# ---- config --------------------------------------------------------------------------------


def _number(key: str, value, *, positive: bool = False, non_negative: bool = False) -> float:
    """A finite number (TOML int or float, not a boolean), or one `ConfigError` line."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key} {value!r} is invalid: must be a finite number")
    if positive and not value > 0:
        raise ConfigError(f"{key} {value!r} is invalid: must be > 0")
    if non_negative and not value >= 0:
        raise ConfigError(f"{key} {value!r} is invalid: must be >= 0")
    return float(value)


def _table(key: str, value, allowed) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{key} must be a table with keys {', '.join(allowed)}")
    unknown = sorted(set(value) - set(allowed))
    if unknown:
        raise ConfigError(f"{key}: unknown key(s) {unknown}: allowed are {', '.join(allowed)}")
    return value


def peak_metric_names(model) -> list[str]:
    """The metrics a peak target may name: those of `jaxcrash sensitivity` except the
    crash-engineering metrics (the peak targets share one batched peak solve; a crash metric
    needs a history solve: give the history itself as a target instead)."""
    return [m for m in metric_names(model) if m not in CRASH_METRIC_NAMES]


def metric_unit(name: str) -> str:
    """The SI unit of a peak metric, from its name."""
    for suffix, unit in (("time_s", "s"), ("_ms2", "m/s^2"), ("force_N", "N"), ("_J", "J")):
        if suffix in name:
            return unit
    return "m" if name.startswith("displacement_m") else "-"


def history_columns(model) -> dict[str, str]:
    """{column name: unit} of every time history a target may name (as `Trajectory.columns()`
    writes them, without t_s)."""
    out = {}
    for quantity, unit, label in (("x", "m", "m"), ("v", "ms", "m/s"), ("a", "ms2", "m/s^2")):
        for i in range(1, 5):
            out[f"{quantity}{i}_{unit}"] = label
    if model.name == "proposed":
        out.update({"mr_y_m": "m", "mr_z_1": "1", "mr_u_V": "V"})
    for stage in model.stage_names:
        out[f"force_{stage}_N"] = "N"
    elements = jax.eval_shape(
        model.element_energies, jax.ShapeDtypeStruct((model.state_size,), jnp.result_type(float))
    )
    for element in (*elements, "kinetic"):
        out[f"energy_{element}_J"] = "J"
    out["energy_residual_J"] = "J"
    return out


@dataclasses.dataclass(frozen=True)
class FitParameter:
    """A fitted parameter: its bounds (and log flag) as a `Bounded`, its start and unit."""

    bounded: Bounded
    initial: float
    unit: str

    @property
    def name(self) -> str:
        return self.bounded.name


@dataclasses.dataclass(frozen=True)
class PeakTarget:
    """One measured peak metric of one scenario: speed [km/h], voltage [V]."""

    speed_kmh: float
    voltage: float
    metric: str
    value: float
    sigma: float
    sigma_given: bool


@dataclasses.dataclass(frozen=True)
class HistoryTarget:
    """Measured time histories of one scenario: `times` (T,) [s], `data` (T, C) for `columns`,
    `sigma` (C,) per column (same units), read from `csv`."""

    speed_kmh: float
    voltage: float
    csv: Path
    columns: tuple[str, ...]
    times: np.ndarray
    data: np.ndarray
    sigma: np.ndarray
    sigma_given: bool


class CalibrationConfig:
    """A validated calibration config (schema in the module doc). `model` is the model with
    the fixed `[params]` applied; `fit` the fitted parameters in config order."""

    def __init__(self, raw: dict, source: str = "config", base_dir=None):
        self.raw, self.source = raw, source
        self.base_dir = Path(base_dir) if base_dir is not None else Path.cwd()
        unknown = sorted(set(raw) - set(TOP_LEVEL))
        if unknown:
            raise ConfigError(
                f"unknown key(s) {unknown} in {source}: allowed are {', '.join(TOP_LEVEL)}"
            )
        self.model_name = raw.get("model", "proposed")
        if self.model_name not in ("base", "proposed"):
            raise ConfigError(f"model {self.model_name!r} is invalid: must be 'base' or 'proposed'")
        from ._models import BaseModel, ProposedModel

        model = BaseModel() if self.model_name == "base" else ProposedModel()
        self.t_end = _number("t_end", raw.get("t_end", 0.3), positive=True)
        self.preenergised = raw.get("preenergised", False)
        if not isinstance(self.preenergised, bool):
            raise ConfigError(f"preenergised {self.preenergised!r} is invalid: true or false")
        self.model = self._fixed_params(model, raw.get("params", {}))
        self.fit = self._fit(raw.get("fit"))
        self.targets = self._targets(raw.get("targets", []))
        self.histories = self._histories(raw.get("histories", []))
        if not self.targets and not self.histories:
            raise ConfigError(
                f"{source} has no targets: give at least one [[targets]] (a peak value) or "
                "[[histories]] (a time-history CSV)"
            )
        m = len(self.targets) + sum(h.data.size for h in self.histories)
        if m < len(self.fit):
            raise ConfigError(
                f"{m} target value(s) for {len(self.fit)} fitted parameters: need at least as "
                "many target values as parameters"
            )
        self._optimizer(raw.get("optimizer", {}))
        solver = _table("solver", raw.get("solver", {}), SOLVER_KEYS)
        self.settings = SolverSettings(
            rtol=_number("solver.rtol", solver.get("rtol", 1e-6), positive=True),
            atol=_number("solver.atol", solver.get("atol", 1e-8), positive=True),
        )

    @classmethod
    def from_file(cls, path) -> CalibrationConfig:
        path = Path(path)
        return cls(load_toml(path), source=str(path), base_dir=path.parent)

    @property
    def sigma_given(self) -> bool:
        """True when every target and history column has an explicit sigma (then s^2 = 1)."""
        return all(t.sigma_given for t in self.targets) and all(
            h.sigma_given for h in self.histories
        )

    # -- sections --

    def _fixed_params(self, model, params):
        if not isinstance(params, dict):
            raise ConfigError('params must be a table of "group.name" = value (SI units)')
        changes = {}
        valid = model.param_names()
        for name, value in params.items():
            if name not in valid:
                raise ConfigError(
                    f'params."{name}" is not a parameter of the {self.model_name} model: '
                    f"valid are {', '.join(valid)}"
                )
            changes[name] = _number(f'params."{name}"', value)
        try:
            return model.with_params(changes) if changes else model
        except ValueError as error:
            raise ConfigError(f"params: {error}") from None

    def _fit(self, fit) -> list[FitParameter]:
        if not fit:
            raise ConfigError(
                'fit is missing: give one [fit."group.name"] table (low, high) per fitted parameter'
            )
        if not isinstance(fit, dict):
            raise ConfigError('fit must be tables [fit."group.name"] with low and high')
        values, units = self.model.params(), self.model.param_units()
        fittable = [k for k, v in values.items() if eqx.is_array(v)]
        fixed = set(self.raw.get("params", {}))
        out = []
        for name, spec in fit.items():
            key = f'fit."{name}"'
            if name not in fittable:
                raise ConfigError(
                    f"{key}: {name!r} is not a fittable parameter of the {self.model_name} "
                    f"model: valid are {', '.join(fittable)}"
                )
            if name in fixed:
                raise ConfigError(f"{key}: {name} is also fixed in [params]: keep one of them")
            spec = _table(key, spec, FIT_KEYS)
            for needed in ("low", "high"):
                if needed not in spec:
                    raise ConfigError(f"{key}.{needed} is missing: give the bounds low < high")
            low, high = _number(f"{key}.low", spec["low"]), _number(f"{key}.high", spec["high"])
            if not low < high:
                raise ConfigError(f"{key}: low {low:g} must be below high {high:g}")
            log = spec.get("log", True)
            if not isinstance(log, bool):
                raise ConfigError(f"{key}.log {log!r} is invalid: true or false")
            if log and not low > 0:
                raise ConfigError(
                    f"{key}.low {low:g} is invalid in log space: need low > 0 (or log = false)"
                )
            if "initial" in spec:
                initial = _number(f"{key}.initial", spec["initial"])
                what = "initial"
            else:
                initial = float(values[name])
                what = "the model's value (default initial)"
            if not low < initial < high:
                raise ConfigError(
                    f"{key}: {what} {initial:g} must lie strictly inside [{low:g}, {high:g}]"
                )
            out.append(FitParameter(Bounded(name, low, high, log), initial, units[name]))
        return out

    def _scenario(self, key: str, spec: dict) -> tuple[float, float]:
        if "speed_kmh" not in spec:
            raise ConfigError(f"{key}.speed_kmh is missing: give the impact speed in km/h")
        speed = _number(f"{key}.speed_kmh", spec["speed_kmh"], positive=True)
        voltage = _number(f"{key}.voltage", spec.get("voltage", 0.0))
        window = self.model.voltage_range
        if window is None and voltage != 0.0:
            raise ConfigError(
                f"{key}.voltage {voltage:g} is invalid: the base model has no MR absorber "
                "(omit voltage)"
            )
        if window is not None and not window[0] <= voltage <= window[1]:
            raise ConfigError(
                f"{key}.voltage {voltage:g} is invalid: must be within "
                f"{window[0]:g}-{window[1]:g} V"
            )
        return speed, voltage

    def _targets(self, targets) -> list[PeakTarget]:
        if not isinstance(targets, list):
            raise ConfigError("targets must be an array of tables [[targets]]")
        valid = peak_metric_names(self.model)
        out = []
        for i, spec in enumerate(targets):
            key = f"targets[{i}]"
            spec = _table(key, spec, TARGET_KEYS)
            speed, voltage = self._scenario(key, spec)
            metric = spec.get("metric")
            if metric in CRASH_METRIC_NAMES:
                raise ConfigError(
                    f"{key}.metric {metric!r}: the crash-engineering metrics are not "
                    "calibration targets (the peak targets share one peak solve); use a peak "
                    "metric or a time history"
                )
            if metric not in valid:
                raise ConfigError(
                    f"{key}.metric {metric!r} is not a metric of the {self.model_name} model: "
                    f"valid are {', '.join(valid)}"
                )
            if "value" not in spec:
                raise ConfigError(f"{key}.value is missing: give the measured {metric}")
            value = _number(f"{key}.value", spec["value"])
            if "sigma" in spec:
                sigma, given = _number(f"{key}.sigma", spec["sigma"], positive=True), True
            else:
                sigma, given = RELATIVE_SIGMA * abs(value), False
                if sigma == 0:
                    raise ConfigError(
                        f"{key}.value is 0: relative weighting needs a value != 0; give sigma"
                    )
            out.append(PeakTarget(speed, voltage, metric, value, sigma, given))
        return out

    def _histories(self, histories) -> list[HistoryTarget]:
        if not isinstance(histories, list):
            raise ConfigError("histories must be an array of tables [[histories]]")
        valid = history_columns(self.model)
        out = []
        for i, spec in enumerate(histories):
            key = f"histories[{i}]"
            spec = _table(key, spec, HISTORY_KEYS)
            speed, voltage = self._scenario(key, spec)
            columns = spec.get("columns")
            if (
                not isinstance(columns, list)
                or not columns
                or not all(isinstance(c, str) for c in columns)
            ):
                raise ConfigError(
                    f"{key}.columns {columns!r} is invalid: give a list of column names, "
                    'e.g. ["a3_ms2"]'
                )
            if len(set(columns)) != len(columns):
                raise ConfigError(f"{key}.columns {columns!r} names a column twice")
            for column in columns:
                if column not in valid:
                    raise ConfigError(
                        f"{key}.columns: {column!r} is not a time history of the "
                        f"{self.model_name} model: valid are {', '.join(valid)}"
                    )
            name = spec.get("csv")
            if not isinstance(name, str) or not name:
                raise ConfigError(
                    f"{key}.csv is missing: give the CSV file (relative to the config)"
                )
            path = Path(name) if Path(name).is_absolute() else self.base_dir / name
            times, data = read_history_csv(path, f"{key}.csv", columns)
            sigma, given = self._history_sigma(key, spec, columns, data)
            out.append(
                HistoryTarget(speed, voltage, path, tuple(columns), times, data, sigma, given)
            )
        return out

    @staticmethod
    def _history_sigma(key, spec, columns, data):
        if "sigma" not in spec:
            rms = np.sqrt(np.mean(data**2, axis=0))
            for column, r in zip(columns, rms):
                if r == 0:
                    raise ConfigError(
                        f"{key}: column {column!r} is zero throughout: relative weighting "
                        "needs a non-zero column; give sigma"
                    )
            return RELATIVE_SIGMA * rms, False
        sigma = spec["sigma"]
        if isinstance(sigma, list):
            if len(sigma) != len(columns):
                raise ConfigError(
                    f"{key}.sigma has {len(sigma)} values for {len(columns)} columns: give one "
                    "number, or one per column"
                )
            values = [_number(f"{key}.sigma[{j}]", s, positive=True) for j, s in enumerate(sigma)]
        else:
            values = [_number(f"{key}.sigma", sigma, positive=True)] * len(columns)
        return np.asarray(values, dtype=float), True

    def _optimizer(self, spec) -> None:
        spec = _table("optimizer", spec, OPTIMIZER_KEYS)
        self.method = spec.get("method", "lbfgs")
        if self.method not in ("lbfgs", "adam"):
            raise ConfigError(f"optimizer.method {self.method!r} is invalid: 'lbfgs' or 'adam'")
        steps = spec.get("max_steps", 100)
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
            raise ConfigError(
                f"optimizer.max_steps {steps!r} is invalid: must be a whole number >= 1"
            )
        self.max_steps = steps
        self.gtol = _number("optimizer.gtol", spec.get("gtol", 1e-8), positive=True)
        self.ftol = _number("optimizer.ftol", spec.get("ftol", 1e-12), non_negative=True)
        self.learning_rate = _number(
            "optimizer.learning_rate", spec.get("learning_rate", 0.05), positive=True
        )
        self.gradient = spec.get("gradient", "forward")
        if self.gradient not in ("forward", "reverse"):
            raise ConfigError(
                f"optimizer.gradient {self.gradient!r} is invalid: 'forward' or 'reverse'"
            )


def read_history_csv(path: Path, key: str, columns) -> tuple[np.ndarray, np.ndarray]:
    """(times (T,) [s], data (T, C)) of `columns` from a CSV with a header row and a `t_s`
    column; every problem is a `ConfigError` naming `key`."""
    try:
        with open(path, newline="") as handle:
            rows = [row for row in csv.reader(handle) if any(cell.strip() for cell in row)]
    except FileNotFoundError:
        raise ConfigError(f"{key}: file {str(path)!r} does not exist") from None
    except (OSError, UnicodeDecodeError) as error:
        raise ConfigError(f"{key}: cannot read {str(path)!r}: {error}") from None
    if not rows:
        raise ConfigError(f"{key}: {str(path)!r} is empty: need a header row with t_s")
    header = [cell.strip() for cell in rows[0]]
    wanted = ["t_s", *columns]
    for column in wanted:
        if column not in header:
            raise ConfigError(
                f"{key}: column {column!r} not found in {path.name} (its columns: "
                f"{', '.join(header)})"
            )
    index = [header.index(c) for c in wanted]
    values = np.empty((len(rows) - 1, len(wanted)))
    for r, row in enumerate(rows[1:]):
        for j, col in enumerate(index):
            try:
                values[r, j] = float(row[col])
            except (IndexError, ValueError):
                cell = row[col] if col < len(row) else ""
                raise ConfigError(
                    f"{key}: {path.name} line {r + 2}, column {wanted[j]}: {cell!r} is not a number"
                ) from None
    if len(values) < 2:
        raise ConfigError(f"{key}: {path.name} has {len(values)} data row(s): need >= 2")
    if not np.all(np.isfinite(values)):
        raise ConfigError(f"{key}: {path.name} holds non-finite values (nan or inf)")
    times = values[:, 0]
    if times[0] < 0 or np.any(np.diff(times) <= 0):
        raise ConfigError(f"{key}: t_s of {path.name} must increase strictly from >= 0 s")
    return times, values[:, 1:]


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
    for field in _PER_MASS:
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
    """(0.5 sum r^2, d/d p_fit) by reverse-mode AD (diffrax's checkpointed adjoint)."""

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
    minimise: object  # jaxcrash._fitting.MinimiseResult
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
    from ._api import SimulationError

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


# ---- outputs --------------------------------------------------------------------------------


def _g(x, digits: int = 6) -> str:
    x = float(x)
    return "n/a" if not math.isfinite(x) else f"{x:.{digits}g}"


def markdown(result: CalibrationResult) -> str:
    """fit.md: the fitted parameters, the targets against the model, the optimisation."""
    d = result.to_json()
    cfg, u = result.config, result.uncertainty
    lines = [
        f"# Calibration of the {cfg.model_name} model",
        "",
        (
            f"Config: `{cfg.source}`. Loss = 0.5 sum(((model - target) / sigma)^2) over "
            f"{result.problem.m} residuals; weights: {d['sigma_mode']}."
        ),
        "",
        "## Parameters",
        "",
        "| parameter | unit | low | high | initial | fitted | fitted / initial | std | std [%] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for k, p in enumerate(cfg.fit):
        b = p.bounded
        lines.append(
            f"| {p.name} | {p.unit} | {b.low:g} | {b.high:g} | {_g(result.initial[k])} | "
            f"{_g(result.fitted[k], 8)} | {_g(result.fitted[k] / result.initial[k], 5)} | "
            f"{_g(u['std'][k], 3)} | {_g(u['relative_std_pct'][k], 3)} |"
        )
    if len(cfg.fit) > 1:
        lines += ["", "Correlations of the fitted values:", ""]
        lines.append("| | " + " | ".join(result.names) + " |")
        lines.append("|---" * (len(cfg.fit) + 1) + "|")
        for k, name in enumerate(result.names):
            row = " | ".join(_g(x, 3) for x in u["correlation"][k])
            lines.append(f"| {name} | {row} |")
    lines += [
        "",
        (
            f"Condition number of J^T J (relative units): {_g(u['condition_number'], 3)}; "
            f"residual degrees of freedom {u['dof']}; reduced chi^2 "
            f"{_g(u['reduced_chi2'], 4)}; s^2 used {_g(u['s2'], 4)}."
        ),
    ]
    if cfg.targets:
        lines += [
            "",
            "## Peak targets",
            "",
            (
                "| speed [km/h] | voltage [V] | metric | unit | target | sigma | "
                "initial model | fitted model | residual [sigma] | deviation [%] |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for t in d["targets"]:
            lines.append(
                f"| {t['speed_kmh']:g} | {t['voltage']:g} | {t['metric']} | {t['unit']} | "
                f"{_g(t['value'])} | {_g(t['sigma'], 3)} | {_g(t['model_initial'])} | "
                f"{_g(t['model_fitted'])} | {_g(t['residual_fitted'], 3)} | "
                f"{_g(t['deviation_fitted_pct'] if t['deviation_fitted_pct'] is not None else math.nan, 3)} |"
            )
    if cfg.histories:
        lines += [
            "",
            "## Time-history targets",
            "",
            (
                "| # | CSV | speed [km/h] | voltage [V] | column | points | sigma | "
                "RMS target | RMS residual initial [sigma] | RMS residual fitted [sigma] |"
            ),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for i, h in enumerate(d["histories"]):
            for c, s in h["columns"].items():
                lines.append(
                    f"| {i} | {Path(h['csv']).name} | {h['speed_kmh']:g} | {h['voltage']:g} | "
                    f"{c} | {h['points']} | {_g(s['sigma'], 3)} | {_g(s['rms_target'], 4)} | "
                    f"{_g(s['rms_residual_initial'], 4)} | {_g(s['rms_residual_fitted'], 4)} |"
                )
    mr = result.minimise
    lines += [
        "",
        "## Optimisation",
        "",
        (
            f"- {cfg.method}, gradient by {cfg.gradient} mode: {mr.steps} steps, "
            f"{'converged' if mr.converged else 'NOT converged'} (max |d loss / d z| "
            f"{_g(mr.grad_norm, 3)}), {result.evaluations} objective evaluations, "
            f"{mr.wall_s:.1f} s minimising, {result.wall_s:.1f} s in all (with compilation)."
        ),
        f"- loss {_g(mr.loss_history[0], 6)} -> {_g(d['loss_final'], 6)} (`loss.png`).",
    ]
    if result.cost:
        c = result.cost
        lines.append(
            f"- cost: one loss evaluation {c['loss_s'] * 1e3:.2f} ms, one loss + gradient "
            f"({c['gradient']} mode) {c['loss_and_gradient_s'] * 1e3:.2f} ms: ratio "
            f"{c['ratio']:.2f} (best of {c['repeats']} after compilation)."
        )
    if result.warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in result.warnings]
    return "\n".join(lines) + "\n"


def plot_loss(result: CalibrationResult, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = np.asarray(result.minimise.loss_history)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(np.arange(len(history)), np.maximum(history, 1e-300), marker=".")
    ax.set(xlabel="step", ylabel="loss = 0.5 sum r$^2$", title="calibration loss")
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_history(result: CalibrationResult, i: int, path) -> None:
    """Target, initial model and fitted model of history target `i`, one panel per column."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.config.histories[i]
    start, rows, cols = result.problem.slices[i]
    block = slice(start, start + rows * cols)
    v0 = result.values_initial[block].reshape(rows, cols)
    v1 = result.values_fitted[block].reshape(rows, cols)
    units = history_columns(result.config.model)
    fig, axes = plt.subplots(cols, 1, figsize=(7, 2.8 * cols + 0.6), sharex=True, squeeze=False)
    for j, (ax, column) in enumerate(zip(axes[:, 0], h.columns)):
        ax.plot(h.times, h.data[:, j], ".", ms=3, color="black", label="target")
        ax.plot(h.times, v0[:, j], "--", color="tab:gray", label="initial model")
        ax.plot(h.times, v1[:, j], "-", color="tab:red", label="fitted model")
        ax.set_ylabel(f"{column} [{units[column]}]")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{h.csv.name}: {h.speed_kmh:g} km/h, {h.voltage:g} V")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(result: CalibrationResult, out) -> list[Path]:
    """fit.json, fit.md, loss.png and history_<i>.png under `out`; returns the paths."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "fit.json", out / "fit.md", out / "loss.png"]
    written[0].write_text(json.dumps(result.to_json(), indent=2) + "\n")
    written[1].write_text(markdown(result))
    plot_loss(result, written[2])
    for i in range(len(result.config.histories)):
        path = out / f"history_{i}.png"
        plot_history(result, i, path)
        written.append(path)
    return written


def summary_line(result: CalibrationResult, out) -> str:
    """The CLI's one-line summary."""
    mr = result.minimise
    fitted = ", ".join(
        f"{n} = {_g(v, 6)} +/- {_g(s, 2)}"
        for n, v, s in zip(result.names, result.fitted, result.uncertainty["std"])
    )
    warn = f"; {len(result.warnings)} warning(s) in fit.md" if result.warnings else ""
    return (
        f"jaxcrash calibrate: {fitted}; loss {_g(mr.loss_history[0], 4)} -> "
        f"{_g(0.5 * result.residuals_fitted @ result.residuals_fitted, 4)} in {mr.steps} steps "
        f"({'converged' if mr.converged else 'not converged'}, {result.wall_s:.0f} s){warn}; "
        f"results in {out}"
    )


def calibrate(config_path, out, progress=None) -> tuple[CalibrationResult, list[Path]]:
    """Load, fit and write: what `jaxcrash calibrate --config FILE --out DIR` does."""
    config = CalibrationConfig.from_file(config_path)
    result = fit(config, progress=progress)
    return result, write_outputs(result, out)
