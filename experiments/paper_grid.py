"""The paper's scenario grid in one batched solve: speeds 35/45/65/85 km/h x voltages 0-2.5 V.

Prints, for the base model and for the proposed model at every voltage, the occupant cabin's
(M4) peak displacement and deceleration, the peak MR force and the paper's MR energy, and writes
them as CSV. All 24 proposed-model scenarios are one vmapped `jaxcrash.peaks` call.

    python experiments/paper_grid.py [--out paper_grid.csv]
"""

from __future__ import annotations

import argparse
import csv

import numpy as np

import jaxcrash as jc

SPEEDS_KMH = (35.0, 45.0, 65.0, 85.0)
VOLTAGES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="paper_grid.csv", help="CSV file to write")
    args = parser.parse_args()

    speeds, volts = (a.ravel() for a in np.meshgrid(SPEEDS_KMH, VOLTAGES, indexing="ij"))
    proposed = jc.peaks(jc.ProposedModel(), speeds / 3.6, volts)
    base = jc.peaks(jc.BaseModel(), np.asarray(SPEEDS_KMH) / 3.6)

    rows = []
    for i, s in enumerate(SPEEDS_KMH):
        rows.append(dict(model="base", speed_kmh=s, voltage="",
                         x4_m=float(base.displacement_m[i, 3]),
                         decel4_ms2=float(base.deceleration_ms2[i, 3]), f_mr_N="", e_mr_paper_J=""))
    for i, (s, v) in enumerate(zip(speeds, volts)):
        rows.append(dict(model="proposed", speed_kmh=float(s), voltage=float(v),
                         x4_m=float(proposed.displacement_m[i, 3]),
                         decel4_ms2=float(proposed.deceleration_ms2[i, 3]),
                         f_mr_N=float(proposed.force_N["mr"][i]),
                         e_mr_paper_J=float(proposed.mr_energy_paper_J[i])))

    print(
        f"{'model':<9}{'km/h':>6}{'V':>6}{'x4 [m]':>9}{'decel4 [m/s^2]':>16}{'F_MR [kN]':>11}"
        f"{'E_MR,paper [kJ]':>17}"
    )
    for r in rows:
        f = f"{r['f_mr_N'] / 1e3:11.2f}" if r["f_mr_N"] != "" else f"{'':11}"
        e = f"{r['e_mr_paper_J'] / 1e3:17.2f}" if r["e_mr_paper_J"] != "" else f"{'':17}"
        v = f"{r['voltage']:6.1f}" if r["voltage"] != "" else f"{'':6}"
        print(
            f"{r['model']:<9}{r['speed_kmh']:6.0f}{v}{r['x4_m']:9.4f}{r['decel4_ms2']:16.2f}{f}{e}"
        )
    with open(args.out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
