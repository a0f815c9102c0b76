"""Segment analysis stage: IRI, ISO 8608 class and position per fixed road segment.

Without ``network`` the segments are fixed by distance (every ``length_m`` of the odometer).
With ``network`` (a GeoJSON or OSM XML file, relative to the graph's folder) they are fixed to
the road network: each row is map-matched, a segment is closed at every fixed 100 m boundary of
the way's chainage and when the car leaves the way or turns, and each row carries way,
direction, chainage_start and chainage_end (the numeric work: roadstream.kernels.segments
``net_*``; docs/network.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage, StageSnapshot
from roadstream.kernels.segments import (
    NETWORK_COLUMNS,
    SEGMENT_COLUMNS,
    NetState,
    NetworkCutSpec,
    SegmentSpec,
    analyse_segment,
    net_append,
    net_cut,
    net_state,
)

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
    network: Path | None = field(default=None, metadata={
        "doc": "road network (GeoJSON or OSM XML, relative to the graph file): segments fixed to its ways' "
               "chainage"})
    match_tolerance_m: float = field(default=15.0, metadata={"unit": "m", "doc": "network mode: map-matching "
                                                             "distance", "min": 1.0, "max": 30.0})
    match_heading_deg: float = field(default=60.0, metadata={
        "unit": "deg", "doc": "network mode: map-matching heading tolerance", "min": 5.0, "max": 89.0})
    snap_m: float = field(default=25.0, metadata={
        "unit": "m", "doc": "network mode: a way visit's end snaps to a junction this close", "min": 0.0,
        "max": 100.0})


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

    @classmethod
    def can_resume(cls, snapshot: StageSnapshot, params: Any = None) -> bool:
        """Same kind and version, and a state of the same mode (network or distance) as ``params``."""
        if not super().can_resume(snapshot, params):
            return False
        net = getattr(params, "network", None) is not None
        return snapshot.state is None or isinstance(snapshot.state, NetState) == net

    def _init(self, state: Any) -> None:
        p = self.params
        self.spec = SegmentSpec(length=p.length_m, min_speed=p.min_speed_kmh / 3.6, event_window=p.event_window_m,
                                event_factor=p.event_factor, event_min_iri=p.event_min_iri,
                                n_draws=p.uncertainty_draws)
        self.net: Any = None
        if p.network is not None:
            from roadstream.fleet.network import load_network

            self.net = load_network(p.network)
            self.net_spec = NetworkCutSpec(length=p.length_m, lead_in=p.lead_in_m,
                                           tolerance=p.match_tolerance_m, max_heading=p.match_heading_deg,
                                           snap=p.snap_m)
            self.nstate: NetState = state if isinstance(state, NetState) else net_state()
            return
        if state is None:
            self.buf = {c: np.zeros(0, np.int64 if c == "t_ns" else float) for c in BUF}
            self.seg_start: float | None = None
        else:
            self.buf = {c: a.copy() for c, a in state[0].items()}
            self.seg_start = state[1]

    def _snapshot(self) -> Any:
        if self.net is not None:
            return self.nstate  # frozen; its arrays are replaced, never written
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
        if self.net is not None:
            return self._net_step(batch, final=False)
        self._append(batch)
        return self._cut(final=False)

    def _flush(self) -> dict[str, Batch]:
        out = self._net_step(None, final=True) if self.net is not None else self._cut(final=True)
        return {} if out is None else {"out": out}

    def _net_step(self, b: Batch | None, final: bool) -> Batch | None:
        """Network mode: append and match the rows, cut the visits that ended (the kernel does the work)."""
        if b is not None:
            n = len(b)
            cols = {"t_ns": b.t_ns, "elevation": np.asarray(b[self.params.elevation_column], float)}
            for c in BUF[1:]:
                if c not in cols:
                    cols[c] = np.asarray(b[c], float) if c in b else np.full(n, 0.0 if c in ("gap", "sigma")
                                                                                else np.nan)
            self.nstate = net_append(self.net_spec, self.net, self.nstate, cols)
        self.nstate, rows, times = net_cut(self.net_spec, self.spec, self.net, self.nstate, final)
        if not rows:
            return None
        names = SEGMENT_COLUMNS + NETWORK_COLUMNS
        return Batch(np.array(times, np.int64), {c: np.array([r[c] for r in rows], float) for c in names},
                     {"ways": self.nstate.ways})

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
