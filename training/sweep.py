"""Sweep the communication penalty λ: one learned policy per λ, tracing its cost–load curve.

A larger λ makes transmissions dearer, so the learned policy sends less: each λ gives one point
(achieved load, normalised cost) of the learned policy in the paper's cost-versus-load plane. Every run is an
ordinary :mod:`training.train` run in ``OUTPUT_DIR/lambda_<λ>``; a finished run is not retrained, an
interrupted one is resumed. After training, each policy is evaluated (deterministic and sampled actions) with
:func:`cnet_env.evaluation.evaluate`, and — with ``--compare`` — set beside the baselines at the load it
achieves, evaluated by the same code:

* ET/ALOHA: :class:`~cnet_env.policies.EventTriggered` with Δ = ``et_delta_for_load(load, N, τ, dt)``;
* ET with carrier sense: :class:`~cnet_env.policies.EventTriggeredCarrierSense`, Δ tuned to the same load;
* TT/TDMA: Theorem 3, 1/(2ρ) + 1, and simulated with the TDMA slot nearest to τ/load.

Usage::

    python -m training.sweep --comm-costs 0.1 0.04 0.005 --output-dir runs/sweep --total-timesteps 5000000
    python -m training.sweep --output-dir runs/sweep --comm-costs 0.1 0.04 0.005 --compare   # + baselines

Any :class:`~training.train.TrainConfig` flag (``--n-agents``, ``--mac``, ``--tau``, ``--dt``, ...) is passed
on to every run. Results: ``OUTPUT_DIR/sweep.json`` / ``sweep.csv`` (and ``comparison.json`` / ``.csv``).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from cnet_env import theory
from cnet_env.config import ConsensusConfig
from cnet_env.evaluation import EvaluationResult, evaluate
from cnet_env.policies import EventTriggered, EventTriggeredCarrierSense, TimeTriggered, et_delta_for_load, tdma_slot_for_load
from training.evaluate import evaluate_run
from training.train import TrainConfig, latest_checkpoint, parse_config, train


def run_name(comm_cost: float) -> str:
    """Folder name of the run with penalty ``comm_cost`` (``lambda_0.04``)."""
    return f"lambda_{comm_cost:g}"


def train_one(base: TrainConfig, comm_cost: float, sweep_dir: Path) -> Path:
    """Train (or resume, or skip if finished) the run of one λ.

    :param base: the config shared by all runs (its ``comm_cost`` and ``output_dir`` are replaced)
    :param comm_cost: λ of this run
    :param sweep_dir: the sweep folder
    :return: the run folder
    """
    run_dir = sweep_dir / run_name(comm_cost)
    finished = (run_dir / "final" / "model.zip").exists() and (run_dir / "summary.json").exists()
    if finished:
        done = json.loads((run_dir / "summary.json").read_text())["num_timesteps"]
        if done >= base.total_timesteps:
            return run_dir
    resume = latest_checkpoint(run_dir) is not None
    cfg = dataclasses.replace(base, comm_cost=comm_cost, output_dir=str(run_dir), resume=resume, eval_after=False)
    train(cfg)
    return run_dir


def evaluate_sweep(run_dirs: list[Path], *, n_copies: int, rel_stderr: float, seed: int) -> list[dict[str, Any]]:
    """Evaluate every run, with deterministic and with sampled actions.

    :param run_dirs: run folders
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed (the same for every run: common random numbers across λ)
    :return: one record per run and action mode (see :func:`training.evaluate.evaluate_run`)
    """
    records = []
    for run_dir in run_dirs:
        for deterministic in (True, False):
            record = evaluate_run(run_dir, "final", n_copies=n_copies, rel_stderr=rel_stderr, seed=seed,
                                  deterministic=deterministic)
            summary = json.loads((run_dir / "summary.json").read_text())
            record["train_wall_s"] = summary["wall_s_total"]
            record["env_share_of_learn"] = summary["env_share_of_learn"]
            records.append(record)
    return records


def _baseline_record(name: str, result: EvaluationResult, **params: Any) -> dict[str, Any]:
    return {"policy": name, **params, **{k: v for k, v in result.as_dict().items()}}


def et_carrier_sense_at_load(config: ConsensusConfig, load: float, *, n_copies: int, rel_stderr: float, seed: int,
                             iterations: int = 4, tolerance: float = 0.01) -> dict[str, Any]:
    """Evaluate ET with carrier sense with Δ tuned so that its achieved load matches ``load``.

    Carrier sense defers and cancels triggers, so its load for a given Δ is below ET's; the load scales about
    as 1/Δ² (E[T_ET] ∝ Δ²), so each iteration rescales Δ by √(achieved/target) starting from ET's Δ.

    :param config: the system (its channel is used as is)
    :param load: target load
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :param iterations: at most this many evaluations
    :param tolerance: stop when the relative load mismatch is below this
    :return: the record of the last evaluation, with ``delta`` and ``target_load``
    """
    delta = et_delta_for_load(load, config.n_agents, config.tau, config.dt)
    record: dict[str, Any] = {}
    for _ in range(iterations):
        result = evaluate(EventTriggeredCarrierSense(delta), config, n_copies=n_copies, seed=seed,
                          target_rel_stderr=rel_stderr)
        record = _baseline_record("ET-CS", result, delta=delta, target_load=load)
        if abs(result.load / load - 1.0) < tolerance or result.load <= 0:
            break
        delta *= math.sqrt(result.load / load)
    return record


def baselines_at_load(config: ConsensusConfig, load: float, *, n_copies: int, rel_stderr: float, seed: int
                      ) -> dict[str, Any]:
    """ET/ALOHA, ET with carrier sense and TT/TDMA (theory and simulation) at one achieved load.

    :param config: the learned policy's system (N, τ, dt; its channel is used for the ET policies)
    :param load: the load to match
    :param n_copies: copies per evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :return: ``{"et": record, "et_cs": record, "tt_tdma_theory": float, "tt_tdma": record}``
    """
    delta = et_delta_for_load(load, config.n_agents, config.tau, config.dt)
    et = evaluate(EventTriggered(delta), config, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr)
    out: dict[str, Any] = {"et": _baseline_record("ET", et, delta=delta, target_load=load)}
    out["et_cs"] = et_carrier_sense_at_load(config, load, n_copies=n_copies, rel_stderr=rel_stderr, seed=seed)
    out["tt_tdma_theory"] = float(theory.tt_tdma_cost(load)) if load <= 1.0 else math.inf
    if load <= 1.0:
        slot = tdma_slot_for_load(load, config.tau, config.dt)
        tdma = dataclasses.replace(config, mac="tdma", slot=slot)
        tt = evaluate(TimeTriggered(), tdma, n_copies=n_copies, seed=seed, target_rel_stderr=rel_stderr)
        out["tt_tdma"] = _baseline_record("TT/TDMA", tt, slot=slot, target_load=load)
        out["tt_tdma"]["theory_at_achieved_load"] = float(theory.tt_tdma_cost(tt.load))
    return out


def compare(records: list[dict[str, Any]], *, n_copies: int, rel_stderr: float, seed: int) -> list[dict[str, Any]]:
    """For each learned record, the baselines at its achieved load (one flat row per record).

    :param records: learned-policy records from :func:`evaluate_sweep`
    :param n_copies: copies per baseline evaluation
    :param rel_stderr: target relative standard error
    :param seed: evaluation seed
    :return: rows with the learned figures and ``et_*``, ``et_cs_*``, ``tt_tdma_*`` columns
    """
    rows = []
    for record in records:
        config = ConsensusConfig.from_kwargs(**record["config"])
        if not 0.0 < record["load"] < config.tau / config.dt:
            # no ET threshold produces this load (a policy that never sends, or more than one start per step)
            rows.append({"comm_cost": record["comm_cost"], "deterministic": record["deterministic"],
                         "load": record["load"], "learned_cost": record["normalized_cost"],
                         "learned_stderr": record["stderr"], "learned_loss_rate": record["loss_rate"]})
            continue
        base = baselines_at_load(config, record["load"], n_copies=n_copies, rel_stderr=rel_stderr, seed=seed)
        row = {
            "comm_cost": record["comm_cost"],
            "features": record.get("features"),
            "deterministic": record["deterministic"],
            "load": record["load"],
            "learned_cost": record["normalized_cost"],
            "learned_stderr": record["stderr"],
            "learned_loss_rate": record["loss_rate"],
            "et_delta": base["et"]["delta"],
            "et_load": base["et"]["load"],
            "et_cost": base["et"]["normalized_cost"],
            "et_stderr": base["et"]["stderr"],
            "et_loss_rate": base["et"]["loss_rate"],
            "et_aloha_theory": float(theory.et_aloha_cost(record["load"], config.n_agents)),
            "et_cs_delta": base["et_cs"]["delta"],
            "et_cs_load": base["et_cs"]["load"],
            "et_cs_cost": base["et_cs"]["normalized_cost"],
            "et_cs_stderr": base["et_cs"]["stderr"],
            "et_cs_loss_rate": base["et_cs"]["loss_rate"],
            "tt_tdma_theory": base["tt_tdma_theory"],
        }
        if "tt_tdma" in base:
            row.update(tt_tdma_load=base["tt_tdma"]["load"], tt_tdma_cost=base["tt_tdma"]["normalized_cost"],
                       tt_tdma_stderr=base["tt_tdma"]["stderr"],
                       tt_tdma_theory_at_its_load=base["tt_tdma"]["theory_at_achieved_load"])
        rows.append(row)
    return rows


def write_table(path_stem: Path, rows: list[dict[str, Any]]) -> None:
    """Write rows as ``<stem>.json`` and ``<stem>.csv`` (nested values JSON-encoded in the CSV)."""
    path_stem.with_suffix(".json").write_text(json.dumps(rows, indent=2, default=float))
    if not rows:
        return
    columns = list(dict.fromkeys(key for row in rows for key in row))
    with open(path_stem.with_suffix(".csv"), "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: json.dumps(v) if isinstance(v, (dict, list)) else v for k, v in row.items()})


def format_comparison(rows: list[dict[str, Any]]) -> str:
    """The comparison as a plain-text table."""
    header = (f"{'λ':>8} {'act':>5} {'load':>6} {'learned':>15} {'ET/ALOHA':>15} {'ET theory':>9} "
              f"{'ET-CS (load)':>22} {'TT/TDMA th':>10} {'TT/TDMA sim (load)':>22}")
    lines = [header]
    for r in rows:
        if "et_cost" not in r:
            lines.append(f"{r['comm_cost']:>8g} {'det' if r['deterministic'] else 'samp':>5} {r['load']:>6.3f} "
                         f"{r['learned_cost']:>8.3f}±{r['learned_stderr']:.3f}  (no baseline at this load)")
            continue
        tt_sim = (f"{r['tt_tdma_cost']:.3f}±{r['tt_tdma_stderr']:.3f} ({r['tt_tdma_load']:.3f})"
                  if "tt_tdma_cost" in r else "—")
        lines.append(
            f"{r['comm_cost']:>8g} {'det' if r['deterministic'] else 'samp':>5} {r['load']:>6.3f} "
            f"{r['learned_cost']:>8.3f}±{r['learned_stderr']:.3f} {r['et_cost']:>8.3f}±{r['et_stderr']:.3f} "
            f"{r['et_aloha_theory']:>9.3f} {r['et_cs_cost']:>8.3f}±{r['et_cs_stderr']:.3f} ({r['et_cs_load']:.3f}) "
            f"{r['tt_tdma_theory']:>10.3f} {tt_sim:>22}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Command-line entry point (``python -m training.sweep --comm-costs ... [TrainConfig flags]``)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], add_help=True)
    parser.add_argument("--comm-costs", type=float, nargs="+", required=True, help="the λ values, one run each")
    parser.add_argument("--compare", action="store_true", help="also evaluate the baselines at each learned load")
    parser.add_argument("--sweep-eval-copies", type=int, default=128, help="copies per evaluation")
    parser.add_argument("--sweep-rel-stderr", type=float, default=0.005, help="target relative standard error")
    parser.add_argument("--sweep-seed", type=int, default=12345, help="seed of the evaluations")
    args, rest = parser.parse_known_args(argv)
    base, given = parse_config(rest)
    if "output_dir" not in given:
        base = dataclasses.replace(base, output_dir="runs/sweep")
    sweep_dir = Path(base.output_dir)
    sweep_dir.mkdir(parents=True, exist_ok=True)

    run_dirs = [train_one(base, comm_cost, sweep_dir) for comm_cost in args.comm_costs]
    records = evaluate_sweep(run_dirs, n_copies=args.sweep_eval_copies, rel_stderr=args.sweep_rel_stderr,
                             seed=args.sweep_seed)
    write_table(sweep_dir / "sweep", records)
    for r in records:
        print(f"λ={r['comm_cost']:<8g} {'det ' if r['deterministic'] else 'samp'} load {r['load']:.4f}  "
              f"cost {r['normalized_cost']:.4f} ± {r['stderr']:.4f}  loss {r['loss_rate']:.4f}")
    out: dict[str, Any] = {"records": records}
    if args.compare:
        rows = compare(records, n_copies=args.sweep_eval_copies, rel_stderr=args.sweep_rel_stderr, seed=args.sweep_seed)
        write_table(sweep_dir / "comparison", rows)
        print(format_comparison(rows))
        out["comparison"] = rows
    return out


if __name__ == "__main__":
    main()
