"""One trigger for any team size and load budget: a :class:`~cnet_env.policies.shaped.ShapedThreshold` whose
shape is a function of (N, L).

:class:`ConditionedThreshold` maps the conditioning features φ(N, L) of :func:`conditioning_features` linearly to
the shape of a :class:`ShapedThreshold` (the log-factors ``g`` at the knots, the lost factor and the carry), and
to a first guess of its log-threshold::

    shape(N, L) = φ(N, L) · W,         log Δ(N, L, τ) = ½·log τ + ψ(N, L) · w − mean of g at the knots,

so ``rule(N, L, tau, dt)`` is an ordinary :class:`ShapedThreshold` (N and L are constants of the deployment, like
τ). The knots are in units of τ, Δ in units of √τ, so the map carries over to other τ at the same dt/τ; why the
features are bounded (2/N, ℓ = (L − ½)/0.3): ``docs/learned-triggers.md``, "One trigger for any team size and load
budget". The guess ψ·w is only where a calibration starts (the load a threshold gives depends on the channel's
details): every consumer moves ``log_delta`` to the asked load and reports what it did.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from cnet_env.policies.shaped import FIRST_KNOTS_TAU, ShapedThreshold, check_rule_json
from cnet_env.theory.checks import check_integer, check_real, check_reals

__all__ = ["CONDITIONING_FEATURES", "LOG_DELTA_FEATURES", "conditioning_features", "log_delta_features",
           "ConditionedThreshold"]

#: The names of the shape's conditioning features, in the order of :func:`conditioning_features`.
CONDITIONING_FEATURES: tuple[str, ...] = ("1", "l", "l^2", "2/N", "l*2/N")
#: The names of the log-threshold guess's features, in the order of :func:`log_delta_features`.
LOG_DELTA_FEATURES: tuple[str, ...] = ("1", "log L", "log(1 - L/2)", "log N")

_LOAD_CENTRE = 0.5
_LOAD_SCALE = 0.3


def _real(name: str, value: Any, **bounds: Any) -> float:
    checked = check_real(name, value, **bounds)
    assert checked is not None  # not optional
    return checked


def _check(n_agents: int, target_load: float) -> tuple[int, float]:
    n = check_integer("n_agents", n_agents, low=2)
    load = _real("target_load", target_load, low=0.0, high=1.0, low_open=True)
    return n, load


def conditioning_features(n_agents: int, target_load: float) -> np.ndarray:
    """φ(N, L): the inputs of the shape map, named by :data:`CONDITIONING_FEATURES`.

    ``[1, ℓ, ℓ², 2/N, ℓ·2/N]`` with ℓ = (L − 0.5)/0.3. Every entry is bounded for every N >= 2 and L in (0, 1].

    :param n_agents: the team size N >= 2
    :param target_load: the load budget L in (0, 1]
    :return: a float64 vector of :data:`CONDITIONING_FEATURES`' length
    :raises ValueError: N < 2 or L outside (0, 1]
    :raises TypeError: a non-integer N or a non-real L
    """
    n, load = _check(n_agents, target_load)
    ell = (load - _LOAD_CENTRE) / _LOAD_SCALE
    size = 2.0 / n
    return np.array([1.0, ell, ell * ell, size, ell * size])


def log_delta_features(n_agents: int, target_load: float) -> np.ndarray:
    """ψ(N, L): the inputs of the log-threshold guess, named by :data:`LOG_DELTA_FEATURES`.

    ET's load is about τ over the mean gap, a mean exit time ∝ Δ²/N-ish plus τ, so log Δ is close to linear in
    log L, log(1 − L/2) and log N; the calibration corrects the rest.

    :param n_agents: the team size N >= 2
    :param target_load: the load budget L in (0, 1]
    :return: a float64 vector of :data:`LOG_DELTA_FEATURES`' length
    """
    n, load = _check(n_agents, target_load)
    return np.array([1.0, math.log(load), math.log(1.0 - 0.5 * load), math.log(n)])


class ConditionedThreshold:
    """A family of :class:`ShapedThreshold` rules indexed by the team size N and the load budget L.

    Not a policy itself: :meth:`rule` gives the policy for one (N, L). Plain data (:meth:`to_json`), so loading
    one runs no code.

    :param shape_weights: W, ``(len(CONDITIONING_FEATURES), n_knots + 2)``: the log-factors at the knots, then the
        lost factor and the carry
    :param log_delta_weights: w, ``(len(LOG_DELTA_FEATURES),)``: the guess of the log-threshold's level (log Δ
        plus the mean of ``g`` at the knots: a shape that raises the threshold everywhere lowers log Δ alike), in
        units of √τ
    :param knots_tau: the knots of every rule, in units of τ
    :param backoff_tau: the carrier-sense backoff window, in units of τ (rounded to whole steps)
    """

    def __init__(self, shape_weights: np.ndarray | Sequence[Sequence[float]],
                 log_delta_weights: np.ndarray | Sequence[float], knots_tau: Sequence[float] = FIRST_KNOTS_TAU,
                 backoff_tau: float = 0.2) -> None:
        # every entry a finite real number (a bool is not one): what a hand-edited generalist.json can hold
        self.knots_tau = tuple(check_reals("knots_tau", knots_tau))
        n_shape = len(self.knots_tau) + 2
        weights = np.asarray(check_reals("shape_weights", shape_weights, ndim=2), dtype=np.float64)
        if weights.shape != (len(CONDITIONING_FEATURES), n_shape):
            raise ValueError(f"shape_weights must have shape ({len(CONDITIONING_FEATURES)}, {n_shape}), got "
                             f"{weights.shape}")
        log_weights = np.asarray(check_reals("log_delta_weights", log_delta_weights), dtype=np.float64)
        if log_weights.shape != (len(LOG_DELTA_FEATURES),):
            raise ValueError(f"log_delta_weights must have shape ({len(LOG_DELTA_FEATURES)},), got {log_weights.shape}")
        self.backoff_tau = _real("backoff_tau", backoff_tau, low=0.0)
        ShapedThreshold(0.0, knots_tau=self.knots_tau)  # validates the knots
        self.shape_weights = weights
        self.log_delta_weights = log_weights

    @classmethod
    def flat(cls, log_delta_weights: np.ndarray | Sequence[float], knots_tau: Sequence[float] = FIRST_KNOTS_TAU,
             backoff_tau: float = 0.2) -> ConditionedThreshold:
        """The family with ``g ≡ 0``: ET with carrier sense at every (N, L)."""
        return cls(np.zeros((len(CONDITIONING_FEATURES), len(knots_tau) + 2)), log_delta_weights, knots_tau,
                   backoff_tau)

    @property
    def n_weights(self) -> int:
        """Entries of W (what a search over the shape varies)."""
        return self.shape_weights.size

    def with_shape_weights(self, flat_weights: np.ndarray) -> ConditionedThreshold:
        """The family with W replaced by ``flat_weights`` (W row by row, :attr:`n_weights` values)."""
        return ConditionedThreshold(np.asarray(flat_weights, dtype=np.float64).reshape(self.shape_weights.shape),
                                    self.log_delta_weights, self.knots_tau, self.backoff_tau)

    def shape(self, n_agents: int, target_load: float) -> np.ndarray:
        """φ(N, L)·W: ``[*log_factors, lost_log_factor, carry]`` of the rule at (N, L)."""
        return conditioning_features(n_agents, target_load) @ self.shape_weights

    def log_delta(self, n_agents: int, target_load: float, tau: float) -> float:
        """The log-threshold guess at (N, L) for transmission time ``tau`` (½·log τ + ψ·w − mean of g at the knots)."""
        tau = _real("tau", tau, low=0.0, low_open=True)
        level = float(log_delta_features(n_agents, target_load) @ self.log_delta_weights)
        return 0.5 * math.log(tau) + level - float(self.shape(n_agents, target_load)[:len(self.knots_tau)].mean())

    def vector(self, n_agents: int, target_load: float, tau: float) -> np.ndarray:
        """The :meth:`ShapedThreshold.vector` of the rule at (N, L), with the guessed log Δ."""
        return np.concatenate([[self.log_delta(n_agents, target_load, tau)], self.shape(n_agents, target_load)])

    def backoff(self, tau: float, dt: float) -> float:
        """The backoff window in time units, a whole number of steps ``dt``."""
        return max(0, round(self.backoff_tau * tau / dt)) * dt

    def rule(self, n_agents: int, target_load: float, tau: float, dt: float,
             log_delta: float | None = None) -> ShapedThreshold:
        """The trigger for N agents at budget L (τ, dt of the system it will run on).

        :param log_delta: the calibrated log Δ (None: the guess, :meth:`log_delta`)
        """
        vector = self.vector(n_agents, target_load, tau)
        if log_delta is not None:
            vector[0] = _real("log_delta", log_delta)
        return ShapedThreshold.from_vector(vector, self.backoff(tau, dt), self.knots_tau)

    def to_json(self) -> dict[str, Any]:
        """The family as plain data, read back by :meth:`from_json`."""
        return {"rule": "conditioned_threshold", "conditioning_features": list(CONDITIONING_FEATURES),
                "log_delta_features": list(LOG_DELTA_FEATURES), "shape_weights": self.shape_weights.tolist(),
                "log_delta_weights": self.log_delta_weights.tolist(), "knots_tau": list(self.knots_tau),
                "backoff_tau": self.backoff_tau}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ConditionedThreshold:
        """The family written by :meth:`to_json`.

        :raises TypeError: ``data`` not a dict, or a field of the wrong type (named)
        :raises ValueError: another rule, features other than this version's, a missing field, or a value out of
            range (named)
        """
        check_rule_json(data, "conditioned_threshold", ())
        if (tuple(data.get("conditioning_features", ())) != CONDITIONING_FEATURES
                or tuple(data.get("log_delta_features", ())) != LOG_DELTA_FEATURES):
            raise ValueError(f"the rule's features {data.get('conditioning_features')!r} / "
                             f"{data.get('log_delta_features')!r} are not this version's {CONDITIONING_FEATURES!r} / "
                             f"{LOG_DELTA_FEATURES!r}")
        check_rule_json(data, "conditioned_threshold",
                        ("shape_weights", "log_delta_weights", "knots_tau", "backoff_tau"))
        return cls(data["shape_weights"], data["log_delta_weights"], data["knots_tau"], data["backoff_tau"])
