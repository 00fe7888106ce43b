"""Design optimisation of the four-stage absorber and its MR voltage, with optax.

`jaxcrash optimize --config FILE.toml --out DIR` chooses absorber parameters (any of
`absorber.k2`, `absorber.k3`, `absorber.c3`, or other `group.name` parameters, in log space
between bounds) and the MR voltage (`[voltage] mode`: `fixed`; `per_speed`, one voltage per
crash severity; `schedule`, a voltage-time schedule; `feedback`, a state-feedback law, both
bounded to the MR range by construction, `jaxcrash._model.control`) to minimise the weighted mean over
crash speeds of the occupant's peak deceleration (`deceleration_ms2_M4`) or 3 ms clip
(`occupant_clip3ms_ms2`), subject to upper limits at every speed on the crush
(`max_crush_m`), the MR absorber's stroke (`mr_stroke_m`, max of x2 - x1) and the
piston-cylinder's stroke (`piston_stroke_m`, max of x4 - x3).

Method: every evaluation is one batched history solve of all the speeds (`simulate`, output
grid `n_points` over [0, t_end]); the objective is normalised by the paper's design (the
defaults at a constant `voltage.value`, 2.5 V by default), so 1 means "as good as the paper".
The peak is a smooth maximum (`jaxcrash._model.surrogates`, `temperature`; 0 takes the largest
sample) and the limits are met by an augmented Lagrangian: inner minimisations of
J + sum((max(0, lambda + rho g)^2 - lambda^2) / (2 rho)) with g = metric / limit - 1, then
lambda <- max(0, lambda + rho g), until the limits hold. Gradients are reverse-mode AD through
the solve.

Config schema (README, "Design optimisation"): `objective`, `temperature` (>= 0), `n_points`
(11-10,000), `t_end` (0.05 s <= t_end < 6 ms x (n_points - 1): 3.6 s on 601 points);
`[speeds] speed_kmh = [...]`, `weights = [...]` (optional); `[design."group.name"] low,
high, initial (optional), log (optional, default true)`; `[voltage] mode, value (V: the
fixed voltage, or the highest allowed), knots_s (schedule)`; `[constraints] metric = limit`;
`[params] "group.name" = value` (fixed changes); `[optimizer] method ("lbfgs" | "adam"),
max_steps (per outer iteration, a whole number 1-10,000), learning_rate (adam), outer
(iterations, 1-100), penalty (rho)`. Speeds up to 200 km/h; knots within 0-t_end.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._engine.api import simulate
from jaxcrash._bounds import MAX_POINTS, MAX_POINTS_WHY, check_count
from jaxcrash._model.control import FeedbackLaw, SemiActiveModel, VoltageSchedule
from jaxcrash._model.crash_metrics import check_metrics_t_end, clip_deceleration, refined_max, window_samples
from jaxcrash.studies.fitting import Bounded, minimise
from jaxcrash._engine.inputs import MAX_SPEED_KMH
from jaxcrash.studies.montecarlo.config import ConfigError, load_toml
from jaxcrash._model.models import ProposedModel
from jaxcrash._output import atomic_savefig, atomic_write_json, atomic_write_text, check_out_folder
from jaxcrash._model.surrogates import smooth_max

KMH = 1.0 / 3.6
OBJECTIVES = ("deceleration_ms2_M4", "occupant_clip3ms_ms2")
CONSTRAINTS = {"max_crush_m": "m", "mr_stroke_m": "m", "piston_stroke_m": "m"}
VOLTAGE_MODES = ("fixed", "per_speed", "schedule", "feedback")
TOP_LEVEL = {
    "objective", "temperature", "t_end", "n_points", "speeds", "design", "voltage",
    "constraints", "params", "optimizer",
}  # fmt: skip
MAX_ITERATIONS = 10_000  # optimizer.max_steps: inner steps per outer iteration
MAX_OUTER = 100  # optimizer.outer: augmented-Lagrangian iterations
FEEDBACK_BOUND = 12.0  # |bias|, |gains| <= 12: the sigmoid then spans 6e-6 .. 1 - 6e-6


def _number(key, value, minimum=None, strict=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{key} {value!r} is invalid: must be a finite number")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        raise ConfigError(
            f"{key} {value!r} is invalid: must be {'>' if strict else '>='} {minimum}"
        )
    return float(value)


def _whole(key, value, limit):
    """A whole-number key (an int, not 1.5 nor 2.0) within 1..limit, else one `ConfigError`."""
    return check_count(key, value, limit, "an iteration count", 1, ConfigError)


def _table(raw, key):
    value = raw.get(key, {})
    if not isinstance(value, dict):
        raise ConfigError(f"{key} must be a table")
    return value


class OptimizeConfig:
    """A validated design-optimisation configuration (schema in the module doc)."""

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
        self.temperature = _number("temperature", raw.get("temperature", 0.002), 0.0)
        self.n_points = check_count(
            "n_points", raw.get("n_points", 601), MAX_POINTS, MAX_POINTS_WHY, 11, ConfigError
        )
        try:
            self.t_end = check_metrics_t_end(raw.get("t_end", 0.3), self.n_points)
        except ValueError as error:
            raise ConfigError(str(error)) from None
        speeds = _table(raw, "speeds")
        kmh = speeds.get("speed_kmh")
        if not isinstance(kmh, list) or not kmh:
            raise ConfigError("speeds.speed_kmh is missing: give a list of speeds [km/h] > 0")
        self.speeds_kmh = np.array([_number("speeds.speed_kmh", v, 0.0, True) for v in kmh])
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
        self.weights = np.array([_number("speeds.weights", w, 0.0) for w in weights])
        if self.weights.sum() <= 0:
            raise ConfigError("speeds.weights are all 0: give at least one positive weight")
        self.weights = self.weights / self.weights.sum()

        model = ProposedModel()
        valid = model.param_names()
        fixed = _table(raw, "params")
        for name, value in fixed.items():
            if name not in valid:
                raise ConfigError(
                    f'params."{name}" is not a parameter: valid are {", ".join(valid)}'
                )
            _number(f'params."{name}"', value)
        try:
            self.base_model = model.with_params({k: float(v) for k, v in fixed.items()})
        except ValueError as error:
            raise ConfigError(f"params: {error}") from None
        self.design: list[tuple[str, Bounded, float]] = []
        for name, spec in _table(raw, "design").items():
            key = f'design."{name}"'
            if name not in valid or name.startswith("mr.voltage"):
                raise ConfigError(f"{key} is not a parameter: valid are {', '.join(valid)}")
            if not isinstance(spec, dict) or not {"low", "high"} <= set(spec):
                raise ConfigError(f"{key} needs low and high")
            extra = set(spec) - {"low", "high", "initial", "log"}
            if extra:
                raise ConfigError(
                    f"{key}: unknown key(s) {sorted(extra)}: allowed are low, high, initial, log"
                )
            low, high = _number(f"{key}.low", spec["low"]), _number(f"{key}.high", spec["high"])
            log = spec.get("log", True)
            if not isinstance(log, bool):
                raise ConfigError(f"{key}.log {log!r} is invalid: true or false")
            try:
                bounded = Bounded(name, low, high, log)
                initial = _number(
                    f"{key}.initial", spec.get("initial", float(self.base_model.params()[name]))
                )
                bounded.to_unconstrained(initial)
            except ValueError as error:
                raise ConfigError(f"{key}: {error}") from None
            self.design.append((name, bounded, initial))

        voltage = _table(raw, "voltage")
        self.voltage_mode = voltage.get("mode", "fixed")
        if self.voltage_mode not in VOLTAGE_MODES:
            raise ConfigError(
                f"voltage.mode {self.voltage_mode!r} is invalid: must be one of "
                f"{', '.join(VOLTAGE_MODES)}"
            )
        lo, hi = model.voltage_range
        self.voltage = _number("voltage.value", voltage.get("value", hi), 0.0)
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
            self.knots_s = tuple(_number("voltage.knots_s", k, 0.0) for k in knots)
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
                'nothing to optimise: give [design."group.name"] tables or a voltage mode other than fixed'
            )

        self.constraints = {}
        for name, limit in _table(raw, "constraints").items():
            if name not in CONSTRAINTS:
                raise ConfigError(
                    f"constraints.{name} is invalid: allowed are {', '.join(CONSTRAINTS)}"
                )
            self.constraints[name] = _number(f"constraints.{name}", limit, 0.0, strict=True)

        opt = _table(raw, "optimizer")
        self.method = opt.get("method", "lbfgs")
        if self.method not in ("lbfgs", "adam"):
            raise ConfigError(f"optimizer.method {self.method!r} is invalid: must be lbfgs or adam")
        self.max_steps = _whole("optimizer.max_steps", opt.get("max_steps", 30), MAX_ITERATIONS)
        self.learning_rate = _number(
            "optimizer.learning_rate", opt.get("learning_rate", 0.05), 0.0, True
        )
        self.outer = _whole("optimizer.outer", opt.get("outer", 4), MAX_OUTER)
        self.penalty = _number("optimizer.penalty", opt.get("penalty", 100.0), 0.0, True)

    @classmethod
    def from_file(cls, path) -> OptimizeConfig:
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
        return {name: float(b.to_physical(z[i])) for i, (name, b, _) in enumerate(self.variables())}


# ---- evaluation ----------------------------------------------------------------------------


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
                f"outer {outer}: objective {float(objective):.5f} (paper = 1), worst constraint {worst:+.2e}"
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
        write(summary, Path(out), config, z)
    return summary


# ---- outputs -----------------------------------------------------------------------------


def write(summary: dict, out: Path, config: OptimizeConfig, z) -> None:
    """design.json, design.md, convergence.png, per_speed.png (and voltage.png for a
    schedule or feedback law) into `out`, each atomically, design.json last."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = check_out_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    smooth = config.objective == "deceleration_ms2_M4" and config.temperature > 0
    what = (
        f"smooth peak deceleration (temperature {config.temperature:g})"
        if smooth
        else config.objective
    )
    speeds = ", ".join(f"{s:g}" for s in config.speeds_kmh)
    lines = [
        f"# Design optimisation: {config.objective}, voltage mode {config.voltage_mode}",
        "",
        (
            f"Speeds {speeds} km/h; objective = weighted mean of the occupant's {what}, relative "
            "to the paper's design."
        ),
        "",
        (
            f"**Objective: {summary['objective_ratio']:.4f} of the paper's design "
            f"({summary['improvement_pct']:.2f} % better); mean hard peak "
            f"{summary['hard_peak_mean_paper_ms2']:.1f} -> "
            f"{summary['hard_peak_mean_optimised_ms2']:.1f} m/s^2; constraints "
            f"{'met' if summary['feasible'] else 'NOT met'}.**"
        ),
        "",
        "| variable | initial | optimised |",
        "|---|---:|---:|",
    ]
    for name, value in summary["optimised"].items():
        lines.append(f"| {name} | {summary['initial'][name]:.6g} | {value:.6g} |")
    lines += [
        "",
        "| speed [km/h] | metric | paper | optimised | limit |",
        "|---:|---|---:|---:|---:|",
    ]
    names = ["objective", "hard_peak", *CONSTRAINTS]
    for i, s in enumerate(config.speeds_kmh):
        for name in names:
            lim = config.constraints.get(name)
            lines.append(
                f"| {s:g} | {name} | {summary['per_speed']['paper'][name][i]:.5g} | "
                f"{summary['per_speed']['optimised'][name][i]:.5g} | {'' if lim is None else f'{lim:g}'} |"
            )
    lines += [
        "",
        (
            f"Cost: one objective evaluation {summary['forward_s'] * 1e3:.0f} ms, with its gradient "
            f"{summary['gradient_s'] * 1e3:.0f} ms (ratio {summary['gradient_to_forward']:.1f}); "
            f"total {summary['wall_time_s']:.0f} s."
        ),
    ]
    atomic_write_text(out / "design.md", "\n".join(lines) + "\n")

    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.semilogy(np.asarray(summary["loss_history"]) - min(summary["loss_history"]) + 1e-12)
    ax.set(xlabel="step", ylabel="loss - best loss", title="augmented Lagrangian")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    atomic_savefig(fig, out / "convergence.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(
        1, 1 + len(config.constraints), figsize=(4 * (1 + len(config.constraints)), 3.5)
    )
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, ["hard_peak", *config.constraints]):
        for label, style in (("paper", "o--"), ("optimised", "s-")):
            ax.plot(config.speeds_kmh, summary["per_speed"][label][name], style, label=label)
        if name in config.constraints:
            ax.axhline(config.constraints[name], color="red", lw=1, label="limit")
        ax.set(
            xlabel="speed [km/h]",
            title="occupant peak deceleration [m/s^2]" if name == "hard_peak" else name,
        )
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    atomic_savefig(fig, out / "per_speed.png", dpi=110)
    plt.close(fig)

    if config.voltage_mode in ("schedule", "feedback"):
        model, voltages = config.build(jnp.asarray(z))
        tr = histories(config, model, voltages)
        states = jnp.concatenate([tr.x, tr.v], axis=-1)
        applied = jax.vmap(
            jax.vmap(model.applied_voltage, in_axes=(0, 0, None)), in_axes=(0, 0, 0)
        )(tr.t, states, voltages)
        fig, ax = plt.subplots(figsize=(6, 3.5))
        for i, s in enumerate(config.speeds_kmh):
            ax.plot(np.asarray(tr.t[i]), np.asarray(applied[i]), label=f"{s:g} km/h")
        ax.set(
            xlabel="t [s]",
            ylabel="applied voltage [V]",
            ylim=(-0.1, config.voltage + 0.1),
            title=f"optimised {config.voltage_mode}",
        )
        ax.grid(alpha=0.3)
        ax.legend()
        fig.tight_layout()
        atomic_savefig(fig, out / "voltage.png", dpi=110)
        plt.close(fig)
    # last: a design.json means the other outputs are complete
    atomic_write_json(out / "design.json", summary)  # strict JSON: NaN and infinities as null
