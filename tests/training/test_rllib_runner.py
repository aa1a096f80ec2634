"""Tests of :mod:`training.rllib_runner` (the array sampling loop of ``--env-runner batched``): skipped where
ray[rllib] is not installed.

* :func:`~training.rllib_runner.chunk_episode` builds the ``MultiAgentEpisode`` that RLlib's own constructor
  builds from the same steps (and ``to_numpy()`` makes of it): same data, dtypes, ids and step offsets;
* the runner's episodes are the env's steps: replaying their actions on a copy of its env, seeded alike, gives
  their rewards exactly and (through a twin of the observation filter fed the same rows) their observations;
  chunks continue across ``sample()`` calls, an episode truncates at ``max_cycles`` and a new one starts in the
  same call; ``get_metrics`` counts the steps and the finished episode's return over its chunks.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="ray[rllib] is not installed (the optional [ray] extra)")

from gymnasium import spaces  # noqa: E402
from ray.rllib.env.multi_agent_episode import MultiAgentEpisode  # noqa: E402
from ray.rllib.utils.metrics import WEIGHTS_SEQ_NO  # noqa: E402

from cnet_env.sim.config import ConsensusConfig  # noqa: E402
from cnet_env.sim.core import OBS_DIM  # noqa: E402
from training import rllib  # noqa: E402
from training.rllib_config import MODULE_ID, RLlibConfig  # noqa: E402
from training.rllib_env import SharedObsFilter  # noqa: E402
from training.rllib_runner import BatchedEnvRunner, _Chunk, chunk_episode  # noqa: E402

LOGP, LOGITS = "action_logp", "action_dist_inputs"


def _synthetic_chunk(n_agents: int, n_steps: int, t0: int) -> _Chunk:
    rng = np.random.default_rng(4)
    agents = [f"c{i // 2}_agent_{i % 2}" for i in range(n_agents)]
    chunk = _Chunk("ep", {a: f"sa_{a}" for a in agents}, t0,
                   [rng.standard_normal((n_agents, OBS_DIM)).astype(np.float32) for _ in range(n_steps + 1)])
    chunk.actions = [rng.integers(0, 2, n_agents) for _ in range(n_steps)]
    chunk.rewards = [rng.standard_normal(n_agents) for _ in range(n_steps)]
    chunk.outputs = {LOGP: [rng.standard_normal(n_agents).astype(np.float32) for _ in range(n_steps)],
                     LOGITS: [rng.standard_normal((n_agents, 2)).astype(np.float32) for _ in range(n_steps)]}
    chunk.weights_seq_no = [7] * n_steps
    return chunk


def _rllibs_own(chunk: _Chunk, agents: list[str], obs_space, action_space, truncated: bool) -> MultiAgentEpisode:
    """The same steps through RLlib's constructor, one dict per step."""
    extra = [{a: {LOGP: chunk.outputs[LOGP][t][j], LOGITS: chunk.outputs[LOGITS][t][j],
                  WEIGHTS_SEQ_NO: chunk.weights_seq_no[t]} for j, a in enumerate(agents)}
             for t in range(len(chunk.actions))]
    return MultiAgentEpisode(
        id_=chunk.episode_id, observations=[dict(zip(agents, o, strict=True)) for o in chunk.observations],
        observation_space=dict.fromkeys(agents, obs_space), action_space=dict.fromkeys(agents, action_space),
        actions=[dict(zip(agents, a, strict=True)) for a in chunk.actions],
        rewards=[dict(zip(agents, r.tolist(), strict=True)) for r in chunk.rewards], extra_model_outputs=extra,
        terminateds=False, truncateds=dict.fromkeys([*agents, "__all__"], True) if truncated else False,
        env_t_started=chunk.env_t_started, agent_t_started=dict.fromkeys(agents, chunk.env_t_started),
        len_lookback_buffer=0, agent_episode_ids=chunk.agent_episode_ids,
        agent_module_ids=dict.fromkeys(agents, MODULE_ID))


@pytest.mark.parametrize(("numpy", "truncated"), [(True, False), (True, True), (False, False)])
def test_chunk_episode_is_rllibs_own_construction(numpy, truncated):
    chunk = _synthetic_chunk(4, 5, t0=3)
    agents = list(chunk.agent_episode_ids)
    obs_space, action_space = spaces.Box(-10, 10, (OBS_DIM,), np.float32), spaces.Discrete(2)
    ours = chunk_episode(chunk, agents, obs_space, action_space, truncated=truncated, numpy=numpy,
                         mapping_fn=None)
    theirs = _rllibs_own(chunk, agents, obs_space, action_space, truncated)
    if numpy:
        theirs.to_numpy()
    assert (ours.id_, ours.env_t_started, ours.env_t, len(ours), ours.agent_steps(), ours.is_truncated,
            ours.is_terminated, ours.is_numpy) == (theirs.id_, theirs.env_t_started, theirs.env_t, len(theirs),
                                                   theirs.agent_steps(), theirs.is_truncated, theirs.is_terminated,
                                                   theirs.is_numpy)
    assert list(ours.agent_episodes) == list(theirs.agent_episodes) == agents
    for agent in agents:
        mine, rllibs = ours.agent_episodes[agent], theirs.agent_episodes[agent]
        assert (mine.id_, mine.module_id, mine.t_started, mine.t, mine.is_truncated, mine.multi_agent_episode_id) \
            == (rllibs.id_, rllibs.module_id, rllibs.t_started, rllibs.t, rllibs.is_truncated,
                rllibs.multi_agent_episode_id)
        assert ours.module_for(agent) == MODULE_ID
        assert ours.env_t_to_agent_t[agent].data == list(theirs.env_t_to_agent_t[agent].data)
        pairs = [(mine.get_observations(), rllibs.get_observations()), (mine.get_actions(), rllibs.get_actions()),
                 (mine.get_rewards(), rllibs.get_rewards()), (mine.get_infos(), rllibs.get_infos())]
        pairs += [(mine.get_extra_model_outputs(key), rllibs.get_extra_model_outputs(key))
                  for key in (LOGP, LOGITS, WEIGHTS_SEQ_NO)]
        for a, b in pairs:
            if numpy and not isinstance(b, list):
                assert isinstance(a, np.ndarray) and a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert mine.get_return() == rllibs.get_return()
    assert ours.get_return() == theirs.get_return()


@pytest.fixture(scope="module")
def runner():
    cfg = RLlibConfig(env=ConsensusConfig(n_agents=2, mac="aloha", max_cycles=6), n_copies=3, n_steps=4,
                            progress_bar=False, eval_after=False, torch_threads=1, init_transmit_prob=0.3)
    rllib.ensure_ray(cfg)
    rllib.register_consensus_env()
    config = rllib.algorithm_config(cfg, seed=5)
    assert config.env_runner_cls is BatchedEnvRunner
    built = BatchedEnvRunner(config=config)
    yield built
    built.stop()


def test_runner_episodes_are_the_envs_steps(runner):
    env = runner.env.envs[0].unwrapped
    twin_env = copy.deepcopy(env)  # before the runner's first reset
    real_filter = runner._obs_filter()
    twin = SharedObsFilter(features=real_filter.features, env=real_filter.env_kwargs, time_cap=real_filter.time_cap,
                           de_mean_to_zero=real_filter.de_mean_to_zero, de_std_to_one=real_filter.de_std_to_one,
                           clip_by_value=real_filter.clip_by_value)
    samples = [runner.sample() for _ in range(3)]  # 4 steps each; episodes of 6 steps
    layout = [[(e.env_t_started, e.env_t, e.is_truncated) for e in sample] for sample in samples]
    assert layout == [[(0, 4, False)], [(4, 6, True), (0, 2, False)], [(2, 6, True)]]
    episodes = [e for sample in samples for e in sample]
    assert episodes[0].id_ == episodes[1].id_ != episodes[2].id_ == episodes[3].id_
    agents = env.possible_agents
    assert all(list(e.agent_episodes) == agents and e.agent_steps() == len(e) * 6 for e in episodes)
    # every observation of the two episodes, and the reset of the third
    assert real_filter._filters[MODULE_ID].running_stats.num_pushes == 6 * (6 + 1) * 2 + 6

    def rows(obs: dict) -> np.ndarray:
        return np.stack([obs[a] for a in agents])

    for start in (0, 2):  # the two episodes, each in two chunks
        obs, _ = twin_env.reset(seed=runner._seed if start == 0 else None)
        expected_obs, expected_rewards = [twin.filter_rows(rows(obs))], []
        for chunk in episodes[start:start + 2]:
            for t in range(len(chunk)):
                action = {a: int(chunk.agent_episodes[a].get_actions(t)) for a in agents}
                obs, rewards, _, truncateds, _ = twin_env.step(action)
                expected_obs.append(twin.filter_rows(rows(obs)))
                expected_rewards.append([rewards[a] for a in agents])
        assert truncateds["__all__"]
        got_obs = np.concatenate([np.stack([c.agent_episodes[a].get_observations() for a in agents], axis=1)[
            (1 if c is episodes[start + 1] else 0):] for c in episodes[start:start + 2]])
        got_rewards = np.concatenate([np.stack([c.agent_episodes[a].get_rewards() for a in agents], axis=1)
                                      for c in episodes[start:start + 2]])
        np.testing.assert_array_equal(got_obs, np.stack(expected_obs))
        np.testing.assert_array_equal(got_rewards, np.array(expected_rewards))
    metrics = runner.get_metrics()
    assert metrics["num_env_steps_sampled_lifetime"].peek() == 12
    assert metrics["num_episodes_lifetime"].peek() == 2
    returns = [sum(c.get_return() for c in episodes[s:s + 2]) for s in (0, 2)]
    assert metrics["episode_return_mean"].peek() == pytest.approx(returns[-1], rel=1e-12)
