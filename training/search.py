"""Search on the deployed trigger (``training.train --algo search``): CMA-ES over a structured rule, scored on
the objective it is judged by.

The rule is :class:`cnet_env.policies.shaped.ShapedThreshold`, started at tuned ET-CS; each generation scores its
population on one core, every candidate calibrated to the load budget in its warm-up (:func:`population_scores`);
a paired final check keeps the mean only where it beats the start by :data:`FINAL_CHECK_Z` standard errors, and
:func:`calibrate_rule` brings the kept rule to the budget. It reads top to bottom (:func:`train_search`); the
method, the checkpoint (:mod:`training.search_state`), ``--resume`` and the signals are described in
docs/learned-triggers.md ("The search on the deployed trigger").
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import numpy as np

from cnet_env.evaluation import cost_normalization, evaluate
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.experiments.references import (
    ET_CS_WINDOWS_TAU,
    EvalOptions,
    et_cs_tuned_at_load,
    et_log_delta_step,
    match_load,
)
from cnet_env.policies.shaped import DEFAULT_KNOTS_TAU, ShapedThreshold, knots_for_budget
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore
from cnet_env.sim.streams import SeedLike, seed_sequence
from training import manifest, search_state
from training.checkpoints import remove_run, replaced_folder, run_artefacts
from training.hyperparameters import CALIBRATION_ROUNDS
from training.train_config import TrainConfig, read_run_config
from training.trained_run import TrainedRun

__all__ = ["RULE_FILE", "FINAL_CHECK_Z", "Scores", "ShardTask", "population_scores", "score_shard", "sharded_scores",
           "keep_search_mean", "choose_finalist", "window_check", "calibrate_rule", "train_search",
           "SearchedRuleProgress", "LoadedSearchRun", "load_search_run"]

#: The calibrated rule of a finished search, under ``final/``.
RULE_FILE = "trigger.json"
#: The search's mean replaces its start (tuned ET-CS) only where it scores lower by this many standard errors of
#: the paired (common random numbers) difference.
FINAL_CHECK_Z = 2.0


def _seed(*parts: int) -> np.random.SeedSequence:
    """The seed of one stage of the search: (run seed, stage, index)."""
    return np.random.SeedSequence([int(p) for p in parts])


class Scores(NamedTuple):
    """One generation's scores, per candidate (each ``(P,)``)."""

    cost: np.ndarray
    """Mean normalised cost J over the candidate's copies."""
    load: np.ndarray
    """Mean load over its copies."""
    stderr: np.ndarray
    """Standard error of J between its copies."""
    log_delta: np.ndarray
    """The log Δ it was measured at: its own, or the one the warm-up calibrated it to (``target_load``)."""
    copy_cost: np.ndarray
    """``(P, C)``: J of each copy (copy ``c`` of every candidate saw the same random streams)."""
    copy_load: np.ndarray
    """``(P, C)``: the load of each copy."""


def population_scores(config: ConsensusConfig, params: np.ndarray, backoff: float | None, *, copies: int,
                      warmup_steps: int, measure_steps: int, seed: SeedLike,
                      knots_tau: Sequence[float] = DEFAULT_KNOTS_TAU, target_load: float | None = None,
                      calibration_rounds: int = CALIBRATION_ROUNDS) -> Scores:
    """Score every candidate of ``params`` on one core: per-candidate mean J, load and J's standard error.

    Common random numbers: copy ``c`` of every candidate sees the same noise and channel streams (those of copy
    ``c`` of ``seed``), so differences between candidates are measured with less noise than their values (a
    third of the variance in a pilot at N = 2).

    With ``target_load``, each candidate is calibrated to that load inside its own warm-up: the warm-up is cut into
    ``calibration_rounds + 2`` equal parts; after the first (the start from x = 0) each of the next
    ``calibration_rounds`` ends with a Newton step on the candidate's log Δ from the load its copies had in that part
    (``d log load / d log Δ ≈ −2·(1 − L)``: the load is τ over the mean gap, τ plus a first exit time ∝ Δ²), with
    decreasing gains (1, 1, 2/3, 1/2, …) so that the noise of one part averages out; the last part lets the system
    settle at the calibrated thresholds before J and the load are measured with them fixed. Candidates are then
    compared at (nearly) the same load, which is what the budget asks, instead of along a linear price of load.

    :param config: the system
    :param params: ``(P, n_params)`` candidate rules (:class:`~cnet_env.policies.shaped.ShapedThreshold`); with
        ``target_load`` column 0 is only the calibration's first guess
    :param backoff: their shared backoff window
    :param copies: copies per candidate C
    :param warmup_steps: steps before the measurement
    :param measure_steps: measured steps
    :param seed: seed of the core (and, spawned from it, of the policy)
    :param knots_tau: the rules' knots
    :param target_load: calibrate every candidate to this load in the warm-up (None: no calibration)
    :param calibration_rounds: Newton steps of that calibration
    :return: the :class:`Scores`
    :raises ValueError: a ``target_load`` with fewer than ``calibration_rounds + 2`` warm-up steps (no room to
        calibrate)
    """
    if target_load is not None and warmup_steps < calibration_rounds + 2:
        raise ValueError(f"warmup_steps must be >= calibration_rounds + 2 = {calibration_rounds + 2} to calibrate to "
                         f"target_load, got {warmup_steps}")
    n_candidates = params.shape[0]
    policy = ShapedThreshold.population(params, copies, backoff, knots_tau)
    core = ConsensusCore(config, n_candidates * copies)
    # the children spawn() would give first, without advancing the caller's seed: every slice of a population
    # (sharded_scores) given the same SeedSequence object then sees the same streams, inline as in a worker
    root = seed_sequence(seed)
    core_seed, policy_seed = (np.random.SeedSequence(root.entropy, spawn_key=(*root.spawn_key, i),
                                                     pool_size=root.pool_size) for i in range(2))
    shared = core_seed.spawn(copies)
    obs = core.reset(seed=[shared[c] for _ in range(n_candidates) for c in range(copies)])
    policy.reset(config, n_candidates * copies, policy_seed)
    log_delta = np.array(params[:, 0], dtype=np.float64)
    part = warmup_steps // (calibration_rounds + 2) if target_load is not None else 0
    # the steps after which a calibration round ends: round k covers parts k + 1 (part 0 is the start from x = 0)
    round_ends = {part * (k + 2): k for k in range(calibration_rounds)} if part > 0 else {}
    cost = np.zeros(core.n_copies)
    starts = np.zeros(core.n_copies)
    for step in range(warmup_steps + measure_steps):
        result = core.step(policy.act(obs))
        obs = core.observe()
        if step >= warmup_steps:
            if step == warmup_steps:
                starts[:] = 0.0  # the calibration's count of the settling part
            cost += result.cost
            starts += result.starts
        elif round_ends:
            starts += result.starts
            if step + 1 == part:
                starts[:] = 0.0
            elif step + 1 in round_ends:
                assert target_load is not None
                k = round_ends[step + 1]
                part_load = starts.reshape(n_candidates, copies).mean(axis=1) * config.tau / (part * config.dt)
                # half a start's worth keeps a silent part finite: its step is then bounded, not infinite
                ratio = np.maximum(part_load, 0.5 * config.tau / (part * config.dt * copies)) / target_load
                gain = 1.0 if k < 2 else 2.0 / (k + 1)
                log_delta += gain * et_log_delta_step(np.log(ratio), target_load, 1.0)
                policy.set_log_delta(log_delta)
                starts[:] = 0.0
    duration = measure_steps * config.dt
    j = (cost / (duration * cost_normalization(config))).reshape(n_candidates, copies)
    load = (starts * config.tau / duration).reshape(n_candidates, copies)
    return Scores(j.mean(axis=1), load.mean(axis=1), j.std(axis=1, ddof=1) / math.sqrt(copies), log_delta, j, load)


@dataclass(frozen=True)
class ShardTask:
    """One slice of a population to score (:func:`population_scores`'s arguments): a task for
    :func:`cnet_env.experiments.backends.run_tasks`."""

    index: int
    """The slice's position in the population."""
    config: ConsensusConfig
    """The system."""
    params: np.ndarray
    """The slice's candidate rules."""
    backoff: float | None
    """Their shared backoff window."""
    copies: int
    """Copies per candidate."""
    warmup_steps: int
    """Steps before the measurement."""
    measure_steps: int
    """Measured steps."""
    seed: Any
    """The generation's seed, the same for every slice: copy ``c`` of every candidate sees the same streams."""
    knots_tau: tuple[float, ...]
    """The rules' knots."""
    target_load: float | None
    """The calibration's target (None: none)."""


def score_shard(task: ShardTask) -> Scores:
    """Score one slice (module level, so a worker process or a Ray task imports it by name)."""
    return population_scores(task.config, task.params, task.backoff, copies=task.copies,
                             warmup_steps=task.warmup_steps, measure_steps=task.measure_steps, seed=task.seed,
                             knots_tau=task.knots_tau, target_load=task.target_load)


def sharded_scores(config: ConsensusConfig, params: np.ndarray, backoff: float | None, *, shards: int = 1,
                   backend: str = "local", workers: int = 1, ray_address: str | None = None,
                   **score: Any) -> Scores:
    """:func:`population_scores` of ``params`` cut into ``shards`` contiguous slices, each one core run on its own
    worker (:func:`cnet_env.experiments.backends.run_tasks`), every slice with the same seed: the answer depends on
    ``shards`` only, not on the backend or the workers.

    :param config: the system
    :param params: ``(P, n_params)`` candidate rules
    :param backoff: their shared backoff window
    :param shards: slices (at most P)
    :param backend: ``local`` or ``ray``
    :param workers: slices scored at once
    :param ray_address: the Ray cluster (``backend="ray"``)
    :param score: the other keywords of :func:`population_scores` (``copies``, ``warmup_steps``,
        ``measure_steps``, ``seed``, ``knots_tau``, ``target_load``)
    :return: the :class:`Scores` of all candidates, in their order
    """
    shards = min(shards, params.shape[0])
    if shards == 1 and backend == "local":
        return population_scores(config, params, backoff, **score)
    knots = tuple(score.pop("knots_tau", DEFAULT_KNOTS_TAU))
    target = score.pop("target_load", None)
    tasks = [ShardTask(k, config, part, backoff, knots_tau=knots, target_load=target, **score)
             for k, part in enumerate(np.array_split(params, shards))]
    parts = backends.run_tasks(score_shard, tasks, backend=backend, ray_address=ray_address, workers=workers,
                      progress=False, description="search slices")
    return Scores(*(np.concatenate([getattr(part, field) for part in parts]) for field in Scores._fields))


def calibrate_rule(config: ConsensusConfig, vector: np.ndarray, backoff: float | None, target_load: float, *,
                   seed: int, tolerance: float = 0.005, n_copies: int = 64, max_steps: int = 20_000,
                   knots_tau: Sequence[float] = DEFAULT_KNOTS_TAU, rel_stderr: float = 0.01
                   ) -> tuple[np.ndarray, dict[str, Any]]:
    """Move the rule's log Δ by secant steps on its evaluated load until it is within ``tolerance`` of the target
    (:func:`cnet_env.experiments.references.match_load`, at most 8 evaluations).

    :param config: the system
    :param vector: the rule's parameters
    :param backoff: its backoff window
    :param target_load: the load to reach
    :param seed: seed of the evaluations (each its own, derived from this)
    :param tolerance: the accepted distance to the target
    :param n_copies: copies per evaluation
    :param max_steps: cap per evaluation (the load is what is needed, not the cost)
    :param knots_tau: the rule's knots
    :param rel_stderr: each evaluation stops at this relative error of its cost (its load's), or at ``max_steps``
    :return: ``(calibrated vector, record)``: the evaluations tried, the load reached and ``calibrated``, whether
        it lies within ``tolerance`` of the target (False: the steps stopped short, on a plateau of the load or
        after the last one; the rule is the one nearest the target)
    """
    history: list[dict[str, float]] = []

    def load_at(factor: float) -> float:  # the rule with its Δ times factor
        candidate = np.array(vector, dtype=np.float64)
        candidate[0] += math.log(factor)
        rule = ShapedThreshold.from_vector(candidate, backoff, knots_tau)
        with warnings.catch_warnings():  # the load is what is needed: a cost short of its error target is fine
            warnings.filterwarnings("ignore", message="evaluate: the target relative standard error")
            result = evaluate(rule, config, grid=True, n_copies=n_copies, seed=_seed(seed, 2, len(history)),
                              target_rel_stderr=rel_stderr, max_steps=max_steps)
        history.append({"log_delta_shift": math.log(factor), "load": result.load})
        return result.load

    # the load scales about as Δ^-2 (a first exit time ∝ Δ²); a silent evaluation counts as a tiny load (a big step)
    load, factor, calibrated = match_load(load_at, lambda load: max(load, 1e-6), target_load, 1.0, iterations=8,
                                          exponent=-2.0, atol=tolerance)
    out = np.array(vector, dtype=np.float64)
    out[0] += math.log(factor)
    return out, {"target_load": target_load, "load": load, "tolerance": tolerance, "calibrated": calibrated,
                 "evaluations": history}


@contextlib.contextmanager
def _injection_expected() -> Iterator[None]:
    """Silence cma's "orphanated injected solution" InjectionWarning, for the body only: :meth:`_Strategy.ask`
    replaces row 0, where cma injects a selective mirror at small populations, by the mean (always scored), so cma
    misses the mirror every generation. Harmless: one mirrored sample fewer (and changing it would change every
    recorded search's replay)."""
    import cma

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="orphanated injected solution",
                                category=cma.evolution_strategy.InjectionWarning)
        yield


class _Strategy:
    """CMA-ES with its normal draws from a seeded generator, so that ask/tell replay exactly."""

    def __init__(self, start: np.ndarray, sigma: float, population: int, seed: int) -> None:
        import cma  # a dependency of the [train] extra, imported where it is used

        rng = np.random.default_rng(_seed(seed, 3))
        self.es = cma.CMAEvolutionStrategy(start, sigma, {
            "popsize": population, "seed": seed + 1, "verbose": -9,
            "randn": lambda *shape: rng.standard_normal(shape)})
        self.start = start

    def ask(self, generation: int) -> np.ndarray:
        with _injection_expected():
            candidates = np.array(self.es.ask(), dtype=np.float64)
        candidates[0] = self.es.mean  # the distribution's mean is always scored
        if generation == 0:
            candidates[1] = self.start  # tuned ET-CS itself
        return candidates

    def tell(self, candidates: np.ndarray, fitness: np.ndarray) -> None:
        with _injection_expected():
            self.es.tell(list(candidates), [float(f) for f in fitness])

    def replay(self, generations: list[dict[str, Any]], path: Path, cma_version: str | None = None) -> None:
        """Ask and tell the recorded generations again (no simulation), checking the candidates against the record
        (of a checkpoint whose inputs and digest are checked: a difference is then cma's ``cma_version`` or this
        trainer's).

        :raises DamagedFileError: naming ``path``, where a replayed generation's candidates differ from its record
        """
        for generation, record in enumerate(generations):
            candidates = self.ask(generation)
            if not np.allclose(candidates, np.asarray(record["candidates"]), rtol=0, atol=1e-12):
                raise DamagedFileError(path, f"generation {generation}'s candidates differ from the replayed "
                                       f"search with the same settings: {search_state.replay_culprit(cma_version)}; "
                                       "start a new run")
            self.tell(candidates, np.asarray(record["fitness"]))


def _fitness(cost: np.ndarray, load: np.ndarray, budget: float, slope: float, penalty: float) -> np.ndarray:
    """A candidate's score: its cost moved to the budget along the slope, plus the pull towards the budget."""
    return cost + slope * (budget - load) + penalty * (load - budget) ** 2 / budget


def keep_search_mean(scores: Scores, fitness: np.ndarray, slope: float, budget: float) -> tuple[int, float]:
    """The final check's verdict on the finalists ``[search mean, start]``: 0 (keep the mean) where its fitness is
    lower than the start's by more than :data:`FINAL_CHECK_Z` standard errors of the paired difference (per copy,
    J moved to the budget along ``slope``; copy c of both saw the same streams), else 1 (keep the start).

    :return: ``(the finalist kept, the standard error of the difference)``
    """
    per_copy = scores.copy_cost + slope * (budget - scores.copy_load)
    difference = per_copy[0] - per_copy[1]
    stderr = float(difference.std(ddof=1) / math.sqrt(difference.size))
    return (0 if fitness[0] - fitness[1] < -FINAL_CHECK_Z * stderr else 1), stderr


def choose_finalist(checks: list[tuple[float, Scores, np.ndarray]], slope: float, budget: float
                    ) -> tuple[int, list[int], Scores, np.ndarray, float]:
    """The final check's choice between the finalists ``[trained, start]`` scored by :func:`window_check`: each at
    its window of least fitness, then :func:`keep_search_mean` on that pair (the start is kept unless the trained
    rule is lower by :data:`FINAL_CHECK_Z` paired standard errors).

    :return: ``(the finalist kept, each finalist's index into checks, the pair's scores, their fitness, the standard
        error of their difference)``
    """
    best = [min(range(len(checks)), key=lambda i: checks[i][2][row]) for row in (0, 1)]
    paired = Scores(*(np.stack([getattr(checks[best[row]][1], field)[row] for row in (0, 1)])
                      for field in Scores._fields))
    paired_fitness = np.array([checks[best[row]][2][row] for row in (0, 1)])
    chosen, stderr = keep_search_mean(paired, paired_fitness, slope, budget)
    return chosen, best, paired, paired_fitness, stderr


def window_check(config: ConsensusConfig, rules: np.ndarray, extra_window: float, *, budget: float, slope: float,
                 penalty: float, distribution: dict[str, Any], **score: Any) -> list[tuple[float, Scores, np.ndarray]]:
    """The final check: ``rules`` (column 0: log Δ's first guess) at every backoff window of the references
    (:data:`ET_CS_WINDOWS_TAU`, in whole steps) and ``extra_window``, calibrated to ``budget``, one seed for all
    (common random numbers), by :func:`sharded_scores` (``distribution``: its ``shards``, ``backend``, ...;
    ``score``: :func:`population_scores`'s ``copies``, ``seed``, ...); each with its fitness (J moved to the budget
    along ``slope``, plus ``penalty``'s pull). :return: ``(window, scores, fitness)`` per window, sorted"""
    windows = sorted({max(0, round(w * config.tau / config.dt)) * config.dt for w in ET_CS_WINDOWS_TAU}
                     | {extra_window})
    return [(window, result, _fitness(result.cost, result.load, budget, slope, penalty))
            for window in windows
            for result in (sharded_scores(config, rules, window, **distribution, **score, target_load=budget),)]


def _reference(cfg: TrainConfig, system: ConsensusConfig) -> dict[str, Any]:
    """Tuned ET-CS at the budget: its window, Δ, cost and load (the warm start)."""
    assert cfg.target_load is not None
    record = et_cs_tuned_at_load(system, cfg.target_load, options=EvalOptions(
        n_copies=cfg.eval_copies, rel_stderr=cfg.eval_rel_stderr, seed=cfg.seed + 3, progress=cfg.progress_bar))
    return {key: record[key] for key in ("backoff", "delta", "normalized_cost", "stderr", "load")}


def train_search(cfg: TrainConfig, run_dir: Path, write_config: Any) -> dict[str, Any]:
    """Run (or resume) the search of the module docstring in ``run_dir``; return its summary. SIGINT/SIGTERM: a
    generation in progress is finished and saved, any other phase redone on ``--resume`` (docs/learned-triggers.md).

    :param cfg: the run's config (``algo == "search"``, a ``target_load``)
    :param run_dir: the prepared run folder
    :param write_config: called once the search has started (writes ``config.json``)
    :return: the summary (also ``summary.json``), with ``exit_status`` where interrupted
    :raises DamagedFileError: a damaged checkpoint, or one made with other settings (named)
    :raises FloatingPointError: a candidate's fitness is not finite (nothing of its generation is saved)
    """
    state_path = run_dir / "checkpoints" / search_state.STATE_FILE
    with search_state.deferred_stop(immediate=True) as stop:
        try:
            return _search(cfg, run_dir, write_config, stop)
        except KeyboardInterrupt as exc:
            saved = (f"the generations saved in {state_path} are kept; rerun with --resume to continue (what came "
                     "after them is redone)" if state_path.is_file() else
                     "nothing was saved; rerun the same command to start again")
            return {**search_state.interrupted_summary(exc, stop, saved), "generations": stop.saved,
                    "checkpoint": str(state_path)}


def measure_steps(cfg: TrainConfig) -> int:
    """The steps over which a generation measures each candidate (``--search-measure-steps``, or its default)."""
    assert cfg.target_load is not None
    return (cfg.search_measure_steps if cfg.search_measure_steps is not None
            else round(3000 * max(1.0, 0.5 / cfg.target_load)))


def search_settings(cfg: TrainConfig) -> dict[str, Any]:
    """What a search's recorded generations depend on (kept in its checkpoint, compared on resume), as JSON."""
    return files.jsonable({"seed": cfg.seed, "target_load": cfg.target_load, "population": cfg.population,
                         "copies_per_candidate": cfg.copies_per_candidate,
                         "search_warmup_steps": cfg.search_warmup_steps, "search_measure_steps": measure_steps(cfg),
                         "search_sigma": cfg.search_sigma, "search_penalty": cfg.search_penalty, "shards": cfg.shards,
                         "env": cli.config_kwargs(cfg.env)})


def _final_generations(final: Path) -> int | None:
    """The generations a complete ``final/`` was made from (its ``progress.json``); None if it is missing or
    incomplete (an earlier version wrote its files one by one)."""
    if not all((final / name).is_file() for name in (RULE_FILE, "progress.json", "decision.json")):
        return None
    try:
        generations = files.read_json(final / "progress.json", keys=("generations",))["generations"]
    except (OSError, DamagedFileError):
        return None
    return generations if isinstance(generations, int) and not isinstance(generations, bool) else None


def _search(cfg: TrainConfig, run_dir: Path, write_config: Any, stop: search_state.StopRequests) -> dict[str, Any]:
    """:func:`train_search`'s phases, with ``stop`` telling how a signal is met in each."""
    assert cfg.target_load is not None
    started = time.perf_counter()
    system = cfg.env
    budget = cfg.target_load
    measure = measure_steps(cfg)
    # where the population's slices are scored; the answer depends on the slices only (sharded_scores)
    distribution: dict[str, Any] = {"shards": cfg.shards, "backend": cfg.search_backend,
                                    "workers": cfg.search_workers, "ray_address": cfg.search_ray_address}
    settings = search_settings(cfg)  # a checkpoint made with other values is refused by name
    state_path = run_dir / "checkpoints" / search_state.STATE_FILE
    stop.phase = "the check of the checkpoint"
    state = (search_state.read_state(state_path, settings, run_dir / "config.json")
             if cfg.resume and state_path.exists() else None)

    # ---- 1.-2. reference, warm start and the price of load (kept in the checkpoint)
    if state is None:
        stop.phase = "the reference (tuned ET-CS) and the price of load"
        reference = _reference(cfg, system)
        knots = knots_for_budget(budget)
        start_log_delta = math.log(float(reference["delta"]))
        pair = np.zeros((2, ShapedThreshold(0.0, knots_tau=knots).n_params))
        pair[:, 0] = start_log_delta, start_log_delta + 0.1
        scores = sharded_scores(system, pair, reference["backoff"], **distribution,
                                copies=8 * cfg.copies_per_candidate, warmup_steps=cfg.search_warmup_steps,
                                measure_steps=measure, seed=_seed(cfg.seed, 0), knots_tau=knots)
        with np.errstate(divide="ignore", invalid="ignore"):  # equal loads: a non-finite slope, replaced below
            slope = float((scores.cost[1] - scores.cost[0]) / (scores.load[1] - scores.load[0]))
        if not math.isfinite(slope) or slope >= 0:
            # noise (tiny budgets) or a load beyond the cost's minimum: price the load by J ∝ 1/load instead
            fallback = -float(scores.cost.mean() / scores.load.mean())
            print(f"the measured slope dJ/dload {slope:.3g} near load {budget:g} is not negative; the price of load "
                  f"is taken from J ∝ 1/load instead ({-fallback:.3g})", file=sys.stderr)
            slope = fallback
        if not (math.isfinite(slope) and slope < 0):
            raise FloatingPointError(f"the price of load at {budget:g} is {-slope:g} (cost {scores.cost.tolist()} at "
                                     f"loads {scores.load.tolist()}): the start never sends at this budget? Try "
                                     "more --search-measure-steps")
        state = {"format": search_state.STATE_FORMAT, "settings": settings, "reference": reference,
                 "knots_tau": list(knots), "start_log_delta": start_log_delta, "slope": slope, "generations": [],
                 "wall_s": 0.0, "num_timesteps": 0}
        (run_dir / "checkpoints").mkdir(exist_ok=True)
        search_state.write_state(state_path, state)
    state["settings"] = settings  # a checkpoint of an earlier version records them from now on (they were checked)
    write_config()
    print(f"tuned ET-CS at load {budget:g}: window {state['reference']['backoff']:g}, Δ "
          f"{state['reference']['delta']:.4g}, J {state['reference']['normalized_cost']:.4f} ± "
          f"{state['reference']['stderr']:.4f}; price of load {-state['slope']:.3g}", file=sys.stderr)

    # ---- 3. CMA-ES on the shape (g at the knots, lost factor, carry): log Δ is calibrated to the budget inside
    # every candidate's own warm-up, so the search compares shapes at the budget's load. Replay the recorded
    # generations, then go on
    stop.phase = "the replay of the checkpoint"
    backoff = state["reference"]["backoff"]
    knots = tuple(state["knots_tau"])
    shape_start = np.zeros(ShapedThreshold(0.0, knots_tau=knots).n_params - 1)  # flat: tuned ET-CS itself
    strategy = _Strategy(shape_start, cfg.search_sigma, cfg.population, cfg.seed)
    strategy.replay(state["generations"], state_path, state.get("cma_version"))
    done = stop.saved = len(state["generations"])
    final = run_dir / "final"
    made_from = _final_generations(final)
    if done >= cfg.generations and made_from == done:
        print(f"nothing to train: {run_dir} has searched {done} generations, --generations is {cfg.generations}; pass "
              "a larger --generations to search on", file=sys.stderr)
        return {"algo": "search", "generations": done, "num_timesteps": state["num_timesteps"],
                "nothing_to_train": True, "interrupted": False}
    stale = run_artefacts(run_dir, ("final", "summary.json"))
    if stale:
        # made from fewer generations than the checkpoint holds (a resume interrupted after its generations), or
        # incomplete: redone below, and not left behind meanwhile as if it were this search's result
        print(f"removing {', '.join(str(run_dir / name) for name in stale)}: made from "
              + (f"{made_from} generations" if made_from is not None else "an unfinished final step")
              + f", the search has {done} and goes on to {max(done, cfg.generations)}", file=sys.stderr)
        remove_run(run_dir, stale)
    agent_steps = cfg.population * cfg.copies_per_candidate * system.n_agents * (cfg.search_warmup_steps + measure)

    def full_rules(shapes: np.ndarray, anchor: tuple[float, np.ndarray]) -> np.ndarray:
        """The shapes with the calibration's first guess of log Δ: the anchor's calibrated log Δ, moved by the
        mean change of the knots' log-factors from the anchor's (which shifts the threshold alike)."""
        anchor_log_delta, anchor_shape = anchor
        n_knots = len(knots)
        guess = anchor_log_delta - (shapes[:, :n_knots] - anchor_shape[:n_knots]).mean(axis=1)
        return np.column_stack([guess, shapes])

    def scored(shapes: np.ndarray, anchor: tuple[float, np.ndarray], copies: int, seed: np.random.SeedSequence,
               window: float | None = None) -> tuple[Scores, np.ndarray]:
        result = sharded_scores(system, full_rules(shapes, anchor), backoff if window is None else window,
                                **distribution, copies=copies, warmup_steps=cfg.search_warmup_steps,
                                measure_steps=measure, seed=seed, knots_tau=knots, target_load=budget)
        return result, _fitness(result.cost, result.load, budget, state["slope"], cfg.search_penalty)

    anchor = (float(state["start_log_delta"]), shape_start)
    if state["generations"]:
        last = state["generations"][-1]
        anchor = (float(last["log_delta"][0]), np.asarray(last["candidates"][0]))

    bar = ProgressBar(cfg.generations, "search", unit="gen", initial=min(done, cfg.generations),
                          disable=not cfg.progress_bar)
    session_start = time.perf_counter()
    stop.phase, stop.immediate = "the generations", False  # a signal lets the generation in progress finish
    try:
        for generation in range(done, cfg.generations):
            if stop:
                break
            stop.phase = f"generation {generation} (a second signal)"
            tick = time.perf_counter()
            candidates = strategy.ask(generation)
            result, fitness = scored(candidates, anchor, cfg.copies_per_candidate, _seed(cfg.seed, 1, generation))
            search_state.check_fitness(fitness, generation, result.cost, result.load)
            strategy.tell(candidates, fitness)
            anchor = (float(result.log_delta[0]), candidates[0])  # row 0 is the distribution's mean
            state["generations"].append({
                "candidates": candidates.tolist(), "fitness": fitness.tolist(),
                "log_delta": result.log_delta.tolist(),
                "mean_cost": float(result.cost[0]), "mean_cost_stderr": float(result.stderr[0]),
                "mean_load": float(result.load[0]), "sigma": float(strategy.es.sigma),
                "wall_s": time.perf_counter() - tick})
            state["num_timesteps"] += agent_steps
            state["wall_s"] += time.perf_counter() - tick
            search_state.write_state(state_path, state)
            stop.saved = len(state["generations"])
            bar.update(1, f"mean J {result.cost[0]:.4f} at load {result.load[0]:.3f}")
    finally:
        bar.close()
    if stop:
        return search_state.stopped_by_signal(
            stop[0], f"{len(state['generations'])} generations saved in {state_path}; rerun with --resume to continue",
            generations=len(state["generations"]), checkpoint=str(state_path))
    stop.immediate = True  # from here on, a signal stops at once: all that follows is redone on resume

    # ---- 4. the final check: the search's mean and its start (flat: ET-CS), both calibrated, at every backoff
    # window of the references (ET_CS_WINDOWS_TAU; the start's window was picked by a noisier selection), on 8× the
    # copies with the same seed, so every number is paired with every other copy by copy. The best flat rule is
    # tuned ET-CS; the best mean replaces it only where lower by FINAL_CHECK_Z standard errors of the paired
    # difference, so a search that noise led astray ends at tuned ET-CS, not above it
    stop.phase = "the final check"
    finalists = np.stack([np.asarray(strategy.es.mean, dtype=np.float64), shape_start])
    checks = window_check(system, full_rules(finalists, anchor), backoff, budget=budget, slope=state["slope"],
                          penalty=cfg.search_penalty, distribution=distribution, copies=8 * cfg.copies_per_candidate,
                          warmup_steps=cfg.search_warmup_steps, measure_steps=measure, seed=_seed(cfg.seed, 4),
                          knots_tau=knots)
    chosen, best, paired, paired_fitness, difference_stderr = choose_finalist(checks, state["slope"], budget)
    chosen_backoff = checks[best[chosen]][0]
    finals = [{"which": which, "backoff": window, "cost": float(result.cost[k]), "stderr": float(result.stderr[k]),
               "load": float(result.load[k]), "log_delta": float(result.log_delta[k]), "fitness": float(fitness[k])}
              for window, result, fitness in checks for k, which in enumerate(("search mean", "flat (ET-CS)"))]
    print(f"final check: search mean {paired_fitness[0]:.4f} (window {checks[best[0]][0]:g}), tuned ET-CS "
          f"{paired_fitness[1]:.4f} (window {checks[best[1]][0]:g}) (J moved to the budget; paired difference "
          f"{paired_fitness[0] - paired_fitness[1]:+.4f} ± {difference_stderr:.4f}): keeping "
          f"{('search mean', 'tuned ET-CS')[chosen]}", file=sys.stderr)
    chosen_vector = np.concatenate([[paired.log_delta[chosen]], finalists[chosen]])

    # ---- 5. calibrate it to the budget: final/trigger.json
    stop.phase = "the calibration"
    vector, decision = calibrate_rule(system, chosen_vector, chosen_backoff, budget, knots_tau=knots,
                                      seed=cfg.seed, n_copies=cfg.eval_copies,
                                      max_steps=min(cfg.eval_max_steps, 20_000))
    rule = ShapedThreshold.from_vector(vector, chosen_backoff, knots)
    stop.phase = "the writing of final/"
    with replaced_folder(final) as folder:  # whole or not at all
        files.write_json(folder / RULE_FILE, rule.to_json())
        files.write_json(folder / "progress.json", {"num_timesteps": state["num_timesteps"],
                                                  "generations": len(state["generations"]),
                                                  "wall_s": state["wall_s"]})
        files.write_json(folder / "decision.json", decision)
    stop.phase = "the end of the search"
    session = time.perf_counter() - session_start
    summary: dict[str, Any] = {
        "algo": "search",
        "num_timesteps": state["num_timesteps"],
        "generations": len(state["generations"]),
        "wall_s_this_session": time.perf_counter() - started,
        "wall_s_total": state["wall_s"] + (time.perf_counter() - started - session),
        "agent_steps_per_s": agent_steps * (len(state["generations"]) - done) / session if session > 0 else None,
        "reference": state["reference"],
        "price_slope": state["slope"],
        "final_check": finals,
        "final_check_difference_stderr": difference_stderr,
        "backoff": chosen_backoff,
        "decision": decision,
        "interrupted": False,
    }
    print(f"calibrated: load {decision['load']:.4f} (target {budget:g}, {len(decision['evaluations'])} evaluations)"
          if decision["calibrated"] else
          f"warning: not calibrated: the calibration ended at load {decision['load']:.4f}, {decision['tolerance']:g} "
          f"or more from the budget {budget:g} ({len(decision['evaluations'])} evaluations); final/decision.json "
          "records calibrated false (more --eval-copies or --eval-max-steps measure the load better)",
          file=sys.stderr)
    return summary


class SearchedRuleProgress(TrainedRun):
    """What a searched rule's run reports besides its rule (a base of the loaded runs of :mod:`training.search` and
    :mod:`training.generalist`): the progress of ``final/progress.json``."""

    progress: dict[str, Any]
    """``final/progress.json``."""

    @property
    def num_timesteps(self) -> int:
        """Agent-steps the search simulated."""
        return int(self.progress["num_timesteps"])

    @property
    def iteration(self) -> int | None:
        """Generations searched."""
        return int(self.progress["generations"])


@dataclass
class LoadedSearchRun(SearchedRuleProgress):
    """A finished search read back from disk (a :class:`training.trained_run.TrainedRun`): the calibrated rule of
    ``final/trigger.json``. The rule is deterministic but for ET-CS's random backoff and bridge tests, so
    ``deterministic`` changes nothing."""

    trainer: ClassVar[str] = "search"
    progress_keys: ClassVar[tuple[str, ...]] = ("num_timesteps", "generations")  # final/progress.json holds them

    train_config: TrainConfig
    """The run's config (``config.json``)."""
    snapshot: Path
    """The folder the rule came from (``final/``)."""
    rule: dict[str, Any]
    """``final/trigger.json``: :meth:`cnet_env.policies.shaped.ShapedThreshold.to_json`."""
    progress: dict[str, Any]
    """``final/progress.json``."""

    @property
    def features(self) -> str:
        """What the rule reads: |e|, the time since the last start and the lost flag (no feature map)."""
        return "shaped_threshold"

    def policy(self, config: ConsensusConfig, deterministic: bool) -> ShapedThreshold:  # noqa: ARG002
        """The calibrated rule (for any N: it reads only the agent's own observation)."""
        return ShapedThreshold.from_json(self.rule)


def load_search_run(run_dir: str | Path, which: str = "final", kind: type[LoadedSearchRun] = LoadedSearchRun
                    ) -> LoadedSearchRun:
    """Read a finished search: its config and ``final/trigger.json`` (checked against ``models/SHA256SUMS`` for a
    shipped trigger; plain JSON runs no code, so no other folder needs a warning).

    :param run_dir: the run folder
    :param which: ``final`` (a search's checkpoint holds its search, not a rule) or a folder with a ``trigger.json``
    :param kind: the class read (a subclass for another trainer of rules: training.ppo_run.LoadedPPORun)
    :raises FileNotFoundError: no calibrated rule there
    :raises DamagedFileError: a damaged or invalid ``trigger.json`` or ``progress.json`` (named)
    """
    run_dir = Path(run_dir)
    snapshot = run_dir / "final" if which == "final" else Path(which)
    path = snapshot / RULE_FILE
    if which == "latest" or not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; a search's calibrated rule is in final/ once the search has "
                                "finished (rerun python -m training.train --output-dir RUN_DIR --resume to finish it)")
    # plain JSON, which runs no code: a shipped trigger's files are checked against the manifest, no others warned of
    manifest.verify_files([p for p in (run_dir / "config.json", path, snapshot / "progress.json")
                           if manifest.is_shipped(p)])
    rule = files.read_json(path, keys=("rule", "log_delta", "log_factors", "lost_log_factor", "carry", "backoff",
                                     "knots_tau"))
    try:
        ShapedThreshold.from_json(rule)
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(path, f"does not hold a valid rule: {exc}") from exc
    progress = files.read_json(snapshot / "progress.json", keys=kind.progress_keys)
    return kind(read_run_config(run_dir), snapshot, rule, progress)
