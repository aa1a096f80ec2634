"""Cost of the reliability fixes of ``docs/reliability.md``: one info dict per VecEnv sub-environment.

Before, the N agents of a copy shared one info dict on non-final steps (a wrapper writing into one agent's
info wrote into all of them); now every sub-environment gets its own dict (a shallow copy of its copy's dict).
This script measures what that costs, in one process, against the old behaviour (``SharedInfosVecEnv``
below, the previous ``ConsensusVecEnv._infos`` verbatim):

* ``ConsensusVecEnv.step`` rate, sub-environment steps per second, random 1 % transmit actions;
* the info building alone (``_infos`` of a fixed step result), microseconds per step.

Run ``python -m benchmarks.reliability`` (about a minute on 2 cores; ``--quick`` for a smoke run) and
``--write-doc`` to replace the table in ``docs/reliability.md`` with the new figures.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from benchmarks.common import REPO_ROOT, Figure, Settings, Workload, compare, machine_info
from cnet_env.envs.pettingzoo_env import GROUP_INFO_KEYS
from cnet_env.envs.vec_env import ConsensusVecEnv
from cnet_env.experiments import cli
from cnet_env.sim.core import StepResult

#: (copies R, agents N) measured: SB3's usual small batch, the training default (64 copies of 2), a large N
SHAPES: tuple[tuple[int, int], ...] = ((16, 3), (64, 2), (64, 12))
TRANSMIT_PROBABILITY = 0.01
DOC_PATH = REPO_ROOT / "docs" / "reliability.md"
BEGIN, END = "<!-- reliability-benchmark:begin -->", "<!-- reliability-benchmark:end -->"


class SharedInfosVecEnv(ConsensusVecEnv):
    """The previous behaviour (the reference): the N agents of a copy share one info dict between episode ends."""

    def _infos(self, result: StepResult, truncated: bool) -> list[dict[str, Any]]:
        columns = [result.cost.tolist()] + [getattr(result, key).tolist() for key in GROUP_INFO_KEYS]
        keys = ("cost",) + GROUP_INFO_KEYS
        per_copy = [dict(zip(keys, values, strict=True), **{"TimeLimit.truncated": truncated})
                    for values in zip(*columns, strict=True)]
        if truncated:
            return [per_copy[c].copy() for c in self._copy_of_env]
        return [info for info in per_copy for _ in range(self.n_agents)]


def step_workload(cls: type[ConsensusVecEnv], n_copies: int, n_agents: int, label: str) -> Workload:
    """``cls.step`` with pre-drawn random actions (seeded), episodes of 1000 steps (autoreset included)."""
    env = cls(n_copies, n_agents=n_agents, mac="aloha", tau=0.1, dt=0.01, max_cycles=1000)
    env.seed(0)
    env.reset()
    rng = np.random.default_rng(1)
    actions = (rng.random((64, env.num_envs)) < TRANSMIT_PROBABILITY).astype(np.int64)

    def run(iterations: int) -> None:
        for k in range(iterations):
            env.step(actions[k % 64])

    return Workload(label, env.num_envs, run)


def infos_workload(cls: type[ConsensusVecEnv], n_copies: int, n_agents: int, label: str) -> Workload:
    """``cls._infos`` alone, on one fixed non-final step result."""
    env = cls(n_copies, n_agents=n_agents, mac="aloha", tau=0.1, dt=0.01)
    env.seed(0)
    env.reset()
    env.step(np.ones(env.num_envs, dtype=np.int64))
    result = env.last_result
    assert result is not None

    def run(iterations: int) -> None:
        for _ in range(iterations):
            env._infos(result, False)

    return Workload(label, 1.0, run)


def measure(settings: Settings) -> list[tuple[int, int, Figure, Figure]]:
    """Both figures (step rate, info building) at every shape of :data:`SHAPES`."""
    out = []
    for n_copies, n_agents in SHAPES:
        shape = f"R={n_copies} N={n_agents}"
        steps, infos = (compare(workload(ConsensusVecEnv, n_copies, n_agents, f"own dicts (now), {shape}"),
                                workload(SharedInfosVecEnv, n_copies, n_agents, f"shared dicts (before), {shape}"),
                                unit, settings)
                        for workload, unit in ((step_workload, "sub-env steps/s"), (infos_workload, "_infos calls/s")))
        out.append((n_copies, n_agents, Figure(f"step {shape}", *steps), Figure(f"_infos {shape}", *infos)))
    return out


def markdown(rows: list[tuple[int, int, Figure, Figure]], settings: Settings) -> str:
    """The table of ``docs/reliability.md`` (medians over the repetitions; ratio = now / before)."""
    info = machine_info()
    lines = [
        f"Measured by `python -m benchmarks.reliability{' --quick' if settings.quick else ''}` "
        f"({settings.repeats} alternating repetitions of ~{settings.target_s:g} s each; "
        f"{info['cpu_model']}, {info['usable_cores']} usable cores, 1-minute load {info['load_average_1m']:.1f} "
        f"before; Python {info['python']}, numpy {info['numpy']}).",
        "",
        "| R × N | step, before (sub-env steps/s) | step, now | ratio "
        "| `_infos` before (µs/step) | now | extra µs per sub-env |",
        "|---|---|---|---|---|---|---|",
    ]
    for n_copies, n_agents, steps, infos in rows:
        assert steps.reference is not None and infos.reference is not None
        before_us, now_us = 1e6 / infos.reference.median, 1e6 / infos.subject.median
        per_env = (now_us - before_us) / (n_copies * n_agents)
        lines.append(f"| {n_copies} × {n_agents} | {steps.reference.median:,.0f} | {steps.subject.median:,.0f} | "
                     f"{steps.ratio:.3f} | {before_us:.1f} | {now_us:.1f} | {per_env:.3f} |")
    return "\n".join(lines)


def write_doc(table: str) -> None:
    """Replace the text between the benchmark markers of ``docs/reliability.md`` with ``table``."""
    text = DOC_PATH.read_text(encoding="utf-8")
    start, end = text.index(BEGIN) + len(BEGIN), text.index(END)
    DOC_PATH.write_text(text[:start] + "\n" + table + "\n" + text[end:], encoding="utf-8")


@dataclass
class ReliabilityArgs:
    """Measure, print the figures and the markdown table."""

    quick: bool = False
    """Tiny sizes: checks the script, the figures mean little."""
    repeats: int | None = None
    """Repetitions per workload (default 7)."""
    write_doc: bool = False
    """Replace the table in docs/reliability.md."""


def main(argv: Sequence[str] | None = None) -> int:
    """Measure, print the figures and the markdown table; with ``--write-doc`` also update the doc."""
    args = cli.parse(ReliabilityArgs, argv, prog="python -m benchmarks.reliability",
                     description=__doc__.splitlines()[0])
    settings = Settings.make(args.quick, args.repeats)
    rows = measure(settings)
    for _, _, steps, infos in rows:
        print("\n".join(steps.lines(not args.quick) + infos.lines(not args.quick)))
    table = markdown(rows, settings)
    print()
    print(table)
    if args.write_doc:
        write_doc(table)
        print(f"\nwrote {DOC_PATH}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
