"""Timing machinery shared by every benchmark section.

A benchmark compares a *subject* (something of this package) with a *reference* (a minimal or floor
implementation of the same work) measured in the same process, so the ratio stays meaningful when the machine,
its load or the Python build changes. Both are :class:`Workload` objects that run a given number of iterations;
each is calibrated once so one repetition lasts about ``target_s``, then the two are timed alternately
(subject, reference, subject, ...) so a slow patch of the machine hits both. Every figure reports the median,
min and max over the repetitions, and the ratio of medians together with the range of the per-pair ratios.
"""

from __future__ import annotations

import contextlib
import gc
import importlib.util
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Workload:
    """Something to time: ``run(k)`` performs ``k`` iterations of the same unit of work.

    :param label: what it is, as printed
    :param units_per_iteration: how many counted units (steps, agent-steps, ...) one iteration does
    :param run: performs the given number of iterations
    """

    label: str
    units_per_iteration: float
    run: Callable[[int], None]

    def timing(self, unit: str, repeats: int, label: str | None = None) -> Timing:
        """``repeats`` repetitions of one iteration each, not calibrated (for an iteration that takes seconds).

        :param unit: unit of the rates
        :param repeats: repetitions
        :param label: the timing's label (default the workload's)
        """
        return Timing(label or self.label, unit, [time_once(self, 1)[0] for _ in range(repeats)], 1)


@dataclass
class Timing:
    """Rates (units per second) of the repetitions of one workload."""

    label: str
    unit: str
    rates: list[float]
    iterations_per_repeat: int
    cpu_rates: list[float] = field(default_factory=list)
    """The same repetitions measured in process CPU time (``time.process_time``): units per CPU-second. Where it
    is well above the wall-clock rate, other processes were competing for the cores during the measurement."""

    @property
    def busy_factor(self) -> float | None:
        """Median wall-clock rate over median CPU-time rate (about 1 on an idle machine; ``None`` if unknown)."""
        if not self.cpu_rates:
            return None
        return self.median / float(np.median(self.cpu_rates))

    @property
    def median(self) -> float:
        """Median rate over the repetitions."""
        return float(np.median(self.rates))

    @property
    def min(self) -> float:
        """Slowest repetition."""
        return float(np.min(self.rates))

    @property
    def max(self) -> float:
        """Fastest repetition."""
        return float(np.max(self.rates))

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (median, min, max and every repetition)."""
        return {"label": self.label, "unit": self.unit, "median": self.median, "min": self.min, "max": self.max,
                "repeats": len(self.rates), "iterations_per_repeat": self.iterations_per_repeat, "rates": self.rates,
                "cpu_rates": self.cpu_rates, "wall_over_cpu": self.busy_factor}


@dataclass
class Goal:
    """A target for a figure: ``ratio >= value`` (``kind="ratio_at_least"``) or ``value <= ...`` (``"at_most"``).

    :param kind: ``"ratio_at_least"`` (subject/reference at least ``value``) or ``"at_most"`` (the figure's
        median at most ``value``, e.g. seconds or a share)
    :param value: the threshold
    :param met: whether the measured figure meets it
    """

    kind: str
    value: float
    met: bool

    def target(self) -> str:
        """The threshold as text, e.g. ``>= 0.50x`` or ``<= 120``."""
        return f">= {self.value:.2f}x" if self.kind == "ratio_at_least" else f"<= {self.value:g}"

    def describe(self, judge: bool = True) -> str:
        """One-line verdict, e.g. ``goal >= 0.50x: MET``.

        :param judge: say MET or MISSED; ``False`` (a ``--quick`` run, whose tiny sizes make the figure meaningless)
            names the goal and says it is not judged
        """
        if not judge:
            return f"goal {self.target()} (not judged: --quick sizes)"
        return f"goal {self.target()}: {'MET' if self.met else 'MISSED'}"


@dataclass
class Figure:
    """One measured figure, with its same-process reference, the ratio and the goal (if any)."""

    name: str
    subject: Timing
    reference: Timing | None = None
    goal: Goal | None = None
    notes: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float | None:
        """Median of the subject over median of the reference (``None`` without a reference)."""
        if self.reference is None:
            return None
        return self.subject.median / self.reference.median

    def ratio_goal(self, value: float) -> Figure:
        """Give the figure the goal ``ratio >= value`` (it needs a reference).

        :param value: the least ratio
        :return: the figure itself
        """
        assert self.ratio is not None, "a ratio goal needs a reference"
        self.goal = Goal("ratio_at_least", value, self.ratio >= value)
        return self

    @property
    def pair_ratio_range(self) -> tuple[float, float] | None:
        """Min and max of the ratios of the interleaved pairs (subject repetition i over reference repetition i)."""
        if self.reference is None:
            return None
        pairs = np.asarray(self.subject.rates) / np.asarray(self.reference.rates)
        return float(pairs.min()), float(pairs.max())

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form of the figure."""
        out: dict[str, Any] = {"name": self.name, "subject": self.subject.to_json()}
        if self.reference is not None:
            low, high = self.pair_ratio_range  # type: ignore[misc]
            out["reference"] = self.reference.to_json()
            out["ratio"] = self.ratio
            out["pair_ratio_min"], out["pair_ratio_max"] = low, high
        if self.goal is not None:
            out["goal"] = asdict(self.goal)
        if self.notes:
            out["notes"] = self.notes
        out.update(self.extra)
        return out

    def lines(self, judge: bool = True) -> list[str]:
        """Human-readable lines (subject, reference, ratio and goal).

        :param judge: give the goal's verdict (:meth:`Goal.describe`); ``False`` for a ``--quick`` run
        """
        s = self.subject
        out = [f"  {self.name}", f"    {s.label:<44} {format_rate(s)} {s.unit}"]
        if self.reference is not None:
            r = self.reference
            low, high = self.pair_ratio_range  # type: ignore[misc]
            out.append(f"    {r.label:<44} {format_rate(r)} {r.unit}")
            verdict = f"    ratio {self.ratio:.3f}x (pairs {low:.3f}-{high:.3f})"
            if self.goal is not None:
                verdict += f"   {self.goal.describe(judge)}"
            out.append(verdict)
        elif self.goal is not None:
            out.append(f"    {self.goal.describe(judge)}")
        if self.notes:
            out.append(f"    note: {self.notes}")
        busy = s.busy_factor
        if busy is not None and busy < 0.8:
            out.append(f"    note: machine busy during this figure (wall-clock rate = {busy:.2f} x CPU-time rate)")
        return out


@dataclass
class Section:
    """What one section produced: a status (``"ok"`` or ``"skipped: ..."``), figures, tables and notes."""

    name: str
    title: str
    status: str = "ok"
    figures: list[Figure] = field(default_factory=list)
    tables: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    load_average: tuple[float, float] | None = None
    """1-minute load average before and after the section (other processes compete for the cores)."""
    print_figures: bool = True
    """False: print only the notes (e.g. a table summarising many figures); the JSON has every figure."""

    def skipped_without(self, *modules: str, extra: str | None = None) -> bool:
        """Mark the section skipped, and say so, unless every module of ``modules`` can be imported.

        :param modules: the modules the section needs
        :param extra: the package's extra that installs them (named in the status)
        """
        missing = [name for name in modules if not module_available(name)]
        if missing:
            hint = f" (pip install -e '.[{extra}]')" if extra else ""
            self.status = f"skipped: not installed: {', '.join(missing)}{hint}"
        return bool(missing)

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form of the section."""
        return {"title": self.title, "status": self.status, "wall_s": self.wall_s,
                "load_average_before_after": self.load_average, "figures": [f.to_json() for f in self.figures],
                "tables": self.tables, "notes": self.notes}


@dataclass(frozen=True)
class Settings:
    """How hard to measure, shared by all sections.

    :param quick: tiny sizes (a CI smoke run: checks the scripts work, the figures mean little)
    :param repeats: repetitions of every fast measure (at least 5 unless quick)
    :param target_s: wall time aimed at for one repetition of one workload
    """

    quick: bool = False
    repeats: int = 7
    target_s: float = 0.25

    @classmethod
    def make(cls, quick: bool, repeats: int | None = None) -> Settings:
        """Default settings for a full or a quick run; ``repeats`` overrides the number of repetitions."""
        if repeats is not None and repeats < 1:
            raise ValueError(f"repeats must be >= 1, got {repeats}")
        return cls(quick=quick, repeats=repeats or (5 if quick else 7), target_s=0.005 if quick else 0.25)


def calibrate(workload: Workload, target_s: float, max_iterations: int = 1 << 24) -> int:
    """Number of iterations for which one repetition lasts at least ``target_s`` (after a warm-up run).

    :param workload: what to time
    :param target_s: wall time aimed at
    :param max_iterations: upper bound on the result
    :return: iterations per repetition (>= 1)
    """
    workload.run(1)  # warm-up: first-call costs (allocation, caches, lazy imports) stay out of the timing
    iterations = 1
    while True:
        start = time.perf_counter()
        workload.run(iterations)
        elapsed = time.perf_counter() - start
        if elapsed >= target_s or iterations >= max_iterations:
            return iterations
        # grow towards the target, at most 10x per try so a noisy short run cannot overshoot wildly
        grow = 10.0 if elapsed <= 0 else min(10.0, max(1.5, 1.2 * target_s / elapsed))
        iterations = min(max_iterations, int(np.ceil(iterations * grow)))


def time_once(workload: Workload, iterations: int) -> tuple[float, float]:
    """Rates (units per wall-clock second, units per CPU-second) of one repetition, garbage collector paused."""
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        cpu_start = time.process_time()
        start = time.perf_counter()
        workload.run(iterations)
        elapsed = time.perf_counter() - start
        cpu_elapsed = time.process_time() - cpu_start
    finally:
        if gc_was_enabled:
            gc.enable()
    units = iterations * workload.units_per_iteration
    return units / elapsed, (units / cpu_elapsed if cpu_elapsed > 0 else float("nan"))


def compare(subject: Workload, reference: Workload | None, unit: str, settings: Settings, repeats: int | None = None,
            max_iterations: int = 1 << 24) -> tuple[Timing, Timing | None]:
    """Time ``subject`` and ``reference`` alternately, ``repeats`` repetitions each.

    :param subject: the package's workload
    :param reference: the same-process reference (``None``: time the subject alone)
    :param unit: unit of the rates, e.g. ``"agent-steps/s"``
    :param settings: repetitions and target time
    :param repeats: overrides ``settings.repeats``
    :param max_iterations: cap on iterations per repetition
    :return: the two timings
    """
    timed = [(workload, Timing(workload.label, unit, [], calibrate(workload, settings.target_s, max_iterations)))
             for workload in (subject, reference) if workload is not None]
    for _ in range(repeats or settings.repeats):
        for workload, timing in timed:
            wall_rate, cpu_rate = time_once(workload, timing.iterations_per_repeat)
            timing.rates.append(wall_rate)
            timing.cpu_rates.append(cpu_rate)
    return timed[0][1], timed[1][1] if reference is not None else None


def format_rate(timing: Timing) -> str:
    """``median [min, max]`` with engineering-style suffixes."""
    return f"{si(timing.median):>8} [{si(timing.min)}, {si(timing.max)}]"


def si(value: float) -> str:
    """Compact number: 1234567 -> ``1.23M``."""
    for threshold, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if abs(value) >= threshold:
            return f"{value / threshold:.3g}{suffix}"
    return f"{value:.3g}"


@contextlib.contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """``torch.set_num_threads(threads)`` inside the block, the old number restored after it."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def load_average() -> float:
    """The 1-minute load average (NaN where the platform has none)."""
    return os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")


def module_available(name: str) -> bool:
    """Whether ``import name`` would find the module (without importing it)."""
    try:
        return importlib.util.find_spec(name) is not None
    except ModuleNotFoundError:  # parent package missing
        return False


def cpu_model() -> str:
    """CPU model name from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    with contextlib.suppress(OSError), open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
        for line in cpuinfo:
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    return platform.processor() or "unknown"


def _git(*args: str) -> str | None:
    try:
        done = subprocess.run(["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout.strip()


def machine_info() -> dict[str, Any]:
    """What the figures were measured on: CPU, cores, library versions, the code's git commit."""
    info: dict[str, Any] = {
        "cpu_model": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "python": sys.version.split()[0],
        "python_implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "numpy": np.__version__,
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "git_commit": _git("rev-parse", "HEAD"),
        # read-only: lists modified files so a figure can be tied to uncommitted code
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
    }
    for package in ("gymnasium", "pettingzoo", "stable_baselines3", "torch", "scipy"):
        try:
            module = __import__(package)
            info[package] = getattr(module, "__version__", "unknown")
        except ImportError:
            info[package] = None
    if info["torch"] is not None:
        import torch

        info["torch_threads"] = torch.get_num_threads()
    return info
