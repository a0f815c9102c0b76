"""The ``roadstream`` command line.

Exit codes: 0 success, 2 bad input (unknown scenario, malformed file, invalid graph),
1 internal failure. Errors print one line naming what was wrong; no traceback unless
``ROADSTREAM_DEBUG=1``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Callable, Sequence

from .exit_codes import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_OK


class UsageError(ValueError):
    """Bad command-line input."""


def _positive(kind: type = float) -> Callable[[str], float]:
    def conv(text: str) -> float:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
        return value
    return conv


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..io.drive_mcap import write_drive
    from ..scenarios import custom_scenario, get_scenario, simulate

    sc = custom_scenario(args.route, args.speed or 36.0) if args.route else get_scenario(args.scenario)
    if args.speed and not args.route:
        sc = sc.with_(speeds_kmh=(float(args.speed),))
    if args.noise is not None:
        sc = sc.with_(noise_sigma=float(args.noise))
    if args.bias:
        sc = sc.with_(bias=float(args.bias))
    drive = simulate(sc, seed=args.seed, duration_s=args.duration)
    fmt = args.format or _format_from_suffix(args.out)
    if fmt == "mcap":
        n = write_drive(drive, args.out, truth=not args.no_truth)
    elif fmt == "csv":
        from ..io.csv_io import write_csv

        n = write_csv(drive, args.out)
    else:
        from ..io.can_io import write_can_log  # CAN log formats share the DBC

        n = write_can_log(drive, args.out, dbc=args.dbc)
    print(f"simulated {sc.name}: {drive.duration_s:.2f} s, {drive.truth['distance'][-1]:.1f} m, seed {args.seed} "
          f"-> {args.out} ({n} messages)")
    return EXIT_OK


def _format_from_suffix(path: str) -> str:
    suffix = Path(path).suffix.lower()
    return {".mcap": "mcap", ".asc": "asc", ".blf": "blf", ".log": "candump", ".trc": "trc",
            ".csv": "csv"}.get(suffix, "mcap")


def cmd_iri(args: argparse.Namespace) -> int:
    from ..analysis.iri import iri_segments
    from ..io.profile import read_profile

    distance, elevation = read_profile(args.profile)
    print("start_m,end_m,iri_m_per_km")
    for start, end, iri in iri_segments(distance, elevation, segment_length=args.segment):
        print(f"{start:.3f},{end:.3f},{iri:.4f}")
    return EXIT_OK


def cmd_warmup(args: argparse.Namespace) -> int:
    from .warmup import warmup

    return warmup(args.graphs)


def cmd_report(args: argparse.Namespace) -> int:
    from ..report import write_report

    summary = write_report(args.mcap, args.out)
    print(summary)
    return EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    """Identify a car's parameter ratios from a recording's accelerations; print them, write a vehicle file."""
    import numpy as np
    import yaml

    from ..io.inputs import read_recording
    from ..kernels.vehicle_id import VehicleIdError, identify
    from ..physics.vehicle import VehicleParams

    nominal = VehicleParams.from_yaml(args.vehicle) if args.vehicle else VehicleParams()
    s = read_recording(args.recording).suspension
    a, u = s["acc_sprung"], s["acc_unsprung"]
    dt = np.diff(s.t_ns) / 1e9
    fs = 1.0 / float(np.median(dt)) if dt.size else 100.0
    start = int(round(args.skip * fs))
    n = len(a) - start if args.seconds is None else int(round(args.seconds * fs))
    a, u = a[start:start + n], u[start:start + n]
    from ..kernels.online_id import usable_stretch

    acc = usable_stretch(np.stack([np.asarray(a, float), np.asarray(u, float)], 1), 5)  # gaps: skip, not fail
    try:
        res = identify(acc[:, 0], acc[:, 1], fs, nominal, noise_sigma=args.noise_sigma,
                       antialias_hz=args.antialias_hz or None, hold=args.hold)
    except VehicleIdError as exc:
        print(f"identify: {args.recording}: {exc}")
        return EXIT_BAD_INPUT
    except (np.linalg.LinAlgError, FloatingPointError, OverflowError, ValueError) as exc:
        # finite but absurd data (1e300 values overflow the FFT, the least squares do not converge): the
        # recording's fault, not ours
        print(f"identify: {args.recording}: the accelerations cannot be fitted ({type(exc).__name__}: {exc})")
        return EXIT_BAD_INPUT
    print(f"{args.recording}: {res.duration_s:.0f} s at {fs:.0f} Hz, fit {'ok' if res.ok else 'NOT reliable'} "
          f"(explains {100 * res.suspension_r2:.2f} % of the sprung acceleration, damper {res.damper_model})")
    print("  the force law per unit mass (Eq. 3-5), +- jackknife standard error:")
    for k, v in res.coefficients.items():
        se = res.coef_stderr.get(k, float("nan"))
        held = "  held at the file's value" if k.split("/")[0] in res.gated or k in res.gated else ""
        print(f"    {k:8s} {v:12.5g} +- {se:.3g}{held}")
    print("  relative to the vehicle file: " + ", ".join(f"{k} x {v:.4f}" for k, v in res.ratios.items()))
    print("  sensors: " + ", ".join(f"{k} {v:.4f} m/s^2" for k, v in res.sensors.items()))
    for note in res.notes:
        print(f"  note: {note}")
    if args.out and res.ok:
        Path(args.out).write_text(yaml.safe_dump(res.vehicle.to_dict(), sort_keys=False))
        print(f"wrote {args.out}: " + ", ".join(f"{k} x{v:.3f}" for k, v in res.scales.items()))
    return EXIT_OK if res.ok else EXIT_BAD_INPUT


def cmd_recover(args: argparse.Namespace) -> int:
    """``roadstream recover FILE [--out OUT]``: rewrite a cut-off MCAP file (writer killed) with a summary."""
    import json

    from ..io.inputs import InputError
    from ..io.recover import recover

    if not Path(args.file).is_file():
        print(f"roadstream recover: error: {args.file!r} is not a file", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        rep = recover(args.file, args.out)
    except InputError as exc:
        print(f"roadstream recover: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    print(json.dumps(rep.as_dict(), indent=2) if args.json else rep.format())
    return EXIT_OK


def _core(name: str) -> Callable[..., int]:
    from . import commands

    return getattr(commands, name)


_LOCAL_PLUGINS_HELP = ("trust the graph's local-file ('path/file.py:Class') and 'module:Class' plugins: they run "
                       "with your rights (default: built-ins and installed roadstream.plugins entry points only)")


def _config_error_exit(command: str, fn: Callable[[], int]) -> int:
    from ..core.errors import ConfigError

    try:
        return int(fn() or 0)
    except ConfigError as exc:
        print(f"roadstream {command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _cmd_run(a: argparse.Namespace) -> int:
    from ..io.zenoh_session import security_from_args

    return _config_error_exit("run", lambda: _core("cmd_run")(
        a.graph, watch=a.watch, duration=a.duration, fast=True if a.fast else None, vehicle_id=a.vehicle_id,
        overrides=a.set or None, allow_local_plugins=a.allow_local_plugins, security=security_from_args(a),
        allow_insecure=a.allow_insecure, control_dirs=a.control_dir, control_allow_graph=a.control_allow_graph,
        foxglove=a.foxglove))


def _cmd_replay(a: argparse.Namespace, batch_func: Callable[[argparse.Namespace], int]) -> int:
    """Single-file replay honours --allow-local-plugins; batch replay (fleet/batch_replay.py) takes built-ins only."""
    if not a.allow_local_plugins:
        return batch_func(a)
    batch = len(a.input) > 1 or a.workers or a.engine != "process" or a.map or a.geojson  # as cmd_replay_any
    if batch:
        print("roadstream replay: error: --allow-local-plugins applies to single-file replay only",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    return int(_core("cmd_replay")(a.input[0], out_path=a.out, graph=a.graph, rate=a.rate,
                                   allow_local_plugins=True))


def cmd_acl(args: argparse.Namespace) -> int:
    """Print a Zenoh access_control section (JSON5) for the fleet's hub or for one vehicle."""
    from ..io.zenoh_session import acl_json5, fleet_acl, vehicle_acl

    def go() -> int:
        ops = args.operator or ["operator"]
        if args.node == "hub":
            if not args.vehicle:
                raise UsageError("acl --for hub: give every vehicle id with --vehicle (one rule per vehicle)")
            acl = fleet_acl(args.vehicle, aggregator=args.aggregator, operators=ops,
                            ingest=args.ingest or ["fleet-ingest"])
            what = f"the fleet hub (roadstream fleet, or a router); vehicles {args.vehicle}"
        else:
            if not args.vehicle or len(args.vehicle) != 1:
                raise UsageError("acl --for vehicle: give the one vehicle id with --vehicle")
            acl = vehicle_acl(args.vehicle[0], operators=ops, aggregator=args.aggregator)
            what = f"vehicle {args.vehicle[0]!r} (roadstream run with zenoh.control)"
        text = acl_json5(acl, f"Zenoh access_control for {what}: `roadstream {' '.join(sys.argv[1:]) or 'acl'}`\n"
                              "subjects are certificate common names (mutual TLS); see docs/SECURITY.md")
        if args.out:
            Path(args.out).write_text(text)
        else:
            sys.stdout.write(text)
        return EXIT_OK
    return _config_error_exit("acl", go)


def _secured(command: str, func: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
    """Run a fleet command with the security options applied to every session it opens, and plaintext
    endpoints off loopback refused unless --allow-insecure."""
    def run(a: argparse.Namespace) -> int:
        from ..core.graph import ZenohSettings
        from ..io.zenoh_session import (
            check_network_exposure,
            security_defaults,
            security_from_args,
            with_security,
        )

        def go() -> int:
            security = security_from_args(a)
            if not getattr(a, "export_geojson", None):
                settings = with_security(ZenohSettings(mode=getattr(a, "mode", "peer"),
                                                       listen=tuple(a.listen or ()), connect=tuple(a.connect or ()),
                                                       scouting_multicast=bool(getattr(a, "multicast", False))),
                                         security)
                check_network_exposure(settings, a.allow_insecure)
            if security.get("tls") and not security.get("acl_file") and not security.get("config_file"):
                print(f"roadstream {command}: warning: TLS without --acl: every peer with a certificate from the "
                      "CA may publish under any vehicle id (docs/SECURITY.md)", file=sys.stderr)
            with security_defaults(security):
                return int(func(a) or 0)
        return _config_error_exit(command, go)
    return run


def _add_security_to_fleet_commands(sub: argparse._SubParsersAction) -> None:
    from ..io.zenoh_session import add_security_arguments

    for name in ("fleet", "fleet-ingest"):
        s = sub.choices.get(name)
        if s is None:
            continue
        if not any("--tls-ca" in a.option_strings for a in s._actions):  # the command may add them itself
            add_security_arguments(s)
        s.set_defaults(func=_secured(name, s.get_default("func")))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="roadstream", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--version", action="version", version=f"roadstream {__import__('roadstream').__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a drive (scenario P1-P6) and write it as MCAP or a CAN log")
    s.add_argument("--scenario", default="P2", help="P1, P2, P3-20, P3-30, P3-50, P3-70, P4, P5, P6-P1, P6-P2")
    s.add_argument("--route", help="custom route instead of a scenario, e.g. 'A:100,C:200' (class:metres)")
    s.add_argument("--speed", type=_positive(), help="speed in km/h (overrides the scenario's)")
    s.add_argument("--noise", type=float, help="accelerometer noise sigma, m/s^2")
    s.add_argument("--bias", type=float, default=0.0, help="accelerometer bias, m/s^2")
    s.add_argument("--out", required=True, help="output file (.mcap, .asc, .blf, .log, .trc, .csv)")
    s.add_argument("--format", choices=["mcap", "asc", "blf", "candump", "trc", "csv"],
                   help="default: from the file suffix (CAN formats go through the DBC)")
    s.add_argument("--dbc", help="DBC for CAN formats (default: the packaged vehicle.dbc)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--duration", type=_positive(), help="seconds (truncates or extends the route)")
    s.add_argument("--no-truth", action="store_true", help="omit /truth/road")
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("iri", help="standard IRI per segment of a two-column profile file (distance m, elevation m)")
    s.add_argument("profile")
    s.add_argument("--segment", type=_positive(), default=100.0, help="segment length, m")
    s.set_defaults(func=cmd_iri)

    s = sub.add_parser("recover", help="rewrite an MCAP file whose writer died (SIGKILL, power loss) as a complete "
                                       "file with a summary: every complete chunk kept, the cut-off tail dropped")
    s.add_argument("file", help="the damaged .mcap file")
    s.add_argument("--out", help="write the recovered file here (default: rewrite FILE in place, atomically)")
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.set_defaults(func=cmd_recover)

    s = sub.add_parser("report", help="metrics and plots of an MCAP file's estimates against its truth")
    s.add_argument("mcap")
    s.add_argument("--out", required=True, help="output directory")
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("identify", help="identify the car's suspension and tyre ratios from a recording's "
                       "accelerations (kernels/vehicle_id.py) and write the vehicle file it implies")
    s.add_argument("recording", help="a recording with /vehicle/suspension (MCAP, CAN log, CSV)")
    s.add_argument("--vehicle", help="the nominal vehicle YAML (default: the built-in car, config/vehicle.yaml)")
    s.add_argument("--seconds", type=float, default=None, help="use this much of the recording (default: all)")
    s.add_argument("--skip", type=float, default=0.0, help="seconds to skip at the start")
    s.add_argument("--noise-sigma", type=float, default=None, help="accelerometer noise sigma, m/s^2 (default: "
                   "estimated from the data)")
    s.add_argument("--hold", choices=["mu", "mu_ks"], default="mu", help="what fixes the scale: the unsprung mass "
                   "(default; ms/mu from the tyre fit), or the unsprung mass and the spring (the load model)")
    s.add_argument("--antialias-hz", type=float, default=40.0, help="the sensors' anti-alias corner (0: none)")
    s.add_argument("--out", help="write the identified vehicle YAML here")
    s.set_defaults(func=cmd_identify)

    s = sub.add_parser("run", help="run a graph file (or a packaged graph by name: live, replay, ...)")
    s.add_argument("graph", help="a graph file, or the name of a packaged graph (live, replay, reprocess, can, "
                                 "fleet_vehicle, split_vehicle, split_cloud)")
    s.add_argument("--watch", action="store_true", help="hot-swap stages when the graph or plugin files change")
    s.add_argument("--duration", type=_positive(), help="stop after this many seconds of stream time")
    s.add_argument("--fast", action="store_true", help="as fast as possible instead of realtime")
    s.add_argument("--foxglove", metavar="HOST:PORT", help="also serve the MCAP sink's streams live to Foxglove "
                   "(WebSocket) on this loopback address, e.g. 127.0.0.1:8765 (docs/foxglove.md)")
    s.add_argument("--vehicle-id")
    s.add_argument("--set", action="append", default=[], metavar="STAGE.PARAM=VALUE",
                   help="override a stage parameter (value parsed as YAML); repeatable")
    s.add_argument("--allow-local-plugins", action="store_true", help=_LOCAL_PLUGINS_HELP)
    s.add_argument("--control-dir", action="append", default=[], metavar="DIR",
                   help="with zenoh.control: file paths in params changed over control must lie in DIR (repeatable; "
                        "default: none may change)")
    s.add_argument("--control-allow-graph", action="store_true",
                   help="with zenoh.control: allow whole-graph replacement (default: stage param patches only)")
    from ..io.zenoh_session import add_security_arguments

    add_security_arguments(s)
    s.set_defaults(func=_cmd_run)

    s = sub.add_parser("warmup", help="compile every numba kernel the graphs use into numba's disk cache (the first "
                                      "run then starts in seconds; honours NUMBA_CACHE_DIR)")
    s.add_argument("graphs", nargs="*", default=["live"], help="graph files or packaged graph names (default: live)")
    s.set_defaults(func=cmd_warmup)

    s = sub.add_parser("replay", help="reprocess a recording (MCAP, CAN log, CSV) through a graph")
    s.add_argument("input", help="recording: .mcap, .asc, .blf, .log, .trc, .csv")
    s.add_argument("--out", help="output MCAP (default: <input>.estimates.mcap)")
    s.add_argument("--graph", help="graph file or packaged graph name (default: replay, config/replay.yaml)")
    s.add_argument("--rate", type=_positive(), help="paced replay at RATE x real time (default: as fast as possible)")
    s.set_defaults(func=lambda a: _core("cmd_replay")(a.input, out_path=a.out, graph=a.graph, rate=a.rate))
    s.add_argument("--allow-local-plugins", action="store_true", help=_LOCAL_PLUGINS_HELP)
    from ..fleet import add_fleet_commands, add_replay_batch_args

    add_replay_batch_args(s)  # several recordings / --workers: batch reprocessing into one map
    batch_func = s.get_default("func")
    s.set_defaults(func=lambda a: _cmd_replay(a, batch_func))

    s = sub.add_parser("graph", help="validate a graph file and draw it as text (imports no plugin of a graph "
                                     "whose structure is invalid)")
    s.add_argument("graph")
    s.add_argument("--allow-local-plugins", action="store_true", help=_LOCAL_PLUGINS_HELP)
    s.set_defaults(func=lambda a: _core("cmd_graph")(a.graph, allow_local_plugins=a.allow_local_plugins))

    s = sub.add_parser("plugins", help="list the registered stages and their parameters")
    s.set_defaults(func=lambda a: _core("cmd_plugins")())

    add_fleet_commands(sub)
    _add_security_to_fleet_commands(sub)

    s = sub.add_parser("acl", help="write a Zenoh access-control section (--acl FILE) for the fleet hub or a vehicle")
    s.add_argument("--for", dest="node", choices=["hub", "vehicle"], default="hub",
                   help="hub: roadstream fleet (or a router); vehicle: a vehicle's own session (default: hub)")
    s.add_argument("--vehicle", action="append", default=[], metavar="ID",
                   help="vehicle id = its certificate's common name (repeatable)")
    s.add_argument("--aggregator", default="aggregator", help="the aggregator's certificate common name")
    s.add_argument("--operator", action="append", default=[], metavar="CN",
                   help="common names that may query control/state (repeatable; default: operator)")
    s.add_argument("--ingest", action="append", default=[], metavar="CN",
                   help="common names of the fleet-ingest processes (repeatable; default: fleet-ingest)")
    s.add_argument("--out", help="write here instead of stdout")
    s.set_defaults(func=cmd_acl)  # --zenoh-config/--tls-*/--acl/--allow-insecure on fleet, fleet-ingest

    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from ..core.errors import ConfigError

    try:
        from ..core.threads import limit_blas_threads

        limit_blas_threads()  # one BLAS thread per process unless ROADSTREAM_BLAS_THREADS says otherwise
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except (ConfigError, ValueError, FileNotFoundError, IsADirectoryError, PermissionError, KeyError) as exc:
        if os.environ.get("ROADSTREAM_DEBUG"):
            raise
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"roadstream {args.command}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as exc:  # noqa: BLE001 - last line of defence, reported as internal
        if os.environ.get("ROADSTREAM_DEBUG"):
            raise
        print(f"roadstream {args.command}: internal error: {type(exc).__name__}: {exc} "
              f"(set ROADSTREAM_DEBUG=1 for a traceback)", file=sys.stderr)
        return EXIT_FAILURE


if __name__ == "__main__":
    sys.exit(main())
