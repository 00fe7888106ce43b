"""Time histories of a crash: kinematics, internal MR variables, stage forces and energies."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._model.outputs import total_energy
from jaxcrash._model.models import AbstractCrashModel, ProposedModel


class Trajectory(eqx.Module):
    """Time histories of one crash, or of a batch (leading batch axis on every field).

    - `t` (..., T) [s]; `x`, `v`, `a` (..., T, 4): displacement [m], velocity [m/s] and
      acceleration [m/s^2] of M1..M4 (deceleration = -a).
    - `y` [m], `z` [model units], `u` [V] (..., T): internal variables of the MR absorber
      (None for the base model).
    - `force_N`: `{stage: (..., T)}` force of each stage of ONE absorber system [N].
    - `energy_J`: `{element: (..., T)}` cumulative energy absorbed by each element of the whole
      vehicle [J] (dampers: dissipated; springs: stored), plus `kinetic`.
    - `energy_residual_J` (..., T): total energy minus the initial kinetic energy [J]
      (zero in exact physics).
    - `status` (...) int: 0 = ok (see `jaxcrash.STATUS_MESSAGES`).
    """

    t: jax.Array
    x: jax.Array
    v: jax.Array
    a: jax.Array
    y: jax.Array | None
    z: jax.Array | None
    u: jax.Array | None
    force_N: dict[str, jax.Array]
    energy_J: dict[str, jax.Array]
    energy_residual_J: jax.Array
    status: jax.Array

    @property
    def deceleration(self) -> jax.Array:
        """-a [m/s^2], (..., T, 4)."""
        return -self.a

    @property
    def initial_kinetic_energy_J(self) -> jax.Array:
        return self.energy_J["kinetic"][..., 0]

    @property
    def energy_balance_residual(self) -> jax.Array:
        """Largest |energy residual| over the saved times relative to the initial kinetic energy."""
        return jnp.max(jnp.abs(self.energy_residual_J), axis=-1) / self.initial_kinetic_energy_J

    def columns(self) -> dict[str, np.ndarray]:
        """One scenario as named 1-D columns with units in the names (for CSV and tables)."""
        if self.status.ndim:
            raise ValueError("columns() needs a single scenario; index the batch first")
        out = {"t_s": np.asarray(self.t)}
        for quantity, unit, data in (("x", "m", self.x), ("v", "ms", self.v), ("a", "ms2", self.a)):
            for i in range(4):
                out[f"{quantity}{i + 1}_{unit}"] = np.asarray(data[:, i])
        for name, unit in (("y", "m"), ("z", "1"), ("u", "V")):
            value = getattr(self, name)
            if value is not None:
                out[f"mr_{name}_{unit}"] = np.asarray(value)
        for stage, force in self.force_N.items():
            out[f"force_{stage}_N"] = np.asarray(force)
        for element, energy in self.energy_J.items():
            out[f"energy_{element}_J"] = np.asarray(energy)
        out["energy_residual_J"] = np.asarray(self.energy_residual_J)
        return out


def trajectory_from_states(model: AbstractCrashModel, ts, states, voltage, status) -> Trajectory:
    """Build one lane's `Trajectory` from its states (T, state) at times `ts` (T,)."""

    def at(y):
        return (
            model.accelerations(y, voltage),
            model.stage_forces(y, voltage),
            model.element_energies(y),
            model.kinetic_energy(y),
            total_energy(model, y),
        )

    a, forces, energies, kinetic, total = jax.vmap(at)(states)
    internal = isinstance(model, ProposedModel)
    return Trajectory(
        t=ts,
        x=states[:, :4],
        v=states[:, 4:8],
        a=a,
        y=states[:, 8] if internal else None,
        z=states[:, 9] if internal else None,
        u=states[:, 10] if internal else None,
        force_N=forces,
        energy_J={**energies, "kinetic": kinetic},
        energy_residual_J=total - total[0],
        status=status,
    )
