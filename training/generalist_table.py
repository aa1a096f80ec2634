"""The generalist's table: one conditioned trigger at every (N, L) of a grid, beside tuned ET-CS at its load and
the per-point specialist of the learned plane where one exists.

Each cell (:func:`score_cell`, one task of :func:`cnet_env.experiments.backends.run_tasks`, saved under
``--cells-dir`` as it finishes) places the trigger at (N, L) and scores it beside tuned ET-CS at the load it
reached, paired; the protocol is docs/learned-triggers.md's ("The table").

The verdicts printed at the end are those the generalist is judged by:

* at a cell with a specialist: the generalist's cost within :data:`SPECIALIST_MARGIN` (2 %) of it;
* at every other cell (a team size or a load no specialist was trained at): at or below tuned ET-CS within
  :data:`UNSEEN_Z` (1) standard error, at :data:`UNSEEN_SHARE` (80 %) of them or more (the paired standard error
  where the cell has it, else the combined one);
* at every cell: the achieved load within :data:`LOAD_TOLERANCE` (0.03) of L.

Usage::

    python -m training.generalist_table models/generalist_aloha --workers 2 --csv docs/data/generalist_table.csv
    --cells-dir runs/generalist_table
"""

from __future__ import annotations

import csv
import dataclasses
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.references import EvalOptions, et_cs_tuned_at_load, pair_with_references
from training import manifest
from training.evaluate import evaluate_run, learned_contender
from training.generalist import PLACEMENT_COPIES, load_generalist_run
from training.plane import plus_minus

__all__ = ["SPECIALIST_MARGIN", "UNSEEN_Z", "UNSEEN_SHARE", "LOAD_TOLERANCE", "CellTask", "score_cell", "table_rows",
           "verdicts", "markdown", "main"]

PROG = "python -m training.generalist_table"
#: Largest excess over the per-point specialist allowed at a cell that has one (relative).
SPECIALIST_MARGIN = 0.02
#: A cell without a specialist is "at or below tuned ET-CS" where z = (ET-CS − generalist)/SE >= −UNSEEN_Z.
UNSEEN_Z = 1.0
#: The share of cells without a specialist that must be at or below tuned ET-CS.
UNSEEN_SHARE = 0.8
#: Largest distance of the achieved load from the budget.
LOAD_TOLERANCE = 0.03


@dataclass(frozen=True)
class CellTask:
    """One cell of the table (a task for :func:`cnet_env.experiments.backends.run_tasks`)."""

    index: int
    """The cell's position in the table."""
    model: str
    """The generalist's run folder."""
    n_agents: int
    """N."""
    target_load: float
    """L."""
    evaluation: EvalOptions
    """How every evaluation of the cell runs (its copies, target error, seed and step cap; no progress bars)."""
    save_to: str | None = None
    """Write the cell here as JSON once scored (with ``settings``), so that a rerun reuses it."""
    settings: dict[str, Any] | None = None
    """The table's settings, saved with the cell (a saved cell is reused only under the same settings)."""


def score_cell(task: CellTask) -> dict[str, Any]:
    """The generalist placed at the cell, and tuned ET-CS at the load it reached (module level: a worker imports
    it by name)."""
    import time

    tick = time.perf_counter()
    options = task.evaluation
    assert isinstance(options.seed, int)  # the table's --seed
    placed = load_generalist_run(task.model).at(task.n_agents, task.target_load, seed=options.seed)
    record = evaluate_run(task.model, n_copies=options.n_copies, rel_stderr=options.rel_stderr, seed=options.seed,
                          max_steps=options.max_steps, overrides={"n_agents": task.n_agents}, run=placed)
    reference = et_cs_tuned_at_load(placed.env_config, record["load"], options=options)
    pair_with_references(placed.env_config, {"et_cs": reference}, learned_contender(placed, record),
                         (placed.env_config.dt, record["warmup_steps"], record["steps"]), options=options)
    calibration = placed.calibration or {}
    cell = {"n_agents": task.n_agents, "target_load": task.target_load, "load": record["load"],
            "cost": record["normalized_cost"], "stderr": record["stderr"],
            "calibration_evaluations": len(calibration.get("evaluations", ())),
            "calibration_wall_s": calibration.get("wall_s"), "log_delta": calibration.get("log_delta"),
            "guess_log_delta": calibration.get("guess_log_delta"),
            "et_cs_cost": reference["normalized_cost"], "et_cs_stderr": reference["stderr"],
            "et_cs_load": reference["load"], "et_cs_backoff": reference["backoff"],
            "et_cs_paired_difference": reference["paired_difference"],
            "et_cs_paired_stderr": reference["paired_stderr"],
            "z_et_cs_paired": reference["z_paired"], "wall_s": time.perf_counter() - tick}
    if task.save_to is not None:
        files.write_json(task.save_to, {**cell, "settings": task.settings})
    return cell


def _specialist(n_agents: int, target_load: float) -> dict[str, Any] | None:
    path = manifest.MODELS_DIR / f"n{n_agents}_aloha_load{target_load:g}" / "final" / "evaluation.json"
    if not path.is_file():
        return None
    stored = files.read_json(path, keys=("normalized_cost", "stderr", "load"))
    return {"specialist_cost": stored["normalized_cost"], "specialist_stderr": stored["stderr"],
            "specialist_load": stored["load"]}


def table_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The cells with the specialist's stored evaluation and the margins added."""
    rows = []
    for cell in cells:
        row = dict(cell)
        row["z_et_cs"] = (cell["et_cs_cost"] - cell["cost"]) / math.hypot(cell["et_cs_stderr"], cell["stderr"])
        row["load_error"] = cell["load"] - cell["target_load"]
        specialist = _specialist(cell["n_agents"], cell["target_load"])
        row.update(specialist or {"specialist_cost": None, "specialist_stderr": None, "specialist_load": None})
        row["vs_specialist"] = cell["cost"] / specialist["specialist_cost"] - 1.0 if specialist else None
        # the paired columns last, after those of a table of an earlier version (None in a cell saved by one)
        for key in ("et_cs_paired_difference", "et_cs_paired_stderr", "z_et_cs_paired"):
            row[key] = row.pop(key, None)
        rows.append(row)
    return sorted(rows, key=lambda r: (r["n_agents"], r["target_load"]))


def _margin(row: dict[str, Any]) -> float:
    """z vs tuned ET-CS: the paired one where the row has it, else the combined one."""
    return row["z_et_cs"] if row.get("z_et_cs_paired") is None else row["z_et_cs_paired"]


def verdicts(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The three counts of the module docstring."""
    seen = [r for r in rows if r["vs_specialist"] is not None]
    unseen = [r for r in rows if r["vs_specialist"] is None]
    return {"seen": len(seen), "seen_within": sum(r["vs_specialist"] <= SPECIALIST_MARGIN for r in seen),
            "unseen": len(unseen), "unseen_at_or_below": sum(_margin(r) >= -UNSEEN_Z for r in unseen),
            "cells": len(rows), "load_within": sum(abs(r["load_error"]) <= LOAD_TOLERANCE for r in rows),
            "worst_load_error": max((abs(r["load_error"]) for r in rows), default=None)}


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table as Markdown, one row per cell."""
    lines = ["| N | L | load | generalist | tuned ET-CS (W) | z vs ET-CS | paired z | specialist | vs specialist |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        versus = "—" if r["vs_specialist"] is None else f"{100 * r['vs_specialist']:+.1f} %"
        paired = "—" if r.get("z_et_cs_paired") is None else f"{r['z_et_cs_paired']:+.1f}"
        lines.append(f"| {r['n_agents']} | {r['target_load']:g} | {r['load']:.3f} | "
                     f"{plus_minus(r['cost'], r['stderr'])} | "
                     f"{plus_minus(r['et_cs_cost'], r['et_cs_stderr'])} ({r['et_cs_backoff']:.2g}) | "
                     f"{r['z_et_cs']:+.1f} | {paired} | {plus_minus(r['specialist_cost'], r['specialist_stderr'])} | "
                     f"{versus} |")
    return "\n".join(lines)


@dataclasses.dataclass
class TableArgs:
    """Score a conditioned trigger on a grid of team sizes and load budgets, beside tuned ET-CS and the specialists."""

    model: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="MODEL")]
    """A run folder of training.generalist, or a name in models/."""
    n_agents: tuple[int, ...] = (2, 6, 12, 24, 48, 72)
    """Team sizes N."""
    loads: tuple[float, ...] = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8)
    """Load budgets L."""
    n_copies: int = 128
    """Copies of every evaluation."""
    rel_stderr: float = 0.0035
    """Target relative standard error (the plane's)."""
    seed: int = 12345
    """Seed of every evaluation (the plane's)."""
    max_steps: int = 1_000_000
    """Cap on steps per copy."""
    workers: int = 1
    """Cells scored at once (local processes)."""
    cells_dir: str | None = None
    """Save every finished cell here as JSON and reuse the saved ones (resume)."""
    csv: str | None = None
    """Write the rows here as CSV."""


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Command-line entry point (``python -m training.generalist_table MODEL ...``).

    :return: the rows
    """
    args = cli.parse(TableArgs, argv, prog=PROG, description=TableArgs.__doc__)
    cli.one_line_warnings(PROG)
    for n in args.n_agents:
        if n < 2:
            cli.error(PROG, f"--n-agents must be integers >= 2, got {n}")
    for load in args.loads:
        if not 0.0 < load <= 1.0:
            cli.error(PROG, f"--loads must lie in (0, 1], got {load}")
    # here, not in the cells: a cell that fails is retried (run_tasks), each try after its calibration's runs
    evaluation = cli.build_or_exit(PROG, EvalOptions, n_copies=args.n_copies, rel_stderr=args.rel_stderr,
                                   seed=args.seed, max_steps=args.max_steps, progress=False)
    cli.check_option(PROG, "--workers", args.workers, low=1, integer=True)
    if args.cells_dir:
        cli.output_folder(PROG, "--cells-dir", args.cells_dir)
    if args.csv:
        cli.output_file(PROG, "--csv", args.csv)
    try:
        model = str(manifest.model_path(args.model))
        # the largest team's runs (the calibration's copies or the evaluation's) fit in memory
        load_generalist_run(model).check_size(max(args.n_agents), max(args.n_copies, PLACEMENT_COPIES))
    except (FileNotFoundError, files.DamagedFileError) as exc:
        cli.error(PROG, str(exc), usage=False)
    except ValueError as exc:
        cli.error(PROG, str(exc))
    cells_dir = Path(args.cells_dir) if args.cells_dir else None
    settings = {"model": model, "n_copies": args.n_copies, "rel_stderr": args.rel_stderr, "seed": args.seed,
                "max_steps": args.max_steps}
    cells = [(n, load) for n in args.n_agents for load in args.loads]
    tasks = [CellTask(i, model, n, load, evaluation,
                      None if cells_dir is None else str(cells_dir / f"n{n}_load{load:g}.json"), settings)
             for i, (n, load) in enumerate(cells)]
    done: dict[int, dict[str, Any]] = {}
    for task in tasks:
        if task.save_to is not None and Path(task.save_to).is_file():
            cell = files.read_json(task.save_to)
            if cell.pop("settings", None) == settings:
                done[task.index] = cell
    todo = [t for t in tasks if t.index not in done]
    # the largest teams first, so that the workers stay busy to the end
    order = sorted(range(len(todo)), key=lambda i: -todo[i].n_agents)
    for task, cell in zip(todo, backends.run_tasks(score_cell, todo, workers=args.workers, order=order,
                                          description="generalist cells"), strict=True):
        done[task.index] = cell
    rows = table_rows([done[t.index] for t in tasks])
    if args.csv:
        with open(args.csv, "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
            writer.writeheader()
            writer.writerows(rows)
    print(markdown(rows))
    v = verdicts(rows)
    print(f"\nwith a specialist: within {100 * SPECIALIST_MARGIN:g} % of it at {v['seen_within']}/{v['seen']}; "
          f"without: at or below tuned ET-CS (z >= -{UNSEEN_Z:g}, paired where the cells have it) at "
          f"{v['unseen_at_or_below']}/{v['unseen']} "
          f"(goal {100 * UNSEEN_SHARE:g} %); load within {LOAD_TOLERANCE:g} of L at {v['load_within']}/{v['cells']} "
          f"(worst {v['worst_load_error']:.4f})", file=sys.stdout)
    return rows


if __name__ == "__main__":
    main()
