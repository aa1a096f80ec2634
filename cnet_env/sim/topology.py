"""Who hears whom and what disagreement costs: the communication topology the core consults, and its medium.

One protocol, :class:`Topology` (what the core, the channels, the policies and the faces ask of a graph), which
builds the channel's :class:`Medium` (occupancy, busy sensing and the packets' fates by the channel's loss rule).
Two implementations:

* :class:`CompleteGraph`, the paper's all-to-all graph with its group reset (the fast path, ``graph="complete"``
  with ``mixing=1``): its :class:`SharedMedium` gives a packet one fate, an arrival resets everyone;
* :class:`GraphTopology`, any undirected connected graph: its :class:`ReceiverMedium` gives each reception its own
  fate and a local busy bit, and a reception mixes the sender's stale state into the receiver's (``mixing`` γ).

:func:`make_topology` (also ``config.topology``) picks one; the graph families live in :mod:`cnet_env.sim.graphs`.
"""

from __future__ import annotations

import functools
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np

from cnet_env.sim.graphs import EDGES_PREFIX, Edges, family_edges

#: Values of ``ConsensusConfig(cost_graph=...)``: whose Laplacian the cost xᵀLx uses.
COST_GRAPHS: tuple[str, ...] = ("complete", "communication")


# ================================================================================================ topologies
def _bridge_step_cost(quad_of_p_w: tuple[np.ndarray, np.ndarray], trace: float, dt: float) -> np.ndarray:
    quad_p, quad_w = quad_of_p_w
    return (dt / 3.0) * (0.75 * quad_p + 0.25 * quad_w) + trace * dt**2 / 6.0


def _count_rows(mask: np.ndarray, ones: np.ndarray) -> np.ndarray:
    # (R, N) bool -> (R,) int64; a BLAS product is ~3x faster than count_nonzero over short rows, but at one copy
    # count_nonzero is one C call where the product casts the mask first
    if mask.shape[0] == 1:
        return np.array([np.count_nonzero(mask)], dtype=np.int64)
    return (mask @ ones).astype(np.int64)


@dataclass(slots=True)
class Starts:
    """The transmissions that start at one step, as a topology describes them to the core and the channel.

    A topology may extend it (:class:`GraphStarts`: the receptions of each packet); the core keeps it with the
    packets until they come due and hands it back to the channel then.
    """

    started: np.ndarray
    """(R, N) bool: who starts (the core's copy, valid until the packets come due)."""
    heard: np.ndarray
    """Index into the flattened ``(R, L)`` arrays of :meth:`Topology.agent_clock` of every clock that hears a
    start (repeats allowed): a boolean ``(R,)`` mask of the copies with a start on the complete graph
    (``L = 1``), flat ``copy·N + agent`` indices of every sender and neighbour on a general graph (``L = N``)."""


@dataclass(slots=True)
class GraphStarts(Starts):
    """The transmissions that start at one step on a :class:`GraphTopology`, flattened over copies.

    Packets ``p`` (one per started (copy, sender)), their receptions (one per packet and neighbour of its sender,
    "pairs"), and in :attr:`heard` the (copy, agent) entries that hear a start (sender and neighbours, with
    repeats), as flat indices ``copy·N + agent`` into ``(R, N)`` arrays.
    """

    packet_copy: np.ndarray
    """(S,) copy of each packet."""
    packet_sender: np.ndarray
    """(S,) sender of each packet."""
    pair_packet: np.ndarray
    """(P,) index into the packets of each reception."""
    pair_copy: np.ndarray
    """(P,) copy of each reception."""
    pair_receiver: np.ndarray
    """(P,) receiving agent of each reception."""
    pair_arc: np.ndarray
    """(P,) index of the arc sender → receiver in :attr:`GraphTopology.arc_src` / ``arc_dst``."""
    pair_flat: np.ndarray
    """(P,) ``copy·N + receiver``."""

    @property
    def pair_sender(self) -> np.ndarray:
        """(P,) sender of each reception."""
        return self.packet_sender[self.pair_packet]


@dataclass(frozen=True)
class EventGraph:
    """What the per-receiver event simulation (:mod:`cnet_env.evaluation.continuous_graph`) needs of a graph."""

    neighbours: np.ndarray
    """``(N, d_max)`` each agent's neighbours, padded (entries at and beyond its degree are meaningless)."""
    degree: np.ndarray
    mixing: float
    laplacian: np.ndarray
    """The cost's ``(N, N)`` Laplacian."""
    connectivity: float
    """λ₂ of the communication graph's Laplacian (its slowest mode of agreement)."""
    n_arcs: int


@dataclass(slots=True)
class Arrivals:
    """What the packets that came due at one step did (the core's step result takes the counters from it)."""

    delivered: np.ndarray
    """(R, N) bool: whose packet arrived (on a general graph: was received by every neighbour)."""
    lost: np.ndarray
    """(R, N) bool: whose packet was lost (on a general graph: missed by at least one neighbour)."""
    n_delivered: np.ndarray
    """(R,) int: ``delivered`` per copy."""
    n_lost: np.ndarray
    """(R,) int: ``lost`` per copy."""
    receptions: np.ndarray
    """(R,) int: receptions (packet, receiver) completed."""
    missed: np.ndarray
    """(R,) int: receptions that failed."""
    collisions: np.ndarray
    """(R,) int: losses caused by overlapping transmissions (packets on the complete graph, receptions on a
    general graph)."""
    copies: np.ndarray
    """Sorted indices of the copies in which some agent's state changed."""


S = TypeVar("S", bound=Starts)


class Medium(ABC, Generic[S]):
    """The medium a channel's packets share, built by the topology (:meth:`Topology.medium`): it owns the
    occupancy, busy sensing and the packets' fates, decided by the loss rule the channel declares. The channel
    only admits (:meth:`cnet_env.sim.channel_interface.Channel.admit`); the core takes the started packets onto the
    medium (:meth:`lose`) and off it when they come due (:meth:`release`).

    :param loss_rule: the channel's rule on this kind of medium (its ``loss_model`` or ``reception_loss``)
    :param loss_prob: the probability of the ``"independent"`` rule's coins (``None`` where the rule has none)
    :param tau_steps: q = τ/dt, the steps a packet occupies the medium
    :raises ValueError: an ``"independent"`` rule without its probability
    """

    def __init__(self, loss_rule: str, loss_prob: float | None, tau_steps: int) -> None:
        if loss_rule == "independent" and loss_prob is None:
            raise ValueError("a channel whose loss rule is 'independent' must give its independent_loss_prob")
        self.loss_rule, self.loss_prob, self.tau_steps = loss_rule, float(loss_prob or 0.0), tau_steps
        #: (R,) packets (lost or not) occupying the medium, per copy
        self.in_flight = np.zeros(0, dtype=np.int64)

    def reset(self, n_copies: int) -> None:
        """Forget everything in flight for a new episode of ``n_copies`` copies."""
        self.in_flight = np.zeros(n_copies, dtype=np.int64)

    @abstractmethod
    def lose(self, starts: S, n_started: np.ndarray, step: int, uniforms: np.ndarray | None
             ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Take the packets that start now (their record ``starts``, ``n_started`` ``(R,)`` per copy, at step
        ``step``) onto the medium and return ``(lost, collided)`` at their start, each ``None`` where empty, as
        :meth:`Topology.arrive` reads them; ``uniforms`` are the channel's (the ``"independent"`` rule's coins)."""

    @abstractmethod
    def release(self, start_step: int, starts: S, n_due: np.ndarray) -> np.ndarray | None:
        """Take the ``n_due`` (``(R,)``) packets started at ``start_step`` (their record ``starts``) off the medium;
        return what an overlap that began after their start lost after all, or ``None``."""

    @abstractmethod
    def busy(self) -> np.ndarray:
        """Bool broadcastable to ``(R, N)``: what each agent senses, a transmission occupying the medium where it
        listens (the side channel's busy bit, and carrier sense)."""

    @abstractmethod
    def free_wait(self, step: int) -> np.ndarray:
        """Int broadcastable to ``(R, N)``: steps from ``step`` until the medium each agent senses is idle."""


class SharedMedium(Medium[Starts]):
    """The complete graph's medium: every agent hears every transmission, so a packet has one fate, per copy.

    Rules (the channel's ``loss_model``): ``"none"``; ``"independent"``, each packet by its own coin;
    ``"overlap"``, any two packets overlapping in time are both lost, a start while a packet flies spoiling that
    one too (pure ALOHA); ``"same_slot"`` / ``"same_step"``, the packets of a step in which two or more start.
    """

    def reset(self, n_copies: int) -> None:
        """Forget the packets in flight, when the medium comes free and the steps at which starts spoiled them."""
        super().reset(n_copies)
        self._spoil_step = np.full(n_copies, -1, dtype=np.int64)  # last start that spoiled everything in flight
        self._free_step = np.zeros(n_copies, dtype=np.int64)  # first step at which the medium is idle again

    def lose(self, starts: Starts, n_started: np.ndarray, step: int, uniforms: np.ndarray | None
             ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(R, N)`` bool of the new packets lost at their start (or ``None``), and ``None``."""
        started, rule, lost = starts.started, self.loss_rule, None
        if rule == "independent":
            lost = started & (np.asarray(uniforms) < self.loss_prob)
        elif rule == "overlap":
            spoiling = starts.heard & (self.in_flight > 0)  # heard: the copies with a start
            self._spoil_step[spoiling] = step
            lost = started & ((n_started >= 2) | spoiling)[:, None]
        elif rule != "none":  # same_slot, same_step
            lost = started & (n_started >= 2)[:, None]
        self.in_flight += n_started
        self._free_step[starts.heard] = step + self.tau_steps
        return lost, None

    def release(self, start_step: int, starts: Starts, n_due: np.ndarray) -> np.ndarray | None:
        """``(R,)`` bool of the copies in which every due packet is lost after all (``"overlap"``), or ``None``."""
        self.in_flight -= n_due
        if self.loss_rule != "overlap":
            return None
        spoiled = self._spoil_step > start_step
        return spoiled if np.count_nonzero(spoiled) else None

    def busy(self) -> np.ndarray:
        """``(R, 1)``: a transmission occupies the medium."""
        return (self.in_flight > 0)[:, None]

    def free_wait(self, step: int) -> np.ndarray:
        """``(R, 1)``: steps until the last packet started leaves the medium."""
        return np.maximum(self._free_step - step, 0)[:, None]


class ReceiverMedium(Medium[GraphStarts]):
    """A general graph's medium, per receiver: each agent hears its own and its neighbours' transmissions, so
    each reception (packet, receiver) has its own fate and the busy bit is local.

    Rules (the channel's ``reception_loss``): ``"none"``; ``"independent"``, each reception by its own coin (one
    uniform per arc); ``"interference"``, another transmission audible at the receiver overlaps the packet in time
    (the receiver's own, half duplex, or another neighbour's, hidden terminals included).

    :param n_agents: N
    """

    def __init__(self, n_agents: int, loss_rule: str, loss_prob: float | None, tau_steps: int) -> None:
        super().__init__(loss_rule, loss_prob, tau_steps)
        self.n_agents = n_agents

    def reset(self, n_copies: int) -> None:
        """Forget everything audible anywhere."""
        super().reset(n_copies)
        shape = (n_copies, self.n_agents)
        # per copy and agent: transmissions audible there (own and neighbours') in flight, the step of the
        # last start audible there, and the first step at which nothing audible is in flight any more
        self._audible = np.zeros(shape, dtype=np.int64)
        self._last_audible_start = np.full(shape, -1, dtype=np.int64)
        self._audible_free_step = np.zeros(shape, dtype=np.int64)

    def lose(self, starts: GraphStarts, n_started: np.ndarray, step: int, uniforms: np.ndarray | None
             ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(P,)`` bool per reception (``None``: none): lost at the start, and lost by interference. Under
        ``"interference"`` a reception (p, i) is lost if, at p's start, a transmission audible at ``i`` is still in
        flight or another one audible at ``i`` starts in the same step."""
        self.in_flight += n_started
        heard = starts.heard
        audible = self._audible.reshape(-1)
        lost = collided = None
        if self.loss_rule == "interference":
            pairs = starts.pair_flat
            before = audible[pairs]  # transmissions audible at each receiver still in flight from earlier steps
            np.add.at(audible, heard, 1)
            lost = collided = (before > 0) | (audible[pairs] - before >= 2)
        else:
            np.add.at(audible, heard, 1)
            if self.loss_rule == "independent":
                lost = np.asarray(uniforms)[starts.pair_copy, starts.pair_arc] < self.loss_prob
        self._last_audible_start.reshape(-1)[heard] = step
        self._audible_free_step.reshape(-1)[heard] = step + self.tau_steps
        return lost, collided

    def release(self, start_step: int, starts: GraphStarts, n_due: np.ndarray) -> np.ndarray | None:
        """``(P,)`` bool of the receptions lost after all (``"interference"``: a start audible at the receiver
        after the packet's start, while it was in flight), or ``None``."""
        self.in_flight -= n_due
        np.subtract.at(self._audible.reshape(-1), starts.heard, 1)
        if self.loss_rule != "interference":
            return None
        spoiled = self._last_audible_start.reshape(-1)[starts.pair_flat] > start_step
        return spoiled if np.count_nonzero(spoiled) else None

    def busy(self) -> np.ndarray:
        """``(R, N)``: the agent itself or a neighbour is transmitting."""
        return self._audible > 0

    def free_wait(self, step: int) -> np.ndarray:
        """``(R, N)``: steps until nothing audible at the agent is in flight."""
        return np.maximum(self._audible_free_step - step, 0)


class Topology(ABC, Generic[S]):
    """What the core, the channels, the policies and the faces ask of a communication topology.

    A topology holds no run state (one object may serve many cores): it answers with the arrays it is given. The
    core asks it at every step for the methods below up to :meth:`arrive`; the policies ask it which simultaneous
    senders would disturb each other (:meth:`keep_apart`), the faces how to turn collisions into a rate
    (:meth:`collision_rate`). See ``docs/extending.md`` for a new kind of topology.
    """

    #: short name (display, tests)
    name: ClassVar[str] = "topology"
    #: whether an arrival resets every agent of its copy to the sender's state (the paper's group reset, which
    #: the reduced estimators and the event-by-event simulators are derived for)
    group_reset: ClassVar[bool] = False
    #: whether each reception has a fate of its own and a start restarts ``e`` of its hearers only, so that the
    #: continuous-time system is simulated per receiver (:mod:`cnet_env.evaluation.continuous_graph`, which asks
    #: :meth:`event_graph` for the graph)
    receiver_event_form: ClassVar[bool] = False
    n_agents: int
    """N."""
    laplacian_trace: float
    """tr L of the cost's Laplacian."""

    @property
    @abstractmethod
    def n_links(self) -> int:
        """Independent fates per copy a channel may draw a coin for: one per sender on the shared medium, one per
        arc (sender → receiver) on a general graph."""

    @abstractmethod
    def medium(self, loss_model: str, reception_loss: str, loss_prob: float | None, tau_steps: int) -> Medium[S]:
        """A fresh medium for one channel, ruled by the loss rule the channel declares for this kind of medium.

        :param loss_model: the channel's rule where a packet has one fate (:class:`SharedMedium`)
        :param reception_loss: its rule where each reception has its own (:class:`ReceiverMedium`)
        :param loss_prob: the probability of its independent coins, or ``None``
        :param tau_steps: q = τ/dt
        """

    @abstractmethod
    def laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian of the cost."""

    def cost_normalization(self, tau: float) -> float:
        """τ·tr L: the normalisation of the cost J (the paper's τ·N(N − 1) on the complete cost graph)."""
        return tau * self.laplacian_trace

    @abstractmethod
    def step_cost(self, x0: np.ndarray, x1: np.ndarray, dt: float) -> np.ndarray:
        """E ∫₀^dt xᵀLx for Brownian bridges from ``x0`` to ``x1`` (``(R, N)`` each), per copy."""

    @abstractmethod
    def agent_clock(self, n_copies: int) -> np.ndarray:
        """A fresh zero step clock of what agents learn (the last start heard, the last packet received),
        ``(R, 1)`` where every agent learns everything at once (one clock per copy), else ``(R, N)``; it
        broadcasts against ``(R, N)`` and :attr:`Starts.heard` indexes it flattened."""

    @abstractmethod
    def expand_starts(self, started: np.ndarray, n_started: np.ndarray | None = None) -> S:
        """The record of the transmissions ``started`` (``(R, N)`` bool; ``n_started`` its row sums, if known)."""

    @abstractmethod
    def restart_noise(self, e: np.ndarray, starts: S) -> None:
        """Restart ``e`` (``(R, N)``, in place) of the agents that hear the starts."""

    def packet_losses(self, starts: S, lost: np.ndarray | None) -> np.ndarray | None:
        """The medium's losses at the start as an ``(R, N)`` mask of packets, where a packet has one fate
        (recorders read it); ``None`` where receptions have fates of their own (the default) or none is lost."""
        return None

    @abstractmethod
    def arrive(self, starts: S, sent: np.ndarray, n_due: np.ndarray, fates: tuple[np.ndarray | None, ...],
               spoiled: np.ndarray | None, collides: bool, snap: np.ndarray, noise_at_start: np.ndarray,
               x: np.ndarray, jumps: np.ndarray, last_received: np.ndarray, step: int) -> Arrivals:
        """Deliver (or drop) the packets ``starts`` now due, moving the receivers' states in place.

        :param starts: their record (:meth:`expand_starts`)
        :param sent: ``(R, N)`` bool, their senders
        :param n_due: ``(R,)`` int, how many per copy
        :param fates: ``(lost, collided)`` from :meth:`Medium.lose` at their start
        :param spoiled: what :meth:`Medium.release` lost after all (by interference)
        :param collides: the channel's :attr:`~cnet_env.sim.channels.Channel.collides`
        :param snap: ``(R, N)`` the states broadcast at the start
        :param noise_at_start: ``(R, N)`` each agent's noise total at the start
        :param x: ``(R, N)`` the states (updated in place)
        :param jumps: ``(R, N)`` the sums of the control jumps, ``x`` minus the noise total (updated in place)
        :param last_received: the :meth:`agent_clock` of the last packet received (updated in place)
        :param step: the step now ending (the clock's new value)
        :return: the masks and counters, and the copies whose states changed
        """

    def event_graph(self) -> EventGraph:
        """The graph as the per-receiver event simulation reads it; only where :attr:`receiver_event_form`."""
        raise NotImplementedError(f"{type(self).__name__} has no per-receiver event form (receiver_event_form)")

    @abstractmethod
    def keep_apart(self, send: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The same-step tie-break of a policy: keep, at random, senders of which no two hear each other
        (``send`` ``(R, N)`` bool, changed in place and returned; draws from ``rng`` only where two conflict)."""

    @abstractmethod
    def collision_rate(self, collisions: float, due_packets: float, due_receptions: float) -> float:
        """The share of what came due that collided, per the unit the core counts collisions in (NaN: nothing)."""


class CompleteGraph(Topology[Starts]):
    """All-to-all communication, cost on the complete graph's Laplacian L = N·I − 11ᵀ (tr L = N(N − 1)).

    Every start restarts every agent's ``e`` in its copy (Assumption 4), a packet has one fate, and an arrival is
    the group reset of ``docs/model.md``'s "The arrival rule". Everything runs on ``(R, N)`` rows (the fast path):
    no per-reception record is built.

    :param n_agents: N >= 2
    """

    name = "complete"
    group_reset = True

    def __init__(self, n_agents: int) -> None:
        self.n_agents = int(n_agents)
        self.laplacian_trace = float(self.n_agents * (self.n_agents - 1))
        self._ones = np.ones(self.n_agents)

    @property
    def n_links(self) -> int:
        """One per sender: a packet has one fate."""
        return self.n_agents

    def medium(self, loss_model: str, reception_loss: str, loss_prob: float | None, tau_steps: int
               ) -> SharedMedium:
        """The shared medium, ruled by ``loss_model``."""
        return SharedMedium(loss_model, loss_prob, tau_steps)

    def laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian N·I − 11ᵀ of the cost."""
        n = self.n_agents
        return n * np.eye(n) - np.ones((n, n))

    def step_cost(self, x0: np.ndarray, x1: np.ndarray, dt: float) -> np.ndarray:
        """E ∫₀^dt xᵀLx for Brownian bridges from ``x0`` to ``x1`` (``(R, N)`` each), per copy.

        E∫₀ʰ xᵀLx = h/3·(aᵀLa + aᵀLb + bᵀLb) + tr(L)·h²/6, and aᵀLa + aᵀLb + bᵀLb = ¾·Q(a + b) + ¼·Q(b − a) with
        Q(v) = vᵀLv = N·|v − v̄|². Centring first avoids the cancellation of N·v·v − (Σv)² when the consensus
        value has drifted far.
        """
        n = self.n_agents
        bridge = self.laplacian_trace * dt**2 / 6.0  # E ∫ ξᵀLξ of the bridge fluctuation
        if x0.shape[0] == 1:
            # the same formula on 1-D rows: per-call overhead dominates a single copy
            a, b = x0[0], x1[0]
            p, w = a + b, b - a
            # np.add.reduce is what ndarray.sum() and mean() call, without their Python wrappers
            p -= np.add.reduce(p) / n
            w -= np.add.reduce(w) / n
            # ndarray.dot calls the same BLAS ddot as ``@`` without the matmul ufunc's dispatch
            quad1 = n * (0.75 * float(p.dot(p)) + 0.25 * float(w.dot(w)))
            return np.array([(dt / 3.0) * quad1 + bridge])
        ones = self._ones
        p = x0 + x1
        w = x1 - x0
        # row sums as BLAS matrix-vector products: much faster than reductions over short rows
        p -= (p @ ones / n)[:, None]
        w -= (w @ ones / n)[:, None]
        quad = (0.75 * n) * ((p * p) @ ones) + (0.25 * n) * ((w * w) @ ones)
        return (dt / 3.0) * quad + bridge

    def agent_clock(self, n_copies: int) -> np.ndarray:
        """``(R, 1)``: every agent of a copy hears every start and receives every packet."""
        return np.zeros((n_copies, 1), dtype=np.int64)

    def expand_starts(self, started: np.ndarray, n_started: np.ndarray | None = None) -> Starts:
        """The starts as they are: ``heard`` is the mask of the copies with one."""
        return Starts(started, np.asarray(started.any(axis=1) if n_started is None else n_started > 0))

    def restart_noise(self, e: np.ndarray, starts: Starts) -> None:
        """Restart ``e`` (``(R, N)``, in place) of the agents that heard a start: all of a copy with one."""
        np.copyto(e, 0.0, where=starts.heard[:, None])  # cheaper than a boolean-mask assignment

    def packet_losses(self, starts: Starts, lost: np.ndarray | None) -> np.ndarray | None:
        """The channel's ``(R, N)`` packet losses themselves."""
        return lost

    def arrival_states(self, snap: np.ndarray, delivered: np.ndarray, n_delivered: np.ndarray,
                       noise_since_start: np.ndarray) -> np.ndarray:
        """States right after the arrival of packets started at one step, in the copies that received any.

        :param snap: ``(C, N)`` states the agents broadcast at the start (only the senders' entries matter)
        :param delivered: ``(C, N)`` bool, whose packet arrived
        :param n_delivered: ``(C,)`` int >= 1, how many
        :param noise_since_start: ``(C, N)`` noise each agent collected since the start
        :return: ``(C, N)`` the new states
        """
        # a row reduction, not a BLAS product: its rounding must not depend on the number of copies
        # (np.add.reduce is what ndarray.sum calls, without its Python wrapper)
        consensus = np.add.reduce(snap * delivered, axis=1) / n_delivered
        return consensus[:, None] + noise_since_start

    def arrive(self, starts: Starts, sent: np.ndarray, n_due: np.ndarray, fates: tuple[np.ndarray | None, ...],
               spoiled: np.ndarray | None, collides: bool, snap: np.ndarray, noise_at_start: np.ndarray,
               x: np.ndarray, jumps: np.ndarray, last_received: np.ndarray, step: int) -> Arrivals:
        """The group reset (:meth:`arrival_states`) in every copy where a packet arrived; a packet is lost by its
        fate at the start or, for the whole copy, by ``spoiled`` (``(R,)`` bool); every loss of a channel that
        :attr:`~cnet_env.sim.channels.Channel.collides` is a collision; receptions are N − 1 per packet."""
        lost_at_start = fates[0]
        lost = sent & lost_at_start if lost_at_start is not None else np.zeros(sent.shape, dtype=bool)
        if spoiled is not None:
            lost |= sent & spoiled[:, None]
        if np.count_nonzero(lost):
            delivered = sent & ~lost
            n_delivered = _count_rows(delivered, self._ones)
        else:
            delivered, n_delivered = sent.copy(), n_due.copy()
        copies = n_delivered.nonzero()[0]
        if copies.size == x.shape[0]:  # every copy (always, at one copy): the same row operations without gathers
            noise_now = x - jumps
            x_new = self.arrival_states(snap, delivered, n_delivered, noise_now - noise_at_start)
            np.subtract(x_new, noise_now, out=jumps)
            x[...] = x_new
            last_received[...] = step
        elif copies.size:
            noise_now = x[copies] - jumps[copies]
            x_new = self.arrival_states(snap[copies], delivered[copies], n_delivered[copies],
                                        noise_now - noise_at_start[copies])
            jumps[copies] = x_new - noise_now
            x[copies] = x_new
            last_received[copies] = step
        n_lost = n_due - n_delivered
        links = self.n_agents - 1
        return Arrivals(delivered, lost, n_delivered, n_lost, n_delivered * links, n_lost * links,
                        n_lost if collides else np.zeros_like(n_lost), copies)

    def keep_apart(self, send: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Keep one uniformly chosen sender in every copy with several (everyone hears everyone)."""
        senders = np.flatnonzero(send)  # row-major: sorted by copy, few per step
        if senders.size < 2:
            return send
        copies = senders // send.shape[1]
        if not (copies[1:] == copies[:-1]).any():
            return send
        # random keys; per copy keep the sender with the largest key
        keys = rng.random(senders.size)
        order = np.lexsort((keys, copies))  # by copy, then key ascending
        last_of_copy = np.r_[copies[order][1:] != copies[order][:-1], True]
        flat = send.reshape(-1)
        flat[senders] = False
        flat[senders[order[last_of_copy]]] = True
        return send

    def collision_rate(self, collisions: float, due_packets: float, due_receptions: float) -> float:
        """Per packet: a collision loses the packet for everyone."""
        return float(collisions / due_packets) if due_packets else float("nan")


class GraphTopology(Topology[GraphStarts]):
    """An undirected connected communication graph with per-receiver receptions and a local side channel
    (``docs/model.md``, "General communication graphs"): each reception has its own fate and moves its receiver by
    :meth:`reception_states` (several packets of one step through the mean of their senders' states), a start is
    heard by the sender and its neighbours, and the cost's Laplacian is ``cost_graph``'s (normalised by τ·tr L).

    :param n_agents: N >= 2
    :param edges: the edges ``(i, j)``, ``i < j`` (connected, validated by :func:`normalize_graph`)
    :param mixing: γ in (0, 1]
    :param cost_graph: one of :data:`COST_GRAPHS`
    :param family: the graph's name (for display)
    """

    name = "graph"
    receiver_event_form = True

    def __init__(self, n_agents: int, edges: Edges, mixing: float = 1.0, cost_graph: str = "complete",
                 family: str = "edges") -> None:
        n = self.n_agents = int(n_agents)
        self.family = family
        self.edges = np.array(edges, dtype=np.int64).reshape(-1, 2)
        self.mixing = float(mixing)
        self.cost_graph = cost_graph
        src = np.concatenate([self.edges[:, 0], self.edges[:, 1]])
        dst = np.concatenate([self.edges[:, 1], self.edges[:, 0]])
        order = np.lexsort((dst, src))
        #: the arcs (directed edges) sorted by sender then receiver: CSR of the neighbour lists
        self.arc_src, self.arc_dst = src[order], dst[order]
        self.n_arcs = int(self.arc_src.size)
        self.degree = np.bincount(self.arc_src, minlength=n).astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(self.degree)]).astype(np.int64)
        self.adjacency = np.zeros((n, n), dtype=bool)
        self.adjacency[self.arc_src, self.arc_dst] = True
        self._ones = np.ones(n)
        self._complete = CompleteGraph(n)
        if cost_graph == "complete":
            self.laplacian_trace = self._complete.laplacian_trace
        else:
            self.laplacian_trace = float(self.n_arcs)  # tr L = Σ degrees = 2|E|

    @property
    def n_links(self) -> int:
        """One per arc: each reception has its own coin."""
        return self.n_arcs

    def medium(self, loss_model: str, reception_loss: str, loss_prob: float | None, tau_steps: int
               ) -> ReceiverMedium:
        """The per-receiver medium, ruled by ``reception_loss``."""
        return ReceiverMedium(self.n_agents, reception_loss, loss_prob, tau_steps)

    def event_graph(self) -> EventGraph:
        """The graph as the per-receiver event simulation reads it (:attr:`receiver_event_form`)."""
        neighbours = np.zeros((self.n_agents, int(self.degree.max())), dtype=np.int64)
        for agent in range(self.n_agents):
            neighbours[agent, :self.degree[agent]] = self.neighbours(agent)
        connectivity = float(np.linalg.eigvalsh(self.communication_laplacian())[1])
        return EventGraph(neighbours, self.degree, self.mixing, self.laplacian(), connectivity, self.n_arcs)

    def neighbours(self, agent: int) -> np.ndarray:
        """The neighbours of ``agent``, sorted."""
        return self.arc_dst[self.indptr[agent]:self.indptr[agent + 1]]

    def communication_laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian D − A of the communication graph."""
        return np.diag(self.degree.astype(float)) - self.adjacency.astype(float)

    def laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian of the cost (the complete graph's or the communication graph's)."""
        return self._complete.laplacian() if self.cost_graph == "complete" else self.communication_laplacian()

    def step_cost(self, x0: np.ndarray, x1: np.ndarray, dt: float) -> np.ndarray:
        """E ∫₀^dt xᵀLx for Brownian bridges from ``x0`` to ``x1`` (``(R, N)`` each), per copy.

        On the complete cost graph this is :meth:`CompleteGraph.step_cost`; on the communication graph
        Q(v) = Σ_edges (v_a − v_b)² is summed over the edges, O(R·|E|).
        """
        if self.cost_graph == "complete":
            return self._complete.step_cost(x0, x1, dt)
        a, b = self.edges[:, 0], self.edges[:, 1]
        p = x0 + x1
        w = x1 - x0
        dp = p[:, a] - p[:, b]
        dw = w[:, a] - w[:, b]
        return _bridge_step_cost(((dp * dp).sum(axis=1), (dw * dw).sum(axis=1)), self.laplacian_trace, dt)

    def agent_clock(self, n_copies: int) -> np.ndarray:
        """``(R, N)``: each agent hears its own and its neighbours' starts and receives packets on its own."""
        return np.zeros((n_copies, self.n_agents), dtype=np.int64)

    def expand_starts(self, started: np.ndarray, n_started: np.ndarray | None = None) -> GraphStarts:
        """The packets, receptions and hearers of the transmissions ``started`` (``(R, N)`` bool).

        Work proportional to the neighbourhoods of the senders.
        """
        n = self.n_agents
        flat = np.flatnonzero(started)
        packet_copy, packet_sender = np.divmod(flat, n)
        degree = self.degree[packet_sender]
        n_pairs = int(degree.sum())
        pair_packet = np.repeat(np.arange(flat.size), degree)
        # arc index = first arc of the sender + position within its neighbour list
        offsets = np.arange(n_pairs) - np.repeat(np.cumsum(degree) - degree, degree)
        pair_arc = self.indptr[packet_sender][pair_packet] + offsets
        pair_receiver = self.arc_dst[pair_arc]
        pair_copy = packet_copy[pair_packet]
        pair_flat = pair_copy * n + pair_receiver
        return GraphStarts(started, np.concatenate([flat, pair_flat]), packet_copy, packet_sender, pair_packet,
                           pair_copy, pair_receiver, pair_arc, pair_flat)

    def restart_noise(self, e: np.ndarray, starts: GraphStarts) -> None:
        """Restart ``e`` (``(R, N)``, in place) of the agents that heard a start: each sender and its neighbours."""
        e.reshape(-1)[starts.heard] = 0.0

    def reception_states(self, x: np.ndarray, mean_broadcast: np.ndarray, noise_since_start: np.ndarray
                         ) -> np.ndarray:
        """New states of receivers: ``(1 − γ)·x + γ·(mean_broadcast + noise_since_start)`` (just the latter at γ = 1).

        :param x: the receivers' current states (1-d)
        :param mean_broadcast: the mean of the broadcast states they received now
        :param noise_since_start: the noise each collected since those packets started
        """
        target = mean_broadcast + noise_since_start
        if self.mixing == 1.0:
            return target
        return (1.0 - self.mixing) * x + self.mixing * target

    def arrive(self, starts: GraphStarts, sent: np.ndarray, n_due: np.ndarray, fates: tuple[np.ndarray | None, ...],
               spoiled: np.ndarray | None, collides: bool, snap: np.ndarray, noise_at_start: np.ndarray,
               x: np.ndarray, jumps: np.ndarray, last_received: np.ndarray, step: int) -> Arrivals:
        """Each received packet moves its receiver ``i`` by :meth:`reception_states`, with the mean of the
        broadcast states where ``i`` receives several packets at once; the senders do not move. ``fates`` and
        ``spoiled`` are per reception (``(P,)`` bool); ``spoiled`` receptions were lost by interference."""
        lost_at_start, collided = fates
        r, n = sent.shape
        none = np.zeros(r, dtype=np.int64)
        missed = lost_at_start
        if spoiled is not None:  # later overlaps are interference
            missed = spoiled if missed is None else missed | spoiled
            collided = spoiled if collided is None else collided | spoiled
        pair_copy = starts.pair_copy
        if missed is None or not missed.any():
            delivered, lost, n_delivered, n_lost = sent.copy(), np.zeros_like(sent), n_due.copy(), none
            receptions, n_missed, collisions = np.bincount(pair_copy, minlength=r), none, none
            received: slice | np.ndarray = slice(None)
        else:
            received = ~missed
            receptions = np.bincount(pair_copy[received], minlength=r)
            n_missed = np.bincount(pair_copy[missed], minlength=r)
            collisions = none
            if collided is not None:
                by_interference = missed & collided
                if by_interference.any():
                    collisions = np.bincount(pair_copy[by_interference], minlength=r)
            bad = starts.pair_packet[missed]  # repeats are harmless below
            lost = np.zeros((r, n), dtype=bool)
            lost[starts.packet_copy[bad], starts.packet_sender[bad]] = True
            delivered = sent & ~lost
            n_delivered = _count_rows(delivered, self._ones)
            n_lost = n_due - n_delivered
        copies = none[:0]
        targets_all = starts.pair_flat[received]
        if targets_all.size:
            sources = pair_copy[received] * n + starts.pair_sender[received]
            values = snap.reshape(-1)[sources]
            order = np.argsort(targets_all, kind="stable")
            targets = targets_all[order]
            mean = values[order]
            repeat = targets[1:] == targets[:-1]
            if repeat.any():  # some receivers got several packets at once: the mean of their broadcast states
                first = np.flatnonzero(np.concatenate(([True], ~repeat)))
                mean = np.add.reduceat(mean, first) / np.diff(np.append(first, targets.size))
                targets = targets[first]
            x_flat, jumps_flat = x.reshape(-1), jumps.reshape(-1)
            x_old = x_flat[targets]
            noise_now = x_old - jumps_flat[targets]
            x_new = self.reception_states(x_old, mean, noise_now - noise_at_start.reshape(-1)[targets])
            jumps_flat[targets] = x_new - noise_now
            x_flat[targets] = x_new
            last_received.reshape(-1)[targets] = step
            target_copies = targets // n  # sorted
            copies = target_copies[np.concatenate(([True], target_copies[1:] != target_copies[:-1]))]
        return Arrivals(delivered, lost, n_delivered, n_lost, receptions, n_missed, collisions, copies)

    def keep_apart(self, send: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Keep, in a random order of the senders, each one with no neighbour kept before it (per copy)."""
        senders = np.flatnonzero(send)
        if senders.size < 2:
            return send
        starts = self.expand_starts(send)
        flat = send.reshape(-1)
        conflicted = np.zeros(senders.size, dtype=bool)
        conflicted[starts.pair_packet[flat[starts.pair_flat]]] = True  # a sender with a sending neighbour
        if not conflicted.any():
            return send
        candidates = senders[conflicted]
        keys = rng.random(candidates.size)
        n = send.shape[1]
        flat[candidates] = False
        for index in candidates[np.argsort(keys, kind="stable")].tolist():
            copy, agent = divmod(index, n)
            if not send[copy, self.neighbours(agent)].any():
                flat[index] = True
        return send

    def collision_rate(self, collisions: float, due_packets: float, due_receptions: float) -> float:
        """Per reception: interference loses a reception, other neighbours may still receive the packet."""
        return float(collisions / due_receptions) if due_receptions else float("nan")


@functools.lru_cache(maxsize=64)
def make_topology(n_agents: int, edges: Edges | None = None, mixing: float = 1.0, cost_graph: str = "complete",
                  family: str = "complete") -> Topology[Any]:
    """The topology of a system (what :attr:`ConsensusConfig.topology <cnet_env.sim.config.ConsensusConfig.topology>`
    gives): :class:`CompleteGraph` for the complete graph (``edges`` ``None``) with ``mixing = 1``, else a
    :class:`GraphTopology`. Topologies hold no run state, so one object serves every config with the same graph.

    :param n_agents: N
    :param edges: the graph's validated edges (:func:`cnet_env.sim.graphs.normalize_graph`), ``None`` for the
        complete graph
    :param mixing: γ in (0, 1]
    :param cost_graph: one of :data:`COST_GRAPHS`
    :param family: the graph's name (for display; an ``"edges:…"`` string is shown as ``"edges"``)
    """
    n_agents = int(n_agents)
    if edges is None and mixing == 1.0:
        return CompleteGraph(n_agents)
    if edges is None:  # the complete graph with mixing < 1: the per-receiver rule on all pairs
        edges = family_edges("complete", n_agents)
    return GraphTopology(n_agents, edges, mixing, cost_graph, "edges" if family.startswith(EDGES_PREFIX) else family)
