"""The sample sizes of Fig. 1's runs (:mod:`baselines.reproduce`): how many gaps an event-by-event point measures
at least and between checks, how many copies a TT/TDMA point's first run has and how often it checks its target.

Every point still stops at the first check where its 95 % CI is within the target (±1 % by default); these set only
how much a run does before and between checks. Measured on the 2-core machine (``docs/reproduction.md``: how the
run spends its time), the previous sizes over-sampled: ET points ended at ±0.1–0.2 % and TT points at up to ±0.2 %
for ±1 % asked.
"""

from __future__ import annotations

from cnet_env.experiments.sweeps import default_n_copies

#: Agents (copies × N) of a TT/TDMA point's first run (:func:`tt_copies`).
TT_AGENT_COPIES = 2048
#: Least steps between checks of a TT/TDMA run's stopping rule (whole periods; the package's rule,
#: :func:`cnet_env.evaluation.run_schedule`, takes at least 200, more than ±1 % needs with tt_copies' copies at high
#: load: ±0.4 % at ρ = 1).
TT_CHUNK_MIN_STEPS = 50
#: Fewest copies of a TT/TDMA first run: the standard error is estimated between at least 64 copies (with 113,
#: N = 72's default, before).
TT_MIN_COPIES = 64

#: An event-by-event run measures at least this many gaps in all (over its copies, at least 64 per copy) and checks
#: its stopping rule after every such chunk. The simulation's own default (2¹⁹ at least, checked every 2¹⁸) took most
#: of Fig. 1's ET time at low load, where ±1 % needs a few ten thousand gaps (such points ended at ±0.1–0.2 %); 2¹⁵
#: gaps over at least 113 copies still give the standard error from ≥ 113 per-copy sums of ≥ 64 gaps each.
EVENT_MIN_GAPS = 1 << 15
#: An event-by-event run stops once its error is within this share of the target: the drain that follows resolves
#: the pieces still waiting for a delivery, which raises the estimate and its error a little, and at a share of 1
#: three of Fig. 1's 160 ET points ended just outside ±1 % and needed a second run.
EVENT_STAT_SHARE = 0.95


def event_gaps_per_copy(n_copies: int) -> int:
    """Gaps per copy of an event-by-event run's minimum and of each chunk between checks (:data:`EVENT_MIN_GAPS`)."""
    return max(64, EVENT_MIN_GAPS // n_copies)


def tt_copies(n_agents: int) -> int:
    """Copies of a TT/TDMA point's first run: about :data:`TT_AGENT_COPIES` agents in all, at least
    :data:`TT_MIN_COPIES`, at most the default (:func:`cnet_env.experiments.sweeps.default_n_copies`).

    The run stops at the first chunk whose CI meets the target; with the default's ~8192 agents even one chunk
    overshot it (±0.2 % at ρ = 1 for ±1 % asked) and every copy paid its generators (two spawned PCG64 streams,
    about 60 µs per copy) and the warm-up. Measured on the 2-core machine (N = 2, 6, 72; ρ = 0.02, 0.21, 1): about
    2048 agents is the cheapest or within 20 % of it everywhere, 1.2–7× cheaper than the default.
    """
    return int(min(default_n_copies(n_agents), max(TT_MIN_COPIES, TT_AGENT_COPIES // n_agents)))
