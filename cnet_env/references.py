"""Old path of :mod:`cnet_env.experiments.references`, kept because the README and ``docs/learned-triggers.md`` name it.

``import cnet_env.references`` gives the module :mod:`cnet_env.experiments.references` itself (the same object, so every
name, and a patch of one, is shared); new code imports ``cnet_env.experiments.references``.
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from cnet_env.experiments import references

if TYPE_CHECKING:
    from cnet_env.experiments.references import *  # noqa: F403 (what a type checker sees at the old path)

sys.modules[__name__] = references
