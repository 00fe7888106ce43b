"""Gradient sensitivity of one metric to every parameter: derivatives and elasticities
(`sensitivity`), with a tornado plot (`plot_tornado`); see docs/sensitivity.md."""

from jaxcrash.studies.sensitivity.report import plot_tornado as plot_tornado
from jaxcrash.studies.sensitivity.run import sensitivity as sensitivity
