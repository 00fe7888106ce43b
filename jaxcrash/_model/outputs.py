"""Peak metrics of a crash (the spec's Outputs section) and the observables they come from.

The observables tracked along the solve are, in this order: x1..x4 [m], deceleration of M1..M4
[m/s^2], +F and -F of every stage of the model [N] (so that the peak of |F| is the larger of the
two), and, for the proposed model, the paper's MR energy [J]. `jaxcrash._engine.tracking`
locates their maxima inside the solver steps (into a `TrackedMaxima`); this module names and
packages them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcrash._model.models import AbstractCrashModel, ProposedModel, state_rows

STATUS_OK = 0
STATUS_MAX_STEPS = 1
STATUS_SOLVER_FAILED = 2
STATUS_NON_FINITE = 3
STATUS_MESSAGES = {
    STATUS_OK: "ok",
    STATUS_MAX_STEPS: "the solver reached its step limit before t_end",
    STATUS_SOLVER_FAILED: "the solver failed (step size collapsed or a nonlinear solve diverged)",
    STATUS_NON_FINITE: "the solution became non-finite",
}


# The cubics a peak is located on inside a step (`jaxcrash._engine.tracking`).
INTERPOLATIONS = ("hermite", "dense")


class TrackedMaxima(eqx.Module):
    """State of the running maxima of the observables (`jaxcrash._engine.tracking.PeakTracking`).

    - `previous`, `previous_rate`: observables q and dq/dt at the end of the last accepted step
      (with `interpolation="dense"`, dq/dt of the last step's cubic; not used again).
    - `value`, `time`: largest q over [t0, t] and when it occurred [s].
    - `invariant_start`: the invariant at t0; `invariant_drift`: largest |I(t) - I(t0)|.
    """

    previous: jax.Array
    previous_rate: jax.Array
    value: jax.Array
    time: jax.Array
    invariant_start: jax.Array
    invariant_drift: jax.Array


STAGE_ORDER = ProposedModel.stage_names  # every stage; the base model has the first only


def observables(model: AbstractCrashModel, y, voltage) -> jax.Array:
    """The tracked observables of one state, as one 1-D array (layout in the module doc)."""
    forces = model.stage_forces(y, voltage)
    parts = [jnp.stack(state_rows(y)[:4]), -model.accelerations(y, voltage)]
    for name in model.stage_names:
        parts.append(jnp.stack([forces[name], -forces[name]]))
    if isinstance(model, ProposedModel):
        parts.append(model.mr_energy_paper(y)[None])
    return jnp.concatenate(parts)


def total_energy(model: AbstractCrashModel, y) -> jax.Array:
    """Kinetic energy plus the energy absorbed by every element [J]: constant in exact physics."""
    return model.kinetic_energy(y) + sum(model.element_energies(y).values())


class Peaks(eqx.Module):
    """Peak metrics of one crash, or of a batch (every field then has a leading batch axis).

    - `displacement_m` (..., 4) [m], `displacement_time_s` (..., 4) [s]: max of x_i and when.
    - `deceleration_ms2` (..., 4) [m/s^2], `deceleration_time_s` (..., 4) [s]: max of -a_i and
      when (M1's is at t = 0).
    - `force_N`: `{stage: (...)}` [N], peak |F| of each stage of ONE absorber system: `bumper`
      (both models), `mr`, `spring`, `piston` (proposed model).
    - `force_time_s`: `{stage: (...)}` [s], when each of those peaks occurs.
    - `mr_energy_paper_J` (...) [J]: max over t of the integral of F_MR dx2 (the paper's
      Table 8 quantity); None for the base model.
    - `mr_work_J` (...) [J]: net work done on one MR absorber over [0, t_end]; None for the base.
    - `energy_balance_residual` (...): largest |energy balance error| over [0, t_end] relative
      to the initial kinetic energy.
    - `status` (...) int: 0 = ok, otherwise a code of `STATUS_MESSAGES`; failed lanes hold NaN.
    """

    displacement_m: jax.Array
    displacement_time_s: jax.Array
    deceleration_ms2: jax.Array
    deceleration_time_s: jax.Array
    force_N: dict[str, jax.Array]
    force_time_s: dict[str, jax.Array]
    mr_energy_paper_J: jax.Array | None
    mr_work_J: jax.Array | None
    energy_balance_residual: jax.Array
    status: jax.Array

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.status.shape)

    def to_dict(self) -> dict:
        """Plain Python floats and lists under the spec's names (None fields are left out)."""

        def plain(a):
            return np.asarray(a).tolist()

        out = {
            "displacement_m": plain(self.displacement_m),
            "displacement_time_s": plain(self.displacement_time_s),
            "deceleration_ms2": plain(self.deceleration_ms2),
            "deceleration_time_s": plain(self.deceleration_time_s),
            "force_N": {k: plain(self.force_N[k]) for k in STAGE_ORDER if k in self.force_N},
            "force_time_s": {
                k: plain(self.force_time_s[k]) for k in STAGE_ORDER if k in self.force_time_s
            },
        }
        if self.mr_energy_paper_J is not None:
            out["mr_energy_paper_J"] = plain(self.mr_energy_paper_J)
            out["mr_work_J"] = plain(self.mr_work_J)
        out["energy_balance_residual"] = plain(self.energy_balance_residual)
        out["status"] = plain(self.status)
        return out


def peaks_from_tracking(model, tracked, y_end, status) -> Peaks:
    """Assemble `Peaks` for one lane from the tracked maxima and the final state `y_end`."""
    value, time = tracked.value, tracked.time
    n_stages = len(model.stage_names)
    force_values = value[8 : 8 + 2 * n_stages].reshape(n_stages, 2)
    force_times = time[8 : 8 + 2 * n_stages].reshape(n_stages, 2)
    force = {name: jnp.max(force_values[i]) for i, name in enumerate(model.stage_names)}
    force_time = {  # the time of the larger of the peaks of +F and -F
        name: jnp.where(force_values[i, 0] >= force_values[i, 1], *force_times[i])
        for i, name in enumerate(model.stage_names)
    }
    if isinstance(model, ProposedModel):
        mr_energy_paper = value[8 + 2 * n_stages]
        mr_work = model.mr_work(y_end)
    else:
        mr_energy_paper = mr_work = None
    ke0 = tracked.invariant_start
    peaks = Peaks(
        displacement_m=value[:4],
        displacement_time_s=time[:4],
        deceleration_ms2=value[4:8],
        deceleration_time_s=time[4:8],
        force_N=force,
        force_time_s=force_time,
        mr_energy_paper_J=mr_energy_paper,
        mr_work_J=mr_work,
        energy_balance_residual=tracked.invariant_drift / ke0,
        status=status,
    )
    return mask_failed(peaks, status)


def mask_failed(tree, status):
    """Replace every floating leaf of a failed lane by NaN (the status says why)."""
    failed = status != STATUS_OK

    def mask(leaf):
        if eqx.is_inexact_array(leaf):
            return jnp.where(failed, jnp.nan, leaf)
        return leaf

    return jax.tree.map(mask, tree)
