"""Simulation beside the formulas for ET on slotted ALOHA: the study behind docs/theory-notes.md's slotted section.

Every (N, ρ, q) point runs ``EventTriggered`` (tie-break on or off) on ``slotted_aloha`` with the continuous Δ
for load ρ, estimates the cost on the grid (exact here at any dt with the tie-break off) and the event
statistics from the first n_g starts of every copy, and prints one JSON line with the formulas beside them
(``cnet_env.theory.et_slotted_aloha_cost``, ``..._exact``, ``slotted_aloha_*``) and the z-scores::

    python -m benchmarks.slotted_study > slotted.jsonl          # 80 runs, about 15 CPU-minutes
    python -m benchmarks.slotted_study '[{"n": 2, "rho": 0.3, "q": 40}]'
"""
import itertools
import json
import math
import sys
import time

import numpy as np

from cnet_env import theory as th
from cnet_env.evaluation import evaluate_on_grid as evaluate
from cnet_env.evaluation.protocol import EstimatorContract
from cnet_env.policies import EventTriggered, et_delta_for_load
from cnet_env.sim.config import ConsensusConfig
from cnet_env.sim.core import OBS_OWN_IN_FLIGHT, OBS_TIME_SINCE_START


class RecordingET(EventTriggered):
    """EventTriggered that records, per copy, the step and the number of packets of every start (from its obs).

    A start at step k is seen at step k + 1 (time_since_start = dt, own_in_flight of the starters = 1; needs
    tau_steps >= 2). Every start restarts all e, and so does the episode start, so the (gap, packets) pairs are
    i.i.d. from t = 0 on.
    """

    # it only records what it sees: the same guarantees as the rule it extends
    estimator_contract = EstimatorContract(noise_sign_invariant=True, renews_at_starts=True)

    def __init__(self, delta, cap, **kw):
        super().__init__(delta, **kw)
        self.cap = cap

    def reset(self, config, n_copies, seed=None):
        super().reset(config, n_copies, seed)
        self.dt = config.dt
        self.calls = 0
        self.count = np.zeros(n_copies, dtype=np.int64)
        self.steps_at = np.zeros((n_copies, self.cap), dtype=np.int64)
        self.packets = np.zeros((n_copies, self.cap), dtype=np.int64)

    def act(self, obs, state=None):
        self.calls += 1
        if self.calls > 2:  # obs of steps 0 and 1 count time from the episode start; no start can be there
            new = np.flatnonzero(np.abs(obs[:, 0, OBS_TIME_SINCE_START] - self.dt) < 0.25 * self.dt)
            new = new[self.count[new] < self.cap]
            if new.size:
                m = obs[new, :, OBS_OWN_IN_FLIGHT].sum(axis=1).astype(np.int64)
                self.steps_at[new, self.count[new]] = self.calls - 2  # start step = obs step - 1
                self.packets[new, self.count[new]] = m
                self.count[new] += 1
        return super().act(obs, state)


def event_stats(pol, tau_steps, dt, tau):
    """Estimates from the first n_g events of every copy (n_g = the smallest count): unbiased ratios."""
    n_g = int(pol.count.min())
    t = pol.steps_at[:, :n_g] * dt
    m = pol.packets[:, :n_g].astype(float)
    span = t[:, -1]  # sum of the first n_g gaps (from t = 0)
    r = len(span)

    def ratio(a, b):  # ratio of sums over copies, s.e. by the delta method
        est = a.sum() / b.sum()
        resid = a - est * b
        return float(est), float(resid.std(ddof=1) * math.sqrt(r) / b.sum())

    fail = (m >= 2).astype(float)
    stats = {}
    stats["busy"], stats["busy_se"] = ratio(np.full(r, n_g * tau), span)
    stats["load"], stats["load_se"] = ratio(m.sum(1) * tau, span)
    stats["p_ev"], stats["p_ev_se"] = ratio(fail.sum(1), np.full(r, float(n_g)))
    stats["pkt_loss"], stats["pkt_loss_se"] = ratio((m * fail).sum(1), m.sum(1))
    stats["n_g"] = n_g
    # a start is on the slot grid, and packets >= 1
    assert np.all(pol.steps_at[:, :n_g] % tau_steps == 0) and np.all(m >= 1)
    return stats


def run(n, rho, q, one_sender=False, seed=0, target=0.01, n_copies=None, max_steps=400_000, min_time=0.0):
    tau = 1.0
    dt = tau / q
    delta = et_delta_for_load(rho, n, tau)  # continuous nominal load: tau / E[T_ET(delta)] = rho
    cfg = ConsensusConfig(n_agents=n, mac="slotted_aloha", tau=tau, dt=dt)
    n_copies = n_copies or int(min(4096, max(64, 8192 // n)))
    mean_steps = tau / rho / dt
    p = float(th.slotted_aloha_loss_prob(rho, n))
    events = max(1.0, math.log(1e-2) / math.log(p)) if p > 0 else 1.0
    warm = int(math.ceil(events * (mean_steps + q))) + 2 * q
    chunk = int(math.ceil(4 * (mean_steps + q)))
    min_steps = int(math.ceil(min_time / dt))
    busy_th = float(th.slotted_aloha_busy_slot_fraction(rho, n))
    cap = int(2 * (warm + max(min_steps, chunk) + 100 * chunk) * dt * busy_th / tau) + 50
    pol = RecordingET(delta, cap, one_sender_per_step=one_sender)
    t0 = time.time()
    res = evaluate(pol, cfg, n_copies=n_copies, seed=seed, target_rel_stderr=target, chunk_steps=chunk,
                   warmup_steps=warm, max_steps=max_steps, min_steps=min_steps)
    wall = time.time() - t0
    out = dict(n=n, rho=rho, q=q, dt=dt, one_sender=one_sender, delta=delta, n_copies=n_copies,
               cost=res.normalized_cost, cost_se=res.stderr, estimator=res.estimator,
               cost_paper=float(th.et_slotted_aloha_cost(rho, n)),
               cost_exact=float(th.et_slotted_aloha_cost_exact(rho, n)),
               load_eval=res.load, pkt_loss_eval=res.loss_rate,
               load_th=float(th.slotted_aloha_achieved_load(rho, n)),
               pkt_loss_th=float(th.slotted_aloha_packet_loss_prob(rho, n)),
               busy_th=busy_th, p_ev_th=p, steps=res.steps, warmup=warm, wall=wall)
    out.update(event_stats(pol, cfg.tau_steps, dt, tau))
    for key in ("busy", "load", "p_ev", "pkt_loss"):
        out["z_" + key] = (out[key] - out[key + "_th"]) / out[key + "_se"] if out[key + "_se"] > 0 else float("nan")
    out["z_exact"] = (out["cost"] - out["cost_exact"]) / out["cost_se"]
    out["z_paper"] = (out["cost"] - out["cost_paper"]) / out["cost_se"]
    return out


#: The study's grid: N, ρ, q = τ/dt and the tie-break.
DEFAULT_POINTS = [dict(n=n, rho=rho, q=q, one_sender=one) for one, n, rho, q in itertools.product(
    (False, True), (2, 3, 6, 12, 72), (0.1, 0.3, 0.5, 1.0), (10, 40))]


if __name__ == "__main__":
    for a in (json.loads(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_POINTS):
        print(json.dumps(run(**a)), flush=True)
