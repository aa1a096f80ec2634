"""Points of the paper's cost-versus-load plane: parameters from a load, a run, and the matching theory.

One *point* is (policy, channel, N, nominal load ρ). :func:`build_point` turns it into a validated
:class:`~cnet_env.sim.config.ConsensusConfig` plus a policy (Δ, the TDMA slot, a period or a rate, all chosen
from ρ through :mod:`cnet_env.theory`), together with the analytic value it should be compared with;
:func:`run_point` simulates it with :func:`cnet_env.evaluation.evaluate` and returns one flat record (the
row of a CSV, the JSON of ``python -m baselines.evaluate``). Both command lines (``baselines.evaluate``,
``baselines.reproduce``) build on this module, so they choose parameters the same way.

Time unit: the normalised cost J/(τN(N−1)) depends only on ρ, N and the resolution dt/τ (Brownian
scaling), so τ = 1 by default.

Discrete monitoring, exactly. The bridge-corrected event trigger of :class:`~cnet_env.policies.EventTriggered`
fires at the end of the step that contains the continuous trigger's event, so its inter-event time is exactly
``T_d = dt·⌈T_ET/dt⌉`` (i.i.d.). The paper's ingredients then have exact discrete counterparts, computed by
:func:`et_discrete_moments` (in :mod:`cnet_env.theory.pricing`, re-exported here) from the same series as
:mod:`cnet_env.theory` (no Monte Carlo):

* E[T_d] = dt Σ_{k>=0} S(k·dt)^N (= E[T_ET] + dt/2 up to exponentially small terms);
* E[∫_0^{T_d} x_i² dt] = Σ_k [dt·m2(k·dt)·S(k·dt)^{N−1} + dt²/2·S(k·dt)^N] (on (k·dt, (k+1)·dt] the event has
  not happened iff T_ET > k·dt, and the state then grows by its own variance);
* pure ALOHA: two starts collide iff their gap is < τ = q·dt, i.e. iff T_ET <= (q−1)·dt, so Lemma 3's loss
  probability becomes 1 − S((q−1)·dt)^{2N}.

Plugged into Lemma 2's structure these give the cost the simulation must reproduce *at its dt*
(``theory_discrete``), which separates the discretisation error (``theory_discrete − theory``, O(dt)) from a
genuine disagreement between the simulated system and the paper's formula (``simulated − theory_discrete``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from cnet_env import theory
from cnet_env.evaluation import BatchedPolicy, ScheduleHint, continuous_mode, evaluate
from cnet_env.evaluation import run_schedule as schedule_rule
from cnet_env.evaluation.continuous import TAU_RANGE
from cnet_env.policies import (
    EventTriggered,
    EventTriggeredCarrierSense,
    RandomTrigger,
    TimeTriggered,
    et_delta_for_load,
    random_rate_for_load,
    tt_period_for_load,
)
from cnet_env.sim.channels import Channel, channel_class
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.streams import SeedLike
from cnet_env.theory.checks import check_integer, check_real
from cnet_env.theory.pricing import (  # noqa: F401 (the step-grid theory lived here: its names stay)
    NO_PREDICTION,
    EtDesign,
    Prediction,
    et_discrete_aloha_loss_prob,
    et_discrete_cost_normalized,
    et_discrete_moments,
)

#: Policy names of the command lines and of :func:`build_point`.
POLICY_NAMES: tuple[str, ...] = ("tt", "et", "et_cs", "random")

#: Default resolution of the event trigger: decision steps per mean inter-event time M, by N. The
#: discretisation error of the ideal-cost coefficient J̄̄_ET/(N(N−1)E[T]²) is about +0.93/M (N = 2), +0.51/M
#: (N = 3), +0.26/M (N = 6), +0.11/M (N = 12) and −0.01/M (N = 72), see :func:`et_discrete_moments`; a step
#: costs more at large N, so the resolution falls with N (errors 0.9 %, 0.6 %, 0.4 %, 0.2 %, 0.03 % of that
#: coefficient). Pure ALOHA's collision window shrinks by one step (see the module docstring), which matters
#: more at high load.
_STEPS_PER_EVENT: tuple[tuple[int, int], ...] = ((2, 100), (3, 80), (6, 60), (12, 50), (72, 40))

#: Largest denominator of ρ = m/k used to put τ and the TDMA slot on one step grid (dt = τ/m, slot = k·dt).
TDMA_MAX_DENOMINATOR = 100
#: Relative distance from the nominal ρ accepted by default for the TDMA grid (the theory is always evaluated
#: at the load m/k actually simulated).
TDMA_LOAD_RTOL = 1e-9

#: Most decision steps per mean inter-event time a point may need: beyond, no run fits (a load so low that
#: one event takes longer than a whole evaluation), and the trigger's step-grid sums would not fit in memory.
MAX_STEPS_PER_EVENT = 10**6


def default_steps_per_event(n_agents: int) -> int:
    """Default number of decision steps per mean ET inter-event time for ``n_agents`` agents.

    :param n_agents: N >= 2
    :return: M (interpolated on log N between the table's entries)
    """
    ns = np.log([n for n, _ in _STEPS_PER_EVENT])
    ms = np.log([m for _, m in _STEPS_PER_EVENT])
    return int(round(float(np.exp(np.interp(math.log(n_agents), ns, ms)))))


# ---------------------------------------------------------------------------------------------------------------
# points
# ---------------------------------------------------------------------------------------------------------------
@dataclass
class Point:
    """One simulated point: the system, the policy, and what theory says about it."""

    policy_name: str
    """``tt``, ``et``, ``et_cs`` or ``random``."""
    config: ConsensusConfig
    """The simulated system (its ``max_cycles`` is irrelevant: evaluation is one long run)."""
    make_policy: Callable[[], BatchedPolicy]
    """Builds a fresh policy."""
    rho: float
    """Nominal load asked for."""
    rho_design: float
    """Load the parameters are designed to give (τ/T_slot, τ/period, τ/E[T_d]); differs from ``rho`` by the
    rounding to the step grid."""
    params: dict[str, Any]
    """The policy's parameters (``delta``, ``slot``, ``period``, ``rate``, ``backoff``, ``bridge_correction``)."""
    theory: float | None
    """The paper's matching formula at ``rho_design`` (``None`` where there is none)."""
    theory_name: str | None
    """Which formula (e.g. ``"Theorem 3"``)."""
    p_theory: float | None
    """Lemma 3's p_PA(ρ) where it applies (ET on ``aloha``/``bernoulli``)."""
    theory_discrete: float | None = None
    """Exact prediction for the bridge-corrected trigger at this dt (ET only, see the module docstring)."""
    theory_exact: float | None = None
    """The model's exact continuous-time cost at ``rho_design`` where one is known: Theorem 3 (TT/TDMA), Theorem
    4's structure (ET on ``bernoulli``/``ideal``, where Lemma 2 holds), :func:`cnet_env.theory.et_aloha_cost_exact`
    (ET on pure ALOHA, where it does not) and :func:`cnet_env.theory.et_slotted_aloha_cost_exact`."""
    p_discrete: float | None = None
    """Exact loss probability at this dt (ET on ``aloha``: Lemma 3 on the step grid; ``bernoulli``: p)."""
    mean_interevent_design: float | None = None
    """Designed mean inter-event time (ET: E[T_d] at this dt, or E[T_ET] in continuous time; TT: the period)."""
    grid: bool = False
    """Whether the point is the system on its grid (parameters designed for the discrete trigger) or the paper's
    continuous-time system (parameters from the continuous formulas; :func:`run_point` answers for it: event by
    event for ET on aloha, bernoulli and ideal, else by extrapolation to dt → 0)."""
    extra: dict[str, Any] = field(default_factory=dict)


def _tdma_grid(rho: float, tau: float, rtol: float) -> tuple[float, float, float]:
    """ρ ≈ m/k with the smallest k (steps per slot) within ``rtol`` of ρ → (dt = τ/m, slot = k·dt, load m/k).

    The TDMA step cost is exact for any dt, so the coarsest grid on which both τ and the slot are whole
    steps is the cheapest (and, conditioning on fewer points of the path, the least noisy) one.
    """
    for k in range(1, TDMA_MAX_DENOMINATOR + 1):
        m = max(1, round(rho * k))
        if m <= k and abs(m / k - rho) <= rtol * rho:
            break
    else:
        frac = Fraction(rho).limit_denominator(TDMA_MAX_DENOMINATOR)
        m, k = max(1, frac.numerator), max(1, frac.denominator)
    dt = tau / m
    return dt, k * dt, m / k


def make_point(
    policy_name: str,
    config: ConsensusConfig,
    make_policy: Callable[[], BatchedPolicy],
    rho: float,
    params: dict[str, Any],
    *,
    rho_design: float | None = None,
    mean_interevent_design: float | None = None,
    prediction: Prediction = NO_PREDICTION,
    grid: bool = False,
) -> Point:
    """The one builder of a :class:`Point` (:func:`build_point`'s policies, :mod:`cnet_env.experiments.references`): the
    system, the policy, and what theory says about it, as one :class:`~cnet_env.theory.pricing.Prediction`.

    :param policy_name: the policy's name (``tt``, ``et``, ``et_cs``, ``random``, ``centralized``)
    :param config: the simulated system
    :param make_policy: builds a fresh policy
    :param rho: the nominal load asked for
    :param params: the policy's parameters
    :param rho_design: the load the parameters give (``None``: ``rho``)
    :param mean_interevent_design: the designed mean inter-event time (``None``: unknown)
    :param prediction: the theory fields (default: none)
    :param grid: whether the point is the system on its grid (see :attr:`Point.grid`)
    :return: the point
    """
    return Point(policy_name=policy_name, config=config, make_policy=make_policy, rho=rho,
                 rho_design=rho if rho_design is None else rho_design, params=params,
                 mean_interevent_design=mean_interevent_design, grid=grid, **dataclasses.asdict(prediction))


@dataclass(frozen=True)
class _Request:
    """What :func:`build_point` was asked, validated: the input of every policy's point builder."""

    policy: str
    mac: str
    channel: type[Channel]
    n_agents: int
    rho: float
    tau: float
    dt: float | None
    loss_prob: float
    """The system's ``loss_prob`` (p_PA(ρ) by default where it is the channel's parameter)."""
    steps_per_event: int | None
    bridge_correction: bool
    backoff: float | None
    tdma_load_rtol: float
    grid: bool

    def step_config(self) -> tuple[float, ConsensusConfig]:
        """The decision period (as given, else about M steps per mean inter-event time) and the system on it."""
        dt = self.dt
        if dt is None:
            m_target = default_steps_per_event(self.n_agents) if self.steps_per_event is None else self.steps_per_event
            q = max(1, round(self.rho * m_target)) if self.grid else 4 * max(1, round(self.rho * m_target / 4))
            dt = self.tau / q
        if self.tau / (self.rho * dt) > MAX_STEPS_PER_EVENT:
            raise ValueError(
                f"rho={self.rho!r} gives about {self.tau / (self.rho * dt):.3g} decision steps of dt={dt!r} between "
                f"events, more than MAX_STEPS_PER_EVENT={MAX_STEPS_PER_EVENT:g}: no run fits; choose a larger rho "
                "(or a larger dt)"
            )
        return dt, ConsensusConfig(n_agents=self.n_agents, mac=self.mac, tau=self.tau, dt=dt, loss_prob=self.loss_prob)


def _tt_point(req: _Request) -> Point:
    """TT: in its own slot on a scheduled channel (TDMA), else with a period of its own; priced by the channel
    (:meth:`~cnet_env.sim.channels.Channel.tt_prediction`: Theorem 3, Theorem 2)."""
    if req.channel.scheduled:
        if req.rho > 1.0:
            raise ValueError(f"rho must be in (0, 1] for TT on {req.mac} (a slot holds one packet), got {req.rho!r}")
        if req.dt is None:
            dt, slot, rho_design = _tdma_grid(req.rho, req.tau, req.tdma_load_rtol)
        else:
            from cnet_env.policies import tdma_slot_for_load

            dt, slot = req.dt, tdma_slot_for_load(req.rho, req.tau, req.dt)
            rho_design = req.tau / slot
        config = ConsensusConfig(n_agents=req.n_agents, mac=req.mac, tau=req.tau, dt=dt, slot=slot,
                                 loss_prob=req.loss_prob)
        prediction = req.channel.tt_prediction(rho_design, config.slot_steps, config.tau_steps, req.loss_prob)
        # the schedule's answer is the same on every grid: the point is not marked as the grid's
        return make_point("tt", config, TimeTriggered, req.rho, {"slot": config.slot, "period": config.slot},
                          rho_design=rho_design, mean_interevent_design=config.slot, prediction=prediction)
    dt, config = req.step_config()
    period_steps = max(1, round(tt_period_for_load(req.rho, req.tau) / dt))
    period = period_steps * dt
    rho_design = req.tau / period
    prediction = req.channel.tt_prediction(rho_design, period_steps, config.tau_steps, req.loss_prob)
    return make_point("tt", config, lambda: TimeTriggered(period), req.rho, {"period": period},
                      rho_design=rho_design, mean_interevent_design=period, prediction=prediction, grid=req.grid)


def _random_point(req: _Request) -> Point:
    """Random sending at the rate for the load (no theorem prices it)."""
    _, config = req.step_config()
    rate = random_rate_for_load(req.rho, req.n_agents, req.tau)
    return make_point("random", config, lambda: RandomTrigger(rate), req.rho, {"rate": rate},
                      mean_interevent_design=1.0 / (rate * req.n_agents), grid=req.grid)


def _et_design(req: _Request, dt: float) -> tuple[float, float | None, float, dict[str, Any]]:
    """The threshold of ET and ET-CS: ``(Δ, designed mean gap, rho_design, params)``."""
    if not req.grid:
        # the paper's system: Δ for E[T_ET] = τ/ρ; evaluated in the limit dt → 0
        delta = et_delta_for_load(req.rho, req.n_agents, req.tau)
        mean_d, rho_design = req.tau / req.rho, req.rho
    else:
        delta = et_delta_for_load(req.rho, req.n_agents, req.tau, dt if req.bridge_correction else None)
        if req.bridge_correction:
            mean_d, _ = et_discrete_moments(req.n_agents, delta, dt)
            rho_design = req.tau / mean_d
        else:
            mean_d, rho_design = None, req.rho  # the plain check's delay is not modelled exactly
    # The tie-break (one sender when several trigger in one step) stands in for the continuous-time side channel,
    # where the first crossing's start restarts everyone else's e at once; that holds only where a trigger starts
    # at once. Where requests wait (slotted ALOHA, TDMA, CSMA's deferrals) simultaneous triggers are real.
    params: dict[str, Any] = {"delta": delta, "bridge_correction": req.bridge_correction,
                              "one_sender_per_step": req.channel.admits_immediately}
    return delta, mean_d, rho_design, params


def _et_point(req: _Request) -> Point:
    """The paper's ET, priced by the channel (:meth:`~cnet_env.sim.channels.Channel.et_prediction`)."""
    dt, config = req.step_config()
    delta, mean_d, rho_design, params = _et_design(req, dt)
    bridge, one_sender = req.bridge_correction, params["one_sender_per_step"]
    design = EtDesign(n_agents=req.n_agents, rho=req.rho, rho_design=rho_design, delta=delta, dt=dt, tau=req.tau,
                      tau_steps=config.tau_steps, loss_prob=req.loss_prob, bridge_correction=bridge)
    return make_point("et", config,
                      lambda: EventTriggered(delta, bridge_correction=bridge, one_sender_per_step=one_sender),
                      req.rho, params, rho_design=rho_design, mean_interevent_design=mean_d,
                      prediction=req.channel.et_prediction(design), grid=req.grid)


def _et_cs_point(req: _Request) -> Point:
    """ET with carrier sense (no theorem prices it)."""
    dt, config = req.step_config()
    delta, mean_d, rho_design, params = _et_design(req, dt)
    params["backoff"] = req.tau if req.backoff is None else req.backoff

    def make() -> BatchedPolicy:
        return EventTriggeredCarrierSense(delta, backoff=params["backoff"], bridge_correction=req.bridge_correction,
                                          one_sender_per_step=params["one_sender_per_step"])

    return make_point("et_cs", config, make, req.rho, params, rho_design=rho_design, mean_interevent_design=mean_d,
                      grid=req.grid)


#: How each policy of :data:`POLICY_NAMES` makes its point.
_POINT_BUILDERS: dict[str, Callable[[_Request], Point]] = {
    "tt": _tt_point, "et": _et_point, "et_cs": _et_cs_point, "random": _random_point,
}


def build_point(
    policy: str,
    mac: str,
    n_agents: int,
    rho: float,
    *,
    tau: float = 1.0,
    dt: float | None = None,
    loss_prob: float | None = None,
    steps_per_event: int | None = None,
    bridge_correction: bool = True,
    backoff: float | None = None,
    tdma_load_rtol: float = TDMA_LOAD_RTOL,
    grid: bool = False,
) -> Point:
    """Choose a policy's parameters for load ``rho`` and the matching theory (which the channel gives:
    :meth:`~cnet_env.sim.channels.Channel.et_prediction`, :meth:`~cnet_env.sim.channels.Channel.tt_prediction`).

    Resolution (unless ``dt`` is given): TT on ``tdma`` uses ``dt = τ/m`` with ρ ≈ m/k (the smallest k with
    m/k within ``tdma_load_rtol`` of ρ, else the best fraction with k <= 100; ``rho_design`` = m/k) and slot
    ``k·dt`` (the step cost is exact in expectation for any dt, so a coarse grid costs no accuracy);
    the other policies use ``q = max(1, round(ρ·M))`` steps per τ, ``dt = τ/q``, i.e. about M steps per mean
    inter-event time (``steps_per_event``, default :func:`default_steps_per_event`).

    :param policy: one of :data:`POLICY_NAMES`
    :param mac: a registered channel (:data:`cnet_env.sim.config.MAC_NAMES`,
        :func:`cnet_env.sim.channels.register_channel`)
    :param n_agents: N >= 2
    :param rho: nominal network load > 0 (<= 1 for TT on TDMA)
    :param tau: transmission time τ > 0
    :param dt: decision period (τ must be a whole number of steps); ``None``: chosen as above
    :param loss_prob: Bernoulli loss p; ``None``: p_PA(ρ) of Lemma 3 on ``bernoulli`` (ignored elsewhere)
    :param steps_per_event: M (ET, ET-CS, random)
    :param bridge_correction: ET's continuous-monitoring correction
    :param backoff: ET-CS backoff window (time; ``None``: τ)
    :param tdma_load_rtol: TT on TDMA: accept m/k this close to ρ (relative) to get fewer steps per slot
    :param grid: the system on its grid: Δ designed so that the *discrete* trigger gives load ρ, compared with
        the step-grid formula. Default (``False``): the paper's continuous-time system: Δ from the continuous
        E[T_ET], τ/dt a multiple of 4 (so that dt, 2dt, 4dt all carry τ where :func:`run_point` extrapolates to
        dt → 0), compared with the paper's theorems directly; the step-grid formula stays as a diagnostic
    :return: the point
    """
    if policy not in POLICY_NAMES:
        raise ValueError(f"policy must be one of {POLICY_NAMES}, got {policy!r}")
    channel = channel_class(mac)  # raises ValueError naming the channels
    check_integer("n_agents", n_agents, low=2)
    check_real("rho", rho, low=0.0, low_open=True)
    # only ρ, N and dt/τ matter (use tau = 1); outside the range the sums under- or overflow (1e-300: ZeroDivisionError)
    check_real("tau", tau, low=TAU_RANGE[0], high=TAU_RANGE[1])
    check_real("loss_prob", loss_prob, low=0.0, high=1.0, high_open=True, optional=True)
    if steps_per_event is not None:
        check_integer("steps_per_event", steps_per_event, low=1)
    if channel.uses_loss_prob and loss_prob is None:
        p_pa = float(theory.aloha_loss_prob(rho, n_agents))
        if p_pa >= 1.0:
            raise ValueError(
                f"rho={rho!r} is too high for {mac} with N={n_agents}: the default loss_prob, Lemma 3's p_PA(rho), "
                "is 1 to double precision (every packet lost, the cost infinite); choose a smaller rho or pass "
                "loss_prob")
        p = p_pa
    else:
        p = 0.0 if loss_prob is None else float(loss_prob)  # elsewhere only stored in the config, unused
    request = _Request(policy=policy, mac=channel.name, channel=channel, n_agents=n_agents, rho=rho, tau=tau, dt=dt,
                       loss_prob=p, steps_per_event=steps_per_event, bridge_correction=bridge_correction,
                       backoff=backoff, tdma_load_rtol=tdma_load_rtol, grid=grid)
    return _POINT_BUILDERS[policy](request)


def default_n_copies(n_agents: int) -> int:
    """Copies per run: about 8192 agents in one batch (numpy's per-call overhead amortised, cache-sized).

    :param n_agents: N
    :return: R in [64, 4096]
    """
    return int(min(4096, max(64, 8192 // n_agents)))


def warmup_loss_prob(point: Point) -> float | None:
    """The loss probability that sets ``point``'s warm-up (:func:`cnet_env.evaluation.run_schedule`), or ``None``
    where no formula gives it (taken as 0 there; the evaluation's measured warm-up,
    :func:`cnet_env.evaluation.schedule_measures_warmup`, makes up the difference).

    * ``bernoulli``: the channel's p, whatever the rule (the only losses); ``ideal``, ``tdma``: 0.
    * Otherwise the point's exact loss probability at its dt where it has one (``p_discrete``: ET with the bridge
      correction on ``aloha`` and ``slotted_aloha``; the centralised reference, which never overlaps packets).
    * Random sending on ``aloha``: each agent starts with probability a = rate·dt per step, and a packet survives
      iff none of the other N − 1 agents starts in its step and no agent in the q − 1 steps before or after it
      (q = τ/dt): p = 1 − (1 − a)^((2q − 1)N − 1), exactly.
    * ET without the bridge correction on ``aloha``: Lemma 3's p_PA; TT where Theorem 2 holds (no overlaps): 0.
    * ``None``: ET-CS (carrier sense defers and cancels), any rule on ``csma``, random sending and TT on
      ``slotted_aloha``, TT with a period shorter than τ on ``aloha``.

    :param point: from :func:`build_point` (or :func:`cnet_env.experiments.references.centralized_point`)
    :return: p in [0, 1], or ``None``
    """
    config = point.config
    channel = config.channel
    if not channel.collides:  # the channel's own coins are the only losses, whatever the rule
        return channel.independent_loss(config.loss_prob)
    if point.p_discrete is not None:
        return float(point.p_discrete)
    if point.policy_name == "random":
        p = channel.independent_sending_loss_prob(float(point.params["rate"]) * config.dt, config.n_agents,
                                                  config.tau_steps)
        if p is not None:
            return p
    if point.policy_name in ("tt", "et"):
        return point.p_theory
    return None


def schedule_hint(point: Point) -> ScheduleHint:
    """What ``point`` knows of its policy's timing: TT's period, else the designed mean inter-event time, and the
    loss probability of :func:`warmup_loss_prob` (``None`` where unknown; :func:`run_point`'s evaluation extends
    the warm-up as measured in any case, :func:`cnet_env.evaluation.schedule_measures_warmup`)."""
    p = warmup_loss_prob(point)
    if point.policy_name == "tt":
        return ScheduleHint(period=point.mean_interevent_design, loss_prob=p)
    mean = point.mean_interevent_design or (point.config.tau / point.rho)
    return ScheduleHint(mean_gap=mean, loss_prob=p)


def run_schedule(point: Point) -> tuple[int, int]:
    """Warm-up steps and steps between checks of the stopping rule for ``point``: the one rule of
    :func:`cnet_env.evaluation.run_schedule` with :func:`schedule_hint`.

    :param point: from :func:`build_point`
    :return: ``(warmup_steps, chunk_steps)``
    """
    return schedule_rule(point.config, schedule_hint(point))


def run_point(
    point: Point,
    *,
    seed: SeedLike = 0,
    target_rel_stderr: float = 0.005,
    n_copies: int | None = None,
    max_agent_steps: float | None = None,
    max_steps: int | None = None,
    variance_reduction: str = "auto",
    progress: bool | Callable[[int], None] | None = None,
    min_gaps: int | None = None,
    chunk_gaps: int | None = None,
    chunk_steps: int | None = None,
) -> dict[str, Any]:
    """Simulate ``point`` with :func:`cnet_env.evaluation.evaluate` and return one flat record.

    Warm-up and chunk length: :func:`run_schedule` (the warm-up extended as measured by the evaluation,
    :func:`cnet_env.evaluation.schedule_measures_warmup`; the record's ``warmup_steps`` is the one run). The
    record's ``drift``, ``drift_z`` and ``drift_detected`` are the evaluation's drift check.

    :param point: from :func:`build_point`
    :param seed: seed of the run
    :param target_rel_stderr: stop once the normalised cost's standard error is below this fraction of it
    :param n_copies: copies (``None``: :func:`default_n_copies`)
    :param max_agent_steps: cap on copies × agents × steps after the warm-up (``None``: no such cap)
    :param max_steps: cap on the steps per copy after the warm-up (``None``: evaluate's default, 10⁶)
    :param variance_reduction: passed to :func:`cnet_env.evaluation.evaluate`
    :param progress: passed to :func:`cnet_env.evaluation.evaluate` (per grid of an extrapolated answer)
    :param min_gaps: for an event-by-event answer only: measure at least this many gaps per copy (``None``: the
        simulation's default, :func:`cnet_env.evaluation.continuous.simulate`)
    :param chunk_gaps: for an event-by-event answer only: gaps per copy between checks of the stopping rule
    :param chunk_steps: for an answer on grids only: steps between checks of the stopping rule (``None``:
        :func:`run_schedule`'s), also the least measured
    :return: the record: the point's parameters and theory, the evaluation result, the run's size
    :raises ValueError: ``min_gaps`` or ``chunk_gaps`` given for a point not answered event by event
    """
    config = point.config
    channel = config.channel
    n = config.n_agents
    n_copies = default_n_copies(n) if n_copies is None else n_copies
    _, chunk = run_schedule(point)
    kwargs: dict[str, Any] = {}
    if chunk_steps is not None:
        chunk = kwargs["chunk_steps"] = chunk_steps  # evaluate refuses it for an event-by-event answer
    if max_steps is not None:
        kwargs["max_steps"] = int(max_steps)  # exactly, as asked
    elif max_agent_steps is not None:
        # whole chunks (TT: whole periods), at least one
        cap = int(max_agent_steps // (n_copies * n))
        kwargs["max_steps"] = max(chunk, cap // chunk * chunk)
    for key, value in (("min_gaps", min_gaps), ("chunk_gaps", chunk_gaps)):
        if value is not None:
            if point.grid or continuous_mode(point.make_policy(), config) != "event":
                raise ValueError(f"{key} is a setting of an event-by-event answer; {point.policy_name} on "
                                 f"{config.mac} is answered {'on its grid' if point.grid else 'on grids'}")
            kwargs[key] = value
    result = evaluate(
        point.make_policy(),
        config,
        n_copies=n_copies,
        seed=seed,
        target_rel_stderr=target_rel_stderr,
        schedule=schedule_hint(point),
        variance_reduction=variance_reduction,
        grid=point.grid,
        progress=progress,
        **kwargs,
    )

    def z_of(theory: float | None) -> float | None:
        """The answer's distance to ``theory`` in standard errors (``None``: no theory, or no error)."""
        return (result.normalized_cost - theory) / result.stderr if theory is not None and result.stderr > 0 else None

    def of_result(*names: str) -> dict[str, Any]:
        return {name: getattr(result, name) for name in names}

    return {
        "policy": point.policy_name, "mac": config.mac, "n_agents": n, "rho": point.rho, "rho_design": point.rho_design,
        **of_result("normalized_cost", "stderr", "stderr_statistical", "discretization_error", "time_model",
                    "estimator", "normalized_cost_plain", "stderr_plain"),
        "ci95_rel": 1.96 * result.stderr / result.normalized_cost if result.normalized_cost else math.nan,
        "theory": point.theory, "theory_name": point.theory_name, "z_theory": z_of(point.theory),
        "theory_discrete": point.theory_discrete, "z_theory_discrete": z_of(point.theory_discrete),
        "theory_exact": point.theory_exact, "z_theory_exact": z_of(point.theory_exact),
        **of_result("load", "attempt_load", "loss_rate", "collision_rate"),
        "p_theory": point.p_theory, "p_discrete": point.p_discrete,
        "tau": config.tau, "dt": config.dt, "tau_steps": config.tau_steps,
        "slot": config.slot if channel.scheduled else None,
        "loss_prob": config.loss_prob if channel.uses_loss_prob else None,
        **{key: point.params.get(key) for key in ("delta", "period", "rate", "backoff", "threshold",
                                                   "bridge_correction")},
        "mean_interevent_design": point.mean_interevent_design,
        # warmup_steps: measured where the loss probability is unknown (schedule_hint)
        **of_result("n_copies", "steps", "events", "warmup_steps", "sim_time"),
        "target_rel_stderr": target_rel_stderr,
        "target_reached": bool(result.stderr <= target_rel_stderr * result.normalized_cost),
        # drift*: the drift check between the halves of the measured window (cnet_env.evaluation.drift_statistic)
        **of_result("wall_time", "drift", "drift_z", "drift_detected"),
    }
