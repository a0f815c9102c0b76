"""``roadstream fleet-ingest``: the command line of the ingest service."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import threading
import time
from pathlib import Path
from typing import Any

from .estimator import FleetParams
from .service import FleetIngestService

log = logging.getLogger("roadstream.fleet.ingest")


def cmd_fleet_ingest(args: argparse.Namespace) -> int:
    """``roadstream fleet-ingest --listen ENDPOINT [--connect ...] [--link main] [--tick-ms 100]``.

    Runs until ``--duration`` is over, Ctrl-C or SIGTERM (a clean stop: the final tick, the stats
    printed and written, exit 0)."""
    import signal

    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    vehicle = None
    if getattr(args, "vehicle_params", None):
        from roadstream.physics.vehicle import VehicleParams

        vehicle = VehicleParams.from_yaml(args.vehicle_params)
    params = FleetParams(sigma_acc=args.sigma_acc, vehicle=vehicle)
    stop = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(ZenohSettings(mode="peer", listen=tuple(args.listen or ()),
                                             connect=tuple(args.connect or ())))
        limits = {k: getattr(args, k) for k in ("max_vehicles", "idle_timeout_s", "max_seq_jump")
                  if getattr(args, k, None) is not None}
        svc = FleetIngestService(session, link=args.link, tick_s=args.tick_ms / 1000.0, params=params,
                                 **limits).start()
        print(f"fleet-ingest: listening on {svc.key} (tick {args.tick_ms:g} ms)", file=sys.stderr, flush=True)
        t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        try:
            while not stop.is_set() and time.monotonic() < t_end:
                stop.wait(min(0.2, max(0.0, t_end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            svc.stop()
            rep = svc.report()
            if args.stats_json:
                Path(args.stats_json).write_text(json.dumps(rep, indent=1))
            print(json.dumps(rep["stats"]), file=sys.stderr, flush=True)
            session.close()
    finally:
        for sig, prev in previous.items():
            signal.signal(sig, prev)
    return 1 if svc.stats["errors"] and args.strict else 0


def add_ingest_command(sub: Any) -> argparse.ArgumentParser:
    """Add ``fleet-ingest`` to an argparse subparsers object (sets ``func=cmd_fleet_ingest``)."""
    s = sub.add_parser("fleet-ingest", help="estimate the road under many vehicles at once from their link frames "
                                            "(one batched kernel call per tick)")
    s.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7461 (repeatable)")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help="endpoint to connect to")
    s.add_argument("--link", default="main", help="link name: subscribes to roadstream/@v1/vehicle/*/link/<name>")
    s.add_argument("--tick-ms", type=float, default=100.0, help="how often the vehicles are estimated (ms)")
    s.add_argument("--sigma-acc", type=float, default=0.001, help="accelerometer noise sigma (m/s^2)")
    s.add_argument("--vehicle-params", default=None, help="vehicle parameter file (YAML); default: Table 2")
    s.add_argument("--max-vehicles", dest="max_vehicles", type=int, default=5000,
                   help="most vehicles estimated at once; frames of further new vehicles are refused (counted)")
    s.add_argument("--idle-timeout", dest="idle_timeout_s", type=float, default=300.0, metavar="S",
                   help="a vehicle without a frame for this long is ended and its slot freed (s)")
    s.add_argument("--max-seq-jump", dest="max_seq_jump", type=int, default=1000, metavar="N",
                   help="a frame more than N ahead of the expected seq is rejected (counted), not followed")
    s.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: until Ctrl-C)")
    s.add_argument("--stats-json", default=None, help="write the counters and timers here at exit")
    s.add_argument("--strict", action="store_true", help="exit 1 when any frame was rejected")
    s.set_defaults(func=cmd_fleet_ingest)
    return s
