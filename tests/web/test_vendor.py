"""The vendored browser code is exactly the npm files listed in vendor.json, and the pages load only those."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

from server.web.render import HERE

VENDOR = HERE / "static" / "vendor"


def test_every_vendored_file_matches_its_recorded_checksum_and_size() -> None:
    """A truncated or edited copy (an empty htmx.min.js, say) fails here."""
    doc = json.loads((VENDOR / "vendor.json").read_text())
    listed = set()
    for package in doc["packages"]:
        assert package["version"] and package["license"] and package["tarball_integrity"].startswith("sha512-")
        for f in package["files"]:
            data = (VENDOR / f["path"]).read_bytes()
            assert len(data) == f["bytes"] > 0, f["path"]
            assert hashlib.sha256(data).hexdigest() == f["sha256"], f["path"]
            listed.add(f["path"])
    on_disk = {str(p.relative_to(VENDOR)) for p in VENDOR.rglob("*") if p.is_file()} - {"vendor.json", "VENDOR.md"}
    assert on_disk == listed
    assert {"htmx/htmx.min.js", "leaflet/leaflet.js", "uplot/uPlot.iife.min.js"} <= listed


def test_templates_reference_only_files_of_this_server() -> None:
    """No template or script names another origin (no CDN, no tile server)."""
    for path in [*Path(HERE / "templates").rglob("*.html"), *Path(HERE / "static").glob("*.js"),
                 *Path(HERE / "static").glob("*.css")]:
        text = path.read_text()
        assert not re.search(r"(src|href)=\"(https?:)?//", text), path
        assert "http://" not in text and "https://" not in text, path
