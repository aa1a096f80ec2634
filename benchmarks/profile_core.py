"""Profile one batched step of the core (``step`` + ``observe``) and print its hot spots.

Not part of ``python -m benchmarks``: profiling slows the code down, so its figures are shares of time, not
speeds. Usage::

    python -m benchmarks.profile_core                      # (4096, 12) and (1, 12), cProfile
    python -m benchmarks.profile_core --shape 256x72 --steps 500
    python -m benchmarks.profile_core --lines              # line-level, needs the line_profiler package

cProfile lists functions by own time (numpy calls appear as ``{method ...}`` / ``{built-in ...}`` entries);
``--lines`` times every line of ``ConsensusCore.step``, ``observe``, ``_step_cost``, ``_arrivals``, the
shared medium's ``lose`` (where the channel's loss rule is applied) and the noise stream's ``draw``.
"""

from __future__ import annotations

import cProfile
import inspect
import io
import pstats
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, Any

import tyro

from benchmarks.batched_core import core_workload
from benchmarks.common import calibrate
from cnet_env.experiments import cli
from cnet_env.sim import channels, core, streams, topology

DEFAULT_SHAPES: tuple[tuple[int, int], ...] = ((4096, 12), (1, 12))


def parse_shape(text: str) -> tuple[int, int]:
    """``"4096x12"`` -> ``(4096, 12)`` (copies × agents)."""
    try:
        copies, agents = (int(part) for part in text.lower().split("x"))
    except ValueError as error:
        raise ValueError(f"--shape must look like COPIESxAGENTS, e.g. 4096x12, got {text!r}") from error
    return copies, agents


def default_steps(n_copies: int, n_agents: int) -> int:
    """Steps giving about one second of unprofiled work (at least 200, so several noise-block refills)."""
    return max(200, calibrate(core_workload(n_copies, n_agents), target_s=1.0))


def profile_functions(n_copies: int, n_agents: int, steps: int, top: int) -> str:
    """cProfile ``steps`` iterations; return the ``top`` functions by own time, with their share."""
    workload = core_workload(n_copies, n_agents)
    workload.run(50)  # warm-up
    profiler = cProfile.Profile()
    profiler.enable()
    workload.run(steps)
    profiler.disable()
    stats = pstats.Stats(profiler)
    total = sum(entry[2] for entry in stats.stats.values())  # type: ignore[attr-defined]
    rows = sorted(stats.stats.items(), key=lambda item: item[1][2], reverse=True)  # type: ignore[attr-defined]
    out = io.StringIO()
    per_step = 1e6 * total / steps
    out.write(f"cProfile, copies = {n_copies}, N = {n_agents}, {steps} steps: {per_step:.1f} µs/step (profiled)\n")
    out.write(f"  {'own %':>6} {'cum %':>6} {'calls/step':>10}  function\n")
    for (filename, line, name), (_, calls, own, cumulative, _) in rows[:top]:
        where = name if filename == "~" else f"{filename.rsplit('/', 1)[-1]}:{line}({name})"
        out.write(f"  {100 * own / total:6.1f} {100 * cumulative / total:6.1f} {calls / steps:10.2f}  {where}\n")
    return out.getvalue()


def profiled_functions() -> list[Callable[..., Any]]:
    """What ``--lines`` times: every function defined on the core, the channel, the shared medium and the noise
    stream (read off the classes, so that a renamed or removed private method cannot leave a stale name here)."""
    functions: list[Callable[..., Any]] = []
    for cls in (core.ConsensusCore, channels.Channel, topology.SharedMedium, streams.BlockStream):
        functions += [member for member in vars(cls).values() if inspect.isfunction(member)]
    return functions


def profile_lines(n_copies: int, n_agents: int, steps: int) -> str:
    """Line-level timing with ``line_profiler`` of the core's step and what it calls (:func:`profiled_functions`)."""
    try:
        from line_profiler import LineProfiler
    except ImportError as exc:
        raise SystemExit("python -m benchmarks.profile_core: error: --lines needs line_profiler "
                         "(pip install line_profiler)") from exc

    workload = core_workload(n_copies, n_agents)
    workload.run(50)
    profiler = LineProfiler()
    for function in profiled_functions():
        profiler.add_function(function)
    profiler.runcall(workload.run, steps)
    out = io.StringIO()
    out.write(f"line_profiler, copies = {n_copies}, N = {n_agents}, {steps} steps\n")
    profiler.print_stats(stream=out, output_unit=1e-6, stripzeros=True)
    return out.getvalue()


@dataclass
class ProfileArgs:
    """Profile the batched core's step at some sizes."""

    shape: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="COPIESxAGENTS")] = ()
    """Copies × agents to profile, e.g. 4096x12 (repeatable; default 4096x12 and 1x12)."""
    steps: int | None = None
    """Steps to profile (default: about 1 s of work)."""
    top: int = 25
    """Functions to list."""
    lines: bool = False
    """Line-level timing (needs line_profiler)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point."""
    prog = "python -m benchmarks.profile_core"
    args = cli.parse(ProfileArgs, argv, prog=prog, description=__doc__.split("\n")[0])
    try:
        shapes = [parse_shape(text) for text in args.shape] or list(DEFAULT_SHAPES)
    except ValueError as error:
        cli.error(prog, str(error))
    for n_copies, n_agents in shapes:
        steps = args.steps or default_steps(n_copies, n_agents)
        print(profile_functions(n_copies, n_agents, steps, args.top))
        if args.lines:
            print(profile_lines(n_copies, n_agents, steps))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
