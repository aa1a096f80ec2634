"""The configuration of a training run (:mod:`training.train`): :class:`TrainConfig` and its file.

Its own module, free of the trainer, so that the scorer (:mod:`training.evaluate`) and the sweeps read a run's
config without importing the trainer (and the trainer imports the scorer, never the reverse).
:mod:`training.train` re-exports everything here (``from training.train import TrainConfig`` works).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from cnet_env.evaluation import cost_normalization
from cnet_env.experiments import files
from cnet_env.experiments.cli import Flat, config_kwargs
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_integer, check_real
from training.critic import CRITICS
from training.hyperparameters import (
    MAX_SEED,
    BatchedPPOSettings,
    LearnerSettings,
    RunSettings,
    SearchSettings,
    check_budget,
)
from training.imitation import TEACHERS

__all__ = ["RESUMABLE_FIELDS", "ALGOS", "SB3_ALGOS", "DEFAULT_TIMESTEPS", "default_system", "TrainConfig",
           "read_run_config"]

#: Fields that may differ from the saved config when a run is resumed (everything else must match).
RESUMABLE_FIELDS: frozenset[str] = frozenset(
    {"total_timesteps", "generations", "checkpoint_every", "keep_checkpoints", "progress_bar", "torch_threads",
     "resume", "overwrite", "output_dir", "eval_after", "eval_copies", "eval_rel_stderr", "eval_max_steps",
     "calibrate_decision"}
)
ALGOS: tuple[str, ...] = ("ppo", "sb3_ppo", "a2c", "search")
#: The algorithms trained by Stable-Baselines3 on :class:`cnet_env.envs.vec_env.ConsensusVecEnv`.
SB3_ALGOS: tuple[str, ...] = ("sb3_ppo", "a2c")
#: ``--total-timesteps``'s default per algorithm (agent-steps): SB3's 2 M, the batched PPO's budget of about ten
#: minutes on two cores at N = 6 (docs/learned-triggers.md).
DEFAULT_TIMESTEPS: dict[str, int] = {"sb3_ppo": 2_000_000, "a2c": 2_000_000, "ppo": 60_000_000, "search": 0}


def default_system() -> ConsensusConfig:
    """The system trained by default: :class:`~cnet_env.sim.config.ConsensusConfig` with N = 2 agents and
    2000-step episodes (every other field at its default)."""
    return ConsensusConfig(n_agents=2, max_cycles=2000)


@dataclass
class TrainConfig(RunSettings, LearnerSettings, SearchSettings, BatchedPPOSettings):
    """Everything a training run depends on; the command line overrides any field (``--field-name``)."""

    # ---- the system
    env: Annotated[ConsensusConfig, Flat] = field(default_factory=default_system)
    """The system (cnet_env.sim.config.ConsensusConfig; every field of it is a flag). Here N defaults to 2 and
    max_cycles, the episode length, to 2000 steps: all copies truncate together, then SB3 bootstraps from the
    value function. comm_cost (λ) sets the learned policy's load."""

    # ---- the run
    n_copies: int = 64
    """Copies R of the system stepped together for SB3 (sb3_ppo, a2c), which sees R·N sub-environments (the batched
    ppo's are ppo_copies)."""
    total_timesteps: int | None = None
    """Training budget in agent-steps (one per agent per step), rounded up to whole rollouts (n_steps·R·N for SB3,
    ppo_steps·ppo_copies·N for ppo). None: 2 M for sb3_ppo and a2c, 60 M for ppo."""
    seed: int = 0
    """Seed of everything: the environment's streams, torch, and SB3's sampling."""
    output_dir: str = "runs/train"
    """Run folder (config, TensorBoard logs, checkpoints, final model)."""
    checkpoint_every: int = 1_000_000
    """Save a checkpoint after every this many agent-steps (0: only at the end and on interruption)."""

    # ---- the learner
    algo: str | None = None
    """Algorithm: ppo (the batched PPO of training.batched_ppo: a relaxation of the searched rule family, trained
    by policy gradient on the core itself), search (CMA-ES on the deployed trigger, training.search: needs a
    target_load), sb3_ppo or a2c (Stable-Baselines3 on an MLP, the ppo of earlier versions). None: search with a
    target_load, else ppo."""
    n_steps: int = 64
    """Steps per sub-environment per rollout (a rollout has n_steps·R·N agent-steps)."""
    batch_size: int = 2048
    """PPO minibatch size (agent-steps)."""
    n_epochs: int = 4
    """PPO epochs over each rollout."""
    norm_reward: bool = True
    """Normalise rewards by VecNormalize's running return standard deviation."""
    frame_stack: int = 8
    """Show the network the agent's features of the last frame_stack steps side by side (SB3's VecFrameStack,
    zeros before the episode's first step): a short memory, e.g. of the error while the channel was busy, which
    ET with carrier sense keeps as its pending request. 1: the current step only (the default before load
    budgets; runs saved without this field are read with 1). 8 beat tuned ET-CS at N = 2, load 0.6
    (docs/learned-triggers.md)."""
    critic: str = "local"
    """What the value network sees: local (the agent's own features, as the policy) or state (also the copy's
    state: xᵀLx, mean e², max |e|; training.critic). With state the policy network still reads the agent's own
    features only, so the trained trigger stays decentralised (centralised training, decentralised execution)."""
    reward_scale: float | None = None
    """Multiply rewards by this before VecNormalize (None: 1/(τN(N−1)dt), so a step's reward is about the
    normalised cost rate; matters only without norm_reward)."""

    # ---- load budget
    target_load: float | None = None
    """Train to this achieved load (transmission starts × τ per unit time, all agents together) instead of pricing
    transmissions with comm_cost: the constrained problem min J subject to load = target is solved by Lagrangian
    dual ascent. Every start is charged μ·τ·tr(L)·τ in the reward (μ in normalised-cost units per unit of
    load, so the reward is −dt·τ·tr(L)·(J + μ·load) per step) and after each rollout μ ← μ + load_price_lr ·
    (achieved load − target) · (rollout agent-steps / 10⁶). μ is free in sign: a negative μ rewards starts, which
    reaches loads that λ >= 0 cannot. μ is logged to TensorBoard (train/load_price) and kept in checkpoints. At
    the end the deterministic policy's decision threshold is calibrated to the target (decision_offset). None:
    no constraint."""
    load_price_lr: float = 20.0
    """Step size of the dual ascent on μ, per unit of load error and per million agent-steps (so a run's μ
    trajectory does not depend on its rollout size)."""
    load_price_init: float = 0.0
    """Initial μ of the dual ascent."""
    calibrate_decision: bool = True
    """With target_load: after training, shift the deterministic policy's decision threshold on the action logit
    margin (final/decision.json) until its evaluated load is the target; the stochastic policy that PPO trained
    meets the target by the dual ascent, its argmax version need not."""

    # ---- warm start
    imitate: str | None = None
    """Before PPO, fit the policy to a baseline's decisions and the critic to its returns (training.imitation):
    et_cs, ET with carrier sense with Δ for target_load (or load 0.5 without one). None: start from the
    initial policy of init_transmit_prob."""
    imitation_steps: int = 2000
    """Steps of every copy the teacher runs for the warm start's data (the last 5/(1−γ) give no value targets)."""
    imitation_epochs: int = 10
    """Passes of the warm start's fit over its data."""
    imitation_backoff: float | None = None
    """The teacher's backoff window (time, a whole number of steps; None: the whole number of steps nearest 0.2·τ,
    the window that cost least at N = 2 in the references' search)."""

    # ---- evaluation at the end
    eval_after: bool = True
    """Evaluate the final policy with cnet_env.evaluation.evaluate and write final/evaluation.json (after a session
    that trained; a --resume with nothing left to train evaluates only if --eval-after is given)."""

    def __post_init__(self) -> None:
        if not isinstance(self.env, ConsensusConfig):
            raise TypeError(f"env must be a cnet_env.sim.config.ConsensusConfig, got {type(self.env).__name__}")
        self.check_learner()
        self.check_run()
        check_integer("seed", self.seed, low=0, high=MAX_SEED)
        check_integer("frame_stack", self.frame_stack, low=1)
        if self.critic not in CRITICS:
            raise ValueError(f"critic must be one of {CRITICS}, got {self.critic!r}")
        if self.algo is not None and self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS} or None, got {self.algo!r}")
        self.check_search()
        self.check_batched_ppo()
        if self.method == "search" and self.target_load is None:
            raise ValueError("algo='search' optimises the trigger at a load budget: give target_load (a fixed price "
                             "comm_cost is PPO's: algo='ppo')")
        if self.total_timesteps is not None:
            check_integer("total_timesteps", self.total_timesteps, low=1)
        for name in ("n_copies", "n_steps", "batch_size", "n_epochs", "imitation_epochs"):
            check_integer(name, getattr(self, name), low=1)
        check_integer("checkpoint_every", self.checkpoint_every, low=0)
        check_integer("imitation_steps", self.imitation_steps, low=2)
        check_real("reward_scale", self.reward_scale, low=0.0, low_open=True, optional=True)
        check_real("target_load", self.target_load, low=0.0, low_open=True, optional=True)
        # the rule family's range, before any work
        if self.method in ("search", "ppo") and self.target_load is not None:
            check_budget(self.env, self.target_load)
        if self.target_load is not None and self.env.comm_cost:
            raise ValueError(f"give either target_load (the price per start is then learned) or comm_cost "
                             f"(a fixed price), not both: comm_cost={self.env.comm_cost!r}")
        check_real("load_price_lr", self.load_price_lr, low=0.0)
        check_real("load_price_init", self.load_price_init)
        if self.imitate is not None and self.imitate not in TEACHERS:
            raise ValueError(f"imitate must be one of {TEACHERS} or None, got {self.imitate!r}")
        check_real("imitation_backoff", self.imitation_backoff, low=0.0, optional=True)

    @property
    def method(self) -> str:
        """The algorithm that trains: ``algo``, or where it is None, ``search`` with a target_load, else ``ppo``
        (resolved here, not stored, so that a sweep's runs at load budgets get the search by default)."""
        if self.algo is not None:
            return self.algo
        return "search" if self.target_load is not None else "ppo"

    @property
    def timesteps(self) -> int:
        """The budget in agent-steps: ``total_timesteps``, or its default for the algorithm
        (:data:`DEFAULT_TIMESTEPS`)."""
        return self.total_timesteps if self.total_timesteps is not None else DEFAULT_TIMESTEPS[self.method]

    @property
    def rollout_timesteps(self) -> int:
        """Agent-steps of one rollout: ``n_steps·R·N`` for SB3, ``ppo_steps·ppo_copies·N`` for ppo (both collect
        whole rollouts)."""
        if self.method == "ppo":
            return self.ppo_steps * self.ppo_copies * self.env.n_agents
        return self.n_steps * self.n_copies * self.env.n_agents

    def effective_reward_scale(self) -> float:
        """``reward_scale``, or 1/(τN(N−1)dt) where it is None."""
        if self.reward_scale is not None:
            return float(self.reward_scale)
        return 1.0 / (cost_normalization(self.env) * self.env.dt)

    def replace_env(self, **changes: Any) -> TrainConfig:
        """A copy with some fields of the system changed, e.g. ``cfg.replace_env(comm_cost=0.04)``."""
        return dataclasses.replace(self, env=ConsensusConfig(**{**config_kwargs(self.env), **changes}))

    @classmethod
    def from_flat(cls, **kwargs: Any) -> TrainConfig:
        """Build from keywords where the system's fields stand beside the run's (``n_agents=2, n_copies=4``).

        :param kwargs: fields of this class and of :class:`~cnet_env.sim.config.ConsensusConfig`
        :return: the config
        """
        env_names = {f.name for f in dataclasses.fields(ConsensusConfig) if f.init}
        own = {f.name for f in dataclasses.fields(cls)}
        env = {k: kwargs.pop(k) for k in list(kwargs) if k in env_names and k not in own}
        if "env" in kwargs and env:
            raise TypeError(f"give the system either as env= or as its fields {sorted(env)}, not both")
        if "env" not in kwargs:
            kwargs["env"] = ConsensusConfig(**{**config_kwargs(default_system()), **env})
        if "net_arch" in kwargs:
            kwargs["net_arch"] = tuple(kwargs["net_arch"])
        unknown = sorted(set(kwargs) - own)
        if unknown:
            raise TypeError(f"unknown TrainConfig field(s) {unknown}")
        return cls(**kwargs)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> TrainConfig:
        """Rebuild from :meth:`to_json` output, or from the flat layout of earlier versions.

        Earlier ``config.json`` files list the system's fields (``n_agents``, ``mac``, …) beside the run's; they
        are moved into ``env``. A config without ``features`` predates that field, when the network saw the raw
        observation: it gets ``features="raw"``.

        :param data: the ``"train"`` entry of a run's ``config.json``
        :return: the config
        :raises ValueError: for unknown fields or invalid values
        """
        if not isinstance(data, dict):
            raise ValueError(f"expected an object of TrainConfig fields, got {type(data).__name__}")
        data = dict(data)
        data.setdefault("features", "raw")
        data.setdefault("frame_stack", 1)  # before the field existed every network saw one step
        if "ppo_copies" not in data and data.get("algo") in ("ppo", None) and (
                data.get("algo") == "ppo" or data.get("target_load") is None):
            data["algo"] = "sb3_ppo"  # saved before the batched learner: its PPO was SB3's
        env = data.pop("env", None)
        if env is not None:
            if not isinstance(env, dict):
                raise ValueError(f"env must be an object of ConsensusConfig fields, got {type(env).__name__}")
            data["env"] = ConsensusConfig.from_kwargs(**env)
        try:
            return cls.from_flat(**data)
        except TypeError as exc:
            raise ValueError(str(exc)) from exc


def read_run_config(run_dir: Path) -> TrainConfig:
    """The :class:`TrainConfig` saved in ``run_dir/config.json``.

    :param run_dir: the run folder
    :return: the config
    :raises FileNotFoundError: if there is no ``config.json``
    :raises DamagedFileError: naming the file if it is damaged or holds an invalid config
    """
    path = run_dir / "config.json"
    data = files.read_json(path, keys=("train",))
    try:
        return TrainConfig.from_json(data["train"])
    except (ValueError, TypeError) as exc:
        raise DamagedFileError(path, f"does not hold a valid training config: {exc}") from exc
