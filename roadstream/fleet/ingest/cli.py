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
from .shard import ShardSpec, check_disjoint, vehicle_selector

log = logging.getLogger("roadstream.fleet.ingest")


def cmd_fleet_ingest(args: argparse.Namespace) -> int:
    """``roadstream fleet-ingest --listen ENDPOINT [--connect ...] [--link main] [--tick-ms 100]
    [--shard I/N] [--vehicles KEYEXPR ...]``.

    Runs until ``--duration`` is over, Ctrl-C or SIGTERM (a clean stop: the final tick, the stats
    printed and written, exit 0). An invalid ``--vehicles`` selector exits 2 before any session is
    opened (``--shard`` is checked by the parser: exit 2 too)."""
    import signal

    from roadstream.core.errors import ConfigError
    from roadstream.core.graph import ZenohSettings
    from roadstream.io.zenoh_session import open_session

    selectors = list(getattr(args, "vehicles", None) or [])
    try:
        check_disjoint([vehicle_selector(v, args.link) for v in selectors])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None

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
        limits = {k: getattr(args, k) for k in ("max_vehicles", "idle_timeout_s", "max_seq_jump",
                                                "claim_grace_s") if getattr(args, k, None) is not None}
        shard = getattr(args, "shard", None)
        svc = FleetIngestService(session, link=args.link, tick_s=args.tick_ms / 1000.0, params=params,
                                 shard=shard, vehicles=selectors,
                                 claims=not getattr(args, "no_claims", False), **limits).start()
        part = f", shard {shard}: {100 / shard.count:.1f} % of the vehicles by id hash" if shard else ""
        print(f"fleet-ingest: listening on {', '.join(svc.keys)} (tick {args.tick_ms:g} ms{part})",
              file=sys.stderr, flush=True)
        t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
        shown: dict[str, str] | None = None
        try:
            while not stop.is_set() and time.monotonic() < t_end:
                stop.wait(min(0.2, max(0.0, t_end - time.monotonic())))
                if svc.registry is not None and svc.registry.instances() != shown:  # an instance came or went
                    shown = svc.registry.instances()
                    print(f"fleet-ingest: instances {json.dumps(svc.shard_status())}", file=sys.stderr,
                          flush=True)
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
        for signum, prev in previous.items():
            signal.signal(signum, prev)
    return 1 if svc.stats["errors"] and args.strict else 0


def _shard_arg(text: str) -> ShardSpec:
    """argparse type of ``--shard``: a bad value is a usage error (exit 2) that names it."""
    try:
        return ShardSpec.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--shard ")) from None


def add_ingest_command(sub: Any) -> argparse.ArgumentParser:
    """Add ``fleet-ingest`` to an argparse subparsers object (sets ``func=cmd_fleet_ingest``)."""
    s = sub.add_parser("fleet-ingest", help="estimate the road under many vehicles at once from their link "
                                            "frames (one batched kernel call per tick)")
    s.add_argument("--listen", action="append", required=True, metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7461 (repeatable)")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to connect to")
    s.add_argument("--link", default="main",
                   help="link name: subscribes to roadstream/@v1/vehicle/*/link/<name>")
    s.add_argument("--tick-ms", type=float, default=100.0, help="how often the vehicles are estimated (ms)")
    s.add_argument("--sigma-acc", type=float, default=0.001, help="accelerometer noise sigma (m/s^2)")
    s.add_argument("--vehicle-params", default=None, help="vehicle parameter file (YAML); default: Table 2")
    s.add_argument("--max-vehicles", dest="max_vehicles", type=int, default=5000,
                   help="most vehicles estimated at once; frames of further new vehicles are refused "
                        "(counted)")
    s.add_argument("--idle-timeout", dest="idle_timeout_s", type=float, default=300.0, metavar="S",
                   help="a vehicle without a frame for this long is ended and its slot freed (s)")
    s.add_argument("--max-seq-jump", dest="max_seq_jump", type=int, default=1000, metavar="N",
                   help="a frame more than N ahead of the expected seq is rejected (counted), not followed")
    g = s.add_argument_group("sharding (docs/FLEET_INGEST.md, Sharding)")
    g.add_argument("--shard", type=_shard_arg, default=None, metavar="I/N",
                   help="estimate only shard I of N (0 <= I < N): the vehicles whose id hash falls in it; "
                        "run one process per I. Frames of the others are dropped by their key, before "
                        "decoding")
    g.add_argument("--vehicles", action="append", default=[], metavar="KEYEXPR",
                   help="estimate only these vehicles: a Zenoh key expression, e.g. "
                        "'roadstream/@v1/vehicle/fleet-a-*/**' (or just 'fleet-a-*'); only their frames are "
                        "received (repeatable; selectors must be disjoint)")
    g.add_argument("--claim-grace", dest="claim_grace_s", type=float, default=None, metavar="S",
                   help="a vehicle outside this shard that no fleet-ingest claims for S seconds is counted "
                        "'unclaimed' (default 5)")
    g.add_argument("--no-claims", action="store_true",
                   help="declare no liveliness tokens (then overlaps and unclaimed vehicles are not "
                        "detected)")
    s.add_argument("--duration", type=float, default=0.0,
                   help="stop after this many seconds (0: until Ctrl-C)")
    s.add_argument("--stats-json", default=None, help="write the counters and timers here at exit")
    s.add_argument("--strict", action="store_true", help="exit 1 when any frame was rejected")
    s.set_defaults(func=cmd_fleet_ingest)
    return s
