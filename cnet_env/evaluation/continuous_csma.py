"""ET on non-persistent CSMA in continuous time, simulated event by event: no decision grid, no extrapolation.

**The grid channel and its limit dt → 0.** ``csma`` (:class:`cnet_env.sim.channels.CsmaChannel`, docs/model.md): a
request that senses the channel busy (a transmission started less than τ ago) is deferred, retries after a backoff
uniform on 1…W/dt steps, and again after a new one while the channel stays busy; the request stays pending until
it starts (the agent's later triggers are the same request), and starts in one step are all lost. As dt → 0 (τ, Δ
and W > 0 fixed) the backoffs become uniform on (0, W] and two starts never coincide, so no packet is lost; what
remains, and is simulated here:

* a start at s restarts every e (Assumption 4) and holds the channel on [s, s + τ); the pending requests are
  *not* cancelled (the MAC holds them), so the state at a start is the set of pending agents and their retry
  times, a Markov chain rather than a renewal;
* during the busy period each agent not pending exits (−Δ, Δ) with probability q = 1 − S(τ), at a time t drawn
  from the first-passage law given t < τ, and retries after t + U(0, W]; every retry inside the busy period is
  drawn again from there;
* after τ the next start is the first of the agents' retries (one of them starts) and the first exit of the
  agents still inside, which start at once (the channel is idle).

Per gap the state at its end is taken in conditional mean given what was drawn (Δ = 1, T the gap): an agent
pending since before the gap's start has diffused freely since it (its trigger is not looked at): E[e²] = T,
E[e⁴] = 3T²; one that exited at t inside the busy period: 1 + (T − t) and 1 + 6(T − t) + 3(T − t)²; one still
inside: mⱼ(T)/S(T) (killed moments, on :class:`~cnet_env.evaluation.continuous.ExitTimeLaw`'s table where its exit
ends the gap, on :class:`~cnet_env.evaluation.continuous_cs.StayTable` where a retry does); a fresh sender sits at
±Δ. Every packet is delivered (no two starts coincide), so each piece stays τ and the cost is
:func:`cnet_env.evaluation.continuous.advance`'s Σ(P·τ + Q/6)/(τN·ΣT) (unbiased with the conditional means: the
pieces' stay does not depend on them). The run starts with nobody pending and discards :data:`WARMUP_GAPS` gaps
per copy before it measures (the chain forgets its start within a few gaps); the rest (stopping rule, standard error
between copies, time cap) is :func:`cnet_env.evaluation.continuous.run_and_drain`'s.
"""

from __future__ import annotations

import math
import time

import numpy as np

from cnet_env.evaluation import continuous
from cnet_env.evaluation.continuous_cs import _X_HIGH, _X_LOW, _busy_period, stay_table
from cnet_env.sim.channels import CsmaChannel
from cnet_env.sim.config import ConsensusConfig

#: Gaps per copy simulated and discarded before the measured ones (the pending set's memory of the empty start).
WARMUP_GAPS = 64


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config``: the threshold trigger (a rule whose own class
    declares ``time_model = "event"`` with a :class:`~cnet_env.evaluation.continuous.ThresholdExit`) on non-persistent
    CSMA (:class:`~cnet_env.sim.channels.CsmaChannel` or a subclass that keeps its rule) with a backoff window > 0,
    on the complete graph with the reset rule (mixing 1)."""
    window = config.tau if config.backoff is None else config.backoff
    return (
        isinstance(continuous.gap_law_of(policy), continuous.ThresholdExit)
        and issubclass(config.channel, CsmaChannel)
        and config.channel.admit is CsmaChannel.admit  # a subclass with its own admission (p-persistent) is not
        and window > 0.0
        and config.topology.group_reset
    )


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


def simulate(
    law: continuous.ThresholdExit,
    n_agents: int,
    tau: float,
    backoff: float | None = None,
    *,
    n_copies: int = 128,
    rng: np.random.Generator,
    target_rel_stderr: float = 0.005,
    max_time: float = math.inf,
    chunk_gaps: int | None = None,
    min_gaps: int | None = None,
) -> continuous.EventRun:
    """Simulate ET (the threshold of ``law``) on non-persistent CSMA with backoff window ``backoff`` (``None``: τ)
    event by event until the cost is known to ``target_rel_stderr`` (module docstring). Every packet is delivered, so
    ``loss_rate`` is 0 and the drain ends at once.

    :param law: the trigger's threshold
    :param n_agents: N >= 2
    :param tau: τ in :data:`~cnet_env.evaluation.continuous.TAU_RANGE`
    :param backoff: the window W > 0 (``None``: τ, the channel's default)
    :param n_copies: independent copies (>= 2)
    :param rng: the generator every draw comes from
    :param target_rel_stderr: stop once the standard error is below this fraction of the estimate
    :param max_time: the simulated time per copy (a copy stops with the gap in progress then)
    :param chunk_gaps: gaps per copy between checks of the stopping rule (``None``: 64)
    :param min_gaps: measure at least this many gaps per copy (``None``: about 2¹⁷ in all, at least 256 per copy)
    :return: the run's estimates
    :raises ValueError: for an argument out of range
    """
    if not isinstance(law, continuous.ThresholdExit):
        raise ValueError(f"law must be a ThresholdExit (the threshold trigger), got {law!r}")
    continuous.check_run_arguments(n_agents, tau, n_copies, max_time, 0.0)
    window = float(tau if backoff is None else backoff)
    if not 0.0 < window < math.inf:
        raise ValueError(f"backoff must be a finite number > 0 (or None: tau), got {backoff!r}")
    started = time.perf_counter()
    copies = _Csma(n_copies, n_agents, float(law.delta), float(tau), window)
    for _ in range(WARMUP_GAPS):
        copies.gap(rng)
    d2 = copies.d2
    state = continuous.CopySums(n_copies, max_time)

    def chunk(target: continuous.CopySums, rows: int, m: int, measured: bool) -> None:
        if rows != n_copies:  # the drain's subsets: never needed, every packet is delivered at once
            raise RuntimeError("the CSMA simulation drains all copies at once")
        gaps, piece, quartic = (np.empty((rows, m)) for _ in range(3))
        for j in range(m):
            gaps[:, j], piece[:, j], quartic[:, j] = copies.gap(rng)
        delivered = np.ones((rows, m), dtype=bool)  # starts never coincide: nothing is lost
        continuous.advance(target, d2 * gaps, d2 * piece, d2 * d2 * quartic / 6.0, delivered, tau, measured)

    # each gap is one vectorised step over the copies: few gaps of many copies, not the renewal simulators' defaults
    chunk_gaps = 64 if chunk_gaps is None else chunk_gaps
    min_gaps = max(256, (1 << 17) // n_copies) if min_gaps is None else min_gaps
    value, stderr = continuous.run_and_drain(
        state, chunk, law, n_agents, tau, "csma", target_rel_stderr=target_rel_stderr, chunk_gaps=chunk_gaps,
        min_gaps=min_gaps, drain_seconds=continuous.DRAIN_SECONDS)
    packets = float(state.measured.sum())
    return continuous.event_run(state, value, stderr, tau * packets, 0.0, target_rel_stderr, started)
