// Series charts (uPlot): displacement, velocity with band, acceleration and inverse velocity, with thresholds.
(function () {
  "use strict";
  var root = document.getElementById("series");
  if (!root || !window.uPlot) { return; }
  var LEVEL = { attention: "#F0E442", alert: "#E69F00", alarm: "#D55E00" };
  var LINE = ["#0072B2", "#009E73", "#CC79A7", "#56B4E9", "#000000"];
  function thresholdPlugin(levels) {
    return { hooks: { draw: [function (u) {
      var ctx = u.ctx;
      Object.keys(levels || {}).forEach(function (lv) {
        var y = u.valToPos(levels[lv], "y", true);
        if (!isFinite(y)) { return; }
        ctx.save(); ctx.strokeStyle = LEVEL[lv] || "#000"; ctx.lineWidth = 2; ctx.setLineDash([6, 4]);
        ctx.beginPath(); ctx.moveTo(u.bbox.left, y); ctx.lineTo(u.bbox.left + u.bbox.width, y); ctx.stroke();
        ctx.fillStyle = "#000"; ctx.font = "12px sans-serif"; ctx.fillText(lv + " " + levels[lv], u.bbox.left + 4, y - 4);
        ctx.restore();
      });
    }] } };
  }
  function chart(id, title, t, seriesList, levels) {
    var target = document.getElementById(id);
    var width = Math.min(900, target.parentElement.clientWidth || 900);
    var data = [t].concat(seriesList.map(function (s) { return s.values; }));
    var series = [{}].concat(seriesList.map(function (s, i) {
      return { label: s.label, stroke: s.stroke || LINE[i % LINE.length], width: s.width || 2, dash: s.dash, points: { show: true }, spanGaps: true };
    }));
    var all = [];
    seriesList.forEach(function (s) { s.values.forEach(function (v) { if (v !== null && isFinite(v)) { all.push(v); } }); });
    Object.keys(levels || {}).forEach(function (lv) { all.push(levels[lv]); });
    var lo = all.length ? Math.min.apply(null, all.concat([0])) : 0, hi = all.length ? Math.max.apply(null, all.concat([0])) : 1;
    var pad = (hi - lo) * 0.08 || 0.01;
    var u = new uPlot({ width: width, height: 220, series: series, plugins: [thresholdPlugin(levels)],
      scales: { y: { range: [lo - pad, hi + pad] } }, axes: [{}, { label: title }] }, data, target);
    target.dataset.thresholds = Object.keys(levels || {}).join(",");
    return u;
  }
  fetch(root.dataset.src, { credentials: "same-origin" }).then(function (r) { return r.json(); }).then(function (doc) {
    var pts = doc.points;
    if (!pts.length || !pts[0].t.length) { document.getElementById("series-summary").textContent = "No values yet."; return; }
    var t = pts[0].t;
    function aligned(p, key) {
      var byT = {}; p.t.forEach(function (x, i) { byT[x] = p[key] ? p[key][i] : null; });
      return t.map(function (x) { return x in byT ? byT[x] : null; });
    }
    var th = pts[0].thresholds || {};
    chart("chart-displacement", "m", t, pts.map(function (p) { return { label: p.id, values: aligned(p, "displacement_m") }; }), th.displacement);
    var vel = [];
    pts.forEach(function (p) {
      var v = aligned(p, "velocity_m_per_day");
      vel.push({ label: p.id + " velocity", values: v });
      if (p.velocity_sigma_m_per_day) {
        var s = aligned(p, "velocity_sigma_m_per_day");
        vel.push({ label: p.id + " -1 sigma", values: v.map(function (x, i) { return x === null || s[i] === null ? null : x - s[i]; }), stroke: "#999", width: 1, dash: [3, 3] });
        vel.push({ label: p.id + " +1 sigma", values: v.map(function (x, i) { return x === null || s[i] === null ? null : x + s[i]; }), stroke: "#999", width: 1, dash: [3, 3] });
      }
    });
    chart("chart-velocity", "m/day", t, vel, th.velocity);
    chart("chart-acceleration", "m/day²", t, pts.map(function (p) { return { label: p.id, values: aligned(p, "acceleration_m_per_day2") }; }), th.acceleration);
    chart("chart-inverse", "day/m", t, pts.map(function (p) {
      return { label: p.id, values: aligned(p, "velocity_m_per_day").map(function (v) { return v && v > 0 ? 1 / v : null; }) };
    }), null);
    var last = pts.map(function (p) { var d = p.displacement_m[p.displacement_m.length - 1]; return p.id + " " + (d === null ? "-" : (d * 100).toFixed(1) + " cm"); });
    document.getElementById("series-summary").textContent = "Latest displacement: " + last.join(", ") + " (" + t.length + " epochs).";
    root.dataset.ready = "yes";
  });
})();
