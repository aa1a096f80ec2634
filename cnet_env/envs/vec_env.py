"""Stable-Baselines3 face: one batched core as an SB3 ``VecEnv`` with parameter sharing.

PettingZoo's usual SB3 route (SuperSuit's ``pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1``) does not
work for this package. Measured with SuperSuit 3.11.0 (each point is checked wherever SuperSuit is installed by
``tests/envs/test_third_party_clients.py::test_supersuit_route_as_documented``):

* ``PPO(..., seed=...)`` crashes: SB3 calls ``env.seed``, and SuperSuit's ``ConcatVecEnv`` has no ``seed``
  (``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``); ``reset(seed=...)`` fails the same way,
  so its copies, each reset from fresh OS entropy, differ (under identical actions) but cannot be reproduced;
* at the horizon its infos carry ``terminal_observation`` but no ``TimeLimit.truncated``, so PPO treats the
  time limit as a terminal state and learns a wrong value function.

:class:`ConsensusVecEnv` replaces it.

Layout (``docs/learned-triggers.md``): ``R`` copies stepped together in ONE
:class:`~cnet_env.sim.core.ConsensusCore`; sub-environment ``i = copy·N + agent`` is one agent of one copy
(parameter sharing), with its copy's team reward. All copies share the horizon ``max_cycles``: every
sub-environment is then done at once, with ``terminal_observation`` and ``TimeLimit.truncated = True``, and the
returned observation starts the next episode (SB3's same-step autoreset, as in ``DummyVecEnv``).

Seeding follows ``DummyVecEnv``: :meth:`ConsensusVecEnv.seed` stores a seed that the next :meth:`reset` uses once;
later episodes continue its sequence (:class:`~cnet_env.sim.streams.EpisodeSeeds`), and copy 0 sees exactly the
episode that ``parallel_env(**config)`` shows after ``reset(seed=seed)``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from typing import Any, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
    VecEnvWrapper,
)

from cnet_env.envs.pettingzoo_env import GROUP_INFO_KEYS
from cnet_env.envs.render import CopyRenderer
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import (
    OBS_DIM,
    OBS_E,
    OBS_E_STEP_START,
    OBS_TIME_SINCE_ARRIVAL,
    OBS_TIME_SINCE_START,
    ConsensusCore,
    StepResult,
)
from cnet_env.sim.streams import EpisodeSeeds, seed_sequence

#: Config fields that :meth:`ConsensusVecEnv.set_attr` may change (for all sub-environments at once).
MUTABLE_CONFIG_FIELDS: tuple[str, ...] = ("comm_cost", "max_cycles")


#: The sub-environments' attributes that :meth:`ConsensusVecEnv.get_attr` reads from the shared config or core.
_SHARED_ATTRS: frozenset[str] = frozenset({f.name for f in dataclasses.fields(ConsensusConfig)}
                                          | {"config", "copy_index", "agent_index"})
# StepResult counters tallied for pop_stats (row 0 of the tally is the cost)
_COUNTED_KEYS: tuple[str, ...] = ("attempts", "starts", "deliveries", "losses", "collisions", "receptions",
                                  "missed_receptions")


class ConsensusVecEnv(VecEnv):
    """``R`` copies × ``N`` agents of the consensus system as one SB3 ``VecEnv`` of ``R·N`` sub-environments.

    :param n_copies: number of independent copies R >= 1
    :param step_infos: step infos carry the copy's ``cost`` and counts
        (:data:`~cnet_env.envs.pettingzoo_env.GROUP_INFO_KEYS`); ``False``: only ``TimeLimit.truncated`` (and
        ``terminal_observation`` at the horizon), all that SB3 reads, for training, where building R·N full dicts per
        step was about a third of the env's step time (``training.train`` uses it; the counts stay available through
        :meth:`pop_stats`)
    :param config: keyword arguments of :class:`~cnet_env.sim.config.ConsensusConfig` (``n_agents``, ``mac``,
        ``tau``, ``dt``, ``slot``, ``loss_prob``, ``comm_cost``, ``max_cycles``, ``render_mode``)
    """

    def __init__(self, n_copies: int = 16, *, step_infos: bool = True, **config: Any) -> None:
        if not isinstance(step_infos, bool):
            raise TypeError(f"step_infos must be a bool, got {type(step_infos).__name__} {step_infos!r}")
        #: whether step infos carry the copy's cost and counts (the class's ``step_infos``)
        self.step_infos = step_infos
        self.config = ConsensusConfig.from_kwargs(**config)
        self.core = ConsensusCore(self.config, n_copies=n_copies)  # validates n_copies
        self.n_copies = self.core.n_copies
        self.n_agents = self.config.n_agents
        n_envs = self.n_copies * self.n_agents
        low, high = self.core.obs_bounds()
        observation_space = spaces.Box(low, high, (OBS_DIM,), np.float32)
        action_space = spaces.Discrete(2)
        # per-sub-env attributes created with set_attr (DummyVecEnv would set them on each env object)
        self._extra_attrs: list[dict[str, Any]] = [{} for _ in range(n_envs)]
        self._copy_index = np.repeat(np.arange(self.n_copies), self.n_agents)
        self._copy_of_env: list[int] = self._copy_index.tolist()
        self._info_keys: tuple[str, ...] = ("cost",) + GROUP_INFO_KEYS
        super().__init__(n_envs, observation_space, action_space)
        self.metadata = {"render_modes": ["human", "ansi", "rgb_array"], "render_fps": 10}  # type: ignore[dict-item]  # SB3 annotates dict[str, list], Gymnasium's render_fps is an int
        self._episode_seeds = EpisodeSeeds()
        self._actions: np.ndarray | None = None
        self._renderer = CopyRenderer(self.core, self.render_mode)
        self._totals = np.zeros((1 + len(_COUNTED_KEYS), self.n_copies))
        self._tally_steps = 0
        #: the last step's :class:`~cnet_env.sim.core.StepResult` (per-agent flags ``started``, ``lost``, … of
        #: every copy)
        self.last_result: StepResult | None = None
        #: ``(x, e)`` of every copy at the last horizon, just before the automatic reset (``None`` before one)
        self.terminal_state: tuple[np.ndarray, np.ndarray] | None = None
        #: wall-clock seconds spent inside :meth:`step_wait` and :meth:`reset` (to measure the env's share)
        self.step_seconds = 0.0

    # ------------------------------------------------------------------ seeding and reset
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Set the seed of the next :meth:`reset` (used once, then the sequence continues).

        All sub-environments share this one seed: the core spawns an independent stream per copy from it.

        :param seed: a non-negative int; ``None`` draws one from fresh OS entropy
        :return: the seed, once per sub-environment
        """
        if seed is None:
            # fresh entropy, as SB3 does, but without touching numpy's global RNG
            seed = int(np.random.SeedSequence().generate_state(1)[0])
        seed_sequence(seed)  # validate now rather than at the next reset
        self._seeds = [int(seed)] * self.num_envs
        return self._seeds

    def reset(self) -> VecEnvObs:
        """Start a new episode in every copy; uses the seed given to :meth:`seed`, if any, once.

        :return: observations ``(R·N, 9)`` float32
        """
        started = time.perf_counter()
        seed = self._seeds[0]
        obs = self.core.reset(seed=self._episode_seeds.next(seed))
        self._reset_seeds()
        self._reset_options()
        # the keys of a step's infos (zero counts), so consumers can build their layout from the reset
        template: dict[str, Any] = dict.fromkeys(self._info_keys, 0)
        template["cost"] = 0.0
        template["TimeLimit.truncated"] = False
        self.reset_infos = [template.copy() for _ in range(self.num_envs)]
        self._renderer.start()
        self.step_seconds += time.perf_counter() - started
        return obs.reshape(self.num_envs, OBS_DIM)

    # ------------------------------------------------------------------ stepping
    def step_async(self, actions: np.ndarray) -> None:
        """Check and store the actions of all sub-environments: ``(R·N,)`` (or ``(R·N, 1)``) of 0/1.

        :param actions: an array (or sequence) of ``R·N`` numbers or bools, each 0 or 1 (the values are checked
            by the core at :meth:`step_wait`)
        :raises TypeError: ``actions`` is ``None``, a dict, or not numeric
        :raises ValueError: it does not have ``R·N`` entries
        """
        if actions is None or isinstance(actions, (str, bytes, dict)):
            raise TypeError(
                f"actions must be an array of {self.num_envs} entries (R·N: one 0/1 per sub-environment), got "
                f"{type(actions).__name__} {actions!r}")
        array = np.asarray(actions)
        if not (np.issubdtype(array.dtype, np.number) or array.dtype == bool):
            raise TypeError(
                f"actions must be an array of {self.num_envs} numbers or bools (R·N: one 0/1 per sub-environment), "
                f"got {type(actions).__name__} of dtype {array.dtype}")
        if array.size != self.num_envs:
            raise ValueError(f"actions must have {self.num_envs} entries (R·N), got shape {array.shape}")
        self._actions = array

    def step_wait(self) -> VecEnvStepReturn:
        """Step every copy once; autoreset all copies together at the horizon.

        :return: ``(obs (R·N, 9) float32, rewards (R·N,) float32, dones (R·N,) bool, infos)``
        """
        started_at = time.perf_counter()
        if self._actions is None:
            raise RuntimeError("step_wait() called without step_async()")
        actions = self._actions
        self._actions = None
        result = self.core.step(actions.reshape(self.n_copies, self.n_agents))
        obs = self.core.observe().reshape(self.num_envs, OBS_DIM)
        rewards = np.repeat(result.reward.astype(np.float32), self.n_agents)
        truncated = self.core.step_count >= self.config.max_cycles
        self._accumulate(result)
        self.last_result = result
        self._renderer.record(result)
        infos = (self._infos(result, truncated) if self.step_infos
                 else [{"TimeLimit.truncated": truncated} for _ in range(self.num_envs)])
        if truncated:
            dones = np.ones(self.num_envs, dtype=bool)
            for i, info in enumerate(infos):
                info["terminal_observation"] = obs[i]
            # the copies' states at the horizon, for wrappers that observe more than the agents do (a
            # centralised critic's inputs for the terminal observation): the reset below overwrites them
            self.terminal_state = (self.core.x.copy(), self.core.e.copy())
            obs = self.core.reset(seed=self._episode_seeds.next(None)).reshape(self.num_envs, OBS_DIM)
            self._renderer.start()
        else:
            dones = np.zeros(self.num_envs, dtype=bool)
        self.step_seconds += time.perf_counter() - started_at
        return obs, rewards, dones, infos

    def _infos(self, result: StepResult, truncated: bool) -> list[dict[str, Any]]:
        # One dict per sub-environment, never shared: wrappers write into single infos (VecMonitor's episode
        # statistics, VecNormalize's terminal observation, a user's own keys), and a write into one agent's info
        # must not show up in its copy mates'. The fields are converted once per copy with tolist() (R·N dicts of
        # numpy scalars would cost more than the simulation step), then the copy's dict is shallow-copied once per
        # agent, the cheapest way to make R·N dicts (a fraction of a µs each: docs/reliability.md,
        # ``python -m benchmarks.reliability``).
        columns = [result.cost.tolist()] + [getattr(result, key).tolist() for key in GROUP_INFO_KEYS]
        keys = self._info_keys
        extra = {"TimeLimit.truncated": truncated}
        per_copy = [dict(zip(keys, values, strict=True), **extra) for values in zip(*columns, strict=True)]
        return list(map(dict.copy, [info for info in per_copy for _ in range(self.n_agents)]))

    def _accumulate(self, result: StepResult) -> None:
        totals = self._totals
        totals[0] += result.cost
        for row, key in enumerate(_COUNTED_KEYS, start=1):
            totals[row] += getattr(result, key)
        self._tally_steps += 1

    def pop_stats(self) -> dict[str, float]:
        """Summarise the steps since the last call and start a new tally.

        :return: ``normalized_cost`` (J/(τ·tr L) over those steps: J/(τN(N−1)) unless ``cost_graph`` is the
            communication graph), ``load`` (starts per unit time × τ), ``attempt_load``, ``loss_rate`` and
            ``collision_rate`` (per packet that came due; on a general graph ``collision_rate`` is per reception,
            as its ``collisions`` counter), ``reception_loss_rate`` (per reception), ``steps``; NaN where nothing
            was counted
        """
        cfg = self.config
        totals = self._totals.sum(axis=1)
        cost, counts = float(totals[0]), totals[1:].tolist()
        attempts, starts, deliveries, losses, collisions, receptions, missed = counts
        sim_time = self._tally_steps * cfg.dt * self.n_copies
        self._totals[:] = 0.0
        steps, self._tally_steps = self._tally_steps, 0
        due = deliveries + losses
        receptions_due = receptions + missed
        nan = float("nan")
        topology = self.core.topology
        norm = topology.cost_normalization(cfg.tau)
        return {
            "normalized_cost": cost / sim_time / norm if sim_time else nan,
            "load": starts / sim_time * cfg.tau if sim_time else nan,
            "attempt_load": attempts / sim_time * cfg.tau if sim_time else nan,
            "loss_rate": losses / due if due else nan,
            "collision_rate": topology.collision_rate(collisions, due, receptions_due),
            "reception_loss_rate": missed / receptions_due if receptions_due else nan,
            "steps": float(steps),
        }

    # ------------------------------------------------------------------ attributes and methods
    def _indices(self, indices: VecEnvIndices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, (int, np.integer)):
            indices = [int(indices)]
        out = []
        for i in indices if isinstance(indices, Iterable) else [indices]:
            i = int(i)
            if not -self.num_envs <= i < self.num_envs:
                raise IndexError(f"sub-env index {i} out of range for num_envs={self.num_envs}")
            out.append(i % self.num_envs)
        return out

    def _attr_of(self, i: int, attr_name: str) -> Any:
        if attr_name in self._extra_attrs[i]:
            return self._extra_attrs[i][attr_name]
        if attr_name == "config":
            return self.config
        if attr_name == "copy_index":
            return i // self.n_agents
        if attr_name == "agent_index":
            return i % self.n_agents
        if attr_name in _SHARED_ATTRS:
            return getattr(self.config, attr_name)
        raise AttributeError(
            f"sub-environments have no attribute {attr_name!r}; available: the ConsensusConfig fields, 'config', "
            f"'copy_index', 'agent_index', and attributes set with set_attr")

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """Attribute of each addressed sub-environment: a config field (e.g. ``"n_agents"``, ``"mac"``),
        ``"config"``, ``"copy_index"``, ``"agent_index"``, or one set with :meth:`set_attr`.

        :param attr_name: the attribute
        :param indices: sub-environments (``None``: all)
        :return: one value per addressed sub-environment
        """
        return [self._attr_of(i, attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute of the addressed sub-environments.

        A config field can change only for all sub-environments together (they share one core), and only those of
        :data:`MUTABLE_CONFIG_FIELDS`, validated as at construction; any other name is stored per sub-environment,
        as ``DummyVecEnv`` would set it on each env object.

        :param attr_name: the attribute
        :param value: its new value
        :param indices: sub-environments (``None``: all)
        """
        targets = self._indices(indices)
        if attr_name in _SHARED_ATTRS:
            if attr_name not in MUTABLE_CONFIG_FIELDS:
                raise ValueError(
                    f"{attr_name!r} cannot be changed on a running ConsensusVecEnv (only {MUTABLE_CONFIG_FIELDS}); "
                    "create a new ConsensusVecEnv instead")
            if sorted(targets) != list(range(self.num_envs)):
                raise ValueError(f"{attr_name!r} is shared by all copies; set it for all sub-environments "
                                 "(indices=None)")
            self.config = dataclasses.replace(self.config, **{attr_name: value})
            self.core.config = self.config
            return
        for i in targets:
            self._extra_attrs[i][attr_name] = value

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method per addressed sub-environment.

        Supported: ``"state"`` (the copy's global state, as the PettingZoo env's ``state()``), ``"observe"`` (the
        sub-environment's current observation), ``"render"`` (copy 0's rendering, see :meth:`render`).

        :param method_name: the method
        :param indices: sub-environments (``None``: all)
        :return: one result per addressed sub-environment
        """
        targets = self._indices(indices)
        if method_name == "state":
            if self.core.step_count < 0:
                raise RuntimeError("state() called before reset()")
            states = self.core.state()
            return [states[i // self.n_agents] for i in targets]
        if method_name == "observe":
            if self.core.step_count < 0:
                raise RuntimeError("observe() called before reset()")
            obs = self.core.observe().reshape(self.num_envs, OBS_DIM)
            return [obs[i] for i in targets]
        if method_name == "render":
            return [self._renderer.render() for _ in targets]
        raise AttributeError(f"sub-environments have no method {method_name!r}; supported: 'state', 'observe', "
                             "'render'")

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """No sub-environment is a Gymnasium env, so none is wrapped: ``[False]`` per addressed sub-environment."""
        return [False for _ in self._indices(indices)]

    # ------------------------------------------------------------------ rendering (copy 0)
    def get_images(self) -> Sequence[np.ndarray | None]:
        """Copy 0's picture only (one image, not one per sub-environment: they would show the same copy)."""
        if self.render_mode != "rgb_array":
            warnings.warn(f"render_mode is {self.render_mode!r}; get_images() needs 'rgb_array'", stacklevel=2)
            return [None]
        return [cast(np.ndarray, self._renderer.render())]  # an rgb_array image

    def render(self, mode: str | None = None) -> np.ndarray | str | None:  # type: ignore[override]  # ansi: text, beyond SB3's signature
        """Render copy 0 in the render mode given at construction.

        :param mode: ``None`` or the construction's render mode (Gymnasium fixes the mode at construction)
        :return: ``rgb_array``: an ``(H, W, 3)`` uint8 image; ``ansi``: the last step as text; else ``None``
        """
        if mode is not None and mode != self.render_mode:
            warnings.warn(f"render mode {mode!r} differs from the render_mode {self.render_mode!r} given at "
                          "construction", stacklevel=2)
            return None
        if self.render_mode is None:
            warnings.warn("render() called without a render_mode; pass render_mode=... to ConsensusVecEnv",
                          stacklevel=2)
            return None
        return self._renderer.render()

    def close(self) -> None:
        """Nothing to release."""


def fold_sign(obs: np.ndarray) -> np.ndarray:
    """Map observations to the representative of their class under the symmetry e → −e.

    The system is symmetric under flipping the sign of every state and noise, so an agent's best decision
    depends on ``(e, e_step_start)`` only through ``(|e|, sign(e)·e_step_start)``. Feeding that instead of the
    raw pair saves a network from having to learn the symmetry (e.g. the paper's trigger ``|e| >= Δ`` becomes a
    single threshold); the bridge-crossing information (where the step started relative to where it ended) is
    kept.

    :param obs: observations ``(..., OBS_DIM)``
    :return: a float32 copy with ``e ← |e|`` and ``e_step_start ← sign(e)·e_step_start`` (sign(0) = +1)
    """
    out = np.array(obs, dtype=np.float32, copy=True)
    sign = np.where(out[..., OBS_E] < 0, np.float32(-1), np.float32(1))
    out[..., OBS_E] *= sign
    out[..., OBS_E_STEP_START] *= sign
    return out


def bounded_features(obs: np.ndarray, config: ConsensusConfig, time_cap: float) -> np.ndarray:
    """Sign-folded observations whose unbounded clocks are replaced by bounded features.

    On top of :func:`fold_sign`:

    * ``time_since_start`` is clipped at ``time_cap``;
    * ``time_since_arrival`` is replaced by a 0/1 flag "the last transmission came due and did not arrive"
      (``time_since_start >= τ`` and the last arrival is older than that packet's due time). Which is what a
      policy can usefully learn from it (after a loss the group disagrees by more than ``e`` shows), but bounded.

    Why: with the raw clock a run of collisions drives ``time_since_arrival`` out of the training range, where a
    learned policy was seen to send at every step and never recover; bounded inputs stay in that range.

    :param obs: observations ``(..., OBS_DIM)``
    :param config: the system (for τ and dt)
    :param time_cap: clipping bound of ``time_since_start`` (> 0)
    :return: a float32 copy with the features
    """
    out = fold_sign(obs)
    since_start = out[..., OBS_TIME_SINCE_START]
    due = since_start >= config.tau - 0.5 * config.dt
    # a delivered packet arrived exactly τ after its start: time since arrival = time since start − τ
    lost = due & (out[..., OBS_TIME_SINCE_ARRIVAL] > since_start - config.tau + 0.5 * config.dt)
    out[..., OBS_TIME_SINCE_ARRIVAL] = lost
    np.minimum(since_start, np.float32(time_cap), out=out[..., OBS_TIME_SINCE_START])
    return out


def clipped_features(obs: np.ndarray, time_cap: float) -> np.ndarray:
    """Sign-folded observations with both clocks (time since start, time since arrival) clipped at ``time_cap``.

    A middle ground between :func:`fold_sign` and :func:`bounded_features`: the time since the last arrival keeps
    its information (how long the group has gone without a successful update, e.g. over several losses) but
    cannot leave ``[0, time_cap]``.

    :param obs: observations ``(..., OBS_DIM)``
    :param time_cap: clipping bound (> 0)
    :return: a float32 copy with the features
    """
    out = fold_sign(obs)
    cap = np.float32(time_cap)
    for index in (OBS_TIME_SINCE_START, OBS_TIME_SINCE_ARRIVAL):
        np.minimum(out[..., index], cap, out=out[..., index])
    return out


#: Names accepted by :func:`feature_map`.
FEATURE_MAPS: tuple[str, ...] = ("raw", "folded", "bounded", "clipped")


def feature_map(name: str, config: ConsensusConfig, time_cap: float | None = None
                ) -> Callable[[np.ndarray], np.ndarray] | None:
    """The observation transform a policy is trained and evaluated with.

    :param name: ``raw`` (none), ``folded`` (:func:`fold_sign`), ``bounded`` (:func:`bounded_features`) or
        ``clipped`` (:func:`clipped_features`)
    :param config: the system
    :param time_cap: ``bounded``/``clipped``: clipping bound of the clocks (default 20·τ)
    :return: the transform, or ``None`` for ``raw``
    """
    if name == "raw":
        return None
    if name == "folded":
        return fold_sign
    if name in ("bounded", "clipped"):
        cap = 20.0 * config.tau if time_cap is None else float(time_cap)
        if not cap > 0:
            raise ValueError(f"time_cap must be > 0, got {time_cap!r}")
        if name == "clipped":
            return functools.partial(clipped_features, time_cap=cap)
        return functools.partial(bounded_features, config=config, time_cap=cap)
    raise ValueError(f"feature map must be one of {FEATURE_MAPS}, got {name!r}")


class VecObsTransform(VecEnvWrapper):
    """Apply an observation transform (e.g. from :func:`feature_map`) to observations and terminal observations.

    :param venv: the VecEnv to wrap (observations ``(n_envs, OBS_DIM)``)
    :param transform: maps ``(..., OBS_DIM)`` arrays to arrays of the same shape
    """

    def __init__(self, venv: VecEnv, transform: Callable[[np.ndarray], np.ndarray]) -> None:
        super().__init__(venv)
        self.transform = transform

    def reset(self) -> VecEnvObs:
        """Reset the wrapped env; transformed observations."""
        return self.transform(cast(np.ndarray, self.venv.reset()))  # a ConsensusVecEnv: one array

    def step_wait(self) -> VecEnvStepReturn:
        """Step the wrapped env; transformed observations (and ``terminal_observation`` entries)."""
        obs, rewards, dones, infos = self.venv.step_wait()
        if dones.any():
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = self.transform(info["terminal_observation"])
        return self.transform(cast(np.ndarray, obs)), rewards, dones, infos
