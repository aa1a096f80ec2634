"""One Brownian motion in (−Δ, Δ), as series in u = t/Δ², and the Brownian bridge's exit probability.

Survival S(t), exit density and killed second moment m2(t) of a single standard Brownian motion started at 0
(image series for small u, eigenfunction series for large u), and :func:`bridge_exit_prob`, the probability that
a Brownian bridge leaves (−Δ, Δ) (the trigger's crossing test between decision instants)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import special

from cnet_env.theory.checks import FloatOrArray, as_output, as_real_array, check_delta, real_in

__all__ = ["single_survival", "single_exit_density", "single_killed_second_moment", "bridge_exit_prob"]


#: Switch point in ``u = t / Delta^2`` between the image (small-time) and eigenfunction (large-time) series.
#: At ``u = 1/2`` the first omitted image term is below ``erfc(13/1) ~ 1e-75`` and the first omitted eigen term
#: below ``exp(-(2*12+1)^2 pi^2 / 16) ~ 1e-167``; both series are accurate to rounding (~1e-16) there.
U_SWITCH = 0.5
#: Number of image terms ``k = 0..K-1`` (survival, density) resp. ``k = 0..K-1`` mirror pairs (second moment).
_N_IMAGE = 7
#: Number of eigenfunction terms ``n = 0..M-1``.
_N_EIGEN = 12

LAMBDA0 = math.pi**2 / 8.0  # principal eigenvalue of -1/2 d^2/dx^2 on (-1, 1) with Dirichlet conditions
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT2PI = 1.0 / math.sqrt(2.0 * math.pi)


# -------- single Brownian motion in (-Delta, Delta): vectorised series in u = t / Delta^2 (Delta = 1) --------------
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


def surv_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """Survival of a BM from 0 in (-1, 1) up to time ``u >= 0`` (vectorised)."""
    u = np.asarray(u, dtype=np.float64)
    out = np.empty_like(u)
    small = u <= U_SWITCH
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
    small = (u <= U_SWITCH) & (u > 0.0)
    if np.any(small):
        us = u[small]
        c = 2.0 * _K_IMG + 1.0
        expo = np.exp(-np.multiply.outer(c**2, 0.5 / us))
        out[small] = 2.0 * _INV_SQRT2PI * us**-1.5 * np.tensordot(_SIGN_IMG * c, expo, axes=(0, 0))
    large = u > U_SWITCH
    if np.any(large):
        out[large] = _eigen_sum(_C_DENS, u[large])
    return np.maximum(out, 0.0)


def m2_unit(u: NDArray[np.float64]) -> NDArray[np.float64]:
    """``E[x(u)^2 ; no exit by u]`` for a BM from 0 killed outside (-1, 1) (vectorised)."""
    u = np.asarray(u, dtype=np.float64)
    out = np.zeros_like(u)
    small = (u <= U_SWITCH) & (u > 0.0)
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
    large = u > U_SWITCH
    if np.any(large):
        out[large] = _eigen_sum(_C_M2, u[large])
    return np.maximum(out, 0.0)


# Scalar (pure-math) versions of the same series for the quadratures: an order of magnitude faster per call
# than the numpy versions for scalar arguments. Tests check that they agree with the vectorised ones.
_C_SURV_L = [float(c) for c in _C_SURV]
_C_M2_L = [float(c) for c in _C_M2]
_LAM_L = [float(v) for v in _LAM_EIG]


def surv_unit_scalar(u: float) -> float:
    if u <= U_SWITCH:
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
    for c, lam in zip(_C_SURV_L, _LAM_L, strict=True):
        e = math.exp(-lam * u)
        if e == 0.0:
            break
        acc += c * e
    return min(1.0, max(0.0, acc))


def m2_unit_scalar(u: float) -> float:
    if u <= U_SWITCH:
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
    for c, lam in zip(_C_M2_L, _LAM_L, strict=True):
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
    d = check_delta(delta)
    arr, scalar = real_in(t, "t", 0.0, math.inf, False, False)
    return as_output(surv_unit(arr / (d * d)), scalar)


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
    d = check_delta(delta)
    arr, scalar = real_in(t, "t", 0.0, math.inf, False, False)
    return as_output(_dens_unit(arr / (d * d)) / (d * d), scalar)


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
    d = check_delta(delta)
    arr, scalar = real_in(t, "t", 0.0, math.inf, False, False)
    return as_output(d * d * m2_unit(arr / (d * d)), scalar)


# -------- Brownian bridge exit probability -------------------------------------------------------------------------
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


def _bridge_core(a: NDArray[np.float64], b: NDArray[np.float64], d: Any, m2h: Any, n_pos: int, n_neg: int,
                 out: NDArray[np.float64]) -> None:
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
    (``docs/reproduction.md``, "The baselines"). Exact image series (both barriers, method of images for the killed
    density divided by the free Gaussian kernel), with ``A+ = delta - a``, ``A- = delta + a``, ``B+ = delta - b``,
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
    a_arr, s1 = as_real_array(a, "a")
    b_arr, s2 = as_real_array(b, "b")
    d_arr, s3 = real_in(delta, "delta", 0.0, math.inf, True, True)
    h_arr, s4 = real_in(h, "h", 0.0, math.inf, True, True)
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
    return as_output(res, s1 and s2 and s3 and s4)
