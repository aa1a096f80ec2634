"""Score a trained run with the same evaluation code as the baselines.

A run of any kind is read back by :func:`training.run_kinds.load_trained` (SB3's, a searched rule, the batched
PPO's, a conditioned trigger, RLlib's) as a :class:`~training.trained_run.TrainedRun`, whose policy
:func:`cnet_env.evaluation.evaluate` runs exactly as it runs :mod:`cnet_env.policies` (same core, same seeds, same
stopping rule, same figures); :func:`evaluate_run` makes the record. Actions are deterministic by default (the
more likely action of each agent).

Usage::

    python -m training.evaluate runs/aloha_l0.02                    # final model, human-readable
    python -m training.evaluate runs/aloha_l0.02 --which latest --json out.json --rel-stderr 0.005
    python -m training.evaluate runs/aloha_l0.02 --json - --max-steps 20000    # JSON on stdout, capped
    python -m training.evaluate models/n2_aloha_load0.6 --compare --json -     # beside the references

An evaluation that runs longer than a few seconds draws a progress bar on stderr, and one that stops at
``--max-steps`` before reaching ``--rel-stderr`` says so in a warning there. Numbers that do not exist (the loss
rate of a policy that never transmits) are ``null`` in the JSON.

"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import tyro

from cnet_env.evaluation import EvaluationResult, evaluate
from cnet_env.evaluation.paired import Contender
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import cli, files
from cnet_env.experiments.cli import HIDDEN_CONFIG_FIELDS, config_kwargs
from cnet_env.experiments.files import DamagedFileError
from cnet_env.experiments.references import EvalOptions, references_at_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import SeedLike
from training.checkpoints import check_trust
from training.generalist import LoadedGeneralistRun
from training.run_kinds import load_trained, run_method
from training.trained_run import TrainedRun

PROG = "python -m training.evaluate"
#: An evaluation at more than this many times the training N warns: the policy never saw such a channel.
N_AGENTS_WARN_FACTOR = 4


def evaluate_loaded(run: TrainedRun, *, n_copies: int = 128, rel_stderr: float = 0.005, seed: SeedLike = 0,
                    deterministic: bool = True, overrides: dict[str, Any] | None = None,
                    max_steps: int = 1_000_000, progress: Callable[[int], None] | None = None) -> EvaluationResult:
    """Evaluate a loaded run with :func:`cnet_env.evaluation.evaluate` (as the baselines are).

    :param run: the loaded run (any :class:`~training.trained_run.TrainedRun`)
    :param n_copies: copies of the evaluation
    :param rel_stderr: target relative standard error of the normalised cost
    :param seed: the evaluation's seed
    :param deterministic: deterministic (True) or sampled actions
    :param overrides: config fields to change for the evaluation (e.g. ``{"comm_cost": 0}``; λ does not enter
        the reported cost anyway)
    :param max_steps: cap on steps per copy
    :param progress: called with the steps done after each chunk (e.g.
        :class:`cnet_env.experiments.ProgressBar`)
    :return: the evaluation result
    """
    # before the system is built: ConsensusConfig itself takes time and memory that grow with N
    run.check_size(int((overrides or {}).get("n_agents", run.env_config.n_agents)), n_copies)
    config = dataclasses.replace(run.env_config, **(overrides or {}))
    trained_n = run.env_config.n_agents
    if config.n_agents > N_AGENTS_WARN_FACTOR * trained_n:
        warnings.warn(f"n_agents {config.n_agents} is {config.n_agents / trained_n:.3g} times the N = {trained_n} the "
                      "policy was trained at: it never saw a channel that busy, and its load and cost there say "
                      "little about it", UserWarning, stacklevel=2)
    policy = run.policy(config, deterministic)
    threads = torch.get_num_threads()
    if run.torch_threads is not None:
        torch.set_num_threads(run.torch_threads)
    try:
        return evaluate(policy, config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr,
                        max_steps=max_steps, progress=progress)
    finally:
        torch.set_num_threads(threads)


def evaluate_run(run_dir: str | os.PathLike[str], which: str = "final", *, n_copies: int = 128,
                 rel_stderr: float = 0.005, seed: SeedLike = 0, deterministic: bool = True,
                 overrides: dict[str, Any] | None = None, max_steps: int = 1_000_000,
                 progress: Callable[[int], None] | None = None, run: TrainedRun | None = None) -> dict[str, Any]:
    """Load and evaluate a run of either trainer; return a JSON-ready record (the result, λ, the snapshot's
    progress), the same keys for both.

    :param run_dir: the run folder
    :param which: ``final``, ``latest`` or a snapshot path
    :param n_copies: copies of the evaluation
    :param rel_stderr: target relative standard error
    :param seed: the evaluation's seed
    :param deterministic: deterministic or sampled actions
    :param overrides: config fields changed for the evaluation
    :param max_steps: cap on steps per copy
    :param progress: called with the steps done after each chunk
    :param run: the run already loaded from ``run_dir`` and ``which`` (default:
        :func:`~training.run_kinds.load_trained`)
    :return: ``{"run_dir", "snapshot", "trainer", "comm_cost", "target_load", "decision_offset", "features",
        "num_timesteps", "iteration", "deterministic", "config", "target_rel_stderr", "max_steps", "seed",
        **EvaluationResult}`` (``num_timesteps``: agent-steps; ``iteration``: ``None`` for SB3), non-finite
        numbers (a loss rate without packets) as ``None``
    """
    run = load_trained(run_dir, which) if run is None else run
    result = evaluate_loaded(run, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed, deterministic=deterministic,
                             overrides=overrides, max_steps=max_steps, progress=progress)
    config = dataclasses.replace(run.env_config, **(overrides or {}))
    return files.jsonable({
        "run_dir": str(run_dir),
        "snapshot": str(run.snapshot),
        "trainer": run.trainer,
        "comm_cost": run.env_config.comm_cost,
        "target_load": run.target_load,
        "decision_offset": run.decision_offset if deterministic else None,
        "features": run.features,
        "num_timesteps": run.num_timesteps,
        "iteration": run.iteration,
        "deterministic": deterministic,
        "config": config_kwargs(config, exclude=tuple(HIDDEN_CONFIG_FIELDS)),
        "target_rel_stderr": rel_stderr,
        "max_steps": max_steps,
        "seed": int(seed) if isinstance(seed, (int, np.integer)) else None,
        "calibration": getattr(run, "calibration", None),  # a conditioned trigger's placement at (N, L)
        **result.as_dict(),
    })


def _fmt(value: float | None, digits: int = 4) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def format_result(record: dict[str, Any]) -> str:
    """A short human-readable summary of an :func:`evaluate_run` record (``n/a`` for a missing number)."""
    return (f"normalised cost {_fmt(record['normalized_cost'])} ± {_fmt(record['stderr'])}  "
            f"load {_fmt(record['load'])}  attempt load {_fmt(record['attempt_load'])}  "
            f"loss rate {_fmt(record['loss_rate'])}  (λ={record['comm_cost']}, {record['num_timesteps']} training "
            f"steps, {record['n_copies']} copies × {record['steps']} steps, {record['wall_time']:.1f} s)")


@dataclasses.dataclass
class EvaluateArgs:
    """Evaluate a trained run with cnet_env.evaluation.evaluate (the baselines' evaluation)."""

    run_dir: Annotated[str, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """Run folder written by training.train."""
    which: str = "final"
    """final, latest (checkpoint) or a snapshot folder."""
    n_copies: int = 128
    """Copies of the evaluation (>= 2)."""
    rel_stderr: float = 0.005
    """Target relative standard error of the normalised cost."""
    max_steps: int = 1_000_000
    """Cap on the steps per copy (a warning says when the evaluation stopped there before its target)."""
    seed: int = 0
    """Seed of the evaluation."""
    stochastic: bool = False
    """Sample actions instead of taking the likelier one."""
    mac: str | None = None
    """Evaluate on another channel than the training one."""
    n_agents: int | None = None
    """Evaluate with another number of agents than the training one (the policy acts on an agent's own
    observation, which does not depend on N)."""
    target_load: float | None = None
    """The load budget L at which to place a conditioned trigger (a run of training.generalist, with --n-agents):
    its shape is conditioned on (N, L) and its threshold calibrated to L before the evaluation (a few short
    evaluations, reported in the record's "calibration"). Only for such a run."""
    no_calibrate: bool = False
    """With --target-load: keep the conditioning's own guess of the threshold (no calibration)."""
    json: str | None = None
    """Write the record to this file as JSON ('-': print it on stdout instead of the text summary)."""
    progress: bool = True
    """Draw a progress bar on stderr once the evaluation has run a few seconds."""
    torch_threads: int = 1
    """torch.set_num_threads for the policy network (its matrices are small: one thread is fastest, and more
    threads on a busy machine were seen to slow an evaluation 15-fold)."""
    compare: bool = False
    """Also score the references at the learned policy's achieved load (cnet_env.experiments.references: TT/TDMA, the
    paper's ET, ET with carrier sense with its window tuned, the centralised scheduler), with the same copies, error
    target and seed; the JSON is then {"learned": {...}, "baselines": {"tt_tdma", "et_<mac>", "et_cs",
    "centralized"}}. Each reference is then scored once more beside the learned policy on common random numbers
    (the same seed, copies and window), and its record gains the paired difference reference - learned with its
    standard error and z (paired_difference, paired_stderr, z_paired)."""


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.evaluate RUN_DIR ...``): SB3 runs of :mod:`training.train`,
    and runs of :mod:`training.rllib` (recognised by their ``config.json``) with RLlib's loader
    (:func:`~training.run_kinds.load_trained`).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the record (see :func:`evaluate_run`)
    """
    return run_cli(argv, PROG)


def run_cli(argv: list[str] | None, prog: str, description: str | None = None, rllib_only: bool = False
            ) -> dict[str, Any]:
    """The evaluate command, for ``python -m training.evaluate`` and ``python -m training.rllib_evaluate``.

    :param argv: arguments
    :param prog: the command's name (usage lines, errors)
    :param description: its ``--help`` text (default: :class:`EvaluateArgs`'s)
    :param rllib_only: refuse a run that is not one of :mod:`training.rllib`
    :return: the record
    """
    args = cli.parse(EvaluateArgs, argv, prog=prog, description=description or EvaluateArgs.__doc__)
    cli.one_line_warnings(prog)
    options = cli.build_or_exit(prog, EvalOptions, n_copies=args.n_copies, rel_stderr=args.rel_stderr,
                                max_steps=args.max_steps, seed=args.seed, progress=args.progress, prog=prog)
    cli.check_option(prog, "--torch-threads", args.torch_threads, low=1, integer=True)
    if args.json not in (None, "-"):  # before the evaluation, not after it
        cli.output_file(prog, "--json", args.json)
    torch.set_num_threads(args.torch_threads)
    if run_method(args.run_dir) == "rllib":  # the same options and output; RLlib's module and statistics (no cluster)
        check_trust(Path(args.run_dir), [Path(args.run_dir)])  # RLlib's checkpoints are unpickled too
    elif rllib_only:
        cli.error(prog, f"{args.run_dir}: not a run of training.rllib (no config.json with an 'rllib' entry); "
                        "score SB3 runs with python -m training.evaluate", usage=False)
    overrides = {key: value for key, value in (("mac", args.mac), ("n_agents", args.n_agents)) if value is not None}
    if args.n_agents is not None:
        cli.check_option(prog, "--n-agents", args.n_agents, low=2, integer=True)
    try:
        run = load_trained(args.run_dir, args.which)
        run = _place(run, args, prog)
        with ProgressBar(args.max_steps, "evaluate", disable=not args.progress) as bar:
            record = evaluate_run(args.run_dir, args.which, n_copies=args.n_copies, rel_stderr=args.rel_stderr,
                            seed=args.seed, deterministic=not args.stochastic, overrides=overrides or None,
                            max_steps=args.max_steps, progress=bar, run=run)
    except (FileNotFoundError, DamagedFileError) as exc:  # UntrustedModelError is one
        cli.error(prog, str(exc), usage=False)
    except ValueError as exc:  # e.g. --mac not a channel
        cli.error(prog, str(exc))
    cli.warn_if_imprecise(prog, f"evaluation of {record['snapshot']}", record["normalized_cost"], record["stderr"],
                          args.rel_stderr)
    output: dict[str, Any] = record
    if args.compare:
        output = {"learned": record, "baselines": compare_at_load(record, learned=learned_contender(
            run, record, not args.stochastic), options=options)}
    if args.json == "-":
        print(files.dumps(output))
    else:
        print(format_result(record))
        if args.compare:
            print(format_references(output["baselines"], record))
        if args.json:
            files.write_json(args.json, output)
    return output


def _place(run: TrainedRun, args: EvaluateArgs, prog: str) -> TrainedRun:
    """A conditioned trigger placed (and calibrated) at --n-agents and --target-load; any other run as it is."""
    if not isinstance(run, LoadedGeneralistRun):
        if args.target_load is not None or args.no_calibrate:
            cli.error(prog, "--target-load and --no-calibrate apply to a conditioned trigger (a run of "
                            f"training.generalist) only; {args.run_dir} is a run of {run.trainer}")
        return run
    if args.n_agents is None or args.target_load is None:
        cli.error(prog, f"{args.run_dir} is a conditioned trigger: give the team size and the budget it runs at, "
                        "--n-agents N --target-load L")
    if not 0.0 < args.target_load <= 1.0:
        cli.error(prog, f"--target-load must lie in (0, 1], got {args.target_load}")
    run.check_size(args.n_agents, args.n_copies)  # before the calibration's runs at that N
    # the calibration's evaluations use the evaluation's copies, error target and step cap (bounded:
    # LoadedGeneralistRun.at)
    placed = run.at(args.n_agents, args.target_load, calibrate=not args.no_calibrate, seed=args.seed,
                    n_copies=args.n_copies, max_steps=args.max_steps, rel_stderr=args.rel_stderr)
    calibration = placed.calibration or {}
    if calibration.get("calibrated"):
        print(f"{prog}: calibrated log Δ {calibration['guess_log_delta']:.4f} -> {calibration['log_delta']:.4f} "
              f"for load {args.target_load:g} at N = {args.n_agents} (load {calibration['load']:.4f}, "
              f"{len(calibration['evaluations'])} evaluations of {calibration['n_copies']} copies, "
              f"{calibration['wall_s']:.1f} s)", file=sys.stderr)
    return placed


def learned_contender(run: TrainedRun, record: dict[str, Any], deterministic: bool = True) -> Contender:
    """The evaluated policy of ``record`` (a record of :func:`evaluate_run` of ``run``) as the learned side of a
    paired comparison (:func:`cnet_env.experiments.references.pair_with_references`): on the record's system."""
    config = ConsensusConfig.from_kwargs(**record["config"])
    return Contender("learned", lambda: run.policy(config, deterministic), config)


def compare_at_load(record: dict[str, Any], *, learned: Contender | None = None,
                    options: EvalOptions | None = None) -> dict[str, dict[str, Any] | None]:
    """The references at a learned record's achieved load on its system
    (:func:`cnet_env.experiments.references.references_at_load`); none if no reference reaches that load.

    :param record: a record of :func:`evaluate_run`
    :param learned: the record's policy (:func:`learned_contender`): each reference is then also compared with it
        on common random numbers (its record's ``paired_difference``, ``paired_stderr``, ``z_paired``)
    :param options: how every reference is evaluated (``None``: :class:`EvalOptions`' defaults)
    :return: the references' records, JSON-ready
    """
    config = ConsensusConfig.from_kwargs(**record["config"])
    load = record["load"]
    if not (load is not None and 0.0 < load < config.tau / config.dt):
        return {}
    paired = None if learned is None else (learned, (record["warmup_steps"], record["steps"]))
    return files.jsonable(references_at_load(config, load, paired_with=paired, options=options or EvalOptions()))


def format_references(references: dict[str, dict[str, Any] | None], learned: dict[str, Any] | None = None) -> str:
    """One line per reference: cost ± standard error, achieved load, the tuned parameter, and (where the records
    have them) the margin over the learned record in unpaired and paired standard errors."""
    if not references:
        return "no reference reaches this load"
    lines = []
    for name, rec in references.items():
        if rec is None:
            lines.append(f"  {name:<12} n/a at this load")
            continue
        tuned = ", ".join(f"{key} {rec[key]:.4g}" for key in ("slot", "delta", "backoff", "threshold")
                          if rec.get(key) is not None)
        line = (f"  {name:<12} normalised cost {_fmt(rec['normalized_cost'])} ± {_fmt(rec['stderr'])}  load "
                f"{_fmt(rec['load'])}  ({tuned})")
        if learned is not None and learned.get("normalized_cost") is not None and rec["normalized_cost"] is not None:
            z = (rec["normalized_cost"] - learned["normalized_cost"]) / math.hypot(rec["stderr"], learned["stderr"])
            line += f"  z {z:+.2f}"
        if rec.get("paired_difference") is not None:
            z_paired = "n/a" if rec.get("z_paired") is None else f"{rec['z_paired']:+.2f}"
            line += (f"  paired: reference − learned {rec['paired_difference']:+.4f} ± {_fmt(rec['paired_stderr'])}"
                     f"  z {z_paired}")
        lines.append(line)
    return "\n".join(lines)


if __name__ == "__main__":
    main()
