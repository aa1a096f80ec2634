"""Rendering of one copy: a compact text line per step, or a matplotlib picture (imported lazily)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np


@dataclass
class History:
    """The recent past of copy 0 kept for rendering: states and channel events.

    :param capacity: number of steps kept
    """

    capacity: int = 200
    times: deque = field(default_factory=deque)
    states: deque = field(default_factory=deque)
    events: deque = field(default_factory=deque)  # (time, agent, kind) with kind in send/deliver/lose/refuse

    def clear(self) -> None:
        """Forget everything (new episode)."""
        self.times.clear()
        self.states.clear()
        self.events.clear()

    def record(self, time: float, x: np.ndarray, events: list[tuple[float, int, str]]) -> None:
        """Append the state at ``time`` and the events of the step that led to it."""
        self.times.append(time)
        self.states.append(np.array(x, dtype=float))
        self.events.extend(events)
        while len(self.times) > self.capacity:
            self.times.popleft()
            self.states.popleft()
        horizon = self.times[0]
        while self.events and self.events[0][0] < horizon:
            self.events.popleft()


def ansi_line(step: int, time: float, x: np.ndarray, cost: float, symbols: str, busy: bool) -> str:
    """One text line: step, time, channel busy flag, per-agent action symbols, disagreement and step cost.

    Symbols per agent: ``.`` silent, ``S`` started, ``R`` refused, ``+`` its packet arrived, ``x`` its packet lost.
    """
    spread = float(np.max(x) - np.min(x))
    return f"step {step:6d} t={time:9.3f} chan={'busy' if busy else 'idle'} [{symbols}] spread={spread:8.4f} cost={cost:10.6f}"


def rgb_frame(history: History, n_agents: int, tau: float, mac: str) -> np.ndarray:
    """Draw the states' recent trajectories over a channel timeline; return an ``(H, W, 3)`` uint8 image."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(6.4, 4.0), dpi=80)
    canvas = FigureCanvasAgg(fig)
    ax_x, ax_c = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    times = np.array(history.times)
    if times.size:
        states = np.array(history.states)
        centred = states - states.mean(axis=1, keepdims=True)
        ax_x.plot(times, centred, lw=1)
    ax_x.set_ylabel("x_i − mean(x)")
    ax_x.set_title(f"cnet_env consensus, N={n_agents}, mac={mac}", fontsize=9)
    styles = {"send": ("|", "tab:blue"), "deliver": ("o", "tab:green"), "lose": ("x", "tab:red"), "refuse": (".", "0.6")}
    for kind, (marker, colour) in styles.items():
        pts = [(t, a) for t, a, k in history.events if k == kind]
        if pts:
            t, a = zip(*pts)
            ax_c.scatter(t, a, marker=marker, color=colour, s=18, label=kind)
    for t, a, k in history.events:
        if k == "send":
            ax_c.plot([t, t + tau], [a, a], color="tab:blue", lw=2, alpha=0.5)
    ax_c.set_ylim(-0.5, n_agents - 0.5)
    ax_c.set_ylabel("agent")
    ax_c.set_xlabel("time")
    if history.events:
        ax_c.legend(loc="upper left", fontsize=6, ncol=4)
    fig.tight_layout()
    canvas.draw()
    image = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
    return image
