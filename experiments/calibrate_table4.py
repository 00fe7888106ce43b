"""Fit the base model to the paper's Table 4 with `jaxcrash calibrate`'s machinery: which
parameter changes reconcile the printed peak displacements of M1-M3, and are they plausible?

The simulator's base-model displacements are a few percent above Table 4 with the parameters
of the paper's Table 3 (the report lists each deviation). The base model is linear, so every
peak displacement scales exactly with the impact speed: the 12 printed values carry only 3
independent numbers (one per mass) plus the paper's rounding, and no more than 3 parameters
can be identified. The script

1. checks the printed values for that scaling and sets aside the ones that break it (a
   misprint: M2 at 35 km/h), and measures the floor: the RMS residual of the best possible
   speed-proportional fit (the rounding of the printed digits);
2. fits (optax L-BFGS, log-space bounds [p/3, 3p], relative 1 % weights, so the Gauss-Newton
   standard errors are scaled by the residual scatter) each of the 12 vehicle parameters alone,
   then a few pairs and triples;
3. judges each fit: does it reach the floor, does it end inside its bounds, is the change a
   plausible misprint of the Table 3 value (a digit swap, a dropped or doubled digit, one wrong
   digit, a shifted decimal point) within its standard error, and what total vehicle mass it
   implies (a first-generation Dodge Neon's curb mass is about 1,130-1,200 kg; Table 3 sums to
   1,350 kg);
4. cross-checks every fit on data it did not see: its values in the proposed model against
   Table 4's proposed-model displacements and Table 6's MR, spring and piston forces (one
   batched solve);
5. times one fit's loss + gradient against its loss alone in forward mode (the default) and in
   reverse mode.

Writes report.md, summary.json and each fit's fit.json / fit.md / loss.png (fits/<name>/) under
--out, and prints the summary:

    python experiments/calibrate_table4.py [--out calibrate_table4] [--no-reverse]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

import jaxcrash as jc
from jaxcrash.studies.calibrate import CalibrationConfig, fit, write_outputs
from jaxcrash.studies.reproduce import paper

MASSES = ("M1", "M2", "M3")
SINGLES = tuple(f"vehicle.{n}" for n in jc.VehicleParams.names())
COMBOS = (
    ("vehicle.M1", "vehicle.M2", "vehicle.M3"),
    ("vehicle.M1", "vehicle.M2"),
    ("vehicle.k", "vehicle.c"),
    ("vehicle.M2", "vehicle.k1b"),
    ("vehicle.M2", "vehicle.k2b"),
    ("vehicle.k", "vehicle.k1b", "vehicle.k2b"),
)
NEON_CURB_KG = (1130.0, 1200.0)  # first-generation Dodge Neon, approximate
SCALING_OUTLIER = 0.02  # a printed value off the speed scaling of its column by > 2 %: set aside
CONFIRMED_PCT = 0.1  # a cross-check RMS below this confirms a fit on data it did not see
TIMED = ("vehicle.M2",)  # the fit whose forward- and reverse-mode costs are compared


# ---- the printed values ----------------------------------------------------------------------


def printed_targets():
    """(targets kept, values set aside, floor RMS [%]) of Table 4's base model. A value is set
    aside when its displacement per unit speed is more than 2 % off the median of its column
    (the base model's peaks are proportional to the speed); the floor is the RMS residual of
    the best speed-proportional fit of the values kept."""
    speeds = np.asarray(paper.SPEEDS_KMH)
    kept, aside, floor_res = [], [], []
    for mass in MASSES:
        x = np.asarray(paper.TABLE4_M[(mass, "base")])
        per_speed = x / speeds
        ok = np.abs(per_speed / np.median(per_speed) - 1) <= SCALING_OUTLIER
        g = _proportional(speeds[ok], x[ok])
        for i in np.flatnonzero(~ok):
            expected = g * speeds[i]
            aside.append(
                {
                    "mass": mass,
                    "speed_kmh": float(speeds[i]),
                    "printed": float(x[i]),
                    "speed_scaled": float(expected),
                    "off_pct": float(100 * (x[i] / expected - 1)),
                    "same_digits_as_scaled": sorted(f"{x[i]:.4f}") == sorted(f"{expected:.4f}"),
                }
            )
        floor_res += list(100 * (g * speeds[ok] / x[ok] - 1))
        for s, v in zip(speeds[ok], x[ok]):
            kept.append(
                {"speed_kmh": float(s), "metric": f"displacement_m_{mass}", "value": float(v)}
            )
    floor = float(np.sqrt(np.mean(np.square(floor_res))))
    return kept, aside, floor


def _proportional(speeds, x):
    """g minimising sum(((g v - x) / x)^2): the best speed-proportional fit in relative terms."""
    return float(np.sum(speeds / x) / np.sum((speeds / x) ** 2))


# ---- plausibility ----------------------------------------------------------------------------


def typo_variants(value: float):
    """[(kind, variant)] of the printed value's digits: adjacent swaps, one dropped or doubled
    digit, one wrong digit, the decimal point shifted by one place."""
    text = f"{value:.2f}".rstrip("0").rstrip(".")
    digits = text.replace(".", "")
    point = text.index(".") if "." in text else len(text)

    def number(ds, pt):
        if not ds or pt <= 0 or pt > len(ds):
            return None
        return float(ds[:pt] + "." + ds[pt:]) if pt < len(ds) else float(ds)

    out = []
    for i in range(len(digits) - 1):
        swapped = digits[:i] + digits[i + 1] + digits[i] + digits[i + 2 :]
        out.append(("adjacent digits swapped", number(swapped, point)))
    for i in range(len(digits)):
        out.append(("a digit dropped", number(digits[:i] + digits[i + 1 :], point - (i < point))))
        out.append(
            ("a digit doubled", number(digits[:i] + digits[i] + digits[i:], point + (i < point)))
        )
        for d in "0123456789":
            if d != digits[i]:
                out.append(("one digit wrong", number(digits[:i] + d + digits[i + 1 :], point)))
    out += [("decimal point shifted", value * 10), ("decimal point shifted", value / 10)]
    return [(k, v) for k, v in out if v is not None and v > 0 and v != value]


def nearest_typo(printed: float, fitted: float, std: float):
    """The typo variant of `printed` nearest to `fitted`: (kind, variant, |variant - fitted| in
    units of std, relative mismatch)."""
    kind, variant = min(typo_variants(printed), key=lambda kv: abs(math.log(kv[1] / fitted)))
    gap = abs(variant - fitted)
    return kind, variant, (gap / std if std and math.isfinite(std) else math.inf), gap / fitted


def judge(result, floor_pct: float) -> dict:
    """Plausibility of one fit (see the module doc)."""
    defaults = {k: float(v) for k, v in jc.BaseModel().params().items()}
    rms = result.rms_deviation_pct
    notes, plausible = [], True
    reaches = rms <= 1.5 * floor_pct + 0.02
    if not reaches:
        notes.append(f"does not reconcile: RMS {rms:.3f} % vs the rounding floor {floor_pct:.3f} %")
        plausible = False
    if any("bound" in w for w in result.warnings):
        notes.append("ends at a bound")
        plausible = False
    if any("ill-conditioned" in w for w in result.warnings):
        notes.append("not identifiable (ill-conditioned)")
    typos = {}
    for name, value, std in zip(result.names, result.fitted, result.uncertainty["std"]):
        printed = defaults[name]
        kind, variant, sigmas, rel = nearest_typo(printed, value, std)
        typos[name] = {
            "printed": printed,
            "fitted": float(value),
            "change_pct": float(100 * (value / printed - 1)),
            "nearest_typo": kind,
            "typo_value": variant,
            "typo_off_std": sigmas,
            "typo_off_pct": 100 * rel,
        }
        match = sigmas <= 2.0 and rel <= 0.005
        if abs(value / printed - 1) < 0.005:
            notes.append(f"{name} barely moves ({100 * (value / printed - 1):+.2f} %)")
        elif match:
            notes.append(
                f"{name} {printed:g} -> {value:.5g}: {kind} ({variant:.8g}) within "
                f"{sigmas:.1f} std: a possible misprint"
            )
        else:
            plausible = False
            notes.append(
                f"{name} {printed:g} -> {value:.5g} ({100 * (value / printed - 1):+.1f} %): no "
                f"misprint of {printed:g} comes near (nearest: {kind}, {variant:g}, "
                f"{100 * rel:.1f} % away)"
            )
    masses = {f"vehicle.M{i}": defaults[f"vehicle.M{i}"] for i in range(1, 5)}
    masses.update({n: float(v) for n, v in zip(result.names, result.fitted) if n in masses})
    total = sum(masses.values())
    changed_mass = any(n in masses for n in result.names)
    if changed_mass:
        lo, hi = NEON_CURB_KG
        where = "within" if lo <= total <= hi else ("below" if total < lo else "above")
        notes.append(
            f"total mass {total:.0f} kg ({where} a Dodge Neon's curb mass of about "
            f"{lo:.0f}-{hi:.0f} kg; Table 3 sums to {sum(defaults[k] for k in masses):.0f} kg)"
        )
    return {
        "reconciles": bool(reaches),
        "plausible_misprint": bool(plausible and reaches),
        "total_mass_kg": total if changed_mass else None,
        "parameters": typos,
        "notes": notes,
    }


# ---- the fits --------------------------------------------------------------------------------


def config_for(names, targets, gradient="forward") -> CalibrationConfig:
    defaults = {k: float(v) for k, v in jc.BaseModel().params().items()}
    raw = {
        "model": "base",
        "fit": {n: {"low": defaults[n] / 3, "high": 3 * defaults[n]} for n in names},
        "targets": targets,
        "optimizer": {"method": "lbfgs", "max_steps": 200, "gradient": gradient},
    }
    return CalibrationConfig(raw, source=f"Table 4 fit of {', '.join(names)}")


def label(names) -> str:
    return "+".join(n.split(".")[1] for n in names)


def run(out: Path, reverse: bool) -> dict:
    start = time.perf_counter()
    targets, aside, floor = printed_targets()
    before = jc.peaks(jc.BaseModel(), np.asarray(paper.SPEEDS_KMH) / 3.6)
    deviation = {
        m: [
            float(100 * (before.displacement_m[i, k] / paper.TABLE4_M[(m, "base")][i] - 1))
            for i in range(len(paper.SPEEDS_KMH))
        ]
        for k, m in enumerate(MASSES)
    }
    print(
        f"Table 4 (base): {len(targets)} values kept, {len(aside)} set aside; rounding floor "
        f"RMS {floor:.3f} %"
    )
    fits = []
    for names in [(n,) for n in SINGLES] + list(COMBOS):
        config = config_for(names, targets)
        result = fit(config, cost=names in (TIMED,))
        write_outputs(result, out / "fits" / label(names))
        verdict = judge(result, floor)
        u = result.uncertainty
        entry = {
            "parameters": list(names),
            "fitted": [float(v) for v in result.fitted],
            "ratio": [float(v / p) for v, p in zip(result.fitted, result.initial)],
            "std": [float(s) for s in u["std"]],
            "relative_std_pct": [float(s) for s in u["relative_std_pct"]],
            "correlation": np.asarray(u["correlation"]).tolist(),
            "rms_pct": result.rms_deviation_pct,
            "max_abs_pct": _max_pct(result),
            "condition_number": u["condition_number"],
            "steps": result.minimise.steps,
            "converged": result.minimise.converged,
            "evaluations": result.evaluations,
            "wall_s": result.wall_s,
            "warnings": result.warnings,
            "cost": result.cost,
            "verdict": verdict,
        }
        fits.append(entry)
        print(_summary_row(entry), flush=True)
    _mark_non_unique(fits)
    baseline = cross_check(fits)
    timing = {}
    for f in fits:
        if tuple(f["parameters"]) == TIMED and f["cost"]:
            timing["forward"] = f["cost"]
    if reverse:
        result = fit(config_for(TIMED, targets, gradient="reverse"), cost=True)
        timing["reverse"] = result.cost
        timing["reverse_fit"] = {
            "fitted": [float(v) for v in result.fitted],
            "steps": result.minimise.steps,
            "evaluations": result.evaluations,
        }
    summary = {
        "cross_check_table3": baseline,
        "targets": targets,
        "set_aside": aside,
        "floor_rms_pct": floor,
        "deviation_before_pct": deviation,
        "fits": fits,
        "timing": timing,
        "wall_s": time.perf_counter() - start,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=_json) + "\n")
    (out / "report.md").write_text(report(summary))
    return summary


def cross_check(fits) -> dict:
    """Each fit's values in the proposed model (same vehicle, with the absorber at 2.5 V)
    against data the fit did not see: Table 4's proposed-model M1-M3 displacements and Table 6's
    MR, spring and piston forces (the bumper's peak, c V0 / 2 at t = 0, depends on c only). One
    batched solve: every fit (and Table 3) x the 4 speeds. Sets each fit's "cross_check" (RMS and
    max |deviation| [%]) and returns Table 3's."""
    defaults = {k: float(v) for k, v in jc.ProposedModel().params().items()}
    names = sorted({n for f in fits for n in f["parameters"]})
    candidates = [{}] + [dict(zip(f["parameters"], f["fitted"])) for f in fits]
    n = len(paper.SPEEDS_KMH)
    lanes = {k: np.repeat([c.get(k, defaults[k]) for c in candidates], n) for k in names}
    speeds = np.tile(np.asarray(paper.SPEEDS_KMH) / 3.6, len(candidates))
    p = jc.peaks(jc.ProposedModel().with_params(lanes), speeds, np.full(speeds.shape, 2.5))
    disp = np.asarray(p.displacement_m).reshape(len(candidates), n, 4)
    rows = []
    for c in range(len(candidates)):
        devs = []
        for j, m in enumerate(MASSES):
            devs += list(100 * (disp[c, :, j] / np.asarray(paper.TABLE4_M[(m, "proposed")]) - 1))
        for stage in ("mr", "spring", "piston"):
            force = np.asarray(p.force_N[stage]).reshape(len(candidates), n)[c]
            devs += list(100 * (force / np.asarray(paper.TABLE6_N[stage]) - 1))
        devs = np.asarray(devs)
        rows.append(
            {
                "rms_pct": float(np.sqrt(np.mean(devs**2))),
                "max_abs_pct": float(np.max(np.abs(devs))),
            }
        )
    for f, row in zip(fits, rows[1:]):
        f["cross_check"] = row
    return rows[0]


def _mark_non_unique(fits) -> None:
    """A set whose fit reconciles while one of its parameters alone (the others at Table 3)
    reconciles too, at a different value, has several exact solutions: say so."""
    single = {f["parameters"][0]: f for f in fits if len(f["parameters"]) == 1}
    for f in fits:
        if len(f["parameters"]) == 1 or not f["verdict"]["reconciles"]:
            continue
        for name, ratio in zip(f["parameters"], f["ratio"]):
            alone = single.get(name)
            if (
                alone
                and alone["verdict"]["reconciles"]
                and abs(alone["ratio"][0] / ratio - 1) > 0.01
            ):
                f["verdict"]["notes"].append(
                    f"not unique: {name} x{alone['ratio'][0]:.4f} alone (the others at Table 3) "
                    "reconciles as well, so the targets do not single out this solution"
                )


def _max_pct(result) -> float:
    t = np.array([x.value for x in result.config.targets])
    return float(np.max(np.abs(100 * (result.values_fitted[: t.size] - t) / t)))


def _json(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def _summary_row(f) -> str:
    values = ", ".join(
        f"{n.split('.')[1]} x{r:.4f} (+/- {s:.2g} %)"
        for n, r, s in zip(f["parameters"], f["ratio"], f["relative_std_pct"])
    )
    verdict = (
        "plausible misprint"
        if f["verdict"]["plausible_misprint"]
        else ("reconciles, implausible" if f["verdict"]["reconciles"] else "does not reconcile")
    )
    return f"{label(f['parameters']):<14} RMS {f['rms_pct']:7.3f} %  {values}  -> {verdict}"


# ---- report ----------------------------------------------------------------------------------


def report(s: dict) -> str:
    lines = [
        "# Reconciling the base model with Table 4",
        "",
        (
            "Generated by `experiments/calibrate_table4.py` (optax L-BFGS through the simulator, "
            "`jaxcrash.studies.calibrate`)."
        ),
        "",
        "## The printed values",
        "",
        "Deviation of the simulator (Table 3 parameters) from Table 4's base model [%]:",
        "",
        "| mass | " + " | ".join(f"{v:g} km/h" for v in paper.SPEEDS_KMH) + " |",
        "|---" * (len(paper.SPEEDS_KMH) + 1) + "|",
    ]
    for m, devs in s["deviation_before_pct"].items():
        lines.append(f"| {m} | " + " | ".join(f"{d:+.2f}" for d in devs) + " |")
    lines += [""]
    for a in s["set_aside"]:
        lines.append(
            f"- Set aside: {a['mass']} at {a['speed_kmh']:g} km/h prints {a['printed']:.4f} m, "
            f"{a['off_pct']:+.1f} % off the speed scaling of its column ({a['speed_scaled']:.4f} m)"
            + (
                "; the printed digits are those of the scaled value rearranged: a misprint."
                if a["same_digits_as_scaled"]
                else "."
            )
        )
    lines += [
        (
            f"- {len(s['targets'])} values are fitted. The base model is linear: its peaks scale "
            "exactly with speed, so these carry 3 independent numbers (one per mass); the best "
            f"speed-proportional fit leaves an RMS of {s['floor_rms_pct']:.3f} % (the rounding "
            "of the printed digits): no parameter set can do better."
        ),
        "",
        "## Fits",
        "",
        (
            "Bounds [p/3, 3p] in log space, start at Table 3, relative 1 % weights (the standard "
            "errors are scaled by the residual scatter, s^2 = 2 loss / (m - n))."
        ),
        "",
        (
            "| parameters | fitted (x Table 3) | std [%] | RMS [%] | max [%] | cond | verdict | "
            "cross-check RMS [%] |"
        ),
        "|---|---|---|---|---|---|---|---|",
    ]
    for f in s["fits"]:
        v = f["verdict"]
        fitted = "<br>".join(
            f"{n} = {x:.5g} (x{r:.4f})" for n, x, r in zip(f["parameters"], f["fitted"], f["ratio"])
        )
        stds = "<br>".join(f"{x:.2g}" for x in f["relative_std_pct"])
        verdict = (
            "**plausible misprint**"
            if v["plausible_misprint"]
            else ("reconciles; implausible" if v["reconciles"] else "does not reconcile")
        )
        if v["reconciles"] and f["cross_check"]["rms_pct"] < CONFIRMED_PCT:
            verdict += "; **confirmed by the unseen tables**"
        lines.append(
            f"| {', '.join(f['parameters'])} | {fitted} | {stds} | {f['rms_pct']:.3f} | "
            f"{f['max_abs_pct']:.3f} | {f['condition_number']:.2g} | {verdict} | "
            f"{f['cross_check']['rms_pct']:.3f} |"
        )
    base = s["cross_check_table3"]
    lines += [
        "",
        (
            "Cross-check on data no fit saw: the fitted values in the proposed model (2.5 V) "
            "against Table 4's proposed-model displacements of M1-M3 and Table 6's MR, spring and "
            f"piston forces at the 4 speeds (24 values): RMS deviation; with Table 3 it is "
            f"{base['rms_pct']:.3f} % (max {base['max_abs_pct']:.3f} %)."
        ),
        "",
        "### Notes per fit",
        "",
    ]
    for f in s["fits"]:
        corr = ""
        if len(f["parameters"]) > 1:
            c = np.asarray(f["correlation"], dtype=float)
            pairs = [
                f"{f['parameters'][i].split('.')[1]}/{f['parameters'][j].split('.')[1]} "
                f"{c[i, j]:+.3f}"
                for i in range(len(c))
                for j in range(i + 1, len(c))
            ]
            corr = "; correlations " + ", ".join(pairs)
        lines.append(
            f"- **{', '.join(f['parameters'])}**: " + "; ".join(f["verdict"]["notes"]) + corr
        )
        for w in f["warnings"]:
            lines.append(f"  - warning: {w}")
    t = s["timing"]
    if t:
        lines += ["", "## Cost of a gradient", ""]
        for mode in ("forward", "reverse"):
            if t.get(mode):
                c = t[mode]
                lines.append(
                    f"- {mode} mode ({', '.join(TIMED)} fit, 11 targets at 4 speeds): loss "
                    f"{c['loss_s'] * 1e3:.2f} ms, loss + gradient "
                    f"{c['loss_and_gradient_s'] * 1e3:.2f} ms: ratio {c['ratio']:.2f} (best of "
                    f"{c['repeats']} after compilation)."
                )
        if "reverse_fit" in t:
            r = t["reverse_fit"]
            lines.append(
                f"- The reverse-mode fit reaches {', '.join(f'{x:.6g}' for x in r['fitted'])} "
                f"in {r['steps']} steps ({r['evaluations']} evaluations)."
            )
    lines += ["", f"Wall time {s['wall_s']:.0f} s (compilation included)."]
    return "\n".join(lines) + "\n"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="calibrate_table4", help="folder to write into")
    parser.add_argument(
        "--no-reverse", action="store_true", help="skip the reverse-mode fit and its timing"
    )
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = run(out, reverse=not args.no_reverse)
    t = summary["timing"]
    for mode in ("forward", "reverse"):
        if t.get(mode):
            print(f"gradient cost ratio ({mode} mode): {t[mode]['ratio']:.2f}")
    print(f"wrote {out / 'report.md'} and {out / 'summary.json'} in {summary['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
