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
    return (f"step {step:6d} t={time:9.3f} chan={'busy' if busy else 'idle'} [{symbols}] spread={spread:8.4f} "
            f"cost={cost:10.6f}")


def rgb_frame(history: History, n_agents: int, tau: float, mac: str) -> np.ndarray:
    """Draw the states' recent trajectories over a channel timeline; return an ``(H, W, 3)`` uint8 image."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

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
    styles = {"send": ("|", "tab:blue"), "deliver": ("o", "tab:green"), "lose": ("x", "tab:red"),
              "refuse": (".", "0.6")}
    for kind, (marker, colour) in styles.items():
        pts = [(t, a) for t, a, k in history.events if k == kind]
        if pts:
            t, a = zip(*pts, strict=True)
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


class CopyRenderer:
    """Rendering state of one copy of a core, shared by every face (PettingZoo, Gymnasium, VecEnv).

    Feed it each step's :class:`~cnet_env.sim.core.StepResult`; it keeps the recent history for ``rgb_array`` and the
    last text line for ``ansi``/``human``.

    :param core: the simulator (a :class:`~cnet_env.sim.core.ConsensusCore`)
    :param render_mode: ``None``, ``"human"``, ``"ansi"`` or ``"rgb_array"``
    :param copy: which copy to draw
    """

    def __init__(self, core, render_mode: str | None, copy: int = 0) -> None:
        self.core = core
        self.render_mode = render_mode
        self.copy = copy
        self.history = History()
        self.last_line = ""

    def start(self) -> None:
        """A new episode began: forget the past, record the initial state."""
        x = self.core.x[self.copy]
        self.history.clear()
        if self.render_mode is not None:
            self.history.record(0.0, x, [])
        self.last_line = ansi_line(0, 0.0, x, 0.0, "." * self.core.n_agents, False)

    def record(self, result) -> None:
        """Record the step that just happened (no-op without a render mode)."""
        if self.render_mode is None:
            return
        c, core = self.copy, self.core
        k = core.step_count
        t_start, t_end = (k - 1) * core.dt, k * core.dt
        events: list[tuple[float, int, str]] = []
        symbols = []
        # at the step's start and at its end, the first flag an agent has of each pair (the later symbol wins)
        marks = (((result.started, t_start, "send", "S"), (result.refused, t_start, "refuse", "R")),
                 ((result.delivered, t_end, "deliver", "+"), (result.lost, t_end, "lose", "x")))
        for i in range(core.n_agents):
            symbol = "."
            for pair in marks:
                for mask, time, kind, mark in pair:
                    if mask[c, i]:
                        events.append((time, i, kind))
                        symbol = mark
                        break
            symbols.append(symbol)
        self.history.record(t_end, core.x[c], events)
        busy = bool(core.in_flight[c] > 0)
        self.last_line = ansi_line(k, t_end, core.x[c], float(result.cost[c]), "".join(symbols), busy)
        if self.render_mode == "human":
            print(self.last_line)

    def render(self) -> np.ndarray | str | None:
        """``ansi``: the last step as text; ``rgb_array``: an image; ``human``: prints the text; else ``None``."""
        if self.render_mode == "ansi":
            return self.last_line
        if self.render_mode == "rgb_array":
            cfg = self.core.config
            return rgb_frame(self.history, cfg.n_agents, cfg.tau, cfg.mac)
        if self.render_mode == "human":
            print(self.last_line)
        return None
