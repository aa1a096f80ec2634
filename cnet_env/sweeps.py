"""Old path of :mod:`cnet_env.experiments.sweeps`, kept because the README and ``docs/learned-triggers.md`` name it.

``import cnet_env.sweeps`` gives the module :mod:`cnet_env.experiments.sweeps` itself (the same object, so every name,
and a patch of one, is shared); new code imports ``cnet_env.experiments.sweeps``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.experiments import sweeps

if TYPE_CHECKING:
    from cnet_env.experiments.sweeps import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = sweeps
