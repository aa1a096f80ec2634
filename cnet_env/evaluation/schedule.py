"""When an evaluation measures: the warm-up and block rule, the stopping window, the drift check.

:func:`run_schedule` (fed with what is known of the policy's timing, :class:`ScheduleHint`) gives the warm-up and
the length of the blocks of every evaluation; :func:`quiet_window` the measured steps without a start after which a
grid run stops; :func:`drift_statistic` compares the two halves of the measured window. Part of
:mod:`cnet_env.evaluation` (which re-exports these names).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import StepResult

#: A grid run stops early once no copy has started a transmission for ``_QUIET_FACTOR·max_steps/n_copies`` steps
#: (:func:`quiet_window`): a policy that (almost) never sends.
_QUIET_FACTOR = 30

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
    return config.topology.cost_normalization(config.tau)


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
    frame = config.channel(config).schedule_period or 100 * config.tau_steps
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


class StartMemory:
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


class DriftCheck:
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
                self._blocks = [a + b for a, b in zip(self._blocks[::2], self._blocks[1::2], strict=True)]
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


def drift_message(checked: Drift, mean: float, steps: int) -> str:
    """The warning of a run the drift check flagged."""
    return (
        f"evaluate: not stationary: the second half of the {steps} measured steps per copy costs "
        f"{checked.ratio:.3g} times the first (z = {checked.z:+.1f} between copies; a stationary system gives "
        f"|z| < {DRIFT_Z:g}): the disagreement grows without bound (e.g. receptions that copy on a rotating "
        f"schedule, docs/topologies.md) or the warm-up was too short, so the normalised cost {mean:.4g} describes "
        "this window only, not a long-run cost (drift_detected in the result)"
    )
