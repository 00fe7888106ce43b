"""The one integration path of the package: diffrax solves of a crash model, batched by vmap.

`solve_peaks` returns the tracked maxima (see `jaxcrash._tracking`) and the final state;
`solve_trajectory` returns the states on a grid of times. Both work on one lane; the public
functions vmap them over the batch. Failures never raise inside the solve: each lane gets a
status code (`jaxcrash._metrics.STATUS_MESSAGES`) and the caller decides.

Default solver: Tsit5 with a PID step-size controller at rtol = 1e-8, atol = 1e-10; chosen by the
convergence study in `benchmarks/convergence.py` (see `benchmarks/CONVERGENCE.md`). The model's
stiff mode (about -2e4 1/s) bounds the explicit step near 1.5e-4 s, so the step count barely
depends on the tolerance and a tight tolerance costs almost nothing.
"""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from diffrax._root_finder import use_stepsize_tol  # private in diffrax 0.7; pinned <0.8

from ._metrics import (
    STATUS_MAX_STEPS,
    STATUS_NON_FINITE,
    STATUS_OK,
    STATUS_SOLVER_FAILED,
    observables,
    total_energy,
)
from ._tracking import PeakTracking, TrackedMaxima, tracked_result


class SolverSettings(eqx.Module):
    """How a crash is integrated.

    - `solver`: a diffrax solver (default `diffrax.Tsit5()`).
    - `rtol`, `atol`: tolerances of the PID step-size controller (atol in SI units of each state).
    - `pcoeff`, `icoeff`: PID coefficients; 0.3/0.4 damp the step-size oscillation of an
      explicit method at its stability limit (fewer rejected steps than pure I-control).
    - `max_steps`: step limit of one solve; a lane that hits it is flagged, not returned as
      silent garbage. About 10,000 steps are needed per simulated second.
    - `adjoint`: how gradients are taken (default: diffrax's recursive checkpointing).
    """

    solver: dfx.AbstractSolver = dfx.Tsit5()
    rtol: float = eqx.field(static=True, default=1e-8)
    atol: float = eqx.field(static=True, default=1e-10)
    pcoeff: float = eqx.field(static=True, default=0.3)
    icoeff: float = eqx.field(static=True, default=0.4)
    max_steps: int = eqx.field(static=True, default=100_000)
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint()

    def controller(self) -> dfx.PIDController:
        return dfx.PIDController(
            rtol=self.rtol, atol=self.atol, pcoeff=self.pcoeff, icoeff=self.icoeff
        )

    def resolved_solver(self) -> dfx.AbstractSolver:
        """The solver, with an implicit solver's Newton tolerances set to the step-size
        controller's (what diffrax does itself for an unwrapped solver)."""
        solver = self.solver
        if isinstance(solver, dfx.AbstractImplicitSolver):
            finder = solver.root_finder
            tols = {"rtol": self.rtol, "atol": self.atol, "norm": optx.rms_norm}
            unset = [k for k in tols if getattr(finder, k) is use_stepsize_tol]
            solver = eqx.tree_at(
                lambda s: [getattr(s.root_finder, k) for k in unset],
                solver,
                [tols[k] for k in unset],
            )
        return solver


DEFAULT_SETTINGS = SolverSettings()


def _vector_field(t, y, args):
    model, voltage = args
    return model.vector_field(t, y, voltage)


def _observe(t, y, args):
    model, voltage = args
    return observables(model, y, voltage)


def _energy(t, y, args):
    model, _ = args
    return total_energy(model, y)


def _status(solution: dfx.Solution, *outputs) -> jax.Array:
    code = jnp.where(
        solution.result == dfx.RESULTS.successful,
        STATUS_OK,
        jnp.where(
            solution.result == dfx.RESULTS.max_steps_reached, STATUS_MAX_STEPS, STATUS_SOLVER_FAILED
        ),
    )
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(o)) for o in jax.tree.leaves(outputs)]))
    return jnp.where((code == STATUS_OK) & ~finite, STATUS_NON_FINITE, code)


def _diffeqsolve(model, speed, voltage, t_end, settings, saveat, solver, preenergised):
    y0 = model.initial_state(speed, voltage, preenergised)
    return dfx.diffeqsolve(
        dfx.ODETerm(_vector_field),
        solver,
        t0=0.0,
        t1=t_end,
        dt0=None,
        y0=y0,
        args=(model, voltage),
        saveat=saveat,
        stepsize_controller=settings.controller(),
        max_steps=settings.max_steps,
        adjoint=settings.adjoint,
        throw=False,
    )


def solve_peaks(
    model, speed, voltage, t_end, settings: SolverSettings, preenergised: bool
) -> tuple[TrackedMaxima, jax.Array, jax.Array, dict]:
    """One lane: (tracked maxima, final state, status, solver statistics)."""
    solver = PeakTracking(settings.resolved_solver(), observe=_observe, invariant=_energy)
    saveat = dfx.SaveAt(t1=True, solver_state=True)
    solution = _diffeqsolve(model, speed, voltage, t_end, settings, saveat, solver, preenergised)
    tracked = tracked_result(solution)
    y_end = solution.ys[-1]
    status = _status(solution, y_end, tracked.value)
    return tracked, y_end, status, _stats(solution)


def solve_trajectory(
    model, speed, voltage, ts, settings: SolverSettings, preenergised: bool
) -> tuple[jax.Array, jax.Array, dict]:
    """One lane: (states at times `ts` (T, state), status, solver statistics)."""
    saveat = dfx.SaveAt(ts=ts)
    solution = _diffeqsolve(
        model, speed, voltage, ts[-1], settings, saveat, settings.solver, preenergised
    )
    return solution.ys, _status(solution, solution.ys), _stats(solution)


def _stats(solution: dfx.Solution) -> dict:
    return {
        "num_steps": solution.stats["num_steps"],
        "num_accepted_steps": solution.stats["num_accepted_steps"],
        "num_rejected_steps": solution.stats["num_rejected_steps"],
    }
