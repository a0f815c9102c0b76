"""MCAP sink: the configured streams as JSON + JSON Schema, chunked with zstd (Foxglove-readable)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.channels import encoded, valid_fixes
from roadstream.io.contract import TOPIC_SCHEMAS
from roadstream.io.mcap_fast import Packed


@dataclass(frozen=True)
class McapSinkParams:
    path: Path = field(default=Path("out/roadstream.mcap"),
                       metadata={"doc": "output MCAP file (relative to the graph file)"})
    chunk_kib: int = field(default=1024, metadata={"unit": "KiB", "doc": "MCAP chunk size", "min": 1})


class McapSink(Stage):
    """Writes every connected stream to one MCAP file, topics per the v1 contract.

    Input ports (connect any): ``estimate`` (-> /estimate/road, /estimate/narx, /estimate/pasckf ...),
    ``segments`` (-> /segments), ``suspension``, ``speed``, ``gps``, ``truth`` (-> /vehicle/..., /truth/road).
    Messages keep their sample time as ``log_time``. GPS fixes without latitude/longitude are left out
    (counted in ``gps_omitted``): foxglove.LocationFix requires them. The file is finished at the end of
    the stream (``flush``), or on ``close()`` (also on SIGINT/SIGTERM through the runtime's shutdown), so it
    stays valid. Its state is the count of messages written; swapping the sink itself finishes the old file
    and starts the new ``path``.

    A write that fails (disk full, file size limit, I/O error) raises
    :class:`~roadstream.io.mcap_io.OutputError` naming the file: in ``process`` it stops the graph; when
    the file is finished at the end of the stream it ends the run with the error (exit 1), so a run whose
    output is incomplete never reports success.
    """

    Params = McapSinkParams
    inputs = {"estimate": "road_estimate", "segments": "segments", "suspension": "suspension", "speed": "speed",
              "gps": "gps", "truth": "truth"}
    outputs: Mapping[str, str] = {}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.testing.fakes import example_streams

        return example_streams()

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"path": "out.mcap", "chunk_kib": 4}

    def _init(self, state: Any) -> None:
        self.writer: Any = None
        self.messages = 0 if state is None else int(state)
        self.gps_omitted = 0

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
            if port == "gps":
                batch, omitted = valid_fixes(batch)
                if omitted:
                    if not self.gps_omitted:
                        self.log.warning("stage %r: GPS fixes without latitude/longitude are left out of %s "
                                         "(foxglove.LocationFix requires them)", self.stage_id, self.params.path)
                    self.gps_omitted += omitted
            enc = encoded(port, batch)  # column by column from 64 rows (roadstream/io/channels.py)
            if isinstance(enc, Packed):
                self.messages += self.writer.write_packed(enc, TOPIC_SCHEMAS)
            else:
                self.messages += self.writer.write_many(enc, TOPIC_SCHEMAS)
        return {}

    def flush(self) -> dict[str, Batch]:
        """End of stream: finish the file here, so that a failure to finish it ends the run with an error.

        (The runtime counts a stage's failed flush or close as a non-fatal error, so the
        :class:`~roadstream.io.mcap_io.OutputError` is raised as it is, not as a StageError: it stops the
        run, the other stages are still closed, and the command exits 1 naming the file.)"""
        out = super().flush()
        if self.writer is not None and not self.writer.closed:
            self.writer.close()
        return out

    def _snapshot(self) -> int:
        return self.messages

    def _close(self) -> None:
        if self.writer is not None:
            self.writer.close()
