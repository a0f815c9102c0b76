"""Can the fleet aggregator keep up with 1000 vehicles, each reporting a segment every 10 s?

Needed: 1000 / 10 s = 100 segments/s. Measures, in one run on this machine, the ingest rate
of (1) the in-memory fusion (Aggregator), (2) fusion + SQLite persistence (MapStore, one
transaction per batch as the service commits), (3) the whole service path over Zenoh on
loopback (a publisher session -> FleetService: JSON decode, fusion, SQLite), and reports
each as a ratio to the needed 100 segments/s.

The messages are synthetic roadstream.Segment messages of 1000 vehicles spread over 100
roads of 20 km (2000 map segments per road direction), so matching sees a realistic map
of up to 200 000 segments.

    .venv/bin/python tools/fleet_bench.py [--segments 20000] [--zenoh-segments 20000]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from roadstream.io.zenoh_session import free_loopback_port as free_port

NEEDED = 100.0  # segments/s: 1000 vehicles x 1 segment / 10 s


def messages(n: int, vehicles: int = 1000, roads: int = 100, seed: int = 0) -> list[tuple[str, int, dict]]:
    import numpy as np

    rng = np.random.default_rng(seed)
    out = []
    R = 6_371_008.8
    for i in range(n):
        v = i % vehicles
        road = v % roads
        k = (i // vehicles + 7 * v) % 200  # segment index along the road
        lat0 = 48.0 + road * 0.01
        lon0 = 11.0
        dlat = math.degrees(100.0 / R)
        s0 = k * dlat + rng.normal(0, 1.5 / R * 57.3)
        start = {"latitude": lat0 + s0, "longitude": lon0 + rng.normal(0, 2e-5)}
        end = {"latitude": lat0 + s0 + dlat, "longitude": lon0 + rng.normal(0, 2e-5)}
        iri = float(2 + road % 7 + rng.normal(0, 0.1))
        out.append((f"car{v}", i * 10_000_000, {
            "start_distance": k * 100.0, "end_distance": k * 100.0 + 100, "iri": iri, "iri_sigma": 0.1,
            "iri_stroke": None, "road_class": "ABCDE"[road % 5], "gq_n0": 1e-4, "speed_mean": 12.0,
            "start": start, "end": end, "samples": 800, "confidence": 0.8, "valid": True, "flags": []}))
    return out




def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", type=int, default=20000)
    ap.add_argument("--zenoh-segments", type=int, default=20000)
    ap.add_argument("--batch", type=int, default=100, help="segments per SQLite transaction")
    a = ap.parse_args()

    from roadstream.fleet.aggregator import Aggregator
    from roadstream.fleet.store import MapStore

    msgs = messages(a.segments)
    t = time.perf_counter()
    agg = Aggregator()
    agg.ingest_many(msgs)
    mem = len(msgs) / (time.perf_counter() - t)
    print(f"in-memory fusion:        {mem:10.0f} segments/s = {mem / NEEDED:7.1f} x needed "
          f"({agg.stats()['cells']} map segments)")

    with tempfile.TemporaryDirectory() as d:
        store = MapStore(os.path.join(d, "map.sqlite"))
        t = time.perf_counter()
        for i in range(0, len(msgs), a.batch):
            store.ingest(msgs[i:i + a.batch])
        sql = len(msgs) / (time.perf_counter() - t)
        store.close()
        print(f"fusion + SQLite ({a.batch}/tx): {sql:10.0f} segments/s = {sql / NEEDED:7.1f} x needed")

        import zenoh

        from roadstream.core.graph import ZenohSettings
        from roadstream.fleet.service import FleetService, query_map
        from roadstream.io.zenoh_session import open_session

        zmsgs = messages(a.zenoh_segments, seed=1)
        ep = f"tcp/127.0.0.1:{free_port()}"
        store = MapStore(os.path.join(d, "zmap.sqlite"))
        srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
        svc = FleetService(store, srv).start()
        cli = open_session(ZenohSettings(mode="peer", connect=(ep,)))
        end = time.monotonic() + 10
        while True:
            try:
                query_map(cli, "roadstream/@v1/map/stats", timeout=1.0)
                break
            except (TimeoutError, LookupError):
                if time.monotonic() > end:
                    raise
        pubs: dict[str, object] = {}
        payloads = [(v, json.dumps(m).encode()) for v, _t, m in zmsgs]
        t = time.perf_counter()
        for v, p in payloads:
            pub = pubs.get(v)
            if pub is None:
                pub = pubs[v] = cli.declare_publisher(f"roadstream/@v1/vehicle/{v}/segments",
                                                     congestion_control=zenoh.CongestionControl.BLOCK)
            pub.put(p)
        # BLOCK: a burst this fast would otherwise be thinned by zenoh (DROP is the default)
        last_n, last_t = -1, time.perf_counter()
        while svc.handled < len(payloads):
            time.sleep(0.2)
            if svc.handled != last_n:
                last_n, last_t = svc.handled, time.perf_counter()
            elif time.perf_counter() - last_t > 2.0:
                break
        ok = svc.handled == len(payloads)
        zen = svc.handled / (last_t - t)
        svc.stop()
        cli.close()
        srv.close()
        store.close()
        print(f"Zenoh -> service -> SQLite: {zen:8.0f} segments/s = {zen / NEEDED:7.1f} x needed"
              f"{'' if ok else f' (only {svc.handled} of {len(payloads)} arrived)'}")
    print(f"needed: {NEEDED:.0f} segments/s (1000 vehicles, one segment each per 10 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
