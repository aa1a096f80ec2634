"""Print the paper's constants computed exactly by :mod:`cnet_env.theory` (no Monte Carlo).

``python -m baselines.theory_table`` prints, for N in {2, 3, 6, 12, 72}: E[T_ET | Δ=1], the ideal ET cost
J̄̄_ET(Δ=1) per pair and normalised as in Theorem 4, P(T_ET > E[T_ET]) and p_PA(ρ=1) (the paper's text claims
1/2 and 3/4), and the load from which ET on pure ALOHA costs more than TT on TDMA (by Theorem 4, and by ET's
exact cost, :func:`cnet_env.theory.et_aloha_cost_exact`); then N0 of the paper's
Lemma 4 (Meister et al. 2022, Theorem 2).
"""

from __future__ import annotations

from dataclasses import dataclass

from cnet_env import theory
from cnet_env.experiments import cli

PROG = "python -m baselines.theory_table"
PAPER_AGENT_COUNTS = (2, 3, 6, 12, 72)


@dataclass
class TheoryTableArgs:
    """Print the paper's constants computed exactly by cnet_env.theory (no Monte Carlo)."""

    n_agents: tuple[int, ...] = PAPER_AGENT_COUNTS
    """Numbers of agents N of the table's rows (each >= 2)."""


def main(argv: list[str] | None = None) -> None:
    """Print the table as Markdown.

    :param argv: arguments (default ``sys.argv[1:]``)
    """
    args = cli.parse(TheoryTableArgs, argv, prog=PROG, description=__doc__.split("\n\n")[0])
    if not args.n_agents or any(n < 2 for n in args.n_agents):
        cli.error(PROG, f"--n-agents must be one or more integers >= 2, got {list(args.n_agents)}")
    print("| N | E[T_ET \\| Δ=1] | J̄̄_ET(Δ=1)/(N(N−1)) | J̄̄_ET/(N(N−1)E[T_ET]) | P(T_ET > E[T_ET]) | p_PA(ρ=1) "
          "| ET/ALOHA worse than TT/TDMA from ρ = (Theorem 4) | (exact) |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.n_agents:
        print(f"| {n} | {theory.et_interevent_mean(n):.9f} | {theory.et_ideal_cost_per_pair(n):.9f} "
              f"| {theory.et_ideal_cost_normalized(n):.9f} | {theory.et_interevent_prob_above_mean(n):.6f} "
              f"| {float(theory.aloha_loss_prob(1.0, n)):.6f} | {theory.et_aloha_tt_crossover_load(n):.4f} "
              f"| {theory.et_aloha_tt_crossover_load_exact(n):.4f} |")
    n0 = theory.et_loses_to_tt_from()
    assert n0 is not None, "Lemma 4: there is one below the scan's default end, N = 200"
    print(f"\nN0 = {n0}: ideal ET costs more than TT at the same mean rate for every N >= N0 "
          f"(ratio {theory.et_tt_ideal_cost_ratio(n0 - 1):.7f} at N = {n0 - 1}, "
          f"{theory.et_tt_ideal_cost_ratio(n0):.7f} at N = {n0})")


if __name__ == "__main__":
    main()
