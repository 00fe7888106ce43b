"""Semi-active control of the MR absorber: a time-varying voltage schedule or a state-feedback
law, bounded to the absorber's voltage range, in place of the constant applied voltage.

`SemiActiveModel` is the proposed model whose applied coil voltage is `V(t, y) = voltage *
control.fraction(t, y)` with the fraction in [0, 1]: the `voltage` argument of `simulate`,
`peaks`, ... is the highest voltage the controller may apply (the paper's 2.5 V for the full
range). The coil filter du/dt = -eta (u - V) stays as in the passive model, so the MR force
follows the command with the coil's 10 ms time constant.

- `VoltageSchedule(knots_s, levels)`: the fraction interpolated linearly in time between the
  levels at the knot times [s] (constant beyond the last knot).
- `FeedbackLaw(bias, gain_velocity, gain_stroke)`: the fraction `sigmoid(bias + gain_velocity
  * (v2 - v1) / (1 m/s) + gain_stroke * (x2 - x1) / (0.1 m))` of the MR absorber's relative
  velocity and stroke (compression positive): a smooth, differentiable semi-active law.

Every level and gain is a scalar array leaf: it can be differentiated (design optimisation)
and batched like any model parameter.
"""

from __future__ import annotations

import itertools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._model.models import ProposedModel, state_rows
from jaxcrash._model.params import first_bad

STROKE_SCALE_M = 0.1  # the feedback law's stroke unit [m]
VELOCITY_SCALE_MS = 1.0  # the feedback law's velocity unit [m/s]


class AbstractVoltageControl(eqx.Module):
    """A law giving the fraction of the highest voltage to apply, in [0, 1]."""

    def fraction(self, t, y) -> jax.Array:
        """The fraction in [0, 1] at time t [s] in state y."""
        raise NotImplementedError


def _check_fraction(name: str, value) -> None:
    if isinstance(value, jax.core.Tracer):
        return
    array = np.asarray(value, dtype=float)
    bad = ~(np.isfinite(array) & (array >= 0) & (array <= 1))
    if np.any(bad):
        raise ValueError(f"invalid {name} = {first_bad(array, bad)!r}: must be within [0, 1]")


class VoltageSchedule(AbstractVoltageControl):
    """Fraction of the highest voltage, linear between `levels` (each in [0, 1]) at the knot
    times `knots_s` [s] (strictly increasing, from 0)."""

    knots_s: tuple[float, ...] = eqx.field(static=True)
    levels: tuple[jax.Array, ...]

    def __init__(self, knots_s=(0.0,), levels=(1.0,)):
        knots = tuple(float(k) for k in knots_s)
        if len(knots) < 1 or knots[0] != 0.0 or any(b <= a for a, b in itertools.pairwise(knots)):
            raise ValueError(
                f"invalid schedule knots {list(knots)!r}: must start at 0 s and increase"
            )
        if not all(math.isfinite(k) for k in knots):
            raise ValueError(f"invalid schedule knots {list(knots)!r}: must be finite")
        levels = tuple(
            lv if isinstance(lv, jax.core.Tracer) else jnp.asarray(lv, dtype=float) for lv in levels
        )
        if len(levels) != len(knots):
            raise ValueError(
                f"schedule has {len(levels)} levels for {len(knots)} knots: give one per knot"
            )
        for i, level in enumerate(levels):
            _check_fraction(f"control.level_{i}", level)
        self.knots_s, self.levels = knots, levels

    def fraction(self, t, y):
        knots = jnp.asarray(self.knots_s)
        levels = jnp.stack(jnp.broadcast_arrays(*self.levels))
        return jnp.interp(t, knots, levels)


class FeedbackLaw(AbstractVoltageControl):
    """Fraction `sigmoid(bias + gain_velocity (v2 - v1) / 1 m/s + gain_stroke (x2 - x1) /
    0.1 m)` of the MR absorber's compression velocity and stroke (dimensionless gains)."""

    bias: jax.Array
    gain_velocity: jax.Array
    gain_stroke: jax.Array

    def __init__(self, bias=0.0, gain_velocity=1.0, gain_stroke=1.0):
        values = {"bias": bias, "gain_velocity": gain_velocity, "gain_stroke": gain_stroke}
        for name, value in values.items():
            if not isinstance(value, jax.core.Tracer):
                array = np.asarray(value, dtype=float)
                if not np.all(np.isfinite(array)):
                    raise ValueError(f"invalid control.{name} = {value!r}: must be finite")
                value = jnp.asarray(array)
            setattr(self, name, value)

    def fraction(self, t, y):
        rows = state_rows(y)
        velocity = (rows[5] - rows[4]) / VELOCITY_SCALE_MS
        stroke = (rows[1] - rows[0]) / STROKE_SCALE_M
        return jax.nn.sigmoid(self.bias + self.gain_velocity * velocity + self.gain_stroke * stroke)


class SemiActiveModel(ProposedModel):
    """The proposed four-stage model with the MR voltage set by `control` (a `VoltageSchedule`
    or a `FeedbackLaw`): the applied voltage is `voltage * control.fraction(t, y)` [V], with
    `voltage` the highest voltage allowed (argument of `simulate`, `peaks`, ...)."""

    control: AbstractVoltageControl = eqx.field(default_factory=FeedbackLaw)

    @property
    def jump_times(self):
        """The schedule's interior knots [s]: the applied voltage has kinks there, and a solve
        that steps onto them stays smooth in the levels (its finite differences agree with
        its gradients)."""
        if isinstance(self.control, VoltageSchedule) and len(self.control.knots_s) > 1:
            return jnp.asarray(self.control.knots_s[1:])
        return None

    def applied_voltage(self, t, y, voltage):
        return voltage * self.control.fraction(t, y)

    def with_control(self, control: AbstractVoltageControl) -> SemiActiveModel:
        """A copy with another control law (of the same kind keeps compiled solves)."""
        return eqx.tree_at(lambda m: m.control, self, control)
