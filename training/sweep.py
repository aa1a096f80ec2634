"""Sweep the communication penalty λ: one learned policy per λ, tracing its cost–load curve.

A larger λ makes transmissions dearer, so the learned policy sends less: each λ gives one point
(achieved load, normalised cost) of the learned policy in the paper's cost-versus-load plane. Every run is an
ordinary :mod:`training.train` run in ``OUTPUT_DIR/lambda_<λ>``; a finished run is not retrained, an
interrupted one is resumed. After training, each policy is evaluated (deterministic and sampled actions) with
:func:`cnet_env.evaluation.evaluate`, and — with ``--compare`` — set beside the baselines at the load it
achieves. Every baseline is built by :func:`cnet_env.sweeps.build_point` and scored by
:func:`cnet_env.sweeps.run_point` (the path of ``python -m baselines.evaluate``), on the learned system's N, τ
and dt:

* ET: ``build_point("et", mac, N, load)`` (Δ for that load), on the learned policy's channel;
* ET with carrier sense: ``build_point("et_cs", …)``, its nominal load adjusted until the achieved load matches;
* TT/TDMA: Theorem 3, 1/(2ρ) + 1, and ``build_point("tt", "tdma", N, load)`` (the slot nearest to τ/load).

Usage::

    python -m training.sweep --comm-costs 0.1 0.04 0.005 --output-dir runs/sweep --total-timesteps 5000000
    python -m training.sweep --output-dir runs/sweep --comm-costs 0.1 0.04 0.005 --compare   # + baselines

Any :class:`~training.train.TrainConfig` flag (``--n-agents``, ``--mac``, ``--tau``, ``--dt``, ...) is passed
on to every run. Results: ``OUTPUT_DIR/sweep.json`` / ``sweep.csv`` (and ``comparison.json`` / ``.csv``).
Exit status 130/143 if a run was stopped by SIGINT/SIGTERM (its checkpoint is saved; rerun to resume).

Parallel runs (:mod:`cnet_env.backends`)::

    python -m training.sweep --comm-costs 0.1 0.04 --output-dir runs/sweep --workers 2 --torch-threads 1
    python -m training.sweep --comm-costs 0.1 0.04 --output-dir runs/sweep --backend ray --ray-address auto

By default the runs go one after the other in this process. With ``--workers`` > 1 or ``--backend ray``, each λ
is one task (training, then its two evaluations), and with ``--compare`` each learned record's baselines are one
more task; every task has the seeds it would have in this process (the run's ``--seed``, the evaluations'
``--sweep-seed``), so the tables are the same whichever backend and however many workers. A failed task is
retried, then reported (exit status 1), never left out. On a cluster, ``--output-dir`` must be a folder every
node sees at the same path (a shared file system): each run is written by the node that trains it.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from cnet_env import backends, cli, theory
from cnet_env.cli import Flat
from cnet_env.channels import channel_class
from cnet_env.config import ConsensusConfig
from cnet_env.sweeps import build_point, run_point
from training.checkpoints import latest_checkpoint
from training.evaluate import evaluate_run
from training.train import RunFolderError, TrainConfig, train

PROG = "python -m training.sweep"

#: ET with carrier sense is re-run until its achieved load is within this relative distance of the learned one.
ET_CS_LOAD_MATCH_RTOL = 0.01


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

    comm_costs: tuple[float, ...]
    """The λ values, one run each."""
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


def run_name(comm_cost: float) -> str:
    """Folder name of the run with penalty ``comm_cost`` (``lambda_0.04``)."""
    return f"lambda_{comm_cost:g}"


def train_one(base: TrainConfig, comm_cost: float, sweep_dir: Path) -> Path:
    """Train (or resume, or skip if finished) the run of one λ.

    :param base: the config shared by all runs (its ``comm_cost`` and ``output_dir`` are replaced)
    :param comm_cost: λ of this run
    :param sweep_dir: the sweep folder
    :return: the run folder
    :raises SweepInterrupted: if the run was stopped by SIGINT/SIGTERM
    """
    run_dir = sweep_dir / run_name(comm_cost)
    finished = (run_dir / "final" / "model.zip").exists() and (run_dir / "summary.json").exists()
    if finished:
        done = cli.read_json(run_dir / "summary.json", keys=("num_timesteps",))["num_timesteps"]
        if done >= base.total_timesteps:
            return run_dir
    resume = latest_checkpoint(run_dir) is not None
    cfg = dataclasses.replace(base.replace_env(comm_cost=comm_cost), output_dir=str(run_dir), resume=resume,
                              overwrite=base.overwrite and not resume, eval_after=False)
    summary = train(cfg)
    if summary["exit_status"]:
        raise SweepInterrupted(summary)
    return run_dir


def evaluate_sweep(run_dirs: list[Path], *, n_copies: int, rel_stderr: float, seed: int,
                   max_steps: int = 1_000_000, progress: bool = True) -> list[dict[str, Any]]:
    """Evaluate every run, with deterministic and with sampled actions.

    :param run_dirs: run folders
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed (the same for every run: common random numbers across λ)
    :param max_steps: cap on the steps per copy
    :param progress: draw a progress bar for an evaluation that takes more than a few seconds
    :return: one record per run and action mode (see :func:`training.evaluate.evaluate_run`)
    """
    records = []
    for run_dir in run_dirs:
        summary = cli.read_json(run_dir / "summary.json")
        for deterministic in (True, False):
            mode = "deterministic" if deterministic else "sampled"
            with cli.EvaluationProgress(max_steps, f"{run_dir.name} {mode}", disable=not progress) as bar:
                record = evaluate_run(run_dir, "final", n_copies=n_copies, rel_stderr=rel_stderr, seed=seed,
                                      deterministic=deterministic, max_steps=max_steps, progress=bar)
            cli.warn_if_imprecise(PROG, f"{run_dir.name}, {mode} actions", record["normalized_cost"],
                                  record["stderr"], rel_stderr)
            record["train_wall_s"] = summary.get("wall_s_total")
            record["env_share_of_learn"] = cli.jsonable(summary.get("env_share_of_learn"))
            records.append(record)
    return records


def _score(point: Any, *, n_copies: int, rel_stderr: float, seed: int, max_steps: int, what: str,
           progress: bool = True) -> dict[str, Any]:
    """:func:`cnet_env.sweeps.run_point` of one baseline, with a progress bar if it takes more than a few seconds
    and a warning if it missed its error target."""
    with cli.EvaluationProgress(max_steps, what, disable=not progress) as bar:
        record = run_point(point, seed=seed, target_rel_stderr=rel_stderr, n_copies=n_copies, max_steps=max_steps,
                           **cli.progress_kwargs(run_point, bar))
    cli.warn_if_imprecise(PROG, what, record["normalized_cost"], record["stderr"], rel_stderr)
    return record


def _channel_kwargs(config: ConsensusConfig) -> dict[str, Any]:
    """``build_point`` keywords that keep the learned system's channel (its Bernoulli loss probability)."""
    independent = channel_class(config.mac).loss_model == "independent"
    return {"loss_prob": config.loss_prob} if independent else {}


def et_carrier_sense_at_load(config: ConsensusConfig, load: float, *, n_copies: int, rel_stderr: float, seed: int,
                             max_steps: int = 1_000_000, iterations: int = 4,
                             tolerance: float = ET_CS_LOAD_MATCH_RTOL, progress: bool = True) -> dict[str, Any]:
    """ET with carrier sense whose achieved load matches ``load``: ``build_point("et_cs", …)`` at an adjusted ρ.

    Carrier sense defers and cancels triggers, so its achieved load is below the nominal ρ that sets its Δ; each
    iteration scales the nominal ρ by target/achieved (the load is about proportional to it) and runs again.

    :param config: the learned system (N, τ, dt, channel)
    :param load: target load
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :param max_steps: cap on the steps per copy
    :param iterations: at most this many evaluations
    :param tolerance: stop when the relative load mismatch is below this
    :param progress: draw a progress bar for an evaluation that takes more than a few seconds
    :return: the :func:`~cnet_env.sweeps.run_point` record of the last evaluation, with ``target_load``
    """
    rho = load
    record: dict[str, Any] = {}
    for _ in range(iterations):
        point = build_point("et_cs", config.mac, config.n_agents, rho, tau=config.tau, dt=config.dt, grid=True,
                            **_channel_kwargs(config))
        record = _score(point, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed, max_steps=max_steps,
                        what=f"ET-CS at load {load:.4g}", progress=progress)
        record["target_load"] = load
        if record["load"] <= 0 or abs(record["load"] / load - 1.0) < tolerance:
            break
        rho *= load / record["load"]
    return record


def baselines_at_load(config: ConsensusConfig, load: float, *, n_copies: int, rel_stderr: float, seed: int,
                      max_steps: int = 1_000_000, progress: bool = True) -> dict[str, Any]:
    """ET, ET with carrier sense and TT/TDMA (theory and simulation) at one achieved load.

    :param config: the learned policy's system (N, τ, dt; its channel is used for the ET policies)
    :param load: the load to match
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :param max_steps: cap on the steps per copy
    :param progress: draw a progress bar for an evaluation that takes more than a few seconds
    :return: ``{"et": record, "et_cs": record, "tt_tdma_theory": float, "tt_tdma": record}`` (records of
        :func:`cnet_env.sweeps.run_point`)
    """
    # the learned policy lives on its grid: every baseline is scored on the same grid (grid=True)
    point = build_point("et", config.mac, config.n_agents, load, tau=config.tau, dt=config.dt, grid=True,
                        **_channel_kwargs(config))
    out: dict[str, Any] = {"et": _score(point, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed,
                                        max_steps=max_steps, what=f"ET at load {load:.4g}", progress=progress)}
    out["et_cs"] = et_carrier_sense_at_load(config, load, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed,
                                            max_steps=max_steps, progress=progress)
    out["tt_tdma_theory"] = float(theory.tt_tdma_cost(load)) if load <= 1.0 else math.inf
    if load <= 1.0:
        point = build_point("tt", "tdma", config.n_agents, load, tau=config.tau, dt=config.dt, grid=True)
        out["tt_tdma"] = _score(point, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed, max_steps=max_steps,
                                what=f"TT/TDMA at load {load:.4g}", progress=progress)
    return out


def compare(records: list[dict[str, Any]], *, n_copies: int, rel_stderr: float, seed: int,
            max_steps: int = 1_000_000, progress: bool = True) -> list[dict[str, Any]]:
    """For each learned record, the baselines at its achieved load (one flat row per record).

    :param records: learned-policy records from :func:`evaluate_sweep`
    :param n_copies: copies per baseline evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :param max_steps: cap on the steps per copy
    :param progress: draw a progress bar for an evaluation that takes more than a few seconds
    :return: rows with the learned figures and ``et_*``, ``et_cs_*``, ``tt_tdma_*`` columns
    """
    return [compare_record(record, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed, max_steps=max_steps,
                           progress=progress) for record in records]


def compare_record(record: dict[str, Any], *, n_copies: int, rel_stderr: float, seed: int,
                   max_steps: int = 1_000_000, progress: bool = True) -> dict[str, Any]:
    """One row of :func:`compare`: a learned record and the baselines at its achieved load.

    :param record: a learned-policy record from :func:`evaluate_sweep`
    :param n_copies: copies per baseline evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :param max_steps: cap on the steps per copy
    :param progress: draw a progress bar for an evaluation that takes more than a few seconds
    :return: the row (the learned figures alone where no baseline has this load)
    """
    config = ConsensusConfig.from_kwargs(**record["config"])
    learned = {"comm_cost": record["comm_cost"], "features": record.get("features"),
               "deterministic": record["deterministic"], "load": record["load"],
               "learned_cost": record["normalized_cost"], "learned_stderr": record["stderr"],
               "learned_loss_rate": record["loss_rate"]}
    if not 0.0 < record["load"] < config.tau / config.dt:
        # no ET threshold produces this load (a policy that never sends, or more than one start per step)
        return learned
    base = baselines_at_load(config, record["load"], n_copies=n_copies, rel_stderr=rel_stderr, seed=seed,
                             max_steps=max_steps, progress=progress)
    row = {
        **learned,
        "et_delta": base["et"]["delta"],
        "et_load": base["et"]["load"],
        "et_cost": base["et"]["normalized_cost"],
        "et_stderr": base["et"]["stderr"],
        "et_loss_rate": base["et"]["loss_rate"],
        "et_aloha_theory": float(theory.et_aloha_cost(record["load"], config.n_agents)),
        "et_cs_delta": base["et_cs"]["delta"],
        "et_cs_load": base["et_cs"]["load"],
        "et_cs_cost": base["et_cs"]["normalized_cost"],
        "et_cs_stderr": base["et_cs"]["stderr"],
        "et_cs_loss_rate": base["et_cs"]["loss_rate"],
        "tt_tdma_theory": base["tt_tdma_theory"],
    }
    if "tt_tdma" in base:
        tt = base["tt_tdma"]
        row.update(tt_tdma_slot=tt["slot"], tt_tdma_load=tt["load"], tt_tdma_cost=tt["normalized_cost"],
                   tt_tdma_stderr=tt["stderr"], tt_tdma_theory_at_its_load=tt["theory"])
    return cli.jsonable(row)


def write_table(path_stem: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows as ``<stem>.json`` and ``<stem>.csv`` (nested values JSON-encoded in the CSV, ``null`` and an
    empty cell for a number that does not exist)."""
    cli.write_json(path_stem.with_suffix(".json"), rows)
    if not rows:
        return
    rows = cli.jsonable(rows)
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path_stem.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: cli.dumps(v, indent=None) if isinstance(v, (dict, list)) else v
                             for k, v in row.items()})


def _num(value: float | None, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def format_comparison(rows: list[dict[str, Any]]) -> str:
    """The comparison as a plain-text table."""
    header = (f"{'λ':>8} {'act':>5} {'load':>6} {'learned':>15} {'ET':>15} {'ET/ALOHA th':>11} "
              f"{'ET-CS (load)':>22} {'TT/TDMA th':>10} {'TT/TDMA sim (load)':>22}")
    lines = [header]
    for r in rows:
        learned = f"{_num(r['learned_cost'], '>8.3f')}±{_num(r['learned_stderr'], '.3f')}"
        if "et_cost" not in r:
            lines.append(f"{r['comm_cost']:>8g} {'det' if r['deterministic'] else 'samp':>5} {r['load']:>6.3f} "
                         f"{learned}  (no baseline at this load)")
            continue
        tt_sim = (f"{_num(r['tt_tdma_cost'], '.3f')}±{_num(r['tt_tdma_stderr'], '.3f')} ({r['tt_tdma_load']:.3f})"
                  if "tt_tdma_cost" in r else "—")
        lines.append(
            f"{r['comm_cost']:>8g} {'det' if r['deterministic'] else 'samp':>5} {r['load']:>6.3f} "
            f"{learned} {_num(r['et_cost'], '>8.3f')}±{_num(r['et_stderr'], '.3f')} "
            f"{_num(r['et_aloha_theory'], '>11.3f')} {_num(r['et_cs_cost'], '>8.3f')}±{_num(r['et_cs_stderr'], '.3f')} "
            f"({r['et_cs_load']:.3f}) {_num(r['tt_tdma_theory'], '>10.3f')} {tt_sim:>22}")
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
    """One λ of the sweep as a task of :func:`cnet_env.backends.run_tasks` (picklable)."""

    index: int
    """Its position in ``--comm-costs``."""
    comm_cost: float
    """λ."""
    base: TrainConfig
    """The runs' shared config (the run's seed is its ``seed``, as for a run in the calling process)."""
    sweep_dir: str
    """The sweep folder, as given."""
    cwd: str
    """The calling process's working directory."""
    evaluation: dict[str, Any]
    """Keywords of :func:`evaluate_sweep`: ``n_copies``, ``rel_stderr``, ``seed``, ``max_steps``."""


def run_lambda(task: LambdaTask) -> dict[str, Any]:
    """Train (or resume, or skip) one λ's run and evaluate it: the body of one parallel task.

    :param task: the λ
    :return: ``{"records": [deterministic, sampled]}``, or ``{"interrupted": summary}`` if the run was stopped by a
        signal (its checkpoint is saved)
    """
    with _working_directory(task.cwd):
        try:
            run_dir = train_one(task.base, task.comm_cost, Path(task.sweep_dir))
        except SweepInterrupted as stop:
            return {"interrupted": stop.summary}
        return {"records": evaluate_sweep([run_dir], progress=False, **task.evaluation)}


@dataclass(frozen=True)
class CompareTask:
    """The baselines of one learned record as a task of :func:`cnet_env.backends.run_tasks` (picklable)."""

    index: int
    """Its position among the records."""
    record: dict[str, Any]
    """The learned record (from :func:`evaluate_sweep`)."""
    evaluation: dict[str, Any]
    """Keywords of :func:`compare_record`: ``n_copies``, ``rel_stderr``, ``seed``, ``max_steps``."""


def compare_task(task: CompareTask) -> dict[str, Any]:
    """:func:`compare_record` of one record, without progress bars: the body of one parallel task."""
    return compare_record(task.record, progress=False, **task.evaluation)


def _parallel(args: SweepArgs) -> bool:
    """Whether the sweep runs its λ as tasks (``--backend ray``, or local with ``--workers`` > 1)."""
    return args.backend == "ray" or (args.workers or 1) > 1


def _task_label(task: LambdaTask | CompareTask) -> str:
    """A task as messages name it: its λ (and the action mode of a comparison)."""
    if isinstance(task, LambdaTask):
        return f"lambda={task.comm_cost:g}"
    mode = "deterministic" if task.record["deterministic"] else "sampled"
    return f"lambda={task.record['comm_cost']:g}, {mode}"


def _run_tasks(args: SweepArgs, fn: Any, tasks: list[Any], description: str, progress: bool) -> list[Any]:
    """:func:`cnet_env.backends.run_tasks` with the sweep's backend options; failures end the command."""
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
    if args.sweep_eval_copies < 2:
        cli.error(PROG, f"--sweep-eval-copies must be an integer >= 2, got {args.sweep_eval_copies}")
    if not args.sweep_rel_stderr > 0:
        cli.error(PROG, f"--sweep-rel-stderr must be > 0, got {args.sweep_rel_stderr}")
    if args.sweep_max_steps < 1:
        cli.error(PROG, f"--sweep-max-steps must be an integer >= 1, got {args.sweep_max_steps}")
    if args.workers is not None and args.workers < 1:
        cli.error(PROG, f"--workers must be an integer >= 1, got {args.workers}")
    if args.ray_address is not None and args.backend != "ray":
        cli.error(PROG, f"--ray-address {args.ray_address} needs --backend ray")
    base = args.train
    sweep_dir = Path(base.output_dir)
    sweep_dir.mkdir(parents=True, exist_ok=True)
    evaluation = dict(n_copies=args.sweep_eval_copies, rel_stderr=args.sweep_rel_stderr, seed=args.sweep_seed,
                      max_steps=args.sweep_max_steps)

    if _parallel(args):
        # the runs' own bars would interleave: one bar over the runs instead
        quiet = dataclasses.replace(base, progress_bar=False)
        tasks = [LambdaTask(i, comm_cost, quiet, str(sweep_dir), os.getcwd(), evaluation)
                 for i, comm_cost in enumerate(args.comm_costs)]
        outputs = _run_tasks(args, run_lambda, tasks, "sweep", base.progress_bar)
        stopped = [out["interrupted"] for out in outputs if "interrupted" in out]
        if stopped:
            print(f"sweep stopped: {len(stopped)} run(s) interrupted by {stopped[0].get('signal')}; rerun the same "
                  "command to resume", file=sys.stderr)
            return {"records": [], "exit_status": stopped[0]["exit_status"]}
        records = [record for out in outputs for record in out["records"]]
    else:
        try:
            run_dirs = [train_one(base, comm_cost, sweep_dir) for comm_cost in args.comm_costs]
        except SweepInterrupted as stop:
            print(f"sweep stopped: {stop}; rerun the same command to resume", file=sys.stderr)
            return {"records": [], "exit_status": stop.summary["exit_status"]}
        except (RunFolderError, cli.DamagedFileError, FileNotFoundError) as exc:
            cli.error(PROG, str(exc), usage=False)
        records = evaluate_sweep(run_dirs, progress=base.progress_bar, **evaluation)
    write_table(sweep_dir / "sweep", records)
    for r in records:
        print(f"λ={r['comm_cost']:<8g} {'det ' if r['deterministic'] else 'samp'} load {_num(r['load'], '.4f')}  "
              f"cost {_num(r['normalized_cost'], '.4f')} ± {_num(r['stderr'], '.4f')}  "
              f"loss {_num(r['loss_rate'], '.4f')}")
    out: dict[str, Any] = {"records": records, "exit_status": 0}
    if args.compare and _parallel(args):
        rows = _run_tasks(args, compare_task, [CompareTask(i, record, evaluation) for i, record in enumerate(records)],
                          "compare", base.progress_bar)
    elif args.compare:
        rows = compare(records, progress=base.progress_bar, **evaluation)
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
