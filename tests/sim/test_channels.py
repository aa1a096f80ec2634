"""Hand-built channel scenarios with exact expected outcomes, driven through :class:`ConsensusCore`.

Each scenario schedules chosen transmission requests and checks, step by step, what docs/model.md promises: which
requests start, are refused or deferred; which packets collide or get lost; that a packet arrives exactly τ
after it started; what the arrival does to the states; what every agent observes. Most scenarios use
``dt = 1`` and ``τ = 3`` steps so the step numbers in the assertions read directly as times.

Time line (``core.py``): the observation of step k is taken at k·dt (after the arrivals due then); a request
at step k starts at k·dt and its packet arrives at the end of step k + τ/dt − 1, i.e. at (k + τ/dt)·dt.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import W, agents_mask, assert_no_jump, counts, drive, events, make_core

from cnet_env import MAC_NAMES
from cnet_env.sim.core import (
    OBS_ACCESS_WAIT,
    OBS_BUSY,
    OBS_CAN_START,
    OBS_E,
    OBS_E_STEP_START,
    OBS_OWN_IN_FLIGHT,
    OBS_PENDING,
    OBS_TIME_SINCE_ARRIVAL,
    OBS_TIME_SINCE_START,
)

# ---------------------------------------------------------------------------------------------- pure ALOHA


def test_aloha_overlapping_sends_collide() -> None:
    """Agent 0 sends at W (channel [W, W+3)), agent 1 at W+2 (channel [W+2, W+5)): overlap, both are lost."""
    n = W + 8
    trace = drive(make_core(mac="aloha"), {W: [0], W + 2: [1]}, n_steps=n)
    assert counts(trace, "starts") == events(n, {W: 1, W + 2: 1})
    assert counts(trace, "losses") == events(n, {W + 2: 1, W + 4: 1})  # due at the ends of steps W+2 and W+4
    assert counts(trace, "collisions") == counts(trace, "losses")
    assert counts(trace, "deliveries") == [0] * n
    np.testing.assert_array_equal(trace.results[W + 2].lost[0], agents_mask(3, 0))
    np.testing.assert_array_equal(trace.results[W + 4].lost[0], agents_mask(3, 1))
    assert_no_jump(trace, range(n))
    # nothing ever arrived: the time since the last arrival is the time since the episode start
    for k, obs in enumerate(trace.obs):
        np.testing.assert_array_equal(obs[0, :, OBS_TIME_SINCE_ARRIVAL], np.float32(k * 1.0))


def test_aloha_sends_tau_apart_both_arrive() -> None:
    """Agent 0 at W (channel [W, W+3)), agent 1 at W+3: the intervals touch but do not overlap; both arrive."""
    n = W + 8
    trace = drive(make_core(mac="aloha"), {W: [0], W + 3: [1]}, n_steps=n)
    assert counts(trace, "deliveries") == events(n, {W + 2: 1, W + 5: 1})
    assert counts(trace, "losses") == [0] * n and counts(trace, "collisions") == [0] * n
    np.testing.assert_array_equal(trace.results[W + 2].delivered[0], agents_mask(3, 0))
    np.testing.assert_array_equal(trace.results[W + 5].delivered[0], agents_mask(3, 1))
    assert_no_jump(trace, [k for k in range(n) if k not in (W + 2, W + 5)])
    for k in (W + 2, W + 5):
        assert not np.allclose(trace.x_after[k], trace.x_before[k] + trace.increments[k])


def test_aloha_same_step_sends_collide() -> None:
    n = W + 5
    trace = drive(make_core(mac="aloha"), {W: [0, 1]}, n_steps=n)
    assert counts(trace, "starts") == events(n, {W: 2})
    assert counts(trace, "losses") == events(n, {W + 2: 2}) and counts(trace, "collisions") == events(n, {W + 2: 2})
    np.testing.assert_array_equal(trace.results[W + 2].lost[0], agents_mask(3, 0, 1))
    assert counts(trace, "deliveries") == [0] * n
    assert_no_jump(trace, range(n))


def test_aloha_send_into_collided_packet_collides() -> None:
    """0 at W and 1 at W+1 collide; 1's spoiled packet still occupies [W+1, W+4), so 2's send at W+3 is lost too.

    Agent 0's send at W+6 finds the channel free and arrives.
    """
    n = W + 10
    trace = drive(make_core(mac="aloha"), {W: [0], W + 1: [1], W + 3: [2], W + 6: [0]}, n_steps=n)
    assert counts(trace, "losses") == events(n, {W + 2: 1, W + 3: 1, W + 5: 1})
    assert counts(trace, "collisions") == counts(trace, "losses")
    assert counts(trace, "deliveries") == events(n, {W + 8: 1})
    np.testing.assert_array_equal(trace.results[W + 5].lost[0], agents_mask(3, 2))
    np.testing.assert_array_equal(trace.results[W + 8].delivered[0], agents_mask(3, 0))
    assert_no_jump(trace, range(W + 8))
    # the channel looked busy at W+3 though the packet on it had already collided (the one-bit side channel)
    assert trace.obs[W + 3][0, 0, OBS_BUSY] == 1


def test_aloha_send_as_collided_packet_leaves_arrives() -> None:
    """0 at W and 1 at W+1 collide; 1's packet leaves the channel at W+4, so 2's send at W+4 arrives."""
    n = W + 8
    trace = drive(make_core(mac="aloha"), {W: [0], W + 1: [1], W + 4: [2]}, n_steps=n)
    assert counts(trace, "losses") == events(n, {W + 2: 1, W + 3: 1})
    assert counts(trace, "deliveries") == events(n, {W + 6: 1})


def test_aloha_collision_is_invisible_until_the_packet_is_due() -> None:
    """Nothing tells a sender its packet collided: until the first packet is due, every observation on ALOHA
    (where 0 at W and 1 at W+1 collide) equals the one on the ideal channel (where both arrive)."""
    schedule = {W: [0], W + 1: [1]}
    aloha = drive(make_core(mac="aloha"), schedule, n_steps=W + 6, seed=5)
    ideal = drive(make_core(mac="ideal"), schedule, n_steps=W + 6, seed=5)
    for k in range(W + 3):  # observations up to time W+2; the first packet is due at time W+3
        np.testing.assert_array_equal(aloha.obs[k], ideal.obs[k])
    assert not np.array_equal(aloha.obs[W + 3], ideal.obs[W + 3])  # then the ideal packet arrived, the other not
    assert ideal.obs[W + 3][0, 0, OBS_TIME_SINCE_ARRIVAL] == 0
    assert aloha.obs[W + 3][0, 0, OBS_TIME_SINCE_ARRIVAL] == W + 3


# ---------------------------------------------------------------------------------------------- TDMA
def tdma_owner(step: int, slot_steps: int, n_agents: int) -> int | None:
    """The agent allowed to start at ``step`` (slot q belongs to agent q mod N), or None between slot starts."""
    return (step // slot_steps) % n_agents if step % slot_steps == 0 else None


def test_tdma_refuses_non_owner_and_off_slot_requests() -> None:
    """Slots of 2 steps (frame 6): owner of step 0 is agent 0, of step 2 agent 1, of step 4 agent 2, then 0."""
    trace = drive(make_core(mac="tdma", tau=1.0, slot=2.0), {3: [1], 4: [0], 6: [0], 8: [1], 9: [0, 1, 2]}, 11)
    assert counts(trace, "attempts") == [0, 0, 0, 1, 1, 0, 1, 0, 1, 3, 0]
    assert counts(trace, "refusals") == [0, 0, 0, 1, 1, 0, 0, 0, 0, 3, 0]
    assert counts(trace, "starts") == [0, 0, 0, 0, 0, 0, 1, 0, 1, 0, 0]
    np.testing.assert_array_equal(trace.results[3].refused[0], agents_mask(3, 1))  # owner, off its slot start
    np.testing.assert_array_equal(trace.results[4].refused[0], agents_mask(3, 0))  # not the owner
    np.testing.assert_array_equal(trace.results[6].started[0], agents_mask(3, 0))  # owner at its slot start
    np.testing.assert_array_equal(trace.results[8].started[0], agents_mask(3, 1))
    assert counts(trace, "losses") == [0] * 11
    assert counts(trace, "deliveries") == [0, 0, 0, 0, 0, 0, 1, 0, 1, 0, 0]  # τ = 1 step
    for k in (3, 4, 9):  # a refused request sends nothing: nothing in flight, e keeps running, no jump
        assert not trace.results[k].started.any()
        e_running = (trace.e_before[k] + trace.increments[k])[0]
        np.testing.assert_array_equal(trace.obs[k + 1][0, :, OBS_E], e_running.astype(np.float32))
        assert np.all(trace.e_before[k] != 0)
        np.testing.assert_array_equal(trace.x_after[k], trace.x_before[k] + trace.increments[k])
    # e restarts from 0 for everyone at the accepted starts
    for k in (6, 8):
        np.testing.assert_array_equal(trace.obs[k + 1][0, :, OBS_E], trace.increments[k][0].astype(np.float32))


@pytest.mark.parametrize("tau_steps, slot_steps, n_agents", [(1, 1, 3), (2, 3, 4), (3, 3, 2)])
def test_tdma_everyone_always_requesting(tau_steps: int, slot_steps: int, n_agents: int) -> None:
    """With every agent requesting at every step, exactly the owner starts at each slot start; nothing is lost."""
    n_steps, n_copies = 6 * slot_steps * n_agents, 2
    core = make_core(n_copies, mac="tdma", n_agents=n_agents, tau=float(tau_steps), slot=float(slot_steps))
    trace = drive(core, lambda k: np.ones((n_copies, n_agents), bool), n_steps)
    for k, result in enumerate(trace.results):
        owner = tdma_owner(k, slot_steps, n_agents)
        expected = agents_mask(n_agents) if owner is None else agents_mask(n_agents, owner)
        for copy in range(n_copies):
            np.testing.assert_array_equal(result.started[copy], expected, err_msg=f"step {k}")
            np.testing.assert_array_equal(result.refused[copy], ~expected, err_msg=f"step {k}")
        if k >= tau_steps - 1:
            np.testing.assert_array_equal(result.delivered, trace.results[k - tau_steps + 1].started)
    assert trace.series("losses").sum() == 0 and trace.series("collisions").sum() == 0


def test_tdma_access_observations() -> None:
    """can_start is 1 exactly at the agent's own slot start; access_wait is the time until it."""
    n_agents, slot_steps, dt = 3, 2, 0.5
    core = make_core(mac="tdma", n_agents=n_agents, tau=0.5, dt=dt, slot=slot_steps * dt)
    trace = drive(core, {}, n_steps=3 * slot_steps * n_agents)
    frame = slot_steps * n_agents
    for k, obs in enumerate(trace.obs):
        for i in range(n_agents):
            wait_steps = next(w for w in range(frame) if tdma_owner(k + w, slot_steps, n_agents) == i)
            assert obs[0, i, OBS_CAN_START] == float(wait_steps == 0)
            assert obs[0, i, OBS_ACCESS_WAIT] == pytest.approx(wait_steps * dt)
            assert obs[0, i, OBS_PENDING] == 0


def test_tdma_never_loses_under_random_traffic() -> None:
    n_copies, n_agents = 16, 4
    rng = np.random.default_rng(1)
    core = make_core(n_copies, mac="tdma", n_agents=n_agents, tau=2.0, slot=3.0)
    trace = drive(core, lambda k: rng.random((n_copies, n_agents)) < 0.5, n_steps=600)
    assert trace.series("losses").sum() == 0 and trace.series("collisions").sum() == 0
    np.testing.assert_array_equal(trace.series("attempts"), trace.series("starts") + trace.series("refusals"))
    assert trace.series("starts").sum() > 0.9 * n_copies * 600 / 3 * 0.5  # the owners did get through


# ---------------------------------------------------------------------------------------------- Bernoulli
def test_bernoulli_without_loss_probability_loses_nothing() -> None:
    n_copies = 32
    core = make_core(n_copies, mac="bernoulli", loss_prob=0.0)
    trace = drive(core, lambda k: np.ones((n_copies, 3), bool), n_steps=200)  # overlapping packets galore
    assert trace.series("losses").sum() == 0
    assert trace.series("deliveries").sum() == trace.series("starts").sum() - core.in_flight.sum() > 0


@pytest.mark.parametrize("loss_prob", [0.3, 0.95, 0.999])
@pytest.mark.parametrize("tau_steps", [1, 3])
def test_bernoulli_loss_rate(loss_prob: float, tau_steps: int) -> None:
    """Every packet is lost with probability p whatever the timing (overlapping or not): a binomial z-test.

    n ≈ 24 000 packets: the standard deviation of the loss count is √(n p (1 − p)) (≈ 71 at p = 0.3, 34 at 0.95,
    4.9 at 0.999); |z| < 4.5 fails a wrong rate by a few tenths of a percent, flakes with probability < 1e-5.
    """
    n_copies, n_steps = 80, 100
    core = make_core(n_copies, mac="bernoulli", loss_prob=loss_prob, tau=float(tau_steps))
    trace = drive(core, lambda k: np.ones((n_copies, 3), bool), n_steps=n_steps, seed=17)
    losses = trace.series("losses").sum()
    due = losses + trace.series("deliveries").sum()
    assert due == 3 * n_copies * (n_steps - tau_steps + 1)
    z = (losses - due * loss_prob) / np.sqrt(due * loss_prob * (1 - loss_prob))
    assert abs(z) < 4.5, f"loss rate {losses / due:.5f} vs p = {loss_prob} (z = {z:.2f})"
    assert trace.series("collisions").sum() == 0  # losses are drawn, not caused by overlap


# ---------------------------------------------------------------------------------------------- slotted ALOHA
def test_slotted_aloha_defers_to_the_next_slot_start() -> None:
    """Slots of τ = 3 steps: a request at 1 waits (pending), starts at 3 without a new request, arrives at 6."""
    trace = drive(make_core(mac="slotted_aloha"), {1: [0]}, n_steps=8)
    assert counts(trace, "attempts") == [0, 1, 0, 0, 0, 0, 0, 0]
    assert counts(trace, "starts") == [0, 0, 0, 1, 0, 0, 0, 0]
    np.testing.assert_array_equal(trace.results[3].started[0], agents_mask(3, 0))
    assert counts(trace, "deliveries") == [0, 0, 0, 0, 0, 1, 0, 0]
    pending = np.array([obs[0, :, OBS_PENDING] for obs in trace.obs])
    np.testing.assert_array_equal(pending[:, 0], [0, 0, 1, 1, 0, 0, 0, 0, 0])
    assert not pending[:, 1:].any()
    for k, obs in enumerate(trace.obs):  # slot phase: can start at multiples of 3, else wait until the next one
        np.testing.assert_array_equal(obs[0, :, OBS_CAN_START], float(k % 3 == 0))
        np.testing.assert_allclose(obs[0, :, OBS_ACCESS_WAIT], (-k) % 3)
    # e restarts at the actual start (3), not at the request (1)
    e_running = (trace.e_before[1] + trace.increments[1])[0]
    np.testing.assert_array_equal(trace.obs[2][0, :, OBS_E], e_running.astype(np.float32))
    np.testing.assert_array_equal(trace.obs[4][0, :, OBS_E], trace.increments[3][0].astype(np.float32))


def test_slotted_aloha_two_requests_in_one_slot_collide() -> None:
    trace = drive(make_core(mac="slotted_aloha"), {1: [0], 2: [1]}, n_steps=8)
    assert counts(trace, "starts") == [0, 0, 0, 2, 0, 0, 0, 0]
    assert counts(trace, "losses") == [0, 0, 0, 0, 0, 2, 0, 0]
    assert counts(trace, "collisions") == counts(trace, "losses")
    assert counts(trace, "deliveries") == [0] * 8
    assert_no_jump(trace, range(8))


def test_slotted_aloha_two_starts_at_a_slot_start_collide() -> None:
    trace = drive(make_core(mac="slotted_aloha"), {3: [0, 2]}, n_steps=7)
    assert counts(trace, "losses") == [0, 0, 0, 0, 0, 2, 0]
    np.testing.assert_array_equal(trace.results[5].lost[0], agents_mask(3, 0, 2))


def test_slotted_aloha_repeated_requests_are_one() -> None:
    trace = drive(make_core(mac="slotted_aloha"), {1: [0], 2: [0]}, n_steps=7)
    assert counts(trace, "attempts") == [0, 1, 1, 0, 0, 0, 0]
    assert counts(trace, "starts") == [0, 0, 0, 1, 0, 0, 0]
    assert counts(trace, "deliveries") == [0, 0, 0, 0, 0, 1, 0] and sum(counts(trace, "losses")) == 0


def test_slotted_aloha_different_slots_do_not_collide() -> None:
    trace = drive(make_core(mac="slotted_aloha"), {0: [0], 3: [1], 5: [2]}, n_steps=12)
    assert counts(trace, "starts") == [1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 0]
    assert counts(trace, "deliveries") == [0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0, 0]
    assert sum(counts(trace, "losses")) == 0


# ---------------------------------------------------------------------------------------------- ideal
def test_ideal_never_loses_and_delivers_after_tau() -> None:
    n_copies, n_agents, tau_steps = 16, 4, 3
    rng = np.random.default_rng(2)
    core = make_core(n_copies, mac="ideal", n_agents=n_agents, tau=float(tau_steps))
    trace = drive(core, lambda k: rng.random((n_copies, n_agents)) < 0.4, n_steps=500)
    assert trace.series("losses").sum() == 0 and trace.series("collisions").sum() == 0
    assert trace.series("refusals").sum() == 0
    started, delivered = trace.series("started"), trace.series("delivered")
    np.testing.assert_array_equal(started, trace.series("refused") | started)  # (no refusals at all)
    np.testing.assert_array_equal(delivered[tau_steps - 1 :], started[: 500 - tau_steps + 1])
    assert not delivered[: tau_steps - 1].any()


# ---------------------------------------------------------------------------------------------- every channel
def single_send(mac: str, tau_steps: int, n_agents: int, warmup: int) -> tuple[int, int]:
    """A (step, agent) at which a lone request on ``mac`` starts at once (TDMA slot = τ: owner at slot start)."""
    step = tau_steps * -(-warmup // tau_steps)  # a multiple of τ: a slot start for TDMA and slotted ALOHA
    agent = (step // tau_steps) % n_agents if mac == "tdma" else 1
    return step, agent


def lossless(mac: str) -> dict:
    return {"mac": mac, "loss_prob": 0.0} if mac == "bernoulli" else {"mac": mac}


@pytest.mark.parametrize("mac", MAC_NAMES)
@pytest.mark.parametrize("tau_steps", [1, 2, 5])
def test_arrival_resets_to_stale_consensus(mac: str, tau_steps: int) -> None:
    """A lone packet of agent j started at s arrives exactly τ later; then x_i = x_j(s) + (noise of i since s) for
    every i (x_j too), so every difference x_i − x_k is the noise i and k collected since s, up to round-off."""
    n_agents, dt = 4, 0.5
    core = make_core(n_agents=n_agents, tau=tau_steps * dt, dt=dt, **lossless(mac))
    s, j = single_send(mac, tau_steps, n_agents, warmup=6)
    trace = drive(core, {s: [j]}, n_steps=s + tau_steps + 3, seed=3)
    arrival = s + tau_steps - 1  # the step at whose end the packet arrives
    deliveries = counts(trace, "deliveries")
    assert deliveries == [int(k == arrival) for k in range(len(deliveries))]
    np.testing.assert_array_equal(trace.results[arrival].delivered[0], agents_mask(n_agents, j))
    noise = np.sum(trace.increments[s : arrival + 1], axis=0)[0]
    x_send, x_arrived = trace.x_before[s][0], trace.x_after[arrival][0]
    assert np.ptp(x_send) > 0.5  # the warm-up spread the states, so the jump is not trivial
    np.testing.assert_allclose(x_arrived, x_send[j] + noise, rtol=0, atol=1e-12)
    differences = x_arrived[:, None] - x_arrived[None, :]
    np.testing.assert_allclose(differences, noise[:, None] - noise[None, :], rtol=0, atol=1e-12)
    assert_no_jump(trace, [k for k in range(len(trace.results)) if k != arrival])
    assert trace.obs[arrival + 1][0, 0, OBS_TIME_SINCE_ARRIVAL] == 0
    assert trace.obs[arrival + 2][0, 0, OBS_TIME_SINCE_ARRIVAL] == np.float32(dt)


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_start_observations(mac: str) -> None:
    """At a start at s: e restarts from 0 for every agent; the channel is seen busy at every decision instant in
    (s, s + τ) and free at s + τ; own_in_flight marks the sender only; time_since_start counts from s."""
    n_agents, tau_steps, dt = 3, 4, 0.25
    core = make_core(n_agents=n_agents, tau=tau_steps * dt, dt=dt, **lossless(mac))
    s, j = single_send(mac, tau_steps, n_agents, warmup=5)
    n_steps = s + 2 * tau_steps
    trace = drive(core, {s: [j]}, n_steps=n_steps, seed=4)
    for k in range(n_steps):
        obs_next = trace.obs[k + 1][0]
        if k == s:  # everyone's e restarted at s: it is the noise of this one step, and was 0 at its start
            np.testing.assert_array_equal(obs_next[:, OBS_E], trace.increments[k][0].astype(np.float32))
            np.testing.assert_array_equal(obs_next[:, OBS_E_STEP_START], 0)
        else:
            e_expected = trace.e_before[k][0] + trace.increments[k][0]
            np.testing.assert_array_equal(obs_next[:, OBS_E], e_expected.astype(np.float32))
            np.testing.assert_array_equal(obs_next[:, OBS_E_STEP_START], trace.e_before[k][0].astype(np.float32))
    for k, obs in enumerate(trace.obs):
        in_flight = s < k < s + tau_steps
        np.testing.assert_array_equal(obs[0, :, OBS_BUSY], float(in_flight), err_msg=f"busy at step {k}")
        np.testing.assert_array_equal(obs[0, :, OBS_OWN_IN_FLIGHT], agents_mask(n_agents, j) & in_flight)
        since_start = (k - s) * dt if k > s else k * dt
        np.testing.assert_allclose(obs[0, :, OBS_TIME_SINCE_START], since_start, rtol=1e-6)
    assert np.all(trace.e_before[s] != 0)  # so the reset to 0 above was a real reset


# Successful packets can overlap in flight (or start together) only where nothing collides: ideal and bernoulli.
OVERLAP_CHANNELS = [{"mac": "ideal"}, {"mac": "bernoulli", "loss_prob": 0.0}]


@pytest.mark.parametrize("channel", OVERLAP_CHANNELS, ids=["ideal", "bernoulli"])
@pytest.mark.parametrize("schedule", [{W: [0, 2]}, {W: [0], W + 1: [2]}], ids=["same_step", "overlapping"])
def test_every_arrival_resets_to_stale_consensus(channel: dict, schedule: dict[int, list[int]]) -> None:
    """docs/model.md: right after an arrival every difference x_i − x_k equals the noise i and k collected since the
    packet's start s, also when another packet started at s or arrived in between (on channels that let
    packets overlap). Checked after every arrival."""
    n_agents, tau_steps = 4, 3
    trace = drive(make_core(n_agents=n_agents, tau=float(tau_steps), **channel), schedule, n_steps=W + 8, seed=8)
    for s in schedule:
        arrival = s + tau_steps - 1
        assert counts(trace, "deliveries")[arrival] == len(schedule[s])
        noise = np.sum(trace.increments[s : arrival + 1], axis=0)[0]
        x = trace.x_after[arrival][0]
        np.testing.assert_allclose(
            x[:, None] - x[None, :], noise[:, None] - noise[None, :], rtol=0, atol=1e-12,
            err_msg=f"differences after the arrival of the packet(s) started at step {s}",
        )


@pytest.mark.parametrize("channel", OVERLAP_CHANNELS, ids=["ideal", "bernoulli"])
def test_frequent_overlapping_packets_keep_the_states_bounded(channel: dict) -> None:
    """With frequent traffic the agents hear from each other all the time, so they must stay close: over 10 time
    units the spread max_i x_i − min_i x_i stays below 20 (without any communication its sd is ≈ 3; with the
    docs/model.md reset it is the noise since a recent start, well below 1)."""
    n_agents, n_steps = 3, 1000
    rng = np.random.default_rng(0)
    core = make_core(n_agents=n_agents, tau=0.05, dt=0.01, **channel)
    trace = drive(core, lambda k: rng.random((1, n_agents)) < 0.1, n_steps=n_steps)
    spread = np.array([np.ptp(x) for x in trace.x_after])
    assert trace.series("deliveries").sum() > 100
    assert np.all(np.isfinite(spread)) and spread.max() < 20, f"spread reached {spread.max():.3g}"


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_state_is_centred_positions_then_observations(mac: str) -> None:
    core = make_core(2, mac=mac, n_agents=3)
    drive(core, lambda k: np.full((2, 3), k % 4 == 0), n_steps=13, seed=1)
    state = core.state()
    np.testing.assert_allclose(state[:, :3], (core.x - core.x.mean(axis=1, keepdims=True)), rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(state[:, 3:], core.observe().reshape(2, -1))
