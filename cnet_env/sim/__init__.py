"""The simulator: the configuration, the topology, the channels, the batched core.

* :mod:`cnet_env.sim.config`: :class:`~cnet_env.sim.config.ConsensusConfig`, the validated system;
* :mod:`cnet_env.sim.core`: :class:`~cnet_env.sim.core.ConsensusCore`, R copies × N agents stepped in numpy;
* :mod:`cnet_env.sim.channels`: the channel models (medium access control) and
  :func:`~cnet_env.sim.channels.register_channel`; :mod:`cnet_env.sim.channel_interface`: their base class;
* :mod:`cnet_env.sim.registry`: the channel registry as plain data (names → classes), which the channels fill and
  the configuration reads;
* :mod:`cnet_env.sim.topology`, :mod:`cnet_env.sim.graphs`: who hears whom and the channel's medium, the graphs;
* :mod:`cnet_env.sim.streams`: the per-copy random streams (the range checks are :mod:`cnet_env.theory.checks`).

Layer 2 of :mod:`cnet_env`. Importing any module of it first imports :mod:`cnet_env.sim.channels` (below), so the
registry holds the package's own channels before a configuration is validated.
"""

from __future__ import annotations

from cnet_env.sim import channels as channels  # fills the channel registry (cnet_env.sim.registry)
