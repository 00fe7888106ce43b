"""The indices of a global sensitivity analysis, from the metrics and gradients already
computed (nothing is simulated here): Sobol' indices (SALib) beside derivative-based global
sensitivity measures (DGSM), and their ranks.

**Sobol' indices.** `SALib.analyze.sobol.analyze` gives S1 and ST (Saltelli 2010 / Jansen
estimators) of every metric over the whole Saltelli design, with bootstrap confidence
half-widths (normal approximation).

**DGSM** (Sobol' and Kucherenko 2009; Lamboni et al. 2013). On the design's base matrix A
(N scrambled Sobol' points), nu_i = E[(df/dx_i)^2] (units: metric^2 per input unit^2; speed
in km/h) from the exact reverse-mode gradients, and the Poincare inequality bounds the total
index: ST_i <= C_i nu_i / Var(f), with Var(f) over the same lanes and C_i the Poincare
constant of input i's distribution (`poincare_constant`):

- uniform(a, b): (b - a)^2 / pi^2 (exact);
- normal(sigma): sigma^2 (exact);
- truncnormal(sigma, [a, b]): min(sigma^2, (b - a)^2 / pi^2); both are bounds of a log-concave
  density on an interval (Bakry-Emery: the Gaussian factor; Payne-Weinberger: the interval's
  length), so their minimum is a valid constant (not always the sharpest);
- lognormal(sigma): no Poincare inequality holds for a lognormal variable (its tails are too
  heavy), but Sobol' indices do not change under a monotone change of variable: the DGSM is
  taken with respect to ln x (nu = E[(x df/dx)^2], column `dgsm_wrt` = "ln x") with C = sigma^2.

Confidence intervals of nu and of the bound are bootstrap percentile intervals over the
gradient lanes (nu and Var(f) resampled together).
"""

from __future__ import annotations

import math

import numpy as np

from jaxcrash.studies.gsa.config import GSAConfig


def poincare_constant(dist) -> tuple[float, str]:
    """(Poincare constant C, the variable the DGSM is taken in: "x" or "ln x") of an input's
    distribution, with Var(g(X)) <= C E[g'(X)^2] (module doc); `ValueError` for a fixed
    input."""
    v = dist.values
    if dist.kind == "uniform":
        return (v["high"] - v["low"]) ** 2 / math.pi**2, "x"
    if dist.kind == "normal":
        return v["std"] ** 2, "x"
    if dist.kind == "truncnormal":
        return min(v["std"] ** 2, (v["high"] - v["low"]) ** 2 / math.pi**2), "x"
    if dist.kind == "lognormal":
        return v["sigma"] ** 2, "ln x"
    raise ValueError(f"{dist.key}: a fixed input has no Poincare constant")


def rank(values: np.ndarray) -> np.ndarray:
    """1 for the largest value, 2 for the next, ... (ties: input order)."""
    order = np.argsort(-np.nan_to_num(values, nan=-np.inf), kind="stable")
    ranks = np.empty(len(values), dtype=int)
    ranks[order] = np.arange(1, len(values) + 1)
    return ranks


def sobol_indices(config: GSAConfig, y: np.ndarray, metric: str) -> dict:
    """SALib's S1, S1_conf, ST, ST_conf (arrays over the varying inputs) of one metric."""
    from SALib.analyze import sobol as sobol_analyze

    if not np.std(y) > 0:
        raise ValueError(
            f"metric {metric} does not vary over the design (std 0): its Sobol' indices are "
            "undefined; choose another metric or vary the inputs that drive it"
        )
    s = sobol_analyze.analyze(
        config.problem,
        np.asarray(y, dtype=float),
        calc_second_order=False,
        num_resamples=config.bootstrap,
        conf_level=config.confidence,
        seed=config.seed + 1,  # SALib ignores a seed of 0
    )
    return {k: np.asarray(s[k], dtype=float) for k in ("S1", "S1_conf", "ST", "ST_conf")}


def dgsm_indices(config: GSAConfig, f: np.ndarray, grads: np.ndarray, x: np.ndarray) -> dict:
    """DGSM of one metric: `f` (n,) values, `grads` (D, n) d f / d input and `x` (D, n) the
    inputs at the n gradient lanes (finite ones only). Returns nu, the Poincare constants, the
    bound C nu / Var(f) and their bootstrap percentile intervals (module doc)."""
    consts, wrt = zip(*(poincare_constant(config.inputs[name]) for name in config.varying))
    consts = np.asarray(consts)
    g = np.where(np.asarray(wrt)[:, None] == "ln x", grads * x, grads)
    g2 = g**2
    nu = g2.mean(axis=1)
    var = np.var(f, ddof=1)
    rng = np.random.default_rng(config.seed + 2)
    n = f.size
    nu_b = np.empty((config.bootstrap, len(consts)))
    var_b = np.empty(config.bootstrap)
    for b in range(config.bootstrap):
        r = rng.integers(0, n, n)
        nu_b[b] = g2[:, r].mean(axis=1)
        var_b[b] = np.var(f[r], ddof=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        bound_b = consts * nu_b / var_b[:, None]
    tail = 100 * (1 - config.confidence) / 2
    lo, hi = tail, 100 - tail
    return {
        "wrt": list(wrt),
        "constant": consts,
        "nu": nu,
        "nu_low": np.percentile(nu_b, lo, axis=0),
        "nu_high": np.percentile(nu_b, hi, axis=0),
        "bound": consts * nu / var,
        "bound_low": np.nanpercentile(bound_b, lo, axis=0),
        "bound_high": np.nanpercentile(bound_b, hi, axis=0),
        "variance": var,
    }


def tabulate(config: GSAConfig, y, gy, g, x, ok, check) -> tuple[list[dict], dict]:
    """(rows of `indices.csv`: one per metric and varying input, {metric: its summary in
    `gsa.json`}) from the design's metrics `y` (K, runs), the gradient lanes' metrics `gy`
    (K, N), gradients `g` (K, D, N) and inputs `x` (D, N), the usable gradient lanes `ok`
    (N,) and the result of the gradient check (`check["metrics"]`: per metric)."""
    varying = config.varying
    table, per_metric = [], {}
    for k, metric in enumerate(config.metrics):
        s = sobol_indices(config, y[k], metric)
        d = dgsm_indices(config, gy[k, ok], g[k][:, ok], x[:, ok])
        rank_s, rank_d = rank(s["ST"]), rank(d["bound"])
        rows_k = []
        for i, name in enumerate(varying):
            rows_k.append(
                {
                    "metric": metric,
                    "input": name,
                    "distribution": config.inputs[name].describe(),
                    "S1": s["S1"][i],
                    "S1_conf": s["S1_conf"][i],
                    "ST": s["ST"][i],
                    "ST_conf": s["ST_conf"][i],
                    "dgsm_wrt": d["wrt"][i],
                    "poincare_constant": d["constant"][i],
                    "dgsm_nu": d["nu"][i],
                    "dgsm_nu_low": d["nu_low"][i],
                    "dgsm_nu_high": d["nu_high"][i],
                    "dgsm_bound": d["bound"][i],
                    "dgsm_bound_low": d["bound_low"][i],
                    "dgsm_bound_high": d["bound_high"][i],
                    "rank_sobol": int(rank_s[i]),
                    "rank_dgsm": int(rank_d[i]),
                }
            )
        table.extend(rows_k)
        per_metric[metric] = {
            "mean": float(np.mean(y[k])),
            "std": float(np.std(y[k], ddof=1)),
            "variance_dgsm_lanes": float(d["variance"]),
            "top_sobol": varying[int(np.argmin(rank_s))],
            "top_dgsm": varying[int(np.argmin(rank_d))],
            "rankings_agree": bool(np.array_equal(rank_s, rank_d)),
            "gradient_check": check["metrics"][metric],
            "indices": {
                r["input"]: {
                    c: (float(v) if isinstance(v, (float, np.floating)) else v)
                    for c, v in r.items()
                    if c not in ("metric", "input")
                }
                for r in rows_k
            },
        }
    return table, per_metric
