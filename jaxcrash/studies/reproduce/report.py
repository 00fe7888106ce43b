"""The reproduction report (`report.md`): every number the paper states beside ours, the
deviations with their most likely causes, the energy breakdown per element, what reduces the
occupant's deceleration, and the crash-engineering metrics.

Also the files of the tables (`tables/tableN.csv`, `.md`) and figures (`figures/figNN.png`).
The numbers are computed before (`jaxcrash.studies.reproduce.run`: its `Results`, their table
rows and the statement comparisons come in as arguments; nothing is simulated here); the
causes are the explanations the project's analysis gives for each kind of deviation
(docs/model.md, "Known inconsistencies").
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxcrash._model.crash_metrics import CRASH_METRIC_NAMES, CRASH_METRIC_UNITS, time_to_stop
from jaxcrash._output import atomic_write_text, markdown_table, versions
from jaxcrash._units import G
from jaxcrash.studies.reproduce import paper, tables
from jaxcrash.studies.reproduce.figures import FIGURES

THRESHOLD_PCT = 1.0


class Evidence:
    """The computed facts the explanations quote, from a run's `Results`."""

    def __init__(self, results):
        r = results
        self.fits = r.reconciliation[:3]  # the plausible single changes, best first
        self.refit = (r.refit_name, r.refit_factor, r.refit_proposed)
        x = np.asarray(r.refit_base.displacement_m)[:, :3]
        published = np.array(
            [paper.TABLE4_M[(f"M{m}", "base")] for m in (1, 2, 3)]
        ).T  # (speeds, masses)
        deviation = np.abs(x / published - 1)
        deviation[0, 1] = 0.0  # the 35 km/h M2 misprint
        self.refit_base_worst = 100.0 * float(deviation.max())
        stops = np.asarray(time_to_stop(r.histories.base.t, r.histories.base.v[..., 3]))
        self.base_first_stop = float(stops[0])
        grid = r.grid
        lane = grid.lane
        mr0 = float(np.asarray(grid.proposed.force_N["mr"])[lane(0, 0.0)])
        mr25 = float(np.asarray(grid.proposed.force_N["mr"])[lane(0, 2.5)])
        e0 = float(np.asarray(grid.proposed.mr_energy_paper_J)[lane(0, 0.0)])
        e25 = float(np.asarray(grid.proposed.mr_energy_paper_J)[lane(0, 2.5)])
        self.force_ratio, self.energy_ratio = mr0 / mr25, e0 / e25
        f_stated = next(s for s in paper.STATEMENTS if s.key == "mr_force_range_voltages").values
        e_stated = next(s for s in paper.STATEMENTS if s.key == "mr_energy_range_voltages").values
        self.paper_force_ratio = f_stated[0] / f_stated[1]
        self.paper_energy_ratio = e_stated[0] / e_stated[1]
        b3 = float(np.asarray(grid.base.deceleration_ms2)[0, 2])
        p3 = float(np.asarray(grid.proposed.deceleration_ms2)[lane(0, 2.5), 2])
        self.m3_increase = (p3 - b3) / b3
        self.m3_relative_to_proposed = (p3 - b3) / p3
        times = np.asarray(grid.proposed.displacement_time_s)[lane(0, 2.5), 3]
        self.proposed_intrusion_time = float(times)
        self.decel_times = (
            float(np.asarray(grid.base.deceleration_time_s)[0, 3]),
            float(np.asarray(grid.proposed.deceleration_time_s)[lane(0, 2.5), 3]),
        )

    def fit_text(self) -> str:
        parts = [
            f"{name} x{factor:.3f} (worst residual {res:.2f} %)" for name, factor, res in self.fits
        ]
        return "; ".join(parts)

    def refit_text(self) -> str:
        name, factor, p = self.refit
        x = np.asarray(p.displacement_m)
        table = [paper.TABLE4_M[(f"M{m}", "proposed")][0] for m in (1, 2, 3)]
        devs = ", ".join(f"{100 * (x[m] / table[m] - 1):+.1f} %" for m in range(3))
        return (
            f"with {name} = {paper.TABLE3_K_AS_RUN:,.2f} N/m (x{factor:.3f}: Table 3's "
            "48,344.98 with its first digit read as 7) the base model's M1-M3 deviate at most "
            f"{self.refit_base_worst:.2f} % from Table 4 at every speed (35 km/h M2 aside), the "
            f"proposed model's M1-M3 at 35 km/h {devs}, and M4 peaks at "
            f"{float(p.displacement_time_s[3]):.4f} s"
        )


PARAMETERS = (
    "parameters, not numerics: the deviation is the same at every speed, and the base model is "
    "linear (its peaks scale exactly with the speed; ours match its exact matrix-exponential "
    "solution to 1e-6). Linearised single-parameter changes that come close: {fits}. But one "
    "misprint explains it all: {refit}. The paper's simulations most likely ran with "
    "k = 78,344.98 N/m; jaxcrash keeps Table 3 as printed"
)


def explain_row(ev: Evidence, table: int, row: dict) -> tuple[str, str]:
    """Most likely cause of one table row's deviation of more than 1 %: (label, text)."""
    q, model, speed = row["quantity"], row["model"], row["speed_kmh"]
    if table == 4 and q == "displacement_M2" and model == "base" and speed == 35.0:
        scaled = paper.TABLE4_M[("M2", "base")][1] * 35.0 / 45.0
        return "misprint", (
            f"printing error: linear scaling of the paper's own 45 km/h value gives "
            f"{scaled:.4f} m, so 0.5940 is most likely a digit swap of 0.5094; the rest "
            "of the deviation is that of the other speeds"
        )
    if table in (4, 6, 7) or q == "displacement_M4":
        return "parameters", PARAMETERS.format(fits=ev.fit_text(), refit=ev.refit_text())
    if q == "displacement_time_M4" and model == "base":
        return "first maximum", (
            f"definition: x4 has a first local maximum when the cabin first stops "
            f"(v4 = 0 at {ev.base_first_stop:.4f} s, within "
            f"{100 * abs(ev.base_first_stop / 0.076 - 1):.1f} % of the paper's 0.076 s) and "
            "its global maximum over 0.3 s later, when the cabin swings forward again on "
            "the vehicle spring k3b; the paper reports the first, Table 5 here the global "
            "maximum"
        )
    if q == "displacement_time_M4":
        return "proposed intrusion time", (
            "the first and the global maximum coincide here; the paper's 0.147 s is "
            "earlier, in line with the different vehicle parameters that also lower its "
            f"peaks ({ev.refit_text()})"
        )
    if q == "displacement_time_M4_reduction":
        first, proposed = ev.base_first_stop, ev.proposed_intrusion_time
        return "intrusion time ratio", (
            "follows from the two times above: the paper's 93.42 % is (0.147 - 0.076) / 0.076, "
            "with the base model's first local maximum; ours with the first local maximum "
            f"({first:.4f} s) and the proposed model's maximum ({proposed:.4f} s) is "
            f"{100 * (proposed / first - 1):.1f} %"
        )
    if q == "deceleration_time_M4_reduction":
        base_t, proposed_t = ev.decel_times
        ours = 100 * (base_t - proposed_t) / base_t
        return "deceleration time ratio", (
            f"a ratio of two peak times ({base_t:.4f} s and {proposed_t:.4f} s at 35 km/h) that "
            "shift with the parameter difference that moves every peak (Table 4): "
            f"{ours - 10.71:+.1f} percentage points from the paper's 10.71 %"
        )
    if table == 8:
        return "MR energy definition", ENERGY.format(ev=ev)
    return "not explained", "no explanation found"


ENERGY = (
    "definition of the MR energy: eq. 21 does not say which displacement is integrated nor "
    "whether the maximum or the final running integral is reported. The MR forces agree with "
    "the paper's voltage dependence (0 V / 2.5 V at 35 km/h: ours {ev.force_ratio:.3f}, paper "
    "{ev.paper_force_ratio:.3f}) while the energies do not (ours {ev.energy_ratio:.3f}, paper "
    "{ev.paper_energy_ratio:.3f}), so the difference is in how the paper integrated, not in the "
    "absorber model; the remaining 2.5 V difference is that of the forces and displacements"
)


def explain_statement(ev: Evidence, key: str) -> tuple[str, str]:
    """Most likely cause of a stated number's deviation of more than 1 %: (label, text)."""
    if key in (
        "m3_displacement_35",
        "m1_displacement_range",
        "spring_displacement_range",
        "piston_displacement_range",
        "mr_displacement_range",
        "mr_displacement_35",
        "spring_force_range",
        "piston_force_range",
        "mr_force_range_speeds",
        "mr_force_range_voltages",
        "table7_range",
    ):
        return "parameters", PARAMETERS.format(fits=ev.fit_text(), refit=ev.refit_text())
    if key == "m3_deceleration_reduction":
        return "M3 deceleration sign", (
            f"sign and reference: the proposed model's M3 deceleration is "
            f"{100 * ev.m3_increase:.1f} % HIGHER than the base model's; relative to the "
            f"proposed value that increase is {100 * ev.m3_relative_to_proposed:.1f} %, "
            "the paper's 8.2 %: most likely the paper divided by the proposed value and "
            "called the increase a reduction"
        )
    if key == "m4_settling_time":
        return "settling time", (
            "read as the first time the cabin's velocity reaches zero: the base model "
            "agrees within a few percent; the paper's 0.1105 s for the proposed model is "
            "earlier than its own peak-intrusion time 0.147 s, which cannot be if settling "
            "means v4 = 0 (x4 peaks when v4 = 0): the paper's two numbers disagree with "
            "each other"
        )
    if key in ("m4_peak_intrusion_time", "m4_peak_intrusion_time_increase"):
        return explain_row(
            ev, 5, {"quantity": "displacement_time_M4", "model": "base", "speed_kmh": 35.0}
        )
    if key == "m4_peak_deceleration_time_reduction":
        return explain_row(
            ev,
            5,
            {
                "quantity": "deceleration_time_M4_reduction",
                "model": "proposed_vs_base",
                "speed_kmh": 35.0,
            },
        )
    if key in ("mr_energy_range_speeds", "mr_energy_range_voltages", "table8_range"):
        return "MR energy definition", ENERGY.format(ev=ev)
    return "not explained", "no explanation found"


def _fmt(value: float, unit: str) -> str:
    if value is None or not np.isfinite(value):
        return "n/a"
    if unit == "N":
        return f"{value / 1e3:.4g} kN"
    if unit == "J":
        return f"{value / 1e3:.4g} kJ"
    if unit == "%":
        return f"{value:.3g} %"
    return f"{value:.4g} {unit}"


def write_tables(rows: dict[int, list[dict]], out: Path) -> list[Path]:
    """tables/tableN.csv and tables/tableN.md under `out` for every {N: rows} of `rows`
    (`Results.table_rows`), each atomically; returns the paths."""
    folder = out / "tables"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for number, table in rows.items():
        csv_path, md_path = folder / f"table{number}.csv", folder / f"table{number}.md"
        tables.write_csv(table, csv_path)
        atomic_write_text(
            md_path, tables.markdown(table, f"Table {number}: {tables.TABLE_TITLES[number]}")
        )
        written += [csv_path, md_path]
    return written


def write_figures(histories, out: Path) -> list[Path]:
    """figures/figNN.png under `out`, Figs. 11-19 drawn from the `PaperHistories`, each
    atomically; returns the paths."""
    folder = out / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for number, draw in FIGURES.items():
        path = folder / f"fig{number}.png"
        draw(histories, path)
        written.append(path)
    return written


def write_report(results, rows, comparisons, out: Path) -> list[Path]:
    """report.md under `out` (atomically); returns its path in a list. `results`: the run's
    `Results`; `rows`: their table rows; `comparisons`: the statement comparisons
    (`jaxcrash.studies.reproduce.run.statement_comparisons`)."""
    path = out / "report.md"
    atomic_write_text(path, render(results, rows, comparisons))
    return [path]


def render(results, rows, comparisons) -> str:
    """report.md's text (arguments as for `write_report`)."""
    version = versions()["jaxcrash"]
    lines = [
        "# Reproduction of the paper's results",
        "",
        (
            f"Generated by `jaxcrash reproduce` (jaxcrash {version}). Every simulated number "
            "comes from the equations and parameters as printed (docs/model.md); nothing is tuned "
            "to the paper. Proposed model at 2.5 V where the paper's table has one voltage; forces "
            "and MR energies are those of ONE absorber system (the car has two in parallel, as the "
            "paper's Sect. 4.2 computes them). Deviation = (ours - paper) / paper."
        ),
        "",
    ]
    evidence = Evidence(results)
    lines += _tables_section(rows, evidence)
    lines += _statements_section(evidence, comparisons)
    lines += _energy_section(results)
    lines += _ablation_section(results)
    lines += _crash_section(results)
    lines += _inconsistencies_section()
    return "\n".join(lines) + "\n"


def _tables_section(table_rows, ev: Evidence) -> list[str]:
    lines = ["## Tables 4-8 against the published values", ""]
    summary, explained = [], []
    for number, rows in table_rows.items():
        compared = [r for r in rows if r["paper_value"] != ""]
        devs = [abs(r["deviation_pct"]) for r in compared]
        above = [r for r in compared if abs(r["deviation_pct"]) > THRESHOLD_PCT]
        worst = f"{max(devs):.2f} %" if devs else "n/a"
        summary.append((number, len(compared), worst, len(above)))
        explained += [(number, r) for r in above]
    columns = ("table", "values compared with the paper", "largest deviation", "above 1 %")
    lines += markdown_table(columns, summary, columns[1:])
    lines += [
        "",
        "Every value above 1 % and its most likely cause (explained below the table):",
        "",
    ]
    causes, cells = {}, []
    for number, r in explained:
        cause, text = explain_row(ev, number, r)
        causes.setdefault(cause, text)
        voltage = "" if r["voltage"] == "" else f"{r['voltage']:g}"
        cells.append(
            (
                number,
                r["quantity"],
                r["model"],
                f"{r['speed_kmh']:g}",
                voltage,
                _fmt(r["value"], r["unit"]),
                _fmt(r["paper_value"], r["unit"]),
                f"{r['deviation_pct']:+.2f} %",
                cause,
            )
        )
    columns = ("table", "quantity", "model", "km/h", "V", "ours", "paper", "deviation", "cause")
    lines += markdown_table(columns, cells, ("km/h", "V", "ours", "paper", "deviation"))
    lines += [""] + [f"- **{label}**: {text}." for label, text in causes.items()]
    return lines + [""]


def _statements_section(ev: Evidence, comparisons) -> list[str]:
    causes, rows = {}, []
    for c in comparisons:
        s = c["statement"]
        ours = ", ".join(_fmt(v, s.unit) for v in c["ours"])
        published = ", ".join(_fmt(v, s.unit) for v in s.values)
        devs = ", ".join(f"{d:+.1f} %" for d in c["deviation_pct"])
        worst = max(abs(d) for d in c["deviation_pct"])
        cause = "agrees"
        if worst > THRESHOLD_PCT:
            cause, text = explain_statement(ev, s.key)
            causes.setdefault(cause, text)
        rows.append((s.where, s.text, published, ours, devs, cause))
    lines = ["## Numbers stated in the text", ""]
    columns = ("where", "the paper says", "paper", "ours", "deviation", "cause")
    lines += markdown_table(columns, rows, ("paper", "ours", "deviation"))
    lines += [""] + [f"- **{label}**: {text}." for label, text in causes.items()]
    return lines + [""]


def _energy_section(results) -> list[str]:
    lines = [
        "## Where the energy goes",
        "",
        (
            "Energy of the whole vehicle at t = 0.3 s, in percent of the initial kinetic energy "
            "(dampers: dissipated; springs: elastic energy still stored; MR absorbers: the net "
            "work done on them)."
        ),
        "",
    ]
    speeds = results.speeds_kmh
    for which in ("base", "proposed"):
        breakdown = results.energy_breakdown(which)
        title = "Base model" if which == "base" else "Proposed model, 2.5 V"
        lines += [f"**{title}**", ""]
        columns = [f"{s:g} km/h" for s in speeds]
        rows = [(label, kind, *(f"{p:.3f}" for p in pct)) for label, pct, kind in breakdown]
        lines += markdown_table(("element", "kind", *columns), rows, columns)
        total = sum(pct for _, pct, _ in breakdown)
        # by hand: its empty cell is "| |", which `markdown_table` writes as "|  |"
        lines.append("| sum | | " + " | ".join(f"{p:.4f}" for p in total) + " |")
        lines.append("")
    return lines


def _ablation_section(results) -> list[str]:
    speeds = results.speeds_kmh
    lines = [
        "## What reduces the occupant's peak deceleration",
        "",
        (
            "Peak deceleration of M4 [m/s^2] (and maximum crush, the peak displacement of M3 "
            "[m]) with one element of the proposed system removed at a time:"
        ),
        "",
    ]
    columns = [f"{s:g} km/h" for s in speeds] + [f"crush at {speeds[0]:g} km/h"]
    rows = [
        (label, *(f"{d:.1f}" for d in decel), f"{crush[0]:.4f}")
        for label, decel, crush in results.ablations
    ]
    lines += markdown_table(("configuration", *columns), rows, columns)
    lines += ["", _ablation_answer(results), ""]
    return lines


def _ablation_answer(results) -> str:
    named = {label: decel for label, decel, _ in results.ablations}
    base = named["base model"]
    design = named["proposed, 2.5 V (the paper's design)"]
    zero_v = named["proposed, 0 V"]
    no_mr = named["proposed without the MR absorber's force"]
    no_piston = named["proposed without the piston-cylinder (c3 = k3 = 0)"]
    no_c3 = named["proposed without the piston damper (c3 = 0)"]
    no_k2 = named["proposed without the spring (k2 = 0)"]

    def reduction(config):  # mean reduction of the occupant's peak deceleration vs base [%]
        return 100.0 * float(np.mean((base - config) / base))

    design_pct = reduction(design)
    removals = {
        "the piston-cylinder (c3, k3)": no_piston,
        "the MR absorber's force": no_mr,
        "the spring k2": no_k2,
    }
    lost = {name: design_pct - reduction(v) for name, v in removals.items()}
    main = max(lost, key=lost.get)
    mr_points = design_pct - reduction(no_mr)
    voltage_points = design_pct - reduction(zero_v)
    return (
        f"The paper's design lowers the occupant's peak deceleration by {design_pct:.1f} % on "
        f"average over these speeds. Removing {main} takes the reduction to "
        f"{reduction(removals[main]):.1f} % (removing its damper c3 alone: "
        f"{reduction(no_c3):.1f} %): **{main} is the element that reduces the occupant's peak "
        "deceleration**: its damper (2 x c3 = 150,000 N s/m) acts in parallel with the "
        "vehicle's nearly undamped M3-M4 link (c3b = 178 N s/m) and damps the cabin's motion "
        "relative to the body. **The MR absorber contributes "
        f"{mr_points:+.1f} percentage points** (its whole force) and the choice of 2.5 V over "
        f"0 V {voltage_points:+.1f} points; the spring k2 {lost['the spring k2']:+.1f} points. "
        "The MR absorber acts in parallel with the vehicle's very stiff M1-M2 damper "
        "(c1b = 2.48e6 N s/m): M1 and M2 move almost together, the absorber's stroke rate "
        "v2 - v1 stays small, so its force does little work (the net work above, `mr_work` in "
        'Table 8) and changes little of what reaches the cabin. Its large "energy" in the '
        "paper's definition is force times the displacement of M2, not energy absorbed."
    )


def _crash_section(results) -> list[str]:
    speeds = results.speeds_kmh
    lines = [
        "## Crash-engineering metrics",
        "",
        (
            "Vehicle body = M3, occupant = M4 (definitions: docs/model.md). OLC and the 3 ms "
            "clip are also given in g."
        ),
        "",
    ]
    rows = []
    for name in CRASH_METRIC_NAMES:
        for which, metrics in results.crash.items():
            values = np.asarray(getattr(metrics, name))
            cells = []
            for v in values:
                cell = f"{v:.4g}"
                if name in ("olc_ms2", "occupant_clip3ms_ms2"):
                    cell += f" ({v / G:.1f} g)"
                cells.append(cell)
            rows.append((f"{name} [{CRASH_METRIC_UNITS[name]}]", which, *cells))
    columns = [f"{s:g} km/h" for s in speeds]
    lines += markdown_table(("metric", "model", *columns), rows, columns)
    return lines + [""]


def _inconsistencies_section() -> list[str]:
    return [
        "## Known inconsistencies of the paper",
        "",
        (
            "- Eq. (4) prints c1 (y - dx1/dt); eq. (5) shows it must be c1 (dy/dt - dx1/dt), which "
            "is what is simulated."
        ),
        (
            "- The symbol c1b names two parameters (Table 2, MR; Table 3, vehicle): here "
            "`mr.c1b` and `vehicle.c1b`."
        ),
        "- Table 4, base model, M2 at 35 km/h: 0.5940 m, most likely a digit swap of 0.5094 m.",
        (
            "- Tables 5, 7 and 8 did not survive in the text: their published values are the "
            "ranges the text quotes, compared at the corners of the grid they describe."
        ),
        (
            '- The MR "energy" of Table 8 and Fig. 18b, the integral of F_MR dx2, is not energy '
            "absorbed by the damper: x2 is the displacement of M2, not the absorber's stroke "
            "x2 - x1. Table 8 gives both it (`mr_energy_paper`) and the work actually done on "
            "one absorber (`mr_work`)."
        ),
    ]
