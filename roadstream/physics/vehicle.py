"""Nonlinear quarter car (Qian et al. 2024, Eq. 3-5, Table 2).

Symbols (SI units):

    zs, zs'   sprung-mass displacement and velocity        (m, m/s)
    zu, zu'   unsprung-mass displacement and velocity      (m, m/s)
    zr        road elevation under the tyre                (m)
    d = zs - zu, v = zs' - zu'   suspension stroke and stroke rate

Forces:

    Fs(d) = ks_l d + ks_n d^3                                  (nonlinear spring)
    Fd(v) = cs_l v + cs_n sqrt(|v|) sgn(v) - cs_a |v|          (nonlinear, asymmetric damper)
    Ft    = kt (zu - zr)                                       (linear tyre, always in contact)

Equations of motion (Eq. 3 and Eq. 5, the consistent physics; Eq. 6 and 13 carry typos):

    ms zs'' = -Fs - Fd
    mu zu'' =  Fs + Fd - Ft

The damper form is the one common in the road-estimation literature for this parameter
set (a linear term, a square-root term and an asymmetry term). With cs_a < cs_l the damping
rate stays positive in both directions (cs_l - cs_a in extension, cs_l + cs_a in compression).
Tyre deflection follows from the accelerations alone: zu - zr = -(ms zs'' + mu zu'') / kt.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["VehicleParams", "accelerations", "derivatives", "linear_natural_frequencies"]


class VehicleParamsError(ValueError):
    """A vehicle parameter is missing, unknown or not physical."""


@dataclass(frozen=True)
class VehicleParams:
    """Quarter-car parameters. Defaults are Table 2 of the paper, kt = 200 000 N/m.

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

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise VehicleParamsError(f"vehicle parameter {f.name!r}: not a finite number: {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("ms", "mu", "ks_l", "cs_l", "kt"):
            if getattr(self, name) <= 0:
                raise VehicleParamsError(f"vehicle parameter {name!r}: must be > 0, got {getattr(self, name)!r}")
        for name in ("ks_n", "cs_n", "cs_a"):
            if getattr(self, name) < 0:
                raise VehicleParamsError(f"vehicle parameter {name!r}: must be >= 0, got {getattr(self, name)!r}")

    @classmethod
    def from_mapping(cls, data: dict[str, Any]) -> "VehicleParams":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise VehicleParamsError(f"vehicle parameters: unknown field(s) {unknown}; known: {sorted(known)}")
        return cls(**data)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "VehicleParams":
        import yaml

        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh) or {}
        if not isinstance(data, dict):
            raise VehicleParamsError(f"vehicle parameters file {str(path)!r}: expected a mapping, got {type(data).__name__}")
        return cls.from_mapping(data)

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    def scaled(self, **factors: float) -> "VehicleParams":
        """A copy with some parameters multiplied by factors, e.g. ``scaled(ms=1.2, kt=0.9)``."""
        return replace(self, **{k: getattr(self, k) * v for k, v in factors.items()})

    def as_array(self) -> np.ndarray:
        """[ms, mu, ks_l, ks_n, cs_l, cs_n, cs_a, kt] as float64, for compiled kernels."""
        return np.array([self.ms, self.mu, self.ks_l, self.ks_n, self.cs_l, self.cs_n, self.cs_a, self.kt])


def accelerations(p: VehicleParams, zs: Any, vs: Any, zu: Any, vu: Any, zr: Any) -> tuple[Any, Any]:
    """(zs'', zu'') for scalars or numpy arrays (elementwise)."""
    d = zs - zu
    v = vs - vu
    fs = p.ks_l * d + p.ks_n * d**3
    fd = p.cs_l * v + p.cs_n * np.sqrt(np.abs(v)) * np.sign(v) - p.cs_a * np.abs(v)
    ft = p.kt * (zu - zr)
    return (-fs - fd) / p.ms, (fs + fd - ft) / p.mu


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
