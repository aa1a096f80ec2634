"""What a newcomer met (issue 22, item 10): the README's lists, Fig. 1's legend and ticks, the summary's file
mode, the benchmarks' verdicts at ``--quick`` sizes and the extrapolated points of ``reproduce --slotted``.

The README checks compare its text with the code it describes (the config's keywords, the step infos' keys, the
docs folder, the reproduction's output files, the PettingZoo floor), so a key added to the code without a word in
the README fails here.
"""

from __future__ import annotations

import dataclasses
import os
import re
from pathlib import Path

import numpy as np
import pytest

import cnet_env
from baselines import reproduce
from benchmarks.common import Figure, Goal, Section, Timing
from cnet_env import ConsensusConfig
from cnet_env.experiments import files

REPO = Path(__file__).resolve().parents[2]
README = (REPO / "README.md").read_text(encoding="utf-8")


# ---------------------------------------------------------------------------------------------- README
def test_readme_names_every_config_keyword() -> None:
    """Every keyword of :class:`ConsensusConfig` (the graph ones included) is in the README, as ``name``."""
    keywords = [f.name for f in dataclasses.fields(ConsensusConfig) if f.init]
    assert {"graph", "radius", "mixing", "cost_graph", "tdma_reuse"} <= set(keywords)
    missing = [name for name in keywords if f"`{name}`" not in README]
    assert not missing, f"README lacks the keywords {missing}"


def test_readme_names_every_info_key() -> None:
    """Every key of a step's ``infos[agent]`` is in the README (``receptions``, ``missed_receptions`` included)."""
    env = cnet_env.parallel_env(n_agents=2)
    _, infos = env.reset(seed=0)
    _, _, _, _, infos = env.step(dict.fromkeys(env.agents, 1))
    missing = [key for key in infos["agent_0"] if f"`{key}`" not in README]
    assert not missing, f"README lacks the info keys {missing}"


def test_readme_lists_every_doc_page_and_output_file() -> None:
    """The Documentation list links every page of docs/; the reproduction's output files are all named."""
    pages = sorted(p.name for p in (REPO / "docs").glob("*.md"))
    assert "topologies.md" in pages
    missing = [page for page in pages if f"(docs/{page})" not in README]
    assert not missing, f"README's Documentation list lacks {missing}"
    for name in ("fig1.png", "fig1.pdf", "fig1_points.csv", "fig1_curves.csv", "fig1_summary.json"):
        assert f"`{name}`" in README or f"/{name}`" in README, name


def test_readme_says_the_evaluate_tau_default() -> None:
    """``baselines.evaluate`` takes τ = 1 where the environment takes 0.1; the README says so."""
    from baselines.evaluate import Args

    assert Args.tau == 1.0 and ConsensusConfig().tau == 0.1  # what the sentence below describes
    assert "τ = 1 unless told (`--tau`), not the environment's 0.1" in README


def test_readme_states_the_pettingzoo_registry_requirement() -> None:
    """PettingZoo 1.26 (the floor, kept: AgileRL pins < 1.27) has no ``make``: the README says which version has."""
    # a regex, not tomllib: the package supports Python 3.10
    [floor] = re.findall(r'"pettingzoo>=([0-9.]+)', (REPO / "pyproject.toml").read_text())
    if tuple(map(int, floor.split("."))) < (1, 27):
        line = README[README.index('pettingzoo.make("parallel"'):][:120]
        assert "PettingZoo ≥ 1.27" in line, line


def test_train_extra_asks_for_a_torch_floor_and_the_readme_installs_the_tested_cpu_wheel_first() -> None:
    """``[train]`` asks for ``torch>=X`` (a pin ``==`` refused every other build and index); the README's first
    command and ``.ci/run`` (its main, ``[ray]``, ``[torchrl]`` and ``[benchmarl]`` venvs) install the tested
    version's CPU wheel first, which meets that floor; ``[ray]`` takes torch through ``[train]`` only, ``[torchrl]``
    and ``[benchmarl]`` ask for the same floor."""
    pyproject = (REPO / "pyproject.toml").read_text(encoding="utf-8")  # a regex, not tomllib: Python 3.10
    [train] = re.findall(r'^train = \[(.*)\]', pyproject, flags=re.MULTILINE)
    [ray] = re.findall(r'^ray = \[(.*)\]', pyproject, flags=re.MULTILINE)
    # torch itself, not torchrl (whose name starts with it)
    torch = [item.strip('" ') for item in train.split(",") if re.match(r"torch(?![a-z])", item.strip('" '))]
    assert len(torch) == 1 and re.fullmatch(r"torch>=[0-9][0-9.]*", torch[0]), torch
    assert "torch" not in ray.replace("cnet_env[train]", "") and "cnet_env[train]" in ray
    for extra in ("torchrl", "benchmarl"):
        [items] = re.findall(rf'^{extra} = \[([^\]]*)\]', pyproject, flags=re.MULTILINE)  # may span lines
        assert [item.strip('" ') for item in items.split(",") if item.strip('" ').startswith("torch>")] == torch
    floor = tuple(map(int, torch[0].split(">=")[1].split(".")))
    first = README.split("```bash\n", 1)[1].splitlines()[0]
    ci = [line.strip() for line in (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
          if line.strip().startswith("pip install") and "torch==" in line]
    for command in [first, *ci]:
        [pinned] = re.findall(r"pip install (?:--quiet )?torch==([0-9.]+) ", command + " ")
        assert tuple(map(int, pinned.split("."))) >= floor, command
    assert first.startswith("pip install torch==") and len(ci) == 4


def test_ci_runs_the_readme_test_command_then_the_slow_set() -> None:
    """The README's test command leaves the slow tests out; ``.ci/run`` runs that very command and then the slow
    set in its first venv, so that no test is dropped (the slow set's one option only reports: the slowest
    durations)."""
    command = README.split("```bash\n", 1)[1].splitlines()[1]
    assert command == 'python -m pytest -n 2 -m "not slow" tests'
    ci = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    at = ci.index(command)
    assert re.fullmatch(r"python -m pytest -n 2 (--durations=[0-9]+ )?-m slow tests", ci[at + 1])
    # in the first venv: the last activation before the command is its own, with no deactivate between
    last = max(i for i, line in enumerate(ci[:at]) if line.startswith(". ") and line.endswith("/bin/activate"))
    assert ci[last] == ". .ci-venv/bin/activate" and "deactivate" not in ci[last:at]


# ---------------------------------------------------------------------------------------------- Fig. 1
def _records(schemes: tuple[tuple[str, str, str], ...], ns: list[int]) -> list[dict]:
    return [dict(scheme=label, n_agents=n, rho=r, rho_design=r, normalized_cost=3.0 + n / 10, stderr=0.01)
            for label, _, _ in schemes for n in ns for r in (0.05, 0.1, 0.5)]


def _curves(ns: list[int]) -> dict[str, np.ndarray]:
    """Stand-ins with :func:`reproduce.analytic_curves`' keys (the exact slotted curves take seconds)."""
    rho = np.geomspace(0.01, 1.0, 9)
    curves = {"rho": rho, "TT/TDMA (Thm 3)": 0.5 / rho + 1}
    for n in ns:
        for key in ("PA N={} (Thm 4)", "PA N={} (exact)", "SA N={} (paper's method)", "SA N={} (exact)"):
            curves[f"ET/{key.format(n)}"] = 0.5 / rho + 1 + n / 100
    return curves


@pytest.mark.parametrize("slotted", [False, True])
def test_fig1_legend_has_one_tt_entry_for_all_n_and_y_ticks_of_one_size(slotted: bool) -> None:
    """TT's squares (its cost is the same for every N) have one legend entry, "all N", as the title says; every
    y tick label, the major "10" as the minor "2"…"9", has one font size."""
    import matplotlib.pyplot as plt

    ns = [2, 6, 72]
    schemes = reproduce.SCHEMES + (reproduce.SLOTTED_SCHEMES if slotted else ())
    fig = reproduce.figure(_records(schemes, ns), _curves(ns), ns)
    try:
        fig.canvas.draw()
        assert len(fig.axes) == (3 if slotted else 2)
        for ax in fig.axes:
            labels = [t.get_text() for t in ax.get_legend().get_texts()]
            assert [x for x in labels if x.startswith("TT/TDMA sim.")] == ["TT/TDMA sim., all N"]
        # the panels share the y axis: the first one carries its labels
        ticks = [t for t in fig.axes[0].yaxis.get_majorticklabels() + fig.axes[0].yaxis.get_minorticklabels()
                 if t.get_text()]
        assert {2.0, 10.0, 20.0} <= {float(t.get_text()) for t in ticks}  # "10" or "10.0" (matplotlib 3.7)
        assert {t.get_fontsize() for t in ticks} == {reproduce.Y_TICK_FONTSIZE}
    finally:
        plt.close(fig)


# ---------------------------------------------------------------------------------------------- summary mode
def test_summary_json_gets_the_mode_of_the_other_output_files(tmp_path: Path) -> None:
    """``fig1_summary.json`` was written through a temporary file of mode 0600; it now has the mode ``open()``
    gives the CSVs (0666 less the umask: 0644 under the usual umask 022, set here so the test can fail)."""
    old = os.umask(0o022)
    try:
        reproduce.write_csv(tmp_path / "fig1_points.csv", [{"a": 1}])
        files.write_json(tmp_path / "fig1_summary.json", {"points": 1})  # as reproduce writes it
        files.write_json(tmp_path / "config.json", {"any": "json the package writes"})  # the shared writer
    finally:
        os.umask(old)
    names = ("fig1_points.csv", "fig1_summary.json", "config.json")
    modes = {name: (tmp_path / name).stat().st_mode & 0o777 for name in names}
    assert modes == dict.fromkeys(names, 0o644)
    assert (tmp_path / "fig1_summary.json").read_text().strip().startswith("{")


# ---------------------------------------------------------------------------------------------- benchmarks
def _figure_with_missed_goal() -> Figure:
    timing = Timing(label="subject", unit="steps/s", rates=[1.0, 2.0, 3.0], iterations_per_repeat=1)
    return Figure("core throughput", timing, goal=Goal("at_most", 0.5, met=False))


def test_benchmark_goals_are_judged_only_at_full_size(capsys: pytest.CaptureFixture[str]) -> None:
    """A full run prints MET or MISSED; ``--quick`` (tiny sizes, "figures are not meaningful") prints the goal
    without a verdict, and the goals summary says they were not judged."""
    from benchmarks.__main__ import print_goals, print_section

    section = Section("core", "the core", figures=[_figure_with_missed_goal()])
    print_section(section)
    print_goals({"core": section.to_json()})
    full = capsys.readouterr().out
    assert "MISSED" in full
    print_section(section, judge=False)
    print_goals({"core": section.to_json()}, judge=False)
    quick = capsys.readouterr().out
    assert "MISSED" not in quick and "MET" not in quick
    assert "goal <= 0.5 (not judged: --quick sizes)" in quick and "goals: not judged" in quick


def test_quick_benchmark_run_prints_no_verdict(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """``python -m benchmarks --quick`` on a section with a goal (the batched core's ratio) prints no verdict."""
    from benchmarks.__main__ import main

    assert main(["--quick", "--only", "core", "--json", str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert "not judged" in out
    assert not re.search(r"\b(MET|MISSED)\b", out), out


# ---------------------------------------------------------------------------------------------- --slotted
def test_extrapolated_point_leaves_room_for_its_discretisation_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """An extrapolated point (random sending on CSMA) runs to a statistical target of EXTRAPOLATED_STAT_SHARE × its
    target, so the discretisation estimate that comes on top can fit; an event-by-event point (ET/ALOHA), which has
    none, runs to EVENT_STAT_SHARE × its target, room for what its drain adds. Either is judged (``target_reached``)
    against the point's own target, total error in."""
    asked: list[float] = []

    def fake_run_point(point, *, target_rel_stderr, **kwargs):  # the record fields run_task reads
        asked.append(target_rel_stderr)
        return {"normalized_cost": 2.0, "stderr": 0.009, "target_reached": False,
                "target_rel_stderr": target_rel_stderr}

    monkeypatch.setattr(reproduce, "run_point", fake_run_point)
    target = 0.005
    for scheme, policy, mac, share in (("random/CSMA", "random", "csma", reproduce.EXTRAPOLATED_STAT_SHARE),
                                       ("ET/ALOHA", "et", "aloha", reproduce.EVENT_STAT_SHARE)):
        task = reproduce.Task(0, scheme, policy, mac, 6, 0.5, np.random.SeedSequence(0), target, 128, 1000)
        _, record = reproduce.run_task(task)
        assert asked[-1] == pytest.approx(share * target, rel=1e-12)
        assert record["target_rel_stderr"] == target
        assert record["target_reached"] is True  # 0.009 <= 0.005 × 2.0
    assert reproduce.EXTRAPOLATED_STAT_SHARE < reproduce.EVENT_STAT_SHARE < 1.0
