"""Local sensitivities: the exact AD gradient of one metric with respect to every parameter,
and the normalised elasticities d ln(metric) / d ln(parameter).

Metric names are the flattened metric names of the Monte Carlo output
(`deceleration_ms2_M4`, `displacement_m_M4`, `force_N_mr`, `mr_energy_paper_J`, ...,
`max_crush_m`, `occupant_clip3ms_ms2`, ...). The gradient of a hard peak is the derivative at
its located maximum (`jaxcrash._engine.tracking`); the crash-engineering metrics are differentiated
through the saved histories they are computed from (maxima located between the samples,
`jaxcrash._model.crash_metrics.refined_max`). Both are checked against central finite differences of
the simulator in the tests.
"""

from __future__ import annotations

import equinox as eqx
import numpy as np

from jaxcrash._engine.api import crash_metrics, peaks
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES
from jaxcrash._output import atomic_savefig
from jaxcrash._engine.solve import DEFAULT_SETTINGS

_PER_MASS = ("displacement_m", "displacement_time_s", "deceleration_ms2", "deceleration_time_s")


def metric_names(model) -> list[str]:
    """Every metric `sensitivity` can differentiate, for this model."""
    names = [f"{field}_M{i}" for field in _PER_MASS for i in range(1, 5)]
    names += [f"force_N_{stage}" for stage in model.stage_names]
    names += [f"force_time_s_{stage}" for stage in model.stage_names]
    if model.name == "proposed":
        names += ["mr_energy_paper_J", "mr_work_J"]
    return names + list(CRASH_METRIC_NAMES)


def metric_function(name: str, model):
    """f(model, speed, voltage, settings) -> the metric for a valid name: a scalar for one
    scenario, `(N,)` for a batch (speed, voltage or parameters with a leading axis)."""
    if name in CRASH_METRIC_NAMES:
        return lambda m, s, v, st: getattr(crash_metrics(m, s, v, settings=st), name)
    valid = metric_names(model)
    if name not in valid:
        raise ValueError(
            f"metric {name!r} is not a metric of the {model.name} model: valid are "
            f"{', '.join(valid)}"
        )
    for field in _PER_MASS:
        if name.startswith(field + "_M"):
            i = int(name[-1]) - 1
            return lambda m, s, v, st: getattr(peaks(m, s, v, settings=st), field)[..., i]
    for field in ("force_N", "force_time_s"):
        if name.startswith(field + "_"):
            stage = name[len(field) + 1 :]
            return lambda m, s, v, st: getattr(peaks(m, s, v, settings=st), field)[stage]
    return lambda m, s, v, st: getattr(peaks(m, s, v, settings=st), name)


def sensitivity(model, speed, voltage, metric: str, settings=DEFAULT_SETTINGS) -> dict:
    """`{"metric", "value", "gradient": {group.name: d metric / d parameter},
    "elasticity": {group.name: d ln metric / d ln parameter}}` for one scenario (speed in
    m/s, voltage in V); elasticities sorted by magnitude, largest first. The MR voltage range
    (a static setting) is not a parameter here."""
    f = metric_function(metric, model)

    def value_of(m):
        return f(m, speed, voltage, settings)

    value, grads = eqx.filter_value_and_grad(value_of)(model)
    value = float(value)
    params = model.params()
    gradient, elasticity = {}, {}
    for group, group_grads in grads.groups().items():
        for name in group_grads.names():
            key = f"{group}.{name}"
            g = getattr(group_grads, name)
            if not eqx.is_array(g):
                continue
            gradient[key] = float(g)
            p = float(params[key])
            elasticity[key] = float(g) * p / value if value != 0 else float("nan")
    order = sorted(
        elasticity, key=lambda k: -abs(elasticity[k]) if np.isfinite(elasticity[k]) else 0.0
    )
    return {
        "metric": metric,
        "value": value,
        "gradient": gradient,
        "elasticity": {k: elasticity[k] for k in order},
    }


def plot_tornado(result: dict, path, top: int = 15) -> None:
    """Horizontal bars of the largest elasticities (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = list(result["elasticity"].items())[:top][::-1]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(items) + 1.5))
    values = [v for _, v in items]
    ax.barh(
        [k for k, _ in items], values, color=["tab:red" if v > 0 else "tab:blue" for v in values]
    )
    ax.axvline(0.0, color="black", lw=0.8)
    ax.set(
        xlabel=f"elasticity d ln({result['metric']}) / d ln(parameter)",
        title=f"{result['metric']} = {result['value']:.4g}: largest elasticities",
    )
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    atomic_savefig(fig, path, dpi=110)
    plt.close(fig)
