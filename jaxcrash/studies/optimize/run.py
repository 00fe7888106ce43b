"""`jaxcrash optimize`: design optimisation of the four-stage absorber and its MR voltage,
with optax.

The design (`jaxcrash.studies.optimize.config`) is any of `absorber.k2`, `absorber.k3`,
`absorber.c3`, or other `group.name` parameters, in log space between bounds, and the MR
voltage (`[voltage] mode`: `fixed`; `per_speed`, one voltage per crash severity; `schedule`, a
voltage-time schedule; `feedback`, a state-feedback law, both bounded to the MR range by
construction, `jaxcrash.SemiActiveModel`). It minimises the weighted mean over crash speeds of
the occupant's peak deceleration (`deceleration_ms2_M4`) or 3 ms clip
(`occupant_clip3ms_ms2`), subject to upper limits at every speed on the crush
(`max_crush_m`), the MR absorber's stroke (`mr_stroke_m`, max of x2 - x1) and the
piston-cylinder's stroke (`piston_stroke_m`, max of x4 - x3).

Method: every evaluation is one batched history solve of all the speeds (`simulate`, output
grid `n_points` over [0, t_end]); the objective is normalised by the paper's design (the
defaults at a constant `voltage.value`, 2.5 V by default), so 1 means "as good as the paper".
The peak is a smooth maximum (`jaxcrash.smooth_max`, `temperature`; 0 takes the largest
sample) and the limits are met by an augmented Lagrangian: inner minimisations of
J + sum((max(0, lambda + rho g)^2 - lambda^2) / (2 rho)) with g = metric / limit - 1, then
lambda <- max(0, lambda + rho g), until the limits hold. Gradients are reverse-mode AD through
the solve. The outputs are written by `jaxcrash.studies.optimize.report` from the results.

Schema: docs/optimize.md
"""

from __future__ import annotations

import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._engine.api import simulate
from jaxcrash._model.crash_metrics import clip_deceleration, refined_max, window_samples
from jaxcrash._model.surrogates import smooth_max
from jaxcrash._output import check_out_folder
from jaxcrash._units import KMH
from jaxcrash.studies.fitting import minimise
from jaxcrash.studies.optimize.config import OptimizeConfig
from jaxcrash.studies.optimize.report import write


def histories(config: OptimizeConfig, model, voltages):
    """The design's crash histories at every speed of the config (one batched solve)."""
    speeds = jnp.asarray(config.speeds_kmh * KMH)
    return simulate(
        model,
        speeds,
        voltages,
        t_end=config.t_end,
        n_points=config.n_points,
        raise_on_failure=False,
    )


def evaluate(config: OptimizeConfig, model, voltages) -> dict[str, jax.Array]:
    """Per-speed objective metric (smooth or hard) and constraint metrics, each (N,)."""
    tr = histories(config, model, voltages)
    t = tr.t
    decel = -tr.a[..., 3]
    if config.objective == "occupant_clip3ms_ms2":
        k = window_samples(config.t_end, config.n_points, 0.003)
        objective = clip_deceleration(t, decel, k=k)
    elif config.temperature > 0:
        objective = smooth_max(decel, config.temperature)
    else:
        objective = jnp.max(decel, axis=-1)
    x, v = tr.x, tr.v
    metrics = {
        "objective": objective,
        "hard_peak": jnp.max(decel, axis=-1),
        "max_crush_m": refined_max(t, x[..., 2], v[..., 2]),
        "mr_stroke_m": refined_max(t, x[..., 1] - x[..., 0], v[..., 1] - v[..., 0]),
        "piston_stroke_m": refined_max(t, x[..., 3] - x[..., 2], v[..., 3] - v[..., 2]),
    }
    return metrics


class _Lagrangian(eqx.Module):
    """The augmented Lagrangian of one outer iteration, as a function of the design vector.
    The multipliers are array fields: one compiled step serves every outer iteration."""

    config: OptimizeConfig = eqx.field(static=True)
    reference: float = eqx.field(static=True)
    multipliers: jax.Array  # (constraints, speeds)
    penalty: float = eqx.field(static=True)

    def parts(self, z):
        model, voltages = self.config.build(z)
        m = evaluate(self.config, model, voltages)
        objective = jnp.sum(jnp.asarray(self.config.weights) * m["objective"]) / self.reference
        g = (
            jnp.stack([m[c] / lim - 1.0 for c, lim in self.config.constraints.items()])
            if self.config.constraints
            else jnp.zeros((0, len(self.config.speeds_kmh)))
        )
        return objective, g, m

    def __call__(self, z):
        objective, g, _ = self.parts(z)
        lam, rho = self.multipliers, self.penalty
        return objective + jnp.sum(jnp.maximum(0.0, lam + rho * g) ** 2 - lam**2) / (2.0 * rho)


@eqx.filter_jit
def _parts(lagrangian, z):
    return lagrangian.parts(z)


@eqx.filter_jit
def _loss(lagrangian, z):
    return lagrangian(z)


@eqx.filter_jit
def _loss_and_grad(lagrangian, z):
    return jax.value_and_grad(lagrangian)(z)


def _timed(fn, *args, repeat=3):
    jax.block_until_ready(fn(*args))  # compile
    start = time.perf_counter()
    for _ in range(repeat):
        jax.block_until_ready(fn(*args))
    return (time.perf_counter() - start) / repeat


def optimize(config: OptimizeConfig, out=None, progress=None) -> dict:
    """Run the optimisation; write the results into `out` (if given: created only once the
    optimisation is done); return the summary. `OutputError` before any work where `out` is
    not a usable folder."""
    if out is not None:
        check_out_folder(out)
    start = time.perf_counter()
    paper_model, paper_voltages = (
        config.base_model,
        jnp.full((len(config.speeds_kmh),), config.voltage),
    )
    paper = {k: np.asarray(v) for k, v in evaluate(config, paper_model, paper_voltages).items()}
    reference = float(np.sum(config.weights * paper["objective"]))
    n_c, n_s = len(config.constraints), len(config.speeds_kmh)
    lagrangian = _Lagrangian(config, reference, jnp.zeros((n_c, n_s)), config.penalty)
    z = jnp.asarray(config.initial_z())
    history, outer_log = [], []
    for outer in range(config.outer):
        result = minimise(
            lagrangian, z, method=config.method, max_steps=config.max_steps,
            learning_rate=config.learning_rate, gtol=1e-7, ftol=1e-10,
        )  # fmt: skip
        z = result.z
        history += result.loss_history
        objective, g, _ = _parts(lagrangian, z)
        g = np.asarray(g)
        worst = float(g.max()) if g.size else 0.0
        outer_log.append(
            {
                "outer": outer,
                "objective": float(objective),
                "worst_violation": worst,
                "steps": result.steps,
            }
        )
        if progress:
            progress(
                f"outer {outer}: objective {float(objective):.5f} (paper = 1), "
                f"worst constraint {worst:+.2e}"
            )
        multipliers = jnp.maximum(0.0, lagrangian.multipliers + config.penalty * jnp.asarray(g))
        if worst <= 1e-3 and (outer > 0 or not bool(jnp.any(multipliers > 0))):
            break  # feasible, and no active limit asks for another round
        lagrangian = eqx.tree_at(lambda lag: lag.multipliers, lagrangian, multipliers)
    model, voltages = config.build(z)
    best = {k: np.asarray(v) for k, v in evaluate(config, model, voltages).items()}
    hard_paper = float(np.sum(config.weights * paper["hard_peak"]))
    hard_best = float(np.sum(config.weights * best["hard_peak"]))
    forward = _timed(_loss, lagrangian, z)
    gradient = _timed(_loss_and_grad, lagrangian, z)
    feasible = all(
        bool(np.all(best[c] <= lim * (1 + 1e-3))) for c, lim in config.constraints.items()
    )
    summary = {
        "objective": config.objective,
        "temperature": config.temperature,
        "voltage_mode": config.voltage_mode,
        "speeds_kmh": config.speeds_kmh.tolist(),
        "weights": config.weights.tolist(),
        "initial": {name: value for name, _, value in config.variables()},
        "optimised": config.physical(np.asarray(z)),
        "z": np.asarray(z).tolist(),  # the unconstrained design vector (`config.build(z)`)
        "objective_ratio": float(np.sum(config.weights * best["objective"])) / reference,
        "objective_paper": reference,
        "objective_optimised": float(np.sum(config.weights * best["objective"])),
        "hard_peak_mean_paper_ms2": hard_paper,
        "hard_peak_mean_optimised_ms2": hard_best,
        "improvement_pct": 100.0
        * (1.0 - float(np.sum(config.weights * best["objective"])) / reference),
        "surrogate_bias_pct": 100.0
        * float(np.max(np.abs(best["objective"] - best["hard_peak"]) / best["hard_peak"]))
        if config.objective == "deceleration_ms2_M4"
        else 0.0,
        "constraints": config.constraints,
        "feasible": feasible,
        "per_speed": {
            "paper": {k: v.tolist() for k, v in paper.items()},
            "optimised": {k: v.tolist() for k, v in best.items()},
        },
        "outer_iterations": outer_log,
        "loss_history": history,
        "forward_s": forward,
        "gradient_s": gradient,
        "gradient_to_forward": gradient / forward,
        "wall_time_s": time.perf_counter() - start,
    }
    if out is not None:
        voltage = None
        if config.voltage_mode in ("schedule", "feedback"):
            voltage = applied_voltages(config, z)
        write(summary, Path(out), config, voltage)
    return summary


def applied_voltages(config: OptimizeConfig, z) -> tuple[np.ndarray, np.ndarray]:
    """(times (N, T) [s], applied voltage (N, T) [V]) of the design vector z at every speed of
    the config: the control law's output along the design's crash histories."""
    model, voltages = config.build(jnp.asarray(z))
    tr = histories(config, model, voltages)
    states = jnp.concatenate([tr.x, tr.v], axis=-1)
    applied = jax.vmap(
        jax.vmap(model.applied_voltage, in_axes=(0, 0, None)), in_axes=(0, 0, 0)
    )(tr.t, states, voltages)
    return np.asarray(tr.t), np.asarray(applied)
