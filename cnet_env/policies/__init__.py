"""The triggering policies: the baselines and the shaped, searchable trigger.

This package is the public entry point of the policies: ``cnet_env.policies.X`` works for every name of the
``__all__`` of :mod:`cnet_env.policies.rules` (the baselines, and the helpers that turn a network load into their
parameters).

* :mod:`cnet_env.policies.rules`: time-triggered, event-triggered (with and without carrier sense), random, the
  centralised scheduler, and the load-to-parameter helpers;
* :mod:`cnet_env.policies.shaped`: :class:`~cnet_env.policies.shaped.ShapedThreshold`, ET with carrier sense whose
  threshold is a function of what the agent knows (the search's rule);
* :mod:`cnet_env.policies.generalist`: :class:`~cnet_env.policies.generalist.ConditionedThreshold`, a family of
  those rules whose shape is a function of the team size and the load budget (one trigger for any N and L).

Layer 4 of :mod:`cnet_env` (a policy declares what the evaluation reads,
:class:`cnet_env.evaluation.protocol.BatchedPolicy`, and gives its continuous-time gap law).
"""

from __future__ import annotations

from cnet_env.policies import rules
from cnet_env.policies.rules import *  # noqa: F403

__all__ = rules.__all__
