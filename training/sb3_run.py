"""SB3's runs (:mod:`training.train` with ``--algo sb3_ppo`` or ``a2c``) read back and scored as the baselines are.

:class:`SB3BatchedPolicy` turns an SB3 model plus the observation statistics of its VecNormalize into a
:class:`cnet_env.evaluation.BatchedPolicy`, so :func:`cnet_env.evaluation.evaluate` runs a learned policy
exactly as it runs :mod:`cnet_env.policies` (same core, same seeds, same stopping rule, same figures). Actions
are deterministic by default (the more likely action of each agent); :func:`calibrate_decision` finds the decision
offset at which the deterministic policy meets a load budget. SB3's own ``evaluate_policy`` also scores the model
(on the VecNormalize-wrapped :class:`~cnet_env.envs.vec_env.ConsensusVecEnv`, see :func:`sb3_score`).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar, cast

import numpy as np
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecMonitor, VecNormalize

from cnet_env.envs.vec_env import ConsensusVecEnv, VecObsTransform, feature_map
from cnet_env.evaluation import evaluate
from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.experiments.cli import config_kwargs
from cnet_env.experiments.files import DamagedFileError, read_json
from cnet_env.experiments.references import match_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_DIM
from cnet_env.sim.streams import SeedLike, seed_sequence
from training.checkpoints import (
    check_run_folder,
    check_trust,
    find_snapshot,
    load_model,
    load_vec_normalize,
    obs_statistics,
    space_shape,
    vec_normalize_path,
)
from training.critic import STATE_COLUMNS, VecCriticState
from training.memory import check_memory
from training.train_config import TrainConfig, read_run_config
from training.trained_run import TrainedRun, logit_actions

#: A snapshot's calibrated decision offset (:func:`calibrate_decision`).
DECISION_FILE = "decision.json"


class SB3BatchedPolicy(BatchedPolicy):
    """A trained SB3 policy as a :class:`~cnet_env.evaluation.protocol.BatchedPolicy` (parameter sharing: one network,
    applied to every agent's own observation). It declares nothing (a grid policy, plainly averaged, on each agent's
    own observation; ``stateful`` with ``frame_stack`` > 1); observations go through the run's feature map, then
    VecNormalize's ``clip((obs − mean)/√(var + ε))`` with the statistics frozen at save time.

    :param model: a trained PPO/A2C model with a discrete (0/1) action
    :param obs_mean: VecNormalize's running mean (``None``: no normalisation)
    :param obs_var: its running variance
    :param clip_obs: its clipping bound
    :param epsilon: its ε
    :param deterministic: take the more likely action (True) or sample from the policy (False)
    :param transform: the feature map applied first (``None``: none)
    :param decision_offset: deterministic actions transmit where the logit margin (transmit − stay) exceeds this
        (0: the argmax; a run trained to a load budget stores a calibrated value, :func:`calibrate_decision`)
    :param frame_stack: the network sees the features of the last ``frame_stack`` steps (as SB3's VecFrameStack in
        training: oldest first, zeros before the first step); then :meth:`act` keeps that history per copy and
        agent, must be called once per step, and :meth:`reset` clears it
    """

    def __init__(self, model: BaseAlgorithm, obs_mean: np.ndarray | None = None, obs_var: np.ndarray | None = None,
                 clip_obs: float = 10.0, epsilon: float = 1e-8, deterministic: bool = True,
                 transform: Callable[[np.ndarray], np.ndarray] | None = None, decision_offset: float = 0.0,
                 frame_stack: int = 1) -> None:
        self.model = model
        self.frame_stack = int(frame_stack)
        self._history: np.ndarray | None = None
        self.decision_offset = float(decision_offset)
        self.transform = transform
        self.obs_mean = None if obs_mean is None else np.asarray(obs_mean, dtype=np.float64)
        self.obs_scale = None if obs_var is None else np.sqrt(np.asarray(obs_var, dtype=np.float64) + epsilon)
        self.clip_obs = float(clip_obs)
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(0)

    @classmethod
    def from_vec_normalize(cls, model: BaseAlgorithm, vec_normalize: VecNormalize | None,
                           deterministic: bool = True,
                           transform: Callable[[np.ndarray], np.ndarray] | None = None,
                           decision_offset: float = 0.0, frame_stack: int = 1) -> SB3BatchedPolicy:
        """Build from a model and its VecNormalize wrapper (or ``None`` if it was trained without one)."""
        if vec_normalize is None or not vec_normalize.norm_obs:
            return cls(model, deterministic=deterministic, transform=transform, decision_offset=decision_offset,
                       frame_stack=frame_stack)
        rms = obs_statistics(vec_normalize)
        return cls(model, rms.mean, rms.var, vec_normalize.clip_obs, vec_normalize.epsilon, deterministic, transform,
                   decision_offset, frame_stack)

    @classmethod
    def from_run(cls, run: LoadedRun, deterministic: bool = True, config: ConsensusConfig | None = None
                 ) -> SB3BatchedPolicy:
        """Build from a run loaded with :func:`load_run` (its VecNormalize statistics, feature map for ``config``
        (default: the training system) and calibrated decision offset)."""
        return cls.from_vec_normalize(run.model, run.vec_normalize, deterministic, run.feature_map(config),
                                      run.decision_offset if deterministic else 0.0, run.train_config.frame_stack)

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Clear the frame history (with ``frame_stack`` > 1; otherwise the policy is memoryless); ``seed`` seeds
        the sampling of stochastic actions."""
        self.rng = np.random.default_rng(seed_sequence(seed))
        self._history = (np.zeros((n_copies * config.n_agents, self.frame_stack, OBS_DIM))
                         if self.frame_stack > 1 else None)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Action logits ``(..., 2)`` of raw (unnormalised) observations ``(..., OBS_DIM)``."""
        if self.transform is not None:
            obs = self.transform(obs)
        flat = np.asarray(obs, dtype=np.float64).reshape(-1, OBS_DIM)
        if self.frame_stack > 1:  # advance the history by this step (oldest first, as VecFrameStack)
            if self._history is None or self._history.shape[0] != flat.shape[0]:
                raise RuntimeError("a frame-stacked policy needs reset(config, n_copies) before its first step")
            self._history[:, :-1] = self._history[:, 1:]
            self._history[:, -1] = flat
            flat = self._history.reshape(flat.shape[0], -1)
        width = space_shape(self.model.observation_space)[0]
        if width > flat.shape[1]:
            # a centralised critic's state columns (training.critic): the policy network never reads them
            flat = np.concatenate([flat, np.zeros((flat.shape[0], width - flat.shape[1]))], axis=1)
        if self.obs_mean is not None:
            assert self.obs_scale is not None, "the statistics come as a mean and a variance"
            flat = np.clip((flat - self.obs_mean) / self.obs_scale, -self.clip_obs, self.clip_obs)
        policy = self.model.policy
        assert isinstance(policy, ActorCriticPolicy)  # PPO's and A2C's (training.critic's subclasses it)
        with torch.inference_mode():
            obs_tensor = torch.as_tensor(flat, dtype=torch.float32)
            features = BasePolicy.extract_features(policy, obs_tensor, policy.pi_features_extractor)
            latent = policy.mlp_extractor.forward_actor(features)
            out = policy.action_net(latent).numpy()
        return out.reshape(*np.shape(obs)[:-1], 2)

    @property
    def stateful(self) -> bool:  # type: ignore[override]
        """Whether the policy keeps a frame history per copy and agent (``frame_stack`` > 1)."""
        return self.frame_stack > 1

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Actions ``(R, N)`` bool for observations ``(R, N, OBS_DIM)`` (``state`` is never given: a learned trigger
        acts on its own observation)."""
        return logit_actions(self.logits(obs), self.deterministic, self.rng, self.decision_offset)


@dataclasses.dataclass
class LoadedRun(TrainedRun):
    """A trained SB3 run read back from disk (a :class:`TrainedRun`)."""

    trainer: ClassVar[str] = "sb3"
    samples_actions: ClassVar[bool] = True

    model: BaseAlgorithm
    vec_normalize: VecNormalize | None
    """The saved VecNormalize (statistics and settings), not attached to any env."""
    train_config: TrainConfig
    """The run's config (``config.json``)."""
    snapshot: Path
    """The folder the model came from."""
    decision: dict[str, Any] | None = None
    """The snapshot's ``decision.json`` (the calibrated decision offset of a run with a load budget), if any."""
    missing_decision: Path | None = None
    """The ``decision.json`` a final snapshot of a run trained to a load budget should have and lacks (its
    deterministic policy cannot be built; its stochastic one and :func:`calibrate_decision` need none)."""

    @property
    def decision_offset(self) -> float:
        """The deterministic policy's threshold on the logit margin (0 without a calibration).

        :raises FileNotFoundError: naming :attr:`missing_decision` if the calibration is missing
        """
        if self.decision is None and self.missing_decision is not None:
            raise FileNotFoundError(
                f"{self.missing_decision}: no such file; the run was trained to load budget "
                f"{self.train_config.target_load:g}, and its deterministic policy transmits at that load only with "
                "the calibrated decision offset kept there (without it, it would take offset 0 and another load); "
                "rerun python -m training.train --output-dir RUN_DIR --resume to calibrate, or evaluate --stochastic")
        return float(self.decision["logit_offset"]) if self.decision else 0.0

    @property
    def num_timesteps(self) -> int:
        """Agent-steps trained (SB3's ``num_timesteps``)."""
        return int(self.model.num_timesteps)

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """:func:`check_evaluation_memory`."""
        check_evaluation_memory(n_agents, n_copies, self)

    def policy(self, config: ConsensusConfig, deterministic: bool) -> SB3BatchedPolicy:
        """:meth:`SB3BatchedPolicy.from_run` for ``config``."""
        return SB3BatchedPolicy.from_run(self, deterministic, config)

    def feature_map(self, config: ConsensusConfig | None = None) -> Callable[[np.ndarray], np.ndarray] | None:
        """The run's observation transform (:func:`~cnet_env.envs.vec_env.feature_map`), built for ``config``
        (default: the training system)."""
        return feature_map(self.train_config.features, config or self.env_config, self.train_config.time_cap)


def resolve_snapshot(run_dir: Path, which: str = "final") -> Path:
    """The folder holding ``model.zip`` for ``which`` = ``final``, ``latest`` (checkpoint) or a path.

    :raises FileNotFoundError: if there is no such snapshot
    :raises DamagedFileError: if ``checkpoints/latest.json`` is damaged
    """
    return find_snapshot(run_dir, which, "model.zip", "no model.zip in {folder}")


def load_run(run_dir: str | Path, which: str = "final") -> LoadedRun:
    """Read a run's model, VecNormalize statistics and config (after :func:`~training.checkpoints.check_trust`), and
    check that they belong together.

    :param run_dir: the run folder written by :mod:`training.train`
    :param which: ``final``, ``latest`` or the path of a snapshot folder
    :return: the loaded run
    :raises FileNotFoundError: if the run, its ``config.json``, the snapshot or its statistics are missing
    :raises DamagedFileError: naming the file that is damaged (``config.json``, ``latest.json``, the model, the
        statistics, ``decision.json``) or that does not fit the others (a ``config.json`` whose ``frame_stack`` or
        ``critic`` gives another network input than the model's)
    :raises training.manifest.UntrustedModelError: a file of a shipped trigger that is not the one shipped
    """
    run_dir = check_run_folder(run_dir)
    check_trust(run_dir, [run_dir / "config.json"])
    config = read_run_config(run_dir)  # a damaged one is named as such, not as a missing model.zip
    snapshot = resolve_snapshot(run_dir, which)
    stats_path = vec_normalize_path(snapshot)
    decision_path = snapshot / DECISION_FILE
    check_trust(run_dir, [snapshot / "model.zip", stats_path, decision_path])
    algorithms: dict[str, type[BaseAlgorithm]] = {"sb3_ppo": PPO, "a2c": A2C}
    algo_class = algorithms[config.method]
    model = load_model(algo_class, snapshot / "model.zip", device="cpu")
    vec_normalize = load_vec_normalize(stats_path)
    _check_network_input(run_dir / "config.json", config, model, vec_normalize, stats_path)
    decision = None
    if decision_path.exists():
        decision = read_json(decision_path, keys=("logit_offset",))
        offset = decision["logit_offset"]
        if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not math.isfinite(offset):
            raise DamagedFileError(decision_path, f"logit_offset must be a finite number, got {offset!r}")
    # a final snapshot of a run with a load budget is calibrated (checkpoints are not: they keep offset 0)
    final = snapshot.resolve() == (run_dir / "final").resolve()
    calibrated = final and config.target_load is not None and config.calibrate_decision
    return LoadedRun(model, vec_normalize, config, snapshot, decision,
                     decision_path if calibrated and decision is None else None)


def _check_network_input(config_path: Path, config: TrainConfig, model: BaseAlgorithm,
                         vec_normalize: VecNormalize, stats_path: Path) -> None:
    """Refuse a ``config.json`` that does not describe the model beside it: the input the run's ``frame_stack``
    and ``critic`` build (OBS_DIM per frame, the state columns of a centralised critic) must be the network's,
    and the statistics must be of that input (else the policy would see zero-padded or cut observations)."""
    width = OBS_DIM * config.frame_stack + (len(STATE_COLUMNS) if config.critic == "state" else 0)
    network = space_shape(model.observation_space)
    if network != (width,):
        raise DamagedFileError(config_path, f"frame_stack {config.frame_stack} and critic {config.critic!r} give "
                                            f"a network input of {width} columns, the model beside it "
                                            f"({network[0]} columns) was trained with another "
                                            "one: this config.json is not the model's")
    if vec_normalize.norm_obs and tuple(obs_statistics(vec_normalize).mean.shape) != (width,):
        raise DamagedFileError(stats_path, f"holds statistics of {obs_statistics(vec_normalize).mean.shape[0]} "
                                           f"columns, the model's input has {width}: they are not the model's")


def check_evaluation_memory(n_agents: int, n_copies: int, run: LoadedRun) -> None:
    """Refuse an evaluation whose arrays cannot fit in the memory available, before any is allocated
    (:func:`~training.memory.check_memory` with the network's frame history, input and largest layer).

    :param n_agents: the evaluated N
    :param n_copies: its copies
    :param run: the loaded run (τ/dt, frame stack, network width)
    :raises ValueError: naming ``n_agents`` and ``n_copies`` if the estimate exceeds the available memory
    """
    hidden = max((layer.out_features for layer in run.model.policy.modules() if isinstance(layer, torch.nn.Linear)),
                 default=0)
    check_memory(n_agents, n_copies, tau_steps=run.env_config.tau_steps, frame_stack=run.train_config.frame_stack,
                 width=space_shape(run.model.observation_space)[0], hidden=hidden)


def calibrate_decision(run: LoadedRun, target_load: float, *, n_copies: int = 64, rel_stderr: float = 0.01,
                       seed: SeedLike = 0, max_steps: int = 20_000, tolerance: float = 0.005,
                       max_evaluations: int = 14) -> dict[str, Any]:
    """The decision offset b at which the deterministic policy (transmit where the logit margin exceeds b) has
    load ``target_load`` when evaluated.

    The dual ascent of :attr:`training.train.TrainConfig.target_load` holds the *sampled* policy that PPO trains
    at the budget; its argmax transmits at another rate. The load falls as b grows (fewer margins exceed it): an
    agent's chance to send a step is about σ(margin − b), so near a small load log load ≈ const − b. b is found by
    :func:`cnet_env.experiments.references.match_load` on the factor e^b (a secant on log load against b, from
    b = 0 with slope −1). Every evaluation uses the same seed (common random numbers), which keeps load(b)
    monotone in practice.

    :param run: the loaded run (its current offset is ignored)
    :param target_load: the load to meet
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error of each evaluation's cost
    :param seed: the evaluations' seed
    :param max_steps: cap on the steps per copy of each evaluation (the load, not the cost, is what is needed:
        20 000 steps of 64 copies count thousands of starts even at load 0.1)
    :param tolerance: stop when |load − target| is below this
    :param max_evaluations: give up (keeping the best offset found) after this many evaluations
    :return: ``{"logit_offset", "target_load", "load", "tolerance", "evaluations": [[b, load], ...]}``
    """
    history: list[list[float]] = []

    def load_at(factor: float) -> float:
        offset = math.log(factor)
        calibrated = dataclasses.replace(run, decision={"logit_offset": offset})
        policy = SB3BatchedPolicy.from_run(calibrated)
        with warnings.catch_warnings():  # the cost's error target may be missed: only the load is needed
            warnings.simplefilter("ignore", RuntimeWarning)
            result = evaluate(policy, run.env_config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr,
                              max_steps=max_steps)
        history.append([offset, result.load])
        return result.load

    # a silent policy counts as a tiny load (a big step down in b), as in the search's calibration
    load, factor, _ = match_load(load_at, lambda load: max(load, 1e-6), target_load, 1.0,
                                 iterations=max_evaluations, exponent=-1.0, atol=tolerance)
    return {"logit_offset": math.log(factor), "target_load": target_load, "load": load, "tolerance": tolerance,
            "evaluations": history}


def sb3_score(run: LoadedRun, *, n_copies: int = 16, n_episodes: int | None = None, seed: int = 0,
              deterministic: bool = True) -> tuple[float, float]:
    """Score the model with SB3's ``evaluate_policy`` on a fresh VecNormalize-wrapped ConsensusVecEnv.

    The VecNormalize statistics are the run's, frozen (``training=False``), and rewards are not normalised, so
    the returned episode return is the raw team return (−Σ cost − λ·starts over ``max_cycles`` steps).

    :param run: the loaded run
    :param n_copies: copies of the scoring env
    :param n_episodes: episodes (default: one per sub-environment, i.e. R·N, all ending together)
    :param seed: the env's seed
    :param deterministic: deterministic actions (SB3's own argmax: a calibrated decision offset, ``decision.json``,
        is not applied here; :func:`evaluate_run` applies it)
    :return: ``(mean episode return, its standard deviation)`` as SB3 reports them
    """
    raw = ConsensusVecEnv(n_copies, **config_kwargs(run.env_config))
    env = VecMonitor(raw)
    transform = run.feature_map()
    folded: VecEnv = env if transform is None else VecObsTransform(env, transform)
    if run.train_config.frame_stack > 1:
        folded = VecFrameStack(folded, run.train_config.frame_stack)
    if run.train_config.critic == "state":
        folded = VecCriticState(folded, raw)
    wrapped = folded
    if run.vec_normalize is not None:
        stats = run.vec_normalize
        normalized = VecNormalize(folded, training=False, norm_obs=stats.norm_obs, norm_reward=False,
                                  clip_obs=stats.clip_obs, epsilon=stats.epsilon)
        normalized.obs_rms = stats.obs_rms
        wrapped = normalized
    wrapped.seed(seed)
    episodes = env.num_envs if n_episodes is None else n_episodes
    # without return_episode_rewards: the mean and standard deviation, two floats
    mean, std = cast(tuple[float, float], evaluate_policy(run.model, wrapped, n_eval_episodes=episodes,
                                                          deterministic=deterministic))
    return float(mean), float(std)
