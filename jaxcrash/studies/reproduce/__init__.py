"""The paper's Tables 4-8 and Figs. 11-19 regenerated beside the published values, with a
deviation report (docs/reproduce.md). `reproduce` is the whole run; `paper` holds the
published numbers."""

from jaxcrash.studies.reproduce import paper as paper
from jaxcrash.studies.reproduce.run import reproduce as reproduce
