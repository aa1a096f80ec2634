"""ET on slotted ALOHA (slot = τ): the analogues of Lemma 3 and Theorem 4 (the paper's future work)."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from cnet_env.theory.brownian import LAMBDA0, m2_unit, surv_unit
from cnet_env.theory.checks import FloatOrArray, as_output, check_n_agents, real_in
from cnet_env.theory.et import et_mean_unit

__all__ = ["slotted_aloha_loss_prob", "slotted_aloha_packet_loss_prob", "slotted_aloha_busy_slot_fraction",
           "slotted_aloha_achieved_load", "et_slotted_ideal_cost_normalized", "et_slotted_aloha_cost",
           "et_slotted_aloha_cost_exact"]


# -------- ET on slotted ALOHA (slot = tau): analogues of Lemma 3 and Theorem 4 (the paper's future work) -----------
# Setting (docs/model.md, "The channels": ``slotted_aloha``): starts only at t in tau*Z; a trigger waits for the
# next slot boundary; two or more starts in one slot are all lost; a packet started at a boundary arrives at the
# next one. Every start (lost or not) restarts every agent's e (Assumption 4), so with Delta = 1 and
# K = ceil(T/tau), T = min_i T_i (T_i the exit times of N independent BMs from (-1, 1)), the gap between two starts
# is G = tau*K and the agents that start in that slot are M = #{i : T_i <= tau*K}. With s_k = S(k tau),
# d_k = s_{k-1} - s_k (k >= 1):
#   P(K > k) = s_k^N,  P(K = k, M = m) = C(N, m) d_k^m s_k^(N-m).
# The sums below are the exact consequences; they run over k = 0..J with s_(J-1)^N < 1e-20 (O(1/rho) terms).

#: Smallest load accepted by the slotted-ALOHA functions: the sums have about 19/(rho E[T_ET|1]) terms (N = 2).
_SLOTTED_MIN_RHO = 1e-5
_SLOTTED_CHUNK = 1 << 16


@functools.lru_cache(maxsize=4096)
def _slotted_sums(rho: float, n: int) -> tuple[float, float, float, float, float, float, float, float]:
    """Exact slot sums of ET on slotted ALOHA at load ``rho`` (Delta = 1, tau = rho E[T_ET|1]).

    :return: ``(tau, g, ideal, p_fail, p_success, mean_m, lost_packets, q_fail)`` as floats with
        ``g = E[G]/tau = sum_{k>=0} s_k^N``, ``ideal = E[int_0^G e_1^2 dt]``, ``p_fail = P(M >= 2)``,
        ``p_success = P(M = 1)``, ``mean_m = E[M]``, ``lost_packets = E[M; M >= 2]`` and
        ``q_fail = E[e_1(G)^2; M >= 2]``.
    """
    tau = rho * et_mean_unit(n)
    u_end = (n * math.log(4.0 / math.pi) + 20.0 * math.log(10.0)) / (n * LAMBDA0)
    n_terms = int(math.ceil(u_end / tau)) + 3  # k = 0 .. n_terms - 1; s_(k-1)^N < 1e-20 beyond
    g = ideal = p_fail = p_succ = mean_m = lost = q_fail = 0.0
    for lo in range(0, n_terms, _SLOTTED_CHUNK):
        hi = min(lo + _SLOTTED_CHUNK, n_terms)
        k = np.arange(max(lo - 1, 0), hi, dtype=np.float64)  # one overlap for the differences
        s = surv_unit(k * tau)
        m2 = m2_unit(k * tau)
        own = slice(1, None) if lo > 0 else slice(None)  # the entries k = lo .. hi-1
        s_own, m2_own = s[own], m2[own]
        sn = s_own**n
        g += float(sn.sum())
        ideal += float(np.sum(tau * m2_own * s_own ** (n - 1) + 0.5 * tau * tau * sn))
        # slot k >= 1 uses x = s_{k-1}, y = s_k
        x, y = s[:-1], s[1:]
        m2_prev, m2_k = m2[:-1], m2[1:]
        d = np.maximum(x - y, 0.0)
        # A_m = sum_{j<=m} (j+1) x^(m-j) y^j and B_m = sum_{j<=m} x^(m-j) y^j by Horner (positive terms only):
        # x^N - y^N - N d y^(N-1) = d^2 A_(N-2),  x^(N-1) - y^(N-1) = d B_(N-2)
        a_prev = np.zeros_like(x)  # A_(m-1), starts at A_(-1) = 0
        a_cur = np.ones_like(x)  # A_0
        b_cur = np.ones_like(x)  # B_0
        ypow = np.ones_like(x)
        for m in range(1, n - 1):
            ypow = ypow * y
            a_prev, a_cur = a_cur, x * a_cur + (m + 1) * ypow
            b_cur = x * b_cur + ypow
        if n >= 2:
            a_n, b_n, a_n1 = a_cur, b_cur, (a_prev if n >= 3 else np.zeros_like(x))
        else:
            a_n = b_n = a_n1 = np.zeros_like(x)
        p_fail += float(np.sum(d * d * a_n))
        p_succ += float(np.sum(n * d * y ** (n - 1)))
        mean_m += float(np.sum(n * d * x ** (n - 1)))
        lost += float(np.sum(n * d * d * b_n))
        # E[e_1(k tau)^2; T_1 in slot k] = m2_{k-1} + tau s_{k-1} - m2_k (>= d_k by optional stopping)
        w = np.maximum(m2_prev + tau * x - m2_k, d)
        q_fail += float(np.sum(w * d * b_n + m2_k * d * d * a_n1))
    return tau, g, ideal, p_fail, p_succ, mean_m, lost, q_fail


def _slotted(rho: ArrayLike, n_agents: int, pick: Callable[..., float]) -> FloatOrArray:
    """Validate ``rho``/``n_agents`` and map ``pick(*_slotted_sums(rho, n))`` over ``rho`` (vectorised)."""
    n = check_n_agents(n_agents)
    arr, scalar = real_in(rho, "rho", 0.0, math.inf, True, True)
    if np.any(arr < _SLOTTED_MIN_RHO):
        first = float(np.ravel(arr[arr < _SLOTTED_MIN_RHO])[0])
        raise ValueError(f"rho must be in [{_SLOTTED_MIN_RHO:g}, inf) for the slotted-ALOHA sums, got {first!r}")
    flat = arr.reshape(-1)
    res = np.array([pick(*_slotted_sums(float(r), n)) for r in flat], dtype=np.float64).reshape(arr.shape)
    return as_output(res, scalar)


def slotted_aloha_loss_prob(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Probability that a transmission event of ET on slotted ALOHA is lost: the analogue of Lemma 3 (``lem:p_PA``).

    Slot = ``tau``; an agent whose trigger ``|e_i| >= Delta`` fires waits for the next slot boundary; every start
    restarts every ``e`` (Assumption 4); two or more starts in one slot are all lost. Between two starts the
    ``e_i`` are independent BMs from 0 (they keep running while a trigger waits), so with ``s_k = S(k tau)``
    (:func:`single_survival`, ``Delta = 1``, ``tau = rho E[T_ET | Delta = 1]``) the slot of the next start is
    ``K = ceil(T_ET/tau)`` and the number of agents starting in it is ``M = #{i : T_i <= K tau}``, with
    ``P(K = k, M = m) = C(N, m) (s_{k-1} - s_k)^m s_k^{N-m}``. An event (a slot with a start) is lost iff ``M >= 2``:

    ``p_SA = 1 - N sum_{k>=1} (s_{k-1} - s_k) s_k^{N-1}``

    (summed in the cancellation-free form ``sum_k d_k^2 sum_{j=0}^{N-2} (j+1) s_{k-1}^{N-2-j} s_k^j``). This is
    Lemma 2's ``p`` (the probability that an attempt, here a busy slot, fails). It is exact for the model: no
    independence assumption is needed, since events are i.i.d. (renewal at every start) and the agents are
    independent between starts. Unlike Lemma 3 it is not exponentially small at low load: the side channel no
    longer protects the wait, ``p_SA ~ c_N rho`` as ``rho -> 0``. Nominal load ``rho = tau/E[T_ET(Delta)]`` as for
    pure ALOHA (see :func:`slotted_aloha_achieved_load` for the load actually achieved).

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)`` (float or array; cost O(1/rho) terms).
    :param n_agents: number of agents ``N >= 1`` (``0`` for ``N = 1``).
    :return: ``p_SA`` in ``[0, 1]`` (float for scalar ``rho``, ndarray otherwise).
    """
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: pf)


def slotted_aloha_packet_loss_prob(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Fraction of the *packets* of ET on slotted ALOHA that are lost (what a simulation's packet loss rate counts).

    ``E[M; M >= 2] / E[M]`` with ``M`` the number of agents starting in a busy slot (see
    :func:`slotted_aloha_loss_prob`): ``E[M] = N sum_k d_k s_{k-1}^{N-1}``, ``E[M; M >= 2] = E[M] - P(M = 1)
    = N sum_k d_k (s_{k-1}^{N-1} - s_k^{N-1})``. Larger than :func:`slotted_aloha_loss_prob` (a lost event loses
    two or more packets); under pure ALOHA (Lemma 3) the two coincide. Same assumptions; exact for the model.

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the packet loss fraction in ``[0, 1]``.
    """
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: lost / mm)


def slotted_aloha_busy_slot_fraction(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Rate of transmission events times ``tau`` for ET on slotted ALOHA: ``tau / E[G] = 1 / sum_{k>=0} S(k tau)^N``.

    ``G = tau ceil(T_ET/tau)`` is the (i.i.d.) time between two starts, so this is the fraction of slots that hold
    a start, Lemma 2's attempt rate in units of ``1/tau``. Always ``< rho`` (the wait lengthens every gap:
    ``E[G] ~ E[T_ET] + tau/2`` at low load) and ``<= 1``. Same assumptions as :func:`slotted_aloha_loss_prob`.

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the busy-slot fraction in ``(0, 1]``.
    """
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: 1.0 / g)


def slotted_aloha_achieved_load(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Achieved network load of ET on slotted ALOHA: packets started per unit time times ``tau``.

    ``E[M] tau / E[G] = N sum_{k>=1} (s_{k-1} - s_k) s_{k-1}^{N-1} / sum_{k>=0} s_k^N`` (renewal-reward over the
    i.i.d. inter-start gaps; ``M`` as in :func:`slotted_aloha_loss_prob`). This is what a simulation's ``load``
    measures; it equals :func:`slotted_aloha_busy_slot_fraction` times ``E[M] >= 1``, and can exceed ``1`` at
    high load (several packets per slot). The successful load is ``(1 - p_SA)`` times the busy-slot fraction.

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the achieved load.
    """
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: mm / g)


def et_slotted_ideal_cost_normalized(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """First term of the slotted-ALOHA cost: ``J̄̄_ET,SA / (tau N (N-1))``, no loss and no delay, but the slot wait.

    Analogue of ``J̄̄_ET/(N (N-1) E[T_ET|1]) / rho`` in Theorem 4 (``thm:etc_pa``) for inter-start gaps
    ``G = tau ceil(T_ET/tau)``: by Fact 1 (``fact:0T``) ``J̄̄ = N (N-1) E[int_0^G e_1^2 dt] / E[G]``, and since
    ``{G > t} = {T_ET > tau floor(t/tau)}`` is known at the last boundary,
    ``E[int_0^G e_1^2 dt] = tau sum_{k>=0} [m2(k tau) S(k tau)^{N-1} + (tau/2) S(k tau)^N]``
    (``m2`` from :func:`single_killed_second_moment`; ``e_1`` keeps growing while a trigger waits). This is the
    step-grid sum of the bridge-corrected trigger with ``dt = tau``. Same assumptions as
    :func:`slotted_aloha_loss_prob`.

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised ideal cost.
    """
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: ideal / (tau * tau * g))


def et_slotted_aloha_cost(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Normalised cost of ET on slotted ALOHA by the paper's method: the analogue of Theorem 4 (``thm:etc_pa``).

    Lemma 2 (``lem:loss_cost``) with attempts = busy slots, ``E[T] = E[G]``, ``p = p_SA``
    (:func:`slotted_aloha_loss_prob`), ``E[d] = tau`` (Lemma 1, ``lem:delay_cost``; a start at a boundary
    arrives at the next one), normalised by ``tau N (N-1)``:

    ``J~_ET,SA = J̄̄_ET,SA/(tau N (N-1)) + p_SA/(1 - p_SA) * E[G]/tau + 1``

    with the first term from :func:`et_slotted_ideal_cost_normalized` and ``E[G]/tau = 1/``
    :func:`slotted_aloha_busy_slot_fraction`. Assumptions: those of Lemma 2, i.e. i.i.d. gaps (true: renewal at
    every start) and losses independent of the gaps and of the noise collected in them, with probability
    ``p_SA``. Successive losses *are* independent on slotted ALOHA (each depends only on its own gap), but a
    loss is correlated with its own gap's noise (a lost slot holds two or more exits), which this formula
    ignores: it is below the true cost, :func:`et_slotted_aloha_cost_exact`, by
    ``(E[e^2(G) | lost] - E[G]) p_SA/((1 - p_SA) tau)``.

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised cost.
    """
    # infinite where no slot is ever delivered (p_SA rounds to 1 far above load 1: the cost is unbounded)
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf:
                    ideal / (tau * tau * g) + pf / (1.0 - pf) * g + 1.0 if pf < 1.0 else math.inf)


def et_slotted_aloha_cost_exact(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Normalised cost of ET on slotted ALOHA without Lemma 2's independence assumption (exact for the model).

    Same renewal structure as Lemma 2 (``lem:loss_cost``), but each lost slot adds to the backlog its own
    agent's squared noise piece ``e_1(G)^2`` with its mean *given the loss*: with ``A`` the backlog (squared pieces
    of one agent since the start of the last delivered packet) after a slot, ``A' = 1{lost} (A + e_1(G)^2)``, and
    the lost slot's piece is independent of ``A``, so the stationary mean is ``a = E[e_1(G)^2; lost]/(1 - p_SA)``.
    Cross terms vanish by sign symmetry (the trigger sees ``|e|`` only), the packet in flight keeps the old
    backlog for ``tau`` (Lemma 1's ``+1``), and

    ``J~_ET,SA,exact = J̄̄_ET,SA/(tau N (N-1)) + E[e_1(G)^2; lost]/((1 - p_SA) tau) + 1``,

    ``E[e_1(G)^2; lost] = sum_k [w_k (s_{k-1}^{N-1} - s_k^{N-1}) + m2(k tau) (s_{k-1}^{N-1} - s_k^{N-1}
    - (N-1) d_k s_k^{N-2})]`` with ``w_k = m2((k-1) tau) + tau s_{k-1} - m2(k tau)`` (agent 1 exits in slot ``k``
    resp. survives it while two others exit). Replacing ``E[e_1(G)^2; lost]`` by ``p_SA E[G]`` gives
    :func:`et_slotted_aloha_cost` (the paper's method). Assumptions: the model's only (continuous trigger,
    Assumption 4, i.i.d. standard BMs, ``x^T L x`` of the complete graph).

    :param rho: nominal load ``tau / E[T_ET]`` in ``[1e-5, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised cost.
    """
    # infinite where no slot is ever delivered, as et_slotted_aloha_cost
    return _slotted(rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf:
                    ideal / (tau * tau * g) + qf / ((1.0 - pf) * tau) + 1.0 if pf < 1.0 else math.inf)
