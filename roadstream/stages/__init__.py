"""Built-in stages: ``plugin name -> "module:Class"``, imported lazily (python-can's BACKENDS).

Each stage is a thin shell around the numeric kernels in ``roadstream.kernels``. The table is
the registry's source of truth; pyproject.toml declares the same names in the
``roadstream.plugins`` entry-point group, the way a third-party package registers its stages
(tests/core/test_registry.py checks that the two agree). Add a stage with one line here and
one in pyproject.toml. A name whose module does not import is listed by ``roadstream plugins``
as unavailable (with the import error) and rejected by the graph validator with that error.

The small deterministic stages for tests and examples (``testing.*``) are not built-ins: they
live in :mod:`roadstream.testing` and resolve only after :func:`roadstream.testing.enable`.
"""

BUILTIN_PLUGINS: dict[str, str] = {
    # sources
    "synthetic": "roadstream.stages.synthetic:SyntheticSource",
    "recording": "roadstream.stages.recording_source:RecordingSource",
    "mcap_source": "roadstream.stages.recording_source:RecordingSource",
    "zenoh_source": "roadstream.stages.zenoh_source:ZenohSource",
    "zenoh_link_in": "roadstream.stages.zenoh_link:ZenohLinkIn",
    "can_source": "roadstream.stages.recording_source:RecordingSource",
    "can_bus": "roadstream.stages.recording_source:CanBusSource",
    "csv_source": "roadstream.stages.recording_source:RecordingSource",
    # operators
    "resampler": "roadstream.stages.resampler:Resampler",
    "narx": "roadstream.stages.narx:Narx",
    "pasckf": "roadstream.stages.pasckf:Pasckf",
    "sckf": "roadstream.stages.pasckf:Sckf",
    "smoother": "roadstream.stages.smoother:Smoother",
    "arbiter": "roadstream.stages.arbiter:Arbiter",
    "segments": "roadstream.stages.segments:SegmentAnalysis",
    "truth_standin": "roadstream.fleet.standin:TruthStandin",  # the truth plus an emulated error (fleet tests)
    # sinks
    "mcap_sink": "roadstream.stages.mcap_sink:McapSink",
    "zenoh_sink": "roadstream.stages.zenoh_sink:ZenohSink",
    "geojson_sink": "roadstream.stages.geojson_sink:GeoJsonSink",
    "vehicle_store": "roadstream.stages.vehicle_store:VehicleStore",
    "zenoh_link_out": "roadstream.stages.zenoh_link:ZenohLinkOut",
    "memory_sink": "roadstream.stages.memory_sink:MemorySink",
    "foxglove": "roadstream.stages.foxglove_sink:FoxgloveSink",
    # wiring
    "passthrough": "roadstream.stages.passthrough:Passthrough",
}
