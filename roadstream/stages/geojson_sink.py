"""GeoJSON sink: a vehicle's segments as a GeoJSON file and, optionally, a foxglove.GeoJSON MCAP channel."""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from roadstream.core.batch import Batch
from roadstream.core.stage import Stage
from roadstream.io.contract import encode


@dataclass(frozen=True)
class GeoJsonSinkParams:
    path: Path = field(default=Path("out/segments.geojson"), metadata={"doc": "GeoJSON file (relative to the graph "
                                                                        "file); rewritten atomically"})
    mcap_path: str = field(default="", metadata={"doc": "also write a foxglove.GeoJSON channel /map/segments to "
                                                 "this MCAP file (empty: off)"})
    every: int = field(default=1, metadata={"doc": "rewrite the GeoJSON file after this many new segments "
                                            "(0: only at close)", "min": 0})
    valid_only: bool = field(default=False, metadata={"doc": "leave out segments flagged low_speed, gap or short"})


class GeoJsonSink(Stage):
    """Writes the ``segments`` stream as a GeoJSON FeatureCollection, one LineString per segment.

    Each Feature carries ``iri``, ``road_class``, ``confidence``, ``passes`` (1), ``time``,
    ``vehicle`` and a ``style`` coloured by IRI (roadstream.fleet.geojson). With
    ``mcap_path`` it also writes, at each segment's time, a ``foxglove.GeoJSON`` message
    holding the whole drive so far, so Foxglove's Map panel shows the road coloured by
    roughness. The state is the features written so far (a swap keeps the file whole).
    """

    Params = GeoJsonSinkParams
    inputs = {"segments": "segments"}
    outputs: Mapping[str, str] = {}

    @classmethod
    def example_input(cls) -> Mapping[str, Batch]:
        from roadstream.testing.fakes import example_segments

        return {"segments": example_segments()}

    @classmethod
    def example_params(cls) -> Mapping[str, Any]:
        return {"path": "segments.geojson", "mcap_path": "segments.mcap", "every": 3}

    def _init(self, state: Any) -> None:
        self.features: list[dict[str, Any]] = [] if state is None else [json.loads(f) for f in state]
        self._pending = 0
        self._writer: Any = None

    def _open(self) -> None:
        if self.params.mcap_path and self._writer is None:
            from roadstream.io.mcap_io import McapJsonWriter

            p = Path(self.params.mcap_path)
            self._writer = McapJsonWriter(p if p.is_absolute() else self.context.base_dir / p)

    def _process(self, inputs: Mapping[str, Batch]) -> dict[str, Batch]:
        from roadstream.fleet.geojson import segment_feature, write_foxglove_geojson

        batch = inputs.get("segments")
        if batch is None:
            return {}
        for _topic, t, data in encode("segments", batch):
            msg = json.loads(data)
            if self.params.valid_only and not msg.get("valid", True):
                continue
            if msg["start"]["latitude"] is None or msg["end"]["latitude"] is None:
                continue
            self.features.append(segment_feature(msg, t, self.context.vehicle_id))
            self._pending += 1
            if self._writer is not None:
                write_foxglove_geojson(self._writer, t, self.features)
        if self.params.every and self._pending >= self.params.every:
            self._write()
        return {}

    def _write(self) -> None:
        from roadstream.fleet.geojson import feature_collection, write_geojson

        write_geojson(self.params.path, feature_collection(self.features, vehicle=self.context.vehicle_id))
        self._pending = 0

    def _snapshot(self) -> tuple[str, ...]:
        return tuple(json.dumps(f) for f in self.features)

    def _close(self) -> None:
        self._write()
        if self._writer is not None:
            self._writer.close()
