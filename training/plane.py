"""The cost–load plane of learned triggers: a table and one plot per N from the comparisons of load sweeps.

Reads ``comparison.json`` of sweeps run with ``python -m training.sweep --target-loads ... --compare`` (one folder
per N), keeps the deterministic policies, and writes

* ``--csv``: one row per (N, target load): the learned policy's achieved load and cost, every reference's cost at
  that load, the margins z = (reference − learned) / √(se_learned² + se_reference²), the paired margins
  ``z_<reference>_paired`` (reference − learned on common random numbers over its standard error,
  :func:`cnet_env.experiments.references.pair_with_references`) and the gap to the centralised scheduler,
  learned / centralised − 1;
* ``--plots``: ``<prefix>_n<N>.png`` per N, every scheme's cost against its achieved load;
* the table as Markdown on stdout (what ``docs/learned-triggers.md`` shows).

A folder may also be a trained run or a shipped trigger (``models/<name>``, with ``final/evaluation.json``): its
stored evaluation is the learned record, and the references are computed at its load with that evaluation's
copies, target error, cap and seed (:func:`training.sweep.compare_record`), ``--workers`` at a time.

Usage::

    python -m training.plane runs/plane/n2 runs/plane/n6 runs/plane/n12 --csv docs/data/learned_plane.csv \
        --plots docs/learned_plane
    python -m training.plane models/n*_aloha_load* --workers 2 --cache-dir runs/plane_models \
        --csv docs/data/learned_plane.csv --plots docs/learned_plane
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import tyro

from cnet_env.evaluation.paired import common_window, evaluate_paired
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.plots import Series, plot_cost_vs_load
from cnet_env.sim.config import ConsensusConfig
from training.evaluate import evaluate_run, learned_contender
from training.run_kinds import load_trained
from training.sweep import compare_record
from training.train_config import read_run_config

PROG = "python -m training.plane"
#: (column prefix in a comparison row, label) of each reference, in the table's order.
REFERENCES: tuple[tuple[str, str], ...] = (
    ("tt_tdma", "TT/TDMA"),
    ("et", "ET/ALOHA"),
    ("et_cs", "ET-CS tuned"),
    ("centralized", "centralised"),
)
#: The margin (in combined standard errors) by which the learned trigger should beat a decentralised reference.
GOAL_Z = 3.0
#: The largest gap to the centralised scheduler the goal allows.
GOAL_CENTRAL_GAP = 0.10
#: ``--against``: the points (of 12) where the run should be within 1 combined standard error of the searched rule
#: or below it.
AGAINST_GOAL_POINTS = 8
#: ``--against``: the most combined standard errors above the searched rule the goal allows at any point.
AGAINST_MAX_Z = 3.0


def _z(row: dict[str, Any], prefix: str) -> float | None:
    cost, se = row.get(f"{prefix}_cost"), row.get(f"{prefix}_stderr")
    if cost is None or se is None:
        return None
    return (cost - row["learned_cost"]) / math.hypot(se, row["learned_stderr"])


def _columns(row: dict[str, Any], prefix: str, columns: tuple[str, ...]) -> dict[str, Any]:
    """The columns ``<prefix>_<column>`` that ``row`` has, in the order of ``columns``."""
    return {f"{prefix}_{c}": row[f"{prefix}_{c}"] for c in columns if f"{prefix}_{c}" in row}


def _stored_run(folder: Path) -> dict[str, Any]:
    """A run folder's stored evaluation as a sweep's record (``run_dir`` the folder, ``train_wall_s`` from its
    summary)."""
    record = files.read_json(folder / "final" / "evaluation.json",
                           keys=("normalized_cost", "stderr", "load", "config", "deterministic", "n_copies",
                                 "target_rel_stderr", "max_steps", "seed", "warmup_steps", "steps"))
    summary = folder / "summary.json"
    extra = files.read_json(summary) if summary.is_file() else {}
    return {**record, "run_dir": str(folder), "train_wall_s": extra.get("wall_s_total"),
            "env_share_of_learn": extra.get("env_share_of_learn")}


@dataclasses.dataclass(frozen=True)
class RunTask:
    """The comparison of one run folder (a task of :func:`cnet_env.experiments.backends.run_tasks`)."""

    index: int
    """Its position among the run folders."""
    record: dict[str, Any]
    """Its stored evaluation (:func:`_stored_run`)."""
    save_to: str | None = None
    """Write the comparison row here as JSON once done (with the record it compares), so that a rerun reuses it."""


def compare_run(task: RunTask) -> dict[str, Any]:
    """The references at a run's stored evaluation (:func:`training.sweep.compare_record` with that evaluation's
    copies, target error, cap and seed), saved to ``task.save_to``; module level, so a worker imports it."""
    record = task.record
    row = compare_record(record, n_copies=record["n_copies"], rel_stderr=record["target_rel_stderr"],
                         seed=record["seed"], max_steps=record["max_steps"], progress=False)
    if task.save_to is not None:
        files.write_json(task.save_to, {"row": row, "record": record})
    return row


def _compared_runs(folders: list[Path], workers: int, cache_dir: Path | None = None
                   ) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """``(comparison row, record)`` of each run folder: the references at its stored evaluation's load, with that
    evaluation's copies, target error, cap and seed; a row saved in ``cache_dir`` for the same stored evaluation
    is reused."""
    records = [_stored_run(folder) for folder in folders]
    rows: dict[int, dict[str, Any]] = {}
    tasks = []
    for i, (folder, record) in enumerate(zip(folders, records, strict=True)):
        save_to = None if cache_dir is None else cache_dir / f"{folder.name}.json"
        if save_to is not None and save_to.is_file():
            saved = files.read_json(save_to, keys=("row", "record"))
            if saved["record"] == files.jsonable(record):
                rows[i] = saved["row"]
                continue
        tasks.append(RunTask(i, record, None if save_to is None else str(save_to)))
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    done = backends.run_tasks(compare_run, tasks, workers=workers, description="plane",
                              label=lambda task: task.record["run_dir"])
    rows.update({task.index: row for task, row in zip(tasks, done, strict=True)})
    return [(rows[i], record) for i, record in enumerate(records)]


def _is_run(folder: Path) -> bool:
    return not (folder / "comparison.json").exists() and (folder / "final" / "evaluation.json").is_file()


def plane_rows(sweeps: list[Path], workers: int = 1, cache_dir: Path | None = None) -> list[dict[str, Any]]:
    """One row per deterministic learned policy of the sweeps' ``comparison.json`` (or of each run folder, compared
    now: :func:`_compared_runs`), with margins added.

    :param sweeps: sweep folders, or run folders with a stored evaluation (``final/evaluation.json``)
    :param workers: run folders compared at once
    :param cache_dir: save each run folder's comparison here, and reuse a saved one (of the same stored evaluation)
    :return: rows sorted by N, then target load
    """
    pairs: list[tuple[dict[str, Any], dict[str, Any]]] = []
    for folder in sweeps:
        if _is_run(folder):
            continue
        sweep_rows = files.read_json(folder / "sweep.json")
        for row in files.read_json(folder / "comparison.json"):
            if row.get("deterministic") and "et_cost" in row:
                pairs.append((row, next(r for r in sweep_rows
                                        if r["deterministic"] and r.get("target_load") == row["target_load"])))
    runs = [folder for folder in sweeps if _is_run(folder)]
    if runs:
        pairs += [(row, record) for row, record in _compared_runs(runs, workers, cache_dir) if "et_cost" in row]
    rows = []
    for row, record in pairs:
        out = {"n_agents": record["config"]["n_agents"], "target_load": row["target_load"], "load": row["load"],
               "learned_cost": row["learned_cost"], "learned_stderr": row["learned_stderr"],
               "train_wall_s": record.get("train_wall_s"), "env_share_of_learn": record.get("env_share_of_learn"),
               "run_dir": record["run_dir"]}
        for prefix, _ in REFERENCES:
            out.update(_columns(row, prefix, ("load", "cost", "stderr", "backoff", "threshold", "slot")))
            out[f"z_{prefix}"] = _z({**row, **out}, prefix)
        central = row.get("centralized_cost")
        out["gap_to_centralized"] = row["learned_cost"] / central - 1.0 if central else None
        out["method"] = record.get("trainer")  # search, sb3 (PPO/A2C) or rllib
        # added after the columns above (a file of an earlier version keeps its columns): the paired margins
        for prefix, _ in REFERENCES:
            out.update(_columns(row, prefix, ("paired_difference", "paired_stderr")))
            out[f"z_{prefix}_paired"] = row.get(f"z_{prefix}_paired")
        # and after those: the paired difference before the reference was moved to the learned load, and the
        # slope that moved it (cnet_env.experiments.references.pair_with_references)
        for prefix, _ in REFERENCES:
            out.update(_columns(row, prefix, ("paired_unmoved_difference", "paired_load_slope")))
        rows.append(out)
    return sorted(rows, key=lambda r: (r["n_agents"], r["target_load"]))


def _run_folders(folders: list[Path]) -> list[Path]:
    """The run folders among ``folders`` and inside the sweep folders among them (each with a ``config.json``)."""
    out = []
    for folder in folders:
        out += [folder] if (folder / "config.json").is_file() else sorted(
            sub for sub in folder.iterdir() if (sub / "config.json").is_file())
    return out


def searched_rule_dir(models: Path, config: dict[str, Any], target_load: float) -> Path:
    """The shipped searched rule of a run's (N, channel, L): ``models/n<N>_<mac>_load<L>``."""
    return models / f"n{config['n_agents']}_{config['mac']}_load{target_load:g}"


#: The columns of an ``--against`` row that say how both were evaluated (copies, target error, cap on the steps).
EVALUATION_KEYS = ("eval_copies", "eval_rel_stderr", "eval_max_steps")


@dataclasses.dataclass(frozen=True)
class AgainstTask:
    """One run against the searched rule of its point (a task of :func:`cnet_env.experiments.backends.run_tasks`)."""

    run_dir: str
    """The trained run."""
    searched_dir: str
    """The searched rule it is compared with."""
    seed: int
    """The evaluations' seed (both, ``training.evaluate --seed``)."""
    paired: bool
    """Also score both on one window with that seed (common random numbers)."""
    evaluation: tuple[int, float, int] = (128, 0.005, 1_000_000)
    """Copies, target relative standard error and cap on the steps of each evaluation (training.evaluate's)."""
    save_to: str | None = None
    """Write the row here as JSON once done, so that a rerun reuses it."""


def compare_against(task: AgainstTask) -> dict[str, Any]:
    """A run and the searched rule of its point, each evaluated as ``training.evaluate DIR --seed SEED`` does (its
    defaults: 128 copies to a relative error of 0.005), and, with ``paired``, both again on the common window of the
    two (:func:`cnet_env.evaluation.paired.evaluate_paired`): ``z = (run − searched)/√(se² + se²)`` and the paired
    difference run − searched with its standard error; the train walls from the summaries."""
    sides = {}
    for name, folder in (("searched", task.searched_dir), ("rl", task.run_dir)):
        run = load_trained(folder)
        n_copies, rel_stderr, max_steps = task.evaluation
        record = evaluate_run(folder, seed=task.seed, run=run, n_copies=n_copies, rel_stderr=rel_stderr,
                              max_steps=max_steps)
        summary = files.read_json(Path(folder) / "summary.json", keys=("wall_s_total",))
        sides[name] = (run, record, summary)
    (searched_run, searched, searched_summary), (rl_run, rl, rl_summary) = sides["searched"], sides["rl"]
    row: dict[str, Any] = {
        "n_agents": rl["config"]["n_agents"], "target_load": rl["target_load"],
        "rl_load": rl["load"], "rl_cost": rl["normalized_cost"], "rl_stderr": rl["stderr"],
        "searched_load": searched["load"], "searched_cost": searched["normalized_cost"],
        "searched_stderr": searched["stderr"],
        "z": (rl["normalized_cost"] - searched["normalized_cost"]) / math.hypot(rl["stderr"], searched["stderr"]),
        "rl_backoff": rl_summary.get("backoff"), "searched_backoff": searched_summary.get("backoff"),
        "rl_train_wall_s": rl_summary["wall_s_total"], "search_wall_s": searched_summary["wall_s_total"],
        "seed": task.seed, **dict(zip(EVALUATION_KEYS, task.evaluation, strict=True)), "run_dir": task.run_dir,
        "searched_dir": task.searched_dir}
    if task.paired:
        window = common_window([(ConsensusConfig.from_kwargs(**r["config"]).dt, r["warmup_steps"], r["steps"])
                                for r in (searched, rl)])
        _, differences = evaluate_paired([learned_contender(searched_run, searched), dataclasses.replace(
            learned_contender(rl_run, rl), name="rl")], n_copies=rl["n_copies"], seed=task.seed, window=window)
        paired = differences["rl"]
        row.update(paired_difference=paired.difference, paired_stderr=paired.stderr, z_paired=paired.z)
    row = files.jsonable(row)
    if task.save_to is not None:
        files.write_json(task.save_to, row)
    return row


def against_rows(folders: list[Path], models: Path, *, seed: int, paired: bool, workers: int = 1,
                 cache_dir: Path | None = None, evaluation: tuple[int, float, int] = AgainstTask.evaluation
                 ) -> list[dict[str, Any]]:
    """One row per run folder (of ``folders``, or of the sweeps among them) with a load budget: the run against the
    searched rule of its point in ``models`` (:func:`compare_against`); a row saved in ``cache_dir`` for the same
    run, rule, seed and pairing is reused.

    :raises FileNotFoundError: where a point has no searched rule in ``models``
    """
    tasks, rows = [], []
    for folder in _run_folders(folders):
        cfg = read_run_config(folder)
        if cfg.target_load is None:
            continue
        if not (folder / "summary.json").is_file():
            print(f"{folder}: left out, not finished (no summary.json)", file=sys.stderr)
            continue
        searched = searched_rule_dir(models, {"n_agents": cfg.env.n_agents, "mac": cfg.env.mac}, cfg.target_load)
        if not (searched / "summary.json").is_file():
            raise FileNotFoundError(f"{folder}: no searched rule at its point ({searched}/summary.json)")
        key = f"{folder.parent.name}_{folder.name}.json"
        save_to = None if cache_dir is None else cache_dir / key
        if save_to is not None and save_to.is_file():
            saved = files.read_json(save_to)
            wall = files.read_json(folder / "summary.json").get("wall_s_total")  # a retrained run walls anew
            if (saved.get("run_dir"), saved.get("searched_dir"), saved.get("seed"), "z_paired" in saved,
                    tuple(saved.get(k) for k in EVALUATION_KEYS), saved.get("rl_train_wall_s")) == (
                    str(folder), str(searched), seed, paired, evaluation, wall):
                rows.append(saved)
                continue
        tasks.append(AgainstTask(str(folder), str(searched), seed, paired, evaluation,
                                 None if save_to is None else str(save_to)))
    if cache_dir is not None:
        cache_dir.mkdir(parents=True, exist_ok=True)
    rows += backends.run_tasks(compare_against, tasks, workers=workers, description="against",
                               label=lambda task: task.run_dir)
    return sorted(rows, key=lambda r: (r["n_agents"], r["target_load"]))


def against_goal(rows: list[dict[str, Any]]) -> str:
    """The goal of the RL plane (issue 28): within 1 combined standard error of the searched rule or below at
    :data:`AGAINST_GOAL_POINTS` of the points, never above by more than :data:`AGAINST_MAX_Z`, no longer to train."""
    within = sum(r["z"] <= 1.0 for r in rows)
    worst = max(r["z"] for r in rows)
    faster = sum(r["rl_train_wall_s"] <= r["search_wall_s"] for r in rows)
    met = within >= AGAINST_GOAL_POINTS and worst <= AGAINST_MAX_Z and faster == len(rows)
    return (f"within 1 combined standard error of the searched rule or below at {within}/{len(rows)} points (goal "
            f">= {AGAINST_GOAL_POINTS} of 12), largest z {worst:+.2f} (goal <= {AGAINST_MAX_Z:g}), train wall <= the "
            f"search's at {faster}/{len(rows)}: goal {'met' if met else 'not met'}")


def against_markdown(rows: list[dict[str, Any]]) -> str:
    """The table of :func:`against_rows`."""
    paired = any(r.get("z_paired") is not None for r in rows)
    lines = ["| N | target | RL load | RL | searched load | searched | z |" + (" paired z |" if paired else "")
             + " RL window | search window | RL wall (s) | search wall (s) |",
             "|" + "---|" * (11 + paired)]
    for r in rows:
        zp = (" — |" if r.get("z_paired") is None else f" {r['z_paired']:+.2f} |") if paired else ""
        windows = " | ".join("—" if r.get(k) is None else f"{r[k]:g}" for k in ("rl_backoff", "searched_backoff"))
        lines.append(f"| {r['n_agents']} | {r['target_load']:g} | {r['rl_load']:.3f} | "
                     f"{plus_minus(r['rl_cost'], r['rl_stderr'])} | {r['searched_load']:.3f} | "
                     f"{plus_minus(r['searched_cost'], r['searched_stderr'])} | {r['z']:+.2f} |{zp} {windows} | "
                     f"{r['rl_train_wall_s']:.0f} | {r['search_wall_s']:.0f} |")
    return "\n".join(lines)


def _margin(row: dict[str, Any], prefix: str) -> float | None:
    """The margin over a reference in standard errors: the paired one where the row has it, else the unpaired."""
    paired = row.get(f"z_{prefix}_paired")
    return paired if paired is not None else row.get(f"z_{prefix}")


def plus_minus(cost: float | None, se: float | None) -> str:
    """``cost ± se`` to 3 decimals, a dash where there is no cost."""
    return "—" if cost is None else f"{cost:.3f} ± {se:.3f}"


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table: costs ± standard errors, margins in combined standard errors, the gap to the centralised one."""
    paired = any(r.get("z_et_cs_paired") is not None for r in rows)
    head = ("| N | target | load | learned | " + " | ".join(label for _, label in REFERENCES)
            + " | z vs TT / ET / ET-CS |" + (" paired z vs TT / ET / ET-CS |" if paired else "")
            + " gap to centralised |")
    lines = [head, "|" + "---|" * (4 + len(REFERENCES) + 2 + paired)]
    for r in rows:
        cells = []
        for prefix, _ in REFERENCES:
            cell = plus_minus(r.get(f"{prefix}_cost"), r.get(f"{prefix}_stderr"))
            if prefix == "et_cs" and r.get("et_cs_backoff") is not None:
                cell += f" (W = {r['et_cs_backoff']:.2g})"
            cells.append(cell)
        zs = " / ".join("—" if r.get(f"z_{p}") is None else f"{r[f'z_{p}']:+.1f}" for p in ("tt_tdma", "et", "et_cs"))
        if paired:
            zs += " | " + " / ".join("—" if r.get(f"z_{p}_paired") is None else f"{r[f'z_{p}_paired']:+.1f}"
                                     for p in ("tt_tdma", "et", "et_cs"))
        gap = "—" if r.get("gap_to_centralized") is None else f"{100 * r['gap_to_centralized']:+.1f} %"
        lines.append(f"| {r['n_agents']} | {r['target_load']:g} | {r['load']:.3f} | "
                     f"{plus_minus(r['learned_cost'], r['learned_stderr'])} | " + " | ".join(cells)
                     + f" | {zs} | {gap} |")
    return "\n".join(lines)


def plot(rows: list[dict[str, Any]], prefix: Path) -> list[Path]:
    """One PNG per N: every scheme's cost (± 1.96 standard errors) against its achieved load."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for n in sorted({r["n_agents"] for r in rows}):
        mine = [r for r in rows if r["n_agents"] == n]
        fig, ax = plt.subplots(figsize=(5.5, 4.0), dpi=120)
        series = [("learned", "learned (deterministic)", "k", "o")] + [
            (p, label, color, marker)
            for (p, label), color, marker in zip(REFERENCES, ("C0", "C3", "C2", "C4"), ("s", "v", "^", "D"),
                                                 strict=True)]
        for key, label, color, marker in series:
            points = sorted(((r["load"] if key == "learned" else r.get(f"{key}_load"), r.get(f"{key}_cost"),
                              r.get(f"{key}_stderr")) for r in mine), key=lambda t: (t[0] is None, t[0]))
            points = [p for p in points if p[0] is not None and p[1] is not None]
            if not points:
                continue
            xs, ys, es = zip(*points, strict=True)
            plot_cost_vs_load(ax, [Series(xs, ys, label, [1.96 * e for e in es], dict(
                color=color, marker=marker, ms=5, capsize=2, lw=1.2 if key != "learned" else 0))])
        ax.set_title(f"N = {n}, pure ALOHA: learned triggers and references")
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = prefix.with_name(f"{prefix.name}_n{n}.png")
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


@dataclasses.dataclass
class PlaneArgs:
    """Tabulate and plot the learned triggers of load sweeps against the references."""

    sweeps: Annotated[tuple[str, ...], tyro.conf.Positional, tyro.conf.arg(metavar="SWEEP_DIR")]
    """Sweep folders of training.sweep --target-loads ... --compare (one per N)."""
    csv: str | None = None
    """Write the rows here as CSV."""
    plots: str | None = None
    """Write <plots>_n<N>.png per N."""
    workers: int = 1
    """Run folders (not sweeps) compared at once, each in its own process."""
    cache_dir: str | None = None
    """Save each run folder's comparison here as it finishes, and reuse the saved ones (an interrupted table goes
    on where it stopped)."""
    against: str | None = None
    """Instead of the references: compare every run folder (given, or inside a given sweep folder) with the searched
    rule of its point in this folder (AGAINST/n<N>_<mac>_load<L>, e.g. models), both evaluated now as
    training.evaluate DIR --seed SEED does."""
    seed: int = 2027
    """With --against: the evaluations' seed."""
    paired: bool = True
    """With --against: also score each pair on their common window with that seed (common random numbers)."""
    eval_copies: int = 128
    """With --against: copies of each evaluation (training.evaluate's --n-copies)."""
    eval_rel_stderr: float = 0.005
    """With --against: target relative standard error of each evaluation (training.evaluate's --rel-stderr)."""
    eval_max_steps: int = 1_000_000
    """With --against: cap on the steps per copy of each evaluation (training.evaluate's --max-steps)."""


def _write_csv(path: str | None, rows: list[dict[str, Any]]) -> None:
    if path:
        columns = list(dict.fromkeys(k for r in rows for k in r))
        with open(path, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Command-line entry point (``python -m training.plane SWEEP_DIR ...``).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the rows
    """
    args = cli.parse(PlaneArgs, argv, prog=PROG, description=PlaneArgs.__doc__)
    if not args.sweeps:
        cli.error(PROG, "give one or more folders: SWEEP_DIR (training.sweep --target-loads ... --compare), a run "
                        "folder or a trigger in models/")
    if args.workers < 1:
        cli.error(PROG, f"--workers must be an integer >= 1, got {args.workers}")
    if args.csv:
        cli.output_file(PROG, "--csv", args.csv)
    if args.against is not None:
        cli.check_option(PROG, "--seed", args.seed, low=0, integer=True)
        cli.check_option(PROG, "--eval-copies", args.eval_copies, low=2, integer=True)
        cli.check_option(PROG, "--eval-rel-stderr", args.eval_rel_stderr, low=0.0, low_open=True)
        cli.check_option(PROG, "--eval-max-steps", args.eval_max_steps, low=1, integer=True)
        try:
            rows = against_rows([Path(s) for s in args.sweeps], Path(args.against), seed=args.seed,
                                paired=args.paired, workers=args.workers,
                                cache_dir=None if args.cache_dir is None else Path(args.cache_dir),
                                evaluation=(args.eval_copies, args.eval_rel_stderr, args.eval_max_steps))
        except (FileNotFoundError, files.DamagedFileError) as exc:
            cli.error(PROG, str(exc), usage=False)
        if not rows:
            cli.error(PROG, f"{', '.join(args.sweeps)}: no run folder with a load budget", usage=False)
        _write_csv(args.csv, rows)
        print(against_markdown(rows))
        print("\n" + against_goal(rows))
        return rows
    try:
        rows = plane_rows([Path(s) for s in args.sweeps], args.workers,
                          None if args.cache_dir is None else Path(args.cache_dir))
    except (FileNotFoundError, files.DamagedFileError) as exc:
        cli.error(PROG, str(exc), usage=False)
    if not rows:  # an empty table would read as a result
        cli.error(PROG, f"{', '.join(args.sweeps)}: no deterministic learned policy with a comparison in "
                        "comparison.json (run training.sweep with --compare)", usage=False)
    _write_csv(args.csv, rows)
    if args.plots:
        for path in plot(rows, Path(args.plots)):
            print(f"wrote {path}", file=sys.stderr)
    print(markdown(rows))
    met = [r for r in rows if all((_margin(r, p) or 0) >= GOAL_Z for p in ("tt_tdma", "et", "et_cs"))
           and r.get("gap_to_centralized") is not None and r["gap_to_centralized"] <= GOAL_CENTRAL_GAP]
    which = "paired standard errors" if any(r.get("z_et_cs_paired") is not None for r in rows) else \
        "combined standard errors"
    print(f"\ngoal (>= {GOAL_Z:g} {which} below TT/TDMA, ET and tuned ET-CS, within "
          f"{100 * GOAL_CENTRAL_GAP:.0f} % of the centralised scheduler) met at {len(met)}/{len(rows)} points")
    return rows


if __name__ == "__main__":
    main()
