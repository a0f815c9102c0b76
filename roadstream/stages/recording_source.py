"""Recording and CAN-bus sources: MCAP, CAN logs (via a DBC), CSV, or a live python-can bus."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from roadstream.analysis.iso8608 import CLASS_LETTERS
from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.inputs import SensorReader, SensorStreams
from roadstream.io.mcap_fast import nullable_float_column

TRUTH_TOPIC = "/truth/road"


@dataclass(frozen=True)
class RecordingParams:
    path: Path = field(default=Path("drive.mcap"), metadata={"doc": "recording: .mcap, .asc, .blf, .log "
                                                             "(candump), .trc or .csv (relative to the graph file)"})
    dbc: Path | None = field(default=None, metadata={"doc": "DBC for CAN formats (default: the packaged "
                                                     "vehicle.dbc, config/vehicle.dbc)"})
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

    @classmethod
    def conformance_setup(cls, work_dir: Path) -> None:
        """The recording the conformance suite replays (``example_params``): a short drive with its truth,
        as MCAP, read 40 messages a chunk."""
        from roadstream.io.drive_mcap import write_drive
        from roadstream.testing.fakes import example_drive

        write_drive(example_drive(), Path(work_dir) / "drive.mcap")

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"path": "drive.mcap", "chunk_size": 40}

    def _init(self, state: Any) -> None:
        self.skip = 0 if state is None else int(state)
        self.emitted = 0
        self.reader: SensorReader | None = None
        self._it: Iterator[SensorStreams] | None = None
        self._truth_on = False
        self.issue_counts: dict[str, int] = {}

    def _open_reader(self) -> SensorReader:
        from roadstream.io.inputs import open_recording

        # paced (realtime clock): small chunks, so the clock releases ~10 ms of messages at a time
        chunk = min(self.params.chunk_size, 4) if self.context.live else self.params.chunk_size
        side = (TRUTH_TOPIC,) if self.params.truth else ()
        return open_recording(self.params.path, dbc=self.params.dbc, mapping=self.params.mapping, chunk_size=chunk,
                              side_topics=side)

    def _open(self) -> None:
        self.reader = self._open_reader()
        from roadstream.io.mcap_fast import warm_up
        from roadstream.io.mcap_source import McapSource

        warm_up()
        self._truth_on = isinstance(self.reader, McapSource) and TRUTH_TOPIC in self.reader.side_topics
        self._it = iter(self.reader.chunks())
        for _ in range(self.skip):  # resume: skip what was already emitted (and its truth)
            next(self._it, None)
            self._truth_batch()
        self.emitted = self.skip

    def _truth_batch(self) -> Batch | None:
        """/truth/road read alongside the last chunk (the reader decodes it in the same pass)."""
        if not self._truth_on:
            return None
        t, rows = self.reader.take_side(TRUTH_TOPIC)
        if not rows:
            return None
        ok = [i for i, r in enumerate(rows) if isinstance(r, dict)]
        if len(ok) < len(rows):
            t, rows = t[ok], [rows[i] for i in ok]
        lut = {c: float(i) for i, c in enumerate(CLASS_LETTERS)}
        return Batch(np.asarray(t, np.int64), {
            "elevation": nullable_float_column(rows, "elevation"), "distance": nullable_float_column(rows, "distance"),
            "gq_n0": nullable_float_column(rows, "gq_n0"),
            "class_index": np.array([lut.get(str(r.get("road_class")), np.nan) for r in rows], float)})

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
        truth = self._truth_batch()
        if truth is not None:
            out["truth"] = truth
        return out

    def _snapshot(self) -> int:
        return self.emitted

    def _close(self) -> None:
        if self.reader is not None:
            self.reader.close()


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
    conformance_live = True  # a live bus: what was sent while the source was down is gone

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"interface": "virtual", "channel": "roadstream-conformance", "idle_timeout_s": 0.05,
                "chunk_frames": 25}

    @classmethod
    def conformance_feed(cls, stage: Stage) -> None:
        """Send a short drive's frames on the stage's python-can virtual bus (it is open, so they queue)."""
        import can

        from roadstream.io.can_io import drive_frames
        from roadstream.testing.fakes import example_drive

        sender = can.Bus(interface="virtual", channel=stage.params.channel, preserve_timestamps=True)
        try:
            for frame in drive_frames(example_drive(1.0), stage.params.dbc):
                sender.send(frame)
        finally:
            sender.shutdown()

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
