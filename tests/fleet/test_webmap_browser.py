"""The web map in a real browser: Debian's chromium driven by Playwright (no browser download).

The page is served by the real server beside a real FleetService (Zenoh on loopback); the map is
filled through the aggregator. The test checks that every segment is drawn (one SVG
``<path data-key>`` each, in its IRI band's colour), the legend and the scale, that clicking a
segment shows its details, and that passes published on Zenoh while the page is open update
the page in place (a changed segment and a new one). It saves a screenshot in the pytest tmp dir.

Needs ``apt-get install -y chromium`` and ``pip install playwright`` (its browsers are NOT
downloaded: ``executable_path=/usr/bin/chromium``); skipped with the reason when either is absent.
The vendored Leaflet is built first when missing (``python tools/build_web.py``, needs npm).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from fleet_helpers import free_port, segment

CHROMIUM = Path("/usr/bin/chromium")
ROOT = Path(__file__).resolve().parents[2]

if not CHROMIUM.is_file():
    pytest.skip(f"{CHROMIUM} is absent (apt-get install -y chromium)", allow_module_level=True)
sync_api = pytest.importorskip(
    "playwright.sync_api",
    reason="playwright is absent (pip install playwright; its browser downloads are not needed)",
)
zenoh = pytest.importorskip("zenoh")

from roadstream.core.graph import ZenohSettings  # noqa: E402
from roadstream.fleet.geojson import IRI_COLORS, iri_color  # noqa: E402
from roadstream.fleet.service import FleetService, query_map  # noqa: E402
from roadstream.fleet.store import MapStore  # noqa: E402
from roadstream.fleet.web.server import STATIC_DIR, serve_map, vendor_missing  # noqa: E402
from roadstream.io.zenoh_session import open_session  # noqa: E402

T0 = 1_700_000_000 * 10**9
COUNT = (
    "n => document.querySelectorAll('path[data-key]').length === n"  # a function: the page's CSP forbids eval
)
IRIS = (1.2, 2.6, 4.8, 7.5, 11.0, 3.1)  # one segment in each band, and one more


@pytest.fixture(scope="module")
def vendored():
    if vendor_missing(STATIC_DIR):
        if shutil.which("npm") is None:
            pytest.fail("the vendored Leaflet is missing and npm is absent: run python tools/build_web.py")
        proc = subprocess.run(
            [sys.executable, str(ROOT / "tools" / "build_web.py")],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, f"tools/build_web.py failed:\n{proc.stdout}\n{proc.stderr}"
    assert not vendor_missing(STATIC_DIR)


@pytest.fixture
def live_map(tmp_path, vendored):
    store = MapStore(tmp_path / "map.sqlite")
    res = store.ingest(
        [
            (
                f"car{i % 3}",
                T0 + i * 10**9,
                segment(48.0 + i * 0.0009, 11.0, iri=iri, start_distance=100.0 * i),
            )
            for i, iri in enumerate(IRIS)
        ]
    )
    res += store.ingest([("car9", T0 + 60 * 10**9, segment(48.0009, 11.0, iri=2.8))])  # a 2nd pass on the 2nd
    assert [r.status for r in res] == ["fused"] * (len(IRIS) + 1)
    ep = f"tcp/127.0.0.1:{free_port()}"
    srv = open_session(ZenohSettings(mode="peer", listen=(ep,)))
    svc = FleetService(store, srv)
    web = serve_map(store, http="127.0.0.1:0", service=svc)
    svc.start()
    cli = open_session(ZenohSettings(mode="peer", connect=(ep,)))
    query_map(cli, "roadstream/@v1/map/stats")  # the route handshake
    try:
        yield store, svc, web, cli, [r.key for r in res[: len(IRIS)]]
    finally:
        cli.close()
        web.stop()
        svc.stop()
        srv.close()
        store.close()


def test_the_page_draws_clicks_and_updates_live(live_map, tmp_path):
    store, svc, web, cli, keys = live_map
    problems: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM))
        try:
            page = browser.new_page(viewport={"width": 1200, "height": 800})
            page.set_default_timeout(10_000)
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on(
                "console",
                lambda m: problems.append(f"console {m.type}: {m.text}") if m.type == "error" else None,
            )
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            page.goto(web.url)
            page.wait_for_function(COUNT, arg=len(IRIS))
            page.wait_for_selector("#live.live-on", timeout=10_000)  # the SSE stream is open

            # every segment drawn once, in its band's colour (the colour the store's feature carries)
            drawn = page.eval_on_selector_all(
                "path[data-key]", "ps => ps.map(p => [p.dataset.key, p.getAttribute('stroke')])"
            )
            assert sorted(k for k, _ in drawn) == sorted(keys)
            for key, stroke in drawn:
                assert stroke == iri_color(store.cell(key).iri)
            assert len({stroke for _, stroke in drawn}) == len(IRI_COLORS)  # all five bands appear
            legend = page.inner_text(".legend")
            assert "IRI (m/km)" in legend and "< 2 m/km" in legend and ">= 10 m/km" in legend
            assert page.locator(".legend .swatch").count() == len(IRI_COLORS) + 1
            assert page.locator(".leaflet-control-scale-line").count() == 1
            assert page.locator(".leaflet-tile").count() == 0  # no base tiles: offline

            # a click shows the segment's details, fetched from /segment/<key>
            first = keys[1]
            box = page.locator(f'path[data-key="{first}"]').bounding_box()  # a vertical line: 0 px wide, so
            assert box is not None and box["height"] > 20  # a mouse click on its middle, not locator.click()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.wait_for_selector(f'#details[data-key="{first}"]', timeout=5000)
            details = page.inner_text("#details")
            cell = store.cell(first)
            assert f"{cell.iri:.2f} \u00b1 {cell.iri_sigma:.2f} m/km" in details
            assert "history: 2 passes" in details and "car9" in details and "car1" in details
            assert page.locator("#details table.history tr").count() == 3  # header + 2 passes

            # passes published on Zenoh while the page is open: the clicked segment changes, a new one appears
            n0 = svc.handled
            iri_before = page.get_attribute(f'path[data-key="{first}"]', "data-iri")
            cli.put("roadstream/@v1/vehicle/car7/segments", json.dumps(segment(48.0009, 11.0, iri=3.0)))
            cli.put("roadstream/@v1/vehicle/car7/segments", json.dumps(segment(48.5, 11.5, iri=5.0)))
            assert svc.wait_for(n0 + 2, timeout=10)
            page.wait_for_function(COUNT, arg=len(IRIS) + 1)
            page.wait_for_selector(f'path[data-key="{first}"][data-passes="3"]', state="attached")
            page.wait_for_selector('#details[data-passes="3"]', state="attached")  # the open panel follows
            cell = store.cell(first)
            stroke = page.get_attribute(f'path[data-key="{first}"]', "stroke")
            assert stroke == iri_color(cell.iri) and cell.passes == 3 and not cell.trimmed
            iri_after = page.get_attribute(f'path[data-key="{first}"]', "data-iri")
            assert float(iri_after) == pytest.approx(cell.iri) and iri_after != iri_before
            assert "car7" in page.inner_text("#details")
            assert int(page.get_attribute("body", "data-updates") or 0) >= 1
            assert f"{len(IRIS) + 1} segments" in page.inner_text("#summary")
            time.sleep(0.3)  # let the flash animation settle for the screenshot
            shot = tmp_path / "webmap.png"
            page.screenshot(path=str(shot))
        finally:
            browser.close()
    assert shot.stat().st_size > 10_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not problems, problems
