"""The batched simulator: R independent copies × N agents, stepped together in numpy.

This module is the only place where the physics lives (dynamics, the packets in flight and their arrivals,
observations, counters); every interface of the package is a thin layer over :class:`ConsensusCore`. It imports
no RL API. The channel (:mod:`cnet_env.sim.channels`) decides admission; the topology (:mod:`cnet_env.sim.topology`)
gives the step cost, who restarts ``e`` at a start and what an arrival does, and builds the medium that keeps the
occupancy and decides the packets' fates by the channel's loss rule.
Estimators that need more than the physics attach a :class:`CoreRecorder` (:mod:`cnet_env.evaluation.estimators`).

The time line of one step and the arrival rule (the group reset with stale information, its mean over the
packets of one step) are ``docs/model.md``'s "Time line of one step" and "The arrival rule".

The graph enters through one protocol, :class:`~cnet_env.sim.topology.Topology`, on one path: at a start the
topology records the transmissions (:meth:`~cnet_env.sim.topology.Topology.expand_starts`), the channel's medium
decides their fates from that record (:meth:`Medium.lose <cnet_env.sim.topology.Medium.lose>`,
:meth:`~cnet_env.sim.topology.Medium.release` when due) and the topology applies what comes due
(:meth:`~cnet_env.sim.topology.Topology.arrive`). The group reset above is
:class:`~cnet_env.sim.topology.CompleteGraph`'s rule; on a general graph (:class:`~cnet_env.sim.topology.GraphTopology`,
``config.graph != "complete"`` or ``mixing < 1``) each packet is a set of receptions, one per neighbour of its sender,
each with its own fate; a reception by ``i`` of ``j``'s packet started at ``s`` sets ``x_i ← (1 − γ)·x_i + γ·(x_j(s) +
w_i)`` and the sender does not move.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from cnet_env.sim.channel_interface import check_admission
from cnet_env.sim.channels import Channel, trusted
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import BlockStream, CopySeeds, spawn_generators
from cnet_env.sim.topology import Medium, Starts, Topology, _count_rows

#: Names of the per-agent observation entries, in order (see :data:`OBS_DOC` for meaning and bounds).
OBS_NAMES: tuple[str, ...] = ("noise_since_start", "noise_at_step_start", "time_since_start", "channel_busy",
                              "time_since_arrival", "own_in_flight", "access_wait", "can_start", "pending")
OBS_DIM = len(OBS_NAMES)
(OBS_E, OBS_E_STEP_START, OBS_TIME_SINCE_START, OBS_BUSY, OBS_TIME_SINCE_ARRIVAL, OBS_OWN_IN_FLIGHT, OBS_ACCESS_WAIT,
 OBS_CAN_START, OBS_PENDING) = range(OBS_DIM)

#: Meaning of each observation entry (index: name, meaning, bounds).
OBS_DOC: dict[str, str] = {
    "noise_since_start": "e_i: noise the agent collected since the last transmission start by anyone (or the "
    "episode start; on a general graph: the last start it heard, its own or a neighbour's); control jumps "
    "excluded; the paper's trigger measures |e_i| >= Δ. (-inf, inf)",
    "noise_at_step_start": "e_i at the start of the step just completed (0 if a start happened then); with "
    "e_i it gives the end points of the last step's path, for a Brownian-bridge crossing test. (-inf, inf)",
    "time_since_start": "time since the last transmission start by anyone (or episode start; on a general graph "
    "the last one the agent heard). [0, inf)",
    "channel_busy": "1 if a transmission started less than τ ago still occupies the channel (on a general graph: "
    "the agent's own or a neighbour's). {0, 1}",
    "time_since_arrival": "time since the last packet arrived (or episode start; on a general graph: since the "
    "agent last received one). [0, inf)",
    "own_in_flight": "1 if a packet of this agent is still in transmission. {0, 1}",
    "access_wait": "time until this agent's next start opportunity: its own slot under TDMA, the next slot "
    "under slotted ALOHA, its retry (pending) or the end of the channel's occupancy under CSMA, 0 elsewhere. "
    "[0, the channel's access_wait_bound()]",
    "can_start": "1 if a request made at this step starts at this step (own slot start under TDMA, slot start "
    "under slotted ALOHA, idle channel and no later retry under CSMA, always on the other channels). {0, 1}",
    "pending": "1 if an earlier request of this agent waits inside the MAC (slotted ALOHA: for the next slot; "
    "CSMA: for its backoff retry). {0, 1}",
}


#: The per-copy event counters of :class:`StepResult`, in the order every face reports them (infos, evaluation).
COUNTER_KEYS: tuple[str, ...] = ("attempts", "starts", "deliveries", "losses", "collisions", "refusals", "deferrals",
                                 "receptions", "missed_receptions")


@dataclass(slots=True)
class StepResult:
    """What one batched step produced; all arrays have a leading copy axis of length R.

    Per-copy counts (``(R,)`` int) are for the whole group in this step; per-agent masks are ``(R, N)`` bool.
    """

    cost: np.ndarray
    """(R,) float: ∫ xᵀLx dt over the step (unpenalised)."""
    reward: np.ndarray
    """(R,) float: −cost − λ·starts."""
    attempts: np.ndarray
    """(R,) agents that asked to transmit."""
    starts: np.ndarray
    """(R,) transmissions that started."""
    refusals: np.ndarray
    """(R,) requests refused by the MAC (TDMA)."""
    deferrals: np.ndarray
    """(R,) requests the MAC put off to a later step (CSMA sensing the channel busy: a backoff is drawn)."""
    deliveries: np.ndarray
    """(R,) packets that arrived at the end of the step (on a general graph: received by every neighbour)."""
    losses: np.ndarray
    """(R,) packets that were due at the end of the step and did not arrive (on a general graph: missed by at
    least one neighbour)."""
    collisions: np.ndarray
    """(R,) the losses that were caused by overlapping packets; on a general graph, per reception: the missed
    receptions caused by interference."""
    started: np.ndarray
    """(R, N) which agents started a transmission."""
    refused: np.ndarray
    """(R, N) which agents' requests were refused."""
    delivered: np.ndarray
    """(R, N) whose packet arrived at the end of the step."""
    lost: np.ndarray
    """(R, N) whose packet was due at the end of the step and was lost (missed by at least one neighbour)."""
    receptions: np.ndarray
    """(R,) receptions (packet, receiver) completed at the end of the step ((N − 1)·deliveries on the complete
    graph)."""
    missed_receptions: np.ndarray
    """(R,) receptions due at the end of the step that failed."""


class CoreRecorder(Protocol):
    """Something that follows a :class:`ConsensusCore` run beyond its physics (e.g. an estimator's records).

    The core calls these hooks at fixed points of :meth:`ConsensusCore.step`; a recorder reads the core's
    public arrays there (``e`` before a start restarts it, ``e_step_start`` and ``e`` after the noise) and keeps
    its own state. It must not change the core.
    """

    def reset(self, core: ConsensusCore) -> None:
        """A new episode started (called at the end of :meth:`ConsensusCore.reset`)."""

    def on_starts(self, core: ConsensusCore, slot: int, any_start: np.ndarray, lost_at_start: np.ndarray | None
                  ) -> None:
        """Transmissions start at this step in the copies ``any_start`` (``(R,)`` bool); called before ``e`` is
        restarted and before ``last_start_step`` moves. ``slot`` is the packets' ring slot."""

    def on_quiet(self, core: ConsensusCore) -> None:
        """Nothing starts at this step in any copy."""

    def on_noise(self, core: ConsensusCore) -> None:
        """The step's noise has been added (``e_step_start`` → ``e``), before the arrivals at its end."""

    def on_arrivals(self, core: ConsensusCore, slot: int, copies: np.ndarray) -> None:
        """Packets of ring ``slot`` were delivered in ``copies`` (indices) at the end of this step."""


class ConsensusCore:
    """R independent copies of N single-integrator agents reaching consensus over a shared channel.

    :param config: the system (validated)
    :param n_copies: number of independent copies R >= 1
    :param recorders: objects following the run through the :class:`CoreRecorder` hooks (for example
        :class:`cnet_env.evaluation.estimators.SymmetrizedRecorder`); they never change the physics
    """

    def __init__(self, config: ConsensusConfig, n_copies: int = 1, recorders: Sequence[CoreRecorder] = ()) -> None:
        if isinstance(n_copies, bool) or not isinstance(n_copies, (int, np.integer)):
            raise TypeError(f"n_copies must be an int, got {type(n_copies).__name__}")
        if n_copies < 1:
            raise ValueError(f"n_copies must be >= 1, got {n_copies}")
        if not isinstance(config, ConsensusConfig):
            raise TypeError(f"config must be a ConsensusConfig, got {type(config).__name__}")
        self.config = config
        self.n_copies = int(n_copies)
        self.recorders: tuple[CoreRecorder, ...] = tuple(recorders)
        self.n_agents = config.n_agents
        self.dt = config.dt
        self.tau_steps = config.tau_steps
        #: who hears whom: everything that depends on the graph (the core holds no branch on it)
        self.topology: Topology[Any] = config.topology
        self.channel: Channel = config.channel(config, self.topology)
        #: the channel's medium, built by the topology: occupancy, busy sensing and the packets' fates
        self.medium: Medium[Any] = self.channel.medium
        #: whether every step checks the channel's admission (a channel from outside the package: a start of an
        #: agent that never asked would otherwise go unnoticed; the package's own channels are trusted)
        self.check_admission = not trusted(self.channel)
        n, r = self.n_agents, self.n_copies
        self._sqrt_dt = np.sqrt(self.dt)
        self._ones = np.ones(n)
        self._no_agents = np.zeros((r, n), dtype=bool)
        self._no_agents.flags.writeable = False
        self._no_copies = np.zeros(r, dtype=np.int64)
        self._no_copies.flags.writeable = False
        self.step_count = -1  # not reset yet
        self._obs_cols: list[np.ndarray] = []
        self._flags_stale = False

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: CopySeeds = None) -> np.ndarray:
        """Start a new episode in every copy: x(0) = 0, nothing in flight.

        :param seed: seed of the run; copy ``i`` draws from the ``i``-th spawned child of this seed (or from the
            ``i``-th of a list of one SeedSequence per copy, :func:`~cnet_env.sim.streams.spawn_generators`)
        :return: the first observations, ``(R, N, OBS_DIM)`` float32
        """
        r, n, q = self.n_copies, self.n_agents, self.tau_steps
        noise_gens, channel_gens = spawn_generators(seed, r, 2)
        self._noise = BlockStream(noise_gens, n, "normal", scale=self._sqrt_dt)
        self._uniforms = (BlockStream(channel_gens, self.channel.uniform_width, "uniform")
                          if self.channel.needs_uniforms else None)
        self.x = np.zeros((r, n))
        self.e = np.zeros((r, n))
        self.e_step_start = np.zeros((r, n))
        self.last_increment = np.zeros((r, n))
        # x = (noise collected since the episode start) + (sum of the control jumps); keeping the jumps lets an
        # arrival recover each agent's noise since the send without tracking the noise every step
        self._jumps = np.zeros((r, n))
        # packets in flight, indexed by start step mod τ/dt: senders, broadcast states, the noise totals at the
        # start, counts per copy, the start step of each slot, and the topology's record with the channel's fates
        self._ring_sent = np.zeros((q, r, n), dtype=bool)
        self._ring_snap = np.zeros((q, r, n))
        self._ring_noise = np.zeros((q, r, n))
        self._ring_count = np.zeros((q, r), dtype=np.int64)
        self._ring_start = [0] * q  # the start step of each slot (Python ints: read and written per packet)
        self._ring_any = [False] * q  # a list: read every step, a numpy index would cost more than the test
        self.own_in_flight = np.zeros((r, n), dtype=np.int16)
        self.last_start_step = np.zeros(r, dtype=np.int64)
        self.last_arrival_step = np.zeros(r, dtype=np.int64)
        # what agents know: the last start each heard, the last packet each received ((R, 1) where everyone
        # learns everything at once, (R, N) where the side channel is local)
        self.last_heard_step = self.topology.agent_clock(r)
        self.last_received_step = self.topology.agent_clock(r)
        self._ring_starts: list[tuple[Starts, tuple[np.ndarray | None, np.ndarray | None]] | None] = [None] * q
        self.channel.reset(r)
        self._obs64 = np.zeros((r, n, OBS_DIM))
        wait, can_start = self.channel.access(0)
        self._obs64[:, :, OBS_ACCESS_WAIT] = wait
        self._obs64[:, :, OBS_CAN_START] = can_start
        self._obs_cols = self._column_views()
        self._flags_stale = False  # nothing in flight: the buffer's zeros are right
        self.step_count = 0
        for recorder in self.recorders:
            recorder.reset(self)
        return self.observe()

    @property
    def in_flight(self) -> np.ndarray:
        """(R,) packets (lost or not) occupying the channel, as the channel counts them."""
        return self.medium.in_flight

    @property
    def time(self) -> float:
        """Current time k·dt."""
        return self.step_count * self.dt

    # ------------------------------------------------------------------ dynamics
    def step(self, actions: np.ndarray) -> StepResult:
        """Advance every copy by one decision period.

        :param actions: ``(R, N)`` array of 0 (silent) / 1 (transmit); bool or integer dtype
        :return: the step's costs, rewards and counters
        """
        if self.step_count < 0:
            raise RuntimeError("step() called before reset()")
        want = self._check_actions(actions)
        k = self.step_count
        q = self.tau_steps

        # one uniform per copy × agent every step, used or not, so a copy's draws never depend on others
        uniforms = self._uniforms.draw() if self._uniforms is not None else None
        if self.check_admission:
            waiting = self.channel.pending()  # copied: admit may change the MAC's queue in place
            waiting = None if waiting is None else np.array(waiting)
            admission = self.channel.admit(want, k, uniforms)
            check_admission(self.channel, admission, want, waiting, k)
        else:
            admission = self.channel.admit(want, k, uniforms)
        started, refused, deferred = admission.started, admission.refused, admission.deferred
        # most steps start nothing anywhere: one global test skips the channel's loss logic then (count_nonzero is
        # a plain C call; ndarray.any() goes through a Python wrapper, which dominates at one copy)
        total_started = np.count_nonzero(started)
        if total_started:
            n_started = self._count_rows(started, total_started)
            slot = k % q
            sent = self._ring_sent[slot]
            np.copyto(sent, started)  # the ring's own copy: the step result hands ``started`` to the caller
            starts = self.topology.expand_starts(sent, n_started)
            fates = self.medium.lose(starts, n_started, k, uniforms)
            self._ring_starts[slot] = (starts, fates)
            np.copyto(self._ring_snap[slot], self.x)
            np.subtract(self.x, self._jumps, out=self._ring_noise[slot])
            self._ring_count[slot] = n_started
            self._ring_start[slot] = k
            self._ring_any[slot] = True
            self.own_in_flight += started
            any_start = n_started > 0
            if self.recorders:
                lost_packets = self.topology.packet_losses(starts, fates[0])
                for recorder in self.recorders:
                    recorder.on_starts(self, slot, any_start, lost_packets)
            self.topology.restart_noise(self.e, starts)
            self.last_heard_step.reshape(-1)[starts.heard] = k
            self.last_start_step[any_start] = k
            self._flags_stale = True
        else:
            n_started = self._no_copies
            for recorder in self.recorders:
                recorder.on_quiet(self)
        self.e_step_start[...] = self.e  # an Ellipsis assignment: numpy's cheapest copy into an existing array

        # exact noise over the step and the bridge expectation of ∫ xᵀLx given the end points
        dw = self._noise.draw()
        x0 = self.x
        x1 = x0 + dw
        self.e += dw
        self.last_increment = dw
        cost = self.topology.step_cost(x0, x1, self.dt)
        for recorder in self.recorders:
            recorder.on_noise(self)
        self.x = x1
        self.step_count = k + 1

        delivered, lost, n_delivered, n_lost, receptions, missed, collisions = self._arrivals((k + 1) % q)
        reward = -cost
        if self.config.comm_cost:
            reward = reward - self.config.comm_cost * n_started
        total_wanted = np.count_nonzero(want)
        refusals = self._no_copies
        if refused is not None:
            total_refused = np.count_nonzero(refused)
            if total_refused:
                refusals = self._count_rows(refused, total_refused)
        deferrals = self._no_copies if deferred is None else self._count_rows(deferred, np.count_nonzero(deferred))
        return StepResult(cost=cost, reward=reward,
                          attempts=self._count_rows(want, total_wanted) if total_wanted else self._no_copies,
                          starts=n_started, refusals=refusals, deferrals=deferrals, deliveries=n_delivered,
                          losses=n_lost, collisions=collisions, started=started,
                          refused=self._no_agents if refused is None else refused, delivered=delivered, lost=lost,
                          receptions=receptions, missed_receptions=missed)

    def _count_rows(self, mask: np.ndarray, total: int | np.integer) -> np.ndarray:
        # (R, N) bool -> (R,) int64, given the mask's total count (known to the caller from its any-test)
        if self.n_copies == 1:
            return np.array([total], dtype=np.int64)
        return _count_rows(mask, self._ones)

    def _check_actions(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions)
        if actions.shape != (self.n_copies, self.n_agents):
            raise ValueError(f"actions must have shape {(self.n_copies, self.n_agents)}, got {actions.shape}")
        if actions.dtype == bool:
            return actions.copy()  # the result's masks must not alias the caller's buffer
        if not np.issubdtype(actions.dtype, np.number):
            raise TypeError(f"actions must be 0/1 numbers or bools, got dtype {actions.dtype}")
        want = actions == 1
        if not (want | (actions == 0)).all():
            bad = actions[~(want | (actions == 0))]
            raise ValueError(f"actions must be 0 (silent) or 1 (transmit), got {bad.ravel()[:5]}")
        return want

    def _arrivals(self, slot: int) -> tuple[np.ndarray, ...]:
        """Deliver (or drop) the packets due now, those of ring ``slot``: the channel releases them, the topology
        applies them (:meth:`~cnet_env.sim.topology.Topology.arrive`).

        :return: ``(delivered, lost)`` packet masks ``(R, N)``, their per-copy counts, and the per-copy
            receptions, missed receptions and collisions
        """
        if not self._ring_any[slot]:
            none = self._no_copies
            return self._no_agents, self._no_agents, none, none, none, none, none
        self._ring_any[slot] = False  # every field of the slot is overwritten by its next use
        entry = self._ring_starts[slot]
        assert entry is not None
        self._ring_starts[slot] = None
        starts, fates = entry
        sent = self._ring_sent[slot]
        n_due = self._ring_count[slot]
        spoiled = self.medium.release(int(self._ring_start[slot]), starts, n_due)
        due = self.topology.arrive(starts, sent, n_due, fates, spoiled, self.channel.collides, self._ring_snap[slot],
                                   self._ring_noise[slot], self.x, self._jumps, self.last_received_step,
                                   self.step_count)
        copies = due.copies
        if copies.size:
            self.last_arrival_step[copies] = self.step_count
            for recorder in self.recorders:
                recorder.on_arrivals(self, slot, copies)
        self.own_in_flight -= sent
        self._flags_stale = True
        return due.delivered, due.lost, due.n_delivered, due.n_lost, due.receptions, due.missed, due.collisions

    # ------------------------------------------------------------------ what agents know
    def observe(self) -> np.ndarray:
        """Per-agent observations at the current instant, ``(R, N, OBS_DIM)`` float32 (a fresh array).

        See :data:`OBS_NAMES` and :data:`OBS_DOC`.
        """
        obs = self._obs64  # entries that change only at channel events are kept up to date there
        cols = self._obs_cols
        if self._flags_stale:
            self._refresh_channel_flags()
        k = self.step_count
        cols[OBS_E][...] = self.e
        cols[OBS_E_STEP_START][...] = self.e_step_start
        # the last start each agent heard, the last packet it received (one clock per copy on the complete graph)
        heard, received = self.last_heard_step, self.last_received_step
        if heard.size == 1:  # one clock: Python arithmetic, the same IEEE operations at a tenth of numpy's call cost
            cols[OBS_TIME_SINCE_START].fill((k - heard.item()) * self.dt)
            cols[OBS_TIME_SINCE_ARRIVAL].fill((k - received.item()) * self.dt)
        else:
            cols[OBS_TIME_SINCE_START][...] = (k - heard) * self.dt
            cols[OBS_TIME_SINCE_ARRIVAL][...] = (k - received) * self.dt
        if not self.channel.static_access:
            wait, can_start = self.channel.access(k)
            obs[:, :, OBS_ACCESS_WAIT] = wait
            obs[:, :, OBS_CAN_START] = can_start
        pending = self.channel.pending()
        if pending is not None:
            obs[:, :, OBS_PENDING] = pending
        return obs.astype(np.float32)

    def _column_views(self) -> list[np.ndarray]:
        # (R, N) views of the observation buffer's entries: assigning to a view skips numpy's parsing of a
        # three-part index, which at one copy costs more than the copy itself; made for each new buffer (each
        # reset) and again after a copy or unpickling (__setstate__), where views would no longer alias the buffer
        return [self._obs64[:, :, i] for i in range(OBS_DIM)]

    def _refresh_channel_flags(self) -> None:
        # busy and own-in-flight change only when a packet starts or comes due; observe() refreshes them once,
        # however many events the step had
        cols = self._obs_cols
        cols[OBS_BUSY][...] = self.medium.busy()  # (R, 1) on the shared medium, (R, N) per receiver
        cols[OBS_OWN_IN_FLIGHT][...] = self.own_in_flight > 0
        self._flags_stale = False

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_obs_cols", None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._obs_cols = self._column_views() if "_obs64" in state else []

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` float32 arrays of shape ``(OBS_DIM,)`` bounding every observation entry."""
        inf = np.inf
        wait_high = self.channel.access_wait_bound()
        low = np.array([-inf, -inf, 0, 0, 0, 0, 0, 0, 0], dtype=np.float32)
        high = np.array([inf, inf, inf, 1, inf, 1, wait_high, 1, 1], dtype=np.float32)
        return low, high

    def state(self) -> np.ndarray:
        """Global state for a centralised critic, ``(R, N + N·OBS_DIM)`` float32.

        The states centred on their mean (the consensus value itself does not enter the cost), then every
        agent's observation, agent by agent.
        """
        centred = self.x - self.x.mean(axis=1, keepdims=True)
        return np.concatenate([centred.astype(np.float32), self.observe().reshape(self.n_copies, -1)], axis=1)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of :meth:`state`."""
        low, high = self.obs_bounds()
        n = self.n_agents
        inf = np.full(n, np.inf, dtype=np.float32)
        return np.concatenate([-inf, np.tile(low, n)]), np.concatenate([inf, np.tile(high, n)])
