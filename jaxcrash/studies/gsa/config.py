"""Global sensitivity configuration: the Monte Carlo input schema (`MonteCarloConfig`) with
SALib's base sample N as `samples`, the peak metrics to analyse, and the bootstrap of the
confidence intervals. `sampler` and `[thresholds]` are errors here, as is a config in which no
input varies; `samples` and `bootstrap` are bounded by the memory they take.

Schema: docs/gsa.md
"""

from __future__ import annotations

from jaxcrash._bounds import check_count, memory_limit, memory_why
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES
from jaxcrash._toml import ConfigError
from jaxcrash.studies.metrics import metric_names
from jaxcrash.studies.montecarlo.config import TOP_LEVEL, MonteCarloConfig, result_metrics

GSA_KEYS = ("metrics", "bootstrap", "confidence")
GSA_TOP_LEVEL = (TOP_LEVEL - {"sampler", "thresholds"}) | set(GSA_KEYS)
MIN_SAMPLES = 8
DEFAULT_BOOTSTRAP = 1000
BOOTSTRAP_BYTES = 32  # SALib's resampling: bytes per (base sample, resample)
DEFAULT_CONFIDENCE = 0.95


class GSAConfig(MonteCarloConfig):
    """A validated GSA configuration: the Monte Carlo input schema, `samples` = SALib's base
    sample N (a power of 2), `metrics` (peak metrics only), `bootstrap` and `confidence`.
    `varying` lists the inputs that vary (at least one). Every problem is one `ConfigError`
    naming the key."""

    def __init__(self, raw: dict, source: str = "config"):
        if not isinstance(raw, dict):
            raise ConfigError(f"{source}: the config must be a TOML table")
        unknown = set(raw) - GSA_TOP_LEVEL
        if "thresholds" in unknown:
            raise ConfigError(
                "thresholds are not used by gsa (they give montecarlo's exceedance "
                "probabilities): remove the [thresholds] table"
            )
        if "sampler" in unknown:
            raise ConfigError(
                "sampler is not used by gsa (it always samples SALib's Saltelli design, "
                "a scrambled Sobol' sequence): remove the key"
            )
        if unknown:
            raise ConfigError(
                f"unknown key(s) {sorted(unknown)} in {source}: allowed are "
                f"{', '.join(sorted(GSA_TOP_LEVEL))}"
            )
        samples = raw.get("samples")
        if samples is None:
            raise ConfigError(
                "samples is missing: give SALib's base sample N, a power of 2 >= "
                f"{MIN_SAMPLES} (the design has N (D + 2) runs for D varying inputs)"
            )
        if (
            isinstance(samples, bool)
            or not isinstance(samples, int)
            or samples < MIN_SAMPLES
            or samples & (samples - 1)
        ):
            raise ConfigError(
                f"samples {samples!r} is invalid: must be a power of 2 >= {MIN_SAMPLES} "
                "(SALib's base sample N; the design has N (D + 2) runs)"
            )
        rest = {k: v for k, v in raw.items() if k not in GSA_KEYS}
        super().__init__(rest, source)
        self.raw = raw
        self.metrics = _check_metrics(raw, self.build_model())
        self.bootstrap = raw.get("bootstrap", DEFAULT_BOOTSTRAP)
        if (
            isinstance(self.bootstrap, bool)
            or not isinstance(self.bootstrap, int)
            or self.bootstrap < 10
        ):
            raise ConfigError(
                f"bootstrap {self.bootstrap!r} is invalid: must be a whole number >= 10 "
                "(resamples for the confidence intervals)"
            )
        self.confidence = raw.get("confidence", DEFAULT_CONFIDENCE)
        if (
            isinstance(self.confidence, bool)
            or not isinstance(self.confidence, (int, float))
            or not 0 < self.confidence < 1
        ):
            raise ConfigError(
                f"confidence {self.confidence!r} is invalid: must be a number strictly "
                "between 0 and 1, e.g. 0.95"
            )
        self.confidence = float(self.confidence)
        self.varying = self.sampled()
        if not self.varying:
            raise ConfigError(
                'no input varies: give speed_kmh, voltage or a [params."group.name"] '
                'table a distribution other than "fixed"'
            )
        self._check_gsa_sizes()

    def _check_sizes(self) -> None:
        """No Monte Carlo bound here (the parent's check, replaced): N and `bootstrap` are
        bounded by `_check_gsa_sizes` once the GSA keys are read."""

    def bytes_per_base_sample(self) -> int:
        """Memory per base sample N: its D + 2 design runs (unit and mapped inputs, every
        result column, twice for the tables written) and its gradient lane (one gradient per
        metric and input, twice), 8 bytes a number."""
        d, k = len(self.varying), len(self.metrics)
        columns = 2 + len(self.inputs) + len(result_metrics(self.build_model()))
        return 8 * ((d + 2) * 2 * (2 * d + columns) + 2 * k * (d + 1))

    def _check_gsa_sizes(self) -> None:
        """N a power of 2 at most what `MEMORY_BUDGET_BYTES` holds, and `bootstrap` at most
        what SALib's resampling holds (an (N, bootstrap) index array and three (N, bootstrap)
        resampled copies: 32 bytes per sample and resample)."""
        each = self.bytes_per_base_sample()
        limit = memory_limit(each)
        power = 1 << (limit.bit_length() - 1) if limit >= 1 else 0
        if self.samples > power:
            what = f"the {len(self.varying) + 2} design runs and gradient lane of a base sample"
            raise ConfigError(
                f"samples {self.samples!r} is invalid: must be a power of 2 within "
                f"{MIN_SAMPLES}-{power:,} ({memory_why(each, what)})"
            )
        check_count(
            "bootstrap",
            self.bootstrap,
            memory_limit(BOOTSTRAP_BYTES * self.samples),
            memory_why(BOOTSTRAP_BYTES * self.samples, f"resamples of {self.samples:,} samples"),
            minimum=10,
            error=ConfigError,
        )

    @property
    def runs(self) -> int:
        """Runs of the Saltelli design: N (D + 2)."""
        return self.samples * (len(self.varying) + 2)

    @property
    def problem(self) -> dict:
        """SALib's problem: the varying inputs, each on the unit interval (the design is drawn
        on the unit hypercube and mapped through the inputs' inverse CDFs)."""
        d = len(self.varying)
        return {"num_vars": d, "names": list(self.varying), "bounds": [[0.0, 1.0]] * d}


def _check_metrics(raw: dict, model) -> list[str]:
    """The config's `metrics`: peak metrics of `model`, listed once each (else one
    `ConfigError`)."""
    metrics = raw.get("metrics")
    if metrics is None:
        raise ConfigError(
            "metrics is missing: give a list of metric names, e.g. "
            'metrics = ["deceleration_ms2_M4"]'
        )
    if not isinstance(metrics, list) or not metrics or not all(isinstance(m, str) for m in metrics):
        raise ConfigError(
            f"metrics {metrics!r} is invalid: must be a non-empty list of names, "
            'e.g. ["deceleration_ms2_M4"]'
        )
    valid = [m for m in metric_names(model) if m not in CRASH_METRIC_NAMES]
    for name in metrics:
        if name in CRASH_METRIC_NAMES:
            raise ConfigError(
                f"metrics: {name!r} is a crash-engineering metric: gsa offers the peak metrics "
                "(one peak solve serves them all); for the crush use displacement_m_M3 (the "
                "same maximum of M3's displacement, located inside the solver steps)"
            )
        if name not in valid:
            raise ConfigError(
                f"metrics: {name!r} is not a metric of the {model.name} model: valid are "
                f"{', '.join(valid)}"
            )
    repeated = sorted({m for m in metrics if metrics.count(m) > 1})
    if repeated:
        raise ConfigError(f"metrics: {repeated[0]!r} is listed more than once")
    return list(metrics)
