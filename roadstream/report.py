"""``roadstream report``: metrics and plots of the estimates in an MCAP file against its truth.

Uses whatever the file holds: the truth ``/truth/road`` and any of the estimate topics
``/estimate/road``, ``/estimate/narx``, ``/estimate/pasckf``, ``/estimate/sckf``,
``/estimate/smoother``, and ``/segments``. Writes ``metrics.json``, ``metrics.md`` and PNG
plots (elevation against truth, in-band elevation, PSD against the ISO 8608 class bands,
class and IRI per segment) into the output directory.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from .analysis.iso8608 import CLASS_LETTERS, class_gd_n0
from .analysis.metrics import bandpass_distance, m1_paper, m2_inband, m3_class_accuracy, m4_iri_error
from .analysis.psd import displacement_psd
from .io.mcap_io import read_columns, topics_of

__all__ = ["ESTIMATE_TOPICS", "evaluate", "write_report"]

ESTIMATE_TOPICS = ("/estimate/road", "/estimate/narx", "/estimate/pasckf", "/estimate/sckf", "/estimate/smoother")


def _align(truth: dict[str, np.ndarray], est: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Indices into truth and estimate of the common log_times."""
    _, it, ie = np.intersect1d(truth["t_ns"], est["t_ns"], assume_unique=False, return_indices=True)
    return it, ie


def evaluate(t_s: np.ndarray, distance: np.ndarray, truth: np.ndarray, estimate: np.ndarray) -> dict[str, Any]:
    """M1-M4 of one estimate; NaN estimate samples (e.g. a filter's reset) are reported and excluded."""
    ok = np.isfinite(estimate)
    out: dict[str, Any] = {"samples": int(estimate.size), "missing": int((~ok).sum())}
    t_s, distance, truth, estimate = t_s[ok], distance[ok], truth[ok], estimate[ok]
    out["M1"] = m1_paper(t_s, truth, estimate).to_dict()
    out["M2"] = m2_inband(distance, truth, estimate).to_dict()
    if distance[-1] - distance[0] >= 100.0:
        m3 = m3_class_accuracy(distance, truth, estimate)
        out["M3"] = m3.to_dict()
    if distance[-1] - distance[0] >= 200.0:
        out["M4"] = m4_iri_error(distance, truth, estimate).to_dict()
    return out


def write_report(mcap: str | Path, out_dir: str | Path) -> str:
    """Write the report; returns a one-paragraph summary for the terminal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    topics = topics_of(mcap)
    if not topics:
        raise ValueError(f"report: {str(mcap)!r} holds no channels (not an MCAP file, or empty)")
    result: dict[str, Any] = {"file": str(mcap), "topics": sorted(topics), "estimates": {}}
    truth = read_columns(mcap, "/truth/road", ["elevation", "distance", "gq_n0"]) if "/truth/road" in topics else None
    ests = {tp: read_columns(mcap, tp, ["elevation", "sigma", "distance"]) for tp in ESTIMATE_TOPICS if tp in topics}
    figs = [_plot_elevation(plt, out, truth, ests, result["estimates"]), _plot_psd(plt, out, truth, ests)]
    if "/segments" in topics:
        figs.append(_plot_segments(plt, out, mcap, result))
    result["figures"] = figs
    (out / "metrics.json").write_text(json.dumps(result, indent=2, allow_nan=True))
    (out / "metrics.md").write_text(_markdown(result))
    lines = [f"report: {len(ests)} estimate topic(s), truth {'yes' if truth is not None else 'no'} -> {out}/"]
    for tp, m in result["estimates"].items():
        lines.append(f"  {tp}: in-band R^2 {m['M2']['r2']:.3f}, RMSE {1000 * m['M2']['rmse']:.2f} mm"
                     + (f", class {100 * m['M3']['accuracy']:.0f} %" if "M3" in m else "")
                     + (f", IRI err {100 * m['M4']['median_abs_rel_error']:.1f} %" if "M4" in m else ""))
    return "\n".join(lines)


def _plot_elevation(plt: Any, out: Path, truth: dict[str, np.ndarray] | None, ests: dict[str, dict[str, np.ndarray]],
                    metrics: dict[str, Any]) -> str:
    """elevation.png: raw and in-band elevation of the truth and the estimates over time; the M1-M4 of each
    estimate with enough samples in common with the truth go into ``metrics`` (by topic)."""
    fig, axes = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    dx = 0.05
    if truth is not None:
        t0 = truth["t_ns"][0]
        axes[0].plot((truth["t_ns"] - t0) / 1e9, truth["elevation"], "k", lw=1.2, label="truth")
        grid = np.arange(truth["distance"][0], truth["distance"][-1], dx)
        true_band = bandpass_distance(np.interp(grid, truth["distance"], truth["elevation"]), dx)
        axes[1].plot(np.interp(grid, truth["distance"], (truth["t_ns"] - t0) / 1e9), true_band, "k", lw=1.2,
                     label="truth")
    else:
        t0 = next(iter(ests.values()))["t_ns"][0] if ests else 0
    for tp, e in ests.items():
        name = tp.rsplit("/", 1)[-1]
        axes[0].plot((e["t_ns"] - t0) / 1e9, e["elevation"], lw=0.8, label=name)
        if truth is not None:
            it, ie = _align(truth, e)
            if it.size > 100:
                d, z = truth["distance"][it], e["elevation"][ie]
                okm = np.isfinite(z)
                metrics[tp] = evaluate((truth["t_ns"][it] - t0) / 1e9, d, truth["elevation"][it], z)
                zg = np.interp(grid, d[okm], z[okm])
                axes[1].plot(np.interp(grid, truth["distance"], (truth["t_ns"] - t0) / 1e9),
                             bandpass_distance(zg, dx), lw=0.8, label=name)
    axes[0].set_ylabel("elevation (m)")
    axes[0].set_title("road elevation under the tyre")
    axes[1].set_ylabel("in-band elevation (m)")
    axes[1].set_title("band-passed 0.5-30 m wavelength (the band the accelerations carry, M2)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "elevation.png", dpi=110)
    plt.close(fig)
    return "elevation.png"


def _psd_series(truth: dict[str, np.ndarray] | None,
                ests: dict[str, dict[str, np.ndarray]]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (distance, elevation)} of the truth and of each estimate with a distance (its own, or the truth's
    at the common log_times)."""
    series = {}
    if truth is not None:
        series["truth"] = (truth["distance"], truth["elevation"])
    for tp, e in ests.items():
        d = e["distance"] if np.all(np.isfinite(e["distance"])) else None
        if d is None and truth is not None:
            it, ie = _align(truth, e)
            d = np.full(e["t_ns"].size, np.nan)
            d[ie] = truth["distance"][it]
        if d is not None:
            series[tp.rsplit("/", 1)[-1]] = (d, e["elevation"])
    return series


def _plot_psd(plt: Any, out: Path, truth: dict[str, np.ndarray] | None,
              ests: dict[str, dict[str, np.ndarray]]) -> str:
    """psd.png: the displacement PSD of the truth and the estimates against the ISO 8608 class bands."""
    fig, ax = plt.subplots(figsize=(8, 5.5))
    n_line = np.logspace(np.log10(0.01), np.log10(10), 100)
    for c in CLASS_LETTERS[:6]:
        lower = class_gd_n0(c) / 2 * (n_line / 0.1) ** -2
        ax.loglog(n_line, lower, color="0.75", lw=0.8)
        ax.text(0.011, class_gd_n0(c) * (0.011 / 0.1) ** -2, c, color="0.4", fontsize=9)
    for name, (d, z) in _psd_series(truth, ests).items():
        ok = np.isfinite(d) & np.isfinite(z)
        if ok.sum() < 100 or d[ok][-1] - d[ok][0] < 20:
            continue
        grid2 = np.arange(d[ok][0], d[ok][-1], 0.05)
        p = displacement_psd(np.interp(grid2, d[ok], z[ok]), 0.05)
        sel = p.n > 0
        ax.loglog(p.n[sel], p.g[sel], lw=1.4 if name == "truth" else 0.9, color="k" if name == "truth" else None,
                  label=name)
    ax.set_xlabel("spatial frequency n (cycles/m)")
    ax.set_ylabel("displacement PSD Gd(n) (m^3)")
    ax.set_title("PSD against the ISO 8608 class boundaries")
    ax.set_xlim(0.01, 10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "psd.png", dpi=110)
    plt.close(fig)
    return "psd.png"


def _plot_segments(plt: Any, out: Path, mcap: str | Path, result: dict[str, Any]) -> str:
    """segments.png: IRI (with its sigma) and ISO class per segment; the segments also go into ``result``."""
    seg = read_columns(mcap, "/segments", ["start_distance", "end_distance", "iri", "iri_sigma", "road_class",
                                           "confidence"])
    result["segments"] = [{"start": float(a), "end": float(b), "iri": None if not np.isfinite(c) else float(c),
                           "road_class": str(k)}
                          for a, b, c, k in zip(seg["start_distance"], seg["end_distance"], seg["iri"],
                                                seg["road_class"], strict=True)]
    fig, ax = plt.subplots(figsize=(10, 4))
    mid = 0.5 * (seg["start_distance"] + seg["end_distance"])
    ax.bar(mid, seg["iri"], width=0.9 * (seg["end_distance"] - seg["start_distance"]),
           yerr=seg["iri_sigma"], color="tab:orange", alpha=0.8, label="estimated IRI")
    for m, k in zip(mid, seg["road_class"], strict=True):
        ax.text(m, 0, str(k), ha="center", va="bottom", fontsize=10)
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("IRI (m/km)")
    ax.set_title("standard IRI and ISO class per segment")
    fig.tight_layout()
    fig.savefig(out / "segments.png", dpi=110)
    plt.close(fig)
    return "segments.png"


def _markdown(r: dict[str, Any]) -> str:
    lines = [f"# roadstream report: {Path(r['file']).name}", "", f"Topics: {', '.join(r['topics'])}", ""]
    if r["estimates"]:
        lines += ["| estimate | M1 RMSE (mm) | M1 MAE (mm) | M1 R^2 | M2 RMSE (mm) | M2 R^2 | M2 r | M3 class acc. "
                  "| M4 IRI err. |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for tp, m in r["estimates"].items():
            m3 = f"{100 * m['M3']['accuracy']:.0f} % ({m['M3']['n_segments']})" if "M3" in m else "-"
            m4 = f"{100 * m['M4']['median_abs_rel_error']:.1f} % ({m['M4']['n_segments']})" if "M4" in m else "-"
            lines.append(f"| {tp} | {1000 * m['M1']['rmse']:.2f} | {1000 * m['M1']['mae']:.2f} | {m['M1']['r2']:.3f} "
                         f"| {1000 * m['M2']['rmse']:.2f} | {m['M2']['r2']:.3f} | {m['M2']['r']:.3f} | {m3} | {m4} |")
        lines += ["", "M1: raw elevation from t = 5 s (paper Eq. 29-31). M2: in-band, 0.5-30 m wavelengths, in "
                  "distance (the headline). M3: ISO 8608 class per 100 m. M4: median relative error of the standard "
                  "IRI per 100 m.", ""]
    else:
        lines += ["No estimate topics with a matching truth in this file.", ""]
    if r.get("segments"):
        lines += ["| segment (m) | IRI (m/km) | class |", "|---|---|---|"]
        for s in r["segments"]:
            iri = "-" if s["iri"] is None else f"{s['iri']:.2f}"
            lines.append(f"| {s['start']:.0f}-{s['end']:.0f} | {iri} | {s['road_class']} |")
        lines.append("")
    lines += [f"![{f}]({f})" for f in r["figures"]]
    return "\n".join(lines) + "\n"


def rewrite_marked(path: Path, start: str, end: str, body: str) -> None:
    """Replace the text between the marker lines ``start`` and ``end`` of ``path`` with ``body``
    (README tables written by tools/reproduce_paper.py and tools/bench.py)."""
    text = Path(path).read_text()
    if start not in text or end not in text:
        raise SystemExit(f"{path}: no {start} ... {end} markers")
    head, rest = text.split(start, 1)
    _old, tail = rest.split(end, 1)
    Path(path).write_text(head + start + "\n" + body + "\n" + end + tail)
