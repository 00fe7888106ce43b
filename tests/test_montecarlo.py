"""Monte Carlo: config validation, sampling, chunked/resumable execution, devices, processes."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

import jaxcrash as jc
from jaxcrash.cli import main
from jaxcrash.studies.montecarlo.config import ConfigError, MonteCarloConfig
from jaxcrash.studies.montecarlo.report import wilson_interval
from jaxcrash.studies.montecarlo.run import ENSEMBLE, check_samples, draw_samples

KMH = 1.0 / 3.6
CONFIG = """
model = "proposed"
samples = 700
seed = 7
sampler = "sobol"
[speed_kmh]
dist = "uniform"
low = 20.0
high = 100.0
[voltage]
dist = "uniform"
low = 0.0
high = 2.5
[params."vehicle.M4"]
dist = "truncnormal"
mean = 80.0
std = 6.0
low = 50.0
high = 110.0
[thresholds]
deceleration_ms2_M4 = 400.0
"""


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("mc") / "study.toml"
    path.write_text(CONFIG)
    return path


@pytest.fixture(scope="module")
def reference(config_file, tmp_path_factory):
    """An uninterrupted single-process run, chunks of one ensemble (2 chunk files)."""
    out = tmp_path_factory.mktemp("mc-ref")
    assert run_mc(config_file, out, "--chunk-size", str(ENSEMBLE)) == 0
    return out


def assert_same_results(a: Path, b: Path, exact: bool = False):
    """The same samples and results. Every sample is integrated in the same ensemble of
    `ENSEMBLE` lanes whatever the chunk size, devices or processes; only where the executable
    differs (one device, or an ensemble per device under shard_map) do the last bits differ,
    and a few quantities amplify them (flat peak times; the MR net work, a small difference
    of accumulated energies; the energy-balance residual, itself a rounding-level number):
    1e-6 relative or 1e-9 absolute, well below the solver's tolerances. A resumed
    run reuses the same executables: bit for bit."""
    ta, tb = pq.read_table(a / "samples.parquet"), pq.read_table(b / "samples.parquet")
    assert ta.column_names == tb.column_names
    for name in ta.column_names:
        x, y = ta.column(name).to_numpy(), tb.column(name).to_numpy()
        if exact or name in ("sample", "status", "speed_kmh", "voltage", "vehicle.M4"):
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9, err_msg=name)


def run_mc(config, out, *extra):
    """`jaxcrash montecarlo --config CONFIG --out OUT [extra...]` in this process."""
    return main(["montecarlo", "--config", str(config), "--out", str(out), *map(str, extra)])


BASE = {
    "model": "proposed",
    "samples": 100,
    "seed": 1,
    "sampler": "lhs",
    "speed_kmh": {"dist": "uniform", "low": 20.0, "high": 100.0},
}


@pytest.mark.parametrize(
    "raw,message",
    [
        ({**BASE, "sampels": 3}, "unknown key(s) ['sampels']"),
        (
            {**BASE, "params": {"vehicle.M9": {"dist": "fixed", "value": 1.0}}},
            'params."vehicle.M9" is not a parameter',
        ),
        ({**BASE, "voltage": {"dist": "gamma"}}, "voltage.dist 'gamma' is invalid"),
        ({**BASE, "voltage": {"dist": "uniform", "low": 0.0}}, "needs high"),
        (
            {**BASE, "voltage": {"dist": "normal", "mean": 1.0, "std": 0.2, "low": 0.0}},
            "unknown key(s) ['low']",
        ),
        (
            {**BASE, "speed_kmh": {"dist": "uniform", "low": 50.0, "high": 20.0}},
            "low 50 must be below high 20",
        ),
        ({**BASE, "speed_kmh": {"dist": "normal", "mean": 50.0, "std": 5.0}}, "truncnormal"),
        ({**BASE, "samples": 0}, "samples 0 is invalid"),
        ({**BASE, "sampler": "halton"}, "sampler 'halton' is invalid"),
        ({k: v for k, v in BASE.items() if k != "speed_kmh"}, "speed_kmh is missing"),
        (
            {**BASE, "params": {"mr.voltage_max": {"dist": "uniform", "low": 2.0, "high": 3.0}}},
            'use dist = "fixed"',
        ),
    ],
)
def test_bad_configs_are_rejected_naming_the_key(raw, message):
    with pytest.raises(ConfigError) as error:
        MonteCarloConfig(raw)
    assert message in str(error.value)


def test_non_physical_samples_suggest_truncnormal():
    raw = {**BASE, "params": {"vehicle.M4": {"dist": "normal", "mean": 80.0, "std": 40.0}}}
    config = MonteCarloConfig(raw)  # valid as written; its samples are not
    with pytest.raises(ConfigError, match=r'vehicle.M4 = -.*use dist = "truncnormal"'):
        check_samples(config, draw_samples(config))
    raw = {**BASE, "voltage": {"dist": "uniform", "low": 0.0, "high": 3.0}}
    config = MonteCarloConfig(raw)
    with pytest.raises(ConfigError, match="must be within 0-2.5 V"):
        check_samples(config, draw_samples(config))


def test_cli_rejects_bad_config_with_exit_2(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_text('model = "proposed"\nsamples = 10\n[speed_kmh]\ndist = "weibull"\n')
    assert main(["montecarlo", "--config", str(path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "speed_kmh.dist 'weibull' is invalid" in err
    assert not (tmp_path / "o").exists()  # nothing done before the config is valid


@pytest.mark.parametrize("sampler", ["random", "lhs", "sobol"])
def test_samples_follow_their_distributions(sampler):
    raw = {
        **BASE,
        "samples": 4096,
        "sampler": sampler,
        "voltage": {"dist": "fixed", "value": 2.5},
        "params": {
            "vehicle.M4": {
                "dist": "truncnormal",
                "mean": 80.0,
                "std": 6.0,
                "low": 70.0,
                "high": 95.0,
            },
            "absorber.c3": {"dist": "lognormal", "median": 75000.0, "sigma": 0.1},
        },
    }
    config = MonteCarloConfig(raw)
    s = draw_samples(config)
    assert list(s) == ["speed_kmh", "voltage", "vehicle.M4", "absorber.c3"]
    np.testing.assert_array_equal(s["voltage"], 2.5)
    assert 20 <= s["speed_kmh"].min() and s["speed_kmh"].max() <= 100
    assert abs(s["speed_kmh"].mean() - 60.0) < 1.5
    assert 70 <= s["vehicle.M4"].min() and s["vehicle.M4"].max() <= 95
    assert abs(np.median(np.log(s["absorber.c3"])) - np.log(75000.0)) < 0.01
    again = draw_samples(MonteCarloConfig(raw))
    for k in s:
        np.testing.assert_array_equal(s[k], again[k])  # depends only on the config


def test_wilson_interval():
    lo, hi = wilson_interval(0, 100)
    assert lo == 0.0 and hi == pytest.approx(0.036994, abs=1e-5)
    lo, hi = wilson_interval(50, 100)
    assert (lo, hi) == pytest.approx((0.40383, 0.59617), abs=1e-5)


def test_outputs_and_rows_equal_direct_peaks(reference):
    t = pq.read_table(reference / "samples.parquet")
    assert t.num_rows == 700
    for name in (
        "sample",
        "speed_kmh",
        "voltage",
        "vehicle.M4",
        "displacement_m_M1",
        "deceleration_ms2_M4",
        "force_N_bumper",
        "force_N_piston",
        "mr_energy_paper_J",
        "mr_work_J",
        "max_crush_m",
        "olc_ms2",
        "asi",
        "occupant_clip3ms_ms2",
        "status",
    ):
        assert name in t.column_names, name
    summary = json.loads((reference / "summary.json").read_text())
    assert summary["done"] + summary["failed"] == 700 and summary["failed"] == 0
    d = summary["metrics"]["deceleration_ms2_M4"]
    values = t.column("deceleration_ms2_M4").to_numpy()
    assert d["mean"] == pytest.approx(values.mean()) and d["q50"] == pytest.approx(
        np.median(values)
    )
    ex = summary["exceedance"]["deceleration_ms2_M4"]
    assert ex["exceeded"] == int(np.sum(values > 400.0))
    assert ex["ci95"][0] <= ex["probability"] <= ex["ci95"][1]
    for png in ("occupant_deceleration.png", "crush.png", "deceleration_vs_speed.png"):
        assert (reference / png).stat().st_size > 10_000
    # rows 0, 1 and 600 against direct calls in the same ensembles of 512 lanes
    s, v, m4 = (t.column(k).to_numpy() for k in ("speed_kmh", "voltage", "vehicle.M4"))
    settings = jc.SolverSettings(chunk_size=ENSEMBLE)
    direct = jc.peaks(
        jc.ProposedModel().with_params({"vehicle.M4": m4}), s * KMH, v, settings=settings
    )
    for row in (0, 1, 600):
        got = t.column("deceleration_ms2_M4").to_numpy()[row]
        assert got == pytest.approx(float(direct.deceleration_ms2[row, 3]), rel=1e-9)
        got = t.column("force_N_mr").to_numpy()[row]
        assert got == pytest.approx(float(direct.force_N["mr"][row]), rel=1e-9)


def test_identical_across_chunk_sizes_and_after_an_interrupted_run(
    reference, config_file, tmp_path
):
    other = tmp_path / "big-chunks"
    assert run_mc(config_file, other, "--chunk-size", "1024") == 0
    assert_same_results(reference, other)
    # an interrupted run: the second chunk never finished (a partial temporary file is left)
    resumed = tmp_path / "resumed"
    assert run_mc(config_file, resumed, "--chunk-size", str(ENSEMBLE)) == 0
    chunk1 = resumed / "chunks" / "chunk-000001.parquet"
    chunk1.unlink()
    (resumed / "samples.parquet").unlink()
    (resumed / "chunks" / "chunk-000001.parquet.tmp-999").write_bytes(b"PAR1 partial")
    first = (resumed / "chunks" / "chunk-000000.parquet").stat().st_mtime_ns
    assert run_mc(config_file, resumed, "--chunk-size", str(ENSEMBLE), "--resume") == 0
    assert (resumed / "chunks" / "chunk-000000.parquet").stat().st_mtime_ns == first  # kept
    assert_same_results(reference, resumed, exact=True)
    # resuming with another chunk size would mix two studies: refused before any work
    assert run_mc(config_file, resumed, "--chunk-size", "1024", "--resume") == 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# the suite itself runs with one host device per core (XLA_FLAGS, inherited): override it
ONE_DEVICE = {"XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAXCRASH_HOST_DEVICES": "1"}


def _cli(args, env_extra):
    env = {**os.environ, **env_extra}
    return subprocess.Popen(
        [sys.executable, "-m", "jaxcrash.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_identical_on_one_device_and_over_two_processes(reference, config_file, tmp_path):
    one = tmp_path / "one-device"
    p = _cli(
        [
            "montecarlo",
            "--config",
            str(config_file),
            "--out",
            str(one),
            "--chunk-size",
            str(ENSEMBLE),
        ],
        ONE_DEVICE,
    )
    _, err = p.communicate(timeout=600)
    assert p.returncode == 0, err
    assert_same_results(reference, one)
    two = tmp_path / "two-processes"
    port = _free_port()
    procs = [
        _cli(
            [
                "montecarlo",
                "--config",
                str(config_file),
                "--out",
                str(two),
                "--chunk-size",
                str(ENSEMBLE),
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
            ],
            ONE_DEVICE,
        )
        for i in range(2)
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
    assert_same_results(reference, two)
    summary = json.loads((two / "summary.json").read_text())
    assert summary["processes"] == 2 and len(summary["devices"]) == 2


def test_killed_run_resumes_to_the_same_results(config_file, tmp_path):
    """SIGKILL a run after its first chunk file appears, then --resume: the final results
    equal an uninterrupted run's."""
    import signal
    import time

    config = tmp_path / "longer.toml"
    config.write_text(CONFIG.replace("samples = 700", "samples = 2048"))
    killed = tmp_path / "killed"
    args = [
        "montecarlo",
        "--config",
        str(config),
        "--out",
        str(killed),
        "--chunk-size",
        str(ENSEMBLE),
    ]
    proc = _cli(args, ONE_DEVICE)
    first = killed / "chunks" / "chunk-000000.parquet"
    deadline = time.monotonic() + 600
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert first.exists()
    finished = sorted(p.name for p in (killed / "chunks").glob("chunk-*.parquet"))
    assert len(finished) < 4 and not (killed / "samples.parquet").exists()
    assert main([*args, "--resume"]) == 0
    whole = tmp_path / "whole"
    assert run_mc(config, whole, "--chunk-size", str(ENSEMBLE)) == 0
    assert_same_results(whole, killed)


def test_failed_lanes_are_kept_and_counted(tmp_path):
    """Lanes whose Bouc-Wen variable overflows (mr.A = 1e200) fail; they stay in
    samples.parquet with their status and NaN metrics, and the summary counts them."""
    config = tmp_path / "failing.toml"
    config.write_text(
        'model = "proposed"\nsamples = 6\nseed = 1\nsampler = "random"\n'
        '[speed_kmh]\ndist = "uniform"\nlow = 30.0\nhigh = 40.0\n'
        '[params."mr.A"]\ndist = "fixed"\nvalue = 1e200\n'
        "[thresholds]\ndeceleration_ms2_M4 = 400.0\n"
    )
    out = tmp_path / "out"
    assert run_mc(config, out) == 0
    t = pq.read_table(out / "samples.parquet")
    assert t.num_rows == 6
    assert np.all(t.column("status").to_numpy() == 3)
    assert np.all(np.isnan(t.column("deceleration_ms2_M4").to_numpy()))
    summary = json.loads((out / "summary.json").read_text())  # strict JSON: no NaN
    assert (summary["done"], summary["failed"]) == (0, 6)
    assert summary["failed_by_status"] == {"3": 6}
    assert summary["exceedance"]["deceleration_ms2_M4"]["probability"] is None
