"""The learner settings that the SB3 trainer (:mod:`training.train`) and the RLlib one (:mod:`training.rllib`)
share: one declaration, so the two read the same flags the same way. Their range checks are
:mod:`cnet_env.theory.checks`'s (:func:`check_real`, :func:`check_integer`, re-exported here)."""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass
from typing import Any

from cnet_env.experiments import files
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, config_kwargs
from cnet_env.experiments.sweeps import MAX_STEPS_PER_EVENT
from cnet_env.policies.shaped import MAX_BUDGET
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.checks import check_integer, check_real

__all__ = ["CALIBRATION_ROUNDS", "MAX_SEED", "LearnerSettings", "RunSettings", "SearchSettings", "BatchedPPOSettings",
           "check_integer", "check_real"]

#: Newton steps of the search's calibration of each candidate to the budget in its warm-up.
CALIBRATION_ROUNDS = 8

#: Largest seed both trainers accept: SB3 and RLlib seed numpy's legacy ``RandomState``, which takes 32 bits.
MAX_SEED = 2**32 - 1


@dataclass
class LearnerSettings:
    """PPO settings and the observation choices common to both trainers (a base of their configs)."""

    net_arch: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of the policy and of the value network (tanh activations)."""
    learning_rate: float = 3e-4
    """Learning rate (Adam; RMSprop for SB3's A2C)."""
    gamma: float = 0.99
    """Discount factor per step (horizon about dt/(1−γ) time units)."""
    gae_lambda: float = 0.95
    """GAE λ."""
    clip_range: float = 0.2
    """PPO clipping parameter."""
    ent_coef: float = 0.0
    """Entropy bonus coefficient."""
    vf_coef: float = 0.5
    """Value loss coefficient."""
    max_grad_norm: float = 0.5
    """Gradient clipping norm (global)."""
    features: str = "bounded"
    """What the network sees (cnet_env.envs.vec_env.feature_map): raw (the observation), folded (|e|,
    sign(e)·e_step_start: the problem is symmetric under e → −e), bounded (folded, time since start clipped at time_cap,
    time since arrival replaced by a lost-packet flag, so no input can leave the training range), clipped (folded, both
    clocks clipped at time_cap)."""
    time_cap: float | None = None
    """Clipping bound of the clocks for features=bounded/clipped (None: 20·τ)."""
    norm_obs: bool = True
    """Normalise observations with running statistics (shared by all agents)."""
    init_transmit_prob: float | None = 0.01
    """Initial probability of transmitting per agent per step, set through the action layer's bias (None: the
    library's default initialisation, about 0.5, which floods the channel at the start)."""

    def check_learner(self) -> None:
        """Validate these fields (called by the subclasses' ``__post_init__``).

        :raises ValueError: naming the field and its allowed range
        """
        from cnet_env.envs.vec_env import FEATURE_MAPS

        if self.features not in FEATURE_MAPS:
            raise ValueError(f"features must be one of {FEATURE_MAPS}, got {self.features!r}")
        # every float finite and in its range here: NaN would otherwise train NaN weights (RLlib) or fail deep
        # inside torch (SB3's Adam)
        check_real("learning_rate", self.learning_rate, low=0.0, low_open=True)
        check_real("gamma", self.gamma, low=0.0, high=1.0, low_open=True)
        check_real("gae_lambda", self.gae_lambda, low=0.0, high=1.0)
        check_real("clip_range", self.clip_range, low=0.0, low_open=True)
        check_real("ent_coef", self.ent_coef, low=0.0)
        check_real("vf_coef", self.vf_coef, low=0.0)
        check_real("max_grad_norm", self.max_grad_norm, low=0.0, low_open=True)
        check_real("time_cap", self.time_cap, low=0.0, low_open=True, optional=True)
        check_real("init_transmit_prob", self.init_transmit_prob, low=0.0, high=1.0, low_open=True, high_open=True,
                   optional=True)
        if (isinstance(self.net_arch, (str, bytes)) or not hasattr(self.net_arch, "__len__") or not self.net_arch
                or any(isinstance(size, bool) or not isinstance(size, numbers.Integral) or size < 1
                       for size in self.net_arch)):
            raise ValueError(f"net_arch must be one or more positive integer layer sizes, got {self.net_arch!r}")
        self.net_arch = tuple(int(size) for size in self.net_arch)


@dataclass
class RunSettings:
    """How a training run is kept on disk and run on this machine, common to both trainers (a base of their
    configs)."""

    resume: bool = False
    """Continue the run in output_dir from its latest checkpoint (the model, its statistics and its counters)."""
    overwrite: bool = False
    """Delete the run already in output_dir and start a new one (without it, such a folder is refused)."""
    keep_checkpoints: int = 2
    """Number of most recent checkpoints kept on disk."""
    progress_bar: bool = True
    """Show tqdm progress bars (training, final evaluation) on stderr."""
    torch_threads: int = 1
    """torch.set_num_threads of the learner. The networks are small (64 units): on a 2-core machine shared with other
    jobs, ``training.train --algo sb3_ppo --total-timesteps 24576 --no-eval-after --torch-threads T`` trained at
    7.80k and 7.94k agent-steps/s with T = 1, and at 0.46k and 0.39k with T = 2 (17-20x slower; load average 12).
    On an idle 2-core machine 2 threads were about 10 % faster (42.6k/43.9k vs 36.8k/40.5k agent-steps/s): pass
    --torch-threads 2 there."""
    eval_copies: int = 64
    """Copies used by the final evaluation (cnet_env.evaluation.evaluate)."""
    eval_rel_stderr: float = 0.01
    """Target relative standard error of the final evaluation."""
    eval_max_steps: int = 200_000
    """Cap on the steps per copy of the final evaluation (a warning says when it stopped before its target)."""

    def check_run(self) -> None:
        """Validate these fields (called by the subclasses' ``__post_init__``).

        :raises ValueError: naming the field and its allowed range
        :raises TypeError: a field of the wrong type
        """
        for name in ("keep_checkpoints", "torch_threads", "eval_copies", "eval_max_steps"):
            check_integer(name, getattr(self, name), low=1)
        check_real("eval_rel_stderr", self.eval_rel_stderr, low=0.0, low_open=True)
        if self.resume and self.overwrite:
            raise ValueError("resume and overwrite exclude each other: --resume continues the run in output_dir, "
                             "--overwrite deletes it")

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict of the config's fields (``env``, the system it holds: its constructor keywords)."""
        env = self.env  # type: ignore[attr-defined]  # every trainer's config holds its system
        out: dict[str, Any] = {"env": config_kwargs(env, exclude=tuple(HIDDEN_CONFIG_FIELDS))}
        out.update((f.name, getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "env")
        return files.jsonable(out)


@dataclass
class SearchSettings:
    """The settings of ``--algo search`` (ignored by ppo and a2c)."""

    generations: int = 40
    """Search: CMA-ES generations (its budget; --total-timesteps is PPO's)."""
    population: int = 16
    """Search: candidates per generation (the search distribution's mean is always one of them)."""
    copies_per_candidate: int = 32
    """Search: copies of the system each candidate is scored on per generation."""
    search_warmup_steps: int = 2000
    """Search: steps per generation before the cost is measured: the start from x = 0 is forgotten and every
    candidate's log Δ is calibrated to the budget (training.search.population_scores)."""
    search_measure_steps: int | None = None
    """Search: steps per generation over which each candidate's J and load are measured (None: 3000·max(1, 0.5/L),
    so that a low budget still sees enough starts: the load's noise, times the price of load, enters the score)."""
    search_sigma: float = 0.15
    """Search: CMA-ES's initial step size (the parameters are log-thresholds)."""
    search_penalty: float = 5.0
    """Search: weight of the pull towards the budget, penalty·(load − L)²/L."""
    search_shards: int | None = None
    """Search: the population is scored in this many slices, each one core run (None: one per worker). The
    answer depends on the slices, not on the backend or the worker count: fix it to get the same search on a
    laptop and a cluster."""
    search_backend: str = "local"
    """Search: where the slices run: ``local`` (processes on this machine) or ``ray``
    (cnet_env.experiments.backends)."""
    search_workers: int = 1
    """Search: processes (local) or Ray tasks in flight that score slices at once."""
    search_ray_address: str | None = None
    """Search: the Ray cluster to join (``auto``, ``host:6379``, ``ray://host:10001``; None: a local Ray)."""

    def check_search(self) -> None:
        """Validate the fields (called by the config's ``__post_init__``)."""
        check_integer("generations", self.generations, low=1)
        check_integer("population", self.population, low=2)
        check_integer("copies_per_candidate", self.copies_per_candidate, low=2)
        # the warm-up calibrates every candidate in 8 rounds of at least one step (training.search.population_scores)
        check_integer("search_warmup_steps", self.search_warmup_steps, low=CALIBRATION_ROUNDS + 2)
        if self.search_measure_steps is not None:
            check_integer("search_measure_steps", self.search_measure_steps, low=1)
        check_real("search_sigma", self.search_sigma, low=0.0, low_open=True)
        check_real("search_penalty", self.search_penalty, low=0.0)
        check_integer("search_workers", self.search_workers, low=1)
        if self.search_shards is not None:
            check_integer("search_shards", self.search_shards, low=1, high=self.population)
        if self.search_backend not in ("local", "ray"):
            raise ValueError(f"search_backend must be 'local' or 'ray', got {self.search_backend!r}")
        if self.search_ray_address is not None and self.search_backend != "ray":
            raise ValueError("search_ray_address is for search_backend='ray'")

    @property
    def shards(self) -> int:
        """The slices the population is scored in (:attr:`search_shards`, or one per worker)."""
        return self.search_shards if self.search_shards is not None else min(self.search_workers, self.population)


@dataclass
class BatchedPPOSettings:
    """The settings of ``--algo ppo``, the batched learner of :mod:`training.batched_ppo` (ignored by the others;
    it shares gamma, gae_lambda, clip_range, ent_coef and max_grad_norm with SB3)."""

    ppo_copies: int = 512
    """PPO: copies R of the system stepped together in one core (the rollout holds ppo_steps·R·N agent-steps)."""
    ppo_steps: int = 64
    """PPO: steps per copy per rollout."""
    ppo_epochs: int = 4
    """PPO: epochs of the clipped surrogate over each rollout."""
    ppo_minibatch: int = 16384
    """PPO: rows per minibatch (the rule's decisions that matter; the critic's copy-steps)."""
    ppo_learning_rate: float = 0.01
    """PPO: Adam step of the rule's parameters (log-thresholds, a lost factor and a carry)."""
    ppo_critic_learning_rate: float = 1e-3
    """PPO: Adam step of the centralised critic."""
    ppo_temperature: float = 0.1
    """PPO: the relaxation's first temperature T (on the log-threshold): the rule fires with probability
    σ((log|e| − log Δ)/T) per step."""
    ppo_final_temperature: float = 0.02
    """PPO: T at the end of the budget (geometric in between); the deployed rule is its limit T → 0."""
    ppo_backoff: float = 0.0
    """PPO: the rule's ET-CS backoff window in training (time, a whole number of steps)."""
    ppo_backoff_check: bool = True
    """PPO with target_load: after training, score the rule at every backoff window of the references and at
    ppo_backoff, calibrated, and deploy the one that costs least (the search's final check,
    :func:`training.search.window_check`); False: deploy ppo_backoff."""
    ppo_price: float | None = None
    """PPO: the price μ of load in the reward (normalised cost per unit of load) with target_load; None: measured
    at the start, −dJ/dload of the start rule calibrated to the budget, never negative
    (:func:`training.batched_ppo.measured_price`). The budget itself is
    held by log Δ, which follows the load error after every rollout."""
    ppo_price_updates: int = 2
    """PPO with a measured price: how many times μ is measured again on the rule being trained, at evenly spaced
    rollouts (0: the start's price throughout)."""

    def check_batched_ppo(self) -> None:
        """Validate the fields (called by the config's ``__post_init__``)."""
        for name in ("ppo_copies", "ppo_steps", "ppo_epochs", "ppo_minibatch"):
            check_integer(name, getattr(self, name), low=1)
        check_integer("ppo_price_updates", self.ppo_price_updates, low=0)
        for name in ("ppo_learning_rate", "ppo_critic_learning_rate", "ppo_temperature", "ppo_final_temperature"):
            check_real(name, getattr(self, name), low=0.0, low_open=True)
        check_real("ppo_price", self.ppo_price, optional=True)
        check_real("ppo_backoff", self.ppo_backoff, low=0.0)
        if self.ppo_final_temperature > self.ppo_temperature:
            raise ValueError(f"ppo_final_temperature must be <= ppo_temperature = {self.ppo_temperature!r} (the "
                             f"relaxation anneals towards the deterministic rule), got {self.ppo_final_temperature!r}")


def budget_range(config: ConsensusConfig) -> tuple[float, float]:
    """The load budgets L the search runs at on ``config``: ``low <= L <= high``.

    ``high`` is :data:`cnet_env.policies.shaped.MAX_BUDGET` (1: carrier sense keeps one packet in flight, and
    :func:`~cnet_env.policies.shaped.knots_for_budget` refuses more). ``low`` is the smallest load whose reference,
    tuned ET-CS (:func:`cnet_env.experiments.references.et_cs_tuned_at_load`), can be built on ``config``'s step:
    :func:`~cnet_env.experiments.sweeps.build_point` refuses more than
    :data:`~cnet_env.experiments.sweeps.MAX_STEPS_PER_EVENT` steps between events, τ/(L·dt).

    :param config: the system searched on (τ, dt)
    :return: ``(low, high)``
    """
    return config.tau / (config.dt * MAX_STEPS_PER_EVENT), MAX_BUDGET


def check_budget(config: ConsensusConfig, target_load: float, name: str = "target_load") -> float:
    """Refuse a load budget outside :func:`budget_range` before any work (the reference alone takes minutes).

    :param config: the system searched on
    :param target_load: the budget L
    :param name: the parameter named in the error
    :return: the budget as a float
    :raises ValueError: naming ``name`` and the range
    """
    low, high = budget_range(config)
    checked = check_real(name, target_load, low=low, high=high)
    assert checked is not None  # not optional
    return checked
