#!/usr/bin/env python3
"""A screenshot of the web map (docs/figures/webmap.png) from a real browser.

    python tools/screenshot_webmap.py                       # a fresh demo map (5 vehicles, stand-in)
    python tools/screenshot_webmap.py --db fleet/map.sqlite # an existing store (opened read-only)

Without ``--db`` it runs ``roadstream fleet-demo``'s machinery (:func:`roadstream.fleet.demo.run_demo`
with the stand-in estimator, no calibration: K vehicles drive the demo road and publish their
segments over Zenoh on loopback into a FleetService) in a temporary folder. Then it serves the
map with :func:`roadstream.fleet.web.server.serve_map` on a free loopback port, opens the page in
Debian's chromium through Playwright (``executable_path=/usr/bin/chromium``; no browser download),
waits until every segment is drawn, clicks the segment with the most passes (or ``--select KEY``)
so the side panel shows its details, and writes the PNG.

Needs: the vendored Leaflet (``python tools/build_web.py``), ``apt-get install -y chromium``,
``pip install playwright``.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from roadstream.fleet.store import MapStore  # noqa: E402
from roadstream.fleet.web.server import STATIC_DIR, serve_map, vendor_missing  # noqa: E402

CHROMIUM = "/usr/bin/chromium"


def demo_store(folder: Path, vehicles: int, seed: int) -> Path:
    """Build a demo map in ``folder`` (the fleet demo, stand-in estimator); returns the store's path."""
    from roadstream.fleet.demo import run_demo

    summary = run_demo(
        vehicles,
        folder,
        png=False,
        estimator="standin",
        reference_m=None,
        seed=seed,
        log=lambda *a: print(*a, file=sys.stderr),
    )
    print(
        f"screenshot_webmap: demo map: {summary['map']['cells']} segments from {vehicles} vehicles",
        file=sys.stderr,
    )
    return folder / "map.sqlite"


def shoot(
    db: Path, out: Path, *, width: int, height: int, select: str | None, tiles: str | None, chromium: str
) -> str:
    """Serve ``db`` read-only, open it in chromium, click a segment, write ``out``; returns its key."""
    from playwright.sync_api import sync_playwright

    with MapStore(db, readonly=True) as store:
        cells = store.cells()
        if not cells:
            raise SystemExit(f"screenshot_webmap: {db} has no map segments")
        key = select or max(cells, key=lambda c: (c.passes, c.key)).key
        if store.cell(key) is None:
            raise SystemExit(f"screenshot_webmap: --select {key!r}: no such map segment in {db}")
        with serve_map(store, http="127.0.0.1:0", tiles=tiles) as web, sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium)
            try:
                page = browser.new_page(viewport={"width": width, "height": height})
                page.set_default_timeout(15_000)
                page.goto(web.url)
                page.wait_for_function(
                    "n => document.querySelectorAll('path[data-key]').length === n", arg=len(cells)
                )
                page.wait_for_selector("#live.live-on")
                box = page.locator(f'path[data-key="{key}"]').bounding_box()
                if box is None:
                    raise SystemExit(f"screenshot_webmap: segment {key} is not on screen")
                page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
                page.wait_for_selector(f'#details[data-key="{key}"]', state="attached")
                page.mouse.move(5, height - 5)  # no hover tooltip in the picture
                page.wait_for_timeout(400)
                out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(out))
            finally:
                browser.close()
    return key


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", type=Path, help="an existing map store (default: build a demo map)")
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "webmap.png")
    ap.add_argument("--vehicles", type=int, default=5, help="demo vehicles (without --db)")
    ap.add_argument("--seed", type=int, default=0, help="demo noise seed (without --db)")
    ap.add_argument(
        "--select", metavar="KEY", help="the segment to click (default: the one with most passes)"
    )
    ap.add_argument("--tiles", metavar="URL_TEMPLATE", help="base tiles (default none: offline)")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=800)
    ap.add_argument("--chromium", default=CHROMIUM, help=f"the browser executable (default {CHROMIUM})")
    args = ap.parse_args(argv)
    missing = vendor_missing(STATIC_DIR)
    if missing:
        raise SystemExit(
            f"screenshot_webmap: {', '.join(missing)} missing: run python tools/build_web.py first"
        )
    if not Path(args.chromium).is_file():
        raise SystemExit(f"screenshot_webmap: {args.chromium} not found (apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="webmap-demo-") as tmp:
        db = args.db if args.db is not None else demo_store(Path(tmp), args.vehicles, args.seed)
        key = shoot(
            db,
            args.out,
            width=args.width,
            height=args.height,
            select=args.select,
            tiles=args.tiles,
            chromium=args.chromium,
        )
    print(f"screenshot_webmap: {args.out} (segment {key} selected)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
