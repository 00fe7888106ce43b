"""The text formats of every file and printout the package writes: strict JSON, CSV cells
and Markdown tables.

`strict(obj)` maps NaN and infinities (Python or NumPy floats, also inside lists, tuples and
dicts) to `None`, NumPy scalars and arrays to plain Python values; `strict_dumps(obj, **kw)`
is `json.dumps(strict(obj), allow_nan=False, **kw)`. A metric that is undefined for a
scenario (NaN in the arrays, e.g. the OLC without a free-flight phase before t_end) is thus
`null` in JSON, never the bare `NaN` that strict parsers reject.
"""

from __future__ import annotations

import json
import math

import numpy as np


def strict(obj):
    """`obj` with every non-finite float as None and NumPy values as Python ones."""
    if isinstance(obj, dict):
        return {k: strict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return strict(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def strict_dumps(obj, **kwargs) -> str:
    """`json.dumps` of `strict(obj)` with `allow_nan=False` (keyword arguments as for
    `json.dumps`, e.g. `indent=2`)."""
    return json.dumps(strict(obj), allow_nan=False, **kwargs)


def csv_cell(value) -> str:
    """A CSV cell: floats to 10 significant digits (non-finite as `nan`, `inf`, `-inf`), the
    empty string as itself, anything else as `str`."""
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return f"{value:.10g}" if math.isfinite(value) else str(value)
    return str(value)


def markdown_table(columns, rows, numeric=()) -> list[str]:
    """The lines of a Markdown table: a header of `columns`, then one line per row of `rows`
    (sequences of cells already formatted as text, in the columns' order). Columns named in
    `numeric` are right-aligned."""
    lines = [
        "| " + " | ".join(columns) + " |",
        "|" + "|".join("---:" if c in numeric else "---" for c in columns) + "|",
    ]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return lines
