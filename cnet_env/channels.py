"""Channel models (medium access control) behind one interface.

A channel decides, at each decision step, which of the agents that ask to transmit actually start
(:meth:`Channel.admit`), and which of the started packets will be lost (:meth:`Channel.lose`). Everything
else (the ring of packets in flight, their arrival τ later, the one-bit side channel of the paper's
Assumption 4 that tells every agent that a transmission started) lives in the simulator core and is the same
for every channel, so a policy runs unchanged on any of them.

All arrays are batched: ``(n_copies, n_agents)`` boolean masks, ``(n_copies,)`` counts. Time is the integer
step ``k`` shared by all copies; a transmission decided at step ``k`` occupies the channel on
``[k·dt, k·dt + τ)``.
"""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from cnet_env.config import ConsensusConfig


class Channel:
    """Base channel: everyone may start at any step, nothing is ever lost (the ``ideal`` channel)."""

    name: ClassVar[str] = "ideal"
    #: whether losses are caused by overlapping packets (counted as collisions) rather than drawn at random
    collides: ClassVar[bool] = False
    #: whether the channel needs one uniform variate per copy × agent per step
    needs_uniforms: ClassVar[bool] = False
    #: whether :meth:`access` is the same at every step (lets the core skip rewriting it)
    static_access: ClassVar[bool] = True
    #: whether every request starts at the step it is made (no refusal, no deferral)
    admits_immediately: ClassVar[bool] = True

    @property
    def independent_loss_prob(self) -> float | None:
        """Probability with which each packet is lost at its start independently of everything else, where the
        channel's losses are such coin flips (``bernoulli``); ``None`` elsewhere."""
        return None

    def __init__(self, config: ConsensusConfig) -> None:
        self.config = config
        self.n_agents = config.n_agents
        self.tau_steps = config.tau_steps
        self._always = (np.zeros(self.n_agents), np.ones(self.n_agents))

    def reset(self, n_copies: int) -> None:
        """Forget all channel-internal state (queues) for a new episode of ``n_copies`` copies."""

    def admit(self, want: np.ndarray, step: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Decide which requests start a transmission now.

        :param want: ``(R, N)`` bool, the agents asking to transmit at this step
        :param step: the current step k
        :return: ``(started, refused)``: ``(R, N)`` bool masks; ``refused`` is ``None`` where the channel
            never refuses
        """
        return want, None

    def lose(
        self, started: np.ndarray, n_started: np.ndarray, in_flight: np.ndarray, uniforms: np.ndarray | None
    ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """Decide the fate of the packets that started now.

        :param started: ``(R, N)`` bool, transmissions starting at this step
        :param n_started: ``(R,)`` int, ``started.sum(1)``
        :param in_flight: ``(R,)`` int, packets (lost or not) still occupying the channel from earlier steps
        :param uniforms: ``(R, N)`` uniforms on [0, 1) if :attr:`needs_uniforms`, else ``None``
        :return: ``(lost_new, spoil_in_flight)``: which new packets are lost (``None``: none) and in which
            copies every packet still in flight is lost too (``None``: none)
        """
        return None, None

    def access(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """What each agent knows about its access right now (the same in every copy).

        :param step: the current step k
        :return: ``(wait, can_start)``, each ``(N,)``: time until the agent's next start opportunity and
            1.0 where it may start at this step
        """
        return self._always

    def pending(self) -> np.ndarray | None:
        """``(R, N)`` bool of requests waiting for a later start (slotted ALOHA), or ``None``."""
        return None


class IdealChannel(Channel):
    """``ideal``: no loss and no collision; packets still take τ to arrive."""


class BernoulliChannel(Channel):
    """``bernoulli``: every packet is lost independently with probability ``loss_prob``, whatever the timing.

    This is how the paper's Lemma 2 treats loss. One uniform per copy × agent is drawn every step, used or not,
    so a copy's loss draws do not depend on what the other copies do.
    """

    name = "bernoulli"
    needs_uniforms = True

    @property
    def independent_loss_prob(self) -> float | None:  # noqa: D102 (documented in the base class)
        return self.config.loss_prob

    def lose(self, started, n_started, in_flight, uniforms):  # noqa: D102 (documented in the base class)
        return started & (uniforms < self.config.loss_prob), None


class AlohaChannel(Channel):
    """``aloha`` (pure ALOHA): start at any step; any overlap of occupancy intervals loses every packet involved.

    Two starts at the same step overlap; a start while any packet (even an already collided one) still occupies
    the channel loses the new packet and every packet in flight. The sender is not told.
    """

    name = "aloha"
    collides = True

    def lose(self, started, n_started, in_flight, uniforms):  # noqa: D102
        busy = in_flight > 0
        collision = (n_started >= 2) | ((n_started >= 1) & busy)
        spoil = (n_started >= 1) & busy
        return started & collision[:, None], spoil


class SlottedAlohaChannel(Channel):
    """``slotted_aloha``: starts only at multiples of τ; two or more starts in one slot are all lost.

    A request between slot starts waits (is queued) and starts at the next slot start; repeated requests while
    waiting are one request.
    """

    name = "slotted_aloha"
    collides = True
    static_access = False
    admits_immediately = False

    def reset(self, n_copies: int) -> None:  # noqa: D102
        self._queued = np.zeros((n_copies, self.n_agents), dtype=bool)

    def admit(self, want, step):  # noqa: D102
        if step % self.tau_steps == 0:
            started = want | self._queued
            self._queued[:] = False
            return started, None
        self._queued |= want
        return np.zeros_like(want), None

    def lose(self, started, n_started, in_flight, uniforms):  # noqa: D102
        return started & (n_started >= 2)[:, None], None

    def access(self, step):  # noqa: D102
        phase = step % self.tau_steps
        wait = 0.0 if phase == 0 else (self.tau_steps - phase) * self.config.dt
        return np.full(self.n_agents, wait), np.full(self.n_agents, float(phase == 0))

    def pending(self):  # noqa: D102
        return self._queued


class TdmaChannel(Channel):
    """``tdma``: round-robin slots of ``slot`` >= τ; slot ``q`` belongs to agent ``q mod N``.

    Only the owner may start, and only at the slot's first step; every other request is refused (nothing is
    sent) and reported. No packet is ever lost.
    """

    name = "tdma"
    static_access = False
    admits_immediately = False

    def __init__(self, config: ConsensusConfig) -> None:
        super().__init__(config)
        self.slot_steps = config.slot_steps
        self.frame_steps = self.slot_steps * self.n_agents

    def owner_mask(self, step: int) -> np.ndarray:
        """``(N,)`` bool: the agent allowed to start at ``step`` (all False between slot starts)."""
        mask = np.zeros(self.n_agents, dtype=bool)
        if step % self.slot_steps == 0:
            mask[(step // self.slot_steps) % self.n_agents] = True
        return mask

    def admit(self, want, step):  # noqa: D102
        started = want & self.owner_mask(step)
        return started, want & ~started

    def access(self, step):  # noqa: D102
        own_start = np.arange(self.n_agents) * self.slot_steps
        wait_steps = (own_start - step) % self.frame_steps
        return wait_steps * self.config.dt, (wait_steps == 0).astype(float)


CHANNELS: dict[str, type[Channel]] = {
    "tdma": TdmaChannel,
    "aloha": AlohaChannel,
    "slotted_aloha": SlottedAlohaChannel,
    "bernoulli": BernoulliChannel,
    "ideal": IdealChannel,
}


def make_channel(config: ConsensusConfig) -> Channel:
    """Build the channel named by ``config.mac``."""
    return CHANNELS[config.mac](config)
