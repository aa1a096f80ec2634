"""Warm start by imitation: fit the shared policy (and its critic) to a baseline's behaviour before PPO.

PPO from a random policy found triggers no better than the paper's ET at N >= 6 within the budget
(docs/learned-triggers.md). ``training.train --imitate et_cs`` first runs ET with carrier sense (Δ for the load
budget, backoff window ``imitation_backoff``) through the training stack, then

* fits the policy network to the teacher's actions by maximum likelihood (the agents' own features in, the
  teacher's 0/1 decision out), and
* fits the value network to the discounted returns the teacher earned (normalised as PPO will see them),

so that PPO starts from carrier sense with a critic that already knows its value, and improves on it. The
teacher's memory (a pending request, its backoff countdown) and its same-step tie-break are not in an agent's
observation; the student learns the decision they imply on average.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from cnet_env.envs.vec_env import ConsensusVecEnv
from cnet_env.policies import EventTriggeredCarrierSense, et_delta_for_load

__all__ = ["TEACHERS", "make_teacher", "collect", "fit", "imitate"]

#: Choices of :attr:`training.train.TrainConfig.imitate`.
TEACHERS: tuple[str, ...] = ("et_cs",)


def make_teacher(name: str, raw: ConsensusVecEnv, load: float, backoff: float) -> EventTriggeredCarrierSense:
    """The baseline to imitate: ``et_cs``, ET with carrier sense with Δ for ``load`` on the grid (its achieved
    load is a little lower: carrier sense cancels some triggers; the dual ascent corrects the load afterwards).

    :param name: one of :data:`TEACHERS`
    :param raw: the training env (its N, τ, dt)
    :param load: the load Δ is chosen for
    :param backoff: the backoff window (time, a whole number of steps)
    :return: the teacher
    """
    if name not in TEACHERS:
        raise ValueError(f"imitate must be one of {TEACHERS}, got {name!r}")
    cfg = raw.config
    delta = et_delta_for_load(load, cfg.n_agents, cfg.tau, cfg.dt)
    return EventTriggeredCarrierSense(delta, backoff=backoff)


def collect(env: VecEnv, vec_normalize: VecNormalize, raw: ConsensusVecEnv, teacher: Any, steps: int,
            seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run the teacher through the training stack for ``steps`` steps of all copies.

    The stack's statistics (observation and return normalisation) learn from these steps as they would from
    PPO's; the observations are kept unnormalised and normalised afterwards with the final statistics.

    :param env: the top of the training stack (what PPO steps)
    :param vec_normalize: its VecNormalize
    :param raw: the ConsensusVecEnv at its bottom (the teacher reads its observations)
    :param teacher: a :class:`~cnet_env.policies.BaselinePolicy`
    :param steps: steps of every copy
    :param seed: the teacher's seed
    :return: ``(features (T, R·N, D), actions (T, R·N), rewards (T, R·N), dones (T, R·N))`` with the rewards as
        PPO sees them (scaled and normalised)
    """
    teacher.reset(raw.config, raw.n_copies, seed)
    env.reset()
    features: list[np.ndarray] = []
    actions, rewards, dones = [], [], []
    for _ in range(steps):
        action = teacher.act(raw.core.observe()).reshape(-1).astype(np.int64)
        original = vec_normalize.get_original_obs()
        assert isinstance(original, np.ndarray)  # a Box observation (a Dict one would give a dict)
        features.append(original.copy())
        actions.append(action)
        _, reward, done, _ = env.step(action)
        if done.any():  # a new episode in every copy: the teacher forgets its pending requests
            teacher.reset(raw.config, raw.n_copies, seed + len(actions))
        rewards.append(reward.copy())
        dones.append(done.copy())
    return np.stack(features), np.stack(actions), np.stack(rewards), np.stack(dones)


def _returns(rewards: np.ndarray, dones: np.ndarray, gamma: float) -> np.ndarray:
    """Discounted returns, cut at episode ends and at the end of the data (so the last ~1/(1−γ) steps' targets
    are short; :func:`fit` leaves them out)."""
    out = np.zeros_like(rewards, dtype=np.float64)
    running = np.zeros(rewards.shape[1])
    for t in range(rewards.shape[0] - 1, -1, -1):
        running = rewards[t] + gamma * running * (1.0 - dones[t])
        out[t] = running
    return out


def fit(model: BaseAlgorithm, obs: np.ndarray, actions: np.ndarray, returns: np.ndarray, value_mask: np.ndarray,
        epochs: int, batch_size: int, vf_coef: float) -> dict[str, float]:
    """Maximum likelihood of the teacher's actions plus ``vf_coef`` × the value error (on the rows of
    ``value_mask``, whose return targets are complete), with the model's optimizer.

    :return: the last epoch's mean ``nll``, ``value_mse`` and the student's ``agreement`` with the teacher
    """
    # PPO and A2C: on-policy algorithms with an actor-critic policy (the clipping norm and evaluate_actions)
    assert isinstance(model, OnPolicyAlgorithm) and isinstance(model.policy, ActorCriticPolicy)
    policy = model.policy
    policy.set_training_mode(True)
    obs_t = th.as_tensor(obs, dtype=th.float32)
    act_t = th.as_tensor(actions, dtype=th.long)
    ret_t = th.as_tensor(returns, dtype=th.float32)
    mask_t = th.as_tensor(value_mask, dtype=th.float32)
    generator = th.Generator().manual_seed(0)
    stats: dict[str, float] = {}
    for _ in range(epochs):
        order = th.randperm(obs_t.shape[0], generator=generator)
        nll_sum = mse_sum = 0.0
        for start in range(0, obs_t.shape[0], batch_size):
            index = order[start:start + batch_size]
            values, log_prob, _ = policy.evaluate_actions(obs_t[index], act_t[index])
            nll = -log_prob.mean()
            weight = mask_t[index]
            mse = (weight * (values.flatten() - ret_t[index]) ** 2).sum() / weight.sum().clamp(min=1.0)
            loss = nll + vf_coef * mse
            policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(policy.parameters(), model.max_grad_norm)
            policy.optimizer.step()
            nll_sum += float(nll.detach()) * index.numel()
            mse_sum += float(mse.detach()) * index.numel()
        stats = {"nll": nll_sum / obs_t.shape[0], "value_mse": mse_sum / obs_t.shape[0]}
    policy.set_training_mode(False)
    with th.no_grad():
        distribution = policy.get_distribution(obs_t).distribution
        assert isinstance(distribution, th.distributions.Categorical)  # a Discrete action
        predicted = distribution.probs.argmax(dim=1)
    stats["agreement"] = float((predicted == act_t).float().mean())
    stats["teacher_send_rate"] = float(act_t.float().mean())
    stats["student_send_rate"] = float(predicted.float().mean())
    return stats


def imitate(model: BaseAlgorithm, env: VecEnv, vec_normalize: VecNormalize, raw: ConsensusVecEnv, *, teacher: str,
            load: float, backoff: float, steps: int, epochs: int, batch_size: int, gamma: float, vf_coef: float,
            seed: int) -> dict[str, Any]:
    """The warm start: collect the teacher's steps, fit policy and critic, report.

    :param model: the fresh PPO/A2C model (on ``env``)
    :param env: the top of the training stack
    :param vec_normalize: its VecNormalize
    :param raw: its ConsensusVecEnv
    :param teacher: one of :data:`TEACHERS`
    :param load: the load the teacher's Δ is chosen for
    :param backoff: the teacher's backoff window
    :param steps: steps of every copy to collect
    :param epochs: passes of the fit over the data
    :param batch_size: minibatch size of the fit
    :param gamma: discount of the value targets
    :param vf_coef: weight of the value error
    :param seed: the teacher's seed
    :return: the fit's statistics, the teacher's Δ and load, the wall time
    """
    started = time.perf_counter()
    policy = make_teacher(teacher, raw, load, backoff)
    raw.pop_stats()
    features, actions, rewards, dones = collect(env, vec_normalize, raw, policy, steps, seed)
    teacher_stats = raw.pop_stats()
    # the last 5/(1−γ) steps' return targets see too few rewards: the critic is not fitted to them
    horizon = int(math.ceil(5.0 / (1.0 - gamma))) if gamma < 1 else 0
    value_mask = np.zeros(actions.shape, dtype=bool)
    value_mask[: max(0, actions.shape[0] - horizon)] = True
    returns = _returns(rewards, dones, gamma)
    obs = vec_normalize.normalize_obs(features.reshape(-1, features.shape[-1]))
    assert isinstance(obs, np.ndarray)  # a Box observation
    stats = fit(model, obs, actions.reshape(-1), returns.reshape(-1), value_mask.reshape(-1), epochs, batch_size,
                vf_coef)
    return {"teacher": teacher, "delta": policy.delta, "backoff": backoff, "teacher_load": teacher_stats["load"],
            "teacher_normalized_cost": teacher_stats["normalized_cost"], "agent_steps": int(actions.size),
            **stats, "wall_s": time.perf_counter() - started}
