"""The engine's adjoint (`jaxcrash.StoredStepsAdjoint`): reverse-mode derivatives of
peak solves through the stored accepted steps, against diffrax's recursive checkpointing of
the same discrete steps, against central finite differences, and its limits."""

from __future__ import annotations

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._engine.lanes import compile_options
from jaxcrash._model.outputs import STATUS_MAX_STEPS

KMH = 1.0 / 3.6
SPEEDS = jnp.array([20.0, 56.0, 100.0]) * KMH
VOLTAGES = jnp.array([2.5, 0.0, 1.2])
CHECKPOINTED = jc.SolverSettings(adjoint=dfx.RecursiveCheckpointAdjoint())
# The adjoint takes ensembles of 1,024 lanes and more by default; these tests use 3.
STORED = jc.SolverSettings(adjoint=jc.StoredStepsAdjoint(from_lanes=1))
PEAK_FIELDS = ("deceleration_ms2", "displacement_m", "force_N", "mr_work_J", "mr_energy_paper_J")
TIME_FIELDS = ("deceleration_time_s", "displacement_time_s", "force_time_s")


def _jit(fn):
    """`fn` jitted as the engine compiles a small ensemble (its gradient programs here are
    of 3 lanes): a shorter compile, the same arithmetic, rounding aside."""
    return eqx.filter_jit(fn, compiler_options=compile_options(jax.devices()[:1]))


def _weighted_outputs(result, weights):
    """One scalar from every differentiable output of `peaks` (fixed random weights)."""
    terms = jax.tree.map(
        lambda w, x: jnp.sum(w * x), weights, {f: getattr(result, f) for f in weights}
    )
    return sum(jax.tree.leaves(terms))


def _gradient(model, settings, weights, speeds=SPEEDS, voltages=VOLTAGES):
    def value(m):
        return _weighted_outputs(jc.peaks(m, speeds, voltages, settings=settings), weights)

    return _jit(eqx.filter_grad(value))(model)


def _weights(model, fields):
    rng = np.random.default_rng(3)
    result = jc.peaks(model, SPEEDS, VOLTAGES)

    def weight(x):
        return rng.uniform(0.5, 1.5, np.shape(x)) / np.maximum(np.abs(np.asarray(x)), 1e-3)

    present = {f: getattr(result, f) for f in fields if getattr(result, f) is not None}
    return jax.tree.map(weight, present)


@pytest.mark.parametrize("model", [jc.BaseModel(), jc.ProposedModel()], ids=lambda m: m.name)
def test_gradients_agree_with_recursive_checkpointing(model):
    # Every differentiable output: the peaks, their times, the final energies and the energy
    # balance (the invariant's largest drift).
    weights = _weights(model, PEAK_FIELDS + TIME_FIELDS + ("energy_balance_residual",))
    stored = _gradient(model, STORED, weights)
    checkpointed = _gradient(model, CHECKPOINTED, weights)
    a, b = stored.params(), checkpointed.params()
    scale = max(abs(v) for v in b.values())
    assert scale > 0
    for name in b:
        assert abs(a[name] - b[name]) <= 1e-6 * abs(b[name]) + 1e-9 * scale, (
            name,
            a[name],
            b[name],
        )


def test_gradient_matches_central_differences_over_a_batch():
    model = jc.ProposedModel()
    settings = jc.SolverSettings(rtol=1e-9, atol=1e-11, adjoint=STORED.adjoint)

    def mean_peak(m):
        return jnp.mean(jc.peaks(m, SPEEDS, VOLTAGES, settings=settings).deceleration_ms2[:, 3])

    grad = _jit(eqx.filter_grad(mean_peak))(model).params()
    for name in ("vehicle.M4", "absorber.c3", "mr.c1b"):
        value = float(model.params()[name])
        h = 1e-5 * value
        plus = float(mean_peak(model.with_params({name: value + h})))
        minus = float(mean_peak(model.with_params({name: value - h})))
        fd = (plus - minus) / (2 * h)
        assert grad[name] == pytest.approx(fd, rel=3e-4), name


def _gradient_program(fn, model, settings) -> str:
    """The traced program (jaxpr) of the gradient of `fn(model, settings)`."""
    return str(eqx.filter_make_jaxpr(eqx.filter_grad(lambda m: fn(m, settings)))(model)[0])


def test_other_solves_fall_back_to_recursive_checkpointing():
    # A saved history (`simulate`) is not a peak solve, and by default a small ensemble is
    # not taken either: the adjoint hands both to diffrax's recursive checkpointing, so the
    # settings trace the same gradient program (and so give the same derivative to the last
    # bit), while a solve the adjoint takes traces another.
    model = jc.ProposedModel()
    ts = jnp.linspace(0.0, 0.05, 11)

    def final_crush(m, settings):
        return jnp.sum(jc.simulate(m, SPEEDS, VOLTAGES, times=ts, settings=settings).x[:, -1, 3])

    def mean_peak(m, settings):
        return jnp.mean(jc.peaks(m, SPEEDS, VOLTAGES, settings=settings).deceleration_ms2)

    checkpointed = _gradient_program(mean_peak, model, CHECKPOINTED)
    assert _gradient_program(mean_peak, model, jc.SolverSettings()) == checkpointed
    assert _gradient_program(mean_peak, model, STORED) != checkpointed
    assert _gradient_program(final_crush, model, STORED) == _gradient_program(
        final_crush, model, CHECKPOINTED
    )


def test_a_differentiated_solve_past_its_stored_steps_is_flagged():
    model = jc.ProposedModel()
    settings = jc.SolverSettings(adjoint=jc.StoredStepsAdjoint(max_stored_steps=30, from_lanes=1))
    assert np.all(np.asarray(jc.peaks(model, SPEEDS, VOLTAGES, settings=settings).status) == 0)

    def status(m):
        result = jc.peaks(m, SPEEDS, VOLTAGES, settings=settings)
        return jnp.sum(result.deceleration_ms2), result.status

    with pytest.warns(RuntimeWarning, match="step limit"):
        (_, flagged), _ = jax.vjp(status, model)
    assert np.all(np.asarray(flagged) == STATUS_MAX_STEPS)


def test_bad_settings_are_one_clear_error():
    with pytest.raises(
        ValueError, match=r"^max_stored_steps 0 is invalid: must be an integer >= 1$"
    ):
        jc.StoredStepsAdjoint(max_stored_steps=0)
    with pytest.raises(ValueError, match=r"^from_lanes 2.5 is invalid: must be an integer >= 1$"):
        jc.StoredStepsAdjoint(from_lanes=2.5)


def test_recomputing_the_model_and_several_ensembles_give_the_same_gradient():
    # The backward pass with the model recomputed (the default from 2,048 lanes on), over a
    # batch cut into two ensembles, against recursive checkpointing of the same ensembles.
    model = jc.ProposedModel()
    weights = _weights(model, PEAK_FIELDS)
    recomputed = jc.SolverSettings(
        chunk_size=2, adjoint=jc.StoredStepsAdjoint(recompute_model=True, from_lanes=1)
    )
    a = _gradient(model, recomputed, weights).params()
    b = _gradient(model, jc.SolverSettings(chunk_size=2, adjoint=CHECKPOINTED.adjoint), weights)
    b = b.params()
    scale = max(abs(v) for v in b.values())
    for name in b:
        assert abs(a[name] - b[name]) <= 1e-6 * abs(b[name]) + 1e-9 * scale, name
