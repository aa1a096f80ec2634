"""Score a run of :mod:`training.rllib` with the package's one evaluation (:func:`cnet_env.evaluation.evaluate`).

The same options and output as ``python -m training.evaluate`` (which scores SB3 runs), so learned RLlib
policies, SB3 policies and the baselines come out of the same code and compare to the digit. The module and the
observation statistics are read from the checkpoint; no Ray cluster is started.

Usage::

    python -m training.rllib_evaluate runs/rllib_n6                          # final policy, human-readable
    python -m training.rllib_evaluate runs/rllib_n6 --which latest --json -  # JSON on stdout
"""

from __future__ import annotations

import sys
from typing import Any

from cnet_env import cli
from cnet_env.cli import DamagedFileError

PROG = "python -m training.rllib_evaluate"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.rllib_evaluate RUN_DIR ...``).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the record (see :func:`training.rllib.evaluate_run`)
    """
    from training.evaluate import EvaluateArgs, format_result

    args = cli.parse(EvaluateArgs, argv, prog=PROG, description=__doc__.split("\n\n")[0])
    cli.one_line_warnings(PROG)
    if args.n_copies < 2:
        cli.error(PROG, f"--n-copies must be an integer >= 2, got {args.n_copies}")
    if not args.rel_stderr > 0:
        cli.error(PROG, f"--rel-stderr must be > 0, got {args.rel_stderr}")
    if args.max_steps < 1:
        cli.error(PROG, f"--max-steps must be an integer >= 1, got {args.max_steps}")
    from training import rllib

    if not rllib.is_rllib_run(args.run_dir):
        cli.error(PROG, f"{args.run_dir}: not a run of training.rllib (no config.json with an 'rllib' entry); "
                        "score SB3 runs with python -m training.evaluate", usage=False)
    overrides = {"mac": args.mac} if args.mac else None
    try:
        with cli.EvaluationProgress(args.max_steps, "evaluate", disable=not args.progress) as bar:
            record = rllib.evaluate_run(args.run_dir, args.which, n_copies=args.n_copies,
                                        rel_stderr=args.rel_stderr, seed=args.seed, deterministic=not args.stochastic,
                                        overrides=overrides, max_steps=args.max_steps, progress=bar)
    except (FileNotFoundError, DamagedFileError) as exc:
        cli.error(PROG, str(exc), usage=False)
    except ValueError as exc:  # e.g. --mac not a channel
        cli.error(PROG, str(exc))
    cli.warn_if_imprecise(PROG, f"evaluation of {record['snapshot']}", record["normalized_cost"], record["stderr"],
                          args.rel_stderr)
    if args.json == "-":
        print(cli.dumps(record))
    else:
        print(format_result(record))
        if args.json:
            cli.write_json(args.json, record)
    return record


if __name__ == "__main__":
    main()
    sys.exit(0)
