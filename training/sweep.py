"""Sweep the communication penalty λ: one learned policy per λ, tracing its cost–load curve.

A larger λ makes transmissions dearer, so the learned policy sends less: each λ gives one point
(achieved load, normalised cost) of the learned policy in the paper's cost-versus-load plane. Every run is an
ordinary :mod:`training.train` run in ``OUTPUT_DIR/lambda_<λ>``; a finished run is not retrained, an
interrupted one is resumed. ``--target-loads`` instead trains one run per load budget
(``training.train --target-load``, in ``OUTPUT_DIR/load_<load>``). After training, each policy is evaluated
(deterministic and sampled actions) with :func:`cnet_env.evaluation.evaluate`, and — with ``--compare`` — set
beside the references at the load it achieves (:func:`cnet_env.experiments.references.references_at_load`, on the
learned system's N, τ, dt and channel): TT/TDMA, the paper's ET, ET with carrier sense with its backoff window tuned,
and the centralised scheduler.

Usage::

    python -m training.sweep --comm-costs 0.1 0.04 0.005 --output-dir runs/sweep --total-timesteps 5000000
    python -m training.sweep --output-dir runs/sweep --comm-costs 0.1 0.04 0.005 --compare   # + baselines
    python -m training.sweep --target-loads 0.2 0.4 0.6 0.8 --output-dir runs/loads --total-timesteps 8000000

Any :class:`~training.train.TrainConfig` flag (``--n-agents``, ``--mac``, ``--tau``, ``--dt``, ...) is passed
on to every run. Results: ``OUTPUT_DIR/sweep.json`` / ``sweep.csv`` (and ``comparison.json`` / ``.csv``).
Exit status 130/143 if a run was stopped by SIGINT/SIGTERM (its checkpoint is saved; rerun to resume).

Parallel runs (:mod:`cnet_env.experiments.backends`)::

    python -m training.sweep --comm-costs 0.1 0.04 --output-dir runs/sweep --workers 2 --torch-threads 1
    python -m training.sweep --comm-costs 0.1 0.04 --output-dir runs/sweep --backend ray --ray-address auto

Without ``--workers`` > 1 or ``--backend ray`` the runs go one after the other in this process; the tables are the
same on every backend (docs/distributed.md, "Sweeps on Ray", with retries and the shared ``--output-dir`` a
cluster needs).
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import torch

from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.cli import Flat
from cnet_env.experiments.references import EvalOptions, references_at_load
from cnet_env.sim.config import ConsensusConfig
from training.checkpoints import latest_checkpoint
from training.evaluate import evaluate_run, learned_contender
from training.ppo_run import ppo_checkpoint
from training.run_kinds import load_trained
from training.search import RULE_FILE
from training.search_state import search_checkpoint
from training.train import RunFolderError, TrainConfig, check_training_memory, train

PROG = "python -m training.sweep"


class SweepInterrupted(Exception):
    """A run of the sweep was stopped by a signal (its checkpoint is saved).

    :param summary: the run's summary (``exit_status`` 130/143)
    """

    def __init__(self, summary: dict[str, Any]) -> None:
        self.summary = summary
        super().__init__(f"interrupted by {summary.get('signal')}")


def _default_sweep_train() -> TrainConfig:
    return TrainConfig(output_dir="runs/sweep")


@dataclass
class SweepArgs:
    """Train one policy per communication penalty λ and evaluate each (optionally beside the baselines)."""

    comm_costs: tuple[float, ...] = ()
    """The λ values, one run each (OUTPUT_DIR/lambda_<λ>)."""
    target_loads: tuple[float, ...] = ()
    """Instead of --comm-costs: load budgets, one run each (training.train --target-load; OUTPUT_DIR/load_<load>)."""
    compare: bool = False
    """Also evaluate the baselines at each learned load."""
    sweep_eval_copies: int = 128
    """Copies per evaluation (learned policies and baselines)."""
    sweep_rel_stderr: float = 0.005
    """Target relative standard error of every evaluation."""
    sweep_seed: int = 12345
    """Seed of the evaluations (the same for every run: common random numbers across λ)."""
    sweep_max_steps: int = 1_000_000
    """Cap on the steps per copy of every evaluation (a warning says when one stopped there before its target)."""
    sweep_sampled: bool = True
    """Also evaluate (and compare) each policy with sampled actions, beside the deterministic ones."""
    backend: Literal["local", "ray"] = "local"
    """Where the runs go: this machine, or one Ray task per λ (and per comparison); the tables are the same."""
    ray_address: str | None = None
    """With --backend ray: the cluster to join (e.g. auto, HOST:6379, ray://HOST:10001); None starts a local Ray
    with --workers CPUs."""
    workers: int | None = None
    """Runs at once (default: locally 1, the runs one after the other in this process; on Ray the cluster's CPUs).
    Each run uses --torch-threads threads."""
    train: Annotated[TrainConfig, Flat] = field(default_factory=_default_sweep_train)
    """The runs' settings (every training.train flag; comm_cost and output_dir are set per run)."""


#: What a sweep varies: the fixed price λ (``comm_cost``) or the load budget (``target_load``).
SWEPT: tuple[str, ...] = ("comm_cost", "target_load")


def run_name(value: float, swept: str = "comm_cost") -> str:
    """Folder name of the run with penalty λ = ``value`` (``lambda_0.04``) or load budget ``value`` (``load_0.6``)."""
    return f"lambda_{value:g}" if swept == "comm_cost" else f"load_{value:g}"


def swept_config(base: TrainConfig, value: float, swept: str = "comm_cost") -> TrainConfig:
    """``base`` with the swept field (one of :data:`SWEPT`) set to ``value``."""
    if swept not in SWEPT:
        raise ValueError(f"swept must be one of {SWEPT}, got {swept!r}")
    if swept == "comm_cost":
        return base.replace_env(comm_cost=value)
    return dataclasses.replace(base, target_load=value)


def train_one(base: TrainConfig, value: float, sweep_dir: Path, swept: str = "comm_cost") -> Path:
    """Train (or resume, or skip if finished) the run of one λ or load budget.

    :param base: the config shared by all runs (its swept field and ``output_dir`` are replaced)
    :param value: λ, or the load budget, of this run
    :param sweep_dir: the sweep folder
    :param swept: ``comm_cost`` or ``target_load``
    :return: the run folder
    :raises SweepInterrupted: if the run was stopped by SIGINT/SIGTERM
    """
    run_dir = sweep_dir / run_name(value, swept)
    run_cfg = swept_config(base, value, swept)
    search = run_cfg.method == "search"
    rule = run_cfg.method in ("search", "ppo")  # a trainer whose result is a rule (trigger.json)
    trained = run_dir / "final" / (RULE_FILE if rule else "model.zip")
    if trained.exists() and (run_dir / "summary.json").exists():
        # a finished run is kept if it has its budget: generations for the search, agent-steps for PPO
        key, budget = ("generations", run_cfg.generations) if search else ("num_timesteps", run_cfg.timesteps)
        if files.read_json(run_dir / "summary.json", keys=(key,))[key] >= budget:
            return run_dir
    find = search_checkpoint if search else ppo_checkpoint if rule else latest_checkpoint
    resume = find(run_dir) is not None
    cfg = dataclasses.replace(run_cfg, output_dir=str(run_dir), resume=resume,
                              overwrite=base.overwrite and not resume, eval_after=False)
    summary = train(cfg)
    if summary["exit_status"]:
        raise SweepInterrupted(summary)
    return run_dir


def evaluate_sweep(run_dirs: list[Path], options: EvalOptions, *, sampled: bool = True) -> list[dict[str, Any]]:
    """Evaluate every run, with deterministic and (unless ``sampled`` is False) with sampled actions.

    :param run_dirs: run folders
    :param options: copies, target relative standard error, seed (the same for every run: common random numbers
        across λ), step cap and progress bar of every evaluation
    :param sampled: also evaluate with sampled actions (where the run's policy has a sampled form:
        ``samples_actions``; a search's rule has none)
    :return: one record per run and action mode (see :func:`training.evaluate.evaluate_run`)
    """
    records = []
    for run_dir in run_dirs:
        summary = files.read_json(run_dir / "summary.json")
        run = load_trained(run_dir, "final")
        for deterministic in (True, False) if sampled and run.samples_actions else (True,):
            mode = "deterministic" if deterministic else "sampled"
            with ProgressBar(options.max_steps, f"{run_dir.name} {mode}", disable=not options.progress) as bar:
                record = evaluate_run(run_dir, "final", n_copies=options.n_copies, rel_stderr=options.rel_stderr,
                                      seed=options.seed, deterministic=deterministic, max_steps=options.max_steps,
                                      progress=bar, run=run)
            cli.warn_if_imprecise(PROG, f"{run_dir.name}, {mode} actions", record["normalized_cost"],
                                  record["stderr"], options.rel_stderr)
            record["train_wall_s"] = summary.get("wall_s_total")
            record["env_share_of_learn"] = files.jsonable(summary.get("env_share_of_learn"))
            records.append(record)
    return records


def compare(records: list[dict[str, Any]], options: EvalOptions) -> list[dict[str, Any]]:
    """For each learned record, the baselines at its achieved load (one flat row per record).

    :param records: learned-policy records from :func:`evaluate_sweep`
    :param options: how every baseline is evaluated
    :return: rows with the learned figures and ``et_*``, ``et_cs_*``, ``tt_tdma_*`` columns
    """
    return [compare_record(record, options) for record in records]


def compare_record(record: dict[str, Any], options: EvalOptions | None = None, **fields: Any) -> dict[str, Any]:
    """One row of :func:`compare`: a learned record and the references at its achieved load
    (:func:`cnet_env.experiments.references.references_at_load`).

    :param record: a learned-policy record from :func:`evaluate_sweep`
    :param options: how every baseline is evaluated
    :param fields: instead of ``options``, its fields (``n_copies=…, rel_stderr=…``), as before it existed
    :return: the row (the learned figures alone where no baseline has this load)
    """
    options = EvalOptions(**{"prog": PROG, **fields}) if options is None else options
    config = ConsensusConfig.from_kwargs(**record["config"])
    learned = {"comm_cost": record["comm_cost"], "target_load": record.get("target_load"),
               "features": record.get("features"), "deterministic": record["deterministic"], "load": record["load"],
               "learned_cost": record["normalized_cost"], "learned_stderr": record["stderr"],
               "learned_loss_rate": record["loss_rate"]}
    if not 0.0 < record["load"] < config.tau / config.dt:
        # no ET threshold produces this load (a policy that never sends, or more than one start per step)
        return learned
    # the learned policy is scored again beside each reference on common random numbers (z_<reference>_paired)
    contender = learned_contender(load_trained(record["run_dir"], "final"), record, record["deterministic"])
    refs = references_at_load(config, record["load"], options=options,
                              paired_with=(contender, (record["warmup_steps"], record["steps"])))
    return files.jsonable({**learned, **flatten_references(refs, config)})


#: The columns of each reference in a comparison row (``<reference>_<column>``).
REFERENCE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("load", "load"), ("cost", "normalized_cost"), ("stderr", "stderr"), ("loss_rate", "loss_rate"),
    ("delta", "delta"), ("backoff", "backoff"), ("threshold", "threshold"), ("slot", "slot"),
    ("paired_difference", "paired_difference"), ("paired_stderr", "paired_stderr"),
    ("paired_unmoved_difference", "paired_unmoved_difference"), ("paired_load_slope", "paired_load_slope"),
)


def flatten_references(refs: dict[str, dict[str, Any] | None], config: ConsensusConfig) -> dict[str, Any]:
    """The records of :func:`~cnet_env.experiments.references.references_at_load` as flat columns ``et_cost``,
    ``et_cs_backoff``, ``tt_tdma_theory``, ``centralized_threshold``, …, with only the parameters each has."""
    row: dict[str, Any] = {}
    for name, record in refs.items():
        if record is None:
            continue
        prefix = "et" if name == f"et_{config.mac}" else name
        for column, key in REFERENCE_COLUMNS:
            if record.get(key) is not None:
                row[f"{prefix}_{column}"] = record[key]
        if record.get("theory") is not None:
            row[f"{prefix}_theory"] = record["theory"]
        if record.get("paired_difference") is not None:  # reference − learned on common random numbers
            row[f"z_{prefix}_paired"] = record.get("z_paired")
    return row


def write_table(path_stem: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows as ``<stem>.json`` and ``<stem>.csv`` (nested values JSON-encoded in the CSV, ``null`` and an
    empty cell for a number that does not exist)."""
    files.write_json(path_stem.with_suffix(".json"), rows)
    if not rows:
        return
    rows = files.jsonable(rows)
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path_stem.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: files.dumps(v, indent=None) if isinstance(v, (dict, list)) else v
                             for k, v in row.items()})


def _num(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def _cell(row: dict[str, Any], prefix: str) -> str:
    if f"{prefix}_cost" not in row:
        return "—"
    return (f"{_num(row[f'{prefix}_cost'], '.3f')}±{_num(row.get(f'{prefix}_stderr'), '.3f')} "
            f"({_num(row.get(f'{prefix}_load'), '.3f')})")


def format_comparison(rows: list[dict[str, Any]]) -> str:
    """The comparison as a plain-text table: cost ± standard error (achieved load) of each scheme."""
    names = (("et", "ET"), ("et_cs", "ET-CS tuned"), ("tt_tdma", "TT/TDMA"), ("centralized", "centralised"))
    header = f"{'λ/target':>9} {'act':>5} {'load':>6} {'learned':>14} " + " ".join(f"{label:>22}" for _, label in names)
    lines = [header]
    for r in rows:
        swept = r["target_load"] if r.get("target_load") is not None else r["comm_cost"]
        learned = f"{_num(r['learned_cost'], '.3f')}±{_num(r['learned_stderr'], '.3f')}"
        line = f"{swept:>9g} {'det' if r['deterministic'] else 'samp':>5} {r['load']:>6.3f} {learned:>14} "
        if "et_cost" not in r:
            lines.append(line + " (no baseline at this load)")
            continue
        lines.append(line + " ".join(f"{_cell(r, prefix):>22}" for prefix, _ in names))
    return "\n".join(lines)


# ======================================================================================== parallel runs
@contextlib.contextmanager
def _working_directory(path: str) -> Iterator[None]:
    """Run a task in the sweep's working directory (a worker starts elsewhere), so relative folders, and the
    paths written into the records, are the same as in the calling process."""
    before = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(before)


@dataclass(frozen=True)
class LambdaTask:
    """One λ of the sweep as a task of :func:`cnet_env.experiments.backends.run_tasks` (picklable)."""

    index: int
    """Its position in ``--comm-costs`` (or ``--target-loads``)."""
    comm_cost: float
    """λ, or the load budget where ``swept`` is ``target_load``."""
    base: TrainConfig
    """The runs' shared config (the run's seed is its ``seed``, as for a run in the calling process)."""
    sweep_dir: str
    """The sweep folder, as given."""
    cwd: str
    """The calling process's working directory."""
    evaluation: EvalOptions
    """How the run is evaluated (without progress bars)."""
    swept: str = "comm_cost"
    """What ``comm_cost`` holds: λ, or a load budget (``target_load``)."""
    sampled: bool = True
    """Also evaluate with sampled actions."""


def run_lambda(task: LambdaTask) -> dict[str, Any]:
    """Train (or resume, or skip) one λ's run and evaluate it: the body of one parallel task.

    :param task: the λ
    :return: ``{"records": [deterministic, sampled]}``, or ``{"interrupted": summary}`` if the run was stopped by a
        signal (its checkpoint is saved)
    """
    with _working_directory(task.cwd):
        try:
            run_dir = train_one(task.base, task.comm_cost, Path(task.sweep_dir), task.swept)
        except SweepInterrupted as stop:
            return {"interrupted": stop.summary}
        return {"records": evaluate_sweep([run_dir], task.evaluation, sampled=task.sampled)}


@dataclass(frozen=True)
class CompareTask:
    """The baselines of one learned record as a task of :func:`cnet_env.experiments.backends.run_tasks` (picklable)."""

    index: int
    """Its position among the records."""
    record: dict[str, Any]
    """The learned record (from :func:`evaluate_sweep`)."""
    evaluation: EvalOptions
    """How its baselines are evaluated (without progress bars)."""


def compare_task(task: CompareTask) -> dict[str, Any]:
    """:func:`compare_record` of one record, without progress bars: the body of one parallel task."""
    return compare_record(task.record, task.evaluation)


def _parallel(args: SweepArgs) -> bool:
    """Whether the sweep runs its λ as tasks (``--backend ray``, or local with ``--workers`` > 1)."""
    return args.backend == "ray" or (args.workers or 1) > 1


def _task_label(task: LambdaTask | CompareTask) -> str:
    """A task as messages name it: its λ (and the action mode of a comparison)."""
    if isinstance(task, LambdaTask):
        return f"{'lambda' if task.swept == 'comm_cost' else 'target_load'}={task.comm_cost:g}"
    mode = "deterministic" if task.record["deterministic"] else "sampled"
    return f"lambda={task.record['comm_cost']:g}, {mode}"


def _run_tasks(args: SweepArgs, fn: Any, tasks: list[Any], description: str, progress: bool) -> list[Any]:
    """:func:`cnet_env.experiments.backends.run_tasks` with the sweep's backend options; failures end the command."""
    try:
        return backends.run_tasks(fn, tasks, backend=args.backend, ray_address=args.ray_address,
                                  workers=args.workers, progress=progress, description=description,
                                  label=_task_label)
    except backends.BackendUnavailableError as exc:
        cli.error(PROG, f"--backend {args.backend}: {exc}", usage=False)
    except backends.TaskFailedError as exc:
        print(f"{PROG}: error: {exc.details()}", file=sys.stderr)
        raise SystemExit(1) from exc


def run_command(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse the command line, train, evaluate and compare; see the module docstring.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: ``{"records", "comparison" (with --compare), "exit_status"}``
    """
    args = cli.parse(SweepArgs, argv, prog=PROG, description=__doc__.split("\n\n")[0])
    cli.one_line_warnings(PROG)
    # the parallel tasks' evaluations draw no bars (they would interleave); those in this process may
    evaluation = cli.build_or_exit(
        PROG, EvalOptions, {"n_copies": "--sweep-eval-copies", "rel_stderr": "--sweep-rel-stderr",
                            "seed": "--sweep-seed", "max_steps": "--sweep-max-steps"},
        n_copies=args.sweep_eval_copies, rel_stderr=args.sweep_rel_stderr, seed=args.sweep_seed,
        max_steps=args.sweep_max_steps, progress=False, prog=PROG)
    if args.workers is not None and args.workers < 1:
        cli.error(PROG, f"--workers must be an integer >= 1, got {args.workers}")
    if args.ray_address is not None and args.backend != "ray":
        cli.error(PROG, f"--ray-address {args.ray_address} needs --backend ray")
    if bool(args.comm_costs) == bool(args.target_loads):
        cli.error(PROG, "give the runs' values with exactly one of --comm-costs and --target-loads")
    swept = "comm_cost" if args.comm_costs else "target_load"
    values = args.comm_costs or args.target_loads
    base = args.train
    try:  # the runs' configs, validated before anything trains
        for value in values:
            check_training_memory(swept_config(base, value, swept))
    except ValueError as exc:
        cli.error(PROG, str(exc))
    # the evaluations' policy networks (and training, which sets it again) run on --torch-threads threads
    torch.set_num_threads(base.torch_threads)
    sweep_dir = Path(base.output_dir)
    try:
        sweep_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # a file of that name, a file on the way, no permission
        cli.error(PROG, f"--output-dir {base.output_dir}: cannot create the sweep folder ({exc})", usage=False)
    shown = dataclasses.replace(evaluation, progress=base.progress_bar)

    if _parallel(args):
        # the runs' own bars would interleave: one bar over the runs instead
        quiet = dataclasses.replace(base, progress_bar=False)
        tasks = [LambdaTask(i, value, quiet, str(sweep_dir), os.getcwd(), evaluation, swept, args.sweep_sampled)
                 for i, value in enumerate(values)]
        outputs = _run_tasks(args, run_lambda, tasks, "sweep", base.progress_bar)
        stopped = [out["interrupted"] for out in outputs if "interrupted" in out]
        if stopped:
            print(f"sweep stopped: {len(stopped)} run(s) interrupted by {stopped[0].get('signal')}; rerun the same "
                  "command to resume", file=sys.stderr)
            return {"records": [], "exit_status": stopped[0]["exit_status"]}
        records = [record for out in outputs for record in out["records"]]
    else:
        try:
            run_dirs = [train_one(base, value, sweep_dir, swept) for value in values]
        except SweepInterrupted as stop:
            print(f"sweep stopped: {stop}; rerun the same command to resume", file=sys.stderr)
            return {"records": [], "exit_status": stop.summary["exit_status"]}
        except (RunFolderError, files.DamagedFileError, FileNotFoundError) as exc:
            cli.error(PROG, str(exc), usage=False)
        records = evaluate_sweep(run_dirs, shown, sampled=args.sweep_sampled)
    write_table(sweep_dir / "sweep", records)
    for r in records:
        swept_label = f"λ={r['comm_cost']:<8g}" if swept == "comm_cost" else f"target={r['target_load']:<6g}"
        print(f"{swept_label} {'det ' if r['deterministic'] else 'samp'} load {_num(r['load'], '.4f')}  "
              f"cost {_num(r['normalized_cost'], '.4f')} ± {_num(r['stderr'], '.4f')}  "
              f"loss {_num(r['loss_rate'], '.4f')}")
    out: dict[str, Any] = {"records": records, "exit_status": 0}
    if args.compare and _parallel(args):
        rows = _run_tasks(args, compare_task, [CompareTask(i, record, evaluation) for i, record in enumerate(records)],
                          "compare", base.progress_bar)
    elif args.compare:
        rows = compare(records, shown)
    if args.compare:
        write_table(sweep_dir / "comparison", rows)
        print(format_comparison(rows))
        out["comparison"] = rows
    return out


def main(argv: list[str] | None = None) -> int:
    """Command-line entry point (``python -m training.sweep --comm-costs ... [TrainConfig flags]``).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit status (130/143 if a run was stopped by a signal)
    """
    return int(run_command(argv)["exit_status"])


if __name__ == "__main__":
    sys.exit(main())
