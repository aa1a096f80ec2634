"""Tests for :mod:`cnet_env.theory`.

Reference values come from independent routes (closed forms, other series, other integrals, probabilistic
identities, seeded Monte Carlo), never from copying outputs of the code under test. Monte Carlo tests use fixed
seeds and gate on |z| < 4.5 where z is (estimate - theory) / (Monte Carlo standard error); with a handful of
such gates the chance of a false alarm for a correct implementation is < 1e-4 per seed, while errors larger
than ~5 standard errors (about 2-3 % here) are caught.

Run with ``pytest -s`` to see the printed tables (values for the README).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, special

from cnet_env import theory as th
from cnet_env.theory import brownian

N_PAPER = (2, 3, 6, 12, 72)


# ------------------------------------------------------------------------------------------------------------
# independent reference implementations (written here, not taken from the module)
# ------------------------------------------------------------------------------------------------------------
def ref_survival_eigen(t: np.ndarray, delta: float = 1.0, terms: int = 400) -> np.ndarray:
    """Eigenfunction series of Lemma 3's proof with many terms."""
    n = np.arange(terms)[:, None]
    k = 2 * n + 1
    t = np.atleast_1d(np.asarray(t, float))[None, :]
    return (4 / np.pi * ((-1.0) ** n / k) * np.exp(-(k**2) * np.pi**2 * t / (8 * delta**2))).sum(0)


def ref_survival_image(t: np.ndarray, delta: float = 1.0, terms: int = 60) -> np.ndarray:
    """Reflection-principle series P(max|B| < delta) = sum_k (-1)^k [Phi((2k+1)d/sqrt t) - Phi((2k-1)d/sqrt t)]."""
    t = np.atleast_1d(np.asarray(t, float))
    k = np.arange(-terms, terms + 1)[:, None]
    sd = np.sqrt(t)[None, :]
    return ((-1.0) ** k * (special.ndtr((2 * k + 1) * delta / sd) - special.ndtr((2 * k - 1) * delta / sd))).sum(0)


def ref_killed_density(x: float, t: float, delta: float = 1.0, terms: int = 30) -> float:
    """Image series of the density of a BM from 0 killed outside (-delta, delta)."""
    k = np.arange(-terms, terms + 1)
    return float(np.sum((-1.0) ** k * np.exp(-((x - 2 * k * delta) ** 2) / (2 * t))) / np.sqrt(2 * np.pi * t))


def ref_bridge_exit_series(a, b, delta, h, terms: int = 40):
    """Full two-sided image series for the bridge exit probability, in the (c - a - b)^2 form."""
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    w = 2 * delta
    stay = np.zeros(np.broadcast(a, b).shape)
    for j in range(-terms, terms + 1):
        stay = stay + np.exp(-2 * j * w * (j * w - (b - a)) / h)  # images a + 2jW (same sign)
        c = 2 * delta + j * 2 * w  # images 2*delta - a + 2jW (opposite sign)
        stay = stay - np.exp(-((c - a - b) ** 2 - (a - b) ** 2) / (2 * h))
    return 1.0 - stay


# ------------------------------------------------------------------------------------------------------------
# single Brownian motion
# ------------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("delta", [1.0, 0.7])
def test_single_agent_mean_and_state_integral(delta):
    # N = 1: Wald's identity E[T] = delta^2; E[int_0^T x^2] = delta^4/6 solves u''/2 = -x^2, u(+-delta) = 0
    # (Åström & Bernhardsson 2002), so the per-pair ideal cost is delta^2/6.
    assert th.et_interevent_mean(1, delta) == pytest.approx(delta**2, rel=1e-8)
    assert th.et_ideal_state_integral(1, delta) == pytest.approx(delta**4 / 6, rel=1e-8)
    ratio = th.et_ideal_state_integral(1, delta) / th.et_interevent_mean(1, delta)
    assert ratio == pytest.approx(delta**2 / 6, rel=1e-8)
    assert th.et_ideal_cost_per_pair(1, delta) == pytest.approx(delta**2 / 6, rel=1e-8)
    assert th.et_ideal_cost(1, delta) == 0.0  # N (N - 1) = 0
    # single-loop ET/TT ratio is 1/3 (Åström & Bernhardsson's factor 3)
    assert th.et_tt_ideal_cost_ratio(1) == pytest.approx(1 / 3, rel=1e-8)


def test_survival_series_agree_on_overlap():
    u = np.linspace(0.1, 1.5, 57)
    eig = ref_survival_eigen(u)
    img = ref_survival_image(u)
    assert np.max(np.abs(eig - img)) < 1e-12  # both exact series agree where both converge
    for delta in (1.0, 0.7, 2.5):
        t = np.concatenate([np.linspace(1e-3, 3.0, 301), [5.0, 10.0]]) * delta**2
        got = th.single_survival(t, delta)
        ref = np.where(t / delta**2 < 0.8, ref_survival_image(t, delta), ref_survival_eigen(t, delta))
        assert np.max(np.abs(got - ref)) < 1e-13


def test_survival_shape_and_limits():
    assert th.single_survival(0.0) == 1.0
    assert isinstance(th.single_survival(0.3), float)
    t = np.linspace(0.0, 40.0, 4001)
    s = th.single_survival(t)
    assert isinstance(s, np.ndarray) and s.shape == t.shape
    assert np.all((s >= 0) & (s <= 1))
    assert np.all(np.diff(s) <= 0)  # non-increasing
    assert np.all(np.diff(s[(s < 1 - 1e-15) & (s > 1e-300)]) < 0)  # strictly decreasing where resolvable
    assert s[-1] < 1e-20
    assert th.single_survival(np.inf) == 0.0
    s2 = th.single_survival(t[:4000].reshape(40, 100))
    assert s2.shape == (40, 100)


def test_killed_second_moment_small_t_and_bounds():
    t = np.linspace(1e-4, 0.01, 50)
    # m2(t) = t - O(sqrt(t) exp(-delta^2/(2t))): at t <= 0.01 the correction is below 1e-20 relative
    assert np.allclose(th.single_killed_second_moment(t), t, rtol=1e-14, atol=0)
    # leading correction (k = 0 truncation + the two first images at +-2 delta, each ~ delta sqrt(t) phi):
    # t - m2(t) ~ 4 sqrt(t) phi(delta/sqrt(t)) = (4/sqrt(2 pi)) sqrt(t) exp(-delta^2/(2t)) as t -> 0
    for delta in (1.0, 0.7):
        t = np.array([0.02, 0.025, 0.03]) * delta**2
        lead = 4 / math.sqrt(2 * math.pi) * np.sqrt(t) * delta * np.exp(-(delta**2) / (2 * t))
        corr = t - th.single_killed_second_moment(t, delta)
        assert np.all((corr / lead > 0.95) & (corr / lead < 1.0)), corr / lead
    tt = np.linspace(0, 10, 1001)
    m2 = th.single_killed_second_moment(tt)
    assert m2[0] == 0.0
    assert np.all(m2 <= tt + 1e-15)  # E[x^2 ; alive] <= E[x^2] = t
    assert np.all(m2 <= th.single_survival(tt) + 1e-15)  # x^2 < delta^2 = 1 while alive


@pytest.mark.parametrize("delta", [1.0, 0.7])
def test_killed_second_moment_dynkin_identity(delta):
    # Ito: d/dt E[x^2; tau > t] = S(t) + delta^2 S'(t), so m2(t) = int_0^t S ds - delta^2 (1 - S(t)).
    for t in np.array([0.05, 0.2, 0.45, 0.5, 0.55, 1.0, 2.5]) * delta**2:
        int_s, _ = integrate.quad(lambda s: th.single_survival(s, delta), 0, t, epsabs=1e-15, epsrel=1e-13)
        expected = int_s - delta**2 * (1 - th.single_survival(t, delta))
        assert th.single_killed_second_moment(t, delta) == pytest.approx(expected, rel=1e-10, abs=1e-14)


def test_killed_second_moment_vs_density_quadrature():
    # integrate x^2 against the image-series killed density (independent of the module's formulas)
    for t in (0.05, 0.5, 2.0):
        val, _ = integrate.quad(lambda x, t=t: x * x * ref_killed_density(x, t), -1, 1, epsabs=1e-15, epsrel=1e-12)
        assert th.single_killed_second_moment(t) == pytest.approx(val, rel=1e-10)


def test_exit_density_is_minus_derivative():
    t = np.array([0.05, 0.2, 0.49, 0.5, 0.51, 1.0, 3.0])
    h = 1e-5
    fd = -(th.single_survival(t + h) - th.single_survival(t - h)) / (2 * h)  # O(h^2) ~ 1e-10 truncation
    assert np.allclose(th.single_exit_density(t), fd, rtol=1e-7, atol=1e-9)
    assert th.single_exit_density(0.0) == 0.0
    tot, _ = integrate.quad(lambda s: th.single_exit_density(s), 0, 60, limit=200, epsabs=1e-14)
    assert tot == pytest.approx(1.0, abs=1e-12)


def test_scalar_and_vector_series_agree():
    # the module keeps pure-math scalar copies of the series for its quadratures: they must agree
    u = np.concatenate([np.linspace(0, 2, 401), [3.0, 7.0, 20.0]])
    s_vec = th.single_survival(u)
    m_vec = th.single_killed_second_moment(u)
    s_sca = np.array([brownian.surv_unit_scalar(float(v)) for v in u])
    m_sca = np.array([brownian.m2_unit_scalar(float(v)) for v in u])
    assert np.max(np.abs(s_vec - s_sca)) < 1e-15
    assert np.max(np.abs(m_vec - m_sca)) < 1e-15


# ------------------------------------------------------------------------------------------------------------
# E[T_ET], ideal cost: alternative computations
# ------------------------------------------------------------------------------------------------------------
def test_mean_n2_double_series():
    # S^2 = sum_{n,m} c_n c_m exp(-(l_n + l_m) t)  =>  E[T] = sum_{n,m} c_n c_m / (l_n + l_m).
    # Square partial sums alternate around the limit with an error ~1/M^3; averaging M and M+1 cancels it.
    def partial(m):
        n = np.arange(m)
        k = 2 * n + 1.0
        c = 4 / np.pi * (-1.0) ** n / k
        lam = k**2 * np.pi**2 / 8
        return np.sum(np.outer(c, c) / (lam[:, None] + lam[None, :]))

    ref = 0.5 * (partial(1000) + partial(1001))
    assert th.et_interevent_mean(2) == pytest.approx(ref, rel=1e-10)


@pytest.mark.parametrize("n", [3, 6, 12, 72])
def test_mean_via_density_integration_by_parts(n):
    # E[T] = int t f_T(t) dt with f_T = N S^{N-1} f_1 (a different integrand than int S^N)
    def integrand(t):
        return t * n * th.single_survival(t) ** (n - 1) * th.single_exit_density(t)

    pts = [0.05, 0.1, 0.2, 0.5, 1.0, 2.0]
    val, _ = integrate.quad(integrand, 0, 60, points=pts, limit=400, epsabs=1e-15, epsrel=1e-12)
    assert th.et_interevent_mean(n) == pytest.approx(val, rel=1e-9)


@pytest.mark.parametrize("delta", [1.0, 0.7])
def test_n2_state_integral_dynkin_identity(delta):
    # f = x1^2 x2^2 has generator x1^2 + x2^2, so E[x1(T)^2 x2(T)^2] = 2 I. At T one agent sits at +-delta,
    # and E[x1(T)^2 + x2(T)^2] = 2 E[T] (Wald), hence 2 I = delta^2 (2 E[T] - delta^2).
    e_t = th.et_interevent_mean(2, delta)
    assert th.et_ideal_state_integral(2, delta) == pytest.approx(delta**2 * e_t - delta**4 / 2, rel=1e-10)


@pytest.mark.parametrize("n", [3, 6, 12])
def test_state_integral_flux_identity(n):
    # E[sum_i x_i(T)^2] = N E[T] (Wald). The exiting agent contributes delta^2 = 1; each other agent j
    # contributes E[x_j(t)^2 | alive] at the exit time, whose density is N f_1 S^{N-1}:
    # N E[T] = 1 + N (N - 1) int f_1(t) m2(t) S(t)^{N-2} dt.
    def integrand(t):
        return th.single_exit_density(t) * th.single_killed_second_moment(t) * th.single_survival(t) ** (n - 2)

    val, _ = integrate.quad(integrand, 0, 60, points=[0.1, 0.3, 0.5, 1.0, 3.0], limit=400, epsabs=1e-15)
    assert n * th.et_interevent_mean(n) == pytest.approx(1 + n * (n - 1) * val, rel=1e-9)


def test_delta_scaling():
    for n in (2, 6):
        assert th.et_interevent_mean(n, 0.6) == pytest.approx(0.36 * th.et_interevent_mean(n), rel=1e-12)
        assert th.et_ideal_cost(n, 0.6) == pytest.approx(0.36 * th.et_ideal_cost(n), rel=1e-12)
        assert th.et_interevent_survival(0.1, n, 0.6) == pytest.approx(
            th.et_interevent_survival(0.1 / 0.36, n), rel=1e-13
        )


def _mc_et(n, paths, dt, seed, probes):
    """Seeded simulation of N BMs on a grid of step dt with the exact bridge correction (Rao-Blackwellised).

    Each path carries w_k = P(T > t_k | grid values) = prod over steps and agents of (1 - bridge exit prob),
    an unbiased conditional survival. Then E[T] = int E[w(t)] dt and E[int_0^T x^T L x] = int E[w(t) x^T L x]
    dt, both by the trapezoid rule on the grid (its O(dt^2) error is < 1e-5 relative here). Per-path
    integrals are i.i.d., so the standard error is sample sd / sqrt(paths).
    """
    rng = np.random.default_rng(seed)
    x = np.zeros((paths, n))
    w = np.ones(paths)
    idx = np.arange(paths)
    t_acc = np.zeros(paths)
    q_acc = np.zeros(paths)
    q_old = np.zeros(paths)
    probe_steps = {int(round(p / dt)): p for p in probes}
    probe_vals = {p: np.zeros(paths) for p in probes}
    k = 0
    sq = math.sqrt(dt)
    while idx.size:
        k += 1
        xn = x + sq * rng.standard_normal(x.shape)
        q = th.bridge_exit_prob(x, xn, 1.0, dt)
        wn = w * np.prod(1.0 - q, axis=1)
        s1 = xn.sum(1)
        qn = n * (xn * xn).sum(1) - s1 * s1  # x^T L x = sum_{i<j} (x_i - x_j)^2 (cross terms included)
        t_acc[idx] += 0.5 * dt * (w + wn)
        q_acc[idx] += 0.5 * dt * (w * q_old + wn * qn)
        if k in probe_steps:
            probe_vals[probe_steps[k]][idx] = wn
        keep = wn > 0
        x, w, q_old, idx = xn[keep], wn[keep], qn[keep], idx[keep]
    return t_acc, q_acc, probe_vals


@pytest.mark.parametrize("n,seed", [(2, 20240601), (6, 20240602)])
def test_monte_carlo_mean_cost_survival(n, seed):
    paths = 30000
    t_acc, q_acc, probes = _mc_et(n, paths, 0.004, seed, probes=(0.2, 0.5))
    # E[T]: z-gate on the sample standard error of the per-path integrals
    e_theory = th.et_interevent_mean(n)
    z = (t_acc.mean() - e_theory) / (t_acc.std(ddof=1) / math.sqrt(paths))
    assert abs(z) < 4.5, (t_acc.mean(), e_theory, z)
    # J = E[Q]/E[T]: ratio estimator, standard error by the delta method sd(Q - J T)/(sqrt(n) E[T])
    j_mc = q_acc.mean() / t_acc.mean()
    se = np.std(q_acc - j_mc * t_acc, ddof=1) / math.sqrt(paths) / t_acc.mean()
    j_theory = th.et_ideal_cost(n)
    assert abs(j_mc - j_theory) / se < 4.5, (j_mc, j_theory, se)
    # P(T_ET > t): mean of the conditional survival weights, sample standard error
    for t, vals in probes.items():
        s_theory = th.et_interevent_survival(t, n)
        zt = (vals.mean() - s_theory) / (vals.std(ddof=1) / math.sqrt(paths))
        assert abs(zt) < 4.5, (t, vals.mean(), s_theory, zt)
    print(
        f"\nMC N={n}: E[T]={t_acc.mean():.5f} (theory {e_theory:.5f}), "
        f"J={j_mc:.5f}+-{se:.5f} (theory {j_theory:.5f})"
    )


def test_print_table_for_readme():
    print("\n N | E[T_ET|D=1]        | Jbarbar_ET(1)/(N(N-1)) | /(N(N-1)E[T]) | P(T>E[T]) | p_PA(rho=1) | median T")
    means = []
    for n in (1, 2, 3, 6, 12, 72):
        e_t = th.et_interevent_mean(n)
        per_pair = th.et_ideal_cost_per_pair(n)
        c = th.et_ideal_cost_normalized(n)
        p_above = th.et_interevent_prob_above_mean(n)
        p_pa = th.aloha_loss_prob(1.0, n)
        med = th.et_interevent_median(n)
        print(f"{n:3d} | {e_t:.15f} | {per_pair:.15f}      | {c:.12f} | {p_above:.9f} | {p_pa:.9f} | {med:.9f}")
        assert per_pair == pytest.approx(c * e_t, rel=1e-12)
        if n >= 2:
            assert th.et_ideal_cost(n) == pytest.approx(n * (n - 1) * per_pair, rel=1e-12)
        means.append(e_t)
    assert np.all(np.diff(means) < 0)  # more agents -> earlier first exit


def test_paper_claim_half_probability_at_mean_is_false():
    """The paper (after Theorem 4) claims P(T_ET > E[T_ET]) = 1/2 "by definition of the expected value", so that
    p_PA(rho = 1) = 3/4. One-half is the median's defining property; for T_ET the mean exceeds the median, so
    P(T > E[T]) < 1/2 and p_PA(1) > 3/4. The printed values (pytest -s) record the actual numbers."""
    for n in N_PAPER:
        p_above = th.et_interevent_prob_above_mean(n)
        med = th.et_interevent_median(n)
        # the median function really gives probability 1/2 ...
        assert th.et_interevent_survival(med, n) == pytest.approx(0.5, abs=1e-13)
        # ... and the mean is not the median
        assert abs(p_above - 0.5) > 0.01
        assert th.et_interevent_mean(n) > med
        # p_PA(1) = 1 - P(T > E[T])^2 (Lemma 3 with tau = E[T])
        p_pa = th.aloha_loss_prob(1.0, n)
        assert p_pa == pytest.approx(1 - p_above**2, rel=1e-12)
        assert p_pa > 0.75
        print(f"N={n:3d}: P(T>E[T]) = {p_above:.6f}, p_PA(rho=1) = {p_pa:.6f} (paper: 0.5 and 0.75)")


def test_aloha_loss_monotone_from_zero_to_one():
    rho = np.logspace(-3, 2, 400)
    for n in N_PAPER:
        p = th.aloha_loss_prob(rho, n)
        assert isinstance(p, np.ndarray) and p.shape == rho.shape
        assert np.all((p >= 0) & (p <= 1))
        assert np.all(np.diff(p) >= 0)
        interior = (p > 1e-12) & (p < 1 - 1e-12)
        assert np.all(np.diff(p[interior]) > 0)
        assert p[0] < 1e-6
        assert p[-1] > 1 - 1e-6
        assert isinstance(th.aloha_loss_prob(0.5, n), float)
        # inverse function round trip
        for target in (0.1, 1 / 3, 0.9):
            assert th.aloha_loss_prob(th.aloha_load_for_loss_prob(target, n), n) == pytest.approx(target, rel=1e-9)


def test_paper_claim_one_third_threshold_on_grid():
    # "J~_ET,PA > J~_TT,TDMA whenever p_PA > 1/3" (rho in (0, 1]): both costs contain +1, and
    # p/(1-p) > 1/2 iff p > 1/3, while the ET ideal term is positive. Check numerically.
    rho = np.linspace(0.005, 1.0, 400)
    tt = th.tt_tdma_cost(rho)
    for n in N_PAPER:
        p = th.aloha_loss_prob(rho, n)
        et = th.et_aloha_cost(rho, n)
        mask = p > 1 / 3
        assert mask.any()
        assert np.all(et[mask] > tt[mask])
        # crossover load: ET loses from rho* on, and rho* <= load at which p_PA = 1/3 < 1
        r_star = th.et_aloha_tt_crossover_load(n)
        r_third = th.aloha_load_for_loss_prob(1 / 3, n)
        assert r_star <= r_third < 1.0
        if r_star > 0:
            assert th.et_aloha_cost(0.999 * r_star, n) < th.tt_tdma_cost(0.999 * r_star)
            assert th.et_aloha_cost(1.001 * r_star, n) > th.tt_tdma_cost(1.001 * r_star)
        print(f"N={n:3d}: ET/PA worse than TT/TDMA for rho >= {r_star:.6f}; p_PA = 1/3 at rho = {r_third:.6f}")
    # the generic Theorem-4 form with arbitrary p > 1/3 is also worse than TT (random grid, seeded)
    rng = np.random.default_rng(7)
    r = rng.uniform(0.01, 1.0, 200)
    pp = rng.uniform(1 / 3 + 1e-9, 0.999, 200)
    for n in (2, 72):
        assert np.all(th.et_cost_normalized(r, n, pp) > th.tt_tdma_cost(r))


def test_theorem3_theorem4_edges_and_consistency():
    assert th.tt_tdma_cost(1.0) == pytest.approx(1.5)
    assert th.tt_tdma_cost(0.25) == pytest.approx(3.0)
    assert th.tt_tdma_cost(1.0 + 1e-9) == math.inf
    arr = th.tt_tdma_cost(np.array([0.5, 2.0]))
    assert arr[0] == pytest.approx(2.0) and arr[1] == math.inf
    assert np.allclose(th.tt_cost_normalized(np.array([0.3, 1.0])), th.tt_tdma_cost(np.array([0.3, 1.0])))
    for n in (2, 6):
        c = th.et_ideal_cost_normalized(n)
        # rho -> 0: p_PA -> 0, cost ~ c/rho + 1
        assert th.et_aloha_cost(1e-3, n) == pytest.approx(c / 1e-3 + 1, rel=1e-12)
        # large load: exploding loss
        assert th.et_aloha_cost(50.0, n) > 1e6
        # Theorem 4 == generic form with p = p_PA
        rho = np.array([0.1, 0.5, 1.0, 2.0])
        generic = th.et_cost_normalized(rho, n, th.aloha_loss_prob(rho, n))
        assert np.allclose(th.et_aloha_cost(rho, n), generic, rtol=1e-10)
        assert th.et_cost_normalized(0.4, n, 0.0) == pytest.approx(c / 0.4 + 1)
        # Theorem 4 from Lemma 2 (unnormalised) with tau = rho E[T], E[d] = tau, any delta
        delta, rho_s = 0.8, 0.7
        e_t = th.et_interevent_mean(n, delta)
        tau = rho_s * e_t
        p = th.aloha_loss_prob(rho_s, n)
        j = th.cost_with_loss_and_delay(th.et_ideal_cost(n, delta), p, e_t, tau, n)
        assert j / (tau * n * (n - 1)) == pytest.approx(th.et_aloha_cost(rho_s, n), rel=1e-12)
        # Theorem 3 from Theorem 2 with p = 0, E[d] = tau, T_TT = tau/rho
        assert th.tt_cost(0.2 / rho_s, 0.0, 0.2, n) / (0.2 * n * (n - 1)) == pytest.approx(th.tt_tdma_cost(rho_s))


def test_lemma_level_formulas_by_hand():
    # N = 3 -> N (N - 1) = 6
    assert th.cost_with_delay(2.0, 0.5, 3) == pytest.approx(2.0 + 6 * 0.5)
    assert th.cost_with_loss_and_delay(2.0, 0.25, 4.0, 0.5, 3) == pytest.approx(2.0 + 6 * (0.25 * 4 / 0.75 + 0.5))
    assert th.tt_cost(2.0, 0.25, 0.5, 3) == pytest.approx(6 * (1.0 + 0.25 * 2 / 0.75 + 0.5))
    assert th.tt_ideal_cost(2.0, 3) == pytest.approx(6.0)
    out = th.tt_cost(np.array([1.0, 2.0]), np.array([0.0, 0.5]), 0.0, 2)
    assert np.allclose(out, [2 * 0.5, 2 * (1.0 + 2.0)])
    assert isinstance(th.tt_ideal_cost(1.0, 2), float)


def test_validation_errors():
    with pytest.raises(ValueError, match=r"rho must be > 0, got 0\.0"):
        th.aloha_loss_prob(0.0, 2)
    with pytest.raises(ValueError, match="rho"):
        th.aloha_loss_prob(np.array([0.5, -1.0]), 2)
    with pytest.raises(ValueError, match="rho"):
        th.et_aloha_cost(float("nan"), 2)
    with pytest.raises(ValueError, match="rho"):
        th.tt_tdma_cost(0.0)
    with pytest.raises(ValueError, match="rho"):
        th.tt_tdma_cost(-1.0)
    with pytest.raises(TypeError, match="rho"):
        th.tt_tdma_cost("0.5")
    with pytest.raises(TypeError, match="rho"):
        th.tt_tdma_cost(None)
    with pytest.raises(TypeError, match="rho"):
        th.aloha_loss_prob(True, 2)
    with pytest.raises(ValueError, match="t must be"):
        th.single_survival(-0.1)
    with pytest.raises(ValueError, match="delta"):
        th.single_survival(0.1, delta=0.0)
    with pytest.raises(ValueError, match="delta"):
        th.et_interevent_mean(2, delta=-1.0)
    with pytest.raises(TypeError, match="delta"):
        th.et_interevent_mean(2, delta="1")
    with pytest.raises(ValueError, match="n_agents must be an integer >= 1, got 0"):
        th.et_interevent_mean(0)
    with pytest.raises(TypeError, match="n_agents"):
        th.et_interevent_mean(2.0)
    with pytest.raises(TypeError, match="n_agents"):
        th.et_interevent_mean(True)
    with pytest.raises(TypeError, match="n_agents"):
        th.aloha_loss_prob(0.5, "3")
    assert th.et_interevent_mean(np.int64(2)) == th.et_interevent_mean(2)
    with pytest.raises(ValueError, match="loss_prob"):
        th.et_cost_normalized(0.5, 2, 1.0)
    with pytest.raises(ValueError, match="loss_prob"):
        th.tt_cost(1.0, -0.1, 0.0, 2)
    with pytest.raises(ValueError, match="period"):
        th.tt_ideal_cost(0.0, 2)
    with pytest.raises(ValueError, match="mean_delay"):
        th.cost_with_delay(1.0, -1.0, 2)
    with pytest.raises(ValueError, match="mean_interevent"):
        th.cost_with_loss_and_delay(1.0, 0.1, 0.0, 0.0, 2)
    with pytest.raises(ValueError, match="max_agents"):
        th.et_loses_to_tt_from(1)
    with pytest.raises(ValueError, match="h must be"):
        th.bridge_exit_prob(0.0, 0.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="delta"):
        th.bridge_exit_prob(0.0, 0.0, -1.0, 0.1)
    with pytest.raises(TypeError, match="a must"):
        th.bridge_exit_prob("x", 0.0, 1.0, 0.1)
    with pytest.raises(ValueError, match="b must"):
        th.bridge_exit_prob(0.0, float("nan"), 1.0, 0.1)


# ------------------------------------------------------------------------------------------------------------
# Lemma 4: ET vs TT without network effects
# ------------------------------------------------------------------------------------------------------------
def test_et_loses_to_tt_crossing():
    ns = np.arange(2, 201)
    ratios = np.array([th.et_tt_ideal_cost_ratio(int(n)) for n in ns])
    above = ratios > 1.0
    crossings = np.count_nonzero(above[1:] != above[:-1])
    assert crossings == 1  # the ratio crosses 1 exactly once in [2, 200]
    assert not above[0] and above[-1]
    n0_expected = int(ns[np.argmax(above)])
    n0 = th.et_loses_to_tt_from(200)
    assert n0 == n0_expected
    assert th.et_tt_ideal_cost_ratio(n0) > 1.0 >= th.et_tt_ideal_cost_ratio(n0 - 1)
    assert th.et_loses_to_tt_from(n0 - 1) is None
    # ratio 2 I / E[T]^2 equals J_ET / J_TT(T_TT = E[T_ET]) computed from the cost functions
    for n in (2, 40):
        e_t = th.et_interevent_mean(n, 0.9)
        assert th.et_ideal_cost(n, 0.9) / th.tt_ideal_cost(e_t, n) == pytest.approx(th.et_tt_ideal_cost_ratio(n))
    print(f"\nN0 = {n0}")
    print("ratio J_ET/J_TT(T=E[T_ET]) for N in", [1, 2, 3, 6, 12, 24, 36, n0 - 1, n0, 72, 100, 200], ":")
    print([round(th.et_tt_ideal_cost_ratio(n), 6) for n in [1, 2, 3, 6, 12, 24, 36, n0 - 1, n0, 72, 100, 200]])


# ------------------------------------------------------------------------------------------------------------
# Brownian bridge exit probability
# ------------------------------------------------------------------------------------------------------------
def test_bridge_vs_full_image_series():
    rng = np.random.default_rng(11)
    a = rng.uniform(-1, 1, 3000)
    b = rng.uniform(-1, 1, 3000)
    for h in (1e-3, 0.01, 0.1, 0.3, 1.0, 4.0, 30.0):
        got = th.bridge_exit_prob(a, b, 1.0, h)
        ref = ref_bridge_exit_series(a, b, 1.0, h)
        # the reference's (c-a-b)^2-(a-b)^2 form loses ~1e-15/h relative in the exponent; 1e-12 covers it
        assert np.max(np.abs(got - ref)) < 1e-12, h
    # delta other than 1
    got = th.bridge_exit_prob(0.3 * a, 0.3 * b, 0.3, 0.05)
    assert np.max(np.abs(got - ref_bridge_exit_series(0.3 * a, 0.3 * b, 0.3, 0.05))) < 1e-12


def test_bridge_one_sided_limit_and_symmetry():
    # upper barrier near, lower barrier far: P = exp(-2 (D - a)(D - b)/h) up to exp(-2 (D + a)(D + b)/h)
    a = np.array([0.8, 0.9, 0.95, 0.5])
    b = np.array([0.9, 0.7, 0.99, 0.95])
    h = 0.05
    one_sided = np.exp(-2 * (1 - a) * (1 - b) / h)
    got = th.bridge_exit_prob(a, b, 1.0, h)
    assert np.allclose(got, one_sided, rtol=1e-13, atol=0)
    # other barrier very far (delta = 50, start near +50)
    got_far = th.bridge_exit_prob(49.5, 49.8, 50.0, 0.3)
    assert got_far == pytest.approx(math.exp(-2 * 0.5 * 0.2 / 0.3), rel=1e-13)
    # symmetry: reflection x -> -x and time reversal a <-> b
    rng = np.random.default_rng(5)
    aa, bb = rng.uniform(-1, 1, (2, 500))
    p = th.bridge_exit_prob(aa, bb, 1.0, 0.4)
    assert np.allclose(p, th.bridge_exit_prob(-aa, -bb, 1.0, 0.4), atol=1e-15)
    assert np.allclose(p, th.bridge_exit_prob(bb, aa, 1.0, 0.4), atol=1e-15)
    # outside or on the barrier: 1; scalar in -> float out; broadcasting
    assert th.bridge_exit_prob(1.0, 0.0, 1.0, 0.1) == 1.0
    assert th.bridge_exit_prob(0.2, -1.5, 1.0, 0.1) == 1.0
    assert isinstance(th.bridge_exit_prob(0.2, 0.3, 1.0, 0.1), float)
    col, row = np.linspace(-0.9, 0.9, 5)[:, None], np.linspace(-0.9, 0.9, 4)
    grid = th.bridge_exit_prob(col, row, 1.0, np.array([0.1]))
    assert grid.shape == (5, 4)
    assert np.allclose(grid, ref_bridge_exit_series(col, row, 1.0, 0.1), atol=1e-13)
    # array-valued h and delta broadcast too
    hs = np.array([0.05, 0.5, 2.0])
    assert np.allclose(th.bridge_exit_prob(0.1, 0.2, 1.0, hs), ref_bridge_exit_series(0.1, 0.2, 1.0, hs), atol=1e-13)
    ds = np.array([0.5, 1.0, 3.0])
    ref_d = [ref_bridge_exit_series(0.1, 0.2, d, 0.3) for d in ds]
    assert np.allclose(th.bridge_exit_prob(0.1, 0.2, ds, 0.3), ref_d, atol=1e-13)


@pytest.mark.parametrize(
    "a,b,h,seed",
    [(0.3, 0.5, 0.5, 1), (-0.8, 0.9, 0.3, 2), (0.9, 0.95, 0.05, 3), (0.0, 0.0, 1.0, 4)],
)
def test_bridge_vs_simulated_bridges(a, b, h, seed):
    # Brute force: M bridges on a grid of m sub-steps, B(t) = a + (b-a) t/h + W(t) - (t/h) W(h). Given the grid,
    # each sub-step is an independent small bridge; its crossing probability is the *one-sided* textbook formula
    # per barrier (two-barrier interaction inside a sub-step is ~exp(-8/dt) = 0 for dt <= h/256). The estimator
    # 1 - prod(1 - q) is the conditional exit probability given the grid: unbiased, sample-sd standard error.
    rng = np.random.default_rng(seed)
    m_paths, m_sub = 20000, 256
    dt = h / m_sub
    tgrid = np.linspace(0, h, m_sub + 1)
    inc = rng.standard_normal((m_paths, m_sub)) * math.sqrt(dt)
    w = np.concatenate([np.zeros((m_paths, 1)), np.cumsum(inc, axis=1)], axis=1)
    br = a + (b - a) * tgrid / h + w - (tgrid / h) * w[:, -1:]
    x, y = br[:, :-1], br[:, 1:]
    inside = (np.abs(x) < 1) & (np.abs(y) < 1)
    up = np.exp(-2 * np.clip(1 - x, 0, None) * np.clip(1 - y, 0, None) / dt)
    lo = np.exp(-2 * np.clip(1 + x, 0, None) * np.clip(1 + y, 0, None) / dt)
    q = np.where(inside, 1 - (1 - up) * (1 - lo), 1.0)
    est = 1 - np.prod(1 - q, axis=1)
    se = est.std(ddof=1) / math.sqrt(m_paths)
    p = th.bridge_exit_prob(a, b, 1.0, h)
    assert abs(est.mean() - p) < 4.5 * max(se, 1e-12), (est.mean(), p, se)
