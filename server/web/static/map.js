// The displacement map in the site's metric frame (Leaflet CRS.Simple: lat = y, lng = x, metres).
(function () {
  "use strict";
  var el = document.getElementById("map");
  if (!el || !window.L) { return; }
  fetch(el.dataset.src, { credentials: "same-origin" }).then(function (r) { return r.json(); }).then(function (doc) {
    var map = L.map(el, { crs: L.CRS.Simple, minZoom: -6, maxZoom: 6, zoomSnap: 0.25, attributionControl: false });
    var groups = {};
    doc.layers.forEach(function (layer) {
      groups[layer.name] = L.imageOverlay(layer.url, layer.bounds, { alt: layer.title, opacity: layer.name === "background" ? 1.0 : 0.8 });
    });
    var b = doc.bounds || [[0, 0], [100, 100]];
    var extent = Math.max(b[1][0] - b[0][0], b[1][1] - b[0][1]);
    var mags = doc.vectors.map(function (v) { return v[4]; }).filter(function (m) { return m > 0; }).sort(function (a, c) { return a - c; });
    var median = mags.length ? mags[Math.floor(mags.length / 2)] : 0;
    var gain = median > 0 ? Math.max(1, Math.round(0.03 * extent / median)) : 1;
    var arrows = L.layerGroup();
    doc.vectors.forEach(function (v) {
      var x0 = v[0], y0 = v[1], dx = (v[2] - v[0]) * gain, dy = (v[3] - v[1]) * gain;
      var x1 = x0 + dx, y1 = y0 + dy, len = Math.sqrt(dx * dx + dy * dy);
      if (len === 0) { return; }
      var colour = doc.level_colours[v[5]] || doc.level_colours.none;
      var hx = -dx / len * len * 0.3, hy = -dy / len * len * 0.3;
      var c = Math.cos(0.45), s = Math.sin(0.45);
      var h1 = [y1 + (hx * s + hy * c), x1 + (hx * c - hy * s)];
      var h2 = [y1 + (-hx * s + hy * c), x1 + (hx * c + hy * s)];
      L.polyline([[y0, x0], [y1, x1]], { color: colour, weight: 2, interactive: false }).addTo(arrows);
      L.polyline([h1, [y1, x1], h2], { color: colour, weight: 2, interactive: false }).addTo(arrows);
    });
    groups.vectors = arrows;
    var points = L.layerGroup();
    doc.points.forEach(function (p) {
      if (p.x === null || p.y === null) { return; }
      var colour = doc.level_colours[p.level] || doc.level_colours.none;
      var text = p.id + ": " + (p.displacement_m === null ? "no value" : (p.displacement_m * 100).toFixed(1) + " cm") + " (" + p.level + ")";
      L.circleMarker([p.y, p.x], { radius: 7, color: "#000", weight: 2, fillColor: colour, fillOpacity: 1 })
        .bindTooltip(text, { permanent: true, direction: "right", className: "point-label" })
        .on("click", function () { window.location.href = "/series/point/" + encodeURIComponent(p.id); })
        .addTo(points);
    });
    groups.points = points;
    var order = ["background", "precision", "difference", "displacement", "mask", "vectors", "points"];
    function sync() {
      order.forEach(function (name) {
        var box = document.querySelector('input[name="layer"][value="' + name + '"]');
        var g = groups[name];
        if (!g) { return; }
        if (box && box.checked) { if (!map.hasLayer(g)) { g.addTo(map); } } else if (map.hasLayer(g)) { map.removeLayer(g); }
        document.querySelectorAll('.legend[data-layer="' + name + '"]').forEach(function (lg) { lg.hidden = !(box && box.checked); });
      });
      order.forEach(function (name) { var g = groups[name]; if (g && map.hasLayer(g) && g.bringToFront) { g.bringToFront(); } });
    }
    document.querySelectorAll('input[name="layer"]').forEach(function (box) { box.addEventListener("change", sync); });
    sync();
    map.fitBounds(b);
    L.control.scale({ metric: true, imperial: false, maxWidth: 160 }).addTo(map);
    var note = document.getElementById("vector-scale");
    if (note) { note.textContent = doc.vector_count + " vectors" + (doc.vectors.length < doc.vector_count ? " (" + doc.vectors.length + " drawn)" : "") + "; arrows drawn " + gain + " x their length."; }
    el.dataset.ready = "yes";
  }).catch(function (err) { el.dataset.ready = "error"; el.textContent = "The map could not be loaded: " + err; });
})();
