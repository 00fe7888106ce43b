"""Smooth surrogates of a peak response, for gradient-based optimisation.

A hard peak max_t f(t) has the exact gradient of the function at its maximum (what
`jaxcrash.peaks` and `jaxcrash.sensitivity` give), but as a design changes the maximum can
jump from one local peak to another (the occupant's deceleration has two humps), and the
objective then has a kink. The smooth maxima below blend all the samples of a history with
weights that concentrate on the largest as the temperature goes to 0.

With `T` the temperature (relative, dimensionless) and `s` the scale max |f| (held constant
for the gradient), over N samples f_1..f_N of a history:

- `"logsumexp"`: m + T s ln( (1/N) sum exp((f_i - m) / (T s)) ), m = max f_i.
- `"pnorm"` (f >= 0): ( (1/N) sum f_i^p )^(1/p) with p = 1 / T.

Both are below the hard (sampled) maximum and at most T s ln N (logsumexp), resp.
max f (1 - N^-T) ~ T ln N max f (pnorm), below it: the bias is one-sided and vanishes
linearly with T. For a single smooth peak of curvature |f''| on a grid of spacing dt over a
duration D the logsumexp bias is close to the Laplace estimate
T s ln( D / sqrt(2 pi T s / |f''|) ) (peak well inside the history, sqrt(T s / |f''|) >> dt):
it grows only logarithmically with the history's length. `tests/test_surrogates.py` checks
the bounds and the estimate; `jaxcrash optimize` reports the bias at its optimum.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

KINDS = ("logsumexp", "pnorm")


def _check(temperature, kind):
    if kind not in KINDS:
        raise ValueError(f"kind {kind!r} is invalid: must be one of {', '.join(KINDS)}")
    if not isinstance(temperature, jax.core.Tracer) and not (float(temperature) > 0):
        raise ValueError(f"temperature {temperature!r} is invalid: must be > 0")


def smooth_max(values, temperature, *, axis: int = -1, kind: str = "logsumexp") -> jax.Array:
    """Smooth maximum of `values` over `axis` (leading batch axes kept), in the values' unit.

    `temperature` > 0 is relative to the largest magnitude (see the module doc for the exact
    formulas and the bias bounds); `kind` is "logsumexp" or "pnorm" (non-negative values).
    """
    _check(temperature, kind)
    values = jnp.asarray(values)
    n = values.shape[axis]
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(values), axis=axis, keepdims=True))
    scale = jnp.where(scale > 0, scale, 1.0)
    if kind == "logsumexp":
        width = temperature * scale
        top = jax.lax.stop_gradient(jnp.max(values, axis=axis, keepdims=True))
        lse = jax.scipy.special.logsumexp((values - top) / width, axis=axis, keepdims=True)
        out = top + width * (lse - jnp.log(n))
    else:
        p = 1.0 / temperature
        ratio = jnp.abs(values) / scale
        out = scale * jnp.mean(ratio**p, axis=axis, keepdims=True) ** (1.0 / p)
    return jnp.squeeze(out, axis=axis)


def bias_bound(temperature, n_samples: int, scale, kind: str = "logsumexp"):
    """The largest amount [the values' unit] by which `smooth_max` can lie below the sampled
    maximum of `n_samples` values whose largest magnitude is `scale`."""
    _check(temperature, kind)
    if kind == "logsumexp":
        return temperature * scale * jnp.log(n_samples)
    return scale * (1.0 - n_samples ** (-temperature))


def laplace_bias(temperature, scale, curvature, duration):
    """Laplace estimate of the logsumexp bias [the values' unit] for one smooth peak of
    curvature |f''| [unit / s^2] in a history of `duration` [s] (module doc)."""
    width = temperature * scale
    return width * jnp.log(duration / jnp.sqrt(2.0 * jnp.pi * width / curvature))
