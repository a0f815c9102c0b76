"""The population of quarter cars: a documented distribution, a deterministic function of a seed.

Parameters (the keys of config/vehicle.yaml; the force law is Eq. 3-5 of Qian et al. 2024 as
printed, see tools/population/truth.py), each drawn independently and uniformly:

    ms     sprung mass              250 .. 600 kg
    mu     unsprung mass             35 .. 90 kg
    ks_l   linear spring            0.7 .. 1.4 x 15 680 N/m
    ks_n   cubic spring               0 .. 3   x 1 568 N/m^3
    cs_l   linear damper            0.6 .. 1.4 x 1 780 N s/m
    cs_a   damper asymmetry        -0.7 .. +0.7 x the car's own cs_l (N s/m; either sign)
    cs_n   square-root damper         0 .. 3   x 100 N (s/m)^0.5
    kt     tyre                 150 000 .. 300 000 N/m

Seeds (the ranges never overlap; docs/POPULATION.md):

    TRAINING_SEEDS    0 .. 99 999        training and calibration, on roadstream's own simulator
    SHARED_EVAL_BASE  900 000 .. 900 999 the shared evaluation set (the default of the harness)
    HELDOUT_BASE      770 000 .. 770 999 a held-out evaluation set, for a final check only

``car_params(seed)`` works for any seed (train on the same distribution with seeds < 100 000);
the evaluation harness refuses seeds in the training range (``check_evaluation_seed``).

>>> p = car_params(900000)
>>> sorted(p) == sorted(VEHICLE_KEYS) and 250 <= p["ms"] <= 600
True
>>> car_params(900000) == car_params(900000)
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "HELDOUT_BASE",
    "NOMINAL",
    "RANGES",
    "SEED_SETS",
    "SHARED_EVAL_BASE",
    "TRAINING_SEEDS",
    "VEHICLE_KEYS",
    "Car",
    "car_params",
    "check_evaluation_seed",
    "population",
    "truth_ratios",
]

VEHICLE_KEYS: tuple[str, ...] = ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_n", "cs_a", "kt")

#: Table 2 of the paper, kt = 200 000 N/m (config/vehicle.yaml)
NOMINAL: dict[str, float] = {"ms": 400.0, "mu": 70.0, "ks_l": 15680.0, "ks_n": 1568.0, "cs_l": 1780.0,
                             "cs_n": 100.0, "cs_a": 1000.0, "kt": 200000.0}

#: (low, high, unit) of each parameter; cs_a is relative to the car's own cs_l
RANGES: dict[str, tuple[float, float, str]] = {
    "ms": (250.0, 600.0, "kg"),
    "mu": (35.0, 90.0, "kg"),
    "ks_l": (0.7 * 15680.0, 1.4 * 15680.0, "N/m"),
    "ks_n": (0.0, 3.0 * 1568.0, "N/m^3"),
    "cs_l": (0.6 * 1780.0, 1.4 * 1780.0, "N s/m"),
    "cs_a": (-0.7, 0.7, "x cs_l"),
    "cs_n": (0.0, 3.0 * 100.0, "N (s/m)^0.5"),
    "kt": (150000.0, 300000.0, "N/m"),
}

TRAINING_SEEDS = range(100_000)
SHARED_EVAL_BASE = 900_000
HELDOUT_BASE = 770_000
SEED_SETS: dict[str, range] = {
    "training": TRAINING_SEEDS,
    "shared_eval": range(SHARED_EVAL_BASE, SHARED_EVAL_BASE + 1000),
    "heldout": range(HELDOUT_BASE, HELDOUT_BASE + 1000),
}

_CAR_STREAM = 1  # SeedSequence spawn key of the car's parameters (drives use other keys)


@dataclass(frozen=True)
class Car:
    """One car of the population: its seed and its parameters (a vehicle.yaml dict)."""

    seed: int
    params: dict[str, float]

    @property
    def ratios(self) -> dict[str, float]:
        return truth_ratios(self.params)


def car_params(seed: int) -> dict[str, float]:
    """The car of ``seed``: a dict with the keys of config/vehicle.yaml (SI units), drawn from RANGES."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), _CAR_STREAM]))
    u = {k: float(rng.uniform(0.0, 1.0)) for k in ("ms", "mu", "ks_l", "ks_n", "cs_l", "cs_a", "cs_n", "kt")}

    def draw(k: str) -> float:
        lo, hi, _ = RANGES[k]
        return lo + (hi - lo) * u[k]

    p = {k: draw(k) for k in VEHICLE_KEYS if k != "cs_a"}
    p["cs_a"] = draw("cs_a") * p["cs_l"]
    return {k: float(p[k]) for k in VEHICLE_KEYS}


def truth_ratios(p: dict[str, float]) -> dict[str, float]:
    """The ratios the accelerations can identify (per unit mass), in SI units."""
    return {"ks_l/ms": p["ks_l"] / p["ms"], "cs_l/ms": p["cs_l"] / p["ms"], "cs_a/ms": p["cs_a"] / p["ms"],
            "cs_n/ms": p["cs_n"] / p["ms"], "kt/mu": p["kt"] / p["mu"], "ms/mu": p["ms"] / p["mu"]}


def check_evaluation_seed(seed: int) -> None:
    """Raise ValueError when ``seed`` is in the training/calibration range (evaluation must not reuse it)."""
    if int(seed) in TRAINING_SEEDS:
        raise ValueError(f"seed {seed} is in the training/calibration range {TRAINING_SEEDS.start}.."
                         f"{TRAINING_SEEDS.stop - 1}; evaluate on {SHARED_EVAL_BASE}.. (shared) or "
                         f"{HELDOUT_BASE}.. (held out)")


def population(n: int, seed_base: int = SHARED_EVAL_BASE) -> list[Car]:
    """``n`` cars with seeds seed_base, seed_base + 1, ... (evaluation seeds only)."""
    if n < 1:
        raise ValueError(f"need at least one car, got n = {n}")
    for s in (seed_base, seed_base + n - 1):
        check_evaluation_seed(s)
    return [Car(seed_base + i, car_params(seed_base + i)) for i in range(n)]
