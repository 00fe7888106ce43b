"""Global sensitivity analysis: Sobol' indices (SALib) and derivative-based global sensitivity
measures (DGSM) from batched AD gradients, side by side.

**Config** (`GSAConfig`, TOML): the input schema of `jaxcrash montecarlo` (`model`, `seed`,
`t_end`, `preenergised`, `[speed_kmh]`, `[voltage]`, `[params."group.name"]` distributions,
see `jaxcrash.studies.montecarlo.config`) plus

- `samples`: SALib's base sample N, a power of 2 >= 8; the Saltelli design has N (D + 2)
  runs for D varying inputs (first-order and total indices, no second order);
- `metrics`: list of peak-metric names (as in `jaxcrash.studies.sensitivity.run.metric_names`), e.g.
  `["deceleration_ms2_M4", "displacement_m_M3"]`: one peak solve and one reverse pass serve
  all of them. The crash-engineering metrics (a history solve each) are not offered;
  `displacement_m_M3` is the maximum crush `max_crush_m`, located inside the steps;
- optional `bootstrap` (resamples for every confidence interval, default 1000) and
  `confidence` (their level, default 0.95).

`sampler` (the design is always Saltelli's) and `[thresholds]` (a Monte Carlo notion) are
errors here, as is a config in which no input varies.

**Sobol' indices.** `SALib.sample.sobol.sample` draws the design on the unit hypercube
(scrambled Sobol' sequence, seeded with `seed`); each column goes through its input's inverse
CDF, so any distribution of the schema works. Every run goes through the batch engine, and
`SALib.analyze.sobol.analyze` gives S1 and ST (Saltelli 2010 / Jansen estimators) with
bootstrap confidence half-widths (normal approximation). A failed run stops the analysis with
one line (the estimators need the whole design).

**DGSM** (Sobol' and Kucherenko 2009; Lamboni et al. 2013). On the design's base matrix A
(the first row of each of its N blocks of D + 2 rows: N scrambled Sobol' points), the
exact reverse-mode gradient of every metric with respect to every varying input is taken in
batches: with per-lane inputs of shape (n,), the gradient of the sum of the lanes' metrics
gives each lane's own gradient (the lanes are independent: step sizes carry no gradient).
nu_i = E[(df/dx_i)^2] (units: metric^2 per input unit^2; speed in km/h), and the Poincare
inequality bounds the total index: ST_i <= C_i nu_i / Var(f), with Var(f) over the same lanes
and C_i the Poincare constant of input i's distribution:

- uniform(a, b): (b - a)^2 / pi^2 (exact);
- normal(sigma): sigma^2 (exact);
- truncnormal(sigma, [a, b]): min(sigma^2, (b - a)^2 / pi^2); both are bounds of a log-concave
  density on an interval (Bakry-Emery: the Gaussian factor; Payne-Weinberger: the interval's
  length), so their minimum is a valid constant (not always the sharpest);
- lognormal(sigma): no Poincare inequality holds for a lognormal variable (its tails are too
  heavy), but Sobol' indices do not change under a monotone change of variable: the DGSM is
  taken with respect to ln x (nu = E[(x df/dx)^2], column `dgsm_wrt` = "ln x") with C = sigma^2.

Confidence intervals of nu and of the bound are bootstrap percentile intervals over the
gradient lanes (nu and Var(f) resampled together). A lane whose gradient is not finite is
left out of the DGSM and counted. Every lane's gradient is also checked against a central
difference of the forward pass along a random direction (`gradient_check`); the lanes that
disagree by more than 5 % are counted in `gsa.json`, `indices.md` and the CLI's line.

**Execution and cost.** Every pass is one jitted, ahead-of-time compiled function of a block
of lanes, run block after block; each block is one ensemble solve of the batch engine
(`peaks`) of `block_lanes(config, kind)` lanes: min(512, N) in the design's forward pass,
min(64, N) in the gradient pass and its check (on 2 CPU cores a gradient lane costs 12 ms in
ensembles of 32 or 64 lanes, 16 ms in 128 and 22 ms in 512, and compiles in half the time).
The forward passes put one block on every local device at a time (`shard_map`, one
compilation); the gradient pass runs on the first device (reverse mode through diffrax's
checkpointed loop fails inside `shard_map`, and each further device would need its own
compilation, 40-50 s on 2 CPU cores). `gradient_to_forward_cost_ratio` is the device time
per lane of the gradient pass (the metrics and all their gradients: one forward solve and
one reverse pass vmapped over the K metrics) over that of the design's forward pass, as run;
`..._same_ensemble` divides by the check's forward pass instead (same ensemble size);
compilation excluded from both. The ensembles hold consecutive lanes, so results depend on
the device count at the level of the solver tolerances.

**Outputs** (`run_gsa`): `indices.csv` (tidy), `indices.md`, `gsa.json`, `design.parquet`
(every design run: inputs, metrics, status), `gradients.parquet` (the gradient lanes:
inputs, metrics, `d[metric]/d[input]`) and `gsa_<metric>.png`.
"""

from __future__ import annotations

import collections
import csv
import math
import time
from pathlib import Path

import numpy as np

from jaxcrash._bounds import check_count, memory_limit, memory_why
from jaxcrash.studies.montecarlo.config import TOP_LEVEL, ConfigError, MonteCarloConfig, result_metrics
from jaxcrash.studies.montecarlo.run import ENSEMBLE, KMH, check_samples
from jaxcrash._output import (
    atomic_open,
    atomic_write_json,
    atomic_write_table,
    atomic_write_text,
    check_out_folder,
)

GSA_KEYS = ("metrics", "bootstrap", "confidence")
GSA_TOP_LEVEL = (TOP_LEVEL - {"sampler", "thresholds"}) | set(GSA_KEYS)
MIN_SAMPLES = 8
DEFAULT_BOOTSTRAP = 1000
BOOTSTRAP_BYTES = 32  # SALib's resampling: bytes per (base sample, resample)
DEFAULT_CONFIDENCE = 0.95
_EPS = 1e-15  # unit variates are clipped into (eps, 1 - eps): finite inverse CDFs

# ---- config ------------------------------------------------------------------------------------


class GSAConfig(MonteCarloConfig):
    """A validated GSA configuration (module doc): the Monte Carlo input schema, `samples` =
    SALib's base sample N, `metrics`, `bootstrap` and `confidence`. Every problem is one
    `ConfigError` naming the key."""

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
        self.metrics = _metrics(raw, self.build_model())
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
        """(The Monte Carlo bound does not apply: `_check_gsa_sizes` bounds N and bootstrap.)"""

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


def _metrics(raw: dict, model) -> list[str]:
    from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES
    from jaxcrash.studies.sensitivity.run import metric_names

    metrics = raw.get("metrics")
    if metrics is None:
        raise ConfigError(
            'metrics is missing: give a list of metric names, e.g. metrics = ["deceleration_ms2_M4"]'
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


# ---- design ------------------------------------------------------------------------------------


def saltelli_design(config: GSAConfig) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(unit variates (N (D + 2), D) of SALib's Saltelli design, {input name: values} of every
    input in the config's order: the varying ones through their inverse CDFs, the fixed ones
    constant)."""
    from SALib.sample import sobol as sobol_sample

    problem = _problem(config)
    u = sobol_sample.sample(
        problem, config.samples, calc_second_order=False, scramble=True, seed=config.seed
    )
    u = np.clip(u, _EPS, 1 - _EPS)
    values = {}
    for name, dist in config.inputs.items():
        if dist.is_fixed:
            values[name] = np.full(u.shape[0], dist.values["value"])
        else:
            values[name] = np.asarray(dist.ppf(u[:, config.varying.index(name)]), dtype=float)
    return u, values


def _problem(config: GSAConfig) -> dict:
    d = len(config.varying)
    return {"num_vars": d, "names": list(config.varying), "bounds": [[0.0, 1.0]] * d}


def base_rows(config: GSAConfig) -> np.ndarray:
    """Row indices of the design's base matrix A (the DGSM sample)."""
    return np.arange(config.samples) * (len(config.varying) + 2)


def poincare_constant(dist) -> tuple[float, str]:
    """(Poincare constant C, the variable the DGSM is taken in: "x" or "ln x") of an input's
    distribution, with Var(g(X)) <= C E[g'(X)^2] (module doc)."""
    v = dist.values
    if dist.kind == "uniform":
        return (v["high"] - v["low"]) ** 2 / math.pi**2, "x"
    if dist.kind == "normal":
        return v["std"] ** 2, "x"
    if dist.kind == "truncnormal":
        return min(v["std"] ** 2, (v["high"] - v["low"]) ** 2 / math.pi**2), "x"
    if dist.kind == "lognormal":
        return v["sigma"] ** 2, "ln x"
    raise ValueError(f"{dist.key}: a fixed input has no Poincare constant")


# ---- batched evaluation ------------------------------------------------------------------------

# (pass, structure, block, devices) -> (compiled executable, settings): the passes of the
# latest runs, most recently used last. Bounded: every entry holds a compiled program, and
# each new `settings` object is a new key.
_COMPILED: collections.OrderedDict = collections.OrderedDict()
COMPILED_SLOTS = 4


def _extract(name: str, p):
    """Peak metric `name` of a batch from its `Peaks` (traceable)."""
    for field in (
        "displacement_m",
        "displacement_time_s",
        "deceleration_ms2",
        "deceleration_time_s",
    ):
        if name.startswith(field + "_M"):
            return getattr(p, field)[..., int(name[-1]) - 1]
    for field in ("force_N", "force_time_s"):
        if name.startswith(field + "_"):
            return getattr(p, field)[name[len(field) + 1 :]]
    return getattr(p, name)


def _forward_function(config: GSAConfig, settings):
    """f(lane inputs {varying name: (B,)}, fixed {name: ()}) -> (metrics (K, B), status (B,)):
    one `peaks` solve of the batch engine (speed in km/h here, m/s there)."""
    import jax.numpy as jnp

    from jaxcrash._engine.api import peaks

    template = config.build_model()
    metrics = tuple(config.metrics)
    options = {"t_end": config.t_end, "preenergised": config.preenergised, "settings": settings}

    def forward(lanes, fixed):
        every = {**fixed, **lanes}
        params = {k: v for k, v in every.items() if k not in ("speed_kmh", "voltage")}
        model = template.with_params(params) if params else template
        p = peaks(model, every["speed_kmh"] * KMH, every["voltage"], **options)
        values = jnp.stack([_extract(m, p) for m in metrics])
        return values, p.status.astype(jnp.int32)

    return forward


def _gradient_function(config: GSAConfig, settings):
    """g(lanes, fixed) -> (metrics (K, B), status (B,), {varying name: d metric / d input
    (K, B)}): one forward solve and the reverse pass of the sum over the lanes of each metric
    (lanes are independent, so each lane gets its own gradient)."""
    import jax
    import jax.numpy as jnp

    forward = _forward_function(config, settings)
    k = len(config.metrics)

    def gradients(lanes, fixed):
        values, vjp, status = jax.vjp(lambda x: forward(x, fixed), lanes, has_aux=True)
        # one reverse pass with K cotangents at once (vmapped): cotangent k selects metric k
        # on every lane; cheaper to compile and to run than K reverse passes one by one
        eye = jnp.eye(k, dtype=values.dtype)[:, :, None] * jnp.ones_like(values)[None]
        (grads,) = jax.vmap(vjp)(eye)
        return values, status, grads

    return gradients


GRADIENT_ENSEMBLE = 64  # lanes of one reverse-mode ensemble solve


def block_lanes(config: GSAConfig, kind: str) -> int:
    """Lanes of one ensemble solve: at most `ENSEMBLE` (forward) or `GRADIENT_ENSEMBLE`
    (gradient) and at most N."""
    return min(ENSEMBLE if kind == "forward" else GRADIENT_ENSEMBLE, config.samples)


def _run_pass(
    kind: str, config: GSAConfig, settings, lanes: dict, stream=None, label=None, block=None
) -> dict:
    """Evaluate `kind` ("forward" or "gradient") on the lanes `{varying name: (T,)}` in
    ensembles of `block` lanes (default `block_lanes(config, kind)`; the last ensemble padded
    with copies of the last lane).
    The forward pass puts one ensemble on every local device at a time (`shard_map`, one
    compilation); the gradient pass runs on the first device (reverse mode through diffrax's
    checkpointed loop does not run inside `shard_map`, and one more device would cost one more
    compilation). Compilation (ahead of time) is timed apart from the runs. Returns the outputs
    as numpy (lane axis last) and the timing."""
    import jax
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    devices = jax.local_devices()
    if kind == "forward":
        fn = _forward_function(config, settings)
        out_specs = (PartitionSpec(None, "lanes"), PartitionSpec("lanes"))
    else:
        fn, devices = _gradient_function(config, settings), devices[:1]
    total = len(next(iter(lanes.values())))
    block = block_lanes(config, kind) if block is None else block
    group = block * len(devices)
    rounds = -(-total // group)
    index = np.minimum(np.arange(rounds * group), total - 1).reshape(rounds, group)
    fixed = {
        k: np.float64(d.values["value"])
        for k, d in config.inputs.items()
        if k not in config.varying
    }
    if len(devices) > 1:
        mesh = Mesh(np.asarray(devices), ("lanes",))
        fn = jax.shard_map(
            fn,
            mesh=mesh,
            in_specs=(PartitionSpec("lanes"), PartitionSpec()),
            out_specs=out_specs,
            check_vma=False,
        )
        placement = (
            NamedSharding(mesh, PartitionSpec("lanes")),
            NamedSharding(mesh, PartitionSpec()),
        )
    else:
        placement = (devices[0], devices[0])

    def put(r):
        chunk = {k: v[index[r]] for k, v in lanes.items()}
        return jax.device_put(chunk, placement[0]), jax.device_put(fixed, placement[1])

    key = (
        kind,
        config.model,
        tuple(config.varying),
        tuple(fixed),
        tuple(config.metrics),
        config.t_end,
        config.preenergised,
        id(settings),
        block,
        tuple(d.id for d in devices),
    )
    start = time.perf_counter()
    if key not in _COMPILED:
        _COMPILED[key] = (jax.jit(fn).lower(*put(0)).compile(), settings)  # settings kept alive
        while len(_COMPILED) > COMPILED_SLOTS:
            _COMPILED.popitem(last=False)
    _COMPILED.move_to_end(key)
    executable = _COMPILED[key][0]
    compiled_at = time.perf_counter()
    outputs = []
    for r in range(rounds):
        outputs.append(jax.device_get(executable(*put(r))))
        if stream is not None:
            done = min(total, (r + 1) * group)
            what = label or kind
            print(f"jaxcrash gsa: {what} pass {done:,}/{total:,} lanes", file=stream, flush=True)
    finished = time.perf_counter()
    merged = jax.tree.map(lambda *leaves: np.concatenate(leaves, axis=-1)[..., :total], *outputs)
    run_s = finished - compiled_at
    return {
        "outputs": merged,
        "timing": {
            "lanes": total,
            "ensemble_lanes": block,
            "ensembles": rounds * len(devices),
            "devices": len(devices),
            "compile_s": compiled_at - start,
            "run_s": run_s,
            "wall_s": finished - start,
            "device_s_per_lane": run_s * len(devices) / total,
        },
    }


# ---- indices -----------------------------------------------------------------------------------


def _rank(values: np.ndarray) -> np.ndarray:
    """1 for the largest value, 2 for the next, ... (ties: input order)."""
    order = np.argsort(-np.nan_to_num(values, nan=-np.inf), kind="stable")
    ranks = np.empty(len(values), dtype=int)
    ranks[order] = np.arange(1, len(values) + 1)
    return ranks


def sobol_indices(config: GSAConfig, y: np.ndarray, metric: str) -> dict:
    """SALib's S1, S1_conf, ST, ST_conf (arrays over the varying inputs) of one metric."""
    from SALib.analyze import sobol as sobol_analyze

    if not np.std(y) > 0:
        raise ValueError(
            f"metric {metric} does not vary over the design (std 0): its Sobol' indices are "
            "undefined; choose another metric or vary the inputs that drive it"
        )
    s = sobol_analyze.analyze(
        _problem(config),
        np.asarray(y, dtype=float),
        calc_second_order=False,
        num_resamples=config.bootstrap,
        conf_level=config.confidence,
        seed=config.seed + 1,  # SALib ignores a seed of 0
    )
    return {k: np.asarray(s[k], dtype=float) for k in ("S1", "S1_conf", "ST", "ST_conf")}


def dgsm_indices(config: GSAConfig, f: np.ndarray, grads: np.ndarray, x: np.ndarray) -> dict:
    """DGSM of one metric: `f` (n,) values, `grads` (D, n) d f / d input and `x` (D, n) the
    inputs at the n gradient lanes (finite ones only). Returns nu, the Poincare constants, the
    bound C nu / Var(f) and their bootstrap percentile intervals (module doc)."""
    consts, wrt = zip(*(poincare_constant(config.inputs[name]) for name in config.varying))
    consts = np.asarray(consts)
    g = np.where(np.asarray(wrt)[:, None] == "ln x", grads * x, grads)
    g2 = g**2
    nu = g2.mean(axis=1)
    var = np.var(f, ddof=1)
    rng = np.random.default_rng(config.seed + 2)
    n = f.size
    nu_b = np.empty((config.bootstrap, len(consts)))
    var_b = np.empty(config.bootstrap)
    for b in range(config.bootstrap):
        r = rng.integers(0, n, n)
        nu_b[b] = g2[:, r].mean(axis=1)
        var_b[b] = np.var(f[r], ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound_b = consts * nu_b / var_b[:, None]
    tail = 100 * (1 - config.confidence) / 2
    lo, hi = tail, 100 - tail
    return {
        "wrt": list(wrt),
        "constant": consts,
        "nu": nu,
        "nu_low": np.percentile(nu_b, lo, axis=0),
        "nu_high": np.percentile(nu_b, hi, axis=0),
        "bound": consts * nu / var,
        "bound_low": np.nanpercentile(bound_b, lo, axis=0),
        "bound_high": np.nanpercentile(bound_b, hi, axis=0),
        "variance": var,
    }


FD_STEP = 1e-2  # the finite-difference check's step, in units of each input's spread
FD_TOLERANCE = 0.05  # a lane whose directional derivatives disagree by more is counted


def spread(dist) -> float:
    """An input's typical spread in its own unit: the standard deviation (uniform, normal,
    truncnormal); the median times sigma for a lognormal."""
    v = dist.values
    if dist.kind == "uniform":
        return (v["high"] - v["low"]) / math.sqrt(12.0)
    if dist.kind in ("normal", "truncnormal"):
        return v["std"]
    return v["median"] * v["sigma"]


def gradient_check(config: GSAConfig, settings, x, gy, g, ok, stream=None) -> dict:
    """Every gradient lane's AD gradient against a central difference of the design's forward
    pass along a random direction: each input moved by +-`FD_STEP` of its spread (random
    signs), the metric's change against the gradient's projection on that step. Returns
    {"metrics": {metric: {max and median relative error, lanes over `FD_TOLERANCE`}},
    "timing", "definition"}; the relative error is |AD - FD| / (|FD| + 1e-3 FD_STEP std(f))."""
    rng = np.random.default_rng(config.seed + 3)
    scale = np.array([spread(config.inputs[n]) for n in config.varying])[:, None]
    step = FD_STEP * scale * rng.choice([-1.0, 1.0], size=x.shape)  # (D, N)
    both = np.concatenate([x + step, x - step], axis=1)
    fd_pass = _run_pass(  # in the gradient pass's ensemble size: its cost is comparable
        "forward",
        config,
        settings,
        dict(zip(config.varying, both)),
        stream,
        label="check",
        block=block_lanes(config, "gradient"),
    )
    values, status = fd_pass["outputs"]
    n = x.shape[1]
    fd = 0.5 * (values[:, :n] - values[:, n:])  # (K, N): f(x + step) - f(x - step), halved
    ad = np.einsum("kdn,dn->kn", g, step)
    usable = ok & (status[:n] == 0) & (status[n:] == 0)
    result = {}
    for k, metric in enumerate(config.metrics):
        floor = 1e-3 * FD_STEP * np.std(gy[k, ok])
        err = np.abs(ad[k] - fd[k]) / (np.abs(fd[k]) + floor)
        err = err[usable]
        result[metric] = {
            "lanes": int(usable.sum()),
            "max_rel_error": float(np.max(err)) if err.size else None,
            "median_rel_error": float(np.median(err)) if err.size else None,
            "lanes_over_tolerance": int(np.sum(~(err <= FD_TOLERANCE))),
            "tolerance": FD_TOLERANCE,
        }
    return {
        "metrics": result,
        "timing": fd_pass["timing"],
        "definition": (
            f"central difference of the forward pass along a random step of +-{FD_STEP:g} "
            "of every input's spread against the AD gradient's projection on the step; "
            "relative error |AD - FD| / (|FD| + 1e-3 step std(f))"
        ),
    }


# ---- the study ---------------------------------------------------------------------------------


def run_gsa(config: GSAConfig, out, settings=None, stream=None) -> dict:
    """Run the global sensitivity analysis of `config` into the folder `out` (module doc) and
    return the summary written to `gsa.json`. `settings`: the engine's `SolverSettings`
    (default: the package defaults); `stream`: where progress lines go (None: nowhere).

    Raises `ConfigError` where a sampled value is not allowed (before any solve),
    `SimulationError` where a design run fails, `ValueError` where a metric does not vary."""
    import jax

    from jaxcrash._engine.api import SimulationError
    from jaxcrash._model.outputs import STATUS_MESSAGES
    from jaxcrash._engine.solve import DEFAULT_SETTINGS

    settings = DEFAULT_SETTINGS if settings is None else settings
    out = check_out_folder(out)
    start = time.perf_counter()
    _, values = saltelli_design(config)
    check_samples(config, values)
    varying = config.varying
    lanes = {k: values[k] for k in varying}

    fwd = _run_pass("forward", config, settings, lanes, stream)
    y, status = fwd["outputs"]
    failed = status != 0
    if failed.any():
        first = int(status[failed][0])
        raise SimulationError(
            f"{int(failed.sum())} of {status.size} Sobol' design runs failed (first: "
            f"{STATUS_MESSAGES.get(first, f'status {first}')}); the Saltelli estimators need "
            "every run: narrow the input distributions"
        )

    rows = base_rows(config)
    grad = _run_pass("gradient", config, settings, {k: v[rows] for k, v in lanes.items()}, stream)
    gy, gstatus, gdict = grad["outputs"]
    g = np.stack([gdict[name] for name in varying], axis=1)  # (K, D, N)
    x = np.stack([values[name][rows] for name in varying])  # (D, N)
    ok = (gstatus == 0) & np.all(np.isfinite(g), axis=(0, 1)) & np.all(np.isfinite(gy), axis=0)
    if ok.sum() < 2:
        raise SimulationError(
            f"{int((~ok).sum())} of {ok.size} gradient lanes failed: too few left for the DGSM"
        )
    check = gradient_check(config, settings, x, gy, g, ok, stream)

    out.mkdir(parents=True, exist_ok=True)
    table, per_metric = [], {}
    for k, metric in enumerate(config.metrics):
        s = sobol_indices(config, y[k], metric)
        d = dgsm_indices(config, gy[k, ok], g[k][:, ok], x[:, ok])
        rank_s, rank_d = _rank(s["ST"]), _rank(d["bound"])
        rows_k = []
        for i, name in enumerate(varying):
            rows_k.append(
                {
                    "metric": metric,
                    "input": name,
                    "distribution": config.inputs[name].describe(),
                    "S1": s["S1"][i],
                    "S1_conf": s["S1_conf"][i],
                    "ST": s["ST"][i],
                    "ST_conf": s["ST_conf"][i],
                    "dgsm_wrt": d["wrt"][i],
                    "poincare_constant": d["constant"][i],
                    "dgsm_nu": d["nu"][i],
                    "dgsm_nu_low": d["nu_low"][i],
                    "dgsm_nu_high": d["nu_high"][i],
                    "dgsm_bound": d["bound"][i],
                    "dgsm_bound_low": d["bound_low"][i],
                    "dgsm_bound_high": d["bound_high"][i],
                    "rank_sobol": int(rank_s[i]),
                    "rank_dgsm": int(rank_d[i]),
                }
            )
        table.extend(rows_k)
        per_metric[metric] = {
            "mean": float(np.mean(y[k])),
            "std": float(np.std(y[k], ddof=1)),
            "variance_dgsm_lanes": float(d["variance"]),
            "top_sobol": varying[int(np.argmin(rank_s))],
            "top_dgsm": varying[int(np.argmin(rank_d))],
            "rankings_agree": bool(np.array_equal(rank_s, rank_d)),
            "gradient_check": check["metrics"][metric],
            "indices": {
                r["input"]: {
                    c: (float(v) if isinstance(v, (float, np.floating)) else v)
                    for c, v in r.items()
                    if c not in ("metric", "input")
                }
                for r in rows_k
            },
        }

    # the gradient pass recomputes the metrics at the base rows: a check of both passes
    base = y[:, rows][:, ok]
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.abs(gy[:, ok] - base) / np.maximum(np.abs(base), np.finfo(float).tiny)
    ratio = grad["timing"]["device_s_per_lane"] / fwd["timing"]["device_s_per_lane"]
    same = grad["timing"]["device_s_per_lane"] / check["timing"]["device_s_per_lane"]
    summary = {
        "command": "gsa",
        "source": str(getattr(config, "source", "")) or None,
        "config": config.raw,
        "model": config.model,
        "samples_N": config.samples,
        "varying_inputs": list(varying),
        "inputs": {k: dist.describe() for k, dist in config.inputs.items()},
        "metrics": list(config.metrics),
        "evaluations": {
            "sobol_design_runs": int(status.size),
            "design_formula": f"N (D + 2) = {config.samples} x {len(varying) + 2}",
            "gradient_lanes": int(rows.size),
            "gradients_per_lane": len(config.metrics) * len(varying),
        },
        "failed": {
            "sobol_design_runs": 0,
            "gradient_lanes": int((~ok).sum()),
        },
        "dgsm_sample": "the base matrix A of the Saltelli design (rows 0, D+2, 2(D+2), ...)",
        "bootstrap": config.bootstrap,
        "confidence": config.confidence,
        "seed": config.seed,
        "timing": {
            "sobol_forward": fwd["timing"],
            "gradient": grad["timing"],
            "gradient_check": check["timing"],
            "gradient_to_forward_cost_ratio": ratio,
            "gradient_to_forward_cost_ratio_same_ensemble": same,
            "cost_ratio_definition": (
                "device time per lane of the gradient pass (the metrics and all their "
                "gradients) over device time per lane of the design's forward pass (as run, "
                "in ensembles of up to 512 lanes) and over that of the check's forward pass "
                "(same_ensemble: in the gradient pass's ensemble size); compilation excluded"
            ),
        },
        "checks": {
            "gradient_pass_vs_design_max_rel_diff": float(np.max(rel)),
            "gradient_vs_finite_differences": check["metrics"],
            "gradient_check_definition": check["definition"],
        },
        "results": per_metric,
        "devices": [str(dv) for dv in jax.local_devices()],
        "wall_time_s": None,  # set below
        "versions": _versions(),
    }
    _write_design(out, values, y, status, config)
    _write_gradients(out, values, rows, gy, g, gstatus, config)
    _write_csv(out / "indices.csv", table)
    atomic_write_text(out / "indices.md", _markdown(config, table, per_metric))
    from jaxcrash.studies.gsa.report import plot_indices

    plots = [plot_indices(config, metric, table, out) for metric in config.metrics]
    summary["plots"] = [p.name for p in plots]
    summary["wall_time_s"] = time.perf_counter() - start
    # last, atomically: a gsa.json means every other output is complete
    atomic_write_json(out / "gsa.json", summary)
    return summary


def _versions() -> dict:
    from importlib.metadata import version

    import diffrax
    import jax

    from jaxcrash import __version__

    return {
        "jaxcrash": __version__,
        "jax": jax.__version__,
        "diffrax": diffrax.__version__,
        "SALib": version("SALib"),
        "numpy": np.__version__,
    }


def _write_design(out: Path, values, y, status, config) -> None:
    import pyarrow as pa

    d = len(config.varying)
    block = np.arange(status.size) % (d + 2)
    names = np.array(["A", *[f"AB:{v}" for v in config.varying], "B"])
    columns = {"run": np.arange(status.size), "block": names[block]}
    columns.update(values)
    columns.update({m: y[k] for k, m in enumerate(config.metrics)})
    columns["status"] = status.astype(np.int32)
    atomic_write_table(out / "design.parquet", pa.table(columns))


def _write_gradients(out: Path, values, rows, gy, g, gstatus, config) -> None:
    import pyarrow as pa

    columns = {"run": rows}
    columns.update({k: v[rows] for k, v in values.items()})
    for k, m in enumerate(config.metrics):
        columns[m] = gy[k]
        for i, name in enumerate(config.varying):
            columns[f"d[{m}]/d[{name}]"] = g[k, i]
    columns["status"] = gstatus.astype(np.int32)
    atomic_write_table(out / "gradients.parquet", pa.table(columns))


def _write_csv(path: Path, table: list[dict]) -> None:
    with atomic_open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(table[0]))
        writer.writeheader()
        for row in table:
            writer.writerow(
                {
                    k: (f"{v:.8g}" if isinstance(v, (float, np.floating)) else v)
                    for k, v in row.items()
                }
            )


def _markdown(config: GSAConfig, table: list[dict], per_metric: dict) -> str:
    pct = round(100 * config.confidence)
    lines = [
        (
            f"# Global sensitivity: {config.model} model, N = {config.samples}, "
            f"{config.runs:,} design runs, {config.samples:,} gradient lanes"
        ),
        "",
        (
            f"Sobol' indices from SALib (Saltelli design, {pct} % bootstrap half-widths); "
            "DGSM bound C nu / Var(f) on the total index (Poincare inequality) with "
            f"{pct} % bootstrap percentile intervals. Rank 1 = most influential."
        ),
    ]
    for metric, info in per_metric.items():
        rows = sorted((r for r in table if r["metric"] == metric), key=lambda r: -r["ST"])
        lines += [
            "",
            f"## {metric} (mean {info['mean']:.5g}, std {info['std']:.4g})",
            "",
            "| rank | input | distribution | S1 | ST | DGSM bound on ST | DGSM rank |",
            "|---:|---|---|---:|---:|---:|---:|",
        ]
        for r in rows:
            wrt = " (ln x)" if r["dgsm_wrt"] == "ln x" else ""
            lines.append(
                f"| {r['rank_sobol']} | {r['input']} | {r['distribution']} | "
                f"{r['S1']:.4f} ± {r['S1_conf']:.4f} | {r['ST']:.4f} ± {r['ST_conf']:.4f} | "
                f"{r['dgsm_bound']:.4g} [{r['dgsm_bound_low']:.4g}, {r['dgsm_bound_high']:.4g}]"
                f"{wrt} | {r['rank_dgsm']} |"
            )
        agree = "agree" if info["rankings_agree"] else "differ"
        c = info["gradient_check"]
        lines += [
            "",
            (
                f"Top input: {info['top_sobol']} by ST, {info['top_dgsm']} by the DGSM "
                f"bound; the two rankings {agree}. AD gradients against central differences "
                f"along random directions ({c['lanes']} lanes): median relative error "
                f"{c['median_rel_error']:.2g}, largest {c['max_rel_error']:.2g}, "
                f"{c['lanes_over_tolerance']} lanes over {c['tolerance']:.0%}."
            ),
        ]
    return "\n".join(lines) + "\n"


def summary_line(summary: dict, out) -> str:
    """The one line the CLI prints."""
    tops = "; ".join(
        f"{m}: {r['top_sobol']} (ST) / {r['top_dgsm']} (DGSM)"
        for m, r in summary["results"].items()
    )
    ev = summary["evaluations"]
    off = sum(r["gradient_check"]["lanes_over_tolerance"] for r in summary["results"].values())
    warn = f"; {off} lane gradient(s) disagree with finite differences" if off else ""
    return (
        f"jaxcrash gsa: {ev['sobol_design_runs']:,} design runs and {ev['gradient_lanes']:,} "
        f"gradient lanes in {summary['wall_time_s']:.1f} s (gradient/forward cost per lane "
        f"{summary['timing']['gradient_to_forward_cost_ratio']:.1f} as run, "
        f"{summary['timing']['gradient_to_forward_cost_ratio_same_ensemble']:.1f} in equal "
        f"ensembles); top inputs {tops}"
        f"{warn}; results in {out} (indices.csv, indices.md, gsa.json, plots)"
    )
