"""The studies built on the engine, one subpackage each: `montecarlo`, `gsa`, `calibrate`,
`optimize`, `sensitivity`, `crash_report` and `reproduce` (the paper's tables and figures).

Each study is a config (checked before any solve), a run (the solves) and a report (files
written from a run's results, never simulating). This package imports none of them, so that
using one study loads only its own code.
"""
