"""``python -m baselines``: say which command lines this package has."""

from __future__ import annotations

import sys

USAGE = """usage: python -m baselines.evaluate --policy {tt,et,et_cs,random}
                                   --mac {tdma,aloha,slotted_aloha,bernoulli,ideal}
                                   --n-agents N --rho RHO [--seed S] [--json] [...]
       python -m baselines.reproduce [--out DIR] [--quick] [--seed S] [...]

Run either with --help for all options."""


def main() -> int:
    """Print the usage and return 0 (``--help``) or 2 (anything else)."""
    print(USAGE)
    return 0 if sys.argv[1:] in ([], ["-h"], ["--help"]) else 2


if __name__ == "__main__":
    raise SystemExit(main())
