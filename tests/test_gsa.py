"""Global sensitivity analysis: config validation, the Poincare constants, the DGSM estimator,
and one small study through the command line (Sobol' indices against the DGSM bounds, one
lane's AD gradient against central differences of the independent scipy reference)."""

from __future__ import annotations

import contextlib
import csv
import io
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import reference
import scipy.linalg
from scipy import stats

from jaxcrash.cli import main
from jaxcrash.studies.gsa.config import GSAConfig
from jaxcrash.studies.gsa.indices import dgsm_indices, poincare_constant
from jaxcrash.studies.gsa.run import run_gsa
from jaxcrash.studies.montecarlo.config import ConfigError, Distribution

METRIC = "deceleration_ms2_M4"
# mr.k0 (2 N/m, next to kN/m forces) is negligible: its indices and bound must be ~0.
STUDY = f"""
model = "proposed"
samples = 64
seed = 3
metrics = ["{METRIC}"]
bootstrap = 200
[speed_kmh]
dist = "uniform"
low = 40.0
high = 80.0
[voltage]
dist = "fixed"
value = 2.5
[params."vehicle.M4"]
dist = "normal"
mean = 80.0
std = 6.0
[params."absorber.c3"]
dist = "uniform"
low = 60000.0
high = 90000.0
[params."mr.k0"]
dist = "uniform"
low = 1.0
high = 3.0
"""
INPUTS = ("speed_kmh", "vehicle.M4", "absorber.c3", "mr.k0")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """The small study through the CLI: (out folder, gsa.json, indices.csv rows, stdout)."""
    folder = tmp_path_factory.mktemp("gsa")
    config = folder / "study.toml"
    config.write_text(STUDY)
    out = folder / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        assert main(["gsa", "--config", str(config), "--out", str(out)]) == 0
    with open(out / "indices.csv") as handle:
        rows = {r["input"]: r for r in csv.DictReader(handle)}
    return config, out, json.loads((out / "gsa.json").read_text()), rows, stdout.getvalue()


def test_cli_writes_every_output(study):
    _, out, summary, rows, stdout = study
    assert stdout.count("\n") == 1 and str(out) in stdout and "jaxcrash gsa:" in stdout
    for name in ("indices.csv", "indices.md", "gsa.json", "design.parquet", "gradients.parquet"):
        assert (out / name).stat().st_size > 200, name
    assert (out / f"gsa_{METRIC}.png").stat().st_size > 10_000
    assert list(rows) and set(rows) == set(INPUTS)
    md = (out / "indices.md").read_text()
    assert f"## {METRIC}" in md and md.count("| mr.k0 |") == 1
    ev = summary["evaluations"]
    assert ev["sobol_design_runs"] == 64 * (4 + 2) and ev["gradient_lanes"] == 64
    assert summary["failed"] == {"sobol_design_runs": 0, "gradient_lanes": 0}
    assert pq.read_table(out / "design.parquet").num_rows == 384
    timing = summary["timing"]
    assert timing["gradient_to_forward_cost_ratio"] > 0
    assert timing["gradient_to_forward_cost_ratio_same_ensemble"] > 0
    assert timing["sobol_forward"]["ensemble_lanes"] == timing["gradient"]["ensemble_lanes"]
    # the gradient pass recomputes the base rows' metrics: the same up to the solver tolerance
    assert summary["checks"]["gradient_pass_vs_design_max_rel_diff"] < 1e-5
    # every lane's gradient against a central difference of the forward pass
    check = summary["results"][METRIC]["gradient_check"]
    assert check["lanes"] == 64 and check["lanes_over_tolerance"] == 0
    assert check["median_rel_error"] < 1e-3


def test_sobol_against_dgsm(study):
    _, _, summary, rows, _ = study
    col = {
        k: np.array([float(rows[i][k]) for i in INPUTS])
        for k in next(iter(rows.values()))
        if k not in ("metric", "input", "distribution", "dgsm_wrt")
    }
    for k, v in col.items():
        assert np.all(np.isfinite(v)), k
    slack = col["S1_conf"] + col["ST_conf"] + 0.02
    assert np.all(col["ST"] >= col["S1"] - slack)  # ST >= S1, within the estimates' noise
    # the Poincare inequality: ST_i <= C_i nu_i / Var(f), within the intervals
    assert np.all(col["ST"] - col["ST_conf"] <= col["dgsm_bound_high"] * 1.05 + 1e-3)
    assert np.all(col["dgsm_bound_low"] <= col["dgsm_bound"])
    assert np.all(col["dgsm_bound"] <= col["dgsm_bound_high"])
    k0 = INPUTS.index("mr.k0")
    assert col["rank_sobol"][k0] == 4 and col["rank_dgsm"][k0] == 4
    assert col["ST"][k0] < 1e-4 and col["dgsm_bound"][k0] < 1e-9
    top = summary["results"][METRIC]
    assert top["top_sobol"] == top["top_dgsm"] == "speed_kmh"
    assert col["ST"][0] > 0.8  # speed dominates the occupant's deceleration
    # for a uniform input the bound is at least 12 / pi^2 of a linear effect's ST
    assert col["dgsm_bound"][0] >= col["ST"][0] - col["ST_conf"][0]


def test_one_lane_gradient_matches_reference_differences(study):
    """A DGSM lane's AD gradient against central differences of scipy's Radau solve
    (`tests/reference.py`, independent of jaxcrash)."""
    _, out, _, _, _ = study
    lanes = pq.read_table(out / "gradients.parquet").to_pydict()
    lane = 5
    x = {k: lanes[k][lane] for k in INPUTS}

    def f(point):
        params = {k: v for k, v in point.items() if k != "speed_kmh"}
        peaks = reference.solve_reference(
            "proposed", point["speed_kmh"] / 3.6, 2.5, params=params, rtol=1e-10, atol=1e-11
        )
        return peaks["deceleration_ms2"][3]

    assert lanes[METRIC][lane] == pytest.approx(f(x), rel=1e-6)
    # AD of the default-tolerance solve (rtol 1e-6): the strong inputs' derivatives agree to
    # 1e-3; absorber.c3's (elasticity ~3e-3) is 4 % low at this tolerance (also in a single-lane
    # `sensitivity`; it converges with rtol, see test_sensitivity); mr.k0's effect is below the
    # oracle's resolution, so only its size is checked
    for name, rel in (("speed_kmh", 2e-3), ("vehicle.M4", 2e-3), ("absorber.c3", 8e-2)):
        h = 1e-4 * x[name]
        fd = (f({**x, name: x[name] + h}) - f({**x, name: x[name] - h})) / (2 * h)
        ad = lanes[f"d[{METRIC}]/d[{name}]"][lane]
        assert ad == pytest.approx(fd, rel=rel), (name, ad, fd)
    k0 = lanes[f"d[{METRIC}]/d[mr.k0]"][lane]
    assert abs(k0) * 2.0 < 1e-6 * lanes[METRIC][lane]  # over its range: below 1e-6 of f


def test_python_api_gives_the_same_indices(study, tmp_path):
    config, _, summary, _, _ = study
    again = run_gsa(GSAConfig.from_file(config), tmp_path)  # compiled code reused in-process
    first, second = summary["results"][METRIC], again["results"][METRIC]
    for name in INPUTS:
        for key in ("S1", "ST", "dgsm_nu", "dgsm_bound"):
            assert second["indices"][name][key] == pytest.approx(
                first["indices"][name][key], rel=1e-9, abs=1e-15
            ), (name, key)


# ---- no solves below ---------------------------------------------------------------------------


def _config(**changes) -> dict:
    raw = {
        "model": "proposed",
        "samples": 16,
        "metrics": [METRIC],
        "speed_kmh": {"dist": "uniform", "low": 40.0, "high": 80.0},
    }
    raw.update(changes)
    return {k: v for k, v in raw.items() if v is not None}


@pytest.mark.parametrize(
    "changes,message",
    [
        ({"metrics": ["nope"]}, "metrics: 'nope' is not a metric of the proposed model"),
        ({"metrics": ["max_crush_m"]}, "'max_crush_m' is a crash-engineering metric"),
        ({"metrics": []}, "metrics [] is invalid"),
        ({"metrics": None}, "metrics is missing"),
        ({"metrics": [METRIC, METRIC]}, "listed more than once"),
        ({"speed_kmh": {"dist": "fixed", "value": 56.0}}, "no input varies"),
        ({"samples": 100}, "samples 100 is invalid: must be a power of 2"),
        ({"samples": 4}, "samples 4 is invalid"),
        ({"samples": None}, "samples is missing"),
        ({"thresholds": {METRIC: 400.0}}, "thresholds are not used by gsa"),
        ({"sampler": "sobol"}, "sampler is not used by gsa"),
        ({"bootstrap": 3}, "bootstrap 3 is invalid"),
        ({"confidence": 1.0}, "confidence 1.0 is invalid"),
        ({"colour": "red"}, "unknown key(s) ['colour']"),
        ({"params": {"vehicle.M9": {"dist": "fixed", "value": 1.0}}}, 'params."vehicle.M9"'),
    ],
)
def test_config_errors(changes, message):
    with pytest.raises(ConfigError) as error:
        GSAConfig(_config(**changes))
    assert message in str(error.value) and "\n" not in str(error.value)


def test_base_model_metrics_and_negative_samples(tmp_path):
    with pytest.raises(ConfigError, match="'mr_energy_paper_J' is not a metric of the base"):
        GSAConfig(_config(model="base", metrics=["mr_energy_paper_J"]))
    config = GSAConfig(
        _config(params={"vehicle.M4": {"dist": "normal", "mean": 80.0, "std": 60.0}})
    )
    with pytest.raises(ConfigError, match="invalid parameter vehicle.M4"):
        run_gsa(config, tmp_path)  # checked before any solve


def test_cli_bad_config_one_line(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text(STUDY.replace("samples = 64", "samples = 60"))
    assert main(["gsa", "--config", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("jaxcrash: error: samples 60 is invalid")
    missing = tmp_path / "none.toml"
    assert main(["gsa", "--config", str(missing), "--out", str(tmp_path / "out")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def _poincare_fem(pdf, a: float, b: float, n: int = 600) -> float:
    """1 / (first non-zero eigenvalue of -(p u')' = lambda p u, Neumann, on [a, b]): the
    Poincare constant of the density p, by linear finite elements."""
    x = np.linspace(a, b, n + 1)
    h = x[1] - x[0]
    p = pdf(0.5 * (x[1:] + x[:-1]))
    stiff, mass = np.zeros((n + 1, n + 1)), np.zeros((n + 1, n + 1))
    for e in range(n):
        stiff[e : e + 2, e : e + 2] += p[e] / h * np.array([[1, -1], [-1, 1]])
        mass[e : e + 2, e : e + 2] += p[e] * h / 6 * np.array([[2, 1], [1, 2]])
    return 1.0 / scipy.linalg.eigh(stiff, mass, eigvals_only=True, subset_by_index=[1, 1])[0]


@pytest.mark.parametrize(
    "spec",
    [
        {"dist": "uniform", "low": 2.0, "high": 5.0},
        {"dist": "truncnormal", "mean": 80.0, "std": 6.0, "low": 50.0, "high": 110.0},
        {"dist": "truncnormal", "mean": 80.0, "std": 6.0, "low": 70.0, "high": 75.0},
        {"dist": "truncnormal", "mean": 0.0, "std": 1.0, "low": -0.5, "high": 2.0},
    ],
)
def test_poincare_constants_bound_the_numerical_ones(spec):
    dist = Distribution("x", spec)
    constant, wrt = poincare_constant(dist)
    assert wrt == "x"
    a, b = spec["low"], spec["high"]
    if spec["dist"] == "uniform":
        exact = _poincare_fem(lambda t: np.ones_like(t), a, b)
        assert constant == pytest.approx(exact, rel=1e-4)
    else:
        m, s = spec["mean"], spec["std"]
        exact = _poincare_fem(lambda t: stats.norm.pdf(t, m, s), a, b)
        assert exact <= constant * (1 + 1e-4)
        assert exact >= 0.5 * constant  # and not a loose bound
    assert poincare_constant(Distribution("x", {"dist": "normal", "mean": 1, "std": 3}))[0] == 9
    lognormal = Distribution("x", {"dist": "lognormal", "median": 2.0, "sigma": 0.3})
    assert poincare_constant(lognormal) == pytest.approx((0.09, "ln x"))


def test_dgsm_estimator_on_known_functions():
    """f = 2 x0 + ln x1 with x0 uniform(0, 1), x1 lognormal(sigma 0.3): the bound is 12 / pi^2
    times ST for the linear uniform term and exactly ST for ln x1 (taken in ln x)."""
    raw = _config(
        speed_kmh={"dist": "uniform", "low": 10.0, "high": 11.0},
        params={"vehicle.M4": {"dist": "lognormal", "median": 80.0, "sigma": 0.3}},
        bootstrap=200,
    )
    config = GSAConfig(raw)
    rng = np.random.default_rng(0)
    n = 20_000
    x0 = rng.uniform(10.0, 11.0, n)
    x1 = 80.0 * np.exp(0.3 * rng.normal(size=n))
    f = 2 * x0 + np.log(x1)
    grads = np.stack([np.full(n, 2.0), 1 / x1])
    d = dgsm_indices(config, f, grads, np.stack([x0, x1]))
    var = 4 / 12 + 0.09
    st = np.array([4 / 12, 0.09]) / var
    assert d["wrt"] == ["x", "ln x"]
    assert d["bound"] == pytest.approx([12 / np.pi**2 * st[0], st[1]], rel=0.03)
    assert np.all(d["bound_low"] < d["bound"]) and np.all(d["bound"] < d["bound_high"])
    assert d["nu"] == pytest.approx([4.0, 1.0], rel=1e-12)
