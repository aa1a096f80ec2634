"""The env runner of ``--env-runner batched``: RLlib's ``MultiAgentEnvRunner`` with a sampling loop over arrays.

:class:`BatchedEnvRunner` drives the :class:`~training.rllib_env.BatchedConsensusEnv` of its runner directly: per
step ONE observation filter call, ONE forward pass of the shared module, ONE action draw and ONE core step; the
``MultiAgentEpisode`` chunks are built once per ``sample()`` call (docs/distributed.md, "The batched core under
RLlib"). Weights, connector states, callbacks and ``get_metrics`` are RLlib's.

Every other case (no batched env, episode-count sampling, random actions) is RLlib's own ``_sample``.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from training.rllib_config import MODULE_ID, RLLIB_MISSING
from training.rllib_env import BatchedConsensusEnv, SharedObsFilter

try:
    import torch
    from ray.rllib.core.columns import Columns
    from ray.rllib.env.multi_agent_env_runner import MultiAgentEnvRunner
    from ray.rllib.env.multi_agent_episode import MultiAgentEpisode
    from ray.rllib.env.single_agent_episode import SingleAgentEpisode
    from ray.rllib.env.utils.infinite_lookback_buffer import InfiniteLookbackBuffer
    from ray.rllib.utils.metrics import (
        NUM_AGENT_STEPS_SAMPLED,
        NUM_AGENT_STEPS_SAMPLED_LIFETIME,
        NUM_ENV_STEPS_SAMPLED,
        NUM_ENV_STEPS_SAMPLED_LIFETIME,
        NUM_EPISODES,
        NUM_EPISODES_LIFETIME,
        NUM_MODULE_STEPS_SAMPLED,
        NUM_MODULE_STEPS_SAMPLED_LIFETIME,
        WEIGHTS_SEQ_NO,
    )
except ImportError as _exc:  # pragma: no cover - exercised where ray is missing
    raise ImportError(RLLIB_MISSING.format(error=_exc)) from _exc


@dataclass
class _Chunk:
    """The episode in progress: its ids, where its current chunk started, and the chunk's arrays so far."""

    episode_id: str
    agent_episode_ids: dict[str, str]
    env_t_started: int
    #: ``T + 1`` filtered observations ``(M, OBS_DIM)``, the first being the chunk's start
    observations: list[np.ndarray]
    actions: list[np.ndarray] = field(default_factory=list)
    rewards: list[np.ndarray] = field(default_factory=list)
    #: per column of the module's output (``action_dist_inputs``, ``action_logp``, ...), ``T`` arrays
    outputs: dict[str, list[np.ndarray]] = field(default_factory=dict)
    weights_seq_no: list[int] = field(default_factory=list)


class BatchedEnvRunner(MultiAgentEnvRunner):
    """``MultiAgentEnvRunner`` whose step-count sampling of a :class:`~training.rllib_env.BatchedConsensusEnv` runs
    on arrays (see the module docstring). The returned episodes are RLlib's ``MultiAgentEpisode``: one per
    runner and episode chunk, with every agent ``c<copy>_agent_<i>`` in it, as RLlib's loop returns them."""

    _chunk: _Chunk | None = None
    _needs_initial_reset: bool  # RLlib's: the first reset takes the runner's seed

    def _batched_env(self) -> BatchedConsensusEnv | None:
        """The runner's one batched env, or ``None`` (then RLlib's loop samples)."""
        envs = getattr(self.env, "envs", None)
        if envs is None or len(envs) != 1:
            return None
        inner = envs[0].unwrapped
        return inner if isinstance(inner, BatchedConsensusEnv) else None

    def _obs_filter(self) -> SharedObsFilter | None:
        """The env-to-module pipeline's :class:`~training.rllib_env.SharedObsFilter` (``None``: raw observations)."""
        for piece in getattr(self._env_to_module, "connectors", []):
            if isinstance(piece, SharedObsFilter):
                return piece
        return None

    def _sample(self, *, num_timesteps: int | None = None, num_episodes: int | None = None, explore: bool,
                random_actions: bool = False, force_reset: bool = False) -> list[MultiAgentEpisode]:
        """Sample ``num_timesteps`` (agent- or env-steps, as the config counts) on arrays, or RLlib's loop."""
        env = self._batched_env()
        if env is None or num_timesteps is None or random_actions or self.module is None:
            self._chunk = None  # RLlib's loop moved the env on: start afresh next time
            return super()._sample(num_timesteps=num_timesteps, num_episodes=num_episodes, explore=explore,
                                   random_actions=random_actions, force_reset=force_reset)
        agents = env.possible_agents
        per_step = len(agents) if self.config.count_steps_by == "agent_steps" else 1
        n_steps = max(1, math.ceil(num_timesteps / per_step))
        obs_filter = self._obs_filter()
        module = self.module[MODULE_ID]
        dist_cls = module.get_exploration_action_dist_cls() if explore else module.get_inference_action_dist_cls()
        if force_reset or self._needs_initial_reset or self._chunk is None:
            self._ongoing_episodes_for_metrics.clear()  # chunks of episodes that will never end (RLlib's rule)
            self._chunk = self._reset(env, obs_filter)
        returned: list[MultiAgentEpisode] = []
        # what forward_exploration/forward_inference do around their _forward_*, once for the call (switching
        # the module's mode walks all its submodules, a large share of a step)
        was_training = module.training
        module.eval()
        try:
            self._steps(env, module, dist_cls, obs_filter, n_steps, explore, returned)
        finally:
            if was_training:
                module.train()
        self._log_steps(n_steps, agents, returned)
        chunk = self._chunk
        assert chunk is not None
        if chunk.actions:  # the ongoing chunk: returned now, continued by the next call
            episode = self._finish(chunk, env, truncated=False)
            self._ongoing_episodes_for_metrics[episode.id_].append(episode)
            returned.append(episode)
            self._chunk = _Chunk(chunk.episode_id, chunk.agent_episode_ids, episode.env_t,
                                 [chunk.observations[-1]])
        return returned

    def _steps(self, env: BatchedConsensusEnv, module: Any, dist_cls: Any, obs_filter: SharedObsFilter | None,
               n_steps: int, explore: bool, returned: list[MultiAgentEpisode]) -> None:
        """Step every copy ``n_steps`` times, appending to the open chunk (and ending episodes into ``returned``)."""
        for _ in range(n_steps):
            chunk = self._chunk
            assert chunk is not None
            with torch.no_grad():
                batch = {Columns.OBS: torch.from_numpy(chunk.observations[-1])}
                out = module._forward_exploration(batch) if explore else module._forward_inference(batch)
                dist = dist_cls.from_logits(out[Columns.ACTION_DIST_INPUTS])
                if not explore:
                    dist = dist.to_deterministic()
                actions = dist.sample()
                if explore and Columns.ACTION_LOGP not in out:
                    out[Columns.ACTION_LOGP] = dist.logp(actions)
            obs, rewards, done = env.step_arrays(actions.numpy())
            chunk.actions.append(actions.numpy())
            chunk.rewards.append(rewards)
            for key, value in out.items():
                if key != Columns.ACTIONS:
                    chunk.outputs.setdefault(key, []).append(value.numpy())
            chunk.weights_seq_no.append(self._weights_seq_no)
            chunk.observations.append(self._filtered(obs, obs_filter))
            if done:
                returned.append(self._finish(chunk, env, truncated=True))
                self._chunk = self._reset(env, obs_filter)

    @staticmethod
    def _filtered(obs: np.ndarray, obs_filter: SharedObsFilter | None) -> np.ndarray:
        """``(R, N, OBS_DIM)`` raw observations as the agents' episodes hold them, ``(R·N, OBS_DIM)`` float32."""
        rows = obs.reshape(-1, obs.shape[-1])
        return rows.astype(np.float32) if obs_filter is None else obs_filter.filter_rows(rows)

    def _reset(self, env: BatchedConsensusEnv, obs_filter: SharedObsFilter | None) -> _Chunk:
        """Reset the env (with the runner's seed at the first reset, as RLlib's loop) and open a new episode."""
        obs, _ = env.reset(seed=self._seed if self._needs_initial_reset else None)
        self._needs_initial_reset = False
        raw = np.stack(list(obs.values()))
        ids = {agent: uuid.uuid4().hex for agent in env.possible_agents}
        return _Chunk(uuid.uuid4().hex, ids, 0, [self._filtered(raw, obs_filter)])

    def _finish(self, chunk: _Chunk, env: BatchedConsensusEnv, *, truncated: bool) -> MultiAgentEpisode:
        """The chunk as RLlib's ``MultiAgentEpisode`` (:func:`chunk_episode`); a truncated one is kept for
        ``get_metrics``."""
        obs_filter = self._obs_filter()
        obs_box = env.observation_spaces[env.possible_agents[0]] if obs_filter is None else obs_filter._agent_space()
        episode = chunk_episode(chunk, env.possible_agents, obs_box, env.action_spaces[env.possible_agents[0]],
                                truncated=truncated, numpy=self.episodes_to_numpy,
                                mapping_fn=self.config.policy_mapping_fn)
        if truncated:
            self._done_episodes_for_metrics.append(episode)
        return episode

    def _log_steps(self, n_steps: int, agents: list[str], done: list[MultiAgentEpisode]) -> None:
        """The sample's step counts, once for the call (RLlib's loop logs them step by step, agent by agent)."""
        metrics = self.metrics
        metrics.log_value(NUM_ENV_STEPS_SAMPLED, n_steps, reduce="sum")
        metrics.log_value(NUM_ENV_STEPS_SAMPLED_LIFETIME, n_steps, reduce="lifetime_sum", with_throughput=True)
        if done:
            metrics.log_value(NUM_EPISODES, len(done), reduce="sum")
            metrics.log_value(NUM_EPISODES_LIFETIME, len(done), reduce="lifetime_sum")
        for agent in agents:
            metrics.log_value((NUM_AGENT_STEPS_SAMPLED, agent), n_steps, reduce="sum")
            metrics.log_value((NUM_AGENT_STEPS_SAMPLED_LIFETIME, agent), n_steps, reduce="lifetime_sum")
        metrics.log_value((NUM_MODULE_STEPS_SAMPLED, MODULE_ID), n_steps * len(agents), reduce="sum")
        metrics.log_value((NUM_MODULE_STEPS_SAMPLED_LIFETIME, MODULE_ID), n_steps * len(agents),
                          reduce="lifetime_sum")
        self._log_env_steps(metric=self._metrics_num_env_steps_sampled, num_steps=n_steps)


def chunk_episode(chunk: _Chunk, agents: list[str], obs_space: Any, action_space: Any, *, truncated: bool,
                  numpy: bool, mapping_fn: Any) -> MultiAgentEpisode:
    """A chunk's steps as RLlib's ``MultiAgentEpisode``: what RLlib's constructor builds from the same steps (one
    dict per step) and ``to_numpy()`` makes of it when ``numpy`` (tests/training/test_rllib_runner.py compares the two),
    built from each agent's slice of the arrays instead of step by step.

    :param chunk: the steps (every agent acts at every step; no lookback)
    :param agents: the agents, in the arrays' row order
    :param obs_space: every agent's observation space (of the filtered observations)
    :param action_space: every agent's action space
    :param truncated: whether the episode ended with the chunk's last step
    :param numpy: numpy arrays (RLlib's ``episodes_to_numpy``) or RLlib's lists, one item per step
    :param mapping_fn: the config's policy mapping function (kept on the episode, as RLlib does)
    :return: the episode chunk
    """
    t0, n_steps = chunk.env_t_started, len(chunk.actions)

    def by_agent(rows: list[np.ndarray]) -> np.ndarray:  # T × (M, ...) -> (M, T, ...)
        return np.ascontiguousarray(np.swapaxes(np.stack(rows), 0, 1))

    observations, actions, rewards = by_agent(chunk.observations), by_agent(chunk.actions), by_agent(chunk.rewards)
    outputs = {key: by_agent(rows) for key, rows in chunk.outputs.items()}
    seq = np.array(chunk.weights_seq_no)
    episode = MultiAgentEpisode(
        id_=chunk.episode_id, observation_space=dict.fromkeys(agents, obs_space),
        action_space=dict.fromkeys(agents, action_space), terminateds=False, truncateds=truncated,
        env_t_started=t0, agent_t_started=dict.fromkeys(agents, t0), len_lookback_buffer=0,
        agent_module_ids=dict.fromkeys(agents, MODULE_ID), agent_to_module_mapping_fn=mapping_fn)
    for j, agent in enumerate(agents):
        extra: dict[str, Any] = {key: value[j] for key, value in outputs.items()}
        extra[WEIGHTS_SEQ_NO] = seq
        if not numpy:
            extra = {key: list(value) for key, value in extra.items()}
        episode.agent_episodes[agent] = SingleAgentEpisode(
            id_=chunk.agent_episode_ids[agent], agent_id=agent, module_id=MODULE_ID,
            multi_agent_episode_id=chunk.episode_id,
            observations=observations[j] if numpy else list(observations[j]), observation_space=obs_space,
            infos=[{} for _ in range(n_steps + 1)],
            actions=actions[j] if numpy else list(actions[j]), action_space=action_space,
            rewards=rewards[j] if numpy else rewards[j].tolist(), extra_model_outputs=extra,
            terminated=False, truncated=truncated, t_started=t0, len_lookback_buffer=0)
        episode.env_t_to_agent_t[agent] = InfiniteLookbackBuffer(list(range(t0, t0 + n_steps + 1)))
    episode.env_t = t0 + n_steps
    episode.validate()
    return episode
