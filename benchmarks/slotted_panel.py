"""The 80 ET/slotted-ALOHA points of ``python -m baselines.reproduce --slotted``, alone, through the reproduction's
own planning and runs (the same tasks, seeds, caps and extension phase, with the full run's budget as the bound):
how long they take and how many are within ±1 %. Prints one JSON line::

    python -m benchmarks.slotted_panel            # about 13 CPU-seconds on 2 workers

``cpu_s`` is the simulation's CPU time summed over the points (the workers' ``cpu_time``), ``wall_s`` the whole
process's wall time from the first task (it depends on the machine's load); the z-scores are against the exact
cost, :func:`cnet_env.theory.et_slotted_aloha_cost_exact`.
"""

import json
import time

import numpy as np

from baselines import reproduce as rp

SCHEME = "ET/slotted ALOHA"


def main() -> None:
    """Plan the full ``--slotted`` run, keep its ET/slotted tasks, run both phases, print the summary."""
    started = time.perf_counter()
    args = rp.parse_args(["--slotted", "--no-progress"])
    ci = 0.01
    target = ci / 1.96
    budget = 190.0 * 5 / 3  # reproduce's default with --slotted
    tasks = [task for task in rp.make_tasks(args, rp.N_AGENTS_PAPER, rp.rho_grid(16), None, target,
                                            rp.FIRST_RUN_CAP_SHARE * budget) if task.scheme == SCHEME]
    workers = 2
    first = rp.run_all(tasks, workers, False, SCHEME)
    first_records = [first[task.index] for task in tasks]
    used = sum(rp.modelled_seconds(record) for record in first_records)
    second_tasks = rp.plan_second_phase(first_records, tasks, budget - used, target,
                                        np.random.SeedSequence(args.seed, spawn_key=(1,)))
    second = rp.run_all(second_tasks, workers, False, f"{SCHEME} extension") if second_tasks else {}
    records = [rp.pool_records(first[task.index], second.get(task.index), target) for task in tasks]
    z = np.array([(r["normalized_cost"] - r["theory_exact"]) / r["stderr"] for r in records])
    ci95 = np.array([r["ci95_rel"] for r in records])
    widest = records[int(np.argmax(ci95))]
    print(json.dumps({
        "scheme": SCHEME, "points": len(records),
        "points_within_target": int(sum(bool(r["target_reached"]) for r in records)), "target_ci95_rel": ci,
        "time_models": sorted({r["time_model"] for r in records}), "wall_s": round(time.perf_counter() - started, 1),
        "cpu_s": round(sum(r["cpu_time"] for r in records), 1), "extension_runs": len(second_tasks),
        "median_ci95_rel": round(float(np.median(ci95)), 5), "widest_ci95_rel": round(float(ci95.max()), 5),
        "widest_at": {"n_agents": widest["n_agents"], "rho": widest["rho"]},
        "z_exact_mean": round(float(z.mean()), 3), "z_exact_sd": round(float(z.std(ddof=1)), 3),
        "z_exact_max_abs": round(float(np.abs(z).max()), 2)}))


if __name__ == "__main__":
    main()
