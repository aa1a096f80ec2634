"""The cost-versus-load plane, drawn one way: every figure of the package's commands puts its curves and points
through :func:`plot_cost_vs_load`, so the axes read the same everywhere (docs/model.md: the network load ρ is the
number of transmissions started per unit time times τ; the cost is normalised by τN(N−1)).

matplotlib is not imported here: the callers hand in their axes.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from matplotlib.axes import Axes

__all__ = ["COST_LABEL", "LOAD_LABEL", "Series", "plot_cost_vs_load"]

#: The load axis's label.
LOAD_LABEL = "network load ρ (transmission starts per unit time × τ)"
#: The cost axis's label.
COST_LABEL = "normalised cost J / (τ N (N − 1))"


@dataclass(frozen=True)
class Series:
    """One curve or set of points of the plane: a line where ``yerr`` is ``None``, else points with error bars."""

    load: Sequence[float] | Any
    """The loads (x)."""
    cost: Sequence[float] | Any
    """The normalised costs (y)."""
    label: str | None = None
    """The legend's entry (``None``: none)."""
    yerr: Sequence[float] | Any | None = None
    """The error bars' half-widths (``None``: a line without bars)."""
    style: Mapping[str, Any] = field(default_factory=dict)
    """matplotlib's keywords for ``plot`` / ``errorbar`` (colour, marker, line style, ...)."""


def plot_cost_vs_load(ax: Axes, series: Iterable[Series], *, load_label: bool = True, cost_label: bool = True,
                      grid: Literal["major", "minor", "both"] = "major") -> None:
    """Draw ``series`` on ``ax`` and label its axes with :data:`LOAD_LABEL` and :data:`COST_LABEL`.

    :param ax: the matplotlib axes
    :param series: the curves and points, drawn in order
    :param load_label: label the load axis (off for the inner panels of a grid of axes)
    :param cost_label: label the cost axis
    :param grid: which ticks get grid lines
    """
    for one in series:
        if one.yerr is None:
            ax.plot(one.load, one.cost, label=one.label, **one.style)
        else:
            ax.errorbar(one.load, one.cost, yerr=one.yerr, label=one.label, **one.style)
    if load_label:
        ax.set_xlabel(LOAD_LABEL)
    if cost_label:
        ax.set_ylabel(COST_LABEL)
    ax.grid(True, which=grid, alpha=0.3)
