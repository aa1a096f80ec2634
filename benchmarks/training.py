"""Section ``training``: SB3 PPO agent-steps/s on the batched ``ConsensusVecEnv`` and the environment's share.

Subject: PPO with parameter sharing on ``cnet_env.envs.vec_env.ConsensusVecEnv(n_copies, n_agents=N, ...)``, whose
``num_envs = copies × N`` (one SB3 "env" per agent, one Python call per batched step).

Reference: the same PPO settings (``n_steps``, ``batch_size``, ``n_epochs``, network, device) on the same
system reached through a plain ``DummyVecEnv`` of ``copies`` Gymnasium views
(``gymnasium.make("cnet_env/Consensus-v0")``, ``MultiBinary(N)`` actions on the global state). That is a
*centralised* policy (one sample per joint step, an N + 9N input), not the shared per-agent policy, so the two
are compared per agent-step (a joint step of the Gymnasium view counts N agent-steps); the comparison says what
the batched VecEnv buys a user who would otherwise wrap the Gymnasium env, not that the two learners are equal.

Both learners run through a timing :class:`~stable_baselines3.common.vec_env.VecEnvWrapper` (wall time inside
``step_async`` + ``step_wait`` + ``reset``) and a callback separating rollout collection from the PPO update,
so the env share = env time / wall time of ``learn``. Goal: env share ≤ 10 % on the batched VecEnv.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

import cnet_env  # noqa: F401 (registers cnet_env/Consensus-v0)
from benchmarks.common import Figure, Goal, Section, Settings, Timing, torch_threads

NAME = "training"
TITLE = "Training: SB3 PPO agent-steps/s on ConsensusVecEnv vs DummyVecEnv of the Gymnasium view; env share"

GOAL_ENV_SHARE = 0.10


@dataclass(frozen=True)
class TrainingBenchConfig:
    """System and PPO settings of the training benchmark (the same for subject and reference).

    The PPO settings follow ``training.train``'s defaults (64 steps per rollout, 4 epochs, a 64-64 network, one
    torch thread), with a minibatch that divides both learners' rollouts.
    """

    n_agents: int = 12
    """Agents N of the system."""
    n_copies: int = 16
    """Copies of the system stepped together (the DummyVecEnv gets as many Gymnasium envs)."""
    mac: str = "aloha"
    """Channel."""
    n_steps: int = 64
    """PPO rollout length per env."""
    batch_size: int = 1024
    """PPO minibatch size (samples)."""
    n_epochs: int = 4
    """PPO epochs per update."""
    torch_threads: int = 1
    """torch.set_num_threads while the section runs (restored afterwards)."""
    rollouts: int = 2
    """Rollouts (each followed by an update) per timed repetition."""
    repeats: int = 5
    """Timed repetitions of each learner."""
    seed: int = 0
    """Seed of the envs and of PPO."""


QUICK_CONFIG = TrainingBenchConfig(n_agents=3, n_copies=2, n_steps=16, batch_size=32, n_epochs=1, rollouts=1, repeats=2)


def _make_timing_classes() -> tuple[type, type]:
    """Build the VecEnv timer and the rollout/update callback (SB3 is imported only when the section runs)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class TimedVecEnv(VecEnvWrapper):
        """Passes everything through; accumulates the wall time spent inside the wrapped VecEnv."""

        def __init__(self, venv: Any) -> None:
            super().__init__(venv)
            self.env_seconds = 0.0

        def _timed(self, call: Any, *args: Any) -> Any:
            start = time.perf_counter()
            out = call(*args)
            self.env_seconds += time.perf_counter() - start
            return out

        def reset(self) -> Any:
            return self._timed(self.venv.reset)

        def step_async(self, actions: np.ndarray) -> None:
            self._timed(self.venv.step_async, actions)

        def step_wait(self) -> Any:
            return self._timed(self.venv.step_wait)

    class PhaseClock(BaseCallback):
        """Wall time of rollout collection (env + policy forward + buffer) vs PPO update (the rest of learn)."""

        def __init__(self) -> None:
            super().__init__()
            self.rollout_seconds = 0.0
            self._rollout_start = 0.0

        def _on_rollout_start(self) -> None:
            self._rollout_start = time.perf_counter()

        def _on_rollout_end(self) -> None:
            self.rollout_seconds += time.perf_counter() - self._rollout_start

        def _on_step(self) -> bool:
            return True

    return TimedVecEnv, PhaseClock


@dataclass
class _Learner:
    label: str
    model: Any
    timer: Any
    agents_per_timestep: int
    timesteps_per_repeat: int


def _build_learners(config: TrainingBenchConfig) -> tuple[_Learner, ...]:
    """PPO with parameter sharing on ConsensusVecEnv, and the centralised reference on a DummyVecEnv."""
    import gymnasium
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from cnet_env.envs.vec_env import ConsensusVecEnv

    TimedVecEnv, _ = _make_timing_classes()
    system: dict[str, Any] = {"n_agents": config.n_agents, "mac": config.mac}
    ppo: dict[str, Any] = dict(n_steps=config.n_steps, batch_size=config.batch_size, n_epochs=config.n_epochs,
                               seed=config.seed, device="cpu", verbose=0)

    def make_gym_env() -> gymnasium.Env:
        return gymnasium.make(cnet_env.ENV_ID, **system)

    learners = []
    for label, venv, agents_per_timestep in (
        (f"PPO shared, ConsensusVecEnv({config.n_copies}x{config.n_agents})",
         ConsensusVecEnv(config.n_copies, **system), 1),
        (f"PPO centralised, DummyVecEnv({config.n_copies}) of gym view",
         DummyVecEnv([make_gym_env] * config.n_copies), config.n_agents),
    ):
        env = TimedVecEnv(venv)
        learners.append(_Learner(label, PPO("MlpPolicy", env, **ppo), env, agents_per_timestep,
                                 config.rollouts * config.n_steps * env.num_envs))
    return tuple(learners)


def _time_learner(learner: _Learner, phase_clock: type) -> tuple[float, float, float, float]:
    """One timed ``learn``: (agent-steps/s, env share of wall time, rollout share, agent-steps per env-second)."""
    clock = phase_clock()
    learner.timer.env_seconds = 0.0
    start = time.perf_counter()
    learner.model.learn(learner.timesteps_per_repeat, callback=clock, reset_num_timesteps=False)
    wall = time.perf_counter() - start
    agent_steps = learner.timesteps_per_repeat * learner.agents_per_timestep
    env_seconds = learner.timer.env_seconds
    return agent_steps / wall, env_seconds / wall, clock.rollout_seconds / wall, agent_steps / env_seconds


def run(settings: Settings) -> Section:
    """Warm both learners up with one rollout, then time them alternately."""
    section = Section(NAME, TITLE)
    if section.skipped_without("cnet_env.envs.vec_env", "stable_baselines3", "torch", extra="train"):
        return section
    config = QUICK_CONFIG if settings.quick else TrainingBenchConfig()
    _, phase_clock = _make_timing_classes()
    with torch_threads(config.torch_threads):
        shared, central = _build_learners(config)
        for learner in (shared, central):  # warm-up: first rollout allocates buffers, torch picks its kernels
            learner.model.learn(learner.timesteps_per_repeat // config.rollouts, reset_num_timesteps=False)
        measured: dict[str, list[tuple[float, float, float, float]]] = {shared.label: [], central.label: []}
        for _ in range(config.repeats):
            for learner in (shared, central):
                measured[learner.label].append(_time_learner(learner, phase_clock))

    def timing(learner: _Learner, column: int, unit: str) -> Timing:
        values = [row[column] for row in measured[learner.label]]
        return Timing(learner.label, unit, values, learner.timesteps_per_repeat)

    speed = Figure(f"PPO throughput, N = {config.n_agents}, copies = {config.n_copies}",
                   timing(shared, 0, "agent-steps/s"), timing(central, 0, "agent-steps/s"),
                   notes="reference is a centralised policy (joint MultiBinary action): compared per agent-step")
    env_speed = Figure("environment alone inside PPO (agent-steps per second of env time)",
                       timing(shared, 3, "agent-steps/s"), timing(central, 3, "agent-steps/s"),
                       notes="time inside the VecEnv only (step_async + step_wait + reset), policy and update excluded")
    shape = f"{config.n_copies}x{config.n_agents}"
    share_timing = timing(shared, 1, "share")
    share = Figure(f"env share of PPO wall time (shared, {shape})", share_timing,
                   goal=Goal("at_most", GOAL_ENV_SHARE, share_timing.median <= GOAL_ENV_SHARE))
    central_share = Figure("env share of PPO wall time (centralised reference)", timing(central, 1, "share"))
    rollout_share = Figure("rollout share of PPO wall time (shared; rest = update)", timing(shared, 2, "share"))
    section.figures.extend([speed, env_speed, share, central_share, rollout_share])
    section.tables["config"] = dict(config.__dict__)
    return section
