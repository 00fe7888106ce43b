"""Issue 26, parts 3 and 4: every problem is found before any work, every size is bounded,
and every JSON output is strict.

A rejection is one line on stderr naming the value (or file) and what is allowed, exit code
2, no traceback and nothing written; none of these tests runs a simulation. The strict-JSON
tests run the fewest (a low-speed, short crash whose OLC and time to stop are undefined)."""

import json
import math

import numpy as np
import pytest

from jaxcrash import cli
from jaxcrash.cli import main

MC_BASE = """
model = "proposed"
samples = 1024
seed = 1
[speed_kmh]
dist = "uniform"
low = 20.0
high = 60.0
"""

GSA_BASE = """
model = "proposed"
samples = 64
seed = 1
metrics = ["deceleration_ms2_M4"]
[speed_kmh]
dist = "uniform"
low = 35.0
high = 56.0
"""

OPT_BASE = """
objective = "deceleration_ms2_M4"
[speeds]
speed_kmh = [35.0, 56.0]
[design."absorber.c3"]
low = 30000.0
high = 120000.0
"""


def _rejected(capsys, argv, *needles, out=None):
    """main(argv) gives exit 2 and one stderr line holding every needle; `out` not written."""
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("jaxcrash: error: ") and "Traceback" not in captured.err
    for needle in needles:
        assert needle in lines[0], lines[0]
    if out is not None:
        assert not out.exists(), f"{out} was written"
    return lines[0]


def _config(tmp_path, text, name="study.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# ---- Monte Carlo -------------------------------------------------------------------------------


def test_unknown_threshold_metric_is_refused_before_the_run(tmp_path, capsys):
    cfg = _config(tmp_path, MC_BASE + "[thresholds]\ndeceleration_ms2_M5 = 588.4\n")
    out = tmp_path / "out"
    _rejected(
        capsys, ["montecarlo", "--config", str(cfg), "--out", str(out)],
        "thresholds.deceleration_ms2_M5", "deceleration_ms2_M4", out=out,
    )  # fmt: skip


def test_thresholds_that_are_not_a_table_are_refused(tmp_path, capsys):
    text = MC_BASE.replace('model = "proposed"', 'model = "proposed"\nthresholds = 5')
    out = tmp_path / "out"
    _rejected(
        capsys, ["montecarlo", "--config", str(_config(tmp_path, text)), "--out", str(out)],
        "thresholds 5 is invalid", "table", out=out,
    )  # fmt: skip


def test_huge_monte_carlo_samples_are_refused_with_the_memory_bound(tmp_path, capsys):
    from jaxcrash._bounds import memory_limit
    from jaxcrash.studies.montecarlo.config import MonteCarloConfig

    cfg = _config(tmp_path, MC_BASE.replace("samples = 1024", "samples = 1000000000000"))
    out = tmp_path / "out"
    line = _rejected(
        capsys, ["montecarlo", "--config", str(cfg), "--out", str(out)],
        "samples 1000000000000 is invalid", "8 GiB", out=out,
    )  # fmt: skip
    limit = memory_limit(MonteCarloConfig.from_file(_config(tmp_path, MC_BASE)).bytes_per_sample())
    assert f"1-{limit:,}" in line and limit > 1_000_000  # a legitimate large study still runs


def test_monte_carlo_speed_beyond_the_model_is_refused(tmp_path, capsys):
    cfg = _config(tmp_path, MC_BASE.replace("high = 60.0", "high = 1000000.0"))
    out = tmp_path / "out"
    _rejected(
        capsys, ["montecarlo", "--config", str(cfg), "--out", str(out)],
        "speed_kmh", "up to 200 km/h", out=out,
    )  # fmt: skip


def test_monte_carlo_t_end_outside_the_range_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    for t_end in ("5.0", "0.01"):
        cfg = _config(tmp_path, MC_BASE.replace("seed = 1", f"seed = 1\nt_end = {t_end}"))
        _rejected(
            capsys, ["montecarlo", "--config", str(cfg), "--out", str(out)],
            f"t_end {t_end} s is invalid", "0.05 s <= t_end < 3.6 s", out=out,
        )  # fmt: skip


def test_monte_carlo_seed_beyond_63_bits_is_refused(tmp_path, capsys):
    cfg = _config(tmp_path, MC_BASE.replace("seed = 1", f"seed = {2**64}"))
    out = tmp_path / "out"
    _rejected(capsys, ["montecarlo", "--config", str(cfg), "--out", str(out)], "seed", out=out)


# ---- gsa ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "change, needle",
    [
        (("samples = 64", "samples = 1099511627776"), "samples 1099511627776 is invalid"),
        (("seed = 1", "seed = 1\nbootstrap = 1000000000"), "bootstrap 1000000000 is invalid"),
        (("seed = 1", "seed = 1\nbootstrap = 1e9"), "bootstrap 1000000000.0 is invalid"),
    ],
)
def test_gsa_sizes_are_bounded(tmp_path, capsys, change, needle):
    cfg = _config(tmp_path, GSA_BASE.replace(*change))
    out = tmp_path / "out"
    _rejected(capsys, ["gsa", "--config", str(cfg), "--out", str(out)], needle, out=out)


# ---- simulate: sizes, durations, outputs, validity ---------------------------------------------


@pytest.mark.parametrize("n_points", ["1e12", "3000000", "10001", "2.5"])
def test_n_points_is_bounded_and_nothing_is_written(tmp_path, capsys, n_points):
    csv = tmp_path / "h.csv"
    _rejected(
        capsys, ["simulate", "--speed-kmh", "35", "--n-points", n_points, "--csv", str(csv)],
        f"--n-points {n_points} is invalid", "2-10,000", "max_steps", out=csv,
    )  # fmt: skip


def test_the_points_bound_follows_the_solver_step_limit():
    from jaxcrash._bounds import DEFAULT_MAX_STEPS, MAX_POINTS
    from jaxcrash._engine.solve import SolverSettings

    assert SolverSettings().max_steps == DEFAULT_MAX_STEPS and MAX_POINTS == DEFAULT_MAX_STEPS // 2


@pytest.mark.parametrize("t_end", ["5", "3.6", "0.049", "0.01"])
def test_t_end_outside_the_real_range_is_refused(capsys, t_end):
    _rejected(
        capsys, ["simulate", "--speed-kmh", "35", "--t-end", t_end],
        f"--t-end {t_end} is invalid", "0.05 s <= T < 3.6 s",
    )  # fmt: skip


def test_the_stated_t_end_range_is_the_real_one():
    """The CLI's range is t_end_range(601), and the windows resolve exactly inside it."""
    from jaxcrash._engine.api import CRASH_METRICS_POINTS
    from jaxcrash._model.crash_metrics import (
        ASI_WINDOW_S, CLIP_WINDOW_S, check_metrics_t_end, t_end_range, window_samples,
    )  # fmt: skip

    lo, hi = t_end_range(CRASH_METRICS_POINTS)
    assert (lo, hi) == pytest.approx(cli.T_END_RANGE)
    for t_end in (lo, 0.3, np.nextafter(hi, 0.0)):
        for window in (CLIP_WINDOW_S, ASI_WINDOW_S):
            window_samples(t_end, CRASH_METRICS_POINTS, window)  # resolves: no error
        assert check_metrics_t_end(float(t_end), CRASH_METRICS_POINTS) == t_end
    for t_end in (hi, lo * 0.998):  # just outside: the grid really cannot resolve them
        with pytest.raises(ValueError):
            [window_samples(t_end, CRASH_METRICS_POINTS, w) for w in (CLIP_WINDOW_S, ASI_WINDOW_S)]
        with pytest.raises(ValueError, match="0.05 s <= t_end < 3.6 s"):
            check_metrics_t_end(float(t_end), CRASH_METRICS_POINTS)
    with pytest.raises(ValueError, match="t_end 5.0 s is invalid"):  # the Python API says it too
        import jaxcrash as jc

        jc.crash_metrics(jc.BaseModel(), 10.0, t_end=5)


def test_help_states_the_ranges():
    help_text = " ".join(cli.build_parser()._subparsers._group_actions[0].choices[
        "simulate"].format_help().split())  # fmt: skip
    assert "0.05 <= T < 3.6" in help_text
    assert "within 2-10,000" in help_text
    assert "at most 200" in help_text
    assert ".png, .pdf or .svg" in help_text


def test_a_bad_plot_name_is_refused_before_the_csv_is_written(tmp_path, capsys):
    csv = tmp_path / "ok.csv"
    _rejected(
        capsys,
        ["simulate", "--speed-kmh", "35", "--csv", str(csv), "--plot", str(tmp_path / "p.xyz")],
        "p.xyz", ".png, .pdf, .svg", out=csv,
    )  # fmt: skip


def test_a_plot_or_csv_that_is_a_folder_is_refused(tmp_path, capsys):
    folder = tmp_path / "figs"
    folder.mkdir()
    _rejected(capsys, ["simulate", "--speed-kmh", "35", "--plot", str(folder)], "is a folder")
    assert not (tmp_path / "figs.png").exists()
    _rejected(capsys, ["simulate", "--speed-kmh", "35", "--csv", str(folder)], "is a folder")
    _rejected(
        capsys,
        ["sensitivity", "--speed-kmh", "35", "--metric", "asi", "--plot", str(tmp_path / "t")],
        "--plot", "must end in .png",
    )  # fmt: skip


def test_speed_far_beyond_the_model_is_refused(capsys):
    _rejected(capsys, ["simulate", "--speed-kmh", "1e6"], "--speed-kmh 1e6 is invalid", "200 km/h")
    import jaxcrash as jc

    with pytest.raises(ValueError, match="at most 55.56 m/s"):
        jc.peaks(jc.BaseModel(), np.array([20.0, 300.0]))


def test_the_voltage_limit_cannot_be_raised(capsys):
    _rejected(
        capsys, ["simulate", "--speed-kmh", "35", "--param", "mr.voltage_max=100"],
        "mr.voltage_max = 100.0 V is invalid", "at most 2.5 V",
    )  # fmt: skip
    import jaxcrash as jc

    lowered = jc.ProposedModel().with_params({"mr.voltage_max": 2.0})  # lowering is allowed
    assert lowered.voltage_range == (0.0, 2.0)


# ---- optimize ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "extra, needle",
    [
        ("[optimizer]\nmax_steps = 1.5\n", "optimizer.max_steps 1.5 is invalid"),
        ("[optimizer]\nouter = 2.9\n", "optimizer.outer 2.9 is invalid"),
        ("[optimizer]\nmax_steps = 2.0\n", "optimizer.max_steps 2.0 is invalid"),
        ('[voltage]\nmode = "schedule"\nknots_s = [0.0, 0.1, 0.5]\n', "voltage.knots_s 0.5"),
        ("", "t_end 9.0 s is invalid"),
        ("", "n_points 100000 is invalid"),
    ],
)
def test_optimize_config_checks(tmp_path, capsys, extra, needle):
    text = OPT_BASE + extra
    if "t_end" in needle:
        text = "t_end = 9.0\n" + text
    if "n_points" in needle:
        text = "n_points = 100000\n" + text
    out = tmp_path / "out"
    _rejected(
        capsys, ["optimize", "--config", str(_config(tmp_path, text)), "--out", str(out)],
        needle, out=out,
    )  # fmt: skip


# ---- config files ------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["montecarlo", "gsa", "optimize", "calibrate"])
def test_a_config_that_is_a_folder_or_binary_names_the_file(tmp_path, capsys, command):
    folder = tmp_path / "folder.toml"
    folder.mkdir()
    out = tmp_path / "out"
    _rejected(
        capsys, [command, "--config", str(folder), "--out", str(out)],
        repr(str(folder)), "is a folder", out=out,
    )  # fmt: skip
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00\x01")
    _rejected(
        capsys, [command, "--config", str(binary), "--out", str(out)],
        repr(str(binary)), "not a TOML text file", out=out,
    )  # fmt: skip


# ---- strict JSON -------------------------------------------------------------------------------


def _strict(text):
    def refuse(constant):
        raise AssertionError(f"bare {constant} in JSON output")

    return json.loads(text, parse_constant=refuse)


def test_strict_dumps_maps_every_non_finite_value_to_null():
    from jaxcrash._output.formats import strict_dumps

    doc = {"a": float("nan"), "b": [np.float64("inf"), 1.5], "c": np.array([np.nan, 2.0]),
           "d": (np.float32(-np.inf),), "e": np.int64(3)}  # fmt: skip
    assert _strict(strict_dumps(doc)) == {"a": None, "b": [None, 1.5], "c": [None, 2.0],
                                          "d": [None], "e": 3}  # fmt: skip


def test_undefined_metrics_are_null_in_simulate_json_and_report_json(tmp_path, capsys):
    """10 km/h for 0.1 s: the body has not stopped and the virtual occupant has not covered its
    300 mm, so time_to_stop_s and olc_ms2 are undefined (NaN in the arrays, null in JSON)."""
    scenario = ["--model", "base", "--speed-kmh", "10", "--t-end", "0.1"]
    assert main(["simulate", *scenario, "--json"]) == 0
    doc = _strict(capsys.readouterr().out)
    metrics = doc["crash_metrics"]
    assert metrics["olc_ms2"] is None and metrics["time_to_stop_s"] is None
    assert metrics["max_crush_m"] > 0

    assert main(["simulate", *scenario]) == 0  # the table says why, in words
    table = capsys.readouterr().out
    assert "undefined (the body does not stop before t_end)" in table
    assert "undefined (no complete free flight" in table and "nan" not in table

    out = tmp_path / "report"
    assert main(["report", *scenario, "--out", str(out)]) == 0
    capsys.readouterr()
    report = _strict((out / "report.json").read_text())
    assert report["crash_metrics"]["olc_ms2"] is None
    assert "undefined" in (out / "report.md").read_text()


def test_sensitivity_json_is_strict(monkeypatch, capsys):
    import jaxcrash.studies.sensitivity as sens

    def fake(model, speed, voltage, metric, settings=None):
        return {
            "metric": metric,
            "value": math.nan,
            "gradient": {"vehicle.M4": math.nan, "vehicle.M3": 1.0},
            "elasticity": {"vehicle.M4": math.nan, "vehicle.M3": math.inf},
        }

    monkeypatch.setattr(sens, "sensitivity", fake)
    assert main(["sensitivity", "--speed-kmh", "10", "--metric", "olc_ms2", "--json"]) == 0
    doc = _strict(capsys.readouterr().out)
    assert doc["value"] is None and doc["elasticity"] == {"vehicle.M4": None, "vehicle.M3": None}
