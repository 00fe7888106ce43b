"""The tornado plot of a local sensitivity result (nothing is simulated here)."""

from __future__ import annotations

from jaxcrash._plotting import figure, save_figure


def plot_tornado(result: dict, path=None, top: int = 15, ax=None):
    """Horizontal bars of the `top` largest elasticities of `result` (as `sensitivity`
    returns it: largest first, drawn at the top), red where positive, into `ax` (a new
    figure's axes when None); the figure is written to `path` (format from its suffix) when
    given. Returns the axes."""
    items = list(result["elasticity"].items())[:top][::-1]
    if ax is None:
        _, ax = figure(figsize=(7, 0.35 * len(items) + 1.5))
    values = [v for _, v in items]
    ax.barh(
        [k for k, _ in items], values, color=["tab:red" if v > 0 else "tab:blue" for v in values]
    )
    ax.axvline(0.0, color="black", lw=0.8)
    ax.set(
        xlabel=f"elasticity d ln({result['metric']}) / d ln(parameter)",
        title=f"{result['metric']} = {result['value']:.4g}: largest elasticities",
    )
    ax.grid(axis="x", alpha=0.3)
    if path is not None:
        save_figure(ax.figure, path)
    return ax
