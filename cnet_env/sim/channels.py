"""Channel models (medium access control) behind one interface, and their registry.

A channel states its admission and its loss rule (:class:`~cnet_env.sim.channel_interface.Channel`: every hook and
declaration); the topology builds the medium that applies the rule (:class:`cnet_env.sim.topology.Medium`), and
the core keeps the packets themselves, so nothing outside this module branches on a channel's name
(``docs/extending.md``, which also shows how to add one: one subclass and one line in :data:`CHANNELS`, or
:func:`register_channel` from a file of one's own).

All arrays are batched: ``(n_copies, n_agents)`` boolean masks, ``(n_copies,)`` counts. Time is the integer
step ``k`` shared by all copies; a transmission started at step ``k`` occupies the channel on
``[k·dt, k·dt + τ)``; the packets due at ``k·dt`` have been released before the decisions of step ``k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cnet_env.sim import registry
from cnet_env.sim.channel_interface import Admission, Channel, ChannelParams, check_declarations
from cnet_env.sim.topology import Topology
from cnet_env.theory.checks import check_real

if TYPE_CHECKING:  # the channels price themselves with cnet_env.theory.pricing, imported (scipy) on first use
    from cnet_env.sim.config import ConsensusConfig
    from cnet_env.theory.pricing import EtDesign, Prediction


@dataclass(frozen=True)
class LossParams(ChannelParams):
    """``bernoulli``'s parameter: each packet's loss probability (``ConsensusConfig(loss_prob=...)``)."""

    loss_prob: float = 0.1

    def __post_init__(self) -> None:
        object.__setattr__(self, "loss_prob", check_real("loss_prob", self.loss_prob, low=0.0, high=1.0,
                                                         high_open=True))


@dataclass(frozen=True)
class BackoffParams(ChannelParams):
    """``csma``'s parameter: the backoff window W·dt (``ConsensusConfig(backoff=...)``; ``None``: τ)."""

    backoff: float | None = None

    def __post_init__(self) -> None:
        # its range is a whole number of steps of dt, which the configuration checks (the block has no dt)
        object.__setattr__(self, "backoff", check_real("backoff", self.backoff, optional=True))


@dataclass(frozen=True)
class ScheduleParams(ChannelParams):
    """``tdma``'s parameters: the slot (>= τ) and whether the frame follows a distance-2 colouring of the graph
    (``ConsensusConfig(slot=..., tdma_reuse=...)``)."""

    slot: float | None = None
    tdma_reuse: bool = False

    def __post_init__(self) -> None:
        # the slot's range (>= τ, a whole number of steps of dt) is the configuration's: the block has no grid
        object.__setattr__(self, "slot", check_real("slot", self.slot, optional=True))
        if not isinstance(self.tdma_reuse, (bool, np.bool_)):
            raise TypeError(f"tdma_reuse must be a bool, got {type(self.tdma_reuse).__name__} {self.tdma_reuse!r}")
        object.__setattr__(self, "tdma_reuse", bool(self.tdma_reuse))


class IdealChannel(Channel):
    """``ideal``: no loss and no collision; packets still take τ to arrive."""

    event_form = True


class BernoulliChannel(Channel):
    """``bernoulli``: every packet is lost independently with probability ``loss_prob``, whatever the timing.

    This is how the paper's Lemma 2 treats loss.
    """

    name = "bernoulli"
    Params = LossParams
    loss_model = "independent"
    reception_loss = "independent"
    needs_uniforms = True
    uses_loss_prob = True
    event_form = True

    @property
    def independent_loss_prob(self) -> float | None:
        """The block's ``loss_prob``: every packet is lost by its own coin."""
        return self.params.loss_prob

    @classmethod
    def event_coins(cls, rng: np.random.Generator, shape: tuple[int, ...], loss_prob: float
                    ) -> np.ndarray | None:
        """One coin per packet: True where it survives (probability 1 − ``loss_prob``)."""
        return rng.random(shape) >= loss_prob

    @classmethod
    def event_delivered(cls, gap_before: np.ndarray, gap_after: np.ndarray, tau: float,
                        coins: np.ndarray | None) -> np.ndarray:
        """The packets' own coins: the start times do not matter."""
        if coins is None:
            raise ValueError(f"coins must be the packets' coins of {cls.__name__}.event_coins, got None")
        return coins

    @classmethod
    def independent_loss(cls, loss_prob: float) -> float:
        """``loss_prob`` itself."""
        return float(loss_prob)

    @classmethod
    def et_prediction(cls, design: EtDesign) -> Prediction:
        """Theorem 4's structure with the coin's p (:func:`cnet_env.theory.pricing.et_with_independent_loss`), beside
        Lemma 3's p_PA at the nominal load (the paper's Bernoulli channel stands for ALOHA's loss rate)."""
        from cnet_env import theory
        from cnet_env.theory import pricing

        p_pa = float(theory.aloha_loss_prob(design.rho, design.n_agents))
        return pricing.et_with_independent_loss(design, cls.independent_loss(design.loss_prob), p_pa)

    @property
    def uniform_width(self) -> int:
        """One uniform per fate the medium draws a coin for (:attr:`Topology.n_links
        <cnet_env.sim.topology.Topology.n_links>`): per sender, or per arc where each reception has its own."""
        return self.topology.n_links


class AlohaChannel(Channel):
    """``aloha`` (pure ALOHA): start at any step; any overlap of occupancy intervals loses every packet involved.

    Two starts at the same step overlap; a start while any packet (even an already collided one) still occupies
    the channel loses the new packet and every packet in flight. The sender is not told.

    On a general graph interference is per receiver (:class:`~cnet_env.sim.topology.ReceiverMedium`).
    """

    name = "aloha"
    loss_model = "overlap"
    reception_loss = "interference"
    collides = True
    event_form = True

    @classmethod
    def event_delivered(cls, gap_before: np.ndarray, gap_after: np.ndarray, tau: float,
                        coins: np.ndarray | None) -> np.ndarray:
        """Delivered iff the gaps before and after the start are both at least τ."""
        # occupancies [s, s + τ) overlap iff the gap before or after the start is shorter than τ
        return (gap_before >= tau) & (gap_after >= tau)

    @classmethod
    def independent_sending_loss_prob(cls, attempt_prob: float, n_agents: int, tau_steps: int) -> float | None:
        """A packet survives iff none of the other N − 1 agents starts in its step and no agent in the q − 1 steps
        before or after it: p = 1 − (1 − a)^((2q − 1)N − 1), exactly."""
        a = attempt_prob
        return -math.expm1(((2 * tau_steps - 1) * n_agents - 1) * math.log1p(-a)) if a < 1 else 1.0

    @classmethod
    def et_prediction(cls, design: EtDesign) -> Prediction:
        """Theorem 4, the exact cost and Lemma 3 on the step grid (:func:`cnet_env.theory.pricing.et_on_aloha`)."""
        from cnet_env.theory import pricing

        return pricing.et_on_aloha(design)



class SlottedAlohaChannel(Channel):
    """``slotted_aloha``: starts only at multiples of τ; two or more starts in one slot are all lost.

    A request between slot starts waits (is queued) and starts at the next slot start; repeated requests while
    waiting are one request. On a general graph a receiver misses a packet if another start audible there (its
    own or another neighbour's) falls in the same slot.
    """

    name = "slotted_aloha"
    loss_model = "same_slot"
    reception_loss = "interference"  # slots are aligned: only starts in the same slot overlap
    collides = True
    static_access = False
    admits_immediately = False
    slot_event_form = True

    @classmethod
    def event_slot_delivered(cls, n_started: np.ndarray) -> np.ndarray:
        """A slot's packets are delivered iff exactly one starts in it (the grid's rule, ``"same_slot"``)."""
        return np.asarray(n_started) == 1

    @classmethod
    def et_prediction(cls, design: EtDesign) -> Prediction:
        """The analogues of Lemma 3 and Theorem 4 and the exact cost
        (:func:`cnet_env.theory.pricing.et_on_slotted_aloha`)."""
        from cnet_env.theory import pricing

        return pricing.et_on_slotted_aloha(design)

    def reset(self, n_copies: int) -> None:
        """Forget the medium's state and the queued requests."""
        super().reset(n_copies)
        self._queued = np.zeros((n_copies, self.n_agents), dtype=bool)

    def admit(self, want, step, uniforms):
        """Start the requests (and the queued ones) at a slot start; queue those between slot starts."""
        if step % self.tau_steps == 0:
            started = want | self._queued
            self._queued[:] = False
            return Admission(started)
        self._queued |= want
        return Admission(np.zeros_like(want))

    def access(self, step):
        """The time until the next slot start; ``can_start`` 1 at a slot start."""
        phase = step % self.tau_steps
        wait = 0.0 if phase == 0 else (self.tau_steps - phase) * self.config.dt
        return np.full(self.n_agents, wait), np.full(self.n_agents, float(phase == 0))

    def pending(self):
        """The requests queued for the next slot start."""
        return self._queued


class TdmaChannel(Channel):
    """``tdma``: round-robin slots of ``slot`` >= τ; slot ``q`` belongs to agent ``q mod N``.

    Only the owner may start, and only at the slot's first step; every other request is refused (nothing is
    sent) and reported. No packet is ever lost.

    With ``tdma_reuse`` on a general graph, slot ``q`` belongs to every agent of colour ``q mod C`` of a
    distance-2 colouring (:func:`cnet_env.sim.graphs.distance2_coloring`): the frame is C slots, and since no two
    agents within two hops share a colour, no receiver ever hears two transmissions at once (the interference
    rule of the other channels is applied, and finds nothing to spoil).
    """

    name = "tdma"
    Params = ScheduleParams
    static_access = False
    admits_immediately = False
    scheduled = True
    refuses = True
    reception_loss = "interference"  # physically checked; the schedule leaves nothing to collide

    def __init__(self, config: ConsensusConfig, topology: Topology[Any] | None = None) -> None:
        super().__init__(config, topology)
        self.slot_steps = config.slot_steps
        #: each agent's slot within the frame (``None``: the round robin, agent i in slot i)
        self.colors = None if config.tdma_colors is None else np.array(config.tdma_colors, dtype=np.int64)
        self.n_slots = config.tdma_slots
        self.frame_steps = self.slot_steps * self.n_slots

    @property
    def schedule_period(self) -> int | None:
        """The frame: ``slot_steps`` × the number of slots."""
        return self.frame_steps

    @classmethod
    def tt_prediction(cls, rho_design: float, period_steps: int, tau_steps: int, loss_prob: float) -> Prediction:
        """TT in its own slot: Theorem 3 (:func:`cnet_env.theory.pricing.tt_scheduled`)."""
        from cnet_env.theory import pricing

        return pricing.tt_scheduled(rho_design)

    def access_wait_bound(self) -> float:
        """One frame: the longest an agent waits for its own slot."""
        return self.n_slots * self.params.slot  # the configuration resolved None to tau

    def owner_mask(self, step: int) -> np.ndarray:
        """``(N,)`` bool: the agents allowed to start at ``step`` (all False between slot starts)."""
        if self.colors is not None:
            if step % self.slot_steps != 0:
                return np.zeros(self.n_agents, dtype=bool)
            return self.colors == (step // self.slot_steps) % self.n_slots
        mask = np.zeros(self.n_agents, dtype=bool)
        if step % self.slot_steps == 0:
            mask[(step // self.slot_steps) % self.n_agents] = True
        return mask

    def admit(self, want, step, uniforms):
        """Start the owners' requests at their slot start; refuse every other request."""
        started = want & self.owner_mask(step)
        return Admission(started, refused=want & ~started)

    def access(self, step):
        """The time until each agent's own slot start; ``can_start`` 1 there."""
        slots = np.arange(self.n_agents) if self.colors is None else self.colors
        own_start = slots * self.slot_steps
        wait_steps = (own_start - step) % self.frame_steps
        return wait_steps * self.config.dt, (wait_steps == 0).astype(float)


class CsmaChannel(Channel):
    """``csma``: non-persistent CSMA (Kleinrock & Tobagi, 1975) on the one-step grid.

    A request while the channel is sensed busy (a transmission that started at an earlier step still occupies
    it) is *deferred*: the MAC draws a backoff uniform on 1…W steps (``W·dt`` = the config's ``backoff``,
    default τ) and senses again then, and again after a new backoff while it stays busy. A deferred request
    is *pending* until it starts; further requests of the same agent meanwhile are the same request. The packet
    carries the sender's state at the step it starts (like slotted ALOHA's deferred requests). Starts in the
    same step do not sense each other and are all lost (the vulnerable period is one step); nothing else is.

    ``can_start`` is 1 where a request made now starts now (channel idle, and the agent not waiting for a retry
    later); ``access_wait`` is the time until the agent's next start opportunity: its retry when pending, else
    the channel's remaining occupancy. One uniform per copy × agent is drawn every step for the backoffs.

    On a general graph sensing is local, so hidden terminals collide by pure ALOHA's interference rule.
    """

    name = "csma"
    Params = BackoffParams
    loss_model = "same_step"
    reception_loss = "interference"
    collides = True
    needs_uniforms = True
    grid_timing = True
    static_access = False
    admits_immediately = False

    def __init__(self, config: ConsensusConfig, topology: Topology[Any] | None = None) -> None:
        super().__init__(config, topology)
        self.window_steps = config.backoff_steps

    def access_wait_bound(self) -> float:
        """The longer of the backoff window and τ."""
        return max(self.window_steps, self.tau_steps) * self.config.dt

    @classmethod
    def et_prediction(cls, design: EtDesign) -> Prediction:
        """No theorem prices the trigger on CSMA: the empty prediction."""
        from cnet_env.theory import pricing

        return pricing.NO_PREDICTION

    def reset(self, n_copies: int) -> None:
        """Forget the medium's state, the pending requests and their retry steps."""
        super().reset(n_copies)
        self._pending = np.zeros((n_copies, self.n_agents), dtype=bool)
        self._retry_step = np.zeros((n_copies, self.n_agents), dtype=np.int64)

    def admit(self, want, step, uniforms):
        """Start the sensing requests where the medium is idle; defer the others by a random backoff."""
        pending = self._pending
        retry_now = pending & (self._retry_step == step)
        sensing = (want & ~pending) | retry_now
        if not sensing.any():
            return Admission(np.zeros_like(want))
        busy = self.medium.busy()  # a transmission started at an earlier step audible at the agent
        started = sensing & ~busy
        deferred = sensing & busy
        if deferred.any():
            backoff = 1 + np.floor(uniforms[deferred] * self.window_steps).astype(np.int64)
            self._retry_step[deferred] = step + backoff
        pending &= ~started
        pending |= deferred
        return Admission(started, deferred=deferred if deferred.any() else None)

    def access(self, step):
        """The time until each agent's next start opportunity and whether a request made now starts now."""
        pending = self._pending
        retry_now = self._retry_step == step
        can_start = ~self.medium.busy() & (~pending | retry_now)
        wait_steps = np.where(pending, self._retry_step - step, self.medium.free_wait(step))
        return wait_steps * self.config.dt, can_start.astype(float)

    def pending(self):
        """The deferred requests waiting for their retry."""
        return self._pending


#: The channel registry: every channel class by its name. The package's own come first, in the order of
#: :data:`cnet_env.sim.config.MAC_NAMES`; :func:`register_channel` adds others.
CHANNELS: dict[str, type[Channel]] = registry.CHANNELS  # the same dict: the configuration reads it there
CHANNELS.update((cls.name, cls) for cls in (TdmaChannel, AlohaChannel, SlottedAlohaChannel, BernoulliChannel,
                                             IdealChannel, CsmaChannel))

#: The names of the package's own channels (never replaced nor removed by :func:`register_channel`).
BUILTIN_CHANNELS: tuple[str, ...] = tuple(CHANNELS)
#: The package's own channel classes: the core trusts their admissions; every other class's are checked at every
#: step (:func:`check_admission`)
BUILTIN_CHANNEL_CLASSES: frozenset[type[Channel]] = frozenset(CHANNELS.values())


def trusted(channel: Channel) -> bool:
    """Whether ``channel`` is an instance of one of the package's own classes (:data:`BUILTIN_CHANNEL_CLASSES`,
    not a subclass of one): the core checks the admissions of every other channel at every step."""
    return type(channel) in BUILTIN_CHANNEL_CLASSES


def register_channel(cls: type[Channel], *, replace: bool = False) -> type[Channel]:
    """Add a channel class to the registry under its :attr:`~Channel.name`, from anywhere (a file of one's own).

    ``ConsensusConfig(mac=cls.name)``, the environments and :func:`cnet_env.evaluation.evaluate` then use it like
    the package's own channels; what it declares (its class attributes and class methods, see :class:`Channel`)
    is all the rest of the package asks of it. Registering the same class again changes nothing, so the call may
    sit at the top level of a module imported more than once. Usable as a class decorator. The registry is per
    process: with a process backend (``backend="process"``, Ray) the module that registers must be imported by
    the workers as well.

    What it declares is checked here (:func:`check_declarations`), what its :meth:`~Channel.admit` returns by the
    core at every step (:func:`check_admission`).

    :param cls: a subclass of :class:`Channel` whose own class body sets ``name``
    :param replace: allow replacing another class registered earlier under the same name by this function (the
        package's own channels, :data:`BUILTIN_CHANNELS`, are never replaced)
    :return: ``cls``
    :raises TypeError: ``cls`` is not a subclass of :class:`Channel`, or a declaration has the wrong type
    :raises ValueError: its name is not a non-empty string of its own, or already taken, or a declaration is
        not one of its allowed values (the message lists them)
    """
    if not (isinstance(cls, type) and issubclass(cls, Channel)):
        raise TypeError(f"cls must be a subclass of cnet_env.sim.channels.Channel, got {cls!r}")
    name = vars(cls).get("name")
    if not isinstance(name, str) or not name or name != name.strip():
        inherited = "" if name is not None else f" (it inherits name={cls.name!r}: set name in its class body)"
        raise ValueError(f"cls.name must be a non-empty string without surrounding blanks, of {cls.__name__}'s "
                         f"own, got {name!r}{inherited}")
    known = CHANNELS.get(name)
    if known is cls:
        return cls
    if known is not None and (name in BUILTIN_CHANNELS or not replace):
        why = "the package's own channel" if name in BUILTIN_CHANNELS else "pass replace=True to replace it"
        raise ValueError(f"cls.name={name!r} is already registered to {known.__module__}.{known.__qualname__} "
                         f"({why}); give {cls.__name__} a name of its own")
    check_declarations(cls)
    CHANNELS[name] = cls
    return cls


def unregister_channel(name: str) -> type[Channel]:
    """Remove a channel added by :func:`register_channel` (the package's own stay).

    :param name: its name
    :return: the class removed
    :raises ValueError: for one of :data:`BUILTIN_CHANNELS`, or a name not registered
    """
    if name in BUILTIN_CHANNELS:
        raise ValueError(f"name={name!r} is one of the package's own channels {BUILTIN_CHANNELS}: they stay")
    if not isinstance(name, str) or name not in CHANNELS:
        raise ValueError(f"name must be a registered channel, one of {tuple(CHANNELS)}, got {name!r}")
    return CHANNELS.pop(name)


def channel_class(mac: str | type[Channel]) -> type[Channel]:
    """The channel class registered under ``mac`` (a registered class is returned as it is).

    :raises ValueError: for a name not in :data:`CHANNELS`
    """
    if isinstance(mac, type) and issubclass(mac, Channel) and CHANNELS.get(mac.name) is mac:
        return mac
    try:
        return CHANNELS[mac]  # type: ignore[index]
    except (KeyError, TypeError):
        raise ValueError(f"mac must be one of {tuple(CHANNELS)}, got {mac!r}") from None
