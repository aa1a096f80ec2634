"""Baseline triggering policies: time-triggered, event-triggered (with and without carrier sense), random.

Every policy here speaks two protocols at once:

* :class:`cnet_env.evaluation.protocol.BatchedPolicy`: ``reset(config, n_copies, seed)`` then ``act(obs, state=None)``
  on ``(R, N, OBS_DIM)`` observations, what :func:`cnet_env.evaluation.evaluate` drives (each class states there
  what the evaluation may assume: ``time_model``, ``estimator_contract``, …);
* Stable-Baselines3's ``predict`` on the rows of :class:`cnet_env.envs.vec_env.ConsensusVecEnv`, so
  ``stable_baselines3.common.evaluation.evaluate_policy(policy, vec_env)`` works after
  ``policy.reset(vec_env.config, vec_env.n_copies, seed)`` (:meth:`BaselinePolicy.predict`).

Each policy acts only on what an agent knows locally (its own observation row); the one exception, documented
where it is used, is the tie-break :attr:`EventTriggered.one_sender_per_step`, which emulates the
*continuous-time* side channel of the paper's Assumption 4 at a finer resolution than ``dt``.

All randomness comes from one ``np.random.Generator`` per policy, made from the seed given to :meth:`reset`
(one stream for all copies, so a copy's draws depend on the number of copies, unlike the simulator's noise).

Helpers (``*_for_load``) turn a network load ρ into policy parameters.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np

from cnet_env import theory
from cnet_env.evaluation.continuous import PoissonStarts, ThresholdExit
from cnet_env.evaluation.continuous_cs import CarrierSenseExit
from cnet_env.evaluation.protocol import BatchedPolicy, EstimatorContract, TimeModel
from cnet_env.sim.config import ConsensusConfig, whole_steps
from cnet_env.sim.core import OBS_BUSY, OBS_CAN_START, OBS_DIM, OBS_E, OBS_E_STEP_START, OBS_TIME_SINCE_START
from cnet_env.sim.streams import SeedLike, seed_sequence
from cnet_env.sim.topology import Topology, make_topology
from cnet_env.theory.checks import check_integer, check_n_agents, check_real

__all__ = ["BaselinePolicy", "TimeTriggered", "EventTriggered", "EventTriggeredCarrierSense", "RandomTrigger",
           "CentralizedScheduler", "centralized_threshold_guess", "et_delta_for_load", "tdma_slot_for_load",
           "tt_period_for_load", "random_rate_for_load", "bridge_exit_prob_small_step", "add_bridge_crossings"]

# A Brownian bridge over h from a to b with (Δ−|a|)(Δ−|b|) >= this·h leaves (−Δ, Δ) with probability
# <= 2·exp(−2·18) ≈ 5e-16 (the largest term of theory.bridge_exit_prob's series), so those agent-steps need
# no evaluation of the series and no random draw: they are the vast majority at any dt that resolves E[T_ET].
_BRIDGE_NEGLIGIBLE = 18.0
_EXP_FLOOR = -40.0


def _positive_real(name: str, value: Any, allow_zero: bool = False) -> float:
    """A finite number > 0 (>= 0 with ``allow_zero``), by :func:`cnet_env.theory.checks.check_real`."""
    return check_real(name, value, low=0.0, low_open=not allow_zero)


def _n_agents(n_agents: Any) -> int:
    """An integer N >= 2, by :func:`cnet_env.theory.checks.check_n_agents`."""
    return check_n_agents(n_agents, minimum=2)


def bridge_exit_prob_small_step(a: np.ndarray, b: np.ndarray, delta: float | np.ndarray, h: float) -> np.ndarray:
    """:func:`cnet_env.theory.bridge_exit_prob` for 1-d float64 arrays, without its input checks.

    For ``h <= Δ²/4.5`` the theory's image series has exactly four terms that matter (its docstring: error
    below 5e-16): the two one-sided crossings minus the two double crossings,
    ``exp(−2(Δ−a)(Δ−b)/h) + exp(−2(Δ+a)(Δ+b)/h) − exp(−4Δ(2Δ−(b−a))/h) − exp(−4Δ(2Δ+(b−a))/h)``. Evaluated
    here directly, once per step on the few agents near a barrier, it saves the ~0.1 ms per call that the
    general function spends on validation and broadcasting. Elements with a larger step get the general
    function. The tests check both against each other.

    :param a: values at the step start (an end point outside (−Δ, Δ) gives probability 1)
    :param b: values at the step end
    :param delta: Δ > 0, one for all elements or one per element (an array like ``a``)
    :param h: step length > 0
    :return: the exit probabilities
    """
    narrow = np.asarray(delta * delta < 4.5 * h)
    if narrow.all():
        return np.asarray(theory.bridge_exit_prob(a, b, delta, h), dtype=np.float64)
    m = -2.0 / h
    # exponents floored at −40 (terms <= 4e-18): exp() of arguments that underflow is very slow on x86;
    # inside (−Δ, Δ) every exponent is <= 0
    terms = np.empty((2, a.size))
    np.multiply(delta - a, delta - b, out=terms[0])
    np.multiply(delta + a, delta + b, out=terms[1])
    terms *= m
    np.clip(terms, _EXP_FLOOR, 0.0, out=terms)  # > 0 only outside (−Δ, Δ), where the result is 1 anyway
    np.exp(terms, out=terms)
    total = terms[0] + terms[1]
    # the double crossings are <= exp(−4Δ(2Δ − |b−a|)/h): only evaluated when one can exceed e^-40
    diff = b - a
    two_delta = 2.0 * delta
    if a.size and float(np.min(4.0 * delta * (two_delta - np.abs(diff)))) / h < -_EXP_FLOOR:
        total -= np.exp(np.clip(m * two_delta * (two_delta - diff), _EXP_FLOOR, 0.0))
        total -= np.exp(np.clip(m * two_delta * (two_delta + diff), _EXP_FLOOR, 0.0))
    np.clip(total, 0.0, 1.0, out=total)
    outside = np.abs(a) >= delta
    outside |= np.abs(b) >= delta
    total[outside] = 1.0
    if narrow.any():  # Δ per element, some of them narrow: the whole series there
        total[narrow] = theory.bridge_exit_prob(a[narrow], b[narrow], np.asarray(delta)[narrow], h)
    return total


def add_bridge_crossings(fired: np.ndarray, obs: np.ndarray, delta: float | np.ndarray, dt: float,
                         rng: np.random.Generator) -> None:
    """Mark in ``fired`` the agents whose |e| stayed below Δ at both ends of the step but whose Brownian bridge
    between them left (−Δ, Δ), each drawn with its :func:`bridge_exit_prob_small_step` from ``rng``.

    Only the agents near a barrier are evaluated (screened in the observations' float32: the cut, 18·dt, is far
    from its resolution); one draw per such agent not yet fired.

    :param fired: ``(R, N)`` bool, updated in place
    :param obs: ``(R, N, OBS_DIM)`` observations of the step (``e`` at its start and end)
    :param delta: Δ, one for all agents or an ``(R, N)`` array
    :param dt: the step
    :param rng: the policy's generator
    """
    e, a = obs[:, :, OBS_E], obs[:, :, OBS_E_STEP_START]
    screen = np.asarray(delta, dtype=obs.dtype)
    near = np.flatnonzero((screen - np.abs(a)) * (screen - np.abs(e)) < obs.dtype.type(_BRIDGE_NEGLIGIBLE * dt))
    flat_fired = fired.reshape(-1)
    near = near[~flat_fired[near]]
    if near.size:
        per_agent = delta.reshape(-1)[near] if isinstance(delta, np.ndarray) else delta
        exit_prob = bridge_exit_prob_small_step(a.reshape(-1)[near].astype(np.float64),
                                                e.reshape(-1)[near].astype(np.float64), per_agent, dt)
        flat_fired[near[rng.random(near.size) < exit_prob]] = True


# -------- parameters from a network load ---------------------------------------------------------------------------
def et_delta_for_load(rho: float, n_agents: int, tau: float, dt: float | None = None) -> float:
    """Threshold Δ of the event trigger that produces network load ``rho`` (transmission starts × τ per time).

    Continuous trigger (``dt=None``): ρ = τ / E[T_ET] and E[T_ET] = Δ² E[T_ET | Δ = 1] (Brownian scaling), so
    Δ² = τ / (ρ E[T_ET | Δ = 1]) with :func:`cnet_env.theory.et_interevent_mean`.

    With ``dt``: the trigger of :class:`EventTriggered` with ``bridge_correction=True`` fires at the end of the
    step in which the continuous trigger would fire, so its inter-event time is exactly ``dt·⌈T_ET/dt⌉`` and its
    mean is ``dt·Σ_k P(T_ET > k·dt) = E[T_ET] + dt/2`` (Euler–Maclaurin; every derivative of P(T_ET > t)
    vanishes at t = 0+, so the remainder falls faster than any power of dt: 3e-6 relative at 10 steps per
    event). Δ is then chosen so that this discrete mean is τ/ρ, i.e.
    Δ² = (τ/ρ − dt/2) / E[T_ET | Δ = 1], and the achieved load is ρ.

    :param rho: network load ρ > 0
    :param n_agents: number of agents N >= 2
    :param tau: transmission time τ > 0
    :param dt: decision period of a bridge-corrected trigger, or ``None`` for the continuous trigger
    :return: Δ
    """
    rho = _positive_real("rho", rho)
    tau = _positive_real("tau", tau)
    n_agents = _n_agents(n_agents)
    mean_target = tau / rho
    if dt is not None:
        dt = _positive_real("dt", dt)
        if mean_target <= dt:
            raise ValueError(
                f"rho={rho!r} asks for a mean inter-event time tau/rho={mean_target!r} <= dt={dt!r}; a step-based "
                "trigger fires at most once per step: use a smaller dt or a smaller rho")
        mean_target -= 0.5 * dt
    return math.sqrt(mean_target / theory.et_interevent_mean(n_agents))


def tdma_slot_for_load(rho: float, tau: float, dt: float) -> float:
    """TDMA slot length T_slot for load ρ = τ / T_slot, rounded to a whole number of steps (and >= τ).

    The achieved load ``tau / slot`` may differ from ``rho`` by the rounding; it is exact when τ/(ρ·dt) is an
    integer (choose ``dt`` accordingly, e.g. ``dt = tau / m`` for ``rho = m / k``).

    :param rho: network load in (0, 1] (TDMA cannot carry more than one packet at a time)
    :param tau: transmission time τ > 0, a whole number of steps
    :param dt: decision period dt > 0
    :return: the slot length (a whole number of steps of ``dt``)
    """
    rho = _positive_real("rho", rho)
    if rho > 1.0:
        raise ValueError(f"rho must be in (0, 1] for TDMA (a slot holds one packet of length tau), got {rho!r}")
    tau = _positive_real("tau", tau)
    dt = _positive_real("dt", dt)
    tau_steps = whole_steps("tau", tau, dt)
    slot_steps = max(tau_steps, round(tau / (rho * dt)))
    return slot_steps * dt


def tt_period_for_load(rho: float, tau: float) -> float:
    """Inter-event time T_TT = τ/ρ of the periodic trigger (group-wide: one agent sends per period).

    :param rho: network load ρ > 0
    :param tau: transmission time τ > 0
    :return: the period
    """
    return _positive_real("tau", tau) / _positive_real("rho", rho)


def random_rate_for_load(rho: float, n_agents: int, tau: float) -> float:
    """Per-agent send rate of :class:`RandomTrigger` whose attempts add up to load ρ: ρ / (N τ).

    :param rho: network load ρ > 0 (attempts per unit time × τ, all agents together)
    :param n_agents: number of agents N >= 2
    :param tau: transmission time τ > 0
    :return: the rate per agent per unit time
    """
    return _positive_real("rho", rho) / (_n_agents(n_agents) * _positive_real("tau", tau))


# -------- the shared machinery: reset/act checks and SB3's predict -------------------------------------------------
class BaselinePolicy(BatchedPolicy):
    """Base class: batched ``reset``/``act`` plus SB3's ``predict`` on per-agent rows.

    Subclasses implement :meth:`_decide` (and :meth:`_reset_copies` if they keep memory per copy), and declare
    in their own body what :func:`cnet_env.evaluation.evaluate` may assume
    (:class:`cnet_env.evaluation.protocol.BatchedPolicy`: ``time_model``, ``estimator_contract =
    EstimatorContract(...)`` of :mod:`cnet_env.evaluation.protocol`, ``stateful``, ``observes_state``). ``time_model =
    "event"`` and the contract are never inherited: a subclass that declares none is averaged plainly and extrapolated
    over grids.
    """

    def __init__(self) -> None:
        self.config: ConsensusConfig | None = None
        self.n_copies = 0
        self.n_agents = 0
        self.rng = np.random.default_rng(0)

    # -- BatchedPolicy --------------------------------------------------------------------------------------
    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Prepare for a new episode of ``n_copies`` copies of ``config``.

        :param config: the system the policy acts in
        :param n_copies: number of copies R >= 1
        :param seed: seed of the policy's own random stream
        """
        if not isinstance(config, ConsensusConfig):
            raise TypeError(f"config must be a ConsensusConfig, got {type(config).__name__}")
        self.n_copies = check_integer("n_copies", n_copies, low=1)
        self.config = config
        self.n_agents = config.n_agents
        self.rng = np.random.default_rng(seed_sequence(seed))
        self._configure(config)
        self._reset_copies(np.ones(self.n_copies, dtype=bool))

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Decide who transmits.

        :param obs: observations ``(R, N, OBS_DIM)`` of every copy and agent
        :param state: the true states (given only to a rule that declares ``observes_state``; unused here)
        :return: ``(R, N)`` bool, True = transmit
        """
        self._require_reset()
        obs = np.asarray(obs)
        expected = (self.n_copies, self.n_agents, OBS_DIM)
        if obs.shape != expected:
            raise ValueError(f"obs must have shape (n_copies, n_agents, OBS_DIM) = {expected}, got {obs.shape}")
        return self._decide(obs)

    # -- Stable-Baselines3 --------------------------------------------------------------------------------
    def predict(self, observation: np.ndarray, state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3-style prediction for the rows of :class:`~cnet_env.envs.vec_env.ConsensusVecEnv`.

        :param observation: ``(R·N, OBS_DIM)`` rows in sub-environment order ``copy·N + agent``, or a single
            ``(OBS_DIM,)`` row (one agent; only for rules without memory)
        :param state: unused (the memory lives in the policy); returned as given
        :param episode_start: ``(R·N,)`` bools; a copy with any True row forgets its memory before acting
        :param deterministic: unused (the baselines' own randomness is part of the rule)
        :return: ``(actions, state)``: ``(R·N,)`` int64 of 0/1 (a 0-d array for a single row)
        """
        self._require_reset()
        obs = np.asarray(observation, dtype=np.float32)
        if obs.shape == (OBS_DIM,):
            if self.stateful:
                raise ValueError(
                    f"{type(self).__name__} keeps memory per copy: pass all (n_copies·N, {OBS_DIM}) rows, not one")
            return self._decide(obs.reshape(1, 1, OBS_DIM)).reshape(()).astype(np.int64), state
        rows = self.n_copies * self.n_agents
        if obs.ndim != 2 or obs.shape != (rows, OBS_DIM):
            raise ValueError(f"observation must have shape (n_copies·N, OBS_DIM) = ({rows}, {OBS_DIM}) (as reset with "
                             f"n_copies={self.n_copies}, N={self.n_agents}) or ({OBS_DIM},), got {obs.shape}")
        if episode_start is not None:
            starts = np.asarray(episode_start, dtype=bool).reshape(-1)
            if starts.shape != (rows,):
                raise ValueError(f"episode_start must have {rows} entries, got shape {np.shape(episode_start)}")
            per_copy = starts.reshape(self.n_copies, self.n_agents).any(axis=1)
            if per_copy.any():
                self._reset_copies(np.asarray(per_copy))
        actions = self._decide(obs.reshape(self.n_copies, self.n_agents, OBS_DIM))
        return actions.reshape(rows).astype(np.int64), state

    # -- for subclasses -----------------------------------------------------------------------------------
    def _configure(self, config: ConsensusConfig) -> None:
        """Derive step-based parameters from ``config`` (validate them against it)."""

    def _reset_copies(self, copies: np.ndarray) -> None:
        """Forget the memory of the copies where ``copies`` (``(R,)`` bool) is True."""

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _require_reset(self) -> None:
        if self.config is None:
            raise RuntimeError(
                f"{type(self).__name__}.reset(config, n_copies, seed) must be called before act()/predict() "
                "(the policy needs dt, tau and N; for a ConsensusVecEnv pass vec_env.config and vec_env.n_copies)")


# -------- time-triggered -------------------------------------------------------------------------------------------
class TimeTriggered(BaselinePolicy):
    """Time-triggered (TT) consensus: one event per period, the sending agent rotating round-robin.

    * On ``tdma`` the slot owner sends at its slot start (observation ``can_start``): the schedule is the MAC's,
      the period is the slot length, and ``period`` must be ``None`` or equal to it.
    * On every other channel the policy keeps its own step counter per copy: at step ``k`` with
      ``k mod P = 0`` (``P`` = period in steps) agent ``(k / P) mod N`` sends. So the group's inter-event time
      is the constant T_TT = ``period`` and the load is τ / T_TT, as in the paper's Theorem 2.

    :param period: the group's inter-event time T_TT (a whole number of steps); ``None``: the config's ``slot``
        (which is τ unless set)
    """

    # never looks at the noise; its own step counter is not renewed at starts
    estimator_contract = EstimatorContract(noise_sign_invariant=True)
    time_model: ClassVar[TimeModel | None] = "exact"  # sends at multiples of the period (or the slot): on the grid

    def __init__(self, period: float | None = None) -> None:
        super().__init__()
        self.period = None if period is None else _positive_real("period", period)
        self.period_steps = 0
        self._follows_schedule = False
        self._step = np.zeros(0, dtype=np.int64)

    @property
    def stateful(self) -> bool:  # type: ignore[override]
        """Memory (the step counter) is kept only where the channel has no schedule of its own."""
        return self.config is not None and not self._follows_schedule

    def _configure(self, config: ConsensusConfig) -> None:
        period = config.slot if self.period is None else self.period
        assert period is not None  # ConsensusConfig resolved slot=None to tau
        self.period_steps = whole_steps("period", period, config.dt)
        self._follows_schedule = config.channel.scheduled
        if self._follows_schedule and self.period_steps != config.slot_steps:
            raise ValueError(
                f"on {config.mac} the period is the slot: period={self.period!r} differs from slot={config.slot!r}")
        self._step = np.zeros(self.n_copies, dtype=np.int64)

    def _reset_copies(self, copies: np.ndarray) -> None:
        self._step[copies] = 0

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        if self._follows_schedule:
            return obs[:, :, OBS_CAN_START] > 0.5
        step = self._step
        send = np.zeros(obs.shape[:2], dtype=bool)
        due = np.flatnonzero(step % self.period_steps == 0)
        if due.size:
            send[due, (step[due] // self.period_steps) % self.n_agents] = True
        self._step = step + 1
        return send


# -------- event-triggered ------------------------------------------------------------------------------------------
class EventTriggered(BaselinePolicy):
    """Event-triggered (ET) consensus, the paper's rule |x_i(t) − x_i(t_k̂)| >= Δ: agent i sends when |e_i| >= Δ.

    ``e_i`` (observation ``noise_since_start``) is the agent's noise since the last transmission start by anyone,
    which is what the paper's trigger measures (control jumps excluded).

    A check at step ends misses the path's excursions inside a step (an O(√dt) delay). ``bridge_correction=True``
    removes that: if ``|e_i| < Δ`` at the step end, the agent still triggers with the probability that the
    Brownian bridge between the step's end points (``noise_at_step_start`` → ``noise_since_start``) left (−Δ, Δ)
    (:func:`cnet_env.theory.bridge_exit_prob`), so the event falls exactly at the end of the step that holds the
    continuous trigger's: the inter-event time is ``dt·⌈T_ET/dt⌉``, mean E[T_ET] + dt/2 (:func:`et_delta_for_load`).

    ``one_sender_per_step=True``: if several agents of a copy trigger in the same step, one of them (uniformly
    at random) sends. In continuous time the first crossing's start is broadcast at once (Assumption 4) and
    restarts every other ``e`` before it reaches Δ; within a step the rule cannot see which came first, so without
    the tie-break a coarse ``dt`` would add same-step collisions the continuous system does not have. Who sends
    does not change the cost or the timing (every arrival resets the differences), so a uniform pick is exact.
    Turn it off for the literal per-agent rule.

    On a general graph and on TDMA the tie-break is as :meth:`_one_sender` says (``docs/model.md``, "General
    communication graphs").

    :param delta: threshold Δ > 0
    :param bridge_correction: add the Brownian-bridge crossing test (continuous monitoring)
    :param one_sender_per_step: resolve same-step triggers to one sender (continuous-time emulation)
    """

    # |e_i| and the bridge's exit probability from (−Δ, Δ) are even in the path; every start restarts all e
    estimator_contract = EstimatorContract(noise_sign_invariant=True, renews_at_starts=True)
    # in continuous time its gaps are i.i.d. exits of N Brownian motions: simulated event by event where the channel
    # allows (cnet_env.evaluation.continuous); elsewhere extrapolated (on a grid it fires at the end of the step holding
    # the crossing: O(dt) late)
    time_model: ClassVar[TimeModel | None] = "event"

    def __init__(self, delta: float, bridge_correction: bool = True, one_sender_per_step: bool = True) -> None:
        super().__init__()
        self.delta = _positive_real("delta", delta)
        self.bridge_correction = bool(bridge_correction)
        self.one_sender_per_step = bool(one_sender_per_step)
        self._topology: Topology | None = None  # set by reset (the tie-break asks it)
        self._refusing = False  # set by reset: the channel refuses what cannot start now (the tie-break skips it)

    def continuous_gap_law(self) -> ThresholdExit:
        """The continuous-time law of the gaps between starts (:mod:`cnet_env.evaluation.continuous`): the first exit of
        N Brownian motions from (−Δ, Δ), whatever the grid options."""
        return ThresholdExit(self.delta)

    def gap_survival(self, config: ConsensusConfig) -> np.ndarray | None:
        """Exact law of the steps between two starts on a channel that admits every request at once.

        With the bridge correction an agent fires at the end of the step that contains its continuous exit
        from (−Δ, Δ), and every start restarts all ``e``, so the gap is ⌈T/dt⌉ with T the first exit of N
        independent Brownian motions: P(gap >= k) = S((k − 1)·dt)^N with S of
        :func:`cnet_env.theory.single_survival`. Without the correction (exits seen only at step ends) there
        is no closed form, and ``None`` is returned.

        :return: ``P(gap >= k)`` for k = 1, 2, … until it falls below 1e-20, or ``None``
        """
        if not self.bridge_correction:
            return None
        grid = theory.trigger_step_grid(config.n_agents, self.delta, config.dt)
        return np.asarray(theory.single_survival(grid, self.delta)) ** config.n_agents

    def _triggers(self, obs: np.ndarray) -> np.ndarray:
        """``(R, N)`` bool: whose trigger condition fired in the step that just ended."""
        assert self.config is not None
        delta = self.delta
        e = obs[:, :, OBS_E]
        abs_e = np.abs(e)
        fired = abs_e >= delta
        if self.bridge_correction:
            add_bridge_crossings(fired, obs, delta, self.config.dt, self.rng)
        return fired

    def _configure(self, config: ConsensusConfig) -> None:
        self._topology = config.topology
        self._refusing = config.channel.refuses

    def _one_sender(self, send: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """The same-step tie-break: of senders that hear each other keep some at random, none hearing another
        (:meth:`Topology.keep_apart <cnet_env.sim.topology.Topology.keep_apart>`: one per copy on the complete graph,
        per neighbourhood on a general graph).

        On a channel that refuses a request it cannot start now (:attr:`Channel.refuses
        <cnet_env.sim.channels.Channel.refuses>`: TDMA outside the owner's slot start) only the requests that can
        start (``can_start``) take part: a refused one starts nothing and silences nobody, so it must not displace
        a slot owner; it goes on to the MAC as it is (and is refused there)."""
        topology = self._topology
        if topology is None:  # not reset yet: the shape alone says how many agents share the medium
            topology = make_topology(send.shape[1])
        if self._refusing:
            refused = send & (obs[:, :, OBS_CAN_START] < 0.5)
            if refused.any():
                return topology.keep_apart(send & ~refused, self.rng) | refused
        return topology.keep_apart(send, self.rng)

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        send = self._triggers(obs)
        return self._one_sender(send, obs) if self.one_sender_per_step else send


class EventTriggeredCarrierSense(EventTriggered):
    """ET with carrier sense and random backoff (beyond the paper).

    The side channel of Assumption 4 makes "the channel is busy" observable (``channel_busy``). The rule:

    * an agent whose ET trigger fires (as in :class:`EventTriggered`) while the channel is free sends at once;
    * one whose trigger fires while the channel is busy becomes *pending*: at the first step at which the
      channel is free it draws a backoff ``B`` uniform on ``{0, 1, …, W}`` steps (``W = backoff / dt``) and sends
      ``B`` free steps later (the countdown only runs while the channel is free);
    * any transmission start (by anyone, seen as ``time_since_start`` = dt one step later) cancels every pending
      request: it restarts all ``e`` (Assumption 4), and after its arrival every agent holds fresh information,
      so the old trigger is moot.

    So nobody ever starts on a busy channel, and collisions (on ALOHA) only come from starts in the same step:
    two backoffs ending together, or a backoff ending with a fresh trigger. Same-step fresh triggers are
    resolved as in :class:`EventTriggered` (``one_sender_per_step``).

    In continuous time (dt → 0, window > 0) no two starts coincide, so no packet collides; the deferrals and
    backoffs remain. That system is simulated event by event (:mod:`cnet_env.evaluation.continuous_cs`, which also
    gives its exact cost).

    On a general graph every input is local (busy, the starts that cancel a request): hidden terminals remain.

    :param delta: threshold Δ > 0
    :param backoff: backoff window W·dt >= 0 (a whole number of steps); ``None``: τ
    :param bridge_correction: as in :class:`EventTriggered`
    :param one_sender_per_step: as in :class:`EventTriggered` (fresh triggers only)
    """

    stateful = True
    # |e_i| as in ET, but it waits on the channel state: no renewal at starts
    estimator_contract = EstimatorContract(noise_sign_invariant=True)
    # in continuous time every start still restarts all e and cancels every request (with a window of 0 the pending
    # agents start together): simulated event by event (cnet_env.evaluation.continuous_cs); elsewhere extrapolated
    time_model: ClassVar[TimeModel | None] = "event"

    def __init__(self, delta: float, backoff: float | None = None, bridge_correction: bool = True,
                 one_sender_per_step: bool = True) -> None:
        super().__init__(delta, bridge_correction, one_sender_per_step)
        self.backoff = None if backoff is None else _positive_real("backoff", backoff, allow_zero=True)
        self.window_steps = 0
        self.pending = np.zeros((0, 0), dtype=bool)
        self.countdown = np.zeros((0, 0), dtype=np.int64)

    def gap_survival(self, config: ConsensusConfig) -> np.ndarray | None:
        """``None``: deferral and backoff change the law of the steps between starts, which has no closed form on the
        grid (ET's, which this class would inherit, is not this rule's)."""
        return None

    def continuous_gap_law(self) -> CarrierSenseExit:  # type: ignore[override]
        """The continuous-time description (:mod:`cnet_env.evaluation.continuous_cs`): Δ and the backoff window,
        whatever the grid options."""
        return CarrierSenseExit(self.delta, self.backoff)

    def _configure(self, config: ConsensusConfig) -> None:
        super()._configure(config)
        backoff = config.tau if self.backoff is None else self.backoff
        self.window_steps = 0 if backoff == 0 else whole_steps("backoff", backoff, config.dt)
        shape = (self.n_copies, self.n_agents)
        self.pending = np.zeros(shape, dtype=bool)
        self.countdown = np.full(shape, -1, dtype=np.int64)

    def _reset_copies(self, copies: np.ndarray) -> None:
        self.pending[copies] = False
        self.countdown[copies] = -1

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        assert self.config is not None
        pending, countdown = self.pending, self.countdown
        # a start in the last step (time since start = dt; 0 only at an episode start) cancels every request that
        # heard it (everyone on the complete graph; the sender's neighbours where the side channel is local)
        new_start = obs[:, :, OBS_TIME_SINCE_START] < 1.5 * self.config.dt
        pending[new_start] = False
        countdown[new_start] = -1

        fired = self._triggers(obs)
        busy = obs[:, :, OBS_BUSY] > 0.5  # the same for every agent on the complete graph, local elsewhere
        fresh = fired & ~pending
        send = fresh & ~busy
        if self.one_sender_per_step:
            send = self._one_sender(send, obs)
        queued = fresh & busy
        pending |= queued
        countdown[queued] = -1

        waiting = pending & ~busy
        draw = waiting & (countdown < 0)
        n_draw = int(draw.sum())
        if n_draw:
            countdown[draw] = self.rng.integers(0, self.window_steps + 1, size=n_draw)
        expired = waiting & (countdown == 0)
        countdown[waiting & (countdown > 0)] -= 1
        return send | expired


# -------- random reference -----------------------------------------------------------------------------------------
class RandomTrigger(BaselinePolicy):
    """Each agent sends independently with probability ``rate·dt`` per step.

    A Bernoulli approximation of independent Poisson processes of rate ``rate`` per agent: a reference that
    uses no information at all, at a matched attempt rate (see :func:`random_rate_for_load`).

    :param rate: send rate per agent per unit time (``rate·dt <= 1``)
    """

    # never looks at the noise; fresh draws every step
    estimator_contract = EstimatorContract(noise_sign_invariant=True, renews_at_starts=True)
    # Bernoulli draws per step become independent Poisson processes as dt → 0: simulated event by event where the
    # channel allows (cnet_env.evaluation.continuous), elsewhere extrapolated
    time_model: ClassVar[TimeModel | None] = "event"

    def __init__(self, rate: float) -> None:
        super().__init__()
        self.rate = _positive_real("rate", rate, allow_zero=True)
        self.prob = 0.0

    def _configure(self, config: ConsensusConfig) -> None:
        self.prob = self.rate * config.dt
        if self.prob > 1.0:
            raise ValueError(
                f"rate·dt must be <= 1 (one send per step at most), got rate={self.rate!r}, dt={config.dt!r}")

    def continuous_gap_law(self) -> PoissonStarts | None:
        """The continuous-time law of the gaps (:mod:`cnet_env.evaluation.continuous`): exponential with rate N·rate
        (``None`` if it never sends)."""
        return PoissonStarts(self.rate) if self.rate > 0 else None

    def gap_survival(self, config: ConsensusConfig) -> np.ndarray | None:
        """Exact law of the steps between two starts on a channel that admits every request at once: geometric,
        P(gap >= k) = a^(k−1) with a = (1 − rate·dt)^N, until it falls below 1e-20 (``None`` if it never sends).
        """
        prob = self.rate * config.dt
        if prob <= 0.0:
            return None
        if prob >= 1.0:
            return np.ones(1)
        log_a = config.n_agents * math.log1p(-prob)
        return np.exp(log_a * np.arange(int(math.ceil(-46.0 / log_a)) + 1))

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        return self.rng.random(obs.shape[:2]) < self.prob


# -------- centralised reference ------------------------------------------------------------------------------------
def centralized_threshold_guess(rho: float, n_agents: int, tau: float) -> float:
    """A first threshold θ for :class:`CentralizedScheduler` at load ρ (to be tuned by simulation).

    Under the noise alone E[xᵀLx] grows at rate tr(L) = N(N−1) per unit time (unit noise intensity). If an
    arrival left about the disagreement that builds up during one flight τ, reaching θ would take
    θ/(N(N−1)) − τ after it, so one start per τ/ρ means θ ≈ N(N−1)·τ/ρ. A guess only: the threshold is met by
    the first passage of a fluctuating process, before its mean gets there.

    :param rho: target load in (0, 1) (one packet at a time carries at most load 1)
    :param n_agents: N >= 2
    :param tau: transmission time τ > 0
    :return: θ
    """
    rho = _positive_real("rho", rho)
    if rho >= 1.0:
        raise ValueError(f"rho must be in (0, 1) for one packet at a time (a start every tau is load 1), got {rho!r}")
    n_agents = _n_agents(n_agents)
    return n_agents * (n_agents - 1) * _positive_real("tau", tau) / rho


class CentralizedScheduler(BaselinePolicy):
    """A reference with full information: one start at a time, when the group's disagreement reaches θ.

    Not a trigger an agent could run: it sees every state. At each decision, in every copy where the channel is
    free and ``xᵀLx = N·Σx_i² − (Σx_i)² >= θ``, one agent, chosen uniformly at random, starts (on the complete
    graph who sends does not change what arrives). With one packet at a time nothing collides on a channel that
    starts a request at once (``aloha``, ``bernoulli``, whose independent losses remain, ``ideal``). θ sets the
    load (tune it by simulation from :func:`centralized_threshold_guess`).

    It shows what coordination achieves at a load among schemes that send one packet at a time on a threshold
    of the current disagreement; it is not a proven optimum (a rule could, for example, wait for a packet in
    flight before deciding, or weigh the agents' differences unequally).

    :func:`cnet_env.evaluation.evaluate` passes it the states (``observes_state``); SB3's ``predict`` cannot.

    :param threshold: θ > 0 on xᵀLx
    """

    #: evaluate() calls act(obs, x) with the true states (cnet_env.evaluation.protocol.BatchedPolicy.observes_state)
    observes_state = True
    time_model: ClassVar[TimeModel | None] = "extrapolate"  # a threshold on a continuous process, checked at step ends

    def __init__(self, threshold: float) -> None:
        super().__init__()
        self.threshold = _positive_real("threshold", threshold)

    def _configure(self, config: ConsensusConfig) -> None:
        if not config.topology.group_reset:
            raise ValueError("CentralizedScheduler is defined on the complete graph (graph=None): elsewhere the "
                             "sender's identity changes what arrives")
        if not config.channel.admits_immediately:
            raise ValueError(f"CentralizedScheduler needs a channel that starts a request at once, not "
                             f"mac={config.mac!r}")

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Decide who transmits.

        :param obs: observations ``(R, N, OBS_DIM)`` (only ``channel_busy`` is read)
        :param state: the true states ``x`` ``(R, N)`` of every copy
        :return: ``(R, N)`` bool: at most one True per copy
        """
        self._require_reset()
        if state is None:
            raise TypeError("CentralizedScheduler.act needs the states: act(obs, x) with x of shape (n_copies, "
                            "n_agents); cnet_env.evaluation.evaluate passes them")
        obs = np.asarray(obs)
        x = np.asarray(state, dtype=np.float64)
        expected = (self.n_copies, self.n_agents)
        if obs.shape != (*expected, OBS_DIM) or x.shape != expected:
            raise ValueError(f"obs must have shape {(*expected, OBS_DIM)} and state {expected}, got {obs.shape} "
                             f"and {x.shape}")
        disagreement = self.n_agents * np.einsum("ij,ij->i", x, x) - x.sum(axis=1) ** 2
        go = np.flatnonzero((disagreement >= self.threshold) & (obs[:, 0, OBS_BUSY] < 0.5))
        send = np.zeros(expected, dtype=bool)
        if go.size:
            send[go, self.rng.integers(0, self.n_agents, size=go.size)] = True
        return send

    def _decide(self, obs: np.ndarray) -> np.ndarray:
        raise TypeError("CentralizedScheduler sees the whole state, which SB3's predict does not pass: score it "
                        "with cnet_env.evaluation.evaluate")
