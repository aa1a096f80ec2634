"""Statistical checks of the simulator against exact results, gated by the Monte Carlo standard error.

* Time-triggered control (TT) on TDMA, i.e. every agent asking to send at every step, is the paper's scheme:
  only the slot's owner gets through, at its slot start. Theorem 3 then gives the normalised cost
  J / (τN(N−1)) = 1/(2ρ) + 1 exactly, for any dt that divides τ and the slot (the step cost is the exact
  conditional expectation of ∫ xᵀLx, so no discretisation bias); checked through the PettingZoo face (one long
  episode, batch means) and on the batched core (independent copies), at coarse dt = τ and at a fine dt, and
  the two estimates are compared with a two-sample z-test.
* The step cost is unbiased: without communication, from x(0) = 0, E ∫₀ᵀ xᵀLx dt = N(N−1)T²/2.

Every gate is |z| < 4.5 with z = (estimate − exact) / (standard error): a false alarm has probability below
1e-5 per check (seeds are fixed anyway, so the suite is deterministic), while the sample sizes below make the
standard errors 1–2 % of the value through the PettingZoo face and 0.2–0.5 % on the core, so an error of a few
percent in the cost fails the test (a left Riemann sum, for instance, is off by dt/(2τ): 50 % at dt = τ).
"""

from __future__ import annotations

import numpy as np
import pytest

import cnet_env
from cnet_env import ConsensusConfig, ConsensusCore

Z_GATE = 4.5


def theorem3(rho: float) -> float:
    """Theorem 3 of the paper: TT on TDMA at load ρ = τ / T_slot, normalised by τN(N−1)."""
    return 1.0 / (2.0 * rho) + 1.0


def tdma_owner_mask(step: int, slot_steps: int, n_agents: int) -> np.ndarray:
    """Who may start at ``step``: slot q (of ``slot_steps`` steps) belongs to agent q mod N, from its first step."""
    mask = np.zeros(n_agents, dtype=bool)
    if step % slot_steps == 0:
        mask[(step // slot_steps) % n_agents] = True
    return mask


def tt_parallel_env(n_agents: int, rho: float, dt: float, tau: float, n_steps: int, seed: int) -> tuple[float, float]:
    """Run TT through the PettingZoo face for one long episode.

    :return: the normalised cost (mean over the steps after a warm-up) and its batch-means standard error
    """
    slot = tau / rho
    config = ConsensusConfig(n_agents=n_agents, mac="tdma", tau=tau, dt=dt, slot=slot)
    warmup = 5 * config.slot_steps * n_agents  # five TDMA frames: the start from x = 0 is forgotten after one
    env = cnet_env.parallel_env(n_agents=n_agents, mac="tdma", tau=tau, dt=dt, slot=slot, max_cycles=warmup + n_steps)
    env.reset(seed=seed)
    always = dict.fromkeys(env.possible_agents, 1)
    costs = np.empty(warmup + n_steps)
    for k in range(warmup + n_steps):
        _, _, _, _, infos = env.step(always)
        owner = tdma_owner_mask(k, config.slot_steps, n_agents)
        started = np.array([infos[agent]["started"] for agent in env.possible_agents])
        np.testing.assert_array_equal(started, owner, err_msg=f"step {k}: TT must be the owner at its slot start")
        assert infos["agent_0"]["refusals"] == n_agents - owner.sum()
        assert infos["agent_0"]["losses"] == 0
        costs[k] = infos["agent_0"]["cost"]
    assert not env.agents  # the episode ended exactly at the horizon
    normalised = costs[warmup:] / (dt * tau * n_agents * (n_agents - 1))
    # 80 batches, each >= 7 TDMA frames long: much longer than the correlation time (< one frame), so nearly
    # independent
    batches = normalised.reshape(80, -1).mean(axis=1)
    return float(batches.mean()), float(batches.std(ddof=1) / np.sqrt(batches.size))


def tt_core(
    n_agents: int, rho: float, dt: float, tau: float, n_copies: int, n_steps: int, seed: int
) -> tuple[float, float]:
    """Run TT on the batched core.

    :return: the normalised cost (mean over copies of each copy's time average) and its standard error
    """
    config = ConsensusConfig(n_agents=n_agents, mac="tdma", tau=tau, dt=dt, slot=tau / rho)
    core = ConsensusCore(config, n_copies=n_copies)
    core.reset(seed=seed)
    warmup = 5 * config.slot_steps * n_agents
    always = np.ones((n_copies, n_agents), dtype=bool)
    total = np.zeros(n_copies)
    for k in range(warmup + n_steps):
        result = core.step(always)
        owner = tdma_owner_mask(k, config.slot_steps, n_agents)
        assert np.array_equal(result.started, np.broadcast_to(owner, always.shape)), f"step {k}"
        if k >= warmup:
            total += result.cost
    per_copy = total / (n_steps * dt) / (tau * n_agents * (n_agents - 1))
    return float(per_copy.mean()), float(per_copy.std(ddof=1) / np.sqrt(n_copies))


# (ρ, dt, steps of the PettingZoo episode): coarse dt = τ at two loads (slow: the fine case and
# test_baselines.py::test_tt_tdma_matches_theorem_3 check the same formula fast), and one fine dt = τ/5
PARALLEL_CASES = [pytest.param(1.0, 1.0, 12_000, marks=pytest.mark.slow),
                  pytest.param(0.25, 1.0, 12_000, marks=pytest.mark.slow), (0.5, 0.2, 18_000)]


@pytest.mark.parametrize("rho, dt, n_steps", PARALLEL_CASES)
def test_theorem3_through_pettingzoo_and_core(rho: float, dt: float, n_steps: int) -> None:
    tau, n_agents = 1.0, 3
    exact = theorem3(rho)
    pz_mean, pz_se = tt_parallel_env(n_agents, rho, dt, tau, n_steps, seed=2024)
    z_pz = (pz_mean - exact) / pz_se
    assert abs(z_pz) < Z_GATE, f"PettingZoo face: {pz_mean:.4f} ± {pz_se:.4f} vs Theorem 3 {exact} (z = {z_pz:.2f})"
    assert pz_se < 0.025 * exact  # precise enough to catch a bias of ~10 %

    core_steps = round(n_steps / 12)  # 256 copies × 1/12 of the episode: 21 times the simulated time
    core_mean, core_se = tt_core(n_agents, rho, dt, tau, n_copies=256, n_steps=core_steps, seed=7)
    z_core = (core_mean - exact) / core_se
    assert abs(z_core) < Z_GATE, f"core: {core_mean:.4f} ± {core_se:.4f} vs Theorem 3 {exact} (z = {z_core:.2f})"
    z_two = (pz_mean - core_mean) / np.hypot(pz_se, core_se)
    assert abs(z_two) < Z_GATE, f"PettingZoo {pz_mean:.4f} ± {pz_se:.4f} vs core {core_mean:.4f} ± {core_se:.4f}"


@pytest.mark.parametrize("n_agents, rho, dt", [(2, 1.0, 0.5), (5, 0.5, 1.0), (4, 0.2, 0.25), (3, 1.0, 0.1)])
def test_theorem3_on_the_core(n_agents: int, rho: float, dt: float) -> None:
    """Theorem 3's normalised cost does not depend on N or dt; precise core runs (standard error ≈ 0.3–0.5 %)."""
    tau = 1.0
    n_steps = round(200 * tau / dt)
    mean, se = tt_core(n_agents, rho, dt, tau, n_copies=400, n_steps=n_steps, seed=11)
    exact = theorem3(rho)
    assert se < 0.01 * exact
    z = (mean - exact) / se
    assert abs(z) < Z_GATE, f"N={n_agents} ρ={rho} dt={dt}: {mean:.4f} ± {se:.4f} vs {exact} (z = {z:.2f})"


@pytest.mark.parametrize("dt", [1.0, 0.02])
def test_step_cost_is_unbiased_without_communication(dt: float) -> None:
    """No transmission at all from x(0) = 0: E ∫₀ᵀ xᵀLx dt = N(N−1)T²/2, whatever dt (T = 2: 2 coarse steps
    or 100 fine ones). A left (right) Riemann sum at dt = 1 would give half (1.5 times) of it."""
    n_agents, horizon, n_copies = 3, 2.0, 20_000
    core = ConsensusCore(ConsensusConfig(n_agents=n_agents, mac="ideal", tau=dt, dt=dt), n_copies=n_copies)
    core.reset(seed=5)
    silent = np.zeros((n_copies, n_agents), dtype=bool)
    integral = np.zeros(n_copies)
    for _ in range(round(horizon / dt)):
        integral += core.step(silent).cost
    exact = n_agents * (n_agents - 1) * horizon**2 / 2
    mean, se = integral.mean(), integral.std(ddof=1) / np.sqrt(n_copies)
    assert se < 0.01 * exact
    z = (mean - exact) / se
    assert abs(z) < Z_GATE, f"dt={dt}: {mean:.4f} ± {se:.4f} vs {exact} (z = {z:.2f})"
