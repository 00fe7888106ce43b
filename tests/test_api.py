"""simulate/peaks: batching, jit, energy balance, gradients, failures and bad input."""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcrash as jc
from jaxcrash._engine.lanes import compile_options

KMH = 1 / 3.6


def _jit(fn):
    """`fn` jitted as the engine compiles a small ensemble (the gradient programs here are of a
    few lanes): a shorter compile, the same arithmetic, rounding aside."""
    return eqx.filter_jit(fn, compiler_options=compile_options(jax.devices()[:1]))


def _close(a, b, rtol=1e-12):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=1e-12)


def _agree(lane, one):
    """A lane of a batch and the same scenario alone share no step sizes (a batch is one
    ensemble with common steps), so they agree to the solver's accuracy, not bit for bit."""
    for name in ("displacement_m", "deceleration_ms2", "mr_energy_paper_J", "mr_work_J"):
        a, b = getattr(lane, name), getattr(one, name)
        if a is not None:
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4)
    for stage in one.force_N:
        np.testing.assert_allclose(lane.force_N[stage], one.force_N[stage], rtol=1e-4)
    for name in ("displacement_time_s", "deceleration_time_s"):
        np.testing.assert_allclose(getattr(lane, name), getattr(one, name), atol=5e-4)
    assert int(lane.status) == int(one.status) == 0


def test_batch_equals_one_by_one():
    model = jc.ProposedModel()
    speeds = np.array([25.0, 56.0, 90.0]) * KMH
    voltages = np.array([0.0, 1.2, 2.5])
    batch = jc.peaks(model, speeds, voltages)
    assert batch.displacement_m.shape == (3, 4) and batch.status.shape == (3,)
    for i in range(3):
        one = jc.peaks(model, speeds[i], voltages[i])
        _agree(jax.tree.map(lambda a: a[i], batch), one)


def test_batched_parameters_equal_one_by_one():
    c3 = np.array([30_000.0, 75_000.0])
    model = jc.ProposedModel().with_params({"absorber.c3": c3})
    batch = jc.peaks(model, 56 * KMH, 2.5)
    assert batch.deceleration_ms2.shape == (2, 4)
    for i in range(2):
        one = jc.peaks(jc.ProposedModel().with_params({"absorber.c3": c3[i]}), 56 * KMH, 2.5)
        _agree(jax.tree.map(lambda a: a[i], batch), one)


def test_simulate_batch_shapes_and_one_by_one():
    model = jc.ProposedModel()
    speeds = np.array([35.0, 85.0]) * KMH
    batch = jc.simulate(model, speeds, 2.5, n_points=51)
    assert batch.x.shape == (2, 51, 4) and batch.t.shape == (2, 51)
    assert batch.force_N["mr"].shape == (2, 51)
    one = jc.simulate(model, speeds[1], 2.5, n_points=51)
    np.testing.assert_allclose(batch.x[1], one.x, rtol=1e-5, atol=1e-7)


def test_mismatched_batch_shapes_raise():
    with pytest.raises(ValueError, match="batch shapes"):
        jc.peaks(jc.ProposedModel(), np.array([10.0, 20.0]), np.array([0.0, 1.0, 2.0]))


def test_jit_and_no_jit_agree():
    model = jc.BaseModel()
    jitted = jax.jit(lambda s: jc.peaks(model, s, 0.0, t_end=0.002))(10.0)
    with jax.disable_jit():
        eager = jc.peaks(model, 10.0, 0.0, t_end=0.002)
    _close(jitted, eager, rtol=1e-9)


@pytest.mark.parametrize("model", [jc.BaseModel(), jc.ProposedModel()], ids=["base", "proposed"])
def test_energy_balance(model):
    """The energy balance closes to the integration error: a few 1e-6 of the initial kinetic
    energy at the default tolerances, and 100 times better at 100 times tighter ones."""
    speeds = np.array([20.0, 56.0, 100.0]) * KMH
    p = jc.peaks(model, speeds, 2.5)
    assert np.all(np.asarray(p.energy_balance_residual) < 5e-6)
    tight = jc.SolverSettings(rtol=1e-8, atol=1e-10)
    p = jc.peaks(model, speeds, 2.5, settings=tight)
    assert np.all(np.asarray(p.energy_balance_residual) < 5e-8)
    traj = jc.simulate(model, speeds, 2.5, n_points=301)
    assert np.all(np.asarray(traj.energy_balance_residual) < 5e-6)
    ke0 = 0.5 * np.sum(np.asarray(model.masses())) * np.asarray(speeds) ** 2
    np.testing.assert_allclose(traj.initial_kinetic_energy_J, ke0, rtol=1e-14)


def test_peak_fields_and_to_dict_keys():
    d = jc.peaks(jc.ProposedModel(), 35 * KMH, 2.5).to_dict()
    assert list(d) == [
        "displacement_m",
        "displacement_time_s",
        "deceleration_ms2",
        "deceleration_time_s",
        "force_N",
        "force_time_s",
        "mr_energy_paper_J",
        "mr_work_J",
        "energy_balance_residual",
        "status",
    ]
    assert list(d["force_N"]) == ["bumper", "mr", "spring", "piston"]
    assert all(isinstance(x, float) for x in d["displacement_m"]) and len(d["displacement_m"]) == 4
    assert isinstance(d["mr_energy_paper_J"], float) and d["status"] == 0
    assert d["deceleration_time_s"][0] == 0.0  # M1's peak deceleration is at impact
    base = jc.peaks(jc.BaseModel(), 35 * KMH).to_dict()
    assert list(base["force_N"]) == ["bumper"] and "mr_energy_paper_J" not in base


def test_preenergised_starts_the_coil_at_the_applied_voltage():
    model = jc.ProposedModel()
    cold = jc.simulate(model, 35 * KMH, 2.5, n_points=11)
    warm = jc.simulate(model, 35 * KMH, 2.5, n_points=11, preenergised=True)
    assert float(cold.u[0]) == 0.0 and float(warm.u[0]) == 2.5
    np.testing.assert_allclose(warm.u, 2.5, rtol=1e-12)
    # u(t) = V (1 - exp(-eta t)) has a closed form
    np.testing.assert_allclose(cold.u, 2.5 * (1 - np.exp(-100.0 * cold.t)), rtol=1e-6, atol=1e-9)
    assert float(jc.peaks(model, 35 * KMH, 2.5, preenergised=True).force_N["mr"]) != float(
        jc.peaks(model, 35 * KMH, 2.5).force_N["mr"]
    )


METRICS = {
    "deceleration_M4": lambda p: p.deceleration_ms2[3],
    "displacement_M4": lambda p: p.displacement_m[3],
    "force_mr": lambda p: p.force_N["mr"],
    "mr_energy_paper": lambda p: p.mr_energy_paper_J,
}


@pytest.mark.parametrize("interpolation", ["hermite", "dense"])
def test_gradients_match_finite_differences(interpolation):
    """Reverse-mode gradients of hard peaks (the derivative at the located maximum) against
    central finite differences of the simulator, for parameters of every group and the speed,
    with either peak cubic."""
    model, speed = jc.ProposedModel(), 56 * KMH

    # Tight tolerances: the finite differences need the simulator smooth to ~1e-9.
    settings = jc.SolverSettings(rtol=1e-9, atol=1e-11, peak_interpolation=interpolation)

    def metrics(m, s):
        p = jc.peaks(m, s, 2.5, settings=settings)
        return jnp.stack([fn(p) for fn in METRICS.values()])

    jacobian = _jit(eqx.filter_jacrev(lambda ms: metrics(*ms)))
    grad_model, grad_speed = jacobian((model, jnp.asarray(speed)))
    cases = [
        ("absorber.c3", 75_000.0),
        ("vehicle.M4", 80.0),
        ("mr.c1b", 7_482_900.0),
        ("speed", speed),
    ]
    for name, value in cases:
        h = value * 1e-5
        if name == "speed":
            plus, minus = metrics(model, value + h), metrics(model, value - h)
            ad = grad_speed
        else:
            plus = metrics(model.with_params({name: value + h}), speed)
            minus = metrics(model.with_params({name: value - h}), speed)
            group, field = name.split(".")
            ad = getattr(getattr(grad_model, group), field)
        fd = (plus - minus) / (2 * h)
        scale = np.abs(np.asarray(plus + minus)) / 2 / value  # metric / parameter
        for i, metric in enumerate(METRICS):
            # relative to the derivative, or to the metric's own scale where the metric hardly
            # depends on the parameter (elasticity below 1e-6: the differences are noise there)
            bound = 2e-4 * abs(float(fd[i])) + 1e-6 * scale[i]
            assert abs(float(ad[i]) - float(fd[i])) <= bound, (
                metric,
                name,
                float(ad[i]),
                float(fd[i]),
            )


def test_gradient_of_a_batch_on_several_devices():
    """A batch gradient where the forward pass alone would be split across the host devices
    (the suite runs with one per core): equal to the mean of the single-lane gradients, since
    one-lane ensembles make the lanes independent."""
    speeds = jnp.array([35.0, 56.0, 85.0]) * KMH
    settings = jc.SolverSettings(chunk_size=1)

    def mean_peak(m, s):
        return jnp.mean(jc.peaks(m, s, 2.5, settings=settings).deceleration_ms2[..., 3])

    model = jc.ProposedModel()
    batch = eqx.filter_grad(mean_peak)(model, speeds)
    singles = [eqx.filter_grad(mean_peak)(model, s) for s in speeds]
    for name in ("absorber.c3", "vehicle.M4", "mr.c1b"):
        group, field = name.split(".")
        got = getattr(getattr(batch, group), field)
        want = np.mean([getattr(getattr(g, group), field) for g in singles])
        np.testing.assert_allclose(got, want, rtol=1e-9, err_msg=name)


def test_failing_lane_is_flagged_and_the_rest_survive():
    gain = jnp.array([1107.2, 1e200, 1107.2])  # lane 1's Bouc-Wen variable overflows
    model = jc.ProposedModel().with_params({"mr.A": gain})
    settings = jc.SolverSettings(max_steps=5000)
    with pytest.warns(RuntimeWarning, match="1 of 3 lanes failed"):
        p = jc.peaks(model, 35 * KMH, 2.5, settings=settings)
    assert p.status.tolist() == [0, 3, 0]
    assert np.all(np.isnan(p.displacement_m[1])) and np.all(np.isfinite(p.displacement_m[0]))
    good = jc.peaks(jc.ProposedModel(), 35 * KMH, 2.5, settings=settings)
    _agree(jax.tree.map(lambda a: a[2], p), good)
    with pytest.raises(jc.SimulationError, match="1 of 3 lanes"):
        jc.peaks(model, 35 * KMH, 2.5, settings=settings, raise_on_failure=True)


def test_single_failure_raises():
    with pytest.raises(jc.SimulationError, match="step limit"):
        jc.peaks(jc.ProposedModel(), 35 * KMH, 2.5, settings=jc.SolverSettings(max_steps=50))
    with pytest.raises(jc.SimulationError, match="step limit"):
        jc.simulate(jc.BaseModel(), 35 * KMH, settings=jc.SolverSettings(max_steps=50))


def test_non_finite_solution_is_never_silent():
    """A barrier stiffness at the edge of float64 overflows the first step (a speed that
    would do it is refused before the solve: `test_bad_inputs_raise_value_error`)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(jc.SimulationError, match="non-finite"):
            jc.peaks(jc.BaseModel().with_params({"vehicle.k": 1e308}), 10.0, 0.0)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(speed=0.0), "speed 0.0 m/s is invalid"),
        (dict(speed=-3.0), "speed -3.0 m/s is invalid"),
        (dict(speed=float("nan")), "speed nan m/s is invalid"),
        (dict(speed="fast"), "speed 'fast' is not a number"),
        (dict(speed=np.array([10.0, -1.0])), "speed -1.0 m/s is invalid"),
        (dict(voltage=3.0), r"voltage 3.0 V is invalid: must be within 0-2.5 V"),
        (dict(voltage=-0.1), r"voltage -0.1 V is invalid"),
        (dict(voltage=float("nan")), r"voltage nan V is invalid"),
        (dict(t_end=0.0), "t_end 0.0 s is invalid"),
        (dict(t_end=-1.0), "t_end -1.0 s is invalid"),
        (dict(t_end="x"), "t_end 'x' is not a number"),
    ],
)
def test_bad_inputs_raise_value_error(kwargs, match):
    args = dict(speed=10.0, voltage=1.0, t_end=0.3) | kwargs
    for fn in (jc.peaks, jc.simulate):
        with pytest.raises(ValueError, match=match):
            fn(jc.ProposedModel(), args["speed"], args["voltage"], t_end=args["t_end"])


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(chunk_size=0), "chunk_size 0 is invalid: must be an integer >= 1"),
        (dict(rtol=-1e-6), r"rtol -1e-06 is invalid: must be finite and > 0"),
        (dict(deceleration_tolerance=0.0), "deceleration_tolerance 0.0 is invalid"),
        (
            dict(peak_interpolation="quintic"),
            "peak_interpolation 'quintic' is invalid: allowed are 'hermite', 'dense'",
        ),
    ],
)
def test_bad_solver_settings_raise_value_error(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jc.SolverSettings(**kwargs)


def test_bad_model_and_n_points():
    with pytest.raises(ValueError, match="model"):
        jc.peaks("proposed", 10.0, 1.0)
    with pytest.raises(ValueError, match="n_points"):
        jc.simulate(jc.BaseModel(), 10.0, n_points=1)


def test_base_model_ignores_voltage():
    a = jc.peaks(jc.BaseModel(), 10.0, 0.0)
    b = jc.peaks(jc.BaseModel(), 10.0, 7.0)
    _close(a, b)


def test_an_implicit_solver_can_be_selected():
    import diffrax as dfx

    settings = jc.SolverSettings(solver=dfx.Kvaerno5(), rtol=1e-7, atol=1e-9)
    implicit = jc.peaks(jc.BaseModel(), 35 * KMH, t_end=0.05, settings=settings)
    default = jc.peaks(jc.BaseModel(), 35 * KMH, t_end=0.05)
    np.testing.assert_allclose(implicit.displacement_m, default.displacement_m, rtol=1e-5)
    np.testing.assert_allclose(implicit.deceleration_ms2, default.deceleration_ms2, rtol=1e-4)


def test_chunk_layout_is_balanced_and_explicit_sizes_are_kept():
    from jaxcrash._engine.solve import chunk_layout

    assert chunk_layout(20_000, None, 2) == (3_334, 2)  # 6 equal ensembles, 3 per device
    assert chunk_layout(20_000, None, 1) == (4_000, 1)
    assert chunk_layout(1, None, 2) == (1, 1)
    assert chunk_layout(5, 2, 4) == (2, 3)  # explicit size: 3 ensembles, one device each


def test_automatic_ensembles_group_similar_lanes_and_keep_the_order(monkeypatch):
    """Automatic ensembles take the lanes sorted by voltage (then speed); results come back in
    the caller's order."""
    from jaxcrash._engine import solve as _solve

    model = jc.ProposedModel()
    speeds = np.array([90.0, 25.0, 56.0, 40.0, 70.0]) * KMH
    volts = np.array([2.5, 0.0, 1.2, 2.4, 0.1])
    monkeypatch.setattr(_solve, "MAX_AUTO_CHUNK", 2)  # 3 ensembles: {0.0, 0.1} {1.2, 2.4} {2.5}
    batch = jc.peaks(model, speeds, volts)
    for i in range(5):
        one = jc.peaks(model, speeds[i], volts[i])
        np.testing.assert_allclose(batch.deceleration_ms2[i], one.deceleration_ms2, rtol=1e-4)
        np.testing.assert_allclose(batch.force_N["mr"][i], one.force_N["mr"], rtol=1e-4)
    order = _solve._similarity_order((speeds, volts), 5)
    np.testing.assert_array_equal(order, [1, 4, 2, 3, 0])
    # Traced model, concrete scenarios: the same sorted ensembles, on one device, gathered
    # back by jax instead of written into host arrays (compiled differently, so equal to the
    # tolerances, not bit for bit; a lane out of place would be off by far more).
    traced = eqx.filter_jit(lambda m: jc.peaks(m, speeds, volts))(model)
    for field in ("displacement_m", "deceleration_ms2", "force_N"):
        _close(getattr(traced, field), getattr(batch, field), rtol=1e-4)


def test_ensembles_are_independent_and_padding_changes_nothing():
    """With an explicit chunk_size the lanes [2k, 2k + 2) form one ensemble whatever the batch;
    the last, short ensemble is padded with copies of its lane, which changes no step."""
    model = jc.ProposedModel()
    speeds = np.array([25.0, 40.0, 56.0, 70.0, 90.0]) * KMH
    volts = np.array([0.0, 0.6, 1.2, 1.9, 2.5])
    settings = jc.SolverSettings(chunk_size=2)
    chunked = jc.peaks(model, speeds, volts, settings=settings)
    pair = jc.peaks(model, speeds[2:4], volts[2:4], settings=settings)
    last = jc.peaks(model, speeds[4], volts[4], settings=settings)

    # Equal up to rounding (differently shaped arrays vectorise differently); a different
    # ensemble would differ at the 1e-7 level of the tolerances. The times of flat maxima
    # amplify rounding to about its square root.
    def split(p):
        times = (p.displacement_time_s, p.deceleration_time_s)
        values = eqx.tree_at(lambda q: (q.displacement_time_s, q.deceleration_time_s), p, (0, 0))
        return values, times

    for got, expected in (
        (jax.tree.map(lambda a: a[2:4], chunked), pair),
        (jax.tree.map(lambda a: a[4], chunked), last),
    ):
        (got_values, got_times), (exp_values, exp_times) = split(got), split(expected)
        _close(got_values, exp_values, rtol=1e-9)
        _close(got_times, exp_times, rtol=1e-6)


def test_a_short_last_group_of_ensembles_runs_on_every_device(monkeypatch):
    """Where the last group of ensembles has fewer than there are devices, its last ensemble is
    repeated on the idle devices: every group runs the program compiled for all of them
    (fewer devices would compile another), and the repeats are left out of the results."""
    from jaxcrash._engine import solve as _solve

    n = len(jax.local_devices())
    if n < 2:
        pytest.skip("needs several host devices (the suite asks for one per core)")
    runs = []
    make_runner = _solve._chunk_runner

    def recording_runner(size, devices, traced):
        run = make_runner(size, devices, traced)

        def recorded(chunk_fn, run_devices, lane_inputs, shared):
            runs.append((len(run_devices), lane_inputs[1].shape[0]))  # devices, lanes
            return run(chunk_fn, run_devices, lane_inputs, shared)

        return recorded

    monkeypatch.setattr(_solve, "_chunk_runner", recording_runner)
    model = jc.ProposedModel()
    speeds = np.linspace(25.0, 90.0, n + 1) * KMH  # n + 1 one-lane ensembles: a group of 1 last
    batch = jc.peaks(model, speeds, 2.5, settings=jc.SolverSettings(chunk_size=1))
    assert runs == [(n, n), (n, n)]
    assert batch.deceleration_ms2.shape == (n + 1, 4)
    for i in (0, n):  # a lane of the full group and the lane of the short one
        one = jc.peaks(model, speeds[i], 2.5)
        # a one-lane ensemble either way; compiled differently, so equal to rounding
        np.testing.assert_allclose(batch.deceleration_ms2[i], one.deceleration_ms2, rtol=1e-9)
        np.testing.assert_allclose(batch.displacement_m[i], one.displacement_m, rtol=1e-9)


def test_small_ensembles_compile_for_speed_without_changing_results(monkeypatch):
    """Ensembles of up to `SMALL_ENSEMBLE` lanes are compiled with XLA's quick CPU options;
    those change the code XLA generates, not the arithmetic: the same ensemble compiled with
    XLA's defaults agrees to rounding."""
    from jaxcrash._engine import lanes as _lanes
    from jaxcrash._engine import solve as _solve

    devices = jax.local_devices()[:1]
    quick = _solve.SMALL_ENSEMBLE_CPU_OPTIONS if devices[0].platform == "cpu" else None
    options = _solve._ensemble_compile_options
    assert options(_solve.SMALL_ENSEMBLE, devices, False) == quick
    assert options(_solve.SMALL_ENSEMBLE + 1, devices, False) is None
    assert options(1, devices, True) is None  # inside a caller's jit
    model = jc.ProposedModel()
    speeds, volts = np.array([30.0, 80.0]) * KMH, np.array([0.5, 2.5])
    quick = jc.peaks(model, speeds, volts)
    monkeypatch.setattr(_lanes, "compile_options", lambda devices: None)
    default = jc.peaks(model, speeds, volts)
    # Rounding: about 1e-12 in the values, amplified in the times of flat maxima, in the
    # energy residual and in the net MR work (both differences of rounded energies: the net
    # work of 12.5 J nets about 13,000 J of work in and out, so 1e-12 of those is 1e-9 of it).
    times = lambda p: (p.displacement_time_s, p.deceleration_time_s, p.force_time_s)  # noqa: E731
    values = lambda p: eqx.tree_at(  # noqa: E731
        lambda q: (*times(q), q.energy_balance_residual, q.mr_work_J), p, (0, 0, {}, 0, 0)
    )
    _close(values(quick), values(default), rtol=1e-9)
    _close(times(quick), times(default), rtol=1e-6)
    np.testing.assert_allclose(
        quick.energy_balance_residual, default.energy_balance_residual, rtol=0, atol=1e-12
    )
    energy_scale = float(np.max(default.mr_energy_paper_J))
    np.testing.assert_allclose(quick.mr_work_J, default.mr_work_J, atol=1e-11 * energy_scale)
