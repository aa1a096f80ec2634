"""Who hears whom and what disagreement costs: the communication topology the core consults.

The core (:mod:`cnet_env.core`) asks its topology for everything that depends on the graph: the step cost
∫ xᵀLx dt, the cost's normalisation, which agents restart their noise-since-the-last-start ``e`` when a
transmission starts, and what an arriving packet does to the receivers' states. Today there is one topology,
the paper's complete graph; a general graph is another class with the same methods.
"""

from __future__ import annotations

import numpy as np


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


def make_topology(n_agents: int) -> CompleteGraph:
    """The topology of a system of ``n_agents`` agents (the complete graph)."""
    return CompleteGraph(n_agents)
