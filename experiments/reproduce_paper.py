"""Regenerate the paper's Tables 4-8, Figs. 11-19 and the deviation report.

The same code as `jaxcrash reproduce --out DIR` (`jaxcrash.studies.reproduce.reproduce`):

    python experiments/reproduce_paper.py [--out paper_reproduction]
"""

from __future__ import annotations

import argparse
import time

from jaxcrash.studies.reproduce import reproduce


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="paper_reproduction", help="folder to write into")
    args = parser.parse_args()
    start = time.perf_counter()
    written = reproduce(args.out, progress=print)
    print(f"wrote {len(written)} files to {args.out} in {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
