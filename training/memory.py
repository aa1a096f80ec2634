"""How much memory an evaluation (or a trainer's rollout) may take: a lower bound of its arrays per copy and agent,
checked against the memory the process may still use before anything is allocated (:func:`check_memory`)."""

from __future__ import annotations

import os

from cnet_env.sim.core import OBS_DIM


def check_memory(n_agents: int, n_copies: int, *, tau_steps: int, frame_stack: int, width: int, hidden: int,
                 extra_per_agent: int = 0, what: str = "the evaluation's arrays",
                 lower: str = "--n-agents or --n-copies") -> None:
    """The memory check of an evaluation (:func:`training.sb3_run.check_evaluation_memory` for SB3's networks), for any
    trained network: ``frame_stack`` frames of features, an input of ``width`` columns, a largest layer of ``hidden``
    units, on a system of τ/dt = ``tau_steps``. A rule without a network (a searched trigger) passes 0 for all three.

    :param extra_per_agent: bytes per copy and agent beyond those (e.g. a trainer's rollout buffer)
    :param what: what the arrays are for, named in the message
    :param lower: the options the message suggests lowering
    :raises ValueError: naming ``n_agents`` and ``n_copies`` if the estimate exceeds the available memory
    """
    available = _available_memory()
    if available is None:
        return
    per_agent = (8 * (5 + OBS_DIM + 1) + 18 * tau_steps  # core state, noise, ring (flags, doubles)
                 + 8 * OBS_DIM * frame_stack + 12 * width + 8 * hidden  # policy
                 + extra_per_agent)
    needed = per_agent * n_copies * n_agents
    if needed > available:
        raise ValueError(f"n_agents {n_agents} × n_copies {n_copies} need at least {needed / 2**30:.3g} GiB "
                         f"for {what}, more than the {available / 2**30:.3g} GiB of memory available: lower "
                         f"{lower}")


def _available_memory() -> int | None:
    """Bytes of memory available: Linux's MemAvailable (else the physical memory), and no more than the address
    space the process may still take under its ``RLIMIT_AS`` (``ulimit -v``); None if unknown."""
    physical: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    physical = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if physical is None:
        try:
            physical = int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, OSError, ValueError):
            pass
    return min((m for m in (physical, _address_space_left()) if m is not None), default=None)


def _address_space_left() -> int | None:
    """Bytes of address space left under the soft ``RLIMIT_AS``: the limit less the process's VmSize (None: no
    limit, or not Linux)."""
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit == resource.RLIM_INFINITY:
            return None
        with open("/proc/self/status", encoding="ascii") as handle:
            size = next(int(line.split()[1]) * 1024 for line in handle if line.startswith("VmSize:"))
    except (ImportError, OSError, ValueError, IndexError, StopIteration):
        return None
    return max(0, limit - size)
