"""Section ``graphs``: agent-steps per second of the core on general graphs against the complete graph.

The subject is one batched step of R copies × N agents on pure ALOHA on a ring and on a random geometric graph
(default radius √(2 ln N / N), graph seed 0), observations and rewards included, with the pre-drawn sparse
random actions of the ``core`` section (1 % transmit probability per agent and step). The reference is the same
workload on the complete graph at the same N and R (its fast path, the paper's group reset), so the ratio is
what the per-receiver machinery costs: per-reception interference, the local side channel and busy bit, and
receptions applied receiver by receiver. R is chosen so that R·N is about 4096 agents per step.

Run alone with ``python -m benchmarks.graphs`` (add ``--quick`` for a smoke run, ``--json PATH`` to save).
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass

from benchmarks.batched_core import config_workload
from benchmarks.common import Figure, Section, Settings, Workload, compare, machine_info
from cnet_env.experiments import cli
from cnet_env.sim.config import ConsensusConfig

NAME = "graphs"
TITLE = "Core on general graphs: agent-steps/s on a ring and a random geometric graph vs the complete graph"

#: (N, R) pairs: R·N ≈ 4096
SHAPES: tuple[tuple[int, int], ...] = ((16, 256), (72, 57), (256, 16))
QUICK_SHAPES: tuple[tuple[int, int], ...] = ((16, 8), (72, 2))
GRAPHS: tuple[str, ...] = ("ring", "random_geometric")


def graph_workload(graph: str, n_agents: int, n_copies: int, mac: str = "aloha", seed: int = 0) -> Workload:
    """One iteration = ``step(actions)`` + ``observe()`` of a core on ``graph``, rewards read."""
    config = ConsensusConfig(n_agents=n_agents, mac=mac, graph=graph)
    edges = "all pairs" if config.graph_edges is None else f"{len(config.graph_edges)} edges"
    return config_workload(config, n_copies, f"ConsensusCore({n_copies}x{n_agents}, {mac}, {graph}, {edges})", seed)


def run(settings: Settings) -> Section:
    """Measure each graph of :data:`GRAPHS` against the complete graph at each shape of :data:`SHAPES`."""
    section = Section(NAME, TITLE)
    for n_agents, n_copies in QUICK_SHAPES if settings.quick else SHAPES:
        for graph in GRAPHS:
            subject, reference = compare(graph_workload(graph, n_agents, n_copies),
                                         graph_workload("complete", n_agents, n_copies), "agent-steps/s", settings)
            figure = Figure(f"{graph} vs complete, N = {n_agents}, copies = {n_copies}", subject, reference)
            figure.extra.update(graph=graph, n_agents=n_agents, n_copies=n_copies,
                                us_per_step=1e6 * n_copies * n_agents / subject.median)
            section.figures.append(figure)
    return section


@dataclass
class GraphsArgs:
    """Run the section alone and print its figures."""

    quick: bool = False
    """Tiny sizes and short repetitions (smoke run)."""
    repeats: int | None = None
    """Repetitions per measure (default 7)."""
    json: str | None = None
    """Write the section as JSON to this file."""


def main(argv: list[str] | None = None) -> int:
    """Run the section alone and print its figures (``--quick``, ``--json PATH``)."""
    args = cli.parse(GraphsArgs, argv, prog="python -m benchmarks.graphs", description=__doc__.splitlines()[0])
    section = run(Settings.make(args.quick, args.repeats))
    print("\n".join([TITLE, *(line for figure in section.figures for line in figure.lines(judge=not args.quick))]))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as handle:
            json.dump({"machine": machine_info(), "section": section.to_json()}, handle, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
