"""Upper bounds on every size a user gives (samples, bootstrap resamples, output points), in one
place, so that a size too large for the machine is one line before any work instead of an
abort, a hang or an out-of-memory kill.

A study holds its inputs and results in memory: its bound is what `MEMORY_BUDGET_BYTES`
(8 GiB) holds at the bytes per item the caller states. The output points of a trajectory are
bounded by the solver's step limit instead (the steps land on every output time).
"""

from __future__ import annotations

MEMORY_BUDGET_BYTES = 8 * 2**30  # what a study may hold in memory [bytes]
MEMORY_BUDGET_TEXT = "8 GiB"
DEFAULT_MAX_STEPS = 20_000  # SolverSettings.max_steps' default (checked in the tests)
# Output points of one solve: the steps land on every output time, and the crash itself
# takes a few hundred more, so half the step limit leaves ample room.
MAX_POINTS = DEFAULT_MAX_STEPS // 2
MAX_POINTS_WHY = (
    "the solver steps onto every output time and a solve takes at most "
    f"{DEFAULT_MAX_STEPS:,} steps, SolverSettings.max_steps"
)


def memory_limit(bytes_each: float, budget: int = MEMORY_BUDGET_BYTES) -> int:
    """The largest count of items of `bytes_each` bytes that fits in `budget` bytes."""
    return int(budget // bytes_each)


def memory_why(bytes_each: float, what: str) -> str:
    """The reason text of a memory bound: `what` takes `bytes_each` bytes per item."""
    return (
        f"{what} take about {bytes_each:,.0f} bytes each, and a run holds at most "
        f"{MEMORY_BUDGET_TEXT}"
    )


def check_count(
    name: str, value, limit: int, why: str, minimum: int = 1, error: type = ValueError
) -> int:
    """`value` as an int; `error` (one line naming `name`, the allowed range and `why`) unless
    it is a whole number (an int, not a bool) within `minimum`..`limit`."""
    if isinstance(value, bool) or not isinstance(value, int) or not minimum <= value <= limit:
        raise error(
            f"{name} {value!r} is invalid: must be a whole number within "
            f"{minimum:,}-{limit:,} ({why})"
        )
    return int(value)
