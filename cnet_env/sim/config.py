"""Validated configuration of the consensus simulator.

Every face of the package (PettingZoo, Gymnasium, the SB3 VecEnv, the evaluation sweeps) builds one
:class:`ConsensusConfig`, so a value out of its domain is rejected in one place, at construction, with an
error that names the parameter and its allowed range.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any

from cnet_env.sim.graphs import EDGES_PREFIX, FAMILIES, Edges, distance2_coloring, normalize_graph
from cnet_env.sim.registry import CHANNELS
from cnet_env.sim.topology import COST_GRAPHS, Topology, make_topology
from cnet_env.theory.checks import check_integer, check_real

#: The package's own channel models (medium access control protocols), in the order of the channel registry
#: :data:`cnet_env.sim.registry.CHANNELS`; ``ConsensusConfig(mac=...)`` accepts every name registered by then.
MAC_NAMES: tuple[str, ...] = tuple(CHANNELS)

#: Render modes of the PettingZoo and Gymnasium faces.
RENDER_MODES: tuple[str, ...] = ("human", "ansi", "rgb_array")

#: Relative tolerance of :func:`whole_steps`: float64 round-off (``0.3 / 0.1``, ~1e-16) and a float32 τ over a
#: float32 dt (~1.2e-7) pass; any fraction of a step a person would write (10.5 steps, 10.01 steps) does not.
WHOLE_STEPS_RTOL = 1e-6
#: Cap of that tolerance in steps, whatever the count: a quarter step is never taken for a whole one.
WHOLE_STEPS_MAX_DEVIATION = 0.25
#: Most steps of ``dt`` that one time (τ, the TDMA slot, the CSMA backoff, a policy's period) or the TDMA frame
#: ``N·slot`` may span. The core keeps a ring of τ/dt slots of ``(copies × agents)`` arrays, so a larger ratio
#: (``dt=1e-300``, ``tau=1e6``) would allocate gigabytes or fail inside numpy; it is refused at construction.
MAX_STEPS = 10**6


def whole_steps(name: str, duration: float, dt: float) -> int:
    """Return ``duration / dt`` as an int, or raise if it is not a whole number of steps.

    The ratio may differ from a whole number by :data:`WHOLE_STEPS_RTOL` of itself (float round-off, float32
    inputs), at most :data:`WHOLE_STEPS_MAX_DEVIATION` steps; it may not exceed :data:`MAX_STEPS`.

    :param name: parameter name used in the error message
    :param duration: a time (same unit as ``dt``)
    :param dt: the decision period
    :return: the number of steps, in ``[1, MAX_STEPS]``
    :raises ValueError: the ratio is not a whole number >= 1, or exceeds :data:`MAX_STEPS`
    """
    ratio = duration / dt
    if not ratio <= MAX_STEPS:  # also inf and nan
        raise ValueError(f"{name}/dt must be at most MAX_STEPS={MAX_STEPS} steps, got {name}={duration!r}, dt={dt!r} "
                         f"({ratio:.6g} steps); use a larger dt or a smaller {name}")
    steps = round(ratio)
    tolerance = min(WHOLE_STEPS_RTOL * max(1.0, ratio), WHOLE_STEPS_MAX_DEVIATION)
    if steps < 1 or abs(ratio - steps) > tolerance:
        raise ValueError(f"{name} must be a positive whole number of steps of dt={dt!r} (within a relative "
                         f"{WHOLE_STEPS_RTOL:g}), got {name}={duration!r} ({ratio!r} steps)")
    return steps


#: The keywords of :class:`ConsensusConfig` that are fields of a channel's parameter block (the user API of the
#: package's channels); each is checked by the block that declares it, whatever the configuration's channel.
SHARED_PARAMS: tuple[str, ...] = ("loss_prob", "backoff", "slot", "tdma_reuse")


def _check_shared(values: dict[str, Any]) -> dict[str, Any]:
    """The shared keywords ``values`` (:data:`SHARED_PARAMS`), each checked by the first registered parameter block
    that declares it (``loss_prob`` by ``bernoulli``'s, ``slot`` by ``tdma``'s, ...), so its range is stated once,
    in the channel it belongs to, and a value out of it is refused on every channel as before.

    :return: the values as the blocks normalised them
    """
    checked = {}
    for name, value in values.items():
        block = next(cls.Params for cls in CHANNELS.values() if name in {f.name for f in fields(cls.Params)})
        checked[name] = getattr(block(**{name: value}), name)
    return checked


def _channel_params(channel: Any, mac: str, given: Any, shared: dict[str, Any]) -> Any:
    """The parameter block of ``channel``: its fields named in ``shared`` (the configuration's own keywords, already
    validated) from there, the others from ``given`` (``mac_params``); the block checks them.

    :raises TypeError: ``mac_params`` not a mapping
    :raises ValueError: a name in ``mac_params`` that is no field of the block, or one of the shared keywords
    """
    if given is not None and not isinstance(given, Mapping):
        raise TypeError(f"mac_params must be a mapping of parameter names to values, got {type(given).__name__}")
    names = [f.name for f in fields(channel.Params)]
    own = [name for name in names if name not in shared]
    unknown = sorted(set(given or ()) - set(own))
    if unknown:
        raise ValueError(f"mac_params holds {unknown}, which mac={mac!r} does not take (its own parameters: {own}; "
                         f"{sorted(shared)} are keywords of the configuration)")
    return channel.Params(**{name: shared[name] for name in names if name in shared}, **dict(given or {}))


@dataclass(frozen=True)
class ConsensusConfig:
    """The parameters of one consensus-over-a-shared-channel system.

    Times are in the model's time unit (the Brownian noise has variance 1 per unit time).
    """

    n_agents: int = 3
    """Number of agents N (integer, N >= 2)."""
    mac: str = "aloha"
    """Channel model: one of ``tdma``, ``aloha``, ``slotted_aloha``, ``bernoulli``, ``ideal``, ``csma``, or a name
    added by :func:`cnet_env.sim.channels.register_channel`."""
    tau: float = 0.1
    """Transmission time τ > 0, a whole number of steps of ``dt``."""
    dt: float = 0.01
    """Decision period dt > 0: agents decide whether to transmit every dt."""
    slot: float | None = None
    """TDMA slot length T_slot >= τ, a whole number of steps (``None``: T_slot = τ, i.e. load ρ = 1)."""
    loss_prob: float = 0.1
    """Packet loss probability p in [0, 1) of the ``bernoulli`` channel."""
    backoff: float | None = None
    """CSMA backoff window W·dt: a deferred request retries after 1…W steps, uniformly (a whole number of steps;
    ``None``: τ). Used by ``csma`` only."""
    comm_cost: float = 0.0
    """Penalty λ >= 0 per transmission started, subtracted from the team reward."""
    max_cycles: int = 1000
    """Episode length in steps (>= 1); episodes end by truncation only."""
    render_mode: str | None = None
    """``None``, ``"human"`` (prints a text line per step), ``"ansi"`` or ``"rgb_array"``."""
    graph: str = "complete"
    """Communication graph (undirected, connected): a family of :data:`cnet_env.sim.graphs.FAMILIES` (``complete``,
    the paper's, ``ring``, ``line``, ``star``, ``grid``, ``random_geometric``, …), ``"edges:0-1,1-2,…"``, an
    adjacency matrix or a ``networkx.Graph`` (``docs/model.md``, "General communication graphs")."""
    graph_shape: tuple[int, int] | None = None
    """``grid`` only: ``(rows, cols)`` with rows·cols = N (``None``: the most nearly square factorisation)."""
    radius: float | None = None
    """``random_geometric`` only: N points uniform in the unit square are joined within this distance (``None``:
    √(2 ln N / N))."""
    graph_seed: int = 0
    """``random_geometric`` only: seed of the points (the graph's own, not the simulation's)."""
    mixing: float = 1.0
    """Mixing weight γ in (0, 1] of a reception: x_i ← (1 − γ)·x_i + γ·(x_j(s) + w_i). γ = 1 on the complete
    graph is the paper's rule (the fast path); γ < 1 uses the per-receiver rule on every graph."""
    cost_graph: str = "complete"
    """Whose Laplacian the cost xᵀLx uses: ``complete`` (global disagreement, as the paper) or
    ``communication`` (the communication graph's)."""
    tdma_reuse: bool = False
    """``tdma`` only: build the schedule from a distance-2 colouring of the graph (agents of one colour share a
    slot; no receiver ever hears two), frame = colours × slot. ``False``: round robin over all agents."""
    mac_params: Mapping[str, Any] | None = field(default=None, compare=False)
    """The channel's own parameters that are not keywords above, by name (``{"p": 0.2}`` for a channel whose
    :attr:`~cnet_env.sim.channel_interface.Channel.Params` block has a field ``p``); checked by that block. Equal
    configurations compare by the block they build (:attr:`params`)."""

    tau_steps: int = field(init=False, repr=False)
    slot_steps: int = field(init=False, repr=False)
    backoff_steps: int = field(init=False, repr=False)
    graph_edges: Edges | None = field(init=False, repr=False)
    """The graph's sorted edges ``((i, j), …)``, ``i < j`` (``None`` for the complete graph)."""
    tdma_colors: tuple[int, ...] | None = field(init=False, repr=False)
    """``tdma_reuse`` on a graph: each agent's slot in the frame (its colour); ``None``: the round robin."""
    tdma_slots: int = field(init=False, repr=False)
    """Slots per TDMA frame: N (round robin) or the number of colours (``tdma_reuse``)."""
    params: Any = field(init=False, repr=False)
    """The channel's parameter block (an instance of its ``Params``), built from the keywords above it shares
    and :attr:`mac_params`, and checked there."""
    channel: Any = field(init=False, repr=False, compare=False)
    """The channel class ``mac`` names (a subclass of :class:`cnet_env.sim.channel_interface.Channel`), resolved
    once here: everything downstream asks it, never the registry again."""

    def __post_init__(self) -> None:
        n = check_integer("n_agents", self.n_agents, low=2)
        if not isinstance(self.mac, str) or self.mac not in CHANNELS:
            raise ValueError(f"mac must be one of {tuple(CHANNELS)}, got {self.mac!r}")
        channel = CHANNELS[self.mac]
        scheduled = channel.scheduled  # what the configuration needs of its channel: whether it owns a schedule
        dt = check_real("dt", self.dt, low=0.0, low_open=True)
        tau = check_real("tau", self.tau, low=0.0, low_open=True)
        tau_steps = whole_steps("tau", tau, dt)
        shared = _check_shared({name: getattr(self, name) for name in SHARED_PARAMS})
        if shared["slot"] is None:
            slot, slot_steps = tau, tau_steps
        else:
            slot = shared["slot"]  # its range: whole_steps below
            slot_steps = whole_steps("slot", slot, dt)
            if slot_steps < tau_steps:
                raise ValueError(f"slot must be >= tau={tau!r} (TDMA slot holds one packet), got slot={slot!r}")
        graph, graph_shape, radius, graph_seed, edges = self._check_graph(n)
        mixing = check_real("mixing", self.mixing, low=0.0, high=1.0, low_open=True)
        if not isinstance(self.cost_graph, str) or self.cost_graph not in COST_GRAPHS:
            raise ValueError(f"cost_graph must be one of {COST_GRAPHS}, got {self.cost_graph!r}")
        tdma_reuse = shared["tdma_reuse"]
        # like radius on another family: a setting that would change nothing is refused, not ignored
        if tdma_reuse and not scheduled:
            owners = " or ".join(f"mac={name!r}" for name, cls in CHANNELS.items() if cls.scheduled)
            raise ValueError(f"tdma_reuse is used only with {owners} (it builds the TDMA schedule), got "
                             f"tdma_reuse=True with mac={self.mac!r}")
        if tdma_reuse and edges is None:
            raise ValueError("tdma_reuse needs a graph other than the complete one: on the complete graph every "
                             "agent hears every other, so the colouring is the round robin; got tdma_reuse=True "
                             f"with graph={graph!r}" + ("" if isinstance(self.graph, str) and self.graph == graph
                                                        else " (the given graph holds every pair)"))
        colors = None
        if tdma_reuse and edges is not None:
            colors = tuple(distance2_coloring(n, edges).tolist())
        tdma_slots = n if colors is None else max(colors) + 1
        if scheduled and tdma_slots * slot_steps > MAX_STEPS:
            frame = "n_agents·slot/dt" if colors is None else "colours·slot/dt (tdma_reuse)"
            raise ValueError(
                f"the TDMA frame {frame} must be at most MAX_STEPS={MAX_STEPS} steps, got "
                f"n_agents={n}, slot={slot!r}, dt={dt!r} ({tdma_slots * slot_steps} steps); use a larger dt, a "
                "shorter slot or fewer agents")
        # unlike slot, backoff stays None when not given, so dataclasses.replace(config, tau=...) keeps "= τ"
        backoff, loss_prob = shared["backoff"], shared["loss_prob"]  # backoff's range: whole_steps
        backoff_steps = tau_steps if backoff is None else whole_steps("backoff", backoff, dt)
        comm_cost = check_real("comm_cost", self.comm_cost, low=0.0)
        max_cycles = check_integer("max_cycles", self.max_cycles, low=1)
        params = _channel_params(channel, self.mac, self.mac_params,
                                 {"loss_prob": loss_prob, "backoff": backoff, "slot": slot, "tdma_reuse": tdma_reuse})
        if self.render_mode is not None and self.render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {self.render_mode!r}")
        resolved = dict(n_agents=n, dt=dt, tau=tau, slot=slot, loss_prob=loss_prob, comm_cost=comm_cost,
                        max_cycles=max_cycles, tau_steps=tau_steps, slot_steps=slot_steps, backoff=backoff,
                        backoff_steps=backoff_steps, graph=graph, graph_shape=graph_shape, radius=radius,
                        graph_seed=graph_seed, graph_edges=edges, mixing=mixing, tdma_reuse=tdma_reuse,
                        tdma_colors=colors, tdma_slots=tdma_slots, params=params, channel=channel)
        for name, value in resolved.items():
            object.__setattr__(self, name, value)

    def _check_graph(self, n: int) -> tuple[str, tuple[int, int] | None, float | None, int, Edges | None]:
        """Validate ``graph`` and its family's parameters; return them normalised with the edges."""
        graph = self.graph
        family = graph if isinstance(graph, str) else None
        if family is not None and not family.startswith(EDGES_PREFIX) and family not in FAMILIES:
            raise ValueError(f"graph must be one of {tuple(FAMILIES)}, an 'edges:i-j,…' string, an adjacency matrix "
                             f"or a networkx.Graph, got {graph!r}")
        graph_shape = self.graph_shape
        if graph_shape is not None:
            if family != "grid":
                raise ValueError(f"graph_shape is used only with graph='grid', got graph_shape={graph_shape!r} "
                                 f"with graph={family or type(graph).__name__!r}")
            if (isinstance(graph_shape, (str, bytes)) or not hasattr(graph_shape, "__len__")
                    or len(graph_shape) != 2):
                raise TypeError(f"graph_shape must be a pair (rows, cols) of integers, got {graph_shape!r}")
            rows, cols = (check_integer("graph_shape", v, low=1) for v in graph_shape)
            if rows < 1 or cols < 1 or rows * cols != n:
                raise ValueError(f"graph_shape must be (rows, cols) >= 1 with rows·cols = n_agents={n}, got "
                                 f"{graph_shape!r}")
            graph_shape = (rows, cols)
        radius = self.radius
        if radius is not None:
            if family != "random_geometric":
                raise ValueError(f"radius is used only with graph='random_geometric', got radius={radius!r} with "
                                 f"graph={family or type(graph).__name__!r}")
            radius = check_real("radius", radius, low=0.0, low_open=True)
        graph_seed = check_integer("graph_seed", self.graph_seed, low=0)
        name, edges = normalize_graph(graph, n, graph_shape, radius, graph_seed)
        if name == "complete":  # a graph holding every pair is the complete graph, whatever its form
            graph_shape = radius = None
        return name, graph_shape, radius, graph_seed, edges

    def __getstate__(self) -> dict[str, Any]:
        # the channel travels by its name: a worker process resolves it in its own registry
        return {key: value for key, value in self.__dict__.items() if key != "channel"}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state, channel=CHANNELS[state["mac"]])

    @property
    def topology(self) -> Topology[Any]:
        """The system's communication topology (:func:`cnet_env.sim.topology.make_topology`): a
        :class:`~cnet_env.sim.topology.CompleteGraph` for the complete graph with ``mixing=1`` (the default), else a
        :class:`~cnet_env.sim.topology.GraphTopology`; shared between equal configs (it holds no run state)."""
        return make_topology(self.n_agents, self.graph_edges, self.mixing, self.cost_graph, self.graph)

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> ConsensusConfig:
        """Build a config from keyword arguments, rejecting unknown keywords by name.

        :param kwargs: any of the dataclass fields
        :return: the validated config
        """
        allowed = [f.name for f in fields(cls) if f.init]
        unknown = [key for key in kwargs if key not in allowed]
        if unknown:
            # Python's own wording ("got an unexpected keyword argument 'x'"), once per unknown keyword: callers
            # such as TorchRL's GymEnv retry without an optional keyword (``frameskip``) on exactly that text
            wording = ", ".join(f"an unexpected keyword argument {key!r}" for key in unknown)
            raise TypeError(f"{cls.__name__}() got {wording}; allowed keywords: {allowed}")
        return cls(**kwargs)

    @property
    def load(self) -> float | None:
        """TDMA network load ρ = τ / T_slot when every agent sends in its slot, (N / colours)·τ / T_slot with
        ``tdma_reuse`` (``None`` on a channel without a schedule, where the policy sets the load)."""
        if not self.channel.scheduled:
            return None
        slot = self.slot
        assert slot is not None  # __post_init__ resolved None to tau
        if self.tdma_slots == self.n_agents:
            return self.tau / slot
        return self.n_agents * self.tau / (self.tdma_slots * slot)
