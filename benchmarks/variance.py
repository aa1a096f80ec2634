"""Section ``variance``: what the variance-reduced estimators (:mod:`cnet_env.evaluation.estimators`) buy per second.

For each point the same simulation (same seed, same copies and steps) is averaged twice: by the plain time
average (``variance_reduction="plain"``, which also skips the symmetrised core's extra work) and by the estimator
``evaluate`` picks by default. The figure is the *efficiency*, precision per second 1 / (stderr² · seconds): its
ratio is the variance reduction divided by the extra time, i.e. how many times less simulation the reduced
estimator needs for the same confidence interval. The points are the hard ones of Fig. 1 (high load, where the
plain average has a heavy tail) plus TT/TDMA (symmetrisation only).
"""

from __future__ import annotations

import time
import warnings

from baselines.reproduce import FIG1_TDMA_LOAD_RTOL, et_copies
from benchmarks.common import Figure, Section, Settings, Timing
from cnet_env.evaluation import evaluate
from cnet_env.experiments.sweeps import build_point, default_n_copies, run_schedule

NAME = "variance"
TITLE = "Variance reduction: precision per second, reduced vs plain estimator, same runs"

#: (policy, channel, N, ρ, steps after the warm-up)
POINTS: tuple[tuple[str, str, int, float, int], ...] = (
    ("et", "aloha", 2, 1.0, 8000),
    ("et", "bernoulli", 2, 1.0, 8000),
    ("et", "aloha", 12, 0.7704, 8000),
    ("et", "aloha", 72, 1.0, 4000),
    ("tt", "tdma", 6, 0.5, 8000),
)
QUICK_POINTS: tuple[tuple[str, str, int, float, int], ...] = (("et", "aloha", 2, 0.77, 1600),)


def run(settings: Settings) -> Section:
    """Time and score both estimators at every point."""
    section = Section(NAME, TITLE)
    rows = []
    for policy, mac, n_agents, rho, steps in QUICK_POINTS if settings.quick else POINTS:
        # the estimators average one run on one grid: the grid system's points
        point = build_point(policy, mac, n_agents, rho, steps_per_event=25 if settings.quick else None,
                            tdma_load_rtol=FIG1_TDMA_LOAD_RTOL, grid=True)
        warmup, chunk = run_schedule(point)
        copies = default_n_copies(n_agents) if policy == "tt" else et_copies(n_agents)
        steps = max(chunk, steps // chunk * chunk)
        results, seconds = {}, {}
        for estimator in ("plain", "auto"):
            start = time.perf_counter()
            with warnings.catch_warnings():
                # both estimators must average the same run of exactly `steps` steps: the target 1e-12 is there
                # never to stop it early, so evaluate's "target ... was not reached within max_steps" is expected
                # (only that warning: a drift or a policy that never sends would still be reported)
                warnings.filterwarnings("ignore", message=r"evaluate: the target relative standard error 1e-12 was "
                                        r"not reached within", category=RuntimeWarning)
                results[estimator] = evaluate(point.make_policy(), point.config, grid=True, n_copies=copies, seed=3,
                                              chunk_steps=chunk, warmup_steps=warmup, max_steps=steps,
                                              min_steps=steps, target_rel_stderr=1e-12, variance_reduction=estimator)
            seconds[estimator] = time.perf_counter() - start
        plain, reduced = results["plain"], results["auto"]
        label = f"{policy.upper()}/{mac} N={n_agents} rho={rho:g}"
        efficiency = 1.0 / (reduced.stderr**2 * seconds["auto"])
        reference = 1.0 / (plain.stderr**2 * seconds["plain"])
        variance_factor = (reduced.stderr_plain / reduced.stderr) ** 2
        section.figures.append(Figure(
            f"{label}: precision per second",
            Timing(f"{reduced.estimator} estimator", "1/(se^2 s)", [efficiency], 1),
            Timing("plain time average", "1/(se^2 s)", [reference], 1),
            notes=f"variance / {variance_factor:.1f} at {seconds['auto'] / seconds['plain']:.2f}x the time; "
            f"{copies} copies x {steps} steps; cost {reduced.normalized_cost:.4f} +- {reduced.stderr:.4f} "
            f"(plain {plain.normalized_cost:.4f} +- {plain.stderr:.4f})",
        ))
        rows.append({"point": label, "estimator": reduced.estimator, "variance_factor": variance_factor,
                     "time_factor": seconds["auto"] / seconds["plain"], "reduced": reduced.normalized_cost,
                     "reduced_stderr": reduced.stderr, "plain": plain.normalized_cost, "plain_stderr": plain.stderr})
    section.tables["points"] = rows
    return section
