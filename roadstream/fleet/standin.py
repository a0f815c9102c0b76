"""STAND-IN for the estimator chain (narx + pasckf + arbiter): the truth road plus an emulated error.

**This stage is temporary.** The fleet demo needs a ``road_estimate`` stream with an
``elevation`` and a ``sigma`` column before the real estimators exist. It takes the
resampler's 100 Hz grid and the synthetic source's ``truth`` port, and writes

    elevation_hat(x) = g(x) * z(x) + e(x)

where ``x`` is the true distance along the road (m), ``z`` the true elevation (m),

    g(x) = 1 + gain_bias + gain_sigma * u_g(x / gain_length_m)   (amplitude gain, wandering)
    e(x) = noise_m * u_e(x / noise_length_m)                      (additive error, m)

and ``u`` is unit-variance white noise on integer knots, linearly interpolated (scaled by
sqrt(3/2) so its mean variance is 1). Knots are drawn from ``seed`` in blocks of 1024, so
the error is a function of distance only: chunked processing equals one pass, and two
vehicles with the same ``seed`` make the same error. ``sigma`` is ``sigma_m`` (default
``noise_m``): the uncertainty the emulated estimator claims. The segment stage propagates
it into ``iri_sigma``; the demo sets it in proportion to each vehicle's error level, as a
real estimator's covariance grows with its error.

Replace it with the arbiter's output once the estimators land: in
``config/fleet_vehicle.yaml`` and ``roadstream/fleet/demo.py`` the ``estimate`` stage is
this plugin; the arbiter will take its place with the same output columns.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage

__all__ = ["TruthStandin", "TruthStandinParams", "standin_error"]

BLOCK = 1024


@dataclass(frozen=True)
class TruthStandinParams:
    noise_m: float = field(default=0.0003, metadata={"unit": "m", "doc": "rms of the additive elevation error "
                                                     "(also written as sigma)", "min": 0.0})
    noise_length_m: float = field(default=0.5, metadata={"unit": "m", "doc": "knot spacing of the additive error",
                                                         "min": 0.01})
    gain_sigma: float = field(default=0.03, metadata={"unit": "1", "doc": "rms of the wandering amplitude gain",
                                                      "min": 0.0, "max": 1.0})
    gain_length_m: float = field(default=25.0, metadata={"unit": "m", "doc": "knot spacing of the gain",
                                                         "min": 0.1})
    gain_bias: float = field(default=0.0, metadata={"unit": "1", "doc": "constant gain offset", "min": -0.9,
                                                    "max": 1.0})
    sigma_m: float = field(default=-1.0, metadata={"unit": "m", "doc": "the sigma the emulated estimator reports; "
                                                   "negative = noise_m"})
    seed: int = field(default=0, metadata={"doc": "seed of the emulated error (not of the road)"})


def _knots(seed: int, stream: int, j0: int, j1: int) -> np.ndarray:
    """Unit white noise on knots j0..j1 (inclusive), the same whatever range is asked for."""
    out = np.empty(j1 - j0 + 1)
    for b in range(j0 // BLOCK, j1 // BLOCK + 1):
        vals = np.random.default_rng([seed & 0xFFFFFFFF, stream, b + (1 << 20)]).standard_normal(BLOCK)
        lo, hi = max(j0, b * BLOCK), min(j1, b * BLOCK + BLOCK - 1)
        out[lo - j0:hi - j0 + 1] = vals[lo - b * BLOCK:hi - b * BLOCK + 1]
    return out


def _field(x: np.ndarray, spacing: float, seed: int, stream: int) -> np.ndarray:
    """Linearly interpolated unit-variance white knots at ``x / spacing`` (NaN where x is NaN)."""
    out = np.full(x.shape, np.nan)
    ok = np.isfinite(x)
    if not np.any(ok):
        return out
    u = x[ok] / spacing
    j = np.floor(u).astype(np.int64)
    j0, j1 = int(j.min()), int(j.max()) + 1
    k = _knots(seed, stream, j0, j1)
    f = u - j
    out[ok] = np.sqrt(1.5) * ((1 - f) * k[j - j0] + f * k[j + 1 - j0])
    return out


def standin_error(p: TruthStandinParams, distance: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """The stand-in's estimate ``g(x) z(x) + e(x)`` at true distances ``distance``."""
    g = 1.0 + p.gain_bias + p.gain_sigma * _field(distance, p.gain_length_m, p.seed, 1)
    e = p.noise_m * _field(distance, p.noise_length_m, p.seed, 0)
    return g * elevation + e


@dataclass(frozen=True)
class _State:
    grid_t: np.ndarray
    grid: dict[str, np.ndarray]
    truth_t: np.ndarray
    truth: dict[str, np.ndarray]


class TruthStandin(Stage):
    """STAND-IN estimator: the truth elevation plus an emulated error, on the resampler's grid.

    Inputs ``in`` (``road_estimate`` from the resampler) and ``truth`` (the synthetic
    source's truth port). Output ``out`` (``road_estimate``): the grid's columns plus
    ``elevation`` and ``sigma`` (m). Rows wait until the truth at their time has arrived.
    Temporary: the arbiter's output replaces it (see the module docstring).

    >>> t = np.arange(5) * 10_000_000
    >>> s = TruthStandin({"noise_m": 0.0, "gain_sigma": 0.0})
    >>> out = s.process({"in": Batch(t, {"distance": np.arange(5.0)}),
    ...                  "truth": Batch(t, {"elevation": np.full(5, 0.01), "distance": np.arange(5.0)})})["out"]
    >>> out["elevation"].tolist(), out["sigma"].tolist()
    ([0.01, 0.01, 0.01, 0.01, 0.01], [0.0, 0.0, 0.0, 0.0, 0.0])
    """

    Params = TruthStandinParams
    inputs = {"in": "road_estimate", "truth": "truth"}
    outputs = {"out": "road_estimate"}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.scenarios import get_scenario, simulate

        d = simulate(get_scenario("P2"), seed=5, duration_s=4.0)
        grid = Batch(d.t_ns[1:], {"distance": d.truth["distance"][1:] * 1.001, "speed": d.truth["speed"][1:]})
        return {"in": grid, "truth": Batch(d.t_ns, {"elevation": d.truth["elevation"],
                                                    "distance": d.truth["distance"]})}

    def _init(self, state: _State | None) -> None:
        if state is None:
            self.grid_t = np.zeros(0, np.int64)
            self.grid: dict[str, np.ndarray] = {}
            self.truth_t = np.zeros(0, np.int64)
            self.truth = {"elevation": np.zeros(0), "distance": np.zeros(0)}
        else:
            self.grid_t = state.grid_t.copy()
            self.grid = {k: v.copy() for k, v in state.grid.items()}
            self.truth_t = state.truth_t.copy()
            self.truth = {k: v.copy() for k, v in state.truth.items()}

    def _snapshot(self) -> _State:
        return _State(self.grid_t.copy(), {k: v.copy() for k, v in self.grid.items()}, self.truth_t.copy(),
                      {k: v.copy() for k, v in self.truth.items()})

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        g = inputs.get("in")
        if g is not None and len(g):
            if not self.grid:
                self.grid = {c: np.zeros(0) for c in g.columns}
            self.grid_t = np.concatenate([self.grid_t, g.t_ns])
            self.grid = {c: np.concatenate([self.grid[c], np.asarray(g[c], float)]) for c in self.grid}
        tr = inputs.get("truth")
        if tr is not None and len(tr):
            self.truth_t = np.concatenate([self.truth_t, tr.t_ns])
            self.truth = {c: np.concatenate([self.truth[c], np.asarray(tr[c], float)]) for c in self.truth}
        return self._emit(final=False)

    def _flush(self) -> dict[str, Batch]:
        return self._emit(final=True)

    def _emit(self, final: bool) -> dict[str, Batch]:
        if self.grid_t.size == 0:
            return {}
        last_truth = int(self.truth_t[-1]) if self.truth_t.size else -1
        n = self.grid_t.size if final else int(np.searchsorted(self.grid_t, last_truth, side="right"))
        if n == 0:
            return {}
        t = self.grid_t[:n]
        idx = np.minimum(np.searchsorted(self.truth_t, t), max(self.truth_t.size - 1, 0))
        hit = (self.truth_t[idx] == t) if self.truth_t.size else np.zeros(n, bool)
        z = np.where(hit, self.truth["elevation"][idx] if self.truth_t.size else np.nan, np.nan)
        x = np.where(hit, self.truth["distance"][idx] if self.truth_t.size else np.nan, np.nan)
        cols = {c: a[:n] for c, a in self.grid.items()}
        cols["elevation"] = standin_error(self.params, x, z)
        sigma = self.params.sigma_m if self.params.sigma_m >= 0 else self.params.noise_m
        cols["sigma"] = np.where(hit, sigma, np.nan)
        out = Batch(t, cols)
        self.grid_t = self.grid_t[n:]
        self.grid = {c: a[n:] for c, a in self.grid.items()}
        keep = self.truth_t > int(t[-1])
        self.truth_t = self.truth_t[keep]
        self.truth = {c: a[keep] for c, a in self.truth.items()}
        return {"out": out}
