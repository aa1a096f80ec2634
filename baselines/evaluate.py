"""Evaluate one baseline policy on one channel at one network load, next to the paper's formula.

Usage::

    python -m baselines.evaluate --policy tt --mac tdma --n-agents 3 --rho 0.25
    python -m baselines.evaluate --policy et --mac aloha --n-agents 6 --rho 0.3 --json
    python -m baselines.evaluate --policy et --mac bernoulli --n-agents 2 --rho 0.2          # p = p_PA(ρ)
    python -m baselines.evaluate --policy et_cs --mac aloha --n-agents 6 --rho 0.5 --backoff 0.5

The policy's parameter comes from ρ through the theory (:func:`cnet_env.sweeps.build_point`): the TDMA slot
τ/ρ for TT, the threshold Δ with τ/E[T_d] = ρ for ET (E[T_d] is the bridge-corrected trigger's exact mean
inter-event time at the chosen dt), a per-agent rate ρ/(Nτ) for the random trigger. The run stops once the
standard error of the normalised cost J/(τN(N−1)) is below ``--target-rel-stderr`` of it (between-copy
standard error). ``theory`` is the matching formula (TT/TDMA: Theorem 3; TT elsewhere with period >= τ:
Theorem 2; ET/aloha: Theorem 4; ET/bernoulli and ET/ideal: Theorem 4's structure with the channel's p),
``theory_discrete`` the exact prediction for the simulated dt (ET; see :mod:`cnet_env.sweeps`), ``null``
where there is none.

Resolution defaults: τ = 1 (only ρ, N and dt/τ matter); TT on TDMA: dt = τ/m for ρ ≈ m/k, slot k·dt; other
policies: dt = τ/q with q = max(1, round(ρ·M)) steps per τ, i.e. about M steps per mean inter-event time
(``--steps-per-event``, default by N from 200 at N = 2 to 40 at N = 72). ``rho`` is the nominal load, ``rho_design``
the load on the step grid, ``load`` the measured one.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from typing import Any, Callable, Sequence

from cnet_env.config import MAC_NAMES
from cnet_env.evaluation import VARIANCE_REDUCTION, choose_estimator
from cnet_env.sweeps import POLICY_NAMES, build_point, run_point


@dataclass
class Args:
    """Command-line options of ``python -m baselines.evaluate``."""

    policy: str = "et"
    """Baseline: ``tt`` (time-triggered), ``et`` (event-triggered), ``et_cs`` (ET + carrier sense), ``random``."""
    mac: str = "aloha"
    """Channel: ``tdma``, ``aloha``, ``slotted_aloha``, ``bernoulli``, ``ideal``."""
    n_agents: int = 3
    """Number of agents N >= 2."""
    rho: float = 0.2
    """Nominal network load ρ > 0 (transmissions started per unit time × τ); <= 1 for TT on TDMA."""
    seed: int = 0
    """Seed of the run (simulator and policy)."""
    json: bool = False
    """Print the result as one JSON object instead of text."""
    loss_prob: float | None = None
    """Bernoulli loss p in [0, 1) (default on ``bernoulli``: p_PA(ρ) of Lemma 3)."""
    dt: float | None = None
    """Decision period (τ must be a whole number of steps); default from ρ (see the module docstring)."""
    tau: float = 1.0
    """Transmission time τ > 0."""
    target_rel_stderr: float = 0.005
    """Stop when the standard error is below this fraction of the normalised cost (0.005: 95 % CI ≈ ±1 %)."""
    n_copies: int | None = None
    """Independent copies simulated side by side (>= 2; default about 8192/N)."""
    max_steps: int | None = None
    """Cap on the steps per copy after the warm-up (default 10⁶)."""
    steps_per_event: int | None = None
    """Decision steps per mean inter-event time M (non-TDMA policies)."""
    backoff: float | None = None
    """ET-CS backoff window (time, >= 0, a whole number of steps; default τ)."""
    no_bridge: bool = False
    """ET without the Brownian-bridge correction (plain |e| >= Δ check at step ends)."""
    variance_reduction: str = "auto"
    """How the run is averaged (:data:`cnet_env.evaluation.VARIANCE_REDUCTION`); the plain average is always
    reported beside it."""


def _number(kind: type, name: str, low: float, high: float = math.inf, low_open: bool = False,
            high_open: bool = True) -> Callable[[str], Any]:
    """An argparse ``type`` that parses ``kind`` and checks it lies in the interval (named in the message)."""
    lo = "(" if low_open else "["
    hi = ")" if high_open else "]"
    interval = f"{lo}{low:g}, {'inf' if high == math.inf else f'{high:g}'}{hi}"

    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be {'an integer' if kind is int else 'a number'}, "
                                             f"got {text!r}") from None
        if isinstance(value, float) and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{name} must be finite, got {text!r}")
        ok_low = value > low if low_open else value >= low
        ok_high = value < high if high_open else value <= high
        if not (ok_low and ok_high):
            raise argparse.ArgumentTypeError(f"{name} must be in {interval}, got {text!r}")
        return value

    return parse


def make_parser() -> argparse.ArgumentParser:
    """The argument parser (options as in :class:`Args`)."""
    parser = argparse.ArgumentParser(
        prog="python -m baselines.evaluate",
        description="Simulate one baseline policy on one channel at one network load and compare it with the "
        "paper's formula.",
    )
    parser.add_argument("--policy", choices=POLICY_NAMES, required=True,
                        help="baseline policy: tt, et, et_cs (ET + carrier sense), random")
    parser.add_argument("--mac", choices=MAC_NAMES, required=True, help="channel (medium access) model")
    parser.add_argument("--n-agents", type=_number(int, "--n-agents", 2), required=True, help="number of agents N >= 2")
    parser.add_argument("--rho", type=_number(float, "--rho", 0.0, low_open=True), required=True,
                        help="nominal network load rho > 0 (<= 1 for TT on TDMA)")
    parser.add_argument("--seed", type=_number(int, "--seed", 0), default=0, help="seed of the run (default 0)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--loss-prob", type=_number(float, "--loss-prob", 0.0, 1.0), default=None,
                        help="Bernoulli loss probability in [0, 1) (default on bernoulli: p_PA(rho))")
    parser.add_argument("--dt", type=_number(float, "--dt", 0.0, low_open=True), default=None,
                        help="decision period > 0 (tau must be a whole number of steps)")
    parser.add_argument("--tau", type=_number(float, "--tau", 0.0, low_open=True), default=1.0,
                        help="transmission time tau > 0 (default 1)")
    parser.add_argument("--target-rel-stderr", type=_number(float, "--target-rel-stderr", 0.0, low_open=True),
                        default=0.005, help="relative standard error to reach (default 0.005, 95%% CI ~ +-1%%)")
    parser.add_argument("--n-copies", type=_number(int, "--n-copies", 2), default=None,
                        help="independent copies (default ~8192/N)")
    parser.add_argument("--max-steps", type=_number(int, "--max-steps", 1), default=None,
                        help="cap on steps per copy after the warm-up (default 1e6)")
    parser.add_argument("--steps-per-event", type=_number(int, "--steps-per-event", 1), default=None,
                        help="decision steps per mean inter-event time (non-TDMA policies)")
    parser.add_argument("--backoff", type=_number(float, "--backoff", 0.0), default=None,
                        help="ET-CS backoff window, a time >= 0 (default tau)")
    parser.add_argument("--no-bridge", action="store_true", help="ET without the Brownian-bridge correction")
    parser.add_argument("--variance-reduction", choices=VARIANCE_REDUCTION, default="auto",
                        help="how the run is averaged (default auto: the most reduced estimator the policy allows; "
                        "the plain average is reported beside it)")
    return parser


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """Parse and cross-check the command line; errors exit with argparse's message and status 2.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the options
    """
    parser = make_parser()
    ns = parser.parse_args(argv)
    args = Args(**vars(ns))
    if args.policy == "tt" and args.mac == "tdma" and args.rho > 1.0:
        parser.error(f"--rho must be in (0, 1] for --policy tt on --mac tdma (a slot holds one packet), got {args.rho}")
    if args.loss_prob is not None and args.mac != "bernoulli":
        parser.error(f"--loss-prob only applies to --mac bernoulli, got --mac {args.mac}")
    if args.backoff is not None and args.policy != "et_cs":
        parser.error("--backoff only applies to --policy et_cs")
    if args.no_bridge and args.policy not in ("et", "et_cs"):
        parser.error("--no-bridge only applies to --policy et or et_cs")
    return args


def _jsonable(value: Any) -> Any:
    """NaN/inf are not JSON: write them as null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def format_text(record: dict[str, Any]) -> str:
    """Human-readable summary of a :func:`cnet_env.sweeps.run_point` record."""

    def fmt(value: Any) -> str:
        if value is None:
            return "-"
        if isinstance(value, float):
            return f"{value:.6g}"
        return str(value)

    lines = [
        f"{record['policy']} on {record['mac']}, N={record['n_agents']}, rho={fmt(record['rho'])} "
        f"(on the step grid {fmt(record['rho_design'])}, measured load {fmt(record['load'])})",
        f"  normalized cost  {record['normalized_cost']:.5f} +- {record['stderr']:.5f} (1 s.e.; 95% CI +-"
        f"{100 * record['ci95_rel']:.2f}%)" + ("" if record["target_reached"] else "  [target not reached]"),
        f"  estimator        {record['estimator']} (plain time average of the same run: "
        f"{record['normalized_cost_plain']:.5f} +- {record['stderr_plain']:.5f})",
        f"  theory           {fmt(record['theory'])}  ({record['theory_name'] or 'no matching formula'})"
        + (f", z = {record['z_theory']:+.2f}" if record["z_theory"] is not None else ""),
    ]
    if record["theory_discrete"] is not None:
        lines.append(f"  theory at this dt {fmt(record['theory_discrete'])}, z = {record['z_theory_discrete']:+.2f}")
    lines += [
        f"  loss rate        {fmt(record['loss_rate'])}   p_theory {fmt(record['p_theory'])}   p at this dt "
        f"{fmt(record['p_discrete'])}",
        f"  parameters       tau={fmt(record['tau'])} dt={fmt(record['dt'])} delta={fmt(record['delta'])} "
        f"slot={fmt(record['slot'])} period={fmt(record['period'])} rate={fmt(record['rate'])} "
        f"loss_prob={fmt(record['loss_prob'])}",
        f"  run              {record['n_copies']} copies x {record['steps']} steps (+{record['warmup_steps']} "
        f"warm-up), {record['wall_time']:.2f} s",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status
    """
    args = parse_args(argv)
    parser = make_parser()
    try:
        point = build_point(
            args.policy,
            args.mac,
            args.n_agents,
            args.rho,
            tau=args.tau,
            dt=args.dt,
            loss_prob=args.loss_prob,
            steps_per_event=args.steps_per_event,
            bridge_correction=not args.no_bridge,
            backoff=args.backoff,
        )
    except (ValueError, TypeError) as exc:  # e.g. tau not a whole number of steps of --dt
        parser.error(str(exc))

    # seeding: one seed for the whole run; evaluate() spawns independent children for simulator and policy
    try:
        choose_estimator(point.make_policy(), point.config, args.variance_reduction)
    except ValueError as exc:  # an estimator this policy or channel does not allow
        parser.error(str(exc))
    record = run_point(
        point,
        seed=args.seed,
        target_rel_stderr=args.target_rel_stderr,
        n_copies=args.n_copies,
        max_steps=args.max_steps,
        variance_reduction=args.variance_reduction,
    )
    record["seed"] = args.seed
    if args.json:
        print(json.dumps({key: _jsonable(value) for key, value in record.items()}))
    else:
        print(format_text(record))
    return 0


if __name__ == "__main__":
    sys.exit(main())
