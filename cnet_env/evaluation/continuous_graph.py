"""ET and random sending on a general communication graph in continuous time, event by event: no grid.

The grid system (docs/model.md, general communication graphs), its limit dt → 0 and the method are
docs/continuous-time.md, "On a general graph, event by event". In short: with xᵢ = cᵢ + eᵢ (c piecewise constant,
e Brownian between restarts) the segments' signs are symmetric and independent of the event history H (start
times, senders, verdicts), so c given H has mean 0 and a covariance Σ that every event moves by a linear map, and
E[xᵀLx | H] = tr(L·Σ_cc) + Σᵢ L_ii·E[eᵢ²]. :class:`_Copies` carries Σ over (c, each sender's packet in flight), a
(2N × 2N) matrix per copy: a start by j adds each hearer's segment variance (Δ²·m₂(a)/S(a) for a survivor of the
threshold, Δ² for the sender, a for random sending) and copies c_j's row to the packet's; a delivered reception
j → k replaces row and column k by (1 − γ)·(row k) + γ·(the packet's row). tr(L·Σ_cc) is integrated exactly
between events, ∫eᵢ² over a segment in conditional mean of eᵢ(end)⁴/6 (Itô: each end is a stopping time of eᵢ's
own motion, which the other agents' starts do not look at); a segment cut by the edge of the measured window enters
with its e⁴/6, subtracted at the window's start and added at its end. Only the event times, senders and coins are
drawn (an agent's next exit is drawn at every restart; a restart before it discards it, the segment then only
survived, which is what its variance conditions on); one slot per sender holds its packet in flight (a sender
that starts again within τ loses both, so an overwritten packet is counted lost).

The run: copies start in consensus; the measured window opens after :data:`WARMUP_RELAXATIONS` relaxation times
1/(γ·ν·λ₂), ν measured over a pilot of :data:`PILOT_RECEPTIONS` receptions per arc (λ₂'s mode is the slowest of
the mean dynamics; pair disagreements relax at least as fast), and grows until the target or ``max_time``; the
answer is the pooled time average over the copies' common window, its standard error between copies.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from cnet_env.evaluation import continuous
from cnet_env.evaluation.continuous_cs import StayTable, stay_table
from cnet_env.sim.channels import CHANNELS, Channel
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.topology import EventGraph, Topology

#: Relaxation times 1/(γ·ν·λ₂) simulated before the measured window opens (e^−12 ≈ 6e-6 of the start left).
WARMUP_RELAXATIONS = 12.0
#: Starts per copy in the shortest measured window (by default; see :func:`simulate`'s ``min_window``).
MIN_STARTS = 512
#: Delivered receptions per arc (mean over copies) of the pilot that measures ν.
PILOT_RECEPTIONS = 16.0
#: Ages (in Δ²) beyond which a survivor's moments are held constant (S(40) = e^−49: the trigger fires first), and
#: the end of the finer table of the young ones (:func:`survivor_tables`).
_MAX_AGE, _YOUNG = 40.0, 1.0
#: Exit times drawn at once (:meth:`_Copies._next_gaps`).
_POOL = 1 << 16
#: Events between exact recomputations of tr(L·Σ) (the running sum's rounding stays near 1e-13 relative).
_RESYNC = 256


def survivor_tables() -> tuple[StayTable, StayTable]:
    """m₂/S and m₄/S of a survivor (Δ = 1) on two :class:`~cnet_env.evaluation.continuous_cs.StayTable`: ages in
    [0, :data:`_YOUNG`] (where the exit hazard turns on and one table over all ages erred by 3e-4) and up to
    :data:`_MAX_AGE`; both within :data:`~cnet_env.evaluation.continuous.TABLE_RTOL` at every midpoint (tests)."""
    with np.errstate(divide="ignore"):  # the first knot is u = 0 (S = 1, the moments 0)
        young = stay_table(0.0, _YOUNG)
    return young, stay_table(_YOUNG, _MAX_AGE - _YOUNG)


def graph_channels() -> tuple[str, ...]:
    """The registered channels :func:`simulate` runs on: an event form (every request starts at once) and
    receptions lost by interference only (``aloha``). On ``ideal`` and ``bernoulli`` one sender's packets may
    overlap in flight and all arrive, which the one packet slot per sender here does not hold."""
    return tuple(name for name, cls in CHANNELS.items() if _runs_on(cls))


def _runs_on(channel: type[Channel]) -> bool:
    return channel.has_event_form() and channel.reception_loss == "interference"


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config``: a rule whose own class declares
    ``time_model = "event"`` with the threshold's or random sending's gap law, on a channel of
    :func:`graph_channels`, on a topology whose receptions have fates of their own and that restarts eᵢ locally
    (:attr:`cnet_env.sim.topology.Topology.receiver_event_form`: a general graph, any mixing γ and cost graph)."""
    law = continuous.gap_law_of(policy)
    return (isinstance(law, (continuous.ThresholdExit, continuous.PoissonStarts))
            and _runs_on(config.channel) and config.topology.receiver_event_form)


@dataclass
class _Counts:
    """The measured window's counters, per copy."""

    starts: np.ndarray
    packets: np.ndarray
    lost: np.ndarray


class _Copies:
    """R copies of the event-driven system on one graph (see the module docstring)."""

    def __init__(self, n_copies: int, graph: EventGraph, tau: float, law: continuous.ThresholdExit |
                 continuous.PoissonStarts, rng: np.random.Generator) -> None:
        n = graph.degree.size
        self.r, self.n, self.tau, self.rng, self.law = n_copies, n, float(tau), rng, law
        self.gamma = graph.mixing
        self.degree = graph.degree
        self.dmax = int(self.degree.max())
        self.neighbours = graph.neighbours
        # the hearers of each sender's start: itself (column 0), then its neighbours
        self.hearers = np.concatenate([np.arange(n)[:, None], self.neighbours], axis=1)
        self.hearer_valid = np.concatenate([np.ones((n, 1), dtype=bool),
                                            np.arange(self.dmax)[None, :] < self.degree[:, None]], axis=1)
        self.lap = graph.laplacian.astype(float)
        self.lap_diag = np.diag(self.lap).copy()
        self.threshold = isinstance(law, continuous.ThresholdExit)
        self.d2 = float(law.delta) ** 2 if isinstance(law, continuous.ThresholdExit) else 1.0
        if self.threshold:
            self.tables = survivor_tables()
        r = n_copies
        self.rows = np.arange(r)
        self.t = np.zeros(r)
        self.sigma = np.zeros((r, 2 * n, 2 * n))
        self.rate = np.zeros(r)  # tr(L·Σ_cc)
        self.restart = np.zeros((r, n))
        self.heard = np.full((r, n), -np.inf)  # the last start each agent heard
        self.times = np.full((r, 2 * n), np.inf)  # next trigger of each agent, then arrival of each sender's packet
        self.sent_at = np.zeros((r, n))
        self.clean = np.zeros((r, n, max(self.dmax, 1)), dtype=bool)  # each reception unspoilt at its start
        self._pool, self._used = np.zeros(0), 0
        self.times[:, :n] = self._next_gaps(r * n).reshape(r, n)
        self.events = 0
        self.received = np.zeros(r)  # delivered receptions, from the run's start
        self.started = np.zeros(r)  # starts, from the run's start

    def _next_gaps(self, size: int) -> np.ndarray:
        """``size`` times to the next own start (the threshold: the exit of a fresh motion; random: exponential),
        taken in order from a pool drawn in bulk (the per-call cost of the table dominated otherwise)."""
        if self._used + size > self._pool.size:
            if isinstance(self.law, continuous.ThresholdExit):
                fresh = self.d2 * continuous.exit_time_law().draw(self.rng, (_POOL,), 1)[0]
            else:
                fresh = self.rng.standard_exponential(_POOL) / self.law.rate
            self._pool, self._used = np.concatenate([self._pool[self._used:], fresh]), 0
        out = self._pool[self._used:self._used + size]
        self._used += size
        return out

    def segment_moments(self, age: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(E[v²], E[v⁴]) of segments that survived to ``age`` (not ended by their own trigger)."""
        if self.threshold:
            u = age / self.d2
            young, old = self.tables
            f, g = young.interpolate(u)
            late = u > _YOUNG
            if late.any():
                f[late], g[late] = old.interpolate(u[late])  # clipped at _MAX_AGE
            return self.d2 * f, self.d2 * self.d2 * g
        return age, 3.0 * age * age

    def open_quartic(self, rows: np.ndarray, at: np.ndarray) -> np.ndarray:
        """Σᵢ L_ii·E[eᵢ(at)⁴]/6 of the segments in progress at ``at`` (per row)."""
        if not rows.size:
            return np.zeros(0)
        _, q = self.segment_moments(at[:, None] - self.restart[rows])
        return (q * self.lap_diag).sum(axis=1) / 6.0

    def step(self, window_start: float, counts: _Counts, active: np.ndarray | None = None) -> np.ndarray:
        """Process the next event of each ``active`` copy (default all; the others stand still); return the cost
        it adds to the window that opens at ``window_start`` (tr(L·Σ) over the time since the previous event inside
        the window, and the quartic terms of the segments that end, where the event lies in it)."""
        n = self.n
        index = self.times.argmin(axis=1)
        t_new = self.times[self.rows, index]
        if active is not None:
            t_new = np.where(active, t_new, self.t)
        cost = self.rate * np.maximum(t_new - np.maximum(self.t, window_start), 0.0)
        self.t = t_new
        in_window = t_new >= window_start
        starting = index < n
        moving = np.ones(self.r, dtype=bool) if active is None else active
        s = np.flatnonzero(starting & moving)
        if s.size:
            cost[s] += self._start(s, index[s], in_window, counts)
        a = np.flatnonzero(~starting & moving)
        if a.size:
            self._arrive(a, index[a] - n, in_window, counts)
        self.events += 1
        if self.events % _RESYNC == 0:
            self.rate = np.einsum("ab,rab->r", self.lap, self.sigma[:, :n, :n])
        return cost

    def boundary(self, at: float) -> np.ndarray:
        """The copies whose next event lies at or beyond ``at`` while they are still before it (call before
        :meth:`step`: the state is then the one in force at ``at``)."""
        return np.flatnonzero((self.t < at) & (self.times.min(axis=1) >= at))

    def _start(self, s: np.ndarray, j: np.ndarray, in_window: np.ndarray, counts: _Counts) -> np.ndarray:
        """Starts by ``j`` in copies ``s``: restarts of every hearer, the packet's slot; returns the quartic cost."""
        n, t = self.n, self.t[s]
        measured = in_window[s]
        # every hearer (the sender in column 0, then its neighbours) as one flat list of (copy, agent) pairs
        valid = self.hearer_valid[j]
        which, column = np.nonzero(valid)
        rows, k, at = s[which], self.hearers[j[which], column], t[which]
        sender = column == 0
        var, q = self.segment_moments(at - self.restart[rows, k])
        if self.threshold:  # the sender's own segment ended at its exit, at ±Δ
            var[sender], q[sender] = self.d2, self.d2 * self.d2
        heard_at = ~sender
        # a reception is spoilt at its start by another start heard there less than τ before
        self.clean[rows[heard_at], j[which[heard_at]], column[heard_at] - 1] = (
            at[heard_at] - self.heard[rows[heard_at], k[heard_at]] >= self.tau)
        quartic = np.bincount(which, weights=self.lap_diag[k] * q, minlength=s.size) / 6.0
        self.sigma[rows, k, k] += var
        self.rate += np.bincount(rows, weights=self.lap_diag[k] * var, minlength=self.r)
        self.restart[rows, k] = at
        self.heard[rows, k] = at
        if self.threshold:
            self.times[rows, k] = at + self._next_gaps(rows.size)
        else:
            self.times[s, j] = t + self._next_gaps(s.size)
        # the packet: an earlier one of the same sender still in flight is lost (its neighbours heard this start)
        old = np.isfinite(self.times[s, n + j]) & measured
        counts.lost[s[old]] += 1
        counts.packets[s[old]] += 1
        self.sigma[s, n + j, :] = self.sigma[s, j, :]
        self.sigma[s, :, n + j] = self.sigma[s, :, j]
        self.sent_at[s, j] = t
        self.times[s, n + j] = t + self.tau
        self.started[s] += 1
        counts.starts[s[measured]] += 1
        return np.where(measured, quartic, 0.0)

    def _arrive(self, a: np.ndarray, j: np.ndarray, in_window: np.ndarray, counts: _Counts) -> None:
        """Arrivals of the packets of ``j`` in copies ``a``: each neighbour's verdict and reception."""
        n, gamma = self.n, self.gamma
        sent = self.sent_at[a, j]
        lost = np.zeros(a.size, dtype=bool)
        for d in range(self.dmax):
            has = self.degree[j] > d
            rows, sender = a[has], j[has]
            k = self.neighbours[sender, d]
            # unspoilt at its start, and no later start heard at k while it flew
            ok = self.clean[rows, sender, d] & (self.heard[rows, k] == sent[has])
            lost[np.flatnonzero(has)[~ok]] = True
            rows, k, sender = rows[ok], k[ok], sender[ok]
            self.received[rows] += 1
            if not rows.size:
                continue
            old = self.sigma[rows, k, :]
            packet = self.sigma[rows, n + sender, :]
            new = packet.copy() if gamma == 1.0 else (1.0 - gamma) * old + gamma * packet
            picked = np.arange(rows.size)
            new_kk = (1.0 - gamma) * new[picked, k] + gamma * new[picked, n + sender]
            new[picked, k] = new_kk
            change = new[:, :n] - old[:, :n]
            self.rate[rows] += 2.0 * np.einsum("ab,ab->a", self.lap[k], change) - self.lap_diag[k] * change[picked, k]
            self.sigma[rows, k, :] = new
            self.sigma[rows, :, k] = new
        self.times[a, n + j] = np.inf
        measured = in_window[a]
        counts.packets[a[measured]] += 1
        counts.lost[a[measured & lost]] += 1


def relaxation_time(graph: EventGraph, receptions_per_arc_time: float) -> float:
    """1/(γ·ν·λ₂): the slowest relaxation of the mean disagreement at ν delivered receptions per arc and unit time
    (λ₂ the communication graph's algebraic connectivity)."""
    return 1.0 / (graph.mixing * receptions_per_arc_time * graph.connectivity)


def simulate(law: continuous.ThresholdExit | continuous.PoissonStarts, topology: Topology[Any], tau: float,
             mac: str | type[Channel] = "aloha", *, min_window: float | None = None,
             warmup_time: float | None = None, **options: Any) -> continuous.EventRun:
    """Simulate ``law`` on the graph ``topology`` event by event until the cost is known to ``target_rel_stderr``
    (module docstring).

    :param law: :class:`~cnet_env.evaluation.continuous.ThresholdExit` or
        :class:`~cnet_env.evaluation.continuous.PoissonStarts`
    :param topology: a general graph's topology (``config.topology``, whose
        :meth:`~cnet_env.sim.topology.Topology.event_graph` gives its graph, γ and cost Laplacian)
    :param tau: the transmission time τ
    :param mac: a channel of :func:`graph_channels` (its name or registered class)
    :param min_window: measure at least this long (default: the warm-up's length, and at least
        :data:`MIN_STARTS` starts per copy at the pilot's rate, or 2¹⁹ starts in all: a stopping rule that looks
        at the estimate early stops more often where a copy has not met its rare long excursions yet, which
        biased a run of about 100 starts per copy low by 4 %)
    :param warmup_time: the warm-up (default: :data:`WARMUP_RELAXATIONS` relaxation times, measured)
    :param options: :class:`~cnet_env.evaluation.continuous.RunSettings`' fields (``rng`` required; ``max_time``
        includes the warm-up; ``min_gaps`` and ``chunk_gaps`` count a renewal's gaps and are refused)
    :return: the run's estimates (``gaps``: measured starts per copy)
    :raises ValueError: for an argument out of range, or where the pilot sees no reception delivered
    """
    channel = continuous.channel_with_form(mac, _runs_on, graph_channels(), "the event-by-event simulation on a "
                                           "graph (an event form, receptions lost by interference)")
    if not topology.receiver_event_form:
        raise TypeError(f"topology must be a general graph's (receiver_event_form: each reception its own fate), "
                        f"got {topology!r}")
    graph = topology.event_graph()
    run = continuous.RunSettings(**options)
    continuous.check_system(topology.n_agents, tau)
    given = [key for key in ("min_gaps", "chunk_gaps") if getattr(run, key) is not None]
    if given:
        raise ValueError(f"{', '.join(given)} count the gaps of a renewal simulation; a general graph's "
                         "event-by-event run measures a window of starts instead: leave them out")
    n_copies, rng, target_rel_stderr, max_time = run.n_copies, run.rng, run.target_rel_stderr, run.max_time
    started = time.perf_counter()
    copies = _Copies(n_copies, graph, tau, law, rng)
    r = n_copies
    counts = _Counts(np.zeros(r), np.zeros(r), np.zeros(r))
    if warmup_time is None:
        # the pilot: delivered receptions per arc and unit time, for the relaxation time
        while (copies.received.sum() < PILOT_RECEPTIONS * graph.n_arcs * r
               and float(copies.t.min()) < max_time):
            for _ in range(64):
                copies.step(math.inf, counts)
        if copies.received.sum() <= 0.0:
            raise ValueError(f"no reception was delivered in {float(copies.t.min()):.3g} of simulated time on "
                             f"{channel.name}: lower the load or pass warmup_time")
        nu = float(copies.received.sum()) / (graph.n_arcs * float(copies.t.sum()))
        start_rate = float(copies.started.sum()) / float(copies.t.sum())
        # beyond every copy's pilot, so that each crosses the window's start
        warmup_time = max(1.01 * float(copies.t.max()), WARMUP_RELAXATIONS * relaxation_time(graph, nu))
    elif not warmup_time > 0.0:
        raise ValueError(f"warmup_time must be > 0, got {warmup_time!r}")
    else:
        start_rate = 0.0
    window_start = float(warmup_time)
    if not max_time > window_start:  # no window to measure: every copy is already past its end
        raise ValueError(f"max_time must exceed the warm-up, {window_start:.4g} of simulated time here, got "
                         f"max_time={max_time:g} (evaluate's max_steps·dt): raise it, or pass a shorter warmup_time")
    if min_window is None:
        starts = max(MIN_STARTS, (1 << 19) // r)
        min_window = max(window_start, starts / start_rate if start_rate > 0.0 else 0.0)
    min_window = float(min_window)
    if not min_window > 0.0:
        raise ValueError(f"min_window must be > 0, got {min_window!r}")
    # the window's start: the segments open there enter with −e⁴/6 (their end brings +e⁴/6)
    acc = np.zeros(r)
    opened = np.zeros(r, dtype=bool)
    while not opened.all():
        rows = copies.boundary(window_start)
        rows = rows[~opened[rows]]  # a copy standing at the boundary is found again: count it once
        acc[rows] -= copies.open_quartic(rows, np.full(rows.size, window_start))
        opened[rows] = True
        acc += copies.step(window_start, counts, ~opened)
    check = min(max_time, window_start + min_window)
    norm = topology.cost_normalization(tau)
    while True:
        # every copy's window closed at the check time: the open segments enter with +e⁴/6 there
        snapshot = np.zeros(r)
        closed = np.zeros(r, dtype=bool)  # every copy stands still at its last event before the check time
        while not closed.all():
            rows = copies.boundary(check)
            rows = rows[~closed[rows]]
            snapshot[rows] = (acc[rows] + copies.rate[rows] * (check - np.maximum(copies.t[rows], window_start))
                              + copies.open_quartic(rows, np.full(rows.size, check)))
            closed[rows] = True
            acc += copies.step(window_start, counts, ~closed)
        length = check - window_start
        value = float(snapshot.mean() / (norm * length))
        stderr = float(snapshot.std(ddof=1) / (math.sqrt(r) * norm * length))
        if stderr <= target_rel_stderr * value or check >= max_time:
            break
        # grow the window by what the standard error asks for (∝ 1/√length), at least by a quarter
        want = length * (stderr / (target_rel_stderr * value)) ** 2
        check = min(max_time, window_start + max(1.25 * length, 1.1 * want))
    packets = float(counts.packets.sum())
    time_total = r * (check - window_start)  # the counts hold the events in [window start, check)
    return continuous.EventRun(
        normalized_cost=value,
        stderr=stderr,
        load=float(counts.starts.sum() * tau / time_total),
        loss_rate=float(counts.lost.sum() / packets) if packets else math.nan,
        n_copies=r,
        gaps=int(counts.starts.sum() // r),
        sim_time=check - window_start,
        target_reached=bool(stderr <= target_rel_stderr * value),
        wall_time=time.perf_counter() - started,
    )
