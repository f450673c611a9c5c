"""The pages in a real browser (Debian's chromium through Playwright): sign in, map, series, acknowledge, stale."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest

from tests.server.factory import LiveServer
from tests.support.peers import require_peer
from tests.web.browser import browser, chromium_available, sign_in
from tests.web.sitedata import Site, age_station

pytestmark = pytest.mark.timeout(180)


@pytest.fixture
def chromium() -> Iterator[Any]:
    """One headless chromium for a test."""
    require_peer(chromium_available(), "chromium (/usr/bin/chromium, apt-get install chromium) with playwright")
    with browser() as b:
        yield b


@pytest.fixture
def page(chromium: Any, live: LiveServer) -> Iterator[Any]:
    """A page whose every request is recorded (to check that nothing leaves this server's origin)."""
    context = chromium.new_context(viewport={"width": 1400, "height": 1000})
    pg = context.new_page()
    pg.requests_seen = []  # type: ignore[attr-defined]
    pg.on("request", lambda r: pg.requests_seen.append(r.url))  # type: ignore[attr-defined]
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    context.close()
    assert errors == [], errors


def _same_origin(page: Any, live: LiveServer) -> None:
    off = [u for u in page.requests_seen if not (u.startswith(live.url + "/") or u.startswith("data:"))]
    assert off == [], off


def test_sign_in_and_see_the_map_with_its_legend(site: Site, live: LiveServer, page: Any) -> None:
    """The map draws the overlays in CRS.Simple with a legend and a scale bar; nothing is fetched elsewhere."""
    sign_in(page, live.url, site.viewer, "/map")
    page.wait_for_selector('#map[data-ready="yes"]', timeout=30_000)
    assert page.locator(".leaflet-image-layer").count() >= 3  # background, displacement, mask
    loaded = page.eval_on_selector_all(".leaflet-image-layer", "els => els.map(e => e.complete && e.naturalWidth)")
    assert all(w and w > 0 for w in loaded), loaded
    legend = page.locator('.legend[data-layer="displacement"]')
    assert legend.is_visible() and "cividis" in legend.inner_text()
    assert page.locator(".leaflet-control-scale-line").first.inner_text().strip().endswith("m")
    doc = page.request.get(f"{live.url}/web/data/map/{site.epoch_ids[-1]}.json").json()
    moving = sum(1 for v in doc["vectors"] if v[4] > 0)
    assert moving > 40
    # an arrow is a shaft and a head; each virtual point a circle
    assert page.locator(".leaflet-overlay-pane path").count() == 2 * moving + len(doc["points"])
    # the precision layer toggles with the keyboard, its legend with it
    box = page.get_by_label("Surface precision (1 sigma)")
    assert not page.locator('.legend[data-layer="precision"]').is_visible()
    box.focus()
    page.keyboard.press("Space")
    assert page.locator('.legend[data-layer="precision"]').is_visible()
    assert "Stale data" not in page.locator("#status-strip").inner_text()
    _same_origin(page, live)


def test_open_a_points_series_with_threshold_lines(site: Site, live: LiveServer, page: Any) -> None:
    """From the map's table to p1's series: four charts, displacement with the rule's three thresholds."""
    sign_in(page, live.url, site.viewer, "/map")
    page.get_by_role("link", name="series of p1").click()
    page.wait_for_selector('#series[data-ready="yes"]', timeout=30_000)
    assert page.locator("#series canvas").count() == 4
    assert page.get_attribute("#chart-displacement", "data-thresholds") == "attention,alert,alarm"
    # the threshold line is drawn: the alert colour (#E69F00) is on the displacement canvas
    found = page.evaluate("""() => {
        const c = document.querySelector('#chart-displacement canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) { if (d[i] === 230 && d[i+1] === 159 && d[i+2] === 0) n++; }
        return n; }""")
    assert found > 50
    assert "Latest displacement: p1 16.0 cm" in page.locator("#series-summary").inner_text()
    with page.expect_download() as dl:
        page.get_by_role("link", name="p1.csv").click()
    assert dl.value.suggested_filename == "p1_series.csv"
    _same_origin(page, live)


def test_an_operator_acknowledges_an_alert(site: Site, live: LiveServer, page: Any) -> None:
    """Type a comment and press Acknowledge: the table says who and why, the history lists it."""
    sign_in(page, live.url, site.operator, "/alerts")
    row = page.locator('tr[data-key="lobe-displacement/zone:lobe"]')
    row.get_by_label("Comment").fill("field team checking the lobe")
    page.keyboard.press("Tab")  # by keyboard alone: the next stop is the Acknowledge button
    assert page.evaluate("document.activeElement.textContent") == "Acknowledge"
    page.keyboard.press("Enter")
    page.wait_for_url(re.compile(r".*/alerts\?done=.*"))
    assert "by operator-anna" in page.locator("#active-alerts").inner_text()
    assert "field team checking the lobe" in page.locator("table.history").inner_text()
    _same_origin(page, live)


def test_a_station_goes_stale_while_the_page_is_open(site: Site, live: LiveServer, page: Any) -> None:
    """The status strip refreshes by itself (htmx) and warns once a station's telemetry is too old."""
    sign_in(page, live.url, site.viewer, "/stations")
    strip = page.locator("#status-strip")
    assert "Stale data" not in strip.inner_text()
    age_station(site.ctx, "box-right", hours=3.0)
    page.wait_for_selector("#status-strip .warnings", timeout=20_000)
    assert "no telemetry from box-right for more than 2 h" in strip.inner_text()
    assert page.locator('#status-strip [data-station="box-right"] .stale-badge').count() == 1
    assert page.locator('#status-strip [data-station="box-left"] .stale-badge').count() == 0
    _same_origin(page, live)
