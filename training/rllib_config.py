"""The configuration and the run folder of an RLlib training run (:mod:`training.rllib`), without Ray.

:class:`RLlibConfig` (every field a flag of ``python -m training.rllib``), the layout of a run folder
(``config.json``, ``checkpoints/iter_<n>/`` with ``latest.json``) and the observation pipeline's pure parts
(:func:`observation_transform`, :func:`normalise`), which the scorer (:mod:`training.rllib_scorer`) and the
env face (:mod:`training.rllib_env`) share. Importing this module needs neither Ray nor torch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from cnet_env.experiments import files
from cnet_env.experiments.cli import Flat
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_integer, check_real
from training.hyperparameters import MAX_SEED, LearnerSettings, RunSettings

#: What a module of the RLlib path says where Ray's RLlib is not installed.
RLLIB_MISSING = ("training.rllib needs RLlib: pip install torch==2.13.0 && pip install \"cnet_env[ray]\" "
                 "(see docs/distributed.md); the import failed with: {error}")

#: Ways to step the system under RLlib (``--env-runner``).
ENV_RUNNERS: tuple[str, ...] = ("batched", "pettingzoo")
#: The one RLModule every agent maps to.
MODULE_ID = "shared"
#: Name under which the env creator is registered with Ray Tune's registry.
ENV_NAME = "cnet_env_rllib"
#: RLlib's MeanStdFilter constants (its ``SMALL_NUMBER`` and default clip).
FILTER_EPSILON = 1e-8
FILTER_CLIP = 10.0
#: Fields that may differ from the saved config when a run is resumed.
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {"iterations", "checkpoint_every", "keep_checkpoints", "progress_bar", "torch_threads", "resume", "overwrite",
     "output_dir", "eval_after", "eval_copies", "eval_rel_stderr", "eval_max_steps", "ray_address",
     "num_env_runners"})
RUN_ARTEFACTS: tuple[str, ...] = ("config.json", "progress.jsonl", "checkpoints", "final", "summary.json")
#: The file that marks a run folder as an RLlib run (its config); ``training.rllib_evaluate`` reads it.
MARKER = "config.json"


def default_system() -> ConsensusConfig:
    """The system trained by default: N = 2 agents, 2000-step episodes (as :mod:`training.train`)."""
    return ConsensusConfig(n_agents=2, max_cycles=2000)


@dataclass
class RLlibConfig(RunSettings, LearnerSettings):
    """Everything an RLlib training run depends on; the command line overrides any field (``--field-name``)."""

    # ---- the system
    env: Annotated[ConsensusConfig, Flat] = field(default_factory=default_system)
    """The system (every cnet_env.sim.config.ConsensusConfig field is a flag); N defaults to 2, max_cycles to 2000."""

    # ---- the run
    iterations: int = 100
    """Training iterations (each: sample n_steps steps of every copy, then num_epochs PPO epochs)."""
    output_dir: str = "runs/rllib"
    """Run folder (config, progress, checkpoints, final policy)."""
    seed: int = 0
    """Seed of everything: the envs' streams, torch, RLlib's sampling."""
    checkpoint_every: int = 10
    """Save a checkpoint every this many iterations (0: only at the end and on interruption)."""

    # ---- sampling
    env_runner: Literal["batched", "pettingzoo"] = "batched"
    """batched: one MultiAgentEnv over the batched core, n_copies copies per step call; pettingzoo: RLlib's
    ParallelPettingZooEnv route (through the thin adapter), n_copies single-copy envs per runner."""
    n_copies: int = 16
    """Copies of the system per env runner."""
    n_steps: int = 64
    """Steps of every copy per iteration (an iteration trains on n_steps·copies·N agent-steps)."""
    num_env_runners: int = 0
    """Remote env runners (Ray actors) that sample in parallel (0: sample in this process)."""
    ray_address: str | None = None
    """The Ray cluster to join (e.g. auto, HOST:6379); None starts a local Ray with num_env_runners + 1 CPUs."""

    # ---- the learner
    minibatch_size: int = 2048
    """PPO minibatch size (agent-steps)."""
    num_epochs: int = 4
    """PPO epochs over each iteration's batch."""
    reward_scale: float | None = None
    """Factor on the rewards (None: (1 − γ)/(τN(N−1)dt), so a return is about the normalised cost)."""

    # ---- evaluation at the end
    eval_after: bool = True
    """Evaluate the final policy with cnet_env.evaluation.evaluate (final/evaluation.json)."""

    def __post_init__(self) -> None:
        self.check_learner()
        self.check_run()
        if self.env_runner not in ENV_RUNNERS:
            raise ValueError(f"env_runner must be one of {ENV_RUNNERS}, got {self.env_runner!r}")
        if not isinstance(self.env, ConsensusConfig):
            raise TypeError(f"env must be a cnet_env.sim.config.ConsensusConfig, got {type(self.env).__name__}")
        check_integer("seed", self.seed, low=0, high=MAX_SEED)
        for name in ("iterations", "n_copies", "n_steps", "minibatch_size", "num_epochs"):
            check_integer(name, getattr(self, name), low=1)
        for name in ("checkpoint_every", "num_env_runners"):
            check_integer(name, getattr(self, name), low=0)
        check_real("reward_scale", self.reward_scale, low=0.0, low_open=True, optional=True)
        if self.ray_address is not None and (not isinstance(self.ray_address, str) or not self.ray_address.strip()):
            raise ValueError(f"ray_address must be a Ray address (auto, HOST:PORT, ray://HOST:PORT) or None, got "
                             f"{self.ray_address!r}")

    @property
    def agent_steps_per_iteration(self) -> int:
        """Agent-steps sampled per iteration: ``n_steps · n_copies · N · max(1, num_env_runners)``."""
        return self.n_steps * self.n_copies * self.env.n_agents * max(1, self.num_env_runners)

    def effective_reward_scale(self) -> float:
        """``reward_scale``, or (1 − γ)/(τN(N−1)dt)."""
        if self.reward_scale is not None:
            return float(self.reward_scale)
        n = self.env.n_agents
        return (1.0 - self.gamma) / (self.env.tau * n * (n - 1) * self.env.dt) if self.gamma < 1 else \
            1.0 / (self.env.tau * n * (n - 1) * self.env.dt)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> RLlibConfig:
        """Rebuild from :meth:`to_json` output.

        :raises ValueError: for unknown fields or invalid values
        """
        if not isinstance(data, dict):
            raise ValueError(f"expected an object of RLlibConfig fields, got {type(data).__name__}")
        data = dict(data)
        env = data.pop("env", {})
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown RLlibConfig field(s) {unknown}")
        if "net_arch" in data:
            data["net_arch"] = tuple(data["net_arch"])
        return cls(env=ConsensusConfig.from_kwargs(**env), **data)


def read_run_config(run_dir: Path) -> RLlibConfig:
    """The :class:`RLlibConfig` saved in ``run_dir/config.json``.

    :raises FileNotFoundError: if there is none
    :raises DamagedFileError: if it is damaged, or not an RLlib run's
    """
    path = run_dir / MARKER
    data = files.read_json(path, keys=("rllib",))
    try:
        return RLlibConfig.from_json(data["rllib"])
    except (ValueError, TypeError) as exc:
        raise DamagedFileError(path, f"does not hold a valid RLlib training config: {exc}") from exc


# ======================================================================================== run folder
def checkpoint_name(iteration: int) -> str:
    """Folder name of the checkpoint after ``iteration`` (``iter_000010``)."""
    return f"iter_{int(iteration):06d}"


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The folder ``checkpoints/latest.json`` names, if complete (``None``: no checkpoint)."""
    latest = run_dir / "checkpoints" / "latest.json"
    if not latest.exists():
        return None
    folder = run_dir / "checkpoints" / files.read_json(latest, keys=("checkpoint",))["checkpoint"]
    return folder if (folder / "cnet.json").exists() and (folder / "rllib_checkpoint.json").exists() else None


# ======================================================================================== observations
def observation_transform(features: str, config: ConsensusConfig, time_cap: float | None
                          ) -> Callable[[np.ndarray], np.ndarray] | None:
    """The run's feature map (:func:`cnet_env.envs.vec_env.feature_map`)."""
    from cnet_env.envs.vec_env import feature_map

    return feature_map(features, config, time_cap)


def normalise(x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float | None = FILTER_CLIP) -> np.ndarray:
    """RLlib's MeanStdFilter output: ``clip((x − mean) / (std + 1e-8), ±clip)`` as float32."""
    out = (np.asarray(x, dtype=np.float64) - mean) / (np.asarray(std, dtype=np.float64) + FILTER_EPSILON)
    if clip:
        out = np.clip(out, -clip, clip)
    return out.astype(np.float32)
