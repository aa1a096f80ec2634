"""The paper's continuous-time system, simulated event by event: no decision grid, no extrapolation.

Where it applies (:func:`supports`): a renewing rule that gives its continuous-time law of the gaps
(``continuous_gap_law()``, a :class:`~cnet_env.evaluation.protocol.GapLaw`: :class:`ThresholdExit` for the trigger
|eᵢ| ≥ Δ, :class:`PoissonStarts` for random sending) on a channel with an event form
(:meth:`cnet_env.sim.channels.Channel.has_event_form`: ``aloha``, ``bernoulli``, ``ideal``), on the complete graph
with the reset rule. The method (exact gaps, the channel's verdict on the start times, the state between events
integrated given them, the estimate and its drain) is docs/continuous-time.md, "Event by event"; the grid trigger's
options (``bridge_correction``, ``one_sender_per_step``) have no continuous-time counterpart. The only numerical
approximation is :class:`ExitTimeLaw`'s table, whose error is below :data:`TABLE_RTOL` (``discretization_error``).

The other event forms (:mod:`cnet_env.evaluation.continuous_slotted`, ``continuous_cs``, ``continuous_csma``,
``continuous_graph``) share this module's settings (:class:`RunSettings`), bookkeeping (:func:`advance`) and run
loop (:func:`run_and_drain`).
"""

from __future__ import annotations

import functools
import math
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import special

from cnet_env import theory
from cnet_env.evaluation.protocol import GapLaw, as_policy
from cnet_env.sim.channels import CHANNELS, Channel, channel_class
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_integer, check_real


def event_channels() -> tuple[str, ...]:
    """The registered channels on which a packet's fate follows from the start times or an independent coin, and
    every request starts at once (:meth:`cnet_env.sim.channels.Channel.has_event_form`): the event-by-event
    simulation applies there."""
    return tuple(name for name, cls in CHANNELS.items() if cls.has_event_form())


#: The package's own channels with an event form (:func:`event_channels` at import: ``aloha``, ``bernoulli``,
#: ``ideal``; :func:`event_channels` also lists those registered later).
EVENT_CHANNELS: tuple[str, ...] = event_channels()

#: Bound on the relative interpolation error of :class:`ExitTimeLaw`'s tables (u, m₂/S and m₄/S), which the
#: tests check at the midpoints between knots, where a cubic Hermite interpolant is least accurate.
TABLE_RTOL = 1e-8

#: The transmission times τ the simulations (event by event here, and the points of :mod:`cnet_env.experiments.sweeps`)
#: accept. Only ρ, N and dt/τ matter (Brownian scaling), but the event sums carry Δ⁴ ∝ τ² and their standard
#: errors square them (τ⁴ must stay inside the double range: at τ = 1e±100 the standard error came out 0 or
#: infinite; τ·E[T] underflowed at 1e-300, a ZeroDivisionError, Δ⁴ overflowed at 1e300, an OverflowError), and
#: grid runs observe times of up to ~10⁸·τ in float32 (at most 3.4e38: τ = 1e50 overflowed there).
TAU_RANGE: tuple[float, float] = (1e-30, 1e30)

#: Most copies × gaps drawn at once by the drain (see :func:`simulate`; at least 64 gaps per waiting copy): bounds
#: its memory (about 300 MB at this size, ~20 temporary arrays of 16 MB; the whole process peaked at 390 MB). The
#: main loop's chunks are 8× smaller.
DRAIN_ELEMENTS = 1 << 21

#: Default wall-time budget of the drain in seconds (:func:`simulate`'s ``drain_seconds``).
DRAIN_SECONDS = 30.0

# the table runs over x = log(−log S(u)): from S = 1 − 1e-40 (a gap of u ≈ 0.0054 Δ²; P(T < that) < N·1e-40)
# to S = e^−80 (P(T > that) = e^−80N)
_X_LOW, _X_HIGH, _KNOTS = math.log(1e-40), math.log(80.0), 4096


@functools.cache
def _gauss_legendre() -> tuple[np.ndarray, np.ndarray]:
    """256-node Gauss–Legendre rule on (−1, 1), computed on first use (not at import: its 256×256 eigenproblem
    took 0.7–1.5 s with a multi-threaded BLAS on a busy 2-core machine, 0.02 s with one thread)."""
    return np.polynomial.legendre.leggauss(256)


_IMAGES = np.arange(-7, 8)
# eigen-expansion on (−1, 1): p(u, y) = Σₙ cos(aₙ y) e^{−aₙ² u/2}, aₙ = (2n + 1)π/2, and the integrals of
# yʲ cos(aₙ y) over (−1, 1) in closed form (by parts; sin aₙ = (−1)ⁿ, cos aₙ = 0)
_A = (2.0 * np.arange(16) + 1.0) * math.pi / 2.0
_SIGN = (-1.0) ** np.arange(16)
_EIGEN_COEF = np.stack([
    2.0 * _SIGN / _A,
    2.0 * _SIGN * (1.0 / _A - 2.0 / _A**3),
    2.0 * _SIGN * (1.0 / _A - 12.0 / _A**3 + 24.0 / _A**5),
])


def killed_moments(u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(S(u), m₂(u), m₄(u))`` of a standard Brownian motion from 0 killed on leaving (−1, 1).

    ``m_j(u) = E[W_u^j; no exit by u]``. For u > 1/2 the eigen-expansion (16 terms: the first omitted one is below
    e^{−600}); for u ≤ 1/2 the method of images, p(u, y) = Σₖ (−1)ᵏ φ_u(y − 2k), |k| ≤ 7, integrated by 256-node
    Gauss–Legendre quadrature; below u = 10⁻³ the Gaussian limits (1, u, 3u², exact to e^{−500}).

    :param u: times (in units of Δ²), > 0
    :return: the three arrays
    """
    u = np.asarray(u, dtype=float)
    s, m2, m4 = np.empty_like(u), np.empty_like(u), np.empty_like(u)
    large = u > 0.5
    if large.any():
        decay = np.exp(-np.multiply.outer(u[large], _A**2 / 2.0))
        s[large], m2[large], m4[large] = _EIGEN_COEF @ decay.T
    tiny = u < 1e-3
    s[tiny], m2[tiny], m4[tiny] = 1.0, u[tiny], 3.0 * u[tiny] ** 2
    middle = ~large & ~tiny
    if middle.any():
        y, w = _gauss_legendre()
        um = u[middle][:, None]
        density = sum((-1.0) ** k * np.exp(-((y - 2.0 * k) ** 2) / (2.0 * um)) for k in _IMAGES) / np.sqrt(
            2.0 * math.pi * um)
        s[middle], m2[middle], m4[middle] = density @ w, (density * y**2) @ w, (density * y**4) @ w
    return s, m2, m4


def neg_log_survival(u: np.ndarray) -> np.ndarray:
    """−log S(u) with full relative precision also where S is close to 1 (small u) or tiny (large u)."""
    u = np.asarray(u, dtype=float)
    out = np.empty_like(u)
    small = u <= 0.5
    z = 1.0 / np.sqrt(2.0 * u[small])
    k = np.arange(8.0)
    exit_prob = 2.0 * np.tensordot((-1.0) ** k, special.erfc(np.multiply.outer(2.0 * k + 1.0, z)), axes=(0, 0))
    out[small] = -np.log1p(-exit_prob)
    decay = np.exp(-np.multiply.outer(u[~small], _A**2 / 2.0))
    out[~small] = -np.log(decay @ _EIGEN_COEF[0])
    return out


def _hazard(u: np.ndarray) -> np.ndarray:
    """f(u)/S(u), the exit hazard (d/du of −log S)."""
    u = np.asarray(u, dtype=float)
    out = np.empty_like(u)
    small = u <= 0.5
    out[small] = np.asarray(theory.single_exit_density(u[small])) / np.exp(-neg_log_survival(u[small]))
    decay = np.exp(-np.multiply.outer(u[~small], _A**2 / 2.0))
    out[~small] = (decay @ (_SIGN * _A)) / (decay @ _EIGEN_COEF[0])
    return out


def exit_time_for(w: np.ndarray) -> np.ndarray:
    """The u with −log S(u) = w (bisection to full precision, then two Newton steps)."""
    w = np.asarray(w, dtype=float)
    lo, hi = np.full_like(w, 1e-4), np.full_like(w, 200.0)
    for _ in range(64):
        mid = 0.5 * (lo + hi)
        below = neg_log_survival(mid) < w
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    u = 0.5 * (lo + hi)
    for _ in range(2):
        u = u - (neg_log_survival(u) - w) / _hazard(u)
    return u


def hermite(values: np.ndarray, slopes: np.ndarray, t: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, ...]:
    """The cubic Hermite interpolants of the rows of ``values`` (``slopes``: their derivatives times the knot step)
    at ``t`` knot steps from the first knot, in the interval that starts at knot ``i``."""
    s = t - i
    s2 = s * s
    s3 = s2 * s
    h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, 3 * s2 - 2 * s3, s3 - s2
    v, d = values, slopes
    return tuple(h00 * v[j, i] + h10 * d[j, i] + h01 * v[j, i + 1] + h11 * d[j, i + 1] for j in range(v.shape[0]))


class ExitTimeLaw:
    """Exact draws of the ET gap and the conditional moments of the state at its end (Δ = 1; scale by Δ²).

    A cubic Hermite table over x = log(−log S(u)) on :data:`_KNOTS` uniform knots holds u(x), F = m₂(u)/S(u)
    and G = m₄(u)/S(u) with their exact derivatives (du/dx = w/h(u) with w = e^x and the hazard h; by Dynkin's
    formula m₂' = S − f and m₄' = 6m₂ − f, so F' = 1 − h + F·h and G' = 6F − h + G·h). A gap of N agents is then
    u(log(E/N)), E standard exponential: P(T > t) = S(t)^N exactly, up to the table's error.
    Built once per process (:func:`exit_time_law`), about 0.5 s.
    """

    def __init__(self) -> None:
        x = np.linspace(_X_LOW, _X_HIGH, _KNOTS)
        self.x0 = float(x[0])
        self.step = float(x[1] - x[0])
        w = np.exp(x)
        u = exit_time_for(w)
        hazard = _hazard(u)
        s, m2, m4 = killed_moments(u)
        f_ratio, g_ratio = m2 / s, m4 / s
        du = w / hazard
        self.values = np.stack([u, f_ratio, g_ratio])
        self.slopes = np.stack([du, (1.0 - hazard + f_ratio * hazard) * du,
                                (6.0 * f_ratio - hazard + g_ratio * hazard) * du]) * self.step

    def interpolate(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(u, m₂/S, m₄/S)`` at x = log(−log S(u)) (cubic Hermite)."""
        t = (np.asarray(x, dtype=float) - self.x0) / self.step
        u, f_ratio, g_ratio = hermite(self.values, self.slopes, t,
                                      np.clip(t.astype(np.int64), 0, self.values.shape[1] - 2))
        return u, f_ratio, g_ratio

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Gaps of ``n_agents`` agents in units of Δ², with m₂/S and m₄/S at each (see the class docstring)."""
        x = np.log(rng.standard_exponential(shape) / n_agents)
        return self.interpolate(np.clip(x, _X_LOW, _X_HIGH))


@functools.lru_cache(maxsize=1)
def exit_time_law() -> ExitTimeLaw:
    """The process's :class:`ExitTimeLaw` (built on first use)."""
    return ExitTimeLaw()


@dataclass(frozen=True)
class ThresholdExit:
    """The threshold trigger |eᵢ| ≥ Δ: T the first exit of N Brownian motions from (−Δ, Δ) (module docstring)."""

    delta: float

    def __post_init__(self) -> None:
        # Δ⁴ enters the sums: keep it far inside the double range (a larger Δ was an OverflowError in draw)
        if isinstance(self.delta, bool) or not (isinstance(self.delta, numbers.Real) and 0.0 < self.delta <= 1e75):
            raise ValueError(f"delta must be a number in (0, 1e75], got {self.delta!r}")

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw the gaps of ``shape`` and the noise at their ends: first exits of N Brownian motions from (−Δ, Δ)."""
        u, f_ratio, g_ratio = exit_time_law().draw(rng, shape, n_agents)
        d2 = self.delta * self.delta
        return d2 * u, d2 * (1.0 + (n_agents - 1) * f_ratio), self.delta**4 * (1.0 + (n_agents - 1) * g_ratio) / 6.0

    def mean_gap(self, n_agents: int) -> float:
        """E[T_ET] for N agents (:func:`cnet_env.theory.et_interevent_mean`)."""
        return theory.et_interevent_mean(n_agents, self.delta)


@dataclass(frozen=True)
class PoissonStarts:
    """Independent sending at ``rate`` per agent: T exponential with rate N·rate, eᵢ(T) ~ N(0, T) (the rule never
    looks at the noise), so E[Σeᵢ² | T] = N·T and E[Σeᵢ⁴ | T]/6 = N·T²/2."""

    rate: float

    def __post_init__(self) -> None:
        if isinstance(self.rate, bool) or not (isinstance(self.rate, numbers.Real) and 0.0 < self.rate < math.inf):
            raise ValueError(f"rate must be a finite number > 0, got {self.rate!r}")

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Draw the gaps of ``shape`` (exponential, rate N·rate) and the unconditioned noise at their ends."""
        gaps = rng.standard_exponential(shape) / (n_agents * self.rate)
        return gaps, n_agents * gaps, 0.5 * n_agents * gaps * gaps

    def mean_gap(self, n_agents: int) -> float:
        """1/(N·rate): the mean of an exponential gap."""
        return 1.0 / (n_agents * self.rate)


def gap_law_of(policy: object) -> GapLaw | None:
    """The policy's :class:`GapLaw` if its own class declares ``time_model = "event"`` (never inherited, see
    :mod:`cnet_env.evaluation.protocol`: a subclass that changes the decisions, such as carrier sense, must declare it
    again) and gives one."""
    policy = as_policy(policy)
    return policy.continuous_gap_law() if policy.time_model == "event" else None


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config`` (see the module docstring)."""
    # a law that needs more than the number of agents to draw its gaps (carrier sense: τ and the channel's busy
    # periods, cnet_env.evaluation.continuous_cs) is not a GapLaw and is simulated elsewhere
    return (isinstance(gap_law_of(policy), GapLaw) and config.channel.has_event_form()
            and config.topology.group_reset)


@dataclass
class EventRun:
    """What :func:`simulate` measured (per-copy sums over the measured gaps)."""

    normalized_cost: float
    """J / (τN(N − 1)), all copies pooled."""
    stderr: float
    """Its standard error (delta method over the per-copy sums)."""
    load: float
    """Starts per unit time × τ."""
    loss_rate: float
    """Fraction of the packets that were lost."""
    n_copies: int
    gaps: int
    """Measured gaps per copy."""
    sim_time: float
    """Simulated time per copy (mean)."""
    target_reached: bool
    wall_time: float


class DrainBudgetError(RuntimeError):
    """The measured pieces cannot all be followed to their deliveries within the drain's budget (a channel that
    almost never delivers, whose cost is too large to simulate)."""


class CopySums:
    """Per-copy running sums of one run and the pieces still waiting for a delivery."""

    def __init__(self, r: int, max_time: float = math.inf) -> None:
        self.cost = np.zeros(r)  # Σ P·D + Q/6 (units of Δ⁴·agents: normalised at the end)
        self.time = np.zeros(r)
        self.gaps = 0  # gap columns of the measured chunks (per copy, where no copy reached max_time)
        self.measured = np.zeros(r, dtype=np.int64)  # measured gaps of each copy
        # a copy's measured window ends with the gap in progress at max_time; closed: that gap is measured
        self.max_time = max_time
        self.closed = np.zeros(r, dtype=bool)
        self.packets = np.zeros(r)
        self.lost = np.zeros(r)
        # pieces whose packet-to-come is not known yet: Σ P and Σ P·(end − start of the next chunk)
        self.waiting = np.zeros(r)
        self.waiting_moment = np.zeros(r)
        self.previous_gap = np.full(r, np.inf)  # the gap before each copy's next start (inf: the run's first)
        # packets started at the start that ended each copy's last gap (several in one slot on slotted ALOHA, whose
        # verdict on them is known then: cnet_env.evaluation.continuous_slotted; the run's own start counts as one)
        self.previous_count = np.ones(r, dtype=np.int64)
        self.first_start_seen = False
        # what the drain learnt of the delivered fraction: gaps of copies that stayed waiting (none delivered),
        # and the copies it resolved (one delivery each)
        self.drain_packets = 0.0
        self.drain_delivered = 0.0


def process_chunk(state: CopySums, gaps: np.ndarray, piece: np.ndarray, quartic: np.ndarray,
                  delivered_by_coin: np.ndarray | None, tau: float, mac: str | type[Channel],
                  measured: bool) -> None:
    """Advance every copy by ``gaps.shape[1]`` gaps.

    :param state: the running sums (updated)
    :param gaps: (R, M) gap lengths
    :param piece: (R, M) E[P | gap]: the squared noise piece each gap completes
    :param quartic: (R, M) E[Q | gap]/6: the gap's own ∫|e|² dt (in mean)
    :param delivered_by_coin: (R, M) bool, the channel's coin (:meth:`~cnet_env.sim.channels.Channel.event_coins`,
        ``bernoulli``'s) for the packet started at each gap's start, or ``None`` where it has none
    :param tau: transmission time
    :param mac: a channel with an event form (its name or class), whose verdict decides each packet's fate
    :param measured: whether these gaps are counted (``False``: the drain, which only resolves waiting pieces); a
        copy's gaps are counted up to the one in progress at ``state.max_time``, later ones only drain
    """
    before = np.concatenate([state.previous_gap[:, None], gaps[:, :-1]], axis=1)
    channel = channel_class(mac)
    if not channel.has_event_form():
        raise ValueError(f"mac must be a channel with an event form, one of {event_channels()}, got {mac!r}")
    delivered = channel.event_delivered(before, gaps, tau, delivered_by_coin)
    state.previous_gap = gaps[:, -1].copy()
    advance(state, gaps, piece, quartic, delivered, tau, measured)


def advance(state: CopySums, gaps: np.ndarray, piece: np.ndarray, quartic: np.ndarray, delivered: np.ndarray,
            tau: float, measured: bool) -> np.ndarray | None:
    """Advance every copy by ``gaps.shape[1]`` gaps whose packets' fates are known (:func:`process_chunk` with the
    channel's verdict taken already; the slotted channel's comes from the starts of each slot,
    :mod:`cnet_env.evaluation.continuous_slotted`).

    :param state: the running sums (updated)
    :param gaps: (R, M) gap lengths
    :param piece: (R, M) E[P | gap]
    :param quartic: (R, M) E[Q | gap]/6
    :param delivered: (R, M) bool, whether the packet started at each gap's start is delivered
    :param tau: transmission time
    :param measured: whether these gaps are counted (see :func:`process_chunk`)
    :return: where only some gaps were measured (a copy reached ``state.max_time``), the (R, M) mask of the
        measured ones; ``None`` where all were, or none (``measured`` false)
    """
    r, m = gaps.shape
    starts = np.cumsum(gaps, axis=1) - gaps  # start of each gap, from the chunk's start
    ends = starts + gaps
    total = ends[:, -1]
    # pieces waiting from earlier chunks: resolved by this chunk's first delivered start
    none = m  # "no delivered start at or after this index in the chunk"
    index = np.where(delivered, np.arange(m), none)
    first_at_or_after = np.minimum.accumulate(index[:, ::-1], axis=1)[:, ::-1]
    first = first_at_or_after[:, 0]
    found = first < none
    arrival = np.where(found, np.take_along_axis(starts, np.minimum(first, m - 1)[:, None], axis=1)[:, 0] + tau, 0.0)
    state.cost += np.where(found, state.waiting * arrival - state.waiting_moment, 0.0)
    state.waiting_moment = np.where(found, 0.0, state.waiting_moment - state.waiting * total)
    state.waiting = np.where(found, 0.0, state.waiting)
    if not measured:
        return None
    # a copy's gaps are measured while they start before max_time (so the last one is the gap in progress then:
    # the number of gaps is a stopping time, and the ratio of the sums stays unbiased, Wald; stopping at the last
    # gap that *ends* by max_time favours short gaps, ~3 % low at 16 gaps per copy); the rest only drains
    inside: np.ndarray | None = None
    if math.isfinite(state.max_time) or state.closed.any():
        inside = (state.time[:, None] + starts < state.max_time) & ~state.closed[:, None]
        if inside.all():
            inside = None
    if inside is not None:
        count = inside.sum(axis=1)
        piece, quartic = np.where(inside, piece, 0.0), np.where(inside, quartic, 0.0)
    # this chunk's pieces: gap k's piece waits for the first delivered start j >= k + 1
    following = np.concatenate([first_at_or_after[:, 1:], np.full((r, 1), none)], axis=1)
    resolved = following < none
    arrival_k = np.take_along_axis(starts, np.minimum(following, m - 1), axis=1) + tau
    stay = np.where(resolved, arrival_k - ends, 0.0)
    state.cost += (piece * stay).sum(axis=1) + quartic.sum(axis=1)
    pending = np.where(resolved, 0.0, piece)
    state.waiting += pending.sum(axis=1)
    state.waiting_moment += (pending * (ends - total[:, None])).sum(axis=1)
    # packets: every start but the run's own start at time 0
    skip = 0 if state.first_start_seen else 1
    state.first_start_seen = True
    if inside is None:
        state.time += total
        state.packets += m - skip
        state.lost += (~delivered[:, skip:]).sum(axis=1)
        state.measured += m
    else:
        last = np.take_along_axis(ends, np.maximum(count - 1, 0)[:, None], axis=1)[:, 0]
        state.time += np.where(count > 0, last, 0.0)
        state.packets += np.maximum(count - skip, 0)
        state.lost += (~delivered[:, skip:] & inside[:, skip:]).sum(axis=1)
        state.measured += count
    state.closed |= state.time >= state.max_time
    state.gaps += m
    return inside


def _estimate(state: CopySums, norm: float) -> tuple[float, float]:
    """Pooled ratio Σ cost / (norm·Σ time) and its delta-method standard error between copies."""
    den = norm * state.time
    value = float(state.cost.sum() / den.sum())
    residual = state.cost - value * den
    stderr = float(residual.std(ddof=1) / (den.mean() * math.sqrt(residual.size)))
    return value, stderr


def _delivery_counts(state: CopySums) -> tuple[float, float]:
    """``(delivered, packets)`` seen so far: the measured packets, and the drain's (see :class:`CopySums`)."""
    packets = float(state.packets.sum())
    return (packets - float(state.lost.sum()) + state.drain_delivered,
            packets + state.drain_packets + state.drain_delivered)


def _drain_gaps_needed(state: CopySums, n_waiting: int) -> float:
    """An optimistic count of the gaps the drain still draws: about 1/f per waiting copy until its first delivered
    start, f the delivered fraction of the measured packets taken at a 5σ upper bound, (√(d + 1) + 2.5)²/n for d
    delivered of n (so that a prediction above the budget is a safe reason to stop: with none delivered, a
    fraction at the bound would have shown one with probability 1 − e^−12.25; 0 where nothing was measured)."""
    delivered, packets = _delivery_counts(state)
    if packets == 0:
        return 0.0
    high = min(1.0, (math.sqrt(delivered + 1.0) + 2.5) ** 2 / packets)
    return n_waiting / high


def _drain_error(law: GapLaw, n_agents: int, tau: float, mac: str, state: CopySums, n_waiting: int, when: str,
                 drain_seconds: float) -> DrainBudgetError:
    """The error of a drain that does not fit its budget, naming what to change."""
    delivered, packets = _delivery_counts(state)
    return DrainBudgetError(
        f"continuous-time {type(law).__name__} on {mac} at load {tau / law.mean_gap(n_agents):.3g} (N={n_agents}): "
        f"{delivered:.0f} of the {packets:.0f} packets drawn were delivered, so following every measured piece of "
        f"{n_waiting} copies to its delivery takes about {_drain_gaps_needed(state, n_waiting):.2g} or more further "
        f"gaps ({when}), beyond the drain's budget drain_seconds={drain_seconds:g}: a channel that almost never "
        "delivers, whose cost is too large to simulate. Lower the load (rho), or use fewer copies "
        "(n_copies: the drain's work grows with them), or raise drain_seconds")


@dataclass(frozen=True)
class RunSettings:
    """The settings every event-by-event simulation takes as keywords (``simulate(..., **options)`` of each event
    form), checked at construction.

    After the measured gaps the *drain* draws further gaps until every measured piece has met its delivery (about
    1/f gaps per copy at a delivered fraction f), at most :data:`DRAIN_ELEMENTS` copies × gaps at once and within
    ``drain_seconds`` of wall time: else a :class:`DrainBudgetError` names what to change, as soon as the delivered
    fraction seen so far (at a 5σ upper bound) predicts that it cannot fit (docs/reliability.md).

    :param rng: the generator every draw comes from
    :param n_copies: independent copies (>= 2: the standard error is estimated between them)
    :param target_rel_stderr: stop once the standard error is below this fraction of the estimate
    :param max_time: the simulated time per copy: a copy's measured gaps are those that start before it, so it
        stops with the gap in progress at ``max_time`` (whole gaps keep the estimate unbiased; the run then stops,
        ``target_reached`` says whether the target was met)
    :param chunk_gaps: gaps per copy between checks of the stopping rule (``None``: the form's default; here about
        2¹⁸ gaps in all per check, at least 64 per copy, so that the arrays stay small whatever ``n_copies``)
    :param min_gaps: measure at least this many gaps per copy (``None``: the form's default; here about 2¹⁹ in
        all, at least 512 per copy)
    :param drain_seconds: the drain's wall-time budget (>= 0)
    """

    rng: np.random.Generator
    n_copies: int = 128
    target_rel_stderr: float = 0.005
    max_time: float = math.inf
    chunk_gaps: int | None = None
    min_gaps: int | None = None
    drain_seconds: float = DRAIN_SECONDS

    def __post_init__(self) -> None:
        if isinstance(self.n_copies, bool) or not isinstance(self.n_copies, int) or self.n_copies < 2:
            raise ValueError(f"n_copies must be an integer >= 2 to estimate a standard error, got {self.n_copies!r}")
        if not self.max_time > 0:
            raise ValueError(f"max_time must be > 0, got {self.max_time!r}")
        check_real("drain_seconds", self.drain_seconds, low=0.0)
        for name in ("min_gaps", "chunk_gaps"):
            if getattr(self, name) is not None:
                check_integer(name, getattr(self, name), low=1)


def check_system(n_agents: int, tau: float) -> None:
    """Validate N >= 2 and τ in :data:`TAU_RANGE` (:mod:`cnet_env.theory.checks`: ``ValueError``, ``TypeError``)."""
    check_integer("n_agents", n_agents, low=2)
    check_real("tau", tau, low=TAU_RANGE[0], high=TAU_RANGE[1])  # only dt/tau matters: use tau = 1


def channel_with_form(mac: str | type[Channel], has_form: Callable[[type[Channel]], bool], names: tuple[str, ...],
                      what: str) -> type[Channel]:
    """The channel class of ``mac`` where ``has_form`` says it has the form a simulation needs.

    :raises ValueError: naming ``mac``, the channels that have it (``names``) and ``what`` needs it
    """
    try:
        channel: type[Channel] | None = channel_class(mac)
    except ValueError:
        channel = None
    if channel is None or not has_form(channel):
        raise ValueError(f"mac must be one of {names} for {what}, got {mac!r}")
    return channel


def event_channel(mac: str | type[Channel], loss_prob: float) -> type[Channel]:
    """The channel class of ``mac`` for an event-by-event run (one of :func:`event_channels`), with ``loss_prob`` in
    [0, 1) where it is the channel's parameter.

    :raises ValueError: naming the argument out of range
    """
    channel = channel_with_form(mac, lambda cls: cls.has_event_form(), event_channels(),
                                "the event-by-event simulation (a channel with an event form)")
    if channel.uses_loss_prob and not 0.0 <= loss_prob < 1.0:
        raise ValueError(f"loss_prob must be in [0, 1) on {channel.name}, got {loss_prob!r}")
    return channel


def simulate(law: GapLaw, n_agents: int, tau: float, mac: str | type[Channel], *, loss_prob: float = 0.0,
             **options: Any) -> EventRun:
    """Simulate the renewing rule of ``law`` on ``mac`` event by event until the cost is known to
    ``target_rel_stderr`` (the drain and its bounds: :class:`RunSettings`).

    :param law: the gaps' law (:class:`ThresholdExit`, :class:`PoissonStarts`)
    :param n_agents: N >= 2
    :param tau: the transmission time τ in :data:`TAU_RANGE`
    :param mac: a channel with an event form (:func:`event_channels`; its name or registered class)
    :param loss_prob: the p in [0, 1) of a channel whose parameter it is (``bernoulli``; ignored elsewhere)
    :param options: :class:`RunSettings`' fields (``rng`` required, ``n_copies``, ``target_rel_stderr``, …)
    :return: the run's estimates
    :raises ValueError: for an argument out of range
    :raises DrainBudgetError: where the drain does not fit ``drain_seconds``
    """
    channel = event_channel(mac, loss_prob)
    run = RunSettings(**options)
    check_system(n_agents, tau)
    started = time.perf_counter()
    law.draw(np.random.default_rng(0), (1, 1), n_agents)  # builds the law's tables before the clock below runs
    state = CopySums(run.n_copies, run.max_time)

    def chunk(target: CopySums, rows: int, m: int, measured: bool) -> None:
        gaps, piece, quartic = law.draw(run.rng, (rows, m), n_agents)
        coin = channel.event_coins(run.rng, (rows, m), loss_prob)
        process_chunk(target, gaps, piece, quartic, coin, tau, channel, measured)

    value, stderr = run_and_drain(state, chunk, law, n_agents, tau, channel.name, run)
    starts = float(state.gaps * run.n_copies if not state.closed.any() else state.measured.sum())
    loss_rate = float(state.lost.sum() / state.packets.sum()) if state.packets.sum() else math.nan
    return event_run(state, value, stderr, tau * starts, loss_rate, run.target_rel_stderr, started)


def event_run(state: CopySums, value: float, stderr: float, packets_tau: float, loss_rate: float,
              target_rel_stderr: float, started: float) -> EventRun:
    """The :class:`EventRun` of a finished run.

    :param state: its copies
    :param value: the normalised cost
    :param stderr: its standard error
    :param packets_tau: the packets counted in the load, times τ
    :param loss_rate: the fraction of the packets lost
    :param target_rel_stderr: the run's target
    :param started: its start (``time.perf_counter()``)
    """
    return EventRun(
        normalized_cost=value,
        stderr=stderr,
        load=float(packets_tau / state.time.sum()),
        loss_rate=loss_rate,
        n_copies=state.cost.size,
        gaps=int(state.measured.sum() // state.cost.size),
        sim_time=float(state.time.mean()),
        target_reached=bool(stderr <= target_rel_stderr * value),
        wall_time=time.perf_counter() - started,
    )


def run_and_drain(state: CopySums, chunk: Callable[[CopySums, int, int, bool], None], law: GapLaw, n_agents: int,
                  tau: float, name: str, run: RunSettings) -> tuple[float, float]:
    """Measure gaps until the target or ``state.max_time``, then drain (:func:`simulate`'s loop and its bounds).

    :param state: the copies (updated)
    :param chunk: ``chunk(target, rows, m, measured)`` draws ``m`` gaps for each of ``rows`` copies of ``target``
        and advances it (:func:`process_chunk`, :func:`advance`)
    :param law: the gaps' law (named, with its load, in a :class:`DrainBudgetError`)
    :param n_agents: N
    :param tau: τ
    :param name: the channel's name (for the error)
    :param run: the settings (``chunk_gaps``, ``min_gaps``: ``None`` for :func:`simulate`'s defaults)
    :return: ``(normalised cost, standard error)``
    :raises DrainBudgetError: where the drain does not fit ``drain_seconds``
    """
    n_copies, drain_seconds = state.cost.size, run.drain_seconds
    chunk_gaps = max(64, (1 << 18) // n_copies) if run.chunk_gaps is None else run.chunk_gaps
    min_gaps = max(512, (1 << 19) // n_copies) if run.min_gaps is None else run.min_gaps
    norm = tau * n_agents

    def check_outlook(seconds_per_gap: float, elapsed: float = 0.0) -> None:
        # stop at once where even an optimistic drain cannot fit what is left of the budget
        n_waiting = int(np.count_nonzero(state.waiting))
        predicted = _drain_gaps_needed(state, n_waiting) * seconds_per_gap
        if predicted > drain_seconds - elapsed:
            when = f"about {predicted:.3g} s at this run's speed" + (
                f", after {elapsed:.3g} s of drain" if elapsed > 0 else "")
            raise _drain_error(law, n_agents, tau, name, state, n_waiting, when, drain_seconds)

    loop_started = time.perf_counter()
    value, stderr = math.nan, math.inf
    while True:
        chunk(state, n_copies, chunk_gaps, True)
        value, stderr = _estimate(state, norm)
        if state.gaps >= min_gaps and stderr <= run.target_rel_stderr * value:
            break
        if state.closed.all():
            break
        check_outlook((time.perf_counter() - loop_started) / (n_copies * state.gaps))
    seconds_per_gap = (time.perf_counter() - loop_started) / (n_copies * state.gaps)
    drain_started = time.perf_counter()
    drain = 64
    while state.waiting.any():
        elapsed = time.perf_counter() - drain_started
        check_outlook(seconds_per_gap, elapsed)
        if elapsed > drain_seconds:
            raise _drain_error(law, n_agents, tau, name, state, int(np.count_nonzero(state.waiting)),
                               f"still waiting after {elapsed:.3g} s", drain_seconds)
        before = state.waiting != 0
        if n_copies * drain <= DRAIN_ELEMENTS:
            m = drain
            chunk(state, n_copies, m, False)  # every copy, doubling: a few rounds in the usual case
            drain *= 2
        else:
            # only the copies still waiting, at most DRAIN_ELEMENTS draws at once
            rows = np.flatnonzero(before)
            m = max(64, DRAIN_ELEMENTS // rows.size)
            sub = CopySums(rows.size)
            sub.waiting, sub.waiting_moment = state.waiting[rows], state.waiting_moment[rows]
            sub.previous_gap, sub.previous_count = state.previous_gap[rows], state.previous_count[rows]
            chunk(sub, rows.size, m, False)
            state.cost[rows] += sub.cost
            state.waiting[rows], state.waiting_moment[rows] = sub.waiting, sub.waiting_moment
            state.previous_gap[rows], state.previous_count[rows] = sub.previous_gap, sub.previous_count
        still = before & (state.waiting != 0)
        state.drain_packets += m * float(np.count_nonzero(still))
        state.drain_delivered += float(np.count_nonzero(before & ~still))
    return _estimate(state, norm)


def run_counting_packets(state: CopySums, chunk: Callable[[CopySums, int, int, bool], None], law: GapLaw,
                         n_agents: int, tau: float, name: str, packets: np.ndarray, lost: np.ndarray,
                         started: float, run: RunSettings) -> EventRun:
    """:func:`run_and_drain`, then the :class:`EventRun` of a simulation whose ``chunk`` counts the packets itself
    (several may start at once: :mod:`cnet_env.evaluation.continuous_slotted`, a carrier-sense window of 0):
    ``load`` from ``packets`` (per copy, filled by ``chunk``), ``loss_rate`` from ``lost``."""
    value, stderr = run_and_drain(state, chunk, law, n_agents, tau, name, run)
    total_packets = float(packets.sum())
    loss_rate = float(lost.sum() / total_packets) if total_packets else math.nan
    return event_run(state, value, stderr, tau * total_packets, loss_rate, run.target_rel_stderr, started)
