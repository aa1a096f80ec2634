"""What theory says a point costs: the predictions a channel's loss model points at.

A channel class declares the theorem that prices it (:meth:`cnet_env.sim.channels.Channel.et_prediction`,
:meth:`~cnet_env.sim.channels.Channel.tt_prediction`); the functions here assemble that theorem's answer from the
formulas of :mod:`cnet_env.theory` into one :class:`Prediction`, the theory fields of a
:class:`cnet_env.experiments.sweeps.Point`. So :func:`cnet_env.experiments.sweeps.build_point`,
:mod:`cnet_env.experiments.references` and ``baselines.evaluate`` ask the channel, and nothing branches on how it loses
packets.

The exact theory of the bridge-corrected trigger checked every dt (its inter-event moments on the step grid and
Lemma 3 there, see :mod:`cnet_env.experiments.sweeps`) lives here as well, since the ALOHA and Bernoulli predictions use
it; :mod:`cnet_env.experiments.sweeps` re-exports it under its old names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cnet_env import theory

__all__ = ["NO_PREDICTION", "EtDesign", "Prediction", "et_discrete_aloha_loss_prob", "et_discrete_cost_normalized",
           "et_discrete_moments", "et_on_aloha", "et_on_slotted_aloha", "et_with_independent_loss", "tt_periodic",
           "tt_scheduled"]


@dataclass(frozen=True)
class Prediction:
    """The theory fields of a point (``None``: no formula gives it); see :class:`cnet_env.experiments.sweeps.Point`."""

    theory: float | None = None
    """The paper's matching formula."""
    theory_name: str | None = None
    """Which formula (e.g. ``"Theorem 3"``)."""
    p_theory: float | None = None
    """The formula's loss probability."""
    theory_discrete: float | None = None
    """The exact prediction at the point's dt."""
    theory_exact: float | None = None
    """The model's exact continuous-time cost."""
    p_discrete: float | None = None
    """The exact loss probability at the point's dt."""


#: What a point gets where no theorem prices it.
NO_PREDICTION = Prediction()


@dataclass(frozen=True)
class EtDesign:
    """The paper's event trigger |eᵢ| >= Δ as a point designs it: everything a channel's ET theorem needs."""

    n_agents: int
    """N."""
    rho: float
    """The nominal load asked for (Lemma 3's p_PA(ρ) is the default loss of an independent-loss channel)."""
    rho_design: float
    """The load the parameters give (the theorems are evaluated there)."""
    delta: float
    """The threshold Δ."""
    dt: float
    """The decision period."""
    tau: float
    """The transmission time τ."""
    tau_steps: int
    """τ/dt."""
    loss_prob: float
    """The system's ``loss_prob`` (used only by a channel that loses packets by an independent coin)."""
    bridge_correction: bool = True
    """Whether the trigger is bridge-corrected (only then is its step-grid answer known exactly)."""


# -------- exact theory of the discretely (bridge-) monitored trigger -----------------------------------------------
def et_discrete_moments(n_agents: int, delta: float, dt: float) -> tuple[float, float]:
    """Mean inter-event time and per-agent state integral of the bridge-corrected trigger checked every ``dt``.

    :param n_agents: N >= 1
    :param delta: threshold Δ > 0
    :param dt: decision period > 0
    :return: ``(E[T_d], E[∫_0^{T_d} x_i² dt])`` without loss and delay (see :mod:`cnet_env.experiments.sweeps`)
    """
    t = theory.trigger_step_grid(n_agents, delta, dt)
    surv = np.asarray(theory.single_survival(t, delta))
    m2 = np.asarray(theory.single_killed_second_moment(t, delta))
    surv_n = surv**n_agents
    mean = dt * float(surv_n.sum())
    state_integral = float(np.sum(dt * m2 * surv ** (n_agents - 1) + 0.5 * dt * dt * surv_n))
    return mean, state_integral


def et_discrete_aloha_loss_prob(n_agents: int, delta: float, dt: float, tau_steps: int) -> float:
    """Lemma 3 for the bridge-corrected trigger on the step grid: 1 − S((q−1)·dt)^{2N}, q = τ/dt.

    :param n_agents: N >= 1
    :param delta: threshold Δ > 0
    :param dt: decision period
    :param tau_steps: q, the transmission time in steps
    :return: the probability that a packet overlaps the previous or the next one
    """
    surv = float(theory.single_survival((tau_steps - 1) * dt, delta))
    return 1.0 - surv ** (2 * n_agents)


def et_discrete_cost_normalized(
    n_agents: int, delta: float, dt: float, tau: float, loss_prob: float
) -> float:
    """Lemma 2's structure with the discrete trigger's exact ingredients, normalised by τN(N−1).

    J̃ = I_d/(E[T_d]·τ) + p·E[T_d]/((1−p)·τ) + 1 with ``I_d`` the per-agent state integral between events.

    :param n_agents: N >= 2
    :param delta: threshold Δ
    :param dt: decision period
    :param tau: transmission time τ
    :param loss_prob: loss probability p in [0, 1]
    :return: the normalised cost (infinite at p = 1, which Lemma 3 on the step grid rounds to at high loads)
    """
    if loss_prob >= 1.0:  # every packet lost: was a ZeroDivisionError (ET/aloha, N = 2 at ρ = 50, N = 200 at 5)
        return math.inf
    mean, state_integral = et_discrete_moments(n_agents, delta, dt)
    return state_integral / (mean * tau) + loss_prob * mean / ((1.0 - loss_prob) * tau) + 1.0


# -------- the theorems a channel points at -------------------------------------------------------------------------
def et_with_independent_loss(design: EtDesign, loss_prob: float, p_theory: float | None) -> Prediction:
    """ET where each packet is lost by its own coin ``loss_prob`` (0: never), whatever its timing: Theorem 4's
    structure (Lemma 2 with a given p), exact for the model; at the grid its exact discrete counterpart.

    :param design: the trigger
    :param loss_prob: the channel's independent loss probability p in [0, 1)
    :param p_theory: the loss probability to report beside it (``None``: none)
    :return: the prediction
    """
    value = float(theory.et_cost_normalized(design.rho_design, design.n_agents, loss_prob))
    discrete = p_discrete = None
    if design.bridge_correction:
        p_discrete = loss_prob
        discrete = et_discrete_cost_normalized(design.n_agents, design.delta, design.dt, design.tau, loss_prob)
    return Prediction(theory=value, theory_name="Theorem 4 structure (Lemma 2, given p)", p_theory=p_theory,
                      theory_discrete=discrete, theory_exact=value, p_discrete=p_discrete)


def et_on_aloha(design: EtDesign) -> Prediction:
    """ET on pure ALOHA (any two packets overlapping in time are lost): Theorem 4 with Lemma 3's p_PA, the exact
    cost :func:`cnet_env.theory.et_aloha_cost_exact`, and Lemma 3 on the step grid for the bridge-corrected
    trigger.

    :param design: the trigger
    :return: the prediction
    """
    n, rho = design.n_agents, design.rho_design
    discrete = p_discrete = None
    if design.bridge_correction:
        p_discrete = et_discrete_aloha_loss_prob(n, design.delta, design.dt, design.tau_steps)
        discrete = et_discrete_cost_normalized(n, design.delta, design.dt, design.tau, p_discrete)
    return Prediction(theory=float(theory.et_aloha_cost(rho, n)), theory_name="Theorem 4",
                      p_theory=float(theory.aloha_loss_prob(rho, n)), theory_discrete=discrete,
                      theory_exact=float(theory.et_aloha_cost_exact(rho, n)), p_discrete=p_discrete)


def et_on_slotted_aloha(design: EtDesign) -> Prediction:
    """ET on slotted ALOHA (slots of τ, two or more starts in one slot lost): the analogues of Lemma 3 and Theorem
    4 (docs/theory-notes.md) at the load of the continuous trigger with this Δ (a request waits for the slot
    boundary, so the grid does not move the starts), and the model's exact cost, the same at every dt.

    :param design: the trigger
    :return: the prediction
    """
    n = design.n_agents
    rho_c = design.tau / theory.et_interevent_mean(n, design.delta)
    # without Lemma 2's independence of a loss and its own gap's noise: exact for the model, at every dt
    exact = float(theory.et_slotted_aloha_cost_exact(rho_c, n))
    return Prediction(theory=float(theory.et_slotted_aloha_cost(rho_c, n)),
                      theory_name="Theorem 4 analogue on slotted ALOHA (the paper's method)",
                      p_theory=float(theory.slotted_aloha_loss_prob(rho_c, n)), theory_discrete=exact,
                      theory_exact=exact, p_discrete=float(theory.slotted_aloha_packet_loss_prob(rho_c, n)))


def tt_periodic(rho_design: float, loss_prob: float) -> Prediction:
    """TT with a period of at least τ on a channel that starts every request at once: Theorem 2 (its sends never
    overlap, so only an independent loss ``loss_prob`` remains).

    :param rho_design: τ/period
    :param loss_prob: the channel's independent loss probability
    :return: the prediction
    """
    return Prediction(theory=float(theory.tt_cost_normalized(rho_design, loss_prob)), theory_name="Theorem 2",
                      p_theory=loss_prob)


def tt_scheduled(rho_design: float) -> Prediction:
    """TT in its own TDMA slot (slot >= τ): Theorem 3, exact.

    :param rho_design: τ/slot
    :return: the prediction
    """
    value = float(theory.tt_tdma_cost(rho_design))
    return Prediction(theory=value, theory_name="Theorem 3", theory_exact=value, p_theory=0.0)
