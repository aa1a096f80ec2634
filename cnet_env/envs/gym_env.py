"""Gymnasium face: one centralised controller choosing the joint action from the global state."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from cnet_env.envs.pettingzoo_env import AGENT_FLAG_KEYS, group_info, reset_group_info
from cnet_env.envs.render import CopyRenderer
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import ConsensusCore
from cnet_env.sim.streams import EpisodeSeeds


class ConsensusGymEnv(gymnasium.Env):
    """Centralised single-agent view of the consensus system (``cnet_env/Consensus-v0``).

    Make it with ``gymnasium.make("cnet_env:cnet_env/Consensus-v0", **kwargs)`` (why the prefix: :mod:`cnet_env`).

    The physics, channel, reward and episode end are those of
    :class:`~cnet_env.envs.pettingzoo_env.ConsensusParallelEnv` (same core, one copy); only the interface differs:

    * action: ``MultiBinary(N)``, entry i = 1 asks agent i to transmit;
    * observation: the global state, ``Box(N + 9N,)`` float32 (states centred on their mean, then every
      agent's local observation);
    * reward: the team reward; ``info`` has the unpenalised ``cost``, the group counts of ``GROUP_INFO_KEYS`` and
      ``(N,)`` bool arrays of ``AGENT_FLAG_KEYS`` (:mod:`cnet_env.envs.pettingzoo_env`), zeros at the reset;
    * ``terminated`` is always False, ``truncated`` becomes True after ``max_cycles`` steps.

    Keyword arguments as for the PettingZoo env.
    """

    metadata = {"render_modes": ["human", "ansi", "rgb_array"], "render_fps": 10}

    def __init__(self, **config: Any) -> None:
        self.config = ConsensusConfig.from_kwargs(**config)
        self.render_mode = self.config.render_mode
        self.core = ConsensusCore(self.config, n_copies=1)
        n = self.config.n_agents
        self.action_space = spaces.MultiBinary(n)
        low, high = self.core.state_bounds()
        self.observation_space = spaces.Box(low, high, low.shape, np.float32)
        self._seeds = EpisodeSeeds()
        self._renderer = CopyRenderer(self.core, self.render_mode)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; the same ``seed`` gives the same episode.

        :param seed: a non-negative int, or ``None`` (continue the seed sequence)
        :param options: ignored
        :return: ``(state, info)``; the info has the keys of a step's info, with zero counts
        """
        super().reset(seed=seed)
        self.core.reset(seed=self._seeds.next(seed))
        self._renderer.start()
        info = reset_group_info()
        n = self.config.n_agents
        for key in AGENT_FLAG_KEYS:
            info[key] = np.zeros(n, dtype=bool)
        return self.core.state()[0], info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Apply the joint action (``MultiBinary(N)``: N entries, each 0 or 1).

        :param action: N entries, each 0 or 1
        :return: ``(state, reward, terminated, truncated, info)``
        """
        if self.core.step_count < 0:
            raise RuntimeError("step() called before reset()")
        if self.core.step_count >= self.config.max_cycles:
            raise RuntimeError("step() called after the episode was truncated; call reset()")
        joint = np.asarray(action)
        if joint.shape != (self.config.n_agents,):
            raise ValueError(f"action must have shape ({self.config.n_agents},), got {joint.shape}")
        result = self.core.step(joint[None, :])
        info = group_info(result, 0)
        for key in AGENT_FLAG_KEYS:
            info[key] = getattr(result, key)[0].copy()
        truncated = self.core.step_count >= self.config.max_cycles
        self._renderer.record(result)
        return self.core.state()[0], float(result.reward[0]), False, truncated, info

    def render(self) -> np.ndarray | str | None:
        """``ansi``: the last step as text; ``rgb_array``: the recent trajectory; ``human``: prints the text."""
        return self._renderer.render()
