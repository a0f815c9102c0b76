/* roadstream fleet web map: the fused segments on a Leaflet map, live over Server-Sent Events.
 *
 * Data: /config.json (legend bands, optional base tiles), /map.geojson (all segments),
 * /segment/<key> (one segment's values and pass history, on click), /events ("segments":
 * a FeatureCollection of the segments a fused batch changed; updated in place).
 * Colours come from each feature's properties.style.color (roadstream/fleet/geojson.py's
 * IRI bands, the one definition); the legend lists the same bands from /config.json.
 * Every segment is an SVG <path data-key="..."> (tests and the screenshot tool count them).
 * All text from the server goes in with textContent (never as HTML).
 */
(function () {
  "use strict";

  var OFFSET_PX = 4;        // the two directions of a road side by side, right of travel (like map.png)
  var HISTORY_ROWS = 200;   // at most this many passes in the panel (newest first)
  var state = {
    layers: new Map(),      // key -> L.Polyline
    selected: null,
    loading: false,
    loadedOnce: false,
    buffered: [],           // SSE features that arrived while the map was loading
    everConnected: false,
    updates: 0,
    config: null
  };
  var map = null;
  var group = null;

  function $(id) { return document.getElementById(id); }

  function el(tag, text, cls) {
    var e = document.createElement(tag);
    if (text !== undefined && text !== null) { e.textContent = String(text); }
    if (cls) { e.className = cls; }
    return e;
  }

  function fmt(v, digits) {
    return (v === null || v === undefined || !isFinite(v)) ? "\u2013" : Number(v).toFixed(digits);
  }

  function when(iso) {  // "2026-01-02T03:04:05.678Z" -> "2026-01-02 03:04:05 UTC"
    return iso ? String(iso).replace("T", " ").replace(/\.\d+Z$/, "").replace(/Z$/, "") + " UTC" : "\u2013";
  }

  function getJSON(url) {
    return fetch(url, { cache: "no-store" }).then(function (r) {
      return r.json().catch(function () { return {}; }).then(function (body) {
        if (!r.ok) { throw new Error((body && body.error) || ("HTTP " + r.status)); }
        return body;
      });
    });
  }

  // ---- geometry: a segment's line, shifted OFFSET_PX to the right of travel at the current zoom ----
  function shiftedLatLngs(coords) {
    var a = L.latLng(coords[0][1], coords[0][0]);
    var b = L.latLng(coords[coords.length - 1][1], coords[coords.length - 1][0]);
    var z = map.getZoom();
    var pa = map.project(a, z), pb = map.project(b, z);
    var dx = pb.x - pa.x, dy = pb.y - pa.y;
    var n = Math.sqrt(dx * dx + dy * dy) || 1;
    // screen y grows downwards: the right of travel (dx, dy) is (-dy, dx)
    var ox = -dy / n * OFFSET_PX, oy = dx / n * OFFSET_PX;
    return [map.unproject(L.point(pa.x + ox, pa.y + oy), z), map.unproject(L.point(pb.x + ox, pb.y + oy), z)];
  }

  function dataBounds() {  // of the segments as they are (the drawn lines are shifted by a zoom-dependent offset)
    var b = L.latLngBounds([]);
    state.layers.forEach(function (layer) {
      layer.feature.geometry.coordinates.forEach(function (c) { b.extend(L.latLng(c[1], c[0])); });
    });
    return b;
  }

  function styleOf(props) {
    var s = props.style || {};
    return { color: s.color || "#999999", weight: s.weight || 6, opacity: s.opacity || 0.9 };
  }

  function tagPath(layer, props) {
    var p = layer.getElement && layer.getElement();
    if (!p) { return; }
    p.setAttribute("data-key", props.key);
    p.setAttribute("data-passes", String(props.passes));
    p.setAttribute("data-iri", props.iri === null ? "" : String(props.iri));
    p.setAttribute("data-color", styleOf(props).color);
    p.classList.toggle("seg-selected", props.key === state.selected);
  }

  function flash(layer) {
    var p = layer.getElement && layer.getElement();
    if (!p) { return; }
    p.classList.remove("seg-flash");
    void p.getBoundingClientRect();  // restart the animation
    p.classList.add("seg-flash");
  }

  function upsert(feature, live) {
    var props = feature.properties || {};
    var key = props.key || feature.id;
    if (!key || !feature.geometry || !feature.geometry.coordinates) { return; }
    props.key = key;
    var layer = state.layers.get(key);
    if (layer) {
      layer.feature = feature;
      layer.setStyle(styleOf(props));
      layer.setLatLngs(shiftedLatLngs(feature.geometry.coordinates));
    } else {
      var opts = styleOf(props);
      opts.interactive = true;
      opts.className = "seg";
      layer = L.polyline(shiftedLatLngs(feature.geometry.coordinates), opts);
      layer.feature = feature;
      layer.on("click", function (ev) {
        L.DomEvent.stopPropagation(ev);
        select(key);
      });
      layer.bindTooltip(function () {  // an element, not a string: Leaflet would parse a string as HTML
        var p = layer.feature.properties;
        return el("span", "IRI " + fmt(p.iri, 2) + " m/km \u00b7 class " + p.road_class + " \u00b7 " + p.passes +
          " passes");
      }, { sticky: true });
      state.layers.set(key, layer);
      group.addLayer(layer);
    }
    tagPath(layer, props);
    if (live) { flash(layer); }
  }

  function summary() {
    var passes = 0;
    state.layers.forEach(function (layer) { passes += Number(layer.feature.properties.passes) || 0; });
    var text = state.layers.size + " segments \u00b7 " + passes + " passes";
    if (state.updates) { text += " \u00b7 " + state.updates + " live updates"; }
    $("summary").textContent = text;
    document.body.setAttribute("data-segments", String(state.layers.size));
    document.body.setAttribute("data-updates", String(state.updates));
  }

  // ---- the whole map (first load, and after a reconnect) ----------------------------------------
  function reload() {
    if (state.loading) { return; }
    state.loading = true;
    getJSON("/map.geojson").then(function (fc) {
      var seen = new Set();
      (fc.features || []).forEach(function (f) {
        upsert(f, false);
        seen.add((f.properties && f.properties.key) || f.id);
      });
      state.layers.forEach(function (layer, key) {
        if (!seen.has(key)) { group.removeLayer(layer); state.layers.delete(key); }
      });
      if (!state.loadedOnce) {
        state.loadedOnce = true;
        if (state.layers.size) { map.fitBounds(dataBounds(), { padding: [24, 24] }); }
      }
    }).catch(function (err) {
      $("summary").textContent = "could not load the map: " + err.message;
    }).then(function () {
      state.loading = false;
      var pending = state.buffered;
      state.buffered = [];
      pending.forEach(function (f) { upsert(f, true); });
      summary();
    });
  }

  // ---- one segment's details ----------------------------------------------------------------------
  function row(table, label, value) {
    var tr = el("tr");
    tr.appendChild(el("td", label));
    tr.appendChild(el("td", value));
    table.appendChild(tr);
  }

  function renderDetails(d) {
    var box = $("details");
    box.textContent = "";
    box.setAttribute("data-key", d.key);
    box.setAttribute("data-passes", String(d.passes));
    box.appendChild(el("h2", d.key));
    var t = el("table", null, "values");
    row(t, "IRI", fmt(d.iri, 2) + " \u00b1 " + fmt(d.iri_sigma, 2) + " m/km");
    row(t, "spread (passes)", fmt(d.spread, 2) + " m/km");
    row(t, "class (ISO 8608)", d.road_class + "  (confidence " + fmt(d.confidence, 2) + ")");
    row(t, "passes", d.passes);
    var ids = d.vehicle_ids || [];
    row(t, "vehicles", d.vehicles + (ids.length ? ": " + ids.slice(0, 12).join(", ") + (ids.length > 12 ? ", \u2026" : "") : ""));
    row(t, "first pass", when(d.first_pass));
    row(t, "last pass", when(d.last_pass));
    row(t, "length, heading", fmt(d.length_m, 1) + " m, " + fmt(d.heading_deg, 0) + "\u00b0");
    box.appendChild(t);
    var hist = (d.history || []).slice().reverse();
    var caption = "history: " + d.history_total + " passes" +
      (hist.length > HISTORY_ROWS || d.history_truncated ? " (newest " + Math.min(hist.length, HISTORY_ROWS) + " shown)" : "");
    box.appendChild(el("p", caption, "hint"));
    var h = el("table", null, "history");
    var head = el("tr");
    [["time (UTC)", ""], ["vehicle", ""], ["IRI", "num"], ["fused", "num"]].forEach(function (c) {
      head.appendChild(el("th", c[0], c[1]));
    });
    h.appendChild(head);
    hist.slice(0, HISTORY_ROWS).forEach(function (p) {
      var tr = el("tr");
      tr.appendChild(el("td", when(p.time).replace(" UTC", "")));
      tr.appendChild(el("td", p.vehicle));
      tr.appendChild(el("td", fmt(p.iri, 2), "num"));
      tr.appendChild(el("td", fmt(p.iri_fused, 2), "num"));
      h.appendChild(tr);
    });
    box.appendChild(h);
  }

  function select(key) {
    var old = state.selected && state.layers.get(state.selected);
    state.selected = key;
    if (old) { tagPath(old, old.feature.properties); }
    var layer = state.layers.get(key);
    if (layer) { tagPath(layer, layer.feature.properties); layer.bringToFront(); }
    getJSON("/segment/" + encodeURIComponent(key)).then(function (d) {
      if (state.selected === key) { renderDetails(d); }
    }).catch(function (err) {
      $("details").textContent = "segment " + key + ": " + err.message;
    });
  }

  // ---- live updates -----------------------------------------------------------------------------------
  function setLive(on, text) {
    var p = $("live");
    p.textContent = "live: " + text;
    p.className = on ? "live-on" : "live-off";
  }

  function connect() {
    var es = new EventSource("/events");
    es.addEventListener("hello", function () {
      setLive(true, "connected");
      state.everConnected = true;
      reload();  // after subscribing: no change can fall between the load and the first event
    });
    es.addEventListener("segments", function (ev) {
      var fc;
      try { fc = JSON.parse(ev.data); } catch (e) { return; }
      var feats = fc.features || [];
      state.updates += 1;
      if (state.loading) {
        Array.prototype.push.apply(state.buffered, feats);
      } else {
        feats.forEach(function (f) { upsert(f, true); });
      }
      summary();
      if (state.selected && feats.some(function (f) { return (f.properties || {}).key === state.selected; })) {
        select(state.selected);
      }
    });
    es.onerror = function () {
      if (es.readyState === EventSource.CLOSED) {  // refused (e.g. too many clients): try again later
        setLive(false, "off (retrying in 10 s)");
        setTimeout(connect, 10000);
      } else {
        setLive(false, "reconnecting");
      }
    };
  }

  // ---- legend, scale, tiles -----------------------------------------------------------------------
  function addLegend(bands) {
    var legend = L.control({ position: "bottomleft" });
    legend.onAdd = function () {
      var div = L.DomUtil.create("div", "legend");
      div.appendChild(el("b", "IRI (m/km)"));
      bands.forEach(function (b) {
        var line = el("div");
        var sw = el("span", null, "swatch");
        sw.style.background = b.color;
        line.appendChild(sw);
        line.appendChild(document.createTextNode(b.label));
        div.appendChild(line);
      });
      return div;
    };
    legend.addTo(map);
  }

  function init(config) {
    state.config = config;
    document.title = config.title || document.title;
    $("title").textContent = config.title || "roadstream fleet map";
    map = L.map("map", { zoomControl: true, maxZoom: 22, preferCanvas: false });
    map.setView([0, 0], 2);
    if (config.tiles) {
      L.tileLayer(config.tiles, { maxZoom: 19, attribution: config.attribution || "" }).addTo(map);
      $("map").classList.add("has-tiles");
    }
    L.control.scale({ imperial: false, position: "bottomright" }).addTo(map);
    addLegend(config.bands || []);
    group = L.featureGroup().addTo(map);
    map.on("zoomend", function () {
      state.layers.forEach(function (layer) {
        layer.setLatLngs(shiftedLatLngs(layer.feature.geometry.coordinates));
      });
    });
    map.on("click", function () {
      var old = state.selected && state.layers.get(state.selected);
      state.selected = null;
      if (old) { tagPath(old, old.feature.properties); }
    });
    connect();
    setTimeout(function () { if (!state.loadedOnce && !state.everConnected) { reload(); } }, 2500);
  }

  function start() {
    if (typeof L === "undefined") {
      $("summary").textContent = "Leaflet did not load (build it: python tools/build_web.py)";
      return;
    }
    getJSON("/config.json").then(init).catch(function (err) {
      $("summary").textContent = "could not load /config.json: " + err.message;
    });
  }

  if (document.readyState === "loading") {
    document.addEventListener("DOMContentLoaded", start);
  } else {
    start();
  }
}());
