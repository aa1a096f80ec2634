"""Markdown table of simulated versus analytic normalised costs from a reproduction's CSV.

``python -m baselines.report [results/fig1/fig1_points.csv] [--n-agents 2 6 72] [--rho 0.02 0.2 0.45 1.0]``
prints, for each requested (N, ρ), every scheme's simulated normalised cost ± one
standard error, the paper's formula, the model's exact cost where one is known (``theory_exact``: for ET on
pure ALOHA :func:`cnet_env.theory.et_aloha_cost_exact`, elsewhere the paper's formula itself), the z-scores
against both, and the measured loss rate beside Lemma 3's p. The rows are those of the simulated load nearest to
each ρ; where that is another load, its cell says so (``0.209 (nearest to 0.2)``) and a warning on stderr names it.

``--summary`` prints instead the z-scores of all points per scheme (against the formula, the exact cost and the
formula's value on the step grid, a diagnostic: count, mean, standard deviation, largest |z|), and for ET/ALOHA
the same split into low (ρ < 0.3) and high (ρ >= 0.6) load with the relative excess over the formula.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import tyro

from cnet_env.experiments import cli

PROG = "python -m baselines.report"
#: A simulated load this close (relative) to a requested ρ is that ρ (the CSV's loads are rounded to 4 digits).
NEAREST_RTOL = 1e-3


@dataclass
class ReportArgs:
    """Markdown table of simulated versus analytic normalised costs from a reproduction's CSV."""

    csv: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="CSV")] = Path("results/fig1/fig1_points.csv")
    """The points of a reproduction (fig1_points.csv of python -m baselines.reproduce)."""
    n_agents: tuple[int, ...] = (2, 6, 72)
    """Numbers of agents N of the table's rows."""
    rho: tuple[float, ...] = (0.02, 0.2, 0.45, 0.77, 1.0)
    """Loads ρ of the table's rows (each row shows the nearest simulated load, marked where it is another)."""
    summary: bool = False
    """Print the z-score summary of all points per scheme instead of the table."""


def _fmt(value: str, digits: int = 4) -> str:
    if value in ("", "nan", None):
        return "–"
    return f"{float(value):.{digits}g}"


def main(argv: list[str] | None = None) -> None:
    """Print the table (or, with ``--summary``, the z-score summary).

    :param argv: arguments (default ``sys.argv[1:]``)
    """
    args = cli.parse(ReportArgs, argv, prog=PROG, description=ReportArgs.__doc__)
    try:
        with args.csv.open() as handle:
            rows = list(csv.DictReader(handle))
    except OSError as exc:
        cli.error(PROG, f"{args.csv}: cannot be read ({exc.strerror or exc})", usage=False)
    missing = sorted({"scheme", "n_agents", "rho", "normalized_cost", "stderr"} - set(rows[0] if rows else ()))
    if missing:
        cli.error(PROG, f"{args.csv}: no points, or not a reproduction's CSV (missing columns {missing})",
                  usage=False)
    if args.summary:
        print_summary(rows)
        return
    print("| N | ρ | scheme | simulated ± s.e. | formula | z | exact | z | loss rate | p (Lemma 3) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    nearest: dict[float, set[float]] = {}
    for n in args.n_agents:
        for rho in args.rho:
            for scheme in ("TT/TDMA", "ET/ALOHA", "ET/Bernoulli(p_PA)"):
                candidates = [r for r in rows if r["scheme"] == scheme and int(r["n_agents"]) == n]
                if not candidates:
                    continue
                row = min(candidates, key=lambda r: abs(math.log(float(r["rho"]) / rho)))
                simulated = float(row["rho"])
                shown = f"{simulated:.3g}"
                if not math.isclose(simulated, rho, rel_tol=NEAREST_RTOL):  # not silently another load
                    shown += f" (nearest to {rho:g})"
                    nearest.setdefault(rho, set()).add(simulated)
                print(f"| {n} | {shown} | {scheme} "
                      f"| {float(row['normalized_cost']):.4g} ± {float(row['stderr']):.2g} "
                      f"| {_fmt(row['theory'])} | {_fmt(row['z_theory'], 2)} "
                      f"| {_fmt(row.get('theory_exact', ''))} | {_fmt(row.get('z_theory_exact', ''), 2)} "
                      f"| {_fmt(row['loss_rate'], 3)} | {_fmt(row['p_theory'], 3)} |")
    for rho, loads in nearest.items():
        cli.warn(PROG, f"ρ = {rho:g} was not simulated in {args.csv}: its rows show the nearest simulated load, "
                       f"{', '.join(f'{value:.4g}' for value in sorted(loads))}")


def _stats(values: list[float]) -> str:
    if not values:
        return "–"
    n = len(values)
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1)) if n > 1 else 0.0
    return f"{n} points, mean {mean:+.2f}, s.d. {sd:.2f}, max |z| {max(abs(v) for v in values):.1f}"


def print_summary(rows: list[dict[str, str]]) -> None:
    """z-scores per scheme (and per load band for ET/ALOHA)."""

    def z(rs: list[dict[str, str]], key: str) -> list[float]:
        return [float(r[key]) for r in rs if r.get(key) not in ("", None)]

    for scheme in ("TT/TDMA", "ET/ALOHA", "ET/Bernoulli(p_PA)"):
        rs = [r for r in rows if r["scheme"] == scheme]
        print(f"{scheme}: vs formula: {_stats(z(rs, 'z_theory'))}")
        if any(r.get("z_theory_exact") not in ("", None) for r in rs):
            print(f"{scheme}: vs exact: {_stats(z(rs, 'z_theory_exact'))}")
        if scheme != "TT/TDMA":
            print(f"{scheme}: vs step grid: {_stats(z(rs, 'z_theory_discrete'))}")
        if scheme == "ET/ALOHA":
            for band, keep in (("rho < 0.3", lambda x: x < 0.3), ("rho >= 0.6", lambda x: x >= 0.6)):
                sel = [r for r in rs if keep(float(r["rho"]))]
                excess = [float(r["normalized_cost"]) / float(r["theory"]) - 1 for r in sel]
                # the loss probability the run should show: Lemma 3's (continuous time) or its step-grid value
                expected = ["p_discrete" if r.get("time_model") == "grid" else "p_theory" for r in sel]
                loss = [abs(float(r["loss_rate"]) - float(r[key]))
                        for r, key in zip(sel, expected, strict=True) if r.get(key)]
                print(f"  {band}: vs formula: {_stats(z(sel, 'z_theory'))}; vs exact: "
                      f"{_stats(z(sel, 'z_theory_exact'))}; vs step grid: "
                      f"{_stats(z(sel, 'z_theory_discrete'))}; excess over the formula "
                      f"{100 * min(excess):+.1f} % to {100 * max(excess):+.1f} %; "
                      f"largest |loss rate − its p| {max(loss):.4f}")


if __name__ == "__main__":
    main()
