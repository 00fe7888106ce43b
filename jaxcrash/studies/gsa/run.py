"""A global sensitivity analysis run: the Saltelli design, its forward pass, the gradient
pass on the design's base matrix and its finite-difference check, then the indices
(`jaxcrash.studies.gsa.indices`) and the outputs (`jaxcrash.studies.gsa.report`, and last
`gsa.json`).

**Design.** `SALib.sample.sobol.sample` draws the design on the unit hypercube (scrambled
Sobol' sequence, seeded with `seed`): N (D + 2) runs for D varying inputs (first-order and
total indices, no second order). Each column goes through its input's inverse CDF, so any
distribution of the schema works. A failed run stops the analysis with one line (the
estimators need the whole design).

**Gradients.** On the design's base matrix A (the first row of each of its N blocks of D + 2
rows), the exact reverse-mode gradient of every metric with respect to every varying input is
taken in batches: with per-lane inputs of shape (n,), the gradient of the sum of the lanes'
metrics gives each lane's own gradient (the lanes are independent: step sizes carry no
gradient). A lane whose gradient is not finite is left out of the DGSM and counted. Every
lane's gradient is also checked against a central difference of the forward pass along a
random direction (`gradient_check`); the lanes that disagree by more than `FD_TOLERANCE` are
counted in `gsa.json`, `indices.md` and the CLI's line.

**Execution and cost.** Every pass is one jitted, ahead-of-time compiled function of a block
of lanes, run block after block; each block is one ensemble solve of the batch engine
(`peaks`) of `block_lanes(config, kind)` lanes: min(`ENSEMBLE`, N) in the design's forward
pass, min(`GRADIENT_ENSEMBLE`, N) in the gradient pass and its check (reverse mode costs less
per lane in small ensembles and compiles faster; costs per ensemble size:
benchmarks/RESULTS.md). The forward passes put one block on every local device at a time
(`shard_map`, one compilation); the gradient pass runs on the first device (reverse mode
through diffrax's checkpointed loop fails inside `shard_map`, and each further device would
need its own compilation). `gradient_to_forward_cost_ratio` is the device time per lane of
the gradient pass (the metrics and all their gradients: one forward solve and one reverse
pass vmapped over the K metrics) over that of the design's forward pass, as run;
`..._same_ensemble` divides by the check's forward pass instead (same ensemble size);
compilation excluded from both. The ensembles hold consecutive lanes, so results depend on
the device count at the level of the solver tolerances.
"""

from __future__ import annotations

import collections
import math
import time

import numpy as np

from jaxcrash._engine.lanes import small_ensemble_options
from jaxcrash._output import atomic_write_json, check_out_folder, versions
from jaxcrash._units import KMH
from jaxcrash.studies.gsa.config import GSAConfig
from jaxcrash.studies.gsa.indices import tabulate
from jaxcrash.studies.gsa.report import (
    plot_indices,
    write_design,
    write_gradients,
    write_indices,
)
from jaxcrash.studies.metrics import peak_value
from jaxcrash.studies.montecarlo.config import ENSEMBLE
from jaxcrash.studies.montecarlo.run import check_samples

EPS = 1e-15  # unit variates are clipped into (eps, 1 - eps): finite inverse CDFs

# ---- design ------------------------------------------------------------------------------------


def saltelli_design(config: GSAConfig) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(unit variates (N (D + 2), D) of SALib's Saltelli design, {input name: values} of every
    input in the config's order: the varying ones through their inverse CDFs, the fixed ones
    constant)."""
    from SALib.sample import sobol as sobol_sample

    u = sobol_sample.sample(
        config.problem, config.samples, calc_second_order=False, scramble=True, seed=config.seed
    )
    u = np.clip(u, EPS, 1 - EPS)
    values = {}
    for name, dist in config.inputs.items():
        if dist.is_fixed:
            values[name] = np.full(u.shape[0], dist.values["value"])
        else:
            values[name] = np.asarray(dist.ppf(u[:, config.varying.index(name)]), dtype=float)
    return u, values


def base_rows(config: GSAConfig) -> np.ndarray:
    """Row indices of the design's base matrix A (the DGSM sample)."""
    return np.arange(config.samples) * (len(config.varying) + 2)


# ---- batched evaluation ------------------------------------------------------------------------

# (pass, structure, block, devices) -> (compiled executable, settings): the passes of the
# latest runs, most recently used last. Bounded: every entry holds a compiled program, and
# each new `settings` object is a new key.
_COMPILED: collections.OrderedDict = collections.OrderedDict()
COMPILED_SLOTS = 4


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
        values = jnp.stack([peak_value(m, p) for m in metrics])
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
        # One round of a few lanes (a small study's gradient pass): the compile is most of it.
        options = small_ensemble_options(block, devices) if rounds == 1 else None
        lowered = jax.jit(fn).lower(*put(0))
        _COMPILED[key] = (lowered.compile(options), settings)  # settings kept alive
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
    from jaxcrash._engine.solve import DEFAULT_SETTINGS
    from jaxcrash._model.outputs import STATUS_MESSAGES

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
    table, per_metric = tabulate(config, y, gy, g, x, ok, check)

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
        "versions": versions("SALib"),
    }
    write_design(out, values, y, status, config)
    write_gradients(out, values, rows, gy, g, gstatus, config)
    write_indices(out, config, table, per_metric)
    plots = [plot_indices(config, metric, table, out) for metric in config.metrics]
    summary["plots"] = [p.name for p in plots]
    summary["wall_time_s"] = time.perf_counter() - start
    # last, atomically: a gsa.json means every other output is complete
    atomic_write_json(out / "gsa.json", summary)
    return summary
