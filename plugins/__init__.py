"""Built-in stages: ``plugin name -> "module:Class"``, imported lazily (python-can's BACKENDS).

Add a stage with one line. A name whose module does not import yet is listed by
``roadstream plugins`` as unavailable (with the import error) and rejected by the
graph validator with that error.
"""

BUILTIN_PLUGINS: dict[str, str] = {
    # sources
    "synthetic": "plugins.synthetic:SyntheticSource",
    "recording": "plugins.recording_source:RecordingSource",
    "mcap_source": "plugins.recording_source:RecordingSource",
    "zenoh_source": "plugins.zenoh_source:ZenohSource",
    "zenoh_link_in": "plugins.zenoh_link:ZenohLinkIn",
    "can_source": "plugins.recording_source:RecordingSource",
    "can_bus": "plugins.recording_source:CanBusSource",
    "csv_source": "plugins.recording_source:RecordingSource",
    # operators
    "resampler": "plugins.resampler:Resampler",
    "narx": "plugins.narx:Narx",
    "pasckf": "plugins.pasckf:Pasckf",
    "sckf": "plugins.pasckf:Sckf",
    "smoother": "plugins.smoother:Smoother",
    "arbiter": "plugins.arbiter:Arbiter",
    "segments": "plugins.segments:SegmentAnalysis",
    "truth_standin": "roadstream.fleet.standin:TruthStandin",  # the truth plus an emulated error (fleet tests)
    # sinks
    "mcap_sink": "plugins.mcap_sink:McapSink",
    "zenoh_sink": "plugins.zenoh_sink:ZenohSink",
    "geojson_sink": "plugins.geojson_sink:GeoJsonSink",
    "zenoh_link_out": "plugins.zenoh_link:ZenohLinkOut",
    # small stages for wiring, tests and the conformance suite
    "passthrough": "plugins.passthrough:Passthrough",
    "testing.counter": "plugins.testing:CounterSource",
    "testing.gain": "plugins.testing:Gain",
    "testing.running_sum": "plugins.testing:RunningSum",
    "testing.iir": "plugins.testing:Iir",
    "testing.merge": "plugins.testing:Merge",
    "testing.collect": "plugins.testing:Collect",
    "testing.fail": "plugins.testing:FailAfter",
}
