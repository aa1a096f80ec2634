"""Closed-form and numerically exact theory for TT vs. ET consensus over a shared network.

The analytic side of Meister, Dürr, Allgöwer, *"Shared Network Effects in Time- versus Event-Triggered Consensus
of a Single-Integrator Multi-Agent System"* (``paper/shared_network_effects_tt_vs_et.tex``) on the setting of
``docs/model.md`` ("Agents and cost", "The channels") with the two rules of ``docs/reproduction.md`` ("The
baselines"): ET fires when ``|x_i(t) − x_i(t_k)| >= Δ``, so (the noise increments restart at every event)
``T_ET = min_i inf{t > 0 : |v_i(t)| = Δ}``; TT has a constant ``T_TT``; the load is ``ρ = τ/E[T]``. Everything
here is deterministic numerics (series, special functions, adaptive quadrature, root finding); there is no Monte
Carlo anywhere in this module.

Numbering of results: this module uses the numbering of ``docs/model.md`` (Lemma 1: delay, Lemma 2: loss, Theorem 2: TT
cost, Lemma 3: pure-ALOHA loss probability, Theorem 3: TT/TDMA, Theorem 4: ET/pure ALOHA, Lemma 4: ET vs. TT
without network effects); the LaTeX labels are given as well (``lem:delay_cost``, ``lem:loss_cost``,
``thm:cost_TT``, ``lem:p_PA``, ``thm:ttc_tdma``, ``thm:etc_pa``, ``lem:cost_ET``).

Scalar/array convention: functions documented as vectorised return a Python ``float`` for scalar input and a
``numpy.ndarray`` for array input. Invalid values raise ``ValueError`` naming the parameter and its allowed range;
non-numeric input raises ``TypeError``.

Layer: the bottom of the package (it imports nothing else of ``cnet_env``). This package is the public entry
point: ``FloatOrArray`` and every name of the ``__all__`` of these modules is importable from ``cnet_env.theory``:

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
    # the names of each module's __all__, as __getattr__ gives them
    from cnet_env.theory.brownian import *  # noqa: F403
    from cnet_env.theory.checks import FloatOrArray as FloatOrArray
    from cnet_env.theory.costs import *  # noqa: F403
    from cnet_env.theory.et import *  # noqa: F403
    from cnet_env.theory.slotted import *  # noqa: F403

#: The modules whose ``__all__`` this package re-exports, in the order of its ``__all__`` (scipy is imported with
#: the first of them).
_MODULES = ("brownian", "et", "costs", "slotted")


def __getattr__(name: str) -> Any:
    """A re-exported name from its module, or ``__all__`` (``FloatOrArray`` and the modules' names), imported on
    first use (then cached in this module)."""
    if name == "FloatOrArray":
        found: Any = importlib.import_module(f"{__name__}.checks").FloatOrArray
    else:
        modules = [importlib.import_module(f"{__name__}.{module}") for module in _MODULES]
        if name == "__all__":
            found = ["FloatOrArray", *(export for module in modules for export in module.__all__)]
        else:
            found = next((getattr(module, name) for module in modules if name in module.__all__), None)
            if found is None:
                raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = found
    return found
