"""ET with carrier sense (:class:`cnet_env.policies.EventTriggeredCarrierSense`) in continuous time, simulated
event by event: no decision grid, no extrapolation.

The grid rule, its limit dt → 0 and the method are docs/continuous-time.md, "ET with carrier sense, event by event".
In short: a start at s restarts every e and holds the channel on [s, s + τ); the agents whose |eᵢ| reaches Δ
inside it are pending (M ~ Binomial(N, 1 − S(τ))); when the channel frees they draw backoffs uniform on [0, W],
and the next start is the first backoff's end or the first exit of the others, never two at once, so the gaps
T = τ + G are i.i.d. (:class:`CarrierSenseGaps`: M by inversion, the exit after τ on
:class:`~cnet_env.evaluation.continuous.ExitTimeLaw`'s table, the state at the gap's end in conditional mean
given (M, G, who sent), on :class:`StayTable` where a backoff ends it). The rest is
:func:`cnet_env.evaluation.continuous.simulate`'s. With a window of 0 the M pending agents start together
(:func:`together_delivered` gives the channel's verdict on the group; ``load`` and ``loss_rate`` count packets).
:func:`cost_exact` is the exact cost by the renewal-reward theorem (docs/theory-notes.md); the simulation does not
use it.
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cnet_env.evaluation import continuous
from cnet_env.evaluation.continuous_slotted import SlotTable
from cnet_env.sim.channels import Channel
from cnet_env.sim.config import ConsensusConfig

# −log S(u) = 1e-40 at u ≈ 0.0054: below it mⱼ/S equal the free moments (u, 3u²) to ~1e-38 relative
_X_LOW, _X_HIGH = math.log(1e-40), math.log(80.0)
# the largest τ/Δ² accepted (−log S ≈ 59 there): the exit table runs to −log S = 80, and a gap must fit after τ
_MAX_SLOT = 48.0
#: knots of :class:`StayTable`
_STAY_KNOTS = 2048
# composite Gauss–Legendre for cost_exact: panels × nodes per panel
_PANELS, _NODES = 32, 16


@dataclass(frozen=True)
class CarrierSenseExit:
    """The continuous-time description of ET with carrier sense: the threshold Δ and the backoff window W
    (``None``: τ, the rule's default). Bound to a τ by :meth:`gaps` (module docstring)."""

    delta: float
    backoff: float | None = None

    def __post_init__(self) -> None:
        continuous.ThresholdExit(self.delta)  # the same check of Δ
        if self.backoff is not None and (isinstance(self.backoff, bool) or not (
                isinstance(self.backoff, numbers.Real) and 0.0 <= self.backoff < math.inf)):
            raise ValueError(f"backoff must be a finite number >= 0 or None (tau), got {self.backoff!r}")

    def window(self, tau: float) -> float:
        """W for transmission time ``tau``."""
        return float(tau if self.backoff is None else self.backoff)

    def gaps(self, tau: float) -> CarrierSenseGaps:
        """The law of the gaps between starts for transmission time ``tau`` (a
        :class:`~cnet_env.evaluation.continuous.GapLaw`)."""
        return CarrierSenseGaps(float(self.delta), self.window(tau), float(tau))


@functools.lru_cache(maxsize=64)
def _busy_period(slot: float) -> tuple[float, float, float]:
    """``(−log S(τ), a₂, a₄)`` at τ = ``slot`` (Δ = 1): the survival of the busy period and the moments at its end
    of an agent that exited in it."""
    table = SlotTable(slot)
    table.cover(0.0)
    return float(table.neg_log_survival[1]), float(table.exit_square[1]), float(table.exit_quartic[1])


@functools.lru_cache(maxsize=64)
def _freed_moments(slot: float) -> tuple[float, float]:
    """``(m₂/S, m₄/S)`` at τ = ``slot`` (Δ = 1): the moments, as the channel frees, of an agent that stayed inside."""
    s, m2, m4 = continuous.killed_moments(np.array([slot]))
    return float(m2[0] / s[0]), float(m4[0] / s[0])


@functools.lru_cache(maxsize=64)
def _binomial_cdf(n_agents: int, neg_log_survival: float) -> np.ndarray:
    """P(M <= m) for m = 0…N − 1 of M ~ Binomial(N, 1 − e^(−``neg_log_survival``)), summed from the exact terms."""
    from scipy import stats

    return np.cumsum(stats.binom.pmf(np.arange(n_agents), n_agents, -math.expm1(-neg_log_survival)))


class StayTable:
    """m₂/S and m₄/S (the moments of an agent that survived to u, Δ = 1) for u in [τ, τ + W]: the gap's end when a
    backoff ends it. A cubic Hermite table on :data:`_STAY_KNOTS` uniform knots with the exact derivatives
    (F' = 1 − h + F·h, G' = 6F − h + G·h, h the exit hazard: Dynkin, as in
    :class:`~cnet_env.evaluation.continuous.ExitTimeLaw`); its relative error is below
    :data:`~cnet_env.evaluation.continuous.TABLE_RTOL` (checked by the tests at every midpoint).

    :param slot: τ/Δ²
    :param window: W/Δ² > 0
    """

    def __init__(self, slot: float, window: float) -> None:
        # beyond τ + 400 an agent inside has survived with probability below e^−490 (and S underflows from ~560 on):
        # the table stops there and holds its last value
        u = slot + np.linspace(0.0, min(window, 400.0), _STAY_KNOTS)
        self.u0, self.step = float(u[0]), float(u[1] - u[0])
        s, m2, m4 = continuous.killed_moments(u)
        hazard = continuous._hazard(u)
        f, g = m2 / s, m4 / s
        self.values = np.stack([f, g])
        self.slopes = np.stack([1.0 - hazard + f * hazard, 6.0 * f - hazard + g * hazard]) * self.step

    def interpolate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(m₂/S, m₄/S)`` at ``u`` in [τ, τ + W] (clipped to the table's range)."""
        t = np.clip((np.asarray(u, dtype=float) - self.u0) / self.step, 0.0, self.values.shape[1] - 1.0)
        f, g = continuous.hermite(self.values, self.slopes, t, np.minimum(t.astype(np.int64), self.values.shape[1] - 2))
        return f, g


@functools.lru_cache(maxsize=64)
def stay_table(slot: float, window: float) -> StayTable:
    """The :class:`StayTable` of τ/Δ² = ``slot`` and W/Δ² = ``window`` (built on first use)."""
    return StayTable(slot, window)


@dataclass(frozen=True)
class CarrierSenseGaps:
    """The gaps between starts of ET with carrier sense (threshold ``delta``, backoff window ``backoff`` > 0,
    transmission time ``tau``) and the state at their ends, in conditional mean (module docstring)."""

    delta: float
    backoff: float
    tau: float

    def __post_init__(self) -> None:
        if not (isinstance(self.backoff, float) and 0.0 <= self.backoff < math.inf):
            raise ValueError(f"backoff must be a float in [0, inf), got {self.backoff!r}")
        slot = self.tau / self.delta**2
        if not 0.0 < slot <= _MAX_SLOT:
            raise ValueError(f"tau/delta**2 must be in (0, {_MAX_SLOT:g}] (an agent must be able to stay inside the "
                             f"threshold for the busy period), got tau={self.tau!r}, delta={self.delta!r}")

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(T, E[Σeᵢ(T)² | M, G, sender], E[Σeᵢ(T)⁴ | M, G, sender]/6)`` of ``shape`` i.i.d. gaps (a window > 0:
        one packet starts at each gap's end; :meth:`draw_starts` for any window)."""
        if self.backoff == 0.0:
            raise ValueError("a window of 0 starts several packets at once: draw them with draw_starts")
        gaps, _, _, piece, quartic = self._draw(rng, shape, n_agents)
        return gaps, piece, quartic

    def draw_starts(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(T, C, E[Σeᵢ(T)² | M, G, sender], E[Σeᵢ(T)⁴ | M, G, sender]/6)`` of ``shape`` i.i.d. gaps, C the
        packets that start together at each gap's end (1 with a window > 0; M, or 1 for a fresh trigger, with a
        window of 0: module docstring)."""
        gaps, fresh, pending, piece, quartic = self._draw(rng, shape, n_agents)
        starts = np.where(fresh, 1, pending) if self.backoff == 0.0 else np.ones(shape, dtype=np.int64)
        return gaps, starts, piece, quartic

    def _draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(T, whether a fresh trigger ended the gap, M, E[P | …], E[Q | …]/6)``: the draws of :meth:`draw` and
        :meth:`draw_starts`."""
        d2 = self.delta * self.delta
        tau, window = self.tau / d2, self.backoff / d2
        neg_log_tau, a2, a4 = _busy_period(tau)
        # M ~ Binomial(N, q) by inversion of its distribution function: one uniform per gap
        pending = np.searchsorted(_binomial_cdf(n_agents, neg_log_tau), rng.random(shape), side="right")
        stay = n_agents - pending
        with np.errstate(divide="ignore"):
            # the first exit after τ of the agents still inside (none: never)
            w = neg_log_tau + rng.standard_exponential(shape) / stay
            u_exit, f_exit, g_exit = continuous.exit_time_law().interpolate(np.clip(np.log(w), _X_LOW, _X_HIGH))
            fresh_wait = np.where(stay > 0, np.maximum(u_exit - tau, 0.0), np.inf)
            # the first of the pending agents' backoffs (none pending: never; a window of 0: at once)
            if window > 0.0:
                backoff = np.where(pending > 0, -window * np.expm1(np.log(rng.random(shape)) / pending), np.inf)
            else:
                backoff = np.where(pending > 0, 0.0, np.inf)
        fresh = fresh_wait < backoff
        g = np.where(fresh, fresh_wait, backoff)
        f_end, g_end = f_exit.copy(), g_exit.copy()
        late = np.flatnonzero(~fresh)
        if late.size:
            if window > 0.0:
                f_late, g_late = stay_table(tau, window).interpolate(tau + np.take(g, late))
            else:
                f_late, g_late = (np.full(late.size, value) for value in _freed_moments(tau))
            f_end.ravel()[late], g_end.ravel()[late] = f_late, g_late
        sender = fresh.astype(float)  # a fresh sender sits at ±1; a backoff winner is one of the pending
        inside = stay - sender
        piece = pending * (a2 + g) + inside * f_end + sender
        quartic = pending * (a4 + 6.0 * a2 * g + 3.0 * g * g) + inside * g_end + sender
        return d2 * (tau + g), fresh, pending, d2 * piece, d2 * d2 * quartic / 6.0

    def mean_gap(self, n_agents: int) -> float:
        """E[T] (:func:`cost_exact`'s quadrature)."""
        return _exact_sums(self.delta, self.backoff, self.tau, n_agents)[0]


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config``: a rule whose own class declares
    ``time_model = "event"`` with a :class:`CarrierSenseExit`, on a channel with an event form, on the complete
    graph with the reset rule."""
    return (isinstance(continuous.gap_law_of(policy), CarrierSenseExit) and config.channel.has_event_form()
            and config.topology.group_reset)


def together_delivered(channel: type[Channel], counts: np.ndarray, tau: float, coins: np.ndarray | None
                       ) -> np.ndarray:
    """The channel's verdict on ``counts`` packets that start together on a free channel, with no other start
    within τ (a start of ET with carrier sense): whether the group is reset, i.e. one of them arrives
    (docs/model.md: packets that arrive together give the mean of their senders' states).

    :param channel: a channel class with an event form
    :param counts: packets starting together (integers >= 1, any shape)
    :param tau: τ
    :param coins: where the channel has coins (:meth:`~cnet_env.sim.channels.Channel.event_coins`), whether at
        least one packet of each group survives its coin; ``None`` where it has none
    :return: bool of the shape of ``counts``
    """
    counts = np.asarray(counts)
    # the others of a group start 0 after it: overlapping on a channel that loses overlaps
    before = np.where(counts > 1, 0.0, np.inf)
    return channel.event_delivered(before, np.full(counts.shape, np.inf), tau, coins)


def simulate(law: CarrierSenseExit, n_agents: int, tau: float, mac: str | type[Channel] = "aloha", *,
             loss_prob: float = 0.0, **options: Any) -> continuous.EventRun:
    """Simulate ET with carrier sense (``law``) on ``mac`` event by event:
    :func:`cnet_env.evaluation.continuous.simulate` with the gaps of :meth:`CarrierSenseExit.gaps` (module
    docstring). With a window of 0 several packets may start at a gap's end, so the channel's verdict is on each
    start's group (:func:`together_delivered`), and ``load`` and ``loss_rate`` count packets, as
    :func:`cnet_env.evaluation.continuous_slotted.simulate` counts a slot's.

    :param law: Δ and the backoff window
    :param n_agents: N >= 2
    :param tau: τ in :data:`~cnet_env.evaluation.continuous.TAU_RANGE`
    :param mac: a channel with an event form (its name or registered class)
    :param loss_prob: as :func:`cnet_env.evaluation.continuous.simulate`'s
    :param options: :class:`~cnet_env.evaluation.continuous.RunSettings`' fields (``rng`` required)
    :return: the run's estimates
    :raises ValueError: for an argument out of range
    """
    if not isinstance(law, CarrierSenseExit):
        raise ValueError(f"law must be a CarrierSenseExit, got {law!r}")
    continuous.check_system(n_agents, tau)
    gaps = law.gaps(tau)
    if gaps.backoff > 0.0:
        return continuous.simulate(gaps, n_agents, tau, mac, loss_prob=loss_prob, **options)
    channel = continuous.event_channel(mac, loss_prob)
    run = continuous.RunSettings(**options)
    started = time.perf_counter()
    gaps.draw_starts(np.random.default_rng(0), (1, 1), n_agents)  # builds the tables before the clock below runs
    has_coins = _has_coins(channel, loss_prob)
    survive = 1.0 - channel.independent_loss(loss_prob)
    state = continuous.CopySums(run.n_copies, run.max_time)
    packets = np.zeros(run.n_copies)
    lost = np.zeros(run.n_copies)

    def chunk(target: continuous.CopySums, rows: int, m: int, measured: bool) -> None:
        lengths, counts, piece, quartic = gaps.draw_starts(run.rng, (rows, m), n_agents)
        # the packets that open each gap: those that closed the one before (the run's own start: one packet)
        opening = np.concatenate([target.previous_count[:, None], counts[:, :-1]], axis=1)
        target.previous_count = counts[:, -1].copy()
        arrived = run.rng.binomial(opening, survive) if has_coins else opening  # each packet's own coin
        delivered = together_delivered(channel, opening, tau, arrived > 0 if has_coins else None)
        skip = 0 if target.first_start_seen else 1  # the run's own start is not a packet (as advance counts)
        inside = continuous.advance(target, lengths, piece, quartic, delivered, tau, measured)
        if measured:
            lost_here = np.where(delivered, opening - arrived, opening)
            if inside is not None:
                opening, lost_here = np.where(inside, opening, 0), np.where(inside, lost_here, 0)
            packets[:] += opening[:, skip:].sum(axis=1)
            lost[:] += lost_here[:, skip:].sum(axis=1)

    return continuous.run_counting_packets(state, chunk, gaps, n_agents, tau, channel.name, packets, lost, started,
                                           run)


@functools.lru_cache(maxsize=256)
def _exact_sums(delta: float, backoff: float, tau: float, n_agents: int
                ) -> tuple[float, float, np.ndarray, np.ndarray]:
    """``(E[T], E[∫₀ᵀ|e|² dt], E[P | M] for a window of 0, P(M))`` of one gap (time units; M = 0…N pending agents),
    by composite Gauss–Legendre over the time v since the channel freed, summed over M (module docstring)."""
    from scipy import stats  # on first use: the simulation does not need it

    d2 = delta * delta
    slot, window = tau / d2, backoff / d2
    neg_log_tau, a2, _ = _busy_period(slot)
    n = n_agents
    pending = np.arange(n + 1)
    weight = stats.binom.pmf(pending, n, -math.expm1(-neg_log_tau))
    y, w = np.polynomial.legendre.leggauss(_NODES)

    def nodes(length: float) -> tuple[np.ndarray, np.ndarray]:
        edges = np.linspace(0.0, length, _PANELS + 1)
        half = 0.5 * np.diff(edges)
        v = ((edges[:-1] + edges[1:]) * 0.5)[:, None] + half[:, None] * y
        return v.ravel(), (half[:, None] * w).ravel()

    def survivor_terms(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, m2, _ = continuous.killed_moments(slot + v)
        ratio = np.exp(continuous.neg_log_survival(np.array([slot]))[0] - continuous.neg_log_survival(slot + v))
        return ratio, m2 / s * ratio  # S(τ + v)/S(τ) and E[e²; survive to τ + v | survived to τ]

    # M >= 1: v in [0, W]; the backoffs' survival (1 − v/W)^M (a window of 0: no wait, nothing to add)
    gap_m = state_m = np.zeros(n)
    if window > 0.0:
        v, wv = nodes(window)
        ratio, stay2 = survivor_terms(v)
        k = pending[1:, None]
        back = (1.0 - v / window) ** k
        inside = ratio ** (n - k)
        gap_m = (back * inside) @ wv
        with np.errstate(divide="ignore", invalid="ignore"):
            before = np.where(n - k > 0, ratio ** np.maximum(n - k - 1, 0), 0.0)
        state_m = (back * (k * (a2 + v) * inside + (n - k) * stay2 * before)) @ wv
    # M = 0: every agent inside; v in [0, L] with (S(τ + L)/S(τ))^N = e^−40 (the tail beyond: below 1e-17 relative)
    length = float(continuous.exit_time_law().interpolate(np.log([neg_log_tau + 40.0 / n]))[0][0]) - slot
    v0, w0 = nodes(length)
    ratio0, stay0 = survivor_terms(v0)
    gap_0 = (ratio0**n) @ w0
    state_0 = (n * stay0 * ratio0 ** (n - 1)) @ w0
    mean_gap = slot + weight[0] * gap_0 + weight[1:] @ gap_m
    state = n * slot * slot / 2.0 + weight[0] * state_0 + weight[1:] @ state_m
    # E[P | M] with a window of 0 (optional stopping from τ on: E[P | M = 0] = N·(m₂/S at τ) + N·E[V | M = 0])
    stay_square, _ = _freed_moments(slot)
    piece = np.where(pending > 0, pending * a2 + (n - pending) * stay_square, n * stay_square + n * gap_0)
    return float(d2 * mean_gap), float(d2 * d2 * state), d2 * piece, weight


@dataclass(frozen=True)
class ExactCost:
    """What :func:`cost_exact` computes."""

    normalized_cost: float
    """J/(τN(N − 1))."""
    load: float
    """Packets started per unit time × τ: τ/E[T], or τ·E[C]/E[T] with a window of 0 (C packets a start)."""
    mean_gap: float
    """E[T]."""


def cost_exact(delta: float, n_agents: int, tau: float = 1.0, backoff: float | None = None, *,
               loss_prob: float = 0.0, mac: str | type[Channel] = "aloha") -> ExactCost:
    """The exact continuous-time cost of ET with carrier sense on pure ALOHA, ``ideal`` or ``bernoulli`` (loss
    probability ``loss_prob``), by the renewal-reward theorem (module docstring, docs/theory-notes.md):
    J/(τN(N − 1)) = 1 + E[P·(1 − π(M))]/(π·τ·N) + E[∫₀ᵀ|e|² dt]/(τ·N·E[T]), π(M) the probability that the start
    closing a gap with M pending agents is delivered (:func:`together_delivered`) and π its mean; with a window
    W > 0 every packet is alone, and the middle term is p·E[T]/((1 − p)τ).

    :param delta: Δ > 0
    :param n_agents: N >= 2
    :param tau: τ > 0
    :param backoff: the window W >= 0 (``None``: τ)
    :param loss_prob: p in [0, 1) (used on a channel whose parameter it is: ``bernoulli``)
    :param mac: a channel with an event form (its name or class); with W > 0 only ``bernoulli``'s coins matter
    :return: the cost, the load and E[T]
    :raises ValueError: for an argument out of range
    """
    law = CarrierSenseExit(delta, backoff).gaps(tau)  # validates Δ, W and τ/Δ²
    continuous.check_system(n_agents, tau)
    if isinstance(loss_prob, bool) or not (isinstance(loss_prob, numbers.Real) and 0.0 <= loss_prob < 1.0):
        raise ValueError(f"loss_prob must be in [0, 1), got {loss_prob!r}")
    channel = continuous.channel_with_form(mac, lambda cls: cls.has_event_form(), continuous.event_channels(),
                                           "the exact cost (a channel with an event form)")
    if loss_prob > 0.0 and not channel.uses_loss_prob:
        raise ValueError(f"loss_prob={loss_prob!r} is a coin's p, and {channel.name} has no coins: pass 0, or "
                         "mac='bernoulli'")
    n = int(n_agents)
    mean_gap, state, piece, weight = _exact_sums(law.delta, law.backoff, law.tau, n)
    p = channel.independent_loss(float(loss_prob))
    packets = 1.0
    if law.backoff > 0.0:
        middle = p * mean_gap / ((1.0 - p) * law.tau)
    else:
        starts = np.maximum(np.arange(n + 1), 1)  # a fresh trigger's start is one packet
        coins = np.ones(starts.shape, dtype=bool) if _has_coins(channel, float(loss_prob)) else None
        delivered = together_delivered(channel, starts, law.tau, coins) * (1.0 - p**starts)
        mean_delivered = float(weight @ delivered)
        middle = float(weight @ (piece * (1.0 - delivered))) / (mean_delivered * law.tau * n)
        packets = float(weight @ starts)
    cost = 1.0 + middle + state / (law.tau * n * mean_gap)
    return ExactCost(normalized_cost=cost, load=law.tau * packets / mean_gap, mean_gap=mean_gap)


def _has_coins(channel: type[Channel], loss_prob: float) -> bool:
    """Whether ``channel`` loses packets by independent coins (:meth:`~cnet_env.sim.channels.Channel.event_coins`
    draws some; asked with an empty shape, so nothing is drawn)."""
    return channel.event_coins(np.random.default_rng(0), (0,), loss_prob) is not None
