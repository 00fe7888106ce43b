"""`jaxcrash reproduce`: the paper's tables and figures regenerated under --out, with a report
of every published number beside ours (`jaxcrash.studies.reproduce`)."""

from __future__ import annotations

import sys

HELP = "regenerate the paper's Tables 4-8 and Figs. 11-19 with a deviation report"
DESCRIPTION = (
    "Regenerate the paper's Tables 4-8 (tidy CSV and Markdown, beside the published "
    "values), Figs. 11-19 (PNG) and report.md (every number the paper states next to "
    "ours, deviations and their causes, energy breakdown, crash metrics) under DIR."
)


def add_arguments(parser) -> None:
    """--out DIR."""
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write into")


def handle(args) -> int:
    """Write everything into --out (progress on stderr, a summary line on stdout); exit 0."""
    import time

    from jaxcrash.studies.reproduce import reproduce

    start = time.perf_counter()
    written = reproduce(
        args.out, progress=lambda m: print(f"jaxcrash reproduce: {m}", file=sys.stderr)
    )
    print(
        f"wrote {len(written)} files to {args.out} in {time.perf_counter() - start:.0f} s "
        "(tables/, figures/, report.md)"
    )
    return 0
