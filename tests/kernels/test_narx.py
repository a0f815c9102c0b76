"""NARX kernel: torch parity, chunked == one pass, no drift closed-loop, hostile input, LM smoke, road class, BP."""

from __future__ import annotations

import importlib.util
import json
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from roadstream.analysis.metrics import m2_inband
from roadstream.kernels import bp
from roadstream.kernels.narx import (
    NarxModel,
    aligned_estimate,
    load_model,
    narx_init_state,
    narx_run,
    narx_run_numpy,
)
from roadstream.kernels.road_class import RoadClassParams, road_class_init_state, road_class_run
from roadstream.scenarios import custom_scenario, simulate

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def model() -> NarxModel:
    return load_model()


@pytest.fixture(scope="module")
def drive_c():
    return simulate(custom_scenario("C:800", speed_kmh=36.0), seed=4242, duration_s=60.0)


def test_model_file_metadata(model: NarxModel) -> None:
    raw = json.loads((resources.files("roadstream") / "models" / "narx_v1.json").read_text())
    assert raw["format"] == "roadstream.narx/1"
    md = model.metadata
    for key in ("seed", "data_sha256", "val_residual_std_m", "epochs", "data"):
        assert key in md, key
    assert model.n_hidden == 15 and model.n_inputs == 8 and model.n_feedback == 2
    assert np.isfinite(model.residual_std_m) and model.residual_std_m > 0
    assert "git" not in json.dumps(raw).lower()


def test_numba_matches_numpy_reference(model: NarxModel, drive_c) -> None:
    a, u = drive_c.suspension["acc_sprung"][:3000], drive_c.suspension["acc_unsprung"][:3000]
    s1, y1 = narx_run(model, narx_init_state(model), a, u)
    s2, y2 = narx_run_numpy(model, narx_init_state(model), a, u)
    # same summation order; exp differs by an ulp now and then, amplified by the slow loop poles
    np.testing.assert_allclose(y1, y2, rtol=0, atol=1e-9)
    np.testing.assert_allclose(s1.y, s2.y, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(s1.acc, s2.acc)


def test_matches_torch_forward(model: NarxModel, drive_c) -> None:
    torch = pytest.importorskip("torch")
    a = drive_c.suspension["acc_sprung"][:1000]
    u = drive_c.suspension["acc_unsprung"][:1000]
    _, y_np = narx_run(model, narx_init_state(model), a, u)

    net = torch.nn.Sequential(torch.nn.Linear(8, 15), torch.nn.Sigmoid(), torch.nn.Linear(15, 1)).double()
    with torch.no_grad():
        net[0].weight.copy_(torch.from_numpy(model.W1))
        net[0].bias.copy_(torch.from_numpy(model.b1))
        net[2].weight.copy_(torch.from_numpy(model.W2[None, :]))
        net[2].bias.copy_(torch.tensor([model.b2], dtype=torch.float64))
        mean = torch.tensor(model.acc_mean, dtype=torch.float64)
        std = torch.tensor(model.acc_std, dtype=torch.float64)
        acc = (torch.from_numpy(np.column_stack([a, u])) - mean) / std
        acc = torch.cat([torch.zeros(2, 2, dtype=torch.float64) - mean / std, acc])  # zero history
        # one step of the torch net per sample, fed the kernel's own delayed outputs (series-parallel)
        y_fb = (np.r_[0.0, 0.0, y_np] - model.out_mean) / model.out_std
        x = torch.stack([acc[2:, 0], acc[1:-1, 0], acc[:-2, 0], acc[2:, 1], acc[1:-1, 1], acc[:-2, 1],
                         torch.from_numpy(y_fb[1:-1]), torch.from_numpy(y_fb[:-2])], dim=1)
        y_torch = net(x)[:, 0].numpy() * model.out_std + model.out_mean
        # and the closed loop run in torch
        y_hist = [(0.0 - model.out_mean) / model.out_std] * 2
        out = []
        for k in range(a.size):
            xk = torch.cat([x[k, :6], torch.tensor(y_hist, dtype=torch.float64)])
            y_n = float(net(xk)[0])
            out.append(y_n * model.out_std + model.out_mean)
            y_hist = [y_n, y_hist[0]]
    np.testing.assert_allclose(y_np, y_torch, rtol=0, atol=1e-12)  # each step: to rounding
    # closed loop: rounding differences (summation order) are amplified by the slow loop poles
    np.testing.assert_allclose(y_np, np.array(out), rtol=0, atol=1e-9)


def test_chunked_equals_one_pass_bitwise(model: NarxModel, drive_c) -> None:
    a, u = drive_c.suspension["acc_sprung"], drive_c.suspension["acc_unsprung"]
    s_full, y_full = narx_run(model, narx_init_state(model), a, u)
    s = narx_init_state(model)
    parts = []
    rng = np.random.default_rng(0)
    cuts = np.sort(rng.choice(np.arange(1, a.size), 25, replace=False))
    for lo, hi in zip(np.r_[0, cuts], np.r_[cuts, a.size], strict=True):
        s, y = narx_run(model, s, a[lo:hi], u[lo:hi])
        parts.append(y)
    s, y_empty = narx_run(model, s, a[:0], u[:0])
    assert y_empty.size == 0
    np.testing.assert_array_equal(np.concatenate(parts), y_full)
    np.testing.assert_array_equal(s.y, s_full.y)
    np.testing.assert_array_equal(s.acc, s_full.acc)
    assert s.n == s_full.n == a.size


def test_closed_loop_no_drift_5_minutes(model: NarxModel) -> None:
    d = simulate(custom_scenario("C:3100", speed_kmh=36.0, noise_sigma=0.03), seed=99, duration_s=300.0)
    _, y = narx_run(model, narx_init_state(model), d.suspension["acc_sprung"], d.suspension["acc_unsprung"])
    assert np.all(np.isfinite(y))
    # bounded: within a few times the C road's rms; no trend: minute means stay near zero
    assert np.abs(y).max() < 0.2
    minute_means = y[: 30000].reshape(5, 6000).mean(axis=1)
    assert np.abs(minute_means).max() < 0.02, minute_means
    slope = np.polyfit(np.arange(y.size) * 0.01, y, 1)[0]
    assert abs(slope) * 300 < 0.02  # < 2 cm over 5 min (the 0.05 Hz high-passed road itself wanders ~1 cm)
    # the in-band agreement holds in the first and the last minute alike
    dist, z = d.truth["distance"], d.truth["elevation"]
    ya = aligned_estimate(model, y)
    first = m2_inband(dist[:6000], z[:6000], ya[:6000])
    last = m2_inband(dist[-6000:], z[-6000:], ya[-6000:])
    assert first.r2 > 0.9 and last.r2 > 0.9, (first.r2, last.r2)


def test_hostile_input_never_nan(model: NarxModel) -> None:
    n = 2000
    a = np.zeros(n)
    u = np.zeros(n)
    a[100:120] = np.nan
    u[300:310] = np.inf
    a[500:700] = 50.0
    u[800:900] = -50.0
    a[1000:1010] = 1e308
    _, y = narx_run(model, narx_init_state(model), a, u)
    assert np.all(np.isfinite(y))
    # bounded by construction: |y| <= (|b2| + sum |W2|) out_std + |out_mean| (logsig in 0..1)
    bound = (abs(model.b2) + np.abs(model.W2).sum()) * model.out_std + abs(model.out_mean)
    assert np.abs(y).max() <= bound
    _, y2 = narx_run_numpy(model, narx_init_state(model), a, u)
    assert np.all(np.isfinite(y2))


def test_rejects_bad_shapes(model: NarxModel) -> None:
    with pytest.raises(ValueError, match="equal length"):
        narx_run(model, narx_init_state(model), np.zeros(3), np.zeros(4))


def test_lm_loop_reduces_loss() -> None:
    spec = importlib.util.spec_from_file_location("train_narx", ROOT / "tools" / "train_narx.py")
    assert spec and spec.loader
    tn = importlib.util.module_from_spec(spec)
    sys.modules["train_narx"] = tn
    spec.loader.exec_module(tn)
    sets, h = tn.make_dataset(800, "C", (0.001,), seed0=5)
    norm = tn.fit_norm(sets["train"])
    tr = tn.Problem(sets["train"], norm, "open")
    va = tn.Problem(sets["val"], norm, "open")
    th0 = tn.random_init(8, 15, np.random.default_rng(0))
    th, hist = tn.levenberg_marquardt(th0, tr, va, max_epochs=4, log=lambda s: None)
    assert hist[-1]["train"] < 0.5 * hist[0]["train"]
    assert len(h) == 64


def test_road_class_tracks_a_class_change(model: NarxModel) -> None:
    d = simulate(custom_scenario("B:300,D:300", speed_kmh=36.0), seed=5, duration_s=60.0)
    _, y = narx_run(model, narx_init_state(model), d.suspension["acc_sprung"], d.suspension["acc_unsprung"])
    p = RoadClassParams()
    s, out = road_class_run(p, road_class_init_state(p), y, d.truth["speed"])
    letters = out.letters()
    assert letters[0] == "?" and out.gq[0] == 256e-6  # initial class C before the first fit
    assert (letters[2500:3000] == "B").mean() > 0.9, letters[2500:3000]
    assert (letters[5500:] == "D").mean() > 0.9
    # hysteresis: few switches
    assert np.count_nonzero(np.diff(out.class_index)) <= 4
    assert np.all(out.gamma == out.gq / 256e-6)
    # chunked == one pass
    s2 = road_class_init_state(p)
    parts = []
    for lo in range(0, y.size, 777):
        s2, o = road_class_run(p, s2, y[lo:lo + 777], d.truth["speed"][lo:lo + 777])
        parts.append(o.class_index)
    np.testing.assert_array_equal(np.concatenate(parts), out.class_index)
    assert s2.class_index == s.class_index


def test_bp_baseline_runs_chunked() -> None:
    m = bp.load_bp_model()
    assert m.n_feedback == 0 and m.n_inputs == 6
    d = simulate(custom_scenario("C:200", speed_kmh=36.0), seed=3, duration_s=10.0)
    a, u = d.suspension["acc_sprung"], d.suspension["acc_unsprung"]
    s, y = bp.bp_run(m, bp.bp_init_state(m), a, u)
    s2, y1 = bp.bp_run(m, bp.bp_init_state(m), a[:333], u[:333])
    s2, y2 = bp.bp_run(m, s2, a[333:], u[333:])
    np.testing.assert_array_equal(np.concatenate([y1, y2]), y)
    assert np.all(np.isfinite(y))
