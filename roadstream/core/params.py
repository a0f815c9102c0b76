"""Typed stage parameters: build a stage's frozen ``Params`` dataclass from a YAML mapping.

A stage declares its parameters as a frozen dataclass. Each field has a type, a default,
and metadata: ``doc`` (required by the conformance suite), ``unit``, and optional bounds
``min`` / ``max`` (inclusive) and ``choices``. Fields typed ``Path`` are resolved against the
graph file's folder.

Every number in a param (a float, or one inside a list, tuple or mapping) must be finite: NaN
passes every ``min``/``max`` comparison and inf turns lengths and rates into nonsense, so both are
refused for all stages here, before any bound. A field whose metadata says ``"finite": False``
takes them (say why in its ``doc``).

>>> from dataclasses import dataclass, field
>>> @dataclass(frozen=True)
... class GainParams:
...     gain: float = field(default=1.0, metadata={"unit": "1", "doc": "factor", "min": 0.0})
>>> build_params(GainParams, {"gain": 2}, stage_id="g").gain
2.0
>>> build_params(GainParams, {"gian": 2}, stage_id="g")
Traceback (most recent call last):
...
roadstream.core.errors.ParamError: stage 'g': unknown param 'gian' = 2; known: ['gain']
>>> build_params(GainParams, {"gain": float("nan")}, stage_id="g")
Traceback (most recent call last):
...
roadstream.core.errors.ParamError: stage 'g': param 'gain' = nan is not a finite number (NaN and inf are refused)
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, Union

from .errors import ParamError

__all__ = ["NoParams", "build_params", "param_table", "params_to_dict"]


@dataclasses.dataclass(frozen=True)
class NoParams:
    """A stage without parameters."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce_union(tp: Any, args: tuple[Any, ...], value: Any, where: str, base_dir: Path | None) -> Any:
    """``Optional[X]`` / ``X | Y``: ``None`` where allowed, else the first member type that takes the value."""
    if value is None and type(None) in args:
        return None
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _coerce(arg, value, where, base_dir)
        except ParamError:
            pass
    raise ParamError(f"{where} = {value!r} is not a {_type_name(tp)}")


def _coerce_sequence(origin: Any, args: tuple[Any, ...], value: Any, where: str, base_dir: Path | None) -> Any:
    """``tuple[X, ...]``, ``tuple[X, Y]`` (exactly that many items), ``list[X]``: each item coerced."""
    if not isinstance(value, (list, tuple)):
        raise ParamError(f"{where} = {value!r} is not a list")
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        items = tuple(_coerce(args[0], v, f"{where}[{i}]", base_dir) for i, v in enumerate(value))
    elif origin is tuple and args:
        if len(args) != len(value):
            raise ParamError(f"{where} = {value!r} needs {len(args)} items, got {len(value)}")
        items = tuple(_coerce(a, v, f"{where}[{i}]", base_dir)
                      for i, (a, v) in enumerate(zip(args, value, strict=True)))
    else:
        a = args[0] if args else Any
        items = tuple(_coerce(a, v, f"{where}[{i}]", base_dir) for i, v in enumerate(value))
    return items if origin is tuple else list(items)


def _coerce_scalar(tp: Any, value: Any, where: str) -> Any:
    """``bool``, ``int`` (a bool is not one), ``float`` (an int is taken, as a float) or ``str``."""
    not_bool = not isinstance(value, bool)
    if tp is bool:
        ok, what = isinstance(value, bool), "a bool (true/false)"
    elif tp is int:
        ok, what = isinstance(value, int) and not_bool, "an int"
    elif tp is float:
        ok, what = isinstance(value, (int, float)) and not_bool, "a number"
    else:
        ok, what = isinstance(value, str), "a string"
    if not ok:
        raise ParamError(f"{where} = {value!r} is not {what}")
    return float(value) if tp is float else value


def _coerce_path(value: Any, where: str, base_dir: Path | None) -> Path:
    """A ``str`` or ``Path``, ``~`` expanded, relative ones resolved against the graph file's folder."""
    if not isinstance(value, (str, Path)):
        raise ParamError(f"{where} = {value!r} is not a path")
    p = Path(value).expanduser()
    if base_dir is not None and not p.is_absolute():
        p = base_dir / p
    return p


def _coerce(tp: Any, value: Any, where: str, base_dir: Path | None) -> Any:
    """Check ``value`` against the annotation ``tp``; return it converted (int -> float, str -> Path)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (Union, types.UnionType):
        return _coerce_union(tp, args, value, where, base_dir)
    if origin is Literal:
        if value in args:
            return value
        raise ParamError(f"{where} = {value!r} is not one of {list(args)}")
    if origin in (tuple, list):
        return _coerce_sequence(origin, args, value, where, base_dir)
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ParamError(f"{where} = {value!r} is not a mapping")
        return dict(value)
    if tp is bool or tp is int or tp is float or tp is str:
        return _coerce_scalar(tp, value, where)
    if tp is Path or (isinstance(tp, type) and issubclass(tp, Path)):
        return _coerce_path(value, where, base_dir)
    if isinstance(tp, type):
        if isinstance(value, tp):
            return value
        raise ParamError(f"{where} = {value!r} is not a {_type_name(tp)}")
    return value


def _non_finite(value: Any, path: str = "") -> tuple[str, Any] | None:
    """(path, value) of the first NaN or infinite number in ``value`` (nested lists, tuples, mappings)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, numbers.Real) and not isinstance(value, numbers.Integral):
        return None if math.isfinite(float(value)) else (path, value)
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            found = _non_finite(v, f"{path}[{i}]")
            if found is not None:
                return found
    elif isinstance(value, Mapping):
        for k, v in value.items():
            found = _non_finite(v, f"{path}[{k!r}]")
            if found is not None:
                return found
    return None


def _check_finite(f: dataclasses.Field, value: Any, where: str) -> None:
    if f.metadata.get("finite", True) is False:
        return
    found = _non_finite(value)
    if found is not None:
        path, v = found
        raise ParamError(f"{where}{path} = {v!r} is not a finite number (NaN and inf are refused)")


def _check_bounds(f: dataclasses.Field, value: Any, where: str) -> None:
    md = f.metadata
    if value is None:
        return
    if "choices" in md and value not in md["choices"]:
        raise ParamError(f"{where} = {value!r} is not one of {list(md['choices'])}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "min" in md and value < md["min"]:
            raise ParamError(f"{where} = {value!r} is below min {md['min']!r}")
        if "max" in md and value > md["max"]:
            raise ParamError(f"{where} = {value!r} is above max {md['max']!r}")


def build_params(params_cls: type, raw: Mapping[str, Any] | None, stage_id: str = "?",
                 base_dir: Path | None = None) -> Any:
    """Build ``params_cls`` from ``raw``; every error names the stage, the field and the value.

    Unknown keys, wrong types and out-of-range values raise :class:`ParamError`; so does a
    ``ValueError`` raised by the dataclass's own ``__post_init__`` checks.
    """
    raw = dict(raw or {})
    if not dataclasses.is_dataclass(params_cls):
        raise ParamError(f"stage {stage_id!r}: Params {params_cls!r} is not a dataclass")
    fields = {f.name: f for f in dataclasses.fields(params_cls) if f.init}
    for key in raw:
        if key not in fields:
            raise ParamError(f"stage {stage_id!r}: unknown param {key!r} = {raw[key]!r}; known: {sorted(fields)}")
    hints = typing.get_type_hints(params_cls)
    values: dict[str, Any] = {}
    for name, f in fields.items():
        where = f"stage {stage_id!r}: param {name!r}"
        if name in raw:
            value = _coerce(hints.get(name, Any), raw[name], where, base_dir)
        elif f.default is not dataclasses.MISSING:
            value = f.default
            if isinstance(value, Path):
                value = _coerce(Path, value, where, base_dir)
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            raise ParamError(f"stage {stage_id!r}: param {name!r} is required (no default)")
        _check_finite(f, value, where)
        _check_bounds(f, value, where)
        values[name] = value
    try:
        return params_cls(**values)
    except (ValueError, TypeError) as exc:
        raise ParamError(f"stage {stage_id!r}: params rejected: {exc}") from None


def params_to_dict(params: Any) -> dict[str, Any]:
    """The params as a plain mapping (Paths as strings), e.g. to print or to diff."""
    out = {}
    for f in dataclasses.fields(params):
        v = getattr(params, f.name)
        out[f.name] = str(v) if isinstance(v, Path) else v
    return out


def param_table(params_cls: type) -> list[dict[str, Any]]:
    """One row per field: name, type, default, unit, doc, bounds (for ``roadstream plugins``)."""
    rows = []
    hints = typing.get_type_hints(params_cls)
    for f in dataclasses.fields(params_cls):
        if f.default is not dataclasses.MISSING:
            default: Any = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = "<required>"
        md = f.metadata
        bounds = ""
        if "min" in md or "max" in md:
            bounds = f"[{md.get('min', '-inf')}, {md.get('max', 'inf')}]"
        if "choices" in md:
            bounds = "{" + ", ".join(map(str, md["choices"])) + "}"
        rows.append({
            "name": f.name,
            "type": _type_name(hints.get(f.name, Any)),
            "default": default,
            "unit": md.get("unit", ""),
            "doc": md.get("doc", ""),
            "bounds": bounds,
        })
    return rows
