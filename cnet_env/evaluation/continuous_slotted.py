"""ET (and random sending) on slotted ALOHA in continuous time, simulated slot by slot: no decision grid, no
extrapolation.

The system and the method are docs/continuous-time.md, "Slot by slot": starts only at the slot boundaries k·τ, a
request between them waits for the next one, two or more starts at one boundary are all lost. With T = minᵢ Tᵢ
the first of N exits from (−Δ, Δ), a gap is G = τ·K, K = ⌈T/τ⌉, closed by the M = #{i : Tᵢ ≤ Kτ} agents that
start there; the gaps are i.i.d. Per gap the simulation draws K and M exactly (:meth:`SlotTable.draw`,
:func:`binomial_by_first_success`), takes the state at the boundary in conditional mean given (K, M) from the
killed moments at the slot boundaries (:class:`SlotTable`, computed directly, no interpolation: the only
approximation is the killed moments' own accuracy, far below :data:`cnet_env.evaluation.continuous.TABLE_RTOL`,
the bound reported as ``discretization_error``), asks the channel
class for the verdict (:meth:`~cnet_env.sim.channels.Channel.event_slot_delivered`: delivered iff M = 1), and runs
on :mod:`cnet_env.evaluation.continuous`'s bookkeeping (:func:`~cnet_env.evaluation.continuous.advance`) and loop
(:func:`~cnet_env.evaluation.continuous.run_and_drain`). Random sending has the same form with exponential
requests and the noise unconditioned (:func:`poisson_slots`). The closed form
:func:`cnet_env.theory.et_slotted_aloha_cost_exact` (derived by another route) is the check, not used here.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from cnet_env.evaluation import continuous
from cnet_env.sim.channels import CHANNELS, Channel
from cnet_env.sim.config import ConsensusConfig

#: Most slot-boundary entries :class:`SlotTable` computes at once (bounds the killed moments' quadrature arrays).
_TABLE_BLOCK = 4096


def slot_channels() -> tuple[str, ...]:
    """The registered channels with a slot event form (:meth:`cnet_env.sim.channels.Channel.has_slot_event_form`:
    ``slotted_aloha``), on which :func:`simulate` applies."""
    return tuple(name for name, cls in CHANNELS.items() if cls.has_slot_event_form())


#: The gap laws :func:`simulate` knows in slotted form: the threshold (module docstring) and Poisson requests
#: (:func:`poisson_slots`).
SLOT_LAWS: tuple[type, ...] = (continuous.ThresholdExit, continuous.PoissonStarts)


def supports(policy: object, config: ConsensusConfig) -> bool:
    """Whether :func:`simulate` answers for ``policy`` on ``config``: a rule whose own class declares
    ``time_model = "event"`` with a gap law of :data:`SLOT_LAWS`, on a channel with a slot event form, on the
    complete graph with the reset rule."""
    return (isinstance(continuous.gap_law_of(policy), SLOT_LAWS) and config.channel.has_slot_event_form()
            and config.topology.group_reset)


class SlotTable:
    """−log S(kτ), and per slot k the conditional moments of the state at its closing boundary (Δ = 1), for
    k = 0, 1, …, grown on demand (:meth:`cover`).

    ``exit_square[k]``, ``exit_quartic[k]``: E[e(kτ)ʲ | the agent exited in ((k − 1)τ, kτ]] for j = 2, 4;
    ``stay_square[k]``, ``stay_quartic[k]``: E[e(kτ)ʲ | it survived to kτ] (module docstring).

    :param slot: τ/Δ² > 0
    """

    def __init__(self, slot: float) -> None:
        if not (isinstance(slot, float) and 0.0 < slot < math.inf):
            raise ValueError(f"slot must be a float in (0, inf) (tau/delta**2), got {slot!r}")
        self.slot = slot
        self.neg_log_survival = np.zeros(1)
        self.stay_square = np.zeros(1)
        self.stay_quartic = np.zeros(1)
        self.exit_square = np.ones(1)  # slot 0 never holds an exit: a placeholder
        self.exit_quartic = np.ones(1)

    def cover(self, w: float) -> None:
        """Extend the table until −log S(kτ) > ``w`` at its last entry (every K with E/N <= ``w`` is then in it)."""
        while self.neg_log_survival[-1] <= w:
            n = self.neg_log_survival.size
            u = np.arange(n, 2 * n + 63, dtype=float) * self.slot  # doubling: O(size) work in all
            neg_log = continuous.neg_log_survival(u)
            blocks = [continuous.killed_moments(u[i:i + _TABLE_BLOCK]) for i in range(0, u.size, _TABLE_BLOCK)]
            s, m2, m4 = (np.concatenate(parts) for parts in zip(*blocks, strict=True))
            f, g = m2 / s, m4 / s
            # the previous boundary of each new slot
            f_prev = np.concatenate([self.stay_square[-1:], f[:-1]])
            g_prev = np.concatenate([self.stay_quartic[-1:], g[:-1]])
            exit_prob = -np.expm1(np.concatenate([self.neg_log_survival[-1:], neg_log[:-1]]) - neg_log)
            tau = self.slot
            with np.errstate(divide="ignore", invalid="ignore"):
                square = (f_prev + tau - f * (1.0 - exit_prob)) / exit_prob
                quartic = (g_prev + 6.0 * tau * f_prev + 3.0 * tau * tau - g * (1.0 - exit_prob)) / exit_prob
            # an exited agent sits at ±1 and diffuses for r in [0, τ] more: e² in [1, 1 + τ] in mean, e⁴ in
            # [1, 1 + 6τ + 3τ²]; the clip only acts where the exit probability is so small (e^−500 in the first
            # slots of a short τ) that the difference above has no digits left, slots never drawn in practice
            square = np.clip(np.nan_to_num(square, nan=1.0 + 0.5 * tau), 1.0, 1.0 + tau)
            quartic = np.clip(np.nan_to_num(quartic, nan=1.0 + 3.0 * tau), 1.0, 1.0 + 6.0 * tau + 3.0 * tau * tau)
            rising = np.maximum.accumulate(np.maximum(neg_log, self.neg_log_survival[-1]))  # for searchsorted
            self.neg_log_survival = np.concatenate([self.neg_log_survival, rising])
            self.stay_square = np.concatenate([self.stay_square, f])
            self.stay_quartic = np.concatenate([self.stay_quartic, g])
            self.exit_square = np.concatenate([self.exit_square, square])
            self.exit_quartic = np.concatenate([self.exit_quartic, quartic])

    def draw(self, rng: np.random.Generator, shape: tuple[int, ...], n_agents: int
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(K, M, E[Σeᵢ(G)² | K, M], E[Σeᵢ(G)⁴ | K, M]/6)`` of ``shape`` i.i.d. gaps (Δ = 1; module docstring)."""
        w = rng.standard_exponential(shape) / n_agents  # −log S(T) of the first exit T
        self.cover(float(w.max()))
        k = np.searchsorted(self.neg_log_survival, w, side="right")
        # np.take: a fifth of fancy indexing's time here
        others = np.clip(-np.expm1(w - np.take(self.neg_log_survival, k)), 0.0, 1.0)  # each other's exit by Kτ
        m = 1 + binomial_by_first_success(rng, n_agents - 1, others)
        stay = n_agents - m
        piece = m * np.take(self.exit_square, k) + stay * np.take(self.stay_square, k)
        quartic = (m * np.take(self.exit_quartic, k) + stay * np.take(self.stay_quartic, k)) / 6.0
        return k, m, piece, quartic


def binomial_by_first_success(rng: np.random.Generator, n: int, p: np.ndarray) -> np.ndarray:
    """Binomial(``n``, ``p``) draws, exactly, with one uniform per draw and a binomial draw only where the result is
    not 0 (``rng.binomial`` costs ~180 ns a draw; at low load almost every draw is 0).

    With q = 1 − p and U uniform the result is 0 where U < qⁿ; elsewhere (U − qⁿ)/(1 − qⁿ) is uniform, and it
    gives the first success J among the n trials, truncated to J <= n: P(J <= j | J <= n) = (1 − qʲ)/(1 − qⁿ), so
    J = ⌈log(1 − U + qⁿ)/log q⌉, and the result is 1 + Binomial(n − J, p) over the trials after it.

    :param rng: the generator
    :param n: trials, an integer >= 0
    :param p: success probabilities in [0, 1] (any shape)
    :return: int64 counts of the shape of ``p``
    """
    u = rng.random(p.shape)
    none = (1.0 - p) ** n  # P(no success)
    out = np.zeros(p.shape, dtype=np.int64)
    some = np.flatnonzero(u >= none)
    if some.size:
        u_s, none_s, p_s = np.take(u, some), np.take(none, some), np.take(p, some)
        with np.errstate(divide="ignore", invalid="ignore"):
            first = np.ceil(np.log1p(none_s - u_s) / np.log1p(-p_s))  # log q = −inf where p = 1
        first = np.clip(np.nan_to_num(first, nan=1.0, posinf=float(n)), 1, n).astype(np.int64)
        out.ravel()[some] = 1 + rng.binomial(n - first, p_s)
    return out


def poisson_slots(rng: np.random.Generator, shape: tuple[int, ...], n_agents: int, rate: float, tau: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The slotted form of independent Poisson requests at ``rate`` per agent (random sending): the first request
    comes after T, exponential with rate N·rate, so K = ⌈T/τ⌉; each other agent, memoryless, requests in
    (T, Kτ] with probability 1 − exp(−rate·(Kτ − T)); the rule never looks at the noise, so eᵢ(G) ~ N(0, G)
    with G = Kτ: E[Σeᵢ² | G] = N·G and E[Σeᵢ⁴ | G]/6 = N·G²/2 (in time units, as :meth:`SlotTable.draw`'s
    scaled by Δ).

    :return: ``(K, M, E[P | K], E[Q | K]/6)`` of ``shape`` i.i.d. gaps
    """
    first = rng.standard_exponential(shape) / (n_agents * rate)
    k = np.maximum(np.ceil(first / tau), 1.0)
    others = -np.expm1(-rate * (k * tau - first))
    m = 1 + binomial_by_first_success(rng, n_agents - 1, np.clip(others, 0.0, 1.0))
    gap = k * tau
    return k.astype(np.int64), m, n_agents * gap, 0.5 * n_agents * gap * gap


def process_slots(state: continuous.CopySums, slots: np.ndarray, counts: np.ndarray, piece: np.ndarray,
                  quartic: np.ndarray, tau: float, channel: type[Channel], measured: bool
                  ) -> tuple[np.ndarray, np.ndarray] | None:
    """Advance every copy by ``slots.shape[1]`` gaps of ``slots`` slots each, ``counts`` starts closing each.

    :param state: the running sums (updated; ``state.previous_count`` carries the starts that closed the last gap)
    :param slots: (R, M) K of each gap, integers >= 1
    :param counts: (R, M) M of each gap: the packets started at its closing boundary, integers >= 1
    :param piece: (R, M) E[P | K, M] (in time units: Δ² scaled)
    :param quartic: (R, M) E[Q | K, M]/6 (Δ⁴ scaled)
    :param tau: τ, the slot
    :param channel: the channel class (its :meth:`~cnet_env.sim.channels.Channel.event_slot_delivered`)
    :param measured: whether these gaps are counted (``False``: the drain)
    :return: where measured, ``(packets, lost)`` per copy: the packets that closed the measured gaps and those of
        them lost; ``None`` for the drain
    """
    opening = np.concatenate([state.previous_count[:, None], counts[:, :-1]], axis=1)
    state.previous_count = counts[:, -1].copy()
    delivered = channel.event_slot_delivered(opening)
    inside = continuous.advance(state, tau * slots, piece, quartic, delivered, tau, measured)
    if not measured:
        return None
    lost = np.where(channel.event_slot_delivered(counts), 0, counts)
    if inside is not None:
        counts, lost = np.where(inside, counts, 0), np.where(inside, lost, 0)
    return counts.sum(axis=1), lost.sum(axis=1)


def simulate(law: continuous.ThresholdExit | continuous.PoissonStarts, n_agents: int, tau: float,
             mac: str | type[Channel] = "slotted_aloha", **options: Any) -> continuous.EventRun:
    """Simulate ET (the threshold of ``law``) or random sending (its Poisson requests, :func:`poisson_slots`) on a
    slotted channel (slot τ) slot by slot until the cost is known to ``target_rel_stderr``:
    :func:`cnet_env.evaluation.continuous.simulate`'s run, with the gaps of the module docstring. ``load`` is the
    packets started per unit time × τ (several per slot where they collide), and ``loss_rate`` the fraction of
    them lost.

    :param law: the rule's gap law, one of :data:`SLOT_LAWS`
    :param n_agents: N >= 2
    :param tau: τ in :data:`~cnet_env.evaluation.continuous.TAU_RANGE`, the slot
    :param mac: a channel with a slot event form (:func:`slot_channels`; its name or registered class)
    :param options: :class:`~cnet_env.evaluation.continuous.RunSettings`' fields (``rng`` required)
    :return: the run's estimates
    :raises ValueError: for an argument out of range
    :raises DrainBudgetError: where the drain does not fit ``drain_seconds``
    """
    channel = continuous.channel_with_form(mac, lambda cls: cls.has_slot_event_form(), slot_channels(),
                                           "the slot-by-slot simulation (a channel with a slot event form)")
    if not isinstance(law, SLOT_LAWS):
        raise ValueError(f"law must be one of {[cls.__name__ for cls in SLOT_LAWS]} on {channel.name}, got {law!r}")
    run = continuous.RunSettings(**options)
    continuous.check_system(n_agents, tau)
    rng = run.rng
    started = time.perf_counter()
    if isinstance(law, continuous.ThresholdExit):
        d2 = law.delta * law.delta
        slot = float(tau / d2)
        if not 0.0 < slot < math.inf:
            raise ValueError(f"tau/delta**2 must be a positive finite number, got tau={tau!r}, delta={law.delta!r}")
        table = SlotTable(slot)

        def draw(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            k, count, piece, quartic = table.draw(rng, shape, n_agents)
            return k, count, d2 * piece, d2 * d2 * quartic
    else:
        rate = float(law.rate)  # a PoissonStarts

        def draw(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
            return poisson_slots(rng, shape, n_agents, rate, tau)
    state = continuous.CopySums(run.n_copies, run.max_time)
    packets = np.zeros(run.n_copies)
    lost = np.zeros(run.n_copies)

    def chunk(target: continuous.CopySums, rows: int, m: int, measured: bool) -> None:
        k, count, piece, quartic = draw((rows, m))
        counted = process_slots(target, k, count, piece, quartic, tau, channel, measured)
        if counted is not None:
            packets[:] += counted[0]
            lost[:] += counted[1]

    return continuous.run_counting_packets(state, chunk, law, n_agents, tau, channel.name, packets, lost, started,
                                           run)
