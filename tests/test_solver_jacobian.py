"""The solver's per-lane Jacobian (`jaxcrash._engine.imex.lane_jacobian`) against a dense
forward-mode Jacobian of each lane's vector field (`jax.jacfwd`), with the state as one array
and as a tuple of its rows (`by_rows`, the engine's default)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._engine.ensemble import jacobian_pattern
from jaxcrash._engine.imex import lane_jacobian
from jaxcrash._engine.lanes import lane_vector_field, vector_field

LANES = 6

MODELS = {
    "base": lambda: jc.BaseModel(),
    "proposed": lambda: jc.ProposedModel(),
    "semi-active": lambda: jc.SemiActiveModel(control=jc.FeedbackLaw(0.3, 2.0, 5.0)),
}


def _ensemble(model):
    """A random (state, N) ensemble near a mid-crash state, and the lanes' voltages."""
    rng = np.random.default_rng(1)
    y = rng.normal(scale=0.3, size=(model.state_size, LANES))
    y[4:8] += 10.0  # velocities of a 36 km/h crash [m/s]
    voltage = rng.uniform(0.0, 2.5, size=LANES)
    return jnp.asarray(y), jnp.asarray(voltage)


@pytest.mark.parametrize("name", sorted(MODELS))
@pytest.mark.parametrize("by_rows", [False, True])
def test_lane_jacobian_matches_dense_jacfwd(name, by_rows):
    model = MODELS[name]()
    pattern = jacobian_pattern(type(model), type(getattr(model, "control", None)))
    y, voltage = _ensemble(model)
    t = jnp.asarray(0.01)

    def fn(state):
        return vector_field(t, state, (model, voltage))

    colours = pattern.colours + pattern.constant_colours
    entries = jax.jit(lambda yy: lane_jacobian(fn, yy, pattern, colours, by_rows=by_rows))(y)

    n = pattern.n
    for lane in range(LANES):
        v = voltage[lane]
        dense = jax.jacfwd(lambda yy, v=v: lane_vector_field(model, t, yy, v))(y[:, lane])
        dense = np.asarray(dense)[:n, :n]
        got = np.zeros((n, n))
        for (i, j), value in entries.items():
            got[i, j] = value[lane]
        scale = np.max(np.abs(dense), axis=0, keepdims=True) + 1e-30  # per column
        np.testing.assert_array_less(np.abs(got - dense) / scale, 1e-12)
        # every entry the pattern leaves out is a structural zero
        assert np.all(dense[~np.asarray(pattern.nonzero)] == 0)


def test_vector_field_on_rows_matches_array():
    """The ensemble's vector field on a tuple of rows gives the rows of its array result."""
    model = jc.ProposedModel()
    y, voltage = _ensemble(model)
    whole = vector_field(0.01, y, (model, voltage))
    rows = vector_field(0.01, tuple(jnp.unstack(y)), (model, voltage))
    assert isinstance(rows, tuple) and len(rows) == y.shape[0]
    np.testing.assert_array_equal(np.stack(rows), np.asarray(whole))
