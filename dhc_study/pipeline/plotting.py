"""Shared figure style and helpers.

Every figure of the study uses :func:`use_style` (the ``dhc.mplstyle`` file
shipped in the package: IEEE column width, colour-blind-safe Okabe-Ito
palette) and is written with :func:`save` as PNG and PDF, atomically.
"""
from __future__ import annotations

from pathlib import Path



import matplotlib.pyplot as plt

from .outputs import save_figure

__all__ = ["STYLE", "OKABE_ITO", "COLORS", "COLUMN_WIDTH", "PAGE_WIDTH", "use_style", "figure", "save"]

STYLE = Path(__file__).with_name("dhc.mplstyle")
#: Okabe-Ito colours by name.
OKABE_ITO = {
    "blue": "#0072B2", "vermillion": "#D55E00", "green": "#009E73", "purple": "#CC79A7",
    "orange": "#E69F00", "sky": "#56B4E9", "yellow": "#F0E442", "black": "#000000",
}
#: One colour per controller / structure, the same in every figure.
COLORS = {
    "SFC": OKABE_ITO["purple"], "MPC": OKABE_ITO["blue"], "MRAC": OKABE_ITO["orange"],
    "DHC": OKABE_ITO["vermillion"], "DHC-paper": OKABE_ITO["green"],
    "pid": OKABE_ITO["blue"], "geometric": OKABE_ITO["sky"],
    "pid+dhc": OKABE_ITO["vermillion"], "geometric+dhc": OKABE_ITO["orange"],
    "data": OKABE_ITO["black"], "loose": OKABE_ITO["blue"], "tight": OKABE_ITO["vermillion"],
}
COLUMN_WIDTH = 3.5  # inches, IEEE conference column
PAGE_WIDTH = 7.16   # inches, IEEE conference two-column width


def use_style() -> None:
    """Apply the study's matplotlib style."""
    plt.style.use(str(STYLE))


def figure(width: str | float = "column", height: float | None = None, **subplots_kw):
    """``plt.subplots`` at the paper's column (``"column"``) or page (``"page"``) width, in the study style.

    Parameters
    ----------
    width : {"column", "page"} or float, default "column"
        Figure width: a named IEEE width or inches.
    height : float, optional
        Height in inches (default 0.68 of a column width).
    **subplots_kw
        Passed to :func:`matplotlib.pyplot.subplots` (``constrained_layout`` defaults to True).
    """
    use_style()
    w = {"column": COLUMN_WIDTH, "page": PAGE_WIDTH}.get(width, width)
    h = height if height is not None else 0.68 * COLUMN_WIDTH
    subplots_kw.setdefault("constrained_layout", True)
    return plt.subplots(figsize=(float(w), h), **subplots_kw)


def save(fig, stem, close: bool = False, rounding_sensitive: int | None = None):
    """Write ``fig`` as ``stem.png`` and ``stem.pdf`` atomically; returns the paths.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure.
    stem : path-like
        Output path without extension.
    close : bool, default False
        Close the figure afterwards (in loops, to free memory).
    rounding_sensitive : int, optional
        How many rounding-sensitive trials it plots (:mod:`.rounding`); default: the figure's own
        ``rounding_sensitive`` attribute, set by the plotting function that drew it, else 0.
    """
    k = getattr(fig, "rounding_sensitive", 0) if rounding_sensitive is None else rounding_sensitive
    paths = save_figure(fig, stem, rounding_sensitive=k)
    if close:
        plt.close(fig)
    return paths
