"""TorchRL face: one batched core as a native TorchRL ``EnvBase``, in the manner of TorchRL's ``VmasEnv``.

:class:`ConsensusTorchRLEnv` steps ``R`` copies of the N-agent system in ONE
:class:`~cnet_env.sim.core.ConsensusCore` (no per-copy Python loop): ``batch_size = [R]`` and one agent group,
``"agents"``, of N agents. Its keys and their shapes, episodes (one clock for all copies: a ``"_reset"`` mask that
selects only some is refused), seeding (that of :class:`~cnet_env.envs.vec_env.ConsensusVecEnv`), device and dtype
are docs/torchrl.md's "Use" and "Keys". The info entries sit in the observation spec, as ``VmasEnv`` puts its
infos; a reset gives zero counts, cost 0 and False flags (the keys of
:func:`cnet_env.envs.pettingzoo_env.reset_infos`). Install with ``pip install "cnet_env[torchrl]"`` (``import
cnet_env`` never imports torch or torchrl).
"""

from __future__ import annotations

import operator
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

from cnet_env.envs.pettingzoo_env import AGENT_FLAG_KEYS
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import COUNTER_KEYS, OBS_DIM, ConsensusCore, StepResult
from cnet_env.sim.streams import EpisodeSeeds, SeedLike, seed_sequence

#: Name of the agent group (the key of every per-agent entry), as ``VmasEnv`` and BenchMARL call it.
GROUP = "agents"

#: The dtypes allowed for rewards, the cost and the state.
FLOAT_DTYPES: tuple[torch.dtype, ...] = (torch.float32, torch.float64)

_DONE_KEYS: tuple[str, ...] = ("done", "terminated", "truncated")
_CPU = torch.device("cpu")
_COUNTERS = operator.attrgetter(*COUNTER_KEYS)
_FLAGS = operator.attrgetter(*AGENT_FLAG_KEYS)


class ConsensusTorchRLEnv(EnvBase):
    """``R`` copies × ``N`` agents of the consensus system as one batched TorchRL environment (module docstring).

    :param n_copies: number of independent copies R >= 1 (the env's ``batch_size`` is ``[R]``)
    :param device: where the returned tensors live (the simulation itself runs in numpy on the CPU)
    :param dtype: ``torch.float32`` (default) or ``torch.float64``: dtype of the reward, the cost and the state
    :param categorical_actions: actions are ``(R, N)`` integers 0/1 (``Categorical``, default); ``False``:
        ``(R, N, 2)`` one-hot vectors (``OneHot``)
    :param state: add the global ``"state"`` entry (``ConsensusCore.state()``, one more observation per step)
    :param config: keyword arguments of :class:`~cnet_env.sim.config.ConsensusConfig` (``n_agents``, ``mac``,
        ``tau``, ``dt``, ``graph``, ``comm_cost``, ``max_cycles``, …; ``render_mode`` must stay ``None``)
    """

    def __init__(self, n_copies: int = 16, *, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32,
                 categorical_actions: bool = True, state: bool = False, **config: Any) -> None:
        if dtype not in FLOAT_DTYPES:
            raise ValueError(f"dtype must be torch.float32 or torch.float64, got {dtype!r}")
        for name, flag in (("categorical_actions", categorical_actions), ("state", state)):
            if not isinstance(flag, bool):
                raise TypeError(f"{name} must be a bool, got {type(flag).__name__} {flag!r}")
        try:
            torch_device = torch.device(device)
        except (RuntimeError, TypeError) as error:
            raise ValueError(f"device must be a torch device or its name ('cpu', 'cuda:0', ...), got {device!r}"
                             ) from error
        self.config = ConsensusConfig.from_kwargs(**config)
        if self.config.render_mode is not None:
            raise ValueError(f"render_mode must be None for ConsensusTorchRLEnv, got {self.config.render_mode!r}; "
                             "render one copy with cnet_env.parallel_env(render_mode=...)")
        #: the batched simulator (validates ``n_copies``)
        self.core = ConsensusCore(self.config, n_copies=n_copies)
        self.n_copies = self.core.n_copies
        self.n_agents = self.config.n_agents
        self.dtype = dtype
        self.categorical_actions = categorical_actions
        self.with_state = state
        super().__init__(device=torch_device, batch_size=torch.Size([self.n_copies]))
        self._episode_seeds = EpisodeSeeds()
        self._next_seed: SeedLike = None
        self._group_size = torch.Size([self.n_copies, self.n_agents])
        self._np_dtype = np.float32 if dtype == torch.float32 else np.float64
        self._action_shape = self._group_size if categorical_actions else torch.Size([*self._group_size, 2])
        self._make_specs()

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        """Build every spec once, with the leading batch dimension ``[R]`` (the group's ``[R, N]``)."""
        r, n, device = self.n_copies, self.n_agents, self.device
        group_shape = torch.Size([r, n])
        low, high = self.core.obs_bounds()
        observation = Bounded(low=torch.as_tensor(low).expand(r, n, OBS_DIM), high=torch.as_tensor(high).expand(
            r, n, OBS_DIM), shape=(r, n, OBS_DIM), dtype=torch.float32, device=device)
        info: dict[str, Any] = {"cost": Unbounded(shape=group_shape, dtype=self.dtype, device=device)}
        info.update({key: Unbounded(shape=group_shape, dtype=torch.int64, device=device) for key in COUNTER_KEYS})
        info.update({key: Categorical(2, shape=group_shape, dtype=torch.bool, device=device)
                     for key in AGENT_FLAG_KEYS})
        observations: dict[str, Any] = {GROUP: Composite(observation=observation,
                                                         info=Composite(info, shape=group_shape, device=device),
                                                         shape=group_shape, device=device)}
        if self.with_state:
            s_low, s_high = (torch.as_tensor(b).expand(r, -1) for b in self.core.state_bounds())
            observations["state"] = Bounded(low=s_low, high=s_high, shape=s_low.shape, dtype=self.dtype,
                                            device=device)
        self.full_observation_spec = Composite(observations, shape=self.batch_size, device=device)
        action = (Categorical(2, shape=group_shape, dtype=torch.int64, device=device) if self.categorical_actions
                  else OneHot(2, shape=(r, n, 2), dtype=torch.int64, device=device))
        self.full_action_spec = Composite({GROUP: Composite(action=action, shape=group_shape, device=device)},
                                          shape=self.batch_size, device=device)
        self.full_reward_spec = Composite(
            {GROUP: Composite(reward=Unbounded(shape=(r, n, 1), dtype=self.dtype, device=device),
                              shape=group_shape, device=device)}, shape=self.batch_size, device=device)

        def flags(shape: tuple[int, ...]) -> dict[str, Any]:
            return {key: Categorical(2, shape=shape, dtype=torch.bool, device=device) for key in _DONE_KEYS}

        self.full_done_spec = Composite({**flags((r, 1)), GROUP: Composite(flags((r, n, 1)), shape=group_shape,
                                                                            device=device)},
                                        shape=self.batch_size, device=device)

    # ------------------------------------------------------------------ seeding and reset
    def _set_seed(self, seed: int | None) -> None:
        """Store the seed of the next reset (used once; later episodes continue its sequence).

        :param seed: a non-negative int; ``None`` keeps the current sequence (fresh OS entropy before any seed)
        """
        seed_sequence(seed)  # validate now (TypeError / ValueError) rather than at the next reset
        self._next_seed = seed

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        """Start a new episode in every copy (a ``seed=`` keyword acts as :meth:`set_seed` before it)."""
        if "seed" in kwargs:
            self._set_seed(kwargs.pop("seed"))
        if kwargs:
            raise TypeError(f"reset() got unexpected keyword arguments {sorted(kwargs)}; allowed: seed")
        if tensordict is not None:
            for key in self.reset_keys:
                mask = tensordict.get(key, None)
                if mask is not None and not bool(mask.all()):
                    raise ValueError(
                        f"ConsensusTorchRLEnv resets all {self.n_copies} copies together (they share one episode "
                        f"clock), but the reset mask {key!r} selects only some of them")
        seed, self._next_seed = self._next_seed, None
        obs = self.core.reset(seed=self._episode_seeds.next(seed))
        r, n = self.n_copies, self.n_agents
        counts = np.zeros((len(COUNTER_KEYS), r), dtype=np.int64)
        flags = np.zeros((len(AGENT_FLAG_KEYS), r, n), dtype=bool)
        return self._output(obs, np.zeros((2, r), dtype=self._np_dtype), counts, flags, False, None)

    # ------------------------------------------------------------------ stepping
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Step every copy once with the group's actions."""
        result = self.core.step(self._read_actions(tensordict.get((GROUP, "action"))))
        # one stack per kind: a copy (the core may hand out its read-only or reused buffers) and one tensor each
        money = np.stack((result.reward, result.cost), dtype=self._np_dtype)
        counts = np.stack(_COUNTERS(result))
        flags = np.stack(_FLAGS(result))
        truncated = self.core.step_count >= self.config.max_cycles
        return self._output(self.core.observe(), money, counts, flags, truncated, result)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        """Skip ``EnvBase``'s completion of missing done keys and reshaping of rewards: :meth:`_step` writes every
        done and reward entry at its spec's shape (tests/envs/test_torchrl_env.py checks the result is unchanged by
        it). It walked the nested done spec every step: the largest part of TorchRL's work around ``_step``.
        With ``run_type_checks`` the base method runs."""
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    def _read_actions(self, action: torch.Tensor) -> np.ndarray:
        if action.shape != self._action_shape:
            raise ValueError(f"('{GROUP}', 'action') must have shape {tuple(self._action_shape)} (copies, agents"
                             f"{'' if self.categorical_actions else ', one-hot'}), got {tuple(action.shape)}")
        array = (action if action.device == _CPU else action.cpu()).detach().numpy()
        if self.categorical_actions:
            return array  # the core checks the values (0/1 numbers or bools)
        if not ((array == 0) | (array == 1)).all() or not (array.sum(axis=-1) == 1).all():
            raise ValueError(f"('{GROUP}', 'action') must be one-hot vectors of length 2 (categorical_actions="
                             "False), got other values")
        return array[..., 1]

    def _output(self, obs: np.ndarray, money: np.ndarray, counts: np.ndarray, flags: np.ndarray, truncated: bool,
                result: StepResult | None) -> TensorDictBase:
        """The env's output tensordict from numpy arrays: ``money`` ``(2, R)`` (reward, cost), ``counts``
        ``(len(COUNTER_KEYS), R)``, ``flags`` ``(len(AGENT_FLAG_KEYS), R, N)``; ``result`` ``None`` at a reset (no
        reward entry)."""
        r, n = self.n_copies, self.n_agents
        # views, not indexing: a torch indexing call costs a few µs, and this runs every step
        reward, cost = torch.from_numpy(money).unsqueeze(2).unbind(0)
        counts_t = torch.from_numpy(counts).unsqueeze(2).expand(-1, r, n)
        info: dict[str, torch.Tensor] = {"cost": cost.expand(r, n)}
        info.update(zip(COUNTER_KEYS, counts_t.unbind(0), strict=True))
        info.update(zip(AGENT_FLAG_KEYS, torch.from_numpy(flags).unbind(0), strict=True))
        # done, terminated (never: the task is continuing), truncated: one (R, 1) row each of one array (a consumer
        # may write into one), the group's are views of them (torch.zeros_like of an expanded view took 7 ms at
        # 4096 × 12)
        ends = np.zeros((3, r, 1), dtype=bool)
        if truncated:
            ends[0] = ends[2] = True
        ends_t = torch.from_numpy(ends)
        done, terminated, truncated_t = ends_t.unbind(0)
        group_done, group_terminated, group_truncated = ends_t.unsqueeze(2).expand(3, r, n, 1).unbind(0)
        group: dict[str, Any] = {"observation": torch.from_numpy(obs), "info": info, "done": group_done,
                                 "terminated": group_terminated, "truncated": group_truncated}
        if result is not None:
            group["reward"] = reward.unsqueeze(2).expand(r, n, 1)
        # built unchecked (as TorchRL's own GymLikeEnv does): every entry above is a CPU tensor of the spec's shape
        source: dict[str, Any] = {GROUP: TensorDict._new_unsafe(group, batch_size=self._group_size, device=_CPU),
                                  "done": done, "terminated": terminated, "truncated": truncated_t}
        if self.with_state:
            source["state"] = torch.from_numpy(self.core.state()).to(self.dtype)
        out = TensorDict._new_unsafe(source, batch_size=self.batch_size, device=_CPU)
        return out if self.device == _CPU else out.to(self.device)

    def __repr__(self) -> str:
        cfg = self.config
        return (f"{type(self).__name__}(n_copies={self.n_copies}, n_agents={self.n_agents}, mac={cfg.mac!r}, "
                f"graph={cfg.graph!r}, batch_size={self.batch_size}, device={self.device}, dtype={self.dtype})")
