"""Shared machinery of calibration and design optimisation: bounded design variables and an
optax minimisation loop.

A bounded variable maps an unconstrained number z to a physical value in [low, high]:
`low + (high - low) * sigmoid(z)`, or in log space `exp(ln low + (ln high - ln low) *
sigmoid(z))` for positive quantities spanning a wide range (stiffnesses, dampings, masses). The
optimiser works on z, so bounds hold exactly at every iterate and the gradients stay finite.
"""

from __future__ import annotations

import dataclasses
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxcrash._engine.api import SimulationError


@dataclasses.dataclass(frozen=True)
class Bounded:
    """A design variable bounded to [low, high]; `log` maps through log space (low > 0)."""

    name: str
    low: float
    high: float
    log: bool = True

    def __post_init__(self):
        lo, hi = self.low, self.high
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(
                f"{self.name}: bounds low = {lo!r}, high = {hi!r} are invalid: need low < high"
            )
        if self.log and lo <= 0:
            raise ValueError(f"{self.name}: low = {lo!r} is invalid in log space: need low > 0")

    def _span(self):
        if self.log:
            return math.log(self.low), math.log(self.high)
        return self.low, self.high

    def to_physical(self, z):
        """The physical value [the parameter's unit] of the unconstrained z."""
        a, b = self._span()
        s = a + (b - a) * jax.nn.sigmoid(z)
        return jnp.exp(s) if self.log else s

    def to_unconstrained(self, value) -> float:
        """z for a physical value strictly inside the bounds."""
        if not (self.low < value < self.high):
            raise ValueError(
                f"{self.name}: initial value {value!r} must lie strictly inside "
                f"[{self.low:g}, {self.high:g}]"
            )
        a, b = self._span()
        s = (math.log(value) if self.log else value) - a
        return math.log(s / ((b - a) - s))

    def dphysical_dz(self, z) -> float:
        """d value / d z at z (for propagating uncertainties)."""
        return float(jax.grad(lambda zz: self.to_physical(zz))(jnp.asarray(z, dtype=float)))


def _optimizer(method: str, learning_rate: float):
    return optax.lbfgs() if method == "lbfgs" else optax.adam(learning_rate)


# The steps are jitted at module level with the loss as an argument, so that a loss that is an
# Equinox module (arrays as fields, e.g. Lagrange multipliers) compiles once for all the
# minimisations it is used in.
@eqx.filter_jit
def _lbfgs_step(loss, learning_rate, z, state):
    value, grad = optax.value_and_grad_from_state(loss)(z, state=state)
    updates, state = _optimizer("lbfgs", learning_rate).update(
        grad, state, z, value=value, grad=grad, value_fn=loss
    )
    return optax.apply_updates(z, updates), state, value, grad


@eqx.filter_jit
def _adam_step(loss, learning_rate, z, state):
    value, grad = jax.value_and_grad(loss)(z)
    updates, state = _optimizer("adam", learning_rate).update(grad, state, z)
    return optax.apply_updates(z, updates), state, value, grad


_STEPS = {"lbfgs": _lbfgs_step, "adam": _adam_step}


@dataclasses.dataclass
class MinimiseResult:
    """The minimiser's end point `z`, the loss at every accepted iterate, and its cost."""

    z: jax.Array
    loss_history: list[float]
    grad_norm: float
    steps: int
    converged: bool
    wall_s: float


def minimise(
    loss,
    z0,
    *,
    method: str = "lbfgs",
    max_steps: int = 100,
    learning_rate: float = 0.05,
    gtol: float = 1e-8,
    ftol: float = 1e-12,
    callback=None,
) -> MinimiseResult:
    """Minimise the scalar `loss(z)` over the unconstrained vector `z` with optax.

    `method`: "lbfgs" (`optax.lbfgs` with its zoom line search: the default, for smooth
    least-squares losses) or "adam" (`optax.adam(learning_rate)`, for noisy or non-smooth
    objectives). Stops after `max_steps`, when the gradient's infinity norm is below `gtol`,
    or when the loss changes by less than `ftol` relative over an L-BFGS step. `callback(step,
    z, loss)` is called after every step (e.g. progress).
    """
    z = jnp.asarray(z0, dtype=float)
    if method not in _STEPS:
        raise ValueError(f"method {method!r} is invalid: must be 'lbfgs' or 'adam'")
    optimizer = _optimizer(method, learning_rate)
    step = _STEPS[method]
    state = optimizer.init(z)
    history: list[float] = []
    start = time.perf_counter()
    converged = False
    grad_norm = float("inf")
    best_z, best_loss = z, float("inf")
    for k in range(max_steps):
        z_next, state, value, grad = step(loss, learning_rate, z, state)
        value = float(value)
        grad_norm = float(jnp.max(jnp.abs(grad)))
        if not np.isfinite(value):
            raise SimulationError(
                f"the loss became non-finite at step {k} (a solve failed); narrow the bounds"
            )
        history.append(value)
        if value < best_loss:
            best_z, best_loss = z, value
        if callback is not None:
            callback(k, z, value)
        if grad_norm < gtol:
            converged = True
            break
        if (
            method == "lbfgs"
            and k > 0
            and abs(history[-2] - value) <= ftol * max(abs(value), 1e-300)
        ):
            converged = True
            break
        z = z_next
    return MinimiseResult(
        z=best_z,
        loss_history=history,
        grad_norm=grad_norm,
        steps=len(history),
        converged=converged,
        wall_s=time.perf_counter() - start,
    )
