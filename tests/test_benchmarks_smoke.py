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


def test_every_section_ran_or_was_skipped_with_a_reason(quick_results: dict) -> None:
    assert set(quick_results["sections"]) == set(SECTIONS)
    for name, section in quick_results["sections"].items():
        assert section["status"] == "ok" or section["status"].startswith("skipped: "), (name, section["status"])
        if section["status"] == "ok" and name != "reproduce":
            assert section["figures"], f"section {name} ran but produced no figure"


def test_core_sections_ran(quick_results: dict) -> None:
    # these depend only on cnet_env itself, so they must never be skipped
    for name in ("pettingzoo", "core", "scaling"):
        assert quick_results["sections"][name]["status"] == "ok"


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


def test_machine_info_is_recorded(quick_results: dict) -> None:
    machine = quick_results["machine"]
    assert machine["cpu_model"] and machine["logical_cores"] >= 1
    assert machine["numpy"] and machine["python"]
    assert quick_results["settings"]["quick"] is True


def test_unknown_section_is_rejected() -> None:
    with pytest.raises(SystemExit, match="unknown section"):
        main(["--only", "no_such_section", "--json", "/dev/null"])
