"""Validation and broadcasting of the scenario inputs (speed, voltage, t_end, model leaves).

Every check raises `ValueError` with one line naming the value and what is allowed. Inputs share
one batch shape: `()` for a single scenario or `(N,)` for a batch, where speed, voltage and any
model parameter may be a scalar or carry the leading `(N,)` axis (speed and voltage are
broadcast to it; scalar parameters stay shared by all lanes).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._model.models import AbstractCrashModel
from jaxcrash._model.params import first_bad


def as_float_array(name: str, value) -> np.ndarray:
    """`value` as a float numpy array, or `ValueError` if it is not numeric."""
    if isinstance(value, (str, bytes)):
        try:
            value = float(value)
        except ValueError:
            raise ValueError(f"{name} {value!r} is not a number") from None
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} {value!r} is not a number") from None
    if array.ndim > 1:
        raise ValueError(f"{name} has shape {array.shape}: allowed are a scalar or a 1-D batch")
    return array


MAX_SPEED_KMH = 200.0  # highest impact speed accepted [km/h] (docs/model.md)
MAX_SPEED = MAX_SPEED_KMH / 3.6  # [m/s]


def check_speed(speed) -> np.ndarray:
    """Impact speed [m/s]: finite, > 0 and at most `MAX_SPEED` (200 km/h: the paper simulates
    35-85 km/h, and far beyond that the lumped linear model means nothing; a faster speed
    is refused, not extrapolated)."""
    array = as_float_array("speed", speed)
    bad = ~(np.isfinite(array) & (array > 0) & (array <= MAX_SPEED))
    if np.any(bad):
        value = first_bad(array, bad)
        raise ValueError(
            f"speed {value!r} m/s is invalid: must be finite, > 0 and "
            f"at most {MAX_SPEED:.4g} m/s ({MAX_SPEED_KMH:g} km/h, the model's validity limit)"
        )
    return array


def check_voltage(voltage, voltage_range: tuple[float, float] | None) -> np.ndarray:
    """Applied voltage [V]: finite and inside the model's valid range (if it has one)."""
    array = as_float_array("voltage", voltage)
    bad = ~np.isfinite(array)
    if voltage_range is not None:
        lo, hi = voltage_range
        bad |= ~((array >= lo) & (array <= hi))
        allowed = f"must be within {lo:g}-{hi:g} V"
    else:
        allowed = "must be finite"
    if np.any(bad):
        raise ValueError(f"voltage {first_bad(array, bad)!r} V is invalid: {allowed}")
    return array


def check_t_end(t_end) -> float:
    """Simulated duration [s]: a finite scalar > 0."""
    array = as_float_array("t_end", t_end)
    if array.ndim != 0 or not (math.isfinite(float(array)) and float(array) > 0):
        raise ValueError(f"t_end {t_end!r} s is invalid: must be one finite number > 0")
    return float(array)


def _is_traced(x) -> bool:
    return isinstance(x, jax.core.Tracer)


def batch_shape(model: AbstractCrashModel, *arrays) -> tuple[int, ...]:
    """The common batch shape `()` or `(N,)` of the inputs and the model's array leaves."""
    shapes = {np.shape(a) for a in arrays}
    shapes |= {np.shape(leaf) for leaf in jax.tree.leaves(eqx.filter(model, eqx.is_array))}
    shapes.discard(())
    if len(shapes) > 1:
        raise ValueError(
            f"batch shapes {sorted(shapes)} of speed, voltage and parameters differ: "
            "use scalars or one common leading (N,) axis"
        )
    shape = shapes.pop() if shapes else ()
    if len(shape) > 1:
        raise ValueError(f"batch shape {shape} is invalid: allowed are () or (N,)")
    return shape


def prepare(model, speed, voltage, t_end):
    """Validate and broadcast. Returns (model, speed, voltage, t_end, batch shape).

    Traced values (under `jit`/`grad`) are passed through unchecked: they cannot be inspected.
    """
    if not isinstance(model, AbstractCrashModel):
        raise ValueError(f"model {model!r} is invalid: must be jaxcrash.BaseModel or ProposedModel")
    if not _is_traced(speed):
        speed = check_speed(speed)
    if not _is_traced(voltage):
        voltage = check_voltage(voltage, model.voltage_range)
    t_end = t_end if _is_traced(t_end) else check_t_end(t_end)
    shape = batch_shape(model, speed, voltage)
    dtype = jnp.result_type(float)
    speed = jnp.broadcast_to(jnp.asarray(speed, dtype), shape)
    voltage = jnp.broadcast_to(jnp.asarray(voltage, dtype), shape)
    return model, speed, voltage, jnp.asarray(t_end, dtype), shape
