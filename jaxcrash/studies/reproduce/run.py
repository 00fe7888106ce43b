"""`jaxcrash reproduce`: the paper's Tables 4-8 and Figs. 11-19 regenerated, with a report of
every deviation from the published numbers, an energy breakdown per element and the
crash-engineering metrics.

Every table value comes from one batched `jaxcrash.peaks` call per model over the paper's grid
(speeds 35/45/65/85 km/h x voltages 0-2.5 V); the figures and the energy breakdown from
`jaxcrash.simulate` on a 0.1 ms grid. Nothing is tuned to the paper: the equations and
parameters are those printed (docs/model.md). This module makes the solves (`Results`) and the
comparisons with the paper's statements; `jaxcrash.studies.reproduce.report` writes the
tables, figures and report from them.
"""

from __future__ import annotations

from pathlib import Path

import equinox as eqx
import jax
import numpy as np

from jaxcrash._engine.api import peaks, simulate
from jaxcrash._model.crash_metrics import crash_metrics_from_histories, time_to_stop
from jaxcrash._model.models import BaseModel, ProposedModel
from jaxcrash._output import check_out_folder, output_folder
from jaxcrash._units import KMH
from jaxcrash.studies.reproduce import paper, tables
from jaxcrash.studies.reproduce.figures import PaperHistories
from jaxcrash.studies.reproduce.report import write_figures, write_report, write_tables

HISTORY_POINTS = 3001  # 0.1 ms over 0.3 s
T_END = 0.3

# Energy of the whole vehicle grouped by element, from `Trajectory.energy_J` (keys per model)
ENERGY_GROUPS = (
    ("bumper damper c", ("bumper.c",), "dissipated"),
    ("bumper spring k", ("bumper.k",), "elastic"),
    ("MR absorbers (2)", ("mr.c0", "mr.c1", "mr.hysteretic", "mr.k0", "mr.k1"), "net work"),
    ("springs k2 (2)", ("spring.k2",), "elastic"),
    ("piston-cylinder dampers c3 (2)", ("piston.c3",), "dissipated"),
    ("piston-cylinder springs k3 (2)", ("piston.k3",), "elastic"),
    ("vehicle dampers c1b, c2b, c3b", ("vehicle.c1b", "vehicle.c2b", "vehicle.c3b"), "dissipated"),
    ("vehicle springs k1b, k2b, k3b", ("vehicle.k1b", "vehicle.k2b", "vehicle.k3b"), "elastic"),
    ("kinetic energy left", ("kinetic",), "kinetic"),
)


def _without_mr(model: ProposedModel) -> ProposedModel:
    """The proposed model with the MR absorber's force removed (a damper of 1e-6 N s/m)."""
    return model.with_params(
        {
            "mr.c0a": 1e-6,
            "mr.c0b": 0.0,
            "mr.alpha_a": 0.0,
            "mr.alpha_b": 0.0,
            "mr.k1": 0.0,
            "mr.k0": 0.0,
        }
    )


ABLATIONS = (  # (label, proposed model -> variant, voltage); the first is the base model
    ("base model", None, 0.0),
    ("proposed, 2.5 V (the paper's design)", lambda m: m, 2.5),
    ("proposed, 0 V", lambda m: m, 0.0),
    ("proposed without the MR absorber's force", _without_mr, 2.5),
    ("proposed without the spring (k2 = 0)", lambda m: m.with_params({"absorber.k2": 0.0}), 2.5),
    (
        "proposed without the piston-cylinder (c3 = k3 = 0)",
        lambda m: m.with_params({"absorber.c3": 0.0, "absorber.k3": 0.0}),
        2.5,
    ),
    (
        "proposed without the piston damper (c3 = 0)",
        lambda m: m.with_params({"absorber.c3": 0.0}),
        2.5,
    ),
)


def _lanes(batch, index):
    """Lane(s) `index` (an int or a slice) of every leaf of a batched result."""
    return jax.tree.map(lambda leaf: leaf[index], batch)


def _stack_models(models, repeat: int):
    """One model whose parameters are batched over lanes: every model's parameters repeated
    `repeat` times (all models of one class)."""
    names = [k for k, v in models[0].params().items() if eqx.is_array(v)]
    stacked = {k: np.repeat([float(m.params()[k]) for m in models], repeat) for k in names}
    return models[0].with_params(stacked)


class Results:
    """Everything the reproduction writes, computed once."""

    def __init__(self, speeds_kmh=paper.SPEEDS_KMH, voltages=paper.VOLTAGES, settings=None):
        options = {} if settings is None else {"settings": settings}
        self.speeds_kmh, self.voltages = tuple(speeds_kmh), tuple(voltages)
        speeds = np.asarray(self.speeds_kmh) * KMH
        grid_s, grid_v = (a.ravel() for a in np.meshgrid(speeds, voltages, indexing="ij"))
        self.base_model, self.proposed_model = BaseModel(), ProposedModel()
        self.grid = tables.PaperGrid(
            peaks(self.base_model, speeds, **options),
            peaks(self.proposed_model, grid_s, grid_v, **options),
            self.speeds_kmh,
            self.voltages,
        )
        history = {"t_end": T_END, "n_points": HISTORY_POINTS, **options}
        self.voltage_speed_kmh = self.speeds_kmh[0]
        # one solve for both proposed-model series (fewer shapes to compile)
        n = len(speeds)
        both = simulate(
            self.proposed_model,
            np.concatenate([speeds, np.full(len(voltages), self.voltage_speed_kmh * KMH)]),
            np.concatenate([np.full(n, tables.TABLE_VOLTAGE), np.asarray(voltages)]),
            **history,
        )
        self.histories = PaperHistories(
            simulate(self.base_model, speeds, **history),
            _lanes(both, slice(0, n)),
            _lanes(both, slice(n, None)),
            self.speeds_kmh,
            self.voltages,
            self.voltage_speed_kmh,
        )
        self.crash = {
            name: crash_metrics_from_histories(tr.t, tr.x, tr.v, tr.a)
            for name, tr in (("base", self.histories.base), ("proposed", self.histories.speeds))
        }
        self.reconciliation = reconcile_base_table4(self.base_model, options)
        # The Table 3 misprint hypothesis (vehicle.k as run, see jaxcrash.studies.reproduce.paper).
        self.refit_name = "vehicle.k"
        self.refit_factor = paper.TABLE3_K_AS_RUN / float(self.base_model.vehicle.k)
        as_run = {"vehicle.k": paper.TABLE3_K_AS_RUN}
        refit = self.proposed_model.with_params(as_run)
        self.refit_base = peaks(self.base_model.with_params(as_run), speeds, **options)
        # every proposed-model variant (ablations and the refit) in one batch
        variants = [(make(self.proposed_model), v) for _, make, v in ABLATIONS[1:]]
        variants.append((refit, tables.TABLE_VOLTAGE))
        batch = _stack_models([m for m, _ in variants], len(speeds))
        lanes_s = np.tile(speeds, len(variants))
        lanes_v = np.repeat([v for _, v in variants], len(speeds))
        p = peaks(batch, lanes_s, lanes_v, **options)
        decel = np.asarray(p.deceleration_ms2)[:, 3].reshape(len(variants), n)
        crush = np.asarray(p.displacement_m)[:, 2].reshape(len(variants), n)
        base = self.grid.base
        self.ablations = [
            (
                ABLATIONS[0][0],
                np.asarray(base.deceleration_ms2)[:, 3],
                np.asarray(base.displacement_m)[:, 2],
            )
        ]
        self.ablations += [
            (label, decel[k], crush[k]) for k, (label, _, _) in enumerate(ABLATIONS[1:])
        ]
        self.refit_proposed = _lanes(p, (len(variants) - 1) * n)  # the refit at 35 km/h

    # ---- what the report needs -----------------------------------------------------------

    def table_rows(self) -> dict[int, list[dict]]:
        """{table number: its rows (`jaxcrash.studies.reproduce.tables`)} of Tables 4-8."""
        return {n: build(self.grid) for n, build in tables.BUILDERS.items()}

    def energy_breakdown(self, which: str) -> list[tuple[str, np.ndarray, str]]:
        """[(element, energy at t_end per speed as % of the initial kinetic energy, kind)]."""
        tr = self.histories.base if which == "base" else self.histories.speeds
        ke0 = np.asarray(tr.energy_J["kinetic"])[:, 0]
        out = []
        for label, keys, kind in ENERGY_GROUPS:
            present = [k for k in keys if k in tr.energy_J]
            if not present:
                continue
            total = sum(np.asarray(tr.energy_J[k])[:, -1] for k in present)
            out.append((label, 100.0 * total / ke0, kind))
        return out


def reconcile_base_table4(model: BaseModel, options: dict, speed_kmh: float = 45.0):
    """Which single vehicle parameter, changed alone, best reconciles the base model's peak
    displacements of M1-M3 with Table 4 (at 45 km/h; the base model is linear, so every speed
    gives the same answer, and 35 km/h holds the misprint). Linearised in log space, the
    sensitivities by central differences (one batch); only changes within a factor of 2 count
    as plausible: [(name, factor, worst residual of the three, in %)], best first."""
    names = list(model.param_names())
    values = np.array([float(model.params()[k]) for k in names])
    h = 1e-3  # step in ln(parameter)
    lanes = [values]
    for k in range(len(names)):
        for sign in (1.0, -1.0):
            changed = values.copy()
            changed[k] *= np.exp(sign * h)
            lanes.append(changed)
    batch = model.with_params(dict(zip(names, np.array(lanes).T, strict=True)))
    p = peaks(batch, np.full(len(lanes), speed_kmh * KMH), **options)
    log_x = np.log(np.asarray(p.displacement_m)[:, :3])
    i = paper.SPEEDS_KMH.index(speed_kmh)
    published = np.array([paper.TABLE4_M[(f"M{m}", "base")][i] for m in (1, 2, 3)])
    target = np.log(published) - log_x[0]
    fits = []
    for k, name in enumerate(names):
        e = (log_x[1 + 2 * k] - log_x[2 + 2 * k]) / (2 * h)
        if not np.any(np.abs(e) > 1e-3):
            continue
        change = float(e @ target / (e @ e))
        if not 0.5 <= np.exp(change) <= 2.0:
            continue
        residual = 100.0 * float(np.max(np.abs(e * change - target)))
        fits.append((name, float(np.exp(change)), residual))
    return sorted(fits, key=lambda fit: fit[2])


def _reduction(base, proposed):
    return 100.0 * (base - proposed) / base


def statement_comparisons(results: Results) -> list[dict]:
    """Each statement of the paper's text next to the simulator's value(s)."""
    r, n = results, len(results.speeds_kmh)
    base = [tables.peaks_at(r.grid, "base", i)[0] for i in range(n)]
    prop = [tables.peaks_at(r.grid, "proposed", i)[0] for i in range(n)]
    at35 = [_lanes(r.grid.proposed, r.grid.lane(0, v)) for v in r.voltages]
    v4_stop = {  # the occupant's velocity first reaches zero
        name: np.asarray(time_to_stop(tr.t, tr.v[..., 3]))
        for name, tr in (("base", r.histories.base), ("proposed", r.histories.speeds))
    }
    ours = {
        "m3_displacement_35": (base[0].displacement_m[2], prop[0].displacement_m[2]),
        "m3_deceleration_reduction": [
            _reduction(b.deceleration_ms2[2], p.deceleration_ms2[2]) for b, p in zip(base, prop)
        ],
        "m4_settling_time": (v4_stop["base"][0], v4_stop["proposed"][0]),
        "m4_deceleration_reduction": [
            _reduction(b.deceleration_ms2[3], p.deceleration_ms2[3]) for b, p in zip(base, prop)
        ],
        "m4_peak_intrusion_time": (base[0].displacement_time_s[3], prop[0].displacement_time_s[3]),
        "m4_peak_intrusion_time_increase": [
            _reduction(b.displacement_time_s[3], p.displacement_time_s[3])
            for b, p in zip(base, prop)
        ],
        "m4_peak_deceleration_time_reduction": [
            _reduction(b.deceleration_time_s[3], p.deceleration_time_s[3])
            for b, p in zip(base, prop)
        ],
        "bumper_force_range": (prop[0].force_N["bumper"], prop[-1].force_N["bumper"]),
        "m1_displacement_range": (prop[0].displacement_m[0], prop[-1].displacement_m[0]),
        "spring_force_range": (prop[0].force_N["spring"], prop[-1].force_N["spring"]),
        "spring_displacement_range": (prop[0].displacement_m[2], prop[-1].displacement_m[2]),
        "piston_force_range": (prop[0].force_N["piston"], prop[-1].force_N["piston"]),
        "piston_displacement_range": (prop[0].displacement_m[3], prop[-1].displacement_m[3]),
        "mr_force_range_speeds": (prop[0].force_N["mr"], prop[-1].force_N["mr"]),
        "mr_energy_range_speeds": (prop[0].mr_energy_paper_J, prop[-1].mr_energy_paper_J),
        "mr_displacement_range": (prop[0].displacement_m[1], prop[-1].displacement_m[1]),
        "mr_force_range_voltages": (at35[0].force_N["mr"], at35[-1].force_N["mr"]),
        "mr_energy_range_voltages": (at35[0].mr_energy_paper_J, at35[-1].mr_energy_paper_J),
        "mr_displacement_35": (prop[0].displacement_m[1],),
        "table7_range": (
            np.min(r.grid.proposed.force_N["mr"]),
            np.max(r.grid.proposed.force_N["mr"]),
        ),
        "table8_range": (
            np.min(r.grid.proposed.mr_energy_paper_J),
            np.max(r.grid.proposed.mr_energy_paper_J),
        ),
    }
    rows = []
    for s in paper.STATEMENTS:
        value = [float(x) for x in np.atleast_1d(ours[s.key])]
        if len(value) > len(s.values):  # one stated number for every speed: compare each
            published = s.values * len(value)
        else:
            published = s.values
        deviation = [100.0 * (v - p) / p if p else float("nan") for v, p in zip(value, published)]
        rows.append({"statement": s, "ours": value, "deviation_pct": deviation})
    return rows


def reproduce(out, settings=None, progress=None) -> list[Path]:
    """Regenerate the paper's tables and figures and the deviation report under `out`;
    returns the files written. Each file is written atomically, report.md last; the folder is
    created only once the simulations are done (and removed again if writing fails before
    anything is in it). `OutputError` before any work where `out` is not a usable folder."""
    out = check_out_folder(out)
    say = progress or (lambda message: None)
    say("simulating the paper's scenarios")
    results = Results(settings=settings)
    rows = results.table_rows()
    comparisons = statement_comparisons(results)
    with output_folder(out):
        say("writing tables")
        written = write_tables(rows, out)
        say("drawing figures")
        written += write_figures(results.histories, out)
        say("writing the report")
        written += write_report(results, rows, comparisons, out)
    return written
