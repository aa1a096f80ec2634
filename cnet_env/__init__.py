"""cnet_env: when should agents talk over a shared network?

A PettingZoo/Gymnasium environment of N single-integrator agents reaching consensus over a shared channel
(TDMA, pure and slotted ALOHA, Bernoulli loss, ideal), after Meister, Dürr and Allgöwer, "Shared Network
Effects in Time- versus Event-Triggered Consensus of a Single-Integrator Multi-Agent System".

* :func:`parallel_env` / :func:`env`: the PettingZoo parallel and AEC environments;
* ``gymnasium.make("cnet_env/Consensus-v0")``: the centralised Gymnasium view;
* :class:`ConsensusCore`: the batched simulator under all of them;
* :mod:`cnet_env.theory`: the paper's formulas, computed exactly.
"""

from __future__ import annotations

import gymnasium
import pettingzoo

from cnet_env.config import MAC_NAMES, ConsensusConfig
from cnet_env.core import OBS_DIM, OBS_DOC, OBS_NAMES, ConsensusCore, StepResult
from cnet_env.env import ConsensusParallelEnv, env, parallel_env, raw_env

__version__ = "0.1.0"

ENV_ID = "cnet_env/Consensus-v0"

__all__ = [
    "ENV_ID",
    "MAC_NAMES",
    "OBS_DIM",
    "OBS_DOC",
    "OBS_NAMES",
    "ConsensusConfig",
    "ConsensusCore",
    "ConsensusParallelEnv",
    "StepResult",
    "env",
    "parallel_env",
    "raw_env",
]


def _register() -> None:
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="cnet_env.gym_env:ConsensusGymEnv")
    if ENV_ID not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", ENV_ID, entry_point="cnet_env.env:parallel_env")
    if ENV_ID not in pettingzoo.aec_registry:
        pettingzoo.register("aec", ENV_ID, entry_point="cnet_env.env:env")


_register()
