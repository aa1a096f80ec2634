"""ET on non-persistent CSMA in continuous time, simulated event by event: no decision grid, no extrapolation.

The grid channel (:class:`cnet_env.sim.channels.CsmaChannel`), its limit dt → 0 and the method are
docs/continuous-time.md, "ET on non-persistent CSMA, event by event". A start does not cancel the MAC's pending
requests, so the state at a start is the set of pending agents and their retry times, a Markov chain rather than a
renewal: :class:`_Csma` steps it gap by gap, vectorised over the copies, and takes the state at each gap's end in
conditional mean (a request pending since before the gap: E[e²] = T, E[e⁴] = 3T²; one that exited at t in the busy
period: 1 + (T − t), 1 + 6(T − t) + 3(T − t)²; an agent still inside: the killed moments at T; a fresh sender:
±Δ). No two starts coincide, so every packet is delivered and each piece stays τ. The run discards
:data:`WARMUP_GAPS` gaps per copy first; the rest is :func:`cnet_env.evaluation.continuous.run_and_drain`'s.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

from cnet_env.evaluation import continuous
from cnet_env.evaluation.continuous_cs import _X_HIGH, _X_LOW, _busy_period, stay_table
from cnet_env.sim.channels import CsmaChannel
from cnet_env.sim.config import ConsensusConfig

#: Gaps per copy simulated and discarded before the measured ones (the pending set's memory of the empty start).
WARMUP_GAPS = 64


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config``: the threshold trigger (declared in the rule's
    own class, a :class:`~cnet_env.evaluation.continuous.ThresholdExit`) on non-persistent CSMA
    (:class:`~cnet_env.sim.channels.CsmaChannel` or a subclass that keeps its rule) with a backoff window > 0, on
    the complete graph with the reset rule."""
    window = config.tau if config.backoff is None else config.backoff
    return (isinstance(continuous.gap_law_of(policy), continuous.ThresholdExit)
            and issubclass(config.channel, CsmaChannel)
            and config.channel.admit is CsmaChannel.admit  # a subclass with its own admission (p-persistent) is not
            and window > 0.0 and config.topology.group_reset)


class _Csma:
    """The copies' pending requests (retry times from the current gap's start, inf: none) and one gap's draws."""

    def __init__(self, n_copies: int, n_agents: int, delta: float, tau: float, window: float) -> None:
        self.retry = np.full((n_copies, n_agents), np.inf)
        self.d2 = delta * delta
        self.slot, self.window = tau / self.d2, window / self.d2
        self.neg_log_tau = _busy_period(self.slot)[0]
        self.q = -math.expm1(-self.neg_log_tau)
        self.stay = stay_table(self.slot, self.window)
        self.law = continuous.exit_time_law()

    def gap(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every copy by one gap: ``(T, E[Σeᵢ(T)²], E[Σeᵢ(T)⁴])`` (Δ = 1; module docstring)."""
        retry, slot, window = self.retry, self.slot, self.window
        r, n = retry.shape
        old = np.isfinite(retry)
        # the busy period: exits of the agents not pending (U < q), at t given t < τ: U is then uniform on (0, q),
        # so 1 − S(t) = U gives P(t <= x | t < τ) = (1 − S(x))/q
        u = rng.random((r, n))
        exits = ~old & (u < self.q)
        exit_time = np.full((r, n), np.inf)
        if exits.any():
            w = -np.log1p(-u[exits])
            with np.errstate(divide="ignore"):
                x = np.clip(np.log(w), _X_LOW, _X_HIGH)
            t = np.minimum(self.law.interpolate(x)[0], slot)
            exit_time[exits] = t
            retry[exits] = t + window * (1.0 - rng.random(t.size))  # uniform on (0, W]
        # retries that find the channel busy draw again
        busy = retry < slot
        while busy.any():
            retry[busy] += window * (1.0 - rng.random(int(busy.sum())))
            busy = retry < slot
        inside = ~old & ~exits
        n_inside = inside.sum(axis=1)
        with np.errstate(divide="ignore"):
            w = self.neg_log_tau + rng.standard_exponential(r) / n_inside
            u_exit, f_exit, g_exit = self.law.interpolate(np.clip(np.log(w), _X_LOW, _X_HIGH))
        fresh_at = np.where(n_inside > 0, np.maximum(u_exit, slot), np.inf)
        first = np.argmin(retry, axis=1)
        retry_at = retry[np.arange(r), first]
        fresh = fresh_at < retry_at
        end = np.where(fresh, fresh_at, retry_at)
        f_end, g_end = f_exit.copy(), g_exit.copy()
        late = np.flatnonzero(~fresh)
        if late.size:
            f_end[late], g_end[late] = self.stay.interpolate(end[late])
        col = end[:, None]
        since = np.where(exits, col - exit_time, 0.0)  # since the exit, for the agents that exited in the busy period
        new = np.where(exits, 1.0 + since, 0.0).sum(axis=1)
        new4 = np.where(exits, 1.0 + 6.0 * since + 3.0 * since * since, 0.0).sum(axis=1)
        n_old = old.sum(axis=1)
        sender = fresh.astype(float)
        still = n_inside - sender
        piece = n_old * end + new + still * f_end + sender
        quartic = n_old * 3.0 * end * end + new4 + still * g_end + sender
        # the start: a retry winner leaves the pending set; every other request waits on, from the new start
        winner = np.flatnonzero(~fresh)
        retry[winner, first[winner]] = np.inf
        retry -= col
        return end, piece, quartic


def simulate(law: continuous.ThresholdExit, n_agents: int, tau: float, backoff: float | None = None,
             **options: Any) -> continuous.EventRun:
    """Simulate ET (the threshold of ``law``) on non-persistent CSMA with backoff window ``backoff`` (``None``: τ)
    event by event until the cost is known to ``target_rel_stderr`` (module docstring). Every packet is delivered, so
    ``loss_rate`` is 0 and the drain ends at once.

    :param law: the trigger's threshold
    :param n_agents: N >= 2
    :param tau: τ in :data:`~cnet_env.evaluation.continuous.TAU_RANGE`
    :param backoff: the window W > 0 (``None``: τ, the channel's default)
    :param options: :class:`~cnet_env.evaluation.continuous.RunSettings`' fields (``rng`` required; defaults here:
        ``chunk_gaps`` 64, ``min_gaps`` about 2¹⁷ in all, at least 256 per copy)
    :return: the run's estimates
    :raises ValueError: for an argument out of range
    """
    if not isinstance(law, continuous.ThresholdExit):
        raise ValueError(f"law must be a ThresholdExit (the threshold trigger), got {law!r}")
    run = continuous.RunSettings(**options)
    continuous.check_system(n_agents, tau)
    window = float(tau if backoff is None else backoff)
    if not 0.0 < window < math.inf:
        raise ValueError(f"backoff must be a finite number > 0 (or None: tau), got {backoff!r}")
    started = time.perf_counter()
    n_copies, rng = run.n_copies, run.rng
    copies = _Csma(n_copies, n_agents, float(law.delta), float(tau), window)
    for _ in range(WARMUP_GAPS):
        copies.gap(rng)
    d2 = copies.d2
    state = continuous.CopySums(n_copies, run.max_time)

    def chunk(target: continuous.CopySums, rows: int, m: int, measured: bool) -> None:
        if rows != n_copies:  # the drain's subsets: never needed, every packet is delivered at once
            raise RuntimeError("the CSMA simulation drains all copies at once")
        gaps, piece, quartic = (np.empty((rows, m)) for _ in range(3))
        for j in range(m):
            gaps[:, j], piece[:, j], quartic[:, j] = copies.gap(rng)
        delivered = np.ones((rows, m), dtype=bool)  # starts never coincide: nothing is lost
        continuous.advance(target, d2 * gaps, d2 * piece, d2 * d2 * quartic / 6.0, delivered, tau, measured)

    # each gap is one vectorised step over the copies: few gaps of many copies, not the renewal simulators' defaults
    run = dataclasses.replace(run, chunk_gaps=64 if run.chunk_gaps is None else run.chunk_gaps,
                              min_gaps=max(256, (1 << 17) // n_copies) if run.min_gaps is None else run.min_gaps)
    value, stderr = continuous.run_and_drain(state, chunk, law, n_agents, tau, "csma", run)
    packets = float(state.measured.sum())
    return continuous.event_run(state, value, stderr, tau * packets, 0.0, run.target_rel_stderr, started)
