"""Reproduce the paper's Fig. 1: normalised cost over network load, analytic curves and simulated points.

Usage::

    python -m baselines.reproduce                      # full run into results/fig1/ (the paper's continuous-time model)
    python -m baselines.reproduce --grid               # the grid systems instead (Δ for the discrete trigger)
    python -m baselines.reproduce --slotted            # + ET on slotted ALOHA and ET-CS/ALOHA in a third panel
    python -m baselines.reproduce --quick --out tmp    # reduced version for CI (well under a minute)

Writes ``fig1.png``, ``fig1.pdf``, ``fig1_points.csv`` (every simulated point), ``fig1_curves.csv`` (the
analytic curves) and ``fig1_summary.json`` (total wall time, widest 95 % confidence interval, settings).
Timings and precision of the default and ``--slotted`` runs: ``docs/reproduction.md``.

What is computed (``docs/reproduction.md``): the analytic curves of :mod:`cnet_env.theory` (Theorems 3 and 4, ET's
exact cost on pure ALOHA) for N ∈ {2, 3, 6, 12, 72}, and simulated points with 95 % confidence intervals for TT/TDMA,
ET/ALOHA and ET on a Bernoulli channel with p = p_PA(ρ), on a log grid of ρ per N
(:func:`cnet_env.experiments.sweeps.build_point`, :func:`cnet_env.experiments.sweeps.run_point`). By default each ET
point is the continuous-time system simulated event by event (``docs/continuous-time.md``).

Time budget. Every point's run stops once its 95 % CI is within ±``--ci`` (default 1 %) of its value. The
simulator's variance-reduced estimators (:mod:`cnet_env.evaluation.estimators`: sign symmetrisation for every scheme,
renewal control variates for ET) make that cheap even at high load, where the plain time average has a heavy
tail from long runs of lost packets. The budget (``--budget`` modelled seconds of simulation in all, whatever the
number of ``--workers``, so that the points do not depend on it) bounds the work in two phases:

1. every point runs until its target, or until a cap of 4 % of the budget (an extrapolated point's three grids
   share it);
2. what is left goes to the points that hit the cap (a point's standard error falls as 1/√work): first as many
   as possible are brought to the target, cheapest first; what is left makes the widest CI of the others as
   small as possible. Each extension is a fresh run with its own seed.

The sample sizes of the first runs (the least gaps of an event-by-event point, a TT point's copies and checks) are
:mod:`baselines.fig1_plan`'s. ET runs use few copies (at most 512) and long runs: every copy pays the warm-up, and
the control variates gain from long runs. The two runs of a point are independent; they are pooled weighted by
simulated copy-time (not by their estimated variances, which would bias heavy-tailed means). Work is planned with a
fixed cost model of the simulator (seconds per step as a function of copies and agents), so a run is reproducible
from its seed and budget; the wall time it really took is measured and reported.
"""

from __future__ import annotations

import csv
import math
import os
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

from baselines.fig1_plan import EVENT_STAT_SHARE, TT_CHUNK_MIN_STEPS, event_gaps_per_copy, tt_copies
from cnet_env import theory
from cnet_env.evaluation import LEVEL_RATIOS, continuous, continuous_mode
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.backends import BackendUnavailableError, TaskFailedError
from cnet_env.experiments.plots import Series, plot_cost_vs_load
from cnet_env.experiments.sweeps import build_point, default_n_copies, run_point, run_schedule
from cnet_env.sim.channels import channel_class

PROG = "python -m baselines.reproduce"

#: Numbers of agents of the paper's Fig. 1.
N_AGENTS_PAPER: tuple[int, ...] = (2, 3, 6, 12, 72)

#: The simulated schemes: (label, policy, channel).
SCHEMES: tuple[tuple[str, str, str], ...] = (("TT/TDMA", "tt", "tdma"), ("ET/ALOHA", "et", "aloha"),
                                             ("ET/Bernoulli(p_PA)", "et", "bernoulli"))
#: The schemes ``--slotted`` adds: the paper's future work (ET on slotted ALOHA, docs/theory-notes.md) and
#: ET with carrier sense, in a third panel.
SLOTTED_SCHEMES: tuple[tuple[str, str, str], ...] = (("ET/slotted ALOHA", "et", "slotted_aloha"),
                                                     ("ET-CS/ALOHA", "et_cs", "aloha"))

# Cost model of one simulated step, CPU seconds: a + R·(b + c·N) for ET (ConsensusCore with the symmetrised
# cost + evaluate's control variates + the trigger), TT about 0.75 of that; fitted on a 2-core machine like
# CI's (N = 2…72, R = 113…4096).
_STEP_OVERHEAD_S = 210e-6
_PER_COPY_S = 0.16e-6
_PER_AGENT_S = 0.031e-6
_TT_FACTOR = 0.75
#: CPU seconds per copy and gap of an event-by-event run (cnet_env.evaluation.continuous; 89–150 ns measured on a 2-core
#: machine, N = 2…72: ``python -m benchmarks --only continuous``), rounded up
_PER_GAP_S = 0.15e-6
#: the same for a slot-by-slot run (cnet_env.evaluation.continuous_slotted: ET on slotted ALOHA; 230–340 ns of CPU
#: measured, N = 2…72), rounded up
_PER_SLOT_GAP_S = 0.4e-6
#: the same for ET with carrier sense (cnet_env.evaluation.continuous_cs: the busy period's binomial, the first
#: exit after it and the backoff; 480 ns of CPU measured at N = 12, ρ = 0.7 with the 2-core machine's load
#: average near 7), rounded up
_PER_CS_GAP_S = 0.5e-6
#: cap of one point's first run, as a share of the whole budget
FIRST_RUN_CAP_SHARE = 0.04
#: most copies of an ET run (see the module docstring)
MAX_ET_COPIES = 512
_PLAN_MARGIN = 1.15
#: Fig. 1's TT/TDMA points may sit up to 4 % off the nominal ρ (plotted and compared at the simulated m/k): a
#: slot of k ≈ 1/ρ steps instead of up to 100 makes them several times cheaper. (Not
#: :data:`cnet_env.experiments.sweeps.TDMA_LOAD_RTOL`, the exact-by-default tolerance of ``build_point``.)
FIG1_TDMA_LOAD_RTOL = 0.04
#: Fewest copies of a run (the standard error is estimated between copies).
MIN_COPIES = 128
#: An extrapolated point's run aims its statistical error at this share of the target: ``evaluate`` stops each grid
#: once the statistical part alone meets the target it is given, and the discretisation estimate
#: ``|2J(h) − 3J(2h) + J(4h)|/3`` (noise of sd ≈ 0.56× the statistical error where the grids' bias is small) comes on
#: top, so at a share of 1 such a point ends just above the target almost always (ET-CS at ±1.02…1.3 % for ±1 %).
#: At 0.75 the estimate has room 0.66× the target: about 89 % of unbiased points meet it, for 1.8× the work.
EXTRAPOLATED_STAT_SHARE = 0.75


@dataclass
class Args:
    """Command-line options of ``python -m baselines.reproduce``."""

    out: Path = Path("results/fig1")
    """Output folder (created)."""
    quick: bool = False
    """Reduced run for CI: N ∈ {2, 6}, 4 loads, ±5 % CIs, coarse dt, a small budget (< 1 minute)."""
    seed: int = 0
    """Seed of the whole run (every point and phase gets its own child)."""
    budget: float | None = None
    """Modelled seconds of simulation in all, shared by the workers (default: 190 full, 16 quick; with --slotted
    5/3 of that). The plan, and so every point, depends on it but not on --workers."""
    workers: int | None = None
    """Worker processes (default: min(2, CPUs))."""
    ci: float | None = None
    """Target half-width of the 95 % CI relative to the value (default: 0.01 full, 0.05 quick)."""
    n_rho: int | None = None
    """Loads per N on a log grid from 0.02 to 1 (default: 16 full, 4 quick)."""
    grid: bool = False
    """Answer for the systems on their decision grids (Δ designed for the discrete trigger, one run per point,
    compared with the step-grid formulas) instead of the paper's continuous-time limit dt → 0."""
    slotted: bool = False
    """Also simulate ET on slotted ALOHA (slot = τ) and ET with carrier sense on pure ALOHA, drawn in a third
    panel beside the slotted-ALOHA analogues of Theorem 4. ET on slotted ALOHA is simulated slot by slot
    (:mod:`cnet_env.evaluation.continuous_slotted`), ET-CS event by event (:mod:`cnet_env.evaluation.continuous_cs`):
    seconds of CPU for the panel (docs/reproduction.md gives the time and precision)."""
    progress: bool = True
    """Show a tqdm progress bar on stderr."""
    backend: Literal["local", "ray"] = "local"
    """Where the points run: local processes, or one Ray task per point (the CSV is the same either way)."""
    ray_address: str | None = None
    """With --backend ray: the cluster to join (e.g. auto, HOST:6379, ray://HOST:10001); None starts a local
    Ray with --workers CPUs."""


@dataclass
class Task:
    """One run of one point (picklable: the point is rebuilt inside the worker)."""

    index: int
    scheme: str
    policy: str
    mac: str
    n_agents: int
    rho: float
    seed: np.random.SeedSequence
    target_rel_stderr: float
    n_copies: int
    max_steps: int
    steps_per_event: int | None = None
    planned_seconds: float = 0.0
    grid: bool = False


# ---------------------------------------------------------------------------------------------------------------
# planning
# ---------------------------------------------------------------------------------------------------------------
def rho_grid(n_rho: int) -> np.ndarray:
    """``n_rho`` loads log-spaced on [0.02, 1] (rounded to 4 significant digits, so names stay readable)."""
    grid = np.geomspace(0.02, 1.0, n_rho)
    return np.array([float(f"{r:.4g}") for r in grid])


def step_seconds(n_copies: int, n_agents: int, policy: str = "et") -> float:
    """Modelled seconds of one step of ``n_copies`` copies of ``n_agents`` agents under ``policy``."""
    seconds = _STEP_OVERHEAD_S + n_copies * (_PER_COPY_S + _PER_AGENT_S * n_agents)
    return seconds * (_TT_FACTOR if policy == "tt" else 1.0)


def copies_options(n_agents: int) -> list[int]:
    """Candidate numbers of copies: the default for N, halved down to :data:`MIN_COPIES`."""
    options = [default_n_copies(n_agents)]
    while options[-1] // 2 >= MIN_COPIES:
        options.append(options[-1] // 2)
    return options


def cheapest_plan(n_agents: int, warmup: int, chunk: int, copy_steps: float, policy: str = "et"
                  ) -> tuple[int, int, float]:
    """The number of copies that gets ``copy_steps`` measured copy-steps in the fewest modelled seconds.

    Many copies amortise numpy's per-call overhead, but every copy pays the warm-up: a run that needs many
    steps anyway (high load) is cheaper with fewer, longer copies.

    :return: ``(n_copies, steps per copy (whole chunks, at least one), modelled seconds)``
    """
    if policy != "tt":
        # ET: the copies of its first run, and runs long enough (8 chunks, about 32 intervals per copy) for the
        # control variates to be used
        r = et_copies(n_agents)
        steps = max(8 * chunk, int(math.ceil(copy_steps / r / chunk)) * chunk)
        return r, steps, (warmup + steps) * step_seconds(r, n_agents, policy)
    best: tuple[int, int, float] | None = None
    for r in copies_options(n_agents):
        steps = max(chunk, int(math.ceil(copy_steps / r / chunk)) * chunk)
        seconds = (warmup + steps) * step_seconds(r, n_agents, policy)
        if best is None or seconds < best[2]:
            best = (r, steps, seconds)
    assert best is not None
    return best


def plan_for_seconds(n_agents: int, warmup: int, chunk: int, seconds: float, policy: str = "et"
                     ) -> tuple[int, int, float]:
    """The number of copies that measures the most copy-steps in ``seconds`` (modelled), at least one chunk.

    If no choice fits (the warm-up alone takes longer), the cheapest one (fewest copies) is taken.

    :return: ``(n_copies, steps per copy, modelled seconds)``
    """
    plans = []
    for r in copies_options(n_agents):
        sps = step_seconds(r, n_agents, policy)
        steps = max(chunk, int((seconds / sps - warmup) // chunk) * chunk)
        plans.append((r, steps, (warmup + steps) * sps))
    fitting = [plan for plan in plans if plan[2] <= seconds * (1 + 1e-9)]
    if fitting:
        return max(fitting, key=lambda plan: (plan[0] * plan[1], -plan[2]))
    return min(plans, key=lambda plan: plan[2])


def et_copies(n_agents: int) -> int:
    """Copies of an ET run: an eighth of the default, between :data:`MIN_COPIES` and :data:`MAX_ET_COPIES`."""
    return int(min(MAX_ET_COPIES, max(min(MIN_COPIES, default_n_copies(n_agents)), default_n_copies(n_agents) // 8)))


def point_schedule(point: Any) -> tuple[int, int]:
    """Warm-up and steps between checks of ``point``'s runs: :func:`cnet_env.experiments.sweeps.run_schedule`, with
    TT/TDMA's checks every whole period after at least :data:`TT_CHUNK_MIN_STEPS` steps.

    :return: ``(warmup_steps, chunk_steps)``
    """
    warmup, chunk = run_schedule(point)
    if point.policy_name == "tt" and not n_grids(point) > 1:
        period = max(1, round(point.mean_interevent_design / point.config.dt))
        chunk = period * max(1, math.ceil(TT_CHUNK_MIN_STEPS / period))
    return warmup, chunk


def make_tasks(args: Args, n_agents_list: Sequence[int], rhos: Sequence[float] | np.ndarray,
               steps_per_event: int | None, target_rel_stderr: float, seconds_each: float) -> list[Task]:
    """Phase-1 tasks: every (scheme, N, ρ), capped at about ``seconds_each`` (modelled)."""
    root = np.random.SeedSequence(args.seed)
    tasks: list[Task] = []
    for n in n_agents_list:
        for rho in rhos:
            for label, policy, channel in SCHEMES + (SLOTTED_SCHEMES if args.slotted else ()):
                point = build_point(policy, channel, n, float(rho), steps_per_event=steps_per_event,
                                    tdma_load_rtol=FIG1_TDMA_LOAD_RTOL, grid=args.grid)
                if is_event(point):
                    assert point.mean_interevent_design is not None, "an event-by-event point has its design gap"
                    r = et_copies(n)
                    gaps = max(4096, int(seconds_each / (r * gap_seconds(channel, policy))))
                    steps, seconds = event_max_steps(point.mean_interevent_design, point.config.dt, gaps), seconds_each
                else:
                    warmup, chunk = point_schedule(point)
                    # an extrapolated answer runs three grids, each up to the task's steps: plan a third per grid
                    grids = n_grids(point)
                    if policy == "tt" and grids > 1:
                        r, steps, seconds = plan_for_seconds(n, warmup, chunk, seconds_each / grids, policy)
                    else:
                        # TT's first run stops at its target, chunk by chunk: few copies, so that it stops near it
                        r = tt_copies(n) if policy == "tt" else et_copies(n)
                        sps = step_seconds(r, n, policy)
                        steps = max(chunk, int((seconds_each / grids / sps - warmup) // chunk) * chunk)
                        seconds = (warmup + steps) * sps
                    seconds *= grids
                tasks.append(Task(len(tasks), label, policy, channel, n, float(rho), root.spawn(1)[0],
                                  target_rel_stderr, r, steps, steps_per_event, seconds, args.grid))
    return tasks


def gap_seconds(mac: str, policy: str = "et") -> float:
    """Modelled CPU seconds per copy and gap of an event-by-event run of ``policy`` on ``mac`` (slot by slot on a
    channel with a slot event form; ET-CS with its busy periods and backoffs)."""
    if policy == "et_cs":
        return _PER_CS_GAP_S
    return _PER_SLOT_GAP_S if channel_class(mac).has_slot_event_form() else _PER_GAP_S


def is_event(point: Any) -> bool:
    """Whether the point's answer is simulated event by event (:mod:`cnet_env.evaluation.continuous`)."""
    return not point.grid and continuous_mode(point.make_policy(), point.config) == "event"


def event_max_steps(mean_gap: float, dt: float, gaps: float) -> int:
    """``max_steps`` that caps an event-by-event run at about ``gaps`` gaps per copy (the cap is on simulated time,
    ``max_steps·dt``; a gap lasts ``mean_gap`` = E[T_ET] = τ/ρ on average)."""
    return max(1, int(math.ceil(gaps * mean_gap / dt)))


def n_grids(point: Any) -> int:
    """Grids a point's answer runs on: 3 for an extrapolated continuous-time answer, else 1."""
    extrapolated = not point.grid and continuous_mode(point.make_policy(), point.config) == "extrapolated"
    return len(LEVEL_RATIOS) if extrapolated else 1


def modelled_seconds(record: dict[str, Any]) -> float:
    """Modelled seconds of a finished run (warm-up included, every grid of an extrapolated answer counted as
    the finest one: an upper bound)."""
    if record.get("time_model") == "event":
        return record["events"] * record["n_copies"] * gap_seconds(record["mac"], record["policy"])
    steps = record["steps"] + record["warmup_steps"]
    grids = 3 if record.get("time_model") == "extrapolated" else 1
    return grids * steps * step_seconds(record["n_copies"], record["n_agents"], record["policy"])


def plan_second_phase(records: list[dict[str, Any]], tasks: list[Task], seconds_left: float,
                      target_rel_stderr: float, root: np.random.SeedSequence) -> list[Task]:
    """Spread ``seconds_left`` over the points that missed the target in their first run.

    A point with relative standard error r₁ after w₁ measured copy-steps reaches r (pooled) after
    w₁((r₁/r)² − 1) more copy-steps (each extension with its cheapest number of copies). First, as many points
    as possible are brought to the target, cheapest first, using at most 60 % of the time left; the rest of
    the time goes to the others so that their largest relative standard error is as small as possible (one
    common level r, found by bisection).
    """
    todo = []
    for record, task in zip(records, tasks, strict=True):
        cost = record["normalized_cost"]
        # more samples shrink the statistical part only: aim it at what the discretisation error leaves of the
        # target (at least half the target, so a point dominated by its grid still gets its share)
        rel = record["stderr_statistical"] / cost if cost > 0 else math.inf
        disc = record["discretization_error"] / cost if cost > 0 else 0.0
        if record["target_reached"] or not math.isfinite(rel):
            continue
        room = math.sqrt(max(target_rel_stderr**2 - disc**2, 0.25 * target_rel_stderr**2))
        if record.get("time_model") == "event":  # work in copy-gaps; no warm-up, no chunks, no grids
            todo.append((task, rel * target_rel_stderr / room, record["events"] * record["n_copies"], 0, 0, 0,
                         record["mean_interevent_design"] / record["dt"]))
            continue
        chunk = max(1, record["chunk_steps"])
        grids = 3 if record.get("time_model") == "extrapolated" else 1
        todo.append((task, rel * target_rel_stderr / room, record["steps"] * record["n_copies"],
                     record["warmup_steps"], chunk, grids, 0.0))
    if not todo or seconds_left <= 0:
        return []

    def plan(item: tuple, level: float) -> tuple[int, int, float] | None:
        task, rel, work, warmup, chunk, grids, steps_per_gap = item
        level = max(level, target_rel_stderr)
        if rel <= level:
            return None
        # 15 % more than the first run's variance estimate asks for: that estimate is itself noisy
        extra = work * (_PLAN_MARGIN * (rel / level) ** 2 - 1.0)
        if grids == 0:  # event by event: the same copies, max_steps as a cap on simulated time
            r = task.n_copies
            return r, event_max_steps(steps_per_gap, 1.0, extra / r), extra * gap_seconds(task.mac, task.policy)
        r, steps, seconds = cheapest_plan(task.n_agents, warmup, chunk, extra, task.policy)
        return r, steps, seconds * grids

    # 1. to the target, cheapest first
    planned = [(p, item) for item in todo if (p := plan(item, target_rel_stderr)) is not None]
    to_target = sorted(planned, key=lambda pi: pi[0][2])
    funded: list[tuple[tuple, tuple[int, int, float]]] = []
    spent = 0.0
    for p, item in to_target:
        if spent + p[2] > 0.6 * seconds_left:
            break
        funded.append((item, p))
        spent += p[2]
    rest = [item for _p, item in to_target[len(funded):]]

    # 2. the rest: one common level
    def seconds_for(level: float) -> float:
        return sum(p[2] for p in (plan(item, level) for item in rest) if p is not None)

    left = seconds_left - spent
    if rest:
        lo, hi = target_rel_stderr, max(item[1] for item in rest)
        if seconds_for(lo) <= left:
            level = lo
        else:
            for _ in range(50):
                mid = math.sqrt(lo * hi)
                lo, hi = (lo, mid) if seconds_for(mid) <= left else (mid, hi)
            level = hi
        funded += [(item, p) for item in rest if (p := plan(item, level)) is not None]
    return [replace(item[0], seed=root.spawn(1)[0], target_rel_stderr=target_rel_stderr, n_copies=r, max_steps=steps,
                    planned_seconds=seconds) for item, (r, steps, seconds) in funded]


# ---------------------------------------------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------------------------------------------
def run_task(task: Task) -> tuple[int, dict[str, Any]]:
    """Build the task's point and simulate it (runs inside a worker process)."""
    backends.keep_freed_memory()  # a no-op after the first call (a forked worker inherits main's)
    cpu_started = time.process_time()
    point = build_point(task.policy, task.mac, task.n_agents, task.rho, steps_per_event=task.steps_per_event,
                        tdma_load_rtol=FIG1_TDMA_LOAD_RTOL, grid=task.grid)
    # an extrapolated run leaves room in the target for its discretisation estimate (EXTRAPOLATED_STAT_SHARE), an
    # event-by-event one for its drain (EVENT_STAT_SHARE)
    event = is_event(point)
    share = EXTRAPOLATED_STAT_SHARE if n_grids(point) > 1 else EVENT_STAT_SHARE if event else 1.0
    per_copy = event_gaps_per_copy(task.n_copies) if event else None
    with warnings.catch_warnings():
        # a point that misses its target says so in its record (target_reached) and in the summary
        warnings.simplefilter("ignore", RuntimeWarning)
        record = run_point(point, seed=task.seed, target_rel_stderr=share * task.target_rel_stderr,
                           n_copies=task.n_copies, max_steps=task.max_steps, min_gaps=per_copy, chunk_gaps=per_copy,
                           chunk_steps=point_schedule(point)[1] if point.policy_name == "tt" and n_grids(point) == 1
                           else None)
    # judged against the point's own target, with the discretisation error in
    record["target_rel_stderr"] = task.target_rel_stderr
    record["target_reached"] = bool(record["stderr"] <= task.target_rel_stderr * record["normalized_cost"])
    record["scheme"] = task.scheme
    record["chunk_steps"] = point_schedule(point)[1]
    record["planned_seconds"] = task.planned_seconds
    record["cpu_time"] = time.process_time() - cpu_started
    return task.index, record


def run_all(tasks: list[Task], workers: int, progress: bool, description: str, *, backend: str = "local",
            ray_address: str | None = None) -> dict[int, dict[str, Any]]:
    """Run ``tasks`` (one point each) on ``workers`` processes or Ray tasks, longest planned first (keeps the
    workers busy to the end), through :func:`cnet_env.experiments.backends.run_tasks`.

    Every task carries its own seed, so the records do not depend on the backend, the number of workers or the
    order the tasks finish in. A task that fails is retried; one that fails on every attempt stops the run with
    an error naming it (after the other tasks finished), never a missing point.

    :param tasks: the tasks
    :param workers: processes (``local``) or tasks in flight (``ray``)
    :param progress: draw a tqdm bar over finished points
    :param description: the bar's label
    :param backend: ``"local"`` or ``"ray"`` (:data:`cnet_env.experiments.backends.BACKENDS`)
    :param ray_address: the Ray cluster to join (``None``: start a local Ray with ``workers`` CPUs)
    :return: ``{task.index: record}``
    :raises SystemExit: status 2 (one line) if the backend cannot be used (``--ray-address`` without ``--backend
        ray``, ray not installed, a cluster that cannot be reached); status 1 with every failed point and its
        worker's traceback on stderr if a point failed on every attempt
    """
    if ray_address is not None and backend != "ray":
        cli.error(PROG, f"--ray-address {ray_address} needs --backend ray")
    order = sorted(range(len(tasks)), key=lambda i: -tasks[i].planned_seconds)
    try:
        outputs = backends.run_tasks(run_task, tasks, backend=backend, ray_address=ray_address, workers=workers,
                            progress=progress, description=description, order=order,
                            label=lambda t: f"{t.scheme}, N={t.n_agents}, rho={t.rho:g}")
    except BackendUnavailableError as exc:
        cli.error(PROG, f"--backend {backend}: {exc}", usage=False)
    except TaskFailedError as exc:
        print(f"{PROG}: error: {exc.details()}", file=sys.stderr)
        raise SystemExit(1) from exc
    return dict(outputs)


def pool_records(first: dict[str, Any], second: dict[str, Any] | None, target_rel_stderr: float) -> dict[str, Any]:
    """Pool two independent runs of one point, weighted by simulated copy-time (see the module docstring)."""
    w1 = first["n_copies"] * first["sim_time"]
    if second is None:
        return {**first, "runs": 1, "copy_time": w1}
    w2 = second["n_copies"] * second["sim_time"]
    total = w1 + w2
    record = {**first, "runs": 2, "copy_time": total}

    def pooled(key: str) -> float:
        return (w1 * first[key] + w2 * second[key]) / total

    def pooled_error(key: str) -> float:  # the Monte Carlo errors of independent runs shrink when pooled
        return math.sqrt((w1 * first[key]) ** 2 + (w2 * second[key]) ** 2) / total

    mean = pooled("normalized_cost")
    # an extrapolation's discretisation error (both runs on the same grids) does not shrink: averaged, then added
    statistical, discretization = pooled_error("stderr_statistical"), pooled("discretization_error")
    stderr = math.hypot(statistical, discretization)
    record["stderr_statistical"], record["discretization_error"] = statistical, discretization
    if "normalized_cost_plain" in first and "normalized_cost_plain" in second:
        record["normalized_cost_plain"] = pooled("normalized_cost_plain")
        record["stderr_plain"] = pooled_error("stderr_plain")
        if first.get("estimator") != second.get("estimator"):
            record["estimator"] = f"{first.get('estimator')} + {second.get('estimator')}"
    record["normalized_cost"] = mean
    record["stderr"] = stderr
    record["ci95_rel"] = 1.96 * stderr / mean
    for key in ("load", "attempt_load"):
        record[key] = pooled(key)
    for key in ("loss_rate", "collision_rate"):
        p1, p2 = first[key], second[key]
        packets1, packets2 = w1 * first["load"], w2 * second["load"]
        if math.isfinite(p1) and math.isfinite(p2) and packets1 + packets2 > 0:
            record[key] = (packets1 * p1 + packets2 * p2) / (packets1 + packets2)
    for key in ("wall_time", "planned_seconds", "cpu_time"):
        record[key] = first[key] + second[key]
    # the two runs may differ in copies: keep both sizes
    record["n_copies_2"], record["steps_2"], record["warmup_steps_2"], record["events_2"] = (
        second["n_copies"], second["steps"], second["warmup_steps"], second.get("events", 0))
    record["target_reached"] = bool(stderr <= target_rel_stderr * mean)
    for key, ref in (("z_theory", "theory"), ("z_theory_discrete", "theory_discrete"),
                     ("z_theory_exact", "theory_exact")):
        record[key] = (mean - record[ref]) / stderr if record.get(ref) is not None and stderr > 0 else None
    return record


# ---------------------------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------------------------
def analytic_curves(n_agents_list: Sequence[int], slotted: bool = False) -> dict[str, np.ndarray]:
    """Theorem 3, Theorem 4 and ET's exact cost on pure ALOHA (:func:`cnet_env.theory.et_aloha_cost_exact`) on a
    dense log grid of ρ in [0.01, 1]; with ``slotted`` also the slotted-ALOHA analogue of Theorem 4 (the paper's
    method) and its exact form."""
    rho = np.geomspace(0.01, 1.0, 200)
    curves = {"rho": rho, "TT/TDMA (Thm 3)": np.asarray(theory.tt_tdma_cost(rho))}
    for n in n_agents_list:
        curves[f"ET/PA N={n} (Thm 4)"] = np.asarray(theory.et_aloha_cost(rho, n))
        curves[f"ET/PA N={n} (exact)"] = np.asarray(theory.et_aloha_cost_exact(rho, n))
        if slotted:
            curves[f"ET/SA N={n} (paper's method)"] = np.asarray(theory.et_slotted_aloha_cost(rho, n))
            curves[f"ET/SA N={n} (exact)"] = np.asarray(theory.et_slotted_aloha_cost_exact(rho, n))
    return curves


def write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    """Write dict rows (union of keys, first-seen order)."""
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=keys)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in keys})


#: Font size of every tick label of Fig. 1's log y axis (major ticks such as "10" and minor ones alike).
Y_TICK_FONTSIZE = 7


def figure(records: list[dict[str, Any]], curves: dict[str, np.ndarray], n_agents_list: Sequence[int]) -> Any:
    """Fig. 1 as a matplotlib figure: (a) the paper's comparison, (b) the Bernoulli-loss check of Lemma 2, and with
    ``--slotted`` records (c) ET on slotted ALOHA and ET-CS.

    :param records: the simulated points (``scheme``, ``n_agents``, ``rho_design``, ``normalized_cost``, ``stderr``)
    :param curves: :func:`analytic_curves`
    :param n_agents_list: the numbers of agents drawn (one colour each)
    :return: the figure (the caller saves and closes it)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import ScalarFormatter

    colours = {n: plt.get_cmap("viridis")(i / max(1, len(n_agents_list) - 1) * 0.9)
               for i, n in enumerate(n_agents_list)}
    slotted = any(r["scheme"] == "ET/slotted ALOHA" for r in records)
    fig, axes = plt.subplots(1, 3 if slotted else 2, figsize=(18 if slotted else 12, 5), sharey=True)
    rho = curves["rho"]
    panels: list[tuple[Any, tuple[str, ...], str, str]] = [
        (axes[0], ("ET/ALOHA",), "(a) TT/TDMA vs ET/pure ALOHA (paper's Fig. 1; dashed: ET's exact cost)", "Thm 4"),
        (axes[1], ("ET/Bernoulli(p_PA)",), "(b) ET with independent loss p = p_PA(ρ) (Lemma 2's model)", "Thm 4"),
    ]
    if slotted:
        panels.append((axes[2], ("ET/slotted ALOHA", "ET-CS/ALOHA"),
                       "(c) ET/slotted ALOHA (solid: exact, dashed: paper's method), ET-CS/ALOHA (▲)", "SA"))
    for ax, et_schemes, title, formula in panels:
        series = [Series(rho, curves["TT/TDMA (Thm 3)"], "TT/TDMA, Thm 3", style=dict(color="black", lw=1.5))]
        for n in n_agents_list:
            solid, dashed = dict(color=colours[n], lw=1.2), dict(color=colours[n], lw=0.9, ls="--")
            if formula == "Thm 4":
                series.append(Series(rho, curves[f"ET/PA N={n} (Thm 4)"], f"ET, Thm 4, N={n}", style=solid))
                if et_schemes == ("ET/ALOHA",):
                    series.append(Series(rho, curves[f"ET/PA N={n} (exact)"], style=dashed))
            else:
                series.append(Series(rho, curves[f"ET/SA N={n} (exact)"], f"ET/SA exact, N={n}", style=solid))
                series.append(Series(rho, curves[f"ET/SA N={n} (paper's method)"], style=dashed))
        markers = [("TT/TDMA", "s", "none")] + [(scheme, "o" if i == 0 else "^", None)
                                                for i, scheme in enumerate(et_schemes)]
        for scheme, marker, face in markers:
            for n in n_agents_list:
                pts = [r for r in records if r["scheme"] == scheme and r["n_agents"] == n]
                if not pts:
                    continue
                x = np.array([r["rho_design"] for r in pts])
                y = np.array([r["normalized_cost"] for r in pts])
                err = 1.96 * np.array([r["stderr"] for r in pts])
                colour = colours[n]
                label: str | None = f"{scheme} sim., N={n}"
                if scheme == "TT/TDMA":  # its cost does not depend on N: one legend entry for the squares of all N
                    label = "TT/TDMA sim., all N" if n == n_agents_list[0] else None
                series.append(Series(x, y, label, err, dict(fmt=marker, ms=4, color=colour, elinewidth=0.8,
                                                            mfc=colour if face is None else "none", capsize=1.5, lw=0)))
        plot_cost_vs_load(ax, series, cost_label=ax is axes[0], grid="both")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(ScalarFormatter())
        ax.tick_params(axis="y", which="both", labelsize=Y_TICK_FONTSIZE)  # "10" (a major tick) like the others
        ax.set_title(title, fontsize=10)
    for ax in axes:
        ax.legend(fontsize=6.5, ncol=2, loc="upper right")
    fig.suptitle("Simulated points: 95 % CIs (squares: TT/TDMA, all N; circles: ET)", fontsize=9)
    fig.tight_layout()
    return fig


def plot(path_stem: Path, records: list[dict[str, Any]], curves: dict[str, np.ndarray],
         n_agents_list: Sequence[int]) -> list[Path]:
    """Draw :func:`figure` and save it as ``path_stem`` ``.png`` and ``.pdf``.

    :param path_stem: the files' path without suffix
    :param records: as :func:`figure`
    :param curves: as :func:`figure`
    :param n_agents_list: as :func:`figure`
    :return: the two paths
    """
    import matplotlib.pyplot as plt

    fig = figure(records, curves, n_agents_list)
    paths = [path_stem.with_suffix(".png"), path_stem.with_suffix(".pdf")]
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    plt.close(fig)
    return paths


# ---------------------------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------------------------
def parse_args(argv: Sequence[str] | None = None) -> Args:
    """Parse the command line (errors exit with a message naming the option and status 2)."""
    args = cli.parse(Args, argv, prog=PROG, description=__doc__.split("\n\n")[0])
    if args.seed < 0:
        cli.error(PROG, f"--seed must be an integer >= 0, got {args.seed}")
    if args.budget is not None and not (math.isfinite(args.budget) and args.budget > 0):
        cli.error(PROG, f"--budget must be a number of seconds > 0, got {args.budget}")
    if args.workers is not None and args.workers < 1:
        cli.error(PROG, f"--workers must be an integer >= 1, got {args.workers}")
    if args.ci is not None and not 0 < args.ci < 1:
        cli.error(PROG, f"--ci must be in (0, 1), got {args.ci}")
    if args.n_rho is not None and args.n_rho < 2:
        cli.error(PROG, f"--n-rho must be an integer >= 2, got {args.n_rho}")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Run the reproduction.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status
    """
    args = parse_args(argv)
    # one BLAS thread in this process too, as in every task (backends.blas_threads): the same numbers wherever a
    # table or curve is computed, and no threads spinning against the workers for the machine's cores (a 256-node
    # Gauss–Legendre rule took 1.5 s with OpenBLAS's threads on a busy 2-core machine, 0.02 s with one)
    with backends.blas_threads(1):
        return reproduce(args)


def reproduce(args: Args) -> int:
    """Run the reproduction of ``args`` (:func:`main` after parsing; the caller sets the BLAS threads).

    :param args: the options
    :return: exit status
    """
    started = time.perf_counter()
    n_agents_list = (2, 6) if args.quick else N_AGENTS_PAPER
    n_rho = args.n_rho or (4 if args.quick else 16)
    rhos = rho_grid(n_rho)
    ci = args.ci or (0.05 if args.quick else 0.01)
    target_rel_stderr = ci / 1.96
    workers = args.workers or max(1, min(2, os.cpu_count() or 1))
    budget = args.budget or (16.0 if args.quick else 190.0) * (5 / 3 if args.slotted else 1.0)
    steps_per_event = 30 if args.quick else None
    total_seconds = budget
    cli.output_folder(PROG, "--out", args.out)
    backends.keep_freed_memory()  # before the workers fork: they inherit it
    if not args.grid:  # ET's gap tables, built once here rather than once per worker (forked workers inherit them)
        continuous.exit_time_law()

    # seeding: one root SeedSequence; each point's first and extension runs get their own children
    tasks = make_tasks(args, n_agents_list, rhos, steps_per_event, target_rel_stderr,
                       FIRST_RUN_CAP_SHARE * total_seconds)
    first = run_all(tasks, workers, args.progress, "fig1", backend=args.backend, ray_address=args.ray_address)
    first_records = [first[t.index] for t in tasks]
    used = sum(modelled_seconds(r) for r in first_records)
    extension_root = np.random.SeedSequence(args.seed, spawn_key=(1,))
    second_tasks = plan_second_phase(first_records, tasks, total_seconds - used, target_rel_stderr, extension_root)
    second = (run_all(second_tasks, workers, args.progress, "fig1 extension", backend=args.backend,
                      ray_address=args.ray_address) if second_tasks else {})
    records = [pool_records(first[t.index], second.get(t.index), target_rel_stderr) for t in tasks]

    curves = analytic_curves(n_agents_list, args.slotted)
    write_csv(args.out / "fig1_points.csv", records)
    write_csv(args.out / "fig1_curves.csv",
              [{key: float(values[i]) for key, values in curves.items()} for i in range(len(curves["rho"]))])
    figures = plot(args.out / "fig1", records, curves, n_agents_list)

    wall = time.perf_counter() - started
    widest = max(records, key=lambda r: r["ci95_rel"])
    summary = {
        "wall_time_s": wall,
        "simulation_cpu_s": sum(r["cpu_time"] for r in records),
        "simulation_planned_s": sum(r["planned_seconds"] for r in records),
        "widest_ci95_rel": widest["ci95_rel"],
        "widest_ci95_at": {k: widest[k] for k in ("scheme", "n_agents", "rho")},
        "points": len(records),
        "points_within_target": sum(bool(r["target_reached"]) for r in records),
        "target_ci95_rel": ci,
        "budget_s": budget,
        "workers": workers,
        "extension_runs": len(second_tasks),
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(args).items()},
        "files": [str(p) for p in [args.out / "fig1_points.csv", args.out / "fig1_curves.csv", *figures]],
    }
    files.write_json(args.out / "fig1_summary.json", summary)
    print(f"wrote {', '.join(summary['files'])} and {args.out / 'fig1_summary.json'}")
    print(f"total wall time {wall:.1f} s; widest 95% CI +-{100 * widest['ci95_rel']:.2f}% "
          f"({widest['scheme']}, N={widest['n_agents']}, rho={widest['rho']}); "
          f"{summary['points_within_target']}/{len(records)} points within +-{100 * ci:g}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
