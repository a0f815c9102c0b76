"""The fleet map in a browser: ``roadstream fleet --db DB --listen ENDPOINT --http 127.0.0.1:8080``.

* :mod:`.server`: the HTTP server (stdlib ``http.server``, a thread beside the Zenoh service):
  the page, ``/map.geojson``, ``/segment/<key>``, ``/events`` (Server-Sent Events), ``/stats``;
  limits on what a client may do;
* :mod:`.api`: the JSON bodies (segment details, legend bands, page config) from the store's
  public API;
* :mod:`.events`: the bounded fan-out of live updates to the connected browsers;
* ``static/``: the page (index.html, app.js, app.css; committed) and ``static/vendor/``
  (Leaflet, copied from the npm package pinned in ``web/package-lock.json`` by
  ``python tools/build_web.py``; build output, not committed).

docs/webmap.md has the endpoints, the limits and the offline/tiles options.
"""

from __future__ import annotations

__all__ = ["serve_map"]


def __getattr__(name: str) -> object:
    if name == "serve_map":  # lazily: importing the package must not pull in http.server for the CLI
        from .server import serve_map

        return serve_map
    raise AttributeError(name)
