"""One cost-versus-load plot function (cnet_env.experiments.plots): what it draws, and that the four figures that
show the plane (Fig. 1, the topologies study, the learned plane, a sweep's plot) all label their axes with it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")
import matplotlib.figure  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402

from cnet_env.experiments.plots import COST_LABEL, LOAD_LABEL, Series, plot_cost_vs_load  # noqa: E402
from cnet_env.sim.config import ConsensusConfig  # noqa: E402


def test_lines_and_points_are_drawn_with_the_one_label() -> None:
    fig, ax = plt.subplots()
    plot_cost_vs_load(ax, [Series([0.1, 0.5], [3.0, 2.0], "theory", style=dict(color="k")),
                           Series([0.2], [2.5], "simulated", [0.1], dict(marker="o"))], cost_label=False)
    assert ax.get_xlabel() == LOAD_LABEL and ax.get_ylabel() == ""
    assert [line.get_label() for line in ax.lines][0] == "theory"
    assert len(ax.containers) == 1 and ax.containers[0].get_label() == "simulated"  # the error-bar points
    np.testing.assert_array_equal(ax.lines[0].get_xdata(), [0.1, 0.5])
    plt.close(fig)


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[matplotlib.figure.Figure]:
    """The figures the code under test saves (kept open, written nowhere)."""
    saved: list[matplotlib.figure.Figure] = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda self, *args, **kwargs: saved.append(self))
    monkeypatch.setattr(plt, "close", lambda *args: None)
    return saved


def load_axes_labels(fig: matplotlib.figure.Figure) -> set[str]:
    return {ax.get_xlabel() for ax in fig.axes if ax.get_xlabel()}


def test_fig1_labels_its_axes_with_the_plot_function() -> None:
    from baselines.reproduce import SCHEMES, analytic_curves, figure

    records = [dict(scheme=label, n_agents=n, rho=r, rho_design=r, normalized_cost=3.0, stderr=0.01)
               for label, _, _ in SCHEMES for n in (2, 6) for r in (0.1, 0.5)]
    fig = figure(records, analytic_curves([2, 6]), [2, 6])
    assert load_axes_labels(fig) == {LOAD_LABEL} and fig.axes[0].get_ylabel() == COST_LABEL
    plt.close(fig)


def test_the_topologies_figure_labels_its_axes_with_the_plot_function(figures: list[Any], tmp_path: Path) -> None:
    from baselines import topologies

    topologies.plot(topologies.Options(figure_dir=tmp_path))  # the study's committed rows (docs/data)
    assert load_axes_labels(figures[0]) == {LOAD_LABEL}
    assert {ax.get_ylabel() for ax in figures[0].axes if ax.get_ylabel()} == {COST_LABEL}


def test_the_training_planes_label_their_axes_with_the_plot_function(figures: list[Any], tmp_path: Path) -> None:
    from training import plane
    from training.plot import plot_plane

    row: dict[str, Any] = dict(n_agents=4, load=0.3, learned_cost=2.0, learned_stderr=0.05)
    row.update({f"{prefix}_{key}": value for prefix, _ in plane.REFERENCES
                for key, value in (("load", 0.3), ("cost", 2.2), ("stderr", 0.05))})
    plane.plot([row], tmp_path / "plane")
    learned = [dict(load=0.3, normalized_cost=2.0, stderr=0.05, comm_cost=0.1, target_load=None, deterministic=True,
                    trainer="search")]
    baselines = [dict(policy="ET/ALOHA", load=0.3, normalized_cost=2.2, stderr=0.05)]
    plot_plane(tmp_path / "plot.png", ConsensusConfig(n_agents=4), learned, baselines)
    assert [load_axes_labels(fig) for fig in figures] == [{LOAD_LABEL}, {LOAD_LABEL}]
