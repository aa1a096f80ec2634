"""The package's one progress bar (:class:`ProgressBar`): tqdm on stderr, drawn only once the work has run a
while. The evaluation draws it over its measured steps; the command lines and trainers over points, generations
and rollouts (:mod:`cnet_env.experiments.cli` and ``training/``).
"""

from __future__ import annotations

import sys
import time
from typing import Any

__all__ = ["ProgressBar"]


class ProgressBar:
    """The package's progress bar: tqdm on stderr, drawn only once the work has run ``delay`` seconds, so quick work
    stays silent and a long one (e.g. an evaluation of a policy that never transmits, which runs to its cap) shows
    where it is. Called with a count (``bar(steps)``: :func:`cnet_env.evaluation.evaluate`'s ``progress=``
    callback) or stepped (:meth:`update`).

    :param total: where the bar ends (e.g. an evaluation's ``max_steps``, a trainer's generations)
    :param desc: the bar's label
    :param unit: what it counts
    :param delay: seconds before the bar is drawn
    :param disable: never draw it
    :param initial: the count it starts at (a resumed run)
    """

    def __init__(self, total: int | None, desc: str = "evaluate", *, unit: str = "step", delay: float = 2.0,
                 disable: bool = False, initial: int = 0) -> None:
        self.total, self.desc, self.unit, self.delay, self.disable = total, desc, unit, delay, disable
        self.started = time.perf_counter()
        self.bar: Any = None
        self.steps = self.initial = initial

    def __call__(self, steps: int, postfix: str | None = None) -> None:
        """Record that the count has reached ``steps`` (called after each chunk of work)."""
        if self.disable:
            return
        if self.bar is None:
            if time.perf_counter() - self.started < self.delay:
                self.steps = steps
                return
            from tqdm.auto import tqdm  # tqdm.auto: a notebook gets its widget

            self.bar = tqdm(total=self.total, initial=self.initial, desc=self.desc, unit=self.unit,
                            unit_scale=self.unit == "step",  # thousands of steps: 3.00k; generations: 7/10
                            file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
            self.bar.update(self.steps - self.initial)
        self.bar.update(max(0, steps - self.steps))
        self.steps = steps
        if postfix is not None:
            self.bar.set_postfix_str(postfix, refresh=False)

    def update(self, n: int = 1, postfix: str | None = None) -> None:
        """Advance the count by ``n``; ``postfix``: a short status shown after the bar."""
        self(self.steps + n, postfix)

    def write(self, message: str) -> None:
        """Print ``message`` on stderr (above the bar, if it is drawn)."""
        if self.bar is None:
            print(message, file=sys.stderr, flush=True)
        else:
            self.bar.write(message, file=sys.stderr)

    def close(self) -> None:
        """Close the bar (if it was drawn)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __enter__(self) -> ProgressBar:
        self.started = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
