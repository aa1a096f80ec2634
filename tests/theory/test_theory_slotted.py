"""ET on slotted ALOHA (slot = τ): the analogues of Lemma 3 and Theorem 4 in :mod:`cnet_env.theory`.

Reference values come from independent routes: closed-form limits (low load), the step-grid sums written out
here, a Monte Carlo of the event law from exactly sampled exit times (no simulator), and the simulator itself
(:class:`cnet_env.sim.core.ConsensusCore`, the fixed-grid evaluation of :mod:`cnet_env.evaluation`). Monte Carlo
gates are |z| < 4.5 with fixed seeds, z = (estimate − formula) / (Monte Carlo standard error).

Simulation runs use ``EventTriggered(delta, one_sender_per_step=False)``: every agent whose trigger fires
requests, as in continuous time, where a trigger does not restart the others' e until the start at the slot
boundary. With the bridge correction each agent's request falls in the step that contains its continuous exit,
and ⌈⌈T/dt⌉/q⌉ = ⌈T/τ⌉, so the starts and their senders have exactly the continuous law at every dt: the
formulas' assumptions hold and no grid bias is expected. Where an assumption does not hold (Lemma 2's
independence of a loss from its own gap's noise; the default same-step tie-break, which removes real
collisions on this channel) the difference is pinned: its sign and a stated band.

``pytest -s`` prints the measured values.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from cnet_env import theory as th
from cnet_env.policies import EventTriggered, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore

try:  # the fixed-grid evaluation (exact for this system at any dt, see the module docstring)
    from cnet_env.evaluation import evaluate_on_grid as evaluate_grid
except ImportError:  # before evaluate() learned to extrapolate dt -> 0, it was the grid evaluation
    from cnet_env.evaluation import evaluate as evaluate_grid

Z_GATE = 4.5
TAU = 1.0


# ------------------------------------------------------------------------------------------------------------
# formula-level checks
# ------------------------------------------------------------------------------------------------------------
SLOTTED = (
    th.slotted_aloha_loss_prob,
    th.slotted_aloha_packet_loss_prob,
    th.slotted_aloha_busy_slot_fraction,
    th.slotted_aloha_achieved_load,
    th.et_slotted_ideal_cost_normalized,
    th.et_slotted_aloha_cost,
    th.et_slotted_aloha_cost_exact,
)


@pytest.mark.parametrize("fn", SLOTTED, ids=lambda f: f.__name__)
def test_slotted_validation_and_vectorisation(fn):
    """Float for a scalar, ndarray of the same shape for an array; bad ``rho``/``n_agents`` name themselves."""
    assert isinstance(fn(0.3, 3), float)
    grid = np.array([[0.1, 0.3], [0.5, 1.0]])
    out = fn(grid, 3)
    assert isinstance(out, np.ndarray) and out.shape == grid.shape
    assert np.allclose(out, [[fn(float(r), 3) for r in row] for row in grid], rtol=0, atol=0)
    for bad in (0.0, -0.1, math.nan, math.inf, 1e-6, [0.2, 0.0]):
        with pytest.raises(ValueError, match="rho"):
            fn(bad, 3)
    with pytest.raises(ValueError, match="n_agents"):
        fn(0.3, 0)
    with pytest.raises(TypeError, match="n_agents"):
        fn(0.3, 2.0)
    with pytest.raises(TypeError, match="rho"):
        fn("0.3", 2)


def test_slotted_one_agent_never_collides():
    """N = 1: one sender, no collision; the cost reduces to the ideal term plus Lemma 1's delay term."""
    rho = np.array([0.1, 0.5, 2.0])
    assert np.all(th.slotted_aloha_loss_prob(rho, 1) == 0.0)
    assert np.all(th.slotted_aloha_packet_loss_prob(rho, 1) == 0.0)
    assert np.allclose(th.slotted_aloha_achieved_load(rho, 1), th.slotted_aloha_busy_slot_fraction(rho, 1))
    ideal = th.et_slotted_ideal_cost_normalized(rho, 1)
    assert np.allclose(th.et_slotted_aloha_cost(rho, 1), ideal + 1.0, rtol=1e-14)
    assert np.allclose(th.et_slotted_aloha_cost_exact(rho, 1), ideal + 1.0, rtol=1e-14)


@pytest.mark.parametrize("n", (2, 3, 6, 12, 72))
def test_slotted_orderings(n):
    """Structural facts that hold for every load: see the docstrings of the functions."""
    rho = np.array([0.05, 0.1, 0.3, 0.5, 1.0, 2.0, 5.0])
    p = th.slotted_aloha_loss_prob(rho, n)
    p_pkt = th.slotted_aloha_packet_loss_prob(rho, n)
    busy = th.slotted_aloha_busy_slot_fraction(rho, n)
    load = th.slotted_aloha_achieved_load(rho, n)
    assert np.all(np.diff(p) > 0) and np.all((p > 0) & (p < 1))
    assert np.all(p_pkt > p)  # a lost slot loses two or more packets
    assert np.all(busy < rho) and np.all(busy <= 1.0) and np.all(np.diff(busy) > 0)
    assert np.all(load > busy)  # E[M] > 1 as soon as collisions are possible
    # throughput = (1 - p) busy <= 1 and the mean number of packets per slot: load = busy * E[M], E[M] <= N
    assert np.all(load <= n * busy)
    # the exact cost exceeds the paper's method (a lost slot's noise is larger than an average gap's)
    assert np.all(th.et_slotted_aloha_cost_exact(rho, n) > th.et_slotted_aloha_cost(rho, n))
    assert np.all(th.et_slotted_aloha_cost(rho, n) > th.et_slotted_ideal_cost_normalized(rho, n) + 1.0)


@pytest.mark.parametrize("n", (2, 6, 72))
def test_slotted_low_load_limits(n):
    """ρ → 0: 1/busy = 1/ρ + 1/2 (Euler–Maclaurin: every derivative of S^N vanishes at 0, so the trapezoid
    error falls faster than any power of τ) and p_SA/ρ → C(N,2) E[T_ET|1] ∫ f² S^{N−2} dt (two exits in one slot), a
    quadrature of the exit density f written here from the image series."""
    for rho, rel in ((0.3, 1e-3), (0.05, 1e-6)):  # the error falls like exp(-c/sqrt(rho)): 3e-8 at 0.05, N = 2
        assert th.slotted_aloha_busy_slot_fraction(rho, n) == pytest.approx(1.0 / (1.0 / rho + 0.5), rel=rel)

    def f(t):  # exit density of one BM from (-1, 1), image series
        k = np.arange(8)
        return float(np.sum((-1.0) ** k * (2 * k + 1) * np.exp(-((2 * k + 1) ** 2) / (2 * t)))) * 2 / math.sqrt(
            2 * math.pi * t**3
        )

    def s(t):
        return float(th.single_survival(t))

    integral, _ = integrate.quad(lambda t: f(t) ** 2 * s(t) ** (n - 2), 1e-9, 40, limit=400, epsabs=1e-14)
    slope = n * (n - 1) / 2 * th.et_interevent_mean(n) * integral
    small = np.array([1e-4, 1e-3])
    ratio = th.slotted_aloha_loss_prob(small, n) / small
    assert ratio[0] == pytest.approx(slope, rel=2e-3)
    assert abs(ratio[0] - slope) < abs(ratio[1] - slope)  # converging as ρ → 0
    print(f"N={n}: p_SA/rho -> {slope:.5f} (rho=1e-4: {ratio[0]:.5f})")


@pytest.mark.parametrize("n", (2, 12))
def test_slotted_ideal_term_is_the_step_grid_sum_with_dt_tau(n):
    """The no-loss term equals the bridge-corrected trigger's exact step-grid sums with dt = τ (the slot wait is
    a coarse monitoring grid): E[G] = τ Σ S(kτ)^N, E[∫e²] = Σ [τ m2(kτ) S^{N−1} + τ²/2 S^N] (Δ = 1)."""
    for rho in (0.2, 1.0):
        tau = rho * th.et_interevent_mean(n)
        t = np.arange(4000) * tau
        t = t[: int(np.searchsorted(-np.asarray(th.single_survival(t)) ** n, -1e-22)) + 2]
        s = np.asarray(th.single_survival(t))
        m2 = np.asarray(th.single_killed_second_moment(t))
        mean_gap = tau * np.sum(s**n)
        state = np.sum(tau * m2 * s ** (n - 1) + 0.5 * tau * tau * s**n)
        assert th.et_slotted_ideal_cost_normalized(rho, n) == pytest.approx(state / (mean_gap * tau), rel=1e-12)
        assert th.slotted_aloha_busy_slot_fraction(rho, n) == pytest.approx(tau / mean_gap, rel=1e-12)


def _sample_exit_times(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Exit times of standard BMs from (−1, 1), by inverting the survival function on a fine grid."""
    u = np.linspace(0.0, 25.0, 250_001)
    s = np.asarray(th.single_survival(u))
    return np.interp(rng.random(shape), s[::-1], u[::-1])


@pytest.mark.parametrize("n, rho", [(2, 0.3), (6, 0.5), (12, 1.0)])
def test_slotted_event_law_monte_carlo(n, rho):
    """The slot law from sampled exit times (no simulator): K = ⌈min T_i/τ⌉, M = #{T_i <= Kτ}.

    Checks the event loss p_SA, the packet loss, the busy-slot fraction τ/E[Kτ], the achieved load and, by
    optional stopping, E[e_1(G)²; lost] = E[1{T_1 <= G, lost}(1 + G − T_1)] + E[m2(G') 1{>= 2 others exit by
    G'}] (G' from agents 2..N; agent 1's survival integrated out), which is the term of
    :func:`et_slotted_aloha_cost_exact` that the paper's method replaces by p_SA E[G].
    """
    rng = np.random.default_rng(20240611 + n)
    samples = 400_000 // n * 2
    tau = rho * th.et_interevent_mean(n)
    times = _sample_exit_times(rng, (samples, n))
    k = np.ceil(times.min(axis=1) / tau)
    g = k * tau
    m = (times <= g[:, None]).sum(axis=1)
    lost = m >= 2

    def z(x, ref):
        return (x.mean() - ref) / (x.std(ddof=1) / math.sqrt(x.size))

    def z_ratio(a, b, ref):
        est = a.sum() / b.sum()
        resid = a - est * b
        return (est - ref) / (resid.std(ddof=1) * math.sqrt(a.size) / b.sum())

    zs = {
        "p_SA": z(lost.astype(float), th.slotted_aloha_loss_prob(rho, n)),
        "packet loss": z_ratio(m * lost, m.astype(float), th.slotted_aloha_packet_loss_prob(rho, n)),
        "E[G]/tau": z(k, 1.0 / th.slotted_aloha_busy_slot_fraction(rho, n)),
        "load": z_ratio(m * TAU, k * TAU, th.slotted_aloha_achieved_load(rho, n)),
    }
    others = times[:, 1:]
    k_o = np.ceil(others.min(axis=1) / tau)
    lost_o = (others <= (k_o * tau)[:, None]).sum(axis=1) >= 2
    piece = np.where((times[:, 0] <= g) & lost, 1.0 + g - times[:, 0], 0.0)
    piece = piece + np.where(lost_o, np.asarray(th.single_killed_second_moment(k_o * tau)), 0.0)
    p = th.slotted_aloha_loss_prob(rho, n)
    q_fail = (th.et_slotted_aloha_cost_exact(rho, n) - th.et_slotted_ideal_cost_normalized(rho, n) - 1.0) * (
        (1.0 - p) * tau
    )
    zs["E[e^2(G); lost]"] = z(piece, q_fail)
    print(f"N={n} rho={rho}: " + ", ".join(f"z({key})={val:+.2f}" for key, val in zs.items()))
    assert all(abs(v) < Z_GATE for v in zs.values()), zs


# ------------------------------------------------------------------------------------------------------------
# simulation
# ------------------------------------------------------------------------------------------------------------
def _config(n: int, q: int) -> ConsensusConfig:
    return ConsensusConfig(n_agents=n, mac="slotted_aloha", tau=TAU, dt=TAU / q)


def _simulate_slots(n: int, rho: float, q: int, one_sender: bool, n_copies: int, n_events: int, seed: int) -> dict:
    """Run the core with the ET policy until every copy has ``n_events`` starts; estimates from those events.

    The episode start restarts every e like a start, so the (gap, number of packets) pairs are i.i.d. from
    t = 0 and the first ``n_events`` of each copy give unbiased ratio estimates.
    """
    config = _config(n, q)
    delta = et_delta_for_load(rho, n, TAU)  # the continuous trigger's load τ/E[T_ET(Δ)] = ρ
    policy = EventTriggered(delta, one_sender_per_step=one_sender)
    core = ConsensusCore(config, n_copies=n_copies)
    obs = core.reset(seed=seed)
    policy.reset(config, n_copies, seed + 1)
    count = np.zeros(n_copies, dtype=np.int64)
    step_at = np.zeros((n_copies, n_events), dtype=np.int64)
    packets = np.zeros((n_copies, n_events), dtype=np.int64)
    step = 0
    while count.min() < n_events:
        result = core.step(policy.act(obs))
        obs = core.observe()
        hit = np.flatnonzero(result.starts > 0)
        hit = hit[count[hit] < n_events]
        if hit.size:
            step_at[hit, count[hit]] = step
            packets[hit, count[hit]] = result.starts[hit]
            count[hit] += 1
        step += 1
    assert np.all(step_at % q == 0)  # starts only at slot boundaries
    span = step_at[:, -1] * config.dt  # the n_events-th start closes the n_events-th gap (from t = 0)
    m = packets.astype(float)
    fail = (m >= 2).astype(float)

    def ratio(a, b):
        est = a.sum() / b.sum()
        resid = a - est * b
        return float(est), float(resid.std(ddof=1) * math.sqrt(a.size) / b.sum())

    out = {}
    out["busy"] = ratio(np.full(n_copies, n_events * TAU), span)
    out["load"] = ratio(m.sum(axis=1) * TAU, span)
    out["p_SA"] = ratio(fail.sum(axis=1), np.full(n_copies, float(n_events)))
    out["packet loss"] = ratio((m * fail).sum(axis=1), m.sum(axis=1))
    return out


EVENT_POINTS = [(2, 0.3, 10), (6, 1.0, 4), (12, 0.5, 20)]


@pytest.mark.parametrize("n, rho, q", EVENT_POINTS)
def test_slotted_simulated_loss_and_load_agree(n, rho, q):
    """Simulated event loss, packet loss, busy-slot fraction and achieved load vs the formulas (|z| < 4.5).

    The assumptions hold here exactly (see the module docstring), including the coarse grids q = 4, 10.
    """
    sim = _simulate_slots(n, rho, q, one_sender=False, n_copies=1024, n_events=40, seed=11 * n + q)
    ref = {
        "busy": th.slotted_aloha_busy_slot_fraction(rho, n),
        "load": th.slotted_aloha_achieved_load(rho, n),
        "p_SA": th.slotted_aloha_loss_prob(rho, n),
        "packet loss": th.slotted_aloha_packet_loss_prob(rho, n),
    }
    zs = {key: (sim[key][0] - ref[key]) / sim[key][1] for key in ref}
    print(
        f"N={n} rho={rho} q={q}: "
        + ", ".join(f"{key} {sim[key][0]:.4f}±{sim[key][1]:.4f} vs {ref[key]:.4f} (z={zs[key]:+.2f})" for key in ref)
    )
    assert all(abs(v) < Z_GATE for v in zs.values()), zs


def test_slotted_default_tie_break_removes_collisions():
    """Pinned difference: ``one_sender_per_step=True`` (the default, made for channels where a start is
    immediate) keeps one of the agents that trigger in the same step. On slotted ALOHA both would be waiting
    for the boundary and collide, so the default rule loses fewer slots than p_SA: at N = 2, ρ = 0.3, q = 10
    (dt = τ/10) 15–17 % fewer (0.079–0.080 vs 0.095). It is a grid effect that shrinks with dt (about 6 % at
    q = 40, measured, not run here). Band: 8–30 % below p_SA; the tie-break-free runs agree (previous test)."""
    n, rho, q = 2, 0.3, 10
    sim = _simulate_slots(n, rho, q, one_sender=True, n_copies=1024, n_events=40, seed=5)
    p = th.slotted_aloha_loss_prob(rho, n)
    est, se = sim["p_SA"]
    print(f"tie-break on: lost slots {est:.4f}±{se:.4f} vs p_SA {p:.4f} ({100 * (est / p - 1):+.1f} %)")
    assert (p - est) / se > 5.0
    assert 0.70 < est / p < 0.92


COST_POINTS = [(2, 0.3, 10), (6, 0.5, 10)]


@pytest.fixture(scope="module")
def simulated_costs() -> dict:
    """Normalised cost of ET on slotted ALOHA (tie-break off), one run per point, ±1 % (s.e.)."""
    out = {}
    for n, rho, q in COST_POINTS:
        delta = et_delta_for_load(rho, n, TAU)
        mean_steps = (TAU / rho + TAU) * q  # ~ E[G] in steps, a bound
        res = evaluate_grid(
            EventTriggered(delta, one_sender_per_step=False),
            _config(n, q),
            n_copies=1024,
            seed=100 + n,
            target_rel_stderr=0.01,
            chunk_steps=int(4 * mean_steps),
            warmup_steps=int(6 * mean_steps),
        )
        out[(n, rho)] = (res.normalized_cost, res.stderr)
    return out


@pytest.mark.parametrize("n, rho, q", COST_POINTS)
def test_slotted_simulated_cost_agrees_with_exact(simulated_costs, n, rho, q):
    """The renewal cost without Lemma 2's independence assumption matches the simulation (|z| < 4.5)."""
    cost, se = simulated_costs[(n, rho)]
    exact = th.et_slotted_aloha_cost_exact(rho, n)
    z = (cost - exact) / se
    print(f"N={n} rho={rho}: simulated {cost:.4f}±{se:.4f}, exact formula {exact:.4f} (z={z:+.2f})")
    assert abs(z) < Z_GATE


@pytest.mark.parametrize("n, rho, q", COST_POINTS)
def test_slotted_paper_method_underestimates(simulated_costs, n, rho, q):
    """Pinned difference: the paper's method (Lemma 2 with p = p_SA, :func:`et_slotted_aloha_cost`) is below
    the simulated cost. Lemma 2 assumes a loss independent of the noise collected before it; on slotted ALOHA
    a lost slot holds two or more exits, so its agents' squared pieces are larger (E[e²(G) | lost] is 1.61 E[G]
    at N = 2, ρ = 0.3 and 1.35 E[G] at N = 6, ρ = 0.5), and every lost slot adds that to the backlog. The
    formula difference is +9.3 % resp. +11.9 %; band 5–15 %, and more than 5 standard errors."""
    cost, se = simulated_costs[(n, rho)]
    paper = th.et_slotted_aloha_cost(rho, n)
    excess = 100 * (cost / paper - 1)
    print(f"N={n} rho={rho}: simulated {cost:.4f}±{se:.4f}, paper's method {paper:.4f} ({excess:+.1f} %)")
    assert (cost - paper) / se > 5.0
    assert 0.05 < cost / paper - 1.0 < 0.15


def test_slotted_costs_are_infinite_where_no_slot_is_delivered():
    """Far above load 1 p_SA rounds to 1 (N = 12, ρ = 20): both costs are infinite (they divided by 1 − p_SA = 0,
    a ZeroDivisionError that ended the command line with a traceback), and finite just below."""
    assert th.slotted_aloha_loss_prob(20.0, 12) == 1.0
    assert math.isinf(th.et_slotted_aloha_cost_exact(20.0, 12)) and math.isinf(th.et_slotted_aloha_cost(20.0, 12))
    assert math.isfinite(th.et_slotted_aloha_cost_exact(2.0, 12)) and math.isfinite(th.et_slotted_aloha_cost(2.0, 12))
    np.testing.assert_array_equal(np.isinf(th.et_slotted_aloha_cost_exact(np.array([0.5, 20.0]), 12)), [False, True])
