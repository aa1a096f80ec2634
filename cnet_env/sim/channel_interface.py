"""The channel interface: :class:`Channel`, the base class every channel model subclasses, its parameter block
:class:`ChannelParams`, and :class:`Admission`.

:class:`Channel` is also the ``ideal`` channel's behaviour (everyone may start at any step, nothing is lost), and
documents every hook and declaration a channel may override; the package's channels, their registry and
:func:`~cnet_env.sim.channels.register_channel` are in :mod:`cnet_env.sim.channels` (which imports these names,
the module the rest of the package and ``docs/extending.md`` take them from).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from cnet_env.sim.topology import Medium, Topology

if TYPE_CHECKING:  # the channels price themselves with cnet_env.theory.pricing, imported (scipy) on first use
    from cnet_env.sim.config import ConsensusConfig
    from cnet_env.theory.pricing import EtDesign, Prediction

#: The values a channel may declare for each of its attributes with a closed set of values (the strings; the
#: flags are :data:`FLAG_DECLARATIONS`): :func:`check_declarations` refuses any other.
CLOSED_DECLARATIONS: dict[str, tuple[str, ...]] = {
    "loss_model": ("none", "independent", "overlap", "same_slot", "same_step"),
    "reception_loss": ("none", "independent", "interference"),
}
#: The channel's declarations that are flags (each must be a bool).
FLAG_DECLARATIONS: tuple[str, ...] = ("collides", "needs_uniforms", "static_access", "admits_immediately",
                                      "scheduled", "refuses", "grid_timing", "uses_loss_prob", "event_form",
                                      "slot_event_form")


@dataclass(frozen=True)
class ChannelParams:
    """A channel's own parameters: one frozen block per channel class (:attr:`Channel.Params`), which checks its
    values in ``__post_init__`` (a ``ValueError`` naming the parameter and its range).

    The configuration builds it (``config.params``): the fields named in
    :data:`~cnet_env.sim.config.SHARED_PARAMS` from its own keywords (each checked by the block that declares it,
    on every channel), the others from ``mac_params`` (``docs/extending.md``). This base block, ``ideal``'s, has none.
    """


@dataclass
class Admission:
    """What the MAC did with one step's requests (``(R, N)`` bool masks; ``None``: nobody)."""

    started: np.ndarray
    """Transmissions that start now."""
    refused: np.ndarray | None = None
    """Requests dropped without sending (TDMA outside the own slot start)."""
    deferred: np.ndarray | None = None
    """Requests put off to a later step with a backoff drawn now (CSMA sensing the channel busy)."""


class Channel:
    """Base channel: everyone may start at any step, nothing is ever lost (the ``ideal`` channel).

    A channel states its admission (:meth:`admit`, :meth:`access`, :meth:`pending`) and its loss rule
    (:attr:`loss_model`, :attr:`reception_loss`), which the :attr:`medium` applies. Subclasses override what
    differs; the class attributes describe the channel to the rest of the package (``docs/extending.md``).
    """

    name: ClassVar[str] = "ideal"
    #: the block of the channel's own parameters (:class:`ChannelParams`); an instance is ``config.params``
    Params: ClassVar[type[ChannelParams]] = ChannelParams
    #: how packets are lost where a packet has one fate: a rule of :class:`~cnet_env.sim.topology.SharedMedium`
    loss_model: ClassVar[str] = "none"
    #: whether the losses are caused by overlapping packets (counted as collisions) rather than drawn at random
    collides: ClassVar[bool] = False
    #: whether the channel needs one uniform variate per copy × agent per step (drawn every step, used or not,
    #: so that a copy's draws never depend on the other copies)
    needs_uniforms: ClassVar[bool] = False
    #: whether :meth:`access` is the same at every step (lets the core skip rewriting it)
    static_access: ClassVar[bool] = True
    #: whether every request starts at the step it is made (no refusal, no deferral): what the renewal
    #: control variates of :mod:`cnet_env.evaluation.estimators` need
    admits_immediately: ClassVar[bool] = True
    #: whether the MAC owns a round-robin schedule that gives each agent its turn (TDMA): a time-triggered
    #: rule then follows the schedule (``can_start``) instead of a period of its own
    scheduled: ClassVar[bool] = False
    #: whether a request that cannot start now (``can_start`` 0) is refused, dropped with nothing sent (TDMA
    #: outside the owner's slot start), rather than kept for later: the policies' tie-break then skips it
    refuses: ClassVar[bool] = False
    #: whether the MAC draws delays of its own in whole steps (CSMA's backoff): then even a rule whose events
    #: fall on the grid has a grid-dependent answer, and the continuous-time answer is extrapolated
    grid_timing: ClassVar[bool] = False
    #: how a reception (packet, receiver) is lost where each has its own fate: a rule of
    #: :class:`~cnet_env.sim.topology.ReceiverMedium`
    reception_loss: ClassVar[str] = "none"
    #: whether the system's ``loss_prob`` is this channel's parameter (its packets are lost by independent coins
    #: of that probability: ``bernoulli``); the command lines accept ``--loss-prob`` only there
    uses_loss_prob: ClassVar[bool] = False
    #: whether :mod:`cnet_env.evaluation.continuous` may ask this class for its verdict on continuous start times
    #: (:meth:`event_delivered`); read from the class's own body only (:meth:`has_event_form`)
    event_form: ClassVar[bool] = True
    #: the same for the slot-by-slot simulator :mod:`cnet_env.evaluation.continuous_slotted`
    #: (:meth:`event_slot_delivered`, :meth:`has_slot_event_form`)
    slot_event_form: ClassVar[bool] = False

    def __init__(self, config: ConsensusConfig, topology: Topology[Any] | None = None) -> None:
        self.config = config
        #: this channel's parameters (:attr:`Params`), as the configuration built and checked them
        self.params = config.params
        self.n_agents = config.n_agents
        self.tau_steps = config.tau_steps
        self._always = (np.zeros(self.n_agents), np.ones(self.n_agents))
        self.topology: Topology[Any] = config.topology if topology is None else topology
        #: the medium the topology built for this channel's loss rule: occupancy, busy sensing, the fates
        self.medium: Medium[Any] = self.topology.medium(self.loss_model, self.reception_loss,
                                                        self.independent_loss_prob, self.tau_steps)

    # ---------------------------------------------------------------- description
    @property
    def independent_loss_prob(self) -> float | None:
        """Probability with which each packet is lost at its start independently of everything else, where the
        channel's losses are such coin flips (:attr:`uses_loss_prob`: ``bernoulli``); ``None`` elsewhere."""
        return None

    @property
    def schedule_period(self) -> int | None:
        """Steps after which a :attr:`scheduled` channel's access pattern repeats (the TDMA frame); ``None``."""
        return None

    def access_wait_bound(self) -> float:
        """Upper bound of the observation ``access_wait`` (time until the agent's next start opportunity)."""
        return self.config.tau

    @property
    def uniform_width(self) -> int:
        """Uniform variates per copy per step when :attr:`needs_uniforms` (one per agent)."""
        return self.n_agents

    # ---------------------------------------------------------------- the continuous-time (event) form
    @classmethod
    def has_event_form(cls) -> bool:
        """Whether :mod:`cnet_env.evaluation.continuous` may simulate this channel event by event: its own class body
        declares :attr:`event_form`, and it starts every request at once (:attr:`admits_immediately`)."""
        return bool(vars(cls).get("event_form", False)) and cls.admits_immediately

    @classmethod
    def event_coins(cls, rng: np.random.Generator, shape: tuple[int, ...], loss_prob: float) -> np.ndarray | None:
        """Draw the independent coins of the event form, one per packet (``None``: the channel has none).

        :param rng: the simulation's generator (drawn from only where the channel has coins)
        :param shape: ``(R, M)``, copies × packets
        :param loss_prob: the system's ``loss_prob``
        :return: ``(R, M)`` bool, True where the coin delivers the packet, or ``None``
        """
        return None

    @classmethod
    def event_delivered(cls, gap_before: np.ndarray, gap_after: np.ndarray, tau: float,
                        coins: np.ndarray | None) -> np.ndarray:
        """The verdict on packets started at continuous times: which are delivered (the others are lost).

        Every packet occupies the medium for τ from its start; packet ``j`` starts between the gaps
        ``gap_before[j]`` (since the previous start; ``inf`` for the first start of a run) and ``gap_after[j]``
        (until the next start). Only for a class with :meth:`has_event_form`.

        :param gap_before: ``(R, M)`` the gap before each start
        :param gap_after: ``(R, M)`` the gap after it
        :param tau: the transmission time τ
        :param coins: the packets' coins of :meth:`event_coins` (``None`` where it draws none)
        :return: ``(R, M)`` bool, the packets delivered; on this channel every one
        """
        return np.ones(np.shape(gap_after), dtype=bool)

    @classmethod
    def has_slot_event_form(cls) -> bool:
        """Whether :mod:`cnet_env.evaluation.continuous_slotted` may simulate this channel slot by slot (starts only at
        multiples of τ, a request waiting for the next, a slot's fate set by how many start in it): its own class
        body declares :attr:`slot_event_form`, never inherited."""
        return bool(vars(cls).get("slot_event_form", False))

    @classmethod
    def event_slot_delivered(cls, n_started: np.ndarray) -> np.ndarray:
        """The verdict on the packets that start together at one slot boundary, given how many start there (the
        same for each of them). Only for a class with :meth:`has_slot_event_form`.

        :param n_started: packets started at the boundary (integers >= 1, any shape)
        :return: bool of the shape of ``n_started``, True where they are delivered
        :raises NotImplementedError: on a channel without a slot event form
        """
        raise NotImplementedError(f"{cls.__name__} has no slot event form (slot_event_form)")

    # ---------------------------------------------------------------- how it loses packets, and the theory
    @classmethod
    def independent_loss(cls, loss_prob: float) -> float:
        """The probability with which every packet is lost by its own coin, whatever its timing, on a system whose
        ``loss_prob`` is ``loss_prob`` (0.0: no such loss; collisions are not counted here).

        :param loss_prob: the system's ``loss_prob``
        """
        return 0.0

    @classmethod
    def independent_sending_loss_prob(cls, attempt_prob: float, n_agents: int, tau_steps: int) -> float | None:
        """The loss probability of a packet when every agent starts independently with probability
        ``attempt_prob`` per step (random sending on the grid), where a formula gives it; ``None`` elsewhere.

        :param attempt_prob: a = rate·dt, each agent's start probability per step
        :param n_agents: N
        :param tau_steps: q = τ/dt
        """
        return None

    @classmethod
    def et_prediction(cls, design: EtDesign) -> Prediction:
        """What theory says the paper's event trigger costs on this channel
        (:class:`cnet_env.theory.pricing.Prediction`, empty where no theorem applies). Here: Theorem 4's structure with
        the independent loss of :meth:`independent_loss` (none on this channel),
        :func:`cnet_env.theory.pricing.et_with_independent_loss`.

        :param design: the trigger's design (Δ, dt, the loads)
        """
        from cnet_env.theory import pricing

        return pricing.et_with_independent_loss(design, cls.independent_loss(design.loss_prob), None)

    @classmethod
    def tt_prediction(cls, rho_design: float, period_steps: int, tau_steps: int, loss_prob: float) -> Prediction:
        """What theory says periodic sending (TT, a period of ``period_steps``) costs on this channel. Here:
        Theorem 2 where the channel starts every request at once and the sends cannot overlap (period >= τ)
        (:func:`cnet_env.theory.pricing.tt_periodic`), else nothing.

        :param rho_design: τ/period
        :param period_steps: the period in steps
        :param tau_steps: τ in steps
        :param loss_prob: the system's ``loss_prob``
        """
        from cnet_env.theory import pricing

        if cls.admits_immediately and period_steps >= tau_steps:
            return pricing.tt_periodic(rho_design, cls.independent_loss(loss_prob))
        return pricing.NO_PREDICTION

    # ---------------------------------------------------------------- episode
    def reset(self, n_copies: int) -> None:
        """Forget all channel state (the medium's occupancy, queues) for a new episode of ``n_copies`` copies."""
        self.medium.reset(n_copies)

    # ---------------------------------------------------------------- one step
    def admit(self, want: np.ndarray, step: int, uniforms: np.ndarray | None) -> Admission:
        """Decide which requests start a transmission now.

        :param want: ``(R, N)`` bool, the agents asking to transmit at this step
        :param step: the current step k
        :param uniforms: ``(R, N)`` uniforms on [0, 1) if :attr:`needs_uniforms`, else ``None``
        :return: the started, refused and deferred masks
        """
        return Admission(want)

    def access(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """What each agent knows about its access at step ``step``.

        :param step: the current step k
        :return: ``(wait, can_start)``, each broadcastable to ``(R, N)`` (``(N,)`` where every copy is the same):
            time until the agent's next start opportunity and 1.0 where a request made now starts now
        """
        return self._always

    def pending(self) -> np.ndarray | None:
        """``(R, N)`` bool of requests waiting inside the MAC for a later start, or ``None`` (never any)."""
        return None


# -------- what a channel declares and returns, checked (for channels from outside the package) ---------------------
def check_declarations(cls: type[Channel]) -> None:
    """Check a channel class's declarations: every attribute of :data:`CLOSED_DECLARATIONS` one of its values,
    every one of :data:`FLAG_DECLARATIONS` a bool (a misspelt ``reception_loss`` would otherwise silently mean
    no interference).

    :param cls: the channel class
    :raises TypeError: a declaration of the wrong type, naming the class, the attribute and what is allowed
    :raises ValueError: a string declaration outside its set, naming the class, the attribute and the allowed values
    """
    for attribute, allowed in CLOSED_DECLARATIONS.items():
        value = getattr(cls, attribute)
        if not isinstance(value, str):
            raise TypeError(f"{cls.__name__}.{attribute} must be a string, one of {allowed}, got "
                            f"{type(value).__name__} {value!r}")
        if value not in allowed:
            raise ValueError(f"{cls.__name__}.{attribute} must be one of {allowed}, got {value!r}")
    for attribute in FLAG_DECLARATIONS:
        value = getattr(cls, attribute)
        if not isinstance(value, (bool, np.bool_)):
            raise TypeError(f"{cls.__name__}.{attribute} must be a bool (True or False), got "
                            f"{type(value).__name__} {value!r}")


def check_admission(channel: Channel, admission: object, want: np.ndarray, waiting: np.ndarray | None,
                    step: int) -> None:
    """Check what a channel's :meth:`Channel.admit` returned against the requests it was given.

    A start, refusal or deferral must be of an agent that asked now (``want``) or whose earlier request waits in
    the MAC (``waiting``); the core runs this at every step of a channel from outside the package.

    :param channel: the channel that answered
    :param admission: what its :meth:`Channel.admit` returned
    :param want: ``(R, N)`` bool, the requests it was given
    :param waiting: the requests waiting inside the MAC before the call (a copy of :meth:`Channel.pending`), or
        ``None``
    :param step: the step k of the call
    :raises TypeError: not an :class:`Admission`, or a mask that is not a numpy bool array, naming the class
    :raises ValueError: a mask of the wrong shape, or one that starts, refuses or defers an agent that did not ask
        and has no request waiting, or an agent both started and refused or deferred, naming the class, the step,
        the copy and the agent
    """
    # the hot path: plain attribute tests and one subset test per mask; messages are built only on a failure
    if type(admission) is Admission:
        started, refused, deferred = admission.started, admission.refused, admission.deferred
        allowed = want if waiting is None else want | waiting
        if (_is_mask(started, want) and (waiting is None or _is_mask(waiting, want))
                and not (started > allowed).any()
                and (refused is None
                     or (_is_mask(refused, want) and not ((refused > allowed) | (refused & started)).any()))
                and (deferred is None or (_is_mask(deferred, want)
                                          and not ((deferred > allowed) | (deferred & started)).any()))):
            return
    _admission_error(channel, admission, want, waiting, step)


def _is_mask(mask: object, want: np.ndarray) -> bool:
    return type(mask) is np.ndarray and mask.dtype == np.bool_ and mask.shape == want.shape


def _admission_error(channel: Channel, admission: object, want: np.ndarray, waiting: np.ndarray | None,
                     step: int) -> None:
    """Raise the error :func:`check_admission` found, naming the channel's class."""
    name = type(channel).__name__
    where = f"{name}.admit (mac={channel.name!r})"
    if not isinstance(admission, Admission):
        raise TypeError(f"{where} must return a cnet_env.sim.channels.Admission, got {type(admission).__name__}")
    allowed = want
    if waiting is not None:
        if not _is_mask(waiting, want):
            raise TypeError(f"{name}.pending() (mac={channel.name!r}) must return None or a numpy bool array of "
                            f"shape {want.shape}, got {waiting.dtype}{waiting.shape}")
        allowed = want | waiting
    started = admission.started
    for field in ("started", "refused", "deferred"):
        mask = getattr(admission, field)
        if mask is None and field != "started":
            continue
        if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_:
            kind = f"{mask.dtype} array" if isinstance(mask, np.ndarray) else type(mask).__name__
            raise TypeError(f"{where}: Admission.{field} must be a numpy bool array of shape {want.shape}"
                            f"{'' if field == 'started' else ' or None'}, got {kind}")
        if mask.shape != want.shape:
            raise ValueError(f"{where}: Admission.{field} must have shape {want.shape} (copies, agents), got "
                             f"{mask.shape}")
        if (mask > allowed).any():  # True where the mask holds an agent that neither asked nor waits
            copy, agent = np.argwhere(mask > allowed)[0]
            raise ValueError(f"{where}: Admission.{field} holds agent {agent} of copy {copy} at step {step}, which "
                             "did not ask to transmit and has no request waiting (pending()): a channel may only "
                             "start, refuse or defer requests")
        if field != "started" and (mask & started).any():
            copy, agent = np.argwhere(mask & started)[0]
            raise ValueError(f"{where}: agent {agent} of copy {copy} at step {step} is both started and {field}")
    raise AssertionError("check_admission found a fault that _admission_error does not name")  # pragma: no cover
