"""Fleet roughness maps: fusion of many vehicles' segments, persistence, Zenoh service, exports.

Modules: :mod:`.aggregator` (spatial keys + fusion), :mod:`.store` (SQLite),
:mod:`.service` (the ``roadstream fleet`` Zenoh service), :mod:`.geojson`,
:mod:`.mapplot` (offline PNG), :mod:`.demo` (``roadstream fleet-demo``),
:mod:`.batch_replay` (``roadstream replay A.mcap B.mcap --workers N``),
:mod:`.calibration` (per-vehicle IRI factors, ``roadstream fleet-calibrate``),
:mod:`.ingest` (``roadstream fleet-ingest``: the estimators for many vehicles in one process, batched kernels),
:mod:`.standin` (the truth plus an emulated error: tests the fusion alone). docs/fleet.md has the details.

CLI wiring (roadstream/cli/ calls these; nothing here imports zenoh or numpy eagerly)::

    from .fleet import add_fleet_commands, add_replay_batch_args, cmd_replay_any
    add_fleet_commands(sub)               # adds `fleet`, `fleet-demo` and `fleet-calibrate`
    add_replay_batch_args(replay_parser)  # `replay` takes many inputs and --workers/--engine/...
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from roadstream.cli.exit_codes import EXIT_BAD_INPUT

__all__ = [
    "add_fleet_commands",
    "add_replay_batch_args",
    "cmd_fleet",
    "cmd_fleet_calibrate",
    "cmd_fleet_demo",
    "cmd_replay_any",
    "cmd_replay_batch",
]


def _config_errors(fn: Any) -> Any:
    """Report a ConfigError as one line with exit code 2 (cli.main only knows ValueError & co)."""
    import functools

    @functools.wraps(fn)
    def wrapper(args: argparse.Namespace) -> int:
        from roadstream.core.errors import ConfigError

        try:
            return int(fn(args))
        except ConfigError as exc:
            print(f"roadstream {args.command}: error: {exc}", file=sys.stderr)
            return EXIT_BAD_INPUT
    return wrapper


def _fleet_exports(args: argparse.Namespace) -> int:
    """``--export-geojson/--export-gpkg/--export-csv OUT [--bbox W,S,E,N] [--png PNG]``: write, return."""
    from .service import map_geojson, parse_bbox
    from .store import open_store

    bbox = parse_bbox(args.bbox) if args.bbox else None
    with open_store(args.db, readonly=True) as store:  # beside a running service (it holds the writer lock)
        n = len(store.in_bbox(*bbox)) if bbox is not None else store.stats()["cells"]
        if args.export_geojson:
            from .geojson import write_geojson

            write_geojson(args.export_geojson, map_geojson(store, bbox))
            print(f"roadstream fleet: {n} map segments -> {args.export_geojson}")
        if args.export_gpkg or args.export_csv:
            from .export import map_cells, write_csv, write_gpkg

            cells = map_cells(store, bbox)
            if args.export_gpkg:
                write_gpkg(args.export_gpkg, cells)
                print(f"roadstream fleet: {len(cells)} map segments -> {args.export_gpkg} (GeoPackage)")
            if args.export_csv:
                write_csv(args.export_csv, cells)
                print(f"roadstream fleet: {len(cells)} map segments -> {args.export_csv} (CSV)")
        if args.png:
            from .mapplot import plot_map

            plot_map([c.to_message() for c in (store.in_bbox(*bbox) if bbox is not None else store.cells())],
                     args.png)
    return 0


@_config_errors
def cmd_fleet(args: argparse.Namespace) -> int:
    """``roadstream fleet --db map.sqlite --listen tcp/0.0.0.0:7447 [--http 127.0.0.1:8080] [--geojson F]``;
    with ``--export-geojson/--export-gpkg/--export-csv OUT``: write the stored map and exit."""
    from roadstream.core.errors import ConfigError

    from .service import run_service

    if args.export_geojson or args.export_gpkg or args.export_csv:
        return _fleet_exports(args)
    if args.bbox or args.png:
        raise ConfigError("roadstream fleet: --bbox and --png go with --export-geojson, --export-gpkg or "
                          "--export-csv")
    web = None
    if args.http:
        from .web.api import check_tiles
        from .web.server import WebLimits, parse_http_address

        parse_http_address(args.http, public=args.http_public)  # refuse a bad address before opening anything
        try:
            check_tiles(args.tiles)
        except ValueError as exc:
            raise ConfigError(f"roadstream fleet: {exc}") from None
        web = {"http": args.http, "public": args.http_public, "tiles": args.tiles,
               "attribution": args.tiles_attribution or "",
               "limits": WebLimits(max_sse_clients=args.http_max_sse)}
    elif args.http_public or args.tiles:
        raise ConfigError("roadstream fleet: --http-public and --tiles go with --http HOST:PORT")
    return run_service(args.db, listen=tuple(args.listen), connect=tuple(args.connect), mode=args.mode,
                       geojson=args.geojson, export_every_s=args.export_every, multicast=args.multicast,
                       web=web)


@_config_errors
def cmd_fleet_calibrate(args: argparse.Namespace) -> int:
    """``roadstream fleet-calibrate --db map.sqlite [--reference survey.geojson] [--factors f.yaml] [--relative]``."""
    import json
    from pathlib import Path

    from roadstream.core.errors import ConfigError

    from .calibration import VehicleCalibration, snap_reference
    from .store import open_store

    if "://" not in args.db and not Path(args.db).exists():
        raise ConfigError(f"fleet-calibrate: --db {args.db!r}: no such map store")
    with open_store(args.db) as store:
        if args.reference:
            try:
                fc = json.loads(Path(args.reference).read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"fleet-calibrate: --reference {args.reference!r}: {exc}") from None
            matched, problems = snap_reference(store.aggregator, fc.get("features") or [],
                                               source=Path(args.reference).name)
            for line in problems:
                print(f"fleet-calibrate: {line}", file=sys.stderr)
            store.set_reference(matched)
            print(f"fleet-calibrate: {len(matched)} reference segments from {args.reference} "
                  f"({len(problems)} not matched)", file=sys.stderr)
        if args.factors:
            import yaml  # type: ignore[import-untyped]

            try:
                doc = yaml.safe_load(Path(args.factors).read_text()) or {}
                cals = [VehicleCalibration(str(v), float(f), method="manual") for v, f in dict(doc).items()]
            except (OSError, ValueError, TypeError, yaml.YAMLError) as exc:
                raise ConfigError(f"fleet-calibrate: --factors {args.factors!r}: {exc} "
                                  "(expected a mapping vehicle id -> factor)") from None
            store.set_calibration(cals)
            cal = store.calibration()
        elif args.show:
            cal = store.calibration()
        else:
            if not store.reference() and not args.relative:
                raise ConfigError("fleet-calibrate: no reference segments in the store: give --reference "
                                  "survey.geojson, or --relative for a fleet-consensus scale")
            cal = store.calibrate(min_passes=args.min_passes, relative=args.relative)
        print(f"{'vehicle':<16} {'factor':>7} {'sigma':>7} {'passes':>6} {'spread':>7}  method")
        for c in cal.values():
            print(f"{c.vehicle:<16} {c.factor:7.4f} {c.sigma:7.4f} {c.passes:6d} {c.spread:7.4f}  {c.method}")
    return 0


@_config_errors
def cmd_fleet_demo(args: argparse.Namespace) -> int:
    """``roadstream fleet-demo --vehicles K --out DIR``."""
    from .demo import DEFAULT_REFERENCE_M, DEFAULT_ROAD_SEED, DEFAULT_ROUTE, demo_network_from_args, run_demo

    run_demo(args.vehicles, args.out, route=args.route or DEFAULT_ROUTE,
             road_seed=DEFAULT_ROAD_SEED if args.road_seed is None else args.road_seed, seed=args.seed,
             png=not args.no_png, estimator="standin" if args.standin else "chain",
             reference_m=None if args.no_calibration else DEFAULT_REFERENCE_M,
             network=demo_network_from_args(args))
    return 0


@_config_errors
def cmd_replay_batch(args: argparse.Namespace) -> int:
    """``roadstream replay logs/*.mcap --workers N [--engine dask --scheduler ADDR] [--map DB] [--geojson OUT]``."""
    from .batch_replay import replay_files

    store = None
    if args.map:
        from .store import open_store

        store = open_store(args.map)
    try:
        report = replay_files(args.input, workers=args.workers or 2, engine=args.engine, scheduler=args.scheduler,
                              graph=args.graph, store=store, geojson=args.geojson)
    finally:
        if store is not None:
            store.close()
    print(report.format(), file=sys.stderr)
    if args.geojson:
        print(f"roadstream replay: merged map -> {args.geojson}", file=sys.stderr)
    return 0 if not report.failed else 1


def cmd_replay_any(args: argparse.Namespace) -> int:
    """One input and no batch option: the single-file ``cmd_replay``; otherwise the batch replay."""
    batch = len(args.input) > 1 or args.workers or args.engine != "process" or args.map or args.geojson
    if not batch:
        from roadstream.cli.commands import cmd_replay

        return int(cmd_replay(args.input[0], out_path=args.out, graph=args.graph, rate=getattr(args, "rate", None)))
    return cmd_replay_batch(args)


def add_replay_batch_args(s: argparse.ArgumentParser) -> None:
    """Turn the ``replay`` subparser's single ``input`` into many, and add the batch options."""
    for action in s._actions:
        if action.dest == "input":
            action.nargs = "+"
            action.help = "recordings (.mcap, ...); several files or --workers: batch reprocessing into one map"
    s.add_argument("--workers", type=int, default=0, help="parallel jobs (local processes or Dask workers)")
    s.add_argument("--engine", choices=["process", "dask"], default="process",
                   help="process pool (default) or Dask (pip install 'roadstream[dask]')")
    s.add_argument("--scheduler", help="Dask scheduler address (default: a local cluster)")
    s.add_argument("--map", help="fuse into this map store (SQLite) as well")
    s.add_argument("--geojson", help="write the merged map as GeoJSON")
    s.set_defaults(func=cmd_replay_any)


def add_fleet_commands(sub: Any) -> None:
    """Add ``fleet``, ``fleet-demo``, ``fleet-calibrate`` and ``fleet-ingest`` to the ``roadstream`` subparsers."""
    s = sub.add_parser("fleet", help="the fleet aggregator: fuse vehicles' segments into one map, serve it on Zenoh")
    s.add_argument("--db", default="fleet/map.sqlite",
                   help="map store: a SQLite file (created if missing) or "
                        "postgresql://user@host:port/db[?schema=NAME] (docs/fleet_pg.md)")
    s.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable)")
    s.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. a router (repeatable)")
    s.add_argument("--mode", choices=["peer", "client", "router"], default="peer")
    s.add_argument("--multicast", action="store_true", help="turn multicast scouting on (off by default)")
    s.add_argument("--geojson", help="keep this GeoJSON file up to date while running")
    s.add_argument("--export-every", type=float, default=5.0, metavar="S", help="GeoJSON rewrite period, s")
    s.add_argument("--http", metavar="HOST:PORT",
                   help="also serve the web map (page, /map.geojson, /segment/<key>, /events, /stats) there, "
                        "e.g. 127.0.0.1:8080 (docs/webmap.md)")
    s.add_argument("--http-public", action="store_true",
                   help="allow --http on a non-loopback address (anyone who reaches it reads the map)")
    s.add_argument("--tiles", metavar="URL_TEMPLATE",
                   help="base map tiles for the web map, e.g. https://tiles.example.org/{z}/{x}/{y}.png "
                        "(default none: the segments on a blank background, works offline)")
    s.add_argument("--tiles-attribution", metavar="TEXT", help="the attribution the tile provider requires")
    s.add_argument("--http-max-sse", type=int, default=16, metavar="N",
                   help="at most N browsers on the live /events stream at once (default 16)")
    s.add_argument("--export-geojson", metavar="OUT", help="do not serve: write the stored map to OUT and exit")
    s.add_argument("--export-gpkg", metavar="OUT",
                   help="do not serve: write the stored map as a GeoPackage (QGIS, ArcGIS, GDAL) and exit")
    s.add_argument("--export-csv", metavar="OUT",
                   help="do not serve: write one CSV row per map segment (IRI, sigma, class, passes, dates), "
                        "exit")
    s.add_argument("--bbox", help="with --export-*: only segments in min_lon,min_lat,max_lon,max_lat")
    s.add_argument("--png", help="with --export-*: also an offline PNG map")
    s.set_defaults(func=cmd_fleet)

    s = sub.add_parser("fleet-demo", help="K synthetic vehicles build one map over Zenoh; writes DIR/map.geojson")
    s.add_argument("--vehicles", type=int, default=5, metavar="K")
    s.add_argument("--out", required=True, metavar="DIR")
    s.add_argument("--route", help="route 'A:300,B:400,...' (class:metres); default: a 2 km mixed road")
    s.add_argument("--road-seed", type=int, help="seed of the road all vehicles drive (default 7)")
    s.add_argument("--seed", type=int, default=0, help="seed of the vehicles' own noise")
    s.add_argument("--no-png", action="store_true", help="skip DIR/map.png")
    s.add_argument("--standin", action="store_true",
                   help="replace the estimators by the truth plus an emulated error (tests the fusion alone)")
    s.add_argument("--no-calibration", action="store_true",
                   help="do not calibrate the vehicles on the surveyed stretch (500-800 m)")
    from .demo import add_network_arguments

    add_network_arguments(s)
    s.set_defaults(func=cmd_fleet_demo)

    s = sub.add_parser("fleet-calibrate", help="fit each vehicle's IRI factor (against surveyed reference segments) "
                                               "and re-fuse the map; run it while the aggregator is stopped")
    s.add_argument("--db", required=True, help="map store (SQLite file or postgresql:// URL)")
    s.add_argument("--reference", metavar="GEOJSON",
                   help="surveyed segments: LineString features with an 'iri' property (m/km); replaces the "
                        "stored reference")
    s.add_argument("--factors", metavar="YAML", help="set the factors by hand instead (vehicle id: factor)")
    s.add_argument("--min-passes", type=int, default=3, help="passes a vehicle needs to get a factor (default 3)")
    s.add_argument("--relative", action="store_true",
                   help="put vehicles no reference reaches on one common scale (the fleet's consensus)")
    s.add_argument("--show", action="store_true", help="only print the stored calibration")
    s.set_defaults(func=cmd_fleet_calibrate)

    from .ingest import add_ingest_command  # imports numpy/scipy only when called

    add_ingest_command(sub)
