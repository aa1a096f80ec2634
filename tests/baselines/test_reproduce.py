"""``python -m baselines.reproduce --quick`` writes the figure (PNG, PDF), the CSV of points and the summary,
and its planning helpers do what they promise.

The quick run is a smoke test of the whole pipeline (a real subprocess, as CI runs it); the numbers in it are
checked for internal consistency only (every point has a finite value and CI, the analytic columns are the
theory module's values), since their statistical agreement with the paper is the subject of
``tests/baselines/test_baselines.py``.
"""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from baselines.reproduce import (
    SCHEMES,
    SLOTTED_SCHEMES,
    analytic_curves,
    cheapest_plan,
    et_copies,
    plan_for_seconds,
    plot,
    pool_records,
    rho_grid,
    step_seconds,
)
from cnet_env import theory
from cnet_env.evaluation.continuous import TABLE_RTOL

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("fig1")
    done = subprocess.run(
        [sys.executable, "-m", "baselines.reproduce", "--quick", "--out", str(out), "--no-progress",
         "--workers", "1"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "widest 95% CI" in done.stdout
    return out


def test_quick_run_writes_figure_csv_and_summary(quick_run: Path):
    for name in ("fig1.png", "fig1.pdf", "fig1_points.csv", "fig1_curves.csv", "fig1_summary.json"):
        assert (quick_run / name).stat().st_size > 1000 or name.endswith(".json")
    assert (quick_run / "fig1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (quick_run / "fig1.pdf").read_bytes()[:5] == b"%PDF-"
    modes = {name: (quick_run / name).stat().st_mode & 0o777
             for name in ("fig1.png", "fig1.pdf", "fig1_points.csv", "fig1_curves.csv", "fig1_summary.json")}
    assert len(set(modes.values())) == 1, modes  # the summary as readable as the rest (it was 0600)

    rows = list(csv.DictReader((quick_run / "fig1_points.csv").open()))
    assert len(rows) == 2 * 4 * len(SCHEMES)  # N ∈ {2, 6}, 4 loads, 3 schemes
    assert {r["scheme"] for r in rows} == {label for label, _, _ in SCHEMES}
    for row in rows:
        value, stderr = float(row["normalized_cost"]), float(row["stderr"])
        assert math.isfinite(value) and value > 1.0 and 0 < stderr < value
        assert float(row["ci95_rel"]) == pytest.approx(1.96 * stderr / value)
        rho, n = float(row["rho"]), int(row["n_agents"])
        if row["scheme"] == "TT/TDMA":
            assert float(row["theory"]) == pytest.approx(theory.tt_tdma_cost(float(row["rho_design"])))
        elif row["scheme"] == "ET/ALOHA":
            rho_design = float(row["rho_design"])
            assert rho_design == pytest.approx(rho, rel=1e-6)  # Δ is chosen for the nominal load on the grid
            assert float(row["theory"]) == pytest.approx(theory.et_aloha_cost(rho_design, n), rel=1e-12)
            assert float(row["p_theory"]) == pytest.approx(theory.aloha_loss_prob(rho_design, n), rel=1e-12)
        else:
            assert float(row["loss_prob"]) == pytest.approx(theory.aloha_loss_prob(rho, n))

    summary = json.loads((quick_run / "fig1_summary.json").read_text())
    widest = max(float(r["ci95_rel"]) for r in rows)
    assert summary["widest_ci95_rel"] == pytest.approx(widest)
    assert summary["wall_time_s"] > 0 and summary["points"] == len(rows)

    # every row says how it was averaged, and the plain average of the same run is there beside it
    assert {r["estimator"] for r in rows} <= {"symmetrized", "symmetrized+controls", "event",
                                              "symmetrized+controls + symmetrized",
                                              "symmetrized + symmetrized+controls"}
    assert all(float(r["stderr_plain"]) > 0 for r in rows)
    # continuous-time answers: TT exact on its grid; the ET points event by event (no grid: the error left is the
    # tables'), compared with the exact formulas too
    for row in rows:
        statistical, discretization = float(row["stderr_statistical"]), float(row["discretization_error"])
        assert float(row["stderr"]) == pytest.approx(math.hypot(statistical, discretization))
        if row["scheme"] == "TT/TDMA":
            assert row["time_model"] == "exact" and discretization == 0.0
        else:
            assert row["time_model"] == "event" and row["estimator"] == "event"
            assert discretization == pytest.approx(TABLE_RTOL * float(row["normalized_cost"]))
        exact = float(row["theory_exact"])
        assert float(row["z_theory_exact"]) == pytest.approx((float(row["normalized_cost"]) - exact)
                                                              / float(row["stderr"]))
        if row["scheme"] == "ET/ALOHA":
            assert exact == pytest.approx(theory.et_aloha_cost_exact(float(row["rho_design"]), int(row["n_agents"])))

    report = subprocess.run([sys.executable, "-m", "baselines.report", str(quick_run / "fig1_points.csv"),
                             "--summary"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert report.returncode == 0, report.stderr
    assert "TT/TDMA: vs formula: 8 points" in report.stdout and "rho >= 0.6" in report.stdout

    curves = list(csv.DictReader((quick_run / "fig1_curves.csv").open()))
    rho = np.array([float(c["rho"]) for c in curves])
    assert np.allclose([float(c["TT/TDMA (Thm 3)"]) for c in curves], 0.5 / rho + 1)
    assert np.allclose([float(c["ET/PA N=6 (Thm 4)"]) for c in curves], theory.et_aloha_cost(rho, 6))
    assert np.allclose([float(c["ET/PA N=6 (exact)"]) for c in curves], theory.et_aloha_cost_exact(rho, 6))


def test_planning_helpers():
    grid = rho_grid(16)
    assert len(grid) == 16 and grid[0] == pytest.approx(0.02) and grid[-1] == 1.0
    assert np.all(np.diff(grid) > 0)
    # TT: a long run with a long warm-up is cheaper with fewer copies; a short one uses the default (most) copies
    r_long, steps_long, _ = cheapest_plan(2, warmup=20000, chunk=100, copy_steps=1e8, policy="tt")
    r_short, _, _ = cheapest_plan(2, warmup=10, chunk=10, copy_steps=1e7, policy="tt")
    assert r_long < r_short == 4096
    assert steps_long * r_long >= 1e8 and steps_long % 100 == 0
    # ET: the fixed copies of its first run, and at least 8 chunks (so the control variates are used)
    r_et, steps_et, _ = cheapest_plan(2, warmup=10, chunk=10, copy_steps=100.0, policy="et")
    assert r_et == et_copies(2) == 512 and steps_et == 80
    assert et_copies(72) == 113 and et_copies(12) == 128
    r, steps, seconds = plan_for_seconds(6, warmup=50, chunk=40, seconds=2.0)
    assert seconds == pytest.approx((50 + steps) * step_seconds(r, 6)) and seconds <= 2.0 + 40 * step_seconds(r, 6)


def test_pooling_weights_by_copy_time():
    """Two runs pooled by simulated copy-time: mean and standard error of the weighted mean."""
    base = dict(normalized_cost=2.0, stderr=0.1, stderr_statistical=0.1, discretization_error=0.0, n_copies=100,
                sim_time=10.0, load=0.2, attempt_load=0.2,
                loss_rate=0.1, collision_rate=0.1, wall_time=1.0, planned_seconds=1.0, cpu_time=1.0, steps=100,
                warmup_steps=5, theory=2.1, theory_discrete=None, target_reached=False)
    other = dict(base, normalized_cost=3.0, stderr=0.05, stderr_statistical=0.05, n_copies=300, loss_rate=0.2)
    pooled = pool_records(base, other, target_rel_stderr=0.01)
    assert pooled["normalized_cost"] == pytest.approx((1 * 2.0 + 3 * 3.0) / 4)
    assert pooled["stderr"] == pytest.approx(math.sqrt((1 * 0.1) ** 2 + (3 * 0.05) ** 2) / 4)
    assert pooled["loss_rate"] == pytest.approx((0.1 + 3 * 0.2) / 4)
    assert pooled["z_theory"] == pytest.approx((pooled["normalized_cost"] - 2.1) / pooled["stderr"])
    assert pooled["runs"] == 2 and pooled["z_theory_discrete"] is None


def test_pooling_keeps_the_discretisation_error() -> None:
    """Extrapolated runs on the same grids: their Monte Carlo errors pool, their discretisation error (a bias of
    the grids, the same in both) is averaged and added, never divided down."""
    base = dict(normalized_cost=2.0, stderr=math.hypot(0.1, 0.05), stderr_statistical=0.1, discretization_error=0.05,
                n_copies=100, sim_time=10.0, load=0.2, attempt_load=0.2, loss_rate=0.1, collision_rate=0.1,
                wall_time=1.0, planned_seconds=1.0, cpu_time=1.0, steps=100, warmup_steps=5, theory=2.1,
                theory_discrete=None, target_reached=False)
    other = dict(base, stderr_statistical=0.1, discretization_error=0.07)
    pooled = pool_records(base, other, target_rel_stderr=0.01)
    statistical = math.sqrt(2 * 0.05**2)
    assert pooled["stderr_statistical"] == pytest.approx(statistical)
    assert pooled["discretization_error"] == pytest.approx(0.06)
    assert pooled["stderr"] == pytest.approx(math.hypot(statistical, 0.06))


def test_out_that_cannot_be_created_is_one_line_and_status_2(tmp_path):
    """``--out`` under a file: one error line naming the path, exit status 2, before any simulation runs."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    out = blocker / "fig1"
    done = subprocess.run([sys.executable, "-m", "baselines.reproduce", "--quick", "--out", str(out), "--no-progress"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"python -m baselines.reproduce: error: --out {out}: cannot create or write the folder (Not a directory)"]
    assert done.stdout == ""


def test_bad_option_values_are_usage_errors(capsys):
    from baselines.reproduce import parse_args

    for argv, flag in ((["--ci", "2"], "--ci"), (["--workers", "0"], "--workers"), (["--n-rho", "1"], "--n-rho"),
                       (["--budget", "nan"], "--budget")):
        with pytest.raises(SystemExit) as excinfo:
            parse_args(argv)
        assert excinfo.value.code == 2 and flag in capsys.readouterr().err
    args = parse_args(["--out", "x", "--quick", "--no-progress", "--seed", "3"])
    assert (args.out, args.quick, args.progress, args.seed) == (Path("x"), True, False, 3)


def test_slotted_panel_curves_and_figure(tmp_path):
    """``--slotted``: the analytic curves carry the slotted-ALOHA formulas (the paper's method and the exact
    one) and the figure gets a third panel for the two extra schemes (checked on hand-made records)."""
    curves = analytic_curves([2, 6], slotted=True)
    rho = curves["rho"]
    assert np.allclose(curves["ET/SA N=6 (exact)"], theory.et_slotted_aloha_cost_exact(rho, 6))
    assert np.allclose(curves["ET/SA N=2 (paper's method)"], theory.et_slotted_aloha_cost(rho, 2))
    records = [dict(scheme=label, n_agents=n, rho=r, rho_design=r, normalized_cost=3.0, stderr=0.01)
               for label, _, _ in SCHEMES + SLOTTED_SCHEMES for n in (2, 6) for r in (0.1, 0.5)]
    paths = plot(tmp_path / "fig", records, curves, [2, 6])
    import matplotlib.image

    width = matplotlib.image.imread(paths[0]).shape[1]
    two_panels = plot(tmp_path / "fig2", [r for r in records if r["scheme"] in {s for s, _, _ in SCHEMES}],
                      analytic_curves([2, 6]), [2, 6])
    assert width > 1.3 * matplotlib.image.imread(two_panels[0]).shape[1]  # three panels, not two


@pytest.mark.slow  # among the longest tests: `pytest -m "not slow"` leaves it out
def test_the_points_do_not_depend_on_the_number_of_workers(quick_run: Path, tmp_path: Path) -> None:
    """The budget is planned in all, not per worker, and every task carries its own seed: two workers write the
    same numbers as one (wall and CPU times aside)."""
    done = subprocess.run(
        [sys.executable, "-m", "baselines.reproduce", "--quick", "--out", str(tmp_path), "--no-progress",
         "--workers", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    one = list(csv.DictReader((quick_run / "fig1_points.csv").open()))
    two = list(csv.DictReader((tmp_path / "fig1_points.csv").open()))
    assert len(one) == len(two) and one[0].keys() == two[0].keys()
    timing = {"wall_time", "cpu_time"}
    for a, b in zip(one, two, strict=True):
        assert {k: v for k, v in a.items() if k not in timing} == {k: v for k, v in b.items() if k not in timing}


def test_second_phase_extends_an_event_point_by_gaps():
    """An event-by-event point that missed its target gets a run of about (r₁/r)²·1.15 − 1 times its gaps, with
    its copies, capped in simulated time (max_steps·dt = gaps × mean gap), costed at _PER_GAP_S per copy-gap."""
    from baselines.reproduce import _PER_GAP_S, Task, plan_second_phase

    record = dict(normalized_cost=2.0, stderr_statistical=0.02, discretization_error=0.0, target_reached=False,
                  time_model="event", events=1000, n_copies=100, mean_interevent_design=1.25, dt=0.25,
                  steps=0, warmup_steps=0, chunk_steps=0)
    task = Task(0, "ET/ALOHA", "et", "aloha", 6, 0.8, np.random.SeedSequence(0), 0.005, 100, 10, None, 1.0)
    [extension] = plan_second_phase([record], [task], seconds_left=100.0, target_rel_stderr=0.005,
                                    root=np.random.SeedSequence(1))
    extra_gaps = 1000 * 100 * (1.15 * (0.01 / 0.005) ** 2 - 1.0)
    assert extension.n_copies == 100 and extension.index == 0
    assert extension.planned_seconds == pytest.approx(extra_gaps * _PER_GAP_S)
    assert extension.max_steps == math.ceil(extra_gaps / 100 * 1.25 / 0.25)
    # nothing to extend once the target is reached
    assert plan_second_phase([dict(record, target_reached=True)], [task], 100.0, 0.005, np.random.SeedSequence(1)) == []
