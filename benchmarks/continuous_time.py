"""Section ``continuous``: the continuous-time answer for ET, event by event against extrapolation over grids.

For each point the paper's continuous-time system is answered twice in this process: event by event
(:mod:`cnet_env.evaluation.continuous`, the default of :func:`cnet_env.evaluation.evaluate` for ET on aloha, bernoulli
and ideal; :mod:`cnet_env.evaluation.continuous_slotted`, slot by slot, on slotted_aloha) and by the Richardson
extrapolation over three grids (the default before, still used for the rules without an event-by-event form). The
figure is the *efficiency*, precision per second 1 / (stderr² · seconds), where the
extrapolation's stderr includes its estimated discretisation error; its ratio says how many times less time the
event-by-event answer needs for the same confidence interval. The notes give both answers and the exact formula
(:func:`cnet_env.theory.et_aloha_cost_exact`, Theorem 4's structure on bernoulli,
:func:`cnet_env.theory.et_slotted_aloha_cost_exact`), so the figure is also a check.
"""

from __future__ import annotations

import math
import time
import warnings

from baselines.reproduce import et_copies
from benchmarks.common import Figure, Section, Settings, Timing
from cnet_env.evaluation import evaluate
from cnet_env.evaluation.modes import evaluate_extrapolated
from cnet_env.experiments.sweeps import build_point

NAME = "continuous"
TITLE = "Continuous-time ET answers: event by event vs Richardson over three grids (precision per second)"

#: (channel, N, ρ, the extrapolation's target relative standard error)
POINTS: tuple[tuple[str, int, float, float], ...] = (
    ("aloha", 2, 1.0, 0.01),
    ("aloha", 12, 0.7704, 0.01),
    ("aloha", 72, 1.0, 0.01),
    ("bernoulli", 2, 1.0, 0.01),
    # slot by slot (cnet_env.evaluation.continuous_slotted); N = 72, ρ = 0.77 was reproduce --slotted's widest
    # point while it was extrapolated (±9.39 %)
    ("slotted_aloha", 6, 0.5, 0.01),
    ("slotted_aloha", 72, 0.7704, 0.03),
)
QUICK_POINTS: tuple[tuple[str, int, float, float], ...] = (("aloha", 2, 0.77, 0.1),)


def run(settings: Settings) -> Section:
    """Time and score both answers at every point."""
    section = Section(NAME, TITLE)
    rows = []
    warm = build_point("et", "aloha", 2, 0.5)
    evaluate(warm.make_policy(), warm.config, n_copies=8, target_rel_stderr=0.5)  # the tables, outside the timings
    for mac, n_agents, rho, target in QUICK_POINTS if settings.quick else POINTS:
        point = build_point("et", mac, n_agents, rho, steps_per_event=25 if settings.quick else None)
        copies = 32 if settings.quick else et_copies(n_agents)
        start = time.perf_counter()
        event = evaluate(point.make_policy(), point.config, n_copies=copies, seed=3, target_rel_stderr=target / 4)
        event_seconds = time.perf_counter() - start
        start = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a missed target shows in the stderr compared
            grids = evaluate_extrapolated(point.make_policy(), point.config, n_copies=copies, seed=3,
                                           target_rel_stderr=target)
        grid_seconds = time.perf_counter() - start
        exact = point.theory_exact
        label = f"ET/{mac} N={n_agents} rho={rho:g}"
        section.figures.append(Figure(
            f"{label}: precision per second",
            Timing("event by event", "1/(se^2 s)", [1.0 / (event.stderr**2 * event_seconds)], 1),
            Timing("Richardson over grids h, 2h, 4h", "1/(se^2 s)", [1.0 / (grids.stderr**2 * grid_seconds)], 1),
            notes=f"event {event.normalized_cost:.4f} +- {event.stderr:.4f} in {event_seconds:.2f} s "
            f"({1e9 * event_seconds / (event.events * event.n_copies):.0f} ns per copy and gap); grids "
            f"{grids.normalized_cost:.4f} +- {grids.stderr:.4f} (discretisation {grids.discretization_error:.4f}) "
            f"in {grid_seconds:.1f} s; exact formula {exact:.4f}",
        ))
        rows.append({"point": label, "event": event.normalized_cost, "event_stderr": event.stderr,
                     "event_seconds": event_seconds, "grids": grids.normalized_cost, "grids_stderr": grids.stderr,
                     "grids_seconds": grid_seconds, "exact": exact,
                     "z_event_vs_grids": (event.normalized_cost - grids.normalized_cost)
                     / math.hypot(event.stderr, grids.stderr)})
    section.tables["points"] = rows
    return section
