"""What every trained run read back from disk is, whichever trainer wrote it: :class:`TrainedRun`, the base that
:mod:`training.evaluate` scores, and :func:`logit_actions`, the learned policies' decision rule. The kinds of run
and their loaders are listed in :mod:`training.run_kinds`."""

from __future__ import annotations

import abc
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.sim.config import ConsensusConfig
from training.memory import check_memory


def logit_actions(logits: np.ndarray, deterministic: bool, rng: np.random.Generator, offset: float = 0.0
                  ) -> np.ndarray:
    """Transmit where the margin of a two-action head's logits ``(..., 2)`` exceeds ``offset`` (deterministic; at 0
    the argmax, a tie going to 0 as ``torch.argmax`` does), or with probability sigmoid(margin) (sampled by
    ``rng``): the learned policies' one decision rule. Returns bool actions, the logits' shape less its last axis."""
    margin = logits[..., 1] - logits[..., 0]
    if deterministic:
        return margin > offset
    return rng.random(margin.shape) < 1.0 / (1.0 + np.exp(-margin))


class TrainedRun(abc.ABC):
    """A trained run's snapshot as :func:`training.evaluate.evaluate_loaded` and :func:`training.evaluate.evaluate_run`
    score it, whichever trainer wrote it (:data:`training.run_kinds.RUN_KINDS`), so every trainer's records have the
    same keys. The properties default to what they forward from the run's config, ``train_config`` (a
    :class:`~training.train_config.TrainConfig` or :class:`~training.rllib_config.RLlibConfig`); a subclass
    overrides what its trainer records otherwise."""

    #: the kind of run, a name of :data:`training.run_kinds.RUN_KINDS` (the record's ``trainer``)
    trainer: ClassVar[str]
    #: torch threads for the evaluation (``None``: leave the caller's setting)
    torch_threads: ClassVar[int | None] = None
    #: whether the policy has a sampled form besides its deterministic one (``deterministic=False``)
    samples_actions: ClassVar[bool] = False
    train_config: Any
    #: the folder the policy came from
    snapshot: Path

    @property
    def env_config(self) -> ConsensusConfig:
        """The training system."""
        return self.train_config.env

    @property
    def features(self) -> str:
        """The feature map the policy was trained on."""
        return str(self.train_config.features)

    @property
    def target_load(self) -> float | None:
        """The load budget trained to (``None``: the price λ = ``comm_cost``)."""
        return getattr(self.train_config, "target_load", None)

    @property
    def decision_offset(self) -> float:
        """The deterministic policy's threshold on the logit margin: 0, the likelier action (or the rule its
        calibrated threshold)."""
        return 0.0

    @property
    @abc.abstractmethod
    def num_timesteps(self) -> int:
        """Agent-steps trained."""

    @property
    def iteration(self) -> int | None:
        """Training iterations done (``None``: the trainer counts agent-steps only)."""
        return None

    def check_size(self, n_agents: int, n_copies: int) -> None:
        """Refuse an evaluation of ``n_agents`` × ``n_copies`` whose arrays cannot fit in memory (ValueError): by
        default :func:`~training.memory.check_memory` for a policy without a network (a rule), before the system is
        built."""
        check_memory(n_agents, n_copies, tau_steps=self.env_config.tau_steps, frame_stack=0, width=0, hidden=0)

    @abc.abstractmethod
    def policy(self, config: ConsensusConfig, deterministic: bool) -> BatchedPolicy:
        """The trained policy, acting on ``config`` (its feature map built for it)."""
