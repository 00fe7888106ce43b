"""Parameter groups of the crash models, as Equinox modules.

Three groups, each one module:

- [`VehicleParams`][] (`vehicle`): the 4-DOF lumped-parameter Dodge Neon (paper Table 3).
- [`MRParams`][] (`mr`): Spencer's modified Bouc-Wen MR absorber, the 200 kN damper of
  Yang et al. (2002) (paper Table 2, SI units), with its valid applied-voltage range.
- [`AbsorberParams`][] (`absorber`): the spring and the piston-cylinder of the four-stage system
  (paper Sect. 3.3).

Every physical parameter is a floating-point array leaf (a scalar by default), so a group can be
differentiated through and may carry a leading batch axis (shape `(N,)`) for ensembles. Values
are checked at construction: a non-physical value raises `ValueError` naming the parameter as
`group.name`. Checks are skipped for traced values (inside `jit`/`vmap`/`grad`), which cannot be
inspected.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def _as_float_array(value) -> jax.Array:
    if isinstance(value, jax.core.Tracer):
        return value
    try:
        return jnp.asarray(value, dtype=jnp.result_type(float))
    except (TypeError, ValueError):
        raise ValueError(f"parameter value {value!r} is not a number") from None


VOLTAGE_LIMIT = 2.5  # [V] highest mr.voltage_max: the identified range of Table 2's damper


def first_bad(array: np.ndarray, bad: np.ndarray) -> float:
    """The first offending value of `array` where the mask `bad` is set, as a float."""
    return float(array[bad].flat[0]) if array.ndim else float(array)


def _param(unit: str, description: str):
    """A physical parameter: float array leaf, unit and description kept as field metadata."""
    return eqx.field(converter=_as_float_array, metadata={"unit": unit, "description": description})


# Validity rules: (predicate on a numpy array, what is allowed).
_FINITE = (lambda a: np.isfinite(a), "a finite number")
_POSITIVE = (lambda a: np.isfinite(a) & (a > 0), "a finite number > 0")
_NON_NEGATIVE = (lambda a: np.isfinite(a) & (a >= 0), "a finite number >= 0")
_AT_LEAST_ONE = (lambda a: np.isfinite(a) & (a >= 1), "a finite number >= 1")


class AbstractParams(eqx.Module):
    """Base of the parameter groups: validation, names, units and flat access."""

    group: ClassVar[str]
    _rules: ClassVar[dict[str, tuple]]

    def __check_init__(self):
        for name, (ok, allowed) in self._rules.items():
            value = getattr(self, name)
            if isinstance(value, jax.core.Tracer):
                continue
            array = np.asarray(value, dtype=float)
            bad = ~ok(array)
            if np.any(bad):
                raise ValueError(
                    f"invalid parameter {self.group}.{name} = {first_bad(array, bad)!r}: "
                    f"must be {allowed}"
                )
        self._check_relations()

    def _check_relations(self) -> None:
        """Checks involving several parameters; overridden by groups that have them."""

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """Field names of the group's physical parameters, in declaration order."""
        return tuple(f.name for f in dataclasses.fields(cls) if "unit" in f.metadata)

    @classmethod
    def units(cls) -> dict[str, str]:
        """`{name: unit}` for every parameter of the group."""
        return {f.name: f.metadata["unit"] for f in dataclasses.fields(cls) if "unit" in f.metadata}

    def replace(self, **changes) -> "AbstractParams":
        """A validated copy with some parameters changed (keys are field names of this group)."""
        unknown = sorted(set(changes) - set(self.names()))
        if unknown:
            valid = ", ".join(f"{self.group}.{n}" for n in self.names())
            raise ValueError(
                f"unknown parameter {self.group}.{unknown[0]}: valid names are {valid}"
            )
        return dataclasses.replace(self, **changes)


class VehicleParams(AbstractParams):
    """Lumped masses, stiffnesses and dampings of the Dodge Neon (paper Table 3).

    M1: bumper/front structure, M2: engine and engine cradle, M3: vehicle body (firewall,
    passenger compartment structure), M4: occupant cabin (the "occupant" of the paper).
    """

    group: ClassVar[str] = "vehicle"
    M1: jax.Array = _param("kg", "mass 1: front structure / bumper")
    M2: jax.Array = _param("kg", "mass 2: engine and cradle")
    M3: jax.Array = _param("kg", "mass 3: vehicle body")
    M4: jax.Array = _param("kg", "mass 4: occupant cabin")
    k: jax.Array = _param("N/m", "barrier-M1 (front structure) stiffness")
    k1b: jax.Array = _param("N/m", "M1-M2 stiffness")
    k2b: jax.Array = _param("N/m", "M2-M3 stiffness")
    k3b: jax.Array = _param("N/m", "M3-M4 stiffness")
    c: jax.Array = _param("N s/m", "barrier-M1 (front structure) damping")
    c1b: jax.Array = _param("N s/m", "M1-M2 damping")
    c2b: jax.Array = _param("N s/m", "M2-M3 damping")
    c3b: jax.Array = _param("N s/m", "M3-M4 damping")

    _rules: ClassVar[dict] = {
        **{m: _POSITIVE for m in ("M1", "M2", "M3", "M4")},
        **{s: _NON_NEGATIVE for s in ("k", "k1b", "k2b", "k3b", "c", "c1b", "c2b", "c3b")},
    }

    def __init__(
        self,
        M1=350.0,
        M2=220.0,
        M3=700.0,
        M4=80.0,
        k=48_344.98,
        k1b=1_141_520.38,
        k2b=1_011_727.51,
        k3b=681_806.21,
        c=20_621.11,
        c1b=2_480_317.34,
        c2b=8.58,
        c3b=178.40,
    ):
        self.M1, self.M2, self.M3, self.M4 = M1, M2, M3, M4
        self.k, self.k1b, self.k2b, self.k3b = k, k1b, k2b, k3b
        self.c, self.c1b, self.c2b, self.c3b = c, c1b, c2b, c3b


class MRParams(AbstractParams):
    """Spencer's modified Bouc-Wen model of the MR absorber (paper Table 2, SI units).

    Coefficients depend on the filtered coil voltage u (V): alpha = alpha_a + alpha_b u,
    c0 = c0a + c0b u, c1 = c1a + c1b u; du/dt = -eta (u - V). `voltage_min`/`voltage_max` bound
    the applied voltage V for which the model was identified (0-2.5 V); they are validity limits,
    not physical constants, and are not differentiated. `voltage_max` may be lowered but not
    raised above `VOLTAGE_LIMIT` (2.5 V): beyond it the coefficients are extrapolated.
    """

    group: ClassVar[str] = "mr"
    c0a: jax.Array = _param("N s/m", "viscous damping c0 at 0 V")
    c0b: jax.Array = _param("N s/(m V)", "voltage slope of c0")
    c1a: jax.Array = _param("N s/m", "low-velocity damping c1 at 0 V")
    c1b: jax.Array = _param("N s/(m V)", "voltage slope of c1")
    alpha_a: jax.Array = _param("N/m", "Bouc-Wen scale alpha at 0 V")
    alpha_b: jax.Array = _param("N/(m V)", "voltage slope of alpha")
    k0: jax.Array = _param("N/m", "stiffness at high velocity")
    k1: jax.Array = _param("N/m", "accumulator stiffness")
    x0: jax.Array = _param("m", "initial displacement of the accumulator spring k1")
    gamma: jax.Array = _param("1/m^2", "Bouc-Wen shape parameter gamma")
    beta: jax.Array = _param("1/m^2", "Bouc-Wen shape parameter beta")
    A: jax.Array = _param("1", "Bouc-Wen parameter A")
    n: jax.Array = _param("1", "Bouc-Wen exponent n")
    eta: jax.Array = _param("1/s", "coil (first-order filter) rate")
    voltage_min: float = eqx.field(
        static=True, metadata={"unit": "V", "description": "lowest valid applied voltage"}
    )
    voltage_max: float = eqx.field(
        static=True, metadata={"unit": "V", "description": "highest valid applied voltage"}
    )

    _rules: ClassVar[dict] = {
        **{
            s: _NON_NEGATIVE
            for s in ("c0a", "c0b", "c1a", "c1b", "alpha_a", "alpha_b", "k0", "k1")
        },
        "x0": _FINITE,
        "gamma": _FINITE,
        "beta": _FINITE,
        "A": _FINITE,
        "n": _AT_LEAST_ONE,
        "eta": _POSITIVE,
    }

    def __init__(
        self,
        c0a=110_000.0,
        c0b=114_300.0,
        c1a=8_359_200.0,
        c1b=7_482_900.0,
        alpha_a=46_200.0,
        alpha_b=41_200.0,
        k0=2.0,
        k1=9.7,
        x0=0.0,
        gamma=164.0,
        beta=164.0,
        A=1107.2,
        n=2.0,
        eta=100.0,
        voltage_min=0.0,
        voltage_max=2.5,
    ):
        self.c0a, self.c0b, self.c1a, self.c1b = c0a, c0b, c1a, c1b
        self.alpha_a, self.alpha_b, self.k0, self.k1, self.x0 = alpha_a, alpha_b, k0, k1, x0
        self.gamma, self.beta, self.A, self.n, self.eta = gamma, beta, A, n, eta
        self.voltage_min, self.voltage_max = float(voltage_min), float(voltage_max)

    def _check_relations(self) -> None:
        lo, hi = self.voltage_min, self.voltage_max
        if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 <= lo < hi):
            raise ValueError(
                f"invalid voltage range mr.voltage_min = {lo!r}, mr.voltage_max = {hi!r}: "
                "must be finite with 0 <= voltage_min < voltage_max"
            )
        if hi > VOLTAGE_LIMIT:
            raise ValueError(
                f"mr.voltage_max = {hi!r} V is invalid: must be at most {VOLTAGE_LIMIT:g} V, the "
                "range the MR coefficients were identified for (Yang et al. 2002; it may be "
                "lowered, not raised)"
            )
        if not isinstance(self.c0a, jax.core.Tracer) and not isinstance(self.c1a, jax.core.Tracer):
            total = np.asarray(self.c0a) + np.asarray(self.c1a)
            if np.any(total <= 0):
                raise ValueError(
                    "invalid parameters mr.c0a + mr.c1a = 0: the internal damper node needs "
                    "mr.c0a + mr.c1a > 0"
                )

    def coefficients(self, u):
        """(alpha [N/m], c0 [N s/m], c1 [N s/m]) at filtered coil voltage u [V] (eqs. 14-16)."""
        return (
            self.alpha_a + self.alpha_b * u,
            self.c0a + self.c0b * u,
            self.c1a + self.c1b * u,
        )


class AbsorberParams(AbstractParams):
    """Spring (stage 3) and piston-cylinder with shear plate (stage 4) of one absorber system."""

    group: ClassVar[str] = "absorber"
    k2: jax.Array = _param("N/m", "stage-3 spring stiffness (M2-M3)")
    k3: jax.Array = _param("N/m", "stage-4 piston-cylinder stiffness (M3-M4)")
    c3: jax.Array = _param("N s/m", "stage-4 piston-cylinder damping (M3-M4)")

    _rules: ClassVar[dict] = {"k2": _NON_NEGATIVE, "k3": _NON_NEGATIVE, "c3": _NON_NEGATIVE}

    def __init__(self, k2=50_000.0, k3=50_000.0, c3=75_000.0):
        self.k2, self.k3, self.c3 = k2, k3, c3
