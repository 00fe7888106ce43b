"""The configuration of `jaxcrash optimize`: its TOML file, checked before any solve (every
problem is one `ConfigError` naming the key), and the design vector it defines: the bounded
design variables and the model and voltages a design vector stands for.

Schema: docs/optimize.md
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY, check_count
from jaxcrash._engine.inputs import MAX_SPEED_KMH
from jaxcrash._model.control import FeedbackLaw, SemiActiveModel, VoltageSchedule
from jaxcrash._model.crash_metrics import check_metrics_t_end
from jaxcrash._model.models import ProposedModel
from jaxcrash._toml import ConfigError, load_toml, number, table
from jaxcrash.studies.fitting import Bounded

OBJECTIVES = ("deceleration_ms2_M4", "occupant_clip3ms_ms2")
CONSTRAINTS = {"max_crush_m": "m", "mr_stroke_m": "m", "piston_stroke_m": "m"}
VOLTAGE_MODES = ("fixed", "per_speed", "schedule", "feedback")
TOP_LEVEL = {
    "objective", "temperature", "t_end", "n_points", "speeds", "design", "voltage",
    "constraints", "params", "optimizer",
}  # fmt: skip
DESIGN_KEYS = ("low", "high", "initial", "log")
MAX_ITERATIONS = 10_000  # optimizer.max_steps: inner steps per outer iteration
MAX_OUTER = 100  # optimizer.outer: augmented-Lagrangian iterations
FEEDBACK_BOUND = 12.0  # |bias|, |gains| <= 12: the sigmoid then spans 6e-6 .. 1 - 6e-6


def _whole(key, value, limit):
    """A whole-number key (an int, not 1.5 nor 2.0) within 1..limit, else one `ConfigError`."""
    return check_count(key, value, limit, "an iteration count", 1, ConfigError)


def _section(raw, key) -> dict:
    """The table `key` of the config (empty where absent), else one `ConfigError`."""
    return table(key, raw.get(key, {}))


class OptimizeConfig:
    """A validated design-optimisation configuration (schema: docs/optimize.md)."""

    def __init__(self, raw: dict, source: str = "config"):
        unknown = set(raw) - TOP_LEVEL
        if unknown:
            raise ConfigError(
                f"unknown key(s) {sorted(unknown)} in {source}: allowed are "
                f"{', '.join(sorted(TOP_LEVEL))}"
            )
        self.raw = raw
        self.objective = raw.get("objective", "deceleration_ms2_M4")
        if self.objective not in OBJECTIVES:
            raise ConfigError(
                f"objective {self.objective!r} is invalid: must be one of {', '.join(OBJECTIVES)}"
            )
        self.temperature = number("temperature", raw.get("temperature", 0.002), minimum=0.0)
        self.n_points = check_count(
            "n_points", raw.get("n_points", 601), MAX_POINTS, MAX_POINTS_WHY, 11, ConfigError
        )
        try:
            self.t_end = check_metrics_t_end(raw.get("t_end", 0.3), self.n_points)
        except ValueError as error:
            raise ConfigError(str(error)) from None
        speeds = _section(raw, "speeds")
        kmh = speeds.get("speed_kmh")
        if not isinstance(kmh, list) or not kmh:
            raise ConfigError("speeds.speed_kmh is missing: give a list of speeds [km/h] > 0")
        self.speeds_kmh = np.array(
            [number("speeds.speed_kmh", v, minimum=0.0, strict=True) for v in kmh]
        )
        if self.speeds_kmh.max() > MAX_SPEED_KMH:
            raise ConfigError(
                f"speeds.speed_kmh {self.speeds_kmh.max():g} is invalid: allowed are speeds "
                f"up to {MAX_SPEED_KMH:g} km/h (the model's validity limit)"
            )
        weights = speeds.get("weights", [1.0] * len(kmh))
        if not isinstance(weights, list) or len(weights) != len(kmh):
            raise ConfigError(
                f"speeds.weights must be a list of {len(kmh)} numbers (one per speed)"
            )
        self.weights = np.array([number("speeds.weights", w, minimum=0.0) for w in weights])
        if self.weights.sum() <= 0:
            raise ConfigError("speeds.weights are all 0: give at least one positive weight")
        self.weights = self.weights / self.weights.sum()

        model = ProposedModel()
        valid = model.param_names()
        fixed = _section(raw, "params")
        for name, value in fixed.items():
            if name not in valid:
                raise ConfigError(
                    f'params."{name}" is not a parameter: valid are {", ".join(valid)}'
                )
            number(f'params."{name}"', value)
        try:
            self.base_model = model.with_params({k: float(v) for k, v in fixed.items()})
        except ValueError as error:
            raise ConfigError(f"params: {error}") from None
        self.design: list[tuple[str, Bounded, float]] = []
        for name, spec in _section(raw, "design").items():
            key = f'design."{name}"'
            if name not in valid or name.startswith("mr.voltage"):
                raise ConfigError(f"{key} is not a parameter: valid are {', '.join(valid)}")
            if not isinstance(spec, dict) or not {"low", "high"} <= set(spec):
                raise ConfigError(f"{key} needs low and high")
            table(key, spec, DESIGN_KEYS)  # unknown keys
            low, high = number(f"{key}.low", spec["low"]), number(f"{key}.high", spec["high"])
            log = spec.get("log", True)
            if not isinstance(log, bool):
                raise ConfigError(f"{key}.log {log!r} is invalid: true or false")
            try:
                bounded = Bounded(name, low, high, log)
                initial = number(
                    f"{key}.initial", spec.get("initial", float(self.base_model.params()[name]))
                )
                bounded.to_unconstrained(initial)
            except ValueError as error:
                raise ConfigError(f"{key}: {error}") from None
            self.design.append((name, bounded, initial))

        voltage = _section(raw, "voltage")
        self.voltage_mode = voltage.get("mode", "fixed")
        if self.voltage_mode not in VOLTAGE_MODES:
            raise ConfigError(
                f"voltage.mode {self.voltage_mode!r} is invalid: must be one of "
                f"{', '.join(VOLTAGE_MODES)}"
            )
        lo, hi = model.voltage_range
        self.voltage = number("voltage.value", voltage.get("value", hi), minimum=0.0)
        if not (lo <= self.voltage <= hi):
            raise ConfigError(
                f"voltage.value {self.voltage!r} is invalid: must be within [{lo:g}, {hi:g}] V"
            )
        self.knots_s = None
        if self.voltage_mode == "schedule":
            knots = voltage.get("knots_s")
            if not isinstance(knots, list) or len(knots) < 2:
                raise ConfigError(
                    "voltage.knots_s is missing: give >= 2 times [s], from 0, increasing"
                )
            self.knots_s = tuple(number("voltage.knots_s", k, minimum=0.0) for k in knots)
            if self.knots_s[0] != 0 or any(b <= a for a, b in zip(self.knots_s, self.knots_s[1:])):
                raise ConfigError(
                    f"voltage.knots_s {list(knots)!r} is invalid: must start at 0 and increase"
                )
            if self.knots_s[-1] > self.t_end:
                raise ConfigError(
                    f"voltage.knots_s {self.knots_s[-1]!r} is invalid: every knot must be "
                    f"within 0-t_end ({self.t_end:g} s)"
                )
        if not self.design and self.voltage_mode == "fixed":
            raise ConfigError(
                'nothing to optimise: give [design."group.name"] tables or a voltage mode '
                "other than fixed"
            )

        self.constraints = {}
        for name, limit in _section(raw, "constraints").items():
            if name not in CONSTRAINTS:
                raise ConfigError(
                    f"constraints.{name} is invalid: allowed are {', '.join(CONSTRAINTS)}"
                )
            self.constraints[name] = number(f"constraints.{name}", limit, minimum=0.0, strict=True)

        opt = _section(raw, "optimizer")
        self.method = opt.get("method", "lbfgs")
        if self.method not in ("lbfgs", "adam"):
            raise ConfigError(f"optimizer.method {self.method!r} is invalid: must be lbfgs or adam")
        self.max_steps = _whole("optimizer.max_steps", opt.get("max_steps", 30), MAX_ITERATIONS)
        self.learning_rate = number(
            "optimizer.learning_rate", opt.get("learning_rate", 0.05), minimum=0.0, strict=True
        )
        self.outer = _whole("optimizer.outer", opt.get("outer", 4), MAX_OUTER)
        self.penalty = number(
            "optimizer.penalty", opt.get("penalty", 100.0), minimum=0.0, strict=True
        )

    @classmethod
    def from_file(cls, path) -> OptimizeConfig:
        """The config of a TOML file."""
        return cls(load_toml(path), source=str(path))

    # ---- design vector -------------------------------------------------------------------

    def variables(self) -> list[tuple[str, Bounded, float]]:
        """Every design variable (name, bounds, initial value), in the design vector's order."""
        out = list(self.design)
        n = len(self.speeds_kmh)
        if self.voltage_mode == "per_speed":
            out += [
                (
                    f"voltage@{s:g}km/h",
                    Bounded(f"voltage@{s:g}", 0.0, self.voltage, False),
                    0.999 * self.voltage,
                )
                for s in self.speeds_kmh[:n]
            ]
        elif self.voltage_mode == "schedule":
            out += [
                (f"control.level_{i}", Bounded(f"control.level_{i}", 0.0, 1.0, False), 0.999)
                for i in range(len(self.knots_s))
            ]
        elif self.voltage_mode == "feedback":
            b = FEEDBACK_BOUND
            out += [
                ("control.bias", Bounded("control.bias", -b, b, False), 6.0),
                ("control.gain_velocity", Bounded("control.gain_velocity", -b, b, False), 0.0),
                ("control.gain_stroke", Bounded("control.gain_stroke", -b, b, False), 0.0),
            ]
        return out

    def initial_z(self) -> np.ndarray:
        """The unconstrained design vector of the initial values."""
        return np.array([b.to_unconstrained(v) for _, b, v in self.variables()])

    def build(self, z):
        """(model, voltages (N,)) of the design vector z (traceable)."""
        variables = self.variables()
        values = [b.to_physical(z[i]) for i, (_, b, _) in enumerate(variables)]
        k = len(self.design)
        model = self.base_model.with_params(
            {name: values[i] for i, (name, _, _) in enumerate(self.design)}
        )
        n = len(self.speeds_kmh)
        voltages = jnp.full((n,), self.voltage)
        if self.voltage_mode == "per_speed":
            voltages = jnp.stack(values[k : k + n])
        elif self.voltage_mode == "schedule":
            model = SemiActiveModel(
                model.vehicle, model.mr, model.absorber, VoltageSchedule(self.knots_s, values[k:])
            )
        elif self.voltage_mode == "feedback":
            model = SemiActiveModel(
                model.vehicle, model.mr, model.absorber, FeedbackLaw(*values[k:])
            )
        return model, voltages

    def physical(self, z) -> dict[str, float]:
        """{variable: physical value} of the design vector z."""
        return {name: float(b.to_physical(z[i])) for i, (name, b, _) in enumerate(self.variables())}
