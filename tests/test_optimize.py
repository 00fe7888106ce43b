"""Design optimisation, semi-active control and smooth-peak surrogates.

Oracles: the optimised design is re-simulated through the peak engine (located peaks, a
separate code path from the optimiser's histories); a constant schedule must reproduce the
passive model exactly; gradients with respect to control levels against central differences;
the surrogates' bias against their proven bounds and the Laplace estimate.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._model.control import FeedbackLaw, SemiActiveModel, VoltageSchedule
from jaxcrash._model.surrogates import bias_bound, laplace_bias, smooth_max
from jaxcrash.cli import main
from jaxcrash.studies.optimize import OptimizeConfig, optimize

KMH = 1.0 / 3.6
TIGHT = jc.SolverSettings(rtol=1e-9, atol=1e-11)


def test_smooth_max_bias_bounds_and_laplace_estimate():
    t = jnp.linspace(0.0, 0.3, 3001)
    f = 300.0 * jnp.exp(-0.5 * ((t - 0.1) / 0.01) ** 2)  # one smooth peak, curvature 300/0.01^2
    for temperature in (0.001, 0.003, 0.01):
        for kind in ("logsumexp", "pnorm"):
            bias = float(jnp.max(f) - smooth_max(f, temperature, kind=kind))
            assert 0.0 <= bias <= float(bias_bound(temperature, f.size, 300.0, kind))
        estimate = float(laplace_bias(temperature, 300.0, 300.0 / 0.01**2, 0.3))
        bias = float(jnp.max(f) - smooth_max(f, temperature))
        assert bias == pytest.approx(estimate, rel=0.05)
    batch = jnp.stack([f, 2 * f])  # leading batch axes are kept
    assert smooth_max(batch, 0.01).shape == (2,)
    with pytest.raises(ValueError, match="temperature"):
        smooth_max(f, 0.0)


def test_constant_schedule_is_the_passive_model_and_feedback_is_bounded():
    speed = 56 * KMH
    passive = jc.peaks(jc.ProposedModel(), speed, 1.0)
    scheduled = SemiActiveModel(control=VoltageSchedule((0.0, 0.1), (0.4, 0.4)))
    same = jc.peaks(scheduled, speed, 2.5)  # 0.4 x 2.5 V = 1 V throughout
    np.testing.assert_allclose(same.deceleration_ms2, passive.deceleration_ms2, rtol=1e-9)
    law = FeedbackLaw(bias=0.5, gain_velocity=3.0, gain_stroke=-2.0)
    tr = jc.simulate(SemiActiveModel(control=law), speed, 2.5)
    states = jnp.concatenate([tr.x, tr.v], axis=-1)
    fraction = np.asarray([law.fraction(0.0, y) for y in states[::50]])
    assert np.all((fraction > 0) & (fraction < 1))
    assert np.all(np.asarray(tr.u) <= 2.5 + 1e-9) and np.all(np.asarray(tr.u) >= -1e-9)
    with pytest.raises(ValueError, match=r"control.level_1 = 1.5"):
        VoltageSchedule((0.0, 0.1), (0.5, 1.5))


def test_schedule_gradient_matches_central_differences():
    import equinox as eqx
    import jax

    from jaxcrash._engine.lanes import compile_options

    speed, levels = 56 * KMH, (0.6, 0.3, 0.8)

    def peak(model):
        return jc.peaks(model, speed, 2.5, settings=TIGHT).force_N["mr"]

    model = SemiActiveModel(control=VoltageSchedule((0.0, 0.02, 0.1), levels))
    # Jitted as the engine compiles a small ensemble: a shorter compile (docs/testing.md).
    gradient = eqx.filter_jit(
        eqx.filter_grad(peak), compiler_options=compile_options(jax.devices()[:1])
    )
    grads = gradient(model).control.levels
    for i in range(2):
        h = 1e-3  # the finite differences scatter by +-2.5e-4 relative for h in 1e-5..1e-3
        up = list(levels)
        down = list(levels)
        up[i] += h
        down[i] -= h
        fd = (
            float(peak(model.with_control(VoltageSchedule((0.0, 0.02, 0.1), up))))
            - float(peak(model.with_control(VoltageSchedule((0.0, 0.02, 0.1), down))))
        ) / (2 * h)
        assert float(grads[i]) == pytest.approx(fd, rel=6e-4)
    assert abs(float(grads[0])) > 1.0  # the early level drives the MR force peak


SMALL = {
    "speeds": {"speed_kmh": [48, 72]},
    "n_points": 301,
    "design": {
        "absorber.k2": {"low": 5e3, "high": 5e5},
        "absorber.k3": {"low": 5e3, "high": 5e5},
        "absorber.c3": {"low": 5e3, "high": 5e5},
    },
    "constraints": {"max_crush_m": 1.1, "piston_stroke_m": 0.05},
    "optimizer": {"max_steps": 8, "outer": 2},
}


def test_optimised_design_beats_the_paper_within_the_limits(tmp_path):
    config = OptimizeConfig(SMALL)
    summary = optimize(config, tmp_path)
    assert summary["objective_ratio"] < 0.995 and summary["feasible"]
    for name in ("design.json", "design.md", "convergence.png", "per_speed.png"):
        assert (tmp_path / name).stat().st_size > 200
    # Independent check through the peak engine (located maxima, no histories, no surrogate).
    design = summary["optimised"]
    speeds = jnp.asarray(config.speeds_kmh * KMH)
    paper = jc.peaks(jc.ProposedModel(), speeds, 2.5)
    best = jc.peaks(jc.ProposedModel().with_params(design), speeds, 2.5)
    assert np.mean(best.deceleration_ms2[:, 3]) < np.mean(paper.deceleration_ms2[:, 3])
    assert np.all(np.asarray(best.displacement_m[:, 2]) <= 1.1 * (1 + 1e-3))
    assert json.loads((tmp_path / "design.json").read_text())["gradient_to_forward"] > 1


@pytest.mark.parametrize(
    "change,message",
    [
        ({"objective": "nope"}, "objective 'nope' is invalid"),
        ({"design": {"absorber.k9": {"low": 1, "high": 2}}}, 'design."absorber.k9" is not'),
        ({"design": {"absorber.k2": {"low": 2e5, "high": 1e5}}}, "need low < high"),
        ({"constraints": {"stroke": 1.0}}, "constraints.stroke is invalid"),
        ({"voltage": {"mode": "schedule"}}, "voltage.knots_s is missing"),
        ({"voltage": {"mode": "fixed", "value": 3.0}}, "voltage.value 3.0 is invalid"),
    ],
)
def test_config_errors_are_one_line(tmp_path, capsys, change, message):
    raw = {**SMALL, **change}
    path = tmp_path / "bad.toml"
    path.write_text(_toml(raw))
    assert main(["optimize", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err


def _toml(raw: dict) -> str:
    """A minimal TOML writer for the test configs (scalars, lists, nested tables)."""
    lines, tables = [], []
    for key, value in raw.items():
        if isinstance(value, dict):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {json.dumps(value)}")
    for key, table in tables:
        sub = {k: v for k, v in table.items() if isinstance(v, dict)}
        lines.append(f"[{key}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items() if not isinstance(v, dict)]
        for name, spec in sub.items():
            lines.append(f'[{key}."{name}"]')
            lines += [f"{k} = {json.dumps(v)}" for k, v in spec.items()]
    return "\n".join(lines) + "\n"
