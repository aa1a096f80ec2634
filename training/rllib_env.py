"""What RLlib sees of the system (:mod:`training.rllib`): the envs, the observation connector, the module, the
metrics callback.

* :class:`BatchedConsensusEnv`: ONE MultiAgentEnv over the batched core (``--env-runner batched``);
* :class:`CnetParallelPettingZooEnv`: the thin adapter of RLlib's ``ParallelPettingZooEnv`` route
  (``--env-runner pettingzoo``), with the per-runner episode seeding of :class:`EpisodeSeeding`;
* :func:`make_env`: the env creator registered with Ray (:data:`~training.rllib_config.ENV_NAME`);
* :class:`SharedObsFilter`: the feature map and ONE running mean/std statistic for every agent;
* :class:`TriggerPPOModule` (initial transmit probability) and :class:`SystemMetrics` (the training system's
  cost and load).

Every Ray worker that builds an env or a module imports this module (not the trainer's command line).
"""

from __future__ import annotations

import itertools
import logging
import math
from typing import Any

import numpy as np

import cnet_env
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_DIM, ConsensusCore
from cnet_env.sim.streams import EpisodeSeeds
from training.rllib_config import MODULE_ID, RLLIB_MISSING, normalise, observation_transform

try:
    from gymnasium import spaces
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.connectors.env_to_module.mean_std_filter import MeanStdFilter
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
    from ray.rllib.utils.filter import MeanStdFilter as _RunningFilter
except ImportError as _exc:  # pragma: no cover - exercised where ray is missing
    raise ImportError(RLLIB_MISSING.format(error=_exc)) from _exc


class _RLlibOwnDeprecation(logging.Filter):
    """Drops the one deprecation message that RLlib 2.61 logs about its own code (``RLModule.__init__`` builds the
    deprecated ``RLModuleConfig`` whatever the caller passes); any other message of that logger is kept."""

    MESSAGE = "RLModule(config=[RLModuleConfig object])"

    def filter(self, record: logging.LogRecord) -> bool:
        """Whether to keep ``record``."""
        return self.MESSAGE not in record.getMessage()


def _quiet_rllib_own_deprecation() -> None:
    """Install :class:`_RLlibOwnDeprecation` on Ray's deprecation logger (once per process: this module is imported
    by the driver and by every Ray worker that builds the env or a module)."""
    logger = logging.getLogger("ray._common.deprecation")
    if not any(isinstance(f, _RLlibOwnDeprecation) for f in logger.filters):
        logger.addFilter(_RLlibOwnDeprecation())


_quiet_rllib_own_deprecation()


# ======================================================================================== seeding
_env_counter: dict[int, itertools.count] = {}


class EpisodeSeeding:
    """Episode seeds of one env under RLlib: from the run's seed, the runner's index and the env's index in it.

    ``reset(seed=s)`` restarts the sequence at ``SeedSequence([run entropy, s], spawn_key=(runner, env))``, so
    the 42 of RLlib's env checker and the colliding ``seed + worker + i`` of its runners give independent,
    reproducible streams; ``reset()`` takes the next episode of the sequence.

    :param seed: the run's seed (``None``: fresh OS entropy, drawn once)
    :param worker_index: the env runner's index (0: the local one)
    :param vector_index: the env's index among the envs of that runner (``None``: the order of creation in this
        process)
    """

    def __init__(self, seed: int | None, worker_index: int = 0, vector_index: int | None = None) -> None:
        if vector_index is None:
            vector_index = next(_env_counter.setdefault(worker_index, itertools.count()))
        if seed is None:
            fresh = np.random.SeedSequence().entropy
            assert isinstance(fresh, int)  # drawn from the OS when none is given: one int
            seed = fresh
        self.entropy = int(seed)
        self.key = (int(worker_index), int(vector_index))
        self.episodes = EpisodeSeeds()
        self.started = False

    def next(self, seed: int | None) -> np.random.SeedSequence:
        """The seed of the next episode (``seed``: the one RLlib passes to ``reset``, or ``None``)."""
        if seed is not None or not self.started:
            entropy = [self.entropy] if seed is None else [self.entropy, int(seed)]
            self.started = True
            return self.episodes.next(np.random.SeedSequence(entropy, spawn_key=self.key))
        return self.episodes.next(None)


def _context(env_config: Any) -> tuple[dict[str, Any], int, int | None]:
    """The plain dict of an RLlib ``EnvContext`` (or dict), its runner index and its env index."""
    worker = int(getattr(env_config, "worker_index", 0) or 0)
    vector = getattr(env_config, "vector_index", None)
    return dict(env_config), worker, (None if not vector else int(vector))


class _Tally:
    """Cost, starts and copy-steps since the last :meth:`pop` (the training system's figures)."""

    def __init__(self) -> None:
        self.cost = 0.0
        self.starts = 0
        self.copy_steps = 0

    def add(self, cost: np.ndarray, starts: np.ndarray) -> None:
        self.cost += float(np.sum(cost))
        self.starts += int(np.sum(starts))
        self.copy_steps += int(np.size(cost))

    def pop(self) -> tuple[float, int, int]:
        out = (self.cost, self.starts, self.copy_steps)
        self.cost, self.starts, self.copy_steps = 0.0, 0, 0
        return out


# ======================================================================================== envs
class CnetParallelPettingZooEnv(MultiAgentEnv):
    """RLlib's ``ParallelPettingZooEnv`` for :func:`cnet_env.parallel_env`, where RLlib's wrapper trips.

    RLlib's wrapper but for PettingZoo's agent order, the env's own ``render_mode``, :class:`EpisodeSeeding` (no
    seedless reset at construction) and ``reward_scale`` on the team reward (docs/distributed.md, "RLlib's
    ParallelPettingZooEnv").

    :param env: a :class:`cnet_env.envs.pettingzoo_env.ConsensusParallelEnv`
    :param seed: the run's seed (``None``: fresh OS entropy)
    :param worker_index: the env runner's index
    :param vector_index: the env's index in its runner (``None``: order of creation in this process)
    :param reward_scale: factor on every reward
    """

    def __init__(self, env: Any, *, seed: int | None = None, worker_index: int = 0, vector_index: int | None = None,
                 reward_scale: float = 1.0) -> None:
        super().__init__()
        self.par_env = env
        self.possible_agents = list(env.possible_agents)
        self.agents = list(self.possible_agents)
        self._agent_ids = set(self.possible_agents)  # the old API stack's attribute, read by RLlib's env checker
        self.observation_spaces = {a: env.observation_space(a) for a in self.possible_agents}
        self.action_spaces = {a: env.action_space(a) for a in self.possible_agents}
        self.observation_space = spaces.Dict(self.observation_spaces)
        self.action_space = spaces.Dict(self.action_spaces)
        self.render_mode = getattr(env, "render_mode", None)
        self.reward_scale = float(reward_scale)
        self._seeding = EpisodeSeeding(seed, worker_index, vector_index)
        self.tally = _Tally()
        self.config = env.config

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode (seeded by :class:`EpisodeSeeding`); all agents act."""
        obs, infos = self.par_env.reset(seed=self._seeding.next(seed), options=options)
        self.agents = list(self.possible_agents)
        return obs, infos or {}

    def step(self, action_dict: dict) -> tuple[dict, dict, dict, dict, dict]:
        """Step the wrapped env; add ``"__all__"``; scale rewards."""
        obs, rewards, terminateds, truncateds, infos = self.par_env.step(action_dict)
        first = infos[self.possible_agents[0]]
        self.tally.add(np.array([first["cost"]]), np.array([first["starts"]]))
        if self.reward_scale != 1.0:
            rewards = {a: r * self.reward_scale for a, r in rewards.items()}
        terminateds["__all__"] = all(terminateds.values())
        truncateds["__all__"] = all(truncateds.values())
        return obs, rewards, terminateds, truncateds, infos

    def render(self) -> Any:
        """Render in the wrapped env's own ``render_mode``."""
        return self.par_env.render()

    def close(self) -> None:
        """Close the wrapped env."""
        self.par_env.close()

    @property
    def get_sub_environments(self) -> Any:
        """The wrapped PettingZoo env (as RLlib's wrapper)."""
        return self.par_env


class BatchedConsensusEnv(MultiAgentEnv):
    """``R`` copies × ``N`` agents of the system as ONE RLlib MultiAgentEnv: one ``step`` advances every copy.

    Agents are ``c<copy>_agent_<i>`` (copy-major), each with the PettingZoo env's observation and action space;
    every agent of a copy gets that copy's team reward (times ``reward_scale``). All copies share the horizon
    ``max_cycles`` and end their episode together (truncation). Copy ``c`` of an episode seeded with ``s`` is
    what the PettingZoo env shows after ``reset(seed=…)`` with the ``c``-th child of ``s`` (the core's streams).

    :param config: the system
    :param n_copies: copies R
    :param seed: the run's seed (``None``: fresh OS entropy)
    :param worker_index: the env runner's index
    :param vector_index: the env's index in its runner (``None``: order of creation in this process)
    :param reward_scale: factor on every reward
    """

    def __init__(self, config: ConsensusConfig, n_copies: int, *, seed: int | None = None, worker_index: int = 0,
                 vector_index: int | None = None, reward_scale: float = 1.0) -> None:
        super().__init__()
        self.config = config
        self.core = ConsensusCore(config, n_copies=n_copies)
        self.n_copies, self.n_agents = self.core.n_copies, config.n_agents
        self.possible_agents = [f"c{c}_agent_{i}" for c in range(self.n_copies) for i in range(self.n_agents)]
        self.agents = list(self.possible_agents)
        self._agent_ids = set(self.possible_agents)
        low, high = self.core.obs_bounds()
        box = spaces.Box(low, high, (OBS_DIM,), np.float32)
        self.observation_spaces: dict[str, spaces.Space] = dict.fromkeys(self.possible_agents, box)
        self.action_spaces: dict[str, spaces.Space] = dict.fromkeys(self.possible_agents, spaces.Discrete(2))
        self.observation_space = spaces.Dict(self.observation_spaces)
        self.action_space = spaces.Dict(self.action_spaces)
        self.reward_scale = float(reward_scale)
        self._seeding = EpisodeSeeding(seed, worker_index, vector_index)
        self.tally = _Tally()
        self._false = dict.fromkeys(self.possible_agents, False)
        self._false["__all__"] = False
        self._true = dict.fromkeys(self.possible_agents, True)
        self._true["__all__"] = True

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.possible_agents, obs.reshape(-1, OBS_DIM), strict=True))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode in every copy (seeded by :class:`EpisodeSeeding`)."""
        obs = self.core.reset(seed=self._seeding.next(seed))
        self.agents = list(self.possible_agents)
        return self._obs_dict(obs), {}

    def step(self, action_dict: dict) -> tuple[dict, dict, dict, dict, dict]:
        """Step every copy once; ``action_dict`` maps every agent to 0 or 1."""
        try:
            actions = np.fromiter((action_dict[a] for a in self.possible_agents), dtype=np.int8,
                                  count=len(self.possible_agents))
        except KeyError as exc:
            raise KeyError(f"actions missing for agent {exc.args[0]!r}: every agent acts at every step") from None
        obs, scaled, done = self.step_arrays(actions)
        rewards = dict(zip(self.possible_agents, scaled.tolist(), strict=True))
        truncateds = dict(self._true if done else self._false)
        return self._obs_dict(obs), rewards, dict(self._false), truncateds, {}

    def step_arrays(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """:meth:`step` on arrays (what :class:`training.rllib_runner.BatchedEnvRunner` calls): no dicts.

        :param actions: ``(R·N,)`` 0/1, agent by agent in :attr:`possible_agents` order
        :return: the observations ``(R, N, OBS_DIM)`` float32, the scaled rewards ``(R·N,)`` and whether the
            episode ended (truncation, in every copy at once)
        """
        result = self.core.step(np.asarray(actions).reshape(self.n_copies, self.n_agents).astype(bool))
        self.tally.add(result.cost, result.starts)
        scaled = np.repeat(result.reward * self.reward_scale, self.n_agents)
        return self.core.observe(), scaled, self.core.step_count >= self.config.max_cycles


def make_env(env_config: Any) -> MultiAgentEnv:
    """The env creator registered as :data:`ENV_NAME`: ``env_config`` (RLlib's ``EnvContext``) holds ``env``
    (the system's keywords), ``env_runner`` (``batched`` or ``pettingzoo``), ``n_copies``, ``seed`` and
    ``reward_scale``.

    :param env_config: the env config
    :return: a :class:`BatchedConsensusEnv` or a :class:`CnetParallelPettingZooEnv`
    """
    options, worker, vector = _context(env_config)
    common: dict[str, Any] = dict(seed=options.get("seed"), worker_index=worker, vector_index=vector,
                                  reward_scale=float(options.get("reward_scale", 1.0)))
    system = dict(options.get("env", {}))
    if options.get("env_runner", "batched") == "batched":
        return BatchedConsensusEnv(ConsensusConfig.from_kwargs(**system), int(options.get("n_copies", 1)), **common)
    return CnetParallelPettingZooEnv(cnet_env.parallel_env(**system), **common)


# ======================================================================================== observations
def push_batch(stat: Any, x: np.ndarray) -> None:
    """Add the rows of ``x`` to an RLlib ``RunningStat`` (and its deltas) at once, as that many ``push`` calls
    would (Chan et al.'s pairwise update instead of one Welford step per row)."""
    m = x.shape[0]
    if m == 0:
        return
    x = x.astype(np.float64)
    n1 = stat.num_pushes
    mean2 = x.mean(axis=0)
    ss2 = ((x - mean2) ** 2).sum(axis=0)
    n = n1 + m
    delta = mean2 - stat.mean_array
    new_mean = stat.mean_array + delta * (m / n)
    new_ss = stat.sum_sq_diff_array + ss2 + delta * delta * (n1 * m / n)
    stat.mean_delta_array = stat.mean_delta_array + (new_mean - stat.mean_array)
    stat.sum_sq_diff_delta_array = stat.sum_sq_diff_delta_array + (new_ss - stat.sum_sq_diff_array)
    stat.mean_array, stat.sum_sq_diff_array = new_mean, new_ss
    stat.num_pushes = n
    stat.num_pushes_delta += m


class SharedObsFilter(MeanStdFilter):
    """The feature map, then ONE running mean/std normalisation for every agent (an env-to-module connector).

    RLlib's ``MeanStdFilter`` keeps one per agent id (or fails on multi-agent episodes); with parameter sharing one
    over all agents is the right one (as VecNormalize's), and the only one a policy evaluated on other copies can
    use; it is updated for all agents of a step at once. The state, and its merging across env runners, is
    ``MeanStdFilter``'s under the single key :data:`MODULE_ID`. Output: ``clip((features − mean) / (std + 1e-8),
    ±10)`` as float32.

    :param features: the feature map's name
    :param env: the system's keywords (for the feature map)
    :param time_cap: the feature map's clock cap
    :param kwargs: passed to ``MeanStdFilter`` (``clip_by_value``, ``update_stats``, ...)
    """

    _filters: dict[str, Any] | None  # MeanStdFilter's, rebuilt with the one shared statistic

    def __init__(self, *, features: str = "bounded", env: dict[str, Any] | None = None,
                 time_cap: float | None = None, **kwargs: Any) -> None:
        super().__init__(multi_agent=False, **kwargs)
        self.features, self.env_kwargs, self.time_cap = features, dict(env or {}), time_cap
        self._transform = observation_transform(features, ConsensusConfig.from_kwargs(**self.env_kwargs), time_cap)

    def _init_new_filters(self) -> None:
        del self._filters
        self._filters = {MODULE_ID: _RunningFilter(np.array((OBS_DIM,)), demean=self.de_mean_to_zero,
                                                   destd=self.de_std_to_one, clip=self.clip_by_value)}

    def __call__(self, *, rl_module: Any, batch: dict[str, Any], episodes: list[Any], explore: bool | None = None,
                 persistent_data: dict | None = None, **kwargs: Any) -> Any:
        """Normalise the last observation of every agent of every episode (in place, as ``MeanStdFilter``)."""
        agents = list(self.single_agent_episode_iterator(episodes))
        if not agents:
            return batch
        out = self.filter_rows(np.stack([episode.get_observations(indices=-1) for episode in agents]))
        box = self._agent_space()
        for episode, row in zip(agents, out, strict=True):
            episode.set_observations(at_indices=-1, new_data=row)
            # the agent's own (output) space, set once: the Dict over all agents would cost O(agents) per agent
            # per step (the setter digests the whole space)
            if episode.observation_space is not box:
                episode.observation_space = box
        return batch

    def filter_rows(self, x: np.ndarray) -> np.ndarray:
        """The connector's work on an array: feature map, statistics update (if updating), normalisation.

        :param x: ``(M, OBS_DIM)`` raw observations, one row per agent
        :return: ``(M, OBS_DIM)`` float32, what the agents' episodes hold
        """
        if self._filters is None:
            self._init_new_filters()
        assert self._filters is not None
        running = self._filters[MODULE_ID]
        x = x.astype(np.float32)
        if self._transform is not None:
            x = self._transform(x)
        if self._update_stats:
            push_batch(running.running_stats, x)
            push_batch(running.buffer, x)
        return normalise(x, running.running_stats.mean, running.running_stats.std, self.clip_by_value)

    def _agent_space(self) -> Any:
        """One agent's output observation space: ``Box(±clip, (OBS_DIM,), float32)`` (cached)."""
        box = getattr(self, "_box", None)
        if box is None:
            bound = np.float32(self.clip_by_value) if self.clip_by_value else np.float32(np.inf)
            box = self._box = spaces.Box(-bound, bound, (OBS_DIM,), np.float32)
        return box


def filter_statistics(algo: Any) -> dict[str, Any] | None:
    """The :class:`SharedObsFilter`'s mean, std and count from an algorithm's env runners (``None``: none)."""
    state = algo.env_runner_group.local_env_runner.get_state() if algo.env_runner_group.local_env_runner else None
    if state is None:  # no local runner: ask the first remote one
        state = algo.env_runner_group.foreach_env_runner(lambda runner: runner.get_state(), local_env_runner=False)[0]
    pipeline = state.get("env_to_module_connector", {})
    for piece in pipeline.values():
        if isinstance(piece, dict) and MODULE_ID in piece and "running_stats" in piece[MODULE_ID]:
            from ray.rllib.utils.filter import RunningStat

            stat = RunningStat.from_state(piece[MODULE_ID]["running_stats"][0])
            return {"mean": stat.mean.tolist(), "std": stat.std.astype(np.float64).tolist(), "count": int(stat.n),
                    "clip": piece[MODULE_ID]["clip_by_value"]}
    return None


# ======================================================================================== module and metrics
class TriggerPPOModule(DefaultPPOTorchRLModule):
    """RLlib's default PPO module (separate policy and value MLPs) whose initial transmit probability is
    ``model_config["init_transmit_prob"]`` (through the action layer's bias), as in the SB3 path."""

    def setup(self) -> None:
        """Build the default module, then set the action layer's bias."""
        super().setup()
        probability = (self.model_config or {}).get("init_transmit_prob")
        if probability is None:
            return
        import torch

        layers = [m for m in self.pi.modules() if isinstance(m, torch.nn.Linear)]
        with torch.no_grad():
            bias = layers[-1].bias
            bias.zero_()
            bias[1] = math.log(probability / (1.0 - probability))


class SystemMetrics(RLlibCallback):
    """After each sample, log the training system's normalised cost and load (``cnet_normalized_cost``,
    ``cnet_load`` in the results' ``env_runners``), from the envs' own tallies."""

    def on_sample_end(self, *, env_runner: Any = None, metrics_logger: Any = None, samples: Any = None,
                      **kwargs: Any) -> None:
        """Pop every env's tally and log the figures."""
        if env_runner is None or metrics_logger is None or getattr(env_runner, "env", None) is None:
            return
        cost = starts = copy_steps = 0
        config = None
        for env in getattr(env_runner.env, "envs", [env_runner.env]):
            inner = env.unwrapped
            tally = getattr(inner, "tally", None)
            if tally is None:
                continue
            c, s, k = tally.pop()
            cost, starts, copy_steps, config = cost + c, starts + s, copy_steps + k, inner.config
        if not copy_steps or config is None:
            return
        sim_time = copy_steps * config.dt
        norm = config.tau * config.n_agents * (config.n_agents - 1)
        metrics_logger.log_value("cnet_normalized_cost", cost / sim_time / norm, reduce="mean", window=1)
        metrics_logger.log_value("cnet_load", starts / sim_time * config.tau, reduce="mean", window=1)
