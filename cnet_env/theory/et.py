"""The event-triggered rule without network effects: the law of its inter-event time T_ET and its ideal cost."""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike
from scipy import integrate, optimize

from cnet_env.theory.brownian import LAMBDA0, U_SWITCH, m2_unit_scalar, surv_unit, surv_unit_scalar
from cnet_env.theory.checks import FloatOrArray, as_output, check_delta, check_n_agents, real_in

__all__ = ["et_interevent_survival", "et_interevent_mean", "et_interevent_median", "et_interevent_prob_above_mean",
           "et_ideal_state_integral", "et_ideal_cost", "et_ideal_cost_per_pair", "et_ideal_cost_normalized",
           "trigger_step_grid"]


# -------- ET inter-event time and ideal cost -----------------------------------------------------------------------
def et_interevent_survival(t: ArrayLike, n_agents: int, delta: float = 1.0) -> FloatOrArray:
    """Survival function ``P(T_ET > t) = S(t)^N`` of the ET inter-event time.

    Product step of Lemma 3's proof (``lem:p_PA``): the ``N`` noise processes are independent standard BMs
    restarted at 0 at every event (Assumption 4 broadcasts every event start), so the minimum exit time has
    survival ``S(t)^N`` with ``S`` from :func:`single_survival`.

    :param t: time(s) ``t >= 0``.
    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: ``P(T_ET > t)`` (float for scalar ``t``, ndarray otherwise).
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    arr, scalar = real_in(t, "t", 0.0, math.inf, False, False)
    return as_output(surv_unit(arr / (d * d)) ** n, scalar)


def trigger_step_grid(n_agents: int, delta: float, dt: float) -> np.ndarray:
    """Step ends ``j·dt``, j = 0, 1, …, far enough that ``S(t)^N`` of the last is below ``1e-20``.

    The grid on which the step-grid versions of E[T_ET] and the gap law of the bridge-corrected trigger are sums
    (Lemma 3's series evaluated at step ends). Uses ``S(u) <= (4/pi) exp(-pi^2 u / 8)`` for ``u = t/delta^2 > 0``.

    :param n_agents: N >= 1
    :param delta: threshold ``delta > 0``
    :param dt: decision period ``dt > 0``
    :return: the times, a float array starting at 0
    """
    u_end = (n_agents * math.log(4.0 / math.pi) + 20.0 * math.log(10.0)) / (n_agents * math.pi**2 / 8.0)
    return np.arange(int(math.ceil(u_end * delta * delta / dt)) + 2) * dt


def _t_end_unit(n: int) -> float:
    """Truncation point (Delta = 1) beyond which ``int S^N`` (and ``int m2 S^{N-1}``) is below ``1e-20``.

    For ``u > 0`` the eigen series of ``S`` alternates with decreasing terms, so ``S(u) <= (4/pi) exp(-lambda_0 u)``;
    also ``m2(u) <= S(u)``. Hence ``int_U^inf S^N du <= (4/pi)^N exp(-N lambda_0 U)/(N lambda_0)``.
    """
    return (n * math.log(4.0 / math.pi) - math.log(n * LAMBDA0) + 20.0 * math.log(10.0)) / (n * LAMBDA0)


def _quad_unit(f: Callable[[float], float], n: int) -> float:
    """Integrate a scalar integrand over ``[0, inf)`` (Delta = 1) by adaptive Gauss-Kronrod on panels."""
    t_end = _t_end_unit(n)
    # geometric panel edges concentrate nodes where S^N falls off (around u ~ 1/(2 log N) for large N)
    edges = sorted({0.0, U_SWITCH, *[t_end * 2.0**-k for k in range(12)]})
    edges = [e for e in edges if e <= t_end]
    total = 0.0
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        val, _err = integrate.quad(f, lo, hi, epsabs=1e-17, epsrel=1e-13, limit=200)
        total += val
    return total


@functools.cache
def et_mean_unit(n: int) -> float:
    return _quad_unit(lambda u: surv_unit_scalar(u) ** n, n)


@functools.cache
def _et_state_integral_unit(n: int) -> float:
    if n == 1:
        return _quad_unit(m2_unit_scalar, n)
    return _quad_unit(lambda u: m2_unit_scalar(u) * surv_unit_scalar(u) ** (n - 1), n)


def et_interevent_mean(n_agents: int, delta: float = 1.0) -> float:
    """Expected ET inter-event time ``E[T_ET] = int_0^inf S(t)^N dt = delta^2 E[T_ET | delta = 1]``.

    The paper takes ``E[T_ET | Delta = 1]`` from simulations (Section 5, Fact 3 of Meister et al. 2022 for the
    ``delta^2`` scaling); here it is computed from the survival series of Lemma 3's proof by adaptive
    Gauss-Kronrod quadrature on geometric panels (relative tolerance 1e-13, tail beyond the last panel bounded by
    1e-20 via ``S(t) <= (4/pi) exp(-pi^2 t/(8 delta^2))``). Cached per ``N`` for ``delta = 1``.
    For ``N = 1``, ``E[T] = delta^2`` (Wald's identity).

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: ``E[T_ET]``.
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    return d * d * et_mean_unit(n)


def et_interevent_median(n_agents: int, delta: float = 1.0) -> float:
    """Median of the ET inter-event time: the ``t`` with ``P(T_ET > t) = S(t)^N = 1/2``.

    Used to check the paper's statement after Theorem 4 that ``P(T_ET > E[T_ET]) = 1/2`` "by definition of the
    expected value" (that is the defining property of the median, not of the mean). Root of the monotone survival
    function by Brent's method, bracketed by ``S(u) <= (4/pi) exp(-pi^2 u/8)``.

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: the median of ``T_ET``.
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    target = 0.5 ** (1.0 / n)
    hi = math.log((4.0 / math.pi) / target) / LAMBDA0 + 1e-12
    root = optimize.brentq(lambda u: surv_unit_scalar(u) - target, 1e-6, hi, xtol=1e-15, rtol=1e-15, maxiter=200)
    return d * d * float(root)


def et_interevent_prob_above_mean(n_agents: int) -> float:
    """``P(T_ET > E[T_ET]) = S(E[T_ET])^N`` (independent of ``delta`` by Brownian scaling).

    This is ``sqrt(1 - p_PA(rho = 1))`` from Lemma 3; the paper states it equals ``1/2``.

    :param n_agents: number of agents ``N >= 1``.
    :return: the probability.
    """
    n = check_n_agents(n_agents)
    return surv_unit_scalar(et_mean_unit(n)) ** n


def et_ideal_state_integral(n_agents: int, delta: float = 1.0) -> float:
    """Per-agent ``E[int_0^{T_ET} x_i(t)^2 dt]`` between two events without network effects.

    ``E[int_0^T x_i^2 dt] = int_0^inf E[x_i(t)^2 1{T > t}] dt = int_0^inf m2(t) S(t)^{N-1} dt``, since ``T > t``
    means every agent survived and the agents are independent (Fact 1 setting of the paper, no loss, no delay).
    ``m2`` from :func:`single_killed_second_moment`. Scaling: ``delta^4 * value(delta = 1)``; cached per ``N``.
    For ``N = 1``, ``int m2 = delta^4/6`` (Åström & Bernhardsson 2002).

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: the integral.
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    return d**4 * _et_state_integral_unit(n)


def et_ideal_cost(n_agents: int, delta: float = 1.0) -> float:
    """Cost ``J̄̄_ET`` of ET consensus without network effects (no loss, no delay; ``tau -> 0``).

    By Fact 1 (``fact:0T``), ``J̄̄_ET = E[int_0^T x^T L x dt] / E[T]`` with ``x^T L x = sum_{i<j} (x_i - x_j)^2``.
    The cross terms ``E[x_i x_j 1{T > t}] = E[x_i 1{T_i > t}] E[x_j 1{T_j > t}] prod_k S = 0`` vanish (the killed
    density is even), so ``J̄̄_ET = N (N - 1) int m2 S^{N-1} dt / E[T]``. The paper takes ``J̄̄_ET(Delta = 1)`` from
    simulations; scaling ``J̄̄_ET(delta) = delta^2 J̄̄_ET(1)`` (Meister et al. 2022, Fact 3). ``0`` for ``N = 1``.

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: ``J̄̄_ET``.
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    return n * (n - 1) * d * d * _et_state_integral_unit(n) / et_mean_unit(n)


def et_ideal_cost_per_pair(n_agents: int, delta: float = 1.0) -> float:
    """``J̄̄_ET / (N (N - 1)) = E[int_0^T x_i^2 dt] / E[T]``, defined also for ``N = 1`` (then ``delta^2/6``).

    Same assumptions and derivation as :func:`et_ideal_cost` (Fact 1, ``fact:0T``; no loss, no delay). This is
    the quantity the paper takes from simulations as ``J̄̄_ET(Delta = 1)/(N (N - 1))`` (Section 5).

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: the per-(ordered-)pair ideal cost.
    """
    n = check_n_agents(n_agents)
    d = check_delta(delta)
    return d * d * _et_state_integral_unit(n) / et_mean_unit(n)


def et_ideal_cost_normalized(n_agents: int) -> float:
    """First coefficient of Theorem 4 (``thm:etc_pa``): ``J̄̄_ET(1) / (N (N - 1) E[T_ET | Delta = 1])``.

    Equals ``int m2 S^{N-1} dt / E[T]^2`` at ``delta = 1`` (independent of ``delta``); so the ideal normalised ET
    cost is this value times ``1/rho``. For ``N = 1`` the formal value ``1/6`` is returned.

    :param n_agents: number of agents ``N >= 1``.
    :return: the coefficient.
    """
    n = check_n_agents(n_agents)
    return _et_state_integral_unit(n) / et_mean_unit(n) ** 2
