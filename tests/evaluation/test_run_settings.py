"""One set of run settings for every event form (``cnet_env.evaluation.continuous.RunSettings``) and the list of
event forms that ``evaluate`` tries in order (``cnet_env.evaluation.modes.EVENT_FORMS``)."""

from __future__ import annotations

import numpy as np
import pytest

from cnet_env.evaluation import continuous as ct
from cnet_env.evaluation import continuous_cs as cc
from cnet_env.evaluation import continuous_csma as cm
from cnet_env.evaluation import continuous_graph as cg
from cnet_env.evaluation import continuous_slotted as cs
from cnet_env.evaluation.modes import EVENT_FORMS
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.graphs import family_edges
from cnet_env.sim.topology import GraphTopology


def test_settings_are_checked_where_they_are_made() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="n_copies must be an integer >= 2"):
        ct.RunSettings(rng, n_copies=1)
    with pytest.raises(ValueError, match="max_time must be > 0"):
        ct.RunSettings(rng, max_time=0.0)
    with pytest.raises(ValueError, match="drain_seconds must be >= 0"):
        ct.RunSettings(rng, drain_seconds=-1.0)
    with pytest.raises(ValueError, match="min_gaps must be an integer >= 1, got 0"):
        ct.RunSettings(rng, min_gaps=0)
    with pytest.raises(TypeError, match="chunk_gaps must be an integer >= 1"):
        ct.RunSettings(rng, chunk_gaps=2.5)
    with pytest.raises(TypeError, match="rng"):
        ct.RunSettings()  # type: ignore[call-arg]


@pytest.mark.parametrize("run", [
    lambda **kw: ct.simulate(ct.PoissonStarts(0.2), 3, 1.0, "ideal", **kw),
    lambda **kw: cs.simulate(ct.ThresholdExit(2.0), 3, 1.0, **kw),
    lambda **kw: cc.simulate(cc.CarrierSenseExit(2.0), 3, 1.0, **kw),
    lambda **kw: cc.simulate(cc.CarrierSenseExit(2.0, 0.0), 3, 1.0, **kw),
    lambda **kw: cm.simulate(ct.ThresholdExit(2.0), 3, 1.0, **kw),
])
def test_every_form_takes_the_same_settings(run) -> None:
    """Each form refuses a bad setting with the same message, and takes the good ones (an unknown one: TypeError)."""
    with pytest.raises(ValueError, match="chunk_gaps must be an integer >= 1, got 0"):
        run(rng=np.random.default_rng(0), chunk_gaps=0)
    with pytest.raises(TypeError, match="unexpected keyword argument 'n_copy'"):
        run(rng=np.random.default_rng(0), n_copy=4)
    result = run(rng=np.random.default_rng(1), n_copies=4, target_rel_stderr=10.0, chunk_gaps=8, min_gaps=8)
    assert result.n_copies == 4 and result.gaps >= 8


def test_a_graph_refuses_the_renewal_gap_settings() -> None:
    topology = GraphTopology(4, family_edges("ring", 4))
    with pytest.raises(ValueError, match="min_gaps, chunk_gaps count the gaps of a renewal simulation"):
        cg.simulate(ct.ThresholdExit(2.0), topology, 1.0, rng=np.random.default_rng(0), min_gaps=8, chunk_gaps=8)


@pytest.mark.parametrize(("policy", "mac", "graph", "form"), [
    ("et", "aloha", "complete", ct.supports),
    ("et", "slotted_aloha", "complete", cs.supports),
    ("et_cs", "bernoulli", "complete", cc.supports),
    ("et", "csma", "complete", cm.supports),
    ("et", "aloha", "ring", cg.supports),
])
def test_the_first_form_that_supports_a_system_answers_it(policy: str, mac: str, graph: str,
                                                           form: object) -> None:
    config = ConsensusConfig(n_agents=4, mac=mac, graph=graph, tau=1.0, dt=0.125)
    delta = et_delta_for_load(0.4, 4, 1.0)
    rule = EventTriggered(delta) if policy == "et" else EventTriggeredCarrierSense(delta)
    chosen = next(supports for supports, _ in EVENT_FORMS if supports(rule, config))
    assert chosen is form
