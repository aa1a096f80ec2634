"""How a grid answer converges as dt → 0, and what the Richardson extrapolation makes of it.

Runs one system (default: ET on pure ALOHA, N = 12, ρ = 0.7, τ = 1, the continuous Δ) on grids q = τ/dt in
``--q`` with :func:`cnet_env.evaluation.evaluate` (``grid=True``, the variance-reduced estimator) and prints
each grid answer, the successive differences, and the first- and second-order extrapolations from every three
consecutive grids, then the limit itself simulated event by event (no grid) and the exact formula.
``docs/continuous-time.md`` quotes its output::

    python -m benchmarks.grid_convergence                      # about 2 minutes on 2 cores
    python -m benchmarks.grid_convergence --n-agents 6 --rho 0.8 --q 12 24 48 96
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cnet_env import theory
from cnet_env.evaluation import RICHARDSON_1, RICHARDSON_2, evaluate
from cnet_env.experiments import cli
from cnet_env.policies import EventTriggered, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.theory.pricing import EtDesign


@dataclass
class GridConvergenceArgs:
    """ET's grid answers J(dt) at q steps per τ, their extrapolations to dt → 0 and the event-by-event answer."""

    n_agents: int = 12
    """Agents N."""
    rho: float = 0.7
    """Design load ρ (Δ for it in continuous time)."""
    mac: str = "aloha"
    """Channel."""
    q: tuple[int, ...] = (8, 16, 32, 64, 128)
    """Steps per τ, ascending."""
    n_copies: int = 256
    """Copies of each evaluation."""
    rel_stderr: float = 0.001
    """Target relative standard error of each evaluation."""
    seed: int = 0
    """Seed of the first evaluation (the i-th grid uses seed + i)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Print the grid answers and their extrapolations.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status
    """
    args = cli.parse(GridConvergenceArgs, argv, prog="python -m benchmarks.grid_convergence",
                     description=__doc__.split("\n")[0])
    if not args.q:
        cli.error("python -m benchmarks.grid_convergence", "--q needs at least one number of steps per τ")
    delta = et_delta_for_load(args.rho, args.n_agents, 1.0)
    print(f"ET on {args.mac}, N={args.n_agents}, rho={args.rho:g}, tau=1, Delta={delta:.6g} (continuous design)")
    print(f"{'q':>5} {'J(dt)':>9} {'stderr':>8} {'load':>7} {'diff':>8} {'seconds':>8}")
    values = {}
    for i, q in enumerate(sorted(args.q)):
        config = ConsensusConfig(n_agents=args.n_agents, mac=args.mac, tau=1.0, dt=1.0 / q)
        started = time.perf_counter()
        result = evaluate(EventTriggered(delta), config, grid=True, n_copies=args.n_copies, seed=args.seed + i,
                          target_rel_stderr=args.rel_stderr)
        values[q] = result.normalized_cost
        coarser = [p for p in values if p < q]
        diff = f"{result.normalized_cost - values[max(coarser)]:8.4f}" if coarser else " " * 8
        print(f"{q:>5} {result.normalized_cost:9.4f} {result.stderr:8.4f} {result.load:7.4f} {diff} "
              f"{time.perf_counter() - started:8.1f}", flush=True)
    grids = sorted(values)
    for fine, mid, coarse in zip(grids[2:], grids[1:-1], grids[:-2], strict=True):
        if fine != 2 * mid or mid != 2 * coarse:
            continue
        j = np.array([values[fine], values[mid], values[coarse]])
        print(f"from q = {fine}, {mid}, {coarse}: first-order {RICHARDSON_1 @ j:.4f}, "
              f"second-order {RICHARDSON_2 @ j:.4f}")
    # the limit itself: the continuous-time system event by event (evaluate's default for ET on these channels)
    config = ConsensusConfig(n_agents=args.n_agents, mac=args.mac, tau=1.0, dt=1.0 / max(args.q),
                             loss_prob=float(theory.aloha_loss_prob(args.rho, args.n_agents)))
    event = evaluate(EventTriggered(delta), config, n_copies=args.n_copies, seed=args.seed,
                     target_rel_stderr=args.rel_stderr, max_steps=10**9)
    # the exact formula is the one the channel points at (its theorem for ET at this load)
    design = EtDesign(n_agents=args.n_agents, rho=args.rho, rho_design=args.rho, delta=delta, dt=config.dt, tau=1.0,
                      tau_steps=config.tau_steps, loss_prob=config.loss_prob, bridge_correction=False)
    exact = config.channel.et_prediction(design).theory_exact
    print(f"event by event (no grid, {event.time_model}): {event.normalized_cost:.4f} +- {event.stderr:.4f}; "
          + ("no exact formula" if exact is None else f"exact formula {exact:.4f}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
