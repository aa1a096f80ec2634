"""Old path of :mod:`cnet_env.evaluation.estimators`, kept because ``tests/test_golden.py``, pinned unchanged, imports
it.

``import cnet_env.estimators`` gives the module :mod:`cnet_env.evaluation.estimators` itself (the same object, so every
name, and a patch of one, is shared); new code imports ``cnet_env.evaluation.estimators``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.evaluation import estimators

if TYPE_CHECKING:
    from cnet_env.evaluation.estimators import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = estimators
