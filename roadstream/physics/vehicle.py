"""Nonlinear quarter car (Qian et al. 2024, Eq. 3-5, Table 2).

Symbols (SI units):

    zs, zs'   sprung-mass displacement and velocity        (m, m/s)
    zu, zu'   unsprung-mass displacement and velocity      (m, m/s)
    zr        road elevation under the tyre                (m)
    d = zs - zu, v = zs' - zu'   suspension stroke and stroke rate (positive = extension / rebound)

Forces (the force law itself is :mod:`roadstream.kernels.force_law`, shared by every kernel):

    Fs(d) = ks_l d + ks_n d^3                                  (nonlinear spring, Eq. 4)
    Fd(v) = cs_l v + cs_a |v| + cs_n sqrt(|v|) sgn(v)          (nonlinear, asymmetric damper, Eq. 3)
    Ft    = kt (zu - zr)                                       (linear tyre, always in contact)

Equations of motion (Eq. 3 and Eq. 5, the consistent physics; Eq. 6 and 13 carry typos):

    ms zs'' = -Fs - Fd
    mu zu'' =  Fs + Fd - Ft

Eq. 3 as printed has +cs_a |v|: damping cs_l + cs_a in rebound, cs_l - cs_a in compression, the
usual car damper for cs_a > 0. roadstream used -cs_a |v| until 2026-12 (the opposite asymmetry);
such a car is cs_a < 0 now. The force must grow with |v| both ways (checked up to 2 m/s).

A vehicle file may give the spring and the damper as measured curves instead
(``spring_curve``, ``damper_curve``, see :class:`VehicleParams`). Tyre deflection follows from the
accelerations alone: zu - zr = -(ms zs'' + mu zu'') / kt.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from roadstream.kernels import force_law

__all__ = ["VehicleParams", "VehicleParamsError", "accelerations", "derivatives", "linear_natural_frequencies"]


class VehicleParamsError(ValueError):
    """A vehicle parameter is missing, unknown or not physical."""


Curve = tuple[tuple[float, float], ...]
V_CHECK = 2.0  # m/s: beyond any stroke rate a road drives


def damper_monotonic(cs_l: float, cs_a: float, cs_n: float) -> bool:
    """Eq. 3's damper force grows with |v| in both directions for |v| <= V_CHECK (dissipative)."""
    return bool(cs_l - abs(cs_a) + cs_n / (2.0 * math.sqrt(V_CHECK)) >= 0.0)
PARAM_NAMES = ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_n", "cs_a", "kt")
MAX_CURVE_NODES = 256


def _curve(name: str, nodes: Any, *, signed: bool) -> np.ndarray:
    """An (n, 2) float array of curve nodes, checked: finite, x strictly increasing, F non-decreasing."""
    try:
        c = np.asarray(nodes, float)
    except (TypeError, ValueError) as exc:
        raise VehicleParamsError(f"vehicle parameter {name!r}: expected a list of [x, force] pairs: {exc}") from None
    if c.ndim != 2 or c.shape[1] != 2 or not 2 <= c.shape[0] <= MAX_CURVE_NODES:
        raise VehicleParamsError(f"vehicle parameter {name!r}: expected 2-{MAX_CURVE_NODES} [x, force] pairs, "
                                 f"got shape {c.shape}")
    if not np.all(np.isfinite(c)):
        raise VehicleParamsError(f"vehicle parameter {name!r}: not finite: {c.tolist()!r}")
    if not np.all(np.diff(c[:, 0]) > 0):
        raise VehicleParamsError(f"vehicle parameter {name!r}: x must increase strictly, got {c[:, 0].tolist()!r}")
    if not np.all(np.diff(c[:, 1]) >= 0):
        raise VehicleParamsError(f"vehicle parameter {name!r}: force must not decrease, got {c[:, 1].tolist()!r}")
    if not signed and (c[0, 0] <= 0 or c[0, 1] < 0):
        raise VehicleParamsError(f"vehicle parameter {name!r}: velocities must be > 0 and forces >= 0 "
                                 f"(magnitudes), got {c[0].tolist()!r}")
    return c


def damper_table(rebound: Any, compression: Any) -> Curve:
    """The signed damper table of a dyno sheet: force magnitude against stroke-rate magnitude for
    rebound (extension, v > 0) and for compression (v < 0); 0 at 0."""
    r = _curve("damper_curve.rebound", rebound, signed=False)
    c = _curve("damper_curve.compression", compression, signed=False)
    nodes = [(-v, -f) for v, f in c[::-1]] + [(0.0, 0.0)] + [(v, f) for v, f in r]
    return tuple((float(a), float(b)) for a, b in nodes)


def spring_table(nodes: Any) -> Curve:
    """The spring table: force (N, relative to the static load) against stroke (m, from the static
    ride height, extension positive); shifted so that F(0) = 0."""
    c = _curve("spring_curve", nodes, signed=True)
    if not (c[0, 0] < 0 < c[-1, 0]):
        raise VehicleParamsError(f"vehicle parameter 'spring_curve': the strokes must span 0 (the static ride "
                                 f"height), got {c[0, 0]!r} .. {c[-1, 0]!r}")
    f0 = float(np.interp(0.0, c[:, 0], c[:, 1]))
    return tuple((float(a), float(b - f0)) for a, b in c)


@dataclass(frozen=True)
class VehicleParams:
    """Quarter-car parameters. Defaults are Table 2 of the paper, kt = 200 000 N/m.

    ``spring_curve`` and ``damper_curve`` (optional) replace the parametric spring or damper by
    measured curves (signed tables of [stroke, force] and [stroke rate, force]; in a YAML file the
    damper is given as a dyno sheet, ``damper_curve: {rebound: [[v, F], ...], compression: [[v, F], ...]}``
    with magnitudes, and the spring as ``spring_curve: [[d, F], ...]``). The parametric values stay
    for what needs a linear car (natural frequencies); with a curve, ``ks_l`` / ``cs_l`` are best set
    to its slope near 0.

    >>> p = VehicleParams()
    >>> p.ms, p.kt
    (400.0, 200000.0)
    >>> VehicleParams.from_yaml("config/vehicle.yaml").ms
    400.0
    """

    ms: float = 400.0
    mu: float = 70.0
    ks_l: float = 15680.0
    ks_n: float = 1568.0
    cs_l: float = 1780.0
    cs_n: float = 100.0
    cs_a: float = 1000.0
    kt: float = 200000.0
    spring_curve: Curve | None = None
    damper_curve: Curve | None = None

    def __post_init__(self) -> None:
        for name in PARAM_NAMES:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise VehicleParamsError(f"vehicle parameter {name!r}: not a finite number: {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("ms", "mu", "ks_l", "cs_l", "kt"):
            if getattr(self, name) <= 0:
                raise VehicleParamsError(f"vehicle parameter {name!r}: must be > 0, got {getattr(self, name)!r}")
        for name in ("ks_n", "cs_n"):
            if getattr(self, name) < 0:
                raise VehicleParamsError(f"vehicle parameter {name!r}: must be >= 0, got {getattr(self, name)!r}")
        if not damper_monotonic(self.cs_l, self.cs_a, self.cs_n):
            raise VehicleParamsError(f"vehicle parameter 'cs_a': the damper force must grow with the stroke rate in "
                                     f"both directions up to {V_CHECK} m/s (cs_l - |cs_a| + cs_n / (2 sqrt({V_CHECK})) "
                                     f">= 0), got cs_l {self.cs_l!r}, cs_a {self.cs_a!r}, cs_n {self.cs_n!r}")
        for name in ("spring_curve", "damper_curve"):
            value = getattr(self, name)
            if value is not None:
                c = _curve(name, value, signed=True)
                object.__setattr__(self, name, tuple((float(a), float(b)) for a, b in c))

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> "VehicleParams":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise VehicleParamsError(f"vehicle parameters: unknown field(s) {unknown}; known: {sorted(known)}")
        data = dict(data)
        dc = data.get("damper_curve")
        if isinstance(dc, dict):
            extra = sorted(set(dc) - {"rebound", "compression"})
            if extra or not {"rebound", "compression"} <= set(dc):
                raise VehicleParamsError("vehicle parameter 'damper_curve': expected 'rebound' and 'compression' "
                                         f"lists, got keys {sorted(dc)}")
            data["damper_curve"] = damper_table(dc["rebound"], dc["compression"])
        elif dc is not None:
            data["damper_curve"] = tuple(tuple(x) for x in _curve("damper_curve", dc, signed=True))
        if data.get("spring_curve") is not None:
            data["spring_curve"] = spring_table(data["spring_curve"])
        return cls(**data)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "VehicleParams":
        import yaml

        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh) or {}
        if not isinstance(data, dict):
            raise VehicleParamsError(f"vehicle parameters file {str(path)!r}: expected a mapping, "
                                     f"got {type(data).__name__}")
        return cls.from_mapping(data)

    def to_dict(self) -> dict[str, Any]:
        """The vehicle file's mapping (curves as the YAML forms :meth:`from_mapping` reads)."""
        out: dict[str, Any] = {k: getattr(self, k) for k in PARAM_NAMES}
        if self.spring_curve is not None:
            out["spring_curve"] = [list(n) for n in self.spring_curve]
        if self.damper_curve is not None:
            dc = self.damper_curve
            out["damper_curve"] = {"rebound": [[v, f] for v, f in dc if v > 0],
                                   "compression": [[-v, -f] for v, f in reversed(dc) if v < 0]}
        return out

    def scaled(self, **factors: float) -> "VehicleParams":
        """A copy with some parameters multiplied by factors, e.g. ``scaled(ms=1.2, kt=0.9)``; a factor
        on ks_l (cs_l) also scales the spring (damper) curve's forces."""
        changes: dict[str, Any] = {k: getattr(self, k) * v for k, v in factors.items()}
        if self.spring_curve is not None and "ks_l" in factors:
            changes["spring_curve"] = tuple((d, f * factors["ks_l"]) for d, f in self.spring_curve)
        if self.damper_curve is not None and "cs_l" in factors:
            changes["damper_curve"] = tuple((v, f * factors["cs_l"]) for v, f in self.damper_curve)
        return replace(self, **changes)

    @cached_property
    def packed(self) -> np.ndarray:
        """The force law's packed vector (:func:`roadstream.kernels.force_law.pack`); read-only."""
        p = force_law.pack([getattr(self, k) for k in PARAM_NAMES],
                           None if self.spring_curve is None else np.asarray(self.spring_curve),
                           None if self.damper_curve is None else np.asarray(self.damper_curve))
        p.setflags(write=False)
        return p

    def as_array(self) -> np.ndarray:
        """The packed force law as float64 (a writable copy), for compiled kernels: [ms, mu, ks_l, ks_n,
        cs_l, cs_n, cs_a, kt, n_spring, n_damper, curve nodes...] (roadstream.kernels.force_law)."""
        return self.packed.copy()

    def spring(self, d: Any) -> Any:
        """Fs(d), N (elementwise)."""
        return force_law.spring_force_np(self.packed, d)

    def damper(self, v: Any) -> Any:
        """Fd(v), N (elementwise)."""
        return force_law.damper_force_np(self.packed, v)


def accelerations(p: VehicleParams, zs: Any, vs: Any, zu: Any, vu: Any, zr: Any) -> tuple[Any, Any]:
    """(zs'', zu'') for scalars or numpy arrays (elementwise)."""
    return force_law.accelerations_np(p.packed, zs, vs, zu, vu, zr)


def derivatives(p: VehicleParams, x: np.ndarray, zr: Any) -> np.ndarray:
    """d/dt of x = [zs, zs', zu, zu'] (first axis), given the road elevation zr."""
    a_s, a_u = accelerations(p, x[0], x[1], x[2], x[3], zr)
    return np.stack([x[1], a_s, x[3], a_u])


def linear_natural_frequencies(p: VehicleParams) -> tuple[float, float]:
    """Undamped natural frequencies (Hz) of the linearised car: (body, wheel hop)."""
    m = np.diag([p.ms, p.mu])
    k = np.array([[p.ks_l, -p.ks_l], [-p.ks_l, p.ks_l + p.kt]])
    w2 = np.sort(np.linalg.eigvals(np.linalg.solve(m, k)).real)
    return float(np.sqrt(w2[0]) / (2 * np.pi)), float(np.sqrt(w2[1]) / (2 * np.pi))
