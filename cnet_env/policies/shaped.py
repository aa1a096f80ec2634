"""A structured, searchable trigger: ET with carrier sense whose threshold is a function of what the agent knows.

:class:`ShapedThreshold` is :class:`cnet_env.policies.EventTriggeredCarrierSense` with its constant threshold Δ
replaced by

    send when |e_i + β·c_i| >= Δ(s, lost) = exp(log_delta + g(s/τ) + lost_log_factor·lost),

where ``c_i`` is the agent's own noise that no delivered packet has corrected yet: at every start it adds what
``e_i`` held just before (its last observation), and every arrival clears it. After a collision the group still
disagrees by that noise, which ``e_i`` (restarted at the failed start) no longer shows; ``β`` (``carry``) weighs
it in, and ``s`` is the time since the last transmission start (observation ``time_since_start``), ``g`` is
piecewise linear between :data:`DEFAULT_KNOTS_TAU` (constant beyond the last knot) and ``lost`` is 1 when the
packet of the last start was not received (no arrival since that start's packet was due: a collision or a loss;
the group then still carries the disagreement that packet should have removed). Everything else is ET-CS: the
Brownian-bridge crossing test (against the threshold at the step's end), the same-step tie-break of fresh
triggers, and the pending requests with their random backoff on a busy channel.

With ``g ≡ 0``, ``lost_log_factor = 0`` and ``carry = 0`` the rule *is* ET-CS with Δ = exp(log_delta), decision for
decision and draw for draw (tested), so a search started there can only improve on ET-CS at equal load.

Why the shape helps: every arrival resets the whole group to consensus with stale information, so the cost
depends only on *when* starts happen and whether they arrive, not on who sends. The group's disagreement
grows with the time since the last start, which every agent observes; a threshold that falls with ``s``
makes the agents send at the times a full-state scheduler would, from local information only. How it is searched:
``docs/learned-triggers.md``, "The search on the deployed trigger".

The parameters can differ per copy (:meth:`ShapedThreshold.population`: one core evaluates a population).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np

from cnet_env.evaluation.protocol import PLAIN_CONTRACT, EstimatorContract, TimeModel
from cnet_env.policies.rules import EventTriggeredCarrierSense, add_bridge_crossings
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_E, OBS_E_STEP_START, OBS_TIME_SINCE_ARRIVAL, OBS_TIME_SINCE_START
from cnet_env.theory.checks import check_real, check_reals

__all__ = ["DEFAULT_KNOTS_TAU", "FIRST_KNOTS_TAU", "LOG_DELTA_LIMIT", "MAX_BUDGET", "RULE_KEYS", "ShapedThreshold",
           "check_rule_json", "knots_for_budget"]

#: The bound on ``log_delta``: Δ = exp(log_delta) is a positive finite double well inside it.
LOG_DELTA_LIMIT = 700.0
#: The fields of a rule's JSON (:meth:`ShapedThreshold.to_json`) besides ``"rule"``.
RULE_KEYS: tuple[str, ...] = ("log_delta", "log_factors", "lost_log_factor", "carry", "backoff", "knots_tau")

#: Times since the last start, in units of τ, at which the log-threshold's shape ``g`` is a free parameter: every
#: quarter τ up to 1.5τ, so that the threshold can change while the last packet is in flight (the first τ) and
#: just after it is due, then coarser.
DEFAULT_KNOTS_TAU: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0, 5.0)
#: The knots of the first searches (before the quarter-τ knots 0.25 and 0.75): the rules shipped then store them in
#: their ``trigger.json``, which keeps every rule's own knots, and the generalist's family keeps them.
FIRST_KNOTS_TAU: tuple[float, ...] = (0.0, 0.5, 1.0, 1.25, 1.5, 2.0, 3.0, 5.0)


#: The largest load budget a rule is searched at: with carrier sense one packet is in flight at a time, so the
#: load (starts × τ per unit time) cannot pass 1.
MAX_BUDGET = 1.0


def knots_for_budget(target_load: float | None) -> tuple[float, ...]:
    """The knots of a rule searched at load budget ``target_load``: :data:`DEFAULT_KNOTS_TAU`, and at low budgets,
    where the mean gap between starts τ/L passes 5τ, two more at 1.5 and 2.5 mean gaps (those beyond 6.25τ), so
    that the shape still bends where most gaps end.

    :param target_load: the budget L in (0, 1]; None: the default knots
    """
    if target_load is None:
        return DEFAULT_KNOTS_TAU
    if not 0.0 < target_load <= MAX_BUDGET:
        raise ValueError(f"target_load must lie in (0, {MAX_BUDGET:g}], got {target_load!r}")
    extra = tuple(round(m / target_load, 6) for m in (1.5, 2.5) if m / target_load > 1.25 * DEFAULT_KNOTS_TAU[-1])
    return DEFAULT_KNOTS_TAU + extra


def check_rule_json(data: Any, rule: str, keys: Sequence[str]) -> None:
    """Refuse ``data`` (TypeError, ValueError) unless it is a dict of ``"rule": rule`` with every key of ``keys``."""
    if not isinstance(data, dict):
        raise TypeError(f"a {rule} rule is a JSON object, got {type(data).__name__}")
    if data.get("rule") != rule:
        raise ValueError(f"not a {rule} rule: rule = {data.get('rule')!r}")
    missing = [key for key in keys if key not in data]
    if missing:
        raise ValueError(f"the rule lacks {', '.join(missing)}")


class _UnlessCarried:
    """:class:`ShapedThreshold`'s ``estimator_contract``: ``contract`` where no candidate carries noise (carry 0),
    the plain contract where one does.

    The sign-symmetrised estimator averages over the signs of each agent's noise in each inter-start interval
    separately (:mod:`cnet_env.evaluation.estimators`), so it needs decisions that do not change when one such piece
    is negated. With carry β ≠ 0 the rule compares ``|e_i + β·c_i|``, and ``c_i`` holds the agent's pieces of
    earlier intervals: negating one of them and not the current one changes the decision
    (``tests/policies/test_shaped.py``). Negating every piece of a copy at once keeps the decisions, but that is not the
    estimator's premise.
    """

    def __init__(self, contract: EstimatorContract) -> None:
        self.contract = contract

    def __get__(self, policy: ShapedThreshold | None, owner: type | None = None) -> EstimatorContract:
        if policy is None or not np.any(policy.params[:, -1]):
            return self.contract
        return PLAIN_CONTRACT


class ShapedThreshold(EventTriggeredCarrierSense):
    """ET-CS with the threshold Δ(s, lost) of the module docstring; parameters per candidate.

    :param log_delta: log of the base threshold, in [−:data:`LOG_DELTA_LIMIT`, :data:`LOG_DELTA_LIMIT`]
    :param log_factors: ``g`` at the knots (exactly one per knot); ``None``: all 0
    :param lost_log_factor: added to the log-threshold while the last start's packet is missing
    :param carry: weight β of the uncorrected noise ``c_i`` of a lost packet
    :param backoff: ET-CS's backoff window (time, a whole number of steps; ``None``: τ)
    :param knots_tau: the knots, in units of τ: increasing, the first 0
    """

    stateful = True
    # |e_i|, clocks and flags only, where the carry is 0; plain averaging where a candidate carries noise
    estimator_contract = _UnlessCarried(EstimatorContract(noise_sign_invariant=True))
    # a learned rule is scored on the decision grid it was searched on, as every learned trigger (and every
    # reference beside it, cnet_env.experiments.references) is: evaluate() keeps the grid answer
    time_model: ClassVar[TimeModel | None] = None

    def __init__(self, log_delta: float, log_factors: Sequence[float] | np.ndarray | None = None,
                 lost_log_factor: float = 0.0, carry: float = 0.0, backoff: float | None = None,
                 knots_tau: Sequence[float] = DEFAULT_KNOTS_TAU) -> None:
        knots = np.asarray(check_reals("knots_tau", knots_tau), dtype=np.float64)
        if knots.size < 2 or knots[0] != 0.0 or not np.all(np.diff(knots) > 0):
            raise ValueError(f"knots_tau must be increasing, start at 0 and hold at least 2 knots, got {knots_tau!r}")
        factors = (np.zeros(knots.size) if log_factors is None
                   else np.asarray(check_reals("log_factors", log_factors), dtype=np.float64))
        if factors.size != knots.size:  # fewer failed at the first step, more were silently another rule
            raise ValueError(f"log_factors must hold one value per knot of knots_tau ({knots.size}), got "
                             f"{factors.size}")
        # Δ = exp(log_delta) must be a positive finite threshold
        base = check_real("log_delta", log_delta, low=-LOG_DELTA_LIMIT, high=LOG_DELTA_LIMIT)
        extra = [check_real(key, value) for key, value in
                 (("lost_log_factor", lost_log_factor), ("carry", carry))]
        assert base is not None  # not optional
        vector = np.concatenate([[base], factors, extra])
        self.knots = knots
        self._set_params(vector.reshape(1, -1), 1)
        super().__init__(math.exp(base), backoff)

    # ------------------------------------------------------------------ parameters
    @property
    def n_params(self) -> int:
        """Length of one candidate's parameter vector: log_delta, one log-factor per knot, lost_log_factor, carry."""
        return self.knots.size + 3

    @classmethod
    def population(cls, params: np.ndarray, copies_per_candidate: int, backoff: float | None = None,
                   knots_tau: Sequence[float] = DEFAULT_KNOTS_TAU) -> ShapedThreshold:
        """One policy for a population: row ``k`` of ``params`` drives copies ``k·C … k·C + C − 1``.

        :param params: ``(P, n_params)`` parameter vectors (see :meth:`vector`)
        :param copies_per_candidate: C >= 1
        :param backoff: as in the constructor (shared by the population)
        :param knots_tau: as in the constructor
        :return: the policy; reset it with ``n_copies = P·C``
        """
        params = np.asarray(params, dtype=np.float64)
        policy = cls(float(params.reshape(-1)[0]) if params.size else 0.0, backoff=backoff, knots_tau=knots_tau)
        if params.ndim != 2 or params.shape[1] != policy.n_params:
            raise ValueError(f"params must have shape (P, {policy.n_params}), got {params.shape}")
        policy._set_params(params, copies_per_candidate)
        return policy

    def _set_params(self, params: np.ndarray, copies: int) -> None:
        if isinstance(copies, bool) or not isinstance(copies, (int, np.integer)) or copies < 1:
            raise ValueError(f"copies_per_candidate must be an integer >= 1, got {copies!r}")
        if not np.all(np.isfinite(params)):
            raise ValueError("the parameters (log_delta, log_factors, lost_log_factor, carry) must be finite")
        self.params = params
        self.copies_per_candidate = int(copies)

    def set_log_delta(self, log_delta: np.ndarray) -> None:
        """Set each candidate's ``log_delta`` (``(P,)``) on a reset policy, keeping its state (a calibration step).

        :param log_delta: one finite value per candidate
        """
        log_delta = np.asarray(log_delta, dtype=np.float64)
        if log_delta.shape != (self.params.shape[0],) or not np.all(np.isfinite(log_delta)):
            raise ValueError(f"log_delta must hold {self.params.shape[0]} finite values, got shape {log_delta.shape}")
        self.params = self.params.copy()
        self.params[:, 0] = log_delta
        if self.config is not None:
            self._base = np.repeat(log_delta, self.n_copies // log_delta.size)[:, None]

    def vector(self) -> np.ndarray:
        """The first candidate's parameters ``[log_delta, *log_factors, lost_log_factor, carry]``."""
        return self.params[0].copy()

    def to_json(self) -> dict[str, Any]:
        """The rule as plain data (a single candidate), read back by :meth:`from_json`."""
        v = self.vector()
        return {"rule": "shaped_threshold", "log_delta": float(v[0]), "log_factors": v[1:-2].tolist(),
                "lost_log_factor": float(v[-2]), "carry": float(v[-1]), "backoff": self.backoff,
                "knots_tau": self.knots.tolist()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ShapedThreshold:
        """The rule written by :meth:`to_json`, checked as the constructor checks its arguments (a bool or a string
        is not a number, one log-factor per knot, ``log_delta`` in [−700, 700]).

        :raises TypeError: ``data`` not a dict, or a field of the wrong type (named)
        :raises ValueError: another rule, a missing field, or a value out of range (named)
        """
        check_rule_json(data, "shaped_threshold", RULE_KEYS)
        return cls(data["log_delta"], data["log_factors"], data["lost_log_factor"], data["carry"], data["backoff"],
                   data["knots_tau"])

    @classmethod
    def from_vector(cls, vector: Sequence[float] | np.ndarray, backoff: float | None = None,
                    knots_tau: Sequence[float] = DEFAULT_KNOTS_TAU) -> ShapedThreshold:
        """The rule of one parameter vector (:meth:`vector`)."""
        v = np.asarray(vector, dtype=np.float64)
        return cls(v[0], v[1:-2], v[-2], v[-1], backoff, knots_tau)

    # ------------------------------------------------------------------ the rule
    def _configure(self, config: ConsensusConfig) -> None:
        super()._configure(config)
        n_candidates = self.params.shape[0]
        if n_candidates == 1:
            rows = np.repeat(self.params, self.n_copies, axis=0)
        elif n_candidates * self.copies_per_candidate == self.n_copies:
            rows = np.repeat(self.params, self.copies_per_candidate, axis=0)
        else:
            raise ValueError(f"n_copies must be P·C = {n_candidates}·{self.copies_per_candidate} for this "
                             f"population, got {self.n_copies}")
        self._base = rows[:, :1]
        self._shape = rows[:, 1:-2]
        self._lost = rows[:, -2:-1]
        self._carry = rows[:, -1:]
        shape = (self.n_copies, self.n_agents)
        self._last_e = np.zeros(shape)
        self._uncorrected = np.zeros(shape)
        self._rows_index = np.arange(self.n_copies)[:, None]

    def _reset_copies(self, copies: np.ndarray) -> None:
        super()._reset_copies(copies)
        self._last_e[copies] = 0.0
        self._uncorrected[copies] = 0.0

    def knot_inputs(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What Δ(s, lost) reads at the observations ``obs``: ``(index, weight, lost)``, each ``(R, N)``: s/τ lies
        ``weight`` of the way from knot ``index`` to the next, and ``lost`` says the last start's packet is
        overdue."""
        assert self.config is not None
        tau, dt = self.config.tau, self.config.dt
        knots = self.knots
        since_start = obs[:, :, OBS_TIME_SINCE_START].astype(np.float64)
        x = np.clip(since_start / tau, 0.0, knots[-1])
        index = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, knots.size - 2)
        weight = (x - knots[index]) / (knots[index + 1] - knots[index])
        # the last start's packet was due τ after it and has not arrived (no arrival since then)
        since_arrival = obs[:, :, OBS_TIME_SINCE_ARRIVAL]
        lost = (since_start >= tau - 0.5 * dt) & (since_arrival > since_start - tau + 0.5 * dt)
        return index, weight, lost

    def thresholds(self, obs: np.ndarray) -> np.ndarray:
        """``(R, N)`` thresholds Δ(s, lost) at the observations ``obs``."""
        index, weight, lost = self.knot_inputs(obs)
        g = self._shape[self._rows_index, index] * (1.0 - weight) + self._shape[self._rows_index, index + 1] * weight
        return np.exp(self._base + g + self._lost * lost)

    def track_uncorrected(self, obs: np.ndarray) -> np.ndarray:
        """Update each agent's uncorrected noise c_i from the observations ``obs`` of this step, and return e_i now.

        A start (time since start = dt) adds e just before it; an arrival clears it."""
        assert self.config is not None
        dt = self.config.dt
        e_now = obs[:, :, OBS_E].astype(np.float64)
        new_start = obs[:, :, OBS_TIME_SINCE_START] < 1.5 * dt
        self._uncorrected[new_start] += self._last_e[new_start]
        self._uncorrected[obs[:, :, OBS_TIME_SINCE_ARRIVAL] < 1.5 * dt] = 0.0
        self._last_e[:] = e_now
        return e_now

    def _triggers(self, obs: np.ndarray) -> np.ndarray:
        assert self.config is not None
        dt = self.config.dt
        delta = self.thresholds(obs)
        self.track_uncorrected(obs)
        carried = self._carry * self._uncorrected
        if np.any(carried):
            obs = obs.copy()
            obs[:, :, OBS_E] += carried
            obs[:, :, OBS_E_STEP_START] += carried
        # compared in the observations' float32, as ET compares them with its scalar Δ
        fired = np.abs(obs[:, :, OBS_E]) >= delta.astype(obs.dtype)
        add_bridge_crossings(fired, obs, delta, dt, self.rng)
        return fired
