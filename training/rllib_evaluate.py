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

PROG = "python -m training.rllib_evaluate"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.rllib_evaluate RUN_DIR ...``): ``training.evaluate``'s command,
    refusing runs that are not of :mod:`training.rllib`.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the record (see :func:`training.evaluate.evaluate_run`)
    """
    from training.evaluate import run_cli

    return run_cli(argv, PROG, description=__doc__.split("\n\n")[0], rllib_only=True)


if __name__ == "__main__":
    main()
    sys.exit(0)
