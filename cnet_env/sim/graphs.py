"""Graphs as the configuration gives them: named families, explicit forms, and their distance-2 colouring.

A graph is a sorted tuple of edges ``((i, j), …)`` with ``i < j`` (:data:`Edges`), so a configuration that holds
one stays hashable. A *family* is one function from the number of agents (and the family's options) to its
edges, registered under its name with :func:`graph_family`; ``ConsensusConfig(graph=name)`` then builds it,
and :func:`normalize_graph` validates it (connected, no self-loops) like any other graph.
Explicit graphs are read from a symmetric 0/1 adjacency matrix, a ``networkx.Graph`` or the canonical
``"edges:i-j,…"`` string. :func:`distance2_coloring` gives the spatial-reuse TDMA schedule.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

#: Prefix of the canonical string form of an explicit graph: ``"edges:0-1,1-2,2-3"``.
EDGES_PREFIX = "edges:"

Edges = tuple[tuple[int, int], ...]


@dataclass(frozen=True)
class FamilyOptions:
    """The options of a named family, as the config validated them (each family reads the ones it uses)."""

    shape: tuple[int, int] | None = None
    """``grid``: ``(rows, cols)`` with ``rows·cols = N`` (``None``: :func:`default_grid_shape`)."""
    radius: float | None = None
    """``random_geometric``: connection radius in the unit square (``None``: :func:`default_radius`)."""
    graph_seed: int = 0
    """``random_geometric``: seed of the positions."""


#: A family: ``(n_agents, options) -> pairs (a, b)``, in any order, either orientation, repeats allowed.
Family = Callable[[int, FamilyOptions], Iterable[tuple[int, int]]]
#: The registry of named families, by name (:func:`graph_family` adds to it).
FAMILIES: dict[str, Family] = {}


def graph_family(name: str) -> Callable[[Family], Family]:
    """Register a family under ``name`` (a decorator): ``ConsensusConfig(graph=name)`` builds it from then on.

    :raises ValueError: a name already taken, or one starting with :data:`EDGES_PREFIX`
    """
    if name in FAMILIES or name.startswith(EDGES_PREFIX):
        raise ValueError(f"graph family name {name!r} is taken (families: {tuple(FAMILIES)})")

    def register(family: Family) -> Family:
        FAMILIES[name] = family
        return family

    return register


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


@graph_family("complete")
def complete_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """Every pair."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


@graph_family("ring")
def ring_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """The cycle 0–1–…–(N − 1)–0."""
    return [(i, (i + 1) % n) for i in range(n)]


@graph_family("line")
def line_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """The path 0–1–…–(N − 1)."""
    return [(i, i + 1) for i in range(n - 1)]


@graph_family("star")
def star_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """Hub 0 joined to every other agent."""
    return [(0, i) for i in range(1, n)]


@graph_family("grid")
def grid_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """The ``rows × cols`` lattice, node ``r·cols + c``."""
    rows, cols = default_grid_shape(n) if options.shape is None else options.shape
    pairs = [(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
    return pairs + [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)]


@graph_family("random_geometric")
def random_geometric_pairs(n: int, options: FamilyOptions) -> list[tuple[int, int]]:
    """N points uniform in the unit square (from ``graph_seed``), joined within ``radius``."""
    points = random_geometric_points(n, options.graph_seed)
    r = default_radius(n) if options.radius is None else options.radius
    dist2 = ((points[:, None, :] - points[None, :, :]) ** 2).sum(axis=-1)
    i, j = np.nonzero(np.triu(dist2 <= r * r, k=1))
    return list(zip(i.tolist(), j.tolist(), strict=True))


#: The built-in families of ``ConsensusConfig(graph=...)`` (:data:`FAMILIES` also holds any registered later).
GRAPH_FAMILIES: tuple[str, ...] = tuple(FAMILIES)


def family_edges(family: str, n_agents: int, shape: tuple[int, int] | None = None, radius: float | None = None,
                 graph_seed: int = 0) -> Edges:
    """The edges of a named family on ``n_agents`` nodes (``complete`` included).

    :param family: a name in :data:`FAMILIES` (:data:`GRAPH_FAMILIES` and any registered with
        :func:`graph_family`)
    :param n_agents: N >= 2
    :param shape: ``grid`` only: ``(rows, cols)`` with ``rows·cols = N`` (default :func:`default_grid_shape`)
    :param radius: ``random_geometric`` only: connection radius in the unit square (default
        :func:`default_radius`)
    :param graph_seed: ``random_geometric`` only: seed of the positions
    :return: sorted edges ``(i, j)``, ``i < j``, without self-loops
    """
    build = FAMILIES.get(family) if isinstance(family, str) else None
    if build is None:
        raise ValueError(f"graph must be one of {tuple(FAMILIES)}, an adjacency matrix, a networkx.Graph or an "
                         f"'{EDGES_PREFIX}i-j,…' string, got {family!r}")
    pairs = build(n_agents, FamilyOptions(shape, radius, graph_seed))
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
    return tuple(zip(i.tolist(), j.tolist(), strict=True))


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


# ================================================================================================ validation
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
    adj: list[set[int]] = [set() for _ in range(n)]
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    square: list[set[int]] = [set() for _ in range(n)]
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
