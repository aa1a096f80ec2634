"""Train one shared triggering policy with RLlib's PPO (new API stack), multi-agent, on one machine or a cluster.

Every agent maps to ONE RLModule (``"shared"``), with the SB3 path's feature map, shared observation statistics
(:class:`SharedObsFilter`), networks, PPO settings and a fixed reward scale: the table of docs/distributed.md
("Training with RLlib"), which also gives the usage, the run folder and the exit statuses. ``--env-runner
batched`` (default) steps one :class:`BatchedConsensusEnv` over one core; ``pettingzoo`` is RLlib's PettingZoo
route through the adapter :class:`CnetParallelPettingZooEnv` (what it fixes: docs/distributed.md).

This module holds the algorithm, checkpoints, the training loop and the command line, and re-exports the names of
:mod:`training.rllib_config` (config, run folder), :mod:`training.rllib_env` (what RLlib sees) and
:mod:`training.rllib_scorer` (the trained module as a batched policy).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, config_kwargs
from cnet_env.experiments.files import DamagedFileError
from training.checkpoints import (
    RunFolderError,
    check_resumed_config,
    check_trust,
    open_run_folder,
    parse_resumable,
    print_summary,
    remove_run,
    run_artefacts,
)
from training.evaluate import evaluate_run
from training.rllib_config import (
    ENV_NAME,
    FILTER_CLIP,
    MARKER,
    MODULE_ID,
    RESUMABLE_FIELDS,
    RUN_ARTEFACTS,
    RLlibConfig,
    checkpoint_name,
    latest_checkpoint,
    read_run_config,
)
from training.rllib_env import (
    SharedObsFilter,
    SystemMetrics,
    TriggerPPOModule,
    filter_statistics,
    make_env,
)
from training.rllib_runner import BatchedEnvRunner
from training.search_state import SIGNAL_EXIT_BASE, stop_on_signal, stopped_by_signal

PROG = "python -m training.rllib"


# ======================================================================================== the algorithm
def algorithm_config(cfg: RLlibConfig, seed: int) -> Any:
    """RLlib's ``PPOConfig`` for ``cfg`` (new API stack), seeded with ``seed``.

    :param cfg: the run's config
    :param seed: RLlib's seed (the run's, or a resumed session's derived one)
    :return: the PPOConfig
    """
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.multi_rl_module import MultiRLModuleSpec
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec

    env_kwargs = config_kwargs(cfg.env, exclude=tuple(HIDDEN_CONFIG_FIELDS))
    batched = cfg.env_runner == "batched"
    env_config = {"env": env_kwargs, "env_runner": cfg.env_runner, "n_copies": cfg.n_copies, "seed": seed,
                  "reward_scale": cfg.effective_reward_scale()}
    # counted in agent-steps (as SB3's timesteps): each runner samples n_steps steps of its n_copies copies, in one
    # sample() call (RLlib's fragment length is per env, in agent-steps: n_steps·R·N for the batched env, n_steps·N
    # for each single-copy env)
    fragment = cfg.n_steps * cfg.env.n_agents * (cfg.n_copies if batched else 1)

    def env_to_module(env: Any = None, spaces: Any = None, device: Any = None) -> list[Any]:
        if not cfg.norm_obs and cfg.features == "raw":
            return []
        return [SharedObsFilter(features=cfg.features, env=env_kwargs, time_cap=cfg.time_cap,
                                de_mean_to_zero=cfg.norm_obs, de_std_to_one=cfg.norm_obs,
                                clip_by_value=FILTER_CLIP if cfg.norm_obs else None)]

    model_config = {"fcnet_hiddens": list(cfg.net_arch), "fcnet_activation": "tanh", "head_fcnet_hiddens": [],
                    "vf_share_layers": False, "init_transmit_prob": cfg.init_transmit_prob}
    return (
        PPOConfig()
        # RLlib's env checker resets every env with seed 42 and takes a random step before sampling: the envs are
        # tested here (tests/training/test_ray_rllib.py), and the seeds are the run's
        .environment(ENV_NAME, env_config=env_config, disable_env_checking=True)
        .framework("torch")
        .env_runners(num_env_runners=cfg.num_env_runners, num_envs_per_env_runner=1 if batched else cfg.n_copies,
                     rollout_fragment_length=fragment, env_to_module_connector=env_to_module,
                     num_cpus_per_env_runner=1, env_runner_cls=_env_runner_class(batched))
        .learners(num_learners=0)
        .multi_agent(policies={MODULE_ID}, policy_mapping_fn=_to_shared_module, count_steps_by="agent_steps")
        .rl_module(rl_module_spec=MultiRLModuleSpec(rl_module_specs={
            MODULE_ID: RLModuleSpec(module_class=TriggerPPOModule, model_config=model_config)}))
        .training(lr=cfg.learning_rate, gamma=cfg.gamma, lambda_=cfg.gae_lambda, clip_param=cfg.clip_range,
                  entropy_coeff=cfg.ent_coef, vf_loss_coeff=cfg.vf_coef, grad_clip=cfg.max_grad_norm,
                  grad_clip_by="global_norm", use_kl_loss=False, kl_coeff=0.0, vf_clip_param=float("inf"),
                  train_batch_size_per_learner=cfg.agent_steps_per_iteration,
                  minibatch_size=min(cfg.minibatch_size, cfg.agent_steps_per_iteration),
                  num_epochs=cfg.num_epochs)
        .callbacks(SystemMetrics)
        .reporting(metrics_num_episodes_for_smoothing=1)
        .debugging(seed=seed, log_level="ERROR")
    )


def _env_runner_class(batched: bool) -> Any:
    """:class:`training.rllib_runner.BatchedEnvRunner` for the batched env (its sampling loop runs on arrays),
    RLlib's default runner otherwise (``None``)."""
    return BatchedEnvRunner if batched else None


def _to_shared_module(agent_id: Any, episode: Any = None, **kwargs: Any) -> str:
    """Every agent plays the one shared module (parameter sharing)."""
    return MODULE_ID


def register_consensus_env() -> None:
    from ray.tune.registry import register_env

    register_env(ENV_NAME, make_env)


def ensure_ray(cfg: RLlibConfig) -> None:
    """Start a local Ray (``num_env_runners + 1`` CPUs) or join ``cfg.ray_address`` (see
    :func:`cnet_env.experiments.backends.ensure_ray`)."""
    backends.ensure_ray(cfg.ray_address, cfg.num_env_runners + 1)


# ======================================================================================== checkpoints
def _save(algo: Any, folder: Path, meta: dict[str, Any]) -> Path:
    """Write RLlib's checkpoint and ``cnet.json`` into a temporary sibling, then rename it to ``folder``."""
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = folder.with_name(f".tmp-{folder.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    algo.save_to_path(str(tmp.resolve()))
    files.write_json(tmp / "cnet.json", meta)
    if folder.exists():
        shutil.rmtree(folder)
    os.replace(tmp, folder)
    return folder


def save_checkpoint(algo: Any, run_dir: Path, meta: dict[str, Any], keep: int) -> Path:
    """Save a checkpoint, point ``checkpoints/latest.json`` at it, keep the newest ``keep``.

    :param algo: the algorithm
    :param run_dir: the run folder
    :param meta: ``cnet.json``'s content (``iteration`` among it)
    :param keep: how many checkpoints to keep
    :return: the checkpoint folder
    """
    root = run_dir / "checkpoints"
    folder = _save(algo, root / checkpoint_name(meta["iteration"]), meta)
    files.write_json(root / "latest.json", {"checkpoint": folder.name, **meta})
    for old in sorted(p for p in root.glob("iter_*") if p.is_dir())[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    return folder


def _prepare_run_dir(cfg: RLlibConfig, run_dir: Path) -> None:
    """Check the folder against the request; clear it for --overwrite; check a resumed config's fixed fields."""
    if cfg.resume:
        check_resumed_config(cfg, read_run_config(run_dir), RESUMABLE_FIELDS, run_dir / MARKER)
        return
    present = run_artefacts(run_dir, RUN_ARTEFACTS)
    if present and not cfg.overwrite:
        raise RunFolderError(f"{run_dir} already holds a run ({', '.join(present)}); pass --resume to continue it, "
                             "--overwrite to replace it, or choose another --output-dir")
    remove_run(run_dir, RUN_ARTEFACTS)


# ======================================================================================== training
def _iteration_line(result: dict[str, Any], iteration: int, agent_steps: int, wall: float) -> dict[str, Any]:
    runners = result.get("env_runners", {})
    learner = result.get("learners", {}).get(MODULE_ID, {})
    return files.jsonable({
        "iteration": iteration,
        "agent_steps": agent_steps,
        "wall_s": wall,
        "normalized_cost": runners.get("cnet_normalized_cost"),
        "load": runners.get("cnet_load"),
        "policy_loss": learner.get("policy_loss"),
        "vf_loss": learner.get("vf_loss"),
        "entropy": learner.get("entropy"),
        "env_steps_sampled": runners.get("num_env_steps_sampled"),
    })


def sampled_agent_steps(result: dict[str, Any], cfg: RLlibConfig) -> int:
    """Agent-steps sampled in an iteration: RLlib's env steps times the agents one env step moves (R·N for the
    batched env, N for a single-copy PettingZoo env)."""
    env_steps = result.get("env_runners", {}).get("num_env_steps_sampled")
    if env_steps is None:
        return cfg.agent_steps_per_iteration
    per_step = cfg.env.n_agents * (cfg.n_copies if cfg.env_runner == "batched" else 1)
    return int(env_steps) * per_step


def train(cfg: RLlibConfig) -> dict[str, Any]:
    """Train (or resume) one run; return its summary (also written to ``summary.json``).

    :param cfg: the run's config
    :return: the summary (``exit_status`` 0, or 128 + the signal's number after SIGINT/SIGTERM)
    :raises RunFolderError: the folder does not fit the request
    """
    import torch

    run_dir, checkpoint = open_run_folder(cfg.output_dir, cfg.resume, lambda d: _prepare_run_dir(cfg, d),
                                          latest_checkpoint)
    meta: dict[str, Any] = files.read_json(checkpoint / "cnet.json") if checkpoint else {}
    start_iteration = int(meta.get("iteration", 0))
    agent_steps = start_agent_steps = int(meta.get("agent_steps", 0))
    previous_wall = float(meta.get("wall_s", 0.0))

    def write_config() -> None:
        files.write_json(run_dir / MARKER, {"format": 1, "trainer": "rllib", "rllib": cfg.to_json(),
                                          "env": config_kwargs(cfg.env)})

    if start_iteration >= cfg.iterations:
        write_config()
        print(f"nothing to train: {run_dir} has {start_iteration} iterations, --iterations is {cfg.iterations}",
              file=sys.stderr)
        return {"iterations": start_iteration, "agent_steps": agent_steps, "nothing_to_train": True,
                "exit_status": 0}

    torch.set_num_threads(cfg.torch_threads)
    ensure_ray(cfg)
    register_consensus_env()
    # a resumed session samples new episodes: its seed is derived from (seed, iteration), as training.train does
    seed = cfg.seed if checkpoint is None else int(
        np.random.SeedSequence([cfg.seed, start_iteration]).generate_state(1)[0] % (2**31))
    algo = algorithm_config(cfg, seed).build_algo()
    if checkpoint is not None:
        # RLlib's checkpoints are pickles: the same trust check as SB3's --resume (one warning per process)
        check_trust(run_dir, sorted(path for path in checkpoint.rglob("*") if path.is_file()))
        algo.restore_from_path(str(checkpoint.resolve()))
    # only now that Ray answered and the algorithm is built: a start that fails leaves no config.json behind, which
    # would make the folder "hold a run" and refuse the next try
    write_config()

    bar = ProgressBar(cfg.iterations, "rllib", unit="it", initial=start_iteration, disable=not cfg.progress_bar)
    started = time.perf_counter()
    iteration = start_iteration
    sample_s = learn_s = 0.0
    last: dict[str, Any] = {}

    def snapshot_meta() -> dict[str, Any]:
        return {"iteration": iteration, "agent_steps": agent_steps, "wall_s": previous_wall + time.perf_counter()
                - started, "seed": cfg.seed, "session_seed": seed, "obs_filter": filter_statistics(algo)}

    try:
        with stop_on_signal() as stop:
            with open(run_dir / "progress.jsonl", "a", encoding="utf-8") as log:
                while iteration < cfg.iterations and not stop:
                    result = algo.train()
                    iteration += 1
                    agent_steps += sampled_agent_steps(result, cfg)
                    timers = result.get("timers", {})
                    sample_s += float(timers.get("env_runner_sampling_timer", 0.0) or 0.0)
                    learn_s += float(timers.get("learner_update_timer", 0.0) or 0.0)
                    last = _iteration_line(result, iteration, agent_steps,
                                           previous_wall + time.perf_counter() - started)
                    log.write(json.dumps(last, allow_nan=False) + "\n")
                    log.flush()
                    bar.update(1, f"cost={last['normalized_cost']}, load={last['load']}")
                    if cfg.checkpoint_every and iteration % cfg.checkpoint_every == 0 and iteration < cfg.iterations:
                        save_checkpoint(algo, run_dir, snapshot_meta(), cfg.keep_checkpoints)
            bar.close()
            if stop:
                folder = save_checkpoint(algo, run_dir, snapshot_meta(), cfg.keep_checkpoints)
                return stopped_by_signal(stop[0], f"checkpoint {folder} after {iteration} iterations; rerun with "
                                         "--resume to continue", iterations=iteration, checkpoint=str(folder))
            meta = snapshot_meta()
            _save(algo, run_dir / "final", meta)
            latest = latest_checkpoint(run_dir)
            if latest is None or files.read_json(latest / "cnet.json")["iteration"] != iteration:
                save_checkpoint(algo, run_dir, meta, cfg.keep_checkpoints)
    finally:
        algo.stop()
    wall = time.perf_counter() - started
    summary: dict[str, Any] = {
        "trainer": "rllib",
        "iterations": iteration,
        "trained_iterations": iteration - start_iteration,
        "agent_steps": agent_steps,
        "num_timesteps": agent_steps,
        "wall_s_this_session": wall,
        "wall_s_total": previous_wall + wall,
        "sample_s": sample_s,
        "learn_s": learn_s,
        "agent_steps_per_s": (agent_steps - start_agent_steps) / wall if wall else None,
        "env_runner": cfg.env_runner,
        "last_iteration": last,
    }
    if cfg.eval_after:
        with ProgressBar(cfg.eval_max_steps, "final evaluation", disable=not cfg.progress_bar) as bar_:
            record = evaluate_run(run_dir, "final", n_copies=cfg.eval_copies, rel_stderr=cfg.eval_rel_stderr,
                                  seed=cfg.seed + 1, max_steps=cfg.eval_max_steps, progress=bar_)
        cli.warn_if_imprecise(PROG, f"final evaluation of {run_dir}", record["normalized_cost"], record["stderr"],
                              cfg.eval_rel_stderr)
        files.write_json(run_dir / "final" / "evaluation.json", record)
        summary["evaluation"] = record
    files.write_json(run_dir / "summary.json", summary)
    return {**summary, "exit_status": 0}


# ======================================================================================== command line
def parse_config(argv: list[str] | None = None) -> RLlibConfig:
    """Parse the command line; with ``--resume``, the saved config's values are the defaults.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the config
    """
    return parse_resumable(RLlibConfig, argv, PROG, __doc__.split("\n\n")[0], read_run_config)


def run_command(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse the command line and run the RLlib training (usage problems: status 2, a message naming the cause).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the summary (``exit_status`` is the command's exit status)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    cli.one_line_warnings(PROG)

    try:
        cfg = parse_config(argv)
        summary = train(cfg)
    except (RunFolderError, DamagedFileError, FileNotFoundError, backends.BackendUnavailableError) as exc:
        cli.error(PROG, str(exc), usage=False)
    except KeyboardInterrupt:
        # SIGINT outside the training loop (Ray's start, building the algorithm, the final evaluation): leave Ray
        # (a process still connected exits with status 1), then the status of an interrupted run
        backends.leave_ray()
        print(f"{PROG}: interrupted by SIGINT outside an iteration (the checkpoints saved so far are kept; --resume "
              "continues from the latest)", file=sys.stderr)
        return {"interrupted": True, "signal": "SIGINT", "exit_status": SIGNAL_EXIT_BASE + int(signal.SIGINT)}
    print_summary(summary, omit=("last_iteration",))
    return summary


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m training.rllib``): 0 when the iterations are done, 2 for a usage or
    run-folder problem, 128 + the signal's number after SIGINT/SIGTERM (the checkpoint is saved first)."""
    summary = run_command(argv)
    return int(summary["exit_status"])


if __name__ == "__main__":
    sys.exit(main())
