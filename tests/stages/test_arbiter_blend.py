"""Arbiter stage, fusion mode: the increments blend (chunked == one pass, resume, no step at a class change)."""

import numpy as np

from roadstream.core.batch import Batch
from roadstream.stages.arbiter import Arbiter


def _input(n: int = 4000) -> Batch:
    rng = np.random.default_rng(5)
    t = np.arange(n, dtype=np.int64) * 10_000_000
    road = 0.01 * np.sin(2 * np.pi * np.arange(n) * 0.1 / 7.0)
    cls = np.where(np.arange(n) < 2200, 2.0, 3.0)  # a class change: the share restarts its ramp
    pasckf = road + np.cumsum(rng.normal(0, 2e-4, n))
    pasckf[3000:3020] = np.nan
    return Batch(t, {"narx_elevation": road * 0.95 + rng.normal(0, 1e-4, n), "narx_sigma": np.full(n, 2e-3),
                     "pasckf_elevation": pasckf, "pasckf_sigma": np.full(n, 1e-3), "pasckf_sigma_acc": np.full(n, 0.03),
                     "eta": np.full(n, 0.05), "converged": np.ones(n), "narx_class": cls, "speed": np.full(n, 14.0)})


def _run(stage: Arbiter, b: Batch, cuts: list[int]) -> Batch:
    parts = []
    for a, c in zip([0, *cuts], [*cuts, len(b)], strict=True):
        o = stage.process({"in": b.slice(a, c)}).get("out")
        if o is not None:
            parts.append(o)
    return Batch.concat(parts)


def test_increments_blend_chunked_equals_one_pass_and_resumes() -> None:
    b = _input()
    one = _run(Arbiter({"mode": "fusion"}), b, [])
    chunked = _run(Arbiter({"mode": "fusion"}), b, [1, 499, 501, 2200, 3010, 3900])
    np.testing.assert_array_equal(chunked["elevation"], one["elevation"])
    np.testing.assert_array_equal(chunked["weight"], one["weight"])
    s1 = Arbiter({"mode": "fusion"})
    first = _run(s1, b.slice(0, 2500), [])
    s2 = Arbiter({"mode": "fusion"}, resume_state=s1.snapshot())
    rest = _run(s2, b.slice(2500, len(b)), [])
    np.testing.assert_array_equal(np.concatenate([first["elevation"], rest["elevation"]]), one["elevation"])
    assert np.all(np.isfinite(one["elevation"]))


def _table_with_weight(tmp_path, w: float):
    """The packaged fusion table with the PASCKF's weight set to w everywhere (the shipped table gives
    it ~0 in most cells since the NARX stage's road is the Eq. 5 inverse: this test needs a share)."""
    import json
    from importlib import resources

    t = json.loads((resources.files("roadstream") / "models" / "fusion_v2.json").read_text())
    for cell in t["classes"].values():
        cell["w_pasckf"] = [[w for _ in row] for row in cell["w_pasckf"]]
    path = tmp_path / "fusion.json"
    path.write_text(json.dumps(t))
    return path


def test_increments_blend_moves_nothing_at_a_class_change(tmp_path) -> None:
    b = _input()
    inc = _run(Arbiter({"mode": "fusion", "fusion_model": _table_with_weight(tmp_path, 0.6)}), b, [])
    i = 2200  # the share drops to 0 here (settle ramp restarts)
    assert inc["weight"][i - 1] > 0.3 and inc["weight"][i] == 0.0
    zn = b["narx_elevation"]
    blend = inc["elevation"] - zn
    assert abs(blend[i - 1]) > 1e-4  # the PASCKF's share was in the estimate
    jump = abs(blend[i] - blend[i - 1])
    typical = np.median(np.abs(np.diff(blend[1800:2190])))
    assert jump < 5 * typical  # a level blend would jump by w HP(pasckf - narx) here
