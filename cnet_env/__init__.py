"""cnet_env: when should agents talk over a shared network?

A PettingZoo/Gymnasium environment of N single-integrator agents reaching consensus over a shared channel
(TDMA, pure and slotted ALOHA, Bernoulli loss, ideal), after Meister, Dürr and Allgöwer, "Shared Network
Effects in Time- versus Event-Triggered Consensus of a Single-Integrator Multi-Agent System".

* :func:`parallel_env` / :func:`env` / :func:`raw_env`: the PettingZoo parallel environment, its AEC form
  (order-enforcing, as PettingZoo's own ``env()``) and the unwrapped AEC form (module
  :mod:`cnet_env.envs.pettingzoo_env`);
* ``gymnasium.make("cnet_env:cnet_env/Consensus-v0")``: the centralised Gymnasium view. The ``cnet_env:``
  prefix makes Gymnasium import this package first, so the id works in a fresh process (a ``SubprocVecEnv``
  worker, a script that never imported ``cnet_env``): Gymnasium 1.x loads no plugin entry points. After
  ``import cnet_env`` the bare id ``"cnet_env/Consensus-v0"`` works too;
* ``pettingzoo.make("parallel" | "aec", "cnet_env/Consensus-v0")`` where PettingZoo has a registry (>= 1.27;
  PettingZoo 1.26 has none, and the factories above work with either);
* :class:`ConsensusCore`: the batched simulator under all of them;
* :mod:`cnet_env.theory`: the paper's formulas, computed exactly.

The package is in layers, each a sub-package that imports only the layers below it
(``tests/package/test_architecture.py`` checks this, that the imports between modules form no cycle, and that no
module exceeds 800 lines):

1. :mod:`cnet_env.theory`: the paper's formulas and their step-grid pricing (imports nothing else of the package);
2. :mod:`cnet_env.sim`: configuration, topology, channels, the batched core;
3. :mod:`cnet_env.envs` (PettingZoo, Gymnasium, SB3 faces, rendering) and, beside it, :mod:`cnet_env.evaluation`
   (the policy protocol, the estimators, the grid, event-by-event and extrapolated evaluations);
4. :mod:`cnet_env.policies`: the baselines and the shaped trigger;
5. :mod:`cnet_env.experiments`: command-line options, load sweeps, references at a load, process/Ray backends.

Public entry points: this module, :mod:`cnet_env.theory`, :mod:`cnet_env.evaluation` and :mod:`cnet_env.policies`
(packages whose ``__init__`` re-exports their names); every other module is imported by its path in its layer
(``cnet_env.sim.config``, ``cnet_env.envs.vec_env``, ``cnet_env.experiments.sweeps``, ...).
"""

from __future__ import annotations

import gymnasium
import pettingzoo

from cnet_env.envs.pettingzoo_env import ConsensusParallelEnv, env, parallel_env, raw_env
from cnet_env.sim.config import MAC_NAMES, ConsensusConfig
from cnet_env.sim.core import OBS_DIM, OBS_DOC, OBS_NAMES, ConsensusCore, StepResult

__version__ = "0.2.0"

#: Id of the environment in Gymnasium's registry (and PettingZoo's, where it has one).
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
    """Register :data:`ENV_ID` with Gymnasium, and with PettingZoo where it has a registry (>= 1.27)."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="cnet_env.envs.gym_env:ConsensusGymEnv")
    register = getattr(pettingzoo, "register", None)
    for kind, entry_point in (("parallel", "parallel_env"), ("aec", "env")):
        registry = getattr(pettingzoo, f"{kind}_registry", None)
        if register is not None and registry is not None and ENV_ID not in registry:
            register(kind, ENV_ID, entry_point=f"cnet_env.envs.pettingzoo_env:{entry_point}")


_register()
