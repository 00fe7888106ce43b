"""The configuration of `jaxcrash calibrate`: its TOML file, checked before any simulation
(every problem is one `ConfigError` naming the key), and the measured histories it names.

Schema: docs/calibrate.md
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY, check_count
from jaxcrash._engine.inputs import MAX_SPEED_KMH
from jaxcrash._engine.solve import SolverSettings
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES
from jaxcrash._toml import ConfigError, load_toml, number, table
from jaxcrash.studies.fitting import Bounded
from jaxcrash.studies.metrics import config_t_end, metric_names

RELATIVE_SIGMA = 0.01  # default weighting: 1 % of |value| (targets) or of the RMS (histories)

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
PER_MASS_METRICS = (
    "displacement_m",
    "displacement_time_s",
    "deceleration_ms2",
    "deceleration_time_s",
)


def peak_metric_names(model) -> list[str]:
    """The metrics a peak target may name: those of `jaxcrash sensitivity` except the
    crash-engineering metrics (the peak targets share one batched peak solve; a crash metric
    needs a history solve: give the history itself as a target instead)."""
    return [m for m in metric_names(model) if m not in CRASH_METRIC_NAMES]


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
    """A validated calibration config (schema: docs/calibrate.md). `model` is the model with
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
        from jaxcrash._model.models import BaseModel, ProposedModel

        model = BaseModel() if self.model_name == "base" else ProposedModel()
        self.t_end = config_t_end(raw.get("t_end", 0.3))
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
        solver = table("solver", raw.get("solver", {}), SOLVER_KEYS)
        self.settings = SolverSettings(
            rtol=number("solver.rtol", solver.get("rtol", 1e-6), minimum=0, strict=True),
            atol=number("solver.atol", solver.get("atol", 1e-8), minimum=0, strict=True),
        )

    @classmethod
    def from_file(cls, path) -> CalibrationConfig:
        """The config of a TOML file (relative CSV paths are relative to its folder)."""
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
            changes[name] = number(f'params."{name}"', value)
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
            spec = table(key, spec, FIT_KEYS)
            for needed in ("low", "high"):
                if needed not in spec:
                    raise ConfigError(f"{key}.{needed} is missing: give the bounds low < high")
            low, high = number(f"{key}.low", spec["low"]), number(f"{key}.high", spec["high"])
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
                initial = number(f"{key}.initial", spec["initial"])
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
        speed = number(f"{key}.speed_kmh", spec["speed_kmh"], minimum=0, strict=True)
        if speed > MAX_SPEED_KMH:
            raise ConfigError(
                f"{key}.speed_kmh {speed:g} is invalid: allowed are speeds up to "
                f"{MAX_SPEED_KMH:g} km/h (the model's validity limit)"
            )
        voltage = number(f"{key}.voltage", spec.get("voltage", 0.0))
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
            spec = table(key, spec, TARGET_KEYS)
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
            value = number(f"{key}.value", spec["value"])
            if "sigma" in spec:
                sigma = number(f"{key}.sigma", spec["sigma"], minimum=0, strict=True)
                given = True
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
            spec = table(key, spec, HISTORY_KEYS)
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
            values = [
                number(f"{key}.sigma[{j}]", s, minimum=0, strict=True) for j, s in enumerate(sigma)
            ]
        else:
            values = [number(f"{key}.sigma", sigma, minimum=0, strict=True)] * len(columns)
        return np.asarray(values, dtype=float), True

    def _optimizer(self, spec) -> None:
        spec = table("optimizer", spec, OPTIMIZER_KEYS)
        self.method = spec.get("method", "lbfgs")
        if self.method not in ("lbfgs", "adam"):
            raise ConfigError(f"optimizer.method {self.method!r} is invalid: 'lbfgs' or 'adam'")
        self.max_steps = check_count(
            "optimizer.max_steps", spec.get("max_steps", 100), 10_000, "optimiser steps", 1,
            ConfigError,
        )
        self.gtol = number("optimizer.gtol", spec.get("gtol", 1e-8), minimum=0, strict=True)
        self.ftol = number("optimizer.ftol", spec.get("ftol", 1e-12), minimum=0)
        self.learning_rate = number(
            "optimizer.learning_rate", spec.get("learning_rate", 0.05), minimum=0, strict=True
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
    if not 2 <= len(values) <= MAX_POINTS:
        raise ConfigError(
            f"{key}: {path.name} has {len(values):,} data row(s): need 2-{MAX_POINTS:,} "
            f"({MAX_POINTS_WHY})"
        )
    if not np.all(np.isfinite(values)):
        raise ConfigError(f"{key}: {path.name} holds non-finite values (nan or inf)")
    times = values[:, 0]
    if times[0] < 0 or np.any(np.diff(times) <= 0):
        raise ConfigError(f"{key}: t_s of {path.name} must increase strictly from >= 0 s")
    return times, values[:, 1:]
