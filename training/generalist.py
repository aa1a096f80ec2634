"""One trigger for any team size and load budget: CMA-ES over the conditioned shape map of
:class:`cnet_env.policies.generalist.ConditionedThreshold`, scored on (N, L) drawn afresh every generation.

The learner is the search of :mod:`training.search` (it beat PPO at every point of the plane), lifted from one
rule to a family: a candidate is a weight matrix W mapping the conditioning features φ(N, L) to the rule's
shape. It reads top to bottom (:func:`train_generalist`): the start (:func:`warm_start`), each generation's points
(:func:`draw_points`, one core of P·C copies each, :func:`training.search.population_scores`, candidates calibrated
to the point's L in the warm-up), the fitness (:func:`point_fitness`, averaged over the points), the final check
(:func:`final_check`) and the refit of the log-threshold weights (:func:`_fit_log_delta`); the family is written to
``final/generalist.json`` (plain JSON). The checkpoint ``checkpoints/generalist.json`` holds every generation's
points and fitness; ``--resume`` (the default) checks it, replays CMA-ES on it and goes on. SIGINT/SIGTERM finish
the generation in progress and save it; in the final check or the writing of ``final/`` they stop at once (exit
status 128 + the signal's number). docs/learned-triggers.md ("One trigger for any team size and load budget")
describes the method and its result.

Use it with ``training.evaluate RUN --n-agents N --target-load L`` (which calibrates its log Δ at that point and
reports it) or ``training.models.load_trigger(name, n_agents=N, target_load=L)``::

    python -m training.generalist --output-dir runs/generalist_aloha --workers 2
    python -m training.evaluate runs/generalist_aloha --n-agents 24 --target-load 0.35 --compare
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, ClassVar

import numpy as np

from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.backends import BackendUnavailableError
from cnet_env.experiments.cli import Flat
from cnet_env.experiments.files import DamagedFileError
from cnet_env.policies.generalist import (
    CONDITIONING_FEATURES,
    ConditionedThreshold,
    conditioning_features,
    log_delta_features,
)
from cnet_env.policies.shaped import FIRST_KNOTS_TAU, ShapedThreshold
from cnet_env.sim.config import ConsensusConfig
from training import manifest
from training.checkpoints import RunFolderError, lock_run_folder, replaced_folder
from training.hyperparameters import MAX_SEED, check_integer, check_real
from training.search import (
    FINAL_CHECK_Z,
    Scores,
    SearchedRuleProgress,
    ShardTask,
    _seed,
    _Strategy,
    calibrate_rule,
    score_shard,
)
from training.search_state import (
    StopRequests,
    check_fitness,
    check_state_digest,
    check_state_inputs,
    checked_array,
    checked_integer,
    checked_real,
    checked_record,
    deferred_stop,
    interrupted_summary,
    stopped_by_signal,
    write_state,
)

__all__ = ["STATE_FILE", "RULE_FILE", "GeneralistConfig", "draw_points", "warm_start", "point_fitness",
           "final_check", "train_generalist", "LoadedGeneralistRun", "load_generalist_run", "main"]

PROG = "python -m training.generalist"
#: The trainer's checkpoint, under ``checkpoints/``.
STATE_FILE = "generalist.json"
#: The finished family, under ``final/``.
RULE_FILE = "generalist.json"
_STATE_FORMAT = 1
_RIDGE = 0.3
#: The most agent-steps one evaluation of a placement's calibration runs (:meth:`LoadedGeneralistRun.at`): about
#: ten seconds of one core; the load it measures is known to about 1 % from the starts of a few thousand copy-steps.
CALIBRATION_AGENT_STEPS = 20_000_000


def _default_system() -> ConsensusConfig:
    return ConsensusConfig(n_agents=2, max_cycles=2000)  # the specialists' system (training.train's default)


@dataclass
class GeneralistConfig:
    """Search one conditioned trigger over team sizes and load budgets (CMA-ES on the shape map)."""

    env: Annotated[ConsensusConfig, Flat] = field(default_factory=_default_system)
    """The system (its ``n_agents`` is replaced by every drawn N; τ, dt and the channel are kept)."""
    output_dir: str = "runs/generalist_aloha"
    """The run folder (config.json, checkpoints/, final/generalist.json)."""
    n_agents_range: tuple[int, int] = (2, 16)
    """Team sizes drawn: log-uniform on the integers of this closed range."""
    load_range: tuple[float, float] = (0.1, 0.9)
    """Load budgets drawn: uniform on this range (inside (0, 1))."""
    points_per_generation: int = 6
    """(N, L) points per generation, each one core (one task)."""
    generations: int = 80
    """CMA-ES generations."""
    population: int = 16
    """Candidates per generation."""
    copies_per_candidate: int = 32
    """Copies of the system per candidate at N = 8; at other N scaled by 8/N (at least 2): a small team's cost
    varies more from copy to copy, and every point then costs about the same agent-steps."""
    warmup_steps: int = 2000
    """Steps before the measurement (the per-candidate calibration to L runs in them; at least 10)."""
    measure_steps: int | None = None
    """Measured steps per point (None: 3000·max(1, 0.5/L), as the single-point search)."""
    sigma: float = 0.05
    """CMA-ES's initial step size on the weights (the warm start is already close: the specialists' fit)."""
    backoff_tau: float = 0.2
    """Carrier-sense backoff window, in units of τ (the searched shapes vary by under 0.5 % across windows)."""
    warm_start: str = "models"
    """models (W fitted to the specialists in models/) or flat (W = 0: ET-CS at every point)."""
    workers: int = 1
    """Points scored at once (local processes, or Ray tasks in flight)."""
    backend: str = "local"
    """Where the points are scored: local or ray (cnet_env.experiments.backends)."""
    ray_address: str | None = None
    """The Ray cluster (backend ray; None: a local Ray)."""
    seed: int = 0
    """Seed of the draws, the cores and CMA-ES."""
    resume: bool = True
    """Go on from checkpoints/generalist.json where the folder has one."""

    def __post_init__(self) -> None:
        low, high = self.n_agents_range
        check_integer("n_agents_range[0]", low, low=2)
        check_integer("n_agents_range[1]", high, low=low)
        lo, hi = self.load_range
        check_real("load_range[0]", lo, low=0.0, high=1.0, low_open=True, high_open=True)
        check_real("load_range[1]", hi, low=lo, high=1.0, high_open=True)
        for name in ("points_per_generation", "generations", "population", "copies_per_candidate", "workers"):
            check_integer(name, getattr(self, name), low=1)
        check_integer("population", self.population, low=4)
        check_integer("copies_per_candidate", self.copies_per_candidate, low=2)
        check_integer("warmup_steps", self.warmup_steps, low=10)
        if self.measure_steps is not None:
            check_integer("measure_steps", self.measure_steps, low=1)
        check_real("sigma", self.sigma, low=0.0, low_open=True)
        check_real("backoff_tau", self.backoff_tau, low=0.0)
        check_integer("seed", self.seed, low=0, high=MAX_SEED)
        if self.warm_start not in ("models", "flat"):
            raise ValueError(f"warm_start must be 'models' or 'flat', got {self.warm_start!r}")
        if self.backend not in ("local", "ray"):
            raise ValueError(f"backend must be 'local' or 'ray', got {self.backend!r}")
        if self.ray_address is not None and self.backend != "ray":
            raise ValueError(f"ray_address {self.ray_address!r} is for backend 'ray' (pass --backend ray), the backend "
                             "is 'local'")

    def system(self, n_agents: int) -> ConsensusConfig:
        """The system at team size ``n_agents``."""
        return dataclasses.replace(self.env, n_agents=n_agents)

    def copies(self, n_agents: int) -> int:
        """Copies per candidate at team size ``n_agents``."""
        return max(2, round(self.copies_per_candidate * 8 / n_agents))

    def measure(self, target_load: float) -> int:
        """Measured steps at budget ``target_load``."""
        return self.measure_steps if self.measure_steps is not None else round(3000 * max(1.0, 0.5 / target_load))


def draw_points(cfg: GeneralistConfig, generation: int) -> list[tuple[int, float]]:
    """The generation's (N, L) points, from (seed, generation) alone (so a resumed run draws the same)."""
    rng = np.random.default_rng(_seed(cfg.seed, 5, generation))
    low, high = cfg.n_agents_range
    sizes = np.unique(np.round(np.exp(np.linspace(math.log(low), math.log(high), 64))).astype(int))
    edges = np.log(np.r_[sizes - 0.5, sizes[-1] + 0.5].clip(min=low - 0.5 + 1e-9))
    weights = np.diff(edges) / np.diff(edges).sum()  # log-uniform on the integers
    n = rng.choice(sizes, size=cfg.points_per_generation, p=weights)
    loads = rng.uniform(*cfg.load_range, size=cfg.points_per_generation)
    return [(int(a), round(float(b), 4)) for a, b in zip(n, loads, strict=True)]


def _specialists(models_dir: Path, mac: str) -> list[tuple[int, float, dict[str, Any]]]:
    found = []
    for folder in sorted(models_dir.glob(f"n*_{mac}_load*")):
        path = folder / "final" / "trigger.json"
        if not path.is_file():
            continue
        config = files.read_json(folder / "config.json")
        found.append((int(config["env"]["n_agents"]), float(config["train"]["target_load"]), files.read_json(path)))
    return found


def warm_start(cfg: GeneralistConfig, models_dir: Path | None = None) -> ConditionedThreshold:
    """The start of the search: W fitted (ridge regression) to the specialists' shapes, or W = 0 (ET-CS at every
    point, ``warm_start="flat"``); the log-threshold weights w fitted to their calibrated thresholds.

    The specialists are the searched rules ``n<N>_<mac>_load<L>`` of the system's channel. Without them a flat
    start guesses log Δ from load ∝ Δ⁻² alone (the calibration in every warm-up corrects it).

    :param cfg: the config (``warm_start``, ``backoff_tau``, the channel)
    :param models_dir: where the specialists are (default: the shipped ``models/``)
    :raises FileNotFoundError: ``warm_start="models"`` and fewer specialists than features
    """
    knots = FIRST_KNOTS_TAU
    found = _specialists(manifest.MODELS_DIR if models_dir is None else models_dir, cfg.env.mac)
    if len(found) < len(CONDITIONING_FEATURES):
        if cfg.warm_start == "flat":
            return ConditionedThreshold.flat([0.0, -0.5, 0.0, 0.0], knots, cfg.backoff_tau)
        raise FileNotFoundError(f"{models_dir or manifest.MODELS_DIR}: {len(found)} searched specialists "
                                f"(n*_{cfg.env.mac}_load*), at least {len(CONDITIONING_FEATURES)} needed to start the "
                                "map from them (or pass --warm-start flat)")
    phi, psi, shapes, levels = [], [], [], []
    for n, load, rule in found:
        # the specialist's g read at the family's knots (its own knots may be finer: piecewise linear, flat beyond)
        factors = np.interp(knots, rule["knots_tau"], rule["log_factors"])
        phi.append(conditioning_features(n, load))
        psi.append(log_delta_features(n, load))
        shapes.append(np.r_[factors, rule["lost_log_factor"], rule["carry"]])
        levels.append(rule["log_delta"] + factors.mean() - 0.5 * math.log(cfg.env.tau))
    x, y = np.array(phi), np.array(shapes)
    weights = np.linalg.solve(x.T @ x + _RIDGE * np.eye(x.shape[1]), x.T @ y)
    log_weights = np.linalg.lstsq(np.array(psi), np.array(levels), rcond=None)[0]
    if cfg.warm_start == "flat":
        weights = np.zeros_like(weights)
    return ConditionedThreshold(weights, log_weights, knots, cfg.backoff_tau)


def point_fitness(scores: Scores, target_load: float, penalty: float = 5.0) -> np.ndarray:
    """Each candidate's score at one point: log J moved to the budget along J ∝ 1/load, plus a pull towards it
    (log J: relative costs, so that no point's scale dominates the mean over the generation's points).

    The move is trusted only near the budget (relative loads 0.8 … 1.25, where the calibration puts every
    candidate): beyond, it is clipped, so that a candidate the calibration could not bring to the budget (one that
    never sends, say) is charged the pull instead of gaining an unbounded log(load/L)."""
    relative = scores.load / target_load
    moved = np.log(np.clip(relative, 0.8, 1.25))
    return np.log(np.maximum(scores.cost, 1e-300)) + moved + penalty * (relative - 1.0) ** 2


def _tasks(cfg: GeneralistConfig, family: ConditionedThreshold, candidates: np.ndarray,
           points: list[tuple[int, float]], generation: int) -> list[ShardTask]:
    tasks = []
    for index, (n, load) in enumerate(points):
        system = cfg.system(n)
        rules = np.stack([family.with_shape_weights(c).vector(n, load, system.tau) for c in candidates])
        tasks.append(ShardTask(index, system, rules, family.backoff(system.tau, system.dt), cfg.copies(n),
                               cfg.warmup_steps, cfg.measure(load), _seed(cfg.seed, 6, generation, index),
                               family.knots_tau, load))
    return tasks


def _score(cfg: GeneralistConfig, tasks: list[ShardTask]) -> list[Scores]:
    if cfg.workers == 1 and cfg.backend == "local":
        return [score_shard(task) for task in tasks]
    # the largest cores first, so that the workers stay busy to the end
    order = sorted(range(len(tasks)), key=lambda i: -tasks[i].config.n_agents * (tasks[i].warmup_steps
                                                                                   + tasks[i].measure_steps))
    return backends.run_tasks(score_shard, tasks, backend=cfg.backend, ray_address=cfg.ray_address, workers=cfg.workers,
                     progress=False, description="generalist points", order=order)


def _fit_log_delta(family: ConditionedThreshold, generations: list[dict[str, Any]], tau: float) -> np.ndarray:
    """w refitted to the mean's calibrated log Δ at the points of the second half of the generations."""
    psi, levels = [], []
    for record in generations[len(generations) // 2:]:
        mean = family.with_shape_weights(np.asarray(record["candidates"][0]))
        for (n, load), log_delta in zip(record["points"], record["mean_log_delta"], strict=True):
            psi.append(log_delta_features(n, load))
            levels.append(log_delta + mean.shape(n, load)[:len(family.knots_tau)].mean() - 0.5 * math.log(tau))
    if len(psi) < 2 * len(family.log_delta_weights):
        return family.log_delta_weights
    return np.linalg.lstsq(np.array(psi), np.array(levels), rcond=None)[0]


def final_check(cfg: GeneralistConfig, mean: ConditionedThreshold, start: ConditionedThreshold) -> dict[str, Any]:
    """Score the search's mean and its start on a fixed grid of points (N ∈ {2, 4, 8, 16} within the range, L ∈
    {0.2, 0.4, 0.6, 0.8} within it), 4× the copies, paired copy by copy; the mean is kept unless the start's mean
    fitness is lower by :data:`FINAL_CHECK_Z` standard errors of the paired difference (a search that noise led
    astray ends at its start, not above it).

    :return: ``{"points", "mean_fitness": [mean, start] (with the pull towards the budget), "mean_relative_cost":
        [mean, start] (what the decision compares: ``difference`` is their difference), "difference", "stderr",
        "kept"}``
    """
    low, high = cfg.n_agents_range
    points = [(n, load) for n in sorted({min(max(n, low), high) for n in (2, 4, 8, 16)})
              for load in sorted({min(max(load, cfg.load_range[0]), cfg.load_range[1])
                                  for load in (0.2, 0.4, 0.6, 0.8)})]
    both = np.stack([mean.shape_weights.reshape(-1), start.shape_weights.reshape(-1)])
    check_cfg = dataclasses.replace(cfg, copies_per_candidate=4 * cfg.copies_per_candidate)
    tasks = _tasks(check_cfg, start, both, points, cfg.generations + 1_000_000)  # a seed no generation used
    results = _score(cfg, tasks)
    # per point and copy: log J of each copy moved alike, so the mean over copies of the difference is paired
    differences = []
    for result, (_, load) in zip(results, points, strict=True):
        per_copy = np.log(result.copy_cost) + np.log(np.clip(result.copy_load / load, 0.8, 1.25))
        differences.append(per_copy[0] - per_copy[1])
    # what the decision compares, per finalist: the mean over points of the copies' mean of that quantity (the
    # fitness adds the pull towards the budget, which the paired difference leaves out)
    relative = [float(np.mean([(np.log(r.copy_cost[k]) + np.log(np.clip(r.copy_load[k] / load, 0.8, 1.25))).mean()
                               for r, (_, load) in zip(results, points, strict=True)])) for k in (0, 1)]
    point_means = np.array([d.mean() for d in differences])
    point_vars = np.array([d.var(ddof=1) / d.size for d in differences])
    difference = float(point_means.mean())
    stderr = float(math.sqrt(point_vars.sum()) / len(points))
    fitness = [np.mean([point_fitness(r, load)[k] for r, (_, load) in zip(results, points, strict=True)])
               for k in (0, 1)]
    kept = "start" if difference > FINAL_CHECK_Z * stderr else "search mean"
    return {"points": [list(p) for p in points], "mean_fitness": [float(f) for f in fitness],
            "mean_relative_cost": relative, "difference": difference, "stderr": stderr, "kept": kept}


#: The fields of :class:`GeneralistConfig` that a resumed run may change: where and how fast it runs, and how far.
RESUMABLE_FIELDS = frozenset({"output_dir", "generations", "workers", "backend", "ray_address", "resume"})


def run_settings(cfg: GeneralistConfig) -> dict[str, Any]:
    """The settings the recorded generations depend on (every field but :data:`RESUMABLE_FIELDS`), as JSON."""
    settings = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg) if f.name not in RESUMABLE_FIELDS}
    return files.jsonable({**settings, "env": cli.config_kwargs(cfg.env)})


def _read_state(path: Path, cfg: GeneralistConfig, config_path: Path) -> tuple[dict[str, Any], ConditionedThreshold]:
    """The checkpoint, checked entry by entry (a :class:`DamagedFileError` naming the file and the entry), against the
    run's settings (:func:`training.search_state.check_state_inputs`), the draws of its seed and its digest."""
    state = files.read_json(path, keys=("format", "start", "generations"))
    if state["format"] != _STATE_FORMAT:
        raise DamagedFileError(path, f"has format {state['format']!r}; this version reads {_STATE_FORMAT}")
    try:
        start = ConditionedThreshold.from_json(state["start"])
    except (TypeError, ValueError, KeyError, AttributeError) as exc:
        raise DamagedFileError(path, f"is damaged: start does not hold a conditioned rule ({exc})") from None
    checked_real(path, "wall_s", state.get("wall_s", 0.0), low=0.0)
    checked_integer(path, "num_timesteps", state.get("num_timesteps", 0), low=0)
    if not isinstance(state["generations"], list):
        raise DamagedFileError(path, f"is damaged: generations must be a list, got "
                                     f"{type(state['generations']).__name__}")
    k, population, n_weights = cfg.points_per_generation, cfg.population, start.shape_weights.size
    for g, record in enumerate(state["generations"]):
        name = f"generations[{g}]"
        checked_record(path, name, record, ("points", "candidates", "fitness", "mean_cost", "mean_load",
                                            "mean_log_delta", "sigma"))
        checked_array(path, f"{name}.points", record["points"], (k, 2))
        checked_array(path, f"{name}.candidates", record["candidates"], (population, n_weights))
        checked_array(path, f"{name}.fitness", record["fitness"], (population,))
        checked_array(path, f"{name}.mean_cost", record["mean_cost"], (k,), low=0.0)
        checked_array(path, f"{name}.mean_load", record["mean_load"], (k,), low=0.0)
        checked_array(path, f"{name}.mean_log_delta", record["mean_log_delta"], (k,), low=-700.0, high=700.0)
        checked_real(path, f"{name}.sigma", record["sigma"], low=0.0, low_open=True)
    check_state_inputs(path, state, run_settings(cfg), config_path)
    for g, record in enumerate(state["generations"]):
        if record["points"] != [list(point) for point in draw_points(cfg, g)]:
            raise DamagedFileError(path, f"is damaged: generations[{g}].points are not the points seed {cfg.seed} "
                                         "draws for that generation (another run's checkpoint, or an edited one)")
    check_state_digest(path, state)
    return state, start


def _check_resumable(cfg: GeneralistConfig, run_dir: Path) -> None:
    """Refuse to resume a run whose ``config.json`` differs from ``cfg`` in a field that changes the run (the check of
    a checkpoint of an earlier version, which recorded no settings of its own)."""
    path = run_dir / "config.json"
    if not path.is_file():
        return
    saved = files.read_json(path, keys=("method", "train"))["train"]
    if not isinstance(saved, dict):
        raise DamagedFileError(path, "is damaged: train must be an object")
    wanted = run_settings(cfg)
    changed = sorted(key for key in wanted if key in saved and files.jsonable(saved[key]) != wanted[key])
    if changed:
        details = "; ".join(f"{key} {saved[key]!r} there, {wanted[key]!r} asked" for key in changed)
        raise RunFolderError(f"{run_dir} holds a generalist search with other settings ({details}): resume it with "
                             f"its own (only {sorted(RESUMABLE_FIELDS - {'resume', 'output_dir'})} may change), or "
                             "choose another --output-dir")


def train_generalist(cfg: GeneralistConfig) -> dict[str, Any]:
    """Run (or resume) the search of the module docstring; return its summary (also ``summary.json``).

    The run folder is locked for the process (:func:`training.checkpoints.lock_run_folder`). SIGINT/SIGTERM stop
    every phase with 128 + the signal's number and a message: a generation in progress is finished and saved
    first; the final check and the writing of ``final/`` (whole or not at all) are redone on resume.

    :raises DamagedFileError: a damaged checkpoint (named), or one whose replay differs from what it recorded
    :raises FileExistsError: a run folder with a checkpoint and ``resume=False``
    :raises RunFolderError: a checkpoint made with other settings; another process runs in the folder
    :raises BackendUnavailableError: ``backend="ray"`` and Ray cannot be started or reached (checked first)
    :raises FloatingPointError: a candidate's fitness is not finite (nothing of its generation is saved)
    """
    run_dir = Path(cfg.output_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise RunFolderError(f"--output-dir {run_dir} is a file, not a folder: choose a folder for the run")
    state_path = run_dir / "checkpoints" / STATE_FILE
    if cfg.backend == "ray":  # before any work: the cluster answers, or a clear error
        backends.ensure_ray(cfg.ray_address, cfg.workers)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file on the way, no permission, ...
        raise RunFolderError(f"--output-dir {run_dir}: cannot create the run folder ({exc})") from exc
    lock_run_folder(run_dir)  # before anything is written
    (run_dir / "checkpoints").mkdir(exist_ok=True)
    if state_path.exists() and not cfg.resume:
        raise FileExistsError(f"{run_dir} already holds a generalist search; pass --resume to go on, or another "
                             "--output-dir")
    with deferred_stop(immediate=True) as stop:
        try:
            return _train(cfg, run_dir, stop)
        except KeyboardInterrupt as exc:
            saved = (f"the generations saved in {state_path} are kept; rerun to continue (what came after them is "
                     "redone)" if state_path.is_file() else "nothing was saved; rerun the same command to start again")
            summary = interrupted_summary(exc, stop, saved)
            return {**summary, "generations": stop.saved}


def _train(cfg: GeneralistConfig, run_dir: Path, stop: StopRequests) -> dict[str, Any]:
    """:func:`train_generalist`'s phases, with ``stop`` (:class:`training.search_state.StopRequests`) telling how a
    signal is met in each."""
    state_path = run_dir / "checkpoints" / STATE_FILE
    stop.phase = "the check of the checkpoint"
    if state_path.exists():
        _check_resumable(cfg, run_dir)
        state, start = _read_state(state_path, cfg, run_dir / "config.json")
    else:
        stop.phase = "the warm start"
        start = warm_start(cfg)
        state = {"format": _STATE_FORMAT, "settings": run_settings(cfg), "start": start.to_json(), "generations": [],
                 "wall_s": 0.0, "num_timesteps": 0}
        write_state(state_path, state)
    state["settings"] = run_settings(cfg)  # a checkpoint of an earlier version records them from now on (checked)
    settings = {**{f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}, "env": cli.config_kwargs(cfg.env)}
    files.write_json(run_dir / "config.json", {"method": "generalist", "train": settings})

    stop.phase = "the replay of the checkpoint"
    strategy = _Strategy(start.shape_weights.reshape(-1), cfg.sigma, cfg.population, cfg.seed)
    strategy.replay(state["generations"], state_path, state.get("cma_version"))
    stop.saved = len(state["generations"])
    final = run_dir / "final"
    if final.exists() and len(state["generations"]) < cfg.generations:
        # a family of fewer generations than the search is about to have: redone at the end, not left behind
        print(f"removing {final}: the search goes on from {len(state['generations'])} to {cfg.generations} "
              "generations", file=sys.stderr)
        shutil.rmtree(final)
        (run_dir / "summary.json").unlink(missing_ok=True)

    stop.phase, stop.immediate = "the generations", False  # a signal lets the generation in progress finish
    for generation in range(len(state["generations"]), cfg.generations):
        if stop:
            break
        stop.phase = f"generation {generation} (a second signal)"
        tick = time.perf_counter()
        candidates = strategy.ask(generation)
        points = draw_points(cfg, generation)
        tasks = _tasks(cfg, start, candidates, points, generation)
        results = _score(cfg, tasks)
        per_point = np.stack([point_fitness(r, load) for r, (_, load) in zip(results, points, strict=True)])
        fitness = per_point.mean(axis=0)
        check_fitness(fitness, generation, np.mean([r.cost for r in results], axis=0),
                      np.mean([r.load for r in results], axis=0))
        strategy.tell(candidates, fitness)
        state["generations"].append({
            "points": [list(p) for p in points], "candidates": candidates.tolist(), "fitness": fitness.tolist(),
            "mean_cost": [float(r.cost[0]) for r in results], "mean_load": [float(r.load[0]) for r in results],
            "mean_log_delta": [float(r.log_delta[0]) for r in results],
            "mean_point_fitness": per_point[:, 0].tolist(), "sigma": float(strategy.es.sigma),
            "wall_s": time.perf_counter() - tick})
        state["num_timesteps"] += sum(t.params.shape[0] * t.copies * t.config.n_agents
                                      * (t.warmup_steps + t.measure_steps) for t in tasks)
        state["wall_s"] += time.perf_counter() - tick
        write_state(state_path, state)
        stop.saved = len(state["generations"])
        print(f"generation {generation}: mean fitness {fitness[0]:+.4f} (best {fitness.min():+.4f}) at "
              + ", ".join(f"N={n} L={load:.2f}" for n, load in points)
              + f"; sigma {strategy.es.sigma:.3f}; {time.perf_counter() - tick:.0f} s", file=sys.stderr)
    if stop:
        return stopped_by_signal(stop[0], f"{len(state['generations'])} generations saved in {state_path}; rerun to "
                                 "continue", generations=len(state["generations"]))
    stop.immediate = True  # from here on, a signal stops at once: all that follows is redone on resume

    stop.phase = "the final check"
    mean = start.with_shape_weights(np.asarray(strategy.es.mean))
    check = final_check(cfg, mean, start)
    kept = mean if check["kept"] == "search mean" else start
    print(f"final check over {len(check['points'])} points: mean relative cost (log J moved to the budget) of the "
          f"search mean {check['mean_relative_cost'][0]:+.4f}, of the start {check['mean_relative_cost'][1]:+.4f} "
          f"(paired difference {check['difference']:+.4f} ± {check['stderr']:.4f}; the start is kept only where "
          f"lower by {FINAL_CHECK_Z:g} standard errors): keeping the {check['kept']}", file=sys.stderr)
    family = ConditionedThreshold(kept.shape_weights, _fit_log_delta(kept, state["generations"], cfg.env.tau),
                                  kept.knots_tau, kept.backoff_tau)
    stop.phase = "the writing of final/"
    with replaced_folder(run_dir / "final") as folder:  # whole or not at all
        files.write_json(folder / RULE_FILE, family.to_json())
        files.write_json(folder / "progress.json", {"num_timesteps": state["num_timesteps"],
                                                  "generations": len(state["generations"]),
                                                  "wall_s": state["wall_s"]})
    summary = {"algo": "generalist", "generations": len(state["generations"]), "num_timesteps": state["num_timesteps"],
               "wall_s_total": state["wall_s"], "final_check": check, "interrupted": False}
    files.write_json(run_dir / "summary.json", summary)
    return summary


#: Copies of each of the placement's calibrating evaluations (:meth:`LoadedGeneralistRun.at`).
PLACEMENT_COPIES = 32


@dataclass
class LoadedGeneralistRun(SearchedRuleProgress):
    """A finished generalist search read back from disk (a :class:`training.trained_run.TrainedRun`), placed at one
    team size and load budget by :meth:`at`, which calibrates its log Δ there (and reports it)."""

    trainer: ClassVar[str] = "generalist"

    train: dict[str, Any]
    """The run's settings (``config.json``'s ``train``)."""
    snapshot: Path
    """The folder the family came from (``final/``)."""
    family: ConditionedThreshold
    """The conditioned family of ``final/generalist.json``."""
    progress: dict[str, Any]
    """``final/progress.json``."""
    n_agents: int | None = None
    """The team size it is placed at (None: not placed)."""
    point_load: float | None = None
    """The load budget it is placed at (None: not placed)."""
    calibration: dict[str, Any] | None = None
    """What :meth:`at` did to reach the budget: the guessed and the calibrated log Δ, the loads it measured."""
    system: ConsensusConfig | None = None
    """The system it is placed on, where that is not the training system at the placed N (e.g. a graph)."""

    @property
    def env_config(self) -> ConsensusConfig:
        """The system it is placed on: by default the training system at the placed team size."""
        if self.system is not None:
            return self.system
        allowed = {f.name for f in dataclasses.fields(ConsensusConfig) if f.init}
        env = ConsensusConfig.from_kwargs(**{k: v for k, v in self.train["env"].items() if k in allowed})
        return env if self.n_agents is None else dataclasses.replace(env, n_agents=self.n_agents)

    @property
    def features(self) -> str:
        """What the rule reads: as a searched rule, with its shape conditioned on (N, L)."""
        return "conditioned_threshold"

    @property
    def target_load(self) -> float | None:
        """The load budget it is placed at."""
        return self.point_load

    def at(self, n_agents: int, target_load: float, *, calibrate: bool = True, seed: int = 0,
           n_copies: int = PLACEMENT_COPIES,
           max_steps: int = 10_000, rel_stderr: float = 0.004, tolerance: float = 0.005,
           system: ConsensusConfig | None = None) -> LoadedGeneralistRun:
        """The family placed at N agents and budget L, its log Δ calibrated there (secant steps on the evaluated
        load, :func:`training.search.calibrate_rule`; at most 8 evaluations of ``n_copies`` copies, each until its
        cost is known to ``rel_stderr`` or for ``max_steps`` steps, until the load is within ``tolerance``).

        An evaluation runs at most 20 000 steps and :data:`CALIBRATION_AGENT_STEPS` agent-steps (at least 1 000
        steps); ``calibration["calibrated"]`` says whether the load reached ``tolerance`` (else a warning).

        :param calibrate: False: keep the conditioning's guess of log Δ
        :param system: place it on this system (its N must be ``n_agents``; e.g. a graph, another τ or channel)
            instead of the training system at ``n_agents``
        :return: a new run with :attr:`calibration` recorded
        :raises ValueError: ``system`` with another N; N × ``n_copies`` too large for the memory available
            (:meth:`check_size`, before any run)
        """
        if system is not None and system.n_agents != n_agents:
            raise ValueError(f"system has n_agents {system.n_agents}, not the n_agents {n_agents} asked for")
        placed = dataclasses.replace(self, n_agents=check_integer("n_agents", n_agents, low=2),
                                     point_load=check_real("target_load", target_load, low=0.0, high=1.0,
                                                           low_open=True), system=system)
        if calibrate:  # before the system is built at this N (its config alone grows with N)
            (self if system is None else placed).check_size(n_agents, n_copies)
        config = placed.env_config
        guess = self.family.vector(n_agents, target_load, config.tau)
        record: dict[str, Any] = {"guess_log_delta": float(guess[0]), "log_delta": float(guess[0]),
                                  "calibrated": calibrate}
        if calibrate:
            tick = time.perf_counter()
            steps = min(max_steps, 20_000, max(1_000, CALIBRATION_AGENT_STEPS // (n_copies * n_agents)))
            vector, decision = calibrate_rule(config, guess, self.family.backoff(config.tau, config.dt), target_load,
                                              seed=seed, tolerance=tolerance, n_copies=n_copies, max_steps=steps,
                                              knots_tau=self.family.knots_tau, rel_stderr=rel_stderr)
            record.update(decision, log_delta=float(vector[0]), wall_s=time.perf_counter() - tick,
                          n_copies=n_copies, max_steps=steps)
            if not decision["calibrated"]:
                warnings.warn(f"the calibration at N = {n_agents}, load {target_load:g} ended at load "
                              f"{decision['load']:.4f}, not within {tolerance:g} of the budget "
                              f"({len(decision['evaluations'])} evaluations of {n_copies} copies × {steps} steps): "
                              "the rule is the one nearest the budget, recorded as not calibrated",
                              RuntimeWarning, stacklevel=2)
        return dataclasses.replace(placed, calibration=record)

    def policy(self, config: ConsensusConfig, deterministic: bool) -> ShapedThreshold:  # noqa: ARG002
        """The rule at ``config``'s N and the placed budget (calibrated log Δ where placed at that N).

        :raises ValueError: not placed at a budget (:meth:`at`)
        """
        if self.point_load is None:
            raise ValueError("a conditioned trigger must be placed at a team size and a load budget first: "
                             "run.at(n_agents, target_load) (training.evaluate --n-agents N --target-load L)")
        log_delta = (self.calibration["log_delta"] if self.calibration is not None and config.n_agents == self.n_agents
                     else None)
        return self.family.rule(config.n_agents, self.point_load, config.tau, config.dt, log_delta=log_delta)


def load_generalist_run(run_dir: str | Path, which: str = "final") -> LoadedGeneralistRun:
    """Read a finished generalist search (checked against ``models/SHA256SUMS`` for a shipped one).

    :param run_dir: the run folder
    :param which: ``final`` or a folder with a ``generalist.json``
    :raises FileNotFoundError: no finished family there
    :raises DamagedFileError: a damaged or invalid ``generalist.json`` (named)
    """
    run_dir = Path(run_dir)
    snapshot = run_dir / "final" if which == "final" else Path(which)
    path = snapshot / RULE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; a generalist's family is in final/ once its search has "
                                f"finished (rerun {PROG} --output-dir RUN_DIR to finish it)")
    manifest.verify_files([p for p in (run_dir / "config.json", path, snapshot / "progress.json")
                         if manifest.is_shipped(p)])
    data = files.read_json(path, keys=("rule", "shape_weights", "log_delta_weights", "knots_tau", "backoff_tau"))
    try:
        family = ConditionedThreshold.from_json(data)
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(path, f"does not hold a valid conditioned rule: {exc}") from exc
    train = files.read_json(run_dir / "config.json", keys=("method", "train"))["train"]
    progress = files.read_json(snapshot / "progress.json", keys=("num_timesteps", "generations"))
    return LoadedGeneralistRun(train, snapshot, family, progress)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.generalist``)."""
    cli.one_line_warnings(PROG)
    try:
        cfg = cli.parse(GeneralistConfig, argv, prog=PROG, description=GeneralistConfig.__doc__)
    except (ValueError, TypeError) as exc:
        cli.error(PROG, str(exc))
    if Path(cfg.output_dir).exists():  # before the warm start's runs; a missing one is made after the Ray check
        cli.output_folder(PROG, "--output-dir", cfg.output_dir)
    try:
        summary = train_generalist(cfg)
    except (RunFolderError, FileExistsError, FileNotFoundError, DamagedFileError, BackendUnavailableError,
            FloatingPointError) as exc:
        cli.error(PROG, str(exc), usage=False)
    print(json.dumps(summary, indent=2))
    if summary.get("interrupted"):
        sys.exit(summary["exit_status"])
    return summary


if __name__ == "__main__":
    main()
