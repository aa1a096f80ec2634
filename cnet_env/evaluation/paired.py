"""Paired comparisons: two or more policies scored on the same copies' noise (common random numbers).

Copy ``i`` of a run seeded with ``s`` sees the same noise and channel streams whatever the policy
(:mod:`cnet_env.sim.streams`: each copy's streams are spawned from the seed, and every step draws the same number
of variates), so two policies run with the same seed, copies, warm-up and measured window differ copy by copy
only by what they do with that noise. The difference of their costs is then measured copy by copy: its
standard error is that of the per-copy differences, which is smaller than the unpaired √(se₁² + se₂²) where the
two costs move together with the noise (a busy stretch of a copy costs every rule more), and never needs their
independence. :func:`evaluate_paired` runs the contenders so; :func:`paired_difference` compares two results.

Each copy's cost is what the run's estimator averages (:attr:`EvaluationResult.copy_costs`), so the paired
difference is the difference of the two reported costs to rounding, whichever estimator each used.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from cnet_env.evaluation.grid import EvaluationResult, evaluate_on_grid
from cnet_env.evaluation.protocol import BatchedPolicy
from cnet_env.evaluation.schedule import ScheduleHint
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import SeedLike

__all__ = ["Contender", "PairedDifference", "paired_difference", "common_window", "evaluate_paired"]


@dataclass(frozen=True)
class Contender:
    """One policy of a paired comparison, as :func:`evaluate_paired` scores it (on its decision grid)."""

    name: str
    """Its label (the key of its result)."""
    make_policy: Callable[[], BatchedPolicy]
    """Builds a fresh policy."""
    config: ConsensusConfig
    """The system it runs on (its own dt: a window is matched in time, not in steps)."""
    schedule: ScheduleHint | None = None
    """What is known of its timing (:func:`cnet_env.evaluation.run_schedule`)."""
    variance_reduction: str = "auto"
    """Its estimator (:func:`cnet_env.evaluation.evaluate_on_grid`)."""


@dataclass(frozen=True)
class PairedDifference:
    """``other − base`` of two results on the same copies: the mean per-copy difference and its standard error."""

    difference: float
    """Mean over copies of (other's cost − base's cost): the difference of their ``normalized_cost``."""
    stderr: float
    """Standard error of ``difference``: the standard deviation of the per-copy differences / √R."""
    z: float
    """``difference / stderr`` (±inf where the two differ with no spread, NaN where they are equal)."""
    unpaired_stderr: float
    """√(se_base² + se_other²), what the standard error would be if the two runs were independent."""
    correlation: float
    """Correlation between copies of the two per-copy costs (NaN where one has no spread)."""
    n_copies: int
    """R, the copies compared."""

    def as_dict(self) -> dict[str, Any]:
        """The fields as a dict (for JSON: non-finite numbers as ``None``)."""
        return {key: None if isinstance(value, float) and not math.isfinite(value) else value
                for key, value in asdict(self).items()}


def paired_difference(base: EvaluationResult, other: EvaluationResult, load_slope: float | None = None
                      ) -> PairedDifference:
    """``other − base`` copy by copy (both runs on the same seed and copies).

    With ``load_slope`` s = dJ/d(load) of ``other``'s family (its cost against its load as its parameter moves),
    ``other`` is first moved to ``base``'s load: copy ``i`` counts ``J_other,i − s·(L_other,i − L_base,i)``, whose
    mean is ``other``'s cost at ``base``'s load to first order, so two rules that send slightly differently are
    compared at one load, and the noise of the two loads enters the standard error copy by copy.

    :param base: the first result (e.g. a learned trigger)
    :param other: the second (e.g. a reference)
    :param load_slope: s, or ``None``: the raw difference, at the loads the two ran at
    :return: the paired difference
    :raises ValueError: a result without per-copy costs (not a grid answer), or results of different copies, or a
        non-finite slope
    """
    for name, result in (("base", base), ("other", other)):
        if result.copy_costs is None or (load_slope is not None and result.copy_loads is None):
            raise ValueError(f"{name} has no per-copy costs (only a grid answer of evaluate_on_grid has them)")
    a, b = np.asarray(base.copy_costs, dtype=np.float64), np.asarray(other.copy_costs, dtype=np.float64)
    if a.shape != b.shape or a.size < 2:
        raise ValueError(f"a paired difference needs the same copies (>= 2) in both runs, got {a.size} and {b.size}")
    if load_slope is not None:
        if not math.isfinite(load_slope):
            raise ValueError(f"load_slope must be finite, got {load_slope!r}")
        b = b - load_slope * (np.asarray(other.copy_loads) - np.asarray(base.copy_loads))
    per_copy = b - a
    difference = float(per_copy.mean())
    stderr = float(per_copy.std(ddof=1) / math.sqrt(per_copy.size))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = float(np.float64(difference) / np.float64(stderr))
        spread = a.std() * b.std()
        correlation = float(((a - a.mean()) * (b - b.mean())).mean() / spread) if spread > 0 else math.nan
    return PairedDifference(difference, stderr, z, math.hypot(base.stderr, other.stderr), correlation, int(a.size))


def common_window(runs: Sequence[tuple[float, int, int]]) -> tuple[float, float]:
    """The window every run of a paired comparison measures: the longest warm-up and the longest measured time.

    :param runs: ``(dt, warmup_steps, steps)`` of each contender's own (adaptive) run
    :return: ``(warm-up time, measured time)``
    """
    if not runs:
        raise ValueError("common_window needs at least one run")
    return max(dt * warmup for dt, warmup, _ in runs), max(dt * steps for dt, _, steps in runs)


def _steps(time: float, dt: float) -> int:
    return max(1, math.ceil(time / dt - 1e-9))  # a window of whole steps, at least as long as asked


def evaluate_paired(contenders: Sequence[Contender], *, n_copies: int = 128, seed: SeedLike = 0,
                    target_rel_stderr: float = 0.005, max_steps: int = 1_000_000,
                    window: tuple[float, float] | None = None,
                    progress: Callable[[str], bool | Callable[[int], None] | None] | None = None
                    ) -> tuple[dict[str, EvaluationResult], dict[str, PairedDifference]]:
    """Score every contender on the same copies' noise and compare each with the first.

    Every run has the same seed and copies, and the same warm-up and measured window in time (so copy ``i`` of
    every contender on the same dt sees the same noise at the same step): ``window`` where given, else
    :func:`common_window` of the contenders' own adaptive runs to ``target_rel_stderr`` (a first pass), after
    which every contender whose own run had another window is run again on the common one. A run of a fixed
    window has no error target (it measures exactly that window, and its standard error is what it is).

    :param contenders: the policies; the first is the base of every difference
    :param n_copies: copies of every run
    :param seed: their common seed
    :param target_rel_stderr: the first pass's target (each run stops there, or at ``max_steps``)
    :param max_steps: the first pass's cap on steps per copy
    :param window: ``(warm-up time, measured time)`` of every run (no first pass)
    :param progress: ``progress(name)`` gives each run's ``progress`` argument (default: none)
    :return: ``({name: result}, {name: paired difference of that contender − the first})`` (the first has none)
    :raises ValueError: no contenders, two of one name, or a window that is not positive
    """
    if not contenders:
        raise ValueError("evaluate_paired needs at least one contender")
    names = [c.name for c in contenders]
    if len(set(names)) != len(names):
        raise ValueError(f"contender names must differ, got {names}")
    if window is not None and not (window[0] >= 0 and window[1] > 0):
        raise ValueError(f"window must be (warm-up time >= 0, measured time > 0), got {window!r}")

    def run(contender: Contender, target: float, **kwargs: Any) -> EvaluationResult:
        return evaluate_on_grid(contender.make_policy(), contender.config, n_copies=n_copies, seed=seed,
                                target_rel_stderr=target, schedule=contender.schedule,
                                variance_reduction=contender.variance_reduction,
                                progress=None if progress is None else progress(contender.name), **kwargs)

    results: dict[str, EvaluationResult] = {}
    if window is None:
        results = {c.name: run(c, target_rel_stderr, max_steps=max_steps) for c in contenders}
        window = common_window([(c.config.dt, results[c.name].warmup_steps, results[c.name].steps)
                                for c in contenders])
    warmup_time, measure_time = window
    for contender in contenders:
        dt = contender.config.dt
        warmup, steps = _steps(warmup_time, dt) if warmup_time > 0 else 0, _steps(measure_time, dt)
        done = results.get(contender.name)
        if done is None or (done.warmup_steps, done.steps) != (warmup, steps):
            # exactly this window: min_steps = max_steps = steps
            results[contender.name] = run(contender, math.inf, warmup_steps=warmup, min_steps=steps,
                                          max_steps=steps)
    base = results[contenders[0].name]
    return results, {c.name: paired_difference(base, results[c.name]) for c in contenders[1:]}
