"""Score a trained run with the same evaluation code as the baselines.

:class:`SB3BatchedPolicy` turns an SB3 model plus the observation statistics of its VecNormalize into a
:class:`cnet_env.evaluation.BatchedPolicy`, so :func:`cnet_env.evaluation.evaluate` runs a learned policy
exactly as it runs :mod:`cnet_env.policies` (same core, same seeds, same stopping rule, same figures). Actions
are deterministic by default (the more likely action of each agent).

Usage::

    python -m training.evaluate runs/aloha_l0.02                    # final model, human-readable
    python -m training.evaluate runs/aloha_l0.02 --which latest --json out.json --rel-stderr 0.005
    python -m training.evaluate runs/aloha_l0.02 --json - --max-steps 20000    # JSON on stdout, capped
    python -m training.evaluate models/n2_aloha_load0.6 --compare --json -     # beside the references

An evaluation that runs longer than a few seconds draws a progress bar on stderr, and one that stops at
``--max-steps`` before reaching ``--rel-stderr`` says so in a warning there. Numbers that do not exist (the loss
rate of a policy that never transmits) are ``null`` in the JSON.

SB3's own ``evaluate_policy`` also scores the model (on the VecNormalize-wrapped
:class:`~cnet_env.vec_env.ConsensusVecEnv`, see :func:`sb3_score`) and the baselines (their ``predict``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Protocol, cast

import numpy as np
import torch
import tyro
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.vec_env import VecEnv, VecFrameStack, VecMonitor, VecNormalize

from cnet_env.envs.vec_env import ConsensusVecEnv, VecObsTransform, feature_map
from cnet_env.evaluation import EvaluationResult, evaluate
from cnet_env.evaluation.paired import Contender
from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.experiments import cli
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, DamagedFileError, config_kwargs
from cnet_env.experiments.references import references_at_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_DIM
from cnet_env.sim.streams import SeedLike, seed_sequence
from training.checkpoints import (
    check_trust,
    find_snapshot,
    is_rllib_run,
    load_model,
    load_vec_normalize,
    obs_statistics,
    space_shape,
    vec_normalize_path,
)
from training.critic import STATE_COLUMNS
from training.train_config import TrainConfig, read_run_config

PROG = "python -m training.evaluate"
#: A snapshot's calibrated decision offset (:func:`calibrate_decision`).
DECISION_FILE = "decision.json"
#: An evaluation at more than this many times the training N warns: the policy never saw such a channel.
N_AGENTS_WARN_FACTOR = 4


class SB3BatchedPolicy(BatchedPolicy):
    """A trained SB3 policy as a :class:`~cnet_env.protocol.BatchedPolicy` (parameter sharing: one network,
    applied to every agent's own observation).

    It declares nothing (every default of the protocol): a learned policy is defined on the grid it was trained
    on (``time_model`` ``None``: the answer is the grid system's), has no estimator contract (plain averaging)
    and sees only each agent's own observation (``observes_state`` False). With ``frame_stack`` > 1 it keeps a
    history per copy and agent (``stateful``).

    Observations go through what training put between the env and the network: the run's feature map
    (:func:`~cnet_env.vec_env.feature_map`), then VecNormalize's ``clip((obs − mean)/√(var + ε))`` with the statistics
    frozen at save time.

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
        logits = self.logits(obs)
        margin = logits[..., 1] - logits[..., 0]
        if self.deterministic:
            # argmax at offset 0 (a tie goes to 0, as torch.argmax picks the first maximum)
            return margin > self.decision_offset
        return self.rng.random(margin.shape) < 1.0 / (1.0 + np.exp(-margin))


class TrainedRun(Protocol):
    """A trained run's snapshot as :func:`evaluate_loaded` and :func:`evaluate_run` score it, whichever trainer
    wrote it: :class:`LoadedRun` (SB3, :mod:`training.train`) or :class:`training.rllib_scorer.LoadedRLlibRun`
    (:mod:`training.rllib`). Every field of the record of :func:`evaluate_run` comes from here or from the
    evaluation, so the two trainers' records have the same keys."""

    #: ``"sb3"``, ``"search"`` or ``"rllib"`` (the record's ``trainer``)
    trainer: ClassVar[str]
    #: torch threads for the evaluation (``None``: leave the caller's setting)
    torch_threads: ClassVar[int | None]
    #: whether the policy has a sampled form besides its deterministic one (``deterministic=False``)
    samples_actions: ClassVar[bool]
    #: the folder the policy came from
    snapshot: Path

    @property
    def env_config(self) -> ConsensusConfig:
        """The training system."""

    @property
    def features(self) -> str:
        """The feature map the network was trained on."""

    @property
    def target_load(self) -> float | None:
        """The load budget trained to (``None``: the price λ = ``comm_cost``)."""

    @property
    def decision_offset(self) -> float:
        """The deterministic policy's threshold on the logit margin."""

    @property
    def num_timesteps(self) -> int:
        """Agent-steps trained."""

    @property
    def iteration(self) -> int | None:
        """Training iterations done (``None``: the trainer counts agent-steps only)."""

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """Refuse an evaluation of ``n_agents`` × ``n_copies`` whose arrays cannot fit in memory (ValueError)."""

    def policy(self, config: ConsensusConfig, deterministic: bool) -> BatchedPolicy:
        """The trained policy, acting on ``config`` (its feature map built for it)."""


@dataclasses.dataclass
class LoadedRun:
    """A trained SB3 run read back from disk (a :class:`TrainedRun`)."""

    trainer: ClassVar[str] = "sb3"
    torch_threads: ClassVar[int | None] = None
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
    def env_config(self) -> ConsensusConfig:
        """The training system."""
        return self.train_config.env

    @property
    def features(self) -> str:
        """The feature map the network was trained on."""
        return self.train_config.features

    @property
    def target_load(self) -> float | None:
        """The load budget trained to (``None``: the price λ = ``comm_cost``)."""
        return self.train_config.target_load

    @property
    def num_timesteps(self) -> int:
        """Agent-steps trained (SB3's ``num_timesteps``)."""
        return int(self.model.num_timesteps)

    @property
    def iteration(self) -> int | None:
        """``None``: SB3 counts agent-steps, not iterations."""
        return None

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """:func:`check_evaluation_memory`."""
        check_evaluation_memory(n_agents, n_copies, self)

    def policy(self, config: ConsensusConfig, deterministic: bool) -> SB3BatchedPolicy:
        """:meth:`SB3BatchedPolicy.from_run` for ``config``."""
        return SB3BatchedPolicy.from_run(self, deterministic, config)

    def feature_map(self, config: ConsensusConfig | None = None) -> Callable[[np.ndarray], np.ndarray] | None:
        """The run's observation transform (:func:`~cnet_env.vec_env.feature_map`), built for ``config``
        (default: the training system)."""
        return feature_map(self.train_config.features, config or self.env_config, self.train_config.time_cap)


def resolve_snapshot(run_dir: Path, which: str = "final") -> Path:
    """The folder holding ``model.zip`` for ``which`` = ``final``, ``latest`` (checkpoint) or a path.

    :raises FileNotFoundError: if there is no such snapshot
    :raises DamagedFileError: if ``checkpoints/latest.json`` is damaged
    """
    return find_snapshot(run_dir, which, "model.zip", "no model.zip in {folder}")


def check_run_folder(run_dir: str | os.PathLike[str]) -> Path:
    """Refuse what cannot be a run folder before a loader looks for its snapshot (which would report a missing
    folder or ``config.json`` as a missing ``model.zip``).

    :param run_dir: the run folder
    :return: it, as a path
    :raises FileNotFoundError: naming the missing folder, or its missing ``config.json``
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir}: {'not a folder' if run_dir.exists() else 'no such folder'}; give a run "
                                "folder (of training.train, training.rllib or training.generalist) or a trigger "
                                "folder of models/ (python -m training.models list)")
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir / 'config.json'}: no such file; every run folder holds the config it was "
                                "trained with, and its model cannot be read without it (restore the file, or the "
                                "whole folder if it is a partial copy)")
    return run_dir


def load_run(run_dir: str | Path, which: str = "final") -> LoadedRun:
    """Read a run's model, VecNormalize statistics and config, and check that they belong together.

    The files are first passed to :func:`~training.checkpoints.check_trust` (a shipped trigger's must match
    ``models/SHA256SUMS``; another folder gets a warning once), since loading the model runs code from them.

    :param run_dir: the run folder written by :mod:`training.train`
    :param which: ``final``, ``latest`` or the path of a snapshot folder
    :return: the loaded run
    :raises FileNotFoundError: if the run, its ``config.json``, the snapshot or its statistics are missing
    :raises DamagedFileError: naming the file that is damaged (``config.json``, ``latest.json``, the model, the
        statistics, ``decision.json``) or that does not fit the others (a ``config.json`` whose ``frame_stack`` or
        ``critic`` gives another network input than the model's)
    :raises training.models.UntrustedModelError: a file of a shipped trigger that is not the one shipped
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
        decision = cli.read_json(decision_path, keys=("logit_offset",))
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
    """Refuse an evaluation whose arrays cannot fit in the memory available, before any is allocated.

    The estimate is a lower bound per copy and agent: the core's state (positions, errors, observations, the
    noise block) and its ring of packets in flight over one τ (of the training system's step), the policy's frame
    history and network input and the activations of its largest layer.

    :param n_agents: the evaluated N
    :param n_copies: its copies
    :param run: the loaded run (τ/dt, frame stack, network width)
    :raises ValueError: naming ``n_agents`` and ``n_copies`` if the estimate exceeds the available memory
    """
    hidden = max((layer.out_features for layer in run.model.policy.modules() if isinstance(layer, torch.nn.Linear)),
                 default=0)
    check_memory(n_agents, n_copies, tau_steps=run.env_config.tau_steps, frame_stack=run.train_config.frame_stack,
                 width=space_shape(run.model.observation_space)[0], hidden=hidden)


def check_memory(n_agents: int, n_copies: int, *, tau_steps: int, frame_stack: int, width: int, hidden: int,
                 extra_per_agent: int = 0, what: str = "the evaluation's arrays",
                 lower: str = "--n-agents or --n-copies") -> None:
    """:func:`check_evaluation_memory` for any trained network: ``frame_stack`` frames of features, an input of
    ``width`` columns, a largest layer of ``hidden`` units, on a system of τ/dt = ``tau_steps``. A rule without
    a network (a searched trigger) passes 0 for all three: the core's own arrays remain.

    :param extra_per_agent: bytes per copy and agent beyond those (e.g. a trainer's rollout buffer)
    :param what: what the arrays are for, named in the message
    :param lower: the options the message suggests lowering
    :raises ValueError: naming ``n_agents`` and ``n_copies`` if the estimate exceeds the available memory
    """
    available = _available_memory()
    if available is None:
        return
    per_agent = (8 * (5 + OBS_DIM + 1) + 18 * tau_steps  # core state, noise, ring (flags, doubles)
                 + 8 * OBS_DIM * frame_stack + 12 * width + 8 * hidden  # policy
                 + extra_per_agent)
    needed = per_agent * n_copies * n_agents
    if needed > available:
        raise ValueError(f"n_agents {n_agents} × n_copies {n_copies} need at least {needed / 2**30:.3g} GiB "
                         f"for {what}, more than the {available / 2**30:.3g} GiB of memory available: lower "
                         f"{lower}")


def _available_memory() -> int | None:
    """Bytes of memory available: Linux's MemAvailable (else the physical memory), and no more than the address
    space the process may still take under its ``RLIMIT_AS`` (``ulimit -v``); None if unknown."""
    physical: int | None = None
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    physical = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if physical is None:
        try:
            physical = int(os.sysconf("SC_PHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
        except (AttributeError, OSError, ValueError):
            pass
    address_space = _address_space_left()
    if physical is None or address_space is None:
        return physical if address_space is None else address_space
    return min(physical, address_space)


def _address_space_left() -> int | None:
    """Bytes of address space left under the soft ``RLIMIT_AS``: the limit less the process's VmSize (None: no
    limit, or not Linux)."""
    try:
        import resource

        limit = resource.getrlimit(resource.RLIMIT_AS)[0]
        if limit == resource.RLIM_INFINITY:
            return None
        with open("/proc/self/status", encoding="ascii") as handle:
            size = next(int(line.split()[1]) * 1024 for line in handle if line.startswith("VmSize:"))
    except (ImportError, OSError, ValueError, IndexError, StopIteration):
        return None
    return max(0, limit - size)


def evaluate_loaded(run: TrainedRun, *, n_copies: int = 128, rel_stderr: float = 0.005, seed: SeedLike = 0,
                    deterministic: bool = True, overrides: dict[str, Any] | None = None,
                    max_steps: int = 1_000_000, progress: Callable[[int], None] | None = None) -> EvaluationResult:
    """Evaluate a loaded run with :func:`cnet_env.evaluation.evaluate` (as the baselines are).

    :param run: the loaded run (SB3's :class:`LoadedRun` or RLlib's, any :class:`TrainedRun`)
    :param n_copies: copies of the evaluation
    :param rel_stderr: target relative standard error of the normalised cost
    :param seed: the evaluation's seed
    :param deterministic: deterministic (True) or sampled actions
    :param overrides: config fields to change for the evaluation (e.g. ``{"comm_cost": 0}``; λ does not enter
        the reported cost anyway)
    :param max_steps: cap on steps per copy
    :param progress: called with the steps done after each chunk (e.g.
        :class:`cnet_env.experiments.cli.EvaluationProgress`)
    :return: the evaluation result
    """
    # before the system is built: ConsensusConfig itself takes time and memory that grow with N
    run.check_size(int((overrides or {}).get("n_agents", run.env_config.n_agents)), n_copies)
    config = dataclasses.replace(run.env_config, **(overrides or {}))
    trained_n = run.env_config.n_agents
    if config.n_agents > N_AGENTS_WARN_FACTOR * trained_n:
        warnings.warn(f"n_agents {config.n_agents} is {config.n_agents / trained_n:.3g} times the N = {trained_n} the "
                      "policy was trained at: it never saw a channel that busy, and its load and cost there say "
                      "little about it", UserWarning, stacklevel=2)
    policy = run.policy(config, deterministic)
    threads = torch.get_num_threads()
    if run.torch_threads is not None:
        torch.set_num_threads(run.torch_threads)
    try:
        return evaluate(policy, config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr,
                        max_steps=max_steps, progress=progress)
    finally:
        torch.set_num_threads(threads)


def calibrate_decision(run: LoadedRun, target_load: float, *, n_copies: int = 64, rel_stderr: float = 0.01,
                       seed: SeedLike = 0, max_steps: int = 20_000, tolerance: float = 0.005,
                       max_evaluations: int = 14) -> dict[str, Any]:
    """The decision offset b at which the deterministic policy (transmit where the logit margin exceeds b) has
    load ``target_load`` when evaluated.

    The dual ascent of :attr:`training.train.TrainConfig.target_load` holds the *sampled* policy that PPO trains
    at the budget; its argmax transmits at another rate. The load falls as b grows (fewer margins exceed it):
    b is bracketed from 0 with steps doubling from 0.25, then found by regula falsi (Illinois) on
    log load(b) − log target, with a bisection step where the interpolated point falls in the outer tenth of
    the bracket (the load can jump by an order of magnitude where the policy starts to flood the channel).
    Every evaluation uses the same seed (common random numbers), which keeps load(b) monotone in practice.

    :param run: the loaded run (its current offset is ignored)
    :param target_load: the load to meet
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error of each evaluation's cost
    :param seed: the evaluations' seed
    :param max_steps: cap on the steps per copy of each evaluation (the load, not the cost, is what is needed:
        20 000 steps of 64 copies count thousands of starts even at load 0.1)
    :param tolerance: stop when |load − target| is below this
    :param max_evaluations: give up (keeping the best offset found) after this many evaluations
    :return: ``{"logit_offset", "target_load", "load", "evaluations": [[b, load], ...]}``
    """
    history: list[list[float]] = []

    def load_at(offset: float) -> float:
        calibrated = dataclasses.replace(run, decision={"logit_offset": offset})
        policy = SB3BatchedPolicy.from_run(calibrated)
        with warnings.catch_warnings():  # the cost's error target may be missed: only the load is needed
            warnings.simplefilter("ignore", RuntimeWarning)
            result = evaluate(policy, run.env_config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr,
                              max_steps=max_steps)
        history.append([offset, result.load])
        # on the log scale: the load of a policy that floods the channel is many times the target
        return math.log(max(result.load, 1e-9)) - math.log(target_load)

    def done() -> bool:
        return abs(history[-1][1] - target_load) <= tolerance or len(history) >= max_evaluations

    low, f_low = 0.0, load_at(0.0)
    if not done():
        # bracket: a larger offset lowers the load
        step = 0.25 if f_low > 0 else -0.25
        high, f_high = low + step, load_at(low + step)
        while f_high * f_low > 0 and not done():
            low, f_low = high, f_high
            step *= 2.0
            high, f_high = high + step, load_at(high + step)
        while f_high * f_low < 0 and not done():
            mid = (low * f_high - high * f_low) / (f_high - f_low)
            width = abs(high - low)
            if min(abs(mid - low), abs(mid - high)) < 0.1 * width:
                mid = 0.5 * (low + high)  # safeguard: the load can jump (a policy that floods the channel)
            f_mid = load_at(mid)
            if f_mid * f_high < 0:
                low, f_low = high, f_high
            else:
                f_low /= 2.0  # Illinois: the retained end's value is halved so that it does not stall
            high, f_high = mid, f_mid
    best = min(history, key=lambda pair: abs(pair[1] - target_load))
    return {"logit_offset": best[0], "target_load": target_load, "load": best[1], "tolerance": tolerance,
            "evaluations": history}


def load_trained(run_dir: str | os.PathLike[str], which: str = "final") -> TrainedRun:
    """Load a run of any trainer: :func:`load_run` for :mod:`training.train`'s SB3 runs,
    :func:`training.search.load_search_run` for its rules (``--algo search``, and ``ppo``: the batched PPO's), and
    :func:`training.rllib_scorer.load_rllib_run` for :mod:`training.rllib`'s (recognised by their ``config.json``;
    RLlib must be installed) and :func:`training.benchmarl_scorer.load_benchmarl_run` for
    :mod:`training.benchmarl`'s.

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a snapshot path
    :return: the loaded run
    :raises FileNotFoundError: no such folder, no ``config.json`` there (:func:`check_run_folder`), or no snapshot
    """
    run_dir = Path(run_dir)
    check_run_folder(run_dir)
    if is_rllib_run(run_dir):
        from training.rllib_scorer import load_rllib_run

        return load_rllib_run(run_dir, which)
    from training.benchmarl_scorer import is_benchmarl_run, load_benchmarl_run

    if is_benchmarl_run(run_dir):
        return load_benchmarl_run(run_dir, which)
    from training.generalist import is_generalist_run, load_generalist_run
    from training.ppo_run import LoadedPPORun, is_batched_ppo_run
    from training.search import is_search_run, load_search_run

    if is_generalist_run(run_dir):
        return load_generalist_run(run_dir, which)
    if is_batched_ppo_run(run_dir):
        return load_search_run(run_dir, which, LoadedPPORun)
    if is_search_run(run_dir):
        return load_search_run(run_dir, which)
    return load_run(run_dir, which)


def evaluate_run(run_dir: str | os.PathLike[str], which: str = "final", *, n_copies: int = 128,
                 rel_stderr: float = 0.005, seed: SeedLike = 0, deterministic: bool = True,
                 overrides: dict[str, Any] | None = None, max_steps: int = 1_000_000,
                 progress: Callable[[int], None] | None = None, run: TrainedRun | None = None) -> dict[str, Any]:
    """Load and evaluate a run of either trainer; return a JSON-ready record (the result, λ, the snapshot's
    progress), the same keys for both.

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a snapshot path
    :param n_copies: copies of the evaluation
    :param rel_stderr: target relative standard error
    :param seed: the evaluation's seed
    :param deterministic: deterministic or sampled actions
    :param overrides: config fields changed for the evaluation
    :param max_steps: cap on steps per copy
    :param progress: called with the steps done after each chunk
    :param run: the run already loaded from ``run_dir`` and ``which`` (default: :func:`load_trained`)
    :return: ``{"run_dir", "snapshot", "trainer", "comm_cost", "target_load", "decision_offset", "features",
        "num_timesteps", "iteration", "deterministic", "config", "target_rel_stderr", "max_steps", "seed",
        **EvaluationResult}`` (``num_timesteps``: agent-steps; ``iteration``: ``None`` for SB3), non-finite
        numbers (a loss rate without packets) as ``None``
    """
    run = load_trained(run_dir, which) if run is None else run
    result = evaluate_loaded(run, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed, deterministic=deterministic,
                             overrides=overrides, max_steps=max_steps, progress=progress)
    config = dataclasses.replace(run.env_config, **(overrides or {}))
    return cli.jsonable({
        "run_dir": str(run_dir),
        "snapshot": str(run.snapshot),
        "trainer": run.trainer,
        "comm_cost": run.env_config.comm_cost,
        "target_load": run.target_load,
        "decision_offset": run.decision_offset if deterministic else None,
        "features": run.features,
        "num_timesteps": run.num_timesteps,
        "iteration": run.iteration,
        "deterministic": deterministic,
        "config": config_kwargs(config, exclude=tuple(HIDDEN_CONFIG_FIELDS)),
        "target_rel_stderr": rel_stderr,
        "max_steps": max_steps,
        "seed": int(seed) if isinstance(seed, (int, np.integer)) else None,
        "calibration": getattr(run, "calibration", None),  # a conditioned trigger's placement at (N, L)
        **result.as_dict(),
    })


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
        from training.critic import VecCriticState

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


def _fmt(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_result(record: dict[str, Any]) -> str:
    """A short human-readable summary of an :func:`evaluate_run` record (``n/a`` for a missing number)."""
    return (f"normalised cost {_fmt(record['normalized_cost'])} ± {_fmt(record['stderr'])}  "
            f"load {_fmt(record['load'])}  attempt load {_fmt(record['attempt_load'])}  "
            f"loss rate {_fmt(record['loss_rate'])}  (λ={record['comm_cost']}, {record['num_timesteps']} training "
            f"steps, {record['n_copies']} copies × {record['steps']} steps, {record['wall_time']:.1f} s)")


@dataclasses.dataclass
class EvaluateArgs:
    """Evaluate a trained run with cnet_env.evaluation.evaluate (the baselines' evaluation)."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """Run folder written by training.train."""
    which: str = "final"
    """final, latest (checkpoint) or a snapshot folder."""
    n_copies: int = 128
    """Copies of the evaluation (>= 2)."""
    rel_stderr: float = 0.005
    """Target relative standard error of the normalised cost."""
    max_steps: int = 1_000_000
    """Cap on the steps per copy (a warning says when the evaluation stopped there before its target)."""
    seed: int = 0
    """Seed of the evaluation."""
    stochastic: bool = False
    """Sample actions instead of taking the likelier one."""
    mac: str | None = None
    """Evaluate on another channel than the training one."""
    n_agents: int | None = None
    """Evaluate with another number of agents than the training one (the policy acts on an agent's own
    observation, which does not depend on N)."""
    target_load: float | None = None
    """The load budget L at which to place a conditioned trigger (a run of training.generalist, with --n-agents):
    its shape is conditioned on (N, L) and its threshold calibrated to L before the evaluation (a few short
    evaluations, reported in the record's "calibration"). Only for such a run."""
    no_calibrate: bool = False
    """With --target-load: keep the conditioning's own guess of the threshold (no calibration)."""
    json: str | None = None
    """Write the record to this file as JSON ('-': print it on stdout instead of the text summary)."""
    progress: bool = True
    """Draw a progress bar on stderr once the evaluation has run a few seconds."""
    torch_threads: int = 1
    """torch.set_num_threads for the policy network (its matrices are small: one thread is fastest, and more
    threads on a busy machine were seen to slow an evaluation 15-fold)."""
    compare: bool = False
    """Also score the references at the learned policy's achieved load (cnet_env.experiments.references: TT/TDMA, the
    paper's ET, ET with carrier sense with its window tuned, the centralised scheduler), with the same copies, error
    target and seed; the JSON is then {"learned": {...}, "baselines": {"tt_tdma", "et_<mac>", "et_cs",
    "centralized"}}. Each reference is then scored once more beside the learned policy on common random numbers
    (the same seed, copies and window), and its record gains the paired difference reference - learned with its
    standard error and z (paired_difference, paired_stderr, z_paired)."""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.evaluate RUN_DIR ...``): SB3 runs of :mod:`training.train`,
    and runs of :mod:`training.rllib` (recognised by their ``config.json``) with RLlib's loader
    (:func:`load_trained`).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the record (see :func:`evaluate_run`)
    """
    return run_cli(argv, PROG)


def run_cli(argv: list[str] | None, prog: str, description: str | None = None, rllib_only: bool = False
            ) -> dict[str, Any]:
    """The evaluate command, for ``python -m training.evaluate`` and ``python -m training.rllib_evaluate``.

    :param argv: arguments
    :param prog: the command's name (usage lines, errors)
    :param description: its ``--help`` text (default: :class:`EvaluateArgs`'s)
    :param rllib_only: refuse a run that is not one of :mod:`training.rllib`
    :return: the record
    """
    args = cli.parse(EvaluateArgs, argv, prog=prog, description=description or EvaluateArgs.__doc__)
    cli.one_line_warnings(prog)
    if args.n_copies < 2:
        cli.error(prog, f"--n-copies must be an integer >= 2, got {args.n_copies}")
    if not args.rel_stderr > 0:
        cli.error(prog, f"--rel-stderr must be > 0, got {args.rel_stderr}")
    if args.max_steps < 1:
        cli.error(prog, f"--max-steps must be an integer >= 1, got {args.max_steps}")
    if args.torch_threads < 1:
        cli.error(prog, f"--torch-threads must be an integer >= 1, got {args.torch_threads}")
    cli.check_option(prog, "--seed", args.seed, low=0, integer=True)
    if args.json not in (None, "-"):  # before the evaluation, not after it
        cli.output_file(prog, "--json", args.json)
    torch.set_num_threads(args.torch_threads)
    if is_rllib_run(args.run_dir):  # the same options and output; RLlib's module and statistics (no cluster)
        check_trust(Path(args.run_dir), [Path(args.run_dir)])  # RLlib's checkpoints are unpickled too
    elif rllib_only:
        cli.error(prog, f"{args.run_dir}: not a run of training.rllib (no config.json with an 'rllib' entry); "
                        "score SB3 runs with python -m training.evaluate", usage=False)
    overrides = {key: value for key, value in (("mac", args.mac), ("n_agents", args.n_agents)) if value is not None}
    if args.n_agents is not None and args.n_agents < 2:
        cli.error(prog, f"--n-agents must be an integer >= 2, got {args.n_agents}")
    try:
        run = load_trained(args.run_dir, args.which)
        run = _place(run, args, prog)
        with cli.EvaluationProgress(args.max_steps, "evaluate", disable=not args.progress) as bar:
            record = evaluate_run(args.run_dir, args.which, n_copies=args.n_copies, rel_stderr=args.rel_stderr,
                            seed=args.seed, deterministic=not args.stochastic, overrides=overrides or None,
                            max_steps=args.max_steps, progress=bar, run=run)
    except (FileNotFoundError, DamagedFileError) as exc:  # UntrustedModelError is one
        cli.error(prog, str(exc), usage=False)
    except ValueError as exc:  # e.g. --mac not a channel
        cli.error(prog, str(exc))
    cli.warn_if_imprecise(prog, f"evaluation of {record['snapshot']}", record["normalized_cost"], record["stderr"],
                          args.rel_stderr)
    output: dict[str, Any] = record
    if args.compare:
        output = {"learned": record, "baselines": compare_at_load(record, learned=learned_contender(
            run, record, not args.stochastic), n_copies=args.n_copies, rel_stderr=args.rel_stderr, seed=args.seed,
            max_steps=args.max_steps, progress=args.progress, prog=prog)}
    if args.json == "-":
        print(cli.dumps(output))
    else:
        print(format_result(record))
        if args.compare:
            print(format_references(output["baselines"], record))
        if args.json:
            cli.write_json(args.json, output)
    return output


def _place(run: TrainedRun, args: EvaluateArgs, prog: str) -> TrainedRun:
    """A conditioned trigger placed (and calibrated) at --n-agents and --target-load; any other run as it is."""
    from training.generalist import LoadedGeneralistRun

    if not isinstance(run, LoadedGeneralistRun):
        if args.target_load is not None or args.no_calibrate:
            cli.error(prog, "--target-load and --no-calibrate apply to a conditioned trigger (a run of "
                            f"training.generalist) only; {args.run_dir} is a run of {run.trainer}")
        return run
    if args.n_agents is None or args.target_load is None:
        cli.error(prog, f"{args.run_dir} is a conditioned trigger: give the team size and the budget it runs at, "
                        "--n-agents N --target-load L")
    if not 0.0 < args.target_load <= 1.0:
        cli.error(prog, f"--target-load must lie in (0, 1], got {args.target_load}")
    run.check_size(args.n_agents, args.n_copies)  # before the calibration's runs at that N
    # the calibration's evaluations use the evaluation's copies, error target and step cap (bounded:
    # LoadedGeneralistRun.at)
    placed = run.at(args.n_agents, args.target_load, calibrate=not args.no_calibrate, seed=args.seed,
                    n_copies=args.n_copies, max_steps=args.max_steps, rel_stderr=args.rel_stderr)
    calibration = placed.calibration or {}
    if calibration.get("calibrated"):
        print(f"{prog}: calibrated log Δ {calibration['guess_log_delta']:.4f} -> {calibration['log_delta']:.4f} "
              f"for load {args.target_load:g} at N = {args.n_agents} (load {calibration['load']:.4f}, "
              f"{len(calibration['evaluations'])} evaluations of {calibration['n_copies']} copies, "
              f"{calibration['wall_s']:.1f} s)", file=sys.stderr)
    return placed


def learned_contender(run: TrainedRun, record: dict[str, Any], deterministic: bool = True) -> Contender:
    """The evaluated policy of ``record`` (a record of :func:`evaluate_run` of ``run``) as the learned side of a
    paired comparison (:func:`cnet_env.experiments.references.pair_with_references`): on the record's system."""
    config = ConsensusConfig.from_kwargs(**record["config"])
    return Contender("learned", lambda: run.policy(config, deterministic), config)


def compare_at_load(record: dict[str, Any], *, learned: Contender | None = None,
                    **run: Any) -> dict[str, dict[str, Any] | None]:
    """The references at a learned record's achieved load on its system
    (:func:`cnet_env.experiments.references.references_at_load`); none if no reference reaches that load.

    :param record: a record of :func:`evaluate_run`
    :param learned: the record's policy (:func:`learned_contender`): each reference is then also compared with it
        on common random numbers (its record's ``paired_difference``, ``paired_stderr``, ``z_paired``)
    :param run: ``n_copies``, ``rel_stderr``, ``seed``, ``max_steps``, ``progress``, ``prog``
    :return: the references' records, JSON-ready
    """
    config = ConsensusConfig.from_kwargs(**record["config"])
    load = record["load"]
    if not (load is not None and 0.0 < load < config.tau / config.dt):
        return {}
    paired = None if learned is None else (learned, (record["warmup_steps"], record["steps"]))
    return cli.jsonable(references_at_load(config, load, paired_with=paired, **run))


def format_references(references: dict[str, dict[str, Any] | None], learned: dict[str, Any] | None = None) -> str:
    """One line per reference: cost ± standard error, achieved load, the tuned parameter, and (where the records
    have them) the margin over the learned record in unpaired and paired standard errors."""
    if not references:
        return "no reference reaches this load"
    lines = []
    for name, rec in references.items():
        if rec is None:
            lines.append(f"  {name:<12} n/a at this load")
            continue
        tuned = ", ".join(f"{key} {rec[key]:.4g}" for key in ("slot", "delta", "backoff", "threshold")
                          if rec.get(key) is not None)
        line = (f"  {name:<12} normalised cost {_fmt(rec['normalized_cost'])} ± {_fmt(rec['stderr'])}  load "
                f"{_fmt(rec['load'])}  ({tuned})")
        if learned is not None and learned.get("normalized_cost") is not None and rec["normalized_cost"] is not None:
            z = (rec["normalized_cost"] - learned["normalized_cost"]) / math.hypot(rec["stderr"], learned["stderr"])
            line += f"  z {z:+.2f}"
        if rec.get("paired_difference") is not None:
            z_paired = "n/a" if rec.get("z_paired") is None else f"{rec['z_paired']:+.2f}"
            line += (f"  paired: reference − learned {rec['paired_difference']:+.4f} ± {_fmt(rec['paired_stderr'])}"
                     f"  z {z_paired}")
        lines.append(line)
    return "\n".join(lines)


if __name__ == "__main__":
    main()
