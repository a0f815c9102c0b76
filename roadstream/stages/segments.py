"""Segment analysis stage: IRI, ISO 8608 class and position per fixed road segment."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.kernels.segments import SEGMENT_COLUMNS, SegmentSpec, analyse_segment

BUF = ("t_ns", "distance", "elevation", "sigma", "speed", "latitude", "longitude", "stroke_rate", "gap")


@dataclass(frozen=True)
class SegmentsParams:
    length_m: float = field(default=100.0, metadata={"unit": "m", "doc": "fixed segment length", "min": 10.0})
    lead_in_m: float = field(default=20.0, metadata={"unit": "m", "doc": "profile before each segment the golden "
                                                     "car runs on first (covers its 11 m initialisation)", "min": 0.0})
    min_speed_kmh: float = field(default=15.0, metadata={"unit": "km/h", "doc": "segments driven slower are flagged "
                                                         "low_speed", "min": 0.0})
    elevation_column: str = field(default="elevation", metadata={"doc": "estimate column to analyse"})
    event_window_m: float = field(default=10.0, metadata={"unit": "m", "doc": "window of the localised-roughness "
                                                          "search", "min": 1.0})
    event_factor: float = field(default=2.0, metadata={"doc": "an event is a window this many times rougher than "
                                                       "its segment", "min": 1.0})
    event_min_iri: float = field(default=4.0, metadata={"unit": "m/km", "doc": "and at least this rough", "min": 0.0})
    uncertainty_draws: int = field(default=8, metadata={"doc": "perturbed profiles for the IRI uncertainty "
                                                        "(0 = off)", "min": 0})


class SegmentAnalysis(Stage):
    """Cuts the estimated road into fixed segments by distance and reports each one.

    Input ``in`` (``road_estimate``): elevation (or ``elevation_column``), sigma, distance,
    speed, latitude, longitude, gap, stroke_rate (any missing column reads as NaN / 0).
    Output ``out`` (``segments``): one row per completed segment, stamped with the time of
    its last sample; columns ``roadstream.kernels.segments.SEGMENT_COLUMNS``. The unfinished
    last segment is emitted at end of stream, flagged short.

    >>> from roadstream.core.batch import Batch
    >>> x = np.arange(0, 25000) * 0.01  # 250 m at 1 m/s... 10 m/s sampled at 100 Hz
    >>> b = Batch(np.arange(25000) * 10_000_000, {"elevation": 0.001 * np.sin(x), "distance": x * 10 / 10,
    ...           "speed": np.full(25000, 10.0)})
    >>> out = SegmentAnalysis().process({"in": b})["out"]
    >>> out["start_distance"].tolist(), out["end_distance"].tolist()
    ([0.0, 100.0], [100.0, 200.0])
    """

    Params = SegmentsParams
    inputs = {"in": "road_estimate"}
    outputs = {"out": "segments"}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.scenarios import get_scenario, simulate

        d = simulate(get_scenario("P2"), seed=3, duration_s=25.0)
        return {"in": Batch(d.t_ns, {"elevation": d.truth["elevation"], "sigma": np.full(d.t_ns.size, 1e-3),
                                     "distance": d.truth["distance"], "speed": d.truth["speed"],
                                     "stroke_rate": d.truth["vs"] - d.truth["vu"]})}

    def warm_up_input(self) -> Mapping[str, Batch] | None:
        ex = super().warm_up_input()
        col = self.params.elevation_column
        if not ex or col in ex["in"]:
            return ex
        return {"in": ex["in"].with_columns(**{col: ex["in"]["elevation"]})}

    def _init(self, state: Any) -> None:
        p = self.params
        self.spec = SegmentSpec(length=p.length_m, min_speed=p.min_speed_kmh / 3.6, event_window=p.event_window_m,
                                event_factor=p.event_factor, event_min_iri=p.event_min_iri,
                                n_draws=p.uncertainty_draws)
        if state is None:
            self.buf = {c: np.zeros(0, np.int64 if c == "t_ns" else float) for c in BUF}
            self.seg_start: float | None = None
        else:
            self.buf = {c: a.copy() for c, a in state[0].items()}
            self.seg_start = state[1]

    def _snapshot(self) -> tuple[dict[str, np.ndarray], float | None]:
        return {c: a.copy() for c, a in self.buf.items()}, self.seg_start

    def _append(self, b: Batch) -> None:
        n = len(b)
        cols = {"t_ns": b.t_ns, "elevation": b[self.params.elevation_column]}
        for c in BUF[1:]:
            if c not in cols:
                default = 0.0 if c in ("gap", "sigma") else np.nan
                cols[c] = np.asarray(b[c], float) if c in b else np.full(n, default)
        self.buf = {c: np.concatenate([self.buf[c], cols[c]]) for c in BUF}

    def _process_batch(self, batch: Batch) -> Batch | None:
        if len(batch) == 0:
            return None
        self._append(batch)
        return self._cut(final=False)

    def _flush(self) -> dict[str, Batch]:
        out = self._cut(final=True)
        return {} if out is None else {"out": out}

    def _cut(self, final: bool) -> Batch | None:
        b = self.buf
        d = b["distance"]
        if d.size == 0:
            return None
        L = self.params.length_m
        if self.seg_start is None:
            self.seg_start = float(np.floor(d[0] / L) * L) if np.isfinite(d[0]) else 0.0
        rows, times = [], []
        while True:
            end = self.seg_start + L
            i_end = int(np.searchsorted(d, end, side="left"))  # first sample at or past the end
            if i_end >= d.size:
                if not final:
                    break
                i_end = d.size - 1
                if i_end < 1 or d[-1] <= self.seg_start:
                    break
            i_start = int(np.searchsorted(d, self.seg_start, side="left"))
            i_lead = int(np.searchsorted(d, self.seg_start - self.params.lead_in_m, side="left"))
            sl = slice(i_lead, i_end + 1)
            # the sample period from this segment's own samples: the buffer's tail depends on where the
            # input's batches end (chunked == one pass to the bit)
            ts = b["t_ns"][i_start:i_end + 1]
            dt = float(np.median(np.diff(ts))) / 1e9 if ts.size >= 2 else 0.01
            seg_end = end if d[i_end] >= end else float(d[i_end])
            row = analyse_segment(self.spec, self.seg_start, seg_end, d[sl], b["elevation"][sl], b["sigma"][sl],
                                  b["speed"][sl], b["latitude"][sl], b["longitude"][sl], b["stroke_rate"][sl],
                                  b["gap"][sl], i_end + 1 - i_start, dt)
            row["samples"] = float(i_end - i_start)  # samples in [start, end); the end sample closes the profile
            rows.append(row)
            times.append(int(b["t_ns"][i_end]))
            self.seg_start = end
            # keep the lead-in of the next segment and everything after
            keep_from = int(np.searchsorted(d, self.seg_start - self.params.lead_in_m, side="left"))
            keep_from = min(keep_from, i_end)
            self.buf = b = {c: a[keep_from:] for c, a in b.items()}
            d = b["distance"]
            if final and (d.size == 0 or d[-1] <= self.seg_start):
                break
        if not rows:
            return None
        return Batch(np.array(times, np.int64), {c: np.array([r[c] for r in rows], float) for c in SEGMENT_COLUMNS})
