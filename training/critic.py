"""A centralised critic for the shared policy: the value network also sees the copy's state, the policy does not.

With a team reward the value of an agent's situation depends on everybody's errors, which its own observation
does not show; a critic on local observations alone is a poor baseline and the policy gradient is noisy. Here
(``training.train --critic state``, the MAPPO recipe: centralised training, decentralised execution) each row the
learner sees is the agent's features followed by :data:`STATE_COLUMNS` columns describing its copy, and
:class:`LocalActorPolicy` feeds only the first ``actor_dim`` columns (the agent's own) to the policy network. A
trained policy therefore acts on local information only: :class:`training.sb3_run.SB3BatchedPolicy` pads the
state columns with zeros, which the policy network never reads.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.torch_layers import MlpExtractor
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from torch import nn

from cnet_env.envs.vec_env import ConsensusVecEnv

__all__ = ["CRITICS", "STATE_COLUMNS", "copy_state_columns", "VecCriticState", "LocalActorPolicy"]

#: Choices of :attr:`training.train.TrainConfig.critic`.
CRITICS: tuple[str, ...] = ("local", "state")
#: The copy's state as the critic sees it (one value per copy, the same in all its agents' rows).
STATE_COLUMNS: tuple[str, ...] = ("disagreement", "mean_e2", "max_abs_e")


def copy_state_columns(x: np.ndarray, e: np.ndarray, tau: float) -> np.ndarray:
    """:data:`STATE_COLUMNS` of every copy: xᵀLx / (N(N−1)τ) (L of the complete graph), mean e_i² / τ and
    max |e_i| / √τ (the errors since the last start, on the scale of their growth over one τ).

    :param x: states ``(R, N)``
    :param e: errors since the last start ``(R, N)``
    :param tau: transmission time τ
    :return: ``(R, 3)`` float32
    """
    n = x.shape[1]
    disagreement = n * np.einsum("ij,ij->i", x, x) - x.sum(axis=1) ** 2
    out = np.empty((x.shape[0], len(STATE_COLUMNS)), dtype=np.float32)
    out[:, 0] = disagreement / (n * (n - 1) * tau)
    out[:, 1] = np.einsum("ij,ij->i", e, e) / (n * tau)
    out[:, 2] = np.abs(e).max(axis=1) / np.sqrt(tau)
    return out


class VecCriticState(VecEnvWrapper):
    """Append the copy's :data:`STATE_COLUMNS` to every agent's row (terminal observations included).

    :param venv: the VecEnv to wrap (rows of ``raw``'s sub-environments, possibly transformed)
    :param raw: the ConsensusVecEnv whose copies are described
    """

    def __init__(self, venv: VecEnv, raw: ConsensusVecEnv) -> None:
        space = venv.observation_space
        assert isinstance(space, gym.spaces.Box)  # the consensus env's feature rows
        low = np.concatenate([space.low, np.zeros(len(STATE_COLUMNS), dtype=np.float32)])
        high = np.concatenate([space.high, np.full(len(STATE_COLUMNS), np.inf, dtype=np.float32)])
        super().__init__(venv, observation_space=gym.spaces.Box(low, high, dtype=np.float32))
        self.raw = raw

    def _append(self, obs: Any, x: np.ndarray, e: np.ndarray) -> np.ndarray:
        assert isinstance(obs, np.ndarray)  # rows of a Box observation (the constructor checked the space)
        state = np.repeat(copy_state_columns(x, e, self.raw.config.tau), self.raw.n_agents, axis=0)
        return np.concatenate([obs.reshape(state.shape[0], -1), state], axis=1)

    def reset(self):
        """Reset the wrapped env; rows with the copies' state."""
        obs = self.venv.reset()
        return self._append(obs, self.raw.core.x, self.raw.core.e)

    def step_wait(self):
        """Step the wrapped env; rows (and terminal observations) with the copies' state."""
        obs, rewards, dones, infos = self.venv.step_wait()
        if dones.any() and self.raw.terminal_state is not None:
            terminal = np.stack([info["terminal_observation"] for info in infos])
            terminal = self._append(terminal, *self.raw.terminal_state)
            for info, row in zip(infos, terminal, strict=True):
                info["terminal_observation"] = row
        return self._append(obs, self.raw.core.x, self.raw.core.e), rewards, dones, infos


class _LocalActorExtractor(nn.Module):
    """:class:`~stable_baselines3.common.torch_layers.MlpExtractor`'s two networks, the policy network reading the
    first ``actor_dim`` features only."""

    def __init__(self, feature_dim: int, actor_dim: int, net_arch: Any, activation_fn: type[nn.Module],
                 device: th.device | str) -> None:
        super().__init__()
        self.actor_dim = actor_dim
        actor = MlpExtractor(actor_dim, net_arch=net_arch, activation_fn=activation_fn, device=device)
        critic = MlpExtractor(feature_dim, net_arch=net_arch, activation_fn=activation_fn, device=device)
        self.policy_net, self.value_net = actor.policy_net, critic.value_net
        self.latent_dim_pi, self.latent_dim_vf = actor.latent_dim_pi, critic.latent_dim_vf

    def forward(self, features: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: th.Tensor) -> th.Tensor:
        return self.policy_net(features[..., : self.actor_dim])

    def forward_critic(self, features: th.Tensor) -> th.Tensor:
        return self.value_net(features)


class LocalActorPolicy(ActorCriticPolicy):
    """SB3's ``MlpPolicy`` whose policy network reads only the first ``actor_dim`` observation columns (the
    agent's own features) while the value network reads them all (decentralised actor, centralised critic).

    :param actor_dim: the number of leading columns the policy network sees
    :param args: :class:`~stable_baselines3.common.policies.ActorCriticPolicy`'s arguments
    :param kwargs: its keyword arguments
    """

    def __init__(self, *args: Any, actor_dim: int, **kwargs: Any) -> None:
        self.actor_dim = int(actor_dim)
        super().__init__(*args, **kwargs)

    def _build_mlp_extractor(self) -> None:
        # SB3 declares an MlpExtractor; what it uses is forward_actor/forward_critic and the latent sizes
        self.mlp_extractor = _LocalActorExtractor(  # type: ignore[assignment]
            self.features_dim, self.actor_dim, self.net_arch, self.activation_fn, self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data["actor_dim"] = self.actor_dim
        return data
