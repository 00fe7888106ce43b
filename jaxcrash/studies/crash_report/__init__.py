"""One crash's report: peaks, crash metrics, energy, Markdown, JSON and plots
(docs/report.md). `crash_report` solves and writes it; `plot_kinematics` draws a crash's
displacements, velocities and decelerations."""

from jaxcrash.studies.crash_report.report import plot_kinematics as plot_kinematics
from jaxcrash.studies.crash_report.run import crash_report as crash_report
