"""Train BenchMARL's MAPPO or IPPO on a cnet_env task, through the batched TorchRL env.

The task is :class:`cnet_env.envs.benchmarl_task.CnetTask` (one :class:`~cnet_env.envs.torchrl_env.ConsensusTorchRLEnv`
of ``--n-copies`` copies, no per-copy loop), the experiment BenchMARL's own ``Experiment`` with its yaml defaults
(``benchmarl/conf``) except the options below. At the end the run folder holds ``config.json`` and ``final/``
(the shared actor's layers, ``policy.npz``, and ``progress.json``), which ``python -m training.evaluate RUN``
scores with the package's evaluation (:mod:`training.benchmarl_scorer`), ``--compare`` beside the references;
BenchMARL's own experiment folder (its CSV logs) is under ``RUN/benchmarl/``.

Usage (``pip install torch==2.13.0 && pip install -e ".[benchmarl]"``; docs/torchrl.md)::

    python -m training.benchmarl --algorithm mappo --n-agents 6 --mac aloha --target-load 0.6 --output-dir R
    python -m training.evaluate R --compare --json - --seed 2027

A budget ``--target-load`` charges every start a price that moves by dual ascent after each batch
(:class:`~cnet_env.envs.benchmarl_task.LoadPrice`); without one, ``--comm-cost`` is a fixed price λ.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np

from cnet_env.experiments import cli, files
from cnet_env.experiments.cli import config_kwargs
from cnet_env.sim.config import ConsensusConfig
from training.benchmarl_scorer import POLICY_FILE, PROGRESS_FILE, save_layers

PROG = "python -m training.benchmarl"
BENCHMARL_MISSING = ("BenchMARL is not installed: pip install torch==2.13.0 && pip install -e \".[benchmarl]\" "
                     "(docs/torchrl.md)")


@dataclasses.dataclass
class BenchmarlArgs:
    """Train BenchMARL's MAPPO or IPPO on a cnet_env task (through cnet_env.envs.torchrl_env.ConsensusTorchRLEnv)."""

    output_dir: str
    """Run folder (created; it must not hold a run already)."""
    algorithm: Literal["mappo", "ippo"] = "mappo"
    """BenchMARL algorithm: MAPPO (critic on every agent's observation) or IPPO (critic on the agent's own)."""
    n_agents: int = 6
    """N."""
    mac: str = "aloha"
    """The channel (cnet_env.MAC_NAMES)."""
    tau: float = 0.1
    """Transmission delay τ."""
    dt: float = 0.01
    """Time step."""
    max_cycles: int = 2000
    """Steps per episode."""
    comm_cost: float = 0.0
    """Fixed price λ per transmission start in the reward (without --target-load)."""
    target_load: float | None = None
    """Load budget L in (0, 1]: the price per start is learned by dual ascent instead."""
    load_price_lr: float = 20.0
    """Dual step of the price per unit of load error per million agent-steps."""
    frames: int = 1_280_000
    """Training budget in BenchMARL frames (one frame: one step of one copy, i.e. N agent-steps)."""
    n_copies: int = 64
    """Copies of the batched env (BenchMARL's on_policy_n_envs_per_worker)."""
    frames_per_batch: int = 6400
    """Frames per iteration (on_policy_collected_frames_per_batch)."""
    minibatch_iters: int = 10
    """Minibatches per iteration (on_policy_n_minibatch_iters)."""
    minibatch_size: int = 1600
    """Frames per minibatch (on_policy_minibatch_size)."""
    lr: float = 3e-4
    """Adam's learning rate (BenchMARL's yaml default is 5e-5)."""
    num_cells: tuple[int, ...] = (64, 64)
    """Hidden layers of the actor and of the critic."""
    init_transmit_prob: float = 0.01
    """The initial actor's probability of transmitting (the last layer's bias): an actor that starts at 1/2
    floods the channel at every step."""
    seed: int = 0
    """BenchMARL's seed (and the env's)."""
    torch_threads: int = 1
    """torch.set_num_threads."""


def _run_dir(args: BenchmarlArgs) -> Path:
    path = cli.output_folder(PROG, "--output-dir", args.output_dir)
    if (path / "config.json").exists():
        cli.error(PROG, f"--output-dir {path}: holds a run already (config.json); choose another folder",
                  usage=False)
    return path


def check_args(args: BenchmarlArgs) -> ConsensusConfig:
    """Refuse bad options before any work (a one-line usage error); return the system."""
    cli.check_option(PROG, "--frames", args.frames, low=1, integer=True)
    cli.check_option(PROG, "--n-copies", args.n_copies, low=1, integer=True)
    cli.check_option(PROG, "--frames-per-batch", args.frames_per_batch, low=args.n_copies, integer=True)
    cli.check_option(PROG, "--minibatch-iters", args.minibatch_iters, low=1, integer=True)
    cli.check_option(PROG, "--minibatch-size", args.minibatch_size, low=1, high=args.frames_per_batch,
                     integer=True)
    cli.check_option(PROG, "--lr", args.lr, low=0.0, low_open=True)
    cli.check_option(PROG, "--init-transmit-prob", args.init_transmit_prob, low=0.0, high=1.0, low_open=True)
    cli.check_option(PROG, "--seed", args.seed, low=0, integer=True)
    cli.check_option(PROG, "--torch-threads", args.torch_threads, low=1, integer=True)
    if args.init_transmit_prob >= 1.0:
        cli.error(PROG, f"--init-transmit-prob must be < 1, got {args.init_transmit_prob}")
    if not args.num_cells or any(cells < 1 for cells in args.num_cells):
        cli.error(PROG, f"--num-cells must be one or more positive integers, got {args.num_cells}")
    if args.frames_per_batch % args.n_copies:
        cli.error(PROG, f"--frames-per-batch must be a multiple of --n-copies {args.n_copies}, got "
                        f"{args.frames_per_batch}")
    try:
        from cnet_env.envs.benchmarl_task import split_config

        system, _ = split_config(task_config(args))
    except (TypeError, ValueError) as exc:
        cli.error(PROG, str(exc))
    except ImportError:
        cli.error(PROG, BENCHMARL_MISSING, usage=False)
    return system


def task_config(args: BenchmarlArgs) -> dict[str, Any]:
    """The task's config dict (:class:`~cnet_env.envs.benchmarl_task.CnetTaskClass`)."""
    config: dict[str, Any] = {"n_agents": args.n_agents, "mac": args.mac, "tau": args.tau, "dt": args.dt,
                              "max_cycles": args.max_cycles, "comm_cost": args.comm_cost}
    if args.target_load is not None:
        config.update(target_load=args.target_load, load_price_lr=args.load_price_lr)
    return config


def actor_layers(experiment: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """The shared actor's linear layers (weight, bias), first to last, from BenchMARL's ``Mlp`` policy model
    (a torchrl ``MultiAgentMLP`` with shared parameters: one set of ``params.<i>.weight/bias``)."""
    mlp = experiment.policy[0].module[0].mlp
    if not getattr(mlp, "share_params", False):
        raise RuntimeError("the actor does not share its parameters across agents (share_policy_params)")
    state = mlp.state_dict()
    indices = sorted(int(key.split(".")[1]) for key in state if key.startswith("params.") and key.endswith(".weight"))
    return [(state[f"params.{i}.weight"].detach().cpu().numpy().copy(),
             state[f"params.{i}.bias"].detach().cpu().numpy().copy()) for i in indices]


def build_experiment(args: BenchmarlArgs, run_dir: Path, system: ConsensusConfig) -> tuple[Any, Any]:
    """BenchMARL's ``Experiment`` for the options (its yaml defaults, the options' overrides) and its
    :class:`~cnet_env.envs.benchmarl_task.TaskCallback`; BenchMARL's folder is ``run_dir/benchmarl``.

    :return: ``(experiment, callback)``
    """
    import torch
    from benchmarl.algorithms import IppoConfig, MappoConfig
    from benchmarl.experiment import Experiment, ExperimentConfig
    from benchmarl.models.mlp import MlpConfig

    from cnet_env.envs.benchmarl_task import TaskCallback, consensus_task

    torch.set_num_threads(args.torch_threads)
    task = consensus_task(task_config(args))
    config = ExperimentConfig.get_from_yaml()
    overrides = {"max_n_frames": args.frames, "on_policy_collected_frames_per_batch": args.frames_per_batch,
                 "on_policy_n_envs_per_worker": args.n_copies, "on_policy_n_minibatch_iters": args.minibatch_iters,
                 "on_policy_minibatch_size": args.minibatch_size, "lr": args.lr, "loggers": ["csv"],
                 "evaluation": False, "render": False, "create_json": False, "checkpoint_at_end": False,
                 "checkpoint_interval": 0, "save_folder": str(run_dir / "benchmarl")}
    for key, value in overrides.items():
        setattr(config, key, value)
    (run_dir / "benchmarl").mkdir(exist_ok=True)
    algorithm = (MappoConfig if args.algorithm == "mappo" else IppoConfig).get_from_yaml()
    model = MlpConfig.get_from_yaml()
    model.num_cells = list(args.num_cells)
    critic = MlpConfig.get_from_yaml()
    critic.num_cells = list(args.num_cells)
    callback = TaskCallback(system, args.init_transmit_prob)
    experiment = Experiment(task=task, algorithm_config=algorithm, model_config=model, critic_model_config=critic,
                            seed=args.seed, config=config, callbacks=[callback])
    return experiment, callback


def activation_name(experiment: Any) -> str:
    """The actor's activation as ``torch.nn.<Name>`` (:data:`training.benchmarl_scorer.ACTIVATIONS`)."""
    return f"torch.nn.{experiment.model_config.activation_class.__name__}"


def train(args: BenchmarlArgs, run_dir: Path, system: ConsensusConfig) -> dict[str, Any]:
    """Run the BenchMARL experiment and write the run folder; return the summary."""
    import benchmarl
    import torch
    import torchrl

    started = time.perf_counter()
    experiment, callback = build_experiment(args, run_dir, system)
    experiment.run()
    wall = time.perf_counter() - started
    final = run_dir / "final"
    final.mkdir(exist_ok=True)
    save_layers(final / POLICY_FILE, actor_layers(experiment))
    frames = int(experiment.total_frames)
    progress: dict[str, Any] = {"frames": frames, "agent_steps": frames * system.n_agents,
                                "iterations": int(experiment.n_iters_performed), "wall_s": wall,
                                "history": callback.history}
    files.write_json(final / PROGRESS_FILE, files.jsonable(progress))
    record = {"format": 1, "env": config_kwargs(system),
              "benchmarl": {"algorithm": args.algorithm, "activation": activation_name(experiment),
                            "target_load": args.target_load, "options": dataclasses.asdict(args),
                            "versions": {"benchmarl": benchmarl.__version__, "torchrl": torchrl.__version__,
                                         "torch": torch.__version__}}}
    files.write_json(run_dir / "config.json", files.jsonable(record))
    last = callback.history[-1] if callback.history else {}
    return {"run_dir": str(run_dir), "algorithm": args.algorithm, "frames": progress["frames"],
            "agent_steps": progress["agent_steps"], "iterations": progress["iterations"], "wall_s": round(wall, 1),
            "agent_steps_per_s": round(progress["agent_steps"] / wall), "last_batch_load": last.get("load"),
            "price": last.get("price")}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.benchmarl ...``; module docstring)."""
    args = cli.parse(BenchmarlArgs, argv, prog=PROG)
    cli.one_line_warnings(PROG)
    system = check_args(args)
    run_dir = _run_dir(args)
    summary = train(args, run_dir, system)
    print(files.dumps(summary))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
