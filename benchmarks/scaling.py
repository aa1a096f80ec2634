"""Section ``scaling``: core agent-steps/s over a grid of N (agents) and R (copies), with the floor per cell.

Reading the table: along a row (fixed N) the rate grows with R while per-call Python overhead dominates, and
flattens where the numpy arithmetic takes over; the ratio to the floor (same shape, same process, see
:mod:`benchmarks.batched_core`) shows how far from the arithmetic limit each cell is. Each repetition of each
cell lasts about a fixed wall time (``Settings.target_s`` / 3 here), which caps the total work per cell so the
whole table takes well under a minute.
"""

from __future__ import annotations

from dataclasses import replace

from benchmarks.batched_core import core_workload, floor_workload
from benchmarks.common import Figure, Section, Settings, compare, si

NAME = "scaling"
TITLE = "Scaling: core agent-steps/s as N goes 2 -> 72 and copies 1 -> 4096 (ratio to the floor per cell)"

AGENT_COUNTS: tuple[int, ...] = (2, 3, 6, 12, 24, 72)
COPY_COUNTS: tuple[int, ...] = (1, 16, 256, 4096)
QUICK_AGENT_COUNTS: tuple[int, ...] = (2, 12)
QUICK_COPY_COUNTS: tuple[int, ...] = (1, 16)
#: repetitions per cell (the median of 5 is robust enough for a table read to two digits)
CELL_REPEATS = 5


def format_table(title: str, rows: list[int], cols: list[int], cell: dict[tuple[int, int], str]) -> list[str]:
    """A small text table: one row per N, one column per copy count."""
    corner = "N \\ copies"
    header = f"    {corner:>10} " + " ".join(f"{c:>9}" for c in cols)
    lines = [f"  {title}", header]
    for n in rows:
        lines.append(f"    {n:>10} " + " ".join(f"{cell[(n, c)]:>9}" for c in cols))
    return lines


def run(settings: Settings) -> Section:
    """Fill the grid; store the rates and ratios as tables and every cell as a figure."""
    section = Section(NAME, TITLE, print_figures=False)
    agent_counts = QUICK_AGENT_COUNTS if settings.quick else AGENT_COUNTS
    copy_counts = QUICK_COPY_COUNTS if settings.quick else COPY_COUNTS
    cell_settings = replace(settings, target_s=settings.target_s / 3)
    rates: dict[tuple[int, int], str] = {}
    ratios: dict[tuple[int, int], str] = {}
    table: list[dict[str, float]] = []
    for n_agents in agent_counts:
        for n_copies in copy_counts:
            subject, reference = compare(core_workload(n_copies, n_agents), floor_workload(n_copies, n_agents),
                                         "agent-steps/s", cell_settings, repeats=min(CELL_REPEATS, settings.repeats))
            figure = Figure(f"core, copies = {n_copies}, N = {n_agents}", subject, reference)
            figure.extra.update(n_copies=n_copies, n_agents=n_agents)
            section.figures.append(figure)
            rates[(n_agents, n_copies)] = si(subject.median)
            ratios[(n_agents, n_copies)] = f"{figure.ratio:.3f}"
            table.append({"n_agents": n_agents, "n_copies": n_copies, "core_agent_steps_per_s": subject.median,
                          "floor_agent_steps_per_s": reference.median,  # type: ignore[union-attr]
                          "ratio": figure.ratio,  # type: ignore[dict-item]
                          "us_per_step": 1e6 * n_copies * n_agents / subject.median})
    section.tables["grid"] = table
    section.notes.extend(
        format_table("core agent-steps/s (median)", list(agent_counts), list(copy_counts), rates)
        + format_table("ratio core / floor", list(agent_counts), list(copy_counts), ratios)
    )
    return section
