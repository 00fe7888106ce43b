"""The one plotting set-up of every figure the package draws (matplotlib, object-oriented).

Figures are `matplotlib.figure.Figure` objects made without pyplot, so the package never
selects or switches a matplotlib backend (a notebook's backend stays the one its user chose)
and leaves no pyplot state to close. `figure` makes a figure with its axes; `save_figure`
writes one atomically (the file appears only when complete). A drawing function that can add
to a user's axes takes `ax=` and draws there instead of making its own figure.
"""

from __future__ import annotations

from pathlib import Path

DPI = 110  # resolution of the PNG files the package writes [dots per inch]


def figure(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float], **subplots):
    """A new figure of `figsize` [in] and its axes, `(fig, axes)` as `Figure.subplots`
    returns them (one `Axes` for 1 x 1, else an array; `sharex=` etc. pass through)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **subplots)


def save_figure(fig, path, *, dpi: int = DPI, tight: bool = True, **savefig) -> Path:
    """Write `fig` to `path` (format from the suffix unless `format=` says otherwise),
    atomically, after `tight_layout` unless `tight=False`; returns `path`."""
    from jaxcrash._output import atomic_path

    path = Path(path)
    if tight:
        fig.tight_layout()
    savefig.setdefault("format", path.suffix.lstrip(".") or None)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, **savefig)
    return path
