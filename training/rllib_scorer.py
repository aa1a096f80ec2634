"""Score a run of :mod:`training.rllib`: its shared module as a :class:`~cnet_env.evaluation.protocol.BatchedPolicy`.

:func:`load_rllib_run` reads the run's config, module and observation statistics from a checkpoint (no Ray
cluster is started; RLlib must be installed to rebuild the module); :class:`LoadedRLlibRun` is a
:class:`training.trained_run.TrainedRun`, so :func:`training.evaluate.evaluate_run` scores it with the same code
and the same record as an SB3 run.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.experiments import files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_DIM
from cnet_env.sim.streams import SeedLike, seed_sequence
from training.checkpoints import find_snapshot
from training.memory import check_memory
from training.rllib_config import (
    FILTER_CLIP,
    MODULE_ID,
    RLLIB_MISSING,
    RLlibConfig,
    latest_checkpoint,
    normalise,
    observation_transform,
    read_run_config,
)
from training.trained_run import TrainedRun, logit_actions


class RLlibBatchedPolicy(BatchedPolicy):
    """A trained RLlib module as a :class:`~cnet_env.evaluation.protocol.BatchedPolicy`: the run's feature map, the
    observation statistics frozen at save time, then the module's ``forward_inference`` on every agent.

    Like SB3's :class:`training.sb3_run.SB3BatchedPolicy` it declares nothing (every default of the protocol):
    a grid policy, averaged plainly, acting on each agent's own observation, without memory.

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

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Actions ``(R, N)`` bool for observations ``(R, N, OBS_DIM)`` (``state`` is never given: a learned trigger
        acts on its own observation)."""
        return logit_actions(self.logits(obs), self.deterministic, self.rng)


def resolve_snapshot(run_dir: Path, which: str = "final") -> Path:
    """The checkpoint folder for ``which`` = ``final``, ``latest`` or a path.

    :raises FileNotFoundError: if there is none
    """
    return find_snapshot(run_dir, which, "cnet.json",
                         "no RLlib checkpoint of training.rllib in {folder} (cnet.json missing)", latest_checkpoint)


@dataclass
class LoadedRLlibRun(TrainedRun):
    """A trained RLlib run read back from disk: a :class:`training.trained_run.TrainedRun`, so
    :func:`training.evaluate.evaluate_run` scores it as it scores SB3's runs (the same record)."""

    trainer: ClassVar[str] = "rllib"
    #: one torch thread: the batches are small (R·N rows), and a second thread made each step 1.4x to 40x slower on
    #: a busy 2-core machine (0.3 ms with one thread, 0.4 to 11 ms with two, 64 copies × 3 agents)
    torch_threads: ClassVar[int | None] = 1
    samples_actions: ClassVar[bool] = True

    module: Any
    """The shared RLModule (torch, in eval mode)."""
    train_config: RLlibConfig
    """The run's config (``config.json``)."""
    meta: dict[str, Any]
    """The checkpoint's ``cnet.json`` (iteration, agent-steps, observation statistics)."""
    snapshot: Path
    """The checkpoint folder the module came from."""

    @property
    def num_timesteps(self) -> int:
        """Agent-steps trained."""
        return int(self.meta["agent_steps"])

    @property
    def iteration(self) -> int | None:
        """Training iterations done."""
        return int(self.meta["iteration"])

    @property
    def statistics(self) -> dict[str, Any] | None:
        """The observation statistics of :class:`~training.rllib_env.SharedObsFilter` (``None`` without
        ``norm_obs``: the connector then only applies the feature map)."""
        return self.meta.get("obs_filter") if self.train_config.norm_obs else None

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """:func:`training.memory.check_memory` for this network (one frame, OBS_DIM inputs)."""
        check_memory(n_agents, n_copies, tau_steps=self.env_config.tau_steps, frame_stack=1, width=OBS_DIM,
                     hidden=max(self.train_config.net_arch))

    def policy(self, config: ConsensusConfig, deterministic: bool) -> RLlibBatchedPolicy:
        """The module as a batched policy acting on ``config`` (the feature map built for it)."""
        cfg = self.train_config
        transform = observation_transform(cfg.features, config, cfg.time_cap)
        return RLlibBatchedPolicy(self.module, self.statistics, transform, deterministic)


def load_rllib_run(run_dir: str | os.PathLike[str], which: str = "final") -> LoadedRLlibRun:
    """Read a run's config, shared module and checkpoint metadata (no Ray cluster needed).

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a checkpoint folder
    :return: the loaded run
    :raises FileNotFoundError: no such run or checkpoint
    :raises DamagedFileError: a damaged ``config.json`` or ``cnet.json``, or an incomplete checkpoint
    :raises ImportError: RLlib is not installed (naming what to install)
    """
    try:
        from ray.rllib.core.rl_module.rl_module import RLModule
    except ImportError as exc:  # pragma: no cover - exercised where ray is missing
        raise ImportError(RLLIB_MISSING.format(error=exc)) from exc

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    folder = resolve_snapshot(run_dir, which)
    meta = files.read_json(folder / "cnet.json", keys=("iteration", "agent_steps"))
    module_dir = folder / "learner_group" / "learner" / "rl_module" / MODULE_ID
    if not module_dir.exists():
        raise DamagedFileError(module_dir, "is missing: the checkpoint is incomplete")
    module = RLModule.from_checkpoint(str(module_dir.resolve()))
    module.eval()
    return LoadedRLlibRun(module, cfg, meta, folder)


def load_policy(run_dir: str | os.PathLike[str], which: str = "final", deterministic: bool = True,
                config: ConsensusConfig | None = None) -> tuple[RLlibBatchedPolicy, RLlibConfig, dict[str, Any]]:
    """Read a run's shared module and observation statistics as a batched policy (no Ray cluster needed).

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a checkpoint folder
    :param deterministic: deterministic or sampled actions
    :param config: the system the policy will act on (for the feature map; default: the training system)
    :return: ``(policy, the run's config, the checkpoint's cnet.json)``
    """
    run = load_rllib_run(run_dir, which)
    return run.policy(config or run.env_config, deterministic), run.train_config, run.meta
