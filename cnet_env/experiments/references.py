"""The reference schemes at a given achieved load: what a learned trigger is compared with.

A learned policy lands at some load; each reference is tuned to that same load on the learned system's N, τ,
dt and channel, and scored by :func:`cnet_env.experiments.sweeps.run_point` (the evaluation of ``python -m
baselines.evaluate``) on the decision grid, where the learned policy lives (``grid=True``):

* ``tt_tdma``: TT on TDMA with slot τ/load (Theorem 3 beside it; on a grid of its own, where its answer is exact);
* ``et_<mac>``: the paper's ET on the learned policy's channel, Δ for that load;
* ``et_cs``: ET with carrier sense, its backoff window chosen from :data:`ET_CS_WINDOWS_TAU` to minimise the
  cost at the load (its nominal load re-adjusted per window until the achieved load matches);
* ``centralized``: :class:`cnet_env.policies.CentralizedScheduler` (full state, one packet at a time), its
  threshold tuned until its load matches.

Tuning runs are selected on one seed and the chosen setting is then scored on another, so the reported value
carries no winner's-curse bias from the selection.

With ``paired_with`` (the learned policy and its own run's window), :func:`references_at_load` then scores the
learned policy and every chosen reference once more on common random numbers and adds the paired difference
reference − learned to each reference's record (:func:`pair_with_references`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from cnet_env import theory
from cnet_env.evaluation.grid import EvaluationResult
from cnet_env.evaluation.paired import Contender, common_window, evaluate_paired, paired_difference
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import cli
from cnet_env.experiments.sweeps import Point, build_point, make_point, run_point, schedule_hint
from cnet_env.policies import CentralizedScheduler, centralized_threshold_guess
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import seed_sequence
from cnet_env.theory.checks import check_integer, check_real
from cnet_env.theory.pricing import Prediction

T = TypeVar("T")

__all__ = [
    "EvalOptions",
    "LOAD_MATCH_RTOL",
    "PAIRED_SLOPE_STEP",
    "match_load",
    "et_log_delta_step",
    "ET_CS_WINDOWS_TAU",
    "SELECTION_MARGIN",
    "tt_tdma_at_load",
    "et_at_load",
    "et_cs_at_load",
    "et_cs_tuned_at_load",
    "centralized_point",
    "centralized_at_load",
    "references_at_load",
    "reference_point",
    "pair_with_references",
]

#: A tuned reference is re-run until its achieved load is within this relative distance of the target.
LOAD_MATCH_RTOL = 0.01
#: On the paired runs each reference's cost is moved to the learned policy's load along its own cost–load slope,
#: measured by two more paired runs at its parameter × (1 ± this): at the plane's loads the 1 % of
#: LOAD_MATCH_RTOL moves J by up to 0.6 %, several paired standard errors, and on common noise the load does not
#: follow the parameter smoothly enough to be re-matched closer (a 2 % jitter at 16 copies). The two runs span
#: ±5 % of load, where J's slope is known to a few % and its curvature changes it by < 0.1 %.
PAIRED_SLOPE_STEP = 0.05
#: Backoff windows of the ET-CS search, in units of τ (each rounded to whole steps; 0: send at the first free step).
ET_CS_WINDOWS_TAU: tuple[float, ...] = (0.0, 0.25, 0.5, 1.0, 2.0, 4.0)
#: Windows whose first-round cost is within this many combined standard errors of the cheapest go to the second
#: round of :func:`et_cs_tuned_at_load` (at 2 a window truly as cheap as the best is kept with probability ~0.92)
SELECTION_MARGIN = 2.0


@dataclasses.dataclass(frozen=True)
class EvalOptions:
    """How every reference run is scored (:func:`cnet_env.experiments.sweeps.run_point`): the one set of evaluation
    options that the references, the trainers' comparisons and their command lines pass on, checked here."""

    n_copies: int = 128
    """Copies of each run (an integer >= 2)."""
    rel_stderr: float = 0.005
    """Each run's target relative standard error of the normalised cost (> 0): it stops there or at
    :attr:`max_steps`."""
    seed: int | np.random.SeedSequence = 0
    """The runs' seed (an integer >= 0 or a ``numpy.random.SeedSequence``); the selection runs of a tuned
    reference use seeds spawned from it."""
    max_steps: int = 1_000_000
    """Cap on the steps per copy of each run after its warm-up (an integer >= 1)."""
    progress: bool = True
    """Draw a progress bar per run on stderr."""
    prog: str = "cnet_env.experiments.references"
    """The program named in the warnings of a run that missed its error target."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "n_copies", check_integer("n_copies", self.n_copies, low=2))
        object.__setattr__(self, "rel_stderr", check_real("rel_stderr", self.rel_stderr, low=0.0, low_open=True))
        if not isinstance(self.seed, np.random.SeedSequence):
            object.__setattr__(self, "seed", check_integer("seed", self.seed, low=0))
        object.__setattr__(self, "max_steps", check_integer("max_steps", self.max_steps, low=1))
        if not isinstance(self.progress, (bool, np.bool_)):
            raise TypeError(f"progress must be a bool, got {type(self.progress).__name__} {self.progress!r}")
        if not isinstance(self.prog, str):
            raise TypeError(f"prog must be a str, got {type(self.prog).__name__} {self.prog!r}")

    def score(self, point: Point, what: str, seed: Any = None, rel_stderr: float | None = None) -> dict[str, Any]:
        """The :func:`~cnet_env.experiments.sweeps.run_point` record of ``point`` (labelled ``what``) with these
        options, ``seed`` and ``rel_stderr`` in place of the options' where given; warns if it missed its target."""
        rel = self.rel_stderr if rel_stderr is None else rel_stderr
        with ProgressBar(self.max_steps, what, disable=not self.progress) as bar:
            record = run_point(point, seed=self.seed if seed is None else seed, target_rel_stderr=rel,
                               n_copies=self.n_copies, max_steps=self.max_steps,
                               **cli.progress_kwargs(run_point, bar))
        cli.warn_if_imprecise(self.prog, what, record["normalized_cost"], record["stderr"], rel)
        return record


def _channel_kwargs(config: ConsensusConfig) -> dict[str, Any]:
    """``build_point`` keywords that keep the learned system's channel (its Bernoulli loss probability)."""
    return {"loss_prob": config.loss_prob} if config.channel.uses_loss_prob else {}


def _tt_tdma_point(config: ConsensusConfig, load: float) -> Point:
    return build_point("tt", "tdma", config.n_agents, load, tau=config.tau, grid=True)


def _et_point(config: ConsensusConfig, load: float) -> Point:
    return build_point("et", config.mac, config.n_agents, load, tau=config.tau, dt=config.dt, grid=True,
                       **_channel_kwargs(config))


def _et_cs_point(config: ConsensusConfig, rho: float, backoff: float | None) -> Point:
    return build_point("et_cs", config.mac, config.n_agents, rho, tau=config.tau, dt=config.dt, grid=True,
                       backoff=backoff, **_channel_kwargs(config))


def _check_load(config: ConsensusConfig, load: float) -> float:
    if isinstance(load, bool) or not isinstance(load, (int, float)) or not math.isfinite(load) or load <= 0:
        raise ValueError(f"load must be a finite number > 0, got {load!r}")
    if load >= config.tau / config.dt:
        raise ValueError(f"load={load!r} needs more than one start per step (tau/dt = {config.tau / config.dt:g})")
    return float(load)


def tt_tdma_at_load(config: ConsensusConfig, load: float, options: EvalOptions = EvalOptions()
                    ) -> dict[str, Any] | None:
    """TT on TDMA at ``load`` (slot τ/load), or ``None`` above load 1.

    TT's events fall on its grid and its step cost is exact in expectation for any dt, so its answer does not
    depend on the grid: the run uses ``build_point``'s own grid dt = τ/m with a slot of k steps, m/k within
    :data:`~cnet_env.experiments.sweeps.TDMA_LOAD_RTOL` of ``load``, rather than the learned dt, on which a whole number
    of steps per slot would round the load (at dt = τ/10, load 0.6 would become 10/17 = 0.588).

    :param config: the learned system (N, τ)
    :param load: the load to match
    :param options: how the run is scored (:class:`EvalOptions`)
    :return: the :func:`~cnet_env.experiments.sweeps.run_point` record, with ``theory`` (Theorem 3 at its own load) and
        ``theory_at_load`` (at ``load``)
    """
    load = _check_load(config, load)
    if load > 1.0:
        return None
    point = _tt_tdma_point(config, load)
    record = options.score(point, f"TT/TDMA at load {load:.4g}")
    record["theory_at_load"] = float(theory.tt_tdma_cost(load))
    return record


def et_at_load(config: ConsensusConfig, load: float, options: EvalOptions = EvalOptions()) -> dict[str, Any]:
    """The paper's ET on ``config``'s channel with Δ for ``load`` (on the grid: the discrete trigger's load).

    :param config: the learned system
    :param load: the load to match
    :param options: how each run is scored (:class:`EvalOptions`)
    :return: the record (``theory``: the paper's formula for that channel, where there is one)
    """
    load = _check_load(config, load)
    return options.score(_et_point(config, load), f"ET at load {load:.4g}")


def match_load(run_at: Callable[[float], T], load_of: Callable[[T], float], load: float, initial: float, *,
               iterations: int = 4, exponent: float = 1.0, rtol: float = LOAD_MATCH_RTOL, atol: float | None = None
               ) -> tuple[T, float, bool]:
    """Run ``run_at(parameter)`` until its achieved load is within ``rtol`` (relative) of ``load``, or within
    ``atol`` (absolute) where that is given.

    The one load matcher of the package: the references' tuning, the search's calibration of a rule
    (:func:`training.search.calibrate_rule`), SB3's decision offset (:func:`training.sb3_run.calibrate_decision`)
    and the topology study's ET Δ all call it; :func:`et_log_delta_step` is its one-step form inside a run.

    The load is taken as ∝ parameter^exponent near the answer (a secant in log–log once two runs exist, keeping
    the known sign of the dependence). A parameter that ``run_at`` refuses (``ValueError``) ends the search with
    the runs so far.

    :param run_at: one run at a parameter
    :param load_of: the achieved load of a run
    :param load: the load to match (> 0)
    :param initial: the first parameter
    :param iterations: the most runs
    :param exponent: the first guess of d log load / d log parameter (its sign is kept)
    :param rtol: the relative distance to ``load`` that ends the search
    :param atol: the absolute distance to ``load`` that ends it instead (``None``: ``rtol`` does)
    :return: the run whose load came closest (the last one unless the noise of the load estimates made it worse),
        its parameter, and whether its load is within ``rtol`` (``atol``)
    :raises ValueError: the first parameter refused by ``run_at``
    """
    def within(achieved: float) -> bool:
        distance = abs(achieved - load) if atol is not None else abs(achieved / load - 1.0)
        return achieved > 0 and (distance <= atol if atol is not None else distance < rtol)

    parameter = initial
    history: list[tuple[float, float]] = []
    runs: list[tuple[T, float, float]] = []
    for _ in range(iterations):
        try:
            result = run_at(parameter)
        except ValueError:
            if not runs:
                raise
            break  # the load cannot be pushed further (e.g. ET-CS saturating): keep the runs so far
        achieved = load_of(result)
        history.append((parameter, achieved))
        runs.append((result, parameter, achieved))
        if achieved <= 0 or within(achieved):
            break
        if len(history) >= 2:
            (p0, l0), (p1, l1) = history[-2], history[-1]
            if p0 != p1 and l0 > 0 and l1 > 0 and l0 != l1:
                slope = math.log(l1 / l0) / math.log(p1 / p0)
                if slope * exponent > 0:  # keep the known direction of the dependence
                    exponent = slope
        parameter *= (load / achieved) ** (1.0 / exponent)
    result, parameter, achieved = min(runs, key=lambda run: abs(run[2] / load - 1.0))
    return result, parameter, within(achieved)


def et_log_delta_step(log_load_ratio: Any, target_load: float, limit: float) -> Any:
    """The Newton step on ET's log Δ that moves its load toward ``target_load``, clipped to ±``limit``: the in-run
    form of :func:`match_load` (one step a measurement, where the run cannot stop to re-evaluate), used by the
    search's calibration of its candidates in their warm-up (:func:`training.search.population_scores`) and by
    batched PPO's load budget.

    ET's load falls about as Δ^-2(1-L) near a load L (a first exit time grows as Δ², and the channel's losses
    flatten the dependence as the load rises), so d log load / d log Δ is taken as -2·max(1 - L, 0.2).

    :param log_load_ratio: log(load / target) of the measured load (a number or an array)
    :param target_load: the load to reach
    :param limit: the largest step (> 0), against a noisy measurement
    :return: the step to add to log Δ (the type of ``log_load_ratio``)
    """
    return np.clip(log_load_ratio / (2.0 * max(1.0 - target_load, 0.2)), -limit, limit)


def _matched(point_for: Callable[[float], Point], load: float, runner: EvalOptions, what: str, *, seed: Any = None,
             rel_stderr: float | None = None, iterations: int = 4, initial: float | None = None,
             exponent: float = 1.0) -> tuple[dict[str, Any], float]:
    """:func:`match_load` of ``runner.score(point_for(parameter))`` runs (each to the run settings' error target).

    :return: the record whose load came closest to ``load`` (with ``target_load`` and ``load_matched``) and its
        parameter
    """
    record, parameter, matched = match_load(
        lambda value: runner.score(point_for(value), what, seed=seed, rel_stderr=rel_stderr),
        lambda rec: float(rec["load"]), load, load if initial is None else initial, iterations=iterations,
        exponent=exponent)
    record["target_load"] = load
    record["load_matched"] = matched
    return record, parameter


def et_cs_at_load(config: ConsensusConfig, load: float, backoff: float | None = None, *, match_seed: Any = None,
                  match_rel_stderr: float | None = None, options: EvalOptions = EvalOptions()) -> dict[str, Any]:
    """ET with carrier sense whose achieved load matches ``load``: ``build_point("et_cs", …)`` at an adjusted ρ.

    Carrier sense defers and cancels triggers, so its achieved load is below the nominal ρ that sets its Δ; the
    nominal ρ is scaled by target/achieved (the load is about proportional to it) until they match.

    :param config: the learned system
    :param load: the load to match
    :param backoff: the backoff window (time, a whole number of steps; ``None``: τ)
    :param match_seed: the runs' seed (default: the run settings' ``seed``)
    :param match_rel_stderr: their target relative standard error (default: the run settings' ``rel_stderr``)
    :param options: how each run is scored (:class:`EvalOptions`)
    :return: the record of the last run, with ``target_load``
    """
    load = _check_load(config, load)
    label = f"ET-CS (window {config.tau if backoff is None else backoff:g}) at load {load:.4g}"
    record, _ = _matched(lambda rho: _et_cs_point(config, rho, backoff), load, options, label, seed=match_seed,
                         rel_stderr=match_rel_stderr)
    return record


def et_cs_tuned_at_load(config: ConsensusConfig, load: float, windows_tau: tuple[float, ...] = ET_CS_WINDOWS_TAU,
                        options: EvalOptions = EvalOptions()) -> dict[str, Any]:
    """ET with carrier sense at ``load`` with the backoff window that minimises its cost there.

    The selection has two rounds, so that the chosen window is not the noise of one run:

    1. each window of ``windows_tau`` (× τ, rounded to whole steps, duplicates dropped) is load-matched and
       scored on a selection seed at twice the target error;
    2. every window within :data:`SELECTION_MARGIN` combined standard errors of the cheapest is load-matched and
       scored again at the target error on a second, independent selection seed; the cheapest there wins.

    The winner is then load-matched and scored on the run settings' own seed, and that run is the record (no
    selection run enters it, so the reported cost carries no winner's-curse bias).

    :param config: the learned system
    :param load: the load to match
    :param windows_tau: the windows searched, in units of τ
    :param options: how each run is scored (:class:`EvalOptions`)
    :return: the record, with ``backoff`` (the chosen window), ``backoff_steps`` and ``window_search``
        (``[{"backoff", "load", "normalized_cost", "stderr", "round"}, ...]`` of the selection runs)
    """
    load = _check_load(config, load)
    steps = sorted({max(0, round(w * config.tau / config.dt)) for w in windows_tau})
    if not steps:
        raise ValueError("windows_tau must hold at least one window")

    def select(window: int, round_: int, rel_stderr: float) -> dict[str, Any]:
        # a fresh seed object per run (a SeedSequence that runs spawn from changes), one child of the seed per round
        seed = seed_sequence(options.seed).spawn(2)[round_ - 1]
        rec = et_cs_at_load(config, load, window * config.dt, match_seed=seed, match_rel_stderr=rel_stderr,
                            options=options)
        return {"backoff": window * config.dt, "backoff_steps": window, "load": rec["load"],
                "normalized_cost": rec["normalized_cost"], "stderr": rec["stderr"], "round": round_}

    search = [select(window, 1, 2 * options.rel_stderr) for window in steps]
    best = min(search, key=lambda row: row["normalized_cost"])
    close = [row for row in search
             if row["normalized_cost"] - best["normalized_cost"] <= SELECTION_MARGIN * math.hypot(row["stderr"],
                                                                                                   best["stderr"])]
    if len(close) > 1:
        finals = [select(row["backoff_steps"], 2, options.rel_stderr) for row in close]
        search += finals
        best = min(finals, key=lambda row: row["normalized_cost"])
    record = et_cs_at_load(config, load, best["backoff"], options=options)
    record.update(backoff_steps=best["backoff_steps"], window_search=search)
    return record


def centralized_point(config: ConsensusConfig, threshold: float, load: float) -> Point:
    """A :class:`~cnet_env.experiments.sweeps.Point` of :class:`~cnet_env.policies.CentralizedScheduler` on ``config``'s
    grid (for :func:`cnet_env.experiments.sweeps.run_point`). Its ``p_discrete`` is exact: one packet at a time never
    overlaps, so only the channel's independent losses remain (``bernoulli``'s; they set the warm-up,
    :func:`cnet_env.experiments.sweeps.schedule_hint`)."""
    p_discrete = config.channel.independent_loss(config.loss_prob)
    return make_point("centralized", config, lambda: CentralizedScheduler(threshold), load, {"threshold": threshold},
                      mean_interevent_design=config.tau / load, prediction=Prediction(p_discrete=p_discrete),
                      grid=True)


def centralized_at_load(config: ConsensusConfig, load: float, options: EvalOptions = EvalOptions()
                        ) -> dict[str, Any]:
    """:class:`~cnet_env.policies.CentralizedScheduler` with its threshold θ tuned until its load matches.

    The threshold starts at :func:`~cnet_env.policies.centralized_threshold_guess` and is moved as
    θ·(achieved/target)^(1/slope) (load falls as θ grows; the log–log slope is re-estimated from the runs).

    :param config: the learned system (complete graph; a channel that starts requests at once)
    :param load: the load to match, in (0, 1)
    :param options: how each run is scored (:class:`EvalOptions`)
    :return: the record, with ``threshold`` and ``target_load``
    """
    load = _check_load(config, load)
    system = dataclasses.replace(config, comm_cost=0.0)
    record, threshold = _matched(lambda theta: centralized_point(system, theta, load), load, options,
                                 f"centralised at load {load:.4g}", iterations=6,
                                 initial=centralized_threshold_guess(load, config.n_agents, config.tau),
                                 exponent=-1.0)
    record["threshold"] = record.get("threshold") or threshold
    return record


def references_at_load(config: ConsensusConfig, load: float, *,
                       paired_with: tuple[Contender, tuple[int, int]] | None = None,
                       options: EvalOptions = EvalOptions()) -> dict[str, dict[str, Any] | None]:
    """Every reference at ``load`` on the learned system: ``{"tt_tdma", "et_<mac>", "et_cs", "centralized"}``.

    ``tt_tdma`` is ``None`` above load 1 and ``centralized`` at load 1 or more (one packet at a time carries
    less), or off the complete graph / on a channel that does not start requests at once.

    :param config: the learned system
    :param load: the learned policy's achieved load
    :param paired_with: the learned policy and its own run's ``(warmup_steps, steps)`` on ``config``'s dt: then
        every reference is also compared with it on common random numbers (:func:`pair_with_references`)
    :param options: how each run is scored (:class:`EvalOptions`)
    :return: the records
    """
    out: dict[str, dict[str, Any] | None] = {"tt_tdma": tt_tdma_at_load(config, load, options=options)}
    out[f"et_{config.mac}"] = et_at_load(config, load, options=options)
    out["et_cs"] = et_cs_tuned_at_load(config, load, options=options)
    central_ok = load < 1.0 and config.topology.group_reset and config.channel.admits_immediately
    out["centralized"] = centralized_at_load(config, load, options=options) if central_ok else None
    if paired_with is not None:
        learned, (warmup_steps, steps) = paired_with
        pair_with_references(config, out, learned, (config.dt, warmup_steps, steps), options=options)
    return out


def reference_point(config: ConsensusConfig, name: str, record: dict[str, Any]) -> Point:
    """The :class:`~cnet_env.experiments.sweeps.Point` a reference's record of :func:`references_at_load` was scored
    at (the same policy and parameters, to score it again).

    :param config: the learned system
    :param name: ``tt_tdma``, ``et_<mac>``, ``et_cs`` or ``centralized``
    :param record: its record
    :return: the point
    :raises ValueError: an unknown reference name
    """
    if name == "tt_tdma":
        return _tt_tdma_point(config, record["rho"])
    if name == f"et_{config.mac}":
        return _et_point(config, record["rho"])
    if name == "et_cs":
        return _et_cs_point(config, record["rho"], record["backoff"])
    if name == "centralized":
        return centralized_point(dataclasses.replace(config, comm_cost=0.0), record["threshold"],
                                 record["target_load"])
    raise ValueError(f"name must be tt_tdma, et_{config.mac}, et_cs or centralized, got {name!r}")


def pair_with_references(config: ConsensusConfig, references: dict[str, dict[str, Any] | None], learned: Contender,
                         learned_run: tuple[float, int, int], options: EvalOptions = EvalOptions()
                         ) -> dict[str, Any]:
    """Score ``learned`` and every reference of ``references`` again on common random numbers, and add to each
    reference's record the paired difference reference − learned, at the learned policy's load.

    Every run has the run settings' seed and copies, and one window: the longest warm-up and the longest measured
    time of the runs being paired (the learned one's ``learned_run`` and each record's own,
    :func:`cnet_env.evaluation.paired.common_window`), so copy ``i`` of each sees the same noise over the same
    time. The references' selection (ET-CS's window, the load matching) is not redone: the chosen setting is
    scored. Its tuning matched its load to :data:`LOAD_MATCH_RTOL` only, on other noise, and a 1 % load difference
    is worth more J than the paired standard error; so two more paired runs at its parameter (Δ, or the
    centralised threshold) × (1 ± :data:`PAIRED_SLOPE_STEP`) give its slope s = dJ/d(load), and the difference is
    taken with the reference moved to the learned load copy by copy
    (:func:`~cnet_env.evaluation.paired.paired_difference` with ``load_slope``). TT on TDMA, whose slot fixes its
    load, is compared as it ran.

    :param config: the learned system
    :param references: records of :func:`references_at_load` (``None`` entries skipped); each gains
        ``paired_difference``, ``paired_stderr``, ``z_paired`` (positive: the learned policy is cheaper; at the
        learned load), ``paired_unmoved_difference`` (the same at the loads the two ran at),
        ``paired_correlation``, ``paired_cost``/``paired_cost_stderr``/``paired_load`` (the reference on the
        paired run), ``paired_load_slope`` (s; ``None`` for TT), ``paired_learned_cost``/
        ``paired_learned_stderr``/``paired_learned_load`` (the learned policy on its paired run) and
        ``paired_warmup_time``/``paired_measure_time`` (the window)
    :param learned: the learned policy
    :param learned_run: ``(dt, warmup_steps, steps)`` of its own evaluation
    :param options: its ``n_copies`` and ``seed`` (``rel_stderr``, ``max_steps``, ``progress`` and ``prog`` are
        not used: the window fixes each run's length)
    :return: ``{"seed", "n_copies", "warmup_time", "measure_time", "learned_cost", "learned_stderr",
        "learned_load"}``: the paired runs' settings and the learned policy's figures on them
    """
    chosen = {name: record for name, record in references.items() if record is not None}
    window = common_window([learned_run] + [(record["dt"], record["warmup_steps"], record["steps"])
                                            for record in chosen.values()])

    def paired_run(name: str, point: Point) -> EvaluationResult:
        contender = Contender(name, point.make_policy, point.config, schedule_hint(point))
        return evaluate_paired([contender], n_copies=options.n_copies, seed=options.seed,
                               window=window)[0][name]

    results, _ = evaluate_paired([learned], n_copies=options.n_copies, seed=options.seed, window=window)
    base = results[learned.name]
    for name, record in chosen.items():
        result = paired_run(name, reference_point(config, name, record))
        slope = _load_slope(config, name, record, functools.partial(paired_run, name))
        paired = paired_difference(base, result, slope)
        record.update(paired_difference=paired.difference, paired_stderr=paired.stderr, z_paired=paired.z,
                      paired_unmoved_difference=paired_difference(base, result).difference,
                      paired_correlation=paired.correlation, paired_cost=result.normalized_cost,
                      paired_cost_stderr=result.stderr, paired_load=result.load, paired_load_slope=slope,
                      paired_learned_cost=base.normalized_cost, paired_learned_stderr=base.stderr,
                      paired_learned_load=base.load, paired_warmup_time=window[0], paired_measure_time=window[1])
    return {"seed": options.seed if isinstance(options.seed, int) else None, "n_copies": options.n_copies,
            "warmup_time": window[0], "measure_time": window[1], "learned_cost": base.normalized_cost,
            "learned_stderr": base.stderr, "learned_load": base.load}


def _load_slope(config: ConsensusConfig, name: str, record: dict[str, Any],
                run: Callable[[Point], EvaluationResult]) -> float | None:
    """dJ/d(load) of a reference's family at its parameter, from ``run`` at parameter × (1 ± PAIRED_SLOPE_STEP)
    (``None`` for TT on TDMA: its load is its slot's). Its sign is the family's: negative below a contention
    channel's best load, positive above it (ET on ALOHA at N = 2 and load 0.65: +6.5). Two runs at one load (a
    saturated channel) give no slope: ``None`` too, with a warning naming both runs (the difference is then the one
    at the loads the two ran at)."""
    parameter = {f"et_{config.mac}": "rho", "et_cs": "rho", "centralized": "threshold"}.get(name)
    if parameter is None:
        return None

    def point_at(factor: float) -> Point:
        return reference_point(config, name, {**record, parameter: record[parameter] * factor})

    low, high = run(point_at(1.0 - PAIRED_SLOPE_STEP)), run(point_at(1.0 + PAIRED_SLOPE_STEP))
    slope = (high.normalized_cost - low.normalized_cost) / (high.load - low.load) if high.load != low.load else math.nan
    if not math.isfinite(slope):
        warnings.warn(f"{name}: no cost-load slope from its parameter x (1 -/+ {PAIRED_SLOPE_STEP:g}) (loads "
                      f"{low.load:.5g}, {high.load:.5g}, costs {low.normalized_cost:.5g}, "
                      f"{high.normalized_cost:.5g}): its paired difference is at the loads the two ran at",
                      RuntimeWarning, stacklevel=3)
        return None
    return float(slope)
