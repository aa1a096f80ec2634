"""What the core's check of a plug-in channel's admission costs
(:func:`cnet_env.sim.channel_interface.check_admission`).

Not part of ``python -m benchmarks``: a share, not a speed. Usage::

    python -m benchmarks.admission_check

For pure ALOHA and CSMA (whose ``pending()`` the check copies first) at four shapes (copies × agents), the time of
one check, the ``pending()`` copy included, against one ``step`` + ``observe`` of the core without it (1 %
transmit probability per agent and step); each the minimum over 15 repetitions, which a busy machine inflates
least. The package's own channels are trusted, so for them the check costs one attribute test per step.
"""

from __future__ import annotations

import timeit

import numpy as np

from cnet_env.sim.channel_interface import check_admission
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore

SHAPES: tuple[tuple[int, int], ...] = ((4096, 12), (256, 72), (16, 12), (1, 3))
MACS: tuple[str, ...] = ("aloha", "csma")


def measure(mac: str, n_copies: int, n_agents: int, repeats: int = 15) -> tuple[float, float]:
    """Seconds of one ``step`` + ``observe`` and of one check (with the ``pending()`` copy), minimum of repeats.

    :param mac: the channel
    :param n_copies: R
    :param n_agents: N
    :param repeats: repetitions of each timing
    :return: ``(step, check)``
    """
    core = ConsensusCore(ConsensusConfig(n_agents=n_agents, mac=mac), n_copies)
    core.reset(seed=0)
    actions = np.random.default_rng(1).random((16, n_copies, n_agents)) < 0.01
    count = [0]

    def step() -> None:
        core.step(actions[count[0] % 16])
        core.observe()
        count[0] += 1

    for _ in range(200):  # past the start-up: packets in flight, requests waiting
        step()
    want = actions[0].copy()
    pending = core.channel.pending()
    waiting_before = None if pending is None else np.array(pending)
    uniforms = np.random.default_rng(2).random((n_copies, core.channel.uniform_width))
    admission = core.channel.admit(want, core.step_count, uniforms if core.channel.needs_uniforms else None)

    def check() -> None:
        waiting = None if waiting_before is None else np.array(waiting_before)  # the core's copy
        check_admission(core.channel, admission, want, waiting, 0)

    step_s = min(timeit.repeat(step, number=50, repeat=repeats)) / 50
    check_s = min(timeit.repeat(check, number=200, repeat=repeats)) / 200
    return step_s, check_s


def main() -> int:
    """Print the check's time against a step's, per channel and shape."""
    for mac in MACS:
        for n_copies, n_agents in SHAPES:
            step_s, check_s = measure(mac, n_copies, n_agents)
            print(f"{mac:>5} {n_copies:>4} x {n_agents:<3}: step + observe {step_s * 1e6:8.0f} us, check "
                  f"{check_s * 1e6:6.1f} us = {100 * check_s / step_s:5.2f} %", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
