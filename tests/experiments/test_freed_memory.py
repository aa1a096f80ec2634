"""``backends.keep_freed_memory``: glibc keeps freed large arrays for reuse, so a run that builds and drops many
arrays of a few MB per chunk (the event-by-event evaluator) no longer page-faults on every chunk."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cnet_env.experiments import backends

REPO = Path(__file__).resolve().parents[2]

# twenty 2 MiB arrays alive at once, dropped, ten times over; prints the page faults of the ten rounds
CHURN = """
import resource, sys
import numpy as np
from cnet_env.experiments import backends
if sys.argv[1] == "keep":
    assert backends.keep_freed_memory()
def churn():
    arrays = [np.ones(1 << 18) for _ in range(20)]
    return sum(a[0] for a in arrays)
churn()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    churn()
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _faults(mode: str) -> int:
    done = subprocess.run([sys.executable, "-c", CHURN, mode], cwd=REPO, capture_output=True, text=True, timeout=60,
                          check=True)
    return int(done.stdout.strip())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_arrays_are_reused_without_page_faults() -> None:
    assert backends.keep_freed_memory() is True
    assert backends.keep_freed_memory() is True  # once per process (cached)
    # glibc's defaults hand the 40 MiB back after every round: 512 faults per array and round (102400 measured)
    assert _faults("default") > 50_000
    assert _faults("keep") < 2_000
