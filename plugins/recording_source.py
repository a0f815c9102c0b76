"""Recording and CAN-bus sources: MCAP, CAN logs (via a DBC), CSV, or a live python-can bus."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.inputs import SensorReader, SensorStreams

CLASS_LETTERS = "ABCDEFGH"


@dataclass(frozen=True)
class RecordingParams:
    path: Path = field(default=Path("drive.mcap"), metadata={"doc": "recording: .mcap, .asc, .blf, .log "
                                                             "(candump), .trc or .csv (relative to the graph file)"})
    dbc: Path | None = field(default=None, metadata={"doc": "DBC for CAN formats (default: the packaged "
                                                     "vehicle.dbc, a copy of config/vehicle.dbc)"})
    mapping: dict | None = field(default=None, metadata={"doc": "field mapping: MCAP {field: {topic, field, scale, "
                                                          "offset}}, CSV {field: {column, unit}}, CAN {field: "
                                                          "'FRAME.Signal'} (docs/inputs.md)"})
    chunk_size: int = field(default=10000, metadata={"doc": "messages/rows/frames read per batch", "min": 1})
    truth: bool = field(default=True, metadata={"doc": "MCAP only: also emit /truth/road when the file has it"})


class RecordingSource(Stage):
    """Replays a recording by its extension as the v1 input streams (ports as the synthetic source).

    Messages come out in log_time order. Bad input is counted and logged with where it was
    (``issues`` in the status); a truncated or corrupt file is read up to the damage with a
    warning that says where. The resume state is the number of chunks already emitted.
    """

    Params = RecordingParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps", "truth": "truth"}
    conformance_skip = "reads a file; covered by tests/io/test_replay.py"

    def _init(self, state: Any) -> None:
        self.skip = 0 if state is None else int(state)
        self.emitted = 0
        self.reader: SensorReader | None = None
        self._it: Iterator[SensorStreams] | None = None
        self._truth: dict | None = None
        self._truth_fh: Any = None
        self.issue_counts: dict[str, int] = {}

    def _open_reader(self) -> SensorReader:
        from roadstream.io.inputs import open_recording

        # paced (realtime clock): small chunks, so the clock releases ~10 ms of messages at a time
        chunk = min(self.params.chunk_size, 4) if self.context.live else self.params.chunk_size
        return open_recording(self.params.path, dbc=self.params.dbc, mapping=self.params.mapping, chunk_size=chunk)

    def _open(self) -> None:
        self.reader = self._open_reader()
        self._it = iter(self.reader.chunks())
        for _ in range(self.skip):  # resume: skip what was already emitted
            next(self._it, None)
        self.emitted = self.skip
        if self.params.truth and str(self.params.path).lower().endswith(".mcap"):
            self._load_truth()

    def _load_truth(self) -> None:
        """Open /truth/road for windowed reading (streamed alongside the chunks, never loaded whole)."""
        from mcap.reader import make_reader

        from roadstream.io.mcap_io import topics_of

        try:
            if "/truth/road" not in topics_of(self.params.path):
                return
            self._truth_fh = open(self.params.path, "rb")
            self._truth_reader = make_reader(self._truth_fh)
            self._truth_reader.get_summary()
        except Exception as exc:  # noqa: BLE001 - a damaged file: the reader reports it; truth is optional
            self.log.warning("stage %r: no truth read from %s: %s", self.stage_id, self.params.path, exc)
            return
        self._truth = {}
        self._truth_next = 0  # next log_time to read

    def _truth_until(self, horizon: int | None) -> Batch | None:
        """Truth messages with log_time in [next, horizon] (to the end when horizon is None)."""
        from roadstream.io.jsoncodec import loads

        if self._truth is None:
            return None
        lut = {c: float(i) for i, c in enumerate(CLASS_LETTERS)}
        t, el, di, gq, ci = [], [], [], [], []
        try:
            for _s, _c, m in self._truth_reader.iter_messages(topics=["/truth/road"], starting_at=self._truth_next,
                                                              ending_at=horizon,
                                                              log_time_order=True):
                d = loads(m.data)
                t.append(m.log_time)
                el.append(d["elevation"])
                di.append(d["distance"])
                gq.append(np.nan if d.get("gq_n0") is None else d["gq_n0"])
                ci.append(lut.get(str(d.get("road_class")), np.nan))
        except Exception as exc:  # noqa: BLE001 - damage past this point: keep what was read
            self.log.warning("stage %r: truth reading stopped: %s", self.stage_id, exc)
            self._truth = None
        if t:
            self._truth_next = int(t[-1]) + 1
        return Batch(np.asarray(t, np.int64), {"elevation": np.asarray(el, float), "distance": np.asarray(di, float),
                                              "gq_n0": np.asarray(gq, float), "class_index": np.asarray(ci, float)})

    def _poll(self) -> dict[str, Batch] | None:
        assert self._it is not None
        chunk = next(self._it, None)
        if chunk is None:
            return None
        self.emitted += 1
        for k, v in chunk.counts.items():
            key = getattr(k, "value", str(k))
            self.issue_counts[key] = self.issue_counts.get(key, 0) + int(v)
        out = {"suspension": chunk.suspension, "speed": chunk.speed, "gps": chunk.gps}
        if self._truth is not None and len(chunk.suspension):
            truth = self._truth_until(int(chunk.suspension.t_ns[-1]))
            if truth is not None:
                out["truth"] = truth
        return out

    def _flush(self) -> dict[str, Batch]:
        truth = self._truth_until(None)
        return {} if truth is None or len(truth) == 0 else {"truth": truth}

    def _snapshot(self) -> int:
        return self.emitted

    def _close(self) -> None:
        if self.reader is not None:
            self.reader.close()
        if self._truth_fh is not None:
            self._truth_fh.close()


@dataclass(frozen=True)
class CanBusParams:
    interface: str | None = field(default=None, metadata={"doc": "python-can interface: 'virtual', 'socketcan', "
                                                          "...; None: python-can's own configuration"})
    channel: str | None = field(default=None, metadata={"doc": "bus channel, e.g. 'can0' or a virtual bus name"})
    bitrate: int | None = field(default=None, metadata={"unit": "bit/s", "doc": "bus bitrate (where it applies)"})
    options: dict | None = field(default=None, metadata={"doc": "extra keyword arguments for can.Bus"})
    dbc: Path | None = field(default=None, metadata={"doc": "DBC (default: the packaged vehicle.dbc)"})
    mapping: dict | None = field(default=None, metadata={"doc": "signal mapping {field: 'FRAME.Signal'}"})
    idle_timeout_s: float = field(default=0.0, metadata={"unit": "s", "doc": "end of stream after this long "
                                                         "without a frame; 0 = never", "min": 0.0})
    chunk_frames: int = field(default=100, metadata={"doc": "frames per batch at most", "min": 1})


class CanBusSource(Stage):
    """A live CAN bus through python-can, decoded with a DBC (timestamps from the frames).

    Unknown ids are ignored and counted; malformed and error frames are counted and logged
    and never stop the graph.
    """

    Params = CanBusParams
    inputs: Mapping[str, str] = {}
    outputs = {"suspension": "suspension", "speed": "speed", "gps": "gps"}
    conformance_skip = "opens a CAN bus; covered by tests/io/test_replay.py (virtual bus)"

    def _init(self, state: Any) -> None:
        self.src: Any = None
        self._it: Iterator[SensorStreams] | None = None

    def _open(self) -> None:
        from roadstream.io.can_io import CanBusConfig
        from roadstream.io.can_io import CanBusSource as Reader

        p = self.params
        cfg = CanBusConfig(interface=p.interface, channel=p.channel, bitrate=p.bitrate, options=dict(p.options or {}))
        self.src = Reader.open(cfg, p.dbc, chunk_frames=p.chunk_frames, chunk_timeout_s=0.01,
                               idle_timeout_s=p.idle_timeout_s or None)
        self._it = iter(self.src.chunks())

    def _poll(self) -> dict[str, Batch] | None:
        assert self._it is not None
        chunk = next(self._it, None)
        if chunk is None:
            return None
        return {"suspension": chunk.suspension, "speed": chunk.speed, "gps": chunk.gps}

    def _close(self) -> None:
        if self.src is not None:
            self.src.close()
