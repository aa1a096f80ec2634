"""Score a run of :mod:`training.benchmarl`: its trained BenchMARL policy as a
:class:`~cnet_env.evaluation.protocol.BatchedPolicy`.

The run keeps the shared policy network's layers as plain arrays (``final/policy.npz``: no pickle, nothing
runs when it is read) and the features it was trained on (:func:`cnet_env.envs.benchmarl_features.policy_features`).
:class:`LoadedBenchmarlRun` is a :class:`training.trained_run.TrainedRun`, so ``python -m training.evaluate RUN``
scores it with :func:`cnet_env.evaluation.evaluate` and ``--compare`` puts the references beside it, as for
SB3's and RLlib's runs. Neither BenchMARL nor TorchRL is needed to score a run (torch is).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from cnet_env.envs.benchmarl_features import policy_features
from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.experiments import files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_DIM
from cnet_env.sim.streams import SeedLike, seed_sequence
from training.checkpoints import find_snapshot
from training.memory import check_memory
from training.trained_run import TrainedRun, logit_actions

#: The snapshot's network file and its progress record.
POLICY_FILE = "policy.npz"
PROGRESS_FILE = "progress.json"
#: The activations the saved networks may use (BenchMARL's ``activation_class`` names).
ACTIVATIONS: dict[str, Any] = {"torch.nn.Tanh": torch.tanh, "torch.nn.ReLU": torch.relu,
                               "torch.nn.ELU": torch.nn.functional.elu}


def save_layers(path: Path, layers: list[tuple[np.ndarray, np.ndarray]]) -> Path:
    """Write a network's linear layers ``[(weight (out, in), bias (out,)), ...]`` as ``w0, b0, w1, b1, ...``."""
    arrays: dict[str, Any] = {}  # Any: numpy's stub would match the dict against savez's allow_pickle
    for index, (weight, bias) in enumerate(layers):
        arrays[f"w{index}"], arrays[f"b{index}"] = weight, bias
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)
    return path


def load_layers(path: Path) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Read :func:`save_layers`' file back as torch tensors.

    :raises DamagedFileError: not such a file, or layers whose shapes do not chain from OBS_DIM inputs to 2 logits
    """
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError) as exc:
        raise DamagedFileError(path, f"not a readable array file ({exc})") from exc
    layers = []
    width = OBS_DIM
    for index in range(len(arrays) // 2):
        weight, bias = arrays.get(f"w{index}"), arrays.get(f"b{index}")
        if weight is None or bias is None or weight.ndim != 2 or weight.shape[1] != width or bias.shape != (
                weight.shape[0],):
            raise DamagedFileError(path, f"layer {index} is missing or does not take {width} inputs")
        layers.append((torch.from_numpy(weight), torch.from_numpy(bias)))
        width = weight.shape[0]
    if not layers or len(arrays) != 2 * len(layers) or width != 2:
        raise DamagedFileError(path, f"the layers must end in 2 logits, got {len(arrays)} arrays ending in {width}")
    return layers


class BenchmarlBatchedPolicy(BatchedPolicy):
    """A trained BenchMARL policy (one network shared by the agents, MAPPO's or IPPO's actor) as a
    :class:`~cnet_env.evaluation.protocol.BatchedPolicy`: :func:`policy_features`, then the network's layers
    (``F.linear`` and the activation, as torchrl's ``MLP``), then the categorical action.

    Like :class:`training.sb3_run.SB3BatchedPolicy` it declares nothing: a grid policy, averaged plainly, acting
    on each agent's own observation, without memory.

    :param layers: the linear layers (weight, bias), first to last
    :param activation: the activation between them
    :param config: the system it acts on (the features' τ and dt)
    :param deterministic: the likelier action (BenchMARL's deterministic evaluation: argmax, a tie to 0) or a sample
    """

    def __init__(self, layers: list[tuple[torch.Tensor, torch.Tensor]], activation: Any, config: ConsensusConfig,
                 deterministic: bool = True) -> None:
        self.layers = layers
        self.activation = activation
        self.config = config
        self.deterministic = bool(deterministic)
        self.rng = np.random.default_rng(0)

    def reset(self, config: ConsensusConfig, n_copies: int, seed: SeedLike = None) -> None:
        """Nothing to reset (memoryless); ``seed`` seeds the sampling of stochastic actions."""
        self.config = config
        self.rng = np.random.default_rng(seed_sequence(seed))

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """Action logits ``(..., 2)`` of raw observations ``(..., OBS_DIM)``."""
        x = torch.from_numpy(policy_features(np.asarray(obs, dtype=np.float32), self.config))
        with torch.inference_mode():
            for index, (weight, bias) in enumerate(self.layers):
                x = torch.nn.functional.linear(x, weight, bias)
                if index < len(self.layers) - 1:
                    x = self.activation(x)
        return x.numpy()

    def act(self, obs: np.ndarray, state: np.ndarray | None = None) -> np.ndarray:
        """Actions ``(R, N)`` bool for observations ``(R, N, OBS_DIM)``."""
        return logit_actions(self.logits(obs), self.deterministic, self.rng)


@dataclass
class LoadedBenchmarlRun(TrainedRun):
    """A trained run of :mod:`training.benchmarl` read back from disk (a :class:`training.trained_run.TrainedRun`)."""

    trainer: ClassVar[str] = "benchmarl"
    #: one torch thread: the network is small and the batches R·N rows (as RLlib's scorer)
    torch_threads: ClassVar[int | None] = 1
    samples_actions: ClassVar[bool] = True

    layers: list[tuple[torch.Tensor, torch.Tensor]]
    activation_name: str
    train_config: dict[str, Any]
    """The run's ``config.json``."""
    progress: dict[str, Any]
    """The snapshot's ``progress.json``."""
    snapshot: Path
    system: ConsensusConfig
    """The training system."""

    @property
    def env_config(self) -> ConsensusConfig:
        """The training system."""
        return self.system

    @property
    def features(self) -> str:
        """The features the network was trained on."""
        return "benchmarl"

    @property
    def target_load(self) -> float | None:
        """The load budget trained to (``None``: the price λ = ``comm_cost``)."""
        value = self.train_config["benchmarl"].get("target_load")
        return None if value is None else float(value)

    @property
    def num_timesteps(self) -> int:
        """Agent-steps trained (BenchMARL's frames × N)."""
        return int(self.progress["agent_steps"])

    @property
    def iteration(self) -> int | None:
        """BenchMARL's iterations done."""
        return int(self.progress["iterations"])

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """:func:`training.memory.check_memory` for the network."""
        check_memory(n_agents, n_copies, tau_steps=self.env_config.tau_steps, frame_stack=1, width=OBS_DIM,
                     hidden=max(int(weight.shape[0]) for weight, _ in self.layers))

    def policy(self, config: ConsensusConfig, deterministic: bool) -> BenchmarlBatchedPolicy:
        """The trained policy acting on ``config``."""
        return BenchmarlBatchedPolicy(self.layers, ACTIVATIONS[self.activation_name], config, deterministic)


def load_benchmarl_run(run_dir: str | os.PathLike[str], which: str = "final") -> LoadedBenchmarlRun:
    """Read a run of :mod:`training.benchmarl` (``which``: ``final`` or a snapshot folder; the run keeps no
    checkpoints of its own: BenchMARL's are in its experiment folder).

    :raises FileNotFoundError: no such snapshot
    :raises DamagedFileError: a damaged ``config.json``, ``progress.json`` or ``policy.npz``
    """
    run_dir = Path(run_dir)
    config_path = run_dir / "config.json"
    config = files.read_json(config_path, keys=("benchmarl", "env"))
    snapshot = find_snapshot(run_dir, which, POLICY_FILE, f"no {POLICY_FILE} of training.benchmarl in {{folder}}",
                             lambda _run: None)
    activation = config["benchmarl"].get("activation")
    if activation not in ACTIVATIONS:
        raise DamagedFileError(config_path, f"benchmarl.activation must be one of {sorted(ACTIVATIONS)}, got "
                                            f"{activation!r}")
    try:
        env_config = ConsensusConfig.from_kwargs(**config["env"])
    except (TypeError, ValueError) as exc:
        raise DamagedFileError(config_path, f"env: {exc}") from exc
    progress = files.read_json(snapshot / PROGRESS_FILE, keys=("agent_steps", "iterations"))
    return LoadedBenchmarlRun(load_layers(snapshot / POLICY_FILE), activation, config, progress, snapshot,
                              env_config)
