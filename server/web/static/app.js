// slopewatch pages: send the session's CSRF value with every htmx request and fill it into refreshed forms.
(function () {
  "use strict";
  var meta = document.querySelector('meta[name="csrf-token"]');
  var csrf = meta ? meta.getAttribute("content") : "";
  var SLOT = "__sw_csrf_slot__";
  function fill(root) {
    root.querySelectorAll('input[name="csrf"]').forEach(function (el) {
      if (el.value === SLOT) { el.value = csrf; }
    });
  }
  document.addEventListener("htmx:configRequest", function (ev) { ev.detail.headers["X-CSRF-Token"] = csrf; });
  document.addEventListener("htmx:afterSwap", function (ev) { fill(ev.target); });
  document.addEventListener("DOMContentLoaded", function () { fill(document); });
})();
