"""Lanes of an ensemble: the model's per-lane functions mapped over an ensemble state, and the
XLA options of small ensembles.

An ensemble state has shape `(state_size, N)`: the N lanes (scenarios) lie along the trailing
axis. A model's parameters are either shared by all lanes (scalars) or one per lane (arrays of
shape (N,)). Nothing here needs diffrax: `jaxcrash._engine.ensemble` builds the solve on it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxcrash._model.crash_metrics import BODY, OCCUPANT
from jaxcrash._model.outputs import observables, total_energy

SMALL_ENSEMBLE = 64  # lanes up to which an ensemble is compiled for a short compile

# XLA options of the small ensembles' compilations on the CPU: XLA's older loop emitters and no
# LLVM optimisation shorten the compile of a one-lane solve (the bulk of a cold `jaxcrash
# simulate`) for a slightly slower run at up to SMALL_ENSEMBLE lanes; large ensembles keep
# XLA's defaults, which run faster (measured: docs/decisions/).
SMALL_ENSEMBLE_CPU_OPTIONS = {
    "xla_cpu_use_fusion_emitters": False,
    "xla_backend_optimization_level": 0,
}


def compile_options(devices) -> dict | None:
    """XLA options of a small compilation on `devices`: `SMALL_ENSEMBLE_CPU_OPTIONS` on the
    CPU, None (XLA's defaults) elsewhere."""
    return SMALL_ENSEMBLE_CPU_OPTIONS if all(d.platform == "cpu" for d in devices) else None


def small_ensemble_options(lanes: int, devices=None) -> dict | None:
    """XLA options of a program run once on ensembles of `lanes` lanes (a one-scenario
    gradient, say): `compile_options` up to `SMALL_ENSEMBLE` lanes, where the compile is most
    of its time, else None (XLA's defaults). `devices`: where it runs (default: the first
    local device). Not for a program called many times (an optimiser's step): there its
    slightly slower runs add up."""
    if lanes > SMALL_ENSEMBLE:
        return None
    return compile_options(jax.devices()[:1] if devices is None else devices)


def model_axes(model):
    """vmap axes of the model's leaves: 0 for per-lane (N,) parameters, None for shared ones."""
    return jax.tree.map(lambda leaf: 0 if eqx.is_array(leaf) and leaf.ndim == 1 else None, model)


def over_lanes(fn):
    """`fn(model, y, voltage)` of one lane, applied to an ensemble `y` (state, N), or a tuple of
    its rows (N,) each, and `voltage` (N,) (outputs get the lane axis last)."""

    def mapped(model, y, voltage):
        lane_axis = 0 if isinstance(y, tuple) else 1
        in_axes = (model_axes(model), lane_axis, 0)
        return jax.vmap(fn, in_axes=in_axes, out_axes=-1)(model, y, voltage)

    return mapped


# The model's per-lane functions, each traced once per signature. A step evaluates them many
# times (stages, Jacobian-vector products, observables at several points) and diffrax traces the
# step twice; inline, every evaluation re-traces some hundred jnp operations. As nested `jit`s
# each later call reuses the first trace, and XLA inlines the calls, so the compiled program
# computes the same: this only shortens tracing, a large part of a one-scenario call's start-up.
@eqx.filter_jit
def lane_vector_field(model, t, y, voltage):
    return model.vector_field(t, y, voltage)


@eqx.filter_jit
def _lane_observables(model, y, voltage):
    return jnp.unstack(observables(model, y, voltage))


@eqx.filter_jit
def _lane_energy(model, y):
    return total_energy(model, y)


def vector_field(t, y, args):
    """The ensemble's right-hand side (state, N); `args` = (model, voltage (N,)). Given the
    state as a tuple of its rows (N,), it returns a tuple of rows too (for
    `jaxcrash._engine.imex.LinearImplicitARK(by_rows=True)`)."""
    model, voltage = args
    rates = over_lanes(lambda m, yy, v: lane_vector_field(m, t, yy, v))(model, y, voltage)
    return tuple(jnp.unstack(rates)) if isinstance(y, tuple) else rates


def observe(t, y, args):
    """The ensemble's tracked observables (Q, N) (`jaxcrash._model.outputs.observables`)."""
    model, voltage = args
    # Rows stacked outside the lane map: (Q, N) in row-major order without a transpose.
    rows = over_lanes(lambda m, yy, v: _lane_observables(m, yy, v))(model, y, voltage)
    return jnp.stack(rows)


def energy(t, y, args):
    """The ensemble's total energy (N,) [J], the invariant whose drift the solve tracks."""
    model, voltage = args
    return over_lanes(lambda m, yy, v: _lane_energy(m, yy))(model, y, voltage)


@eqx.filter_jit
def _lane_metric_rows(model, y, voltage):
    a = model.accelerations(y, voltage)
    return y[BODY], y[4 + BODY], a[BODY], a[OCCUPANT]


def metric_rows(t, y, args):
    """What the crash metrics need of the ensemble at one time (4, N): the body's (M3)
    displacement [m], velocity [m/s] and acceleration [m/s^2], and the occupant's (M4)
    acceleration [m/s^2] (`jaxcrash._model.crash_metrics.crash_metrics_from_rows`)."""
    model, voltage = args
    return jnp.stack(over_lanes(_lane_metric_rows)(model, y, voltage))
