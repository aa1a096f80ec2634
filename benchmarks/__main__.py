"""Run the benchmark sections, print every figure with its reference and ratio, and save them as JSON.

Examples::

    python -m benchmarks                       # everything (the reproduction takes its own minutes)
    python -m benchmarks --skip reproduce      # everything else, about 2-4 minutes on 2 cores
    python -m benchmarks --only core,scaling   # some sections
    python -m benchmarks --quick --json /tmp/b.json   # smoke run with tiny sizes (seconds)
"""

from __future__ import annotations

import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Annotated

import tyro

from benchmarks import (
    batched_core,
    continuous_time,
    graphs,
    learner,
    pettingzoo_face,
    reproduction,
    scaling,
    search,
    torchrl_face,
    training,
    variance,
)
from benchmarks.common import REPO_ROOT, Goal, Section, Settings, load_average, machine_info
from cnet_env.experiments import cli, files

#: the sections, in the order they run
SECTIONS: dict[str, ModuleType] = {
    module.NAME: module
    for module in (pettingzoo_face, batched_core, graphs, scaling, torchrl_face, training, search, learner, variance,
                   continuous_time, reproduction)
}
DEFAULT_JSON = REPO_ROOT / "results" / "benchmarks.json"
PROG = "python -m benchmarks"


@dataclass
class BenchmarkArgs:
    """Run the benchmark sections, print every figure with its reference and ratio, and save them as JSON."""

    quick: bool = False
    """Tiny sizes and short repetitions (CI smoke run)."""
    only: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="SECTION")] = ()
    """Run only these sections (repeatable, or comma-separated: --only core,scaling)."""
    skip: Annotated[tuple[str, ...], tyro.conf.UseAppendAction, tyro.conf.arg(metavar="SECTION")] = ()
    """Leave these sections out (repeatable, or comma-separated)."""
    json: Path = DEFAULT_JSON
    """Output file."""
    repeats: int | None = None
    """Repetitions per fast measure (default 7)."""


def parse_sections(values: Sequence[str] | None, flag: str) -> list[str]:
    """Split ``--only a,b --only c`` into names and check every one is a section."""
    names = [name.strip() for value in values or () for name in value.split(",") if name.strip()]
    unknown = [name for name in names if name not in SECTIONS]
    if unknown:
        cli.error(PROG, f"{flag}: unknown section(s) {unknown}; sections are {list(SECTIONS)}")
    return names


def run_section(run: Callable[[Settings], Section], settings: Settings) -> Section:
    """Run one section, timing it and noting the machine's load before and after."""
    load_before, start = load_average(), time.perf_counter()
    section = run(settings)
    section.wall_s = time.perf_counter() - start
    section.load_average = (load_before, load_average())
    return section


def print_section(section: Section, judge: bool = True) -> None:
    """Print a section's figures (or its summary notes) and status.

    :param section: the section
    :param judge: print the goals' verdicts (``False`` for ``--quick``, whose figures are not meaningful)
    """
    print(f"\n== {section.name}: {section.title}")
    if section.status != "ok":
        print(f"  {section.status}")
    if section.print_figures:
        for figure in section.figures:
            print("\n".join(figure.lines(judge)))
    for note in section.notes:
        print(note if note.startswith("  ") else f"  {note}")
    load = "" if section.load_average is None else ", load average {:.1f} -> {:.1f}".format(*section.load_average)
    print(f"  ({section.wall_s:.1f} s{load})")
    sys.stdout.flush()


def print_goals(results: dict[str, dict], judge: bool = True) -> None:
    """Summarise every figure that has a goal: the figure, the target and whether it is met.

    :param results: the sections' JSON forms
    :param judge: give verdicts; ``False`` (``--quick``: tiny sizes, figures not meaningful) prints one line
        saying the goals were not judged instead of a MET or MISSED for each
    """
    if not judge:
        if any(figure.get("goal") is not None for section in results.values() for figure in section["figures"]):
            print("\n== goals: not judged (--quick: tiny sizes; run without --quick to check them)")
        return
    lines = []
    for name, section in results.items():
        for figure in section["figures"]:
            if (goal := figure.get("goal")) is None:
                continue
            ratio = goal["kind"] == "ratio_at_least"
            measured = f"{figure['ratio']:.3f}x" if ratio else f"{figure['subject']['median']:.4g}"
            verdict = "MET" if goal["met"] else "MISSED"
            lines.append(f"  {verdict:<6} {name}: {figure['name']}: {measured} (goal {Goal(**goal).target()})")
    if lines:
        print("\n== goals")
        print("\n".join(lines))


def main(argv: Sequence[str] | None = None) -> int:
    """Command-line entry point; returns the exit status (1 if a section failed with an exception)."""
    args = cli.parse(BenchmarkArgs, argv, prog=PROG,
                     description=f"{__doc__.splitlines()[0]} Sections: {', '.join(SECTIONS)}.")
    if args.repeats is not None and args.repeats < 1:
        cli.error(PROG, f"--repeats must be an integer >= 1, got {args.repeats}")

    only = parse_sections(args.only, "--only") or list(SECTIONS)
    skip = set(parse_sections(args.skip, "--skip"))
    settings = Settings.make(args.quick, args.repeats)
    info = machine_info()
    quick = "  [QUICK: tiny sizes, figures are not meaningful]" if settings.quick else ""
    print(f"machine: {info['cpu_model']}, {info['usable_cores']} usable cores, python {info['python']}, "
          f"numpy {info['numpy']}, torch {info['torch']} ({info.get('torch_threads')} threads), "
          f"load {info['load_average_1m']:.2f}{quick}")

    failed = False
    results: dict[str, dict] = {}
    for name in only:
        if name in skip:
            continue
        try:
            section = run_section(SECTIONS[name].run, settings)
        except Exception as error:  # noqa: BLE001 (report and go on: one broken section must not hide the rest)
            failed = True
            traceback.print_exc()
            section = Section(name, SECTIONS[name].TITLE, status=f"failed: {type(error).__name__}: {error}")
        print_section(section, judge=not settings.quick)
        results[name] = section.to_json()

    print_goals(results, judge=not settings.quick)
    output = {"machine": info, "settings": {"quick": settings.quick, "repeats": settings.repeats,
                                            "target_s": settings.target_s},
              "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "sections": results}
    try:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        files.write_json(args.json, output)
    except OSError as exc:
        cli.error(PROG, f"--json {args.json}: cannot be written ({exc.strerror or exc})", usage=False)
    print(f"\nfigures written to {args.json}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
