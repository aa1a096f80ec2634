"""Reproducibility: whole episodes are functions of (seed, actions), on every face and channel.

Also: different seeds give different episodes; ``reset(seed=s)`` twice reproduces; an unseeded reset after a
seeded one gives a fresh but reproducible episode; copy i of a batched core does not depend on how many copies
run beside it; returned arrays are not aliased to internal buffers; every observation stays in its space.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import pytest
from conftest import (
    CHANNEL_CONFIGS,
    action_sequence,
    assert_same,
    assert_same_copies,
    rewards_of,
    run_copies,
    run_parallel,
)

import cnet_env
from cnet_env import ENV_ID, MAC_NAMES, ConsensusConfig, ConsensusCore

N_STEPS = 600
STEP_FIELDS = (
    "cost", "reward", "attempts", "starts", "refusals", "deferrals", "deliveries", "losses", "collisions",
    "started", "refused", "delivered", "lost",
)  # fmt: skip


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_parallel_env_episode_is_reproducible(mac: str) -> None:
    actions = action_sequence(N_STEPS, 3, seed=1)
    first = run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **CHANNEL_CONFIGS[mac]), actions, seed=42)
    second = run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **CHANNEL_CONFIGS[mac]), actions, seed=42)
    assert len(first) == N_STEPS + 1
    assert_same(first, second)
    # the channel did its thing in this episode (so the comparison covered it)
    totals = {key: sum(entry[4]["agent_0"][key] for entry in first[1:]) for key in ("starts", "losses", "refusals")}
    assert totals["starts"] > 15
    assert (totals["losses"] > 0) == (mac in ("aloha", "slotted_aloha", "bernoulli", "csma"))
    assert (totals["refusals"] > 0) == (mac == "tdma")

    other_seed = run_parallel(cnet_env.parallel_env(max_cycles=N_STEPS, **CHANNEL_CONFIGS[mac]), actions, seed=43)
    assert not np.any(rewards_of(other_seed) == rewards_of(first))


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_core_episode_is_reproducible(mac: str) -> None:
    n_copies = 4
    config = ConsensusConfig(**CHANNEL_CONFIGS[mac])
    actions = action_sequence(N_STEPS, n_copies * 3, seed=2).reshape(N_STEPS, n_copies, 3)

    def run(seed: int) -> list[Any]:
        core = ConsensusCore(config, n_copies=n_copies)
        record: list[Any] = [core.reset(seed=seed)]
        for step_actions in actions:
            result = core.step(step_actions)
            record.append(([getattr(result, name).copy() for name in STEP_FIELDS], core.observe(), core.x.copy()))
        return record

    first, second = run(7), run(7)
    assert_same(first, second)
    different = run(8)
    costs_first = np.array([entry[0][0] for entry in first[1:]])
    costs_different = np.array([entry[0][0] for entry in different[1:]])
    assert not np.any(costs_first == costs_different)
    # the copies of one run are independent: no two copies share their noise
    assert len(np.unique(costs_first[-1])) == n_copies


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_gym_env_episode_is_reproducible(mac: str) -> None:
    actions = action_sequence(N_STEPS, 3, seed=3).astype(np.int8)

    def run(seed: int) -> list[Any]:
        env = gymnasium.make(ENV_ID, max_cycles=N_STEPS, **CHANNEL_CONFIGS[mac])
        record: list[Any] = [env.reset(seed=seed)]
        record.extend(env.step(a) for a in actions)
        return record

    first = run(5)
    assert first[-1][3] is True  # truncated at the horizon
    assert_same(first, run(5))
    assert not np.any(np.array([r[1] for r in first[1:]]) == np.array([r[1] for r in run(6)[1:]]))


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_reset_seeding_sequence(mac: str) -> None:
    """reset(seed=s) twice on one env reproduces; each reset() after it gives a new episode, the same sequence of
    new episodes after every reset(seed=s), and the same on another env seeded the same way (Gymnasium style)."""
    n = 150
    actions = action_sequence(n, 3, seed=4)
    env = cnet_env.parallel_env(max_cycles=n, **CHANNEL_CONFIGS[mac])
    seeded = run_parallel(env, actions, seed=9)
    after_1 = run_parallel(env, actions, seed=None)
    after_2 = run_parallel(env, actions, seed=None)
    assert not np.any(rewards_of(after_1) == rewards_of(seeded))
    assert not np.any(rewards_of(after_2) == rewards_of(after_1))
    assert_same(run_parallel(env, actions, seed=9), seeded)
    assert_same(run_parallel(env, actions, seed=None), after_1)  # the seeded reset restarted the sequence

    twin = cnet_env.parallel_env(max_cycles=n, **CHANNEL_CONFIGS[mac])
    run_parallel(twin, actions[:10], seed=9)  # a shorter first episode: the next seed does not depend on it
    assert_same(run_parallel(twin, actions, seed=None), after_1)
    assert_same(run_parallel(twin, actions, seed=None), after_2)

    # never-seeded envs draw fresh entropy: two of them differ
    fresh_a = run_parallel(cnet_env.parallel_env(max_cycles=n, **CHANNEL_CONFIGS[mac]), actions, seed=None)
    fresh_b = run_parallel(cnet_env.parallel_env(max_cycles=n, **CHANNEL_CONFIGS[mac]), actions, seed=None)
    assert not np.any(rewards_of(fresh_a) == rewards_of(fresh_b))


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_copy_does_not_depend_on_the_number_of_copies(mac: str) -> None:
    """Copy i of a core with R copies equals copy i with R' copies (same seed, same actions for that copy)."""
    n_steps, n_agents, compared = 300, 3, 3
    config = ConsensusConfig(n_agents=n_agents, **CHANNEL_CONFIGS[mac])
    copy_actions = np.stack([action_sequence(n_steps, n_agents, seed=100 + i) for i in range(compared)], axis=1)
    runs = {n_copies: run_copies(config, n_copies, copy_actions) for n_copies in (1, 3, 7)}
    assert_same_copies(runs[1], runs[3], 1)
    assert_same_copies(runs[3], runs[7], 3)
    assert len(np.unique(runs[7][0][-1])) == 3  # the compared copies are distinct from each other


def test_copy_does_not_depend_on_the_stream_block_length() -> None:
    """The random streams refill in blocks whose largest length shrinks with R·N (streams.py): R = 1400 gets
    shorter blocks than R = 1; the first blocks double up to the largest (fewer than twice its steps in all), so
    2100 steps cross refills at different steps; the block length must not change results. Bernoulli uses both
    streams (noise and loss uniforms)."""
    n_steps, n_agents = 2100, 3
    config = ConsensusConfig(n_agents=n_agents, **CHANNEL_CONFIGS["bernoulli"])
    copy_actions = action_sequence(n_steps, n_agents, seed=100)[:, None, :]
    single, many = run_copies(config, 1, copy_actions), run_copies(config, 1400, copy_actions)
    if single[3] is not None and many[3] is not None:

        def refills(largest: int) -> set[int]:  # the steps inside the run at which such a stream refills
            done, block, steps = 0, 0, set()
            while done < n_steps:
                steps.add(done)
                block = min(largest, max(16, 2 * block))
                done += block
            return steps

        assert refills(single[3]) ^ refills(many[3]), "the test no longer crosses different refills"
    assert_same_copies(single, many, 1)


@pytest.mark.parametrize("how", ["pickle", "deepcopy"])
def test_copied_stream_goes_on_alike_across_a_refill(how: str) -> None:
    """A BlockStream hands out per-step views of its buffer, made at each refill; a copy taken mid-block draws what
    the original draws, through its next refill, and neither one's refill changes the other's draws. The views are
    not pickled (they would double the pickle and no longer alias the copy's buffer)."""
    import copy
    import pickle

    from cnet_env.sim.streams import BlockStream

    def make() -> BlockStream:
        return BlockStream([np.random.default_rng(s) for s in (3, 4)], 5, "normal", scale=0.1)

    stream, reference = make(), make()
    block = stream._block
    for _ in range(block // 2):
        stream.draw()
        reference.draw()
    twin = pickle.loads(pickle.dumps(stream)) if how == "pickle" else copy.deepcopy(stream)
    expected = [reference.draw().copy() for _ in range(block + 3)]  # crosses the next refill
    got_twin = [twin.draw().copy() for _ in range(block + 3)]
    got_original = [stream.draw().copy() for _ in range(block + 3)]
    assert all(np.array_equal(a, b) for a, b in zip(expected, got_twin, strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(expected, got_original, strict=True))
    assert len(pickle.dumps(stream)) < 1.2 * stream._buffer.nbytes


@pytest.mark.parametrize("mac", MAC_NAMES)
def test_returned_arrays_are_not_aliased(mac: str) -> None:
    """What step() returned stays as it was after later steps and after the caller reuses its action buffer."""
    core = ConsensusCore(ConsensusConfig(**CHANNEL_CONFIGS[mac]), n_copies=2)
    core.reset(seed=0)
    actions = np.zeros((2, 3), dtype=bool)
    kept = []
    for k in range(40):
        actions[:] = (k % 3) == 0  # a preallocated buffer, overwritten every step
        result = core.step(actions)
        obs = core.observe()
        snapshot = {name: np.array(getattr(result, name), copy=True) for name in STEP_FIELDS}
        kept.append((result, snapshot, obs, obs.copy()))
    for k, (result, snapshot, obs, obs_copy) in enumerate(kept):
        for name in STEP_FIELDS:
            np.testing.assert_array_equal(getattr(result, name), snapshot[name], err_msg=f"step {k} {name}")
        np.testing.assert_array_equal(obs, obs_copy)
    env = cnet_env.parallel_env(**CHANNEL_CONFIGS[mac])
    first_obs, _ = env.reset(seed=0)
    first_copy = {agent: o.copy() for agent, o in first_obs.items()}
    for _ in range(20):
        env.step(dict.fromkeys(env.agents, 1))
    assert_same(first_obs, first_copy)


# ---------------------------------------------------------------------------------------------- spaces
SPACE_CONFIGS = [
    {"n_agents": 3, "tau": 0.05, "dt": 0.01, "slot": 0.07},
    {"n_agents": 5, "tau": 0.5, "dt": 0.5, "slot": 1.0},
]


def assert_all_in_box(space: gymnasium.spaces.Box, batch: np.ndarray) -> None:
    """``space.contains(x)`` for every row x of ``batch`` (vectorised): dtype, shape, bounds (NaN fails them)."""
    assert batch.dtype == space.dtype and batch.shape[1:] == space.shape
    inside = (batch >= space.low) & (batch <= space.high)
    bad = np.flatnonzero(~inside.all(axis=tuple(range(1, batch.ndim))))
    assert bad.size == 0, f"{bad.size} observations out of {space}, first: {batch[bad[0]]}"


@pytest.mark.parametrize("mac", MAC_NAMES)
@pytest.mark.parametrize("config", SPACE_CONFIGS, ids=["fine", "coarse"])
def test_observations_stay_in_their_spaces(mac: str, config: dict[str, Any]) -> None:
    """Over long random episodes (request rates from rare to always), every agent observation lies in
    observation_space(agent), state() in state_space, and the Gym observation in its space; all are finite."""
    n_steps = 500
    env = cnet_env.parallel_env(mac=mac, max_cycles=n_steps, **config)
    gym_env = gymnasium.make(ENV_ID, mac=mac, max_cycles=n_steps, **config)
    n_agents = config["n_agents"]
    rng = np.random.default_rng(0)
    for episode, prob in enumerate((0.02, 0.5, 1.0)):
        obs, _ = env.reset(seed=episode)
        gym_obs, _ = gym_env.reset(seed=episode)
        agent_obs: dict[str, list[np.ndarray]] = {agent: [] for agent in env.possible_agents}
        states, gym_observations = [], []
        for k in range(n_steps + 1):
            for agent, o in obs.items():
                agent_obs[agent].append(o)
            states.append(env.state())
            gym_observations.append(gym_obs)
            if k % 97 == 0:  # the library's own check on a sample; the vectorised one below covers every step
                assert all(o in env.observation_space(agent) for agent, o in obs.items())
                assert states[-1] in env.state_space and gym_obs in gym_env.observation_space
            if k == n_steps:
                break
            joint = rng.random(n_agents) < prob
            obs, *_ = env.step(dict(zip(env.agents, joint.astype(int), strict=True)))
            gym_obs, *_ = gym_env.step(joint.astype(np.int8))
        assert not env.agents
        for agent, batch in agent_obs.items():
            assert_all_in_box(env.observation_space(agent), np.array(batch))
        assert_all_in_box(env.state_space, np.array(states))
        assert_all_in_box(gym_env.observation_space, np.array(gym_observations))
        # the unbounded entries must still be finite (±inf lies in a Box(−inf, inf) but no learner can use it)
        for batch in (*agent_obs.values(), states, gym_observations):
            assert np.all(np.isfinite(np.array(batch))), f"non-finite observation (request rate {prob})"
