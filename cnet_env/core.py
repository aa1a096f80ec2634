"""Old path of :mod:`cnet_env.sim.core`, kept because docs and user code import ``ConsensusCore`` from here.

``import cnet_env.core`` gives the module :mod:`cnet_env.sim.core` itself (the same object, so every name, and
a patch of one, is shared); new code imports ``cnet_env.sim.core``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.sim import core

if TYPE_CHECKING:
    from cnet_env.sim.core import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = core
