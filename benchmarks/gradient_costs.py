"""Gradient-to-forward cost ratios of the gradient-based tools (issue: at most 5x).

    python benchmarks/gradient_costs.py [--gsa DIR] [--calibrate DIR] [--optimize DIR]

Measures, after compilation, on this machine:

- `sensitivity` of a peak metric (one scenario, reverse mode, all 29 parameters) and of a
  crash-engineering metric (through the saved histories), against one forward solve of the
  same kind;
- the batched reverse-mode gradient used by the DGSM (256 lanes, per-lane gradients);

and collects the ratios the `gsa`, `calibrate` and `optimize` commands measured themselves in
their JSON outputs, for the directories given. Writes `GRADIENTS.md` next to this file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from engine import machine

import jaxcrash as jc
from jaxcrash.studies.metrics import metric_function

KMH = 1.0 / 3.6


def timed(fn, *args, repeat=5):
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - start)
    return best


def single(metric: str):
    model = jc.ProposedModel()
    f = metric_function(metric, model)
    settings = jc.SolverSettings()

    def value(m):
        return f(m, 56 * KMH, 2.5, settings)

    forward = timed(eqx.filter_jit(value), model)
    gradient = timed(eqx.filter_jit(eqx.filter_value_and_grad(value)), model)
    return forward, gradient


def batched(lanes: int = 256):
    rng = np.random.default_rng(0)
    speeds = jnp.asarray(rng.uniform(35, 85, lanes) * KMH)
    volts = jnp.asarray(rng.uniform(0, 2.5, lanes))
    m4 = jnp.asarray(rng.normal(80, 5, lanes))
    model = jc.ProposedModel()
    settings = jc.SolverSettings(chunk_size=lanes)

    def total(m4, speeds):
        m = model.with_params({"vehicle.M4": m4})
        return jnp.sum(jc.peaks(m, speeds, volts, settings=settings).deceleration_ms2[:, 3])

    forward = timed(jax.jit(total), m4, speeds, repeat=3)
    gradient = timed(jax.jit(jax.value_and_grad(total, argnums=(0, 1))), m4, speeds, repeat=3)
    return forward, gradient


def from_outputs(args) -> list[tuple[str, float, float, float]]:
    rows = []
    for flag, name, keys in (
        ("gsa", "gsa.json", None),
        ("calibrate", "fit.json", None),
        ("optimize", "design.json", ("forward_s", "gradient_s")),
    ):
        folder = getattr(args, flag)
        if folder is None:
            continue
        data = json.loads((Path(folder) / name).read_text())
        found = _find_ratio(data)
        if found is not None:
            rows.append((f"`jaxcrash {flag}` ({name})", *found))
    return rows


def _find_ratio(data):
    """(forward s, gradient s, ratio) from a command's JSON, wherever it keeps them."""
    if "forward_s" in data and "gradient_s" in data:
        return data["forward_s"], data["gradient_s"], data["gradient_s"] / data["forward_s"]
    for value in data.values():
        if isinstance(value, dict):
            found = _find_ratio(value)
            if found is not None:
                return found
    return None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for flag in ("gsa", "calibrate", "optimize"):
        parser.add_argument(f"--{flag}", metavar="DIR", help=f"output folder of jaxcrash {flag}")
    args = parser.parse_args(argv)
    rows = []
    for metric in ("deceleration_ms2_M4", "max_crush_m"):
        fwd, grad = single(metric)
        rows.append((f"sensitivity of {metric} (1 scenario, 29 parameters)", fwd, grad, grad / fwd))
    fwd, grad = batched()
    rows.append(
        ("DGSM-style batch: per-lane gradients of 256 lanes (2 inputs)", fwd, grad, grad / fwd)
    )
    rows += from_outputs(args)
    lines = [
        "# Gradient-to-forward cost ratios",
        "",
        f"Machine: {machine()}. Best of 3-5 runs after compilation; the gradient time includes",
        "the value (value_and_grad). Default tolerances (rtol 1e-6).",
        "",
        "| use | forward [ms] | value and gradient [ms] | ratio |",
        "|---|---:|---:|---:|",
    ]
    lines += [f"| {u} | {f * 1e3:.1f} | {g * 1e3:.1f} | {r:.1f} |" for u, f, g, r in rows]
    text = "\n".join(lines) + "\n"
    (Path(__file__).parent / "GRADIENTS.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
