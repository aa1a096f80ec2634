"""``python -m baselines``: say which command lines this package has."""

from __future__ import annotations

import sys

from cnet_env.experiments.sweeps import POLICY_NAMES
from cnet_env.sim.config import MAC_NAMES


def _usage() -> str:
    return f"""usage: python -m baselines.evaluate --policy {{{','.join(POLICY_NAMES)}}}
                                   --mac {{{','.join(MAC_NAMES)}}}
                                   --n-agents N --rho RHO [--seed S] [--json] [...]
       python -m baselines.reproduce [--out DIR] [--quick] [--seed S] [...]
       python -m baselines.report [CSV] [--n-agents N ...] [--rho RHO ...] [--summary]
       python -m baselines.theory_table [--n-agents N ...]

Run any of them with --help for all options."""


def main(argv: list[str] | None = None) -> int:
    """Print the usage; return 0 (no arguments, ``-h``, ``--help``) or 2 (anything else: this is no command).

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the exit status
    """
    argv = sys.argv[1:] if argv is None else argv
    ok = list(argv) in ([], ["-h"], ["--help"])
    print(_usage(), file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 2


if __name__ == "__main__":
    raise SystemExit(main())
