"""Train one shared triggering policy with RLlib's PPO (new API stack), multi-agent, on one machine or a cluster.

Every agent is an RLlib agent, and all of them map to ONE RLModule (``"shared"``): parameter sharing, as in the
SB3 path (:mod:`training.train`). What the network sees and how it learns follows that path where it matters:

* observations: the run's feature map (:func:`cnet_env.vec_env.feature_map`, default ``bounded``), then a
  running mean/std normalisation clipped at ±10 (:class:`SharedObsFilter`: one statistic shared by every agent,
  as VecNormalize keeps one for every sub-environment; RLlib's own ``MeanStdFilter`` keeps one per agent id);
* networks: separate policy and value MLPs, ``--net-arch`` hidden sizes, tanh; the policy's initial transmit
  probability ``--init-transmit-prob`` (1 %) set through the action layer's bias;
* PPO: γ, GAE λ, clip range, entropy and value coefficients, global gradient-norm clipping, Adam at
  ``--learning-rate``; no KL penalty and no value clipping (SB3's defaults);
* rewards: the team reward times ``--reward-scale`` (default (1 − γ)/(τN(N−1)dt), so a return is about the
  normalised cost). SB3's VecNormalize also divides rewards by a running return deviation; RLlib has no such
  normaliser, and the fixed scale puts returns in the same O(1) range.

Two ways to step the system (``--env-runner``):

* ``batched`` (default): :class:`BatchedConsensusEnv`, a MultiAgentEnv over ONE :class:`~cnet_env.core.ConsensusCore`
  with ``--n-copies`` copies: one ``step`` call advances every copy; its agents are ``c<copy>_agent_<i>``;
* ``pettingzoo``: RLlib's route for a PettingZoo env, ``ParallelPettingZooEnv`` around
  :func:`cnet_env.parallel_env` (one copy per env, ``--n-copies`` envs per runner, stepped one after the other by
  RLlib's ``SyncVectorMultiAgentEnv``), with the thin adapter :class:`CnetParallelPettingZooEnv` where RLlib's
  wrapper trips: it orders agents from a ``set`` (a different order in every process), its ``render()`` passes
  ``self.render_mode`` on (None), and RLlib resets every env with seed 42 (its env checker) before sampling and
  seeds copies ``seed + i`` (the same streams on different runners). The adapter keeps PettingZoo's agent order,
  renders in the env's own mode, and seeds every episode from (the run's seed, the seed RLlib passes, the
  runner's index, the env's index in the runner).

``python -m benchmarks.rllib_env_runner`` measures both (docs/distributed.md).

Usage::

    python -m training.rllib --n-agents 6 --mac aloha --iterations 200 --output-dir runs/rllib_n6
    python -m training.rllib --output-dir runs/rllib_n6 --iterations 400 --resume      # continue to 400
    python -m training.rllib_evaluate runs/rllib_n6 --json -                         # score it again
    python -m training.rllib ... --num-env-runners 4 --ray-address auto              # sample on a cluster

A run folder holds ``config.json``, ``progress.jsonl`` (one line per iteration: agent-steps, the training
system's normalised cost and load, PPO's losses), ``checkpoints/iter_<n>/`` (RLlib's ``save_to_path`` plus
``cnet.json``: the iteration, the agent-steps and the observation statistics) with ``latest.json`` naming the
newest complete one, ``final/`` (the same at the end) with ``evaluation.json``, and ``summary.json``. The final
policy is scored by :func:`cnet_env.evaluation.evaluate`, the one evaluation of the package's baselines and SB3
policies, so the numbers compare directly.

Exit status: 0 when complete; 2 for a usage error; after SIGINT/SIGTERM the current iteration finishes, a
checkpoint is saved and the status is 130/143 (``--resume`` continues).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from cnet_env import cli
from cnet_env.cli import HIDDEN_CONFIG_FIELDS, DamagedFileError, Flat, config_kwargs
from cnet_env.config import ConsensusConfig
from cnet_env.core import OBS_DIM, ConsensusCore
from cnet_env.streams import EpisodeSeeds, SeedLike, seed_sequence

try:
    from gymnasium import spaces
    from ray.rllib.algorithms.ppo.torch.default_ppo_torch_rl_module import DefaultPPOTorchRLModule
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.connectors.env_to_module.mean_std_filter import MeanStdFilter
    from ray.rllib.env.multi_agent_env import MultiAgentEnv
    from ray.rllib.utils.filter import MeanStdFilter as _RunningFilter
except ImportError as _exc:  # pragma: no cover - exercised where ray is missing
    raise ImportError(
        "training.rllib needs RLlib: pip install torch==2.13.0 && pip install \"cnet_env[ray]\" "
        f"(see docs/distributed.md); the import failed with: {_exc}"
    ) from _exc

PROG = "python -m training.rllib"


class _RLlibOwnDeprecation(logging.Filter):
    """Drops the one deprecation message that RLlib 2.61 logs about its own code: ``RLModule.__init__`` builds the
    deprecated ``RLModuleConfig`` for older custom modules (``rl_module.py``) whatever the caller passes, so every
    process that builds a module printed "`RLModule(config=[RLModuleConfig object])` has been deprecated" although
    the modules here are built with the new keywords (``RLModuleSpec``: spaces and ``model_config``). Any other
    message of that logger is kept."""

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

#: Ways to step the system under RLlib (``--env-runner``).
ENV_RUNNERS: tuple[str, ...] = ("batched", "pettingzoo")
#: The one RLModule every agent maps to.
MODULE_ID = "shared"
#: Name under which the env creator is registered with Ray Tune's registry.
ENV_NAME = "cnet_env_rllib"
#: RLlib's MeanStdFilter constants (its ``SMALL_NUMBER`` and default clip).
FILTER_EPSILON = 1e-8
FILTER_CLIP = 10.0
#: Fields that may differ from the saved config when a run is resumed.
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {"iterations", "checkpoint_every", "keep_checkpoints", "progress_bar", "torch_threads", "resume", "overwrite",
     "output_dir", "eval_after", "eval_copies", "eval_rel_stderr", "eval_max_steps", "ray_address",
     "num_env_runners"})
RUN_ARTEFACTS: tuple[str, ...] = ("config.json", "progress.jsonl", "checkpoints", "final", "summary.json")
#: The file that marks a run folder as an RLlib run (its config); ``training.rllib_evaluate`` reads it.
from training.hyperparameters import (MAX_SEED, LearnerSettings, RunSettings, check_integer,  # noqa: E402
                                      check_real)
from training.checkpoints import RunFolderError, check_trust, find_snapshot, is_rllib_run, open_run_folder, print_summary  # noqa: E402,F401 (is_rllib_run re-exported)

MARKER = "config.json"
SIGNAL_EXIT_BASE = 128


# ======================================================================================== seeding
_env_counter: dict[int, itertools.count] = {}


class _EpisodeSeeding:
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
        self.entropy = int(seed) if seed is not None else int(np.random.SeedSequence().entropy)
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

    The same as ``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv`` (a MultiAgentEnv whose
    ``step`` adds ``"__all__"`` to the terminations and truncations), except:

    * agent order: PettingZoo's ``possible_agents`` (RLlib's wrapper lists ``set(env.agents)``, whose order
      changes with the process's hash seed);
    * ``render()``: in the env's own ``render_mode`` (RLlib's wrapper passes ``self.render_mode``, None);
    * seeding: see :class:`_EpisodeSeeding`; no seedless reset at construction;
    * ``reward_scale`` multiplies the team reward (the raw per-step rewards are of order τN(N−1)dt, tiny).

    :param env: a :class:`cnet_env.pettingzoo_env.ConsensusParallelEnv`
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
        self._seeding = _EpisodeSeeding(seed, worker_index, vector_index)
        self.tally = _Tally()
        self.config = env.config

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode (seeded by :class:`_EpisodeSeeding`); all agents act."""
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
        self.observation_spaces = dict.fromkeys(self.possible_agents, box)
        self.action_spaces = dict.fromkeys(self.possible_agents, spaces.Discrete(2))
        self.observation_space = spaces.Dict(self.observation_spaces)
        self.action_space = spaces.Dict(self.action_spaces)
        self.reward_scale = float(reward_scale)
        self._seeding = _EpisodeSeeding(seed, worker_index, vector_index)
        self.tally = _Tally()
        self._false = dict.fromkeys(self.possible_agents, False)
        self._false["__all__"] = False
        self._true = dict.fromkeys(self.possible_agents, True)
        self._true["__all__"] = True

    def _obs_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.possible_agents, obs.reshape(-1, OBS_DIM)))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Start an episode in every copy (seeded by :class:`_EpisodeSeeding`)."""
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
        result = self.core.step(actions.reshape(self.n_copies, self.n_agents).astype(bool))
        self.tally.add(result.cost, result.starts)
        obs = self._obs_dict(self.core.observe())
        rewards = dict(zip(self.possible_agents, np.repeat(result.reward * self.reward_scale, self.n_agents).tolist()))
        done = self.core.step_count >= self.config.max_cycles
        truncateds = dict(self._true if done else self._false)
        return obs, rewards, dict(self._false), truncateds, {}


def make_env(env_config: Any) -> MultiAgentEnv:
    """The env creator registered as :data:`ENV_NAME`: ``env_config`` (RLlib's ``EnvContext``) holds ``env``
    (the system's keywords), ``env_runner`` (``batched`` or ``pettingzoo``), ``n_copies``, ``seed`` and
    ``reward_scale``.

    :param env_config: the env config
    :return: a :class:`BatchedConsensusEnv` or a :class:`CnetParallelPettingZooEnv`
    """
    import cnet_env

    options, worker, vector = _context(env_config)
    common = dict(seed=options.get("seed"), worker_index=worker, vector_index=vector,
                  reward_scale=float(options.get("reward_scale", 1.0)))
    system = dict(options.get("env", {}))
    if options.get("env_runner", "batched") == "batched":
        return BatchedConsensusEnv(ConsensusConfig.from_kwargs(**system), int(options.get("n_copies", 1)), **common)
    return CnetParallelPettingZooEnv(cnet_env.parallel_env(**system), **common)


# ======================================================================================== observations
def observation_transform(features: str, config: ConsensusConfig, time_cap: float | None
                          ) -> Callable[[np.ndarray], np.ndarray] | None:
    """The run's feature map (:func:`cnet_env.vec_env.feature_map`)."""
    from cnet_env.vec_env import feature_map

    return feature_map(features, config, time_cap)


def _push_batch(stat: Any, x: np.ndarray) -> None:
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

    RLlib's ``MeanStdFilter`` keeps one statistic per agent id (or fails on multi-agent episodes); with parameter
    sharing one statistic over all agents is the right one (what SB3's VecNormalize keeps over its
    sub-environments), and the only one a policy evaluated on other copies can use. The state (and its merging
    across env runners) is ``MeanStdFilter``'s, under the single key :data:`MODULE_ID`; the update is done for
    all agents of a step at once. Output: ``clip((features − mean) / (std + 1e-8), ±10)`` as float32.

    :param features: the feature map's name
    :param env: the system's keywords (for the feature map)
    :param time_cap: the feature map's clock cap
    :param kwargs: passed to ``MeanStdFilter`` (``clip_by_value``, ``update_stats``, ...)
    """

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
        if self._filters is None:
            self._init_new_filters()
        running = self._filters[MODULE_ID]
        agents = list(self.single_agent_episode_iterator(episodes))
        if not agents:
            return batch
        x = np.stack([episode.get_observations(indices=-1) for episode in agents]).astype(np.float32)
        if self._transform is not None:
            x = self._transform(x)
        if self._update_stats:
            _push_batch(running.running_stats, x)
            _push_batch(running.buffer, x)
        out = normalise(x, running.running_stats.mean, running.running_stats.std, self.clip_by_value)
        box = self._agent_space()
        for episode, row in zip(agents, out):
            episode.set_observations(at_indices=-1, new_data=row)
            # the agent's own (output) space, set once: the Dict over all agents would cost O(agents) per agent
            # per step (the setter digests the whole space)
            if episode.observation_space is not box:
                episode.observation_space = box
        return batch

    def _agent_space(self) -> Any:
        """One agent's output observation space: ``Box(±clip, (OBS_DIM,), float32)`` (cached)."""
        box = getattr(self, "_box", None)
        if box is None:
            bound = np.float32(self.clip_by_value) if self.clip_by_value else np.float32(np.inf)
            box = self._box = spaces.Box(-bound, bound, (OBS_DIM,), np.float32)
        return box


def normalise(x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float | None = FILTER_CLIP) -> np.ndarray:
    """RLlib's MeanStdFilter output: ``clip((x − mean) / (std + 1e-8), ±clip)`` as float32."""
    out = (np.asarray(x, dtype=np.float64) - mean) / (np.asarray(std, dtype=np.float64) + FILTER_EPSILON)
    if clip:
        out = np.clip(out, -clip, clip)
    return out.astype(np.float32)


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


# ======================================================================================== config
def default_system() -> ConsensusConfig:
    """The system trained by default: N = 2 agents, 2000-step episodes (as :mod:`training.train`)."""
    return ConsensusConfig(n_agents=2, max_cycles=2000)


@dataclass
class RLlibConfig(RunSettings, LearnerSettings):
    """Everything an RLlib training run depends on; the command line overrides any field (``--field-name``)."""

    # ---- the system
    env: Annotated[ConsensusConfig, Flat] = field(default_factory=default_system)
    """The system (every cnet_env.config.ConsensusConfig field is a flag); N defaults to 2, max_cycles to 2000."""

    # ---- the run
    iterations: int = 100
    """Training iterations (each: sample n_steps steps of every copy, then num_epochs PPO epochs)."""
    output_dir: str = "runs/rllib"
    """Run folder (config, progress, checkpoints, final policy)."""
    seed: int = 0
    """Seed of everything: the envs' streams, torch, RLlib's sampling."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many iterations (0: only at the end and on interruption)."""

    # ---- sampling
    env_runner: Literal["batched", "pettingzoo"] = "batched"
    """batched: one MultiAgentEnv over the batched core, n_copies copies per step call; pettingzoo: RLlib's
    ParallelPettingZooEnv route (through the thin adapter), n_copies single-copy envs per runner."""
    n_copies: int = 16
    """Copies of the system per env runner."""
    n_steps: int = 64
    """Steps of every copy per iteration (an iteration trains on n_steps·copies·N agent-steps)."""
    num_env_runners: int = 0
    """Remote env runners (Ray actors) that sample in parallel (0: sample in this process)."""
    ray_address: str | None = None
    """The Ray cluster to join (e.g. auto, HOST:6379); None starts a local Ray with num_env_runners + 1 CPUs."""

    # ---- the learner
    minibatch_size: int = 2048
    """PPO minibatch size (agent-steps)."""
    num_epochs: int = 4
    """PPO epochs over each iteration's batch."""
    reward_scale: float | None = None
    """Factor on the rewards (None: (1 − γ)/(τN(N−1)dt), so a return is about the normalised cost)."""

    # ---- evaluation at the end
    eval_after: bool = True
    """Evaluate the final policy with cnet_env.evaluation.evaluate (final/evaluation.json)."""

    def __post_init__(self) -> None:
        self.check_learner()
        self.check_run()
        if self.env_runner not in ENV_RUNNERS:
            raise ValueError(f"env_runner must be one of {ENV_RUNNERS}, got {self.env_runner!r}")
        if not isinstance(self.env, ConsensusConfig):
            raise TypeError(f"env must be a cnet_env.config.ConsensusConfig, got {type(self.env).__name__}")
        check_integer("seed", self.seed, low=0, high=MAX_SEED)
        for name in ("iterations", "n_copies", "n_steps", "minibatch_size", "num_epochs"):
            check_integer(name, getattr(self, name), low=1)
        for name in ("checkpoint_every", "num_env_runners"):
            check_integer(name, getattr(self, name), low=0)
        check_real("reward_scale", self.reward_scale, low=0.0, low_open=True, optional=True)
        if self.ray_address is not None and (not isinstance(self.ray_address, str) or not self.ray_address.strip()):
            raise ValueError(f"ray_address must be a Ray address (auto, HOST:PORT, ray://HOST:PORT) or None, got "
                             f"{self.ray_address!r}")

    @property
    def agent_steps_per_iteration(self) -> int:
        """Agent-steps sampled per iteration: ``n_steps · n_copies · N · max(1, num_env_runners)``."""
        return self.n_steps * self.n_copies * self.env.n_agents * max(1, self.num_env_runners)

    def effective_reward_scale(self) -> float:
        """``reward_scale``, or (1 − γ)/(τN(N−1)dt)."""
        if self.reward_scale is not None:
            return float(self.reward_scale)
        n = self.env.n_agents
        return (1.0 - self.gamma) / (self.env.tau * n * (n - 1) * self.env.dt) if self.gamma < 1 else \
            1.0 / (self.env.tau * n * (n - 1) * self.env.dt)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of the fields (``env``: the system's constructor keywords)."""
        out: dict[str, Any] = {"env": config_kwargs(self.env, exclude=tuple(HIDDEN_CONFIG_FIELDS))}
        out.update((f.name, getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "env")
        return cli.jsonable(out)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RLlibConfig:
        """Rebuild from :meth:`to_json` output.

        :raises ValueError: for unknown fields or invalid values
        """
        if not isinstance(data, dict):
            raise ValueError(f"expected an object of RLlibConfig fields, got {type(data).__name__}")
        data = dict(data)
        env = data.pop("env", {})
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown RLlibConfig field(s) {unknown}")
        if "net_arch" in data:
            data["net_arch"] = tuple(data["net_arch"])
        return cls(env=ConsensusConfig.from_kwargs(**env), **data)


def read_run_config(run_dir: Path) -> RLlibConfig:
    """The :class:`RLlibConfig` saved in ``run_dir/config.json``.

    :raises FileNotFoundError: if there is none
    :raises DamagedFileError: if it is damaged, or not an RLlib run's
    """
    path = run_dir / MARKER
    data = cli.read_json(path, keys=("rllib",))
    try:
        return RLlibConfig.from_json(data["rllib"])
    except (ValueError, TypeError) as exc:
        raise DamagedFileError(path, f"does not hold a valid RLlib training config: {exc}") from exc


# ======================================================================================== the algorithm
def algorithm_config(cfg: RLlibConfig, seed: int) -> Any:
    """RLlib's ``PPOConfig`` for ``cfg`` (new API stack), seeded with ``seed``.

    :param cfg: the run's config
    :param seed: RLlib's seed (the run's, or a resumed session's derived one)
    :return: the PPOConfig
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    env_kwargs = config_kwargs(cfg.env, exclude=tuple(HIDDEN_CONFIG_FIELDS))
    batched = cfg.env_runner == "batched"
    env_config = {"env": env_kwargs, "env_runner": cfg.env_runner, "n_copies": cfg.n_copies, "seed": seed,
                  "reward_scale": cfg.effective_reward_scale()}
    # counted in agent-steps (as SB3's timesteps): each runner samples n_steps steps of its n_copies copies, in one
    # sample() call (RLlib's fragment length is per env, in agent-steps: n_steps·R·N for the batched env, n_steps·N
    # for each single-copy env)
    fragment = cfg.n_steps * cfg.env.n_agents * (cfg.n_copies if batched else 1)

    def env_to_module(env: Any = None, spaces: Any = None, device: Any = None) -> list[Any]:
        if not cfg.norm_obs and cfg.features == "raw":
            return []
        return [SharedObsFilter(features=cfg.features, env=env_kwargs, time_cap=cfg.time_cap,
                                de_mean_to_zero=cfg.norm_obs, de_std_to_one=cfg.norm_obs,
                                clip_by_value=FILTER_CLIP if cfg.norm_obs else None)]

    model_config = {"fcnet_hiddens": list(cfg.net_arch), "fcnet_activation": "tanh", "head_fcnet_hiddens": [],
                    "vf_share_layers": False, "init_transmit_prob": cfg.init_transmit_prob}
    return (
        PPOConfig()
        # RLlib's env checker resets every env with seed 42 and takes a random step before sampling: the envs are
        # tested here (tests/test_ray_rllib.py), and the seeds are the run's
        .environment(ENV_NAME, env_config=env_config, disable_env_checking=True)
        .framework("torch")
        .env_runners(num_env_runners=cfg.num_env_runners, num_envs_per_env_runner=1 if batched else cfg.n_copies,
                     rollout_fragment_length=fragment, env_to_module_connector=env_to_module,
                     num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .multi_agent(policies={MODULE_ID}, policy_mapping_fn=_to_shared_module, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={
            MODULE_ID: RLModuleSpec(module_class=TriggerPPOModule, model_config=model_config)}))
        .training(lr=cfg.learning_rate, gamma=cfg.gamma, lambda_=cfg.gae_lambda, clip_param=cfg.clip_range,
                  entropy_coeff=cfg.ent_coef, vf_loss_coeff=cfg.vf_coef, grad_clip=cfg.max_grad_norm,
                  grad_clip_by="global_norm", use_kl_loss=False, kl_coeff=0.0, vf_clip_param=float("inf"),
                  train_batch_size_per_learner=cfg.agent_steps_per_iteration,
                  minibatch_size=min(cfg.minibatch_size, cfg.agent_steps_per_iteration),
                  num_epochs=cfg.num_epochs)
        .callbacks(SystemMetrics)
        .reporting(metrics_num_episodes_for_smoothing=1)
        .debugging(seed=seed, log_level="ERROR")
    )


def _to_shared_module(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """Every agent plays the one shared module (parameter sharing)."""
    return MODULE_ID


def _register_env() -> None:
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)


def ensure_ray(cfg: RLlibConfig) -> None:
    """Start a local Ray (``num_env_runners + 1`` CPUs) or join ``cfg.ray_address`` (see
    :func:`cnet_env.backends.ensure_ray`)."""
    from cnet_env import backends

    backends.ensure_ray(cfg.ray_address, cfg.num_env_runners + 1)


# ======================================================================================== checkpoints
def checkpoint_name(iteration: int) -> str:
    """Folder name of the checkpoint after ``iteration`` (``iter_000010``)."""
    return f"iter_{int(iteration):06d}"


def _save(algo: Any, folder: Path, meta: dict[str, Any]) -> Path:
    """Write RLlib's checkpoint and ``cnet.json`` into a temporary sibling, then rename it to ``folder``."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".tmp-{folder.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    algo.save_to_path(str(tmp.resolve()))
    cli.write_json(tmp / "cnet.json", meta)
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def save_checkpoint(algo: Any, run_dir: Path, meta: dict[str, Any], keep: int) -> Path:
    """Save a checkpoint, point ``checkpoints/latest.json`` at it, keep the newest ``keep``.

    :param algo: the algorithm
    :param run_dir: the run folder
    :param meta: ``cnet.json``'s content (``iteration`` among it)
    :param keep: how many checkpoints to keep
    :return: the checkpoint folder
    """
    root = run_dir / "checkpoints"
    folder = _save(algo, root / checkpoint_name(meta["iteration"]), meta)
    cli.write_json(root / "latest.json", {"checkpoint": folder.name, **meta})
    for old in sorted(p for p in root.glob("iter_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return folder


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The folder ``checkpoints/latest.json`` names, if complete (``None``: no checkpoint)."""
    latest = run_dir / "checkpoints" / "latest.json"
    if not latest.exists():
        return None
    folder = run_dir / "checkpoints" / cli.read_json(latest, keys=("checkpoint",))["checkpoint"]
    return folder if (folder / "cnet.json").exists() and (folder / "rllib_checkpoint.json").exists() else None


def _prepare_run_dir(cfg: RLlibConfig, run_dir: Path) -> None:
    """Check the folder against the request; clear it for --overwrite; check a resumed config's fixed fields."""
    if cfg.resume:
        saved = read_run_config(run_dir)
        changed = sorted(f.name for f in dataclasses.fields(RLlibConfig)
                         if f.name not in RESUMABLE_FIELDS | {"env"} and getattr(cfg, f.name) != getattr(saved, f.name))
        old_env, new_env = config_kwargs(saved.env), config_kwargs(cfg.env)
        changed += sorted(k for k in new_env if k not in HIDDEN_CONFIG_FIELDS and old_env.get(k) != new_env[k])
        if changed:
            raise RunFolderError(f"--resume: {changed} differ from the saved run's config ({run_dir / MARKER}); only "
                                 f"{sorted(RESUMABLE_FIELDS)} may change")
        return
    present = [name for name in RUN_ARTEFACTS if (run_dir / name).exists()]
    if present and not cfg.overwrite:
        raise RunFolderError(f"{run_dir} already holds a run ({', '.join(present)}); pass --resume to continue it, "
                             "--overwrite to replace it, or choose another --output-dir")
    for name in present:
        path = run_dir / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()


# ======================================================================================== evaluation
class RLlibBatchedPolicy:
    """A trained RLlib module as a :class:`~cnet_env.evaluation.BatchedPolicy`: the run's feature map, the
    observation statistics frozen at save time, then the module's ``forward_inference`` on every agent.

    :param module: the shared RLModule (torch)
    :param statistics: ``{"mean", "std", "clip"}`` of :class:`SharedObsFilter` (``None``: no normalisation)
    :param transform: the feature map (``None``: raw observations)
    :param deterministic: the likelier action (True) or a sample
    """

    def __init__(self, module: Any, statistics: dict[str, Any] | None, transform: Callable | None,
                 deterministic: bool = True) -> None:
        self.module = module
        self.statistics = statistics
        self.transform = transform
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(0)

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Nothing to reset (memoryless); ``seed`` seeds the sampling of stochastic actions."""
        self.rng = np.random.default_rng(seed_sequence(seed))

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Action logits ``(..., 2)`` of raw observations ``(..., OBS_DIM)``."""
        import torch

        x = np.asarray(obs, dtype=np.float32)
        if self.transform is not None:
            x = self.transform(x)
        flat = x.reshape(-1, OBS_DIM)
        if self.statistics is not None:
            flat = normalise(flat, np.asarray(self.statistics["mean"]), np.asarray(self.statistics["std"]),
                             self.statistics.get("clip", FILTER_CLIP))
        batch = {"obs": torch.as_tensor(flat, dtype=torch.float32)}
        with torch.inference_mode():
            actor = getattr(getattr(self.module, "encoder", None), "actor_encoder", None)
            if actor is not None and hasattr(self.module, "pi"):
                # the default PPO module's own inference path (actor encoder, then the policy head), without
                # forward_inference's batch bookkeeping: about half the time per call on small batches
                logits = self.module.pi(actor(batch)["encoder_out"]).numpy()
            else:
                logits = self.module.forward_inference(batch)["action_dist_inputs"].numpy()
        return logits.reshape(*np.shape(obs)[:-1], 2)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Actions ``(R, N)`` bool for observations ``(R, N, OBS_DIM)``."""
        logits = self.logits(obs)
        margin = logits[..., 1] - logits[..., 0]
        if self.deterministic:
            return margin > 0
        return self.rng.random(margin.shape) < 1.0 / (1.0 + np.exp(-margin))


def resolve_snapshot(run_dir: Path, which: str = "final") -> Path:
    """The checkpoint folder for ``which`` = ``final``, ``latest`` or a path.

    :raises FileNotFoundError: if there is none
    """
    return find_snapshot(run_dir, which, "cnet.json",
                         "no RLlib checkpoint of training.rllib in {folder} (cnet.json missing)", latest_checkpoint)


def load_policy(run_dir: str | os.PathLike[str], which: str = "final", deterministic: bool = True,
                config: ConsensusConfig | None = None) -> tuple[RLlibBatchedPolicy, RLlibConfig, dict[str, Any]]:
    """Read a run's shared module and observation statistics as a batched policy (no Ray cluster needed).

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a checkpoint folder
    :param deterministic: deterministic or sampled actions
    :param config: the system the policy will act on (for the feature map; default: the training system)
    :return: ``(policy, the run's config, the checkpoint's cnet.json)``
    """
    from ray.rllib.core.rl_module.rl_module import RLModule

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    folder = resolve_snapshot(run_dir, which)
    meta = cli.read_json(folder / "cnet.json", keys=("iteration", "agent_steps"))
    module_dir = folder / "learner_group" / "learner" / "rl_module" / MODULE_ID
    if not module_dir.exists():
        raise DamagedFileError(module_dir, "is missing: the checkpoint is incomplete")
    module = RLModule.from_checkpoint(str(module_dir.resolve()))
    module.eval()
    transform = observation_transform(cfg.features, config or cfg.env, cfg.time_cap)
    # without --norm-obs the connector only applies the feature map: no statistics to apply
    statistics = meta.get("obs_filter") if cfg.norm_obs else None
    return RLlibBatchedPolicy(module, statistics, transform, deterministic), cfg, meta


def evaluate_run(run_dir: str | os.PathLike[str], which: str = "final", *, n_copies: int = 128,
                 rel_stderr: float = 0.005, seed: SeedLike = 0, deterministic: bool = True,
                 overrides: dict[str, Any] | None = None, max_steps: int = 1_000_000,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Score a run with :func:`cnet_env.evaluation.evaluate` (as the baselines and the SB3 runs are).

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a checkpoint folder
    :param n_copies: copies of the evaluation
    :param rel_stderr: target relative standard error
    :param seed: the evaluation's seed
    :param deterministic: deterministic or sampled actions
    :param overrides: config fields changed for the evaluation (e.g. ``{"mac": "csma"}``)
    :param max_steps: cap on steps per copy
    :param progress: called with the steps done after each chunk
    :return: the record of :func:`training.evaluate.evaluate_run`'s layout (``num_timesteps``: agent-steps)
    """
    import torch

    from cnet_env.evaluation import evaluate

    cfg = read_run_config(Path(run_dir))
    config = dataclasses.replace(cfg.env, **(overrides or {}))
    policy, cfg, meta = load_policy(run_dir, which, deterministic, config)
    # one torch thread: the batches are small (R·N rows), and a second thread made each step 1.4x to 40x slower on
    # a busy 2-core machine (0.3 ms with one thread, 0.4 to 11 ms with two, 64 copies × 3 agents)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = evaluate(policy, config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr,
                          max_steps=max_steps, progress=progress)
    finally:
        torch.set_num_threads(threads)
    return cli.jsonable({
        "run_dir": str(run_dir),
        "snapshot": str(resolve_snapshot(Path(run_dir), which)),
        "trainer": "rllib",
        "comm_cost": cfg.env.comm_cost,
        "features": cfg.features,
        "num_timesteps": int(meta["agent_steps"]),
        "iteration": int(meta["iteration"]),
        "deterministic": deterministic,
        "config": config_kwargs(config, exclude=tuple(HIDDEN_CONFIG_FIELDS)),
        "target_rel_stderr": rel_stderr,
        "max_steps": max_steps,
        **result.as_dict(),
    })


# ======================================================================================== training
def _iteration_line(result: dict[str, Any], iteration: int, agent_steps: int, wall: float) -> dict[str, Any]:
    runners = result.get("env_runners", {})
    learner = result.get("learners", {}).get(MODULE_ID, {})
    return cli.jsonable({
        "iteration": iteration,
        "agent_steps": agent_steps,
        "wall_s": wall,
        "normalized_cost": runners.get("cnet_normalized_cost"),
        "load": runners.get("cnet_load"),
        "policy_loss": learner.get("policy_loss"),
        "vf_loss": learner.get("vf_loss"),
        "entropy": learner.get("entropy"),
        "env_steps_sampled": runners.get("num_env_steps_sampled"),
    })


def sampled_agent_steps(result: dict[str, Any], cfg: RLlibConfig) -> int:
    """Agent-steps sampled in an iteration: RLlib's env steps times the agents one env step moves (R·N for the
    batched env, N for a single-copy PettingZoo env)."""
    env_steps = result.get("env_runners", {}).get("num_env_steps_sampled")
    if env_steps is None:
        return cfg.agent_steps_per_iteration
    per_step = cfg.env.n_agents * (cfg.n_copies if cfg.env_runner == "batched" else 1)
    return int(env_steps) * per_step


def train(cfg: RLlibConfig) -> dict[str, Any]:
    """Train (or resume) one run; return its summary (also written to ``summary.json``).

    :param cfg: the run's config
    :return: the summary (``exit_status`` 0, or 128 + the signal's number after SIGINT/SIGTERM)
    :raises RunFolderError: the folder does not fit the request
    """
    import torch

    run_dir, checkpoint = open_run_folder(cfg.output_dir, cfg.resume, lambda d: _prepare_run_dir(cfg, d),
                                          latest_checkpoint)
    meta: dict[str, Any] = cli.read_json(checkpoint / "cnet.json") if checkpoint else {}
    start_iteration = int(meta.get("iteration", 0))
    agent_steps = start_agent_steps = int(meta.get("agent_steps", 0))
    previous_wall = float(meta.get("wall_s", 0.0))

    def write_config() -> None:
        cli.write_json(run_dir / MARKER, {"format": 1, "trainer": "rllib", "rllib": cfg.to_json(),
                                          "env": config_kwargs(cfg.env)})

    if start_iteration >= cfg.iterations:
        write_config()
        print(f"nothing to train: {run_dir} has {start_iteration} iterations, --iterations is {cfg.iterations}",
              file=sys.stderr)
        return {"iterations": start_iteration, "agent_steps": agent_steps, "nothing_to_train": True,
                "exit_status": 0}

    torch.set_num_threads(cfg.torch_threads)
    ensure_ray(cfg)
    _register_env()
    # a resumed session samples new episodes: its seed is derived from (seed, iteration), as training.train does
    seed = cfg.seed if checkpoint is None else int(
        np.random.SeedSequence([cfg.seed, start_iteration]).generate_state(1)[0] % (2**31))
    algo = algorithm_config(cfg, seed).build_algo()
    if checkpoint is not None:
        # RLlib's checkpoints are pickles: the same trust check as SB3's --resume (one warning per process)
        check_trust(run_dir, sorted(path for path in checkpoint.rglob("*") if path.is_file()))
        algo.restore_from_path(str(checkpoint.resolve()))
    # only now that Ray answered and the algorithm is built: a start that fails leaves no config.json behind, which
    # would make the folder "hold a run" and refuse the next try
    write_config()

    stop: list[int] = []

    def request_stop(signum: int, frame: Any) -> None:  # noqa: ARG001
        if stop:  # a second signal: stop now, without a checkpoint
            signal.signal(signum, signal.SIG_DFL)
            os.kill(os.getpid(), signum)
            return
        stop.append(signum)

    handlers = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    from tqdm.auto import tqdm

    bar = tqdm(total=cfg.iterations, initial=start_iteration, unit="it", disable=not cfg.progress_bar,
               file=sys.stderr, dynamic_ncols=True)
    started = time.perf_counter()
    iteration = start_iteration
    sample_s = learn_s = 0.0
    last: dict[str, Any] = {}

    def snapshot_meta() -> dict[str, Any]:
        return {"iteration": iteration, "agent_steps": agent_steps, "wall_s": previous_wall + time.perf_counter()
                - started, "seed": cfg.seed, "session_seed": seed, "obs_filter": filter_statistics(algo)}

    try:
        with open(run_dir / "progress.jsonl", "a", encoding="utf-8") as log:
            while iteration < cfg.iterations and not stop:
                result = algo.train()
                iteration += 1
                agent_steps += sampled_agent_steps(result, cfg)
                timers = result.get("timers", {})
                sample_s += float(timers.get("env_runner_sampling_timer", 0.0) or 0.0)
                learn_s += float(timers.get("learner_update_timer", 0.0) or 0.0)
                last = _iteration_line(result, iteration, agent_steps, previous_wall + time.perf_counter() - started)
                log.write(json.dumps(last, allow_nan=False) + "\n")
                log.flush()
                bar.update()
                bar.set_postfix(cost=last["normalized_cost"], load=last["load"], refresh=False)
                if cfg.checkpoint_every and iteration % cfg.checkpoint_every == 0 and iteration < cfg.iterations:
                    save_checkpoint(algo, run_dir, snapshot_meta(), cfg.keep_checkpoints)
        bar.close()
        if stop:
            folder = save_checkpoint(algo, run_dir, snapshot_meta(), cfg.keep_checkpoints)
            name = signal.Signals(stop[0]).name
            print(f"interrupted by {name}: checkpoint {folder} after {iteration} iterations; rerun with --resume "
                  "to continue", file=sys.stderr)
            return {"interrupted": True, "signal": name, "exit_status": SIGNAL_EXIT_BASE + stop[0],
                    "iterations": iteration, "checkpoint": str(folder)}
        meta = snapshot_meta()
        _save(algo, run_dir / "final", meta)
        latest = latest_checkpoint(run_dir)
        if latest is None or cli.read_json(latest / "cnet.json")["iteration"] != iteration:
            save_checkpoint(algo, run_dir, meta, cfg.keep_checkpoints)
    finally:
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        algo.stop()
    wall = time.perf_counter() - started
    summary: dict[str, Any] = {
        "trainer": "rllib",
        "iterations": iteration,
        "trained_iterations": iteration - start_iteration,
        "agent_steps": agent_steps,
        "num_timesteps": agent_steps,
        "wall_s_this_session": wall,
        "wall_s_total": previous_wall + wall,
        "sample_s": sample_s,
        "learn_s": learn_s,
        "agent_steps_per_s": (agent_steps - start_agent_steps) / wall if wall else None,
        "env_runner": cfg.env_runner,
        "last_iteration": last,
    }
    if cfg.eval_after:
        with cli.EvaluationProgress(cfg.eval_max_steps, "final evaluation", disable=not cfg.progress_bar) as bar_:
            record = evaluate_run(run_dir, "final", n_copies=cfg.eval_copies, rel_stderr=cfg.eval_rel_stderr,
                                  seed=cfg.seed + 1, max_steps=cfg.eval_max_steps, progress=bar_)
        cli.warn_if_imprecise(PROG, f"final evaluation of {run_dir}", record["normalized_cost"], record["stderr"],
                              cfg.eval_rel_stderr)
        cli.write_json(run_dir / "final" / "evaluation.json", record)
        summary["evaluation"] = record
    cli.write_json(run_dir / "summary.json", summary)
    return {**summary, "exit_status": 0}


# ======================================================================================== command line
def parse_config(argv: list[str] | None = None) -> RLlibConfig:
    """Parse the command line; with ``--resume``, the saved config's values are the defaults.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the config
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    description = __doc__.split("\n\n")[0]
    cfg = cli.parse(RLlibConfig, argv, prog=PROG, description=description)
    if not cfg.resume:
        return cfg
    if not (Path(cfg.output_dir) / MARKER).exists():
        raise RunFolderError(f"--resume: {Path(cfg.output_dir) / MARKER} does not exist, so {cfg.output_dir} holds "
                             "no run to continue")
    saved = read_run_config(Path(cfg.output_dir))
    return cli.parse(RLlibConfig, argv, prog=PROG, description=description, default=saved)


def run_command(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse the command line and run the RLlib training (usage problems: status 2, a message naming the cause).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the summary (``exit_status`` is the command's exit status)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    cli.one_line_warnings(PROG)
    from cnet_env import backends

    try:
        cfg = parse_config(argv)
        summary = train(cfg)
    except (RunFolderError, DamagedFileError, FileNotFoundError, backends.BackendUnavailableError) as exc:
        cli.error(PROG, str(exc), usage=False)
    except KeyboardInterrupt:
        # SIGINT outside the training loop (Ray's start, building the algorithm, the final evaluation): leave Ray
        # (a process still connected exits with status 1), then the status of an interrupted run
        backends.leave_ray()
        print(f"{PROG}: interrupted by SIGINT outside an iteration (the checkpoints saved so far are kept; --resume "
              "continues from the latest)", file=sys.stderr)
        return {"interrupted": True, "signal": "SIGINT", "exit_status": SIGNAL_EXIT_BASE + int(signal.SIGINT)}
    print_summary(summary, omit=("last_iteration",))
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m training.rllib``): 0 when the iterations are done, 2 for a usage or
    run-folder problem, 128 + the signal's number after SIGINT/SIGTERM (the checkpoint is saved first)."""
    summary = run_command(argv)
    return int(summary["exit_status"])


if __name__ == "__main__":
    sys.exit(main())
