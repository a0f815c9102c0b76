"""Smoke test of tools/bench.py: it runs every case and writes sane numbers. Timings never fail it.

`--tiny` runs every case and code path at smoke-test sizes (well under a minute on 2 cores);
`--quick` (~2 min) and the full run are for people, not for the unit tests.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench_md(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "BENCHMARKS.md"
    cp = subprocess.run([sys.executable, str(REPO / "tools" / "bench.py"), "--tiny", "--out", str(out)],
                        cwd=str(REPO), capture_output=True, text=True, timeout=600)
    assert cp.returncode == 0, f"bench failed:\n{cp.stdout[-3000:]}\n{cp.stderr[-3000:]}"
    return out


def test_bench_writes_the_report(bench_md: Path) -> None:
    text = bench_md.read_text()
    assert text.startswith("# Benchmarks")
    for heading in ("## Machine", "## Targets (issues 6 and 14) and where we stand", "## Figures"):
        assert heading in text
    assert "| CPU |" in text and "| numba |" in text


def test_bench_reports_the_issue_14_targets(bench_md: Path) -> None:
    """Issue 14 judges the replay as a whole process and the start-up on a cold numba cache: both
    are rows of the targets table, measured (met or MISSED, never 'not measured')."""
    text = bench_md.read_text()
    targets = text[text.index("## Targets"):text.index("## Figures")]
    for what in ("replay real-time factor, whole process", "first estimate, cold numba cache"):
        row = next((line for line in targets.splitlines() if line.startswith(f"| {what} |")), None)
        assert row is not None, f"no target row {what!r} in:\n{targets}"
        assert row.rstrip().endswith(("| met |", "| MISSED |")), row


def test_bench_numbers_are_sane(bench_md: Path) -> None:
    from tools.benchlib import CASES, read_json

    data = read_json(bench_md.read_text())
    assert set(data["cases"]) == set(CASES)
    measured = 0
    for name, case in data["cases"].items():
        # a case whose code other work has not landed yet may say so; it may never crash
        assert case["status"] in ("ok", "unavailable"), f"{name}: {case['status']}: {case['reason']}"
        if case["status"] != "ok":
            assert case["reason"]
            continue
        assert case["figures"], name
        for fig, value in case["figures"].items():
            assert value is not None and math.isfinite(value), f"{name}: {fig} = {value}"
            if "agreement" in fig:
                assert value >= 0, f"{name}: {fig} = {value}"
            else:
                assert value > 0, f"{name}: {fig} = {value}"
        measured += 1
    assert measured >= 5  # filter, narx, replay (or its fallback), fleet, memory need no other work


def test_bench_reports_a_missing_case_instead_of_failing(monkeypatch: pytest.MonkeyPatch) -> None:
    import tools.benchlib as bench

    def missing(quick: bool) -> bench.CaseResult:
        raise ImportError("No module named 'roadstream.kernels.not_there_yet'")

    monkeypatch.setitem(bench.CASES, "narx", missing)
    (res,) = bench.run_cases(["narx"], quick=True, echo=lambda s: None)
    assert res.status == "unavailable" and "not_there_yet" in res.reason
    assert "not available yet" in bench.table_text([res])
