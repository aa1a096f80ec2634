"""Evaluate one baseline policy on one channel at one network load, next to the paper's formula.

Usage::

    python -m baselines.evaluate --policy tt --mac tdma --n-agents 3 --rho 0.25
    python -m baselines.evaluate --policy et --mac aloha --n-agents 6 --rho 0.3 --json
    python -m baselines.evaluate --policy et --mac bernoulli --n-agents 2 --rho 0.2          # p = p_PA(ρ)
    python -m baselines.evaluate --policy et_cs --mac aloha --n-agents 6 --rho 0.5 --backoff 0.5
    python -m baselines.evaluate --policy et --mac aloha --n-agents 6 --rho 0.2 0.4 0.6 0.8 --workers 2 --json
    python -m baselines.evaluate --policy et --mac aloha --n-agents 6 --rho 0.2 0.4 --backend ray --ray-address auto

Several loads make a grid of points, one task each (:mod:`cnet_env.experiments.backends`: local processes or Ray), point
i seeded with ``SeedSequence(seed, spawn_key=(i,))``, so the records are the same on every backend and for any
number of workers; ``--json`` then prints a JSON array.

The answer is the paper's continuous-time one (the limit dt → 0), the policy's parameter designed from ρ by
:func:`cnet_env.experiments.sweeps.build_point`; which rule is simulated event by event, exactly on its grid or
extrapolated over grids h, 2h, 4h is the table of ``docs/continuous-time.md``. ``stderr`` covers the Monte Carlo
error (``stderr_statistical``) and the estimated remaining discretisation error (``discretization_error``).
``--grid`` instead answers for the system on its decision grid (Δ designed for the discrete trigger, one run, Monte
Carlo error only).

The run stops once the standard error of the normalised cost J/(τN(N−1)) is below ``--target-rel-stderr`` of
it. ``theory`` is the matching formula (TT/TDMA: Theorem 3; TT elsewhere with period >= τ: Theorem 2;
ET/aloha: Theorem 4; ET/bernoulli and ET/ideal: Theorem 4's structure with the channel's p), ``theory_exact``
the model's exact cost where one is known (ET/aloha: :func:`cnet_env.theory.et_aloha_cost_exact`, which
Theorem 4 approximates by Lemma 2's independent losses; elsewhere the same as ``theory``), ``theory_discrete``
the exact prediction for the finest simulated dt (ET; a diagnostic, see :mod:`cnet_env.experiments.sweeps`), ``null``
where there is none.

Resolution defaults: τ = 1 (only ρ, N and dt/τ matter); TT on TDMA: dt = τ/m for ρ ≈ m/k, slot k·dt; other
policies: dt = τ/q with q ≈ ρ·M steps per τ (a multiple of 4 unless ``--grid``), i.e. about M steps per mean
inter-event time (``--steps-per-event``, default by N from 100 at N = 2 to 40 at N = 72). ``rho`` is the nominal
load, ``rho_design`` the load the parameters are designed for, ``load`` the measured one.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Sequence
from typing import Annotated, Any, Literal

import tyro

from cnet_env.evaluation import VARIANCE_REDUCTION, choose_estimator, continuous_cs, continuous_mode
from cnet_env.evaluation.continuous import DrainBudgetError
from cnet_env.evaluation.progress import ProgressBar
from cnet_env.experiments import backends, cli, files
from cnet_env.experiments.sweeps import POLICY_NAMES, build_point, run_point
from cnet_env.sim.channels import CHANNELS, channel_class
from cnet_env.sim.config import MAC_NAMES

PROG = "python -m baselines.evaluate"

PolicyName = Literal[POLICY_NAMES]  # type: ignore[valid-type]
MacName = Literal[MAC_NAMES]  # type: ignore[valid-type]
VarianceReduction = Literal[VARIANCE_REDUCTION]  # type: ignore[valid-type]


@dataclasses.dataclass
class Args:
    """Simulate one baseline policy on one channel at one network load and compare it with the paper's formula."""

    policy: PolicyName
    """Baseline: tt (time-triggered), et (event-triggered), et_cs (ET + carrier sense), random."""
    mac: MacName
    """Channel (medium access) model."""
    n_agents: int
    """Number of agents N >= 2."""
    rho: tuple[float, ...]
    """Nominal network load ρ > 0 (transmissions started per unit time × τ); <= 1 for TT on TDMA. Several values
    make a grid of points."""
    graph: str = "complete"
    """Communication graph (docs/model.md, general communication graphs): complete, ring, line, star, grid (the
    most nearly square), random_geometric, or edges:0-1,1-2,…. On any other than complete the paper's formulas do
    not apply (no theory is printed) and the policy's parameters are still designed from the complete graph's."""
    seed: int = 0
    """Seed of the run (simulator and policy)."""
    json: bool = False
    """Print the result as one JSON object instead of text (numbers that do not exist are null)."""
    loss_prob: float | None = None
    """Bernoulli loss probability p in [0, 1) (default on bernoulli: p_PA(ρ) of Lemma 3)."""
    dt: float | None = None
    """Decision period > 0 (τ must be a whole number of steps); default from ρ (see the module docstring)."""
    tau: float = 1.0
    """Transmission time τ > 0."""
    target_rel_stderr: float = 0.005
    """Stop when the standard error is below this fraction of the normalised cost (0.005: 95 % CI ≈ ±1 %)."""
    n_copies: int | None = None
    """Independent copies simulated side by side (>= 2; default about 8192/N)."""
    max_steps: int | None = None
    """Cap on the steps per copy after the warm-up (default 10⁶); a warning says when the run stopped there. An
    event-by-event answer has no steps: each copy stops with the gap in progress at max_steps·dt of time."""
    steps_per_event: int | None = None
    """Decision steps per mean inter-event time M (non-TDMA policies)."""
    backoff: float | None = None
    """ET-CS backoff window, a time >= 0 and a whole number of steps (default τ)."""
    no_bridge: Annotated[bool, tyro.conf.FlagCreatePairsOff] = False
    """ET without the Brownian-bridge correction (plain |e| >= Δ check at step ends)."""
    variance_reduction: VarianceReduction = "auto"
    """How the run is averaged (default auto: the most reduced estimator the policy allows; the plain average is
    reported beside it)."""
    progress: bool = True
    """Draw a progress bar on stderr once the run has taken a few seconds."""
    grid: bool = False
    """Answer for the system on its decision grid (Δ designed for the discrete trigger, one run) instead of the
    continuous-time limit dt → 0."""
    backend: Literal["local", "ray"] = "local"
    """Where the loads run: local processes, or one Ray task per load (``pip install -e ".[ray]"``)."""
    ray_address: str | None = None
    """With --backend ray: the cluster to join (auto, HOST:6379, ray://HOST:10001); None starts a local Ray."""
    workers: int | None = None
    """Processes (local) or tasks in flight (Ray) for a grid of loads (default: min(2, CPUs) locally)."""


def _check_number(name: str, value: float | None, low: float, high: float | None = None, integer: bool = False,
                  **open_ends: bool) -> None:
    """Exit with a usage error naming ``--name`` unless ``value`` (if given) is in range
    (:func:`cnet_env.experiments.cli.check_option`)."""
    if value is not None:
        cli.check_option(PROG, "--" + name.replace("_", "-"), value, low=low, high=high, integer=integer, **open_ends)


def parse_args(argv: Sequence[str] | None = None) -> Args:
    """Parse and cross-check the command line; errors exit with a message naming the option and status 2.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: the options
    """
    args = cli.parse(Args, argv, prog=PROG, description=Args.__doc__)
    _check_number("n_agents", args.n_agents, 2, integer=True)
    if not args.rho:
        cli.error(PROG, "--rho needs at least one load")
    for rho in args.rho:
        _check_number("rho", rho, 0.0, low_open=True)
    _check_number("workers", args.workers, 1, integer=True)
    if args.ray_address is not None and args.backend != "ray":
        cli.error(PROG, "--ray-address only applies to --backend ray")
    _check_number("seed", args.seed, 0, integer=True)
    _check_number("loss_prob", args.loss_prob, 0.0, 1.0, high_open=True)
    for name in ("dt", "tau", "target_rel_stderr"):
        _check_number(name, getattr(args, name), 0.0, low_open=True)
    for name, low in (("n_copies", 2), ("max_steps", 1), ("steps_per_event", 1)):
        _check_number(name, getattr(args, name), low, integer=True)
    _check_number("backoff", args.backoff, 0.0)
    channel = channel_class(args.mac)
    if args.policy == "tt" and channel.scheduled and max(args.rho) > 1.0:
        cli.error(PROG, f"--rho must be in (0, 1] for --policy tt on --mac {args.mac} (a slot holds one packet), "
                        f"got {max(args.rho)}")
    if args.loss_prob is not None and not channel.uses_loss_prob:
        takes_loss_prob = " or ".join(name for name in MAC_NAMES if CHANNELS[name].uses_loss_prob)
        cli.error(PROG, f"--loss-prob only applies to --mac {takes_loss_prob}, got --mac {args.mac}")
    if args.backoff is not None and args.policy != "et_cs":
        cli.error(PROG, "--backoff only applies to --policy et_cs")
    if args.no_bridge and args.policy not in ("et", "et_cs"):
        cli.error(PROG, "--no-bridge only applies to --policy et or et_cs")
    return args


def format_text(record: dict[str, Any]) -> str:
    """Human-readable summary of a :func:`cnet_env.experiments.sweeps.run_point` record."""

    def fmt(value: Any) -> str:
        return "-" if value is None else f"{value:.6g}" if isinstance(value, float) else str(value)

    lines = [
        f"{record['policy']} on {record['mac']}, N={record['n_agents']}, rho={fmt(record['rho'])} "
        f"({'designed for' if record['time_model'] == 'event' else 'on the step grid'} {fmt(record['rho_design'])}, "
        f"measured load {fmt(record['load'])})",
        f"  normalized cost  {record['normalized_cost']:.5f} +- {record['stderr']:.5f} (1 s.e.; 95% CI +-"
        f"{100 * record['ci95_rel']:.2f}%)" + ("" if record["target_reached"] else "  [target not reached]"),
        f"  time model       {record['time_model']} (statistical s.e. {fmt(record['stderr_statistical'])}, "
        f"discretisation error {fmt(record['discretization_error'])})",
        f"  estimator        {record['estimator']} (plain time average of the same run: "
        f"{record['normalized_cost_plain']:.5f} +- {record['stderr_plain']:.5f})",
        f"  theory           {fmt(record['theory'])}  ({record['theory_name'] or 'no matching formula'})"
        + (f", z = {record['z_theory']:+.2f}" if record["z_theory"] is not None else ""),
    ]
    if record.get("theory_exact") is not None and record["theory_exact"] != record["theory"]:
        lines.append(f"  exact            {fmt(record['theory_exact'])}  (the model's exact cost), z = "
                     f"{record['z_theory_exact']:+.2f}")
    if record["theory_discrete"] is not None:
        label = ("  on the dt grid   " if record["time_model"] == "event" else "  theory at this dt ")
        lines.append(f"{label}{fmt(record['theory_discrete'])}, z = {record['z_theory_discrete']:+.2f}"
                     + ("  (diagnostic: the answer itself uses no grid)" if record["time_model"] == "event" else ""))
    lines += [
        f"  loss rate        {fmt(record['loss_rate'])}   p_theory {fmt(record['p_theory'])}   p at this dt "
        f"{fmt(record['p_discrete'])}",
        f"  parameters       tau={fmt(record['tau'])} dt={fmt(record['dt'])} delta={fmt(record['delta'])} "
        f"slot={fmt(record['slot'])} period={fmt(record['period'])} rate={fmt(record['rate'])} "
        f"loss_prob={fmt(record['loss_prob'])}",
        f"  run              {record['n_copies']} copies x {record['events']} gaps between starts, event by event "
        f"(no grid), {record['wall_time']:.2f} s" if record["time_model"] == "event" else
        f"  run              {record['n_copies']} copies x {record['steps']} steps (+{record['warmup_steps']} "
        f"warm-up), {record['wall_time']:.2f} s",
    ]
    if record.get("drift_detected"):
        lines.append(f"  NOT STATIONARY   second half of the run {fmt(record['drift'])} x the first (z = "
                     f"{record['drift_z']:+.1f}): the cost grows with the run's length, the number is no long-run cost")
    return "\n".join(lines)


def _too_rare_to_simulate(point: Any, exc: DrainBudgetError) -> str:
    """The message of a point whose event-by-event run stopped at its drain budget: its error, the flags that
    change it here, and the exact cost where one is known."""
    flags = "--rho, --n-copies" + (", --loss-prob" if point.config.channel.uses_loss_prob else "")
    exact = point.theory_exact
    known = "" if exact is None else (
        f"; the model's exact cost there is {exact:.6g} (theory_exact)" if math.isfinite(exact)
        else "; the model's exact cost there is infinite to double precision (theory_exact)")
    return f"{exc} (here: {flags}){known}"


def make_point(args: Args, rho: float) -> Any:
    """The point of ``args`` at load ``rho`` (:func:`cnet_env.experiments.sweeps.build_point`)."""
    point = build_point(args.policy, args.mac, args.n_agents, rho, tau=args.tau, dt=args.dt,
                        loss_prob=args.loss_prob, steps_per_event=args.steps_per_event,
                        bridge_correction=not args.no_bridge, backoff=args.backoff, grid=args.grid)
    if args.graph == "complete":
        return point
    # the complete graph's formulas say nothing of another graph: the point keeps its parameters, not its theory
    return dataclasses.replace(point, config=dataclasses.replace(point.config, graph=args.graph), theory=None,
                               theory_name=None, p_theory=None, theory_discrete=None, theory_exact=None,
                               p_discrete=None)


def score(task: tuple[Args, float, Any], progress: Any = None) -> dict[str, Any]:
    """Build and run one point: ``task`` is ``(args, rho, seed)``; a module-level function, so a process pool or Ray
    can run it."""
    args, rho, seed = task
    point = make_point(args, rho)
    kwargs = {} if progress is None else {"progress": progress}
    record = run_point(point, seed=seed, target_rel_stderr=args.target_rel_stderr, n_copies=args.n_copies,
                       max_steps=args.max_steps, variance_reduction=args.variance_reduction, **kwargs)
    if args.graph != "complete":
        return {**record, "graph": args.graph}
    return with_carrier_sense_exact(record)


def with_carrier_sense_exact(record: dict[str, Any]) -> dict[str, Any]:
    """Add ET-CS's exact continuous-time cost (:func:`cnet_env.evaluation.continuous_cs.cost_exact`, a quadrature of
    a few tenths of a second, so only here and not in every point of a sweep) to the record of an event-by-event
    ET-CS answer: ``theory_exact`` and ``z_theory_exact``."""
    if record.get("policy") != "et_cs" or record.get("time_model") != "event" or record.get("theory_exact"):
        return record
    exact = continuous_cs.cost_exact(record["delta"], record["n_agents"], record["tau"], record["backoff"],
                                     loss_prob=record["loss_prob"] or 0.0, mac=record["mac"]).normalized_cost
    stderr = record["stderr"]
    return {**record, "theory_exact": exact,
            "z_theory_exact": (record["normalized_cost"] - exact) / stderr if stderr > 0 else None}


def score_or_refusal(task: tuple[Args, float, Any]) -> dict[str, Any]:
    """:func:`score` for a grid of loads: a point that cannot be simulated (its drain budget, see
    :class:`~cnet_env.evaluation.continuous.DrainBudgetError`) comes back as ``{"rho": ρ, "refusal": message}`` instead
    of raising. A backend retries a task that raises, and this would fail the same way on every try."""
    try:
        return score(task)
    except DrainBudgetError as exc:
        args, rho, _ = task
        return {"rho": rho, "refusal": _too_rare_to_simulate(make_point(args, rho), exc)}


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line.

    :param argv: arguments (default ``sys.argv[1:]``)
    :return: exit status
    """
    args = parse_args(argv)
    cli.one_line_warnings(PROG)
    for rho in args.rho:  # every point's parameters, before anything runs
        try:
            point = make_point(args, rho)
        except (ValueError, TypeError) as exc:  # e.g. tau not a whole number of steps of --dt
            cli.error(PROG, str(exc))
        try:
            choose_estimator(point.make_policy(), point.config, args.variance_reduction)
        except ValueError as exc:  # an estimator this policy or channel does not allow
            cli.error(PROG, str(exc))
        event = not args.grid and continuous_mode(point.make_policy(), point.config) == "event"
        for flag, given in (("--variance-reduction", args.variance_reduction != "auto"),
                            ("--no-bridge", args.no_bridge)):
            if event and given:
                cli.error(PROG, f"{flag} concerns runs on the decision grid; the continuous-time answer of --policy "
                                f"{args.policy} on --mac {args.mac} is simulated event by event with no grid "
                                "(docs/continuous-time.md): add --grid")

    if len(args.rho) == 1 and args.backend == "local":
        # seeding: one seed for the whole run; evaluate() spawns independent children for simulator and policy
        with ProgressBar(args.max_steps or 1_000_000, "evaluate", disable=not args.progress) as bar:
            try:
                records = [score((args, args.rho[0], args.seed), **cli.progress_kwargs(run_point, bar))]
            except DrainBudgetError as exc:  # a channel that almost never delivers: say so, and what is known
                cli.error(PROG, _too_rare_to_simulate(make_point(args, args.rho[0]), exc), usage=False)
    else:
        # a grid: point i gets the i-th child of the run's seed, whichever backend runs it; one load on Ray is one
        # task with the run's own seed, so that it gives the record a local run gives
        seeds: list[Any] = ([args.seed] if len(args.rho) == 1 else
                            [backends.point_seed(args.seed, i) for i in range(len(args.rho))])
        try:
            tasks = [(args, rho, seed) for rho, seed in zip(args.rho, seeds, strict=True)]
            records = backends.run_points(score_or_refusal, tasks, backend=args.backend, ray_address=args.ray_address,
                                          workers=args.workers, progress=args.progress, description="evaluate")
        except backends.BackendUnavailableError as exc:
            cli.error(PROG, str(exc))
        except backends.TaskFailedError as exc:
            print(f"{PROG}: {exc.details()}", file=sys.stderr)
            return 1
    refused = [record for record in records if "refusal" in record]
    for record in refused:
        print(f"{PROG}: error: rho={record['rho']:g}: {record['refusal']}", file=sys.stderr)
    if refused and len(refused) == len(records):
        return 2
    for index, (record, rho) in enumerate(zip(records, args.rho, strict=True)):
        if "refusal" in record:
            continue
        # a grid's point i ran with SeedSequence(seed, spawn_key=(i,)): say so
        record["seed"] = args.seed
        if len(args.rho) > 1:
            record["point_index"] = index
        cli.warn_if_imprecise(PROG, f"{args.policy} on {args.mac} at rho={rho:g}", record["normalized_cost"],
                              record["stderr"], args.target_rel_stderr)
    answered = [record for record in records if "refusal" not in record]
    if args.json:
        print(files.dumps(answered[0] if len(records) == 1 else answered, indent=None))
    else:
        print("\n\n".join(format_text(record) for record in answered))
    return 2 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
