"""Train one shared trigger on the batched consensus core: PPO, the search, or SB3's PPO or A2C.

``--algo ppo`` trains the searched rule family by policy gradient on the core itself (:mod:`training.batched_ppo`,
run folder :mod:`training.ppo_run`), ``--algo search`` searches it (:mod:`training.search`); both deploy a rule
(``final/trigger.json``). The rest of this docstring is SB3's path (``--algo sb3_ppo`` or ``a2c``): every agent
of every copy runs the same network on its own local observation (parameter sharing) and
decides each ``dt`` whether to transmit; the team reward is −∫ xᵀLx dt − λ·(transmissions started). The
environment is :class:`cnet_env.envs.vec_env.ConsensusVecEnv` (R copies × N agents in one core), wrapped as

    ConsensusVecEnv → VecMonitor (raw episode returns) → VecObsTransform (features) → VecScaleReward → VecNormalize

Usage (every field of :class:`TrainConfig`, and of the system it holds, is a flag; ``--help`` lists them with
their docs)::

    python -m training.train --n-agents 2 --mac aloha --comm-cost 0.02 --total-timesteps 2000000 \
        --output-dir runs/aloha_l0.02
    python -m training.train --output-dir runs/aloha_l0.02 --resume      # continue after an interruption
    tensorboard --logdir runs/aloha_l0.02/tb

A run folder holds ``config.json`` (this config and the env's), ``tb/`` (TensorBoard), ``checkpoints/``
(periodic: model, VecNormalize statistics and a progress JSON; ``latest.json`` names the newest complete one),
``final/`` (the same for the end of training) and ``summary.json`` (timings, including the environment's share
of the wall time). SB3 trains in whole rollouts of ``n_steps·R·N`` agent-steps, so a run ends at the first
multiple of that at or past ``--total-timesteps``.

Exit status: 0 when training is complete; 2 for a usage error (a bad value, a folder that already holds a run,
a damaged file, named in the message); after SIGINT or SIGTERM, training stops at the next step, a checkpoint is
saved and the status is 130 (SIGINT) or 143 (SIGTERM), so a script can tell an interrupted run from a finished
one (``--resume`` continues it). A second signal stops at once, without a checkpoint.
"""

from __future__ import annotations

import math
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import (
    VecEnv,
    VecEnvWrapper,
    VecFrameStack,
    VecMonitor,
    VecNormalize,
    unwrap_vec_wrapper,
)

from cnet_env.envs.vec_env import ConsensusVecEnv, VecObsTransform, feature_map
from cnet_env.evaluation import cost_normalization
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.backends import BackendUnavailableError
from cnet_env.experiments.cli import config_kwargs
from cnet_env.experiments.files import DamagedFileError
from cnet_env.sim.core import OBS_DIM
from training import evaluate as scoring
from training import sb3_run
from training.checkpoints import (
    RunFolderError,
    check_resumed_config,
    check_trust,
    is_intact,
    latest_checkpoint,
    load_model,
    load_vec_normalize,
    open_run_folder,
    parse_resumable,
    print_summary,
    read_progress,
    remove_partial_snapshots,
    remove_run,
    run_artefacts,
    save_checkpoint,
    save_snapshot,
    vec_normalize_path,
)
from training.critic import LocalActorPolicy, VecCriticState
from training.imitation import imitate
from training.memory import check_memory
from training.ppo_run import ppo_checkpoint, train_batched_ppo
from training.search import train_search
from training.search_state import (
    SIGNAL_EXIT_BASE,
    deferred_stop,
    interrupted_summary,
    search_checkpoint,
    stop_on_signal,
    stopped_by_signal,
)
from training.train_config import ALGOS, RESUMABLE_FIELDS, TrainConfig, default_system, read_run_config

__all__ = ["TrainConfig", "RunFolderError", "train", "check_training_memory", "parse_config", "run_command", "main",
           "latest_checkpoint", "save_snapshot", "make_env", "cost_normalization", "planned_timesteps",
           "read_run_config", "default_system", "RESUMABLE_FIELDS", "ALGOS"]

PROG = "python -m training.train"


def planned_timesteps(start: int, total: int, rollout: int) -> int:
    """The agent-step count at which SB3's ``learn`` stops: whole rollouts from ``start`` until ``total`` is reached.

    :param start: the model's count at the start of the session
    :param total: the budget (``--total-timesteps``)
    :param rollout: agent-steps per rollout
    :return: ``start + ceil((total − start) / rollout)·rollout`` (``start`` if nothing is left)
    """
    remaining = max(0, total - start)
    return start + math.ceil(remaining / rollout) * rollout


# ======================================================================================== command line
def parse_config(argv: list[str] | None = None) -> TrainConfig:
    """Parse the command line into a config; with ``--resume``, the saved config's values are the defaults.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the config
    :raises RunFolderError: ``--resume`` without a saved ``config.json``
    :raises DamagedFileError: if that file is damaged
    """
    return parse_resumable(TrainConfig, argv, PROG, __doc__.split("\n\n")[0], read_run_config)


# ======================================================================================== environment
class VecScaleReward(VecEnvWrapper):
    """Multiply rewards by a constant (the raw per-step rewards are of order τN(N−1)dt, tiny).

    :param venv: the VecEnv to wrap
    :param scale: the factor (> 0)
    """

    def __init__(self, venv: VecEnv, scale: float) -> None:
        super().__init__(venv)
        self.scale = np.float32(scale)

    def reset(self):
        """Reset the wrapped env."""
        return self.venv.reset()

    def step_wait(self):
        """Step the wrapped env and scale its rewards."""
        obs, rewards, dones, infos = self.venv.step_wait()
        return obs, rewards * self.scale, dones, infos


class VecLoadPrice(VecEnvWrapper):
    """Charge every transmission start a price in the team reward: the Lagrangian term of a load budget.

    Each copy's agents all receive ``−price_per_start · (starts in the copy this step)`` on top of the env's
    reward, with ``price_per_start = μ·τ·tr(L)·τ`` (:attr:`TrainConfig.target_load`). :meth:`dual_step` moves μ
    against the load error after each rollout.

    :param venv: the VecEnv to wrap (its innermost env must be ``raw``)
    :param raw: the ConsensusVecEnv whose last step's starts are priced
    :param target_load: the load budget
    :param lr: dual step per unit of load error per million agent-steps
    :param price: the initial μ
    """

    def __init__(self, venv: VecEnv, raw: ConsensusVecEnv, target_load: float, lr: float, price: float = 0.0) -> None:
        super().__init__(venv)
        self.raw = raw
        self.target_load = float(target_load)
        self.lr = float(lr)
        self.price = float(price)
        # a start's share of the normalised Lagrangian J + μ·load, in raw reward units (see the class docstring)
        self._reward_per_unit_price = cost_normalization(raw.config) * raw.config.tau

    def reset(self):
        """Reset the wrapped env."""
        return self.venv.reset()

    def step_wait(self):
        """Step the wrapped env and charge its starts."""
        obs, rewards, dones, infos = self.venv.step_wait()
        if self.price:
            result = self.raw.last_result
            assert result is not None  # the wrapped env has just stepped
            starts = result.starts
            charge = np.repeat((self.price * self._reward_per_unit_price) * starts, self.raw.n_agents)
            rewards = (rewards - charge).astype(np.float32)
        return obs, rewards, dones, infos

    def dual_step(self, load: float, agent_steps: int) -> float:
        """One dual-ascent step after a rollout: μ ← μ + lr·(load − target)·agent_steps/10⁶.

        :param load: the rollout's achieved load (NaN: no step was counted, μ is kept)
        :param agent_steps: the rollout's agent-steps
        :return: the new μ
        """
        if math.isfinite(load):
            self.price += self.lr * (load - self.target_load) * agent_steps / 1e6
        return self.price


class VecStepTimer(VecEnvWrapper):
    """Outermost wrapper: accumulates the wall time of the whole environment stack's steps and resets.

    :param venv: the VecEnv stack to time
    """

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self.seconds = 0.0

    def reset(self):
        """Reset the stack (timed)."""
        started = time.perf_counter()
        obs = self.venv.reset()
        self.seconds += time.perf_counter() - started
        return obs

    def step_wait(self):
        """Step the stack (timed)."""
        started = time.perf_counter()
        out = self.venv.step_wait()
        self.seconds += time.perf_counter() - started
        return out


def make_env(cfg: TrainConfig) -> tuple[ConsensusVecEnv, VecNormalize]:
    """Build the training environment stack (without the outer :class:`VecStepTimer`).

    :param cfg: the run's config
    :return: ``(raw ConsensusVecEnv, VecNormalize at the top of the stack)``
    """
    # SB3 reads only TimeLimit.truncated and terminal_observation from the infos; the counts are logged from
    # pop_stats, so the step does not build R·N full info dicts (about a third of its time)
    raw = ConsensusVecEnv(cfg.n_copies, step_infos=False, **config_kwargs(cfg.env))
    monitored: VecEnv = VecMonitor(raw)  # episode returns without the load price: the env's own reward
    if cfg.target_load is not None:
        monitored = VecLoadPrice(monitored, raw, cfg.target_load, cfg.load_price_lr, cfg.load_price_init)
    transform = feature_map(cfg.features, raw.config, cfg.time_cap)
    featured = monitored if transform is None else VecObsTransform(monitored, transform)
    if cfg.frame_stack > 1:
        featured = VecFrameStack(featured, cfg.frame_stack)
    if cfg.critic == "state":
        featured = VecCriticState(featured, raw)
    scaled = VecScaleReward(featured, cfg.effective_reward_scale())
    normalized = VecNormalize(scaled, norm_obs=cfg.norm_obs, norm_reward=cfg.norm_reward, gamma=cfg.gamma)
    return raw, normalized


# ======================================================================================== callbacks
class TrainingMonitor(BaseCallback):
    """Times rollouts and updates, logs the system's figures, saves checkpoints, stops on request.

    Checkpoints are taken at the start of a rollout, i.e. right after an update, so the saved weights have
    learned from exactly the ``num_timesteps`` steps recorded with them.

    :param cfg: the run's config
    :param run_dir: the run folder
    :param raw_env: the ConsensusVecEnv (for its tallies and its step timer)
    :param vec_normalize: the VecNormalize wrapper saved with each checkpoint
    :param previous_wall_s: wall time of earlier sessions of this run
    """

    def __init__(self, cfg: TrainConfig, run_dir: Path, raw_env: ConsensusVecEnv, vec_normalize: VecNormalize,
                 previous_wall_s: float = 0.0) -> None:
        super().__init__()
        self.cfg, self.run_dir, self.raw_env, self.vec_normalize = cfg, run_dir, raw_env, vec_normalize
        self.previous_wall_s = previous_wall_s
        self.started = time.perf_counter()
        #: the signals that asked training to stop (:func:`~training.checkpoints.stop_on_signal`; empty: none came)
        self.stop: list[int] = []
        #: whether training did stop early on that request (False if it came after the last step)
        self.stopped = False
        self.steps_at_rollout_start = 0
        self.last_checkpoint = 0
        self.rollout_s = 0.0
        self.update_s = 0.0
        self._mark = 0.0
        #: the load budget's price wrapper (None without target_load)
        self.load_price: VecLoadPrice | None = unwrap_vec_wrapper(vec_normalize, VecLoadPrice)

    def _on_training_start(self) -> None:
        self.steps_at_rollout_start = self.last_checkpoint = self.model.num_timesteps
        self._mark = time.perf_counter()

    def _on_rollout_start(self) -> None:
        now = time.perf_counter()
        self.update_s += now - self._mark
        self._mark = now
        self.steps_at_rollout_start = self.model.num_timesteps
        every = self.cfg.checkpoint_every
        if every and self.model.num_timesteps - self.last_checkpoint >= every:
            self.save()

    def _on_rollout_end(self) -> None:
        now = time.perf_counter()
        self.rollout_s += now - self._mark
        self._mark = now
        stats = self.raw_env.pop_stats()
        for key, value in stats.items():
            if key != "steps":
                self.logger.record(f"cnet/{key}", value)
        if self.load_price is not None:
            agent_steps = int(stats["steps"]) * self.raw_env.num_envs
            self.logger.record("train/load_price", self.load_price.dual_step(stats["load"], agent_steps))
        total = self.rollout_s + self.update_s
        if total > 0:
            self.logger.record("time/env_share", self.raw_env.step_seconds / total)
            self.logger.record("time/rollout_share", self.rollout_s / total)

    def _on_step(self) -> bool:
        if self.stop:
            self.stopped = True
            return False
        return True

    def _on_training_end(self) -> None:
        if not self.stopped:  # the last update is not followed by a rollout start
            self.update_s += time.perf_counter() - self._mark

    def save(self, num_timesteps: int | None = None) -> Path:
        """Write a checkpoint (at ``num_timesteps``, default the model's count) and update ``latest.json``."""
        steps = self.model.num_timesteps if num_timesteps is None else num_timesteps
        progress = {"num_timesteps": int(steps), "total_timesteps": self.cfg.timesteps,
                    "wall_s": self.previous_wall_s + time.perf_counter() - self.started}
        if self.load_price is not None:
            progress["load_price"] = self.load_price.price
        self.last_checkpoint = steps
        return save_checkpoint(self.run_dir, self.model, self.vec_normalize, progress, self.cfg.keep_checkpoints)


class TqdmProgress(BaseCallback):
    """The package's progress bar (:class:`cnet_env.experiments.ProgressBar`) over agent-steps, as an SB3
    callback (SB3's own bar also needs ``rich``, which is not a dependency here).

    :param total_timesteps: where the bar ends: the count at which training really stops
        (:func:`planned_timesteps`; a resumed run starts the bar where it stopped)
    """

    def __init__(self, total_timesteps: int) -> None:
        super().__init__()
        self.total_timesteps = total_timesteps
        self.bar: ProgressBar | None = None

    def _on_training_start(self) -> None:
        self.bar = ProgressBar(self.total_timesteps, "train", initial=self.model.num_timesteps)

    def _on_step(self) -> bool:
        assert self.bar is not None  # made at the training's start
        self.bar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        assert self.bar is not None
        self.bar.close()


def _transmit_bias(model: BaseAlgorithm, probability: float) -> None:
    """Set the action layer's bias so that the initial policy transmits with ``probability`` per step."""
    with torch.no_grad():
        action_net = model.policy.action_net
        assert isinstance(action_net, torch.nn.Linear)  # SB3's head for a Discrete action
        bias = action_net.bias
        bias.zero_()
        bias[1] = math.log(probability / (1.0 - probability))


# ======================================================================================== training
def _prepare_run_dir(cfg: TrainConfig, run_dir: Path) -> TrainConfig | None:
    """Check the output folder against the request, clear what must go; return the saved config on resume.

    :raises RunFolderError: a run is there but neither resume nor overwrite was asked; resume finds no run or a
        config that differs in a field that must not change
    """
    saved = None
    if cfg.resume:
        if not (run_dir / "config.json").exists():
            raise RunFolderError(f"--resume: {run_dir / 'config.json'} does not exist, so {run_dir} holds no run "
                                 "to continue")
        saved = read_run_config(run_dir)
        check_resumed_config(cfg, saved, RESUMABLE_FIELDS, run_dir / "config.json")
    else:
        present = run_artefacts(run_dir)
        if present and not cfg.overwrite:
            raise RunFolderError(f"{run_dir} already holds a run ({', '.join(present)}); pass --resume to continue "
                                 "it, --overwrite to replace it, or choose another --output-dir")
        if present:
            print(f"--overwrite: removing {', '.join(present)} from {run_dir}", file=sys.stderr)
            remove_run(run_dir)
    for path in remove_partial_snapshots(run_dir):
        print(f"removed {path}, a snapshot an interrupted save left half-written", file=sys.stderr)
    return saved


def _evaluate_final(cfg: TrainConfig, run_dir: Path) -> dict[str, Any]:
    """Evaluate ``final/`` (with a progress bar if ``cfg.progress_bar``); write ``final/evaluation.json``."""
    with ProgressBar(cfg.eval_max_steps, "final evaluation", disable=not cfg.progress_bar) as bar:
        result = scoring.evaluate_run(run_dir, which="final", n_copies=cfg.eval_copies,
                                      rel_stderr=cfg.eval_rel_stderr, seed=cfg.seed + 1,
                                      max_steps=cfg.eval_max_steps, progress=bar)
    cli.warn_if_imprecise(PROG, f"final evaluation of {run_dir}", result["normalized_cost"], result["stderr"],
                          cfg.eval_rel_stderr)
    files.write_json(run_dir / "final" / "evaluation.json", result)
    return result


def _warm_start(cfg: TrainConfig, model: BaseAlgorithm, env: VecEnv, vec_normalize: VecNormalize,
                raw_env: ConsensusVecEnv) -> dict[str, Any]:
    """:func:`training.imitation.imitate` with the run's settings; prints what the student learned."""
    system = raw_env.config
    backoff = (round(0.2 * system.tau / system.dt) * system.dt if cfg.imitation_backoff is None
               else cfg.imitation_backoff)
    assert cfg.imitate is not None  # called only with a teacher
    stats = imitate(model, env, vec_normalize, raw_env, teacher=cfg.imitate,
                    load=cfg.target_load if cfg.target_load is not None else 0.5, backoff=backoff,
                    steps=cfg.imitation_steps, epochs=cfg.imitation_epochs, batch_size=cfg.batch_size,
                    gamma=cfg.gamma, vf_coef=cfg.vf_coef, seed=cfg.seed)
    print(f"warm start: imitated {cfg.imitate} (load {stats['teacher_load']:.3f}, cost "
          f"{stats['teacher_normalized_cost']:.3f}) on {stats['agent_steps']} agent-steps in {stats['wall_s']:.1f} s;"
          f" agreement {stats['agreement']:.4f}, send rate {stats['student_send_rate']:.4f} vs "
          f"{stats['teacher_send_rate']:.4f}", file=sys.stderr)
    return stats


def _calibrate_final(cfg: TrainConfig, run_dir: Path) -> dict[str, Any]:
    """Calibrate ``final/``'s deterministic decision to the load budget; write ``final/decision.json``."""
    assert cfg.target_load is not None
    # the load is what is needed, not the cost: at most 20 000 steps per evaluation (thousands of starts)
    decision = sb3_run.calibrate_decision(sb3_run.load_run(run_dir, "final"), cfg.target_load,
                                          n_copies=cfg.eval_copies, seed=cfg.seed + 2,
                                          max_steps=min(cfg.eval_max_steps, 20_000))
    files.write_json(run_dir / "final" / sb3_run.DECISION_FILE, decision)
    print(f"decision offset {decision['logit_offset']:.4g}: deterministic load {decision['load']:.4f} "
          f"(target {cfg.target_load:g}, {len(decision['evaluations'])} evaluations)", file=sys.stderr)
    return decision


def _nothing_to_train(cfg: TrainConfig, run_dir: Path, model: BaseAlgorithm, vec_normalize: VecNormalize,
                      progress: dict[str, Any], evaluate_anyway: bool) -> dict[str, Any]:
    """A resumed run whose budget is spent: say so, make sure ``final/`` exists, evaluate only if asked."""
    steps = int(model.num_timesteps)
    print(f"nothing to train: {run_dir} has {steps} agent-steps, --total-timesteps is {cfg.timesteps}; pass "
          "a larger --total-timesteps to train on" + ("" if evaluate_anyway else ", --eval-after to evaluate again"),
          file=sys.stderr)
    final = run_dir / "final"
    if not (is_intact(final) and read_progress(final)["num_timesteps"] == steps):
        save_snapshot(final, model, vec_normalize, progress)
    decision = None
    if cfg.target_load is not None and cfg.calibrate_decision and not (final / "decision.json").exists():
        # the run stopped between its final snapshot and the calibration: calibrate now
        decision = _calibrate_final(cfg, run_dir)
    out: dict[str, Any] = {"num_timesteps": steps, "trained_timesteps": 0, "nothing_to_train": True,
                           "interrupted": False}
    summary_path = run_dir / "summary.json"
    summary: dict[str, Any] = files.read_json(summary_path) if summary_path.exists() else {"num_timesteps": steps}
    if not summary_path.exists() and "wall_s" in progress:
        summary["wall_s_total"] = progress["wall_s"]  # the training's wall time, as its checkpoint recorded it
    if decision is not None:
        summary["decision"] = decision
        files.write_json(summary_path, summary)
    if evaluate_anyway:
        summary["evaluation"] = out["evaluation"] = _evaluate_final(cfg, run_dir)
        files.write_json(summary_path, summary)
    elif not summary_path.exists():
        files.write_json(summary_path, summary)
    return {**out, "exit_status": 0}


def train(cfg: TrainConfig, *, evaluate_if_nothing_trained: bool = False) -> dict[str, Any]:
    """Train (or resume) one run with its algorithm (:data:`TRAINERS`); return its summary (also ``summary.json``).

    :param cfg: the run's config
    :param evaluate_if_nothing_trained: evaluate ``final/`` again when a resumed run has nothing left to train
    :return: the summary, with ``interrupted`` and ``exit_status`` (0, or 128 + the signal's number)
    :raises RunFolderError: see :func:`_prepare_run_dir`
    :raises DamagedFileError: a file of the run folder is damaged (named in the message)
    """
    return TRAINERS[cfg.method](cfg, evaluate_if_nothing_trained)


def check_training_memory(cfg: TrainConfig) -> None:
    """Refuse a run whose arrays cannot fit in the memory available, before the run folder or any array is made
    (:func:`training.memory.check_memory`, a lower bound per copy and agent: the core's arrays on the largest run,
    with ppo's rollout records or SB3's network and rollout buffer).

    :param cfg: the run's config
    :raises ValueError: naming the team size and the copies
    """
    env = cfg.env
    if cfg.method == "search":
        copies = max(cfg.population * cfg.copies_per_candidate, 16 * cfg.copies_per_candidate, cfg.eval_copies)
        check_memory(env.n_agents, copies, tau_steps=env.tau_steps, frame_stack=0, width=0, hidden=0,
                             what="the search's largest run",
                             lower="--n-agents, --population, --copies-per-candidate or --eval-copies")
        return
    if cfg.method == "ppo":  # the core of ppo_copies, and the rollout's 8 float64 arrays per step, copy and agent
        check_memory(env.n_agents, max(cfg.ppo_copies, cfg.eval_copies), tau_steps=env.tau_steps,
                             frame_stack=0, width=0, hidden=0, extra_per_agent=64 * cfg.ppo_steps,
                             what="the training's arrays", lower="--n-agents, --ppo-copies or --ppo-steps")
        return
    width = OBS_DIM * cfg.frame_stack
    check_memory(env.n_agents, cfg.n_copies, tau_steps=env.tau_steps, frame_stack=cfg.frame_stack,
                         width=width, hidden=max(cfg.net_arch), extra_per_agent=4 * cfg.n_steps * (width + 8),
                         what="the training's arrays")


def _write_config(cfg: TrainConfig, run_dir: Path) -> None:
    files.write_json(run_dir / "config.json", {"format": 2, "train": cfg.to_json(), "env": config_kwargs(cfg.env)})


def train_search_run(cfg: TrainConfig, evaluate_if_nothing_trained: bool = False) -> dict[str, Any]:
    """``--algo search``: :func:`training.search.train_search` in the run folder, then the final evaluation.

    :raises BackendUnavailableError: ``--search-backend ray`` and Ray cannot be started or reached (checked before
        anything is computed or written)
    """
    if cfg.search_backend == "ray":
        backends.ensure_ray(cfg.search_ray_address, cfg.search_workers)
    run_dir, _ = open_run_folder(cfg.output_dir, cfg.resume, lambda d: _prepare_run_dir(cfg, d), search_checkpoint)
    return _finish_rule_run(cfg, run_dir, train_search(cfg, run_dir, lambda: _write_config(cfg, run_dir)),
                            evaluate_if_nothing_trained)


def train_batched_ppo_run(cfg: TrainConfig, evaluate_if_nothing_trained: bool = False) -> dict[str, Any]:
    """``--algo ppo``: :func:`training.ppo_run.train_batched_ppo` in the run folder, then the final evaluation."""
    try:
        import tensordict  # noqa: F401
        import torchrl  # noqa: F401
    except ImportError as exc:
        raise BackendUnavailableError(f"--algo ppo needs torchrl and tensordict (pip install -e '.[train]'): {exc}; "
                                      "--algo sb3_ppo trains SB3's PPO without them") from None
    run_dir, checkpoint = open_run_folder(cfg.output_dir, cfg.resume, lambda d: _prepare_run_dir(cfg, d),
                                          ppo_checkpoint)
    summary = train_batched_ppo(cfg, run_dir, checkpoint, lambda: _write_config(cfg, run_dir))
    return _finish_rule_run(cfg, run_dir, summary, evaluate_if_nothing_trained)


def _finish_rule_run(cfg: TrainConfig, run_dir: Path, summary: dict[str, Any],
                     evaluate_if_nothing_trained: bool) -> dict[str, Any]:
    """A trainer whose result is a rule (the search, the batched PPO): ``summary.json``, then the final evaluation
    (a signal during it skips it: exit 128 + the signal's number, ``final/`` complete)."""
    if summary.get("interrupted"):
        return summary
    summary.pop("exit_status", None)
    nothing = bool(summary.get("nothing_to_train"))
    if not nothing:
        files.write_json(run_dir / "summary.json", summary)
    if (cfg.eval_after and not nothing) or (nothing and evaluate_if_nothing_trained):
        with deferred_stop(immediate=True) as stop:
            stop.phase = "the final evaluation"
            try:
                summary["evaluation"] = _evaluate_final(cfg, run_dir)
            except KeyboardInterrupt as exc:
                return {**summary, **interrupted_summary(exc, stop, f"{run_dir / 'final'} is complete, the evaluation "
                                                                    "was skipped (rerun with --resume --eval-after "
                                                                    "to evaluate)")}
        files.write_json(run_dir / "summary.json", summary)
    return {**summary, "exit_status": 0}


def train_sb3(cfg: TrainConfig, evaluate_if_nothing_trained: bool = False) -> dict[str, Any]:
    """PPO or A2C (Stable-Baselines3) on the batched VecEnv; return the summary (also written to ``summary.json``).

    :param cfg: the run's config
    :param evaluate_if_nothing_trained: evaluate ``final/`` again when a resumed run has nothing left to train
        (the command line sets it when ``--eval-after`` is given explicitly)
    :return: the summary: num_timesteps, wall and env times, the env's share, the final evaluation if any;
        ``interrupted`` and ``exit_status`` (0, or 128 + the signal's number after SIGINT/SIGTERM)
    :raises RunFolderError: see :func:`_prepare_run_dir`
    :raises DamagedFileError: a file of the run folder is damaged (named in the message)
    """
    run_dir, checkpoint = open_run_folder(cfg.output_dir, cfg.resume, lambda d: _prepare_run_dir(cfg, d),
                                          latest_checkpoint)
    torch.set_num_threads(cfg.torch_threads)
    algorithms: dict[str, type[BaseAlgorithm]] = {"sb3_ppo": PPO, "a2c": A2C}
    algo_class = algorithms[cfg.method]

    # ---- environment
    raw_env, vec_normalize = make_env(cfg)

    # ---- seeding (the one place): SB3 seeds python/numpy/torch (its action sampling) and calls env.seed,
    # from which the core spawns one stream per copy. A resumed run continues with a seed derived from
    # (seed, num_timesteps), so its new episodes are reproducible and differ from those already seen.
    if checkpoint is None:
        policy_kwargs: dict[str, Any] = {"net_arch": {"pi": list(cfg.net_arch), "vf": list(cfg.net_arch)}}
        policy: Any = "MlpPolicy"
        if cfg.critic == "state":  # the policy network reads the agent's own OBS_DIM features only
            policy, policy_kwargs["actor_dim"] = LocalActorPolicy, OBS_DIM * cfg.frame_stack
        common: dict[str, Any] = dict(learning_rate=cfg.learning_rate, n_steps=cfg.n_steps, gamma=cfg.gamma,
                                      gae_lambda=cfg.gae_lambda, ent_coef=cfg.ent_coef, vf_coef=cfg.vf_coef,
                                      max_grad_norm=cfg.max_grad_norm, policy_kwargs=policy_kwargs,
                                      tensorboard_log=str(run_dir / "tb"), seed=cfg.seed, device="cpu", verbose=0)
        if cfg.method == "sb3_ppo":
            common.update(batch_size=cfg.batch_size, n_epochs=cfg.n_epochs, clip_range=cfg.clip_range)
        timer = VecStepTimer(vec_normalize)
        model = algo_class(policy, timer, **common)
        if cfg.init_transmit_prob is not None:
            _transmit_bias(model, cfg.init_transmit_prob)
        if cfg.imitate is not None:
            warm_start = _warm_start(cfg, model, timer, vec_normalize, raw_env)
            files.write_json(run_dir / "imitation.json", warm_start)
            # the env's share is measured against PPO's learning: the teacher's steps are not part of it
            raw_env.step_seconds = timer.seconds = 0.0
        previous_wall = 0.0
        progress: dict[str, Any] = {"num_timesteps": 0}
    else:
        progress = read_progress(checkpoint)
        check_trust(run_dir, [checkpoint / "model.zip", vec_normalize_path(checkpoint)])  # both may run code
        vec_normalize = load_vec_normalize(checkpoint, vec_normalize.venv)
        timer = VecStepTimer(vec_normalize)
        model = load_model(algo_class, checkpoint / "model.zip", env=timer, device="cpu",
                           tensorboard_log=str(run_dir / "tb"))
        if model.num_timesteps != progress["num_timesteps"]:
            raise DamagedFileError(checkpoint / "progress.json", f"says {progress['num_timesteps']} agent-steps, the "
                                   f"model beside it has {model.num_timesteps}")
        resume_seed = int(np.random.SeedSequence([cfg.seed, model.num_timesteps]).generate_state(1)[0])
        model.set_random_seed(resume_seed)
        previous_wall = float(progress.get("wall_s", 0.0))
        price = unwrap_vec_wrapper(vec_normalize, VecLoadPrice)
        if price is not None:  # the dual variable continues where the checkpoint left it
            price.price = float(progress.get("load_price", cfg.load_price_init))
    # only now that the environment and the model are built: a start that fails leaves no config.json behind, which
    # would make the folder "hold a run" and refuse the next try
    _write_config(cfg, run_dir)

    start_steps = int(model.num_timesteps)
    remaining = max(0, cfg.timesteps - start_steps)
    if remaining == 0:
        return _nothing_to_train(cfg, run_dir, model, vec_normalize, progress, evaluate_if_nothing_trained)

    # ---- learn, with a graceful stop on SIGINT/SIGTERM
    monitor = TrainingMonitor(cfg, run_dir, raw_env, vec_normalize, previous_wall)
    end_steps = planned_timesteps(start_steps, cfg.timesteps, cfg.rollout_timesteps)
    callbacks: list[BaseCallback] = [monitor, TqdmProgress(end_steps)] if cfg.progress_bar else [monitor]

    started = time.perf_counter()
    with stop_on_signal() as monitor.stop:
        model.learn(total_timesteps=remaining, callback=callbacks, reset_num_timesteps=checkpoint is None,
                    tb_log_name="run")
    wall = time.perf_counter() - started
    exit_status = SIGNAL_EXIT_BASE + monitor.stop[0] if monitor.stop else 0

    if monitor.stopped:
        # the weights have learned only from the steps before the interrupted rollout
        model.num_timesteps = monitor.steps_at_rollout_start
        folder = monitor.save(monitor.steps_at_rollout_start)
        return stopped_by_signal(monitor.stop[0], f"checkpoint {folder} at {model.num_timesteps} agent-steps; rerun "
                                 "with --resume to continue", num_timesteps=int(model.num_timesteps),
                                 checkpoint=str(folder))

    # ---- final model, summary, evaluation
    progress = {"num_timesteps": int(model.num_timesteps), "total_timesteps": cfg.timesteps,
                "wall_s": previous_wall + wall}
    if monitor.load_price is not None:
        progress["load_price"] = monitor.load_price.price
    save_snapshot(run_dir / "final", model, vec_normalize, progress)
    latest = latest_checkpoint(run_dir)
    if latest is None or read_progress(latest)["num_timesteps"] != model.num_timesteps:
        # also a checkpoint, so that a later --resume with a larger budget continues from here
        save_checkpoint(run_dir, model, vec_normalize, progress, cfg.keep_checkpoints)
    decision = _calibrate_final(cfg, run_dir) if cfg.target_load is not None and cfg.calibrate_decision else None
    learn_s = monitor.rollout_s + monitor.update_s
    summary: dict[str, Any] = {
        "num_timesteps": int(model.num_timesteps),
        "trained_timesteps": int(model.num_timesteps) - start_steps,
        "wall_s_this_session": wall,
        "wall_s_total": previous_wall + wall,
        "rollout_s": monitor.rollout_s,
        "update_s": monitor.update_s,
        "env_step_s": raw_env.step_seconds,
        "env_share_of_learn": raw_env.step_seconds / learn_s if learn_s else None,
        "env_stack_step_s": timer.seconds,
        "env_stack_share_of_learn": timer.seconds / learn_s if learn_s else None,
        "agent_steps_per_s": (model.num_timesteps - start_steps) / wall if wall else None,
        "torch_threads": cfg.torch_threads,
        "interrupted": bool(monitor.stop),
    }
    if monitor.load_price is not None:
        summary["load_price"] = monitor.load_price.price
    if decision is not None:
        summary["decision"] = decision
    if monitor.stop:
        # the signal came during the last update: training is complete and saved, the evaluation is skipped
        name = signal.Signals(monitor.stop[0]).name
        print(f"{name} during the last update: training finished and was saved; the final evaluation was skipped "
              "(rerun with --resume --eval-after to evaluate)", file=sys.stderr)
        summary["signal"] = name
    elif cfg.eval_after:
        summary["evaluation"] = _evaluate_final(cfg, run_dir)
    files.write_json(run_dir / "summary.json", summary)
    return {**summary, "exit_status": exit_status}


#: The trainer of each ``--algo``.
TRAINERS: dict[str, Callable[[TrainConfig, bool], dict[str, Any]]] = {
    "ppo": train_batched_ppo_run, "sb3_ppo": train_sb3, "a2c": train_sb3, "search": train_search_run}


def run_command(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse the command line and train; usage problems exit with status 2 and a message naming the cause.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the run's summary (see :func:`train`; ``exit_status`` is the command's exit status)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    cli.one_line_warnings(PROG)
    try:
        cfg = parse_config(argv)
        try:
            check_training_memory(cfg)
        except ValueError as exc:
            cli.error(PROG, str(exc))
        # a resumed run with nothing left to train evaluates again only if --eval-after is given explicitly
        summary = train(cfg, evaluate_if_nothing_trained=cfg.eval_after and "eval_after" in cli.given_flags(argv))
    except (RunFolderError, DamagedFileError, FileNotFoundError, BackendUnavailableError, FloatingPointError) as exc:
        cli.error(PROG, str(exc), usage=False)
    print_summary(summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m training.train``).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit status: 0 when complete, 130/143 after SIGINT/SIGTERM (a checkpoint was saved)
    """
    return int(run_command(argv)["exit_status"])


if __name__ == "__main__":
    sys.exit(main())
