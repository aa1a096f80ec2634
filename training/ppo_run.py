"""``training.train --algo ppo``: the batched PPO of :mod:`training.batched_ppo` in a run folder.

A run folder holds ``config.json``, ``checkpoints/ppo/`` (``state.pt``: the rule's parameters, the critic, both
optimisers and the load's price, plain tensors read with ``torch.load(weights_only=True)``; ``progress.json``),
``final/`` (``trigger.json``: the deterministic rule, the relaxation's limit T → 0, or its flat start where that is
not clearly worse, at the backoff window the search's final check picks (:func:`final_check`), calibrated to the load
budget by :func:`training.search.calibrate_rule`; ``progress.json``; ``decision.json``) and ``summary.json`` (with
``final_check``: the rule kept and one record per finalist and window). The finished run is a searched rule's
kind: ``training.evaluate RUN``, ``--compare``, ``training.models export`` and the sweeps
read it as they read a search (:class:`LoadedPPORun`).

SIGINT/SIGTERM during the rollouts finish the rollout and update in progress, save a checkpoint and exit with
128 + the signal's number (``--resume`` continues); during the price's measurement, the final check, the
calibration or the final evaluation they stop at once (those are redone on ``--resume``). A second signal stops at once.
"""

from __future__ import annotations

import math
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import files
from cnet_env.experiments.files import DamagedFileError
from cnet_env.policies.shaped import ShapedThreshold
from training import search_state
from training.batched_ppo import BatchedPPO, LearnerOptions
from training.checkpoints import replaced_folder
from training.search import (
    RULE_FILE,
    LoadedSearchRun,
    calibrate_rule,
    choose_finalist,
    load_search_run,
    measure_steps,
    window_check,
)
from training.train_config import TrainConfig

__all__ = ["CHECKPOINT_DIR", "STATE_FILE", "ppo_checkpoint", "learner_options", "train_batched_ppo",
           "final_check", "LoadedPPORun", "load_ppo_run"]

#: The checkpoint folder of a run (under ``checkpoints/``).
CHECKPOINT_DIR = "ppo"
#: The learner's state in it.
STATE_FILE = "state.pt"


def ppo_checkpoint(run_dir: Path) -> Path | None:
    """The run's complete checkpoint (``checkpoints/ppo/`` with its state and progress), or None."""
    folder = run_dir / "checkpoints" / CHECKPOINT_DIR
    return folder if (folder / STATE_FILE).is_file() and (folder / "progress.json").is_file() else None


def learner_options(cfg: TrainConfig) -> LearnerOptions:
    """The learner's settings from the run's config."""
    return LearnerOptions(copies=cfg.ppo_copies, steps=cfg.ppo_steps, epochs=cfg.ppo_epochs,
                          minibatch=cfg.ppo_minibatch, learning_rate=cfg.ppo_learning_rate,
                          critic_learning_rate=cfg.ppo_critic_learning_rate, gamma=cfg.gamma,
                          gae_lambda=cfg.gae_lambda, clip_range=cfg.clip_range, ent_coef=cfg.ent_coef,
                          max_grad_norm=cfg.max_grad_norm, temperature=cfg.ppo_temperature,
                          final_temperature=cfg.ppo_final_temperature, backoff=cfg.ppo_backoff,
                          price=cfg.ppo_price, price_updates=cfg.ppo_price_updates)


def _save(run_dir: Path, learner: BatchedPPO, progress: dict[str, Any]) -> Path:
    folder = run_dir / "checkpoints" / CHECKPOINT_DIR
    with replaced_folder(folder) as tmp:  # whole or not at all
        torch.save(learner.state_dict(), tmp / STATE_FILE)
        files.write_json(tmp / "progress.json", progress)
    return folder


def _load(checkpoint: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    progress = files.read_json(checkpoint / "progress.json", keys=("num_timesteps", "iterations", "wall_s"))
    try:
        state = torch.load(checkpoint / STATE_FILE, weights_only=True)  # tensors and numbers only: runs no code
    except (OSError, RuntimeError, pickle.UnpicklingError, EOFError, ValueError) as exc:
        raise DamagedFileError(checkpoint / STATE_FILE, f"cannot be read ({exc})") from None
    if not isinstance(state, dict) or int(state.get("iteration", -1)) != progress["iterations"]:
        raise DamagedFileError(checkpoint / STATE_FILE, "does not match the progress.json beside it")
    return state, progress


def train_batched_ppo(cfg: TrainConfig, run_dir: Path, checkpoint: Path | None, write_config: Any) -> dict[str, Any]:
    """Train (or resume) in the prepared ``run_dir``; return the summary (with ``exit_status``).

    :param cfg: the run's config (``method == "ppo"``)
    :param run_dir: the run folder, checked (:func:`training.checkpoints.open_run_folder`)
    :param checkpoint: the checkpoint to resume (None: a new run)
    :param write_config: called once the learner is built (writes ``config.json``)
    """
    with search_state.deferred_stop(immediate=True) as stop:
        try:
            return _train(cfg, run_dir, checkpoint, write_config, stop)
        except KeyboardInterrupt as exc:
            saved = ("the checkpoint is kept; rerun with --resume to continue (what came after it is redone)"
                     if ppo_checkpoint(run_dir) is not None else "nothing was saved; rerun the same command")
            return search_state.interrupted_summary(exc, stop, saved)


def _train(cfg: TrainConfig, run_dir: Path, checkpoint: Path | None, write_config: Any,
           stop: search_state.StopRequests) -> dict[str, Any]:
    started = time.perf_counter()
    torch.set_num_threads(cfg.torch_threads)
    per_iteration = cfg.rollout_timesteps
    total_iterations = max(1, math.ceil(cfg.timesteps / per_iteration))
    state, progress = _load(checkpoint) if checkpoint is not None else (None, None)
    stop.phase = "the price of load" if state is None else "the start"
    learner = BatchedPPO(cfg.env, learner_options(cfg), cfg.target_load, np.random.SeedSequence([cfg.seed, 0]),
                         total_iterations, price=None if state is None else float(state["price"]))
    previous_wall = 0.0
    if state is not None and progress is not None:
        learner.load_state_dict(state)
        learner.restart(np.random.SeedSequence([cfg.seed, 1, learner.iteration]))
        previous_wall = float(progress["wall_s"])
    write_config()
    done = learner.iteration
    if done >= total_iterations and (run_dir / "final" / RULE_FILE).is_file():
        print(f"nothing to train: {run_dir} has {done * per_iteration} agent-steps, --total-timesteps is "
              f"{cfg.timesteps}; pass a larger --total-timesteps to train on", file=sys.stderr)
        return {"algo": "ppo", "num_timesteps": done * per_iteration, "nothing_to_train": True, "interrupted": False,
                "exit_status": 0}
    if state is None:
        source = ("comm_cost" if cfg.target_load is None else "--ppo-price" if cfg.ppo_price is not None else
                  f"−dJ/dload of the start rule near load {cfg.target_load}")
        print(f"price of load {learner.price:.4g} ({source})", file=sys.stderr)

    def progress_now() -> dict[str, Any]:
        return {"num_timesteps": learner.iteration * per_iteration, "iterations": learner.iteration,
                "total_timesteps": cfg.timesteps, "wall_s": previous_wall + time.perf_counter() - started}

    bar = ProgressBar(total_iterations * per_iteration, "ppo", initial=done * per_iteration,
                          disable=not cfg.progress_bar)
    session = time.perf_counter()
    last_saved = learner.iteration
    stats: dict[str, float] = {}
    stop.phase, stop.immediate = "the rollouts", False  # a signal lets the iteration in progress finish
    try:
        while learner.iteration < total_iterations and not stop:
            stats = learner.iterate()
            if not all(math.isfinite(v) for v in learner.vector()):
                raise FloatingPointError(f"the rule's parameters are not finite after iteration {learner.iteration}")
            bar.update(per_iteration, f"J {stats['cost']:.3f} load {stats['load']:.3f} T {stats['temperature']:.3g}")
            if cfg.checkpoint_every and (learner.iteration - last_saved) * per_iteration >= cfg.checkpoint_every:
                _save(run_dir, learner, progress_now())
                last_saved = learner.iteration
    finally:
        bar.close()
    learn_s = time.perf_counter() - session
    trained = (learner.iteration - done) * per_iteration
    stop.immediate = True
    if stop:
        folder = _save(run_dir, learner, progress_now())
        return search_state.stopped_by_signal(
            stop[0], f"checkpoint {folder} at {learner.iteration * per_iteration} agent-steps; rerun with --resume to "
            "continue", num_timesteps=learner.iteration * per_iteration, checkpoint=str(folder))
    if learner.iteration != last_saved or ppo_checkpoint(run_dir) is None:
        _save(run_dir, learner, progress_now())  # so that a larger --total-timesteps continues from here

    # ---- the deployed rule: the relaxation's limit T → 0, at the backoff window that costs least, calibrated to the
    # budget
    vector, backoff, checks = learner.vector(), cfg.ppo_backoff, None
    trained_log_delta = float(vector[0])
    if cfg.target_load is not None and cfg.ppo_backoff_check:
        stop.phase = "the final check"
        backoff, vector, checks = final_check(cfg, learner)
    stop.phase = "the calibration"
    decision = None
    if cfg.target_load is not None and cfg.calibrate_decision:
        # a tolerance of 1 % of the budget, at most the search's 0.005: at L = 0.2 the price of load is 5-12, so
        # 0.005 of load is worth 3 standard errors of J there
        vector, decision = calibrate_rule(cfg.env, vector, backoff, cfg.target_load, knots_tau=learner.knots,
                                          seed=cfg.seed, n_copies=cfg.eval_copies,
                                          max_steps=min(cfg.eval_max_steps, 20_000),
                                          tolerance=min(0.005, 0.01 * cfg.target_load))
    rule = ShapedThreshold.from_vector(vector, backoff, learner.knots)
    stop.phase = "the writing of final/"
    final_progress = progress_now()
    with replaced_folder(run_dir / "final") as folder:
        files.write_json(folder / RULE_FILE, rule.to_json())
        files.write_json(folder / "progress.json", final_progress)
        if decision is not None:
            files.write_json(folder / "decision.json", decision)
    summary: dict[str, Any] = {
        "algo": "ppo",
        "num_timesteps": learner.iteration * per_iteration,
        "trained_timesteps": trained,
        "iterations": learner.iteration,
        "wall_s_this_session": time.perf_counter() - started,
        "wall_s_total": final_progress["wall_s"],
        "learn_s": learn_s,
        "agent_steps_per_s": trained / learn_s if learn_s > 0 and trained else None,
        "load_price": learner.price,
        "temperature": learner.policy.temperature,
        "last_iteration": stats,
        "trained_log_delta": trained_log_delta,
        "trained_vector": learner.vector().tolist(),  # before the final check (which may keep the start instead)
        "backoff": backoff,
        "interrupted": False,
    }
    if checks is not None:
        summary["final_check"] = checks
    if decision is not None:
        summary["decision"] = decision
        print(f"calibrated: load {decision['load']:.4f} (target {cfg.target_load:g}, "
              f"{len(decision['evaluations'])} evaluations)" if decision["calibrated"] else
              f"warning: not calibrated: the calibration ended at load {decision['load']:.4f} "
              f"(target {cfg.target_load:g})", file=sys.stderr)
    return summary


def final_check(cfg: TrainConfig, learner: BatchedPPO) -> tuple[float, np.ndarray, dict[str, Any]]:
    """The search's final check on the trained rule and its start (:func:`training.search.window_check` and
    :func:`training.search.choose_finalist`): both are scored at every backoff window of the references and at
    ``ppo_backoff``, calibrated to the budget, with one seed (common random numbers), J moved to the budget at the
    learner's price of load, each at its best window; the flat start there is tuned ET-CS, and it is kept unless the
    trained rule is lower by :data:`training.search.FINAL_CHECK_Z` standard errors of the paired difference, so a
    run that the noise led astray ends at tuned ET-CS, not above it. On 8 × ``copies_per_candidate`` copies, as
    the search's check (with 4 ×, the trained rule lost to the start at N = 12, L = 0.6 by 1.96 paired standard
    errors of a difference that was in its favour).

    :return: ``(the window, the kept rule with the log Δ calibrated there, the record: kept, the paired
        difference's standard error, one row per finalist and window)``
    """
    assert cfg.target_load is not None
    distribution = {"shards": cfg.shards, "backend": cfg.search_backend, "workers": cfg.search_workers,
                    "ray_address": cfg.search_ray_address}
    finalists = np.stack([learner.vector(), learner.start])
    checks = window_check(cfg.env, finalists, cfg.ppo_backoff, budget=cfg.target_load,
                          slope=-learner.price, penalty=cfg.search_penalty, distribution=distribution,
                          copies=8 * cfg.copies_per_candidate, warmup_steps=cfg.search_warmup_steps,
                          measure_steps=measure_steps(cfg), seed=np.random.SeedSequence([cfg.seed, 4]),
                          knots_tau=learner.knots)
    chosen, best, paired, fitness, stderr = choose_finalist(checks, -learner.price, cfg.target_load)
    names = ("trained", "start")
    rows = [{"which": which, "backoff": window, "cost": float(result.cost[k]), "stderr": float(result.stderr[k]),
             "load": float(result.load[k]), "log_delta": float(result.log_delta[k]), "fitness": float(fit[k])}
            for window, result, fit in checks for k, which in enumerate(names)]
    vector = finalists[chosen].copy()
    vector[0] = paired.log_delta[chosen]
    window = checks[best[chosen]][0]
    print(f"final check: trained {fitness[0]:.4f} (window {checks[best[0]][0]:g}), start (flat: tuned ET-CS) "
          f"{fitness[1]:.4f} (window {checks[best[1]][0]:g}) (J moved to the budget; paired difference "
          f"{fitness[0] - fitness[1]:+.4f} ± {stderr:.4f}): keeping the {names[chosen]} rule at window {window:g}",
          file=sys.stderr)
    return window, vector, {"kept": names[chosen], "difference_stderr": stderr, "records": rows}


@dataclass
class LoadedPPORun(LoadedSearchRun):
    """A finished ``--algo ppo`` run read back (a :class:`training.trained_run.TrainedRun`): the deterministic rule of
    ``final/trigger.json``, read as a search's is."""

    trainer: ClassVar[str] = "ppo"
    progress_keys: ClassVar[tuple[str, ...]] = ("num_timesteps", "iterations")

    @property
    def iteration(self) -> int | None:
        """Rollouts (PPO iterations) trained."""
        return int(self.progress["iterations"])


def load_ppo_run(run_dir: str | Path, which: str = "final") -> LoadedPPORun:
    """Read a finished ``--algo ppo`` run: :func:`training.search.load_search_run` as :class:`LoadedPPORun`."""
    return load_search_run(run_dir, which, LoadedPPORun)  # type: ignore[return-value]
