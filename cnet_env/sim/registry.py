"""The channel registry as plain data: each channel's name → its class, in registration order.

:mod:`cnet_env.sim.channels` defines the channel classes and registers them here (the package's own when it is
imported, which :mod:`cnet_env.sim` does first; others through :func:`cnet_env.sim.channels.register_channel`);
:mod:`cnet_env.sim.config` reads it to resolve ``mac`` to its class once (``config.channel``). This
module imports nothing of the package, so the configuration need not import the channels (which need the
configuration's type): the two no longer import each other.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CHANNELS"]

#: The registered channel classes (subclasses of :class:`cnet_env.sim.channels.Channel`) by name: the
#: package's own first, in their order, then those of :func:`cnet_env.sim.channels.register_channel`. The
#: configuration reads only their class attributes ``name`` and ``scheduled``.
CHANNELS: dict[str, Any] = {}
