// Small series of each station's telemetry (uPlot).
(function () {
  "use strict";
  var holder = document.getElementById("station-charts");
  if (!holder || !window.uPlot) { return; }
  var FIELDS = [["battery_v", "Battery (V)"], ["box_temperature_c", "Box temperature (°C)"],
    ["camera_temperature_c", "Camera temperature (°C)"], ["signal_csq", "Signal (CSQ)"], ["clock_offset_s", "Clock offset (s)"]];
  var ids = Array.prototype.map.call(document.querySelectorAll("tr[data-station]"), function (tr) { return tr.dataset.station; });
  ids.forEach(function (id) {
    var sec = document.createElement("section");
    sec.id = "station-" + id;
    var h = document.createElement("h2"); h.textContent = "Station " + id; sec.appendChild(h);
    holder.appendChild(sec);
    fetch("/web/data/stations/" + encodeURIComponent(id) + ".json", { credentials: "same-origin" }).then(function (r) { return r.json(); }).then(function (doc) {
      if (!doc.t.length) { var p = document.createElement("p"); p.textContent = "No telemetry yet."; sec.appendChild(p); return; }
      FIELDS.forEach(function (f) {
        var fig = document.createElement("figure"); fig.className = "chart";
        var cap = document.createElement("figcaption"); cap.textContent = f[1]; fig.appendChild(cap);
        var div = document.createElement("div"); fig.appendChild(div); sec.appendChild(fig);
        new uPlot({ width: 420, height: 120, legend: { show: false }, series: [{}, { stroke: "#0072B2", width: 2, spanGaps: true }] },
          [doc.t, doc[f[0]]], div);
      });
    });
  });
})();
