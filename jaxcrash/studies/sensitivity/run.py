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

from jaxcrash._engine.lanes import small_ensemble_options
from jaxcrash._engine.solve import DEFAULT_SETTINGS
from jaxcrash.studies.metrics import metric_function


def sensitivity(model, speed, voltage, metric: str, settings=DEFAULT_SETTINGS) -> dict:
    """`{"metric", "value", "gradient": {group.name: d metric / d parameter},
    "elasticity": {group.name: d ln metric / d ln parameter}}` for one scenario (speed in
    m/s, voltage in V); elasticities sorted by magnitude, largest first. The MR voltage range
    (a static setting) is not a parameter here."""
    f = metric_function(metric, model)

    def value_of(m):
        return f(m, speed, voltage, settings)

    # One program for the value and the gradient, compiled as the engine compiles a small
    # ensemble (`jaxcrash._engine.lanes.SMALL_ENSEMBLE_CPU_OPTIONS`: a shorter compile, the
    # bulk of a one-scenario gradient's time; the same arithmetic, rounding aside).
    options = small_ensemble_options(int(np.size(speed)))
    value_and_grad = eqx.filter_jit(eqx.filter_value_and_grad(value_of), compiler_options=options)
    value, grads = value_and_grad(model)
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
