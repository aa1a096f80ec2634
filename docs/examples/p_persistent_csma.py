"""p-persistent CSMA for cnet_env, added from a file of one's own: one class and one ``register_channel`` call.

p-persistent CSMA (Kleinrock & Tobagi, 1975) on the one-step grid: a would-be sender senses the medium. While it
is busy (a transmission that started at an earlier step still occupies it) the request waits and senses again at
the next step: it *persists*, no random backoff. When the medium is idle the request starts with probability
``p`` (the persistence), else it is deferred by one step and senses again there. A request waiting inside the MAC
is *pending*; further requests of the same agent meanwhile are the same request, and the packet carries the
sender's state at the step it starts. Starts in the same step do not sense each other and are all lost, as on the
package's ``csma``, whose losses, counters and observations this class inherits.

So ``p = 1`` is 1-persistent CSMA, which is the package's ``csma`` with a backoff window of one step
(``backoff=dt``: a deferred request retries at the next step); with the same seed and the same requests the two
give the same run. ``p < 1`` spreads the requests that waited out a transmission over the following steps, so
fewer of them start together and collide.

Use::

    import runpy
    runpy.run_path("docs/examples/p_persistent_csma.py")   # or import it from your own package
    env = cnet_env.parallel_env(mac="p_csma", n_agents=4)   # p = 0.5
    env = cnet_env.parallel_env(mac="p_csma", mac_params={"p": 0.2}, n_agents=4)

Run it (``python docs/examples/p_persistent_csma.py``) to compare ``p = 1`` with ``p = 0.2`` on one request
stream.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

from cnet_env.sim.channels import Admission, ChannelParams, CsmaChannel, register_channel
from cnet_env.sim.config import ConsensusConfig


@dataclass(frozen=True)
class Persistence(ChannelParams):
    """p-persistent CSMA's parameter block: ``ConsensusConfig(mac="p_csma", mac_params={"p": 0.2})``."""

    p: float = 0.5
    """The probability with which a request that senses the medium idle starts (else it waits one step)."""

    def __post_init__(self) -> None:
        if isinstance(self.p, bool) or not isinstance(self.p, numbers.Real) or not 0.0 < float(self.p) <= 1.0:
            raise ValueError(f"p must be a persistence probability in (0, 1], got {self.p!r}")


class PPersistentCsmaChannel(CsmaChannel):
    """``p_csma``: p-persistent CSMA, its persistence ``p`` in its parameter block (:class:`Persistence`).

    ``can_start`` (inherited) is 1 where a request made now is sensed idle now; it then starts with probability p.
    The backoff window of the config is not used (a waiting request senses at every step).
    """

    name = "p_csma"
    Params = Persistence

    def admit(self, want: np.ndarray, step: int, uniforms: np.ndarray | None) -> Admission:
        """Every request waiting or new senses; an idle medium lets it start with probability p (the step's
        uniform below p), everything else waits for the next step."""
        assert uniforms is not None  # needs_uniforms, inherited from CsmaChannel
        pending = self._pending
        sensing = want | pending
        if not sensing.any():
            return Admission(np.zeros_like(want))
        started = sensing & ~self.medium.busy() & (uniforms < self.params.p)
        deferred = sensing & ~started
        self._retry_step[deferred] = step + 1  # what access() reports: the next sensing is one step away
        pending[...] = deferred
        return Admission(started, deferred=deferred if deferred.any() else None)


register_channel(PPersistentCsmaChannel)


def _demo() -> None:
    """The same request stream on 1-persistent and 0.2-persistent CSMA: starts, deferrals, collided fraction."""
    from cnet_env.sim.core import ConsensusCore

    for p in (1.0, 0.2):
        config = ConsensusConfig(n_agents=6, mac="p_csma", mac_params={"p": p}, tau=0.05, dt=0.01)
        core = ConsensusCore(config, n_copies=64)
        core.reset(seed=0)
        requests = np.random.default_rng(1)
        starts = deferrals = losses = 0
        for _ in range(2000):
            result = core.step(requests.random((64, 6)) < 0.05)
            starts += int(result.starts.sum())
            deferrals += int(result.deferrals.sum())
            losses += int(result.losses.sum())
        print(f"p = {p:g}: {starts} starts, {deferrals} deferrals, {losses / max(starts, 1):.3f} of the packets lost "
              "(collided)")


if __name__ == "__main__":
    _demo()
