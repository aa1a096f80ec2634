"""Cost versus load of the baselines on general communication graphs (the figures of ``docs/topologies.md``).

Usage::

    nice -n 10 python -m baselines.topologies              # every point (about 25 min on one busy core)
    python -m baselines.topologies --plot-only              # redraw the figures from the saved CSV
    python -m baselines.topologies --quick --out /tmp/t.csv --figure-dir /tmp   # smoke run (seconds)

N = 16 agents on the complete graph, a ring, a 4×4 grid, a star and one random geometric graph, τ = 1, dt = τ/5, on
the decision grid, scored by :func:`cnet_env.evaluation.evaluate` with plain averages over a fixed window (long: on
a sparse graph with γ = 1 a reception copies a neighbour's stale state, and the disagreement between distant agents
relaxes slowly, over hundreds of τ on the ring). The
schemes (:data:`SCHEMES`), the protocol, the drift check that leaves non-stationary points out of the plot and the
comparison of every trigger with TT on round robin at its own load (:func:`equal_load_table`) are those of
``docs/topologies.md`` ("The setting", "Reading"). Points already in the CSV are kept (the run resumes); ``--fresh``
starts over.
"""

from __future__ import annotations

import csv
import math
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env.evaluation import evaluate
from cnet_env.experiments import cli
from cnet_env.experiments.plots import Series, plot_cost_vs_load
from cnet_env.experiments.references import match_load
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, TimeTriggered
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.graphs import grid_positions, random_geometric_points
from cnet_env.sim.streams import seed_sequence
from training.manifest import model_path

PROG = "python -m baselines.topologies"
ROOT = Path(__file__).resolve().parent.parent

N_AGENTS = 16
TAU = 1.0
DT = 0.2
#: the graphs of the study, as ConsensusConfig keywords
GRAPHS: dict[str, dict[str, Any]] = {
    "complete": {"graph": "complete"},
    "ring": {"graph": "ring"},
    "grid": {"graph": "grid", "graph_shape": (4, 4)},
    "star": {"graph": "star"},
    "random_geometric": {"graph": "random_geometric", "radius": 0.35, "graph_seed": 3},
}
SCHEMES: tuple[str, ...] = ("tt_tdma", "tt_tdma_reuse", "et_aloha", "et_cs_aloha", "et_csma", "tt_tdma_g05",
                            "tt_tdma_reuse_g05", "et_tdma", "et_tdma_reuse")
#: the event triggers of the study (compared with TT on round robin at equal load)
TRIGGERS: tuple[str, ...] = ("et_aloha", "et_cs_aloha", "et_csma", "et_tdma", "et_tdma_reuse")
#: schemes run with receptions that average instead of copy (mixing γ = 0.5), on the non-complete graphs only
MIXED = {"tt_tdma_g05": "tt_tdma", "tt_tdma_reuse_g05": "tt_tdma_reuse"}
SLOT_STEPS: tuple[int, ...] = (5, 7, 10, 15, 25)
ET_LOADS: tuple[float, ...] = (0.3, 0.5, 0.8, 1.2, 2.0, 3.0)
PILOT_DELTA = 2.0
#: thresholds of slot-aware ET (on TDMA its load saturates below one send per slot, so no pilot aims it)
ET_TDMA_DELTAS: tuple[float, ...] = (0.5, 1.0, 2.0, 4.0)
FIELDS = ("graph", "scheme", "parameter", "load", "normalized_cost", "stderr", "reception_loss", "collision_share",
          "packet_loss", "drift", "n_copies", "steps", "wall_s")
#: a point whose second half of the measurement costs this much more than its first is not stationary
DRIFT_LIMIT = 1.25


@dataclass
class Options:
    """Cost versus load of TT/TDMA (with and without spatial reuse), ET/ALOHA, ET-CS and ET/CSMA on graphs."""

    out: Path = ROOT / "docs" / "data" / "topologies.csv"
    """CSV of the points (appended to; the run resumes from it)."""
    figure_dir: Path = ROOT / "docs"
    """Where the figures go (topologies_cost_vs_load.png, topologies_graphs.png)."""
    graphs: tuple[str, ...] = tuple(GRAPHS)
    """Graphs to run."""
    schemes: tuple[str, ...] = SCHEMES
    """Schemes to run."""
    n_copies: int = 48
    """Independent copies per point."""
    warmup_steps: int = 8000
    """Steps before the measurement."""
    steps: int = 25000
    """Measured steps per copy."""
    seed: int = 0
    """Seed of the study (each point gets its own child seed)."""
    quick: bool = False
    """Tiny runs (a smoke test of the script; the numbers mean nothing)."""
    plot_only: bool = False
    """Only redraw the figures from the CSV."""
    fresh: bool = False
    """Start the CSV over instead of resuming."""
    learned: tuple[Path, ...] = ()
    """Run folders of ``python -m training.train`` to score with the same protocol (scheme ``learned``, on the
    graph the run was trained on; needs the train extra); the baselines are not run then."""
    stochastic: bool = False
    """With ``learned``: sample the actions from the policy (as in training) instead of taking the argmax."""
    generalist: Path | None = None
    """A conditioned trigger (``python -m training.generalist``, e.g. ``models/generalist_aloha``) to place on
    each graph of ``--generalist-graphs`` at each load of ``--generalist-loads`` (calibrated there), scored with
    the study's protocol beside TT/TDMA (round robin and spatial reuse), ET/ALOHA, ET-CS and ET/CSMA at its
    load; rows go to ``--generalist-out``. The other points are not run then."""
    generalist_graphs: tuple[str, ...] = ("ring", "grid")
    """Graphs of the generalist's comparison."""
    generalist_loads: tuple[float, ...] = (0.5, 0.8)
    """Loads of the generalist's comparison (in (0, 1]; it was searched on budgets up to 0.9)."""
    generalist_out: Path = ROOT / "docs" / "data" / "topologies_generalist.csv"
    """CSV of the generalist's comparison (rewritten)."""
    generalist_tt_only: bool = False
    """With ``generalist``: redo only the TT rows of ``--generalist-out`` (with the seeds the full run gives them), at
    the generalist's load recorded there; its other rows are kept as they are (no placement, calibration or ET
    matching: minutes instead of a quarter of an hour)."""


def config_for(graph: str, scheme: str, parameter: float) -> ConsensusConfig:
    """The system of one point: ``parameter`` is the slot in steps (TT) or unused (ET: Δ is the policy's)."""
    kwargs: dict[str, Any] = {"n_agents": N_AGENTS, "tau": TAU, "dt": DT, **GRAPHS[graph]}
    if scheme in MIXED:
        kwargs["mixing"] = 0.5
        scheme = MIXED[scheme]
    if scheme.startswith("tt_tdma"):
        kwargs.update(mac="tdma", slot=int(parameter) * DT, tdma_reuse=scheme == "tt_tdma_reuse")
    elif scheme.startswith("et_tdma"):
        kwargs.update(mac="tdma", tdma_reuse=scheme == "et_tdma_reuse")  # slots of τ
    elif scheme == "et_csma":
        kwargs.update(mac="csma")
    else:
        kwargs.update(mac="aloha")
    return ConsensusConfig(**kwargs)


def policy_for(scheme: str, parameter: float):
    """The baseline of one point: TT follows the TDMA schedule; the ET rules use Δ = ``parameter``."""
    if scheme.startswith("tt_tdma"):
        return TimeTriggered()
    if scheme == "et_cs_aloha":
        return EventTriggeredCarrierSense(parameter)
    return EventTriggered(parameter)


def measure(policy: Any, config: ConsensusConfig, n_copies: int, warmup_steps: int, steps: int,
            seed: np.random.SeedSequence) -> dict[str, float]:
    """Run ``policy`` on ``config`` on the shared evaluation path (:func:`cnet_env.evaluation.evaluate` on the
    decision grid, plain time averages, a fixed window): normalised cost per copy, its standard error, load,
    losses.

    :param policy: a batched policy
    :param config: the system
    :param n_copies: independent copies
    :param warmup_steps: steps discarded first
    :param steps: measured steps
    :param seed: seed of the simulation and of the policy
    :return: the point's numbers
    """
    with warnings.catch_warnings():
        # the drift check's verdict is the CSV's drift column (and the plot leaves such points out)
        warnings.filterwarnings("ignore", message="evaluate: not stationary", category=RuntimeWarning)
        result = evaluate(policy, config, grid=True, n_copies=n_copies, seed=seed, warmup_steps=warmup_steps,
                          min_steps=steps, max_steps=steps, target_rel_stderr=math.inf, variance_reduction="plain")
    # collision_share is per reception (on the complete graph, per packet is the same); drift is the second half of
    # the window over the first (about 1 when stationary; growing disagreement shows here): evaluate's drift check
    # (NaN under its DRIFT_MIN_COPIES copies)
    return {"load": result.load, "normalized_cost": result.normalized_cost, "stderr": result.stderr,
            "reception_loss": result.reception_loss_rate, "collision_share": result.collision_rate,
            "packet_loss": result.loss_rate, "drift": math.nan if result.drift is None else result.drift,
            "n_copies": n_copies, "steps": result.steps, "wall_s": result.wall_time}


def et_deltas(graph: str, scheme: str, options: Options, seed: np.random.SeedSequence) -> list[float]:
    """Thresholds aimed at :data:`ET_LOADS` from a pilot run at Δ = 2 (load ∝ 1/Δ²)."""
    pilot_steps = 300 if options.quick else 3000
    pilot = measure(policy_for(scheme, PILOT_DELTA), config_for(graph, scheme, 0.0), 16, pilot_steps // 3,
                    pilot_steps, seed)
    return [round(PILOT_DELTA * math.sqrt(pilot["load"] / rho), 3) for rho in ET_LOADS]


def points(graph: str, scheme: str, options: Options, seed: np.random.SeedSequence) -> list[float]:
    """The parameters of one curve (slot steps, or Δ)."""
    if scheme in MIXED and graph == "complete":
        return []  # the study's γ = 0.5 curves are for the sparse graphs
    if scheme.startswith(("tt_tdma", "et_tdma")):
        if "reuse" in scheme and graph == "complete":
            return []  # every agent hears every other: no reuse (the config refuses tdma_reuse there)
        if "reuse" in scheme and config_for(graph, scheme, SLOT_STEPS[0]).tdma_slots == N_AGENTS:
            return []  # every agent its own colour (the star): the round robin again
        return [float(s) for s in SLOT_STEPS] if scheme.startswith("tt") else list(ET_TDMA_DELTAS)
    return et_deltas(graph, scheme, options, seed)


def frame_copy_map(config: ConsensusConfig) -> np.ndarray:
    """Where each agent's state comes from after one TDMA frame of copying receptions (γ = 1, no loss).

    In a slot every owner broadcasts and each of its neighbours takes the owner's state (plus noise, which does
    not matter here); the distance-2 colouring (or the round robin) gives every receiver at most one owner. The
    composite over the frame maps agent i to the agent whose state of one frame ago i holds now.

    :param config: a ``tdma`` config on a general graph
    :return: ``(N,)`` int, ``source[i]``
    """
    n = config.n_agents
    slots = np.arange(n) if config.tdma_colors is None else np.array(config.tdma_colors)
    neighbours: list[list[int]] = [[] for _ in range(n)]
    assert config.graph_edges is not None, "a general graph"
    for a, b in config.graph_edges:
        neighbours[a].append(b)
        neighbours[b].append(a)
    source = np.arange(n)
    for slot in range(int(slots.max()) + 1):
        new = source.copy()
        for owner in np.flatnonzero(slots == slot):
            for i in neighbours[owner]:
                new[i] = source[owner]
        source = new
    return source


def lineages(source: np.ndarray) -> list[int]:
    """Lengths of the cycles of the map ``i → source[i]``: the lineages that survive every frame for ever.

    One cycle of length 1 (a single agent whose state eventually reaches everyone) means consensus; anything
    else keeps several independent lineages whose differences collect noise without bound.
    """
    n = source.size
    image = np.arange(n)
    for _ in range(n):  # after N steps every agent sits on a cycle
        image = source[image]
    on_cycle = sorted(set(image.tolist()))
    seen: set[int] = set()
    cycles = []
    for start in on_cycle:
        if start in seen:
            continue
        length, agent = 0, start
        while agent not in seen:
            seen.add(agent)
            agent = int(source[agent])
            length += 1
        cycles.append(length)
    return cycles


def print_lineages() -> None:
    """The surviving lineages of every TDMA schedule of the study (γ = 1)."""
    print("surviving lineages of one TDMA frame with copying receptions (cycle lengths; [1] = consensus):")
    for graph in GRAPHS:
        if graph == "complete":
            continue
        for scheme in ("tt_tdma", "tt_tdma_reuse"):
            config = config_for(graph, scheme, SLOT_STEPS[0])
            if scheme == "tt_tdma_reuse" and config.tdma_slots == N_AGENTS:
                continue
            print(f"  {graph:>16} {scheme:>13}: {lineages(frame_copy_map(config))}")


def log_log_at(curve: Sequence[tuple[float, float, float]], load: float) -> tuple[float, float] | None:
    """A cost curve's value at ``load``: linear in log cost against log load between the two measured points that
    bracket it (the point itself where one sits at ``load``), with its standard error from theirs (independent runs:
    each point's relative error times its weight).

    :param curve: measured points ``(load, cost, stderr)``
    :param load: where
    :return: ``(cost, stderr)``, or ``None`` outside the curve's loads
    """
    points = sorted(curve)
    for at, cost, stderr in points:
        if math.isclose(at, load, rel_tol=1e-9):
            return cost, stderr
    for (l0, c0, e0), (l1, c1, e1) in zip(points, points[1:], strict=False):  # neighbours
        if l0 < load < l1:
            w = math.log(load / l0) / math.log(l1 / l0)
            cost = math.exp((1.0 - w) * math.log(c0) + w * math.log(c1))
            return cost, cost * math.hypot((1.0 - w) * e0 / c0, w * e1 / c1)
    return None


def equal_load_table(rows: Sequence[dict[str, Any]], graphs: Sequence[str] = ("ring", "grid")) -> list[dict[str, Any]]:
    """Every stationary trigger point (:data:`TRIGGERS`) on ``graphs`` beside TT on round robin at the trigger's own
    load (:func:`log_log_at` on TT's measured slots; points outside TT's loads, above one send per τ or below its
    longest slot, have no TT at equal load and are left out).

    :param rows: the study's rows (:func:`read_rows`)
    :param graphs: the graphs to compare on
    :return: one dict per trigger point: graph, scheme, parameter, load, its cost and standard error, TT's
        interpolated cost and standard error there, and ``ratio`` = trigger / TT
    """
    table = []
    for graph in graphs:
        tt = [(r["load"], r["normalized_cost"], r["stderr"]) for r in rows
              if r["graph"] == graph and r["scheme"] == "tt_tdma" and not r["drift"] > DRIFT_LIMIT]
        for r in rows:
            if r["graph"] != graph or r["scheme"] not in TRIGGERS or r["drift"] > DRIFT_LIMIT:
                continue
            at = log_log_at(tt, r["load"])
            if at is not None:
                table.append({"graph": graph, "scheme": r["scheme"], "parameter": r["parameter"], "load": r["load"],
                              "cost": r["normalized_cost"], "stderr": r["stderr"], "tt_cost": at[0],
                              "tt_stderr": at[1], "ratio": r["normalized_cost"] / at[0]})
    return table


def print_equal_load(rows: Sequence[dict[str, Any]]) -> None:
    """Print :func:`equal_load_table`: per graph and trigger, the range of trigger / TT round robin at equal load."""
    table = equal_load_table(rows)
    if not table:
        return
    print("every trigger against TT on round robin at the trigger's own load (TT interpolated log-log between its "
          "two bracketing slots):")
    for graph in dict.fromkeys(t["graph"] for t in table):
        mine = [t for t in table if t["graph"] == graph]
        for scheme in dict.fromkeys(t["scheme"] for t in mine):
            part = [t for t in mine if t["scheme"] == scheme]
            print(f"  {graph:>5} {scheme:>13}: {len(part)} points at loads {min(t['load'] for t in part):.3f}-"
                  f"{max(t['load'] for t in part):.3f}, cost {min(t['ratio'] for t in part):.2f}-"
                  f"{max(t['ratio'] for t in part):.1f}x TT's")
        print(f"  {graph:>5} every trigger: {min(t['ratio'] for t in mine):.2f}-{max(t['ratio'] for t in mine):.1f}x "
              "TT's")


def read_rows(path: Path) -> list[dict[str, Any]]:
    """The CSV's rows (numbers as floats)."""
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        for key in FIELDS[2:]:
            row[key] = float(row[key])
    return rows


def graph_name(config: ConsensusConfig) -> str:
    """The study's name of the graph of ``config`` (a key of :data:`GRAPHS`)."""
    for name, kwargs in GRAPHS.items():
        if ConsensusConfig(n_agents=N_AGENTS, tau=TAU, dt=DT, **kwargs).graph_edges == config.graph_edges:
            return name
    raise ValueError(f"the run's graph {config.graph!r} is none of the study's graphs {list(GRAPHS)}")


@contextmanager
def appending(path: Path) -> Iterator[Callable[[dict[str, Any]], None]]:
    """Write rows of :data:`FIELDS` at the end of the CSV ``path`` (header first in a new file), each flushed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    new_file = not path.exists()
    with path.open("a", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=FIELDS)
        if new_file:
            writer.writeheader()

        def write(row: dict[str, Any]) -> None:
            writer.writerow(row)
            handle.flush()

        yield write


def sizes(options: Options) -> tuple[int, int, int]:
    """Copies, warm-up and measured steps of a point (tiny with ``--quick``)."""
    if options.quick:
        return 4, 50, 200
    return options.n_copies, options.warmup_steps, options.steps


def run_learned(options: Options) -> None:
    """Score trained runs with :func:`measure` (deterministic actions) and append them as scheme ``learned``."""
    from training.sb3_run import SB3BatchedPolicy, load_run

    with appending(options.out) as write:
        for index, folder in enumerate(options.learned):
            loaded = load_run(folder)
            config = loaded.env_config
            if (config.n_agents, config.tau, config.dt) != (N_AGENTS, TAU, DT):
                raise ValueError(f"{folder}: trained with N={config.n_agents}, tau={config.tau}, dt={config.dt}; "
                                 f"the study has N={N_AGENTS}, tau={TAU}, dt={DT}")
            seed = np.random.SeedSequence(seed_sequence(options.seed).entropy, spawn_key=(99, index))
            policy = SB3BatchedPolicy.from_run(loaded, deterministic=not options.stochastic)
            result = measure(policy, config, options.n_copies, options.warmup_steps, options.steps, seed)
            scheme = f"learned_{config.mac}" + ("_stochastic" if options.stochastic else "")
            write({"graph": graph_name(config), "scheme": scheme, "parameter": config.comm_cost, **result})
            print(f"{folder} ({scheme}, λ = {config.comm_cost:g}): {graph_name(config)}, load {result['load']:.3f}  "
                  f"cost {result['normalized_cost']:.4g} ± {result['stderr']:.2g}  reception loss "
                  f"{result['reception_loss']:.3f}", flush=True)


def _matched_delta(graph: str, scheme: str, load: float, seed: np.random.SeedSequence, quick: bool) -> float:
    """Δ of an ET scheme at ``load`` on ``graph``: :func:`~cnet_env.experiments.references.match_load` (load ∝
    Δ^-2 to start) on short runs."""
    steps = 300 if quick else 4000
    _, delta, _ = match_load(
        lambda delta: measure(policy_for(scheme, delta), config_for(graph, scheme, 0.0), 16, steps // 3, steps, seed),
        lambda pilot: max(pilot["load"], 1e-6), load, PILOT_DELTA, iterations=2 if quick else 5, exponent=-2.0,
        rtol=0.01)
    return round(delta, 4)


def tt_at_load(graph: str, scheme: str, load: float, slot: float, n_copies: int, warmup: int, steps: int,
               seeds: Sequence[np.random.SeedSequence]) -> dict[str, Any]:
    """TT on a TDMA schedule at exactly ``load``: run at ``slot`` where it is a whole number of steps, else at the two
    whole-step slots that bracket it and interpolate (:func:`log_log_at`); a slot under τ (5 steps) is out of TT's
    reach, and it runs at τ, its highest load, instead.

    :param graph: the study's graph
    :param scheme: ``tt_tdma`` or ``tt_tdma_reuse``
    :param load: the load to report TT at
    :param slot: the slot, in steps, of that load (τ/load on round robin)
    :param n_copies: copies per run
    :param warmup: warm-up steps
    :param steps: measured steps
    :param seeds: one seed per run (two)
    :return: :func:`measure`'s numbers at ``load`` (the worse drift of the two runs, their summed wall time) and
        ``tt_at_load``, how they were got
    """
    slots = sorted({max(5, math.floor(slot + 1e-9)), max(5, math.ceil(slot - 1e-9))})
    runs = [measure(TimeTriggered(), config_for(graph, scheme, s), n_copies, warmup, steps, seed)
            for s, seed in zip(slots, seeds[:len(slots)], strict=True)]
    if len(runs) == 1:
        how = "exact" if slots[0] >= slot - 1e-9 else f"out of reach: slot {slots[0]} (TT's highest load)"
        return {**runs[0], "tt_at_load": f"{how}, slot {slots[0]}"}
    # TT's load on a schedule is the schedule's (config.load, exactly in the long run; a short window's count of
    # whole frames would not bracket the load)
    nominal = [_schedule_load(config_for(graph, scheme, s)) for s in slots]
    at = log_log_at([(at, r["normalized_cost"], r["stderr"]) for at, r in zip(nominal, runs, strict=True)], load)
    assert at is not None, (slots, nominal, load)  # the two slots bracket the load
    loads = ", ".join(f"{s} ({at:.3f})" for s, at in zip(slots, nominal, strict=True))
    return {**runs[0], "load": load, "normalized_cost": at[0], "stderr": at[1],
            "drift": max(r["drift"] for r in runs), "wall_s": sum(r["wall_s"] for r in runs),
            "tt_at_load": f"interpolated log-log between slots {loads}"}


def _tt_points(graph: str, load: float, n_copies: int, warmup: int, steps: int,
               seeds: Sequence[np.random.SeedSequence]) -> list[tuple[str, float, dict[str, Any]]]:
    """TT on round robin and on the reuse schedule at ``load`` (:func:`tt_at_load`): ``(scheme, slot, result)``."""
    points = []
    colours = config_for(graph, "tt_tdma_reuse", SLOT_STEPS[0]).tdma_slots
    for k, (scheme, per_slot) in enumerate((("tt_tdma", 1.0), ("tt_tdma_reuse", N_AGENTS / colours))):
        exact = per_slot * TAU / (max(load, 1e-6) * DT)  # the slot, in steps, that runs at the load
        points.append((scheme, exact, tt_at_load(graph, scheme, load, exact, n_copies, warmup, steps,
                                                 seeds[2 * k:2 * k + 2])))
    return points


def _generalist_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of a ``--generalist-out`` CSV, the numbers the TT rows are redone from as floats (which print back as
    they were read), the rest as text."""
    if not path.is_file():
        raise ValueError(f"{path} is not a file (the TT rows redone are those of an earlier full run's CSV)")
    with path.open(newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    for row in rows:
        for key, value in row.items():
            if key in ("target_load", "load", "normalized_cost", "stderr", "z") and value not in ("", None):
                row[key] = float(value)
    return rows


def check_tt_only(options: Options) -> None:
    """Before any work: ``--generalist-tt-only`` needs a ``--generalist-out`` with a generalist row (its load, cost
    and standard error) for every graph and load asked.

    :raises ValueError: naming the file and what it lacks
    """
    try:
        rows = _generalist_rows(options.generalist_out)
        have = {(r["graph"], r["target_load"]) for r in rows if r["scheme"] == "generalist"
                and all(isinstance(r.get(key), float) for key in ("load", "normalized_cost", "stderr"))}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise ValueError(f"--generalist-tt-only: cannot read {options.generalist_out}: {error}") from None
    missing = [(g, t) for g in options.generalist_graphs for t in options.generalist_loads if (g, t) not in have]
    if missing:
        raise ValueError(f"--generalist-tt-only: {options.generalist_out} has no complete generalist row for "
                         f"{', '.join(f'{g} at {t:g}' for g, t in missing)}: run without --generalist-tt-only first")


def _redo_tt_rows(rows: Sequence[dict[str, Any]], graph: str, target: float, n_copies: int, warmup: int, steps: int,
                  seeds: Sequence[np.random.SeedSequence]) -> list[dict[str, Any]]:
    """One point of the generalist's comparison with its TT rows redone at the generalist's recorded load."""
    point = [dict(r) for r in rows if r["graph"] == graph and r["target_load"] == target]
    learned = next((r for r in point if r["scheme"] == "generalist"), None)
    if learned is None:
        raise ValueError(f"the generalist's CSV has no generalist row for {graph} at load {target:g}: run without "
                         "--generalist-tt-only")
    redone = {scheme: (exact, tt) for scheme, exact, tt in _tt_points(graph, learned["load"], n_copies, warmup, steps,
                                                                       seeds)}
    for row in point:
        if row["scheme"] in redone:
            exact, tt = redone[row["scheme"]]
            row.update(parameter=exact, **tt, z=(tt["normalized_cost"] - learned["normalized_cost"]) / math.hypot(
                tt["stderr"], learned["stderr"]))
            _print_row(row)
    return point


def _print_row(row: dict[str, Any]) -> None:
    """One point of the generalist's comparison, as it is measured."""
    print(f"{row['graph']:>5} L={row['target_load']:g} {row['scheme']:>13} {row['parameter']:8.4g}: load "
          f"{row['load']:.3f}  cost {row['normalized_cost']:.4g} ± {row['stderr']:.2g}"
          + (f"  z {row['z']:+.1f}" if "z" in row else "")
          + (f"  ({row['tt_at_load']})" if "tt_at_load" in row else ""), flush=True)


def _schedule_load(config: ConsensusConfig) -> float:
    """The load of a TDMA config's schedule (every TT point's channel has one)."""
    assert config.load is not None, "a scheduled channel"
    return config.load


def run_generalist(options: Options) -> list[dict[str, Any]]:
    """Place a conditioned trigger on the graphs at the loads asked, score it and the baselines at its load with
    the study's protocol, write ``--generalist-out``, and print the margins z = (baseline − generalist)/SE."""
    from training.generalist import load_generalist_run

    assert options.generalist is not None
    family = load_generalist_run(model_path(options.generalist))
    n_copies, warmup, steps = sizes(options)
    root = seed_sequence(options.seed)
    rows: list[dict[str, Any]] = []
    kept = _generalist_rows(options.generalist_out) if options.generalist_tt_only else []
    for g_index, graph in enumerate(options.generalist_graphs):
        for l_index, target in enumerate(options.generalist_loads):
            seed = np.random.SeedSequence(root.entropy, spawn_key=(77, g_index, l_index))
            calibration_seed, measure_seed, *match_seeds = seed.spawn(2 + 3)
            if options.generalist_tt_only:
                rows += _redo_tt_rows(kept, graph, target, n_copies, warmup, steps, seed.spawn(4))
                continue
            system = config_for(graph, "et_aloha", 0.0)
            placed = family.at(N_AGENTS, target, system=system, seed=int(calibration_seed.generate_state(1)[0]),
                               n_copies=8 if options.quick else 32, max_steps=300 if options.quick else 10_000)
            policy = placed.policy(system, True)
            learned = measure(policy, system, n_copies, warmup, steps, measure_seed)
            load = learned["load"]
            point: list[tuple[str, float, Any, ConsensusConfig | None, dict[str, Any] | None]] = [
                ("generalist", float(target), policy, system, learned)]
            tt_seeds = seed.spawn(4)  # after the five above: their streams are unchanged
            for scheme, exact, tt in _tt_points(graph, load, n_copies, warmup, steps, tt_seeds):
                point.append((scheme, exact, TimeTriggered(), None, tt))
            for k, scheme in enumerate(("et_aloha", "et_cs_aloha", "et_csma")):
                delta = _matched_delta(graph, scheme, load, match_seeds[k], options.quick)
                point.append((scheme, delta, policy_for(scheme, delta), config_for(graph, scheme, 0.0), None))
            for scheme, parameter, rule, config, result in point:
                if result is None:
                    assert config is not None, "only the TT points come measured, without their config"
                    result = measure(rule, config, n_copies, warmup, steps, measure_seed)
                row = {"graph": graph, "target_load": target, "scheme": scheme, "parameter": parameter, **result}
                if scheme == "generalist":
                    row["calibrated_log_delta"] = (placed.calibration or {}).get("log_delta")
                else:
                    row["z"] = (result["normalized_cost"] - learned["normalized_cost"]) / math.hypot(
                        result["stderr"], learned["stderr"])
                rows.append(row)
                _print_row(row)
    options.generalist_out.parent.mkdir(parents=True, exist_ok=True)
    with options.generalist_out.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    wins = sum(all(r["z"] >= 3 for r in rows if r["graph"] == g and r["target_load"] == t
                   and isinstance(r.get("z"), float))
               for g in options.generalist_graphs for t in options.generalist_loads)
    print(f"generalist >= 3 combined standard errors below every decentralised baseline at {wins}/"
          f"{len(options.generalist_graphs) * len(options.generalist_loads)} graph points", flush=True)
    return rows


def run(options: Options) -> None:
    """Measure every missing point and append it to the CSV."""
    if options.fresh and options.out.exists():
        options.out.unlink()
    done = {(r["graph"], r["scheme"], r["parameter"]) for r in read_rows(options.out)}
    n_copies, warmup, steps = sizes(options)
    root = seed_sequence(options.seed)
    with appending(options.out) as write:
        for g_index, graph in enumerate(GRAPHS):
            if graph not in options.graphs:
                continue
            for s_index, scheme in enumerate(SCHEMES):
                if scheme not in options.schemes:
                    continue
                curve_seed = np.random.SeedSequence(root.entropy, spawn_key=(g_index, s_index))
                pilot_seed, *point_seeds = curve_seed.spawn(1 + 16)
                for p_index, parameter in enumerate(points(graph, scheme, options, pilot_seed)):
                    if (graph, scheme, parameter) in done:
                        continue
                    result = measure(policy_for(scheme, parameter), config_for(graph, scheme, parameter), n_copies,
                                     warmup, steps, point_seeds[p_index])
                    write({"graph": graph, "scheme": scheme, "parameter": parameter, **result})
                    print(f"{graph:>16} {scheme:>13} {parameter:7.3f}: load {result['load']:.3f}  cost "
                          f"{result['normalized_cost']:.4g} ± {result['stderr']:.2g}  reception loss "
                          f"{result['reception_loss']:.3f}  ({result['wall_s']:.0f} s)", flush=True)


LABELS = {
    "tt_tdma": "TT / TDMA (round robin)",
    "tt_tdma_reuse": "TT / TDMA with spatial reuse",
    "et_aloha": "ET / pure ALOHA",
    "et_cs_aloha": "ET-CS / pure ALOHA",
    "et_csma": "ET / CSMA",
    "tt_tdma_g05": "TT / TDMA (round robin), γ = 0.5",
    "tt_tdma_reuse_g05": "TT / TDMA with reuse, γ = 0.5",
    "et_tdma": "ET / TDMA (round robin, slot τ)",
    "et_tdma_reuse": "ET / TDMA with reuse (slot τ)",
}
STYLES = {"tt_tdma": ("C0", "o", "-"), "tt_tdma_reuse": ("C0", "s", "--"), "et_aloha": ("C3", "^", "-"),
          "et_cs_aloha": ("C2", "v", "-"), "et_csma": ("C1", "D", "-"), "tt_tdma_g05": ("C4", "o", "-"),
          "tt_tdma_reuse_g05": ("C4", "s", "--"), "et_tdma": ("C5", "P", "-"), "et_tdma_reuse": ("C5", "X", "--")}


def plot(options: Options) -> list[Path]:
    """Draw the cost-versus-load panels (one per graph) and the graphs with their reuse colouring."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig: Any, name: str) -> Path:
        fig.savefig(options.figure_dir / name, dpi=110)
        plt.close(fig)
        return options.figure_dir / name

    rows = read_rows(options.out)
    graphs = [g for g in GRAPHS if any(r["graph"] == g for r in rows)]
    fig, grid_axes = plt.subplots(2, 3, figsize=(13.5, 8.2), sharex=True, sharey=True)
    axes = grid_axes.ravel()
    for index, (ax, graph) in enumerate(zip(axes, graphs, strict=False)):
        notes = []
        series = []
        for scheme in SCHEMES:
            curve = sorted((r for r in rows if r["graph"] == graph and r["scheme"] == scheme), key=lambda r: r["load"])
            if any(r["drift"] > DRIFT_LIMIT for r in curve):
                notes.append((LABELS[scheme], STYLES[scheme][0]))
            curve = [r for r in curve if not r["drift"] > DRIFT_LIMIT]  # not stationary: no cost to plot
            if not curve:
                continue
            colour, marker, line = STYLES[scheme]
            series.append(Series([r["load"] for r in curve], [r["normalized_cost"] for r in curve], LABELS[scheme],
                                 [1.96 * r["stderr"] for r in curve],
                                 dict(color=colour, marker=marker, linestyle=line, markersize=4, capsize=2)))
        for r in rows:
            if r["graph"] == graph and r["scheme"].startswith("learned"):
                if r["drift"] > DRIFT_LIMIT:
                    notes.append((f"learned, λ = {r['parameter']:g} ({r['scheme'][8:]})", "k"))
                    continue
                sampled = r["scheme"].endswith("stochastic")
                series.append(Series([r["load"]], [r["normalized_cost"]],
                                     "learned (PPO" + (", sampled actions)" if sampled else ")") + " / ALOHA",
                                     [1.96 * r["stderr"]],
                                     dict(color="k", marker="*", markersize=11, linestyle="none")))
                ax.annotate(f"λ = {r['parameter']:g}", (r["load"], r["normalized_cost"]), fontsize=7,
                            textcoords="offset points", xytext=(6, -10))
        reference = sorted((r for r in rows if r["graph"] == "complete" and r["scheme"] == "et_aloha"
                            and not r["drift"] > DRIFT_LIMIT), key=lambda r: r["load"])
        if graph != "complete" and reference:
            series.append(Series([r["load"] for r in reference], [r["normalized_cost"] for r in reference],
                                 "ET / pure ALOHA on the complete graph", style=dict(color="0.6", linestyle=":")))
        columns = grid_axes.shape[1]
        plot_cost_vs_load(ax, series, load_label=index >= columns, cost_label=index % columns == 0)
        for k, (label, colour) in enumerate(notes):
            ax.annotate(f"not stationary: {label}", (0.03, 0.03 + 0.06 * k), xycoords="axes fraction", fontsize=7,
                        color=colour)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks([0.2, 0.5, 1, 2, 4])
        ax.set_xticklabels(["0.2", "0.5", "1", "2", "4"])
        ax.minorticks_off()
        ax.set_title(graph.replace("_", " "))
    legend: dict[str, Any] = {}
    for ax in axes[:len(graphs)]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            legend.setdefault(lab, h)
    if len(graphs) < len(axes):
        axes[len(graphs)].axis("off")
        axes[len(graphs)].legend(list(legend.values()), list(legend), loc="center", fontsize=8, frameon=False)
    fig.suptitle(f"N = {N_AGENTS}, τ = {TAU:g}, dt = τ/{round(TAU / DT)}, mixing γ = 1 unless marked, cost on the "
                 "complete graph; 95 % intervals", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    written = [save(fig, "topologies_cost_vs_load.png")]

    # the graphs and their distance-2 colourings (the reuse schedule's slots)
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    for ax, graph in zip(axes, ("ring", "grid", "star", "random_geometric"), strict=True):
        config = config_for(graph, "tt_tdma_reuse", SLOT_STEPS[0])
        assert config.graph_edges is not None, "the four sparse graphs"
        if graph == "ring":
            angle = 2 * np.pi * np.arange(N_AGENTS) / N_AGENTS
            pos = np.stack([np.cos(angle), np.sin(angle)], axis=1)
        elif graph == "grid":
            pos = grid_positions((4, 4))
        elif graph == "star":
            angle = 2 * np.pi * np.arange(N_AGENTS - 1) / (N_AGENTS - 1)
            pos = np.vstack([[0.0, 0.0], np.stack([np.cos(angle), np.sin(angle)], axis=1)])
        else:
            pos = random_geometric_points(N_AGENTS, GRAPHS[graph]["graph_seed"])
        for a, b in config.graph_edges:
            ax.plot(*pos[[a, b]].T, color="0.7", linewidth=1, zorder=1)
        colours = np.array(config.tdma_colors)
        ax.scatter(*pos.T, c=colours, cmap="tab20", s=160, zorder=2, edgecolors="k")
        for i, (px, py) in enumerate(pos):
            ax.annotate(str(i), (px, py), ha="center", va="center", fontsize=7, zorder=3)
        ax.set_title(f"{graph.replace('_', ' ')}: {len(config.graph_edges)} edges, {colours.max() + 1} colours",
                     fontsize=9)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle("N = 16: agent indices (the round robin's order) and distance-2 colours (the reuse slots)",
                 fontsize=10)
    fig.tight_layout()
    return [*written, save(fig, "topologies_graphs.png")]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study (or redraw it) and print where the figures went."""
    options = cli.parse(Options, argv, prog=PROG)
    unknown = [g for g in options.graphs if g not in GRAPHS] + [s for s in options.schemes if s not in SCHEMES]
    if unknown:
        cli.error(PROG, f"unknown graph(s)/scheme(s) {unknown}; graphs are {list(GRAPHS)}, schemes {list(SCHEMES)}")
    # every value and output path before the first point runs (a study takes minutes to hours)
    for flag, low in (("--seed", 0), ("--n-copies", 2), ("--warmup-steps", 0), ("--steps", 1)):
        cli.check_option(PROG, flag, getattr(options, flag[2:].replace("-", "_")), low=low, integer=True)
    if options.generalist is not None:
        cli.output_file(PROG, "--generalist-out", options.generalist_out)
    else:
        cli.output_folder(PROG, "--figure-dir", options.figure_dir)
        if not options.plot_only:
            cli.output_file(PROG, "--out", options.out)
    print_lineages()
    if options.generalist is not None:
        unknown = [g for g in options.generalist_graphs if g not in GRAPHS]
        bad = [t for t in options.generalist_loads if not 0.0 < t <= 1.0]
        if unknown or bad:
            cli.error(PROG, f"--generalist-graphs must be of {list(GRAPHS)} and --generalist-loads in (0, 1]; got "
                            f"{unknown or ''} {bad or ''}")
        if options.generalist_tt_only:
            try:
                check_tt_only(options)
            except ValueError as error:
                cli.error(PROG, str(error))
        run_generalist(options)
        return 0
    if options.learned:
        run_learned(options)
    elif not options.plot_only:
        run(options)
    print_equal_load(read_rows(options.out))
    for path in plot(options):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
