"""The cost-versus-load plane: learned policies beside the simulated baselines and the paper's formulas.

Points (normalised cost J/(τN(N−1)) against achieved load), all from :func:`cnet_env.evaluation.evaluate`:

* learned: one per λ of a :mod:`training.sweep` (deterministic and sampled actions), with standard errors;
* TT/TDMA: :class:`~cnet_env.policies.TimeTriggered` on ``tdma`` with the slot nearest to τ/ρ;
* ET/ALOHA: :class:`~cnet_env.policies.EventTriggered` with Δ = ``et_delta_for_load(ρ, N, τ, dt)``;
* ET with carrier sense on ALOHA: :class:`~cnet_env.policies.EventTriggeredCarrierSense` with the same Δ
  (its achieved load is lower: triggers on a busy channel wait and may be cancelled);

and the analytic curves ``theory.tt_tdma_cost`` (Theorem 3) and ``theory.et_aloha_cost`` (Theorem 4).

Usage::

    python -m training.plot --sweep runs/sweep                      # runs/sweep/cost_vs_load.{png,csv,json}
    python -m training.plot --sweep runs/sweep --loads 0.1 0.2 0.3 0.5 0.7 0.9 --rel-stderr 0.01

The baseline simulations are cached in ``baselines.json`` beside the figure and reused while their settings
(system, loads, precision, seed) are unchanged.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env import theory
from cnet_env.config import ConsensusConfig
from cnet_env.evaluation import evaluate
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, TimeTriggered, et_delta_for_load, tdma_slot_for_load

DEFAULT_LOADS: tuple[float, ...] = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def simulate_baselines(config: ConsensusConfig, loads: list[float], *, n_copies: int, rel_stderr: float, seed: int
                       ) -> list[dict[str, Any]]:
    """Evaluate TT/TDMA, ET/ALOHA and ET with carrier sense (on ALOHA) at each nominal load.

    :param config: the system (N, τ, dt; the channel is set per baseline)
    :param loads: nominal loads ρ (TDMA only for ρ <= 1; ET only where τ/ρ > dt)
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :return: one record per (policy, nominal load): ``policy``, ``nominal_load``, parameter, the result's fields
    """
    aloha = dataclasses.replace(config, mac="aloha")
    records = []
    for rho in loads:
        if rho <= 1.0:
            slot = tdma_slot_for_load(rho, config.tau, config.dt)
            tdma = dataclasses.replace(config, mac="tdma", slot=slot)
            result = evaluate(TimeTriggered(), tdma, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr)
            records.append({"policy": "TT/TDMA", "nominal_load": rho, "slot": slot, **result.as_dict()})
        if config.tau / rho > config.dt:
            delta = et_delta_for_load(rho, config.n_agents, config.tau, config.dt)
            for name, policy in (("ET/ALOHA", EventTriggered(delta)), ("ET-CS/ALOHA", EventTriggeredCarrierSense(delta))):
                result = evaluate(policy, aloha, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr)
                records.append({"policy": name, "nominal_load": rho, "delta": delta, **result.as_dict()})
    return records


def cached_baselines(path: Path, config: ConsensusConfig, loads: list[float], *, n_copies: int, rel_stderr: float,
                     seed: int) -> list[dict[str, Any]]:
    """:func:`simulate_baselines`, reusing ``path`` when it holds the same settings."""
    key = {"n_agents": config.n_agents, "tau": config.tau, "dt": config.dt, "loads": list(loads),
           "n_copies": n_copies, "rel_stderr": rel_stderr, "seed": seed}
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("key") == key:
            return cached["records"]
    records = simulate_baselines(config, loads, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed)
    path.write_text(json.dumps({"key": key, "records": records}, indent=2, default=float))
    return records


def plot_plane(path: Path, config: ConsensusConfig, learned: list[dict[str, Any]], baselines: list[dict[str, Any]],
               ymax: float = 5.0) -> None:
    """Draw the cost-versus-load plane into ``path`` (PNG).

    :param path: output file
    :param config: the system (for the title and the ET/ALOHA formula's N)
    :param learned: learned-policy records (``load``, ``normalized_cost``, ``stderr``, ``comm_cost``,
        ``deterministic``)
    :param baselines: records of :func:`simulate_baselines`
    :param ymax: upper limit of the cost axis
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 5.0), dpi=120)
    rho = np.linspace(0.05, 1.0, 400)
    ax.plot(rho, theory.tt_tdma_cost(rho), color="tab:blue", lw=1.2, label="TT/TDMA, Theorem 3: 1/(2ρ)+1")
    rho_et = np.linspace(0.05, 1.2, 400)
    ax.plot(rho_et, theory.et_aloha_cost(rho_et, config.n_agents), color="tab:red", lw=1.2, ls="--",
            label="ET/ALOHA, Theorem 4")
    styles = {"TT/TDMA": ("o", "tab:blue"), "ET/ALOHA": ("s", "tab:red"), "ET-CS/ALOHA": ("^", "tab:green")}
    for name, (marker, colour) in styles.items():
        pts = sorted((r["load"], r["normalized_cost"], r["stderr"]) for r in baselines if r["policy"] == name)
        if pts:
            x, y, e = map(np.array, zip(*pts))
            ax.errorbar(x, y, yerr=e, marker=marker, color=colour, ls=":", lw=0.8, ms=4, capsize=2,
                        label=f"{name} (simulated)")
    groups = sorted({(r.get("features", "?"), r["deterministic"]) for r in learned}, key=lambda g: (g[0], not g[1]))
    markers = {True: "*", False: "P"}
    colours = iter(["black", "tab:purple", "tab:orange", "tab:brown", "tab:gray", "tab:olive"])
    for features, deterministic in groups:
        pts = sorted((r["load"], r["normalized_cost"], r["stderr"], r["comm_cost"]) for r in learned
                     if r.get("features", "?") == features and r["deterministic"] == deterministic)
        x, y, e, lam = map(np.array, zip(*pts))
        ax.errorbar(x, y, yerr=e, marker=markers[deterministic], color=next(colours), ls="-", lw=1.0,
                    ms=9 if deterministic else 7, capsize=2,
                    label=f"learned PPO, {features} features, {'deterministic' if deterministic else 'sampled'}")
        if deterministic:
            for xi, yi, li in zip(x, y, lam):
                ax.annotate(f"λ={li:g}", (xi, yi), textcoords="offset points", xytext=(5, 6), fontsize=7)
    ax.set_xlim(0.0, 1.2)
    ax.set_ylim(1.0, ymax)
    ax.set_xlabel("achieved network load ρ (transmission starts per unit time × τ)")
    ax.set_ylabel("normalised cost J / (τ N (N−1))")
    ax.set_title(f"cost vs load, N={config.n_agents}, τ={config.tau:g}, dt={config.dt:g}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_points(stem: Path, learned: list[dict[str, Any]], baselines: list[dict[str, Any]]) -> None:
    """All plotted points as ``<stem>.csv`` and ``<stem>.json`` (policy, load, cost, stderr, loss rate, parameter)."""
    rows = []
    for r in learned:
        mode = "det" if r["deterministic"] else "sampled"
        rows.append({"policy": f"learned ({r.get('features', '?')}, {mode})", "parameter": "comm_cost",
                     "value": r["comm_cost"], "load": r["load"], "normalized_cost": r["normalized_cost"],
                     "stderr": r["stderr"], "loss_rate": r["loss_rate"]})
    for r in baselines:
        parameter = "slot" if "slot" in r else "delta"
        rows.append({"policy": r["policy"], "parameter": parameter, "value": r[parameter], "load": r["load"],
                     "normalized_cost": r["normalized_cost"], "stderr": r["stderr"], "loss_rate": r["loss_rate"]})
    stem.with_suffix(".json").write_text(json.dumps(rows, indent=2, default=float))
    with open(stem.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["policy"])
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> Path:
    """Command-line entry point (``python -m training.plot --sweep DIR``)."""
    parser = argparse.ArgumentParser(description="Plot the cost-versus-load plane of a sweep beside the baselines.")
    parser.add_argument("--sweep", required=True, nargs="+", help="sweep folder(s) (with sweep.json from training.sweep)")
    parser.add_argument("--output", default=None, help="PNG path (default: FIRST_SWEEP/cost_vs_load.png)")
    parser.add_argument("--loads", type=float, nargs="+", default=list(DEFAULT_LOADS), help="baseline loads ρ")
    parser.add_argument("--n-copies", type=int, default=128, help="copies per baseline evaluation")
    parser.add_argument("--rel-stderr", type=float, default=0.005, help="target relative standard error")
    parser.add_argument("--seed", type=int, default=12345, help="seed of the baseline evaluations")
    parser.add_argument("--ymax", type=float, default=5.0, help="upper limit of the cost axis")
    args = parser.parse_args(argv)
    sweeps = [Path(folder) for folder in args.sweep]
    learned = [record for folder in sweeps for record in json.loads((folder / "sweep.json").read_text())]
    for record in learned:
        if "features" not in record:  # records written before the field existed: read it from the run
            config_path = Path(record["run_dir"]) / "config.json"
            record["features"] = json.loads(config_path.read_text())["train"].get("features", "raw")
    if not learned:
        raise ValueError(f"{[str(f / 'sweep.json') for f in sweeps]} hold no records")
    config = ConsensusConfig.from_kwargs(**learned[0]["config"])
    systems = {(r["config"]["n_agents"], r["config"]["tau"], r["config"]["dt"]) for r in learned}
    if len(systems) > 1:
        raise ValueError(f"the sweeps are of different systems (N, τ, dt): {sorted(systems)}")
    output = Path(args.output) if args.output else sweeps[0] / "cost_vs_load.png"
    output.parent.mkdir(parents=True, exist_ok=True)
    baselines = cached_baselines(output.with_name("baselines.json"), config, args.loads, n_copies=args.n_copies,
                                 rel_stderr=args.rel_stderr, seed=args.seed)
    plot_plane(output, config, learned, baselines, args.ymax)
    write_points(output.with_suffix(""), learned, baselines)
    print(f"wrote {output} and {output.with_suffix('.csv')}")
    return output


if __name__ == "__main__":
    main()
