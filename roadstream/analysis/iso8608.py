"""ISO 8608 road classes and an unbiased fit of the displacement PSD level Gd(n0).

Symbols:

    n          spatial frequency (cycles/m);  n0 = 0.1 cycles/m, the reference frequency
    Gd(n)      one-sided displacement PSD (m^3), roadstream.analysis.psd
    w          waviness; ISO 8608 classes assume Gd(n) = Gd(n0) (n / n0)^-w with w = 2
    G_i        Welch PSD estimate at bin n_i, E[G_i] = Gd(n_i)

Classes (ISO 8608, Table 1 of Qian et al. 2024): class k = 0..7 (A..H) has geometric mean
Gd(n0) = 16e-6 * 4^k m^3 and bounds [8e-6 * 4^k, 32e-6 * 4^k) m^3 (A from 0, H unbounded):

    A < 32e-6 <= B < 128e-6 <= C < 512e-6 <= D < 2048e-6 <= E < 8192e-6 <= F ... <= H

Fit (fit_gd_n0). Every bin of the band, weighted to the reference frequency, is an
unbiased estimate of the level, E[G_i (n_i/n0)^w] = Gd(n0), so their plain mean

    Gd_hat(n0) = (1/M) sum_{i in band} G_i (n_i / n0)^w

is unbiased too. (A least-squares line through log G_i is biased: E[log G_i] is below
log Gd(n_i) by Euler's gamma, about 2.5 dB for a single periodogram.) Default band
DEFAULT_BAND = (0.05, 2.0) cycles/m: wavelengths 0.5-20 m, inside the in-band metric's
0.5-30 m (EVALUATION M2), whose lowest bin is 5 bins clear of DC for the default 100 m
Welch segment; bins at DC and at Nyquist are never used, and the band is clipped to below
Nyquist.

Uncertainty. Under the model, Gd_hat is a quadratic form of a Gaussian profile; its
relative variance is computed from the Welch window's correlations between bins and
between overlapping segments (the whitened periodogram values G_i (n_i/n0)^w have
correlation rho(dk, D) = |sum_t w_t w_{t+D} e^{-2 pi i dk t / N}|^2 / (sum_t w_t^2)^2), and
expressed as the equivalent chi-square degrees of freedom (Satterthwaite):

    dof = 2 / var(Gd_hat / Gd),   Gd_hat ~ Gd * chi2_dof / dof

Confidence = the probability that the road's true Gd(n0) lies in the class of the
estimate, given the estimate, with a scale-invariant (flat in log Gd) prior:

    confidence = P(Gd_hat dof / hi <= chi2_dof <= Gd_hat dof / lo),  [lo, hi) the class bounds
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from scipy import signal, special

from roadstream.analysis.psd import Psd, displacement_psd

__all__ = [
    "CLASS_LETTERS",
    "CLASS_LETTERS",
    "DEFAULT_BAND",
    "GD_A",
    "N0",
    "GdFit",
    "class_bounds",
    "class_gd_n0",
    "classify",
    "fit_gd_n0",
    "fit_gd_n0_psd",
]

N0 = 0.1
DEFAULT_BAND: tuple[float, float] = (0.05, 2.0)
CLASS_LETTERS = "ABCDEFGH"
GD_A = 16e-6
"""Gd(n0) of class A (m^3); class k is GD_A * 4^k (the one copy of the constant: import it)."""


def _class_index(letter: str) -> int:
    if not isinstance(letter, str) or len(letter) != 1 or letter.upper() not in CLASS_LETTERS:
        raise ValueError(f"unknown ISO 8608 road class {letter!r}; known: {', '.join(CLASS_LETTERS)}")
    return CLASS_LETTERS.index(letter.upper())


def class_gd_n0(letter: str) -> float:
    """Geometric-mean Gd(n0) (m^3) of an ISO 8608 class letter (case-insensitive).

    >>> class_gd_n0("C")
    0.000256
    """
    return GD_A * 4.0 ** _class_index(letter)


def class_bounds(letter: str) -> tuple[float, float]:
    """[lower, upper) bounds of Gd(n0) (m^3) for a class; A starts at 0, H ends at inf.

    >>> class_bounds("B")
    (3.2e-05, 0.000128)
    """
    k = _class_index(letter)
    lo = 0.0 if k == 0 else GD_A * 4.0**k / 2.0
    hi = math.inf if k == len(CLASS_LETTERS) - 1 else GD_A * 4.0**k * 2.0
    return lo, hi


def classify(gd_n0: float) -> str:
    """ISO 8608 class letter of a PSD level Gd(n0) (m^3); a bound belongs to the upper class.

    >>> classify(256e-6), classify(128e-6), classify(1e-9)
    ('C', 'C', 'A')
    """
    g = float(gd_n0)
    if not (math.isfinite(g) and g >= 0):
        raise ValueError(f"Gd(n0) must be a finite non-negative PSD level in m^3, got {gd_n0!r}")
    if g < 32e-6:
        return "A"
    # 32e-6 * 4^(k-1) <= g < 32e-6 * 4^k  ->  class k; the rounding guard keeps exact bounds upper.
    k = math.floor(math.log(g / 32e-6, 4.0) + 1e-12) + 1
    return CLASS_LETTERS[min(k, len(CLASS_LETTERS) - 1)]


@dataclass(frozen=True)
class GdFit:
    """Result of fit_gd_n0.

    gd_n0: estimated Gd(n0) (m^3); road_class: its ISO 8608 letter; confidence: probability
    that the true level lies in that class (see the module docstring); dof: equivalent
    chi-square degrees of freedom of the estimate; rel_std_error = sqrt(2 / dof);
    band: (n_lo, n_hi) of the bins used (cycles/m); n_bins: bins per Welch segment used;
    waviness: w.

    >>> fit = GdFit(2.6e-4, "C", 0.9, 400.0, 0.07, (0.05, 2.0), 196, 2.0)
    >>> fit.to_dict()["road_class"]
    'C'
    """

    gd_n0: float
    road_class: str
    confidence: float
    dof: float
    rel_std_error: float
    band: tuple[float, float]
    n_bins: int
    waviness: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["band"] = list(self.band)
        return d


def _relative_variance(psd: Psd, k_lo: int, k_hi: int) -> float:
    """var(Gd_hat / Gd) of the band mean over bins k_lo..k_hi of every Welch segment."""
    return _relative_variance_of(psd.window, psd.nperseg, psd.noverlap, psd.n_segments, k_lo, k_hi)


@lru_cache(maxsize=256)
def _relative_variance_of(window: str, n: int, noverlap: int, s: int, k_lo: int, k_hi: int) -> float:
    """_relative_variance for one Welch layout (a function of the layout only: cached, as the
    sliding-window class fit asks for the same layout every second)."""
    w = signal.get_window(window, n)
    hop = n - noverlap
    m = k_hi - k_lo + 1
    norm = float(np.sum(w * w)) ** 2
    dk = np.arange(-(m - 1), m)
    total = 0.0
    for ds in range(-(s - 1), s):
        lag = abs(ds) * hop
        if lag >= n:
            continue
        prod = w[: n - lag] * w[lag:]
        spec = np.abs(np.fft.fft(prod, n)) ** 2 / norm  # rho(dk, lag) for dk = 0..n-1 (circular)
        rho = spec[np.mod(dk, n)]
        total += (s - abs(ds)) * float(np.sum((m - np.abs(dk)) * rho))
    return total / (m * s) ** 2


def fit_gd_n0_psd(psd: Psd, band: tuple[float, float] = DEFAULT_BAND, waviness: float = 2.0) -> GdFit:
    """Fit Gd(n0) to a precomputed Welch PSD (see fit_gd_n0 and the module docstring).

    >>> y = np.random.default_rng(1).normal(0, 1e-3, 20000)
    >>> fit_gd_n0_psd(displacement_psd(y, 0.05)).n_bins
    196
    """
    n_lo, n_hi = float(band[0]), float(band[1])
    if not (math.isfinite(n_lo) and math.isfinite(n_hi) and 0 < n_lo < n_hi):
        raise ValueError(f"band must be 0 < n_lo < n_hi cycles/m, got {band!r}")
    if not math.isfinite(waviness):
        raise ValueError(f"waviness must be finite, got {waviness!r}")
    nyquist = 0.5 / psd.dx
    sel = np.flatnonzero((psd.n >= n_lo) & (psd.n <= n_hi) & (psd.n > 0) & (psd.n < nyquist * (1 - 1e-9)))
    if sel.size == 0:
        raise ValueError(
            f"no PSD bin in band {band!r} cycles/m: resolution {psd.n[1]:.4g} cycles/m, "
            f"Nyquist {nyquist:.4g} cycles/m; use a longer record or a wider band"
        )
    level = psd.g[sel] * (psd.n[sel] / N0) ** waviness
    gd = float(np.mean(level))
    rel_var = _relative_variance(psd, int(sel[0]), int(sel[-1]))
    dof = 2.0 / rel_var
    letter = classify(gd)
    lo, hi = class_bounds(letter)
    upper = 1.0 if lo == 0 else float(special.chdtr(dof, gd * dof / lo))  # = stats.chi2.cdf(x, dof), no overhead
    lower = 0.0 if math.isinf(hi) else float(special.chdtr(dof, gd * dof / hi))
    return GdFit(
        gd_n0=gd,
        road_class=letter,
        confidence=upper - lower,
        dof=dof,
        rel_std_error=math.sqrt(rel_var),
        band=(float(psd.n[sel[0]]), float(psd.n[sel[-1]])),
        n_bins=int(sel.size),
        waviness=float(waviness),
    )


def fit_gd_n0(
    elevation: np.ndarray,
    dx: float,
    band: tuple[float, float] = DEFAULT_BAND,
    waviness: float = 2.0,
    segment_m: float | None = None,
) -> GdFit:
    """Unbiased ISO 8608 fit of Gd(n0) from a uniformly sampled profile (m, spacing dx m).

    Welch PSD (psd.displacement_psd, default 100 m Hann segments), then the band mean of
    G_i (n_i/n0)^waviness over band (default 0.05-2 cycles/m).

    >>> x = np.arange(0, 1000, 0.05)
    >>> y = np.cumsum(np.random.default_rng(0).normal(0, 1.0, x.size))
    >>> y *= np.sqrt(2 * np.pi**2 * 0.1**2 * 256e-6 * 0.05)  # random walk, Gd(0.1) = 256e-6
    >>> fit_gd_n0(y, 0.05).road_class
    'C'
    """
    return fit_gd_n0_psd(displacement_psd(elevation, dx, segment_m=segment_m), band, waviness)
