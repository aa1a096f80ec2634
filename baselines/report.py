"""Markdown table of simulated versus analytic normalised costs from a reproduction's CSV.

``python -m baselines.report [results/fig1/fig1_points.csv] [--n-agents 2 6 72] [--rho 0.02 0.2 0.45 1.0]``
prints, for each requested (N, ρ) (the nearest simulated load), every scheme's simulated normalised cost ± one
standard error, the paper's formula, the exact prediction at the simulated step size where there is one
(``theory_discrete``), the z-scores against both, and the measured loss rate beside Lemma 3's p and its
value on the step grid (the collision window on the grid is one step shorter than τ).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path


def _fmt(value: str, digits: int = 4) -> str:
    if value in ("", "nan", None):
        return "–"
    return f"{float(value):.{digits}g}"


def main(argv: list[str] | None = None) -> None:
    """Print the table."""
    parser = argparse.ArgumentParser(prog="python -m baselines.report", description=__doc__.splitlines()[0])
    parser.add_argument("csv", nargs="?", default="results/fig1/fig1_points.csv", type=Path)
    parser.add_argument("--n-agents", nargs="+", type=int, default=[2, 6, 72])
    parser.add_argument("--rho", nargs="+", type=float, default=[0.02, 0.2, 0.45, 0.77, 1.0])
    args = parser.parse_args(argv)
    with args.csv.open() as handle:
        rows = list(csv.DictReader(handle))
    print("| N | ρ | scheme | simulated ± s.e. | formula | z | exact on the step grid | z | loss rate | p (Lemma 3) | p on the grid |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for n in args.n_agents:
        for rho in args.rho:
            for scheme in ("TT/TDMA", "ET/ALOHA", "ET/Bernoulli(p_PA)"):
                candidates = [r for r in rows if r["scheme"] == scheme and int(r["n_agents"]) == n]
                if not candidates:
                    continue
                row = min(candidates, key=lambda r: abs(math.log(float(r["rho"]) / rho)))
                print(
                    f"| {n} | {float(row['rho']):.3g} | {scheme} "
                    f"| {float(row['normalized_cost']):.4g} ± {float(row['stderr']):.2g} "
                    f"| {_fmt(row['theory'])} | {_fmt(row['z_theory'], 2)} "
                    f"| {_fmt(row['theory_discrete'])} | {_fmt(row['z_theory_discrete'], 2)} "
                    f"| {_fmt(row['loss_rate'], 3)} | {_fmt(row['p_theory'], 3)} | {_fmt(row['p_discrete'], 3)} |"
                )


if __name__ == "__main__":
    main()
