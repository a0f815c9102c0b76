"""MCAP sink: the configured streams as JSON + JSON Schema, chunked with zstd (Foxglove-readable)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.contract import TOPIC_SCHEMAS, encode, encode_packed


@dataclass(frozen=True)
class McapSinkParams:
    path: Path = field(default=Path("out/roadstream.mcap"), metadata={"doc": "output MCAP file (relative to the graph file)"})
    chunk_kib: int = field(default=1024, metadata={"unit": "KiB", "doc": "MCAP chunk size", "min": 1})


class McapSink(Stage):
    """Writes every connected stream to one MCAP file, topics per the v1 contract.

    Input ports (connect any): ``estimate`` (-> /estimate/road, /estimate/narx, /estimate/pasckf ...),
    ``segments`` (-> /segments), ``suspension``, ``speed``, ``gps``, ``truth`` (-> /vehicle/..., /truth/road).
    Messages keep their sample time as ``log_time``. The file is finished on ``close()`` (also on
    SIGINT/SIGTERM through the runtime's shutdown), so it stays valid. Its state is the count of
    messages written; swapping the sink itself finishes the old file and starts the new ``path``.
    """

    Params = McapSinkParams
    inputs = {"estimate": "road_estimate", "segments": "segments", "suspension": "suspension", "speed": "speed",
              "gps": "gps", "truth": "truth"}
    outputs: Mapping[str, str] = {}
    conformance_skip = "writes a file; covered by tests/io/test_mcap_sink.py"

    def _init(self, state: Any) -> None:
        self.writer: Any = None
        self.messages = 0 if state is None else int(state)

    def _open(self) -> None:
        if self.writer is None:
            from roadstream.io.mcap_fast import warm_up
            from roadstream.io.mcap_io import McapJsonWriter

            warm_up()
            self.writer = McapJsonWriter(self.params.path, chunk_size=self.params.chunk_kib * 1024,
                                         metadata={"roadstream.graph": {"vehicle_id": self.context.vehicle_id,
                                                                        "stage": self.stage_id}})

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        assert self.writer is not None
        for port, batch in inputs.items():
            # column by column (a replay's big batches); row by row for a live tick's few rows, where the
            # columnar path's fixed cost (~30 array calls) is more than the rows' own
            packed = encode_packed(port, batch) if len(batch) >= 64 else None
            if packed is not None:
                self.messages += self.writer.write_packed(packed, TOPIC_SCHEMAS)
            else:
                self.messages += self.writer.write_many(encode(port, batch), TOPIC_SCHEMAS)
        return {}

    def _snapshot(self) -> int:
        return self.messages

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.close()
