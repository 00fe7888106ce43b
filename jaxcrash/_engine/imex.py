"""An ensemble IMEX solver for diffrax: additive Runge-Kutta with a per-lane linear implicit part.

The crash models are stiff only through linear damping links (the vehicle's M1-M2 link and the
piston between M3 and M4, eigenvalues near -2e4 and -2e3 1/s), while everything nonlinear (the
Bouc-Wen hysteresis, the voltage-dependent MR coefficients) is slow. `LinearImplicitARK` splits
the vector field of each lane exactly as

    f(t, y) = J y  +  [f(t, y) - J y]
              implicit   explicit

where `J` is that lane's Jacobian of the leading block of the state (the dynamic variables),
evaluated at the start of every step by forward-mode AD. It integrates the split with one of
Kennedy and Carpenter's additive Runge-Kutta pairs (ARK4(3)6L[2]SA by default, the tableaus of
`diffrax.KenCarp3/4/5`): the implicit part is L-stable, so the stiff links no longer bound the
step, and because it is linear every implicit stage is one solve with the LU factors of
I - h gamma J, formed once per step. No Newton iteration is needed.

**Ensembles.** The state is a 2-D array `(n_state, N)`: `N` lanes (scenarios) along the trailing
axis, all advanced with one shared step size. The lanes' Jacobians and LU factors are written
out entry by entry over the lane axis (`SparsityPattern`, `lane_jacobian`, `lu_factor`), so every
operation is a vectorised loop over the lanes. (A Jacobian shared by all lanes was measured
and rejected: lanes at different voltages differ in their stiff structure, and a mixed batch
then needed ten times the steps.)

**Failing lanes.** A lane whose step is non-finite has it rejected (its error is made infinite);
once the step size is below `min_step` such a lane is frozen and marked dead in the solver state
(`lane_alive`), its error no longer counts, and the other lanes go on.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import ClassVar

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from diffrax import AbstractLocalInterpolation

_METHODS = {
    "kencarp3": dfx.KenCarp3,
    "kencarp4": dfx.KenCarp4,
    "kencarp5": dfx.KenCarp5,
}
_ORDERS = {"kencarp3": 3, "kencarp4": 4, "kencarp5": 5}


@dataclasses.dataclass(frozen=True)
class _Tableau:
    """The coefficients of one additive Runge-Kutta pair (numpy arrays)."""

    explicit: np.ndarray  # (s, s) strictly lower
    implicit: np.ndarray  # (s, s) lower, diagonal gamma
    b: np.ndarray
    b_error: np.ndarray
    c: np.ndarray
    gamma: float
    dense: tuple  # dense-output polynomial coefficients, one row per stage


@functools.cache
def _tableau(method: str) -> _Tableau:
    solver = _METHODS[method]
    explicit, implicit = solver.tableau.tableaus
    s = len(explicit.b_sol)
    a_e, a_i = np.zeros((s, s)), np.zeros((s, s))
    for i, (row_e, row_i) in enumerate(
        zip(explicit.a_lower, implicit.a_lower, strict=True), start=1
    ):
        a_e[i, :i], a_i[i, :i] = row_e, row_i
    a_i[np.arange(s), np.arange(s)] = implicit.a_diagonal
    gammas = set(np.asarray(implicit.a_diagonal[1:]).tolist())
    assert len(gammas) == 1 and implicit.a_diagonal[0] == 0, "needs an ESDIRK implicit part"
    return _Tableau(
        explicit=a_e,
        implicit=a_i,
        b=np.asarray(explicit.b_sol, dtype=float),
        b_error=np.asarray(explicit.b_error, dtype=float),
        c=np.concatenate([[0.0], np.asarray(explicit.c, dtype=float)]),
        gamma=float(gammas.pop()),
        dense=tuple(map(tuple, np.asarray(solver.interpolation_cls.coeffs, dtype=float).tolist())),
    )


class ARKInterpolation(AbstractLocalInterpolation):
    """Dense output of one step: y(t0 + s h) = y0 + sum_j s P_j(s) k_j, with k_j = h f(Y_j)
    (the interpolants Kennedy and Carpenter give with their pairs)."""

    t0: jax.Array
    t1: jax.Array
    y0: jax.Array
    k: tuple  # (h f(Y_j) for every stage j), each shaped like y0
    coeffs: tuple = eqx.field(static=True)

    def evaluate(self, t0, t1=None, left: bool = True):
        del left
        if t1 is not None:
            return self.evaluate(t1) - self.evaluate(t0)
        s = (t0 - self.t0) / (self.t1 - self.t0)
        weights = jnp.stack([s * jnp.polyval(jnp.asarray(row), s) for row in self.coeffs])
        return self.y0 + sum(w.astype(k.dtype) * k for w, k in zip(weights, self.k, strict=True))

    def at_fraction(self, fraction: float):
        """y(t0 + fraction h) for a fraction known when tracing: its weights are constants."""
        weights = [fraction * np.polyval(row, fraction) for row in self.coeffs]
        return self.y0 + sum(float(w) * k for w, k in zip(weights, self.k, strict=True) if w != 0)


def _interpolation(coeffs):
    def build(*, t0, t1, y0, y1, k):
        del y1
        return ARKInterpolation(t0=t0, t1=t1, y0=y0, k=k, coeffs=coeffs)

    return build


def _colour(nz: np.ndarray, columns) -> tuple[tuple[int, ...], ...]:
    """Greedy colouring of `columns` into groups whose row sets are disjoint."""
    colours: list[list[int]] = []
    for j in columns:
        for group in colours:
            if not any((nz[:, j] & nz[:, k]).any() for k in group):
                group.append(j)
                break
        else:
            colours.append([j])
    return tuple(tuple(g) for g in colours)


class SparsityPattern(eqx.Module):
    """Static structure of the implicit block: which entries of d f[:n]/d y[:n] may be non-zero,
    which columns do not depend on the state (linear terms: evaluated once per solve), the
    column colourings used to evaluate the others every step (`colours`) and the constant ones
    once (`constant_colours`) with few JVPs, and the fill-in of the LU factors of
    I - h gamma J (symbolic elimination in the natural order, no pivoting).

    Build it with `SparsityPattern.of(jacobian, constant_columns)` from a Jacobian evaluated at
    a generic point (random state and parameters: a structural zero is then zero, everything
    else is not); `SparsityPattern.dense(n)` assumes nothing.
    """

    nonzero: tuple[tuple[bool, ...], ...] = eqx.field(static=True)
    colours: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    constant_colours: tuple[tuple[int, ...], ...] = eqx.field(static=True)
    factor: tuple[tuple[bool, ...], ...] = eqx.field(static=True)

    @property
    def n(self) -> int:
        return len(self.nonzero)

    @classmethod
    def of(cls, jacobian, constant_columns=()) -> SparsityPattern:
        nz = np.asarray(jacobian) != 0
        n = nz.shape[0]
        constant = [j for j in range(n) if j in set(constant_columns)]
        variable = [j for j in range(n) if j not in set(constant_columns)]
        fill = nz | np.eye(n, dtype=bool)
        for k in range(n):
            for i in range(k + 1, n):
                if fill[i, k]:
                    fill[i, k + 1 :] |= fill[k, k + 1 :]
        as_tuple = lambda a: tuple(tuple(bool(x) for x in row) for row in a)
        return cls(as_tuple(nz), _colour(nz, variable), _colour(nz, constant), as_tuple(fill))

    @classmethod
    def dense(cls, n: int) -> SparsityPattern:
        return cls.of(np.ones((n, n)))


def lane_jacobian(fn, y, pattern: SparsityPattern, colours=None, by_rows: bool = False) -> dict:
    """The non-zero entries {(i, j): (N,)} of d fn(y)[:n] / d y[:n] for every lane of `y`
    (shape (n_state, N), lanes independent) in the columns of `colours` (default: the
    state-dependent ones, `pattern.colours`), by forward-mode AD: one JVP per colour, each
    along "unit vector in every column of the colour, in every lane".

    `by_rows`: `fn` also takes and returns the state as a tuple of its rows (N,) each. Each
    colour's JVP is then taken with respect to its own rows only, the others held constant,
    so that only the operations that depend on those rows are differentiated (for the crash
    models about a third of the cost of JVPs along whole states, which carry zero tangents through
    every operation)."""
    n = pattern.n
    colours = pattern.colours if colours is None else colours
    if not colours:
        return {}
    colour_of = {j: c for c, group in enumerate(colours) for j in group}
    if by_rows:
        rows = tuple(jnp.unstack(y))
        columns = []
        for group in colours:

            def along(*entries, group=group):
                perturbed = list(rows)
                for j, entry in zip(group, entries, strict=True):
                    perturbed[j] = entry
                return fn(tuple(perturbed))[:n]

            primals = tuple(rows[j] for j in group)
            ones = tuple(jnp.ones_like(row) for row in primals)
            columns.append(jax.jvp(along, primals, ones)[1])
    else:
        directions = np.zeros((len(colours),) + y.shape[:1] + (1,))
        for c, group in enumerate(colours):
            directions[c, list(group)] = 1.0
        directions = jnp.broadcast_to(
            jnp.asarray(directions, y.dtype), (len(directions),) + y.shape
        )
        columns = jax.vmap(lambda d: jax.jvp(lambda yy: fn(yy)[:n], (y,), (d,))[1])(directions)
    return {
        (i, j): columns[colour_of[j]][i]
        for i in range(n)
        for j in colour_of
        if pattern.nonzero[i][j]
    }


@jax.jit  # traced once per signature: a step takes this product more than once
def sparse_product(entries: dict, y_top):
    """J y for every lane, J (n x n) given by its non-zero `entries` {(i, j): (N,)} and `y_top`
    the (n, N) rows it acts on."""
    y_rows = jnp.unstack(y_top)
    n = len(y_rows)
    rows = []
    for i in range(n):
        terms_i = [entries[(i, j)] * y_rows[j] for j in range(n) if (i, j) in entries]
        rows.append(sum(terms_i) if terms_i else jnp.zeros_like(y_rows[0]))
    return jnp.stack(rows)


def lu_factor(entries: dict, scale, pattern: SparsityPattern) -> dict:
    """Sparse LU factors (Doolittle, no pivoting, fill-in of `pattern.factor`) of
    I - scale * J for every lane, J given by its `entries`. Returns {(i, j): (N,)}.

    Written out entry by entry so that XLA turns it into a few vectorised loops over the lanes
    (a batched LAPACK call is far slower for many small matrices on the CPU), with a barrier
    after each elimination step so that XLA does not re-derive every entry from scratch.
    Without pivoting it is meant for matrices I - h gamma J of damped mechanical systems,
    whose pivots stay near or above 1; a zero pivot gives non-finite values, which the solver
    treats as a failed step.
    """
    n = pattern.n
    m = {}
    for i in range(n):
        for j in range(n):
            if pattern.factor[i][j]:
                value = -scale * entries[(i, j)] if (i, j) in entries else jnp.zeros(())
                m[(i, j)] = value + 1.0 if i == j else value
    for k in range(n):
        inv_pivot = 1.0 / m[(k, k)]
        for i in range(k + 1, n):
            if not pattern.factor[i][k]:
                continue
            factor = m[(i, k)] * inv_pivot
            m[(i, k)] = factor
            for j in range(k + 1, n):
                if pattern.factor[k][j]:
                    m[(i, j)] = m[(i, j)] - factor * m[(k, j)]
        m = jax.lax.optimization_barrier(m)
    return m


def lu_solve(lu: dict, b: list, pattern: SparsityPattern) -> list:
    """Solve with the factors of `lu_factor` for right-hand side rows `b` (n arrays (N,))."""
    n = pattern.n
    x = list(b)
    for i in range(n):
        for j in range(i):
            if pattern.factor[i][j]:
                x[i] = x[i] - lu[(i, j)] * x[j]
    for i in reversed(range(n)):
        for j in range(i + 1, n):
            if pattern.factor[i][j]:
                x[i] = x[i] - lu[(i, j)] * x[j]
        x[i] = x[i] / lu[(i, i)]
    return x


def dense_inverse(entries: dict, scale, pattern: SparsityPattern):
    """The inverse of I - scale * J for every lane, as one (n, n, N) array, by Gauss-Jordan
    elimination in place (no pivoting, as `lu_factor`), one column per `fori_loop` iteration:
    slower to run than `lu_factor` for thousands of lanes, much faster to compile (single
    scenarios and small batches). Every solve with it is then one product
    (`dense_inverse_solve`) instead of two triangular loops. Plain array operations, so the
    program makes no LAPACK call (a LAPACK call needs scipy imported to run, which a start-up
    would then pay for)."""
    n = pattern.n
    zero = jnp.zeros_like(next(iter(entries.values())))
    jac = jnp.stack([jnp.stack([entries.get((i, j), zero) for j in range(n)]) for i in range(n)])

    def eliminate(k, m):
        inv_pivot = 1.0 / m[k, k]  # (N,)
        row = (m[k] * inv_pivot).at[k].set(inv_pivot)  # (n, N)
        column = m[:, k]
        m = (m - column[:, None] * row[None]).at[:, k].set(-column * inv_pivot)
        return m.at[k].set(row)

    matrix = jnp.eye(n, dtype=jac.dtype)[:, :, None] - scale * jac
    return jax.lax.fori_loop(0, n, eliminate, matrix)


def dense_inverse_solve(inverse, b: list, pattern: SparsityPattern) -> list:
    """Solve with the inverse of `dense_inverse` for right-hand side rows `b` (n arrays
    (N,))."""
    return list(jnp.unstack(jnp.sum(inverse * jnp.stack(b)[None], axis=1)))


class LinearImplicitARK(dfx.AbstractAdaptiveSolver):
    """IMEX additive Runge-Kutta with a per-lane linear implicit part (see the module doc).

    **Arguments:**

    - `pattern`: `SparsityPattern` of the implicit block (its size n: the leading n rows of
      the state).
    - `method`: `"kencarp4"` (default, order 4 with an embedded order 3), `"kencarp3"` or
      `"kencarp5"`.
    - `min_step`: [s] a lane whose step is still non-finite at a step size below this is frozen
      and marked dead.
    - `unroll_stages`: write the stages out (faster to run) instead of looping over them
      (faster to compile).
    - `dense_factor`: invert I - h gamma J as a dense matrix in a loop over its columns
      (`dense_inverse`) instead of the sparse elimination written out entry by entry (much
      faster to compile, slower to run for large ensembles).
    - `by_rows`: the term's vector field also takes and returns the state as a tuple of its
      rows (N,) each; the Jacobian is then evaluated one colour of rows at a time, see
      `lane_jacobian`.
    - `rate_tolerance`, `rate_rows`, `rate_factor`: the rates dy/dt of the state rows
      `rate_rows` are held as well to `rate_factor` times the tolerances
      `rate_tolerance = (rtol, atol)` (those of the step-size controller), see
      `_with_rate_error`; None turns this off.
    """

    pattern: SparsityPattern
    method: str = eqx.field(static=True, default="kencarp4")
    min_step: float = eqx.field(static=True, default=1e-9)
    unroll_stages: bool = eqx.field(static=True, default=False)
    dense_factor: bool = eqx.field(static=True, default=False)
    by_rows: bool = eqx.field(static=True, default=False)
    rate_tolerance: tuple[float, float] | None = eqx.field(static=True, default=None)
    rate_rows: tuple[int, ...] = eqx.field(static=True, default=())
    rate_factor: float = eqx.field(static=True, default=1.0)

    term_structure: ClassVar = dfx.AbstractTerm

    def __check_init__(self):
        if self.method not in _METHODS:
            raise ValueError(f"method {self.method!r} is invalid: allowed are {sorted(_METHODS)}")

    @property
    def interpolation_cls(self):  # pyright: ignore
        return _interpolation(_tableau(self.method).dense)

    def order(self, terms):
        return _ORDERS[self.method]

    def _jacobian(self, terms, t, y, args, colours=None):
        def fn(yy):
            return terms.vf(t, yy, args)

        entries = lane_jacobian(fn, y, self.pattern, colours, by_rows=self.by_rows)
        return jax.lax.stop_gradient(entries)

    def init(self, terms, t0, t1, y0, args):
        f0 = terms.vf(t0, y0, args)
        alive = jnp.ones(y0.shape[-1], dtype=bool)
        constant = self._jacobian(terms, t0, y0, args, self.pattern.constant_colours)
        return f0, alive, constant

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def lane_alive(self, solver_state) -> jax.Array:
        """(N,) bool: False for lanes frozen after a non-finite step."""
        return solver_state[1]

    def end_rate(self, solver_state):
        """dy/dt at the end of the last step (kept for the next step's first stage)."""
        return solver_state[0]

    def _solve(self, lu, rhs: list) -> list:
        return (dense_inverse_solve if self.dense_factor else lu_solve)(lu, rhs, self.pattern)

    def _implicit_part(self, jac, y_top):
        """J y on the implicit rows, from the sparse entries."""
        return sparse_product(jac, y_top)

    def _stage(self, terms, t, h, y0, args, lu, rhs_top, rhs_bottom):
        tab = _tableau(self.method)
        top = jnp.stack(self._solve(lu, jnp.unstack(rhs_top)))
        k = (top - rhs_top) / (h * tab.gamma)
        return terms.vf(t, jnp.concatenate([top, rhs_bottom]), args), k

    def _stages_unrolled(self, terms, t0, h, y0, args, f0, jac, lu):
        tab = _tableau(self.method)
        n = self.pattern.n
        stages_f, stages_k = [f0], [self._implicit_part(jac, y0[:n])]
        for i in range(1, len(tab.b)):
            rhs = y0
            for j in range(i):
                if tab.explicit[i, j] != 0:
                    rhs = rhs + (h * tab.explicit[i, j]) * stages_f[j]
            rhs_top = rhs[:n]
            for j in range(i):
                if tab.implicit[i, j] != tab.explicit[i, j]:
                    rhs_top = (
                        rhs_top + (h * (tab.implicit[i, j] - tab.explicit[i, j])) * stages_k[j]
                    )
            f, k = self._stage(terms, t0 + tab.c[i] * h, h, y0, args, lu, rhs_top, rhs[n:])
            stages_f.append(f)
            stages_k.append(k)
        return stages_f

    def _stages_looped(self, terms, t0, h, y0, args, f0, jac, lu):
        tab = _tableau(self.method)
        n, s = self.pattern.n, len(tab.b)
        a_e = jnp.asarray(tab.explicit, y0.dtype)
        a_ie = jnp.asarray(np.tril(tab.implicit, -1) - tab.explicit, y0.dtype)
        c = jnp.asarray(tab.c, y0.dtype)
        f_buf = jnp.zeros((s,) + y0.shape, y0.dtype).at[0].set(f0)
        k_buf = (
            jnp.zeros((s, n) + y0.shape[1:], y0.dtype).at[0].set(self._implicit_part(jac, y0[:n]))
        )

        def body(i, bufs):
            f_buf, k_buf = bufs
            rhs = y0 + h * jnp.tensordot(a_e[i], f_buf, axes=1)
            rhs_top = rhs[:n] + h * jnp.tensordot(a_ie[i], k_buf, axes=1)
            f, k = self._stage(terms, t0 + c[i] * h, h, y0, args, lu, rhs_top, rhs[n:])
            return f_buf.at[i].set(f), k_buf.at[i].set(k)

        f_buf, _ = jax.lax.fori_loop(1, s, body, (f_buf, k_buf))
        return [f_buf[i] for i in range(s)]

    def _with_rate_error(self, jac, lu, y0, y1, f0, f1, y_error):
        """Make the error estimate of the rows `rate_rows` also answer for their rates.

        A rate's error is (J e)_i, with e the state's error estimate filtered through
        (I - h gamma J)^-1 (so that stiff components are not overstated). Where, relative to
        `rate_factor` times the tolerances on the rates, it exceeds the state's own relative
        error, the state's error is replaced by it, rescaled to the state's units.
        Needed where a rate is an observable: a deceleration's stiff part (the fast damped
        links) is a large multiple of a small velocity difference, so velocities accurate to
        the tolerance can leave decelerations far less accurate in a fast transient.
        """
        rtol, atol = self.rate_tolerance
        rows = np.asarray(self.rate_rows)
        n = self.pattern.n
        filtered = jnp.stack(self._solve(lu, jnp.unstack(y_error[:n])))
        rate_err = self._implicit_part(jac, filtered)[rows]
        err = y_error[rows]
        scale_y = atol + rtol * jnp.maximum(jnp.abs(y0[rows]), jnp.abs(y1[rows]))
        rates = jnp.maximum(jnp.abs(f0[rows]), jnp.abs(f1[rows]))
        scale_f = self.rate_factor * (atol + rtol * rates)
        worse = jnp.abs(rate_err) * scale_y > jnp.abs(err) * scale_f
        return y_error.at[rows].set(jnp.where(worse, rate_err * (scale_y / scale_f), err))

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        tab = _tableau(self.method)
        pattern = self.pattern
        f0, alive, constant = solver_state
        f0 = jax.lax.cond(made_jump, lambda: terms.vf(t0, y0, args), lambda: f0)
        jac = {**constant, **self._jacobian(terms, t0, y0, args)}
        h = t1 - t0
        hg = h * tab.gamma
        lu = (dense_inverse if self.dense_factor else lu_factor)(jac, hg, pattern)

        if self.unroll_stages:
            stages_f = self._stages_unrolled(terms, t0, h, y0, args, f0, jac, lu)
        else:
            stages_f = self._stages_looped(terms, t0, h, y0, args, f0, jac, lu)
        y1 = y0 + sum((h * float(b)) * f for b, f in zip(tab.b, stages_f, strict=True) if b != 0)
        y_error = sum(
            (h * float(e)) * f for e, f in zip(tab.b_error, stages_f, strict=True) if e != 0
        )
        f1 = terms.vf(t1, y1, args)
        if self.rate_tolerance is not None:
            y_error = self._with_rate_error(jac, lu, y0, y1, f0, f1, y_error)

        lane_finite = jnp.all(jnp.isfinite(y1), axis=0) & jnp.all(jnp.isfinite(f1), axis=0)
        dies = alive & ~lane_finite & (h < self.min_step)
        alive = alive & ~dies
        ok = alive & lane_finite
        y1 = jnp.where(ok, y1, y0)
        f1 = jnp.where(ok, f1, f0)
        y_error = jnp.where(ok, y_error, jnp.where(alive, jnp.inf, 0.0))
        dense_info = {"y0": y0, "y1": y1, "k": tuple(h * f for f in stages_f)}
        return y1, y_error, dense_info, (f1, alive, constant), dfx.RESULTS.successful
