"""Closed-form and numerically exact theory for TT vs. ET consensus over a shared network.

This module implements the analytic side of Meister, Dürr, Allgöwer, *"Shared Network Effects in Time- versus
Event-Triggered Consensus of a Single-Integrator Multi-Agent System"* (``paper/shared_network_effects_tt_vs_et.tex``)
and of the product definition ``MODEL.md``. Everything here is deterministic numerics (series, special functions,
adaptive quadrature, root finding); there is no Monte Carlo anywhere in this module.

Setting (MODEL.md, "Agents" and "The two baselines"):

* ``N`` agents, ``dx_i = u_i dt + dv_i`` with independent standard Brownian motions ``v_i`` (variance rate 1).
* Event-triggered (ET) rule ``|x_i(t) - x_i(t_k)| >= Delta``: between events the agents' noise increments are
  independent Brownian motions started at 0, so the inter-event time is
  ``T_ET = min_i inf{t > 0 : |v_i(t)| = Delta}``.
* Time-triggered (TT) rule: constant inter-event time ``T_TT``.
* Network load ``rho = tau / E[T]`` and normalisation of costs by ``tau * N * (N - 1)``.
* ``x^T L x`` with ``L = N I - 1 1^T``, i.e. ``x^T L x = sum_{i<j} (x_i - x_j)^2``.

Numbering of results: this module uses the numbering of ``MODEL.md`` (Lemma 1: delay, Lemma 2: loss, Theorem 2: TT
cost, Lemma 3: pure-ALOHA loss probability, Theorem 3: TT/TDMA, Theorem 4: ET/pure ALOHA, Lemma 4: ET vs. TT
without network effects); the LaTeX labels are given as well (``lem:delay_cost``, ``lem:loss_cost``,
``thm:cost_TT``, ``lem:p_PA``, ``thm:ttc_tdma``, ``thm:etc_pa``, ``lem:cost_ET``).

Scalar/array convention: functions documented as vectorised return a Python ``float`` for scalar input and a
``numpy.ndarray`` for array input. Invalid values raise ``ValueError`` naming the parameter and its allowed range;
non-numeric input raises ``TypeError``.
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import Any, Callable, Optional, Union

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import integrate, optimize, special

__all__ = [
    "single_survival",
    "single_exit_density",
    "single_killed_second_moment",
    "et_interevent_survival",
    "et_interevent_mean",
    "et_interevent_median",
    "et_interevent_prob_above_mean",
    "et_ideal_state_integral",
    "et_ideal_cost",
    "et_ideal_cost_per_pair",
    "et_ideal_cost_normalized",
    "aloha_loss_prob",
    "aloha_load_for_loss_prob",
    "tt_tdma_cost",
    "tt_cost_normalized",
    "et_cost_normalized",
    "et_aloha_cost",
    "et_aloha_cost_exact",
    "et_aloha_tt_crossover_load_exact",
    "et_aloha_tt_crossover_load",
    "cost_with_delay",
    "cost_with_loss_and_delay",
    "tt_cost",
    "tt_ideal_cost",
    "et_tt_ideal_cost_ratio",
    "et_loses_to_tt_from",
    "bridge_exit_prob",
]

FloatOrArray = Union[float, NDArray[np.float64]]

#: Switch point in ``u = t / Delta^2`` between the image (small-time) and eigenfunction (large-time) series.
#: At ``u = 1/2`` the first omitted image term is below ``erfc(13/1) ~ 1e-75`` and the first omitted eigen term
#: below ``exp(-(2*12+1)^2 pi^2 / 16) ~ 1e-167``; both series are accurate to rounding (~1e-16) there.
_U_SWITCH = 0.5
#: Number of image terms ``k = 0..K-1`` (survival, density) resp. ``k = 0..K-1`` mirror pairs (second moment).
_N_IMAGE = 7
#: Number of eigenfunction terms ``n = 0..M-1``.
_N_EIGEN = 12

_LAMBDA0 = math.pi**2 / 8.0  # principal eigenvalue of -1/2 d^2/dx^2 on (-1, 1) with Dirichlet conditions
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------------------------
# validation helpers
# ----------------------------------------------------------------------------------------------------------------
def _as_real_array(x: Any, name: str) -> tuple[NDArray[np.float64], bool]:
    """Convert ``x`` to a float array; raise ``TypeError`` if it is not real-numeric.

    :param x: a real number or array-like of real numbers (``bool`` is rejected).
    :param name: the parameter name used in error messages.
    :return: ``(array, is_scalar)``.
    """
    if isinstance(x, (bool, np.bool_)):
        raise TypeError(f"{name} must be a real number or an array of real numbers, got bool")
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a real number or an array of real numbers, got {type(x).__name__}")
    try:
        arr = np.asarray(x)
    except Exception as exc:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name} must be a real number or an array of real numbers, got {type(x).__name__}") from exc
    kind = arr.dtype.kind
    if kind in "iuf":
        return arr.astype(np.float64, copy=False), arr.ndim == 0
    if kind == "O":
        flat = arr.ravel()
        if all(isinstance(v, numbers.Real) and not isinstance(v, (bool, np.bool_)) for v in flat):
            return arr.astype(np.float64), arr.ndim == 0
    raise TypeError(
        f"{name} must be a real number or an array of real numbers, got {type(x).__name__} with dtype {arr.dtype}"
    )


def _check_interval(
    arr: NDArray[np.float64],
    name: str,
    low: float,
    high: float,
    low_open: bool,
    high_open: bool,
) -> None:
    """Raise ``ValueError`` unless every entry of ``arr`` lies in the given interval (NaN always fails).

    :param arr: values to check.
    :param name: parameter name for the message.
    :param low: lower end.
    :param high: upper end.
    :param low_open: whether the lower end is excluded.
    :param high_open: whether the upper end is excluded.
    """
    ok_low = arr > low if low_open else arr >= low
    ok_high = arr < high if high_open else arr <= high
    ok = ok_low & ok_high
    if not np.all(ok):
        bad = arr[~ok] if arr.ndim else arr
        first = float(np.ravel(bad)[0])
        lo_b = "(" if low_open else "["
        hi_b = ")" if high_open else "]"
        lo_s = "-inf" if low == -math.inf else f"{low:g}"
        hi_s = "inf" if high == math.inf else f"{high:g}"
        raise ValueError(f"{name} must be in {lo_b}{lo_s}, {hi_s}{hi_b}, got {first!r}")


def _real(
    x: Any,
    name: str,
    low: float = -math.inf,
    high: float = math.inf,
    low_open: bool = True,
    high_open: bool = True,
) -> tuple[NDArray[np.float64], bool]:
    """Convert and range-check a real (array) argument.

    :param x: the argument.
    :param name: its name.
    :param low: lower end of the allowed interval.
    :param high: upper end of the allowed interval.
    :param low_open: whether ``low`` is excluded.
    :param high_open: whether ``high`` is excluded.
    :return: ``(array, is_scalar)``.
    """
    arr, scalar = _as_real_array(x, name)
    _check_interval(arr, name, low, high, low_open, high_open)
    return arr, scalar


def _delta(delta: Any) -> float:
    """Validate the threshold ``delta`` (a real scalar in ``(0, inf)``).

    :param delta: the ET threshold ``Delta``.
    :return: ``delta`` as a float.
    """
    arr, scalar = _real(delta, "delta", 0.0, math.inf, True, True)
    if not scalar:
        raise TypeError(f"delta must be a real scalar, got an array of shape {arr.shape}")
    return float(arr)


def _n_agents(n: Any, name: str = "n_agents", minimum: int = 1) -> int:
    """Validate a number of agents: an ``int`` (or numpy integer, not ``bool``) ``>= minimum``.

    :param n: the value.
    :param name: parameter name for messages.
    :param minimum: smallest allowed value.
    :return: ``n`` as a Python int.
    """
    if isinstance(n, (bool, np.bool_)) or not isinstance(n, (int, np.integer)):
        raise TypeError(f"{name} must be an int >= {minimum}, got {type(n).__name__}")
    if n < minimum:
        raise ValueError(f"{name} must be an int >= {minimum}, got {int(n)}")
    return int(n)


def _out(res: NDArray[np.float64], scalar: bool) -> FloatOrArray:
    """Return a float for scalar input, an array otherwise."""
    if scalar:
        return float(np.asarray(res).reshape(()))
    return np.asarray(res, dtype=np.float64)


# ----------------------------------------------------------------------------------------------------------------
# single Brownian motion in (-Delta, Delta): vectorised series in u = t / Delta^2 (Delta = 1)
# ----------------------------------------------------------------------------------------------------------------
_N_EIG_IDX = np.arange(_N_EIGEN, dtype=np.float64)
_K_EIG = 2.0 * _N_EIG_IDX + 1.0  # 2n+1
_SIGN_EIG = (-1.0) ** _N_EIG_IDX
_LAM_EIG = _K_EIG**2 * math.pi**2 / 8.0  # eigenvalues (Delta = 1)
_C_SURV = 4.0 / math.pi * _SIGN_EIG / _K_EIG  # survival coefficients
_C_DENS = math.pi / 2.0 * _SIGN_EIG * _K_EIG  # exit-density coefficients (-dS/du)
_C_M2 = _SIGN_EIG * (4.0 / (_K_EIG * math.pi) - 32.0 / (_K_EIG**3 * math.pi**3))  # second-moment coefficients

_K_IMG = np.arange(_N_IMAGE, dtype=np.float64)
_SIGN_IMG = (-1.0) ** _K_IMG


def _eigen_sum(coef: NDArray[np.float64], u: NDArray[np.float64]) -> NDArray[np.float64]:
    """``sum_n coef_n exp(-lambda_n u)`` for an array ``u`` (any shape)."""
    return np.tensordot(coef, np.exp(-np.multiply.outer(_LAM_EIG, u)), axes=(0, 0))


def _surv_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Survival of a BM from 0 in (-1, 1) up to time ``u >= 0`` (vectorised)."""
    u = np.asarray(u, dtype=np.float64)
    out = np.empty_like(u)
    small = u <= _U_SWITCH
    if np.any(small):
        us = u[small]
        with np.errstate(divide="ignore"):
            z = np.multiply.outer(2.0 * _K_IMG + 1.0, _INV_SQRT2 / np.sqrt(us))  # (2k+1)/sqrt(2u)
        out[small] = 1.0 - 2.0 * np.tensordot(_SIGN_IMG, special.erfc(z), axes=(0, 0))
    large = ~small
    if np.any(large):
        out[large] = _eigen_sum(_C_SURV, u[large])
    return np.clip(out, 0.0, 1.0)


def _dens_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Exit-time density ``-dS/du`` of a BM from 0 in (-1, 1) (vectorised)."""
    u = np.asarray(u, dtype=np.float64)
    out = np.zeros_like(u)
    small = (u <= _U_SWITCH) & (u > 0.0)
    if np.any(small):
        us = u[small]
        c = 2.0 * _K_IMG + 1.0
        expo = np.exp(-np.multiply.outer(c**2, 0.5 / us))
        out[small] = 2.0 * _INV_SQRT2PI * us**-1.5 * np.tensordot(_SIGN_IMG * c, expo, axes=(0, 0))
    large = u > _U_SWITCH
    if np.any(large):
        out[large] = _eigen_sum(_C_DENS, u[large])
    return np.maximum(out, 0.0)


def _m2_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """``E[x(u)^2 ; no exit by u]`` for a BM from 0 killed outside (-1, 1) (vectorised)."""
    u = np.asarray(u, dtype=np.float64)
    out = np.zeros_like(u)
    small = (u <= _U_SWITCH) & (u > 0.0)
    if np.any(small):
        us = u[small]
        s = np.sqrt(us)
        # k = 0 image: int_{-1}^{1} x^2 phi_s(x) dx = t * erf(1/(s sqrt2)) - 2 s phi(1/s)
        total = us * special.erf(_INV_SQRT2 / s) - 2.0 * s * _INV_SQRT2PI * np.exp(-0.5 / us)
        for k in range(1, _N_IMAGE):
            mu = 2.0 * k
            alpha = -(2.0 * k + 1.0) / s  # (-1 - mu)/s
            beta = -(2.0 * k - 1.0) / s  # (1 - mu)/s
            mass = 0.5 * (special.erfc(-beta * _INV_SQRT2) - special.erfc(-alpha * _INV_SQRT2))
            phi_a = _INV_SQRT2PI * np.exp(-0.5 * alpha**2)
            phi_b = _INV_SQRT2PI * np.exp(-0.5 * beta**2)
            mk = (mu**2 + us) * mass + 2.0 * mu * s * (phi_a - phi_b) + us * (alpha * phi_a - beta * phi_b)
            total = total + 2.0 * (-1.0) ** k * mk
        out[small] = total
    large = u > _U_SWITCH
    if np.any(large):
        out[large] = _eigen_sum(_C_M2, u[large])
    return np.maximum(out, 0.0)


# Scalar (pure-math) versions of the same series for the quadratures: an order of magnitude faster per call
# than the numpy versions for scalar arguments. Tests check that they agree with the vectorised ones.
_C_SURV_L = [float(c) for c in _C_SURV]
_C_M2_L = [float(c) for c in _C_M2]
_LAM_L = [float(v) for v in _LAM_EIG]


def _surv_unit_scalar(u: float) -> float:
    if u <= _U_SWITCH:
        if u <= 0.0:
            return 1.0
        z = _INV_SQRT2 / math.sqrt(u)
        acc = 0.0
        for k in range(_N_IMAGE):
            term = math.erfc((2 * k + 1) * z)
            if term == 0.0:
                break
            acc += term if k % 2 == 0 else -term
        return min(1.0, max(0.0, 1.0 - 2.0 * acc))
    acc = 0.0
    for c, lam in zip(_C_SURV_L, _LAM_L):
        e = math.exp(-lam * u)
        if e == 0.0:
            break
        acc += c * e
    return min(1.0, max(0.0, acc))


def _m2_unit_scalar(u: float) -> float:
    if u <= _U_SWITCH:
        if u <= 0.0:
            return 0.0
        s = math.sqrt(u)
        total = u * math.erf(_INV_SQRT2 / s) - 2.0 * s * _INV_SQRT2PI * math.exp(-0.5 / u)
        for k in range(1, _N_IMAGE):
            mu = 2.0 * k
            alpha = -(2.0 * k + 1.0) / s
            beta = -(2.0 * k - 1.0) / s
            mass = 0.5 * (math.erfc(-beta * _INV_SQRT2) - math.erfc(-alpha * _INV_SQRT2))
            if mass == 0.0:
                break
            phi_a = _INV_SQRT2PI * math.exp(-0.5 * alpha * alpha)
            phi_b = _INV_SQRT2PI * math.exp(-0.5 * beta * beta)
            mk = (mu * mu + u) * mass + 2.0 * mu * s * (phi_a - phi_b) + u * (alpha * phi_a - beta * phi_b)
            total += 2.0 * mk if k % 2 == 0 else -2.0 * mk
        return max(0.0, total)
    acc = 0.0
    for c, lam in zip(_C_M2_L, _LAM_L):
        e = math.exp(-lam * u)
        if e == 0.0:
            break
        acc += c * e
    return max(0.0, acc)


def single_survival(t: ArrayLike, delta: float = 1.0) -> FloatOrArray:
    """Survival function of the exit time of one standard Brownian motion from ``(-delta, delta)``.

    Implements the series in the proof of Lemma 3 (``lem:p_PA``; Mörters & Peres 2010, (7.15) with
    ``a = 2 delta`` and start ``v_0 = delta``):

    ``S(t) = P(|B_s| < delta for all s in [0, t]) = (4/pi) sum_{n>=0} (-1)^n/(2n+1) exp(-(2n+1)^2 pi^2 t/(8 delta^2))``.

    This eigenfunction series converges slowly for small ``t``; for ``u = t/delta^2 <= 1/2`` the image
    (reflection-principle) series ``S(t) = 1 - 2 sum_{k>=0} (-1)^k erfc((2k+1) delta / sqrt(2t))`` is used instead.
    Both are exact; at the switch point both are accurate to rounding (~1e-16, first omitted terms < 1e-70).
    Assumptions: standard BM (variance rate 1), started at 0, ``S(0) = 1``, ``S(inf) = 0``.

    :param t: time(s) ``t >= 0`` (float or array; ``inf`` allowed).
    :param delta: half-width ``delta > 0`` of the interval (the ET threshold).
    :return: ``S(t)`` (float for scalar ``t``, ndarray otherwise).
    """
    d = _delta(delta)
    arr, scalar = _real(t, "t", 0.0, math.inf, False, False)
    return _out(_surv_unit(arr / (d * d)), scalar)


def single_exit_density(t: ArrayLike, delta: float = 1.0) -> FloatOrArray:
    """Density ``f(t) = -dS/dt`` of the exit time of one standard BM (from 0) from ``(-delta, delta)``.

    Term-wise derivative of the series of :func:`single_survival` (proof of Lemma 3, ``lem:p_PA``):
    ``f(t) = (pi/(2 delta^2)) sum_n (-1)^n (2n+1) exp(-(2n+1)^2 pi^2 t/(8 delta^2))`` for
    ``t/delta^2 > 1/2``, and the image form
    ``f(t) = 2 sum_k (-1)^k (2k+1) delta / (sqrt(2 pi) t^{3/2}) exp(-(2k+1)^2 delta^2/(2t))`` otherwise.

    :param t: time(s) ``t >= 0``.
    :param delta: half-width ``delta > 0``.
    :return: the density (float for scalar ``t``, ndarray otherwise); ``f(0) = 0``.
    """
    d = _delta(delta)
    arr, scalar = _real(t, "t", 0.0, math.inf, False, False)
    return _out(_dens_unit(arr / (d * d)) / (d * d), scalar)


def single_killed_second_moment(t: ArrayLike, delta: float = 1.0) -> FloatOrArray:
    """Second moment ``m2(t) = E[x(t)^2 ; no exit from (-delta, delta) by t]`` of a killed standard BM from 0.

    Eigen-expansion of the killed (Dirichlet) transition density, the same expansion that gives the series of
    Lemma 3's proof: ``p(t, x) = (1/delta) sum_n cos((2n+1) pi x/(2 delta)) exp(-lambda_n t)`` with
    ``lambda_n = (2n+1)^2 pi^2/(8 delta^2)``. Integrating ``x^2`` against each eigenfunction in closed form,
    ``int x^2 cos(a x) dx over (-delta, delta) = 2 (-1)^n (delta^2/a - 2/a^3)`` with ``a = (2n+1) pi/(2 delta)``,
    gives

    ``m2(t) = delta^2 sum_n (-1)^n [4/((2n+1) pi) - 32/((2n+1)^3 pi^3)] exp(-lambda_n t)``  (used for
    ``t/delta^2 > 1/2``).

    For ``t/delta^2 <= 1/2`` the method of images is used: ``p(t, x) = sum_k (-1)^k phi_t(x - 2 k delta)``, and each
    image contributes a Gaussian truncated second moment in closed form (erfc and Gaussian-density terms), so
    ``m2(t) = t - O(exp(-delta^2/(2t)))``. Equivalent identity (Itô/Dynkin, used in the tests):
    ``m2(t) = int_0^t S(s) ds - delta^2 (1 - S(t))``.

    :param t: time(s) ``t >= 0``.
    :param delta: half-width ``delta > 0``.
    :return: ``m2(t)`` (float for scalar ``t``, ndarray otherwise); ``m2(0) = 0``.
    """
    d = _delta(delta)
    arr, scalar = _real(t, "t", 0.0, math.inf, False, False)
    return _out(d * d * _m2_unit(arr / (d * d)), scalar)


# ----------------------------------------------------------------------------------------------------------------
# ET inter-event time and ideal cost
# ----------------------------------------------------------------------------------------------------------------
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
    n = _n_agents(n_agents)
    d = _delta(delta)
    arr, scalar = _real(t, "t", 0.0, math.inf, False, False)
    return _out(_surv_unit(arr / (d * d)) ** n, scalar)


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
    return (n * math.log(4.0 / math.pi) - math.log(n * _LAMBDA0) + 20.0 * math.log(10.0)) / (n * _LAMBDA0)


def _quad_unit(f: Callable[[float], float], n: int) -> float:
    """Integrate a scalar integrand over ``[0, inf)`` (Delta = 1) by adaptive Gauss-Kronrod on panels."""
    t_end = _t_end_unit(n)
    # geometric panel edges concentrate nodes where S^N falls off (around u ~ 1/(2 log N) for large N)
    edges = sorted({0.0, _U_SWITCH, *[t_end * 2.0**-k for k in range(12)]})
    edges = [e for e in edges if e <= t_end]
    total = 0.0
    for lo, hi in zip(edges[:-1], edges[1:]):
        val, _err = integrate.quad(f, lo, hi, epsabs=1e-17, epsrel=1e-13, limit=200)
        total += val
    return total


@functools.lru_cache(maxsize=None)
def _et_mean_unit(n: int) -> float:
    return _quad_unit(lambda u: _surv_unit_scalar(u) ** n, n)


@functools.lru_cache(maxsize=None)
def _et_state_integral_unit(n: int) -> float:
    if n == 1:
        return _quad_unit(_m2_unit_scalar, n)
    return _quad_unit(lambda u: _m2_unit_scalar(u) * _surv_unit_scalar(u) ** (n - 1), n)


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
    n = _n_agents(n_agents)
    d = _delta(delta)
    return d * d * _et_mean_unit(n)


def et_interevent_median(n_agents: int, delta: float = 1.0) -> float:
    """Median of the ET inter-event time: the ``t`` with ``P(T_ET > t) = S(t)^N = 1/2``.

    Used to check the paper's statement after Theorem 4 that ``P(T_ET > E[T_ET]) = 1/2`` "by definition of the
    expected value" (that is the defining property of the median, not of the mean). Root of the monotone survival
    function by Brent's method, bracketed by ``S(u) <= (4/pi) exp(-pi^2 u/8)``.

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: the median of ``T_ET``.
    """
    n = _n_agents(n_agents)
    d = _delta(delta)
    target = 0.5 ** (1.0 / n)
    hi = math.log((4.0 / math.pi) / target) / _LAMBDA0 + 1e-12
    root = optimize.brentq(lambda u: _surv_unit_scalar(u) - target, 1e-6, hi, xtol=1e-15, rtol=1e-15, maxiter=200)
    return d * d * float(root)


def et_interevent_prob_above_mean(n_agents: int) -> float:
    """``P(T_ET > E[T_ET]) = S(E[T_ET])^N`` (independent of ``delta`` by Brownian scaling).

    This is ``sqrt(1 - p_PA(rho = 1))`` from Lemma 3; the paper states it equals ``1/2``.

    :param n_agents: number of agents ``N >= 1``.
    :return: the probability.
    """
    n = _n_agents(n_agents)
    return _surv_unit_scalar(_et_mean_unit(n)) ** n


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
    n = _n_agents(n_agents)
    d = _delta(delta)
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
    n = _n_agents(n_agents)
    d = _delta(delta)
    return n * (n - 1) * d * d * _et_state_integral_unit(n) / _et_mean_unit(n)


def et_ideal_cost_per_pair(n_agents: int, delta: float = 1.0) -> float:
    """``J̄̄_ET / (N (N - 1)) = E[int_0^T x_i^2 dt] / E[T]``, defined also for ``N = 1`` (then ``delta^2/6``).

    Same assumptions and derivation as :func:`et_ideal_cost` (Fact 1, ``fact:0T``; no loss, no delay). This is
    the quantity the paper takes from simulations as ``J̄̄_ET(Delta = 1)/(N (N - 1))`` (Section 5).

    :param n_agents: number of agents ``N >= 1``.
    :param delta: ET threshold ``delta > 0``.
    :return: the per-(ordered-)pair ideal cost.
    """
    n = _n_agents(n_agents)
    d = _delta(delta)
    return d * d * _et_state_integral_unit(n) / _et_mean_unit(n)


def et_ideal_cost_normalized(n_agents: int) -> float:
    """First coefficient of Theorem 4 (``thm:etc_pa``): ``J̄̄_ET(1) / (N (N - 1) E[T_ET | Delta = 1])``.

    Equals ``int m2 S^{N-1} dt / E[T]^2`` at ``delta = 1`` (independent of ``delta``); so the ideal normalised ET
    cost is this value times ``1/rho``. For ``N = 1`` the formal value ``1/6`` is returned.

    :param n_agents: number of agents ``N >= 1``.
    :return: the coefficient.
    """
    n = _n_agents(n_agents)
    return _et_state_integral_unit(n) / _et_mean_unit(n) ** 2


# ----------------------------------------------------------------------------------------------------------------
# MAC: pure ALOHA (Lemma 3) and TDMA (Theorem 3); normalised costs (Theorems 3 and 4)
# ----------------------------------------------------------------------------------------------------------------
def _aloha_success(rho: NDArray[np.float64], n: int) -> NDArray[np.float64]:
    """``P(T_ET > tau)^2`` with ``tau = rho E[T_ET|Delta=1]`` (Delta = 1 wlog)."""
    return _surv_unit(rho * _et_mean_unit(n)) ** (2 * n)


def aloha_loss_prob(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Packet loss probability of ET under pure ALOHA, Lemma 3 (``lem:p_PA``).

    ``p_PA = 1 - P(T_ET > tau)^2`` with ``P(T_ET > tau) = S(tau)^N`` and ``tau = rho E[T_ET | Delta = 1]``
    (``Delta = 1`` without loss of generality, Brownian scaling). Assumptions of the lemma: i.i.d. inter-event
    times (Assumption 4), a packet is lost iff the previous or the next event starts less than ``tau`` away.

    :param rho: network load ``rho = tau / E[T_ET]`` in ``(0, inf)`` (float or array).
    :param n_agents: number of agents ``N >= 1``.
    :return: ``p_PA`` in ``[0, 1]`` (float for scalar ``rho``, ndarray otherwise).
    """
    n = _n_agents(n_agents)
    arr, scalar = _real(rho, "rho", 0.0, math.inf, True, True)
    return _out(1.0 - _aloha_success(arr, n), scalar)


def aloha_load_for_loss_prob(loss_prob: float, n_agents: int) -> float:
    """Inverse of :func:`aloha_loss_prob` (Lemma 3, ``lem:p_PA``) in ``rho``: the load with ``p_PA(rho) = loss_prob``.

    Solves ``S(rho E[T_ET|1])^(2N) = 1 - loss_prob`` by Brent's method (``p_PA`` is strictly increasing in ``rho``).
    Same assumptions as Lemma 3.

    :param loss_prob: target loss probability in ``(0, 1)``.
    :param n_agents: number of agents ``N >= 1``.
    :return: the network load ``rho``.
    """
    n = _n_agents(n_agents)
    p_arr, scalar = _real(loss_prob, "loss_prob", 0.0, 1.0, True, True)
    if not scalar:
        raise TypeError("loss_prob must be a real scalar")
    target = (1.0 - float(p_arr)) ** (1.0 / (2 * n))  # S(u) = target
    hi = max(math.log((4.0 / math.pi) / target) / _LAMBDA0, 1e-3) + 1e-9
    u = optimize.brentq(lambda v: _surv_unit_scalar(v) - target, 1e-9, hi, xtol=1e-15, rtol=1e-15, maxiter=300)
    return float(u) / _et_mean_unit(n)


def tt_tdma_cost(rho: ArrayLike) -> FloatOrArray:
    """Normalised cost of TT with TDMA, Theorem 3 (``thm:ttc_tdma``): ``1/(2 rho) + 1`` for ``rho in (0, 1]``.

    Normalisation by ``tau N (N - 1)``; ``rho = tau / T_TT``; ``p_TDMA = 0`` and ``E[d] = tau`` for
    ``T_TT >= tau``. For ``rho > 1`` the slot is shorter than ``tau``, ``p_TDMA = 1`` and the cost is infinite:
    ``numpy.inf`` is returned there.

    :param rho: network load in ``(0, inf)`` (float or array).
    :return: ``J~_TT,TDMA`` (``inf`` where ``rho > 1``).
    """
    arr, scalar = _real(rho, "rho", 0.0, math.inf, True, True)
    res = np.where(arr <= 1.0, 0.5 / arr + 1.0, np.inf)
    return _out(res, scalar)


def tt_cost_normalized(rho: ArrayLike, loss_prob: ArrayLike = 0.0) -> FloatOrArray:
    """Theorem 2 (``thm:cost_TT``) normalised by ``tau N (N - 1)`` with ``E[d] = tau`` and a given loss ``p``.

    ``J_TT / (tau N (N-1)) = 1/(2 rho) + p/((1 - p) rho) + 1`` with ``rho = tau / T_TT``; ``loss_prob = 0``
    and ``rho <= 1`` recover Theorem 3. (No TDMA slot condition is applied here.)

    :param rho: network load in ``(0, inf)``.
    :param loss_prob: loss probability in ``[0, 1)`` (broadcast against ``rho``).
    :return: the normalised cost.
    """
    r, s1 = _real(rho, "rho", 0.0, math.inf, True, True)
    p, s2 = _real(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    return _out(0.5 / r + p / ((1.0 - p) * r) + 1.0, s1 and s2)


def et_cost_normalized(rho: ArrayLike, n_agents: int, loss_prob: ArrayLike) -> FloatOrArray:
    """Theorem 4's structure (``thm:etc_pa``) for an arbitrary loss probability (e.g. a Bernoulli channel).

    ``J~_ET = J̄̄_ET(1)/(N (N-1) E[T_ET|1]) / rho + p/((1 - p) rho) + 1``: Lemma 2 (``lem:loss_cost``) with
    loss independent of the event timing, ``E[d] = tau``, normalised by ``tau N (N - 1)``, ``rho = tau/E[T_ET]``.

    :param rho: network load in ``(0, inf)``.
    :param n_agents: number of agents ``N >= 1``.
    :param loss_prob: loss probability in ``[0, 1)`` (broadcast against ``rho``).
    :return: the normalised cost.
    """
    n = _n_agents(n_agents)
    r, s1 = _real(rho, "rho", 0.0, math.inf, True, True)
    p, s2 = _real(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    c = et_ideal_cost_normalized(n)
    return _out(c / r + p / ((1.0 - p) * r) + 1.0, s1 and s2)


def et_aloha_cost(rho: ArrayLike, n_agents: int) -> FloatOrArray:
    """Normalised cost of ET with pure ALOHA, Theorem 4 (``thm:etc_pa``), for ``rho in (0, inf)``.

    ``J~_ET,PA = J̄̄_ET(1)/(N (N-1) E[T_ET|1]) / rho + p_PA/(1 - p_PA) / rho + 1`` with ``p_PA`` from Lemma 3.
    ``p/(1-p)`` is evaluated as ``1/P(T > tau)^2 - 1`` (no cancellation); it overflows to ``inf`` at extreme
    loads. Inherits Lemma 2's assumption that losses are independent of the inter-event times, which pure ALOHA
    does not satisfy (see MODEL.md).

    :param rho: network load ``tau / E[T_ET]`` in ``(0, inf)`` (float or array).
    :param n_agents: number of agents ``N >= 1``.
    :return: the normalised cost.
    """
    n = _n_agents(n_agents)
    r, scalar = _real(rho, "rho", 0.0, math.inf, True, True)
    succ = _aloha_success(r, n)
    with np.errstate(divide="ignore", over="ignore"):
        odds = 1.0 / succ - 1.0
    return _out(et_ideal_cost_normalized(n) / r + odds / r + 1.0, scalar)


def _et_aloha_exact_unit(rho: float, n: int) -> float:
    """:func:`et_aloha_cost_exact` for one ``rho`` (Delta = 1; see there)."""
    mean = _et_mean_unit(n)
    tau = rho * mean
    s = _surv_unit_scalar(tau)
    p_long = s**n  # P(T >= tau): the gap leaves the packets on both of its sides alone
    if p_long * p_long * rho <= 0.0:  # the last term, (1 - p)/(p^2 rho), overflows
        return math.inf
    edges = sorted({0.0, min(tau, _U_SWITCH), tau, *[tau * 2.0**-k for k in range(1, 12)]})
    capped = sum(  # E[min(T, tau)]
        integrate.quad(lambda u: _surv_unit_scalar(u) ** n, lo, hi, epsabs=1e-17, epsrel=1e-13, limit=200)[0]
        for lo, hi in zip(edges[:-1], edges[1:])
    )
    gap_short = capped - tau * p_long  # E[T; T < tau]
    piece_short = capped - _m2_unit_scalar(tau) * s ** (n - 1)  # E[e_1(T)^2; T < tau] (optional stopping)
    return (
        et_ideal_cost_normalized(n) / rho
        + 1.0
        + (gap_short + piece_short) / (p_long * tau)
        + (1.0 - p_long) / (p_long * p_long * rho)
    )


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
    n = _n_agents(n_agents)
    arr, scalar = _real(rho, "rho", 0.0, math.inf, True, True)
    res = np.array([_et_aloha_exact_unit(float(r), n) for r in arr.reshape(-1)]).reshape(arr.shape)
    return _out(res, scalar)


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
    n = _n_agents(n_agents)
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
    n = _n_agents(n_agents)

    def gap(rho: float) -> float:
        return _et_aloha_exact_unit(rho, n) - (0.5 / rho + 1.0)

    grid = np.geomspace(1e-3, 1.0, 61)
    values = [gap(float(r)) for r in grid]
    if values[0] >= 0.0:
        return 0.0
    for lo, hi, v_lo, v_hi in zip(grid[:-1], grid[1:], values[:-1], values[1:]):
        if v_lo < 0.0 <= v_hi:
            return float(optimize.brentq(gap, float(lo), float(hi), xtol=1e-12, rtol=1e-12))
    return math.inf


# ----------------------------------------------------------------------------------------------------------------
# Lemma 1, Lemma 2, Theorem 2 (unnormalised)
# ----------------------------------------------------------------------------------------------------------------
def cost_with_delay(cost_no_delay: ArrayLike, mean_delay: ArrayLike, n_agents: int) -> FloatOrArray:
    """Lemma 1 (``lem:delay_cost``): ``J = J̄ + N (N - 1) E[d]``.

    Assumes i.i.d. inter-event times and delays independent of the states at the sending instant.

    :param cost_no_delay: ``J̄ >= 0``, the cost with all delays set to 0.
    :param mean_delay: ``E[d] >= 0`` of successfully delivered packets.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J`` (float if all inputs are scalars).
    """
    n = _n_agents(n_agents)
    j, s1 = _real(cost_no_delay, "cost_no_delay", 0.0, math.inf, False, True)
    d, s2 = _real(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return _out(j + n * (n - 1) * d, s1 and s2)


def cost_with_loss_and_delay(
    cost_ideal: ArrayLike,
    loss_prob: ArrayLike,
    mean_interevent: ArrayLike,
    mean_delay: ArrayLike,
    n_agents: int,
) -> FloatOrArray:
    """Lemma 2 (``lem:loss_cost``): ``J = J̄̄ + N (N - 1) (p E[T]/(1 - p) + E[d])``.

    Assumes i.i.d. inter-event times and losses independent of them with probability ``p``.

    :param cost_ideal: ``J̄̄ >= 0``, the cost without loss and delay.
    :param loss_prob: ``p in [0, 1)``.
    :param mean_interevent: ``E[T] > 0``, mean time between transmission attempts.
    :param mean_delay: ``E[d] >= 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J`` (float if all inputs are scalars).
    """
    n = _n_agents(n_agents)
    j, s1 = _real(cost_ideal, "cost_ideal", 0.0, math.inf, False, True)
    p, s2 = _real(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    t, s3 = _real(mean_interevent, "mean_interevent", 0.0, math.inf, True, True)
    d, s4 = _real(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return _out(j + n * (n - 1) * (p * t / (1.0 - p) + d), s1 and s2 and s3 and s4)


def tt_cost(period: ArrayLike, loss_prob: ArrayLike, mean_delay: ArrayLike, n_agents: int) -> FloatOrArray:
    """Theorem 2 (``thm:cost_TT``): ``J_TT = N (N - 1) (T_TT/2 + p T_TT/(1 - p) + E[d])`` (unnormalised).

    :param period: constant inter-event time ``T_TT > 0``.
    :param loss_prob: ``p in [0, 1)``, independent of everything else.
    :param mean_delay: ``E[d] >= 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J_TT`` (float if all inputs are scalars).
    """
    n = _n_agents(n_agents)
    t, s1 = _real(period, "period", 0.0, math.inf, True, True)
    p, s2 = _real(loss_prob, "loss_prob", 0.0, 1.0, False, True)
    d, s3 = _real(mean_delay, "mean_delay", 0.0, math.inf, False, True)
    return _out(n * (n - 1) * (0.5 * t + p * t / (1.0 - p) + d), s1 and s2 and s3)


def tt_ideal_cost(period: ArrayLike, n_agents: int) -> FloatOrArray:
    """``J̄̄_TT = N (N - 1) T_TT / 2`` (Meister et al. 2022, Theorem 1; used in the proof of Theorem 2).

    :param period: constant inter-event time ``T_TT > 0``.
    :param n_agents: number of agents ``N >= 1``.
    :return: ``J̄̄_TT``.
    """
    n = _n_agents(n_agents)
    t, s = _real(period, "period", 0.0, math.inf, True, True)
    return _out(0.5 * n * (n - 1) * t, s)


# ----------------------------------------------------------------------------------------------------------------
# Lemma 4: ET vs TT without network effects
# ----------------------------------------------------------------------------------------------------------------
def et_tt_ideal_cost_ratio(n_agents: int) -> float:
    """Ratio ``J̄̄_ET / J̄̄_TT(T_TT = E[T_ET])`` without network effects (Lemma 4, ``lem:cost_ET``).

    ``= [N (N-1) I / E[T]] / [N (N-1) E[T] / 2] = 2 I / E[T]^2`` with ``I`` from :func:`et_ideal_state_integral`;
    independent of ``delta``. For ``N = 1`` this is the single-loop ratio ``1/3`` (Åström & Bernhardsson 2002).

    :param n_agents: number of agents ``N >= 1``.
    :return: the ratio (``> 1`` means TT is better at equal average triggering rate).
    """
    return 2.0 * et_ideal_cost_normalized(n_agents)


def et_loses_to_tt_from(max_agents: int = 200) -> Optional[int]:
    """Smallest ``N0`` with ``J̄̄_ET > J̄̄_TT(T_TT = E[T_ET])`` for every ``N in [N0, max_agents]`` (Lemma 4).

    Computed from :func:`et_tt_ideal_cost_ratio` for ``N = 2 .. max_agents`` (not assumed): scans downwards from
    ``max_agents`` while the ratio exceeds 1.

    :param max_agents: upper end of the scanned range, an int ``>= 2``.
    :return: ``N0``, or ``None`` if ``J̄̄_ET <= J̄̄_TT`` at ``N = max_agents``.
    """
    m = _n_agents(max_agents, "max_agents", 2)
    n0: Optional[int] = None
    for n in range(m, 1, -1):
        if et_tt_ideal_cost_ratio(n) > 1.0:
            n0 = n
        else:
            break
    return n0


# ----------------------------------------------------------------------------------------------------------------
# Brownian bridge exit probability
# ----------------------------------------------------------------------------------------------------------------
def _exp_inplace(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``exp(x)`` in place for ``x <= 0`` with ``x`` floored at -700 (``e^-700 ~ 1e-304``).

    The floor keeps numpy's fast vectorised exp path (results that underflow to subnormals/zero take a slow
    path, ~5x slower); it changes each term by less than 1e-303.
    """
    np.maximum(x, -700.0, out=x)
    return np.exp(x, out=x)


_BRIDGE_EXPONENT_CUTOFF = 36.0  # omitted terms have exponent >= 36, i.e. each is <= exp(-36) ~ 2.3e-16
_BRIDGE_CHUNK = 4096


def _bridge_levels(r_min: float) -> tuple[int, int]:
    """Numbers of subtracted (``j = 1..n_pos``) and added (``j = 1..n_neg``) reflection pairs beyond ``j = 0``.

    A pair of index ``j`` is included while its exponent lower bound (``8 j (j-1) r`` resp. ``8 j^2 r`` with
    ``r = delta^2/h``) is below the cutoff 36.
    """
    n_pos = 0
    while 8.0 * (n_pos + 1) * n_pos * r_min < _BRIDGE_EXPONENT_CUTOFF:
        n_pos += 1
    n_neg = 0
    while 8.0 * (n_neg + 1) ** 2 * r_min < _BRIDGE_EXPONENT_CUTOFF:
        n_neg += 1
    return n_pos, n_neg


def _bridge_core(
    a: NDArray[np.float64],
    b: NDArray[np.float64],
    d: Any,
    m2h: Any,
    n_pos: int,
    n_neg: int,
    out: NDArray[np.float64],
) -> None:
    """Evaluate the truncated image series of :func:`bridge_exit_prob` on one 1-d chunk into ``out``."""
    ap = d - a  # distances to the barriers, products formed directly (no cancellation near a barrier)
    bp = d - b
    am = d + a
    bm = d + b
    # j = 0 pair: the two one-sided crossing probabilities exp(-2 (d -/+ a)(d -/+ b)/h)
    t = ap * bp
    t *= m2h
    total = _exp_inplace(t)
    t = am * bm
    t *= m2h
    total += _exp_inplace(t)
    if n_pos:
        diff = b - a
        for j in range(1, n_pos + 1):
            jw = 2.0 * j * d  # j * W with W = 2 delta
            t = jw - diff
            t *= jw * m2h
            total -= _exp_inplace(t)
            t = jw + diff
            t *= jw * m2h
            total -= _exp_inplace(t)
    for j in range(1, n_neg + 1):
        sh = 2.0 * j * d  # odd reflections at level (2j+1) delta: (ap + sh)(bp + sh), (am + sh)(bm + sh)
        t = ap + sh
        t *= bp + sh
        t *= m2h
        total += _exp_inplace(t)
        t = am + sh
        t *= bm + sh
        t *= m2h
        total += _exp_inplace(t)
    np.clip(total, 0.0, 1.0, out=out)
    outside = np.abs(a) >= d
    outside |= np.abs(b) >= d
    np.copyto(out, 1.0, where=outside)


def bridge_exit_prob(a: ArrayLike, b: ArrayLike, delta: ArrayLike, h: ArrayLike) -> FloatOrArray:
    """Probability that a Brownian bridge from ``a`` (time 0) to ``b`` (time ``h``) leaves ``(-delta, delta)``.

    Variance rate 1. Used to make a discretely monitored ET trigger equivalent to the paper's continuous one
    (MODEL.md, "The two baselines"). Exact image series (both barriers, method of images for the killed density
    divided by the free Gaussian kernel), with ``A+ = delta - a``, ``A- = delta + a``, ``B+ = delta - b``,
    ``B- = delta + b``, ``W = 2 delta``:

    ``P(exit) = sum_{j>=0} [exp(-2 (A+ + 2j delta)(B+ + 2j delta)/h) + exp(-2 (A- + 2j delta)(B- + 2j delta)/h)]
    - sum_{j>=1} [exp(-2 j W (j W - (b - a))/h) + exp(-2 j W (j W + (b - a))/h)]``.

    The ``j = 0`` pair is the sum of the two one-sided crossing probabilities ``exp(-2 (delta -/+ a)(delta -/+ b)/h)``;
    the ``j = 1`` subtracted pair removes paths that touch both barriers.

    Truncation bound (proof): for ``|a|, |b| < delta`` we have ``A+-, B+- in (0, 2 delta)`` and ``|b - a| < W``,
    so the added term of index ``j`` has exponent ``2 (A + 2 j delta)(B + 2 j delta)/h >= 8 j^2 delta^2/h`` and
    the subtracted term of index ``j`` has exponent ``2 j W (j W -+ (b - a))/h >= 2 j (j - 1) W^2/h
    = 8 j (j - 1) delta^2/h``. A pair is included while its lower bound is below 36 (decided from the smallest
    ``delta^2/h`` in the call), so every omitted term is ``<= e^-36 ~ 2.3e-16``; successive lower bounds grow by at
    least ``36/j0`` (``j0`` = first omitted index), so the omitted terms sum to at most
    ``4 e^-36/(1 - e^(-36/j0))``: below ``1e-15`` for ``h <= delta^2`` and below ``1e-12`` for any
    ``h <= 1e8 delta^2``. For ``h <= delta^2/4.5`` (the simulator's regime) exactly four exponentials are
    evaluated (the ``j = 0`` pair and the subtracted ``j = 1`` pair), with error ``<= 2 e^-36 + 2 e^-72 < 5e-16``.

    :param a: start value(s); arrays broadcast against ``b``, ``delta``, ``h``.
    :param b: end value(s).
    :param delta: barrier half-width(s) ``> 0``.
    :param h: bridge duration(s) ``> 0``.
    :return: the exit probability in ``[0, 1]``; ``1`` where ``|a| >= delta`` or ``|b| >= delta``
        (float if all inputs are scalars). Each exponential is floored at ``e^-700``, so probabilities are
        resolved down to ~1e-303 (smaller ones come out as a few times 1e-304 instead of 0).
    """
    a_arr, s1 = _as_real_array(a, "a")
    b_arr, s2 = _as_real_array(b, "b")
    d_arr, s3 = _real(delta, "delta", 0.0, math.inf, True, True)
    h_arr, s4 = _real(h, "h", 0.0, math.inf, True, True)
    if np.isnan(a_arr).any():
        raise ValueError("a must be in (-inf, inf), got nan")
    if np.isnan(b_arr).any():
        raise ValueError("b must be in (-inf, inf), got nan")
    if a_arr.ndim == 0:
        a_arr = a_arr.reshape(1)
    if b_arr.ndim == 0:
        b_arr = b_arr.reshape(1)

    shape = np.broadcast_shapes(a_arr.shape, b_arr.shape, d_arr.shape, h_arr.shape)
    r_min = float(np.min(d_arr * d_arr / h_arr))  # smallest delta^2/h decides the number of terms
    n_pos, n_neg = _bridge_levels(r_min)
    out = np.empty(shape, dtype=np.float64)
    flat_out = out.reshape(-1)
    flat_a = np.broadcast_to(a_arr, shape).reshape(-1)
    flat_b = np.broadcast_to(b_arr, shape).reshape(-1)
    scalar_params = d_arr.ndim == 0 and h_arr.ndim == 0
    if scalar_params:
        d_all: Any = float(d_arr)
        m2h_all: Any = -2.0 / float(h_arr)
    else:
        d_all = np.broadcast_to(d_arr, shape).reshape(-1)
        m2h_all = -2.0 / np.broadcast_to(h_arr, shape).reshape(-1)
    size = flat_out.size
    with np.errstate(over="ignore", invalid="ignore"):
        # chunks keep temporaries small (below the allocator's mmap threshold): ~3x faster on 50k entries
        for lo in range(0, size, _BRIDGE_CHUNK):
            hi = min(lo + _BRIDGE_CHUNK, size)
            d_c = d_all if scalar_params else d_all[lo:hi]
            m_c = m2h_all if scalar_params else m2h_all[lo:hi]
            _bridge_core(flat_a[lo:hi], flat_b[lo:hi], d_c, m_c, n_pos, n_neg, flat_out[lo:hi])
    res = out
    return _out(res, s1 and s2 and s3 and s4)


# ----------------------------------------------------------------------------------------------------------------
# ET on slotted ALOHA (slot = tau): analogues of Lemma 3 and Theorem 4 (the paper's future work)
# ----------------------------------------------------------------------------------------------------------------
# Setting (MODEL.md, ``slotted_aloha``): starts only at t in tau*Z; a trigger waits for the next slot boundary; two or
# more starts in one slot are all lost; a packet started at a boundary arrives at the next one. Every start (lost
# or not) restarts every agent's e (Assumption 4), so with Delta = 1 and K = ceil(T/tau), T = min_i T_i (T_i the
# exit times of N independent BMs from (-1, 1)), the gap between two starts is G = tau*K and the agents that start
# in that slot are M = #{i : T_i <= tau*K}. With s_k = S(k tau), d_k = s_{k-1} - s_k (k >= 1):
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
    tau = rho * _et_mean_unit(n)
    u_end = (n * math.log(4.0 / math.pi) + 20.0 * math.log(10.0)) / (n * _LAMBDA0)
    n_terms = int(math.ceil(u_end / tau)) + 3  # k = 0 .. n_terms - 1; s_(k-1)^N < 1e-20 beyond
    g = ideal = p_fail = p_succ = mean_m = lost = q_fail = 0.0
    for lo in range(0, n_terms, _SLOTTED_CHUNK):
        hi = min(lo + _SLOTTED_CHUNK, n_terms)
        k = np.arange(max(lo - 1, 0), hi, dtype=np.float64)  # one overlap for the differences
        s = _surv_unit(k * tau)
        m2 = _m2_unit(k * tau)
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
    n = _n_agents(n_agents)
    arr, scalar = _real(rho, "rho", 0.0, math.inf, True, True)
    if np.any(arr < _SLOTTED_MIN_RHO):
        first = float(np.ravel(arr[arr < _SLOTTED_MIN_RHO])[0])
        raise ValueError(f"rho must be in [{_SLOTTED_MIN_RHO:g}, inf) for the slotted-ALOHA sums, got {first!r}")
    flat = arr.reshape(-1)
    res = np.array([pick(*_slotted_sums(float(r), n)) for r in flat], dtype=np.float64).reshape(arr.shape)
    return _out(res, scalar)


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
    return _slotted(
        rho, n_agents, lambda tau, g, ideal, pf, ps, mm, lost, qf: ideal / (tau * tau * g) + pf / (1.0 - pf) * g + 1.0
    )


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
    return _slotted(
        rho,
        n_agents,
        lambda tau, g, ideal, pf, ps, mm, lost, qf: ideal / (tau * tau * g) + qf / ((1.0 - pf) * tau) + 1.0,
    )


__all__ += [
    "slotted_aloha_loss_prob",
    "slotted_aloha_packet_loss_prob",
    "slotted_aloha_busy_slot_fraction",
    "slotted_aloha_achieved_load",
    "et_slotted_ideal_cost_normalized",
    "et_slotted_aloha_cost",
    "et_slotted_aloha_cost_exact",
]
