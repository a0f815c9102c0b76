"""An offline PNG of the map coloured by IRI (matplotlib, no tile server, no network).

Map segments are drawn in a local east/north frame (metres, equirectangular around the
map's centre), coloured by the IRI bands of :data:`roadstream.fleet.geojson.IRI_COLORS`,
line width growing with the pass count; the two directions of a road are offset a few
metres to the right of travel so both stay visible.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from .geojson import IRI_COLORS, iri_color

__all__ = ["plot_map"]

EARTH_RADIUS_M = 6_371_008.8


def plot_map(cells: Iterable[Mapping[str, Any]], path: str | Path, title: str = "roadstream fleet map",
             offset_m: float = 3.0) -> Path:
    """Write a PNG of ``cells`` (``roadstream.MapCell`` messages or GeoJSON Features)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    rows = []
    for c in cells:
        if c.get("type") == "Feature":  # a GeoJSON Feature
            (lon0, lat0), (lon1, lat1) = c["geometry"]["coordinates"][:2]
            p = c["properties"]
            rows.append((lat0, lon0, lat1, lon1, p.get("iri"), int(p.get("passes", 1))))
        else:
            rows.append((c["start"]["latitude"], c["start"]["longitude"], c["end"]["latitude"],
                         c["end"]["longitude"], c.get("iri"), int(c.get("passes", 1))))
    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    if rows:
        lat_c = sum(r[0] + r[2] for r in rows) / (2 * len(rows))
        lon_c = sum(r[1] + r[3] for r in rows) / (2 * len(rows))
        k_lat = math.radians(1) * EARTH_RADIUS_M
        k_lon = k_lat * math.cos(math.radians(lat_c))
        max_passes = max(r[5] for r in rows)
        for lat0, lon0, lat1, lon1, iri, passes in rows:
            x0, y0 = (lon0 - lon_c) * k_lon, (lat0 - lat_c) * k_lat
            x1, y1 = (lon1 - lon_c) * k_lon, (lat1 - lat_c) * k_lat
            n = math.hypot(x1 - x0, y1 - y0) or 1.0
            ox, oy = offset_m * (y1 - y0) / n, -offset_m * (x1 - x0) / n  # to the right of travel
            ax.plot([x0 + ox, x1 + ox], [y0 + oy, y1 + oy], color=iri_color(iri), solid_capstyle="butt",
                    linewidth=2.0 + 5.0 * passes / max_passes)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.set_title(f"{title}\n{len(rows)} segments, centre {lat_c:.5f}, {lon_c:.5f}; width: passes "
                     f"(max {max_passes})", fontsize=10)
    else:
        ax.text(0.5, 0.5, "no map segments yet", ha="center", va="center", transform=ax.transAxes)
    lo = 0.0
    handles = []
    for upper, color in IRI_COLORS:
        label = f"IRI {lo:g}-{upper:g} m/km" if math.isfinite(upper) else f"IRI >= {lo:g} m/km"
        handles.append(Line2D([0], [0], color=color, linewidth=5, label=label))
        lo = upper
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
