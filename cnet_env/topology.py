"""Who hears whom and what disagreement costs: the communication topology the core consults.

The core (:mod:`cnet_env.core`) asks its topology for everything that depends on the graph: the step cost
∫ xᵀLx dt, the cost's normalisation, which agents restart their noise-since-the-last-start ``e`` when a
transmission starts, and what an arriving packet does to the receivers' states. There are two topologies:

* :class:`CompleteGraph`, the paper's all-to-all graph with its group reset (the fast path, ``graph="complete"``
  with ``mixing=1``);
* :class:`GraphTopology`, any undirected connected graph: a broadcast reaches each neighbour separately, each
  reception mixes the sender's stale state into the receiver's (``mixing`` γ), the side channel is local.

The functions below build and validate graphs (:func:`normalize_graph`: named families, explicit adjacency
matrices, ``networkx.Graph`` objects and the canonical ``"edges:i-j,…"`` string) and colour them
(:func:`distance2_coloring`, the spatial-reuse TDMA schedule). Graphs are edge tuples ``((i, j), …)`` with
``i < j``, sorted, so a configuration that holds one stays hashable.
"""

from __future__ import annotations

import functools
import math
import numbers
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # config imports this module for its graph validation
    from cnet_env.config import ConsensusConfig

#: Named graph families of ``ConsensusConfig(graph=...)``.
GRAPH_FAMILIES: tuple[str, ...] = ("complete", "ring", "line", "star", "grid", "random_geometric")
#: Prefix of the canonical string form of an explicit graph: ``"edges:0-1,1-2,2-3"``.
EDGES_PREFIX = "edges:"
#: Values of ``ConsensusConfig(cost_graph=...)``: whose Laplacian the cost xᵀLx uses.
COST_GRAPHS: tuple[str, ...] = ("complete", "communication")

Edges = tuple[tuple[int, int], ...]


# ================================================================================================ building
def default_grid_shape(n_agents: int) -> tuple[int, int]:
    """The most nearly square ``(rows, cols)`` with ``rows·cols = n_agents`` and ``rows <= cols``."""
    rows = max(d for d in range(1, math.isqrt(n_agents) + 1) if n_agents % d == 0)
    return rows, n_agents // rows


def default_radius(n_agents: int) -> float:
    """Default radius of ``random_geometric``: √(2 ln N / N), about 2.5× the connectivity threshold
    √(ln N / (π N)) of N uniform points in the unit square (0.59 at N = 16, 0.21 at N = 256)."""
    return math.sqrt(2.0 * math.log(n_agents) / n_agents)


def random_geometric_points(n_agents: int, graph_seed: int) -> np.ndarray:
    """The ``(N, 2)`` positions of ``random_geometric``: uniform in the unit square, from ``graph_seed``."""
    return np.random.default_rng(np.random.SeedSequence(graph_seed)).random((n_agents, 2))


def grid_positions(shape: tuple[int, int]) -> np.ndarray:
    """``(N, 2)`` positions of the grid's nodes (node ``r·cols + c`` at ``(c, rows − 1 − r)``)."""
    rows, cols = shape
    index = np.arange(rows * cols)
    return np.stack([index % cols, rows - 1 - index // cols], axis=1).astype(float)


def family_edges(family: str, n_agents: int, shape: tuple[int, int] | None = None, radius: float | None = None,
                 graph_seed: int = 0) -> Edges:
    """The edges of a named family on ``n_agents`` nodes (``complete`` included).

    :param family: one of :data:`GRAPH_FAMILIES`
    :param n_agents: N >= 2
    :param shape: ``grid`` only: ``(rows, cols)`` with ``rows·cols = N`` (default :func:`default_grid_shape`)
    :param radius: ``random_geometric`` only: connection radius in the unit square (default
        :func:`default_radius`)
    :param graph_seed: ``random_geometric`` only: seed of the positions
    :return: sorted edges ``(i, j)``, ``i < j``
    """
    n = n_agents
    if family == "complete":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    elif family == "ring":
        pairs = [(i, (i + 1) % n) for i in range(n)]
    elif family == "line":
        pairs = [(i, i + 1) for i in range(n - 1)]
    elif family == "star":
        pairs = [(0, i) for i in range(1, n)]
    elif family == "grid":
        rows, cols = default_grid_shape(n) if shape is None else shape
        pairs = [(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
        pairs += [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)]
    elif family == "random_geometric":
        points = random_geometric_points(n, graph_seed)
        r = default_radius(n) if radius is None else radius
        dist2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
        i, j = np.nonzero(np.triu(dist2 <= r * r, k=1))
        pairs = list(zip(i.tolist(), j.tolist()))
    else:
        raise ValueError(f"graph must be one of {GRAPH_FAMILIES}, an adjacency matrix, a networkx.Graph or an "
                         f"'{EDGES_PREFIX}i-j,…' string, got {family!r}")
    return tuple(sorted({(min(a, b), max(a, b)) for a, b in pairs if a != b}))


def edges_from_adjacency(adjacency: Any, n_agents: int) -> Edges:
    """Validate a symmetric 0/1 adjacency matrix without self-loops and return its edges.

    :raises ValueError: wrong shape, entries other than 0/1, asymmetric, or a self-loop
    """
    try:
        matrix = np.asarray(adjacency)
    except Exception as exc:  # noqa: BLE001 (anything numpy cannot read is the caller's type error)
        raise TypeError(f"graph must be a name, an adjacency matrix or a networkx.Graph, got {adjacency!r}") from exc
    if matrix.dtype == object or not (np.issubdtype(matrix.dtype, np.number) or matrix.dtype == bool):
        raise TypeError(f"graph as an adjacency matrix must hold 0/1 numbers, got dtype {matrix.dtype}")
    if matrix.ndim != 2 or matrix.shape[0] != matrix.shape[1]:
        raise ValueError(f"graph as an adjacency matrix must be square (N, N), got shape {matrix.shape}")
    if matrix.shape[0] != n_agents:
        raise ValueError(f"graph has {matrix.shape[0]} nodes but n_agents={n_agents}; pass n_agents="
                         f"{matrix.shape[0]}")
    ones = matrix == 1
    if not (ones | (matrix == 0)).all():
        raise ValueError("graph as an adjacency matrix must hold only 0 and 1")
    if (ones != ones.T).any():
        i, j = np.argwhere(ones != ones.T)[0]
        raise ValueError(f"graph must be undirected: the adjacency matrix is not symmetric (entry ({i}, {j}))")
    if ones.diagonal().any():
        loop = int(np.argmax(ones.diagonal()))
        raise ValueError(f"graph must have no self-loops: adjacency diagonal entry ({loop}, {loop}) is 1")
    i, j = np.nonzero(np.triu(ones, k=1))
    return tuple(zip(i.tolist(), j.tolist()))


def edges_from_networkx(graph: Any, n_agents: int) -> Edges:
    """The edges of a ``networkx.Graph`` whose nodes are exactly ``0 … n_agents − 1``.

    :raises ValueError: a directed graph or multigraph, other node labels, or a self-loop
    """
    if graph.is_directed() or graph.is_multigraph():
        raise ValueError("graph must be an undirected simple networkx.Graph (not directed, not a multigraph)")
    nodes = set(graph.nodes)
    if nodes != set(range(n_agents)):
        raise ValueError(f"graph's nodes must be the integers 0 … n_agents − 1 = {n_agents - 1}, got "
                         f"{len(nodes)} nodes {sorted(nodes, key=repr)[:6]}…")
    edges = set()
    for a, b in graph.edges:
        if a == b:
            raise ValueError(f"graph must have no self-loops, got edge ({a}, {b})")
        edges.add((min(int(a), int(b)), max(int(a), int(b))))
    return tuple(sorted(edges))


def edges_from_string(text: str, n_agents: int) -> Edges:
    """Parse the canonical string ``"edges:0-1,1-2"`` (node indices in ``0 … N − 1``)."""
    body = text[len(EDGES_PREFIX):].strip()
    edges = set()
    for token in filter(None, (t.strip() for t in body.split(","))):
        parts = token.split("-")
        # ASCII digits only: str.isdigit() also accepts '²', which int() then refuses with its own message
        if len(parts) != 2 or not all(p.strip().isascii() and p.strip().isdigit() for p in parts):
            raise ValueError(f"graph: cannot read edge {token!r} of {text!r}; write '{EDGES_PREFIX}0-1,1-2,…'")
        a, b = int(parts[0]), int(parts[1])
        if a == b:
            raise ValueError(f"graph must have no self-loops, got edge {token!r}")
        if max(a, b) >= n_agents:
            raise ValueError(f"graph: edge {token!r} names node {max(a, b)} but n_agents={n_agents}")
        edges.add((min(a, b), max(a, b)))
    return tuple(sorted(edges))


def edges_string(edges: Edges) -> str:
    """The canonical string form of an explicit graph, ``"edges:0-1,1-2"`` (what the config stores)."""
    return EDGES_PREFIX + ",".join(f"{a}-{b}" for a, b in edges)


def components(n_agents: int, edges: Edges) -> int:
    """Number of connected components of the graph."""
    parent = list(range(n_agents))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    count = n_agents
    for a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            count -= 1
    return count


def is_complete(n_agents: int, edges: Edges) -> bool:
    """Whether ``edges`` holds every pair of the ``n_agents`` nodes."""
    return len(edges) == n_agents * (n_agents - 1) // 2


def _is_networkx_graph(value: Any) -> bool:
    module = type(value).__module__ or ""
    return module.startswith("networkx") and hasattr(value, "edges") and hasattr(value, "is_directed")


def normalize_graph(graph: Any, n_agents: int, shape: tuple[int, int] | None = None, radius: float | None = None,
                    graph_seed: int = 0) -> tuple[str, Edges | None]:
    """Validate a graph given in any accepted form and return its canonical name and edges.

    :param graph: a name of :data:`GRAPH_FAMILIES`, an ``"edges:…"`` string, a symmetric 0/1 adjacency matrix
        (array-like ``(N, N)``), or a ``networkx.Graph`` on the nodes ``0 … N − 1``
    :param n_agents: N
    :param shape: ``grid``'s shape (validated by the caller)
    :param radius: ``random_geometric``'s radius (validated by the caller)
    :param graph_seed: ``random_geometric``'s seed
    :return: ``(name, edges)``: ``("complete", None)`` whenever the graph holds every pair (whatever its form),
        else the family's name or the ``"edges:…"`` string, with the sorted edges
    :raises ValueError: unknown name, wrong size, asymmetric, self-loops, or disconnected
    :raises TypeError: a value of no accepted type
    """
    if isinstance(graph, str) and graph == "complete":
        return "complete", None  # the default: no N(N - 1)/2 edge list to build and check (quadratic in N)
    if isinstance(graph, str):
        if graph.startswith(EDGES_PREFIX):
            name, edges = "edges", edges_from_string(graph, n_agents)
        else:
            name, edges = graph, family_edges(graph, n_agents, shape, radius, graph_seed)
    elif _is_networkx_graph(graph):
        name, edges = "edges", edges_from_networkx(graph, n_agents)
    elif isinstance(graph, (list, tuple, np.ndarray)) or hasattr(graph, "__array__"):
        name, edges = "edges", edges_from_adjacency(graph, n_agents)
    else:
        raise TypeError(f"graph must be one of {GRAPH_FAMILIES}, an '{EDGES_PREFIX}…' string, an adjacency matrix "
                        f"or a networkx.Graph, got {type(graph).__name__} {graph!r}")
    count = components(n_agents, edges)
    if count > 1:
        hint = (f" with radius={radius if radius is not None else default_radius(n_agents)!r}, graph_seed="
                f"{graph_seed!r}; use a larger radius or another graph_seed" if name == "random_geometric" else "")
        raise ValueError(f"graph must be connected, got {count} components (graph={name!r}{hint})")
    if is_complete(n_agents, edges):
        return "complete", None
    return (edges_string(edges) if name == "edges" else name), edges


# ================================================================================================ colouring
def distance2_coloring(n_agents: int, edges: Edges) -> np.ndarray:
    """A colouring in which no two agents within two hops share a colour (a colouring of the square graph).

    Then no receiver ever has two neighbours (or itself and a neighbour) of one colour, so one colour's agents
    may transmit together without any receiver hearing two: the spatial-reuse TDMA schedule. Greedy colourings
    in three deterministic orders (index order, decreasing square-graph degree, DSATUR) are tried and the one with
    fewest colours kept (the first of equals); colours are then renumbered in order of first appearance by agent
    index, so agent 0 has colour 0. On the complete graph this is the round robin (agent i has colour i).

    :param n_agents: N
    :param edges: the graph
    :return: ``(N,)`` int colours ``0 … C − 1``
    """
    n = n_agents
    adj = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    square = [set() for _ in range(n)]
    for v in range(n):
        for u in adj[v]:
            square[v].add(u)
            square[v].update(adj[u])
        square[v].discard(v)

    def greedy(order: list[int]) -> list[int]:
        colour = [-1] * n
        for v in order:
            used = {colour[u] for u in square[v]}
            c = 0
            while c in used:
                c += 1
            colour[v] = c
        return colour

    def dsatur() -> list[int]:
        colour = [-1] * n
        saturation: list[set[int]] = [set() for _ in range(n)]
        for _ in range(n):
            v = max((u for u in range(n) if colour[u] < 0),
                    key=lambda u: (len(saturation[u]), len(square[u]), -u))
            c = 0
            while c in saturation[v]:
                c += 1
            colour[v] = c
            for u in square[v]:
                saturation[u].add(c)
        return colour

    candidates = [greedy(list(range(n))), greedy(sorted(range(n), key=lambda v: (-len(square[v]), v))), dsatur()]
    best = min(candidates, key=lambda col: max(col) + 1)
    renumber: dict[int, int] = {}
    for c in best:
        renumber.setdefault(c, len(renumber))
    return np.array([renumber[c] for c in best], dtype=np.int64)


# ================================================================================================ topologies
def _bridge_step_cost(quad_of_p_w: tuple[np.ndarray, np.ndarray], trace: float, dt: float) -> np.ndarray:
    quad_p, quad_w = quad_of_p_w
    return (dt / 3.0) * (0.75 * quad_p + 0.25 * quad_w) + trace * dt**2 / 6.0


class CompleteGraph:
    """All-to-all communication, cost on the complete graph's Laplacian L = N·I − 11ᵀ.

    * every agent hears every start (the paper's one-bit side channel, Assumption 4), so a start restarts every
      agent's ``e`` in its copy;
    * a delivered packet reaches everyone: the group resets to consensus with stale information, each agent
      ``i`` taking the sender's broadcast state plus the noise ``i`` collected since the packet's start (the
      mean of the senders' states when several packets of one step arrive together);
    * tr L = N(N − 1), so the paper's normalised cost is J / (τ·N(N − 1)).

    :param n_agents: N >= 2
    """

    name = "complete"

    def __init__(self, n_agents: int) -> None:
        self.n_agents = int(n_agents)
        self.laplacian_trace = float(self.n_agents * (self.n_agents - 1))
        self._ones = np.ones(self.n_agents)

    def laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian N·I − 11ᵀ of the cost."""
        n = self.n_agents
        return n * np.eye(n) - np.ones((n, n))

    def cost_normalization(self, tau: float) -> float:
        """τ·tr L = τ·N(N − 1): the paper's normalisation of the cost J."""
        return tau * self.laplacian_trace

    def step_cost(self, x0: np.ndarray, x1: np.ndarray, dt: float) -> np.ndarray:
        """E ∫₀^dt xᵀLx for Brownian bridges from ``x0`` to ``x1`` (``(R, N)`` each), per copy.

        E∫₀ʰ xᵀLx = h/3·(aᵀLa + aᵀLb + bᵀLb) + tr(L)·h²/6, and aᵀLa + aᵀLb + bᵀLb = ¾·Q(a + b) + ¼·Q(b − a) with
        Q(v) = vᵀLv = N·|v − v̄|². Centring first avoids the cancellation of N·v·v − (Σv)² when the consensus
        value has drifted far.
        """
        n = self.n_agents
        bridge = self.laplacian_trace * dt**2 / 6.0  # E ∫ ξᵀLξ of the bridge fluctuation
        if x0.shape[0] == 1:
            # the same formula on 1-D rows: per-call overhead dominates a single copy
            p, w = x0[0] + x1[0], x1[0] - x0[0]
            p -= p.sum() / n  # ndarray.mean() goes through a slower Python wrapper
            w -= w.sum() / n
            quad1 = n * (0.75 * float(p @ p) + 0.25 * float(w @ w))
            return np.array([(dt / 3.0) * quad1 + bridge])
        ones = self._ones
        p = x0 + x1
        w = x1 - x0
        # row sums as BLAS matrix-vector products: much faster than reductions over short rows
        p -= (p @ ones / n)[:, None]
        w -= (w @ ones / n)[:, None]
        quad = (0.75 * n) * ((p * p) @ ones) + (0.25 * n) * ((w * w) @ ones)
        return (dt / 3.0) * quad + bridge

    def restart_noise(self, e: np.ndarray, any_start: np.ndarray) -> None:
        """Restart ``e`` (``(R, N)``, in place) of the agents that heard a start: all of a copy with one."""
        e[any_start] = 0.0

    def arrival_states(self, snap: np.ndarray, delivered: np.ndarray, n_delivered: np.ndarray,
                       noise_since_start: np.ndarray) -> np.ndarray:
        """States right after the arrival of packets started at one step, in the copies that received any.

        :param snap: ``(C, N)`` states the agents broadcast at the start (only the senders' entries matter)
        :param delivered: ``(C, N)`` bool, whose packet arrived
        :param n_delivered: ``(C,)`` int >= 1, how many
        :param noise_since_start: ``(C, N)`` noise each agent collected since the start
        :return: ``(C, N)`` the new states
        """
        # a row reduction, not a BLAS product: its rounding must not depend on the number of copies
        consensus = (snap * delivered).sum(axis=1) / n_delivered
        return consensus[:, None] + noise_since_start


@dataclass
class Starts:
    """The transmissions that start at one step on a :class:`GraphTopology`, flattened over copies.

    Packets ``p`` (one per started (copy, sender)), their receptions (one per packet and neighbour of its sender,
    "pairs"), and the (copy, agent) entries that hear a start (sender and neighbours, with repeats), as flat
    indices ``copy·N + agent`` into ``(R, N)`` arrays.
    """

    packet_copy: np.ndarray
    """(S,) copy of each packet."""
    packet_sender: np.ndarray
    """(S,) sender of each packet."""
    pair_packet: np.ndarray
    """(P,) index into the packets of each reception."""
    pair_copy: np.ndarray
    """(P,) copy of each reception."""
    pair_receiver: np.ndarray
    """(P,) receiving agent of each reception."""
    pair_arc: np.ndarray
    """(P,) index of the arc sender → receiver in :attr:`GraphTopology.arc_src` / ``arc_dst``."""
    pair_flat: np.ndarray
    """(P,) ``copy·N + receiver``."""
    heard_flat: np.ndarray
    """(S + P,) ``copy·N + agent`` of every agent that hears a start (its sender, then its receivers)."""

    @property
    def pair_sender(self) -> np.ndarray:
        """(P,) sender of each reception."""
        return self.packet_sender[self.pair_packet]


class GraphTopology:
    """An undirected connected communication graph with per-receiver receptions and a local side channel.

    * a broadcast by ``j`` reaches each neighbour of ``j`` separately (the channel decides each reception's
      fate); the sender does not move;
    * a reception by ``i`` of ``j``'s packet started at ``s`` sets ``x_i ← (1 − γ)·x_i + γ·(x_j(s) + w_i)``, with
      ``w_i`` the noise ``i`` collected since ``s`` and γ = ``mixing``; several packets received together (one
      step) enter through the mean of their senders' states;
    * a start is heard at once by its sender and the sender's neighbours (the local side channel), which restart
      their ``e``;
    * the cost is xᵀLx with L the complete graph's Laplacian (``cost_graph="complete"``, as the paper: the team
      wants global agreement) or the communication graph's (``"communication"``); the normalisation is τ·tr L.

    :param n_agents: N >= 2
    :param edges: the edges ``(i, j)``, ``i < j`` (connected, validated by :func:`normalize_graph`)
    :param mixing: γ in (0, 1]
    :param cost_graph: one of :data:`COST_GRAPHS`
    :param family: the graph's name (for display)
    """

    name = "graph"

    def __init__(self, n_agents: int, edges: Edges, mixing: float = 1.0, cost_graph: str = "complete",
                 family: str = "edges") -> None:
        n = self.n_agents = int(n_agents)
        self.family = family
        self.edges = np.array(edges, dtype=np.int64).reshape(-1, 2)
        self.mixing = float(mixing)
        self.cost_graph = cost_graph
        src = np.concatenate([self.edges[:, 0], self.edges[:, 1]])
        dst = np.concatenate([self.edges[:, 1], self.edges[:, 0]])
        order = np.lexsort((dst, src))
        #: the arcs (directed edges) sorted by sender then receiver: CSR of the neighbour lists
        self.arc_src, self.arc_dst = src[order], dst[order]
        self.n_arcs = int(self.arc_src.size)
        self.degree = np.bincount(self.arc_src, minlength=n).astype(np.int64)
        self.indptr = np.concatenate([[0], np.cumsum(self.degree)]).astype(np.int64)
        self.adjacency = np.zeros((n, n), dtype=bool)
        self.adjacency[self.arc_src, self.arc_dst] = True
        self._complete = CompleteGraph(n)
        if cost_graph == "complete":
            self.laplacian_trace = self._complete.laplacian_trace
        else:
            self.laplacian_trace = float(self.n_arcs)  # tr L = Σ degrees = 2|E|

    def neighbours(self, agent: int) -> np.ndarray:
        """The neighbours of ``agent``, sorted."""
        return self.arc_dst[self.indptr[agent]:self.indptr[agent + 1]]

    def communication_laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian D − A of the communication graph."""
        return np.diag(self.degree.astype(float)) - self.adjacency.astype(float)

    def laplacian(self) -> np.ndarray:
        """The ``(N, N)`` Laplacian of the cost (the complete graph's or the communication graph's)."""
        return self._complete.laplacian() if self.cost_graph == "complete" else self.communication_laplacian()

    def cost_normalization(self, tau: float) -> float:
        """τ·tr L of the cost's Laplacian: N(N − 1)·τ (``cost_graph="complete"``) or 2|E|·τ."""
        return tau * self.laplacian_trace

    def step_cost(self, x0: np.ndarray, x1: np.ndarray, dt: float) -> np.ndarray:
        """E ∫₀^dt xᵀLx for Brownian bridges from ``x0`` to ``x1`` (``(R, N)`` each), per copy.

        On the complete cost graph this is :meth:`CompleteGraph.step_cost`; on the communication graph
        Q(v) = Σ_edges (v_a − v_b)² is summed over the edges, O(R·|E|).
        """
        if self.cost_graph == "complete":
            return self._complete.step_cost(x0, x1, dt)
        a, b = self.edges[:, 0], self.edges[:, 1]
        p = x0 + x1
        w = x1 - x0
        dp = p[:, a] - p[:, b]
        dw = w[:, a] - w[:, b]
        return _bridge_step_cost(((dp * dp).sum(axis=1), (dw * dw).sum(axis=1)), self.laplacian_trace, dt)

    def expand_starts(self, started: np.ndarray) -> Starts:
        """The packets, receptions and hearers of the transmissions ``started`` (``(R, N)`` bool).

        Work proportional to the neighbourhoods of the senders.
        """
        n = self.n_agents
        flat = np.flatnonzero(started)
        packet_copy, packet_sender = np.divmod(flat, n)
        degree = self.degree[packet_sender]
        n_pairs = int(degree.sum())
        pair_packet = np.repeat(np.arange(flat.size), degree)
        # arc index = first arc of the sender + position within its neighbour list
        offsets = np.arange(n_pairs) - np.repeat(np.cumsum(degree) - degree, degree)
        pair_arc = self.indptr[packet_sender][pair_packet] + offsets
        pair_receiver = self.arc_dst[pair_arc]
        pair_copy = packet_copy[pair_packet]
        pair_flat = pair_copy * n + pair_receiver
        return Starts(packet_copy, packet_sender, pair_packet, pair_copy, pair_receiver, pair_arc, pair_flat,
                      np.concatenate([flat, pair_flat]))

    def restart_noise(self, e: np.ndarray, starts: Starts) -> None:
        """Restart ``e`` (``(R, N)``, in place) of the agents that heard a start: each sender and its neighbours."""
        e.reshape(-1)[starts.heard_flat] = 0.0

    def reception_states(self, x: np.ndarray, mean_broadcast: np.ndarray, noise_since_start: np.ndarray
                         ) -> np.ndarray:
        """New states of receivers: ``(1 − γ)·x + γ·(mean_broadcast + noise_since_start)`` (just the latter at γ = 1).

        :param x: the receivers' current states (1-d)
        :param mean_broadcast: the mean of the broadcast states they received now
        :param noise_since_start: the noise each collected since those packets started
        """
        target = mean_broadcast + noise_since_start
        if self.mixing == 1.0:
            return target
        return (1.0 - self.mixing) * x + self.mixing * target


@functools.lru_cache(maxsize=64)
def _graph_topology(n_agents: int, edges: Edges, mixing: float, cost_graph: str, family: str) -> GraphTopology:
    return GraphTopology(n_agents, edges, mixing, cost_graph, family)


def make_topology(config: ConsensusConfig | int) -> CompleteGraph | GraphTopology:
    """The topology of a system: :class:`CompleteGraph` for the paper's complete graph with ``mixing = 1``,
    else a :class:`GraphTopology` (shared between configs with the same graph: it holds no run state).

    :param config: a :class:`~cnet_env.config.ConsensusConfig`, or a number of agents (the complete graph)
    """
    if isinstance(config, numbers.Integral):
        return CompleteGraph(int(config))
    if config.graph == "complete" and config.mixing == 1.0:
        return CompleteGraph(config.n_agents)
    edges = config.graph_edges
    if edges is None:  # the complete graph with mixing < 1: the per-receiver rule on all pairs
        edges = family_edges("complete", config.n_agents)
    family = "edges" if config.graph.startswith(EDGES_PREFIX) else config.graph
    return _graph_topology(config.n_agents, edges, config.mixing, config.cost_graph, family)
