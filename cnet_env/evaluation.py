"""One evaluation loop for every policy (baselines and learned), on the batched core.

A policy is a :class:`~cnet_env.protocol.BatchedPolicy` (:mod:`cnet_env.protocol`: its methods, and the
declarations read here: ``time_model``, ``estimator_contract``, ``observes_state``, ``continuous_gap_law``,
``gap_survival``); an object with only ``reset`` and ``act(obs)`` is scored as a grid policy that declares
nothing (:func:`~cnet_env.protocol.as_policy`). :func:`evaluate` runs ``n_copies`` independent
copies side by side until the normalised cost's standard error (between copies) falls below a target, and
reports the quantities of the paper's cost-versus-load plane, so baseline and learned numbers come out of the
same code and are comparable to the digit. Its warm-up and the length of its blocks come from one rule,
:func:`run_schedule`, fed with what is known of the policy's timing (:class:`ScheduleHint`); the baselines'
points (:mod:`cnet_env.sweeps`) pass theirs, a learned policy gets the generic one.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Callable

import numpy as np

from cnet_env import continuous
from cnet_env.channels import CHANNELS, channel_class
from cnet_env.config import ConsensusConfig
from cnet_env.core import COUNTER_KEYS, ConsensusCore, StepResult
from cnet_env.estimators import ESTIMATORS, CostEstimator, SymmetrizedRecorder, contract_of
from cnet_env.protocol import BatchedPolicy, as_policy, policy_name
from cnet_env.streams import SeedLike, seed_sequence
from cnet_env.topology import make_topology

#: The stopping rule's margin under control variates: the estimate before the drain of the last intervals
#: must be within this fraction of the target (the drain typically moves the standard error by < 10 %).
_DRAIN_MARGIN = 0.9

#: Values of :func:`evaluate`'s ``variance_reduction``.
VARIANCE_REDUCTION: tuple[str, ...] = ("auto",) + ESTIMATORS

#: The words of :func:`evaluate_on_grid`'s warning when a run stops at ``max_steps`` before its target.
_MISSED_TARGET = "was not reached within"
#: ... and where no copy started a transmission for :func:`quiet_window` steps (passed on by extrapolated answers).
_NEVER_SENDS = "(almost) never sends"

#: A grid run stops early once no copy has started a transmission for ``_QUIET_FACTOR·max_steps/n_copies`` steps
#: (:func:`quiet_window`): a policy that (almost) never sends.
_QUIET_FACTOR = 30

#: Evaluations expected to run longer than this (seconds, judged after the first block) show a progress bar
#: when ``progress=True``.
PROGRESS_AFTER_SECONDS = 3.0

#: The warm-up rule's tolerance: the fraction of copies that may still remember the start (no packet sent after
#: it delivered yet) when the measured window opens (:func:`run_schedule`).
WARMUP_UNFORGOTTEN = 1e-2
#: A measured warm-up (:func:`schedule_measures_warmup`) gives up after this many mean gaps (or periods), with a
#: warning: at a loss probability below 0.97 the tolerance is met long before.
MEASURED_WARMUP_MAX_GAPS = 200

#: The drift check (:func:`drift_statistic`) flags a run whose two halves differ by more than this many standard
#: errors (between copies)...
DRIFT_Z = 5.0
#: ... and by more than this fraction of the first half's cost.
DRIFT_MIN_CHANGE = 0.02
#: Fewest copies for the drift check (below, its z-score is too far from normal to bound its false alarms).
DRIFT_MIN_COPIES = 16
#: Blocks of equal length the drift check keeps per copy (the halves are split at a block edge: within 1/32 of
#: the window's middle).
_DRIFT_BLOCKS = 64


def cost_normalization(config: ConsensusConfig) -> float:
    """τ·tr L (τ·N(N − 1) for the cost on the complete graph): what the normalised cost J/(τ·tr L) divides by."""
    return make_topology(config).cost_normalization(config.tau)


@dataclass(frozen=True)
class ScheduleHint:
    """What is known of a policy's timing, for :func:`run_schedule` (all optional)."""

    period: float | None = None
    """A fixed inter-event time (time-triggered rules)."""
    mean_gap: float | None = None
    """The mean time between transmission starts (event-based rules)."""
    loss_prob: float | None = None
    """The probability that a packet is lost (how many events it takes to forget the start; ``None``: not known,
    taken as 0 by :func:`run_schedule`, whose warm-up :func:`evaluate_on_grid` then extends as measured)."""


def _forgetting_events(loss_prob: float) -> float:
    """Events after which all of them were lost with probability <= :data:`WARMUP_UNFORGOTTEN` (at least 1)."""
    p = min(loss_prob, 0.999)
    return 1.0 if p <= 0.0 else max(1.0, math.log(WARMUP_UNFORGOTTEN) / math.log(p))


def run_schedule(config: ConsensusConfig, hint: ScheduleHint | None = None) -> tuple[int, int]:
    """The one rule for an evaluation's warm-up steps and the steps between checks of its stopping rule.

    The run starts in consensus with nothing in flight and forgets that once a packet sent τ or more after the
    start has been delivered (from then on it is the stationary process driven by the same noise and decisions,
    on the complete graph); the warm-up is meant to let this fail in at most :data:`WARMUP_UNFORGOTTEN` of the
    copies: ``ln(1e-2)/ln(p)`` events at loss probability p (at least 1). A copy where it failed only starts the
    measured window with less disagreement than stationary until its first delivery (a mean of 1/(1−p) events),
    so the bias is below 1e-2/((1−p)·events per copy): < 1e-3 for the run lengths used. The count is exact for
    a fixed period; where the gaps vary it is a first estimate (Poisson starts need ln(100)/(1−p) gaps, not
    ln(100)/ln(1/p)), and :func:`evaluate_on_grid` extends the warm-up until the tolerance is met as counted
    (:func:`schedule_measures_warmup`).

    * A fixed period (TT): that many periods after the first send (at most τ in), so the process is
      cyclo-stationary from then on; blocks are whole periods (averages over whole periods are unbiased).
    * A mean gap between starts (event-based rules): that many mean gaps plus 2τ. Blocks hold 4 mean gaps.
    * Nothing known (e.g. a learned policy): 10 schedule periods of the channel (TDMA frames) or 100·τ, at
      least one block of 1000 steps.

    On a general graph a delivery does not reset everyone's disagreement, so the rule is a lower bound there
    (``baselines.topologies`` warms up for thousands of steps); the drift check of :func:`evaluate_on_grid` says
    when a run was still moving.

    :param config: the system
    :param hint: what is known of the policy's timing
    :return: ``(warmup_steps, chunk_steps)``
    """
    hint = hint or ScheduleHint()
    events = _forgetting_events(hint.loss_prob or 0.0)
    if hint.period is not None:
        period_steps = max(1, round(hint.period / config.dt))
        warmup = max(period_steps, config.tau_steps) + int(math.ceil(events * period_steps))
        chunk = period_steps * max(1, math.ceil(200 / period_steps))
        return warmup, chunk
    if hint.mean_gap is not None:
        mean_steps = hint.mean_gap / config.dt
        warmup = int(math.ceil(events * mean_steps)) + 2 * config.tau_steps
        chunk = int(math.ceil(4 * mean_steps))
        return warmup, chunk
    chunk = 1000
    frame = channel_class(config.mac)(config).schedule_period or 100 * config.tau_steps
    return max(10 * frame, chunk), chunk


def schedule_measures_warmup(hint: ScheduleHint | None) -> bool:
    """Whether :func:`evaluate_on_grid` (left to choose its warm-up) measures it for ``hint``: for a rule with a
    known timing (a period or a mean gap). It warms up for :func:`run_schedule`'s steps, then on, one mean gap
    at a time, until at most :data:`WARMUP_UNFORGOTTEN` of the copies have not yet delivered a packet started
    τ or more after the start (at most :data:`MEASURED_WARMUP_MAX_GAPS` gaps, with a warning): the rule's
    tolerance, counted instead of predicted, so that it holds for any law of the gaps and where no formula
    gives the loss probability (carrier sense, CSMA). A run without a hint (a learned policy) keeps the
    generic warm-up."""
    return hint is not None and (hint.period is not None or hint.mean_gap is not None)


class _StartMemory:
    """Which copies still remember the start: no packet started τ or more after it delivered yet."""

    def __init__(self, config: ConsensusConfig, n_copies: int) -> None:
        # a packet delivered at the end of step k (counted from 1) started at step k − τ/dt + 1
        self._from_step = 2 * config.tau_steps - 1
        self._steps = 0
        self.forgotten = np.zeros(n_copies, dtype=bool)

    def update(self, result: StepResult) -> None:
        """Take one warm-up step's result."""
        self._steps += 1
        if self._steps > self._from_step:
            self.forgotten |= result.deliveries > 0

    @property
    def remembering(self) -> float:
        """Fraction of the copies that have not forgotten the start."""
        return 1.0 - float(self.forgotten.mean())


@dataclass(frozen=True)
class Drift:
    """The drift check's numbers: the second half of the measured window against the first."""

    ratio: float
    """Cost of the second half over the first (about 1 when stationary)."""
    z: float
    """Mean per-copy difference of the halves' costs over its standard error between copies."""
    detected: bool
    """``|z| > DRIFT_Z`` and ``|ratio − 1| > DRIFT_MIN_CHANGE``."""


def drift_statistic(first: np.ndarray, second: np.ndarray) -> Drift:
    """Compare the per-copy cost rates of the first and the second half of a measured window.

    The copies are independent, so under stationarity the per-copy differences ``second − first`` have mean 0
    and their mean over R copies divided by its standard error between copies is about standard normal (a t
    with R − 1 degrees of freedom; the halves' correlation inside a copy is in that spread). :data:`DRIFT_Z` = 5
    keeps false alarms below 1e-6 for normal, below about 2e-4 at the fewest copies checked
    (:data:`DRIFT_MIN_COPIES`, t with 15 degrees of freedom); :data:`DRIFT_MIN_CHANGE` asks, besides, for a
    change that matters (the usual target, ±1 % at 95 %), so that a residual warm-up transient of the order of
    the warm-up rule's 1e-3 in a very long, very precise run is not called drift. A system whose disagreement
    grows without bound has a second half several times the first.

    :param first: (R,) per-copy cost rates of the first half (any common normalisation)
    :param second: (R,) the same for the second half
    :return: the ratio, the z-score and the verdict (``ratio`` is NaN where the first half costs nothing)
    """
    first, second = np.asarray(first, dtype=float), np.asarray(second, dtype=float)
    if first.shape != second.shape or first.ndim != 1 or first.size < 2:
        raise ValueError(f"first and second must be (R,) arrays of the same length R >= 2, got {first.shape} "
                         f"and {second.shape}")
    base = float(first.mean())
    ratio = float(second.mean()) / base if base > 0 else math.nan
    diff = second - first
    spread = float(diff.std(ddof=1)) / math.sqrt(diff.size)
    mean = float(diff.mean())
    z = mean / spread if spread > 0 else (0.0 if mean == 0 else math.copysign(math.inf, mean))
    detected = bool(abs(z) > DRIFT_Z and abs(ratio - 1.0) > DRIFT_MIN_CHANGE)
    return Drift(ratio, z, detected)


class _DriftCheck:
    """Per-copy plain step costs of the measured window in :data:`_DRIFT_BLOCKS` blocks of equal length (merged
    pairwise as the run grows), for :func:`drift_statistic` of its two halves."""

    def __init__(self, n_copies: int) -> None:
        self._size = 1  # steps per block
        self._blocks: list[np.ndarray] = []
        self._current = np.zeros(n_copies)
        self._in_current = 0

    def step(self, cost: np.ndarray) -> None:
        """Add one measured step's (R,) costs."""
        self._current += cost
        self._in_current += 1
        if self._in_current == self._size:
            self._blocks.append(self._current)
            self._current, self._in_current = np.zeros_like(self._current), 0
            if len(self._blocks) == _DRIFT_BLOCKS:
                self._blocks = [a + b for a, b in zip(self._blocks[::2], self._blocks[1::2])]
                self._size *= 2

    def result(self) -> Drift | None:
        """The halves compared (the steps of an unfinished last block left out), or ``None`` where the check does
        not apply (fewer than :data:`DRIFT_MIN_COPIES` copies, or fewer than two blocks)."""
        n_copies = self._current.size
        if n_copies < DRIFT_MIN_COPIES or len(self._blocks) < 2:
            return None
        half = len(self._blocks) // 2
        first = np.sum(self._blocks[:half], axis=0) / half
        second = np.sum(self._blocks[half:], axis=0) / (len(self._blocks) - half)
        return drift_statistic(first, second)


def _decider(policy: BatchedPolicy, core: ConsensusCore) -> Callable[[np.ndarray], np.ndarray]:
    """``policy.act`` as :func:`evaluate` calls it: ``act(obs, state)`` with ``state`` the true states ``x``
    ``(R, N)`` of every copy for a policy that declares ``observes_state`` (a centralised reference such as
    :class:`cnet_env.policies.CentralizedScheduler`, not a decentralised trigger), ``None`` for any other."""
    observes_state = policy.observes_state
    return lambda obs: policy.act(obs, core.x if observes_state else None)


@dataclass
class EvaluationResult:
    """Outcome of :func:`evaluate`; costs are time averages after the warm-up."""

    normalized_cost: float
    """J / (τ N (N−1)), mean over copies, from ``estimator``."""
    stderr: float
    """Standard error of ``normalized_cost`` (standard deviation between copies / √R)."""
    estimator: str
    """How the step costs were averaged (:data:`cnet_env.estimators.ESTIMATORS`)."""
    normalized_cost_plain: float
    """The plain time average of the same run (equal to ``normalized_cost`` for ``plain``)."""
    stderr_plain: float
    """Its standard error."""
    cost: float
    """J, the time-averaged ∫ xᵀLx per unit time."""
    load: float
    """Achieved network load: transmissions started per unit time × τ."""
    attempt_load: float
    """Requests (actions = 1) per unit time × τ (differs from ``load`` on TDMA and slotted ALOHA)."""
    loss_rate: float
    """Fraction of the packets that came due and were lost."""
    collision_rate: float
    """Fraction of the packets that came due and were lost by collision (on a general graph, where collisions
    are counted per reception: fraction of the receptions that came due and were lost by interference)."""
    n_copies: int
    steps: int
    """Steps per copy after the warm-up."""
    sim_time: float
    """Simulated time per copy after the warm-up."""
    wall_time: float
    """Seconds spent."""
    stderr_statistical: float = math.nan
    """The Monte Carlo part of ``stderr`` (equal to it on the grid)."""
    discretization_error: float = 0.0
    """Estimated error left by the extrapolation to dt → 0 (0 for a grid answer, and where the grid is exact; for
    an ``"event"`` answer, which has no grid, the bound on its tables' interpolation error)."""
    time_model: str = "grid"
    """``"grid"``: the system on its decision grid (a learned policy, or ``grid=True``); ``"exact"``: a rule whose
    events all fall on the grid, so the grid answer is the continuous-time one; ``"event"``: the continuous-time
    system simulated event by event, no grid (:mod:`cnet_env.continuous`); ``"extrapolated"``: the limit
    dt → 0 from three grids (:func:`extrapolate_levels`)."""
    events: int = 0
    """Gaps between transmission starts measured per copy by an ``"event"`` answer (0 otherwise; ``steps`` is 0
    there)."""
    levels: list[dict[str, Any]] = field(default_factory=list)
    """The grid answers behind an extrapolated one: ``dt``, ``normalized_cost``, ``stderr``, ``load``,
    ``steps`` per level, finest first."""
    warmup_steps: int = 0
    """Steps per copy discarded before the measured window (measured or by the rule, :func:`run_schedule`; the
    finest grid's for an extrapolated answer; 0 for an ``"event"`` answer)."""
    drift: float | None = None
    """The drift check (:func:`drift_statistic`): cost of the second half of the measured window over the first
    (``None`` where not checked: an ``"event"`` answer, a renewal process stationary by construction; fewer than
    :data:`DRIFT_MIN_COPIES` copies; a window of one block)."""
    drift_z: float | None = None
    """Its z-score between copies (an extrapolated answer: the grid with the largest ``|z|``)."""
    drift_detected: bool | None = None
    """``True``: the run is not stationary (its disagreement grows, or its warm-up was too short), and a warning
    said so; the cost then describes this window only."""
    reception_loss_rate: float = math.nan
    """Fraction of the receptions (packet, receiver) that came due and were missed: a grid answer's count (equal to
    ``loss_rate`` on the complete graph, where a packet's receptions share its fate); NaN for the other answers."""

    def as_dict(self) -> dict[str, Any]:
        """The result as a plain dict for JSON: non-finite numbers (a rate with nothing counted) become ``None``."""
        return {key: None if isinstance(value, float) and not math.isfinite(value) else value
                for key, value in asdict(self).items()}


def evaluate(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    grid: bool = False,
    **kwargs: Any,
) -> EvaluationResult:
    """Score ``policy`` on ``config``: the paper's continuous-time answer by default, or the grid system's.

    * ``grid=True``, or a policy without a continuous-time meaning (one that declares no ``time_model``, e.g. a
      learned policy, which *is* defined on its grid): the time average on the decision grid ``config.dt``
      (:func:`evaluate_on_grid`); ``discretization_error`` is 0 by definition.
    * A rule whose every event falls on the grid (``time_model == "exact"``, e.g. time-triggered sending on a
      channel without random backoff): the grid answer *is* the continuous-time one.
    * A renewing rule (``time_model == "event"``: the threshold trigger :class:`cnet_env.policies.EventTriggered`,
      random sending :class:`cnet_env.policies.RandomTrigger`) on ``aloha``, ``bernoulli`` or ``ideal`` on the
      complete graph: the continuous-time system simulated event by event (:func:`cnet_env.continuous.simulate`:
      exact gaps, the channel on continuous start times, the state between events integrated given them);
      ``config.dt`` plays no part. ``max_steps`` caps the simulated
      time per copy at ``max_steps·dt``: each copy stops with the gap in progress then (whole gaps keep the
      estimate unbiased);
      ``discretization_error`` is the bound on the tables' interpolation error
      (:data:`cnet_env.continuous.TABLE_RTOL`). Where packets are almost never delivered the run stops with a
      :class:`cnet_env.continuous.DrainBudgetError` naming what to change (see :func:`~cnet_env.continuous.simulate`).
    * Otherwise (``time_model == "extrapolate"``: ET-CS; ET and random sending on the other channels or on a
      general graph; or any rule on a channel whose own timing is drawn in steps): the limit dt → 0 with τ and the policy's parameters fixed, by Richardson
      extrapolation over independent runs on grids h, 2h, 4h (:func:`level_configs`, :func:`extrapolate_levels`).
      ``stderr`` then covers the Monte Carlo error and the estimated remaining discretisation error.

    :param policy: the triggering policy
    :param config: the system; its ``max_cycles`` is ignored (the evaluation is one long run)
    :param grid: keep the fixed-grid answer
    :param kwargs: as :func:`evaluate_on_grid` (``n_copies``, ``seed``, ``target_rel_stderr``, ``max_steps``,
        ``progress``, ``variance_reduction``, ``schedule``, ...); ``target_rel_stderr`` is on the total error
    :return: the evaluation result
    """
    policy = as_policy(policy)
    mode = "grid" if grid else continuous_mode(policy, config)
    if mode == "event":
        return _evaluate_event(policy, config, **kwargs)
    if mode != "extrapolated":
        result = evaluate_on_grid(policy, config, **kwargs)
        result.time_model = mode
        return result
    return _evaluate_extrapolated(policy, config, **kwargs)


def continuous_mode(policy: BatchedPolicy | Any, config: ConsensusConfig) -> str:
    """How :func:`evaluate` answers for ``policy`` on ``config`` by default: ``"grid"``, ``"exact"``, ``"event"``
    or ``"extrapolated"`` (see :func:`evaluate`). A policy states its ``time_model`` (``"exact"``, ``"event"`` or
    ``"extrapolate"``); the channel's ``grid_timing`` (its own delays drawn in steps) makes ``"exact"``
    extrapolated; ``"event"`` holds where :func:`cnet_env.continuous.supports` says so (declared in the policy's
    own class, with a gap law, on a channel of :func:`cnet_env.continuous.event_channels` on the complete graph),
    and is extrapolated elsewhere."""
    policy = as_policy(policy)
    declared = policy.time_model
    if declared is None:
        return "grid"
    if declared == "event":
        return "event" if continuous.supports(policy, config) else "extrapolated"
    if declared == "exact" and not channel_class(config.mac).grid_timing:
        return "exact"
    return "extrapolated"


#: Ratios of the three grids of an extrapolated answer to the finest one.
LEVEL_RATIOS: tuple[int, ...] = (1, 2, 4)


def level_configs(policy: BatchedPolicy, config: ConsensusConfig) -> list[ConsensusConfig]:
    """The three systems of an extrapolated answer, finest first: ``config`` and the same system on grids 2·dt and
    4·dt if τ, the slot, the backoff and the policy's own times are whole steps there; else ``config.dt``
    becomes the coarsest grid and the others refine it (dt/2, dt/4: always possible, but 7× the steps).

    :raises ValueError: where neither works (a policy time that is not a whole number of steps of dt/4)
    """
    def system(dt: float) -> ConsensusConfig | None:
        try:
            candidate = dataclasses.replace(config, dt=dt)
            policy.reset(candidate, 1, 0)  # validates the policy's own times on this grid
        except ValueError:
            return None
        return candidate

    for ratios in ((1, 2, 4), (0.25, 0.5, 1)):
        levels = [system(config.dt * ratio) for ratio in ratios]
        if all(level is not None for level in levels):
            return sorted(levels, key=lambda c: c.dt)  # type: ignore[arg-type, return-value]
    raise ValueError(
        f"no three grids dt, 2dt, 4dt or dt/4, dt/2, dt carry this system (tau={config.tau!r}, dt={config.dt!r})"
        " and the policy's times as whole steps; pass grid=True for the fixed-grid answer"
    )


#: Weights of the first-order Richardson extrapolation J(h) = J₀ + a·h + O(h²) on grids h, 2h, 4h: the answer.
RICHARDSON_1 = np.array([2.0, -1.0, 0.0])
#: Weights of the second-order one (J₀ + O(h³)); its distance to the first-order one estimates the latter's error.
RICHARDSON_2 = np.array([8.0, -6.0, 1.0]) / 3.0


def extrapolate_levels(values: np.ndarray, stderrs: np.ndarray) -> tuple[float, float, float]:
    """The limit dt → 0 from independent grid answers on h, 2h, 4h (finest first).

    With J(h) = J₀ + a·h + b·h² + O(h³) (the bridge-corrected trigger fires O(dt) late; pure ALOHA's collision
    window and CSMA's backoff are quantised by dt), the first-order extrapolation ``2J(h) − J(2h)`` is
    J₀ − 2b·h² + O(h³), and the second-order one ``(8J(h) − 6J(2h) + J(4h))/3`` is J₀ + O(h³). The answer is the
    first-order one; its remaining error is estimated by its distance to the second-order one,
    ``|2J(h) − 3J(2h) + J(4h)|/3`` (the usual estimate from successive extrapolations; it carries the runs'
    noise too, which only makes it larger on average). The runs are independent, so the statistical error is
    ``√Σ wᵢ²·seᵢ²`` with the first-order weights (2, −1).

    :param values: the three grid answers, finest first
    :param stderrs: their standard errors
    :return: ``(extrapolated value, statistical standard error, discretisation error estimate)``
    """
    values, stderrs = np.asarray(values, float), np.asarray(stderrs, float)
    value = float(RICHARDSON_1 @ values)
    statistical = float(np.sqrt((RICHARDSON_1**2) @ (stderrs**2)))
    discretization = abs(float(RICHARDSON_2 @ values) - value)
    return value, statistical, discretization


def _evaluate_extrapolated(policy: BatchedPolicy, config: ConsensusConfig, **kwargs: Any) -> EvaluationResult:
    started_at = time.perf_counter()
    configs = level_configs(policy, config)
    target = kwargs.pop("target_rel_stderr", 0.005)
    seeds = seed_sequence(kwargs.pop("seed", 0)).spawn(len(configs))
    schedule = kwargs.pop("schedule", None)
    for key in ("warmup_steps", "chunk_steps", "min_steps"):
        if kwargs.get(key) is not None:
            raise ValueError(f"{key} is per grid: pass it with grid=True, or leave it to the schedule")
    # each grid's share of the statistical error: equal relative errors meet the target through the weights
    # (2, −1); the coarsest grid, which only enters the error estimate, is the cheapest and gets the same (the
    # discretisation error, not known in advance, comes on top)
    level_target = target / float(np.sqrt((RICHARDSON_1**2).sum()))
    results = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for level, seed in zip(configs, seeds):
            results.append(evaluate_on_grid(policy, level, seed=seed, target_rel_stderr=level_target,
                                            schedule=schedule, **kwargs))
    for caught_warning in caught:
        # a grid's own missed target is summed up in the total below (not a policy that never sent); anything else
        # is passed on as it came
        text = str(caught_warning.message)
        missed = (issubclass(caught_warning.category, RuntimeWarning) and _MISSED_TARGET in text
                  and _NEVER_SENDS not in text)
        if not missed:
            warnings.warn_explicit(caught_warning.message, caught_warning.category, caught_warning.filename,
                                   caught_warning.lineno)

    def combine(name: str) -> float:
        return float(RICHARDSON_1 @ np.array([getattr(r, name) for r in results], dtype=float))

    value, statistical, discretization = extrapolate_levels(
        np.array([r.normalized_cost for r in results]), np.array([r.stderr for r in results]))
    plain, plain_se, _ = extrapolate_levels(
        np.array([r.normalized_cost_plain for r in results]), np.array([r.stderr_plain for r in results]))
    total = math.hypot(statistical, discretization)
    if not total <= target * value:
        warnings.warn(
            f"evaluate: the continuous-time answer {value:.5g} has a relative error {total / value:.3g} "
            f"(statistical {statistical / value:.3g}, discretisation {discretization / value:.3g}) above the target "
            f"{target:g}; a finer dt lowers the discretisation part, max_steps or n_copies the statistical one",
            RuntimeWarning,
            stacklevel=3,
        )
    fine = results[0]
    # the drift check per grid: flagged where any grid was; its numbers from the grid with the largest |z|
    worst = max((r for r in results if r.drift_z is not None), key=lambda r: abs(r.drift_z or 0.0), default=None)
    return EvaluationResult(
        normalized_cost=value,
        stderr=total,
        estimator=fine.estimator,
        normalized_cost_plain=plain,
        stderr_plain=plain_se,
        cost=value * cost_normalization(config),
        load=combine("load"),
        attempt_load=combine("attempt_load"),
        loss_rate=combine("loss_rate"),
        collision_rate=combine("collision_rate"),
        n_copies=fine.n_copies,
        steps=fine.steps,
        sim_time=fine.sim_time,
        wall_time=time.perf_counter() - started_at,
        stderr_statistical=statistical,
        discretization_error=discretization,
        time_model="extrapolated",
        levels=[{"dt": c.dt, "normalized_cost": r.normalized_cost, "stderr": r.stderr, "load": r.load,
                 "steps": r.steps} for c, r in zip(configs, results)],
        warmup_steps=fine.warmup_steps,
        drift=None if worst is None else worst.drift,
        drift_z=None if worst is None else worst.drift_z,
        drift_detected=None if worst is None else any(bool(r.drift_detected) for r in results),
    )


def quiet_window(n_copies: int, max_steps: int) -> int:
    """Measured steps without a single transmission start, in any copy, after which a grid run stops early.

    ``⌈30·max_steps/n_copies⌉`` (at most ``max_steps``): no start in ``n_copies`` × that many copy-steps bounds a
    policy's start probability per copy-step below 3/(30·max_steps) (95 % upper bound), so the whole run would
    see fewer than 0.1 starts per copy on average: a policy that (almost) never sends, whose cost grows without
    bound, is told so in seconds instead of being run to ``max_steps`` (a learned policy that learnt to stay
    silent took minutes).

    :param n_copies: copies of the run
    :param max_steps: its cap on the measured steps per copy
    :return: the window in steps
    """
    return int(min(max_steps, max(1, math.ceil(_QUIET_FACTOR * max_steps / n_copies))))


def _evaluate_event(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    n_copies: int = 128,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    max_steps: int = 1_000_000,
    progress: bool | Callable[[int], None] | None = None,
    variance_reduction: str = "auto",
    schedule: ScheduleHint | None = None,
    **grid_only: Any,
) -> EvaluationResult:
    """:func:`evaluate`'s continuous-time answer by :func:`cnet_env.continuous.simulate` (``progress`` and
    ``schedule`` concern grid runs and are not needed: such a run takes well under a second)."""
    for key, value in grid_only.items():
        if value is not None:
            raise ValueError(f"{key} is a grid setting: pass it with grid=True (the event-by-event answer has no "
                             "steps)")
    if variance_reduction != "auto":
        raise ValueError(
            f"variance_reduction={variance_reduction!r} chooses a grid estimator; the event-by-event answer has "
            "its own (cnet_env.continuous): pass grid=True to average a grid run that way")
    _check_run(config, n_copies, max_steps, target_rel_stderr)
    law = continuous.gap_law_of(policy)
    assert law is not None  # continuous_mode checked it
    run = continuous.simulate(
        law, config.n_agents, config.tau, config.mac, loss_prob=config.loss_prob, n_copies=int(n_copies),
        rng=np.random.default_rng(seed_sequence(seed)), target_rel_stderr=target_rel_stderr,
        max_time=max_steps * config.dt,
    )
    table = continuous.TABLE_RTOL * run.normalized_cost
    total = math.hypot(run.stderr, table)
    if not total <= target_rel_stderr * run.normalized_cost:
        warnings.warn(
            f"evaluate: the target relative standard error {target_rel_stderr:g} {_MISSED_TARGET} "
            f"max_steps·dt = {max_steps * config.dt:g} of simulated time per copy (reached "
            f"{total / run.normalized_cost:.3g}, load {run.load:.3g}); raise max_steps or n_copies, or accept "
            "the larger error",
            RuntimeWarning,
            stacklevel=3,
        )
    norm = cost_normalization(config)
    return EvaluationResult(
        normalized_cost=run.normalized_cost,
        stderr=total,
        estimator="event",
        normalized_cost_plain=run.normalized_cost,
        stderr_plain=run.stderr,
        cost=run.normalized_cost * norm,
        load=run.load,
        attempt_load=run.load,
        loss_rate=run.loss_rate,
        collision_rate=run.loss_rate if channel_class(config.mac).collides else 0.0,
        n_copies=run.n_copies,
        steps=0,
        sim_time=run.sim_time,
        wall_time=run.wall_time,
        stderr_statistical=run.stderr,
        discretization_error=table,
        time_model="event",
        events=run.gaps,
    )


def _check_run(config: ConsensusConfig, n_copies: Any, max_steps: Any, target_rel_stderr: Any) -> None:
    """The argument checks every evaluation shares (errors name the parameter and its range)."""
    if not isinstance(config, ConsensusConfig):
        raise TypeError(f"config must be a ConsensusConfig, got {type(config).__name__}")
    if isinstance(n_copies, bool) or not isinstance(n_copies, (int, np.integer)):
        raise TypeError(f"n_copies must be an int, got {type(n_copies).__name__}")
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"max_steps must be an integer >= 1, got {max_steps!r}")
    if n_copies < 2:
        raise ValueError(f"n_copies must be >= 2 to estimate a standard error, got {n_copies}")
    if not target_rel_stderr > 0:
        raise ValueError(f"target_rel_stderr must be > 0, got {target_rel_stderr}")


def evaluate_on_grid(
    policy: BatchedPolicy,
    config: ConsensusConfig,
    *,
    n_copies: int = 128,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    chunk_steps: int | None = None,
    warmup_steps: int | None = None,
    max_steps: int = 1_000_000,
    min_steps: int | None = None,
    progress: bool | Callable[[int], None] | None = None,
    variance_reduction: str = "auto",
    schedule: ScheduleHint | None = None,
) -> EvaluationResult:
    """Simulate ``policy`` on its decision grid, ``n_copies`` copies, until the normalised cost is known to
    ``target_rel_stderr``.

    :param policy: the triggering policy
    :param config: the system; its ``max_cycles`` is ignored (the evaluation is one long run)
    :param n_copies: independent copies (the standard error is estimated between them; use >= 32)
    :param seed: seed of the simulator (the policy gets an independent child of it)
    :param target_rel_stderr: stop once stderr <= target × normalised cost
    :param chunk_steps: steps between checks of the stopping rule (default: :func:`run_schedule`)
    :param warmup_steps: steps discarded first, exactly (default: :func:`run_schedule`'s, extended as measured
        for a ``schedule`` with a period or a mean gap, :func:`schedule_measures_warmup`)
    :param max_steps: stop after exactly this many measured steps per copy if the target is not reached first
        (a warning says so); earlier, with a warning, where no copy started a transmission for
        :func:`quiet_window` steps (a policy that never sends)
    :param min_steps: run at least this many steps (default: one chunk)
    :param progress: ``True``: a progress bar on stderr once the run looks longer than
        :data:`PROGRESS_AFTER_SECONDS`; a callable: called with the number of steps done after each chunk
    :param variance_reduction: how to average the run (:mod:`cnet_env.estimators`): ``"plain"``;
        ``"symmetrized"`` (needs a policy contract with ``noise_sign_invariant``); ``"symmetrized+controls"``
        (also needs ``renews_at_starts`` and a channel that admits every request at once); ``"auto"``: the
        most reduced one the policy and channel allow (plain for a policy that declares nothing, e.g. a learned
        one)
    :param schedule: what is known of the policy's timing, for the default warm-up and chunk
        (:func:`run_schedule`)
    :return: the evaluation result; its ``drift`` fields compare the two halves of the measured window
        (:func:`drift_statistic`), and a run found not stationary gets a warning
    """
    policy = as_policy(policy)
    _check_run(config, n_copies, max_steps, target_rel_stderr)
    estimator = choose_estimator(policy, config, variance_reduction)
    quiet_limit = quiet_window(n_copies, max_steps)
    started_at = time.perf_counter()
    sim_seed, policy_seed = seed_sequence(seed).spawn(2)
    core = ConsensusCore(config, n_copies=n_copies,
                         recorders=[] if estimator == "plain" else [SymmetrizedRecorder()])
    obs = core.reset(seed=sim_seed)
    policy.reset(config, n_copies, policy_seed)
    memory = _StartMemory(config, n_copies) if warmup_steps is None and schedule_measures_warmup(schedule) else None
    default_warmup, default_chunk = run_schedule(config, schedule)
    warmup_steps = default_warmup if warmup_steps is None else warmup_steps
    chunk_steps = min(default_chunk if chunk_steps is None else chunk_steps, max_steps)
    min_steps = chunk_steps if min_steps is None else min(min_steps, max_steps)

    averager = CostEstimator(core, estimator, cost_normalization(config),
                             policy.gap_survival(config) if estimator == "symmetrized+controls" else None)
    bar = _ProgressBar(progress, max_steps, warmup_steps)
    act = _decider(policy, core)

    def warm_up(n_steps: int) -> None:
        nonlocal obs
        for _ in range(n_steps):
            result = core.step(act(obs))
            averager.warmup_step(result)
            obs = core.observe()
            if memory is not None:
                memory.update(result)

    warm_up(warmup_steps)
    if memory is not None:
        assert schedule is not None
        gap = max(1, math.ceil((schedule.period or schedule.mean_gap or 0.0) / config.dt))
        extra = 0
        while memory.remembering > WARMUP_UNFORGOTTEN and extra < MEASURED_WARMUP_MAX_GAPS * gap:
            warm_up(gap)  # whole mean gaps, so that the window does not open at one copy's delivery
            extra += gap
        warmup_steps += extra
        if memory.remembering > WARMUP_UNFORGOTTEN:
            warnings.warn(
                f"evaluate: after a warm-up of {warmup_steps} steps ({MEASURED_WARMUP_MAX_GAPS} mean gaps) "
                f"{memory.remembering:.1%} of the copies have delivered no packet sent after the start (the rule "
                f"allows {WARMUP_UNFORGOTTEN:.0%}): almost every packet is lost, and the cost measured from here "
                "may be biased low; pass warmup_steps to choose the warm-up yourself",
                RuntimeWarning,
                stacklevel=2,
            )
    drift = _DriftCheck(n_copies)

    counts = {key: np.zeros(n_copies, dtype=np.int64) for key in COUNTER_KEYS}
    steps = 0
    quiet = 0  # measured steps since the last block in which some copy started a transmission
    while True:
        block = min(chunk_steps, max_steps - steps)
        starts_before = int(counts["starts"].sum())
        for _ in range(block):
            result = core.step(act(obs))
            obs = core.observe()
            averager.step(result)
            drift.step(result.cost)
            for key, total in counts.items():
                total += getattr(result, key)
        steps += block
        quiet = quiet + block if int(counts["starts"].sum()) == starts_before else 0
        averager.end_block()
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr
        bar.update(steps, stderr / mean if mean > 0 else math.inf)
        # with controls, closing the last intervals (below) moves the error a little: stop with a margin
        margin = _DRAIN_MARGIN if estimate.estimator == "symmetrized+controls" else 1.0
        if steps >= min_steps and (stderr <= margin * target_rel_stderr * mean or steps >= max_steps):
            break
        if quiet >= quiet_limit:
            break
    bar.close()

    silent = quiet >= quiet_limit
    if silent:
        averager.drop_controls()  # no interval would close: no drain
    if averager.draining:
        # close the intervals that started inside the window (the controls need their lengths); a rule with
        # renews_at_starts starts again within a few mean intervals, the cap is only a guard
        for _ in range(max(100 * chunk_steps, 100_000)):
            averager.drain_step(core.step(act(obs)))
            obs = core.observe()
            if not averager.draining:
                break
        else:
            averager.drop_controls()  # some copy stopped sending: its interval's length is unknown
        averager.finish()
        estimate = averager.estimate()
        mean, stderr = estimate.mean, estimate.stderr

    if silent or not stderr <= target_rel_stderr * mean:
        where = (f"max_steps={max_steps} steps per copy" if steps >= max_steps else
                 f"{steps} steps per copy (the stopping rule met it; closing the last inter-event intervals "
                 "moved the estimate)")
        advice = "raise max_steps or n_copies, or accept the larger error"
        if silent:  # said whether or not the error target was met: the cost of such a run grows without bound
            where = ((f"max_steps={max_steps} steps per copy" if steps >= max_steps else
                      f"{steps} steps per copy, where the run stopped early (max_steps={max_steps})")
                     + f": no copy started a transmission in the last {quiet} steps ({quiet * config.dt:g} time "
                     f"units in each of {n_copies} copies), so the policy {_NEVER_SENDS}")
            advice = "its cost grows without bound: the numbers describe this window only"
        warnings.warn(
            f"evaluate: the target relative standard error {target_rel_stderr:g} {_MISSED_TARGET} {where} (reached "
            f"{stderr / mean if mean > 0 else math.inf:.3g}, load "
            f"{counts['starts'].sum() / (n_copies * steps * config.dt) * config.tau:.3g}); {advice}",
            RuntimeWarning,
            stacklevel=2,
        )
    checked = drift.result()
    if checked is not None and checked.detected:
        warnings.warn(_drift_message(checked, mean, steps), RuntimeWarning, stacklevel=2)
    sim_time = steps * config.dt
    due = counts["deliveries"].sum() + counts["losses"].sum()
    receptions_due = counts["receptions"].sum() + counts["missed_receptions"].sum()
    return EvaluationResult(
        normalized_cost=mean,
        stderr=stderr,
        estimator=estimate.estimator,
        normalized_cost_plain=estimate.plain_mean,
        stderr_plain=estimate.plain_stderr,
        cost=mean * averager.norm,
        load=float(counts["starts"].sum() / (n_copies * sim_time) * config.tau),
        attempt_load=float(counts["attempts"].sum() / (n_copies * sim_time) * config.tau),
        loss_rate=float(counts["losses"].sum() / due) if due else float("nan"),
        # per packet on the complete graph, per reception where interference loses receptions
        collision_rate=config.topology.collision_rate(counts["collisions"].sum(), due, receptions_due),
        n_copies=n_copies,
        steps=steps,
        sim_time=sim_time,
        wall_time=time.perf_counter() - started_at,
        stderr_statistical=stderr,
        warmup_steps=int(warmup_steps),
        drift=None if checked is None else checked.ratio,
        drift_z=None if checked is None else checked.z,
        drift_detected=None if checked is None else checked.detected,
        reception_loss_rate=float(counts["missed_receptions"].sum() / receptions_due) if receptions_due else math.nan,
    )


def _drift_message(checked: Drift, mean: float, steps: int) -> str:
    """The warning of a run the drift check flagged."""
    return (
        f"evaluate: not stationary: the second half of the {steps} measured steps per copy costs "
        f"{checked.ratio:.3g} times the first (z = {checked.z:+.1f} between copies; a stationary system gives "
        f"|z| < {DRIFT_Z:g}): the disagreement grows without bound (e.g. receptions that copy on a rotating "
        f"schedule, docs/topologies.md) or the warm-up was too short, so the normalised cost {mean:.4g} describes "
        "this window only, not a long-run cost (drift_detected in the result)"
    )


def choose_estimator(policy: BatchedPolicy | Any, config: ConsensusConfig, variance_reduction: str = "auto") -> str:
    """The estimator :func:`evaluate` uses for ``policy`` on ``config`` (see its ``variance_reduction``).

    :raises ValueError: for an unknown name, or an estimator the policy, channel or graph does not allow
    """
    if variance_reduction not in VARIANCE_REDUCTION:
        raise ValueError(f"variance_reduction must be one of {VARIANCE_REDUCTION}, got {variance_reduction!r}")
    if not config.complete_graph:  # the reduced estimators are derived for the complete graph's group reset only
        if variance_reduction not in ("auto", "plain"):
            raise ValueError(
                f"variance_reduction={variance_reduction!r} is not valid here: the sign-symmetrised estimators are "
                f"derived for the complete graph only (mixing=1), got graph={config.graph!r}, "
                f"mixing={config.mixing!r}; use 'plain' or 'auto'"
            )
        return "plain"
    contract = contract_of(policy)
    symmetric = contract.noise_sign_invariant
    renewal = contract.renews_at_starts and channel_class(config.mac).admits_immediately
    allowed = ["plain"] + (["symmetrized"] if symmetric else []) + (["symmetrized+controls"] if symmetric and renewal else [])
    if variance_reduction == "auto":
        return allowed[-1]
    if variance_reduction not in allowed:
        immediate = tuple(name for name, cls in CHANNELS.items() if cls.admits_immediately)
        why = (
            f"{policy_name(policy)} declares no estimator_contract with noise_sign_invariant"
            if not symmetric
            else "it needs a policy whose estimator_contract has renews_at_starts, on a channel that admits "
            f"every request at once {immediate}, got {policy_name(policy)} on {config.mac!r}"
        )
        raise ValueError(f"variance_reduction={variance_reduction!r} is not valid here: {why}")
    return variance_reduction


class _ProgressBar:
    """A tqdm bar over the measured steps, shown once the run looks longer than :data:`PROGRESS_AFTER_SECONDS`."""

    def __init__(self, progress: bool | Callable[[int], None] | None, max_steps: int, warmup_steps: int) -> None:
        self._callback = progress if callable(progress) else None
        self._enabled = progress is True
        self._max_steps = max_steps
        self._started = time.perf_counter()
        self._bar: Any = None

    def update(self, steps: int, rel_stderr: float) -> None:
        if self._callback is not None:
            self._callback(steps)
        if not self._enabled:
            return
        if self._bar is None:
            elapsed = time.perf_counter() - self._started
            if elapsed * self._max_steps / max(steps, 1) < PROGRESS_AFTER_SECONDS:
                return
            from tqdm.auto import tqdm

            self._bar = tqdm(total=self._max_steps, unit="step", desc="evaluate", file=sys.stderr, leave=False)
        self._bar.n = steps
        self._bar.set_postfix_str(f"rel. stderr {rel_stderr:.2%}", refresh=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
