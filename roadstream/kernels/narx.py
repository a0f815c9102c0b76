"""NARX road estimator (Qian et al. 2024, Sect. 3): torch-free, streaming, closed-loop inference.

The network (one hidden layer, 15 logsig units, linear output) maps the two suspension
accelerations and its own delayed output to the band-limited road elevation:

    x_k = [a_s(k), a_s(k-1), a_s(k-2), a_u(k), a_u(k-1), a_u(k-2), y(k-1), y(k-2)]   (normalised)
    h_k = logsig(W1 x_k + b1),   logsig(z) = 1 / (1 + exp(-z))
    y_k = W2 . h_k + b2                                                         (closed loop)

Symbols:

    a_s, a_u   sprung / unsprung mass acceleration, m/s^2, 100 Hz
    y          the estimate: the road elevation, high-passed in TIME by a 2nd-order
               Butterworth at ``model.hp_hz`` (0.05 Hz), and ``model.delay_samples`` (1)
               samples old: y_k estimates zr_hp(t_k - delay_samples * dt)
    mean, std  the normalisation, stored in the model file: x_n = (x - mean) / std, the
               same scale for every delay of one signal (so the fed-back y is consistent)

Why these choices (docs/narx.md): acceleration delays 0:2 (8 inputs) because with 1:2 the
net cannot see the current sample; the target is band-limited in time because content with
wavelengths above ~30-50 m is not in the accelerations; a 2nd-order high-pass of zr is
exactly a 2nd-order recursion of the accelerations (zr = zu + (ms a_s + mu a_u) / kt), which
is the structure of this NARX, and it is the same at any speed; one sample of delay absorbs
the ~10 ms group delay of the sensors' 40 Hz anti-alias filter.

The kernel is a pure function: ``narx_run(model, state, a_s, a_u) -> (state, y)``; the state
is the delay lines, so processing in chunks equals one pass, to the bit. Non-finite
accelerations are read as 0 and inputs are clipped to +-``INPUT_CLIP`` m/s^2; the output is
a bounded (logsig) function, so no NaN or inf ever leaves the kernel.

>>> m = load_model()
>>> s = narx_init_state(m)
>>> s, y = narx_run(m, s, np.zeros(10), np.zeros(10))
>>> y.shape, s.n
((10,), 10)
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numba as nb
import numpy as np

__all__ = [
    "NarxModel",
    "NarxState",
    "NarxError",
    "INPUT_CLIP",
    "load_model",
    "narx_init_state",
    "narx_run",
    "narx_run_numpy",
    "aligned_estimate",
    "car_inputs",
]

INPUT_CLIP = 100.0  # m/s^2; beyond any suspension accelerometer's range
N_ACC_DELAYS = 3  # delays 0:2 on each acceleration
DEFAULT_MODEL = "narx_v3.json"  # population training through car_inputs; narx_v1.json: the paper's 30 km/h only


class NarxError(ValueError):
    """A NARX model file or input is malformed."""


@dataclass(frozen=True)
class NarxModel:
    """Weights, normalisation and metadata of a NARX (or, with n_feedback = 0, a static BP net).

    W1 (hidden, inputs), b1 (hidden), W2 (hidden), b2: the net in normalised units.
    acc_mean / acc_std: normalisation of [a_s, a_u]; out_mean / out_std: of y (m).
    residual_std_m: rms closed-loop error on the validation blocks (m, in the training band),
    the NARX variance used by the arbiter's fusion mode.
    """

    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: float
    acc_mean: np.ndarray
    acc_std: np.ndarray
    out_mean: float
    out_std: float
    n_feedback: int = 2
    delay_samples: int = 1
    hp_hz: float = 0.05
    dt: float = 0.01
    residual_std_m: float = math.nan
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n_in = 2 * N_ACC_DELAYS + self.n_feedback
        W1 = np.ascontiguousarray(self.W1, dtype=np.float64)
        if W1.ndim != 2 or W1.shape[1] != n_in:
            raise NarxError(f"NARX model: W1 must be (hidden, {n_in}), got {W1.shape}")
        h = W1.shape[0]
        for name, arr, shape in (("b1", self.b1, (h,)), ("W2", self.W2, (h,)), ("acc_mean", self.acc_mean, (2,)),
                                 ("acc_std", self.acc_std, (2,))):
            if np.shape(arr) != shape:
                raise NarxError(f"NARX model: {name} must have shape {shape}, got {np.shape(arr)}")
        if not (np.all(np.asarray(self.acc_std) > 0) and self.out_std > 0):
            raise NarxError("NARX model: normalisation std must be > 0")
        object.__setattr__(self, "W1", W1)
        for name in ("b1", "W2", "acc_mean", "acc_std"):
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))

    @property
    def n_hidden(self) -> int:
        return int(self.W1.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.W1.shape[1])

    def theta(self) -> np.ndarray:
        """All weights as one vector [W1 (row-major), b1, W2, b2] (the training parameter order)."""
        return np.concatenate([self.W1.ravel(), self.b1, self.W2, [self.b2]])

    def with_theta(self, theta: np.ndarray, **changes: Any) -> "NarxModel":
        h, n = self.W1.shape
        t = np.asarray(theta, float)
        kw: dict[str, Any] = dict(self.__dict__)
        kw.update(W1=t[: h * n].reshape(h, n), b1=t[h * n: h * n + h], W2=t[h * n + h: h * n + 2 * h],
                  b2=float(t[-1]))
        kw.update(changes)
        return NarxModel(**kw)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": "roadstream.narx/1",
            "n_feedback": self.n_feedback,
            "delay_samples": self.delay_samples,
            "hp_hz": self.hp_hz,
            "dt": self.dt,
            "inputs": ["a_s(k)", "a_s(k-1)", "a_s(k-2)", "a_u(k)", "a_u(k-1)", "a_u(k-2)",
                       "y(k-1)", "y(k-2)"][: self.n_inputs],
            "activation": "logsig",
            "W1": self.W1.tolist(), "b1": self.b1.tolist(), "W2": self.W2.tolist(), "b2": self.b2,
            "acc_mean": self.acc_mean.tolist(), "acc_std": self.acc_std.tolist(),
            "out_mean": self.out_mean, "out_std": self.out_std,
            "residual_std_m": self.residual_std_m,
            "metadata": self.metadata,
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "NarxModel":
        if d.get("format") != "roadstream.narx/1":
            raise NarxError(f"NARX model: format {d.get('format')!r}, expected 'roadstream.narx/1'")
        return cls(W1=np.array(d["W1"]), b1=np.array(d["b1"]), W2=np.array(d["W2"]), b2=float(d["b2"]),
                   acc_mean=np.array(d["acc_mean"]), acc_std=np.array(d["acc_std"]),
                   out_mean=float(d["out_mean"]), out_std=float(d["out_std"]), n_feedback=int(d["n_feedback"]),
                   delay_samples=int(d["delay_samples"]), hp_hz=float(d["hp_hz"]), dt=float(d["dt"]),
                   residual_std_m=float(d.get("residual_std_m", math.nan)), metadata=dict(d.get("metadata", {})))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_json(), indent=1) + "\n")


def load_model(path: str | Path | None = None) -> NarxModel:
    """Load a model file; default: the shipped ``roadstream/models/narx_v2.json``."""
    if path is None:
        text = (resources.files("roadstream") / "models" / DEFAULT_MODEL).read_text()
    else:
        text = Path(path).read_text()
    return NarxModel.from_json(json.loads(text))


@dataclass(frozen=True)
class NarxState:
    """Delay lines: acc[c, j] = channel c (0 a_s, 1 a_u) at k-1-j (m/s^2); y[j] = y(k-1-j) (m); n samples seen."""

    acc: np.ndarray  # (2, 2)
    y: np.ndarray  # (n_feedback,)
    n: int = 0


def narx_init_state(model: NarxModel) -> NarxState:
    """Zero delay lines (the car at rest on a level road)."""
    return NarxState(np.zeros((2, N_ACC_DELAYS - 1)), np.zeros(model.n_feedback), 0)


def _check(model: NarxModel, state: NarxState, a_s: np.ndarray, a_u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.ascontiguousarray(a_s, dtype=np.float64)
    u = np.ascontiguousarray(a_u, dtype=np.float64)
    if a.ndim != 1 or a.shape != u.shape:
        raise NarxError(f"NARX: acc_sprung and acc_unsprung must be 1-D of equal length, got {a.shape} and {u.shape}")
    if state.acc.shape != (2, N_ACC_DELAYS - 1) or state.y.shape != (model.n_feedback,):
        raise NarxError(f"NARX: state shapes acc {state.acc.shape}, y {state.y.shape} do not fit the model "
                        f"(expected (2, {N_ACC_DELAYS - 1}), ({model.n_feedback},))")
    return a, u


@nb.njit(cache=True, nogil=True, fastmath=False)
def _run_nb(W1, b1, W2, b2, acc_mean, acc_std, out_mean, out_std, acc_hist, y_hist, a_s, a_u):  # pragma: no cover
    n_h, n_in = W1.shape
    n_fb = y_hist.shape[0]
    N = a_s.shape[0]
    out = np.empty(N)
    x = np.empty(n_in)
    s0, s1, s2 = acc_hist[0, 0], acc_hist[0, 1], 0.0
    u0, u1, u2 = acc_hist[1, 0], acc_hist[1, 1], 0.0
    y1 = y_hist[0] if n_fb > 0 else 0.0
    y2 = y_hist[1] if n_fb > 1 else 0.0
    inv_s = 1.0 / acc_std[0]
    inv_u = 1.0 / acc_std[1]
    inv_y = 1.0 / out_std
    for k in range(N):
        a = a_s[k]
        if not (a == a) or a > 1e300 or a < -1e300:
            a = 0.0
        a = min(max(a, -100.0), 100.0)
        b = a_u[k]
        if not (b == b) or b > 1e300 or b < -1e300:
            b = 0.0
        b = min(max(b, -100.0), 100.0)
        s2, s1, s0 = s1, s0, a
        u2, u1, u0 = u1, u0, b
        x[0] = (s0 - acc_mean[0]) * inv_s
        x[1] = (s1 - acc_mean[0]) * inv_s
        x[2] = (s2 - acc_mean[0]) * inv_s
        x[3] = (u0 - acc_mean[1]) * inv_u
        x[4] = (u1 - acc_mean[1]) * inv_u
        x[5] = (u2 - acc_mean[1]) * inv_u
        if n_fb > 0:
            x[6] = (y1 - out_mean) * inv_y
        if n_fb > 1:
            x[7] = (y2 - out_mean) * inv_y
        acc = b2
        for i in range(n_h):
            z = b1[i]
            for j in range(n_in):
                z += W1[i, j] * x[j]
            acc += W2[i] / (1.0 + math.exp(-z))  # logsig
        y = acc * out_std + out_mean
        out[k] = y
        y2 = y1
        y1 = y
    new_acc = np.empty((2, 2))
    new_acc[0, 0], new_acc[0, 1] = s0, s1
    new_acc[1, 0], new_acc[1, 1] = u0, u1
    new_y = np.empty(n_fb)
    if n_fb > 0:
        new_y[0] = y1
    if n_fb > 1:
        new_y[1] = y2
    return out, new_acc, new_y


def narx_run(model: NarxModel, state: NarxState, acc_sprung: np.ndarray,
             acc_unsprung: np.ndarray) -> tuple[NarxState, np.ndarray]:
    """Closed-loop NARX over a chunk (compiled). Returns (new state, y) with y[k] ~ zr_hp(t_k - delay)."""
    a, u = _check(model, state, acc_sprung, acc_unsprung)
    if a.size == 0:
        return state, np.empty(0)
    out, acc, y = _run_nb(model.W1, model.b1, model.W2, model.b2, model.acc_mean, model.acc_std, model.out_mean,
                          model.out_std, np.ascontiguousarray(state.acc, dtype=np.float64),
                          np.ascontiguousarray(state.y, dtype=np.float64), a, u)
    return NarxState(acc, y, state.n + a.size), out


def narx_run_numpy(model: NarxModel, state: NarxState, acc_sprung: np.ndarray,
                   acc_unsprung: np.ndarray) -> tuple[NarxState, np.ndarray]:
    """Plain numpy reference of :func:`narx_run` (same arithmetic, one sample at a time)."""
    a, u = _check(model, state, acc_sprung, acc_unsprung)
    a = np.clip(np.where(np.isfinite(a), a, 0.0), -INPUT_CLIP, INPUT_CLIP)
    u = np.clip(np.where(np.isfinite(u), u, 0.0), -INPUT_CLIP, INPUT_CLIP)
    hs = [float(v) for v in state.acc[0]]
    hu = [float(v) for v in state.acc[1]]
    yh = [float(v) for v in state.y]
    out = np.empty(a.size)
    for k in range(a.size):
        hs = [float(a[k])] + hs
        hu = [float(u[k])] + hu
        x = [(v - model.acc_mean[0]) / model.acc_std[0] for v in hs[:3]]
        x += [(v - model.acc_mean[1]) / model.acc_std[1] for v in hu[:3]]
        x += [(v - model.out_mean) / model.out_std for v in yh]
        acc = model.b2
        for i in range(model.n_hidden):  # same summation order as the compiled kernel
            z = float(model.b1[i])
            for j in range(model.n_inputs):
                z += float(model.W1[i, j]) * x[j]
            acc += float(model.W2[i]) / (1.0 + math.exp(-z))
        y = acc * model.out_std + model.out_mean
        out[k] = y
        hs, hu = hs[:2], hu[:2]
        yh = ([y] + yh)[: model.n_feedback]
    return NarxState(np.array([hs, hu]), np.array(yh), state.n + a.size), out


def car_inputs(acc_sprung: np.ndarray, acc_unsprung: np.ndarray, car: tuple[float, float],
               reference: tuple[float, float]) -> np.ndarray:
    """The sprung acceleration the reference car would have felt under the same tyre force.

    ``car`` and ``reference``: (ms/mu, kt/mu) of the car driven and of the car the net was
    trained for. Eq. 5 gives the road exactly from the accelerations, whatever the suspension:

        zr = zu + (a_u + r a_s) / W^2,    r = ms/mu, W^2 = kt/mu,  zu'' = a_u

    so feeding the net a_u and a_s' = ((W0^2 / W^2)(a_u + r a_s) - a_u) / r0 makes the reference
    car's relation give this car's road: the net never sees which suspension produced the
    accelerations (a net trained on a population of cars with this input learns that relation,
    not one car's dynamics). The identity for car == reference.
    """
    r, w2 = car
    r0, w20 = reference
    a_s = np.asarray(acc_sprung, float)
    a_u = np.asarray(acc_unsprung, float)
    if r == r0 and w2 == w20:
        return a_s
    return ((w20 / w2) * (a_u + r * a_s) - a_u) / r0


def aligned_estimate(model: NarxModel, y: np.ndarray) -> np.ndarray:
    """Offline: shift y back by the model's delay, so sample k estimates the road at t_k (last value held)."""
    d = model.delay_samples
    y = np.asarray(y, float)
    if d <= 0 or y.size == 0:
        return y.copy()
    return np.concatenate([y[d:], np.full(min(d, y.size), y[-1])])[: y.size]
