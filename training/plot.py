"""The cost-versus-load plane: learned policies beside the simulated baselines and the paper's formulas.

Points (normalised cost J/(τN(N−1)) against achieved load):

* learned: one per λ or load budget L of a :mod:`training.sweep` (deterministic and sampled actions), with
  standard errors, from :func:`cnet_env.evaluation.evaluate`, labelled by the method that trained it (the
  search's rule, PPO, A2C: :func:`learned_label`) and marked with its λ or L;
* the baselines, each built by :func:`cnet_env.experiments.sweeps.build_point` for a nominal load ρ on the learned
  system's τ and dt and scored by :func:`cnet_env.experiments.sweeps.run_point` (the path of ``python -m
  baselines.evaluate``): TT/TDMA (``build_point("tt", "tdma", …)``: the slot nearest to τ/ρ), ET/ALOHA (``"et"``: Δ for
  ρ) and ET with carrier sense on ALOHA (``"et_cs"`` with the same nominal ρ; its achieved load is lower: triggers on a
  busy channel wait and may be cancelled);

and the analytic curves ``theory.tt_tdma_cost`` (Theorem 3) and ``theory.et_aloha_cost`` (Theorem 4).

Usage::

    python -m training.plot --sweep runs/sweep                      # runs/sweep/cost_vs_load.{png,csv,json}
    python -m training.plot --sweep runs/sweep --loads 0.1 0.2 0.3 0.5 0.7 0.9 --rel-stderr 0.01

The baseline simulations are cached in ``baselines.json`` beside the figure and reused while their settings
(system, loads, precision, seed, scorer) are unchanged.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cnet_env import theory
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import cli, files
from cnet_env.experiments.plots import plot_cost_vs_load
from cnet_env.experiments.references import EvalOptions
from cnet_env.experiments.sweeps import build_point
from cnet_env.sim.config import ConsensusConfig

PROG = "python -m training.plot"
DEFAULT_LOADS: tuple[float, ...] = (0.1, 0.15, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
#: Names the scoring path in the cache key, so a cache written by another path is not reused.
SCORER = "cnet_env.sweeps.run_point"  # its path before the layers (cnet_env.experiments.sweeps): caches stay valid


def simulate_baselines(config: ConsensusConfig, loads: list[float] | tuple[float, ...], options: EvalOptions
                       ) -> list[dict[str, Any]]:
    """Build and score TT/TDMA, ET/ALOHA and ET with carrier sense (on ALOHA) at each nominal load.

    :param config: the system (N, τ, dt; the channel is set per baseline)
    :param loads: nominal loads ρ (TDMA only for ρ <= 1; ET only where τ/ρ > dt)
    :param options: how each baseline is scored (its ``progress``: also a bar over the baselines on stderr)
    :return: one :func:`~cnet_env.experiments.sweeps.run_point` record per (policy, nominal load), with ``policy`` the
        label (``TT/TDMA``, ``ET/ALOHA``, ``ET-CS/ALOHA``) and ``nominal_load``
    """
    jobs = []
    for rho in loads:
        if rho <= 1.0:
            jobs.append(("TT/TDMA", "tt", "tdma", rho))
        if config.tau / rho > config.dt:
            jobs += [("ET/ALOHA", "et", "aloha", rho), ("ET-CS/ALOHA", "et_cs", "aloha", rho)]
    records = []
    points = ProgressBar(len(jobs), "baselines", unit="pt", delay=0.0, disable=not options.progress)
    for label, policy, mac, rho in jobs:
        # the learned policy lives on its grid: the baselines are scored on the same grid
        point = build_point(policy, mac, config.n_agents, rho, tau=config.tau, dt=config.dt, grid=True)
        record = options.score(point, f"{label} at nominal load {rho:g}")
        records.append(files.jsonable({**record, "policy": label, "nominal_load": rho}))
        points.update()
    points.close()
    return records


def cached_baselines(path: Path, config: ConsensusConfig, loads: list[float] | tuple[float, ...],
                     options: EvalOptions) -> list[dict[str, Any]]:
    """:func:`simulate_baselines`, reusing ``path`` when it holds the same settings."""
    key = files.jsonable({"n_agents": config.n_agents, "tau": config.tau, "dt": config.dt, "loads": list(loads),
                          "n_copies": options.n_copies, "rel_stderr": options.rel_stderr, "seed": options.seed,
                          "max_steps": options.max_steps, "scorer": SCORER})
    if path.exists():
        try:
            cached = files.read_json(path, keys=("key", "records"))
        except files.DamagedFileError as exc:
            cli.warn(PROG, f"{exc}; simulating the baselines again")
        else:
            if cached["key"] == key:
                return cached["records"]
    records = simulate_baselines(config, loads, options)
    files.write_json(path, {"key": key, "records": records})
    return records


#: How the legend names each trainer's policies (:attr:`training.trained_run.TrainedRun.trainer`); SB3's by the
#: record's ``algo``.
TRAINER_LABELS: dict[str, str] = {"search": "searched rule", "generalist": "conditioned rule", "rllib": "RLlib PPO",
                                  "ppo": "PPO-trained rule"}


def learned_label(record: dict[str, Any]) -> str:
    """The legend entry of a learned record: the method that trained it (the search's rule, PPO, A2C, …), the
    features a network reads, and the action mode."""
    trainer = record.get("trainer")
    method = TRAINER_LABELS.get(str(trainer), str(record.get("algo") or "ppo").upper().removeprefix("SB3_"))
    features = f", {record.get('features', '?')} features" if trainer in (None, "sb3", "rllib") else ""
    return f"learned {method}{features}, {'deterministic' if record['deterministic'] else 'sampled'}"


def swept_value(record: dict[str, Any]) -> tuple[str, float]:
    """What set a learned record's load: its load budget (``target_load``) where it has one, else its price λ
    (``comm_cost``), as ``(parameter, value)``."""
    if record.get("target_load") is not None:
        return "target_load", float(record["target_load"])
    return "comm_cost", float(record["comm_cost"])


def plot_plane(path: Path, config: ConsensusConfig, learned: list[dict[str, Any]], baselines: list[dict[str, Any]],
               ymax: float = 5.0) -> None:
    """Draw the cost-versus-load plane into ``path`` (PNG).

    :param path: output file
    :param config: the system (for the title and the ET/ALOHA formula's N)
    :param learned: learned-policy records (``load``, ``normalized_cost``, ``stderr``, ``comm_cost``,
        ``target_load``, ``deterministic``, ``trainer``)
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
        pts = sorted(p for p in ((r["load"], r["normalized_cost"], r["stderr"]) for r in baselines
                                 if r["policy"] == name) if None not in p)  # null: no finite value to plot
        if pts:
            x, y, e = map(np.array, zip(*pts, strict=True))
            ax.errorbar(x, y, yerr=e, marker=marker, color=colour, ls=":", lw=0.8, ms=4, capsize=2,
                        label=f"{name} (simulated)")
    labels = sorted({learned_label(r) for r in learned})
    markers = {True: "*", False: "P"}
    colours = iter(["black", "tab:purple", "tab:orange", "tab:brown", "tab:gray", "tab:olive"])
    names = {"target_load": "L", "comm_cost": "λ"}
    for label in labels:
        group = [r for r in learned if learned_label(r) == label]
        deterministic = bool(group[0]["deterministic"])
        points: list[tuple[Any, Any, Any, str, float]] = sorted(
            p for p in ((r["load"], r["normalized_cost"], r["stderr"], *swept_value(r)) for r in group)
            if None not in p)
        if not points:
            continue
        x, y, e = (np.array([p[i] for p in points]) for i in range(3))
        ax.errorbar(x, y, yerr=e, marker=markers[deterministic], color=next(colours), ls="-", lw=1.0,
                    ms=9 if deterministic else 7, capsize=2, label=label)
        if deterministic:
            for xi, yi, (_, _, _, parameter, value) in zip(x, y, points, strict=True):
                ax.annotate(f"{names[parameter]}={value:g}", (xi, yi), textcoords="offset points", xytext=(5, 6),
                            fontsize=7)
    ax.set_xlim(0.0, 1.2)
    ax.set_ylim(1.0, ymax)
    plot_cost_vs_load(ax, [])  # the axes' labels and grid
    ax.set_title(f"cost vs load, N={config.n_agents}, τ={config.tau:g}, dt={config.dt:g}", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_points(stem: Path, learned: list[dict[str, Any]], baselines: list[dict[str, Any]]) -> None:
    """All plotted points as ``<stem>.csv`` and ``<stem>.json`` (policy, load, cost, stderr, loss rate, parameter)."""
    rows = []
    for r in learned:
        parameter, value = swept_value(r)
        rows.append({"policy": learned_label(r), "parameter": parameter,
                     "value": value, "load": r["load"], "normalized_cost": r["normalized_cost"],
                     "stderr": r["stderr"], "loss_rate": r["loss_rate"]})
    for r in baselines:
        parameter = "slot" if r.get("slot") is not None else "delta"
        rows.append({"policy": r["policy"], "parameter": parameter, "value": r[parameter], "load": r["load"],
                     "normalized_cost": r["normalized_cost"], "stderr": r["stderr"], "loss_rate": r["loss_rate"]})
    rows = files.jsonable(rows)
    files.write_json(stem.with_suffix(".json"), rows)
    with open(stem.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]) if rows else ["policy"])
        writer.writeheader()
        writer.writerows(rows)


@dataclass
class PlotArgs:
    """Plot the cost-versus-load plane of a sweep beside the baselines."""

    sweep: tuple[str, ...]
    """Sweep folder(s) (with sweep.json from training.sweep)."""
    output: str | None = None
    """PNG path (default: FIRST_SWEEP/cost_vs_load.png)."""
    loads: tuple[float, ...] = DEFAULT_LOADS
    """Nominal loads ρ of the baselines."""
    n_copies: int = 128
    """Copies per baseline evaluation."""
    rel_stderr: float = 0.005
    """Target relative standard error of each baseline."""
    max_steps: int = 1_000_000
    """Cap on the steps per copy of each baseline (a warning says when one stopped there before its target)."""
    seed: int = 12345
    """Seed of the baseline evaluations."""
    ymax: float = 5.0
    """Upper limit of the cost axis."""
    progress: bool = True
    """Draw a progress bar over the baselines on stderr."""


def main(argv: list[str] | None = None) -> Path:
    """Command-line entry point (``python -m training.plot --sweep DIR``).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the PNG written
    """
    args = cli.parse(PlotArgs, argv, prog=PROG, description=PlotArgs.__doc__)
    cli.one_line_warnings(PROG)
    options = cli.build_or_exit(PROG, EvalOptions, n_copies=args.n_copies, rel_stderr=args.rel_stderr,
                                seed=args.seed, max_steps=args.max_steps, progress=args.progress, prog=PROG)
    if not args.loads or any(not rho > 0 for rho in args.loads):
        cli.error(PROG, f"--loads must be one or more loads > 0, got {list(args.loads)}")
    sweeps = [Path(folder) for folder in args.sweep]
    try:
        learned = [record for folder in sweeps for record in files.read_json(folder / "sweep.json")]
        for record in learned:
            if "features" not in record:  # records written before the field existed: read it from the run
                config_path = Path(record["run_dir"]) / "config.json"
                record["features"] = files.read_json(config_path, keys=("train",))["train"].get("features", "raw")
            if record.get("trainer") == "sb3" and "algo" not in record:  # PPO or A2C: the run's config says
                algo = files.read_json(Path(record["run_dir"]) / "config.json", keys=("train",))["train"].get("algo")
                record["algo"] = algo or "ppo"  # None trains PPO on SB3 (a search is another trainer)
    except (FileNotFoundError, files.DamagedFileError) as exc:
        cli.error(PROG, str(exc), usage=False)
    if not learned:
        cli.error(PROG, f"{[str(f / 'sweep.json') for f in sweeps]} hold no records")
    config = ConsensusConfig.from_kwargs(**learned[0]["config"])
    systems = {(r["config"]["n_agents"], r["config"]["tau"], r["config"]["dt"]) for r in learned}
    if len(systems) > 1:
        cli.error(PROG, f"the sweeps are of different systems (N, τ, dt): {sorted(systems)}")
    output = cli.output_file(PROG, "--output", args.output if args.output else sweeps[0] / "cost_vs_load.png")
    baselines = cached_baselines(output.with_name("baselines.json"), config, args.loads, options)
    plot_plane(output, config, learned, baselines, args.ymax)
    write_points(output.with_suffix(""), learned, baselines)
    print(f"wrote {output} and {output.with_suffix('.csv')}")
    return output


if __name__ == "__main__":
    main()
