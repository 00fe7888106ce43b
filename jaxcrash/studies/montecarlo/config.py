"""Monte Carlo configuration: a TOML config checked into `MonteCarloConfig`, whose inputs
are `Distribution`s. Every problem is reported before any work, as one `ConfigError` naming
the key.

Schema: docs/montecarlo.md
"""

from __future__ import annotations

import math

import numpy as np

from jaxcrash._toml import ConfigError, load_toml, number
from jaxcrash.studies.metrics import config_t_end

# lanes that share one solve in every Monte Carlo run (run.json records it): fixed, so that a
# sample's result does not depend on the chunk size, the devices or the processes
ENSEMBLE = 512
SAMPLERS = ("random", "lhs", "sobol")
MAX_SEED = 2**63 - 1
TOP_LEVEL = {
    "model",
    "samples",
    "seed",
    "sampler",
    "t_end",
    "preenergised",
    "speed_kmh",
    "voltage",
    "params",
    "thresholds",
}
DISTRIBUTIONS = {
    "fixed": ("value",),
    "uniform": ("low", "high"),
    "normal": ("mean", "std"),
    "truncnormal": ("mean", "std", "low", "high"),
    "lognormal": ("median", "sigma"),
}


class Distribution:
    """One input's distribution; `ppf` maps uniform variates in (0, 1) to its values."""

    def __init__(self, key: str, spec: dict):
        if not isinstance(spec, dict):
            raise ConfigError(f"{key} must be a table with dist = one of {sorted(DISTRIBUTIONS)}")
        kind = spec.get("dist")
        if kind not in DISTRIBUTIONS:
            raise ConfigError(
                f"{key}.dist {kind!r} is invalid: must be one of {', '.join(DISTRIBUTIONS)}"
            )
        needed = DISTRIBUTIONS[kind]
        unknown = set(spec) - {"dist", *needed}
        if unknown:
            raise ConfigError(
                f"{key}: unknown key(s) {sorted(unknown)} for dist = {kind!r} "
                f"(expected {', '.join(needed)})"
            )
        missing = [k for k in needed if k not in spec]
        if missing:
            raise ConfigError(f"{key}: dist = {kind!r} needs {', '.join(missing)}")
        values = {k: number(f"{key}.{k}", spec[k]) for k in needed}
        if "low" in values and not values["low"] < values["high"]:
            raise ConfigError(f"{key}: low {values['low']:g} must be below high {values['high']:g}")
        for k in ("std", "sigma", "median"):
            if k in values and not values[k] > 0:
                raise ConfigError(f"{key}.{k} {values[k]:g} is invalid: must be > 0")
        self.key, self.kind, self.values = key, kind, values

    @property
    def is_fixed(self) -> bool:
        return self.kind == "fixed"

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Values at uniform variates u in (0, 1) (inverse CDF)."""
        from scipy import stats

        v = self.values
        if self.kind == "fixed":
            return np.full(np.shape(u), v["value"])
        if self.kind == "uniform":
            return v["low"] + u * (v["high"] - v["low"])
        if self.kind == "normal":
            return stats.norm.ppf(u, loc=v["mean"], scale=v["std"])
        if self.kind == "truncnormal":
            a, b = ((v["low"] - v["mean"]) / v["std"], (v["high"] - v["mean"]) / v["std"])
            return stats.truncnorm.ppf(u, a, b, loc=v["mean"], scale=v["std"])
        return v["median"] * np.exp(v["sigma"] * stats.norm.ppf(u))

    def describe(self) -> str:
        return f"{self.kind}(" + ", ".join(f"{k}={x:g}" for k, x in self.values.items()) + ")"


class MonteCarloConfig:
    """A validated configuration. `inputs` maps each input name (`speed_kmh`, `voltage`,
    `group.name`) to its `Distribution`, in a fixed order (the sampled columns' order)."""

    def __init__(self, raw: dict, source: str = "config"):
        self.raw = raw
        unknown = set(raw) - TOP_LEVEL
        if unknown:
            raise ConfigError(
                f"unknown key(s) {sorted(unknown)} in {source}: allowed are "
                f"{', '.join(sorted(TOP_LEVEL))}"
            )
        self.model = raw.get("model", "proposed")
        if self.model not in ("base", "proposed"):
            raise ConfigError(f"model {self.model!r} is invalid: must be 'base' or 'proposed'")
        self.samples = _integer(raw, "samples", None, minimum=1)
        self.seed = _integer(raw, "seed", 0, minimum=0)
        if self.seed > MAX_SEED:
            raise ConfigError(
                f"seed {self.seed!r} is invalid: must be a whole number within 0-{MAX_SEED} "
                "(a 63-bit integer, what JAX's random keys take)"
            )
        self.sampler = raw.get("sampler", "random")
        if self.sampler not in SAMPLERS:
            raise ConfigError(
                f"sampler {self.sampler!r} is invalid: must be one of {', '.join(SAMPLERS)}"
            )
        self.t_end = config_t_end(raw.get("t_end", 0.3))
        self.preenergised = raw.get("preenergised", False)
        if not isinstance(self.preenergised, bool):
            raise ConfigError(f"preenergised {self.preenergised!r} is invalid: true or false")
        if "speed_kmh" not in raw:
            raise ConfigError(
                "speed_kmh is missing: give its distribution, e.g. "
                '[speed_kmh] dist = "fixed" value = 56'
            )
        self.inputs = {"speed_kmh": Distribution("speed_kmh", raw["speed_kmh"])}
        voltage = raw.get("voltage", {"dist": "fixed", "value": 0.0})
        self.inputs["voltage"] = Distribution("voltage", voltage)
        params = raw.get("params", {})
        if not isinstance(params, dict):
            raise ConfigError('params must be a table of [params."group.name"] tables')
        valid = self.build_model().param_names()
        for name, spec in params.items():
            if name not in valid:
                raise ConfigError(
                    f'params."{name}" is not a parameter of the {self.model} '
                    f"model: valid are {', '.join(valid)}"
                )
            self.inputs[name] = Distribution(f'params."{name}"', spec)
        self.thresholds = {}
        thresholds = raw.get("thresholds", {})
        if not isinstance(thresholds, dict):
            raise ConfigError(
                f"thresholds {thresholds!r} is invalid: must be a table of metric = limit, "
                "e.g. [thresholds] deceleration_ms2_M4 = 588.4"
            )
        metrics = result_metrics(self.build_model())
        for metric, limit in thresholds.items():
            if metric not in metrics:
                raise ConfigError(
                    f"thresholds.{metric}: no such metric of the {self.model} model; metrics "
                    f"are {', '.join(metrics)}"
                )
            if (
                isinstance(limit, bool)
                or not isinstance(limit, (int, float))
                or not math.isfinite(limit)
            ):
                raise ConfigError(f"thresholds.{metric} {limit!r} is invalid: must be a number")
            self.thresholds[metric] = float(limit)
        self._check_support()
        self._check_sizes()

    def bytes_per_sample(self) -> int:
        """Memory one sample takes in a run: its uniform variates (twice: Sobol' draws a
        power-of-two prefix) and its row of inputs and results, twice (the chunks merged
        into one table and the summary's copies)."""
        columns = 2 + len(self.inputs) + len(result_metrics(self.build_model()))
        return 8 * (2 * columns + 2 * len(self.sampled()))

    def _check_sizes(self) -> None:
        """`samples` at most what `MEMORY_BUDGET_BYTES` holds (one `ConfigError`)."""
        from jaxcrash._bounds import check_count, memory_limit, memory_why

        each = self.bytes_per_sample()
        why = memory_why(each, "the samples and their results")
        check_count("samples", self.samples, memory_limit(each), why, error=ConfigError)

    def build_model(self):
        from jaxcrash._model.models import BaseModel, ProposedModel

        return BaseModel() if self.model == "base" else ProposedModel()

    def _check_support(self):
        """Distributions that can give impossible values are errors before any work."""
        from jaxcrash._engine.inputs import MAX_SPEED_KMH

        for name, dist in self.inputs.items():
            if name.startswith("mr.voltage_") and not dist.is_fixed:
                raise ConfigError(
                    f'params."{name}" sets the model\'s voltage range, which is '
                    'the same for every sample: use dist = "fixed"'
                )
            if name == "speed_kmh":
                lowest = _lowest(dist)
                if lowest is None or lowest <= 0:
                    raise ConfigError(
                        f"speed_kmh: {dist.describe()} can give speeds <= 0 km/h; "
                        'use dist = "truncnormal" with low > 0'
                    )
                highest = _highest(dist)
                if highest is not None and highest > MAX_SPEED_KMH:
                    raise ConfigError(
                        f"speed_kmh: {dist.describe()} gives speeds up to {highest:g} km/h; "
                        f"allowed are speeds up to {MAX_SPEED_KMH:g} km/h (the model's "
                        "validity limit)"
                    )

    @classmethod
    def from_file(cls, path) -> MonteCarloConfig:
        return cls(load_toml(path), source=str(path))

    def fingerprint(self) -> str:
        """A hash of the configuration as written (what a resumed run must match)."""
        import hashlib
        import json

        return hashlib.sha256(json.dumps(self.raw, sort_keys=True).encode()).hexdigest()[:16]

    def sampled(self) -> list[str]:
        """Names of the inputs that vary (the dimensions of the sampler)."""
        return [k for k, d in self.inputs.items() if not d.is_fixed]


def result_metrics(model) -> list[str]:
    """The result columns of a Monte Carlo run of `model` (every `[thresholds]` name)."""
    from jaxcrash.studies.metrics import metric_names

    names = metric_names(model)
    at = names.index("max_crush_m") if "max_crush_m" in names else len(names)
    return names[:at] + ["energy_balance_residual"] + names[at:]


def _highest(dist: Distribution) -> float | None:
    """The highest value a bounded distribution can give (None: unbounded above; its samples
    are checked once drawn)."""
    v = dist.values
    return {"fixed": v.get("value"), "uniform": v.get("high"), "truncnormal": v.get("high")}.get(
        dist.kind
    )


def _lowest(dist: Distribution) -> float | None:
    """The lowest value a distribution can give (None: unbounded below)."""
    v = dist.values
    return {
        "fixed": v.get("value"),
        "uniform": v.get("low"),
        "truncnormal": v.get("low"),
        "lognormal": 0.0 + 1e-300,
    }.get(dist.kind)


def _integer(raw, key, default, minimum):
    value = raw.get(key, default)
    if value is None:
        raise ConfigError(f"{key} is missing: give a whole number >= {minimum}")
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ConfigError(f"{key} {value!r} is invalid: must be a whole number >= {minimum}")
    return value
