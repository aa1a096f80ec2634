"""Section ``reproduce``: wall time and widest 95 % confidence interval of ``python -m baselines.reproduce``.

The full reproduction of the paper's Fig. 1 runs once (it takes minutes; a repetition would not change the
verdict) as a subprocess, exactly as a user would start it, into a temporary folder. The wall time is measured
around the whole process (interpreter start and imports included) and compared with the reproduction's own
figure from ``fig1_summary.json``; the widest relative half-width of the 95 % CIs over all simulated points
comes from the same file. Goals: at most 120 s, CIs within ±1 %.

Skipped with ``--quick`` (the smoke run must take seconds) and while ``baselines.reproduce`` does not exist.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO_ROOT, Figure, Goal, Section, Settings, Timing

NAME = "reproduce"
TITLE = "The paper's reproduction: wall time and widest 95 % CI of python -m baselines.reproduce"

GOAL_WALL_S = 120.0
GOAL_CI_REL = 0.01
#: give up on a run after this long (the goal is 120 s; ten minutes means something is badly wrong)
TIMEOUT_S = 900.0


def run(settings: Settings) -> Section:
    """Run the full reproduction once and read its summary."""
    section = Section(NAME, TITLE)
    if section.skipped_without("baselines.reproduce"):
        return section
    if settings.quick:
        section.status = "skipped: --quick (the full reproduction takes minutes; run --only reproduce)"
        return section
    with tempfile.TemporaryDirectory(prefix="bench_fig1_") as folder:
        command = [sys.executable, "-m", "baselines.reproduce", "--out", folder, "--no-progress"]
        start = time.perf_counter()
        done = subprocess.run(command, cwd=REPO_ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
        wall = time.perf_counter() - start
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(command[1:])} exited with {done.returncode}: {done.stderr[-2000:]}")
        summary = json.loads((Path(folder) / "fig1_summary.json").read_text(encoding="utf-8"))
    widest = float(summary["widest_ci95_rel"])
    wall_figure = Figure("full reproduction, wall time of the process",
                         Timing("python -m baselines.reproduce", "s", [wall], 1),
                         goal=Goal("at_most", GOAL_WALL_S, wall <= GOAL_WALL_S),
                         notes=f"its own measure: {summary['wall_time_s']:.1f} s; {summary['workers']} workers, "
                         f"budget {summary['budget_s']:g} s of simulation in all; one repetition")
    ci_figure = Figure("widest 95 % CI (relative half-width) over all simulated points",
                       Timing("python -m baselines.reproduce", "relative", [widest], 1),
                       goal=Goal("at_most", GOAL_CI_REL, widest <= GOAL_CI_REL),
                       notes=f"at {summary['widest_ci95_at']}; {summary['points_within_target']}/{summary['points']} "
                       f"points within ±{100 * summary['target_ci95_rel']:g} %")
    section.figures.extend([wall_figure, ci_figure])
    section.tables["summary"] = summary
    section.notes.append(done.stdout.strip().splitlines()[-1] if done.stdout.strip() else "(no output)")
    return section
