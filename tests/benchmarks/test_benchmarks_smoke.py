"""Smoke run of the benchmark suite with tiny sizes (``python -m benchmarks --quick``).

Speed is not asserted here (timed tests flake on shared CI machines; the figures are the benchmarks' job). What
is checked: every section runs or says why it was skipped, nothing fails, and the JSON it writes is consistent
(each figure's median lies within its min and max, each ratio is the ratio of the medians, each goal verdict
agrees with its figure, machine information is present).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks.__main__ import SECTIONS, main


@pytest.fixture(scope="module")
def quick_results(tmp_path_factory: pytest.TempPathFactory) -> dict:
    path = Path(tmp_path_factory.mktemp("bench")) / "bench.json"
    assert main(["--quick", "--json", str(path)]) == 0
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.mark.slow  # end to end: every benchmark section at --quick (the module fixture, about 40 s)
def test_every_section_ran_or_was_skipped_with_a_reason(quick_results: dict) -> None:
    assert set(quick_results["sections"]) == set(SECTIONS)
    for name, section in quick_results["sections"].items():
        assert section["status"] == "ok" or section["status"].startswith("skipped: "), (name, section["status"])
        if section["status"] == "ok" and name != "reproduce":
            assert section["figures"], f"section {name} ran but produced no figure"


@pytest.mark.slow  # end to end: every benchmark section at --quick (the module fixture, about 40 s)
def test_core_sections_ran(quick_results: dict) -> None:
    # these depend only on cnet_env itself, so they must never be skipped
    for name in ("pettingzoo", "core", "scaling"):
        assert quick_results["sections"][name]["status"] == "ok"


@pytest.mark.slow  # end to end: every benchmark section at --quick (the module fixture, about 40 s)
def test_figures_are_consistent(quick_results: dict) -> None:
    for section in quick_results["sections"].values():
        for figure in section["figures"]:
            for side in ("subject", "reference"):
                if side not in figure:
                    continue
                timing = figure[side]
                assert timing["repeats"] == len(timing["rates"]) >= 1
                assert all(math.isfinite(v) and v >= 0 for v in timing["rates"])
                assert timing["min"] <= timing["median"] <= timing["max"]
            if "reference" in figure:
                expected = figure["subject"]["median"] / figure["reference"]["median"]
                assert figure["ratio"] == pytest.approx(expected, rel=1e-12)
                assert figure["pair_ratio_min"] <= figure["pair_ratio_max"]
            goal = figure.get("goal")
            if goal is not None:
                if goal["kind"] == "ratio_at_least":
                    assert goal["met"] == (figure["ratio"] >= goal["value"])
                else:
                    assert goal["met"] == (figure["subject"]["median"] <= goal["value"])


@pytest.mark.slow  # end to end: every benchmark section at --quick (the module fixture, about 40 s)
def test_machine_info_is_recorded(quick_results: dict) -> None:
    machine = quick_results["machine"]
    assert machine["cpu_model"] and machine["logical_cores"] >= 1
    assert machine["numpy"] and machine["python"]
    assert quick_results["settings"]["quick"] is True


def test_unknown_section_is_rejected() -> None:
    with pytest.raises(SystemExit, match="unknown section"):
        main(["--only", "no_such_section", "--json", "/dev/null"])


def test_attack_classifies_what_a_user_sees() -> None:
    """``python -m benchmarks.attack`` (the table of docs/reliability.md): a refused input is a clear error, a
    traceback is called one, a run past the wall-clock limit a hang; the counts line adds them up."""
    import sys

    from benchmarks import attack

    cases = {case.name: case for case in attack.CASES}
    refused = attack.run_case(cases["n-agents=1"])
    assert (refused.verdict, refused.exit_code, refused.ok) == (attack.CLEAR, 2, True)
    assert "--n-agents must be an integer" in refused.message
    crash = attack.Case("probe", "raw exception", lambda scratch: [sys.executable, "-c", "raise ValueError('x')"])
    answer = attack.Case("probe", "answers", lambda scratch: [sys.executable, "-c", "print('{}')"], (attack.ANSWER,))
    outcomes = [refused, attack.run_case(crash), attack.run_case(answer)]
    assert [o.verdict for o in outcomes] == [attack.CLEAR, attack.TRACEBACK, attack.ANSWER]
    assert [o.ok for o in outcomes] == [True, False, True]
    old_limit = attack.WALL_LIMIT_S
    attack.WALL_LIMIT_S = 0.5
    try:
        hang = attack.run_case(attack.Case("probe", "sleeps", lambda scratch: [sys.executable, "-c",
                                                                              "import time; time.sleep(30)"]))
    finally:
        attack.WALL_LIMIT_S = old_limit
    assert hang.verdict == attack.HANG and hang.wall_s < 10
    table = attack.markdown(outcomes + [hang])
    assert "4 cases ran (0 skipped): 2 as accepted; 1 answer, 1 clear error, 1 traceback, 1 hang" in table


def test_profile_core_times_functions_that_exist() -> None:
    """``benchmarks.profile_core --lines`` named ``ConsensusCore._step_cost``, which no longer existed (an
    AttributeError): the functions are now read off the classes, so the list holds only real ones, the step and
    the medium's loss rule among them; the function-level profile runs everywhere, the line-level one where
    line_profiler is installed (it is not a dependency)."""
    import importlib.util

    from benchmarks import profile_core
    from cnet_env.sim import core, topology

    functions = profile_core.profiled_functions()
    assert core.ConsensusCore.step in functions and topology.SharedMedium.lose in functions
    assert all(callable(f) and f.__qualname__.split(".")[0] in {"ConsensusCore", "Channel", "SharedMedium",
                                                                "BlockStream"} for f in functions)
    assert "(step)" in profile_core.profile_functions(8, 2, 20, top=40)  # cProfile names it core.py:LINE(step)
    if importlib.util.find_spec("line_profiler") is not None:
        assert "Function: ConsensusCore.step" in profile_core.profile_lines(8, 2, 20)
    else:
        with pytest.raises(SystemExit, match="needs line_profiler"):
            profile_core.profile_lines(8, 2, 20)


def test_variance_section_lets_no_warning_through() -> None:
    """The variance section averages runs of a fixed length (a target of 1e-12 that is never to stop them): the
    expected "target ... not reached" is scoped there, and nothing else warns (``benchmarks --quick`` printed two
    such warnings)."""
    import warnings

    from benchmarks import variance
    from benchmarks.common import Settings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        section = variance.run(Settings.make(quick=True))
    assert len(section.tables["points"]) == len(variance.QUICK_POINTS)


def test_attack_cap_is_clamped_to_a_lower_hard_limit() -> None:
    """Under a hard RLIMIT_AS below the attack's 8 GiB, the children get that limit (asking for more failed in
    every child before any case ran)."""
    import subprocess
    import sys

    from benchmarks import attack

    assert attack.ADDRESS_SPACE_BYTES == 4 * attack.MEMORY_LIMIT_BYTES == 8 * 2**30
    hard = 6 * 2**30
    code = (f"import resource, sys\nresource.setrlimit(resource.RLIMIT_AS, ({hard}, {hard}))\n"
            "from benchmarks import attack\n"
            "case = attack.Case('probe', 'limit', lambda scratch: [sys.executable, '-c', "
            "'import resource; print(resource.getrlimit(resource.RLIMIT_AS)[0])'], (attack.ANSWER,))\n"
            "outcome = attack.run_case(case)\nprint(attack.address_space_cap(), outcome.verdict, outcome.message)")
    done = subprocess.run([sys.executable, "-c", code], cwd=attack.REPO_ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [str(hard), attack.ANSWER, str(hard)]  # the cap, and what the child was given


def test_attack_calls_a_case_that_ran_crafted_code_so() -> None:
    """A case whose command leaves the marker of a crafted pickle has executed it, whatever its exit status."""
    import sys

    from benchmarks import attack

    def build(scratch):
        marker = str(scratch / attack.CODE_RAN_MARKER)
        return [sys.executable, "-c", f"import pathlib; pathlib.Path({marker!r}).touch()"]

    ran = attack.run_case(attack.Case("probe", "runs crafted code", build, (attack.CLEAR, attack.ANSWER)))
    assert (ran.verdict, ran.ok) == ("ran crafted code", False)
