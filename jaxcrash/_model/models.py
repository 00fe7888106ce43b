"""The crash models: the 4-DOF base vehicle (paper eq. 1) and the four-stage MR system
(paper eqs. 6-9, 13-17), as Equinox modules holding their parameter groups.

A model knows its state layout, its diffrax vector field, its initial state and the physical
observables of a state (accelerations, stage forces, element energies). It knows nothing about
solvers; `jaxcrash._engine.solve` integrates it.

Coordinates: x_i [m] is the displacement of mass i toward the barrier, zero at impact, v_i [m/s]
its velocity; every mass starts at the impact speed V0. Besides the mechanical state the state
vector carries energy accumulators: the energy dissipated so far by each damper [J] (their
power integrated by the solver along with the motion), so the energy balance is checked at
solver accuracy rather than by after-the-fact quadrature.
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from jaxcrash._model.params import AbsorberParams, AbstractParams, MRParams, VehicleParams


def state_rows(y) -> tuple[jax.Array, ...]:
    """The entries of a state vector as separate arrays. Read a state through this rather than
    by indexing: in reverse mode the rows' cotangents are then stacked once, where every
    `y[i]` would be transposed into a padding of the whole (state, lanes) array, a cost that
    grows with the square of the state size. A state already given as a tuple of its entries
    is returned as it is: a Jacobian-vector product along a few entries (the solver's
    Jacobian, `jaxcrash._engine.imex.lane_jacobian`) then differentiates only what depends on
    them."""
    return tuple(y) if isinstance(y, tuple) else jnp.unstack(y)


def _abs_pow(a, p):
    """|a|**p with finite value and gradients at a = 0 (also with respect to p)."""
    magnitude = jnp.abs(a)
    positive = magnitude > 0
    safe = jnp.where(positive, magnitude, 1.0)
    return jnp.where(positive, safe**p, 0.0)


class AbstractCrashModel(eqx.Module):
    """Common interface of the crash models.

    **State layout:** `[x1..x4, v1..v4, *internal, *dissipated]`, where `internal` are the
    model's extra dynamic variables (`internal_names`) and `dissipated` the cumulative energy
    dissipated by each damping element (`dissipation_names`, J).
    """

    vehicle: eqx.AbstractVar[VehicleParams]

    name: ClassVar[str]
    internal_names: ClassVar[tuple[str, ...]]
    dissipation_names: ClassVar[tuple[str, ...]]
    stage_names: ClassVar[tuple[str, ...]]

    # ---- parameters -------------------------------------------------------------------------

    def groups(self) -> dict[str, AbstractParams]:
        """The model's parameter groups, `{group name: module}`."""
        return {"vehicle": self.vehicle}

    def param_names(self) -> tuple[str, ...]:
        """Every parameter of the model as `group.name`."""
        return tuple(
            f"{group}.{name}" for group, params in self.groups().items() for name in params.names()
        )

    def param_units(self) -> dict[str, str]:
        """`{"group.name": unit}` for every parameter."""
        return {
            f"{group}.{name}": unit
            for group, params in self.groups().items()
            for name, unit in params.units().items()
        }

    def params(self) -> dict[str, jax.Array | float]:
        """`{"group.name": value}` for every parameter (arrays, possibly batched)."""
        return {
            f"{group}.{name}": getattr(params, name)
            for group, params in self.groups().items()
            for name in params.names()
        }

    def with_params(self, changes: dict) -> "AbstractCrashModel":
        """A validated copy with the parameters named `group.name` in `changes` replaced.

        Values may be scalars or arrays with a leading batch axis. Unknown names raise
        `ValueError` listing the valid ones; non-physical values raise `ValueError` naming the
        parameter.
        """
        valid = self.param_names()
        by_group: dict[str, dict] = {}
        for key, value in changes.items():
            if key not in valid:
                raise ValueError(f"unknown parameter {key!r}: valid names are {', '.join(valid)}")
            group, name = key.split(".", 1)
            by_group.setdefault(group, {})[name] = value
        groups = self.groups()
        replaced = {group: groups[group].replace(**kw) for group, kw in by_group.items()}
        return eqx.tree_at(
            lambda m: [getattr(m, g) for g in replaced],
            self,
            list(replaced.values()),
        )

    @property
    def jump_times(self) -> jax.Array | None:
        """Times [s] where the vector field has a kink or jump (the solver steps onto them),
        or None: the passive models have none."""
        return None

    @property
    def voltage_range(self) -> tuple[float, float] | None:
        """Valid applied-voltage range [V], or None where the model has no MR absorber."""
        return None

    # ---- state --------------------------------------------------------------------------------

    @property
    def n_dynamic(self) -> int:
        """Number of dynamic (non-accumulator) state variables."""
        return 8 + len(self.internal_names)

    @property
    def state_size(self) -> int:
        return self.n_dynamic + len(self.dissipation_names)

    def masses(self) -> jax.Array:
        """[M1, M2, M3, M4] in kg (trailing axis of length 4)."""
        v = self.vehicle
        return jnp.stack(jnp.broadcast_arrays(v.M1, v.M2, v.M3, v.M4), axis=-1)

    def initial_state(self, speed, voltage, preenergised: bool = False) -> jax.Array:
        """State at impact: x = 0, v = speed [m/s], internal variables at rest, no energy.

        `preenergised=True` starts the coil at the applied voltage (u(0) = V) instead of 0.
        """
        speed = jnp.asarray(speed, dtype=float)
        zeros = jnp.zeros(self.state_size - 4, dtype=speed.dtype)
        y0 = jnp.concatenate([zeros[:4], jnp.full(4, speed), zeros[4:]])
        return self._initialise_internal(y0, voltage, preenergised)

    def _initialise_internal(self, y0, voltage, preenergised):
        return y0

    def kinetic_energy(self, y) -> jax.Array:
        """Kinetic energy of the four masses [J]."""
        return 0.5 * jnp.sum(self.masses() * jnp.stack(state_rows(y)[4:8]) ** 2)

    # ---- dynamics and observables -------------------------------------------------------------

    @abc.abstractmethod
    def vector_field(self, t, y, voltage):
        """dy/dt for diffrax: `t` [s], state `y`, `voltage` = applied voltage V [V]."""

    def accelerations(self, y, voltage) -> jax.Array:
        """d2x_i/dt2 of the four masses [m/s^2]; deceleration is its negative."""
        return self.vector_field(0.0, y, voltage)[4:8]

    @abc.abstractmethod
    def stage_forces(self, y, voltage) -> dict[str, jax.Array]:
        """Force of each absorption stage of ONE absorber system [N], keyed by stage."""

    @abc.abstractmethod
    def element_energies(self, y) -> dict[str, jax.Array]:
        """Cumulative energy absorbed by every element since impact [J], whole vehicle.

        Dampers: energy dissipated; springs: elastic energy stored (work done on them).
        Together with `kinetic_energy` they sum to the initial kinetic energy.
        """

    def _dissipated(self, rows) -> dict[str, jax.Array]:
        """The energy accumulators by element [J] (`rows`: the state's `state_rows`)."""
        return dict(zip(self.dissipation_names, rows[self.n_dynamic :]))

    def _vehicle_damper_power(self, rows) -> tuple[jax.Array, ...]:
        """Power dissipated by the vehicle's own dampers c, c1b, c2b, c3b [W] (`rows`: the
        state's `state_rows`)."""
        p = self.vehicle
        v1, v2, v3, v4 = rows[4:8]
        return (
            p.c * v1**2,
            p.c1b * (v1 - v2) ** 2,
            p.c2b * (v2 - v3) ** 2,
            p.c3b * (v3 - v4) ** 2,
        )

    def _vehicle_spring_energy(self, rows) -> dict[str, jax.Array]:
        """Elastic energy of the vehicle's own springs k, k1b, k2b, k3b [J] (`rows`: the
        state's `state_rows`)."""
        p = self.vehicle
        x1, x2, x3, x4 = rows[:4]
        return {
            "bumper.k": 0.5 * p.k * x1**2,
            "vehicle.k1b": 0.5 * p.k1b * (x1 - x2) ** 2,
            "vehicle.k2b": 0.5 * p.k2b * (x2 - x3) ** 2,
            "vehicle.k3b": 0.5 * p.k3b * (x3 - x4) ** 2,
        }


class BaseModel(AbstractCrashModel):
    """The base Dodge Neon: four masses in a chain of spring-dampers, hitting a rigid barrier
    (paper eq. 1). Linear, so its exact solution is a matrix exponential. The applied voltage is
    ignored (there is no MR absorber)."""

    vehicle: VehicleParams = eqx.field(default_factory=VehicleParams)

    name: ClassVar[str] = "base"
    internal_names: ClassVar[tuple[str, ...]] = ()
    dissipation_names: ClassVar[tuple[str, ...]] = (
        "bumper.c",
        "vehicle.c1b",
        "vehicle.c2b",
        "vehicle.c3b",
    )
    stage_names: ClassVar[tuple[str, ...]] = ("bumper",)

    def vector_field(self, t, y, voltage):
        p = self.vehicle
        rows = state_rows(y)
        x1, x2, x3, x4, v1, v2, v3, v4 = rows[:8]
        a1 = -(p.c * v1 + p.c1b * (v1 - v2) + p.k * x1 + p.k1b * (x1 - x2)) / p.M1
        a2 = -(p.c1b * (v2 - v1) + p.c2b * (v2 - v3) + p.k1b * (x2 - x1) + p.k2b * (x2 - x3)) / p.M2
        a3 = -(p.c2b * (v3 - v2) + p.c3b * (v3 - v4) + p.k2b * (x3 - x2) + p.k3b * (x3 - x4)) / p.M3
        a4 = -(p.c3b * (v4 - v3) + p.k3b * (x4 - x3)) / p.M4
        power = self._vehicle_damper_power(rows)
        return jnp.stack([v1, v2, v3, v4, a1, a2, a3, a4, *power])

    def stage_forces(self, y, voltage):
        p = self.vehicle
        rows = state_rows(y)
        return {"bumper": 0.5 * (p.c * rows[4] + p.k * rows[0])}

    def element_energies(self, y):
        rows = state_rows(y)
        return {**self._dissipated(rows), **self._vehicle_spring_energy(rows)}


class ProposedModel(AbstractCrashModel):
    """The Dodge Neon with two four-stage absorber systems in parallel (paper Fig. 5): bumper
    (c, k at M1), MR absorber (modified Bouc-Wen) between M1 and M2, spring k2 between M2 and
    M3, piston-cylinder (c3, k3) between M3 and M4; eqs. 6-9, 13-17.

    Internal state: y [m] (internal node of the Spencer model), z [m] (Bouc-Wen evolutionary
    variable, in the model's units), u [V] (filtered coil voltage). The extra accumulator
    `mr.paper` is the paper's MR "energy" of ONE absorber, the integral of F_MR dx2 [J].
    """

    vehicle: VehicleParams = eqx.field(default_factory=VehicleParams)
    mr: MRParams = eqx.field(default_factory=MRParams)
    absorber: AbsorberParams = eqx.field(default_factory=AbsorberParams)

    name: ClassVar[str] = "proposed"
    internal_names: ClassVar[tuple[str, ...]] = ("y", "z", "u")
    dissipation_names: ClassVar[tuple[str, ...]] = (
        "bumper.c",
        "vehicle.c1b",
        "vehicle.c2b",
        "vehicle.c3b",
        "mr.c0",
        "mr.c1",
        "mr.hysteretic",
        "piston.c3",
        "mr.paper",
    )
    stage_names: ClassVar[tuple[str, ...]] = ("bumper", "mr", "spring", "piston")

    def groups(self):
        return {"vehicle": self.vehicle, "mr": self.mr, "absorber": self.absorber}

    @property
    def voltage_range(self):
        return (self.mr.voltage_min, self.mr.voltage_max)

    def applied_voltage(self, t, y, voltage):
        """The voltage applied to the coil at time t [s] in state y [V]: `voltage` here; a
        semi-active model (`jaxcrash.SemiActiveModel`) makes it a control law."""
        return voltage

    def _initialise_internal(self, y0, voltage, preenergised):
        u0 = jnp.asarray(voltage, dtype=y0.dtype) if preenergised else jnp.zeros((), y0.dtype)
        return y0.at[10].set(u0)

    def _mr_internals(self, rows):
        """Internal rates of one MR absorber in the cancellation-free form of the spec, from
        the state's `state_rows`.

        Returns (w1, w0, alpha, c0, c1, f_mr) with w1 = dy/dt - v1 and w0 = v2 - dy/dt [m/s]
        and f_mr the force of ONE absorber [N] (eq. 8): c1 (dy/dt - v1) + k1 (x2 - x1 - x0).
        c1 is ~70 c0, so dy/dt - v1 is never formed as a difference of nearly equal numbers.
        """
        m = self.mr
        x1, x2, v1, v2, yy, z, u = (rows[i] for i in (0, 1, 4, 5, 8, 9, 10))
        alpha, c0, c1 = m.coefficients(u)
        total = c0 + c1
        spring0 = m.k0 * (x2 - yy)
        w1 = (alpha * z + c0 * (v2 - v1) + spring0) / total
        w0 = (c1 * (v2 - v1) - alpha * z - spring0) / total
        f_mr = c1 * w1 + m.k1 * (x2 - x1 - m.x0)
        return w1, w0, alpha, c0, c1, f_mr

    def mr_force(self, y) -> jax.Array:
        """F_MR of ONE absorber [N] (eq. 8): c1 (dy/dt - v1) + k1 (x2 - x1 - x0)."""
        return self._mr_internals(state_rows(y))[-1]

    def vector_field(self, t, y, voltage):
        p, m, s = self.vehicle, self.mr, self.absorber
        rows = state_rows(y)
        x1, x2, x3, x4, v1, v2, v3, v4 = rows[:8]
        z, u = rows[9], rows[10]
        w1, w0, alpha, c0, c1, f_mr = self._mr_internals(rows)

        zn1 = _abs_pow(z, m.n - 1.0)
        dz = -m.gamma * z * jnp.abs(w0) * zn1 - m.beta * w0 * zn1 * jnp.abs(z) + m.A * w0
        du = -m.eta * (u - self.applied_voltage(t, y, voltage))

        c34 = 2.0 * s.c3 + p.c3b
        k23 = 2.0 * s.k2 + p.k2b
        k34 = 2.0 * s.k3 + p.k3b
        a1 = (-(p.c * v1 + p.c1b * (v1 - v2) + p.k1b * (x1 - x2) + p.k * x1) + 2.0 * f_mr) / p.M1
        a2 = (
            -(p.c1b * (v2 - v1) + p.c2b * (v2 - v3) + p.k1b * (x2 - x1) + k23 * (x2 - x3))
            - 2.0 * f_mr
        ) / p.M2
        a3 = -(c34 * (v3 - v4) + p.c2b * (v3 - v2) + k23 * (x3 - x2) + k34 * (x3 - x4)) / p.M3
        a4 = -(c34 * (v4 - v3) + k34 * (x4 - x3)) / p.M4
        power = (
            *self._vehicle_damper_power(rows),
            2.0 * c0 * w0**2,
            2.0 * c1 * w1**2,
            2.0 * alpha * z * w0,
            2.0 * s.c3 * (v4 - v3) ** 2,
            f_mr * v2,
        )
        return jnp.stack([v1, v2, v3, v4, a1, a2, a3, a4, v1 + w1, dz, du, *power])

    def stage_forces(self, y, voltage):
        p, s = self.vehicle, self.absorber
        rows = state_rows(y)
        x1, x2, x3, x4, v1, v2, v3, v4 = rows[:8]
        return {
            "bumper": 0.5 * (p.c * v1 + p.k * x1),
            "mr": self._mr_internals(rows)[-1],
            "spring": s.k2 * (x3 - x2),
            "piston": s.c3 * (v4 - v3) + s.k3 * (x4 - x3),
        }

    def element_energies(self, y):
        m, s = self.mr, self.absorber
        rows = state_rows(y)
        x1, x2, x3, x4 = rows[:4]
        energies = self._dissipated(rows)
        del energies["mr.paper"]
        return {
            **energies,
            **self._vehicle_spring_energy(rows),
            "mr.k0": m.k0 * (x2 - rows[8]) ** 2,
            "mr.k1": m.k1 * ((x2 - x1 - m.x0) ** 2 - m.x0**2),
            "spring.k2": s.k2 * (x3 - x2) ** 2,
            "piston.k3": s.k3 * (x4 - x3) ** 2,
        }

    def mr_energy_paper(self, y) -> jax.Array:
        """The paper's MR energy of one absorber so far, the integral of F_MR dx2 [J]."""
        return state_rows(y)[self.n_dynamic + self.dissipation_names.index("mr.paper")]

    def mr_work(self, y) -> jax.Array:
        """Net work done on ONE absorber so far, the integral of F_MR (v2 - v1) dt [J]:
        its internal dissipation and hysteretic work plus the elastic energy of k0 and k1."""
        e = self.element_energies(y)
        return 0.5 * (e["mr.c0"] + e["mr.c1"] + e["mr.hysteretic"] + e["mr.k0"] + e["mr.k1"])
