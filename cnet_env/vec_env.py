"""Old path of :mod:`cnet_env.envs.vec_env`, kept because the README names ``cnet_env.vec_env.ConsensusVecEnv``.

``import cnet_env.vec_env`` gives the module :mod:`cnet_env.envs.vec_env` itself (the same object, so every name, and
a patch of one, is shared); new code imports ``cnet_env.envs.vec_env``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.envs import vec_env

if TYPE_CHECKING:
    from cnet_env.envs.vec_env import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = vec_env
