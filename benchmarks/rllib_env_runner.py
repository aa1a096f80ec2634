"""Sampling throughput of RLlib's env runner on this package: the batched core against single-copy PettingZoo envs.

The three ways (:data:`MODES`) to feed RLlib's ``MultiAgentEnvRunner`` (one local runner, PPO's default module)
with R copies × N agents: RLlib's own ``ParallelPettingZooEnv`` over R single-copy envs, the thin adapter
(:class:`training.rllib_env.CnetParallelPettingZooEnv`) and the batched env sampled by
:class:`training.rllib_runner.BatchedEnvRunner` (``docs/distributed.md``, "The batched core under RLlib"). Each is
timed on ``EnvRunner.sample()`` after a warm-up: agent-steps sampled per second, best of ``--repeats``. Usage::

    python -m benchmarks.rllib_env_runner                       # N = 6, R in (16, 64)
    python -m benchmarks.rllib_env_runner --copies 4 --repeats 1 --json /tmp/b.json   # quick
"""

from __future__ import annotations

import dataclasses
import sys
import time
from dataclasses import dataclass
from typing import Any

import cnet_env
from benchmarks.common import machine_info
from cnet_env.experiments import cli, files
from cnet_env.sim.config import ConsensusConfig
from training.rllib_config import RLlibConfig

PROG = "python -m benchmarks.rllib_env_runner"
MODES: tuple[str, ...] = ("rllib_pettingzoo", "pettingzoo", "batched")


@dataclass
class Args:
    """Sampling throughput of RLlib's env runner: batched core vs ParallelPettingZooEnv over single copies."""

    n_agents: int = 6
    """Agents per copy."""
    copies: tuple[int, ...] = (16, 64)
    """Copies R per env runner (one batched env of R copies, or R single-copy envs)."""
    n_steps: int = 64
    """Steps of every copy per sample() call."""
    repeats: int = 3
    """Timed sample() calls per case (the best is reported)."""
    mac: str = "aloha"
    """Channel."""
    json: str | None = None
    """Also write the figures to this JSON file."""


def _make_env_rllib_pettingzoo(env_config: Any) -> Any:
    """RLlib's unmodified ``ParallelPettingZooEnv`` around :func:`cnet_env.parallel_env` (the reference)."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    return ParallelPettingZooEnv(cnet_env.parallel_env(**dict(env_config)["env"]))


def measure(mode: str, n_agents: int, copies: int, n_steps: int, repeats: int, mac: str) -> dict[str, Any]:
    """Time ``EnvRunner.sample()`` for one mode.

    :param mode: one of :data:`MODES`
    :param n_agents: agents per copy
    :param copies: copies per runner
    :param n_steps: steps of every copy per call
    :param repeats: timed calls
    :param mac: the channel
    :return: ``{"mode", "n_agents", "copies", "agent_steps", "seconds", "agent_steps_per_s"}``
    """
    from ray.tune.registry import register_env

    from training import rllib

    cfg = RLlibConfig(env=ConsensusConfig(n_agents=n_agents, mac=mac, max_cycles=2000), n_copies=copies,
                      n_steps=n_steps, env_runner="batched" if mode == "batched" else "pettingzoo",
                      progress_bar=False, eval_after=False, torch_threads=1)
    rllib.ensure_ray(cfg)
    rllib.register_consensus_env()
    register_env("cnet_env_rllib_reference", _make_env_rllib_pettingzoo)
    config = rllib.algorithm_config(cfg, seed=0)
    if mode == "rllib_pettingzoo":
        config = config.environment("cnet_env_rllib_reference")
    algo = config.build_algo()
    try:
        runner = algo.env_runner
        runner.sample()  # warm-up: first resets, connector set-up
        timed = []
        for _ in range(repeats):
            started = time.perf_counter()
            episodes = runner.sample()
            seconds = time.perf_counter() - started
            timed.append((sum(episode.agent_steps() for episode in episodes), seconds))
    finally:
        algo.stop()
    best = max(timed, key=lambda run: run[0] / run[1])
    return {"mode": mode, "n_agents": n_agents, "copies": copies, "agent_steps": best[0], "seconds": best[1],
            "agent_steps_per_s": best[0] / best[1]}


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Run every mode for every R; print a table (and the ratio to RLlib's ParallelPettingZooEnv).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the figures
    """
    import torch

    args = cli.parse(Args, argv, prog=PROG, description=Args.__doc__)
    torch.set_num_threads(1)
    rows = []
    for copies in args.copies:
        reference = None
        for mode in MODES:
            row = measure(mode, args.n_agents, copies, args.n_steps, args.repeats, args.mac)
            reference = row["agent_steps_per_s"] if mode == "rllib_pettingzoo" else reference
            row["ratio_to_rllib_pettingzoo"] = row["agent_steps_per_s"] / reference if reference else None
            rows.append(row)
            print(f"N={args.n_agents:<3} R={copies:<4} {mode:<17} {row['agent_steps_per_s']:>10.0f} agent-steps/s  "
                  f"x{row['ratio_to_rllib_pettingzoo']:.2f}", flush=True)
    if args.json:
        files.write_json(args.json, {"args": dataclasses.asdict(args), "machine": machine_info(), "rows": rows})
    return rows


if __name__ == "__main__":
    main()
    sys.exit(0)
