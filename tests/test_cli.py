"""The command line: output formats and one-line errors with exit code 2."""

import csv
import json
import os
import subprocess
import sys

import pytest

from jaxcrash.cli import main

SPEC_KEYS = [
    "displacement_m", "displacement_time_s", "deceleration_ms2", "deceleration_time_s",
    "force_N", "mr_energy_paper_J", "mr_work_J",
]


def test_json_prints_the_spec_keys(capsys):
    assert main(["simulate", "--model", "proposed", "--speed-kmh", "35", "--voltage", "2.5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert all(key in out for key in SPEC_KEYS)
    assert list(out["force_N"]) == ["bumper", "mr", "spring", "piston"]
    assert round(out["force_N"]["bumper"] / 1000, 2) == 100.24


def test_table_shows_units_and_g(capsys):
    assert main(["simulate", "--model", "base", "--speed-kmh", "56"]) == 0
    out = capsys.readouterr().out
    assert "[m/s^2]" in out and "[g]" in out and "M4 cabin" in out and "kN" in out


def test_param_override_changes_the_result(capsys):
    main(["simulate", "--speed-kmh", "56", "--voltage", "2.5", "--json"])
    default = json.loads(capsys.readouterr().out)
    main(["simulate", "--speed-kmh", "56", "--voltage", "2.5", "--json",
          "--param", "absorber.c3=30000", "--param", "vehicle.M4=95"])
    changed = json.loads(capsys.readouterr().out)
    assert changed["deceleration_ms2"][3] != default["deceleration_ms2"][3]


def test_csv_and_plot_are_written(tmp_path, capsys):
    csv_path, png_path = tmp_path / "h.csv", tmp_path / "k.png"
    code = main(["simulate", "--speed-kmh", "45", "--voltage", "1", "--t-end", "0.2",
                 "--n-points", "41", "--csv", str(csv_path), "--plot", str(png_path)])
    assert code == 0
    rows = list(csv.DictReader(csv_path.open()))
    assert len(rows) == 41 and float(rows[-1]["t_s"]) == pytest.approx(0.2)
    assert {"x4_m", "a4_ms2", "force_mr_N", "energy_kinetic_J", "energy_residual_J"} <= set(rows[0])
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--speed-kmh", "0"], "--speed-kmh 0 is invalid: must be > 0 and at most 200 km/h"),
        (["--speed-kmh", "-30"], "--speed-kmh -30 is invalid"),
        (["--speed-kmh", "nan"], "--speed-kmh nan is invalid"),
        (["--speed-kmh", "fast"], "--speed-kmh 'fast' is not a number"),
        (["--speed-kmh", "35", "--voltage", "3"], "--voltage 3 is invalid: must be within 0-2.5 V"),
        (["--speed-kmh", "35", "--voltage", "x"], "--voltage 'x' is not a number"),
        (["--speed-kmh", "35", "--model", "truck"], "invalid choice: 'truck'"),
        (["--speed-kmh", "35", "--param", "absorber.c9=1"], "unknown parameter 'absorber.c9'"),
        (["--speed-kmh", "35", "--param", "vehicle.M4=-80"], "invalid parameter vehicle.M4 = -80.0"),
        (["--speed-kmh", "35", "--param", "c3"], "expected group.name=value"),
        (["--speed-kmh", "35", "--param", "absorber.c3=soft"], "the value must be a number"),
        (["--speed-kmh", "35", "--t-end", "0"], "--t-end 0 is invalid: must satisfy 0.05 s"),
        (["--speed-kmh", "35", "--t-end", "-1"], "--t-end -1 is invalid"),
        (["--speed-kmh", "35", "--n-points", "1"], "--n-points 1 is invalid"),
        ([], "the following arguments are required: --speed-kmh"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(argv, message, capsys):
    assert main(["simulate", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.count("\n") == 1 and message in captured.err
    assert captured.err.startswith("jaxcrash: error: ")


def test_unwritable_output_is_a_clean_error(tmp_path, capsys):
    target = tmp_path / "missing-dir" / "h.csv"
    assert main(["simulate", "--speed-kmh", "35", "--csv", str(target)]) == 2
    assert "does not exist" in capsys.readouterr().err  # refused before the simulation


def _run(*args):
    return subprocess.run([sys.executable, "-m", "jaxcrash.cli", *args], capture_output=True, text=True)


def test_console_script_output_is_complete_after_its_prompt_exit(tmp_path):
    """The command ends its process without the interpreter's teardown (`jaxcrash.cli.run`):
    its piped, block-buffered output and the files it wrote must still be complete."""
    csv_path = tmp_path / "h.csv"
    args = ["simulate", "--speed-kmh", "35", "--n-points", "41", "--csv", str(csv_path)]
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # buffered, as usual
    result = subprocess.run(
        [sys.executable, "-m", "jaxcrash.cli", *args],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[-1].startswith("energy-balance residual:")
    assert len(list(csv.DictReader(csv_path.open()))) == 41


def test_console_script_bad_input_has_no_traceback():
    result = _run("simulate", "--speed-kmh", "35", "--voltage", "9")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and result.stderr.count("\n") == 1


def test_help_explains_units():
    top = _run("--help")
    assert top.returncode == 0 and "km/h" in top.stdout and "m/s^2" in top.stdout
    sub = _run("simulate", "--help")
    for unit in ("[km/h]", "[V]", "[s]", "SI units"):
        assert unit in sub.stdout
