"""Every number the paper states about its results, as published (units converted to SI).

Source: "Modelling and simulation of four-stage collision energy absorption system based on
magneto rheological absorber" (MATLAB-Simulink results), Sect. 4 and Tables 4 and 6. Tables 5,
7 and 8 did not survive in the text; the text quotes their ranges, which are listed here as
statements. Values are per single absorber system where the paper says so (Sect. 4.2).
Nothing here is computed: the reproduction compares the simulator against these.
"""

from __future__ import annotations

SPEEDS_KMH = (35.0, 45.0, 65.0, 85.0)
VOLTAGES = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)

# Table 4: peak displacement [m] of M1-M3, {(mass, model): values at SPEEDS_KMH}
TABLE4_M = {
    ("M1", "base"): (0.5056, 0.6500, 0.9389, 1.2280),
    ("M1", "proposed"): (0.4994, 0.6421, 0.9274, 1.2128),
    ("M2", "base"): (0.5940, 0.6550, 0.9461, 1.2370),
    ("M2", "proposed"): (0.4996, 0.6424, 0.9279, 1.2135),
    ("M3", "base"): (0.5041, 0.6481, 0.9362, 1.2240),
    ("M3", "proposed"): (0.4937, 0.6348, 0.9170, 1.1991),
}

# Table 3 prints the front-structure stiffness k = 48,344.98 N/m; with its first digit read as
# 7 instead of 4 the base and proposed models reproduce Tables 4 and 6 closely (found by
# fitting, experiments/calibrate_table4.py; the reproduction report gives the deviations): most
# likely the value the paper's simulations ran with, a misprint in Table 3.
TABLE3_K_AS_RUN = 78_344.98

# Table 6: peak stage force [N] at 2.5 V, {stage: values at SPEEDS_KMH}
TABLE6_N = {
    "bumper": (100.24e3, 128.88e3, 186.16e3, 243.44e3),
    "mr": (62.28e3, 79.93e3, 114.81e3, 149.09e3),
    "spring": (6.39e3, 8.22e3, 11.88e3, 15.53e3),
    "piston": (6.54e3, 8.41e3, 12.15e3, 15.88e3),
}


class Statement:
    """One number stated in the paper's text: where, what it says, and the value(s) in SI."""

    def __init__(self, key, where, text, values, unit, kind="value"):
        self.key, self.where, self.text = key, where, text
        self.values, self.unit, self.kind = tuple(values), unit, kind


# kind: "value" (one number), "range" (low and high over the stated scenarios),
# "change" (base, proposed), "reduction_pct" ((base - proposed) / base in percent; an
# increase is negative).
STATEMENTS = (
    Statement(
        "m3_displacement_35",
        "Sect. 4.1",
        "displacement of M3 decreased from 0.5041 to 0.4937 m for 35 km/h",
        (0.5041, 0.4937),
        "m",
        "change",
    ),
    Statement(
        "m3_deceleration_reduction",
        "Sect. 4.1",
        "deceleration of M3: a reduction of 8.2 % compared with the existing model",
        (8.2,),
        "%",
        "reduction_pct",
    ),
    Statement(
        "m4_settling_time",
        "Sect. 4.1",
        "settling time [of the occupant's velocity] from 0.0756 to 0.1105 s",
        (0.0756, 0.1105),
        "s",
        "change",
    ),
    Statement(
        "m4_deceleration_reduction",
        "Sect. 4.1 and 5",
        "maximum acceleration [of M4] decreased by almost 30.53 % for every impact velocity",
        (30.53,),
        "%",
        "reduction_pct",
    ),
    Statement(
        "m4_peak_intrusion_time",
        "Sect. 4.1",
        "peak intrusion [of M4] occurs at 0.076 s (base) and 0.147 s (proposed)",
        (0.076, 0.147),
        "s",
        "change",
    ),
    Statement(
        "m4_peak_intrusion_time_increase",
        "Sect. 4.1",
        "time for peak intrusion to occur increased by 93.42 %",
        (-93.42,),
        "%",
        "reduction_pct",
    ),
    Statement(
        "m4_peak_deceleration_time_reduction",
        "Sect. 4.1",
        "time of peak deceleration reduced by 10.71 %",
        (10.71,),
        "%",
        "reduction_pct",
    ),
    Statement(
        "bumper_force_range",
        "Sect. 4.2.1",
        "bumper force from 100.24 to 243.44 kN (35-85 km/h)",
        (100.24e3, 243.44e3),
        "N",
        "range",
    ),
    Statement(
        "m1_displacement_range",
        "Sect. 4.2.1",
        "peak displacement [of M1] of the proposed model between 0.4994 and 1.2128 m",
        (0.4994, 1.2128),
        "m",
        "range",
    ),
    Statement(
        "spring_force_range",
        "Sect. 4.2.2",
        "maximum force at stage 3 from 6.395 to 15.529 kN",
        (6.395e3, 15.529e3),
        "N",
        "range",
    ),
    Statement(
        "spring_displacement_range",
        "Sect. 4.2.2",
        "[stage 3] maximum displacement between 0.4937 and 1.1991 m",
        (0.4937, 1.1991),
        "m",
        "range",
    ),
    Statement(
        "piston_force_range",
        "Sect. 4.2.3",
        "peak forces [stage 4] 6.540 kN and 15.882 kN",
        (6.540e3, 15.882e3),
        "N",
        "range",
    ),
    Statement(
        "piston_displacement_range",
        "Sect. 4.2.3",
        "[stage 4] maximum displacement from 0.4969 to 1.2068 m",
        (0.4969, 1.2068),
        "m",
        "range",
    ),
    Statement(
        "mr_force_range_speeds",
        "Sect. 4.3",
        "maximum damping force [MR, 2.5 V] from 62.10 to 148.6 kN (35-85 km/h)",
        (62.10e3, 148.6e3),
        "N",
        "range",
    ),
    Statement(
        "mr_energy_range_speeds",
        "Sect. 4.3",
        "peak energy absorption [MR, 2.5 V] from 22.06 to 129.0 kJ (35-85 km/h)",
        (22.06e3, 129.0e3),
        "J",
        "range",
    ),
    Statement(
        "mr_displacement_range",
        "Sect. 4.3",
        "peak displacement of the MRA from 0.4996 to 1.2135 m",
        (0.4996, 1.2135),
        "m",
        "range",
    ),
    Statement(
        "mr_force_range_voltages",
        "Sect. 4.3 (Fig. 19a)",
        "damping force [35 km/h] between 47.02 and 62.10 kN for 0-2.5 V",
        (47.02e3, 62.10e3),
        "N",
        "range",
    ),
    Statement(
        "mr_energy_range_voltages",
        "Sect. 4.3 (Fig. 19b)",
        "maximum energy [35 km/h] from 18.95 to 22.06 kJ for 0-2.5 V",
        (18.95e3, 22.06e3),
        "J",
        "range",
    ),
    Statement(
        "mr_displacement_35",
        "Sect. 4.3 (Fig. 19c)",
        "maximum displacement of MRA 0.4996 m [35 km/h]",
        (0.4996,),
        "m",
        "value",
    ),
    Statement(
        "table7_range",
        "Sect. 4.3 (Table 7)",
        "damping force varies between 47.02 and 148.6 kN [all speeds and voltages]",
        (47.02e3, 148.6e3),
        "N",
        "range",
    ),
    Statement(
        "table8_range",
        "Sect. 4.3 (Table 8)",
        "energy varying between 18.95 and 129.0 kJ [all speeds and voltages]",
        (18.95e3, 129.0e3),
        "J",
        "range",
    ),
)
