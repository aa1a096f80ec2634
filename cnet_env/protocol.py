"""Old path of :mod:`cnet_env.evaluation.protocol`, kept because ``docs/learned-triggers.md`` names
``cnet_env.protocol.BatchedPolicy``.

``import cnet_env.protocol`` gives the module :mod:`cnet_env.evaluation.protocol` itself (the same object, so every
name, and a patch of one, is shared); new code imports ``cnet_env.evaluation.protocol``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.evaluation import protocol

if TYPE_CHECKING:
    from cnet_env.evaluation.protocol import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = protocol
