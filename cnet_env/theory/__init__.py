"""Closed-form and numerically exact theory for TT vs. ET consensus over a shared network.

This module implements the analytic side of Meister, Dürr, Allgöwer, *"Shared Network Effects in Time- versus
Event-Triggered Consensus of a Single-Integrator Multi-Agent System"* (``paper/shared_network_effects_tt_vs_et.tex``)
and of the product definition ``MODEL.md``. Everything here is deterministic numerics (series, special functions,
adaptive quadrature, root finding); there is no Monte Carlo anywhere in this module.

Setting (MODEL.md, "Agents" and "The two baselines"):

* ``N`` agents, ``dx_i = u_i dt + dv_i`` with independent standard Brownian motions ``v_i`` (variance rate 1).
* Event-triggered (ET) rule ``|x_i(t) - x_i(t_k)| >= Delta``: between events the agents' noise increments are
  independent Brownian motions started at 0, so the inter-event time is
  ``T_ET = min_i inf{t > 0 : |v_i(t)| = Delta}``.
* Time-triggered (TT) rule: constant inter-event time ``T_TT``.
* Network load ``rho = tau / E[T]`` and normalisation of costs by ``tau * N * (N - 1)``.
* ``x^T L x`` with ``L = N I - 1 1^T``, i.e. ``x^T L x = sum_{i<j} (x_i - x_j)^2``.

Numbering of results: this module uses the numbering of ``MODEL.md`` (Lemma 1: delay, Lemma 2: loss, Theorem 2: TT
cost, Lemma 3: pure-ALOHA loss probability, Theorem 3: TT/TDMA, Theorem 4: ET/pure ALOHA, Lemma 4: ET vs. TT
without network effects); the LaTeX labels are given as well (``lem:delay_cost``, ``lem:loss_cost``,
``thm:cost_TT``, ``lem:p_PA``, ``thm:ttc_tdma``, ``thm:etc_pa``, ``lem:cost_ET``).

Scalar/array convention: functions documented as vectorised return a Python ``float`` for scalar input and a
``numpy.ndarray`` for array input. Invalid values raise ``ValueError`` naming the parameter and its allowed range;
non-numeric input raises ``TypeError``.

Layer: the bottom of the package (it imports nothing else of ``cnet_env``; :mod:`cnet_env.sim` and everything above
may use it). This package is the public entry point: every name below is importable from ``cnet_env.theory``. By
topic:

* :mod:`cnet_env.theory.brownian`: one Brownian motion in (−Δ, Δ) (survival, exit density, killed second moment)
  and the Brownian bridge's exit probability;
* :mod:`cnet_env.theory.et`: the event-triggered rule without network effects (T_ET, its ideal cost);
* :mod:`cnet_env.theory.costs`: pure ALOHA and TDMA (Lemma 3, Theorems 3 and 4), Lemmas 1, 2 and 4, Theorem 2;
* :mod:`cnet_env.theory.slotted`: ET on slotted ALOHA;
* :mod:`cnet_env.theory.pricing`: these formulas on the simulator's step grid, assembled per channel (imported on
  its own: ``from cnet_env.theory import pricing``).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # at run time loaded on first use (module __getattr__): cnet_env.theory.checks stays cheap
    from cnet_env.theory.brownian import (
        bridge_exit_prob,
        single_exit_density,
        single_killed_second_moment,
        single_survival,
    )
    from cnet_env.theory.checks import FloatOrArray
    from cnet_env.theory.costs import (
        aloha_load_for_loss_prob,
        aloha_loss_prob,
        cost_with_delay,
        cost_with_loss_and_delay,
        et_aloha_cost,
        et_aloha_cost_exact,
        et_aloha_tt_crossover_load,
        et_aloha_tt_crossover_load_exact,
        et_cost_normalized,
        et_loses_to_tt_from,
        et_tt_ideal_cost_ratio,
        tt_cost,
        tt_cost_normalized,
        tt_ideal_cost,
        tt_tdma_cost,
    )
    from cnet_env.theory.et import (
        et_ideal_cost,
        et_ideal_cost_normalized,
        et_ideal_cost_per_pair,
        et_ideal_state_integral,
        et_interevent_mean,
        et_interevent_median,
        et_interevent_prob_above_mean,
        et_interevent_survival,
        trigger_step_grid,
    )
    from cnet_env.theory.slotted import (
        et_slotted_aloha_cost,
        et_slotted_aloha_cost_exact,
        et_slotted_ideal_cost_normalized,
        slotted_aloha_achieved_load,
        slotted_aloha_busy_slot_fraction,
        slotted_aloha_loss_prob,
        slotted_aloha_packet_loss_prob,
    )

__all__ = [
    "FloatOrArray",
    "single_survival",
    "single_exit_density",
    "single_killed_second_moment",
    "bridge_exit_prob",
    "et_interevent_survival",
    "et_interevent_mean",
    "et_interevent_median",
    "et_interevent_prob_above_mean",
    "et_ideal_state_integral",
    "et_ideal_cost",
    "et_ideal_cost_per_pair",
    "et_ideal_cost_normalized",
    "trigger_step_grid",
    "aloha_loss_prob",
    "aloha_load_for_loss_prob",
    "tt_tdma_cost",
    "tt_cost_normalized",
    "et_cost_normalized",
    "et_aloha_cost",
    "et_aloha_cost_exact",
    "et_aloha_tt_crossover_load_exact",
    "et_aloha_tt_crossover_load",
    "cost_with_delay",
    "cost_with_loss_and_delay",
    "tt_cost",
    "tt_ideal_cost",
    "et_tt_ideal_cost_ratio",
    "et_loses_to_tt_from",
    "slotted_aloha_loss_prob",
    "slotted_aloha_packet_loss_prob",
    "slotted_aloha_busy_slot_fraction",
    "slotted_aloha_achieved_load",
    "et_slotted_ideal_cost_normalized",
    "et_slotted_aloha_cost",
    "et_slotted_aloha_cost_exact",
]

#: The modules that hold the names above (scipy is imported with the first of them a name is read from).
_MODULES = ("checks", "brownian", "costs", "et", "slotted")


def __getattr__(name: str) -> Any:
    """A name of :data:`__all__` from its module, imported on first use (then cached in this module)."""
    if name in __all__:
        for module in _MODULES:
            found = getattr(importlib.import_module(f"{__name__}.{module}"), name, None)
            if found is not None:
                globals()[name] = found
                return found
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
