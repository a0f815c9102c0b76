"""tools/population/report.py: the split of the per-100 m figures at the first identified car."""

from __future__ import annotations

import pytest

from tools.population.drives import drive_plan
from tools.population.report import ESTIMATORS, _md_phase, first_car_s, phase_split


def _car(seed: int, errs: list[float]) -> dict:
    dur = drive_plan(seed).duration_s
    iri = [[100.0 * i, 1.0, 1.0 + e, e] for i, e in enumerate(errs)]
    cls = [[100.0 * i, "B", "B" if e < 0.1 else "C"] for i, e in enumerate(errs)]
    segs = [[100.0 * i, 1.0, 1.0 + e, e, "B", "B" if e < 0.1 else "C", True] for i, e in enumerate(errs)]
    return {"seed": seed, "duration_s": dur, "estimators": {n: {"iri": {"segments": iri},
                                                                "iso_class": {"segments": cls}} for n in ESTIMATORS},
            "segments": {"causal": {"segments": segs}}}


def test_segments_are_split_where_the_car_has_driven_the_first_phase() -> None:
    seed = 900001
    reach = float(drive_plan(seed).speed.distance(first_car_s()))
    n_early = int(reach // 100.0)  # segments [100 i, 100 i + 100] that end by then
    errs = [0.5] * n_early + [0.01] * 6
    split = phase_split([_car(seed, errs)])
    assert split["seconds"] == first_car_s() == pytest.approx(33.0)
    for name in ESTIMATORS + ("causal /segments",):
        early, late = split[name]["file car"], split[name]["identified"]
        assert early["iri"]["n"] == n_early and late["iri"]["n"] == 6
        assert early["iri"]["p50"] == pytest.approx(0.5) and late["iri"]["p50"] == pytest.approx(0.01)
        assert early["class_accuracy"] == 0.0 and late["class_accuracy"] == 1.0
    md = "\n".join(_md_phase({"by_phase": split}))
    assert "first 33 s" in md and "| fused | 50.0 % |" in md
