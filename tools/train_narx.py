#!/usr/bin/env python
"""Train the NARX road estimator and the BP baseline with Levenberg-Marquardt; write the model files.

    .venv/bin/python tools/train_narx.py                 # writes roadstream/models/narx_v1.json, bp_v1.json
    .venv/bin/python tools/train_narx.py --quick --out /tmp/m   # a small smoke run

Data (the truth simulation, roadstream.scenarios): for each class A-E and each sensor noise
(paper 0.001, realistic 0.03 m/s^2) one drive at 30 km/h of 5000 samples (50 s at 100 Hz):
the paper's "5000 sets" read as 5000 input/target sample sets per drive. Each drive is split
in time blocks 70/15/15 (train / validation / test), so no validation sample is a neighbour
of a training sample. Seeds 1000 + i, never used by the evaluation (which uses seed 7). The validation set also
holds one longer drive per class (4/3 x the samples, paper noise, seeds 1500 + j), run
closed-loop as a whole, so early stopping sees a loop that goes unstable after a while.

Target: the road elevation high-passed in time (2nd-order Butterworth, 0.05 Hz, causal),
one sample late (the sensors' anti-alias filter delays the accelerations by ~10 ms).

Training (docs/narx.md):
  1. series-parallel (open loop, teacher forcing: the true delayed target is fed back), plain
     MSE, from a seeded random initialisation: the paper's training. Reported, and shown to
     be poor closed-loop.
  2. parallel (closed loop): the net's own output is fed back; Jacobian by forward
     sensitivity through the loop; the residual is the closed-loop error band-passed
     zero-phase in time (0.25-25 Hz, the in-band part that M2 judges), per drive normalised
     by its in-band target rms (each class weighs the same), plus ANCHOR (0.01) x the
     full-band error, which pins the loop's low-frequency gain (no slow drift). Started from the better (in
     validation loss) of: the stage-1 net, and a net holding the best linear closed-loop
     recursion in the linear region of its logsig units (physics-informed start).
LM after MATLAB trainlm: mu = 1e-3, x0.1 on success, x10 on failure, stop at mu > 1e10,
early stop after 6 consecutive epochs without a new best validation loss (best weights kept).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numba as nb
import numpy as np
from scipy import signal

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from roadstream.analysis.metrics import m2_inband  # noqa: E402
from roadstream.kernels.narx import (  # noqa: E402
    NarxModel,
    NarxState,
    aligned_estimate,
    car_inputs,
    narx_init_state,
    narx_run,
)
from roadstream.physics.vehicle import VehicleParams  # noqa: E402
from roadstream.scenarios import custom_scenario, get_scenario, simulate  # noqa: E402
from tools.population.cars import TRAINING_SEEDS, car_params  # noqa: E402

NOMINAL_CAR = VehicleParams()
REFERENCE = (NOMINAL_CAR.ms / NOMINAL_CAR.mu, NOMINAL_CAR.kt / NOMINAL_CAR.mu)  # (ms/mu, kt/mu) of car_inputs

FS = 100.0
HP_HZ = 0.05
DELAY = 1
BAND_HZ = (0.25, 25.0)
ANCHOR = 0.01  # weight of the full-band error beside the in-band one (closed-loop and BP loss)
WARMUP = 100  # samples excluded from the loss at each block start
SPLIT = (0.70, 0.15, 0.15)
N_HIDDEN = 15


# --------------------------------------------------------------------------- data

@dataclass
class Block:
    acc: np.ndarray  # (N, 2) raw accelerations a_s, a_u
    y: np.ndarray  # (N,) target (m)
    weight: float  # 1 / in-band rms of the drive's target
    road_class: str
    noise: float


def target_of(elevation: np.ndarray) -> np.ndarray:
    """zr high-passed in time (2nd-order Butterworth, causal, started in steady state), DELAY samples late."""
    b, a = signal.butter(2, HP_HZ, "high", fs=FS)
    zi = signal.lfilter_zi(b, a) * elevation[0]
    y, _ = signal.lfilter(b, a, elevation, zi=zi)
    return np.concatenate([np.zeros(DELAY), y[: y.size - DELAY]])


def band_sos() -> np.ndarray:
    return signal.butter(4, BAND_HZ, "bandpass", fs=FS, output="sos")


def _add_drive(sets: dict[str, list[Block]], h: Any, sos: np.ndarray, acc: np.ndarray, y: np.ndarray, cls: str,
               noise: float, split: bool = True) -> None:
    h.update(acc.tobytes())
    h.update(y.tobytes())
    w = 1.0 / float(np.std(signal.sosfiltfilt(sos, y)))
    if not split:
        sets["val"].append(Block(acc, y, w, cls, noise))
        return
    n = acc.shape[0]
    cuts = np.round(np.cumsum([0, *SPLIT]) * n).astype(int)
    for name, lo, hi in zip(("train", "val", "test"), cuts[:-1], cuts[1:], strict=True):
        sets[name].append(Block(acc[lo:hi], y[lo:hi], w, cls, noise))


def _population_drive(seed: int, cls: str, kmh: float, noise: float, n: int, rng: np.random.Generator,
                      id_error: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """One drive of population car ``seed`` (roadstream's simulator), its a_s fed through car_inputs with
    the car's (ms/mu, kt/mu) off by the identification's typical error (lognormal sigmas ``id_error``)."""
    truth = VehicleParams(**car_params(seed))
    sc = custom_scenario(f"{cls}:{n / FS * kmh / 3.6 + 20:.0f}", speed_kmh=kmh, noise_sigma=noise)
    d = simulate(sc, seed=seed, duration_s=n / FS, truth_vehicle=truth)
    r = truth.ms / truth.mu * math.exp(rng.normal(0, id_error[0]))
    w2 = truth.kt / truth.mu * math.exp(rng.normal(0, id_error[1]))
    a_s = car_inputs(d.suspension["acc_sprung"], d.suspension["acc_unsprung"], (r, w2), REFERENCE)
    acc = np.column_stack([a_s, d.suspension["acc_unsprung"]])[:n]
    return acc, target_of(d.truth["elevation"])[:n]


def make_dataset(n_samples: int, classes: str, noises: tuple[float, ...], seed0: int,
                 speeds: tuple[float, ...] = (30.0,), population: int = 0,
                 id_error: tuple[float, float] = (0.06, 0.03)) -> tuple[dict[str, list[Block]], str]:
    """The drives. ``population`` = 0: the nominal car (the paper's protocol), every class x noise x
    speed. ``population`` = K > 0: K drives, each of its own population car (tools/population/cars.py,
    training seeds seed0 + i), class cycling through ``classes``, speed uniform over [min, max] of
    ``speeds``, noise uniform over [min, max] of ``noises``; inputs through car_inputs."""
    sets: dict[str, list[Block]] = {"train": [], "val": [], "test": []}
    h = hashlib.sha256()
    sos = band_sos()
    if population:
        rng = np.random.default_rng(seed0)
        for i in range(population):
            seed = seed0 + i
            assert seed in TRAINING_SEEDS
            cls = classes[i % len(classes)]
            kmh = float(rng.uniform(min(speeds), max(speeds)))
            noise = float(rng.uniform(min(noises), max(noises)))
            acc, y = _population_drive(seed, cls, kmh, noise, n_samples, rng, id_error)
            _add_drive(sets, h, sos, acc, y, cls, noise)
        for j, cls in enumerate(classes):  # per class one longer validation drive, run closed loop whole
            n_long = 4 * n_samples // 3
            acc, y = _population_drive(seed0 + 500 + j, cls, float(rng.uniform(min(speeds), max(speeds))),
                                       min(noises), n_long, rng, id_error)
            _add_drive(sets, h, sos, acc, y, cls, min(noises), split=False)
        return sets, h.hexdigest()
    i = 0
    for cls, kmh in [(c, v) for c in classes for v in speeds]:
        for noise in noises:
            sc = custom_scenario(f"{cls}:{n_samples / FS * kmh / 3.6 + 20:.0f}", speed_kmh=kmh, noise_sigma=noise)
            d = simulate(sc, seed=seed0 + i, duration_s=n_samples / FS)
            i += 1
            acc = np.column_stack([d.suspension["acc_sprung"], d.suspension["acc_unsprung"]])[:n_samples]
            _add_drive(sets, h, sos, acc, target_of(d.truth["elevation"])[:n_samples], cls, noise)
    # plus, per class, one longer validation drive (60 s, paper noise, own seed) run closed-loop as a
    # whole: 7.5 s blocks alone do not reveal a loop that goes unstable after a minute
    for j, cls in enumerate(classes):
        n_long = 4 * n_samples // 3
        sc = custom_scenario(f"{cls}:{n_long / FS * 30 / 3.6 + 20:.0f}", speed_kmh=30.0, noise_sigma=noises[0])
        d = simulate(sc, seed=seed0 + 500 + j, duration_s=n_long / FS)
        acc = np.column_stack([d.suspension["acc_sprung"], d.suspension["acc_unsprung"]])[:n_long]
        _add_drive(sets, h, sos, acc, target_of(d.truth["elevation"])[:n_long], cls, noises[0], split=False)
    return sets, h.hexdigest()


# --------------------------------------------------------------------------- net + Jacobians

@nb.njit(cache=True)
def _forward_jac(theta, n_h, acc_n, y_true_n, closed, want_jac):  # pragma: no cover
    """Run the net over one block (normalised units). closed: feed back own output (parallel)
    else the true target (series-parallel). Returns y_n (N,) and dy_n/dtheta (N, P)."""
    n_in = 8
    N = acc_n.shape[0]
    P = theta.shape[0]
    W1 = theta[: n_h * n_in].reshape(n_h, n_in)
    b1 = theta[n_h * n_in: n_h * n_in + n_h]
    W2 = theta[n_h * n_in + n_h: n_h * n_in + 2 * n_h]
    b2 = theta[-1]
    out = np.empty(N)
    J = np.zeros((N, P)) if want_jac else np.zeros((1, P))
    S1 = np.zeros(P)
    S2 = np.zeros(P)
    x = np.zeros(n_in)
    h = np.empty(n_h)
    y1 = 0.0
    y2 = 0.0
    for k in range(N):
        if closed and k < 2:  # the loop starts from the data's delay states (as MATLAB's closeloop)
            out[k] = y_true_n[k]
            y2 = y1
            y1 = y_true_n[k]
            continue
        for c in range(2):
            for j in range(3):
                x[3 * c + j] = acc_n[k - j, c] if k - j >= 0 else 0.0
        x[6] = y1
        x[7] = y2
        y = b2
        for i in range(n_h):
            z = b1[i]
            for j in range(n_in):
                z += W1[i, j] * x[j]
            h[i] = 1.0 / (1.0 + math.exp(-z))
            y += W2[i] * h[i]
        out[k] = y
        if want_jac:
            row = J[k]
            g1 = 0.0
            g2 = 0.0
            for i in range(n_h):
                d = W2[i] * h[i] * (1.0 - h[i])
                for j in range(n_in):
                    row[i * n_in + j] = d * x[j]
                row[n_h * n_in + i] = d
                row[n_h * n_in + n_h + i] = h[i]
                g1 += d * W1[i, 6]
                g2 += d * W1[i, 7]
            row[P - 1] = 1.0
            if closed:
                for p in range(P):
                    row[p] += g1 * S1[p] + g2 * S2[p]
                S2[:] = S1
                S1[:] = row
        if closed:
            y2 = y1
            y1 = y
        else:
            y2 = y_true_n[k - 2] if k >= 2 else 0.0
            y1 = y_true_n[k - 1] if k >= 1 else 0.0
    return out, J


@nb.njit(cache=True)
def _forward_jac_static(theta, n_h, acc_n, want_jac):  # pragma: no cover
    """The BP net (6 inputs, no feedback)."""
    n_in = 6
    N = acc_n.shape[0]
    P = theta.shape[0]
    W1 = theta[: n_h * n_in].reshape(n_h, n_in)
    b1 = theta[n_h * n_in: n_h * n_in + n_h]
    W2 = theta[n_h * n_in + n_h: n_h * n_in + 2 * n_h]
    b2 = theta[-1]
    out = np.empty(N)
    J = np.zeros((N, P)) if want_jac else np.zeros((1, P))
    x = np.zeros(n_in)
    for k in range(N):
        for c in range(2):
            for j in range(3):
                x[3 * c + j] = acc_n[k - j, c] if k - j >= 0 else 0.0
        y = b2
        for i in range(n_h):
            z = b1[i]
            for j in range(n_in):
                z += W1[i, j] * x[j]
            hi = 1.0 / (1.0 + math.exp(-z))
            y += W2[i] * hi
            if want_jac:
                d = W2[i] * hi * (1.0 - hi)
                for j in range(n_in):
                    J[k, i * n_in + j] = d * x[j]
                J[k, n_h * n_in + i] = d
                J[k, n_h * n_in + n_h + i] = hi
        if want_jac:
            J[k, P - 1] = 1.0
        out[k] = y
    return out, J


@dataclass
class Norm:
    acc_mean: np.ndarray
    acc_std: np.ndarray
    out_mean: float
    out_std: float


def fit_norm(blocks: list[Block]) -> Norm:
    acc = np.vstack([b.acc for b in blocks])
    y = np.concatenate([b.y for b in blocks])
    return Norm(acc.mean(axis=0), acc.std(axis=0), float(y.mean()), float(y.std()))


class Problem:
    """Residuals and Jacobians of one training mode over a list of blocks."""

    def __init__(self, blocks: list[Block], norm: Norm, mode: str, n_h: int = N_HIDDEN, anchor: float = 0.0):
        self.blocks, self.norm, self.mode, self.n_h, self.anchor = blocks, norm, mode, n_h, anchor
        self.acc_n = [np.ascontiguousarray((b.acc - norm.acc_mean) / norm.acc_std) for b in blocks]
        self.y_n = [(b.y - norm.out_mean) / norm.out_std for b in blocks]
        self.sos = band_sos()

    def run(self, theta: np.ndarray, want_jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
        rs: list[np.ndarray] = []
        Js: list[np.ndarray] = []
        for b, a, yn in zip(self.blocks, self.acc_n, self.y_n, strict=True):
            if self.mode == "static":
                out, J = _forward_jac_static(theta, self.n_h, a, want_jac)
            else:
                out, J = _forward_jac(theta, self.n_h, a, yn, self.mode == "closed", want_jac)
            e = out - yn
            # each drive weighs the same: residual in units of its in-band target rms
            w = b.weight * self.norm.out_std
            if self.mode in ("closed", "static"):
                if self.anchor > 0:  # a little of the full-band error pins the loop's low-frequency gain
                    rs.append(self.anchor * w * e[WARMUP:])
                    if want_jac:
                        Js.append(self.anchor * w * J[WARMUP:])
                e = signal.sosfiltfilt(self.sos, e)
                if want_jac:
                    J = signal.sosfiltfilt(self.sos, J, axis=0)
            rs.append(w * e[WARMUP:])
            if want_jac:
                Js.append(w * J[WARMUP:])
        r = np.concatenate(rs)
        return r, (np.vstack(Js) if want_jac else None)

    def loss(self, theta: np.ndarray) -> float:
        r, _ = self.run(theta, False)
        v = float(np.mean(r * r))
        return v if math.isfinite(v) else math.inf


# --------------------------------------------------------------------------- Levenberg-Marquardt

def levenberg_marquardt(theta: np.ndarray, train: Problem, val: Problem, max_epochs: int, max_fail: int = 6,
                        mu: float = 1e-3, mu_dec: float = 0.1, mu_inc: float = 10.0, mu_max: float = 1e10,
                        log: Callable[[str], None] = print, tag: str = "") -> tuple[np.ndarray, list[dict]]:
    """trainlm: (J^T J + mu I) dx = -J^T e; accept if the loss falls (mu *= mu_dec), else mu *= mu_inc."""
    theta = theta.copy()
    r, J = train.run(theta, True)
    assert J is not None
    loss = float(np.mean(r * r))
    best_val, best_theta, fails = val.loss(theta), theta.copy(), 0
    history = [{"epoch": 0, "train": loss, "val": best_val, "mu": mu}]
    log(f"{tag} epoch 0: train {loss:.5g} val {best_val:.5g}")
    for epoch in range(1, max_epochs + 1):
        JtJ = J.T @ J
        g = J.T @ r
        accepted = False
        while mu <= mu_max:
            try:
                dx = np.linalg.solve(JtJ + mu * np.eye(JtJ.shape[0]), -g)
            except np.linalg.LinAlgError:
                mu *= mu_inc
                continue
            cand = theta + dx
            new_loss = train.loss(cand)
            if new_loss < loss:
                theta, loss, accepted = cand, new_loss, True
                mu *= mu_dec
                break
            mu *= mu_inc
        if not accepted:
            log(f"{tag} epoch {epoch}: mu > mu_max, stop")
            break
        v = val.loss(theta)
        history.append({"epoch": epoch, "train": loss, "val": v, "mu": mu})
        if v < best_val:
            best_val, best_theta, fails = v, theta.copy(), 0
        else:
            fails += 1
        if epoch % 5 == 0 or fails == max_fail:
            log(f"{tag} epoch {epoch}: train {loss:.5g} val {v:.5g} (best {best_val:.5g}) mu {mu:.1e} fails {fails}")
        if fails >= max_fail:
            log(f"{tag} early stop: {max_fail} validation failures")
            break
        r, J = train.run(theta, True)
    return best_theta, history


# --------------------------------------------------------------------------- initialisations

def random_init(n_in: int, n_h: int, rng: np.random.Generator) -> np.ndarray:
    """Nguyen-Widrow-like: hidden weights scaled to spread the active regions over [-1, 1]."""
    W1 = rng.uniform(-1, 1, (n_h, n_in))
    W1 *= 0.7 * n_h ** (1.0 / n_in) / np.linalg.norm(W1, axis=1, keepdims=True)
    b1 = rng.uniform(-1, 1, n_h) * np.linalg.norm(W1, axis=1)
    W2 = rng.uniform(-0.5, 0.5, n_h)
    return np.concatenate([W1.ravel(), b1, W2, [0.0]])


def linear_closed_loop_fit(blocks: list[Block], norm: Norm) -> np.ndarray:
    """Best linear closed-loop recursion y_n = c . x_n (in-band loss), from the physics start."""
    from scipy.optimize import least_squares

    sos = band_sos()
    b, a = signal.butter(2, HP_HZ, "high", fs=FS)
    # physics: HP(zr) = HP(zu) + HP((ms a_s + mu a_u)/kt), zu'' = a_u (nominal Table 2 car)
    ms, mu, kt, dt = 400.0, 70.0, 200_000.0, 1.0 / FS
    c_s = b[0] * np.array([1, -2, 1]) * ms / kt
    c_u = b[0] * np.array([1, -2, 1]) * mu / kt + b[0] * dt * dt * np.array([0, 1, 0])
    w_phys = np.concatenate([c_s, c_u, [-a[1], -a[2]]])

    def sim(w: np.ndarray, blk: Block) -> np.ndarray:
        A = [1.0, -w[6], -w[7]]
        return signal.lfilter(w[0:3], A, blk.acc[:, 0]) + signal.lfilter(w[3:6], A, blk.acc[:, 1])

    def res(w: np.ndarray) -> np.ndarray:
        out = []
        for blk in blocks:
            e = sim(w, blk) - blk.y
            out += [blk.weight * signal.sosfiltfilt(sos, e)[WARMUP:], ANCHOR * blk.weight * e[WARMUP:]]
        return np.concatenate(out)

    w = least_squares(res, w_phys, method="lm").x
    # physical -> normalised units: y_n = sum c_acc (acc - mean)/std ... (means ~0, folded into b)
    c = np.empty(8)
    c[0:3] = w[0:3] * norm.acc_std[0] / norm.out_std
    c[3:6] = w[3:6] * norm.acc_std[1] / norm.out_std
    c[6:8] = w[6:8]
    return c


def embed_linear(c: np.ndarray, n_h: int, rng: np.random.Generator, eps: float = 0.002) -> np.ndarray:
    """A net whose unit 0 carries y_n = c . x_n in logsig's linear region (logsig(z) ~ 1/2 + z/4);
    the other units start small and random, free to learn the nonlinear remainder."""
    n_in = c.size
    W1 = rng.normal(0, 0.3, (n_h, n_in))
    b1 = rng.normal(0, 0.3, n_h)
    W2 = rng.normal(0, 1e-4, n_h)
    W1[0] = eps * c
    b1[0] = 0.0
    W2[0] = 4.0 / eps
    b2 = -0.5 * W2[0] - float(np.sum(W2[1:] / (1 + np.exp(-b1[1:]))))
    return np.concatenate([W1.ravel(), b1, W2, [b2]])


# --------------------------------------------------------------------------- evaluation

def make_model(theta: np.ndarray, norm: Norm, n_feedback: int, metadata: dict, residual_std_m: float) -> NarxModel:
    n_in = 6 + n_feedback
    h = N_HIDDEN
    return NarxModel(W1=theta[: h * n_in].reshape(h, n_in), b1=theta[h * n_in: h * n_in + h],
                     W2=theta[h * n_in + h: h * n_in + 2 * h], b2=float(theta[-1]), acc_mean=norm.acc_mean,
                     acc_std=norm.acc_std, out_mean=norm.out_mean, out_std=norm.out_std, n_feedback=n_feedback,
                     delay_samples=DELAY, hp_hz=HP_HZ, dt=1.0 / FS, residual_std_m=residual_std_m, metadata=metadata)


def residual_std(model: NarxModel, blocks: list[Block]) -> tuple[float, dict[str, float]]:
    """rms of the in-band (time band) closed-loop error over blocks, overall and per class (m)."""
    sos = band_sos()
    per: dict[str, list[np.ndarray]] = {}
    for b in blocks:
        y = np.array(b.y)
        if model.n_feedback:  # start from the data's delay states, as in training
            st = NarxState(np.array([[b.acc[1, 0], b.acc[0, 0]], [b.acc[1, 1], b.acc[0, 1]]]),
                           np.array([b.y[1], b.y[0]]))
            _, y[2:] = narx_run(model, st, b.acc[2:, 0], b.acc[2:, 1])
        else:
            _, y = narx_run(model, narx_init_state(model), b.acc[:, 0], b.acc[:, 1])
        e = signal.sosfiltfilt(sos, y - b.y)[WARMUP:]
        per.setdefault(b.road_class, []).append(e)
    allv = np.concatenate([np.concatenate(v) for v in per.values()])
    return float(np.sqrt(np.mean(allv**2))), {k: float(np.sqrt(np.mean(np.concatenate(v) ** 2)))
                                              for k, v in per.items()}


def scenario_metrics(model: NarxModel, names: tuple[str, ...], seed: int) -> dict[str, dict[str, float]]:
    """M2 (0.5-30 m, zero-phase) of the closed-loop estimate on evaluation scenarios."""
    out = {}
    for name in names:
        d = simulate(get_scenario(name), seed=seed)
        _, y = narx_run(model, narx_init_state(model), d.suspension["acc_sprung"], d.suspension["acc_unsprung"])
        m = m2_inband(d.truth["distance"], d.truth["elevation"], aligned_estimate(model, y))
        out[name] = {"r2": round(m.r2, 4), "rmse_mm": round(m.rmse * 1e3, 3), "gain": round(m.gain, 3)}
    return out


# --------------------------------------------------------------------------- main

def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--samples", type=int, default=5000, help="samples per drive (the paper's 'sets')")
    ap.add_argument("--epochs", type=int, default=40, help="max LM epochs, closed-loop NARX and BP")
    ap.add_argument("--epochs-open", type=int, default=15, help="max LM epochs, stage 1 (open loop)")
    ap.add_argument("--out", type=Path, default=ROOT / "roadstream" / "models")
    ap.add_argument("--quick", action="store_true", help="tiny run: 2 classes, 1500 samples, 5 epochs")
    ap.add_argument("--eval-seed", type=int, default=7)
    ap.add_argument("--name", default="narx_v1", help="file name of the NARX model (without .json)")
    ap.add_argument("--speeds", type=str, default="30",
                    help="comma-separated km/h of the training drives (the paper: 30 only); with --population "
                         "the range [min, max] the speeds are drawn from")
    ap.add_argument("--noises", type=str, default="0.001,0.03",
                    help="comma-separated sensor noise sigmas (m/s^2); with --population the range drawn from")
    ap.add_argument("--population", type=int, default=0,
                    help="K > 0: K drives of K population cars (tools/population/cars.py, training seeds from "
                         "--data-seed), inputs through car_inputs (the car-independent NARX)")
    ap.add_argument("--data-seed", type=int, default=1000, help="first seed of the training drives")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    noises = tuple(float(x) for x in args.noises.split(","))
    classes, n, epochs, ep_open = "ABCDE", args.samples, args.epochs, args.epochs_open
    if args.quick:
        classes, noises, n, epochs, ep_open = "BD", (0.001,), 1500, 5, 5
    speeds = tuple(float(v) for v in args.speeds.split(","))
    sets, data_hash = make_dataset(n, classes, noises, seed0=args.data_seed, speeds=speeds, population=args.population)
    norm = fit_norm(sets["train"])
    rng = np.random.default_rng(args.seed)
    print(f"dataset: {len(sets['train'])} drives x {n} samples, sha256 {data_hash[:16]}, "
          f"{time.perf_counter() - t0:.1f} s")

    # stage 1: series-parallel (the paper's open-loop training)
    tr_o, va_o = Problem(sets["train"], norm, "open"), Problem(sets["val"], norm, "open")
    th_open, hist_open = levenberg_marquardt(random_init(8, N_HIDDEN, rng), tr_o, va_o, ep_open, tag="open-loop")
    tr_c, va_c = (Problem(sets["train"], norm, "closed", anchor=ANCHOR),
                  Problem(sets["val"], norm, "closed", anchor=ANCHOR))
    # stage 2: parallel (closed loop, in-band loss), from the better start
    th_lin = embed_linear(linear_closed_loop_fit(sets["train"], norm), N_HIDDEN, rng)
    starts = {"open-loop net": th_open, "linear embedding": th_lin}
    start_loss = {k: va_c.loss(v) for k, v in starts.items()}
    start = min(start_loss, key=lambda k: start_loss[k])
    print(f"closed-loop validation loss of the starts: {start_loss}; using {start!r}")
    th_closed, hist_closed = levenberg_marquardt(starts[start], tr_c, va_c, epochs, tag="closed-loop")
    t_narx = time.perf_counter() - t0

    # BP baseline: static MLP on the same 6 acceleration inputs, same LM, same in-band loss
    tr_s, va_s = (Problem(sets["train"], norm, "static", anchor=ANCHOR),
                  Problem(sets["val"], norm, "static", anchor=ANCHOR))
    th_bp, hist_bp = levenberg_marquardt(random_init(6, N_HIDDEN, rng), tr_s, va_s, epochs, tag="bp")
    t_all = time.perf_counter() - t0

    common = {"seed": args.seed, "data_sha256": data_hash, "data": {
        "drives": f"classes {classes} x noise {list(noises)} m/s^2 x speeds {list(speeds)} km/h, {n} samples each "
                  "(100 Hz)",
        "split": "time blocks 70/15/15 within each drive",
        "data_seeds": (f"{args.data_seed}..{args.data_seed + args.population - 1} (population cars), "
                       f"{args.data_seed + 500}..{args.data_seed + 504} (validation)") if args.population else
                      f"{args.data_seed}..{args.data_seed - 1 + len(classes) * len(noises) * len(speeds)}",
        "population": args.population,
        "target": f"zr high-passed in time, 2nd-order Butterworth {HP_HZ} Hz, {DELAY} sample late",
        "loss_band_hz": list(BAND_HZ), "loss_full_band_weight": ANCHOR},
        "trainer": "tools/train_narx.py (Levenberg-Marquardt, trainlm schedule)",
        "n_hidden": N_HIDDEN}
    results = {}
    for name, theta, nfb, hist, extra in (
        (args.name, th_closed, 2, hist_closed, {"stage1_open_loop_epochs": len(hist_open) - 1, "stage2_start": start,
                                                 "stage2_start_val_loss": start_loss}),
        ("bp_v1" if args.name == "narx_v1" else args.name.replace("narx", "bp"), th_bp, 0, hist_bp, {}),
    ):
        meta = {**common, **extra, "model": name, "epochs": len(hist) - 1,
                "final_train_loss": hist[-1]["train"], "best_val_loss": min(h["val"] for h in hist)}
        if args.population:
            meta["car_inputs"] = {"reference": {"ms_mu": REFERENCE[0], "kt_mu": REFERENCE[1]},
                                  "doc": "a_s is fed through roadstream.kernels.narx.car_inputs with the car's "
                                         "(ms/mu, kt/mu)"}
        model = make_model(theta, norm, nfb, meta, math.nan)
        rs, rs_cls = residual_std(model, sets["val"])
        ts, _ = residual_std(model, sets["test"])
        meta.update(val_residual_std_m=rs, val_residual_std_by_class_m=rs_cls, test_residual_std_m=ts)
        if not args.quick:
            meta["eval_m2"] = {"seed": args.eval_seed, **scenario_metrics(model, ("P1", "P2", "P4"), args.eval_seed)}
        model = make_model(theta, norm, nfb, meta, rs)
        args.out.mkdir(parents=True, exist_ok=True)
        model.save(args.out / f"{name}.json")
        results[name] = meta
        by_class = json.dumps({k: round(v * 1e3, 3) for k, v in rs_cls.items()})
        print(f"{name}: val in-band residual {rs * 1e3:.3f} mm (by class {by_class}), "
              f"test {ts * 1e3:.3f} mm; M2 {meta.get('eval_m2')}")
    # the stage-1 (open-loop) net, closed loop: what the paper's training gives
    m_open = make_model(th_open, norm, 2, {}, math.nan)
    if not args.quick:
        print("stage-1 open-loop net run closed-loop, M2:", scenario_metrics(m_open, ("P1",), args.eval_seed))
    print(f"training time: NARX {t_narx:.1f} s, total {t_all:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
