"""Costs with network effects: pure ALOHA (Lemma 3), TDMA (Theorem 3), the normalised costs (Theorems 3 and 4),
Lemma 1, Lemma 2 and Theorem 2 (unnormalised), and Lemma 4 (ET vs. TT without network effects)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import integrate, optimize

from cnet_env.theory.brownian import LAMBDA0, U_SWITCH, m2_unit_scalar, surv_unit, surv_unit_scalar
from cnet_env.theory.checks import FloatOrArray, as_output, check_n_agents, real_in
from cnet_env.theory.et import et_ideal_cost_normalized, et_mean_unit

__all__ = ["aloha_loss_prob", "aloha_load_for_loss_prob", "tt_tdma_cost", "tt_cost_normalized", "et_cost_normalized",
           "et_aloha_cost", "et_aloha_cost_exact", "et_aloha_tt_crossover_load_exact", "et_aloha_tt_crossover_load",
           "cost_with_delay", "cost_with_loss_and_delay", "tt_cost", "tt_ideal_cost", "et_tt_ideal_cost_ratio",
           "et_loses_to_tt_from"]


# -------- MAC: pure ALOHA (Lemma 3) and TDMA (Theorem 3); normalised costs (Theorems 3 and 4) ----------------------
def _aloha_success(rho: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """``P(T_ET > tau)^2`` with ``tau = rho E[T_ET|Delta=1]`` (Delta = 1 wlog)."""
    return surv_unit(rho * et_mean_unit(n)) ** (2 * n)


def aloha_loss_prob(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Packet loss probability of ET under pure ALOHA, Lemma 3 (``lem:p_PA``).

    ``p_PA = 1 - P(T_ET > tau)^2`` with ``P(T_ET > tau) = S(tau)^N`` and ``tau = rho E[T_ET | Delta = 1]``
    (``Delta = 1`` without loss of generality, Brownian scaling). Assumptions of the lemma: i.i.d. inter-event
    times (Assumption 4), a packet is lost iff the previous or the next event starts less than ``tau`` away.

    :param rho: network load ``rho = tau / E[T_ET]`` in ``(0, inf)`` (float or array).
    :param n_agents: number of agents ``N >= 1``.
    :return: ``p_PA`` in ``[0, 1]`` (float for scalar ``rho``, ndarray otherwise).
    """
    n = check_n_agents(n_agents)
    arr, scalar = real_in(rho, "rho", 0.0, math.inf, True, True)
    return as_output(1.0 - _aloha_success(arr, n), scalar)


def aloha_load_for_loss_prob(loss_prob: float, n_agents: int) -> float:
    """Inverse of :func:`aloha_loss_prob` (Lemma 3, ``lem:p_PA``) in ``rho``: the load with ``p_PA(rho) = loss_prob``.

    Solves ``S(rho E[T_ET|1])^(2N) = 1 - loss_prob`` by Brent's method (``p_PA`` is strictly increasing in ``rho``).
    Same assumptions as Lemma 3.

    :param loss_prob: target loss probability in ``(0, 1)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the network load ``rho``.
    """
    n = check_n_agents(n_agents)
    p_arr, scalar = real_in(loss_prob, "loss_prob", 0.0, 1.0, True, True)
    if not scalar:
        raise TypeError("loss_prob must be a real scalar")
    target = (1.0 - float(p_arr)) ** (1.0 / (2 * n))  # S(u) = target
    hi = max(math.log((4.0 / math.pi) / target) / LAMBDA0, 1e-3) + 1e-9
    u = optimize.brentq(lambda v: surv_unit_scalar(v) - target, 1e-9, hi, xtol=1e-15, rtol=1e-15, maxiter=300)
    return float(u) / et_mean_unit(n)


def tt_tdma_cost(rho: ArrayLike) -> FloatOrArray:
    """Normalised cost of TT with TDMA, Theorem 3 (``thm:ttc_tdma``): ``1/(2 rho) + 1`` for ``rho in (0, 1]``.

    Normalisation by ``tau N (N - 1)``; ``rho = tau / T_TT``; ``p_TDMA = 0`` and ``E[d] = tau`` for
    ``T_TT >= tau``. For ``rho > 1`` the slot is shorter than ``tau``, ``p_TDMA = 1`` and the cost is infinite:
    ``numpy.inf`` is returned there.

    :param rho: network load in ``(0, inf)`` (float or array).
    :return: ``J~_TT,TDMA`` (``inf`` where ``rho > 1``).
    """
    arr, scalar = real_in(rho, "rho", 0.0, math.inf, True, True)
    res = np.where(arr <= 1.0, 0.5 / arr + 1.0, np.inf)
    return as_output(res, scalar)


def tt_cost_normalized(rho: ArrayLike, loss_prob: ArrayLike = 0.0) -> FloatOrArray:
    """Theorem 2 (``thm:cost_TT``) normalised by ``tau N (N - 1)`` with ``E[d] = tau`` and a given loss ``p``.

    ``J_TT / (tau N (N-1)) = 1/(2 rho) + p/((1 - p) rho) + 1`` with ``rho = tau / T_TT``; ``loss_prob = 0``
    and ``rho <= 1`` recover Theorem 3. (No TDMA slot condition is applied here.)

    :param rho: network load in ``(0, inf)``.
    :param loss_prob: loss probability in ``[0, 1)`` (broadcast against ``rho``).
    :return: the normalised cost.
    """
    r, s1 = real_in(rho, "rho", 0.0, math.inf, True, True)
    p, s2 = real_in(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    return as_output(0.5 / r + p / ((1.0 - p) * r) + 1.0, s1 and s2)


def et_cost_normalized(rho: ArrayLike, n_agents: int, loss_prob: ArrayLike) -> FloatOrArray:
    """Theorem 4's structure (``thm:etc_pa``) for an arbitrary loss probability (e.g. a Bernoulli channel).

    ``J~_ET = J̄̄_ET(1)/(N (N-1) E[T_ET|1]) / rho + p/((1 - p) rho) + 1``: Lemma 2 (``lem:loss_cost``) with
    loss independent of the event timing, ``E[d] = tau``, normalised by ``tau N (N - 1)``, ``rho = tau/E[T_ET]``.

    :param rho: network load in ``(0, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :param loss_prob: loss probability in ``[0, 1)`` (broadcast against ``rho``).
    :return: the normalised cost.
    """
    n = check_n_agents(n_agents)
    r, s1 = real_in(rho, "rho", 0.0, math.inf, True, True)
    p, s2 = real_in(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    c = et_ideal_cost_normalized(n)
    return as_output(c / r + p / ((1.0 - p) * r) + 1.0, s1 and s2)


def et_aloha_cost(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Normalised cost of ET with pure ALOHA, Theorem 4 (``thm:etc_pa``), for ``rho in (0, inf)``.

    ``J~_ET,PA = J̄̄_ET(1)/(N (N-1) E[T_ET|1]) / rho + p_PA/(1 - p_PA) / rho + 1`` with ``p_PA`` from Lemma 3.
    ``p/(1-p)`` is evaluated as ``1/P(T > tau)^2 - 1`` (no cancellation); it overflows to ``inf`` at extreme
    loads. Inherits Lemma 2's assumption that losses are independent of the inter-event times, which pure ALOHA
    does not satisfy (``docs/theory-notes.md``, "Claims of the paper's text checked against its own formulas").

    :param rho: network load ``tau / E[T_ET]`` in ``(0, inf)`` (float or array).
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised cost.
    """
    n = check_n_agents(n_agents)
    r, scalar = real_in(rho, "rho", 0.0, math.inf, True, True)
    succ = _aloha_success(r, n)
    with np.errstate(divide="ignore", over="ignore"):
        odds = 1.0 / succ - 1.0
    return as_output(et_ideal_cost_normalized(n) / r + odds / r + 1.0, scalar)


def _et_aloha_exact_unit(rho: float, n: int) -> float:
    """:func:`et_aloha_cost_exact` for one ``rho`` (Delta = 1; see there)."""
    mean = et_mean_unit(n)
    tau = rho * mean
    s = surv_unit_scalar(tau)
    p_long = s**n  # P(T >= tau): the gap leaves the packets on both of its sides alone
    if p_long * p_long * rho <= 0.0:  # the last term, (1 - p)/(p^2 rho), overflows
        return math.inf
    edges = sorted({0.0, min(tau, U_SWITCH), tau, *[tau * 2.0**-k for k in range(1, 12)]})
    capped = sum(  # E[min(T, tau)]
        integrate.quad(lambda u: surv_unit_scalar(u) ** n, lo, hi, epsabs=1e-17, epsrel=1e-13, limit=200)[0]
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    )
    gap_short = capped - tau * p_long  # E[T; T < tau]
    piece_short = capped - m2_unit_scalar(tau) * s ** (n - 1)  # E[e_1(T)^2; T < tau] (optional stopping)
    return (et_ideal_cost_normalized(n) / rho
            + 1.0
            + (gap_short + piece_short) / (p_long * tau)
            + (1.0 - p_long) / (p_long * p_long * rho))


def et_aloha_cost_exact(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Normalised cost of ET on pure ALOHA without Lemma 2's independence assumption (exact for the model).

    Theorem 4 (:func:`et_aloha_cost`) charges every loss independently of the timing (Lemma 2). On pure ALOHA a
    packet is lost exactly when the gap before or after its start is shorter than τ, so losses come in runs;
    this formula keeps that. With the gaps ``T_k`` i.i.d. (every start restarts all e; Assumption 4), ``c_k =
    1{T_k >= tau}``, ``p = P(T >= tau) = S(tau)^N``, packet ``j`` is delivered iff ``c_{j-1} c_j = 1``. Agent 1's
    noise piece of gap ``k`` stays in the disagreement from the gap's end until the arrival of the first
    delivered packet started at or after that end; that wait ``D_k`` depends on gap ``k`` only through ``c_k``
    (a two-state chain over the following gaps: ``V_1 = E[T; T < tau]/p + (1 - p) E[T]/p^2``,
    ``V_0 = V_1 + E[T]/p``, ``E[D | c] = V_c + tau``). Sign symmetry removes the cross terms, and renewal–reward
    over the gaps gives (derivation: docs/theory-notes.md, "ET on pure ALOHA, exactly")

    ``J~_ET,PA,exact = J̄̄_ET(1)/(N (N-1) E[T_ET|1]) / rho + 1 + (E[T; T<tau] + E[e_1(T)^2; T<tau])/(p tau)
    + (1 - p)/(p^2 rho)``

    with ``E[e_1(T)^2; T < tau] = E[min(T, tau)] - m2(tau) S(tau)^(N-1)`` (optional stopping of ``e_1^2 - t``
    at ``min(T, tau)``) and ``E[T; T < tau] = E[min(T, tau)] - tau p``; ``E[min(T, tau)] = int_0^tau S^N`` by
    Gauss–Kronrod quadrature. Theorem 4 is the same expression with the third term replaced by
    ``(1 - p)/(p rho)``, i.e. every short gap charged the mean gap E[T]. Assumptions: the model's only
    (continuous trigger, Assumption 4, i.i.d. standard BMs, ``x^T L x`` of the complete graph).

    :param rho: nominal load ``tau / E[T_ET]`` in ``(0, inf)`` (float or array).
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised cost (``inf`` where ``P(T >= tau)`` underflows).
    """
    n = check_n_agents(n_agents)
    arr, scalar = real_in(rho, "rho", 0.0, math.inf, True, True)
    res = np.array([_et_aloha_exact_unit(float(r), n) for r in arr.reshape(-1)]).reshape(arr.shape)
    return as_output(res, scalar)


def et_aloha_tt_crossover_load(n_agents: int) -> float:
    """Smallest load ``rho*`` from which ``J~_ET,PA(rho) >= J~_TT,TDMA(rho)`` (Theorems 3 and 4 compared).

    Both costs share ``+1``; ET is worse iff ``c + p_PA/(1 - p_PA) >= 1/2`` with ``c`` from
    :func:`et_ideal_cost_normalized`, which is monotone in ``rho`` because ``p_PA`` is. Returns ``0.0`` if
    ``c >= 1/2`` (ET worse at every load, Lemma 4 regime). Hence ``p_PA > 1/3`` is sufficient for ET to lose,
    and ``rho* <= aloha_load_for_loss_prob(1/3, N)``. A value above ``1`` would mean TT/TDMA (finite only for
    ``rho <= 1``) is never beaten on its own range.

    :param n_agents: number of agents ``N >= 1``.
    :return: ``rho*``.
    """
    n = check_n_agents(n_agents)
    c = et_ideal_cost_normalized(n)
    if c >= 0.5:
        return 0.0
    # 1/s^2 - 1 = 1/2 - c  <=>  p = 1 - 1/(3/2 - c)
    return aloha_load_for_loss_prob(1.0 - 1.0 / (1.5 - c), n)


def et_aloha_tt_crossover_load_exact(n_agents: int) -> float:
    """Smallest load from which ET's exact cost on pure ALOHA (:func:`et_aloha_cost_exact`) is at least TT/TDMA's
    (Theorem 3, exact): :func:`et_aloha_tt_crossover_load` without Lemma 2's independence assumption.

    The difference exact − Theorem 3 is scanned on a log grid of ρ in [1e-3, 1] for its first sign change, which
    Brent's method then refines. Returns ``0.0`` if ET is already worse at ρ = 1e-3 and ``inf`` if it is better
    up to ρ = 1 (TT/TDMA is not defined beyond).

    :param n_agents: number of agents ``N >= 1``.
    :return: the crossover load.
    """
    n = check_n_agents(n_agents)

    def gap(rho: float) -> float:
        return _et_aloha_exact_unit(rho, n) - (0.5 / rho + 1.0)

    grid = np.geomspace(1e-3, 1.0, 61)
    values = [gap(float(r)) for r in grid]
    if values[0] >= 0.0:
        return 0.0
    for lo, hi, v_lo, v_hi in zip(grid[:-1], grid[1:], values[:-1], values[1:], strict=True):
        if v_lo < 0.0 <= v_hi:
            return float(optimize.brentq(gap, float(lo), float(hi), xtol=1e-12, rtol=1e-12))
    return math.inf


# -------- Lemma 1, Lemma 2, Theorem 2 (unnormalised) ---------------------------------------------------------------
def cost_with_delay(cost_no_delay: ArrayLike, mean_delay: ArrayLike, n_agents: int) -> FloatOrArray:
    """Lemma 1 (``lem:delay_cost``): ``J = J̄ + N (N - 1) E[d]``.

    Assumes i.i.d. inter-event times and delays independent of the states at the sending instant.

    :param cost_no_delay: ``J̄ >= 0``, the cost with all delays set to 0.
    :param mean_delay: ``E[d] >= 0`` of successfully delivered packets.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J`` (float if all inputs are scalars).
    """
    n = check_n_agents(n_agents)
    j, s1 = real_in(cost_no_delay, "cost_no_delay", 0.0, math.inf, False, True)
    d, s2 = real_in(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return as_output(j + n * (n - 1) * d, s1 and s2)


def cost_with_loss_and_delay(cost_ideal: ArrayLike, loss_prob: ArrayLike, mean_interevent: ArrayLike,
                             mean_delay: ArrayLike, n_agents: int) -> FloatOrArray:
    """Lemma 2 (``lem:loss_cost``): ``J = J̄̄ + N (N - 1) (p E[T]/(1 - p) + E[d])``.

    Assumes i.i.d. inter-event times and losses independent of them with probability ``p``.

    :param cost_ideal: ``J̄̄ >= 0``, the cost without loss and delay.
    :param loss_prob: ``p in [0, 1)``.
    :param mean_interevent: ``E[T] > 0``, mean time between transmission attempts.
    :param mean_delay: ``E[d] >= 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J`` (float if all inputs are scalars).
    """
    n = check_n_agents(n_agents)
    j, s1 = real_in(cost_ideal, "cost_ideal", 0.0, math.inf, False, True)
    p, s2 = real_in(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    t, s3 = real_in(mean_interevent, "mean_interevent", 0.0, math.inf, True, True)
    d, s4 = real_in(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return as_output(j + n * (n - 1) * (p * t / (1.0 - p) + d), s1 and s2 and s3 and s4)


def tt_cost(period: ArrayLike, loss_prob: ArrayLike, mean_delay: ArrayLike, n_agents: int) -> FloatOrArray:
    """Theorem 2 (``thm:cost_TT``): ``J_TT = N (N - 1) (T_TT/2 + p T_TT/(1 - p) + E[d])`` (unnormalised).

    :param period: constant inter-event time ``T_TT > 0``.
    :param loss_prob: ``p in [0, 1)``, independent of everything else.
    :param mean_delay: ``E[d] >= 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J_TT`` (float if all inputs are scalars).
    """
    n = check_n_agents(n_agents)
    t, s1 = real_in(period, "period", 0.0, math.inf, True, True)
    p, s2 = real_in(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    d, s3 = real_in(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return as_output(n * (n - 1) * (0.5 * t + p * t / (1.0 - p) + d), s1 and s2 and s3)


def tt_ideal_cost(period: ArrayLike, n_agents: int) -> FloatOrArray:
    """``J̄̄_TT = N (N - 1) T_TT / 2`` (Meister et al. 2022, Theorem 1; used in the proof of Theorem 2).

    :param period: constant inter-event time ``T_TT > 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J̄̄_TT``.
    """
    n = check_n_agents(n_agents)
    t, s = real_in(period, "period", 0.0, math.inf, True, True)
    return as_output(0.5 * n * (n - 1) * t, s)


# -------- Lemma 4: ET vs TT without network effects ----------------------------------------------------------------
def et_tt_ideal_cost_ratio(n_agents: int) -> float:
    """Ratio ``J̄̄_ET / J̄̄_TT(T_TT = E[T_ET])`` without network effects (Lemma 4, ``lem:cost_ET``).

    ``= [N (N-1) I / E[T]] / [N (N-1) E[T] / 2] = 2 I / E[T]^2`` with ``I`` from :func:`et_ideal_state_integral`;
    independent of ``delta``. For ``N = 1`` this is the single-loop ratio ``1/3`` (Åström & Bernhardsson 2002).

    :param n_agents: number of agents ``N >= 1``.
    :return: the ratio (``> 1`` means TT is better at equal average triggering rate).
    """
    return 2.0 * et_ideal_cost_normalized(n_agents)


def et_loses_to_tt_from(max_agents: int = 200) -> int | None:
    """Smallest ``N0`` with ``J̄̄_ET > J̄̄_TT(T_TT = E[T_ET])`` for every ``N in [N0, max_agents]`` (Lemma 4).

    Computed from :func:`et_tt_ideal_cost_ratio` for ``N = 2 .. max_agents`` (not assumed): scans downwards from
    ``max_agents`` while the ratio exceeds 1.

    :param max_agents: upper end of the scanned range, an int ``>= 2``.
    :return: ``N0``, or ``None`` if ``J̄̄_ET <= J̄̄_TT`` at ``N = max_agents``.
    """
    m = check_n_agents(max_agents, "max_agents", 2)
    n0: int | None = None
    for n in range(m, 1, -1):
        if et_tt_ideal_cost_ratio(n) > 1.0:
            n0 = n
        else:
            break
    return n0
