"""Old path of :mod:`cnet_env.sim.config`, kept because docs and user code import ``ConsensusConfig`` from here.

``import cnet_env.config`` gives the module :mod:`cnet_env.sim.config` itself (the same object, so every name, and
a patch of one, is shared); new code imports ``cnet_env.sim.config``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.sim import config

if TYPE_CHECKING:
    from cnet_env.sim.config import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = config
