"""The CLI tools of the foundation: iri, report; and the fast version of the paper reproduction."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "roadstream", *args], capture_output=True, text=True, timeout=300,
                          cwd=REPO)


def test_iri_command_matches_the_reference_segments() -> None:
    r = _cli("iri", str(REPO / "roadstream" / "data" / "real_profile_1.txt"), "--segment", "100")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.strip().splitlines()
    assert lines[0] == "start_m,end_m,iri_m_per_km"
    rows = [tuple(map(float, ln.split(","))) for ln in lines[1:]]
    assert len(rows) >= 4 and all(b - a == pytest.approx(100.0) for a, b, _ in rows)
    assert all(0.5 < iri < 20 for _, _, iri in rows)


def test_iri_command_rejects_a_malformed_profile(tmp_path: Path) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 0.001\n0.25 abc\n0.5 0.002\n")
    r = _cli("iri", str(bad))
    assert r.returncode == 2
    assert "abc" in r.stderr and ":2" in r.stderr and "Traceback" not in r.stderr


def test_report_on_a_graph_output(tmp_path: Path, live_graph) -> None:
    from roadstream.cli.commands import cmd_run

    assert cmd_run(live_graph(tmp_path, 25.0, tmp_path / "demo.mcap"), status=False) == 0
    r = _cli("report", str(tmp_path / "demo.mcap"), "--out", str(tmp_path / "rep"))
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert {"/estimate/road", "/estimate/narx", "/estimate/pasckf"} <= set(m["estimates"])
    assert m["estimates"]["/estimate/narx"]["M2"]["r2"] > 0.9
    for f in ("elevation.png", "psd.png", "segments.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 10_000
    assert "| /estimate/road |" in (tmp_path / "rep" / "metrics.md").read_text()
    r = _cli("report", str(REPO / "roadstream" / "data" / "real_profile_1.txt"), "--out", str(tmp_path / "x"))
    assert r.returncode == 2 and "Traceback" not in r.stderr


def test_reproduce_paper_quick(tmp_path: Path) -> None:
    """The fast comparison of tools/reproduce_paper.py, with thresholds that can fail."""
    out = tmp_path / "RESULTS.md"
    js = tmp_path / "r.json"
    r = subprocess.run([sys.executable, str(REPO / "tools" / "reproduce_paper.py"), "--quick", "--out", str(out),
                        "--json", str(js)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads(js.read_text())
    p1, p2 = res["P1"]["estimators"], res["P2"]["estimators"]
    for est in (p1, p2):
        assert est["smoother"]["M2"]["r2"] > 0.97  # offline smoother: near-perfect in band
        assert est["narx"]["M2"]["r2"] > 0.9
        assert est["inverse"]["M2"]["r2"] > 0.95
        assert est["fusion"]["M2"]["r2"] >= est["inverse"]["M2"]["r2"] - 0.01
        assert est["sckf"]["M2"]["r2"] > 0.6
        assert est["bp"]["M2"]["r2"] < 0.3  # a static net cannot integrate: it must stay poor
        for s in est.values():
            assert s["M1"]["rmse"] >= s["M1"]["mae"]
    assert "| 4 | P1 | NARX (paper net, narx_v1) |" in out.read_text()


def test_identify_writes_the_vehicle_a_recording_implies(tmp_path: Path) -> None:
    import yaml

    rec = tmp_path / "p4.mcap"
    r = _cli("simulate", "--scenario", "P4", "--seed", "3", "--duration", "40", "--out", str(rec))
    assert r.returncode == 0, r.stderr
    out = tmp_path / "vehicle.yaml"
    r = _cli("identify", str(rec), "--hold", "mu_ks", "--out", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "fit ok" in r.stdout and "ks_l/ms" in r.stdout and "sigma_sprung" in r.stdout
    v = yaml.safe_load(out.read_text())
    assert v["ms"] == pytest.approx(400.0 * 1.2, rel=0.02)  # P4's car is 20 % heavier than its file
    assert v["mu"] == 70.0 and v["ks_l"] == pytest.approx(15680.0)
    assert v["cs_a"] / v["ms"] == pytest.approx(1000.0 / 480.0, rel=0.05)  # Eq. 3's asymmetry, identified
    short = tmp_path / "short.mcap"
    assert _cli("simulate", "--scenario", "P1", "--duration", "3", "--out", str(short)).returncode == 0
    r = _cli("identify", str(short))
    assert r.returncode == 2 and "identify:" in r.stdout and "Traceback" not in r.stderr


def test_identify_on_absurd_finite_data_exits_2_not_1(tmp_path: Path) -> None:
    """Accelerations of 1e300 are finite but unfittable: bad input (exit 2), one line, no traceback."""
    import numpy as np

    n = 6000
    t = np.arange(n) * 10_000_000
    rng = np.random.default_rng(0)
    rows = ["t_ns,acc_sprung,acc_unsprung,speed"]
    rows += [f"{ti},{v:.6e},{w:.6e},10.0" for ti, v, w in zip(t, 1e300 * rng.standard_normal(n),
                                                                    1e300 * rng.standard_normal(n), strict=True)]
    rec = tmp_path / "absurd.csv"
    rec.write_text("\n".join(rows) + "\n")
    r = _cli("identify", str(rec))
    assert r.returncode == 2, r.stdout + r.stderr
    assert "identify:" in r.stdout and "Traceback" not in r.stderr


def test_a_recording_that_cannot_be_read_is_bad_input_for_identify(tmp_path: Path) -> None:
    rec = tmp_path / "wrong_header.csv"
    rec.write_text("time_s,acc_sprung,acc_unsprung,speed\n0.0,0,0,10\n")
    r = _cli("identify", str(rec))
    assert r.returncode == 2 and "t_ns" in r.stderr and "internal error" not in r.stderr
