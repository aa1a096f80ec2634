"""Validated configuration of the consensus simulator.

Every face of the package (PettingZoo, Gymnasium, the SB3 VecEnv, the evaluation sweeps) builds one
:class:`ConsensusConfig`, so a value out of its domain is rejected in one place, at construction, with an
error that names the parameter and its allowed range.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field, fields
from typing import Any

#: Channel models (medium access control protocols) understood by the simulator.
MAC_NAMES: tuple[str, ...] = ("tdma", "aloha", "slotted_aloha", "bernoulli", "ideal")

#: Render modes of the PettingZoo and Gymnasium faces.
RENDER_MODES: tuple[str, ...] = ("human", "ansi", "rgb_array")

# A time that should be a whole number of steps may differ from one by this relative amount (float round-off
# of e.g. 0.3 / 0.1), never more: anything larger is a configuration error, not something to round silently.
_WHOLE_STEPS_RTOL = 1e-9


def _check_real(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def _check_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    return int(value)


def whole_steps(name: str, duration: float, dt: float) -> int:
    """Return ``duration / dt`` as an int, or raise if it is not a whole number of steps.

    :param name: parameter name used in the error message
    :param duration: a time (same unit as ``dt``)
    :param dt: the decision period
    :return: the number of steps
    """
    ratio = duration / dt
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > _WHOLE_STEPS_RTOL * max(1.0, ratio):
        raise ValueError(
            f"{name} must be a positive whole number of steps of dt={dt!r}, got {name}={duration!r} "
            f"({ratio!r} steps)"
        )
    return steps


@dataclass(frozen=True)
class ConsensusConfig:
    """The parameters of one consensus-over-a-shared-channel system.

    Times are in the model's time unit (the Brownian noise has variance 1 per unit time).
    """

    n_agents: int = 3
    """Number of agents N (integer, N >= 2)."""
    mac: str = "aloha"
    """Channel model: one of ``tdma``, ``aloha``, ``slotted_aloha``, ``bernoulli``, ``ideal``."""
    tau: float = 0.1
    """Transmission time τ > 0, a whole number of steps of ``dt``."""
    dt: float = 0.01
    """Decision period dt > 0: agents decide whether to transmit every dt."""
    slot: float | None = None
    """TDMA slot length T_slot >= τ, a whole number of steps (``None``: T_slot = τ, i.e. load ρ = 1)."""
    loss_prob: float = 0.1
    """Packet loss probability p in [0, 1) of the ``bernoulli`` channel."""
    comm_cost: float = 0.0
    """Penalty λ >= 0 per transmission started, subtracted from the team reward."""
    max_cycles: int = 1000
    """Episode length in steps (>= 1); episodes end by truncation only."""
    render_mode: str | None = None
    """``None``, ``"human"`` (prints a text line per step), ``"ansi"`` or ``"rgb_array"``."""

    tau_steps: int = field(init=False, repr=False)
    slot_steps: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        n = _check_int("n_agents", self.n_agents)
        if n < 2:
            raise ValueError(f"n_agents must be an integer >= 2, got {n}")
        if not isinstance(self.mac, str) or self.mac not in MAC_NAMES:
            raise ValueError(f"mac must be one of {MAC_NAMES}, got {self.mac!r}")
        dt = _check_real("dt", self.dt)
        if dt <= 0:
            raise ValueError(f"dt must be > 0, got {dt!r}")
        tau = _check_real("tau", self.tau)
        if tau <= 0:
            raise ValueError(f"tau must be > 0, got {tau!r}")
        tau_steps = whole_steps("tau", tau, dt)
        if self.slot is None:
            slot, slot_steps = tau, tau_steps
        else:
            slot = _check_real("slot", self.slot)
            slot_steps = whole_steps("slot", slot, dt)
            if slot_steps < tau_steps:
                raise ValueError(f"slot must be >= tau={tau!r} (TDMA slot holds one packet), got slot={slot!r}")
        loss_prob = _check_real("loss_prob", self.loss_prob)
        if not 0.0 <= loss_prob < 1.0:
            raise ValueError(f"loss_prob must be in [0, 1), got {loss_prob!r}")
        comm_cost = _check_real("comm_cost", self.comm_cost)
        if comm_cost < 0:
            raise ValueError(f"comm_cost must be >= 0, got {comm_cost!r}")
        max_cycles = _check_int("max_cycles", self.max_cycles)
        if max_cycles < 1:
            raise ValueError(f"max_cycles must be an integer >= 1, got {max_cycles}")
        if self.render_mode is not None and self.render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {self.render_mode!r}")
        for name, value in (
            ("n_agents", n),
            ("dt", dt),
            ("tau", tau),
            ("slot", slot),
            ("loss_prob", loss_prob),
            ("comm_cost", comm_cost),
            ("max_cycles", max_cycles),
            ("tau_steps", tau_steps),
            ("slot_steps", slot_steps),
        ):
            object.__setattr__(self, name, value)

    @classmethod
    def from_kwargs(cls, **kwargs: Any) -> ConsensusConfig:
        """Build a config from keyword arguments, rejecting unknown keywords by name.

        :param kwargs: any of the dataclass fields
        :return: the validated config
        """
        allowed = {f.name for f in fields(cls) if f.init}
        unknown = sorted(set(kwargs) - allowed)
        if unknown:
            raise TypeError(f"unknown config keyword(s) {unknown}; allowed: {sorted(allowed)}")
        return cls(**kwargs)

    @property
    def load(self) -> float | None:
        """TDMA network load ρ = τ / T_slot (``None`` on other channels, where the policy sets the load)."""
        return self.tau / self.slot if self.mac == "tdma" else None
