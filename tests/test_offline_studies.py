"""Smoke test of tools/offline_studies.py: each sub-command on a tiny input (one car, a 10-12 s drive).

In-process (no interpreter start per sub-command) and sized to stay under ~20 s together on a loaded
2-core machine: the population drive is a 10 s one with a 1 s lead-in, generated once into a temporary
cache and shared by ``inverse`` and ``idgaps``; ``apply-delay`` runs a 12 s P2 drive with identification at
8 s. BLAS is held to one thread while a sub-command runs, as the tool does when run as a script (with the
libraries' default, the PASCKF's process-noise table alone took 10-20 s here under load). The figures of a
run this short mean nothing; the test checks that every sub-command runs, prints a table and writes finite
figures, and that the development-seed rule holds.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from tools import offline_studies

TINY = ["--seeds", "600000", "--duration", "10", "--lead-s", "1", "--identify-s", "8"]


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("offline_cache")


def _run(args: list[str], out: Path, capsys: pytest.CaptureFixture[str]) -> tuple[str, dict[str, Any]]:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):  # as the tool run as a script (and the CLI); restored after
        code = offline_studies.main([*args, "--json", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    return text, json.loads(out.read_text())


def _table_rows(text: str) -> list[list[str]]:
    """The markdown table rows of the output (header and separator dropped); all of one width per table."""
    rows: list[list[str]] = []
    width = None
    for line in text.splitlines():
        if not line.startswith("|"):
            width = None
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if width is None:
            width = len(cells)  # a header
            continue
        assert len(cells) == width, line
        if not set(line) <= set("|- "):
            rows.append(cells)
    return rows


def _numbers(x: Any) -> list[float]:
    if isinstance(x, bool) or x is None:
        return []
    if isinstance(x, (int, float)):
        return [float(x)]
    if isinstance(x, dict):
        return [v for y in x.values() for v in _numbers(y)]
    if isinstance(x, list):
        return [v for y in x for v in _numbers(y)]
    return []


def test_inverse_on_a_tiny_drive(cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, doc = _run(["inverse", *TINY, "--cache", str(cache)], tmp_path / "inverse.json", capsys)
    rows = _table_rows(text)
    assert len(rows) == 1 and rows[0][0] == "600000"
    (car,) = doc["cars"]
    keys = ("degraded", "clean_gated", "clean_always", "clean_always_nominal_law", "degraded_nominal_law")
    figures = [car["plain_clean"], car["plain_degraded"], *(car["blend"]["8"][k] for k in keys)]
    assert all(isinstance(v, float) and math.isfinite(v) and v <= 1.0 for v in figures), figures
    assert car["filled_unsprung"] > 0 and car["filled_sprung"] == 0  # the default degrades a_u only
    assert car["blend_gated_clean_identical"]  # no filled sample: the gated mode is the plain inverse
    assert all(math.isfinite(v) for v in _numbers(doc))


def test_idgaps_on_a_tiny_drive(cache: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text, doc = _run(["idgaps", *TINY, "--cache", str(cache)], tmp_path / "idgaps.json", capsys)
    assert len(_table_rows(text)) == 1 + 3  # one car, then the three summary lines
    (car,) = doc["cars"]
    for name in ("clean", "unmasked", "masked"):
        fit = car[name]
        assert fit["ran"] and fit["windows"] == 1
        assert set(fit["error"]) == {"ks_l/ms", "cs_l/ms", "kt/mu"}
        assert doc["summary"][name]["cars"] == 1
    assert all(math.isfinite(v) for v in _numbers(doc))


def test_apply_delay_on_a_tiny_drive(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    args = ["apply-delay", "--drives", "P2", "--duration", "12", "--identify-s", "8"]
    text, doc = _run(args, tmp_path / "apply.json", capsys)
    assert len(_table_rows(text)) == 1
    (drive,) = doc["drives"]
    assert set(drive["runs"]) == {"3", "0"}
    for run in drive["runs"].values():
        assert all(isinstance(run[k], float) and 0.5 < run[k] <= 1.0 for k in ("fused", "narx", "pasckf")), run
        assert run["identification"]["runs"] == 1  # identified at 8 s, applied at 8 or 11 s of the 12 s drive
    assert all(math.isfinite(v) for v in _numbers(doc))


@pytest.mark.parametrize("seeds", ["900000", "770001", "42", "600000:601001"])
def test_only_development_seeds(seeds: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert offline_studies.main(["idgaps", "--seeds", seeds]) == 2
    assert "development set" in capsys.readouterr().err
