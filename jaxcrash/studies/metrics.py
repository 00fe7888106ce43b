"""The scalar metrics every study can name, for one model: their names, units, a function
computing each from a scenario, and the simulated span a config may ask for.

Names are flat: `deceleration_ms2_M4`, `displacement_m_M1`, `deceleration_time_s_M2`,
`force_N_mr`, `force_time_s_spring`, `mr_energy_paper_J`, `mr_work_J` (proposed model), and
the crash-engineering metrics (`max_crush_m`, `occupant_clip3ms_ms2`, ...; see
`jaxcrash.CrashMetrics`).
"""

from __future__ import annotations

from jaxcrash._engine.api import CRASH_METRICS_POINTS, crash_metrics, peaks
from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES, check_metrics_t_end
from jaxcrash._toml import ConfigError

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
    return lambda m, s, v, st: peak_value(name, peaks(m, s, v, settings=st))


def peak_value(name: str, p):
    """Peak metric `name` (a name of `metric_names` that is not a crash metric) taken from
    the `Peaks` `p` of one scenario or a batch (traceable: no check of the name)."""
    for field in _PER_MASS:
        if name.startswith(field + "_M"):
            return getattr(p, field)[..., int(name[-1]) - 1]
    for field in ("force_N", "force_time_s"):
        if name.startswith(field + "_"):
            return getattr(p, field)[name[len(field) + 1 :]]
    return getattr(p, name)


def metric_unit(name: str) -> str:
    """The SI unit of a peak metric, from its name."""
    for suffix, unit in (("time_s", "s"), ("_ms2", "m/s^2"), ("force_N", "N"), ("_J", "J")):
        if suffix in name:
            return unit
    return "m" if name.startswith("displacement_m") else "-"


def config_t_end(value) -> float:
    """A config's `t_end` [s]: within the crash metrics' range (0.05 s <= t_end < 3.6 s on
    their 601 points, `jaxcrash._model.crash_metrics.t_end_range`); else one `ConfigError`."""
    try:
        return check_metrics_t_end(value, CRASH_METRICS_POINTS)
    except ValueError as error:
        raise ConfigError(str(error)) from None
