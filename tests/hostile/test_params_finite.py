"""NaN and inf parameters passed every range check (issue 13, item 2): ``sigma_acc=nan`` gave IRI 221 m/km,
class H, ``valid: true``; ``segments.length_m=inf`` lost the segments with exit 0. Every numeric param
of every stage must be finite unless its metadata says ``"finite": False`` (roadstream/core/params.py)."""

from __future__ import annotations

import dataclasses
import math
import typing
from pathlib import Path

import pytest

try:
    from inputs_helpers import REPO, run_cli
except ImportError:  # tests/hostile as a package
    from .inputs_helpers import REPO, run_cli  # type: ignore

from roadstream.core.errors import ParamError
from roadstream.core.params import build_params
from roadstream.core.registry import list_plugins


def _float_fields() -> list[tuple[str, type, str]]:
    out = []
    for info in list_plugins():
        params = info.cls.Params
        if not dataclasses.is_dataclass(params):
            continue
        hints = typing.get_type_hints(params)
        for f in dataclasses.fields(params):
            if f.init and float in (hints.get(f.name), *typing.get_args(hints.get(f.name))):
                out.append((info.name, params, f.name))
    return out


FLOAT_FIELDS = _float_fields()


def test_there_are_float_params_to_check() -> None:
    names = {(p, n) for p, _c, n in FLOAT_FIELDS}
    assert ("pasckf", "sigma_acc") in names and ("segments", "length_m") in names and len(names) > 30


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
def test_every_float_param_of_every_stage_refuses_non_finite(bad: float) -> None:
    accepted = []
    for plugin, params, name in FLOAT_FIELDS:
        f = next(x for x in dataclasses.fields(params) if x.name == name)
        if f.metadata.get("finite", True) is False:
            continue
        try:
            build_params(params, {name: bad}, stage_id=plugin)
        except ParamError as exc:
            assert f"stage {plugin!r}: param {name!r} = {bad!r} is not a finite number" in str(exc), str(exc)
        else:
            accepted.append(f"{plugin}.{name}")
    assert not accepted, f"non-finite {bad!r} accepted by {accepted}"


def test_the_reported_cases() -> None:
    from roadstream.stages.pasckf import FilterParams as PasckfParams
    from roadstream.stages.segments import SegmentsParams

    with pytest.raises(ParamError, match=r"stage 'pasckf': param 'sigma_acc' = nan is not a finite number"):
        build_params(PasckfParams, {"sigma_acc": float("nan")}, stage_id="pasckf")
    with pytest.raises(ParamError, match=r"stage 'segments': param 'length_m' = inf is not a finite number"):
        build_params(SegmentsParams, {"length_m": float("inf")}, stage_id="segments")


def test_non_finite_inside_lists_and_mappings() -> None:
    @dataclasses.dataclass(frozen=True)
    class P:
        band: tuple[float, float] = dataclasses.field(default=(0.5, 4.0), metadata={"doc": "band"})
        mapping: dict | None = dataclasses.field(default=None, metadata={"doc": "mapping"})
        limit: float = dataclasses.field(default=math.inf, metadata={"doc": "no limit by default", "finite": False})

    with pytest.raises(ParamError, match=r"param 'band'\[1\] = inf is not a finite number"):
        build_params(P, {"band": [0.5, math.inf]}, stage_id="s")
    with pytest.raises(ParamError, match=r"param 'mapping'\['speed'\]\['scale'\] = nan"):
        build_params(P, {"mapping": {"speed": {"scale": math.nan}}}, stage_id="s")
    assert build_params(P, {"limit": math.inf}, stage_id="s").limit == math.inf  # explicitly allowed
    assert build_params(P, {"band": [1, 2]}, stage_id="s").band == (1.0, 2.0)


@pytest.mark.parametrize("override, needle", [
    ("pasckf.sigma_acc=.nan", "stage 'pasckf': param 'sigma_acc' = nan"),
    ("segments.length_m=.inf", "stage 'segments': param 'length_m' = inf"),
])
def test_cli_refuses_non_finite_overrides(tmp_path: Path, override: str, needle: str) -> None:
    r = run_cli(["run", str(REPO / "config" / "replay.yaml"), "--fast", "--set", override], timeout=120)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert needle in r.stderr and "Traceback" not in r.stderr
