"""Calibration (`jaxcrash calibrate`): recovery of perturbed parameters from synthetic targets
made by the independent scipy oracle (`reference.py`: the base model's exact solution), the
Gauss-Newton covariance against central differences of the simulator, the command line end to
end (peak targets at 2 speeds and a time-history CSV), and the config errors.

Cost: one calibration through the CLI (one compiled problem), shared by the first three tests;
the covariance test reuses its compiled functions."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import reference

import jaxcrash as jc
from jaxcrash._toml import ConfigError
from jaxcrash.cli import main
from jaxcrash.studies.calibrate.config import CalibrationConfig
from jaxcrash.studies.calibrate.fit import Problem

BASE = {k: float(v) for k, v in jc.BaseModel().params().items()}
SPEEDS_KMH = (35.0, 65.0)  # peak targets
HISTORY_KMH = 50.0  # the time-history target: x3 and a3 every 2 ms over 0-0.12 s
HISTORY_TIMES = np.linspace(0.0, 0.12, 61)
# identifiable from these targets, and recovered from every start tried from peaks alone too
# (M2, k2b, c from (1.3, 0.7, 1.2) x truth ends in a local minimum of a peaks-only loss)
FITTED = {"vehicle.M3": 1.3, "vehicle.k2b": 0.7, "vehicle.c": 1.2}  # start = factor x truth
RELATIVE_SIGMA = 1e-3  # every target's sigma, relative to its value (the history's: to its RMS)


def _peak_targets():
    """Exact peaks of the base model (expm oracle): the model is linear, so the peaks at
    65 km/h are those at 35 km/h times 65/35."""
    exact = reference.base_exact_peaks(reference.kmh(SPEEDS_KMH[0]))
    targets = []
    for speed in SPEEDS_KMH:
        for field, masses in (("displacement_m", (1, 2, 3, 4)), ("deceleration_ms2", (2, 3, 4))):
            for i in masses:
                targets.append(
                    (speed, f"{field}_M{i}", speed / SPEEDS_KMH[0] * exact[field][i - 1])
                )
    return targets


def _history_csv(path) -> list[float]:
    """x3 [m] and a3 [m/s^2] of the exact base-model solution; returns their sigmas."""
    states = reference.base_exact(reference.kmh(HISTORY_KMH), HISTORY_TIMES)
    accel = (reference.base_matrix() @ states.T)[4:8]
    columns = (states[:, 2], accel[2])
    with open(path, "w") as handle:
        handle.write("t_s,x3_m,a3_ms2\n")
        handle.writelines(
            f"{t:.6f},{x3:.12g},{a3:.12g}\n" for t, x3, a3 in zip(HISTORY_TIMES, *columns)
        )
    return [RELATIVE_SIGMA * float(np.sqrt(np.mean(c**2))) for c in columns]


@pytest.fixture(scope="module")
def cli_fit(tmp_path_factory):
    """`jaxcrash calibrate` on a config with 14 peak targets and a 61-point history of two
    columns (all with sigmas), at tight solver tolerances (the oracle is exact; central
    differences need a smooth simulator)."""
    folder = tmp_path_factory.mktemp("calibrate")
    sigmas = _history_csv(folder / "pulse.csv")
    lines = ['model = "base"', "[solver]", "rtol = 1e-9", "atol = 1e-11"]
    for name, factor in FITTED.items():
        b = BASE[name]
        lines += [f'[fit."{name}"]', f"low = {b / 3!r}", f"high = {3 * b!r}"]
        lines += [f"initial = {factor * b!r}"]
    for speed, metric, value in _peak_targets():
        lines += ["[[targets]]", f"speed_kmh = {speed!r}", f'metric = "{metric}"']
        lines += [f"value = {value!r}", f"sigma = {RELATIVE_SIGMA * value!r}"]
    lines += ["[[histories]]", f"speed_kmh = {HISTORY_KMH!r}", 'csv = "pulse.csv"']
    lines += ['columns = ["x3_m", "a3_ms2"]', f"sigma = [{sigmas[0]!r}, {sigmas[1]!r}]"]
    config = folder / "fit.toml"
    config.write_text("\n".join(lines) + "\n")
    out = folder / "out"
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        code = main(["calibrate", "--config", str(config), "--out", str(out)])
    return {
        "code": code,
        "stdout": stdout.getvalue(),
        "stderr": stderr.getvalue(),
        "config": config,
        "out": out,
    }


def test_cli_end_to_end(cli_fit):
    assert cli_fit["code"] == 0, cli_fit["stderr"]
    lines = cli_fit["stdout"].strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxcrash calibrate: vehicle.M3 = ")
    out = cli_fit["out"]
    for name in ("fit.json", "fit.md", "loss.png", "history_0.png"):
        assert (out / name).stat().st_size > 0, name
    data = json.loads((out / "fit.json").read_text())
    assert data["converged"] and data["steps"] == len(data["loss_history"])
    assert data["residuals"] == 14 + 2 * 61 and data["dof"] == data["residuals"] - 3
    assert data["sigma_mode"].startswith("given") and data["s2"] == 1.0
    assert data["cost"]["loss_s"] > 0 and data["cost"]["ratio"] > 0
    assert data["histories"][0]["columns"]["a3_ms2"]["rms_residual_fitted"] < 0.1
    assert all(abs(t["deviation_fitted_pct"]) < 1e-2 for t in data["targets"])
    md = (out / "fit.md").read_text()
    assert "| vehicle.M3 |" in md and "displacement_m_M4" in md and "a3_ms2" in md


def test_recovery_of_perturbed_parameters(cli_fit):
    data = json.loads((cli_fit["out"] / "fit.json").read_text())
    for name, factor in FITTED.items():
        entry = data["parameters"][name]
        assert entry["initial"] == pytest.approx(factor * BASE[name], rel=1e-12)
        assert entry["fitted"] == pytest.approx(BASE[name], rel=1e-2), name  # the requirement
        assert entry["fitted"] == pytest.approx(BASE[name], rel=1e-5), name  # noise-free data
        assert 0 < entry["std"] < 1e-3 * entry["fitted"]
    assert data["loss_history"][-1] < 1e-6 * data["loss_history"][0]


def test_gauss_newton_covariance_against_central_differences(cli_fit):
    """std and correlations of fit.json (sigmas given: s^2 = 1) against (J^T J)^-1 with J =
    dr/dp by central differences of the simulator in the physical parameters."""
    data = json.loads((cli_fit["out"] / "fit.json").read_text())
    problem = Problem(CalibrationConfig.from_file(cli_fit["config"]))  # same compiled code
    names = list(FITTED)
    p = np.array([data["parameters"][n]["fitted"] for n in names])
    jac = np.empty((problem.m, problem.n))
    for k in range(problem.n):
        h = 1e-4 * p[k]
        up, down = p.copy(), p.copy()
        up[k] += h
        down[k] -= h
        jac[:, k] = (problem.values(up) - problem.values(down)) / (2 * h) / problem.sigma
    cov = np.linalg.inv(jac.T @ jac)
    std = np.sqrt(np.diag(cov))
    np.testing.assert_allclose([data["parameters"][n]["std"] for n in names], std, rtol=0.02)
    np.testing.assert_allclose(data["correlation"]["matrix"], cov / np.outer(std, std), atol=0.02)
    assert data["condition_number"] < 1e10 and not data["warnings"]
    # and the delta method: cov(p) = D (J_z^T J_z)^-1 D with D = d value / d z of each Bounded
    z = problem.z_of(p)
    _, _, jz = problem.residuals_and_jacobian(z)
    d = np.array([b.dphysical_dz(zi) for b, zi in zip(problem.bounded, z)])
    delta = np.sqrt(np.diag(np.linalg.inv(jz.T @ jz)) * d**2)
    np.testing.assert_allclose([data["parameters"][n]["std"] for n in names], delta, rtol=1e-6)


# ---- config errors ---------------------------------------------------------------------------


def _valid(tmp_path):
    (tmp_path / "p.csv").write_text("t_s,x1_m\n0,0\n0.01,0.1\n0.02,0.15\n")
    return {
        "model": "base",
        "fit": {"vehicle.M2": {"low": 100.0, "high": 400.0}},
        "targets": [{"speed_kmh": 56, "metric": "displacement_m_M1", "value": 0.6}],
        "histories": [{"speed_kmh": 56, "csv": "p.csv", "columns": ["x1_m"]}],
    }


@pytest.mark.parametrize(
    "change,message",
    [
        (lambda r: r["fit"].update({"vehicle.M9": {"low": 1, "high": 2}}), 'fit."vehicle.M9"'),
        (lambda r: r["fit"]["vehicle.M2"].update(low=500.0), "low 500 must be below high 400"),
        (lambda r: r["fit"]["vehicle.M2"].update(initial=450.0), "strictly inside"),
        (lambda r: r["fit"]["vehicle.M2"].update(low=-1.0), "need low > 0"),
        (lambda r: r["targets"][0].update(metric="peak_g"), "targets[0].metric 'peak_g'"),
        (lambda r: r["targets"][0].update(metric="max_crush_m"), "are not calibration targets"),
        (lambda r: r["targets"][0].update(voltage=2.5), "targets[0].voltage"),
        (lambda r: r["targets"][0].update(sigma=0.0), "targets[0].sigma"),
        (lambda r: r["histories"][0].update(csv="missing.csv"), "does not exist"),
        (lambda r: r["histories"][0].update(columns=["x2_m"]), "column 'x2_m' not found"),
        (lambda r: r["histories"][0].update(columns=["a9_ms2"]), "not a time history"),
        (lambda r: (r.pop("targets"), r.pop("histories")), "no targets"),
        (lambda r: r.update(optimizer={"method": "sgd"}), "optimizer.method"),
        (lambda r: r.update(params={"vehicle.M2": 200.0}), "also fixed"),
        (lambda r: r.update(unknown=1), "unknown key(s) ['unknown']"),
    ],
)
def test_config_errors(tmp_path, change, message):
    raw = _valid(tmp_path)
    CalibrationConfig(raw, base_dir=tmp_path)  # valid as it stands
    change(raw)
    with pytest.raises(ConfigError) as error:
        CalibrationConfig(raw, base_dir=tmp_path)
    text = str(error.value)
    assert message in text and "\n" not in text


def test_cli_config_error_is_one_line(tmp_path, capsys):
    (tmp_path / "bad.toml").write_text(
        'model = "base"\n[fit."vehicle.M2"]\nlow = 100.0\nhigh = 400.0\n'
        '[[targets]]\nspeed_kmh = 56\nmetric = "displacement_m_M1"\nvalue = 0.6\n'
        '[[histories]]\nspeed_kmh = 56\ncsv = "nowhere.csv"\ncolumns = ["x1_m"]\n'
    )
    code = main(["calibrate", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("jaxcrash: error: histories[0].csv") and "nowhere.csv" in err[0]
